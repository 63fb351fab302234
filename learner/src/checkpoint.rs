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
//! opt.bc.m / opt.bc.v                    Adam moments of GAIL's BC steps (`bc_adam = "carried"`)
//! extra (JSON)                           iteration, version, Adam step counts, the learner
//!                                        RNG's four xoshiro words and its cached normal
//! selected.*  (with `[selection]`)       the policy selection chose so far (its policy.*,
//!                                        norm.*, global_memory); extra lists every candidate
//! ```
//!
//! Optimiser hyper-parameters (learning rates, decays) come from the run's config, as in a
//! fresh run. Files are `RUN_DIR/checkpoints/ckpt-NNNNNN.safetensors` (NNNNNN = completed
//! iterations), written atomically: temporary file, fsync, rename, fsync of the directory.
//! The learner service adds its cumulative counters to `extra` ([`ServiceCounters`]).
//!
//! No checkpoint file is ever deleted unless it verifies. [`latest_valid`] walks them newest
//! first; one that is truncated or corrupt is moved into `checkpoints/corrupt/`, one written
//! for another model into `checkpoints/superseded/`, each with a warning naming the file and
//! the fault. So after it, `checkpoints/` holds only the chosen checkpoint and older valid
//! ones: the run's lineage. [`save`] keeps that true: a file numbered above the one written
//! belongs to a run this one does not continue (a fresh start over an old run directory) and
//! is moved into `superseded/`; pruning to the newest `keep` removes only older files that
//! verify (one that does not goes to `corrupt/`).

use crate::config::TrainConfig;
use crate::gail::GailState;
use crate::selection::{Chosen, Selection, ValidationScore};
use magail_model::Rng;
use magail_model::nets::Policy;
use magail_model::optim::Adam;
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

/// The learner service's cumulative counters (Status, `/metrics`), carried in its checkpoints
/// so that `--resume` continues them instead of starting again at zero.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct ServiceCounters {
    pub accepted: u64,
    pub stale: u64,
    pub rejected: u64,
    pub frames_accepted: u64,
    pub snapshots_published: u64,
    pub snapshot_bytes_sent: u64,
    pub streams_broken: u64,
    /// Rejections (stale included) by `magail.v1.RejectReason` number.
    pub rejected_by_reason: std::collections::BTreeMap<i32, u64>,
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
    /// The BC steps' Adam step count; absent unless `gail.bc_adam = "carried"` (so other
    /// checkpoints are unchanged).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    bc_adam_t: Option<u64>,
    /// Absent in `magail train`'s checkpoints (and in those of older builds).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    service: Option<ServiceCounters>,
    /// Absent without `[selection]` (so such checkpoints are unchanged).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    selection: Option<SelectionRecord>,
}

/// Model selection's progress: every candidate scored, and which one is chosen (its policy is
/// stored under `selected.`).
#[derive(Debug, Serialize, Deserialize)]
struct SelectionRecord {
    candidates: Vec<ValidationScore>,
    chosen: Option<ValidationScore>,
}

/// Prefix of the chosen policy's tensors.
const SELECTED: &str = "selected.";

fn column(v: &[f64]) -> Tensor {
    Tensor::from_matrix(&DMatrix::from_column_slice(v.len(), 1, v))
}

/// Encodes the whole learner state as checkpoint bytes.
pub fn encode(state: &GailState) -> Result<Vec<u8>, CheckpointError> {
    encode_with(state, None)
}

/// Encodes the whole learner state, and the service's counters when given.
pub fn encode_with(
    state: &GailState,
    counters: Option<&ServiceCounters>,
) -> Result<Vec<u8>, CheckpointError> {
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
    if let Some(opt) = &state.bc_opt {
        snap.tensors.insert("opt.bc.m".into(), column(&opt.m));
        snap.tensors.insert("opt.bc.v".into(), column(&opt.v));
    }
    if let Some(chosen) = &state.selection.chosen {
        let selected = Snapshot::from_policy(&chosen.policy, chosen.score.version);
        for (name, t) in selected.tensors {
            snap.tensors.insert(format!("{SELECTED}{name}"), t);
        }
    }
    let selection = (!state.selection.candidates.is_empty()).then(|| SelectionRecord {
        candidates: state.selection.candidates.clone(),
        chosen: state.selection.chosen.as_ref().map(|c| c.score),
    });
    let (rng, spare) = state.rng.state();
    let extra = Extra {
        kind: CHECKPOINT_KIND.into(),
        iteration: state.iteration,
        version: state.version,
        value_adam_t: state.value_opt.t,
        posterior_adam_t: state.posterior.as_ref().map(|(_, o)| o.t),
        bc_adam_t: state.bc_opt.as_ref().map(|o| o.t),
        rng,
        rng_spare_normal_bits: spare,
        service: counters.cloned(),
        selection,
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

/// Restores an Adam's moments (`opt.NAME.m`, `opt.NAME.v`, `len` entries each) and step count.
fn load_adam(
    snap: &Snapshot,
    opt: &mut Adam,
    name: &str,
    len: usize,
    steps: u64,
) -> Result<(), CheckpointError> {
    opt.m = take_column(snap, &format!("opt.{name}.m"), len)?;
    opt.v = take_column(snap, &format!("opt.{name}.v"), len)?;
    opt.t = steps;
    Ok(())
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
    load_adam(&snap, &mut state.value_opt, "value", nv, extra.value_adam_t)?;
    match (&mut state.posterior, extra.posterior_adam_t) {
        (Some((q, opt)), Some(t)) => {
            snap.load_module("posterior", q)?;
            load_adam(&snap, opt, "posterior", q.num_params(), t)?;
        }
        (None, None) => {}
        _ => {
            return Err(CheckpointError::OtherModel(
                "the posterior (InfoGAIL) is present in one of the checkpoint and the run only"
                    .into(),
            ));
        }
    }
    match (&mut state.bc_opt, extra.bc_adam_t) {
        (Some(opt), Some(t)) => {
            let n = opt.m.len();
            load_adam(&snap, opt, "bc", n, t)?;
        }
        (None, None) => {}
        _ => {
            return Err(CheckpointError::OtherModel(
                "GAIL's BC steps carry their Adam (`gail.bc_adam = \"carried\"`) in one of the \
                 checkpoint and the run only"
                    .into(),
            ));
        }
    }
    state.rng = Rng::from_state(extra.rng, extra.rng_spare_normal_bits)
        .ok_or_else(|| CheckpointError::NotCheckpoint("its RNG state is all zero".into()))?;
    state.iteration = extra.iteration;
    state.version = extra.version;
    if let Some(record) = extra.selection {
        state.selection = decode_selection(&snap, record, cfg)?;
    }
    Ok(state)
}

/// The selection part of a checkpoint: its candidates and the chosen policy (`selected.*`).
fn decode_selection(
    snap: &Snapshot,
    record: SelectionRecord,
    cfg: &TrainConfig,
) -> Result<Selection, CheckpointError> {
    let chosen = match record.chosen {
        None => None,
        Some(score) => {
            if !record.candidates.contains(&score) {
                return Err(CheckpointError::NotCheckpoint(
                    "its chosen policy is not one of its selection candidates".into(),
                ));
            }
            let selected = Snapshot {
                kind: snap.kind.clone(),
                version: score.version,
                config: snap.config.clone(),
                extra: String::new(),
                tensors: snap
                    .tensors
                    .iter()
                    .filter_map(|(n, t)| Some((n.strip_prefix(SELECTED)?.to_string(), t.clone())))
                    .collect(),
            };
            let policy: Policy<f64> = selected.load_policy()?;
            if policy.config() != &cfg.model {
                return Err(CheckpointError::OtherModel(
                    "its selected policy's model config differs from the run's".into(),
                ));
            }
            Some(Chosen { score, policy })
        }
    };
    Ok(Selection {
        candidates: record.candidates,
        chosen,
    })
}

/// Whether two checkpoint files hold bit-identical state: the same metadata (version, config,
/// iteration, optimiser step counts, RNG) and every tensor with the same name, shape and f64
/// bits. (Since snapshots write their metadata in sorted order, equal state also means equal
/// bytes; this says *what* differs when they are not.) `Err` says what differs.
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

/// Where unreadable, truncated or corrupt checkpoint files are moved (never deleted).
pub const CORRUPT_DIR: &str = "corrupt";
/// Where valid checkpoints that are not this run's are moved: another model's, or those of an
/// earlier run that a fresh start does not continue.
pub const SUPERSEDED_DIR: &str = "superseded";

/// The file of the checkpoint after `iteration` iterations.
pub fn checkpoint_path(run_dir: &Path, iteration: usize) -> PathBuf {
    run_dir
        .join("checkpoints")
        .join(format!("ckpt-{iteration:06}.safetensors"))
}

/// The iteration in a name `ckpt-NNNNNN.safetensors`.
fn iteration_of(path: &Path) -> Option<usize> {
    let name = path.file_name()?.to_str()?;
    let digits = name.strip_prefix("ckpt-")?.strip_suffix(".safetensors")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}

/// `(iteration, file)` of every checkpoint in `ckpts` (not its subdirectories), oldest first.
fn checkpoint_files(ckpts: &Path) -> Result<Vec<(usize, PathBuf)>, CheckpointError> {
    let mut files: Vec<(usize, PathBuf)> = match std::fs::read_dir(ckpts) {
        Ok(rd) => rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file())
            .filter_map(|p| iteration_of(&p).map(|i| (i, p)))
            .collect(),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(io(ckpts)(e)),
    };
    files.sort();
    Ok(files)
}

/// Moves `path` into `dir` (created if needed) under its own name, or `NAME.1`, `NAME.2`, …
/// when that is taken, and makes the rename durable. Returns the new path.
pub fn move_aside(path: &Path, dir: &Path) -> std::io::Result<PathBuf> {
    std::fs::create_dir_all(dir)?;
    let name = path.file_name().unwrap_or_default().to_os_string();
    let mut target = dir.join(&name);
    let mut k = 1u32;
    while target.exists() {
        let mut n = name.clone();
        n.push(format!(".{k}"));
        target = dir.join(n);
        k += 1;
    }
    std::fs::rename(path, &target)?;
    #[cfg(unix)]
    for d in [dir, path.parent().unwrap_or(Path::new("."))] {
        let d = if d.as_os_str().is_empty() {
            Path::new(".")
        } else {
            d
        };
        std::fs::File::open(d)?.sync_all()?;
    }
    Ok(target)
}

/// Moves a checkpoint file this run cannot use out of the way, saying where and why.
fn set_aside(path: &Path, sub: &str, why: &str) -> Result<(), CheckpointError> {
    let dir = path.parent().unwrap_or(Path::new(".")).join(sub);
    let to = move_aside(path, &dir).map_err(io(path))?;
    tracing::warn!(
        "set checkpoint {} aside as {}: {why}",
        path.display(),
        to.display()
    );
    Ok(())
}

/// Whether `path` holds an intact learner checkpoint (checksum, format, kind); the model is
/// not checked.
fn verifies(path: &Path) -> Result<(), String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read it: {e}"))?;
    let snap = Snapshot::from_bytes(&bytes).map_err(|e| e.to_string())?;
    let extra: Extra = serde_json::from_str(&snap.extra)
        .map_err(|e| format!("not a learner checkpoint: its `extra` does not parse ({e})"))?;
    if extra.kind != CHECKPOINT_KIND {
        return Err(format!(
            "not a learner checkpoint: its kind is `{}`",
            extra.kind
        ));
    }
    Ok(())
}

/// Writes the checkpoint of `state` as `ckpt-<iteration>.safetensors` under
/// `run_dir/checkpoints` and keeps the newest `keep` (at least one). Returns the file.
pub fn save(run_dir: &Path, state: &GailState, keep: usize) -> Result<PathBuf, CheckpointError> {
    save_with(run_dir, state, keep, None)
}

/// [`save`], carrying the service's counters.
pub fn save_with(
    run_dir: &Path,
    state: &GailState,
    keep: usize,
    counters: Option<&ServiceCounters>,
) -> Result<PathBuf, CheckpointError> {
    let bytes = encode_with(state, counters)?;
    let ckpts = run_dir.join("checkpoints");
    std::fs::create_dir_all(&ckpts).map_err(io(&ckpts))?;
    let path = checkpoint_path(run_dir, state.iteration);
    write_atomic(&path, &bytes).map_err(io(&path))?;
    let mut older = Vec::new();
    for (i, file) in checkpoint_files(&ckpts)? {
        if i > state.iteration {
            // Counted as newer, it would make this run's own checkpoints the ones pruned, and
            // a later --resume would pick it over them.
            set_aside(
                &file,
                SUPERSEDED_DIR,
                &format!(
                    "it is from a run this one does not continue: this run just wrote \
                     iteration {}",
                    state.iteration
                ),
            )?;
        } else if i < state.iteration {
            older.push(file);
        }
    }
    // `older` is oldest first; the one just written counts as one of the `keep`.
    let mut held = older.len() + 1;
    for old in older {
        if held <= keep.max(1) {
            break;
        }
        match verifies(&old) {
            Ok(()) => std::fs::remove_file(&old).map_err(io(&old))?,
            Err(why) => set_aside(&old, CORRUPT_DIR, &why)?,
        }
        held -= 1;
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
/// file. Every file that does not is moved aside (`corrupt/` or `superseded/`) and logged
/// with its size and fault; older checkpoints are verified too, so none that is corrupt is
/// later pruned as if it were a good one. `Ok(None)` when there is no usable checkpoint
/// (then `checkpoints/` holds none at all).
pub fn latest_valid(
    run_dir: &Path,
    cfg: &TrainConfig,
) -> Result<Option<(PathBuf, GailState)>, CheckpointError> {
    let ckpts = run_dir.join("checkpoints");
    let mut found = None;
    for (_, path) in checkpoint_files(&ckpts)?.into_iter().rev() {
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) => {
                set_aside(
                    &path,
                    CORRUPT_DIR,
                    &format!("skipped, cannot read it ({e})"),
                )?;
                continue;
            }
        };
        let len = bytes.len();
        let result = match &found {
            None => decode(&bytes, cfg).map(Some),
            // Older than the one chosen: only whether it is intact and this model's matters.
            Some(_) => decode(&bytes, cfg).map(|_| None),
        };
        match result {
            Ok(Some(state)) => found = Some((path, state)),
            Ok(None) => {}
            Err(e) => {
                let sub = match e {
                    CheckpointError::OtherModel(_) => SUPERSEDED_DIR,
                    _ => CORRUPT_DIR,
                };
                set_aside(&path, sub, &format!("skipped ({len} bytes): {e}"))?;
            }
        }
    }
    Ok(found)
}

/// The service counters recorded in the checkpoint of `iteration` (`None` when it has none,
/// e.g. one written by `magail train`, or when it cannot be read, with a warning).
pub fn service_counters(run_dir: &Path, iteration: usize) -> Option<ServiceCounters> {
    let path = checkpoint_path(run_dir, iteration);
    let read = match std::fs::read(&path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
        other => other,
    };
    let read = read
        .map_err(|e| e.to_string())
        .and_then(|b| Snapshot::from_bytes(&b).map_err(|e| e.to_string()))
        .and_then(|s| serde_json::from_str::<Extra>(&s.extra).map_err(|e| e.to_string()));
    match read {
        Ok(extra) => extra.service,
        Err(e) => {
            tracing::warn!(
                "cannot read the counters of checkpoint {} ({e}); they start at zero",
                path.display()
            );
            None
        }
    }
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

    /// A MA-GAIL state whose selection chose an earlier policy (other weights and global
    /// memory than the current one): the checkpoint restores the candidates and that policy
    /// bit for bit; without selection the checkpoint carries no `selected.` tensor.
    #[test]
    fn a_checkpoint_carries_the_selection_so_far() {
        let cfg = TrainConfig::preset("tiny").expect("tiny").for_algo(
            crate::config::Algo::MaGail,
            false,
            false,
            false,
        );
        let mut s = GailState::new(Policy::<f64>::new(&cfg.model), &cfg);
        let plain = Snapshot::from_bytes(&encode(&s).expect("encode")).expect("snapshot");
        assert!(!plain.tensors.keys().any(|k| k.starts_with(SELECTED)));
        assert!(!plain.extra.contains("selection"), "{}", plain.extra);
        let earlier = s.policy.clone();
        let score = |iteration: usize, offroad_frames: f64| ValidationScore {
            iteration,
            version: iteration as u64 + 1,
            distance_km: 0.5,
            offroad_frames,
            collisions: 0.25,
        };
        s.selection.offer(score(0, 2.0), &earlier, 0.0);
        let theta: Vec<f64> = s.policy.flat_params().iter().map(|v| v + 0.125).collect();
        s.policy.set_flat_params(&theta).expect("params");
        if let Some(g) = s.policy.global_memory_mut() {
            g.iter_mut().for_each(|v| *v += 1.0);
        }
        s.iteration = 2;
        s.version = 3;
        assert!(!s.selection.offer(score(2, 3.0), &s.policy.clone(), 0.0));
        let r = decode(&encode(&s).expect("encode"), &cfg).expect("decode");
        assert_eq!(r.selection.candidates, s.selection.candidates);
        let chosen = r.selection.chosen.as_ref().expect("chosen");
        assert_eq!(chosen.score, score(0, 2.0));
        assert_eq!(chosen.policy.flat_params(), earlier.flat_params());
        assert_eq!(chosen.policy.global_memory(), earlier.global_memory());
        assert_eq!(r.policy.flat_params(), s.policy.flat_params());
        assert_ne!(r.policy.global_memory(), chosen.policy.global_memory());
        let (result, version) = r.result_policy();
        assert_eq!((result.flat_params(), version), (earlier.flat_params(), 1));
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

    /// Under `gail.bc_adam = "carried"` the BC steps' Adam travels with the checkpoint; a
    /// checkpoint and a run that disagree on it are refused by name.
    #[test]
    fn a_carried_bc_adam_round_trips_and_a_mismatch_is_refused() {
        let (plain, fresh_cfg) = state();
        let mut cfg = fresh_cfg.clone();
        cfg.gail.bc_adam = crate::config::BcAdam::Carried;
        let mut s = GailState::new(plain.policy.clone(), &cfg);
        let opt = s.bc_opt.as_mut().expect("carried");
        opt.t = 9;
        opt.m
            .iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = i as f64 * 1e-4);
        opt.v.iter_mut().for_each(|v| *v = 0.125);
        let bytes = encode(&s).expect("encode");
        let r = decode(&bytes, &cfg).expect("decode");
        assert_eq!(r.bc_opt, s.bc_opt);
        same_state(&encode(&r).expect("encode"), &bytes).expect("same state");
        for (checkpoint, run) in [
            (&bytes, &fresh_cfg),
            (&encode(&plain).expect("encode"), &cfg),
        ] {
            let e = decode(checkpoint, run).expect_err("mismatch");
            assert!(e.to_string().contains("bc_adam"), "{e}");
        }
        let snap = Snapshot::from_bytes(&encode(&plain).expect("encode")).expect("snapshot");
        assert!(!snap.tensors.contains_key("opt.bc.m") && !snap.extra.contains("bc_adam"));
    }

    /// Two states built separately from the same seed give byte-identical checkpoint files
    /// (each encoding builds its own metadata map, with its own hash keys).
    #[test]
    fn the_same_state_gives_byte_identical_checkpoint_files() {
        let dir = tempfile::tempdir().expect("tmp");
        let (a, _) = state();
        let (b, _) = state();
        let pa = save(&dir.path().join("a"), &a, 3).expect("save a");
        let pb = save(&dir.path().join("b"), &b, 3).expect("save b");
        let (x, y) = (std::fs::read(pa).expect("a"), std::fs::read(pb).expect("b"));
        assert!(x == y, "two encodings of the same state differ");
        for _ in 0..16 {
            assert!(encode(&a).expect("encode") == x);
        }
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
        // Both were moved aside, not deleted; the scan leaves the valid one alone.
        let ck = dir.path().join("checkpoints");
        for f in ["ckpt-000002.safetensors", "ckpt-000003.safetensors"] {
            assert!(ck.join(CORRUPT_DIR).join(f).exists(), "{f}");
            assert!(!ck.join(f).exists(), "{f}");
        }
        assert_eq!(iterations_in(&ck), vec![1]);
        // Keeping: more saves leave the newest three.
        for i in 4..=6 {
            s.iteration = i;
            save(dir.path(), &s, 3).expect("save");
        }
        assert_eq!(iterations_in(&ck), vec![4, 5, 6]);
        // No checkpoints at all: None.
        let empty = tempfile::tempdir().expect("tmp");
        assert!(latest_valid(empty.path(), &cfg).expect("scan").is_none());
    }

    fn iterations_in(ckpts: &Path) -> Vec<usize> {
        checkpoint_files(ckpts)
            .expect("ls")
            .into_iter()
            .map(|(i, _)| i)
            .collect()
    }

    fn corrupt_in_three_ways(paths: &[PathBuf]) {
        for (k, p) in paths.iter().enumerate() {
            let mut b = std::fs::read(p).expect("read");
            match k % 3 {
                0 => b.truncate(b.len() / 3),
                1 => {
                    let mid = b.len() / 2;
                    b[mid] ^= 0x40;
                }
                _ => b.iter_mut().for_each(|x| *x = 0x5a),
            }
            std::fs::write(p, &b).expect("corrupt");
        }
    }

    /// Issue #22: with every checkpoint corrupt, a resume starts afresh; its new checkpoints
    /// used to be pruned at once ("keep the newest 3" counted the corrupt, higher-numbered
    /// files), so the checkpoint a SIGTERM reported on disk was not there. Now the corrupt
    /// files are moved aside (kept, never deleted) and the new lineage is what is kept.
    #[test]
    fn corrupt_checkpoints_are_set_aside_and_a_fresh_lineage_is_kept() {
        let dir = tempfile::tempdir().expect("tmp");
        let ck = dir.path().join("checkpoints");
        let (mut s, cfg) = state();
        let mut written = Vec::new();
        for i in 8..=10 {
            s.iteration = i;
            s.version = i as u64 + 1;
            written.push(save(dir.path(), &s, 3).expect("save"));
        }
        corrupt_in_three_ways(&written);
        assert!(latest_valid(dir.path(), &cfg).expect("scan").is_none());
        assert_eq!(iterations_in(&ck), Vec::<usize>::new());
        for p in &written {
            let aside = ck.join(CORRUPT_DIR).join(p.file_name().expect("name"));
            assert!(aside.exists(), "{} was not kept", aside.display());
        }
        // The fresh start writes iterations 0..=4; what it wrote is what is kept.
        for i in 0..=4 {
            s.iteration = i;
            s.version = i as u64 + 1;
            let p = save(dir.path(), &s, 3).expect("save");
            assert!(p.exists(), "{} was pruned at once", p.display());
        }
        assert_eq!(iterations_in(&ck), vec![2, 3, 4]);
        let (path, r) = latest_valid(dir.path(), &cfg)
            .expect("scan")
            .expect("the new checkpoint");
        assert_eq!((r.iteration, r.version), (4, 5));
        assert_eq!(path, checkpoint_path(dir.path(), 4));
        // The corrupt files are still there, byte for byte as they were found.
        assert_eq!(
            std::fs::read_dir(ck.join(CORRUPT_DIR)).expect("ls").count(),
            3
        );
    }

    /// A fresh start in a run directory that holds an earlier run's (valid) checkpoints:
    /// those are not this run's lineage; they are moved aside instead of outranking it.
    #[test]
    fn a_fresh_start_sets_an_earlier_runs_checkpoints_aside() {
        let dir = tempfile::tempdir().expect("tmp");
        let ck = dir.path().join("checkpoints");
        let (mut s, cfg) = state();
        for i in 8..=10 {
            s.iteration = i;
            save(dir.path(), &s, 3).expect("save");
        }
        s.iteration = 0;
        save(dir.path(), &s, 3).expect("save 0");
        assert_eq!(iterations_in(&ck), vec![0]);
        assert_eq!(iterations_in(&ck.join(SUPERSEDED_DIR)), vec![8, 9, 10]);
        let (_, r) = latest_valid(dir.path(), &cfg).expect("scan").expect("one");
        assert_eq!(r.iteration, 0);
        // A name taken in superseded/ gets a suffix instead of replacing the file.
        s.iteration = 9;
        save(dir.path(), &s, 3).expect("save 9");
        s.iteration = 1;
        save(dir.path(), &s, 3).expect("save 1");
        assert!(
            ck.join(SUPERSEDED_DIR)
                .join("ckpt-000009.safetensors.1")
                .exists()
        );
        assert_eq!(iterations_in(&ck), vec![0, 1]);
    }

    /// Pruning deletes only checkpoints that verify; a corrupt old one is moved aside.
    #[test]
    fn pruning_never_deletes_a_corrupt_file() {
        let dir = tempfile::tempdir().expect("tmp");
        let ck = dir.path().join("checkpoints");
        let (mut s, _) = state();
        let mut first = None;
        for i in 1..=3 {
            s.iteration = i;
            let p = save(dir.path(), &s, 3).expect("save");
            first.get_or_insert(p);
        }
        corrupt_in_three_ways(&[first.expect("first")]);
        s.iteration = 4;
        save(dir.path(), &s, 3).expect("save 4");
        assert_eq!(iterations_in(&ck), vec![2, 3, 4]);
        assert!(
            ck.join(CORRUPT_DIR)
                .join("ckpt-000001.safetensors")
                .exists()
        );
    }

    #[test]
    fn service_counters_travel_with_the_checkpoint_and_plain_ones_have_none() {
        let dir = tempfile::tempdir().expect("tmp");
        let (s, cfg) = state();
        let counters = ServiceCounters {
            accepted: 120,
            stale: 4,
            rejected: 9,
            frames_accepted: 12_000,
            snapshots_published: 6,
            snapshot_bytes_sent: 1 << 20,
            streams_broken: 1,
            rejected_by_reason: [(1, 4), (6, 9)].into_iter().collect(),
        };
        save_with(dir.path(), &s, 3, Some(&counters)).expect("save");
        assert_eq!(service_counters(dir.path(), s.iteration), Some(counters));
        // The state itself decodes as before.
        let bytes = std::fs::read(checkpoint_path(dir.path(), s.iteration)).expect("read");
        assert_eq!(decode(&bytes, &cfg).expect("decode").iteration, s.iteration);
        // Without counters (magail train) the extra has no `service` key at all.
        save(dir.path(), &s, 3).expect("save");
        assert_eq!(service_counters(dir.path(), s.iteration), None);
        let snap = Snapshot::from_bytes(&encode(&s).expect("encode")).expect("snap");
        assert!(!snap.extra.contains("service"), "{}", snap.extra);
        // A missing checkpoint: none.
        assert_eq!(service_counters(dir.path(), 99), None);
    }
}
