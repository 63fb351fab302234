//! `magail._magail`: the Rust half of the Python package (issue #21).
//!
//! Thin on purpose: the simulator, the demo format and the evaluation protocol are
//! `magail-sim`'s, called as they are; this crate only moves flat little-endian `f32` buffers
//! across the boundary (`bytes` in, `bytearray` out, so numpy wraps them without a numpy
//! dependency here) and turns every `SimError` into a Python exception. The Gymnasium classes
//! are Python (`python/magail/env.py`) over [`Sim`] and [`VecSim`].
//!
//! Nothing from Python panics: every length is checked before a buffer is sized from it, and
//! actions are validated by `Action::new` / `Action::clamped` (NaN is always an error).

use magail_sim::demo::{DemoSet, eval_seeds, expert_frames};
use magail_sim::env::{FrameInfo, N_INFO};
use magail_sim::metrics::score as score_frames;
use magail_sim::{Action, Env, Expert, N_FEATURES, SimConfig, SimError, Tracks};
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyByteArray, PyDict};
use std::fmt::Display;
use std::path::PathBuf;
use std::sync::Arc;

fn value_error(e: impl Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// Stepping a finished episode is a call-order mistake, not bad data.
fn sim_error(e: SimError) -> PyErr {
    match e {
        SimError::EpisodeOver { .. } => PyRuntimeError::new_err(e.to_string()),
        _ => value_error(e),
    }
}

fn parse_config(json: &str) -> PyResult<SimConfig> {
    let cfg: SimConfig = serde_json::from_str(json)
        .map_err(|e| value_error(format!("invalid simulator config: {e}")))?;
    cfg.validate().map_err(sim_error)?;
    Ok(cfg)
}

/// `f32`s from little-endian bytes; `what` names the argument in the error.
fn floats(bytes: &[u8], what: &str) -> PyResult<Vec<f32>> {
    if !bytes.len().is_multiple_of(4) {
        return Err(value_error(format!(
            "{what}: {} bytes is not a whole number of float32 values",
            bytes.len()
        )));
    }
    Ok(bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}

fn f32_bytearray<'py>(py: Python<'py>, v: &[f32]) -> PyResult<Bound<'py, PyByteArray>> {
    PyByteArray::new_with(py, v.len() * 4, |out| {
        for (o, x) in out.chunks_exact_mut(4).zip(v) {
            o.copy_from_slice(&x.to_le_bytes());
        }
        Ok(())
    })
}

fn f64_bytearray<'py>(py: Python<'py>, v: &[f64]) -> PyResult<Bound<'py, PyByteArray>> {
    PyByteArray::new_with(py, v.len() * 8, |out| {
        for (o, x) in out.chunks_exact_mut(8).zip(v) {
            o.copy_from_slice(&x.to_le_bytes());
        }
        Ok(())
    })
}

/// Frame records (`N_INFO` floats each) cut into episodes of `lengths` frames.
fn episodes_of(bytes: &[u8], lengths: &[usize], what: &str) -> PyResult<Vec<Vec<FrameInfo>>> {
    let v = floats(bytes, what)?;
    let total = lengths
        .iter()
        .try_fold(0usize, |a, &n| a.checked_add(n))
        .and_then(|n| n.checked_mul(N_INFO));
    if total != Some(v.len()) {
        return Err(value_error(format!(
            "{what}: {} values do not make episodes of {lengths:?} frames × {N_INFO} info fields",
            v.len()
        )));
    }
    let mut out = Vec::with_capacity(lengths.len());
    let mut rows = v.chunks_exact(N_INFO).map(|r| {
        let mut a = [0f32; N_INFO];
        a.copy_from_slice(r);
        FrameInfo::from_array(&a)
    });
    for &n in lengths {
        out.push(rows.by_ref().take(n).collect());
    }
    Ok(out)
}

fn flatten_info(episodes: &[Vec<FrameInfo>]) -> (Vec<f32>, Vec<usize>) {
    let lengths = episodes.iter().map(Vec::len).collect();
    let flat = episodes
        .iter()
        .flatten()
        .flat_map(|f| f.to_array())
        .collect();
    (flat, lengths)
}

/// One world and its observation kind.
#[derive(Debug)]
struct World {
    env: Env,
    camera: bool,
    features: [f32; N_FEATURES],
}

/// What one frame led to.
#[derive(Clone, Copy, Debug)]
struct Stepped {
    info: FrameInfo,
    reward: f64,
    terminated: bool,
    truncated: bool,
}

impl World {
    fn new(cfg: SimConfig, track: Arc<Tracks>, camera: bool, seed: u64) -> Result<World, SimError> {
        Ok(World {
            env: Env::with_tracks(cfg, track, seed)?,
            camera,
            features: [0.0; N_FEATURES],
        })
    }

    fn obs_len(&self) -> usize {
        if self.camera {
            self.env.camera_len()
        } else {
            N_FEATURES
        }
    }

    fn observe(&mut self, out: &mut [f32]) -> Result<(), SimError> {
        if self.camera {
            self.env.render_camera(out)
        } else {
            self.env.features(&mut self.features);
            out.copy_from_slice(&self.features);
            Ok(())
        }
    }

    /// The reward is the progress along the track in this frame (m): the simulator has no task
    /// reward of its own (imitation learns one), and progress is the one every style shares.
    fn step(&mut self, action: Action) -> Result<Stepped, SimError> {
        let before = self.env.info().distance;
        let info = *self.env.step(action)?;
        let done = self.env.done();
        // As the actors decide (`actor::client`): an episode cut before its frame limit was
        // ended by the simulator (the car was lost), otherwise it ran out of time.
        let short = self.env.frame() < self.env.config().episode_frames;
        Ok(Stepped {
            info,
            reward: f64::from(info.distance) - f64::from(before),
            terminated: done && short,
            truncated: done && !short,
        })
    }
}

fn parse_action(a: &[f32], clip: bool) -> Result<Action, SimError> {
    if clip {
        Action::clamped(a)
    } else {
        Action::from_slice(a)
    }
}

/// One simulated world (`magail.DrivingEnv` wraps it).
#[pyclass(module = "magail._magail")]
#[derive(Debug)]
struct Sim {
    world: World,
    obs: Vec<f32>,
}

#[pymethods]
impl Sim {
    #[new]
    fn new(config_json: &str, camera: bool, seed: u64) -> PyResult<Sim> {
        let cfg = parse_config(config_json)?;
        let track = Arc::new(cfg.build_tracks().map_err(sim_error)?);
        let world = World::new(cfg, track, camera, seed).map_err(sim_error)?;
        let obs = vec![0.0; world.obs_len()];
        Ok(Sim { world, obs })
    }

    /// Values in one observation.
    #[getter]
    fn obs_len(&self) -> usize {
        self.world.obs_len()
    }

    /// Starts episode `seed`; returns its first observation.
    fn reset<'py>(&mut self, py: Python<'py>, seed: u64) -> PyResult<Bound<'py, PyByteArray>> {
        self.world.env.reset(seed);
        self.world.observe(&mut self.obs).map_err(sim_error)?;
        f32_bytearray(py, &self.obs)
    }

    /// The record of the state after the last reset or step.
    fn info<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyByteArray>> {
        f32_bytearray(py, &self.world.env.info().to_array())
    }

    /// One frame: `(obs, info, reward, terminated, truncated)`.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        action: &[u8],
        clip: bool,
    ) -> PyResult<(
        Bound<'py, PyByteArray>,
        Bound<'py, PyByteArray>,
        f64,
        bool,
        bool,
    )> {
        let a = parse_action(&floats(action, "action")?, clip).map_err(sim_error)?;
        let s = self.world.step(a).map_err(sim_error)?;
        self.world.observe(&mut self.obs).map_err(sim_error)?;
        Ok((
            f32_bytearray(py, &self.obs)?,
            f32_bytearray(py, &s.info.to_array())?,
            s.reward,
            s.terminated,
            s.truncated,
        ))
    }

    #[getter]
    fn frame(&self) -> usize {
        self.world.env.frame()
    }

    #[getter]
    fn seed(&self) -> u64 {
        self.world.env.seed()
    }

    /// Layout of the current episode's track (one of a training mix's, by the seed).
    #[getter]
    fn layout(&self) -> String {
        self.world.env.track().name.clone()
    }
}

/// Seed of episode `k >= 1` of world `i` after a reset that gave it seed `base` (episode 0);
/// top bit clear, like every training seed, so never an evaluation seed.
fn next_seed(base: u64, world: usize, k: u64) -> u64 {
    let mut z = base ^ (world as u64).rotate_left(32) ^ k.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    (z ^ (z >> 31)) & !(1 << 63)
}

/// Per-world outputs of one lockstep step, written by whichever thread stepped the world.
#[derive(Debug, Default)]
struct Slot {
    stepped: Option<Stepped>,
    seed: u64,
}

/// N worlds stepped in lockstep, with the GIL released while they run (`magail.VecDrivingEnv`
/// wraps it). A finished world is reset at once with its next seed (Gymnasium's same-step
/// autoreset); its last observation is returned apart.
#[pyclass(module = "magail._magail")]
#[derive(Debug)]
struct VecSim {
    worlds: Vec<World>,
    pool: Option<rayon::ThreadPool>,
    obs_len: usize,
    obs: Vec<f32>,
    /// Last observation of each world whose episode ended in the latest step.
    final_obs: Vec<f32>,
    slots: Vec<Slot>,
    /// Per world, the seed its later episode seeds are derived from.
    bases: Vec<u64>,
    episodes: Vec<u64>,
    actions: Vec<Action>,
}

/// Steps one world and writes its outputs; resets it with its next seed when it is done.
fn step_world(
    w: &mut World,
    action: Action,
    obs: &mut [f32],
    final_obs: &mut [f32],
    slot: &mut Slot,
    next: u64,
) -> Result<(), SimError> {
    let s = w.step(action)?;
    w.observe(obs)?;
    slot.stepped = Some(s);
    slot.seed = w.env.seed();
    if s.terminated || s.truncated {
        final_obs.copy_from_slice(obs);
        w.env.reset(next);
        w.observe(obs)?;
    }
    Ok(())
}

#[pymethods]
impl VecSim {
    #[new]
    fn new(config_json: &str, camera: bool, num_envs: usize, threads: usize) -> PyResult<VecSim> {
        if num_envs == 0 || num_envs > 65_536 {
            return Err(value_error(format!(
                "num_envs must be within 1..=65536 (got {num_envs})"
            )));
        }
        if threads == 0 || threads > 256 {
            return Err(value_error(format!(
                "threads must be within 1..=256 (got {threads})"
            )));
        }
        let cfg = parse_config(config_json)?;
        let track = Arc::new(cfg.build_tracks().map_err(sim_error)?);
        let worlds = (0..num_envs)
            .map(|i| World::new(cfg.clone(), Arc::clone(&track), camera, i as u64))
            .collect::<Result<Vec<_>, _>>()
            .map_err(sim_error)?;
        let obs_len = worlds.first().map_or(N_FEATURES, World::obs_len);
        // One thread steps inline: no pool, nothing spinning beside the caller.
        let pool = match threads {
            1 => None,
            n => Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .thread_name(|i| format!("magail-vec-{i}"))
                    .build()
                    .map_err(|e| PyOSError::new_err(format!("cannot start threads: {e}")))?,
            ),
        };
        Ok(VecSim {
            obs: vec![0.0; num_envs * obs_len],
            final_obs: vec![0.0; num_envs * obs_len],
            slots: (0..num_envs).map(|_| Slot::default()).collect(),
            episodes: vec![0; num_envs],
            actions: Vec::with_capacity(num_envs),
            worlds,
            bases: (0..num_envs as u64).collect(),
            pool,
            obs_len,
        })
    }

    #[getter]
    fn obs_len(&self) -> usize {
        self.obs_len
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.worlds.len()
    }

    /// Resets world `i` with `seeds[i]`; returns every first observation.
    fn reset<'py>(
        &mut self,
        py: Python<'py>,
        seeds: Vec<u64>,
    ) -> PyResult<Bound<'py, PyByteArray>> {
        if seeds.len() != self.worlds.len() {
            return Err(value_error(format!(
                "{} seeds for {} worlds",
                seeds.len(),
                self.worlds.len()
            )));
        }
        self.bases.copy_from_slice(&seeds);
        self.episodes.fill(0);
        for ((w, obs), &seed) in self
            .worlds
            .iter_mut()
            .zip(self.obs.chunks_exact_mut(self.obs_len))
            .zip(&seeds)
        {
            w.env.reset(seed);
            w.observe(obs).map_err(sim_error)?;
        }
        f32_bytearray(py, &self.obs)
    }

    /// Episode seed each world is running now.
    fn seeds(&self) -> Vec<u64> {
        self.worlds.iter().map(|w| w.env.seed()).collect()
    }

    /// One frame in every world: `(obs, info, rewards, terminated, truncated, seeds,
    /// final_obs)` — `info` holds the record of the frame just simulated (for a world that
    /// finished: its last frame), `seeds` the episode each frame belongs to, and `final_obs`
    /// the last observations of the worlds that finished, in world order.
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: &[u8],
        clip: bool,
    ) -> PyResult<(
        Bound<'py, PyByteArray>,
        Bound<'py, PyByteArray>,
        Bound<'py, PyByteArray>,
        Vec<bool>,
        Vec<bool>,
        Vec<u64>,
        Bound<'py, PyByteArray>,
    )> {
        let n = self.worlds.len();
        let a = floats(actions, "actions")?;
        if a.len() != 3 * n {
            return Err(value_error(format!(
                "actions: {} values, expected {n} worlds × 3 (steer, accel, brake)",
                a.len()
            )));
        }
        // Every action is validated before any world moves, so an error leaves all of them
        // where they were.
        self.actions.clear();
        for (i, row) in a.chunks_exact(3).enumerate() {
            let act =
                parse_action(row, clip).map_err(|e| value_error(format!("world {i}: {e}")))?;
            self.actions.push(act);
        }
        if let Some(i) = self.worlds.iter().position(|w| w.env.done()) {
            return Err(PyRuntimeError::new_err(format!(
                "world {i}: the episode is over; call reset"
            )));
        }
        let len = self.obs_len;
        let (worlds, actions, obs, final_obs, slots, episodes, pool) = (
            &mut self.worlds,
            &self.actions,
            &mut self.obs,
            &mut self.final_obs,
            &mut self.slots,
            &self.episodes,
            &self.pool,
        );
        let bases = &self.bases;
        let run = move || -> Result<(), SimError> {
            match pool {
                None => worlds
                    .iter_mut()
                    .zip(actions)
                    .zip(obs.chunks_exact_mut(len))
                    .zip(final_obs.chunks_exact_mut(len))
                    .zip(slots.iter_mut())
                    .enumerate()
                    .try_for_each(|(i, ((((w, a), o), f), s))| {
                        step_world(w, *a, o, f, s, next_seed(bases[i], i, episodes[i] + 1))
                    }),
                Some(pool) => {
                    use rayon::prelude::*;
                    pool.install(|| {
                        worlds
                            .par_iter_mut()
                            .zip(actions.par_iter())
                            .zip(obs.par_chunks_exact_mut(len))
                            .zip(final_obs.par_chunks_exact_mut(len))
                            .zip(slots.par_iter_mut())
                            .enumerate()
                            .try_for_each(|(i, ((((w, a), o), f), s))| {
                                step_world(w, *a, o, f, s, next_seed(bases[i], i, episodes[i] + 1))
                            })
                    })
                }
            }
        };
        py.detach(run).map_err(sim_error)?;

        let mut info = Vec::with_capacity(n * N_INFO);
        let mut rewards = Vec::with_capacity(n);
        let (mut term, mut trunc, mut seeds) = (vec![false; n], vec![false; n], vec![0u64; n]);
        let mut finals = Vec::new();
        for (i, slot) in self.slots.iter().enumerate() {
            let Some(s) = slot.stepped else {
                return Err(PyRuntimeError::new_err(format!(
                    "world {i} was not stepped"
                )));
            };
            info.extend_from_slice(&s.info.to_array());
            rewards.push(s.reward);
            term[i] = s.terminated;
            trunc[i] = s.truncated;
            seeds[i] = slot.seed;
            if s.terminated || s.truncated {
                self.episodes[i] += 1;
                finals.extend_from_slice(&self.final_obs[i * self.obs_len..(i + 1) * self.obs_len]);
            }
        }
        Ok((
            f32_bytearray(py, &self.obs)?,
            f32_bytearray(py, &info)?,
            f64_bytearray(py, &rewards)?,
            term,
            trunc,
            seeds,
            f32_bytearray(py, &finals)?,
        ))
    }
}

/// A reference rollout written against `magail_sim::Env` alone, for the tests: seed, then the
/// given actions (validated, never clamped); returns every observation (one more than there
/// are actions) and every frame record. Shares no code with [`Sim`] or [`VecSim`].
#[pyfunction]
fn reference_rollout<'py>(
    py: Python<'py>,
    config_json: &str,
    camera: bool,
    seed: u64,
    actions: &[u8],
) -> PyResult<(Bound<'py, PyByteArray>, Bound<'py, PyByteArray>)> {
    let cfg = parse_config(config_json)?;
    let a = floats(actions, "actions")?;
    if !a.len().is_multiple_of(3) {
        return Err(value_error(
            "actions: not a whole number of 3-value actions",
        ));
    }
    let mut env = Env::new(cfg, seed).map_err(sim_error)?;
    let mut obs = Vec::new();
    let mut info = Vec::new();
    let mut cam = vec![0f32; env.camera_len()];
    let mut f = [0f32; N_FEATURES];
    let mut observe = |env: &mut Env, obs: &mut Vec<f32>| -> PyResult<()> {
        if camera {
            env.render_camera(&mut cam).map_err(sim_error)?;
            obs.extend_from_slice(&cam);
        } else {
            env.features(&mut f);
            obs.extend_from_slice(&f);
        }
        Ok(())
    };
    observe(&mut env, &mut obs)?;
    for row in a.chunks_exact(3) {
        let action = Action::new(row[0], row[1], row[2]).map_err(sim_error)?;
        info.extend_from_slice(&env.step(action).map_err(sim_error)?.to_array());
        observe(&mut env, &mut obs)?;
    }
    Ok((f32_bytearray(py, &obs)?, f32_bytearray(py, &info)?))
}

/// Reads a demo file: a dict of `meta` (JSON text), `styles`, `seeds`, `lengths` and the flat
/// `obs` (features), `actions` and `info` buffers, frame-major.
#[pyfunction]
fn load_demos<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyDict>> {
    let set = py.detach(|| DemoSet::load(&path)).map_err(demo_error)?;
    let d = PyDict::new(py);
    d.set_item(
        "meta",
        serde_json::to_string(&set.meta).map_err(value_error)?,
    )?;
    let eps = &set.episodes;
    d.set_item(
        "styles",
        eps.iter().map(|e| e.style.name()).collect::<Vec<_>>(),
    )?;
    d.set_item("seeds", eps.iter().map(|e| e.seed).collect::<Vec<_>>())?;
    d.set_item(
        "lengths",
        eps.iter().map(|e| e.frames()).collect::<Vec<_>>(),
    )?;
    let obs: Vec<f32> = eps.iter().flat_map(|e| e.obs.iter().copied()).collect();
    let actions: Vec<f32> = eps.iter().flat_map(|e| e.actions.iter().copied()).collect();
    let info: Vec<f32> = eps
        .iter()
        .flat_map(|e| e.info.iter().flat_map(|f| f.to_array()))
        .collect();
    d.set_item("obs", f32_bytearray(py, &obs)?)?;
    d.set_item("actions", f32_bytearray(py, &actions)?)?;
    d.set_item("info", f32_bytearray(py, &info)?)?;
    Ok(d)
}

fn demo_error(e: magail_sim::demo::DemoError) -> PyErr {
    match e {
        magail_sim::demo::DemoError::Io { .. } => PyOSError::new_err(e.to_string()),
        _ => value_error(e),
    }
}

/// Every observation of every demo episode, including the one after its last action (which the
/// file does not store), by replaying the scripted expert: `frames + 1` rows per episode,
/// features or camera. Each replayed features vector must equal the recorded one bit for bit.
#[pyfunction]
fn demo_observations<'py>(
    py: Python<'py>,
    path: PathBuf,
    camera: bool,
) -> PyResult<Bound<'py, PyByteArray>> {
    let out = py.detach(|| -> Result<Vec<f32>, PyErr> {
        let set = DemoSet::load(&path).map_err(demo_error)?;
        let cfg = set.meta.sim.clone();
        let track = Arc::new(cfg.build_tracks().map_err(sim_error)?);
        let mut out = Vec::new();
        let mut world = World::new(cfg, track, camera, 0).map_err(sim_error)?;
        let mut row = vec![0f32; world.obs_len()];
        for ep in &set.episodes {
            world.env.reset(ep.seed);
            let mut expert = Expert::new(ep.style, &world.env, ep.seed);
            for t in 0..=ep.frames() {
                // `observe` leaves the features in `world.features` unless it renders.
                world.observe(&mut row).map_err(sim_error)?;
                if camera {
                    world.env.features(&mut world.features);
                }
                if let Some(rec) = ep.obs.get(t * N_FEATURES..(t + 1) * N_FEATURES)
                    && rec
                        .iter()
                        .zip(&world.features)
                        .any(|(a, b)| a.to_bits() != b.to_bits())
                {
                    return Err(value_error(format!(
                        "{}: replaying demo seed {} diverges from the recording at frame {t} \
                         (demos from another simulator build?)",
                        path.display(),
                        ep.seed
                    )));
                }
                out.extend_from_slice(&row);
                if t < ep.frames() {
                    let a = expert.act(&world.env);
                    world.env.step(a).map_err(sim_error)?;
                }
            }
        }
        Ok(out)
    })?;
    f32_bytearray(py, &out)
}

/// The §7 scores of `frames` (flat info records, episodes of `lengths` frames) against the
/// `reference` episodes: `(kl, emergent)` dicts, by `magail_sim::metrics::score`, the code
/// `magail eval` runs.
#[pyfunction]
fn score<'py>(
    py: Python<'py>,
    frames: &[u8],
    lengths: Vec<usize>,
    reference: &[u8],
    reference_lengths: Vec<usize>,
) -> PyResult<(Bound<'py, PyDict>, Bound<'py, PyDict>)> {
    let model = episodes_of(frames, &lengths, "frames")?;
    let expert = episodes_of(reference, &reference_lengths, "reference")?;
    if model.is_empty() || expert.is_empty() {
        return Err(value_error(
            "metrics need at least one episode of frames and one reference episode",
        ));
    }
    let s = py.detach(|| score_frames(&model, &expert));
    let kl = PyDict::new(py);
    for (k, v) in &s.kl {
        kl.set_item(k, *v)?;
    }
    let e = s.emergent;
    let emergent = PyDict::new(py);
    for (k, v) in [
        ("lane_changes", e.lane_changes),
        ("offroad_frames", e.offroad_frames),
        ("collisions", e.collisions),
        ("hard_brakes", e.hard_brakes),
        ("distance_km", e.distance_km),
    ] {
        emergent.set_item(k, v)?;
    }
    Ok((kl, emergent))
}

/// The experts' reference episodes on `seeds` (all three styles per seed, seed-major):
/// `(info, lengths)`.
#[pyfunction]
#[pyo3(name = "expert_frames")]
fn py_expert_frames<'py>(
    py: Python<'py>,
    config_json: &str,
    seeds: Vec<u64>,
) -> PyResult<(Bound<'py, PyByteArray>, Vec<usize>)> {
    let cfg = parse_config(config_json)?;
    let eps = py.detach(|| -> Result<_, SimError> {
        let track = Arc::new(cfg.build_tracks()?);
        expert_frames(&cfg, &track, &seeds)
    });
    let (flat, lengths) = flatten_info(&eps.map_err(sim_error)?);
    Ok((f32_bytearray(py, &flat)?, lengths))
}

/// The held-out evaluation seeds (top bit set: never a demo or training seed).
#[pyfunction]
#[pyo3(name = "eval_seeds")]
fn py_eval_seeds(base: u64, n: usize) -> PyResult<Vec<u64>> {
    if n > 1_000_000 {
        return Err(value_error(format!("n must be at most 1000000 (got {n})")));
    }
    Ok(eval_seeds(base, n))
}

/// The simulator's default config as JSON (the base the Python keyword arguments override).
#[pyfunction]
fn default_config() -> PyResult<String> {
    serde_json::to_string(&SimConfig::default()).map_err(value_error)
}

#[pymodule]
fn _magail(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Sim>()?;
    m.add_class::<VecSim>()?;
    m.add_function(wrap_pyfunction!(reference_rollout, m)?)?;
    m.add_function(wrap_pyfunction!(load_demos, m)?)?;
    m.add_function(wrap_pyfunction!(demo_observations, m)?)?;
    m.add_function(wrap_pyfunction!(score, m)?)?;
    m.add_function(wrap_pyfunction!(py_expert_frames, m)?)?;
    m.add_function(wrap_pyfunction!(py_eval_seeds, m)?)?;
    m.add_function(wrap_pyfunction!(default_config, m)?)?;
    m.add("FEATURE_NAMES", magail_sim::FEATURE_NAMES.clone())?;
    m.add("INFO_NAMES", FrameInfo::NAMES.to_vec())?;
    m.add("ACTION_NAMES", magail_sim::env::ACTION_NAMES.to_vec())?;
    m.add("N_FEATURES", N_FEATURES)?;
    m.add("N_INFO", N_INFO)?;
    m.add("VERSION", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
