//! Expert demonstrations: recording, the versioned demo file format, and per-style statistics.
//!
//! ## File format, version 1 (all integers and floats little-endian)
//!
//! | offset | size | field |
//! |---|---|---|
//! | 0 | 8 | magic `MAGDEMO\0` |
//! | 8 | 4 | format version (`u32`, = 1) |
//! | 12 | 4 | `obs_dim` (73) |
//! | 16 | 4 | `action_dim` (3) |
//! | 20 | 4 | `info_dim` (17, the fields of [`FrameInfo`] in order) |
//! | 24 | 4 | number of episodes |
//! | 28 | 4 | `meta_len`, length of the JSON metadata (≤ 1 MiB) |
//! | 32 | 4 | CRC-32 of bytes 0..32 followed by the metadata |
//! | 36 | `meta_len` | metadata JSON: simulator config, base seed, feature and info names |
//!
//! Then every episode: a 24-byte header — style (`u32`: 0 cautious, 1 normal, 2 aggressive),
//! frame count (`u32`, ≤ 100 000), seed (`u64`), CRC-32 of the header's first 16 bytes followed
//! by the frame payload (`u32`), reserved (`u32`, 0) — and then, per frame,
//! `obs_dim + action_dim + info_dim` `f32`s: the observation before the action, the expert's
//! command (the executed steering adds a small recovery perturbation, so the demos show how the
//! expert corrects deviations), and the [`FrameInfo`] describing what the executed action led
//! to.
//!
//! Readers check every length against the bytes actually present before allocating, so a
//! truncated or corrupt file is an error naming the byte offset, never a panic or a huge
//! allocation.

use crate::env::Tracks;
use crate::env::{Action, Env, FrameInfo, N_INFO, SimConfig};
use crate::error::SimError;
use crate::expert::{Expert, Style};
use crate::obs::{FEATURE_NAMES, N_FEATURES};
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Arc;
use thiserror::Error;

pub const MAGIC: [u8; 8] = *b"MAGDEMO\0";
pub const FORMAT_VERSION: u32 = 1;
pub const ACTION_DIM: usize = 3;
const HEADER_LEN: usize = 36;
const EPISODE_HEADER_LEN: usize = 24;
const MAX_META: usize = 1 << 20;
pub const MAX_FRAMES: usize = 100_000;

/// Why a demo file could not be read.
#[derive(Debug, Error)]
pub enum DemoError {
    #[error("{path}: cannot read: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: byte {offset}: {what}")]
    Corrupt {
        path: String,
        offset: usize,
        what: String,
    },
    #[error(transparent)]
    Sim(#[from] SimError),
    #[error(
        "replaying demo seed {seed} diverges from the recording at frame {frame} (demos from another simulator build?)"
    )]
    Replay { seed: u64, frame: usize },
}

/// Metadata stored with the demos.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DemoMeta {
    pub sim: SimConfig,
    pub base_seed: u64,
    pub feature_names: Vec<String>,
    pub info_names: Vec<String>,
}

/// One recorded expert episode.
#[derive(Clone, Debug, PartialEq)]
pub struct Episode {
    pub style: Style,
    pub seed: u64,
    /// `frames × N_FEATURES` observations, row-major.
    pub obs: Vec<f32>,
    /// `frames × 3` actions.
    pub actions: Vec<f32>,
    pub info: Vec<FrameInfo>,
}

impl Episode {
    pub fn frames(&self) -> usize {
        self.info.len()
    }
}

/// A set of demonstrations with their metadata.
#[derive(Clone, Debug, PartialEq)]
pub struct DemoSet {
    pub meta: DemoMeta,
    pub episodes: Vec<Episode>,
}

fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Seed of demo `i` of `style`: always has the top bit clear.
pub fn demo_seed(base: u64, style: Style, i: usize) -> u64 {
    mix(base ^ mix((style.index() as u64) << 32 | i as u64)) & !(1 << 63)
}

/// Seed of evaluation episode `i`: always has the top bit set, so it is never a demo seed.
pub fn eval_seed(base: u64, i: usize) -> u64 {
    mix(base.wrapping_add(0x5EED) ^ mix(i as u64)) | (1 << 63)
}

/// The held-out evaluation seeds `eval_seed(base, 0..n)`.
pub fn eval_seeds(base: u64, n: usize) -> Vec<u64> {
    (0..n).map(|i| eval_seed(base, i)).collect()
}

/// The experts' reference trajectories on `seeds` (what every evaluation scores against): all
/// three styles on every seed, driven as [`reference_episode`] drives them (without the
/// demonstrations' recovery perturbations), seed-major.
pub fn expert_frames(
    sim: &SimConfig,
    track: &Arc<Tracks>,
    seeds: &[u64],
) -> Result<Vec<Vec<FrameInfo>>, SimError> {
    let mut out = Vec::with_capacity(seeds.len() * Style::ALL.len());
    for &seed in seeds {
        for style in Style::ALL {
            out.push(reference_episode(sim, track, style, seed)?.info);
        }
    }
    Ok(out)
}

/// Drives one demonstration episode with a scripted expert (with its recovery perturbations)
/// and records it.
pub fn record_episode(
    cfg: &SimConfig,
    track: &Arc<Tracks>,
    style: Style,
    seed: u64,
) -> Result<Episode, SimError> {
    drive_expert(cfg, track, style, seed, true)
}

/// Drives one episode with a scripted expert as it drives unperturbed: the experts' reference
/// behaviour, against which every method is scored.
pub fn reference_episode(
    cfg: &SimConfig,
    track: &Arc<Tracks>,
    style: Style,
    seed: u64,
) -> Result<Episode, SimError> {
    drive_expert(cfg, track, style, seed, false)
}

fn drive_expert(
    cfg: &SimConfig,
    track: &Arc<Tracks>,
    style: Style,
    seed: u64,
    recovery: bool,
) -> Result<Episode, SimError> {
    let mut env = Env::with_tracks(cfg.clone(), Arc::clone(track), seed)?;
    let expert = Expert::new(style, &env, seed);
    let mut expert = if recovery {
        expert
    } else {
        expert.without_recovery()
    };
    let n = cfg.episode_frames;
    let mut ep = Episode {
        style,
        seed,
        obs: Vec::with_capacity(n * N_FEATURES),
        actions: Vec::with_capacity(n * ACTION_DIM),
        info: Vec::with_capacity(n),
    };
    let mut f = [0.0f32; N_FEATURES];
    while !env.done() {
        env.features(&mut f);
        let a: Action = expert.act(&env);
        let info = *env.step(a)?;
        ep.obs.extend_from_slice(&f);
        // The expert's command, not the perturbed action it executed (see `recovery_steer`).
        ep.actions.extend_from_slice(&expert.command().to_array());
        ep.info.push(info);
    }
    Ok(ep)
}

/// Re-drives a recorded episode (the scripted expert is deterministic given its style and seed)
/// and calls `each(frame, features, camera)` with the observations before every action. The
/// camera of the demos is rendered this way instead of being stored (DESIGN/ARCHITECTURE:
/// 3 072 values a frame would make the demo file ~33× larger): the replay is exact, and it is
/// checked — every replayed features vector must equal the recorded one bit for bit, or
/// [`DemoError::Replay`] names the first frame that differs (a demo file from another build).
pub fn replay_with_camera(
    cfg: &SimConfig,
    track: &Arc<Tracks>,
    ep: &Episode,
    mut each: impl FnMut(usize, &[f32; N_FEATURES], &[f32]),
) -> Result<(), DemoError> {
    let mut env = Env::with_tracks(cfg.clone(), Arc::clone(track), ep.seed)?;
    let mut expert = Expert::new(ep.style, &env, ep.seed);
    let mut f = [0.0f32; N_FEATURES];
    let mut cam = vec![0.0f32; env.camera_len()];
    let n = ep.frames();
    for t in 0..n {
        if env.done() {
            return Err(DemoError::Replay {
                seed: ep.seed,
                frame: t,
            });
        }
        env.features(&mut f);
        let recorded = ep.obs.get(t * N_FEATURES..(t + 1) * N_FEATURES);
        if recorded.is_none_or(|r| r.iter().zip(&f).any(|(a, b)| a.to_bits() != b.to_bits())) {
            return Err(DemoError::Replay {
                seed: ep.seed,
                frame: t,
            });
        }
        env.render_camera(&mut cam)?;
        each(t, &f, &cam);
        let a: Action = expert.act(&env);
        env.step(a)?;
    }
    Ok(())
}

/// Records `per_style` demos of each style in `styles`; `progress` is called after each one.
pub fn generate(
    cfg: &SimConfig,
    styles: &[Style],
    per_style: usize,
    base_seed: u64,
    mut progress: impl FnMut(usize),
) -> Result<DemoSet, SimError> {
    let track = Arc::new(cfg.build_tracks()?);
    let mut episodes = Vec::with_capacity(styles.len() * per_style);
    for &style in styles {
        for i in 0..per_style {
            episodes.push(record_episode(
                cfg,
                &track,
                style,
                demo_seed(base_seed, style, i),
            )?);
            progress(episodes.len());
        }
    }
    Ok(DemoSet {
        meta: DemoMeta {
            sim: cfg.clone(),
            base_seed,
            feature_names: FEATURE_NAMES.clone(),
            info_names: FrameInfo::NAMES.iter().map(|s| s.to_string()).collect(),
        },
        episodes,
    })
}

fn put_u32(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes());
}

impl DemoSet {
    /// Serialises to the version-1 format.
    pub fn to_bytes(&self) -> Vec<u8> {
        let meta = serde_json::to_vec(&self.meta).unwrap_or_default();
        let per_frame = (N_FEATURES + ACTION_DIM + N_INFO) * 4;
        let total: usize = self
            .episodes
            .iter()
            .map(|e| EPISODE_HEADER_LEN + e.frames() * per_frame)
            .sum();
        let mut out = Vec::with_capacity(HEADER_LEN + meta.len() + total);
        out.extend_from_slice(&MAGIC);
        put_u32(&mut out, FORMAT_VERSION);
        put_u32(&mut out, N_FEATURES as u32);
        put_u32(&mut out, ACTION_DIM as u32);
        put_u32(&mut out, N_INFO as u32);
        put_u32(&mut out, self.episodes.len() as u32);
        put_u32(&mut out, meta.len() as u32);
        let mut h = crc32fast::Hasher::new();
        h.update(&out[..32]);
        h.update(&meta);
        put_u32(&mut out, h.finalize());
        out.extend_from_slice(&meta);
        for e in &self.episodes {
            let start = out.len();
            put_u32(&mut out, e.style.index() as u32);
            put_u32(&mut out, e.frames() as u32);
            out.extend_from_slice(&e.seed.to_le_bytes());
            put_u32(&mut out, 0); // crc, patched below
            put_u32(&mut out, 0);
            let payload = out.len();
            for t in 0..e.frames() {
                for v in &e.obs[t * N_FEATURES..(t + 1) * N_FEATURES] {
                    out.extend_from_slice(&v.to_le_bytes());
                }
                for v in &e.actions[t * ACTION_DIM..(t + 1) * ACTION_DIM] {
                    out.extend_from_slice(&v.to_le_bytes());
                }
                for v in e.info[t].to_array() {
                    out.extend_from_slice(&v.to_le_bytes());
                }
            }
            let mut h = crc32fast::Hasher::new();
            h.update(&out[start..start + 16]);
            h.update(&out[payload..]);
            let crc = h.finalize().to_le_bytes();
            out[start + 16..start + 20].copy_from_slice(&crc);
        }
        out
    }

    /// Parses the version-1 format; `name` labels errors (usually the file path).
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<DemoSet, DemoError> {
        let corrupt = |offset: usize, what: String| DemoError::Corrupt {
            path: name.to_string(),
            offset,
            what,
        };
        let u32_at = |off: usize| -> Result<u32, DemoError> {
            bytes
                .get(off..off + 4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .ok_or_else(|| {
                    corrupt(
                        off,
                        format!("file ends after {} bytes, inside the header", bytes.len()),
                    )
                })
        };
        if bytes.len() < HEADER_LEN {
            return Err(corrupt(
                bytes.len(),
                format!(
                    "file is {} bytes, shorter than the 36-byte header",
                    bytes.len()
                ),
            ));
        }
        if bytes[..8] != MAGIC {
            return Err(corrupt(0, "not a magail demo file (bad magic)".into()));
        }
        let version = u32_at(8)?;
        if version != FORMAT_VERSION {
            return Err(corrupt(
                8,
                format!("unsupported format version {version} (this build reads {FORMAT_VERSION})"),
            ));
        }
        for (off, want, what) in [
            (12, N_FEATURES, "obs_dim"),
            (16, ACTION_DIM, "action_dim"),
            (20, N_INFO, "info_dim"),
        ] {
            let got = u32_at(off)? as usize;
            if got != want {
                return Err(corrupt(
                    off,
                    format!("{what} is {got}, this build expects {want}"),
                ));
            }
        }
        let n_episodes = u32_at(24)? as usize;
        let meta_len = u32_at(28)? as usize;
        if meta_len > MAX_META || HEADER_LEN + meta_len > bytes.len() {
            return Err(corrupt(
                28,
                format!("metadata length {meta_len} exceeds the file or the 1 MiB limit"),
            ));
        }
        let meta_bytes = &bytes[HEADER_LEN..HEADER_LEN + meta_len];
        let mut h = crc32fast::Hasher::new();
        h.update(&bytes[..32]);
        h.update(meta_bytes);
        if h.finalize() != u32_at(32)? {
            return Err(corrupt(
                0,
                "header checksum mismatch (header or metadata corrupted)".into(),
            ));
        }
        let meta: DemoMeta = serde_json::from_slice(meta_bytes)
            .map_err(|e| corrupt(HEADER_LEN, format!("metadata is not valid: {e}")))?;
        let per_frame = (N_FEATURES + ACTION_DIM + N_INFO) * 4;
        let mut off = HEADER_LEN + meta_len;
        // Every episode needs at least its header: bound the count before allocating.
        if n_episodes > (bytes.len() - off) / EPISODE_HEADER_LEN {
            return Err(corrupt(
                24,
                format!("header claims {n_episodes} episodes, more than the file can hold"),
            ));
        }
        let mut episodes = Vec::with_capacity(n_episodes);
        for k in 0..n_episodes {
            if off + EPISODE_HEADER_LEN > bytes.len() {
                return Err(corrupt(
                    off,
                    format!("file ends inside the header of episode {k}"),
                ));
            }
            let style_idx = u32_at(off)?;
            let style = u8::try_from(style_idx)
                .ok()
                .and_then(Style::from_index)
                .ok_or_else(|| {
                    corrupt(off, format!("episode {k} has unknown style {style_idx}"))
                })?;
            let frames = u32_at(off + 4)? as usize;
            if frames > MAX_FRAMES {
                return Err(corrupt(
                    off + 4,
                    format!("episode {k} claims {frames} frames (limit {MAX_FRAMES})"),
                ));
            }
            let mut seed_bytes = [0u8; 8];
            seed_bytes.copy_from_slice(&bytes[off + 8..off + 16]);
            let seed = u64::from_le_bytes(seed_bytes);
            let crc = u32_at(off + 16)?;
            let payload = off + EPISODE_HEADER_LEN;
            let end = payload + frames * per_frame;
            if end > bytes.len() {
                return Err(corrupt(
                    bytes.len(),
                    format!(
                        "file ends inside episode {k}: it needs {} more bytes",
                        end - bytes.len()
                    ),
                ));
            }
            let mut h = crc32fast::Hasher::new();
            h.update(&bytes[off..off + 16]);
            h.update(&bytes[payload..end]);
            if h.finalize() != crc {
                return Err(corrupt(
                    off,
                    format!("episode {k} checksum mismatch (data corrupted)"),
                ));
            }
            let floats = |from: usize, count: usize| {
                bytes[from..from + 4 * count]
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            };
            let mut ep = Episode {
                style,
                seed,
                obs: Vec::with_capacity(frames * N_FEATURES),
                actions: Vec::with_capacity(frames * ACTION_DIM),
                info: Vec::with_capacity(frames),
            };
            for t in 0..frames {
                let base = payload + t * per_frame;
                ep.obs.extend(floats(base, N_FEATURES));
                ep.actions.extend(floats(base + 4 * N_FEATURES, ACTION_DIM));
                let mut info = [0.0f32; N_INFO];
                for (slot, v) in info
                    .iter_mut()
                    .zip(floats(base + 4 * (N_FEATURES + ACTION_DIM), N_INFO))
                {
                    *slot = v;
                }
                ep.info.push(FrameInfo::from_array(&info));
            }
            episodes.push(ep);
            off = end;
        }
        if off != bytes.len() {
            return Err(corrupt(
                off,
                format!(
                    "{} unexpected bytes after the last episode",
                    bytes.len() - off
                ),
            ));
        }
        Ok(DemoSet { meta, episodes })
    }

    /// Writes the file atomically (temporary file, fsync, rename).
    pub fn save(&self, path: &Path) -> Result<(), DemoError> {
        let io = |source| DemoError::Io {
            path: path.display().to_string(),
            source,
        };
        let tmp = path.with_extension("tmp");
        {
            use std::io::Write;
            let mut f = std::fs::File::create(&tmp).map_err(io)?;
            f.write_all(&self.to_bytes()).map_err(io)?;
            f.sync_all().map_err(io)?;
        }
        std::fs::rename(&tmp, path).map_err(io)
    }

    pub fn load(path: &Path) -> Result<DemoSet, DemoError> {
        let bytes = std::fs::read(path).map_err(|source| DemoError::Io {
            path: path.display().to_string(),
            source,
        })?;
        DemoSet::from_bytes(&bytes, &path.display().to_string())
    }
}

/// Per-style statistics of a demo set, as `magail demos inspect` prints them.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct StyleStats {
    pub style: String,
    pub demos: usize,
    pub frames: usize,
    pub mean_speed: f64,
    pub p95_speed: f64,
    pub lane_changes_per_demo: f64,
    pub overtakes_per_demo: f64,
    pub hard_brakes: f64,
    pub collisions: f64,
    pub offroad_frames: f64,
    pub merge_yields: f64,
    /// Demos that contain each sub-task.
    pub demos_with_lane_change: usize,
    pub demos_with_overtake: usize,
    pub demos_with_turn: usize,
    pub demos_with_merge: usize,
    /// Mean speed while in the merge zone in lane 0 (m/s), NaN when never there.
    pub merge_lane0_speed: f64,
    /// Share of merge-zone frames spent in lane 0.
    pub merge_lane0_share: f64,
}

/// Statistics for each style present in `set`, in the order cautious, normal, aggressive.
pub fn style_stats(set: &DemoSet) -> Vec<StyleStats> {
    let mut out = Vec::new();
    for style in Style::ALL {
        let eps: Vec<&Episode> = set.episodes.iter().filter(|e| e.style == style).collect();
        if eps.is_empty() {
            continue;
        }
        let mut speeds: Vec<f64> = eps
            .iter()
            .flat_map(|e| e.info.iter().map(|f| f.speed as f64))
            .collect();
        speeds.sort_by(f64::total_cmp);
        let n = eps.len() as f64;
        let emergent: Vec<_> = eps
            .iter()
            .map(|e| crate::metrics::Emergent::of(&e.info))
            .collect();
        let sum = |f: &dyn Fn(&FrameInfo) -> f64| {
            eps.iter().flat_map(|e| e.info.iter()).map(f).sum::<f64>()
        };
        let has = |f: &dyn Fn(&Episode) -> bool| eps.iter().filter(|e| f(e)).count();
        let merge_frames: Vec<&FrameInfo> = eps
            .iter()
            .flat_map(|e| e.info.iter())
            .filter(|f| f.section == crate::track::Section::Merge as u8 as f32)
            .collect();
        let lane0: Vec<f64> = merge_frames
            .iter()
            .filter(|f| f.lane == 0.0)
            .map(|f| f.speed as f64)
            .collect();
        out.push(StyleStats {
            style: style.name().to_string(),
            demos: eps.len(),
            frames: speeds.len(),
            mean_speed: speeds.iter().sum::<f64>() / speeds.len().max(1) as f64,
            p95_speed: speeds
                .get(((speeds.len() as f64 * 0.95) as usize).min(speeds.len().saturating_sub(1)))
                .copied()
                .unwrap_or(0.0),
            lane_changes_per_demo: emergent.iter().map(|e| e.lane_changes).sum::<f64>() / n,
            overtakes_per_demo: sum(&|f| f.overtakes as f64) / n,
            hard_brakes: emergent.iter().map(|e| e.hard_brakes).sum::<f64>(),
            collisions: sum(&|f| f.collisions as f64),
            offroad_frames: sum(&|f| f.offroad as f64),
            merge_yields: sum(&|f| f.merge_yields as f64),
            demos_with_lane_change: has(&|e| e.info.windows(2).any(|w| w[0].lane != w[1].lane)),
            demos_with_overtake: has(&|e| e.info.iter().any(|f| f.overtakes > 0.0)),
            demos_with_turn: has(&|e| e.info.iter().any(|f| f.section == 1.0)),
            demos_with_merge: has(&|e| e.info.iter().any(|f| f.section == 2.0)),
            merge_lane0_speed: if lane0.is_empty() {
                f64::NAN
            } else {
                lane0.iter().sum::<f64>() / lane0.len() as f64
            },
            merge_lane0_share: lane0.len() as f64 / merge_frames.len().max(1) as f64,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small_set(seed: u64) -> DemoSet {
        let cfg = SimConfig {
            episode_frames: 60,
            ..SimConfig::default()
        };
        generate(&cfg, &Style::ALL, 2, seed, |_| {}).expect("generate")
    }

    /// The experts' reference runs execute exactly what they command (no recovery
    /// perturbation): replaying their recorded commands open-loop gives the same frames. A
    /// demonstration does not replay so (it executed perturbed actions), and `expert_frames`
    /// is the reference drive.
    #[test]
    fn the_reference_experts_drive_without_the_recovery_perturbations() {
        let cfg = SimConfig {
            episode_frames: 120,
            ..SimConfig::default()
        };
        let track = Arc::new(cfg.build_tracks().expect("track"));
        let replay = |ep: &Episode| -> Vec<FrameInfo> {
            let mut env = Env::with_tracks(cfg.clone(), Arc::clone(&track), ep.seed).expect("env");
            ep.actions
                .chunks_exact(ACTION_DIM)
                .map(|a| *env.step(Action::clamped(a).expect("finite")).expect("step"))
                .collect()
        };
        for style in Style::ALL {
            let reference = reference_episode(&cfg, &track, style, 21).expect("reference");
            assert_eq!(replay(&reference), reference.info, "{style:?}");
            let demo = record_episode(&cfg, &track, style, 21).expect("demo");
            assert_ne!(
                replay(&demo),
                demo.info,
                "{style:?}: a demo carries its perturbations"
            );
        }
        let frames = expert_frames(&cfg, &track, &[21]).expect("frames");
        for (k, style) in Style::ALL.into_iter().enumerate() {
            let reference = reference_episode(&cfg, &track, style, 21).expect("reference");
            assert_eq!(frames[k], reference.info);
        }
    }

    #[test]
    fn round_trip_is_exact_and_deterministic() {
        let set = small_set(1);
        let bytes = set.to_bytes();
        assert_eq!(
            bytes,
            small_set(1).to_bytes(),
            "same seed → identical bytes"
        );
        assert_ne!(
            bytes,
            small_set(2).to_bytes(),
            "different seed → different demos"
        );
        let back = DemoSet::from_bytes(&bytes, "mem").expect("parse");
        assert_eq!(back, set);
    }

    #[test]
    fn replaying_a_demo_renders_the_camera_of_the_recorded_states() {
        let set = small_set(4);
        let cfg = &set.meta.sim;
        let track = Arc::new(cfg.build_tracks().expect("track"));
        let ep = &set.episodes[1];
        let mut frames = 0;
        // Independent check of the camera: the recording's own environment, stepped with the
        // recorded expert and rendered at the same frames.
        let mut env = Env::with_tracks(cfg.clone(), Arc::clone(&track), ep.seed).expect("env");
        let mut expert = Expert::new(ep.style, &env, ep.seed);
        let mut want = vec![0.0f32; env.camera_len()];
        replay_with_camera(cfg, &track, ep, |t, f, cam| {
            assert_eq!(&f[..], &ep.obs[t * N_FEATURES..(t + 1) * N_FEATURES]);
            env.render_camera(&mut want).expect("render");
            assert_eq!(cam, &want[..], "camera at frame {t}");
            let a = expert.act(&env);
            env.step(a).expect("step");
            frames += 1;
        })
        .expect("replay");
        assert_eq!(frames, ep.frames());
        let mut tampered = ep.clone();
        tampered.obs[5 * N_FEATURES + 21] += 1.0;
        let e = replay_with_camera(cfg, &track, &tampered, |_, _, _| {}).expect_err("diverges");
        assert!(matches!(e, DemoError::Replay { frame: 5, .. }), "{e}");
    }

    #[test]
    fn seeds_of_demos_and_evaluation_are_disjoint() {
        for i in 0..1000 {
            for style in Style::ALL {
                assert_eq!(demo_seed(7, style, i) >> 63, 0);
            }
            assert_eq!(eval_seed(7, i) >> 63, 1);
        }
        assert_ne!(
            demo_seed(7, Style::Normal, 0),
            demo_seed(7, Style::Cautious, 0)
        );
    }

    #[test]
    fn every_truncation_and_every_flipped_byte_is_an_error_with_an_offset() {
        let bytes = small_set(3).to_bytes();
        for cut in [0, 7, 20, 35, 36, 100, bytes.len() / 2, bytes.len() - 1] {
            let e = DemoSet::from_bytes(&bytes[..cut], "demo.bin").expect_err("truncated");
            let msg = e.to_string();
            assert!(msg.starts_with("demo.bin: byte "), "{msg}");
        }
        // Flip a byte in the header, the metadata, an episode header and a payload.
        for pos in [3, 10, 40, bytes.len() / 3, bytes.len() - 5] {
            let mut b = bytes.clone();
            b[pos] ^= 0x40;
            let e = DemoSet::from_bytes(&b, "demo.bin").expect_err("corrupt");
            assert!(e.to_string().contains("byte"), "{e}");
        }
        let mut extra = bytes.clone();
        extra.push(0);
        assert!(
            DemoSet::from_bytes(&extra, "x")
                .expect_err("trailing")
                .to_string()
                .contains("unexpected bytes")
        );
    }

    #[test]
    fn absurd_counts_are_refused_before_allocating() {
        let mut b = small_set(4).to_bytes();
        b[24..28].copy_from_slice(&u32::MAX.to_le_bytes());
        // Fix the header checksum so the count itself is what gets rejected.
        let meta_len = u32::from_le_bytes([b[28], b[29], b[30], b[31]]) as usize;
        let mut h = crc32fast::Hasher::new();
        h.update(&b[..32]);
        h.update(&b[36..36 + meta_len]);
        let crc = h.finalize().to_le_bytes();
        b[32..36].copy_from_slice(&crc);
        let e = DemoSet::from_bytes(&b, "x").expect_err("count");
        assert!(e.to_string().contains("more than the file can hold"), "{e}");
    }
}
