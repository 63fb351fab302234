//! One algorithm trained end to end into a run directory:
//!
//! ```text
//! RUN_DIR/config.json      the resolved TrainConfig
//! RUN_DIR/demos.bin        the demonstrations used (generated if not given)
//! RUN_DIR/bc.json          behavioural-cloning curve (neural methods)
//! RUN_DIR/metrics.jsonl    one JSON line per GAIL iteration
//! RUN_DIR/checkpoints/     ckpt-NNNNNN.safetensors, the last few kept, written atomically
//! RUN_DIR/eval.json        held-out evaluation of the result and of the experts
//! RUN_DIR/eval-frames.csv  every frame of that evaluation: action chosen and what it led to
//! ```

use crate::bc::{BcEvent, BcReport, behavioural_cloning};
use crate::config::{Algo, TrainConfig};
use crate::data::ExpertData;
use crate::eval::EvalEpisode;
use crate::eval::{
    EvalReport, eval_seeds, evaluate_episodes, expert_frames, score, write_frames_csv,
};
use crate::gail::{GailState, IterationStats, gail_update, rollout_options, train_seeds};
use crate::selection::{Selection, SelectionSummary, ValidationScore, validation_seeds};
use magail_actor::{Agent, Trajectory, rollout_parallel};
use magail_model::ModuleExt;
use magail_model::baselines::FitData;
use magail_model::nets::Policy;
use magail_model::normalizer::Normalizer;
use magail_model::snapshot::Snapshot;
use magail_sim::Style;
use magail_sim::demo::{DemoSet, generate};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

pub use crate::error::TrainError;

/// What to train and where.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub algo: Algo,
    pub run_dir: PathBuf,
    /// Use this demo file instead of generating demos.
    pub demos: Option<PathBuf>,
    pub no_reward_aug: bool,
    pub no_local_memory: bool,
    pub no_global_memory: bool,
    /// Continue from the newest valid checkpoint in `run_dir/checkpoints` (GAIL variants);
    /// starts afresh, with a warning, when there is none.
    pub resume: bool,
}

/// Progress events for a progress bar.
#[derive(Clone, Debug)]
pub enum Progress {
    Stage(&'static str),
    /// Minibatch `step` of `steps` in BC epoch `epoch` (of at most `epochs`: early stopping
    /// may end it sooner) is about to run.
    BcStep {
        epoch: usize,
        epochs: usize,
        step: usize,
        steps: usize,
    },
    BcEpoch {
        epoch: usize,
        epochs: usize,
        train_nll: f64,
        val_nll: f64,
    },
    Iteration {
        stats: Box<IterationStats>,
        of: usize,
    },
}

/// The outcome of a run.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainSummary {
    pub algo: String,
    pub variant: String,
    pub bc: Option<BcReport>,
    pub iterations: usize,
    pub eval: EvalReport,
    pub experts: EvalReport,
    /// The world both were evaluated in (`magail_sim::scenario::describe`); empty in runs
    /// written before it was recorded.
    #[serde(default)]
    pub world: String,
    /// Which iterate model selection chose (`eval` is that policy's); absent without it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub selection: Option<SelectionSummary>,
    pub seconds: f64,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> TrainError + '_ {
    move |source| TrainError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Writes `bytes` to `path` atomically: temporary file, fsync, rename, fsync of the directory.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    crate::checkpoint::write_atomic(path, bytes).map_err(io_err(path))
}

/// The variant's name: the algorithm plus any ablation.
pub fn variant_name(opts: &TrainOptions) -> String {
    let mut s = opts.algo.name().to_string();
    for (on, tag) in [
        (opts.no_reward_aug, "no-ra"),
        (opts.no_local_memory, "no-local"),
        (opts.no_global_memory, "no-global"),
    ] {
        if on {
            s.push('-');
            s.push_str(tag);
        }
    }
    s
}

/// The run's name: the variant, plus `-camera` for the camera observation (features runs keep
/// the plain variant name).
pub fn run_name(opts: &TrainOptions, cfg: &TrainConfig) -> String {
    let mut s = variant_name(opts);
    if cfg.camera.is_some() && opts.algo.policy_kind().is_some() {
        s.push_str("-camera");
    }
    s
}

/// What every run needs before its algorithm starts: the resolved config, the expert data, the
/// track, and the held-out evaluation seeds with the experts' own frames on them. Shared by
/// [`train`] and the learner service, so both set a run up identically.
#[derive(Debug)]
pub struct Setup {
    pub cfg: TrainConfig,
    pub data: ExpertData,
    pub track: Arc<magail_sim::Tracks>,
    /// The world the run is measured in (`TrainConfig::evaluation_world`) and its tracks (the
    /// training tracks themselves unless `[eval] layout` names another).
    pub eval_world: magail_sim::SimConfig,
    pub eval_track: Arc<magail_sim::Tracks>,
    /// Held-out evaluation seeds (disjoint from demo and training seeds).
    pub seeds: Vec<u64>,
    /// The experts' frames on `seeds` (all styles).
    pub reference: Vec<Vec<magail_sim::FrameInfo>>,
    /// The experts scored against themselves (the "human" row).
    pub experts: EvalReport,
    pub started: std::time::Instant,
    /// The pre-trained, frozen camera trunk (camera runs only).
    pub trunk: Option<magail_model::trunk::Trunk<f64>>,
    /// Model selection's validation episodes (GAIL methods with `[selection]` only).
    pub validation: Option<Validation>,
}

/// The validation episodes model selection scores candidates on, and the experts' frames there.
#[derive(Debug)]
pub struct Validation {
    /// `[selection]`'s validation world (`TrainConfig::validation_world`).
    pub world: magail_sim::SimConfig,
    pub seeds: Vec<u64>,
    pub reference: Vec<Vec<magail_sim::FrameInfo>>,
    /// The selection rule's distance floor (km per trajectory; `selection::distance_floor_km`).
    pub floor_km: f64,
}

/// Resolves the config for the algorithm, prepares the run directory (config.json,
/// checkpoints/, demos.bin) and computes the expert reference.
pub fn setup(
    cfg: TrainConfig,
    opts: &TrainOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<Setup, TrainError> {
    let started = std::time::Instant::now();
    let cfg = cfg.for_algo(
        opts.algo,
        opts.no_reward_aug,
        opts.no_local_memory,
        opts.no_global_memory,
    );
    cfg.validate_resolved().map_err(TrainError::Config)?;
    let dir = &opts.run_dir;
    std::fs::create_dir_all(dir.join("checkpoints")).map_err(io_err(dir))?;
    write_atomic(
        &dir.join("config.json"),
        &serde_json::to_vec_pretty(&cfg).unwrap_or_default(),
    )?;

    progress(Progress::Stage("demonstrations"));
    let saved = dir.join("demos.bin");
    let demos_path = match &opts.demos {
        None if opts.resume && saved.exists() => Some(saved.clone()),
        other => other.clone(),
    };
    let demos = match &demos_path {
        Some(path) => {
            let set = DemoSet::load(path)?;
            if set.meta.sim != cfg.sim {
                return Err(TrainError::DemoMismatch {
                    path: path.display().to_string(),
                });
            }
            set
        }
        None => generate(&cfg.sim, &Style::ALL, cfg.demos_per_style, cfg.seed, |_| {})?,
    };
    // A demo file given by path is linked rather than copied when the filesystem allows (the
    // report trains nine methods on one file); a link is safe because demo files are only
    // ever replaced by rename, never rewritten in place.
    let same = |a: &Path, b: &Path| {
        a == b || matches!((a.canonicalize(), b.canonicalize()), (Ok(x), Ok(y)) if x == y)
    };
    match demos_path.as_deref() {
        Some(src) if same(src, &saved) => {}
        Some(src) => {
            let _ = std::fs::remove_file(&saved);
            if std::fs::hard_link(src, &saved).is_err() {
                demos.save(&saved)?;
            }
        }
        None => demos.save(&saved)?,
    }
    let track = Arc::new(cfg.sim.build_tracks()?);
    let (data, trunk) = match (&cfg.model.trunk, &cfg.camera) {
        (Some(spec), Some(cam)) => {
            progress(Progress::Stage("camera trunk pre-training"));
            let (trunk, report) =
                crate::camera::pretrain_trunk(cam, spec, &cfg.sim, &track, &demos, cfg.seed)?;
            write_atomic(
                &dir.join("trunk.json"),
                &serde_json::to_vec_pretty(&report).unwrap_or_default(),
            )?;
            progress(Progress::Stage("caching the demo frames' trunk outputs"));
            let data = crate::camera::cached_expert_data(&trunk, &cfg.sim, &track, &demos)?;
            (data, Some(trunk))
        }
        (None, Some(_)) => {
            return Err(TrainError::Config(format!(
                "{} has no neural policy; it learns from the features observation only",
                opts.algo.name()
            )));
        }
        _ => (ExpertData::from_demos(&demos), None),
    };
    if !cfg.global_memory.is_unset() {
        progress(Progress::Stage("demonstrations for the global memory"));
    }
    // Regenerated, not saved: they are a function of the config and the seed, and cheap
    // beside training.
    let data = match cfg
        .global_memory
        .demos(&cfg.sim, cfg.memory_demos_per_style(), cfg.seed)?
    {
        Some(memory) => data.with_memory_demos(&memory),
        None => data,
    };

    progress(Progress::Stage("expert reference"));
    let eval_world = cfg.evaluation_world();
    let eval_track = if cfg.eval.is_unset() {
        Arc::clone(&track)
    } else {
        Arc::new(eval_world.build_tracks()?)
    };
    let seeds = eval_seeds(cfg.seed, cfg.eval_episodes);
    let reference = expert_frames(&eval_world, &eval_track, &seeds)?;
    let experts = score("experts", &reference, &reference);
    let validation = if opts.algo.is_gail() && !cfg.selection.is_off() {
        progress(Progress::Stage(
            "expert reference on the validation episodes",
        ));
        let seeds = validation_seeds(cfg.seed, cfg.selection.episodes);
        let world = cfg.validation_world();
        let reference = expert_frames(&world, &eval_track, &seeds)?;
        let experts_km = score("experts", &reference, &reference)
            .emergent
            .distance_km;
        let floor_km = crate::selection::distance_floor_km(&cfg.selection, experts_km);
        Some(Validation {
            world,
            seeds,
            reference,
            floor_km,
        })
    } else {
        None
    };
    Ok(Setup {
        cfg,
        data,
        track,
        eval_world,
        eval_track,
        seeds,
        reference,
        experts,
        started,
        trunk,
        validation,
    })
}

/// A neural policy initialised for the run (normaliser fitted on the demos, global memory
/// built from them) and pretrained by behavioural cloning; writes `bc.json`.
pub fn pretrain(
    setup: &Setup,
    run_dir: &Path,
    progress: &mut dyn FnMut(Progress),
) -> Result<(Policy<f64>, BcReport), TrainError> {
    let (cfg, data) = (&setup.cfg, &setup.data);
    set_aside_an_earlier_runs_outputs(run_dir)?;
    let mut policy = Policy::<f64>::new(&cfg.model);
    if let Some(t) = &setup.trunk {
        policy.set_trunk(t.clone());
    }
    let mut norm = Normalizer::fit(&data.all_obs());
    norm.hide(&cfg.hidden_feature_indices().map_err(TrainError::Config)?);
    policy.set_normalizer(norm);
    let mut rng = magail_model::Rng::new(cfg.seed ^ 0x61);
    let (gobs, n) = data.global_batch(&cfg.model, &mut rng);
    policy.rebuild_global(&gobs, n);
    progress(Progress::Stage("behavioural cloning"));
    let report = behavioural_cloning(
        &mut policy,
        data,
        &cfg.bc,
        cfg.learner.precision(),
        cfg.seed,
        |e| {
            progress(match e {
                BcEvent::Minibatch {
                    epoch,
                    epochs,
                    step,
                    steps,
                } => Progress::BcStep {
                    epoch,
                    epochs,
                    step,
                    steps,
                },
                BcEvent::Epoch {
                    epoch,
                    epochs,
                    train_nll,
                    val_nll,
                } => Progress::BcEpoch {
                    epoch,
                    epochs,
                    train_nll,
                    val_nll,
                },
            })
        },
    );
    write_atomic(
        &run_dir.join("bc.json"),
        &serde_json::to_vec_pretty(&report).unwrap_or_default(),
    )?;
    Ok((policy, report))
}

/// Writes `eval.json` and returns the summary.
pub fn finish(
    setup: &Setup,
    opts: &TrainOptions,
    bc: Option<BcReport>,
    iterations: usize,
    eval: EvalReport,
    selection: Option<SelectionSummary>,
) -> Result<TrainSummary, TrainError> {
    let summary = TrainSummary {
        algo: opts.algo.name().to_string(),
        variant: run_name(opts, &setup.cfg),
        bc,
        iterations,
        eval,
        experts: setup.experts.clone(),
        world: magail_sim::scenario::describe(&setup.eval_world),
        selection,
        seconds: setup.started.elapsed().as_secs_f64(),
    };
    write_atomic(
        &opts.run_dir.join("eval.json"),
        &serde_json::to_vec_pretty(&summary).unwrap_or_default(),
    )?;
    Ok(summary)
}

/// A run that starts afresh (from BC, continuing no checkpoint) begins a new
/// `metrics.jsonl`: lines an earlier run left in the directory are moved to
/// `RUN_DIR/superseded/`, not appended to; so is an earlier run's selected policy.
fn set_aside_an_earlier_runs_outputs(dir: &Path) -> Result<(), TrainError> {
    for name in ["metrics.jsonl", SELECTED_POLICY] {
        let path = dir.join(name);
        if std::fs::metadata(&path).is_ok_and(|m| m.len() > 0) {
            let to = crate::checkpoint::move_aside(&path, &dir.join("superseded"))
                .map_err(io_err(&path))?;
            tracing::warn!(
                "starting afresh: the {name} of an earlier run in {} is now {}",
                dir.display(),
                to.display()
            );
        }
    }
    Ok(())
}

/// `RUN_DIR/selected.safetensors`: the policy model selection has chosen so far (a plain
/// policy snapshot, rewritten whenever the choice changes); `magail eval --run` scores it.
pub const SELECTED_POLICY: &str = "selected.safetensors";

/// Opens `RUN_DIR/metrics.jsonl` for appending.
pub fn open_metrics_log(dir: &Path) -> Result<std::fs::File, TrainError> {
    std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(dir.join("metrics.jsonl"))
        .map_err(io_err(dir))
}

/// Appends one iteration's figures to the metrics log.
pub fn log_iteration(
    log: &mut std::fs::File,
    dir: &Path,
    stats: &IterationStats,
) -> Result<(), TrainError> {
    writeln!(log, "{}", serde_json::to_string(stats).unwrap_or_default()).map_err(io_err(dir))
}

/// Whether a checkpoint is due after `iterations` completed iterations.
pub fn checkpoint_due(cfg: &TrainConfig, iterations: usize) -> bool {
    cfg.checkpoint_every > 0
        && (iterations.is_multiple_of(cfg.checkpoint_every) || iterations == cfg.gail.iterations)
}

/// Where a GAIL iteration's on-policy episodes come from: actors inside this process
/// ([`InProcessActors`], `magail train`) or remote actors over gRPC (the learner service).
/// The training loop ([`run`]) is the same for both; it only talks to this.
pub trait RolloutSource {
    /// From now on the actors act with `state.policy` (version `state.version`). `last`: no
    /// iteration follows, so nothing will be collected with it (the service then only makes it
    /// the policy that Evaluate requests score).
    fn publish(&mut self, state: &GailState, last: bool) -> Result<(), TrainError>;
    /// `batch_episodes` on-policy episodes of `state.version`, or `None` when the run was
    /// asked to stop while they were being collected.
    fn collect(
        &mut self,
        state: &GailState,
        setup: &Setup,
    ) -> Result<Option<Vec<Trajectory>>, TrainError>;
    /// Whether the run was asked to stop (checked after every update).
    fn stop_requested(&self) -> bool;
    /// Training is over after `iterations` iterations; no more episodes are wanted.
    fn finished(&mut self, iterations: usize);
    /// The counters every checkpoint carries so that `--resume` continues them (the
    /// service's episode accounting); none by default.
    fn counters(&self) -> Option<crate::checkpoint::ServiceCounters> {
        None
    }
    /// The command that continues a stopped run (named in the log when it stops).
    fn resume_command(&self) -> &'static str {
        "magail train --resume"
    }
}

/// Rollouts on this process's rayon pool, one seeded batch of episodes per iteration.
#[derive(Debug, Default)]
pub struct InProcessActors;

impl RolloutSource for InProcessActors {
    fn publish(&mut self, _: &GailState, _: bool) -> Result<(), TrainError> {
        Ok(())
    }

    fn collect(
        &mut self,
        state: &GailState,
        setup: &Setup,
    ) -> Result<Option<Vec<Trajectory>>, TrainError> {
        let cfg = &setup.cfg;
        let seeds = train_seeds(cfg.seed, state.iteration, cfg.gail.batch_episodes);
        let opts = rollout_options(state, cfg);
        let trajs = rollout_parallel(
            Agent::Policy(&state.policy),
            &cfg.sim,
            &setup.track,
            &seeds,
            &opts,
        )?;
        Ok(Some(trajs))
    }

    fn stop_requested(&self) -> bool {
        false
    }

    fn finished(&mut self, _: usize) {}
}

/// How a run ended.
#[derive(Debug)]
pub enum Outcome {
    /// Trained and evaluated (eval.json written).
    Finished(Box<TrainSummary>),
    /// Stopped by the rollout source after `iterations` iterations, with a checkpoint of them
    /// on disk.
    Interrupted { iterations: usize },
}

/// Trains `opts.algo` with `cfg` and in-process actors, and evaluates the result on held-out
/// seeds (`magail train`).
pub fn train(
    cfg: TrainConfig,
    opts: &TrainOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<TrainSummary, TrainError> {
    match run(cfg, opts, &mut InProcessActors, progress)? {
        Outcome::Finished(summary) => Ok(*summary),
        Outcome::Interrupted { iterations } => Err(TrainError::Interrupted { iterations }),
    }
}

/// The one training loop, whatever the rollout source: setup, then the algorithm (a fit for
/// SG and MR; behavioural cloning; or BC followed by GAIL iterations, each collect → update →
/// metrics line → checkpoint → publish), then the held-out evaluation into `eval.json` and
/// `eval-frames.csv`.
pub fn run(
    cfg: TrainConfig,
    opts: &TrainOptions,
    source: &mut dyn RolloutSource,
    progress: &mut dyn FnMut(Progress),
) -> Result<Outcome, TrainError> {
    let setup = setup(cfg, opts, progress)?;
    let (cfg, data) = (&setup.cfg, &setup.data);
    let dir = &opts.run_dir;
    let name = variant_name(opts);
    let evaluate = |agent: Agent<'_, f64>| evaluate_on_held_out(&name, agent, &setup);
    let mut selection = None;
    let (bc, iterations, (eval, episodes)) = match opts.algo {
        Algo::Baseline(spec) => {
            progress(Progress::Stage(spec.fitting));
            let fit = FitData {
                obs: &data.all_obs(),
                actions: &data.all_actions(),
                seed: cfg.seed,
            };
            let baseline = (spec.fit)(fit).map_err(|e| TrainError::Fit {
                what: spec.name,
                why: e.to_string(),
            })?;
            save_snapshot(dir, &baseline.to_snapshot(&cfg.model, 0))?;
            progress(Progress::Stage("evaluating"));
            (None, 0, evaluate(Agent::Baseline(&*baseline))?)
        }
        algo if !algo.is_gail() => {
            let (policy, report) = pretrain(&setup, dir, progress)?;
            save_snapshot(dir, &Snapshot::from_policy(&policy, 0))?;
            progress(Progress::Stage("evaluating"));
            (Some(report), 0, evaluate(Agent::Policy(&policy))?)
        }
        _ => {
            let (state, bc) = start_gail(&setup, opts, progress)?;
            let state = match iterate(&setup, opts, state, source, progress)? {
                Iterated::Done(state) => *state,
                Iterated::Stopped { iterations } => {
                    return Ok(Outcome::Interrupted { iterations });
                }
            };
            progress(Progress::Stage("evaluating"));
            let evaluated = evaluate(Agent::Policy(state.result_policy().0))?;
            let floor_km = setup.validation.as_ref().map_or(0.0, |v| v.floor_km);
            selection = state.selection.summary(&cfg.selection, floor_km);
            (bc, state.iteration, evaluated)
        }
    };
    write_atomic(
        &dir.join("eval-frames.csv"),
        write_frames_csv(&episodes).as_bytes(),
    )?;
    let summary = finish(&setup, opts, bc, iterations, eval, selection)?;
    Ok(Outcome::Finished(Box::new(summary)))
}

/// The result of a method without GAIL iterations (SG, MR, BC) as `checkpoints/ckpt-000000`:
/// the snapshot `magail eval --run` loads.
fn save_snapshot(dir: &Path, snap: &Snapshot) -> Result<(), TrainError> {
    write_snapshot(
        &dir.join("checkpoints").join("ckpt-000000.safetensors"),
        snap,
    )
}

/// Writes `snap` to `path` atomically (a reader sees the old file or the new, never half).
fn write_snapshot(path: &Path, snap: &Snapshot) -> Result<(), TrainError> {
    let bytes = snap.to_bytes().map_err(|e| TrainError::Fit {
        what: "snapshot",
        why: e.to_string(),
    })?;
    write_atomic(path, &bytes)
}

/// The held-out evaluation of `agent` on the run's seeds, against the experts' frames there.
fn evaluate_on_held_out(
    name: &str,
    agent: Agent<'_, f64>,
    setup: &Setup,
) -> Result<(EvalReport, Vec<EvalEpisode>), TrainError> {
    Ok(evaluate_episodes(
        name,
        agent,
        setup.cfg.eval_actions,
        &setup.eval_world,
        &setup.eval_track,
        &setup.seeds,
        &setup.reference,
    )?)
}

/// Where a GAIL run writes the held-out evaluation of its BC start (iteration 0).
pub const BC_START_EVAL: &str = "eval-bc-start.json";

/// The GAIL stage's starting state: the newest valid checkpoint with `--resume`, otherwise the
/// BC-pretrained policy with fresh critic, value net and optimisers, checkpointed as version 0
/// (so a crash before the first periodic checkpoint resumes without repeating BC).
fn start_gail(
    setup: &Setup,
    opts: &TrainOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<(GailState, Option<BcReport>), TrainError> {
    let dir = &opts.run_dir;
    let scale = setup.cfg.gail.exploration_scale;
    if opts.resume
        && let Some((mut state, bc)) = resume(setup, dir)?
    {
        if setup.validation.is_none() {
            // Resumed with selection turned off: the result is the last iterate.
            state.selection = Selection::default();
        }
        // The file follows the checkpoint resumed from, not whatever a later, lost
        // iteration (or an earlier run with selection on) left there.
        sync_selected_policy(dir, &state)?;
        // A resume from the BC start itself starts the adversarial stage now.
        if state.iteration == 0 {
            scale_exploration(&mut state.policy, scale);
        }
        return Ok((state, bc));
    }
    let (policy, report) = pretrain(setup, dir, progress)?;
    // The BC start's own held-out score, so every GAIL run can be read against where it began
    // (`magail report` shows both). Evaluation draws from its own fixed noise seed: training
    // is unchanged by it.
    progress(Progress::Stage("evaluating the BC start"));
    let (start, _) = evaluate_on_held_out(&variant_name(opts), Agent::Policy(&policy), setup)?;
    write_atomic(
        &dir.join(BC_START_EVAL),
        &serde_json::to_vec_pretty(&start).unwrap_or_default(),
    )?;
    let mut state = GailState::new(policy, &setup.cfg);
    if setup.cfg.checkpoint_every > 0 {
        checkpoint(dir, &state, setup.cfg.keep_checkpoints)?;
    }
    scale_exploration(&mut state.policy, scale);
    Ok((state, Some(report)))
}

/// Multiplies the policy's σ by `scale` (log σ is the last `act_dim` entries of θ, the
/// `GaussianPolicy` invariant); the means are untouched. `scale == 1` changes nothing.
pub fn scale_exploration(policy: &mut magail_model::nets::Policy<f64>, scale: f64) {
    if scale == 1.0 {
        return;
    }
    let act_dim = policy.config().act_dim;
    let mut theta = policy.flat_params();
    let tail = theta.len() - act_dim;
    theta[tail..].iter_mut().for_each(|v| *v += scale.ln());
    let _ = policy.set_flat_params(&theta);
}

/// How the GAIL iterations ended.
enum Iterated {
    Done(Box<GailState>),
    /// The source asked to stop; a checkpoint of the `iterations` completed is on disk.
    Stopped {
        iterations: usize,
    },
}

/// The GAIL iterations from `state.iteration` on: collect → update → metrics line →
/// checkpoint (when due) → publish.
fn iterate(
    setup: &Setup,
    opts: &TrainOptions,
    mut state: GailState,
    source: &mut dyn RolloutSource,
    progress: &mut dyn FnMut(Progress),
) -> Result<Iterated, TrainError> {
    let (cfg, dir) = (&setup.cfg, &opts.run_dir);
    let total = cfg.gail.iterations;
    let mut log = open_metrics_log(dir)?;
    // The same figures as TensorBoard scalars (`tensorboard --logdir runs/`).
    let mut events = crate::tensorboard::TbWriter::create(dir)?;
    // The BC start is the first candidate (scored again after a resume from it: the same
    // episodes and policy give the same score).
    if state
        .selection
        .wants(&cfg.selection, state.iteration, total)
    {
        consider(setup, opts, &mut state)?;
    }
    publish(source, &state, total)?;
    while state.iteration < total {
        let n = state.iteration + 1;
        let span = tracing::info_span!("iteration", n, version = state.version);
        let _entered = span.enter();
        let started = Instant::now();
        let Some(trajs) = source.collect(&state, setup)? else {
            checkpoint_on_stop(dir, &state, cfg, &*source)?;
            return Ok(Iterated::Stopped {
                iterations: state.iteration,
            });
        };
        let rollout_seconds = started.elapsed().as_secs_f64();
        let mut stats = gail_update(&mut state, &setup.data, cfg, &trajs);
        stats.rollout_seconds = rollout_seconds;
        if state
            .selection
            .wants(&cfg.selection, state.iteration, total)
        {
            stats.validation = Some(consider(setup, opts, &mut state)?);
        }
        log_iteration(&mut log, dir, &stats)?;
        events.write_iteration(&stats)?;
        if checkpoint_due(cfg, state.iteration) {
            checkpoint_with(dir, &state, cfg.keep_checkpoints, &*source)?;
        }
        progress(Progress::Iteration {
            stats: Box::new(stats),
            of: total,
        });
        if source.stop_requested() {
            tracing::info!("stopping after finishing iteration {n}");
            // Written again even when one was due: the source's counters have moved since.
            checkpoint_on_stop(dir, &state, cfg, &*source)?;
            return Ok(Iterated::Stopped {
                iterations: state.iteration,
            });
        }
        publish(source, &state, total)?;
    }
    source.finished(state.iteration);
    Ok(Iterated::Done(Box::new(state)))
}

/// Publishes the current policy; after the last iteration, the run's result (the policy
/// selection chose, which Evaluate requests to the service then score).
fn publish(
    source: &mut dyn RolloutSource,
    state: &GailState,
    total: usize,
) -> Result<(), TrainError> {
    let last = state.iteration >= total;
    match &state.selection.chosen {
        Some(chosen) if last && chosen.score.version != state.version => {
            let mut result = state.clone();
            result.policy = chosen.policy.clone();
            result.version = chosen.score.version;
            source.publish(&result, true)
        }
        _ => source.publish(state, last),
    }
}

/// Makes `RUN_DIR/selected.safetensors` hold the policy `state`'s selection chose; without
/// one, a file there is moved to `RUN_DIR/superseded/` (so `magail eval --run` never scores a
/// choice this run does not hold).
fn sync_selected_policy(dir: &Path, state: &GailState) -> Result<(), TrainError> {
    let path = dir.join(SELECTED_POLICY);
    match &state.selection.chosen {
        Some(chosen) => write_selected_policy(&path, &chosen.policy, chosen.score.version),
        None if path.exists() => {
            let to = crate::checkpoint::move_aside(&path, &dir.join("superseded"))
                .map_err(io_err(&path))?;
            tracing::warn!(
                "this run holds no selected policy: {} is now {}",
                path.display(),
                to.display()
            );
            Ok(())
        }
        None => Ok(()),
    }
}

fn write_selected_policy(
    path: &Path,
    policy: &Policy<f64>,
    version: u64,
) -> Result<(), TrainError> {
    write_snapshot(path, &Snapshot::from_policy(policy, version))
}

/// Scores the current policy on the validation episodes and offers it to model selection;
/// a new choice is written to `RUN_DIR/selected.safetensors`.
fn consider(
    setup: &Setup,
    opts: &TrainOptions,
    state: &mut GailState,
) -> Result<ValidationScore, TrainError> {
    let validation = setup.validation.as_ref().ok_or_else(|| {
        TrainError::Config("model selection has no validation episodes (not a GAIL run)".into())
    })?;
    let started = Instant::now();
    let (report, _) = evaluate_episodes(
        "validation",
        Agent::Policy(&state.policy),
        setup.cfg.eval_actions,
        &validation.world,
        &setup.eval_track,
        &validation.seeds,
        &validation.reference,
    )?;
    let score = ValidationScore::new(state.iteration, state.version, &report.emergent);
    let chosen = state
        .selection
        .offer(score, &state.policy, validation.floor_km);
    if chosen {
        let path = opts.run_dir.join(SELECTED_POLICY);
        write_selected_policy(&path, &state.policy, state.version)?;
    }
    tracing::info!(
        "validation after {} iterations: {:.3} km{}, {:.1} off-road frames, {:.2} collisions per \
         trajectory ({:.1}s){}",
        state.iteration,
        score.distance_km,
        if score.distance_km < validation.floor_km {
            format!(" (below the {:.3} km floor)", validation.floor_km)
        } else {
            String::new()
        },
        score.offroad_frames,
        score.collisions,
        started.elapsed().as_secs_f64(),
        if chosen { "; the best so far" } else { "" }
    );
    Ok(score)
}

/// The checkpoint a stopped run leaves behind (every completed iteration is in it).
fn checkpoint_on_stop(
    dir: &Path,
    state: &GailState,
    cfg: &TrainConfig,
    source: &dyn RolloutSource,
) -> Result<(), TrainError> {
    let path = checkpoint_with(dir, state, cfg.keep_checkpoints, source)?;
    tracing::info!(
        "wrote checkpoint {} ({} iterations done, policy version {}); `{}` continues from it",
        path.display(),
        state.iteration,
        state.version,
        source.resume_command()
    );
    Ok(())
}

/// One line for a person: what an iteration did.
pub fn describe_iteration(stats: &IterationStats, of: usize) -> String {
    let frames = (stats.episodes as f64 * stats.mean_episode_frames).round();
    format!(
        "iteration {}/{of}: {} episodes ({frames} frames) in {:.1}s; critic loss {:.4}, expert/policy score {:.4}/{:.4}; TRPO KL {:.4} ({} backtracks, {}); {:.2} km, {:.2} collisions, {:.1} off-road frames per episode; update {:.1}s",
        stats.iteration + 1,
        stats.episodes,
        stats.rollout_seconds,
        stats.critic_loss,
        stats.expert_score,
        stats.policy_score,
        stats.trpo.kl,
        stats.trpo.backtracks,
        if stats.trpo.accepted {
            "accepted"
        } else {
            "reverted"
        },
        stats.distance_km,
        stats.collisions,
        stats.offroad_frames,
        stats.critic_seconds + stats.policy_seconds + stats.global_refresh_seconds
    ) + &stats.validation.map_or(String::new(), |v| {
        format!(
            "; validation {:.3} km, {:.1} off-road frames",
            v.distance_km, v.offroad_frames
        )
    })
}

/// Writes a checkpoint of the whole learner state and keeps the newest `keep`.
pub fn checkpoint(dir: &Path, state: &GailState, keep: usize) -> Result<PathBuf, TrainError> {
    crate::checkpoint::save(dir, state, keep).map_err(|e| TrainError::Checkpoint(e.to_string()))
}

/// [`checkpoint`], carrying the rollout source's counters.
fn checkpoint_with(
    dir: &Path,
    state: &GailState,
    keep: usize,
    source: &dyn RolloutSource,
) -> Result<PathBuf, TrainError> {
    crate::checkpoint::save_with(dir, state, keep, source.counters().as_ref())
        .map_err(|e| TrainError::Checkpoint(e.to_string()))
}

/// For `--resume`: the newest valid checkpoint's state and the BC report of the run, with
/// `metrics.jsonl` cut back to the iterations the checkpoint includes. `None` (after a
/// warning) when there is no usable checkpoint, so the run starts afresh.
pub fn resume(
    setup: &Setup,
    dir: &Path,
) -> Result<Option<(GailState, Option<BcReport>)>, TrainError> {
    let found = crate::checkpoint::latest_valid(dir, &setup.cfg)
        .map_err(|e| TrainError::Checkpoint(e.to_string()))?;
    let Some((path, state)) = found else {
        tracing::warn!(
            "asked to resume, but {} holds no valid checkpoint; starting from the beginning",
            dir.join("checkpoints").display()
        );
        return Ok(None);
    };
    // The trunk is re-trained deterministically by setup; the checkpoint's must be that one.
    let same_trunk = match (state.policy.trunk(), &setup.trunk) {
        (Some(a), Some(b)) => a.flat_params() == b.flat_params(),
        (None, None) => true,
        _ => false,
    };
    if !same_trunk {
        return Err(TrainError::Checkpoint(format!(
            "{} holds another camera trunk than this run pre-trains",
            path.display()
        )));
    }
    tracing::info!(
        "resuming from {}: {} iterations done, policy version {}",
        path.display(),
        state.iteration,
        state.version
    );
    let bc = std::fs::read(dir.join("bc.json"))
        .ok()
        .and_then(|b| serde_json::from_slice::<BcReport>(&b).ok());
    truncate_metrics_log(dir, state.iteration)?;
    Ok(Some((state, bc)))
}

/// Keeps only the lines of `metrics.jsonl` of iterations before `iterations` (a resumed run
/// rewrites the later ones).
fn truncate_metrics_log(dir: &Path, iterations: usize) -> Result<(), TrainError> {
    let path = dir.join("metrics.jsonl");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(());
    };
    let kept: String = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v["iteration"].as_u64())
                .is_some_and(|i| (i as usize) < iterations)
        })
        .map(|l| format!("{l}\n"))
        .collect();
    write_atomic(&path, kept.as_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `policy` driven on `seeds` in `world` as training's evaluations drive it, and the
    /// experts' mean distance on the same episodes.
    fn drive(
        policy: &Policy<f64>,
        actions: crate::config::EvalActions,
        world: &magail_sim::SimConfig,
        track: &Arc<magail_sim::Tracks>,
        seeds: &[u64],
    ) -> (EvalReport, f64) {
        let reference = expert_frames(world, track, seeds).expect("experts");
        let experts_km = magail_sim::metrics::score(&reference, &reference)
            .emergent
            .distance_km;
        let (report, _) = evaluate_episodes(
            "check",
            Agent::Policy(policy),
            actions,
            world,
            track,
            seeds,
            &reference,
        )
        .expect("eval");
        (report, experts_km)
    }

    fn opts(algo: Algo, dir: &Path) -> TrainOptions {
        TrainOptions {
            algo,
            run_dir: dir.to_path_buf(),
            demos: None,
            no_reward_aug: false,
            no_local_memory: false,
            no_global_memory: false,
            resume: false,
        }
    }

    /// `[global_memory] layouts`: setup drives the memory's demos on those tracks (seeded,
    /// apart from the training demos), and the memory MA-GAIL pretrains with is written from
    /// them, so it is another memory than the default's.
    #[test]
    fn a_global_memory_from_other_layouts_is_written_from_their_demos() {
        let base = tempfile::tempdir().expect("tmp");
        let mut cfg = TrainConfig::preset("tiny").expect("tiny");
        cfg.global_memory.layouts = vec!["oval".into()];
        cfg.global_memory.demos_per_style = 2;
        let o = opts(Algo::MaGail, &base.path().join("mem"));
        let s = setup(cfg.clone(), &o, &mut |_| {}).expect("setup");
        assert_eq!(s.data.memory.len(), 2 * Style::ALL.len());
        for m in &s.data.memory {
            assert!(
                s.data.episodes.iter().all(|e| e.obs != m.obs),
                "a memory demo is a training demo"
            );
        }
        let again = setup(cfg.clone(), &o, &mut |_| {}).expect("setup again");
        assert!(
            s.data
                .memory
                .iter()
                .zip(&again.data.memory)
                .all(|(a, b)| a.obs == b.obs),
            "seeded"
        );
        let default = setup(
            TrainConfig::preset("tiny").expect("tiny"),
            &opts(Algo::MaGail, &base.path().join("default")),
            &mut |_| {},
        )
        .expect("setup default");
        assert!(default.data.memory.is_empty());
        let memory_of = |s: &Setup, dir: &str| {
            let (p, _) = pretrain(s, &base.path().join(dir), &mut |_| {}).expect("bc");
            p.global_memory().cloned().expect("an M^G")
        };
        assert_ne!(memory_of(&s, "mem"), memory_of(&default, "default"));
    }

    /// `[model] global_read = "stateless"` reaches the policy MA-GAIL trains, its checkpoints
    /// and config.json, and changes what it learns; methods without a global memory resolve
    /// the same config to the recurrent default (one config serves a whole report).
    #[test]
    fn a_stateless_global_read_is_trained_saved_and_only_for_ma_gail() {
        use magail_model::config::GlobalRead;
        let base = tempfile::tempdir().expect("tmp");
        let mut cfg = TrainConfig::preset("tiny").expect("tiny");
        cfg.gail.iterations = 2;
        cfg.checkpoint_every = 1;
        let load = |dir: &Path, iteration: usize| -> Policy<f64> {
            let bytes = std::fs::read(crate::checkpoint::checkpoint_path(dir, iteration))
                .expect("checkpoint");
            Snapshot::from_bytes(&bytes)
                .expect("snapshot")
                .load_policy()
                .expect("policy")
        };
        let recurrent = opts(Algo::MaGail, &base.path().join("recurrent"));
        train(cfg.clone(), &recurrent, &mut |_| {}).expect("recurrent run");
        cfg.model.global_read = GlobalRead::Stateless;
        let stateless = opts(Algo::MaGail, &base.path().join("stateless"));
        train(cfg.clone(), &stateless, &mut |_| {}).expect("stateless run");
        let written: TrainConfig = serde_json::from_slice(
            &std::fs::read(stateless.run_dir.join("config.json")).expect("config.json"),
        )
        .expect("config.json parses");
        assert_eq!(written.model.global_read, GlobalRead::Stateless);
        let (a, b) = (load(&recurrent.run_dir, 2), load(&stateless.run_dir, 2));
        assert_eq!(a.config().global_read, GlobalRead::Recurrent);
        assert_eq!(b.config().global_read, GlobalRead::Stateless);
        assert_ne!(
            a.flat_params(),
            b.flat_params(),
            "the read changes what is learned"
        );
        for (algo, no_global) in [
            (Algo::Bc, false),
            (Algo::GailGru, false),
            (Algo::MaGail, true),
        ] {
            let r = cfg.clone().for_algo(algo, false, false, no_global);
            assert_eq!(r.model.global_read, GlobalRead::Recurrent, "{algo:?}");
            assert_eq!(r.validate_resolved(), Ok(()), "{algo:?}");
        }
    }

    #[test]
    fn every_algorithm_and_ablation_trains_on_the_tiny_preset() {
        let base = tempfile::tempdir().expect("tmp");
        let mut cases: Vec<TrainOptions> = Algo::all()
            .into_iter()
            .map(|a| opts(a, &base.path().join(a.name())))
            .collect();
        for (k, (ra, l, g)) in [
            (true, false, false),
            (false, true, false),
            (false, false, true),
        ]
        .into_iter()
        .enumerate()
        {
            let mut o = opts(Algo::MaGail, &base.path().join(format!("ablation{k}")));
            o.no_reward_aug = ra;
            o.no_local_memory = l;
            o.no_global_memory = g;
            cases.push(o);
        }
        for o in &cases {
            let cfg = TrainConfig::preset("tiny").expect("tiny");
            let mut events = 0;
            let summary = train(cfg, o, &mut |_| events += 1)
                .unwrap_or_else(|e| panic!("{}: {e}", variant_name(o)));
            assert!(events > 0);
            assert_eq!(summary.eval.episodes, 3, "{}", summary.variant);
            for (q, v) in &summary.eval.kl {
                assert!(
                    v.is_finite() && *v >= 0.0,
                    "{} KL {q} = {v}",
                    summary.variant
                );
            }
            assert!(o.run_dir.join("eval.json").exists() && o.run_dir.join("demos.bin").exists());
            if o.algo.is_gail() {
                assert_eq!(summary.iterations, 2);
                let log =
                    std::fs::read_to_string(o.run_dir.join("metrics.jsonl")).expect("metrics");
                assert_eq!(log.lines().count(), 2);
                // The same iterations as TensorBoard events: the version record + 2 events.
                let events = std::fs::read_dir(&o.run_dir)
                    .expect("run dir")
                    .filter_map(|e| e.ok())
                    .find(|e| {
                        e.file_name()
                            .to_string_lossy()
                            .starts_with("events.out.tfevents.")
                    })
                    .expect("a TensorBoard event file in the run directory");
                let bytes = std::fs::read(events.path()).expect("events");
                let mut records = 0;
                let mut at = 0;
                while at + 12 <= bytes.len() {
                    let mut len = [0u8; 8];
                    len.copy_from_slice(&bytes[at..at + 8]);
                    at += 12 + u64::from_le_bytes(len) as usize + 4;
                    records += 1;
                }
                assert_eq!((records, at), (3, bytes.len()), "TFRecord framing");
                for line in log.lines() {
                    let v: serde_json::Value = serde_json::from_str(line).expect("json line");
                    assert!(
                        v["critic_loss"].as_f64().is_some_and(f64::is_finite),
                        "{line}"
                    );
                    let kl = v["trpo"]["kl"].as_f64().unwrap_or(f64::NAN);
                    assert!(kl <= 1.5 * 0.01 + 1e-12, "accepted KL {kl}");
                }
                let ckpts = std::fs::read_dir(o.run_dir.join("checkpoints"))
                    .expect("dir")
                    .count();
                assert!((1..=3).contains(&ckpts), "{ckpts} checkpoints");
            }
        }
    }

    /// Drops the wall-clock fields of a metrics line, which legitimately differ between runs.
    fn without_timings(line: &str) -> serde_json::Value {
        let mut v: serde_json::Value = serde_json::from_str(line).expect("json line");
        if let Some(m) = v.as_object_mut() {
            m.retain(|k, _| !k.ends_with("_seconds"));
        }
        v
    }

    /// Train 3 iterations; then "crash" after iteration 1 (newer checkpoints gone, the
    /// newest one cut short, metrics.jsonl still holding the lost iterations) and resume:
    /// the resumed run ends with a byte-identical checkpoint (weights, optimiser moments,
    /// RNG, version), identical per-iteration figures and identical evaluation.
    #[test]
    fn resume_after_a_crash_continues_exactly() {
        // The camera case also checks that a resumed run re-creates the same frozen trunk.
        // The selection case also checks that the best-so-far travels with the checkpoint.
        // The carried case also checks that the BC steps' Adam travels with the checkpoint.
        use crate::config::ObsChoice::{Camera, Features};
        for (algo, obs, select, carried) in [
            (Algo::MaGail, Features, false, false),
            (Algo::InfoGail, Features, false, false),
            (Algo::MaGail, Camera, false, false),
            (Algo::MaGail, Features, true, false),
            (Algo::MaGail, Features, false, true),
        ] {
            let base = tempfile::tempdir().expect("tmp");
            let mut cfg = TrainConfig::preset("tiny")
                .expect("tiny")
                .with_obs(obs, "tiny");
            if carried {
                cfg.gail.bc_adam = crate::config::BcAdam::Carried;
            }
            if select {
                cfg.selection.every = 1;
                cfg.selection.episodes = 2;
            }
            cfg.gail.iterations = 3;
            cfg.checkpoint_every = 1;
            cfg.keep_checkpoints = 3;
            let o = opts(algo, &base.path().join("run"));
            let full = train(cfg.clone(), &o, &mut |_| {}).expect("full run");
            let selected = o.run_dir.join(SELECTED_POLICY);
            let full_selected = std::fs::read(&selected).ok();
            assert_eq!(full_selected.is_some(), select);
            if select {
                // What a lost later iteration might have left: another policy.
                std::fs::write(&selected, b"not the checkpoint's choice").expect("write");
            }
            let ck = o.run_dir.join("checkpoints");
            let final_bytes = std::fs::read(ck.join("ckpt-000003.safetensors")).expect("ckpt 3");
            let full_log = std::fs::read_to_string(o.run_dir.join("metrics.jsonl")).expect("log");
            // The crash: iteration 3's checkpoint never made it, iteration 2's is truncated.
            std::fs::remove_file(ck.join("ckpt-000003.safetensors")).expect("rm");
            let b2 = std::fs::read(ck.join("ckpt-000002.safetensors")).expect("ckpt 2");
            std::fs::write(ck.join("ckpt-000002.safetensors"), &b2[..b2.len() - 100])
                .expect("truncate");
            std::fs::remove_file(o.run_dir.join("eval.json")).expect("rm eval");
            let mut r = o.clone();
            r.resume = true;
            let resumed = train(cfg.clone(), &r, &mut |_| {}).expect("resumed run");
            let again = std::fs::read(ck.join("ckpt-000003.safetensors")).expect("ckpt 3 again");
            crate::checkpoint::same_state(&again, &final_bytes)
                .unwrap_or_else(|e| panic!("{}: final checkpoints differ: {e}", algo.name()));
            let log = std::fs::read_to_string(o.run_dir.join("metrics.jsonl")).expect("log");
            assert_eq!(log.lines().count(), 3, "{log}");
            for (a, b) in full_log.lines().zip(log.lines()) {
                assert_eq!(without_timings(a), without_timings(b));
            }
            let versions: Vec<u64> = log
                .lines()
                .map(|l| without_timings(l)["version"].as_u64().expect("version"))
                .collect();
            assert_eq!(versions, vec![1, 2, 3]);
            assert_eq!(resumed.iterations, 3);
            assert_eq!(
                serde_json::to_value(&resumed.eval.kl).expect("kl"),
                serde_json::to_value(&full.eval.kl).expect("kl")
            );
            assert!(
                resumed.bc.is_some(),
                "the BC report is carried over from bc.json"
            );
            assert_eq!(resumed.selection, full.selection);
            assert_eq!(
                resumed.selection.map(|s| s.candidates.len()),
                select.then_some(4),
                "the BC start and iterations 1-3, each scored once"
            );
            assert_eq!(std::fs::read(&selected).ok(), full_selected);
            if select {
                // Resumed with selection off, the run's result is its last iterate, and the
                // earlier choice is moved aside, so `magail eval --run` scores that iterate.
                let mut off = cfg.clone();
                off.selection.every = 0;
                let last = train(off, &r, &mut |_| {}).expect("resumed without selection");
                assert!(last.selection.is_none());
                assert!(!selected.exists());
                assert!(o.run_dir.join("superseded").join(SELECTED_POLICY).exists());
            }
        }
    }

    /// With `[selection]` the run's result is the candidate the validation episodes rank
    /// first: `eval.json` scores that policy (`selected.safetensors`, the very weights of its
    /// iteration's checkpoint), the metrics lines carry each iterate's validation score, and an
    /// independent evaluation of the chosen policy on the validation seeds reproduces its score.
    #[test]
    fn selection_delivers_the_best_validation_candidate() {
        let (mut discriminating, mut below_floor) = (0, 0);
        for seed in 0..6 {
            let base = tempfile::tempdir().expect("tmp");
            let mut cfg = TrainConfig::preset("tiny").expect("tiny");
            cfg.seed = seed;
            cfg.gail.iterations = 4;
            cfg.checkpoint_every = 1;
            cfg.keep_checkpoints = 10;
            cfg.selection.every = 1;
            cfg.selection.episodes = 3;
            // Odd seeds: a floor at the experts' own distance, which some iterates miss.
            if seed % 2 == 1 {
                cfg.selection.min_distance = 1.0;
            }
            let o = opts(Algo::MaGail, &base.path().join("run"));
            let summary = train(cfg.clone(), &o, &mut |_| {}).expect("run");
            let sel = summary.selection.clone().expect("a selection summary");
            let iterations: Vec<usize> = sel.candidates.iter().map(|c| c.iteration).collect();
            assert_eq!(iterations, vec![0, 1, 2, 3, 4]);
            // The rule, computed independently: of the candidates at or above the distance
            // floor (the default fraction of the experts' distance on the validation
            // episodes), the fewest off-road frames, then the longest distance, then the
            // earliest; below it only the distance counts.
            let resolved = cfg.clone().for_algo(Algo::MaGail, false, false, false);
            let world = resolved.sim.evaluation_world();
            let track = Arc::new(resolved.sim.build_tracks().expect("track"));
            let val_seeds = validation_seeds(seed, 3);
            let experts = expert_frames(&world, &track, &val_seeds).expect("experts");
            let experts_km = magail_sim::metrics::score(&experts, &experts)
                .emergent
                .distance_km;
            let floor = cfg.selection.min_distance * experts_km;
            assert_eq!(sel.min_distance_km, floor);
            let best = sel
                .candidates
                .iter()
                .copied()
                .reduce(|a, b| {
                    let key = |c: &ValidationScore| {
                        let below = c.distance_km < floor;
                        let first = if below {
                            -c.distance_km
                        } else {
                            c.offroad_frames
                        };
                        (below, first, -c.distance_km)
                    };
                    if key(&b) < key(&a) { b } else { a }
                })
                .expect("candidates");
            assert_eq!(sel.chosen, best);
            below_floor += sel
                .candidates
                .iter()
                .filter(|c| c.distance_km < floor)
                .count();
            let log = std::fs::read_to_string(o.run_dir.join("metrics.jsonl")).expect("log");
            let logged: Vec<ValidationScore> = log
                .lines()
                .map(|l| {
                    let v: IterationStats = serde_json::from_str(l).expect("line");
                    v.validation.expect("a validation score on every line")
                })
                .collect();
            assert_eq!(logged, sel.candidates[1..]);

            let bytes = std::fs::read(o.run_dir.join(SELECTED_POLICY)).expect("selected policy");
            let snap = Snapshot::from_bytes(&bytes).expect("snapshot");
            assert_eq!(snap.version, best.version);
            let chosen: Policy<f64> = snap.load_policy().expect("policy");
            let ckpt = std::fs::read(crate::checkpoint::checkpoint_path(
                &o.run_dir,
                best.iteration,
            ))
            .expect("the chosen iteration's checkpoint");
            let at_iteration: Policy<f64> = Snapshot::from_bytes(&ckpt)
                .expect("snapshot")
                .load_policy()
                .expect("policy");
            assert_eq!(chosen.flat_params(), at_iteration.flat_params());
            assert_eq!(chosen.global_memory(), at_iteration.global_memory());

            let score_on =
                |seeds: &[u64]| drive(&chosen, resolved.eval_actions, &world, &track, seeds).0;
            let held_out = score_on(&eval_seeds(seed, resolved.eval_episodes));
            assert_eq!(
                serde_json::to_value(held_out.emergent).expect("json"),
                serde_json::to_value(summary.eval.emergent).expect("json")
            );
            assert_eq!(
                serde_json::to_value(&held_out.kl).expect("json"),
                serde_json::to_value(&summary.eval.kl).expect("json")
            );
            let validation = score_on(&val_seeds);
            assert_eq!(
                ValidationScore::new(best.iteration, best.version, &validation.emergent),
                best
            );
            if best.iteration != 4 {
                discriminating += 1;
            }
        }
        // Otherwise every check above would hold for a run that ignored the choice.
        assert!(
            discriminating > 0,
            "no seed chose an iterate before the last"
        );
        // ... and one that ignored the floor (the rule's cases are `selection`'s unit tests;
        // tiny iterates never leave the road, so here the floor only orders distances).
        assert!(below_floor > 0, "no candidate fell below the floor");
    }

    /// `[selection] start = "anywhere"`: every candidate is scored, and the floor set, on
    /// validation episodes that start anywhere on the loop — an independent evaluation of each
    /// iteration's checkpoint there reproduces its score, and the protocol's start scores the
    /// same checkpoints otherwise.
    #[test]
    fn validation_episodes_start_where_selection_says() {
        let base = tempfile::tempdir().expect("tmp");
        let mut cfg = TrainConfig::preset("tiny").expect("tiny");
        cfg.gail.iterations = 2;
        cfg.checkpoint_every = 1;
        cfg.keep_checkpoints = 10;
        cfg.selection.every = 1;
        cfg.selection.episodes = 4;
        cfg.selection.start = Some(magail_sim::StartPosition::Anywhere);
        let o = opts(Algo::MaGail, &base.path().join("run"));
        let sel = train(cfg.clone(), &o, &mut |_| {})
            .expect("run")
            .selection
            .expect("a selection summary");
        let written: TrainConfig = serde_json::from_slice(
            &std::fs::read(o.run_dir.join("config.json")).expect("config.json"),
        )
        .expect("config.json parses");
        assert_eq!(written.selection.start, cfg.selection.start);
        let resolved = cfg.clone().for_algo(Algo::MaGail, false, false, false);
        let track = Arc::new(resolved.sim.build_tracks().expect("track"));
        let seeds = validation_seeds(resolved.seed, 4);
        let anywhere = resolved.validation_world();
        assert_eq!(anywhere.start, magail_sim::StartPosition::Anywhere);
        let protocol = resolved.sim.evaluation_world();
        let score = |world: &magail_sim::SimConfig, policy: &Policy<f64>, c: &ValidationScore| {
            let (report, experts_km) = drive(policy, resolved.eval_actions, world, &track, &seeds);
            (
                ValidationScore::new(c.iteration, c.version, &report.emergent),
                experts_km,
            )
        };
        let mut moved = 0;
        for c in &sel.candidates {
            let ckpt = std::fs::read(crate::checkpoint::checkpoint_path(&o.run_dir, c.iteration))
                .expect("the iteration's checkpoint");
            let policy: Policy<f64> = Snapshot::from_bytes(&ckpt)
                .expect("snapshot")
                .load_policy()
                .expect("policy");
            let (there, experts_km) = score(&anywhere, &policy, c);
            assert_eq!(&there, c, "iteration {}", c.iteration);
            assert_eq!(sel.min_distance_km, cfg.selection.min_distance * experts_km);
            if score(&protocol, &policy, c).0 != there {
                moved += 1;
            }
        }
        assert_eq!(sel.candidates.len(), 3);
        assert!(moved > 0, "the protocol's start scores them the same");
    }

    /// `[eval] layout`: a run that trains on a mix is measured, and its iterate chosen, on the
    /// named track — the experts' reference, `eval.json`'s policy score and the validation
    /// scores all reproduce there, computed independently — while its demos still drive the mix.
    #[test]
    fn an_eval_layout_measures_and_selects_on_that_track_and_trains_on_the_mix() {
        let base = tempfile::tempdir().expect("tmp");
        let mut mix = TrainConfig::preset("tiny").expect("tiny");
        mix.sim.layouts = vec!["oval".into()];
        mix.gail.iterations = 2;
        mix.selection.every = 1;
        mix.selection.episodes = 3;
        let mut cfg = mix.clone();
        cfg.eval.layout = Some("technical".into());
        let o = opts(Algo::MaGail, &base.path().join("run"));
        let summary = train(cfg.clone(), &o, &mut |_| {}).expect("run");
        assert!(summary.world.contains("technical"), "{}", summary.world);

        let mut technical = magail_sim::SimConfig::default();
        technical.set_layout("technical");
        let world = magail_sim::SimConfig {
            traffic_cars: cfg.sim.traffic_cars,
            episode_frames: cfg.sim.episode_frames,
            ..technical.evaluation_world()
        };
        let resolved = cfg.clone().for_algo(Algo::MaGail, false, false, false);
        assert_eq!(resolved.evaluation_world(), world);
        let track = Arc::new(world.build_tracks().expect("track"));
        let seeds = eval_seeds(cfg.seed, cfg.eval_episodes);
        let reference = expert_frames(&world, &track, &seeds).expect("experts");
        let value = |r: &EvalReport| serde_json::to_value(r.emergent).expect("json");
        assert_eq!(
            value(&summary.experts),
            value(&score("experts", &reference, &reference))
        );
        let selected = std::fs::read(o.run_dir.join(SELECTED_POLICY)).expect("a chosen policy");
        let policy: Policy<f64> = Snapshot::from_bytes(&selected)
            .expect("snapshot")
            .load_policy()
            .expect("policy");
        let (there, _) = drive(&policy, cfg.eval_actions, &world, &track, &seeds);
        assert_eq!(
            value(&there),
            value(&summary.eval),
            "eval.json drove technical"
        );
        let sel = summary.selection.expect("a selection summary");
        let chosen = &sel.chosen;
        let val_seeds = validation_seeds(cfg.seed, 3);
        let (report, experts_km) = drive(&policy, cfg.eval_actions, &world, &track, &val_seeds);
        assert_eq!(
            &ValidationScore::new(chosen.iteration, chosen.version, &report.emergent),
            chosen,
            "validated on technical"
        );
        assert_eq!(sel.min_distance_km, cfg.selection.min_distance * experts_km);

        let demos = |c: TrainConfig, dir: &str| {
            let s =
                setup(c, &opts(Algo::MaGail, &base.path().join(dir)), &mut |_| {}).expect("setup");
            s.data
                .episodes
                .iter()
                .map(|e| e.obs.clone())
                .collect::<Vec<_>>()
        };
        assert_eq!(
            demos(cfg, "a"),
            demos(mix, "b"),
            "the demos still drive the mix"
        );
    }

    /// In-process actors that remember what was published to them.
    #[derive(Default)]
    struct Recording {
        published: Vec<(u64, Vec<f64>, bool)>,
    }

    impl RolloutSource for Recording {
        fn publish(&mut self, state: &GailState, last: bool) -> Result<(), TrainError> {
            let entry = (state.version, state.policy.flat_params(), last);
            self.published.push(entry);
            Ok(())
        }
        fn collect(
            &mut self,
            state: &GailState,
            setup: &Setup,
        ) -> Result<Option<Vec<Trajectory>>, TrainError> {
            InProcessActors.collect(state, setup)
        }
        fn stop_requested(&self) -> bool {
            false
        }
        fn finished(&mut self, _: usize) {}
    }

    /// The loop publishes every iterate to the actors and, once training is over, the run's
    /// result: the chosen policy (the one the service's Evaluate requests then score).
    #[test]
    fn the_last_publication_is_the_chosen_policy() {
        for seed in 0..6 {
            let base = tempfile::tempdir().expect("tmp");
            let mut cfg = TrainConfig::preset("tiny").expect("tiny");
            cfg.seed = seed;
            cfg.gail.iterations = 4;
            cfg.selection.every = 1;
            cfg.selection.episodes = 3;
            let o = opts(Algo::MaGail, &base.path().join("run"));
            let mut source = Recording::default();
            let Outcome::Finished(summary) = run(cfg, &o, &mut source, &mut |_| {}).expect("run")
            else {
                panic!("the run was not stopped");
            };
            let chosen = summary.selection.expect("selection").chosen;
            let versions: Vec<(u64, bool)> =
                source.published.iter().map(|(v, _, l)| (*v, *l)).collect();
            let mut expected: Vec<(u64, bool)> = (1..=4).map(|v| (v, false)).collect();
            expected.push((chosen.version, true));
            assert_eq!(versions, expected, "seed {seed}");
            // The chosen iterate was published before as the policy of its version.
            let (_, first, _) = &source.published[chosen.version as usize - 1];
            let (_, last, _) = &source.published[4];
            assert_eq!(first, last);
            if chosen.iteration != 4 {
                return;
            }
        }
        panic!("no seed chose an iterate before the last");
    }

    /// A crash after BC but before the first periodic checkpoint: the BC-pretrained policy
    /// was checkpointed as version 0, so `--resume` skips BC and ends exactly where an
    /// uninterrupted run ends.
    #[test]
    fn resume_after_bc_skips_bc() {
        // With a GAIL exploration scale too: the BC start is saved before it is applied, and a
        // resume from the BC start applies it once, so both runs end in the same state.
        for scale in [1.0, 0.5] {
            resume_after_bc_skips_bc_with(scale);
        }
    }

    fn resume_after_bc_skips_bc_with(scale: f64) {
        let base = tempfile::tempdir().expect("tmp");
        let mut cfg = TrainConfig::preset("tiny").expect("tiny");
        cfg.gail.iterations = 2;
        cfg.checkpoint_every = 2;
        cfg.gail.exploration_scale = scale;
        let o = opts(Algo::MaGail, &base.path().join("run"));
        train(cfg.clone(), &o, &mut |_| {}).expect("full run");
        let ck = o.run_dir.join("checkpoints");
        let final_bytes = std::fs::read(ck.join("ckpt-000002.safetensors")).expect("ckpt 2");
        // The crash: during iteration 1, so only the post-BC checkpoint exists.
        std::fs::remove_file(ck.join("ckpt-000002.safetensors")).expect("rm");
        assert!(
            ck.join("ckpt-000000.safetensors").exists(),
            "post-BC checkpoint"
        );
        std::fs::remove_file(o.run_dir.join("eval.json")).expect("rm eval");
        let mut r = o.clone();
        r.resume = true;
        let mut stages = Vec::new();
        let resumed = train(cfg, &r, &mut |p| {
            if let Progress::Stage(s) = p {
                stages.push(s)
            }
        })
        .expect("resumed run");
        assert!(
            !stages.contains(&"behavioural cloning"),
            "BC ran again: {stages:?}"
        );
        let again = std::fs::read(ck.join("ckpt-000002.safetensors")).expect("ckpt 2 again");
        crate::checkpoint::same_state(&again, &final_bytes).expect("same final state");
        assert_eq!(resumed.iterations, 2);
        assert!(resumed.bc.is_some());
    }

    /// The exploration scale multiplies σ and leaves the means alone.
    #[test]
    fn the_exploration_scale_multiplies_sigma_only() {
        use magail_model::policy::GaussianPolicy;
        let cfg = TrainConfig::preset("tiny").expect("tiny");
        let mut p = magail_model::nets::Policy::<f64>::new(&cfg.model);
        let before = p.log_std().clone();
        let sb = magail_model::SeqBatch::episode(nalgebra::DMatrix::from_fn(
            cfg.model.obs_dim(),
            5,
            |i, t| ((i + t) as f64 * 0.1).sin(),
        ));
        let (mu, _) = GaussianPolicy::forward(&p, &sb);
        scale_exploration(&mut p, 0.5);
        for (a, b) in p.log_std().iter().zip(before.iter()) {
            assert!((a.exp() / b.exp() - 0.5).abs() < 1e-12);
        }
        assert_eq!(GaussianPolicy::forward(&p, &sb).0, mu);
    }

    /// The camera observation: the trunk is pre-trained in setup, the demo frames are cached
    /// as its outputs, GAIL iterations leave the trunk bit-identical while they move the
    /// policy, and checkpoints and f32 actor snapshots carry it.
    #[test]
    fn camera_runs_keep_the_pretrained_trunk_frozen() {
        let base = tempfile::tempdir().expect("tmp");
        let cfg = TrainConfig::preset("tiny")
            .expect("tiny")
            .with_obs(crate::config::ObsChoice::Camera, "tiny");
        let o = opts(Algo::MaGail, &base.path().join("ma"));
        let s = setup(cfg.clone(), &o, &mut |_| {}).expect("setup");
        let spec = s.cfg.model.trunk.clone().expect("trunk spec");
        let trunk = s.trunk.clone().expect("pre-trained trunk");
        assert_eq!(s.data.episodes[0].obs.nrows(), spec.out_dim());
        assert!(o.run_dir.join("trunk.json").exists());
        let fresh = magail_model::trunk::Trunk::<f64>::new(&spec, s.cfg.model.seed);
        assert_ne!(
            trunk.flat_params(),
            fresh.flat_params(),
            "pre-training moved it"
        );
        let (policy, _) = pretrain(&s, &o.run_dir, &mut |_| {}).expect("bc");
        let before = policy.trunk().expect("policy trunk").flat_params();
        assert_eq!(before, trunk.flat_params());
        let theta0 = policy.flat_params();
        let mut state = GailState::new(policy, &s.cfg);
        for _ in 0..2 {
            let trajs = InProcessActors
                .collect(&state, &s)
                .expect("rollouts")
                .expect("episodes");
            gail_update(&mut state, &s.data, &s.cfg, &trajs);
        }
        let after = state.policy.trunk().expect("trunk").flat_params();
        assert!(
            before
                .iter()
                .zip(&after)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "the frozen trunk changed during GAIL"
        );
        assert_ne!(state.policy.flat_params(), theta0, "GAIL moved the policy");
        let bytes = crate::checkpoint::encode(&state).expect("encode");
        let back = crate::checkpoint::decode(&bytes, &s.cfg).expect("decode");
        assert_eq!(back.policy.trunk().expect("trunk").flat_params(), after);
        let actor: Policy<f32> = Snapshot::from_policy(&state.policy, 3)
            .into_f32()
            .to_bytes()
            .and_then(|b| Snapshot::from_bytes(&b))
            .and_then(|s| s.load_policy())
            .expect("f32 snapshot");
        assert_eq!(actor.trunk().expect("actor trunk").spec, spec);
        // SG and MR have no policy to put a trunk in front of.
        let e = setup(cfg, &opts(Algo::SG, &base.path().join("sg")), &mut |_| {})
            .expect_err("sg on camera");
        assert!(e.to_string().contains("features"), "{e}");
    }

    #[test]
    fn every_neural_method_trains_on_the_camera_observation() {
        let base = tempfile::tempdir().expect("tmp");
        let mut cases: Vec<TrainOptions> = [Algo::Bc, Algo::GailGru, Algo::InfoGail]
            .iter()
            .map(|&a| opts(a, &base.path().join(a.name())))
            .collect();
        let mut abl = opts(Algo::MaGail, &base.path().join("no-ra"));
        abl.no_reward_aug = true;
        cases.push(abl);
        for o in &cases {
            let cfg = TrainConfig::preset("tiny")
                .expect("tiny")
                .with_obs(crate::config::ObsChoice::Camera, "tiny");
            let summary =
                train(cfg, o, &mut |_| {}).unwrap_or_else(|e| panic!("{}: {e}", variant_name(o)));
            assert_eq!(summary.eval.episodes, 3, "{}", summary.variant);
            assert!(
                summary.eval.kl.values().all(|v| v.is_finite() && *v >= 0.0),
                "{}",
                summary.variant
            );
        }
    }

    #[test]
    fn a_demo_file_from_another_world_is_refused() {
        let dir = tempfile::tempdir().expect("tmp");
        let other = magail_sim::SimConfig {
            traffic_cars: 3,
            episode_frames: 16,
            ..magail_sim::SimConfig::default()
        };
        let set = generate(&other, &Style::ALL, 1, 0, |_| {}).expect("demos");
        let path = dir.path().join("other.bin");
        set.save(&path).expect("save");
        let mut o = opts(Algo::Bc, &dir.path().join("run"));
        o.demos = Some(path);
        let e = train(TrainConfig::preset("tiny").expect("tiny"), &o, &mut |_| {})
            .expect_err("mismatch");
        assert!(e.to_string().contains("another simulator config"), "{e}");
    }
}
