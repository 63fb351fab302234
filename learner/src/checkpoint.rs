//! Learner checkpoints: everything [`GailState`] holds, so a resumed run continues exactly.
//!
//! A checkpoint is a snapshot (safetensors + CRC-32, see `magail_model::snapshot`) holding, all
//! in f64:
//!
//! ```text
//! policy.*  norm.*  global_memory        the policy, its normaliser and the global memory
//! critic.*  value.*  posterior.*         the WGAN critic, the value net, the InfoGAIL posterior
//! opt.critic.sq                          RMSprop square averages of the critic
//! opt.value.m / opt.value.v              Adam moments of the value net
//! opt.posterior.m / opt.posterior.v      Adam moments of the posterior
//! extra (JSON)                           iteration, version, Adam step counts, the learner
//!                                        RNG's four xoshiro words and its cached normal
//! ```
//!
//! Optimiser hyper-parameters (learning rates, decays) come from the run's config, as in a
//! fresh run. Files are `RUN_DIR/checkpoints/ckpt-NNNNNN.safetensors` (NNNNNN = completed
//! iterations), written atomically: temporary file, fsync, rename, fsync of the directory.
//! [`latest_valid`] walks them newest first and skips, with a warning naming the file and the
//! fault, any that is truncated, corrupt, or belongs to another model.

use crate::config::TrainConfig;
use crate::gail::GailState;
use magail_model::Rng;
use magail_model::nets::Policy;
use magail_model::params::ModuleExt;
use magail_model::snapshot::{Snapshot, SnapshotError, Tensor};
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// `kind` recorded in a checkpoint's `extra`.
const CHECKPOINT_KIND: &str = "learner-checkpoint";

/// What can be wrong with a checkpoint file.
#[derive(Debug, Error)]
pub enum CheckpointError {
    #[error("cannot read or write {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Snapshot(#[from] SnapshotError),
    #[error("not a learner checkpoint: {0}")]
    NotCheckpoint(String),
    #[error("the checkpoint was written for another model than this run's ({0})")]
    OtherModel(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Writes `bytes` to `path` atomically: a temporary file beside it, fsync, rename over `path`,
/// then fsync of the directory so the rename itself survives a power cut.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let mut tmp_name = path.file_name().unwrap_or_default().to_os_string();
    tmp_name.push(".tmp");
    let tmp = path.with_file_name(tmp_name);
    let mut f = std::fs::File::create(&tmp)?;
    f.write_all(bytes)?;
    f.sync_all()?;
    drop(f);
    std::fs::rename(&tmp, path)?;
    #[cfg(unix)]
    if let Some(dir) = path.parent() {
        let dir = if dir.as_os_str().is_empty() {
            Path::new(".")
        } else {
            dir
        };
        std::fs::File::open(dir)?.sync_all()?;
    }
    Ok(())
}

/// The scalar part of the state, carried as JSON in the snapshot's `extra`.
#[derive(Debug, Serialize, Deserialize)]
struct Extra {
    kind: String,
    iteration: usize,
    version: u64,
    value_adam_t: u64,
    posterior_adam_t: Option<u64>,
    rng: [u64; 4],
    rng_spare_normal_bits: Option<u64>,
}

fn column(v: &[f64]) -> Tensor {
    Tensor::from_matrix(&DMatrix::from_column_slice(v.len(), 1, v))
}

/// Encodes the whole learner state as checkpoint bytes.
pub fn encode(state: &GailState) -> Result<Vec<u8>, CheckpointError> {
    let mut snap = Snapshot::from_policy(&state.policy, state.version);
    snap.add_module("critic", &state.critic);
    snap.add_module("value", &state.value);
    let t = &mut snap.tensors;
    t.insert("opt.critic.sq".into(), column(&state.critic_opt.sq));
    t.insert("opt.value.m".into(), column(&state.value_opt.m));
    t.insert("opt.value.v".into(), column(&state.value_opt.v));
    if let Some((q, opt)) = &state.posterior {
        snap.add_module("posterior", q);
        snap.tensors
            .insert("opt.posterior.m".into(), column(&opt.m));
        snap.tensors
            .insert("opt.posterior.v".into(), column(&opt.v));
    }
    let (rng, spare) = state.rng.state();
    let extra = Extra {
        kind: CHECKPOINT_KIND.into(),
        iteration: state.iteration,
        version: state.version,
        value_adam_t: state.value_opt.t,
        posterior_adam_t: state.posterior.as_ref().map(|(_, o)| o.t),
        rng,
        rng_spare_normal_bits: spare,
    };
    snap.extra = serde_json::to_string(&extra)
        .map_err(|e| CheckpointError::NotCheckpoint(format!("encoding extra: {e}")))?;
    Ok(snap.to_bytes()?)
}

fn take_column(snap: &Snapshot, name: &str, len: usize) -> Result<Vec<f64>, CheckpointError> {
    let t = snap
        .tensors
        .get(name)
        .ok_or_else(|| SnapshotError::MissingTensor(name.to_string()))?;
    if (t.rows, t.cols) != (len, 1) {
        return Err(SnapshotError::Shape {
            name: name.to_string(),
            found: vec![t.rows, t.cols],
            expected: vec![len, 1],
        }
        .into());
    }
    Ok(t.data.clone())
}

/// Rebuilds the learner state from verified checkpoint bytes for a run configured by `cfg`
/// (whose model config must be the checkpoint's).
pub fn decode(bytes: &[u8], cfg: &TrainConfig) -> Result<GailState, CheckpointError> {
    let snap = Snapshot::from_bytes(bytes)?;
    let extra: Extra = serde_json::from_str(&snap.extra).map_err(|e| {
        CheckpointError::NotCheckpoint(format!("its metadata `extra` does not parse ({e})"))
    })?;
    if extra.kind != CHECKPOINT_KIND {
        return Err(CheckpointError::NotCheckpoint(format!(
            "its kind is `{}`",
            extra.kind
        )));
    }
    if snap.version != extra.version {
        return Err(CheckpointError::NotCheckpoint(format!(
            "snapshot version {} but recorded learner version {}",
            snap.version, extra.version
        )));
    }
    let policy: Policy<f64> = snap.load_policy()?;
    if policy.config() != &cfg.model {
        return Err(CheckpointError::OtherModel(
            "its model config differs from the run's".into(),
        ));
    }
    // The fresh state gives the architectures and the configured hyper-parameters; every
    // learned or stateful value is then overwritten from the checkpoint.
    let mut state = GailState::new(policy, cfg);
    snap.load_module("critic", &mut state.critic)?;
    snap.load_module("value", &mut state.value)?;
    state.critic_opt.sq = take_column(&snap, "opt.critic.sq", state.critic.num_params())?;
    let nv = state.value.num_params();
    state.value_opt.m = take_column(&snap, "opt.value.m", nv)?;
    state.value_opt.v = take_column(&snap, "opt.value.v", nv)?;
    state.value_opt.t = extra.value_adam_t;
    match (&mut state.posterior, extra.posterior_adam_t) {
        (Some((q, opt)), Some(t)) => {
            snap.load_module("posterior", q)?;
            let n = q.num_params();
            opt.m = take_column(&snap, "opt.posterior.m", n)?;
            opt.v = take_column(&snap, "opt.posterior.v", n)?;
            opt.t = t;
        }
        (None, None) => {}
        _ => {
            return Err(CheckpointError::OtherModel(
                "the posterior (InfoGAIL) is present in one of the checkpoint and the run only"
                    .into(),
            ));
        }
    }
    state.rng = Rng::from_state(extra.rng, extra.rng_spare_normal_bits)
        .ok_or_else(|| CheckpointError::NotCheckpoint("its RNG state is all zero".into()))?;
    state.iteration = extra.iteration;
    state.version = extra.version;
    Ok(state)
}

/// Whether two checkpoint files hold bit-identical state: the same metadata (version, config,
/// iteration, optimiser step counts, RNG) and every tensor with the same name, shape and f64
/// bits. (The files' bytes may still differ: safetensors writes its metadata map in hash
/// order.) `Err` says what differs.
pub fn same_state(a: &[u8], b: &[u8]) -> Result<(), String> {
    let (a, b) = (
        Snapshot::from_bytes(a).map_err(|e| format!("first: {e}"))?,
        Snapshot::from_bytes(b).map_err(|e| format!("second: {e}"))?,
    );
    if (&a.kind, a.version, &a.config, &a.extra) != (&b.kind, b.version, &b.config, &b.extra) {
        return Err(format!("metadata differs: {} vs {}", a.extra, b.extra));
    }
    let (na, nb): (Vec<_>, Vec<_>) = (a.tensors.keys().collect(), b.tensors.keys().collect());
    if na != nb {
        return Err(format!("tensor names differ: {na:?} vs {nb:?}"));
    }
    for (name, ta) in &a.tensors {
        let tb = &b.tensors[name];
        if (ta.rows, ta.cols) != (tb.rows, tb.cols) {
            return Err(format!("tensor {name}: shapes differ"));
        }
        if let Some(i) = (0..ta.data.len()).find(|&i| ta.data[i].to_bits() != tb.data[i].to_bits())
        {
            return Err(format!(
                "tensor {name}: element {i} is {} vs {}",
                ta.data[i], tb.data[i]
            ));
        }
    }
    Ok(())
}

fn checkpoint_files(ckpts: &Path) -> Result<Vec<PathBuf>, CheckpointError> {
    let mut files: Vec<PathBuf> = match std::fs::read_dir(ckpts) {
        Ok(rd) => rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().is_some_and(|x| x == "safetensors")
                    && p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("ckpt-"))
            })
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(io(ckpts)(e)),
    };
    files.sort();
    Ok(files)
}

/// Writes the checkpoint of `state` as `ckpt-<iteration>.safetensors` under
/// `run_dir/checkpoints` and keeps the newest `keep` (at least one). Returns the file.
pub fn save(run_dir: &Path, state: &GailState, keep: usize) -> Result<PathBuf, CheckpointError> {
    let bytes = encode(state)?;
    let ckpts = run_dir.join("checkpoints");
    std::fs::create_dir_all(&ckpts).map_err(io(&ckpts))?;
    let path = ckpts.join(format!("ckpt-{:06}.safetensors", state.iteration));
    write_atomic(&path, &bytes).map_err(io(&path))?;
    let mut existing = checkpoint_files(&ckpts)?;
    while existing.len() > keep.max(1) {
        let old = existing.remove(0);
        std::fs::remove_file(&old).map_err(io(&old))?;
    }
    tracing::debug!(
        "wrote checkpoint {} (iteration {}, version {})",
        path.display(),
        state.iteration,
        state.version
    );
    Ok(path)
}

/// The newest checkpoint under `run_dir/checkpoints` that verifies and fits `cfg`, with its
/// file. Every file skipped on the way is logged with what is wrong with it. `Ok(None)` when
/// there is no usable checkpoint.
pub fn latest_valid(
    run_dir: &Path,
    cfg: &TrainConfig,
) -> Result<Option<(PathBuf, GailState)>, CheckpointError> {
    let ckpts = run_dir.join("checkpoints");
    for path in checkpoint_files(&ckpts)?.into_iter().rev() {
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) => {
                tracing::warn!(
                    "skipping checkpoint {}: cannot read it ({e})",
                    path.display()
                );
                continue;
            }
        };
        match decode(&bytes, cfg) {
            Ok(state) => return Ok(Some((path, state))),
            Err(e) => tracing::warn!(
                "skipping checkpoint {} ({} bytes): {e}",
                path.display(),
                bytes.len()
            ),
        }
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use magail_model::config::ModelConfig;

    fn state() -> (GailState, TrainConfig) {
        let cfg = TrainConfig::preset("tiny").expect("tiny");
        let cfg = cfg.for_algo(crate::config::Algo::InfoGail, false, false, false);
        let p = Policy::<f64>::new(&cfg.model);
        let mut s = GailState::new(p, &cfg);
        // Make every part of the state non-trivial.
        s.iteration = 7;
        s.version = 8;
        s.rng.normal();
        s.critic_opt
            .sq
            .iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = i as f64 * 1e-3);
        s.value_opt.t = 11;
        s.value_opt.m.iter_mut().for_each(|v| *v = 0.25);
        if let Some((_, o)) = &mut s.posterior {
            o.t = 3;
            o.v.iter_mut().for_each(|v| *v = 0.5);
        }
        (s, cfg)
    }

    #[test]
    fn round_trip_restores_every_part_of_the_state() {
        let (s, cfg) = state();
        assert!(s.posterior.is_some());
        let bytes = encode(&s).expect("encode");
        let r = decode(&bytes, &cfg).expect("decode");
        assert_eq!(r.iteration, 7);
        assert_eq!(r.version, 8);
        assert_eq!(r.critic_opt, s.critic_opt);
        assert_eq!(r.value_opt, s.value_opt);
        assert_eq!(r.rng.state(), s.rng.state());
        assert_eq!(r.policy.flat_params(), s.policy.flat_params());
        assert_eq!(r.critic.flat_params(), s.critic.flat_params());
        assert_eq!(r.value.flat_params(), s.value.flat_params());
        let ((q1, o1), (q2, o2)) = (
            r.posterior.as_ref().expect("posterior"),
            s.posterior.as_ref().expect("posterior"),
        );
        assert_eq!(o1, o2);
        assert_eq!(q1.flat_params(), q2.flat_params());
        // Encoding the restored state gives the same state.
        same_state(&encode(&r).expect("encode"), &bytes).expect("same state");
    }

    #[test]
    fn another_model_and_plain_snapshots_are_refused() {
        let (s, cfg) = state();
        let bytes = encode(&s).expect("encode");
        let mut other = cfg.clone();
        other.model = ModelConfig {
            seed: cfg.model.seed + 1,
            ..cfg.model.clone()
        };
        let e = decode(&bytes, &other).expect_err("other model");
        assert!(e.to_string().contains("another model"), "{e}");
        let plain = Snapshot::from_policy(&s.policy, 3)
            .to_bytes()
            .expect("bytes");
        let e = decode(&plain, &cfg).expect_err("plain snapshot");
        assert!(e.to_string().contains("not a learner checkpoint"), "{e}");
    }

    #[test]
    fn truncated_and_bit_flipped_checkpoints_are_skipped_for_an_older_valid_one() {
        let dir = tempfile::tempdir().expect("tmp");
        let (mut s, cfg) = state();
        s.iteration = 1;
        s.version = 2;
        save(dir.path(), &s, 3).expect("save 1");
        s.iteration = 2;
        s.version = 3;
        let p2 = save(dir.path(), &s, 3).expect("save 2");
        s.iteration = 3;
        s.version = 4;
        let p3 = save(dir.path(), &s, 3).expect("save 3");
        assert!(
            !dir.path()
                .join("checkpoints/ckpt-000003.safetensors.tmp")
                .exists()
        );
        // Newest: truncated; second newest: one bit flipped in the middle.
        let b3 = std::fs::read(&p3).expect("read");
        std::fs::write(&p3, &b3[..b3.len() / 2]).expect("truncate");
        let mut b2 = std::fs::read(&p2).expect("read");
        let mid = b2.len() / 2;
        b2[mid] ^= 0x10;
        std::fs::write(&p2, &b2).expect("flip");
        let (path, r) = latest_valid(dir.path(), &cfg)
            .expect("scan")
            .expect("one valid checkpoint");
        assert!(
            path.ends_with("ckpt-000001.safetensors"),
            "{}",
            path.display()
        );
        assert_eq!((r.iteration, r.version), (1, 2));
        // Each fault alone is reported by decode.
        assert!(decode(&b3[..b3.len() / 2], &cfg).is_err());
        let e = decode(&b2, &cfg).expect_err("flipped");
        assert!(
            e.to_string().contains("checksum") || e.to_string().contains("corrupt"),
            "{e}"
        );
        // Keeping: a fourth save leaves three files.
        s.iteration = 4;
        save(dir.path(), &s, 3).expect("save 4");
        assert_eq!(
            checkpoint_files(&dir.path().join("checkpoints"))
                .expect("ls")
                .len(),
            3
        );
        // No checkpoints at all: None.
        let empty = tempfile::tempdir().expect("tmp");
        assert!(latest_valid(empty.path(), &cfg).expect("scan").is_none());
    }
}
