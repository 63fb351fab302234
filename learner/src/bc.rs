//! Behavioural cloning with a held-out validation split and early stopping.

use crate::config::{BcConfig, Precision};
use crate::data::{ExpertData, shuffle};
use magail_model::Rng;
use magail_model::memory::BuildPrefix;
use magail_model::nets::{GlobalBuild, Policy};
use magail_model::optim::{Adam, clip_grad_norm};
use magail_model::params::ModuleExt;
use magail_model::policy::{GaussianPolicy, SeqBatch, bc_nll_sharded};
use magail_model::real::Real;
use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// What BC did.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct BcReport {
    pub epochs: usize,
    pub best_epoch: usize,
    pub train_nll: Vec<f64>,
    pub val_nll: Vec<f64>,
    pub seconds: f64,
    /// MA-GAIL: whole builds of M^G the minibatch steps trained through (one per minibatch,
    /// or one per `bc.global_build_reuse` minibatches); 0 for the other policies.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub global_builds: usize,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

/// Episodes `idx` as one lockstep batch (all episodes must have the same length), with a
/// one-hot code per sequence when the policy takes one.
pub fn episode_batch(
    data: &ExpertData,
    idx: &[usize],
    code_dim: usize,
    codes: &[usize],
) -> (SeqBatch<f64>, DMatrix<f64>) {
    let steps = data.episodes[idx[0]].obs.ncols();
    let batch = idx.len();
    let dim = data.episodes[idx[0]].obs.nrows();
    let mut obs = DMatrix::zeros(dim, steps * batch);
    let mut act = DMatrix::zeros(3, steps * batch);
    for (b, &i) in idx.iter().enumerate() {
        let e = &data.episodes[i];
        for t in 0..steps.min(e.obs.ncols()) {
            obs.column_mut(t * batch + b).copy_from(&e.obs.column(t));
            act.column_mut(t * batch + b)
                .copy_from(&e.actions.column(t));
        }
    }
    let mut sb = SeqBatch::new(obs, steps, batch);
    if code_dim > 0 {
        let code = DMatrix::from_fn(code_dim, batch, |k, b| {
            if codes.get(b) == Some(&k) { 1.0 } else { 0.0 }
        });
        sb = sb.with_code(code);
    }
    (sb, act)
}

/// Single frames `(episode, frame)` as a batch of one-step sequences (feed-forward policies).
pub fn frame_batch(
    data: &ExpertData,
    pairs: &[(usize, usize)],
    code_dim: usize,
    codes: &[usize],
) -> (SeqBatch<f64>, DMatrix<f64>) {
    let dim = data.episodes[pairs[0].0].obs.nrows();
    let n = pairs.len();
    let mut obs = DMatrix::zeros(dim, n);
    let mut act = DMatrix::zeros(3, n);
    for (k, &(e, t)) in pairs.iter().enumerate() {
        obs.column_mut(k).copy_from(&data.episodes[e].obs.column(t));
        act.column_mut(k)
            .copy_from(&data.episodes[e].actions.column(t));
    }
    let mut sb = SeqBatch::new(obs, 1, n);
    if code_dim > 0 {
        sb = sb.with_code(DMatrix::from_fn(code_dim, n, |k, b| {
            if codes.get(b) == Some(&k) { 1.0 } else { 0.0 }
        }));
    }
    (sb, act)
}

/// One latent code per sequence for InfoGAIL policies (all zero when the policy takes none;
/// then no random number is drawn).
pub(crate) fn random_codes(n: usize, code_dim: usize, rng: &mut Rng) -> Vec<usize> {
    (0..n)
        .map(|_| if code_dim > 0 { rng.below(code_dim) } else { 0 })
        .collect()
}

/// The episodes `idx` as lockstep batches of `batch` episodes, in order, each with a fresh
/// code per sequence (drawn when the batch is produced).
fn episode_batches<'a>(
    data: &'a ExpertData,
    idx: &'a [usize],
    batch: usize,
    code_dim: usize,
    rng: &'a mut Rng,
) -> impl Iterator<Item = (SeqBatch<f64>, DMatrix<f64>)> + 'a {
    idx.chunks(batch.max(1)).map(move |chunk| {
        let codes = random_codes(chunk.len(), code_dim, rng);
        episode_batch(data, chunk, code_dim, &codes)
    })
}

/// BC's global-read dropout (`bc.global_read_dropout` = `p`): marks every frame of the parts
/// as reading M^G or not (dropped with probability `p`, one draw from `rng` per frame, in
/// order). With `p` = 0 nothing is drawn or marked, so the run is the one without dropout.
pub(crate) fn drop_global_reads(
    parts: Vec<(SeqBatch<f64>, DMatrix<f64>)>,
    p: f64,
    rng: &mut Rng,
) -> Vec<(SeqBatch<f64>, DMatrix<f64>)> {
    if p <= 0.0 {
        return parts;
    }
    parts
        .into_iter()
        .map(|(sb, act)| {
            let keep = (0..sb.len()).map(|_| rng.uniform() >= p).collect();
            (sb.with_global_keep(keep), act)
        })
        .collect()
}

/// One minibatch as `shards` near-equal parts of its sequences (episodes, or single frames
/// for feed-forward policies), each with its slice of the codes: the unit of BC's data
/// parallelism. `items` and `codes` have one entry per sequence.
pub(crate) fn sharded<I: Copy>(
    items: &[I],
    codes: &[usize],
    shards: usize,
    build: impl Fn(&[I], &[usize]) -> (SeqBatch<f64>, DMatrix<f64>),
) -> Vec<(SeqBatch<f64>, DMatrix<f64>)> {
    let per = items.len().div_ceil(shards.max(1)).max(1);
    items
        .chunks(per)
        .zip(codes.chunks(per))
        .map(|(part, c)| build(part, c))
        .collect()
}

/// Per batch, the policy's means (forward passes only, in parallel; results in batch order).
fn par_means(policy: &Policy<f64>, batches: &[(SeqBatch<f64>, DMatrix<f64>)]) -> Vec<DMatrix<f64>> {
    batches
        .par_iter()
        .map(|(sb, _)| policy.forward(sb).0)
        .collect()
}

fn mean_nll(
    policy: &mut Policy<f64>,
    data: &ExpertData,
    idx: &[usize],
    batch: usize,
    code_dim: usize,
    rng: &mut Rng,
) -> f64 {
    if idx.is_empty() {
        return f64::NAN;
    }
    let batches: Vec<_> = episode_batches(data, idx, batch, code_dim, rng).collect();
    let means = par_means(policy, &batches);
    let mut total = 0.0;
    let mut frames = 0.0;
    for ((sb, act), means) in batches.iter().zip(&means) {
        let lp = magail_model::gaussian::log_prob(means, policy.log_std(), act);
        let nll = -lp.iter().fold(0.0, |s, v| s + *v) / sb.len().max(1) as f64;
        total += nll * sb.len() as f64;
        frames += sb.len() as f64;
    }
    total / frames
}

/// log σ is never refitted below this (σ ≈ 0.007): a near-deterministic expert dimension must
/// not make the Gaussian degenerate.
const MIN_LOG_STD: f64 = -5.0;

/// Sets the state-independent log σ to its maximum-likelihood value given the current means:
/// per action dimension, the log of the RMS residual over the episodes `idx`. Returns the new
/// log σ. Why: with whole-episode minibatches a recurrent policy takes only tens of Adam steps
/// per epoch, and log σ moves by about the step size per step, so it lags far behind the fit
/// of the means; the stochastic rollouts that GAIL starts from are then dominated by noise,
/// and noise on the clamped pedals is net braking (the car crawls).
pub fn refit_log_std(
    policy: &mut Policy<f64>,
    data: &ExpertData,
    idx: &[usize],
    batch: usize,
    code_dim: usize,
    rng: &mut Rng,
) -> Vec<f64> {
    let act_dim = policy.act_dim();
    let mut sq = vec![0.0; act_dim];
    let mut n = 0.0;
    let batches: Vec<_> = episode_batches(data, idx, batch, code_dim, rng).collect();
    let all_means = par_means(policy, &batches);
    for ((sb, act), means) in batches.iter().zip(&all_means) {
        for (col_m, col_a) in means.column_iter().zip(act.column_iter()) {
            for j in 0..act_dim {
                let r = col_a[j] - col_m[j];
                sq[j] += r * r;
            }
        }
        n += sb.len() as f64;
    }
    let mut theta = policy.flat_params();
    let log_std: Vec<f64> = sq
        .iter()
        .map(|s| (0.5 * (s / n.max(1.0)).ln()).max(MIN_LOG_STD))
        .collect();
    if n == 0.0 || log_std.iter().any(|v| !v.is_finite()) {
        return policy.log_std().iter().copied().collect();
    }
    // log σ is the last `act_dim` entries of θ (GaussianPolicy invariant).
    let tail = theta.len() - act_dim;
    theta[tail..].copy_from_slice(&log_std);
    let _ = policy.set_flat_params(&theta);
    log_std
}

/// Trains `policy` to maximise the likelihood of the expert actions; keeps the parameters of
/// the epoch with the best validation loss. InfoGAIL policies get a random code per episode.
/// What behavioural cloning reports as it goes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BcEvent {
    /// Minibatch `step` of `steps` of epoch `epoch` (of at most `epochs`) is about to run.
    Minibatch {
        epoch: usize,
        epochs: usize,
        step: usize,
        steps: usize,
    },
    /// Epoch `epoch` ended with these mean negative log-likelihoods.
    Epoch {
        epoch: usize,
        epochs: usize,
        train_nll: f64,
        val_nll: f64,
    },
}

pub fn behavioural_cloning(
    policy: &mut Policy<f64>,
    data: &ExpertData,
    cfg: &BcConfig,
    precision: Precision,
    seed: u64,
    mut on_event: impl FnMut(BcEvent),
) -> BcReport {
    let started = std::time::Instant::now();
    let (train, val) = data.split(cfg.val_fraction, seed);
    let code_dim = policy.config().code_dim;
    let mut rng = Rng::new(seed ^ 0xBC);
    let mut opt = Adam::new(policy.num_params(), cfg.lr);
    let mut report = BcReport::default();
    // The best epoch's parameters and the global memory its validation loss was measured
    // with: M^G is built by the encoder and write controller of θ but is not part of θ, so a
    // restore of θ alone would pair the best encoder with the last epoch's memory.
    let mut best = (f64::INFINITY, policy.flat_params(), 0);
    let mut best_global = policy.global_memory().cloned();
    let mut order = train.clone();
    let global = policy.config().use_global
        && policy.config().kind == magail_model::config::PolicyKind::Magail;
    let feed_forward = policy.config().kind == magail_model::config::PolicyKind::Mlp;
    // Under `[learner] precision = "f32"` a recurrent policy's passes run at f32, as its
    // TRPO passes and GAIL-stage BC steps do; MLP policies keep f64 (their BC is cheap).
    let mut passes32 = (precision == Precision::F32 && !feed_forward)
        .then(|| crate::shards32::policy_f32(policy))
        .flatten();
    let reuse = cfg.global_build_reuse.max(1);
    for epoch in 0..cfg.epochs {
        shuffle(&mut order, &mut rng);
        let mut epoch_loss = 0.0;
        let mut frames = 0.0;
        // Feed-forward policies learn from shuffled frames (many small steps); recurrent ones
        // from whole episodes, since every sequence must start at an episode start.
        let shards = cfg.shards.max(1);
        // Each epoch's first minibatch makes a whole build (`bc.global_build_reuse`).
        let mut reused64: Option<ReusedBuild<f64>> = None;
        let mut reused32: Option<ReusedBuild<f32>> = None;
        let minibatches: Vec<Vec<(SeqBatch<f64>, DMatrix<f64>)>> = if feed_forward {
            let mut pairs: Vec<(usize, usize)> = order
                .iter()
                .flat_map(|&e| (0..data.episodes[e].obs.ncols()).map(move |t| (e, t)))
                .collect();
            shuffle(&mut pairs, &mut rng);
            pairs
                .chunks(cfg.frame_batch.max(1))
                .map(|c| {
                    let codes = random_codes(c.len(), code_dim, &mut rng);
                    sharded(c, &codes, shards, |part, codes| {
                        frame_batch(data, part, code_dim, codes)
                    })
                })
                .collect()
        } else {
            order
                .chunks(cfg.batch_episodes.max(1))
                .map(|chunk| {
                    let codes = random_codes(chunk.len(), code_dim, &mut rng);
                    let parts = sharded(chunk, &codes, shards, |part, codes| {
                        episode_batch(data, part, code_dim, codes)
                    });
                    let p = if global { cfg.global_read_dropout } else { 0.0 };
                    drop_global_reads(parts, p, &mut rng)
                })
                .collect()
        };
        let steps = minibatches.len();
        for (step, parts) in minibatches.into_iter().enumerate() {
            on_event(BcEvent::Minibatch {
                epoch,
                epochs: cfg.epochs,
                step,
                steps,
            });
            let (loss, mut grad) = match &mut passes32 {
                Some(p32) => {
                    // θ (Adam's and the log σ refit's) is f64; the f32 copy follows it.
                    let theta: Vec<f32> = policy.flat_params().iter().map(|&v| v as f32).collect();
                    let _ = p32.set_flat_params(&theta);
                    let parts: Vec<(SeqBatch<f32>, DMatrix<f32>)> = parts
                        .iter()
                        .map(|(sb, a)| (sb.cast(), a.map(|v| v as f32)))
                        .collect();
                    let build = (global, reuse, &mut reused32, &mut report.global_builds);
                    let (loss, grad) =
                        minibatch_nll_grad(p32, &parts, build, (data, &train), &mut rng);
                    (
                        f64::from(loss),
                        grad.iter().map(|&g| f64::from(g)).collect(),
                    )
                }
                None => {
                    let build = (global, reuse, &mut reused64, &mut report.global_builds);
                    minibatch_nll_grad(policy, &parts, build, (data, &train), &mut rng)
                }
            };
            if !loss.is_finite() {
                continue;
            }
            clip_grad_norm(&mut grad, cfg.grad_clip);
            let mut theta = policy.flat_params();
            opt.step(&mut theta, &grad);
            let _ = policy.set_flat_params(&theta);
            let len: usize = parts.iter().map(|(sb, _)| sb.len()).sum();
            epoch_loss += loss * len as f64;
            frames += len as f64;
        }
        if global {
            let (gobs, n) = data.global_batch_of(&train, policy.config(), &mut rng);
            policy.rebuild_global(&gobs, n);
        }
        let train_nll = epoch_loss / frames.max(1.0);
        if cfg.refit_log_std {
            refit_log_std(policy, data, &train, cfg.batch_episodes, code_dim, &mut rng);
        }
        let val_nll = if val.is_empty() {
            train_nll
        } else {
            mean_nll(policy, data, &val, cfg.batch_episodes, code_dim, &mut rng)
        };
        report.train_nll.push(train_nll);
        report.val_nll.push(val_nll);
        report.epochs = epoch + 1;
        on_event(BcEvent::Epoch {
            epoch,
            epochs: cfg.epochs,
            train_nll,
            val_nll,
        });
        if val_nll < best.0 {
            best = (val_nll, policy.flat_params(), epoch);
            best_global = policy.global_memory().cloned();
        } else if epoch + 1 >= cfg.min_epochs.unwrap_or(0) && epoch >= best.2 + cfg.patience {
            break;
        }
    }
    if best.0.is_finite() {
        let _ = policy.set_flat_params(&best.1);
        if let (Some(saved), Some(mem)) = (best_global, policy.global_memory_mut()) {
            *mem = saved;
        }
    }
    report.best_epoch = best.2;
    report.seconds = started.elapsed().as_secs_f64();
    report
}

/// One minibatch's mean NLL and its gradient by `policy`, in the policy's own precision.
/// MA-GAIL with a global memory also trains the global write controller: M^G is rebuilt with
/// gradient over a truncated window of its last writes (the expert episodes for the build are
/// drawn from the training split `pool` by `rng`, in either precision alike) — or, while the
/// last build has served fewer than `reuse` minibatches, only that window is rerun from the
/// state the build reached before it (no draw).
fn minibatch_nll_grad<T: Real>(
    policy: &mut Policy<T>,
    parts: &[(SeqBatch<T>, DMatrix<T>)],
    (global, reuse, reused, builds): (bool, usize, &mut Option<ReusedBuild<T>>, &mut usize),
    (data, pool): (&ExpertData, &[usize]),
    rng: &mut Rng,
) -> (T, Vec<T>) {
    match (global, policy) {
        (true, Policy::Magail(p)) => {
            if let Some(r) = reused.as_mut().filter(|r| r.uses < reuse) {
                r.uses += 1;
                let build = GlobalBuild::FromPrefix {
                    prefix: &r.prefix,
                    window_obs: &r.window_obs,
                };
                let (loss, grad, _) = p.bc_nll_through_build(parts, build);
                return (loss, grad);
            }
            let (gobs, n) = data.global_batch_of(pool, &p.cfg, rng);
            let gobs = gobs.map(T::c);
            let window = p.cfg.bptt_window.min(8);
            *builds += 1;
            if reuse <= 1 {
                return p.bc_nll_with_build_sharded(parts, &gobs, n, window);
            }
            let build = GlobalBuild::Full {
                expert_obs: &gobs,
                n_demos: n,
                window,
                keep_prefix: true,
            };
            let (loss, grad, prefix) = p.bc_nll_through_build(parts, build);
            *reused = prefix.map(|prefix| ReusedBuild {
                window_obs: window_columns(
                    &gobs,
                    prefix.demos(),
                    prefix.first(),
                    prefix.frames_per_demo(),
                ),
                prefix,
                uses: 1,
            });
            (loss, grad)
        }
        (_, p) => bc_nll_sharded(p, parts),
    }
}

/// A build's untraced head kept for the next minibatches (`bc.global_build_reuse`), with the
/// observations of the frames its traced tail writes and the minibatches it has served.
struct ReusedBuild<T: Real> {
    prefix: BuildPrefix<T>,
    window_obs: DMatrix<T>,
    uses: usize,
}

/// The columns of `obs` (`n` demos of `len` frames side by side) that a build's steps
/// `first..len` write, in [`GlobalBuild::FromPrefix`]'s layout: demo `b`'s step `first + t`
/// in column `b · (len − first) + t`.
fn window_columns<T: Real>(obs: &DMatrix<T>, n: usize, first: usize, len: usize) -> DMatrix<T> {
    let w = len - first;
    let mut out = DMatrix::zeros(obs.nrows(), n * w);
    for b in 0..n {
        out.columns_mut(b * w, w)
            .copy_from(&obs.columns(b * len + first, w));
    }
    out
}

/// Columns of `m` at `idx`.
pub fn select_columns(m: &DMatrix<f64>, idx: &[usize]) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(m.nrows(), idx.len());
    for (k, &j) in idx.iter().enumerate() {
        out.column_mut(k).copy_from(&m.column(j));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::ExpertEpisode;
    use magail_model::config::{ModelConfig, PolicyKind};
    use magail_model::normalizer::Normalizer;

    /// `n` episodes of `frames` random observations whose actions are a linear function of
    /// the first three features plus noise.
    fn linear_episodes(dim: usize, n: usize, frames: usize, rng: &mut Rng) -> ExpertData {
        let episodes = (0..n)
            .map(|_| {
                let obs = DMatrix::from_fn(dim, frames, |_, _| rng.normal());
                let actions =
                    DMatrix::from_fn(3, frames, |i, t| 0.3 * obs[(i, t)] + 0.1 * rng.normal());
                ExpertEpisode {
                    obs,
                    actions,
                    style: 0,
                }
            })
            .collect();
        ExpertData {
            episodes,
            memory: Vec::new(),
        }
    }

    /// Three epochs of BC on `data` (minibatches of 2 episodes, a sixth held out, no log σ
    /// refit) from the seeded `cfg` policy, with `tweak` applied to that config: the report,
    /// θ and the global memory it ends with.
    fn three_epochs(
        cfg: &ModelConfig,
        data: &ExpertData,
        precision: Precision,
        tweak: impl Fn(&mut BcConfig),
    ) -> (BcReport, Vec<f64>, Option<DMatrix<f64>>) {
        let dim = cfg.obs.dim();
        let mut policy = Policy::<f64>::new(cfg);
        policy.set_normalizer(Normalizer::identity(dim));
        let mut bc = BcConfig {
            epochs: 3,
            lr: 0.01,
            batch_episodes: 2,
            val_fraction: 1.0 / 6.0,
            patience: 3,
            refit_log_std: false,
            ..BcConfig::default()
        };
        tweak(&mut bc);
        let report = behavioural_cloning(&mut policy, data, &bc, precision, 9, |_| {});
        (
            report,
            policy.flat_params(),
            policy.global_memory().cloned(),
        )
    }

    /// `min_epochs` keeps early stopping from ending BC before that many epochs, and changes
    /// nothing once they have run: with lr = 0 an MLP's validation loss never improves after
    /// epoch 0, so patience 0 stops after two epochs; `min_epochs = 4` runs four and still
    /// keeps epoch 0, and a run that reaches `min_epochs` anyway is the same run.
    #[test]
    fn min_epochs_holds_off_early_stopping_and_nothing_else() {
        let mut cfg = ModelConfig::tiny();
        cfg.kind = PolicyKind::Mlp;
        let dim = cfg.obs.dim();
        let data = linear_episodes(dim, 20, 12, &mut Rng::new(3));
        let run = |lr: f64, patience: usize, min_epochs: Option<usize>| {
            let mut policy = Policy::<f64>::new(&cfg);
            policy.set_normalizer(Normalizer::identity(dim));
            let bc = BcConfig {
                epochs: 6,
                lr,
                frame_batch: 32,
                val_fraction: 0.3,
                patience,
                min_epochs,
                refit_log_std: false,
                ..BcConfig::default()
            };
            let report = behavioural_cloning(&mut policy, &data, &bc, Precision::F64, 1, |_| {});
            (
                report.epochs,
                report.best_epoch,
                report.val_nll,
                policy.flat_params(),
            )
        };
        let (epochs, best, val, theta) = run(0.0, 0, None);
        assert_eq!((epochs, best), (2, 0), "validation losses {val:?}");
        let (epochs, best, val4, theta4) = run(0.0, 0, Some(4));
        assert_eq!((epochs, best), (4, 0), "validation losses {val4:?}");
        assert_eq!((&val4[..2], &theta4), (&val[..], &theta));
        // Training that runs past min_epochs on its own is untouched by it.
        let plain = run(1e-3, 6, None);
        assert_eq!(plain.0, 6);
        assert_eq!(run(1e-3, 6, Some(3)), plain);
    }

    /// MA-GAIL's global memory is not part of θ: after early stopping restores the best
    /// epoch's θ, the policy must also carry the memory that epoch was validated with, so it
    /// reproduces the best validation loss exactly (not the loss of the best encoder paired
    /// with the last epoch's memory).
    #[test]
    fn the_best_epoch_is_restored_with_its_own_global_memory() {
        let cfg = ModelConfig::tiny();
        assert!(cfg.kind == PolicyKind::Magail && cfg.use_global);
        let dim = cfg.obs.dim();
        let data = linear_episodes(dim, 30, 12, &mut Rng::new(11));
        let mut policy = Policy::<f64>::new(&cfg);
        policy.set_normalizer(Normalizer::identity(dim));
        // A step size large enough that the validation loss does not fall every epoch.
        let bc = BcConfig {
            epochs: 10,
            lr: 0.05,
            batch_episodes: 6,
            frame_batch: 64,
            val_fraction: 0.3,
            patience: 10,
            grad_clip: 5.0,
            refit_log_std: false,
            shards: 2,
            min_epochs: None,
            global_build_reuse: 1,
            global_read_dropout: 0.0,
        };
        let report = behavioural_cloning(&mut policy, &data, &bc, Precision::F64, 5, |_| {});
        assert!(
            report.best_epoch + 1 < report.epochs,
            "the test needs a best epoch before the last: {:?}",
            report.val_nll
        );
        let (_, val) = data.split(bc.val_fraction, 5);
        let again = mean_nll(
            &mut policy,
            &data,
            &val,
            bc.batch_episodes,
            0,
            &mut Rng::new(0),
        );
        assert_eq!(
            again, report.val_nll[report.best_epoch],
            "validation losses by epoch: {:?}",
            report.val_nll
        );
    }

    /// `bc.global_build_reuse = R`: one whole build serves R consecutive minibatches (each
    /// epoch starts afresh), so an epoch of 5 minibatches makes 5, 3 (R = 2) or 1 (R ≥ 5)
    /// builds; 1 is the run without the option; reuse changes the run, repeats it exactly,
    /// and still learns (the validation loss falls), in f64 and on the f32 passes.
    /// `bc.global_read_dropout`: p = 0 draws and marks nothing; p > 0 marks each frame, about
    /// a share p dropped, the same for the same stream; BC with it is another run, the same
    /// run for the same seed at either precision's passes, and still learns.
    #[test]
    fn global_read_dropout_marks_frames_and_bc_still_learns() {
        let cfg = ModelConfig::tiny();
        let dim = cfg.obs.dim();
        let data = linear_episodes(dim, 12, 12, &mut Rng::new(19));
        let parts = || {
            sharded(&[0, 1, 2, 3], &[0; 4], 2, |e, c| {
                episode_batch(&data, e, 0, c)
            })
        };
        let mut rng = Rng::new(3);
        let untouched = rng.state();
        let none = drop_global_reads(parts(), 0.0, &mut rng);
        assert!(none.iter().all(|(sb, _)| sb.global_keep.is_none()));
        assert_eq!(rng.state(), untouched, "nothing drawn at p = 0");
        let marked = drop_global_reads(parts(), 0.3, &mut Rng::new(3));
        let keep: Vec<bool> = marked
            .iter()
            .flat_map(|(sb, _)| sb.global_keep.clone().expect("marked"))
            .collect();
        assert_eq!(keep.len(), 4 * 12);
        let dropped = keep.iter().filter(|k| !**k).count();
        assert!(
            (5..=25).contains(&dropped),
            "{dropped} of 48 dropped at p = 0.3"
        );
        let again = drop_global_reads(parts(), 0.3, &mut Rng::new(3));
        assert_eq!(
            again
                .iter()
                .map(|(sb, _)| sb.global_keep.clone())
                .collect::<Vec<_>>(),
            marked
                .iter()
                .map(|(sb, _)| sb.global_keep.clone())
                .collect::<Vec<_>>()
        );
        let run = |p: f64, precision: Precision| {
            let (report, theta, _) =
                three_epochs(&cfg, &data, precision, |bc| bc.global_read_dropout = p);
            (report.val_nll, theta)
        };
        for precision in [Precision::F64, Precision::F32] {
            let (v0, theta0) = run(0.0, precision);
            let (v5, theta5) = run(0.5, precision);
            assert_ne!(theta0, theta5, "{precision:?}: dropout is another run");
            assert_eq!(run(0.5, precision), (v5.clone(), theta5), "{precision:?}");
            for v in [&v0, &v5] {
                assert!(
                    v.iter().all(|x| x.is_finite()) && v[2] < v[0],
                    "{precision:?} {v:?}"
                );
            }
        }
    }

    #[test]
    fn global_build_reuse_serves_r_minibatches_per_build_and_still_learns() {
        let cfg = ModelConfig::tiny();
        assert!(cfg.kind == PolicyKind::Magail && cfg.use_global);
        let dim = cfg.obs.dim();
        let data = linear_episodes(dim, 12, 12, &mut Rng::new(17));
        let run = |reuse: usize, precision: Precision| {
            three_epochs(&cfg, &data, precision, |bc| bc.global_build_reuse = reuse)
        };
        for precision in [Precision::F64, Precision::F32] {
            let (exact, theta1, mem1) = run(1, precision);
            assert_eq!(exact.epochs, 3);
            // 10 training demos in minibatches of 2: 5 per epoch
            assert_eq!(exact.global_builds, 15, "{precision:?}");
            let (r2, theta2, _) = run(2, precision);
            assert_eq!(r2.global_builds, 9, "{precision:?}: ⌈5 / 2⌉ per epoch");
            let (all, theta5, mem5) = run(5, precision);
            assert_eq!(all.global_builds, 3, "{precision:?}: one per epoch");
            assert_eq!(run(64, precision).0.global_builds, 3);
            assert_ne!(theta1, theta2, "{precision:?}: reuse is another run");
            assert_ne!(theta1, theta5);
            assert_ne!(mem1, mem5);
            let (again, theta5b, mem5b) = run(5, precision);
            assert_eq!(
                (theta5, mem5, again.val_nll),
                (theta5b, mem5b, all.val_nll.clone())
            );
            for r in [&exact, &r2, &all] {
                assert!(
                    r.val_nll.iter().all(|v| v.is_finite()) && r.val_nll[2] < r.val_nll[0],
                    "{precision:?}: {:?}",
                    r.val_nll
                );
            }
        }
    }

    /// The demos BC validates on never enter the global memory: M^G is built from the
    /// training split (for the minibatches' write-controller gradient and for the epoch's
    /// validation alike), so changing every held-out demo changes neither θ nor M^G.
    #[test]
    fn validation_demos_never_enter_the_global_memory() {
        let cfg = ModelConfig::tiny();
        assert!(cfg.kind == PolicyKind::Magail && cfg.use_global);
        let dim = cfg.obs.dim();
        let frames = cfg.global_slots / 2;
        let data = linear_episodes(dim, 30, frames, &mut Rng::new(12));
        let bc = BcConfig {
            epochs: 1,
            lr: 1e-2,
            batch_episodes: 6,
            frame_batch: 64,
            val_fraction: 0.3,
            patience: 2,
            grad_clip: 5.0,
            refit_log_std: false,
            shards: 1,
            min_epochs: None,
            global_build_reuse: 1,
            global_read_dropout: 0.0,
        };
        let (_, val) = data.split(bc.val_fraction, 5);
        let mut altered = data.clone();
        for &e in &val {
            altered.episodes[e].obs *= 3.0;
        }
        let run = |data: &ExpertData| {
            let mut policy = Policy::<f64>::new(&cfg);
            policy.set_normalizer(Normalizer::identity(dim));
            let report = behavioural_cloning(&mut policy, data, &bc, Precision::F64, 5, |_| {});
            let memory = policy.global_memory().cloned().expect("MA-GAIL builds M^G");
            (policy.flat_params(), memory, report.val_nll[0])
        };
        let (theta, memory, val_nll) = run(&data);
        let (theta_alt, memory_alt, val_nll_alt) = run(&altered);
        assert_ne!(val_nll, val_nll_alt, "the held-out demos were changed");
        assert_eq!(memory, memory_alt, "M^G saw a held-out demo");
        assert_eq!(
            theta, theta_alt,
            "θ was trained through a held-out demo in M^G"
        );
    }

    /// BC's data parallelism changes no result with the thread count: the same shards on one
    /// thread and on two give the same bits (parameters, memory and losses), and two shards
    /// follow the one-shard (unsharded) run to rounding, for a recurrent policy with a code
    /// and for MA-GAIL through its global build.
    #[test]
    fn sharded_bc_is_the_same_on_one_thread_and_two_and_follows_the_unsharded_run() {
        let mut rng = Rng::new(5);
        for (kind, code_dim) in [(PolicyKind::Gru, 2), (PolicyKind::Magail, 0)] {
            let mut cfg = ModelConfig::tiny();
            cfg.kind = kind;
            cfg.code_dim = code_dim;
            let dim = cfg.obs.dim();
            let data = linear_episodes(dim, 20, 10, &mut rng);
            let run = |shards: usize, threads: usize| {
                let mut policy = Policy::<f64>::new(&cfg);
                policy.set_normalizer(Normalizer::identity(dim));
                let bc = BcConfig {
                    epochs: 3,
                    lr: 3e-3,
                    batch_episodes: 5,
                    val_fraction: 0.2,
                    shards,
                    ..BcConfig::default()
                };
                let report = crate::fixtures::with_threads(threads, || {
                    behavioural_cloning(&mut policy, &data, &bc, Precision::F64, 9, |_| {})
                })
                .expect("a pool");
                (policy, report)
            };
            let (p1, r1) = run(2, 1);
            let (p2, r2) = run(2, 2);
            assert_eq!(p1.flat_params(), p2.flat_params(), "{kind:?}: θ");
            assert_eq!(p1.global_memory(), p2.global_memory(), "{kind:?}: M^G");
            assert_eq!(
                (&r1.train_nll, &r1.val_nll),
                (&r2.train_nll, &r2.val_nll),
                "{kind:?}"
            );
            let (p0, r0) = run(1, 2);
            for (a, b) in r0.val_nll.iter().zip(&r1.val_nll) {
                assert!(
                    (a - b).abs() < 1e-8 * a.abs().max(1.0),
                    "{kind:?}: {a} vs {b}"
                );
            }
            let d = p0
                .flat_params()
                .iter()
                .zip(p1.flat_params())
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(d < 1e-8, "{kind:?}: unsharded vs sharded θ differ by {d:e}");
            assert_ne!(p0.flat_params(), Policy::<f64>::new(&cfg).flat_params());
        }
    }

    /// Under `precision = "f32"` a recurrent policy's BC passes run at f32 (θ and Adam stay
    /// f64): the epochs' losses follow the f64 run to f32 rounding and θ moves the same way,
    /// for GAIL-GRU with a code and for MA-GAIL through its global build; the f32 run is not
    /// the f64 run (the passes really ran at f32) and repeats itself bit for bit on 1 and 2
    /// threads. MLP policies keep their f64 BC.
    #[test]
    fn f32_bc_follows_the_f64_run_for_recurrent_policies() {
        let mut rng = Rng::new(8);
        for (kind, code_dim) in [
            (PolicyKind::Gru, 2),
            (PolicyKind::Magail, 0),
            (PolicyKind::Mlp, 0),
        ] {
            let mut cfg = ModelConfig::tiny();
            cfg.kind = kind;
            cfg.code_dim = code_dim;
            let dim = cfg.obs.dim();
            let data = linear_episodes(dim, 20, 10, &mut rng);
            let start = {
                let mut p = Policy::<f64>::new(&cfg);
                p.set_normalizer(Normalizer::identity(dim));
                p
            };
            let run = |precision: Precision, threads: usize| {
                let mut policy = start.clone();
                let bc = BcConfig {
                    epochs: 3,
                    lr: 3e-3,
                    batch_episodes: 5,
                    frame_batch: 32,
                    val_fraction: 0.2,
                    shards: 2,
                    ..BcConfig::default()
                };
                let report = crate::fixtures::with_threads(threads, || {
                    behavioural_cloning(&mut policy, &data, &bc, precision, 9, |_| {})
                })
                .expect("a pool");
                (policy.flat_params(), report)
            };
            let (t64, r64) = run(Precision::F64, 2);
            let (t32, r32) = run(Precision::F32, 2);
            if kind == PolicyKind::Mlp {
                assert_eq!(t64, t32, "MLP BC stays f64");
                continue;
            }
            assert_ne!(t64, t32, "{kind:?}: the f32 run used the f64 passes");
            for (a, b) in r64.train_nll.iter().zip(&r32.train_nll) {
                assert!(
                    (a - b).abs() < 1e-3 * a.abs().max(1.0),
                    "{kind:?}: {a} vs {b}"
                );
            }
            for (a, b) in r64.val_nll.iter().zip(&r32.val_nll) {
                assert!(
                    (a - b).abs() < 1e-3 * a.abs().max(1.0),
                    "{kind:?}: {a} vs {b}"
                );
            }
            let s0 = start.flat_params();
            let (mut dot, mut n64, mut n32, mut diff) = (0.0, 0.0, 0.0, 0.0_f64);
            for ((a, b), o) in t64.iter().zip(&t32).zip(&s0) {
                dot += (a - o) * (b - o);
                n64 += (a - o) * (a - o);
                n32 += (b - o) * (b - o);
                diff = diff.max((a - b).abs());
            }
            let cosine = dot / (n64 * n32).sqrt();
            assert!(cosine > 0.999, "{kind:?}: steps' cosine {cosine}");
            assert!(diff < 1e-3, "{kind:?}: θ differs by {diff:e}");
            let (again, _) = run(Precision::F32, 1);
            assert_eq!(again, t32, "{kind:?}: f32 BC depends on the thread count");
        }
    }

    /// Actions = the policy's own means + Gaussian noise of known σ per dimension: the refit
    /// recovers each σ, and the refitted log σ is the exact maximiser of the likelihood (any
    /// nudge of one entry raises the NLL).
    #[test]
    fn refit_log_std_is_the_closed_form_maximum_likelihood() {
        let mut cfg = ModelConfig::tiny();
        cfg.kind = PolicyKind::Gru;
        let mut policy = Policy::<f64>::new(&cfg);
        policy.set_normalizer(Normalizer::identity(cfg.obs.dim()));
        let sigma = [0.1, 0.3, 0.02];
        let mut rng = Rng::new(7);
        let episodes: Vec<ExpertEpisode> = (0..40)
            .map(|_| {
                let obs = DMatrix::from_fn(cfg.obs.dim(), 25, |_, _| rng.normal());
                let (means, _) = policy.forward(&SeqBatch::episode(obs.clone()));
                let actions =
                    DMatrix::from_fn(3, 25, |i, t| means[(i, t)] + sigma[i] * rng.normal());
                ExpertEpisode {
                    obs,
                    actions,
                    style: 0,
                }
            })
            .collect();
        let data = ExpertData {
            episodes,
            memory: Vec::new(),
        };
        let idx: Vec<usize> = (0..40).collect();
        let mut r = Rng::new(1);
        let log_std = refit_log_std(&mut policy, &data, &idx, 8, 0, &mut r);
        for (j, s) in sigma.iter().enumerate() {
            let got = log_std[j].exp();
            assert!((got / s - 1.0).abs() < 0.05, "dim {j}: σ {got} vs {s}");
            assert_eq!(policy.log_std()[(j, 0)], log_std[j], "written into θ");
        }
        let nll = |p: &mut Policy<f64>| mean_nll(p, &data, &idx, 8, 0, &mut Rng::new(1));
        let best = nll(&mut policy);
        let theta = policy.flat_params();
        let tail = theta.len() - 3;
        for j in 0..3 {
            for nudge in [-0.05, 0.05] {
                let mut t = theta.clone();
                t[tail + j] += nudge;
                let mut q = policy.clone();
                let _ = q.set_flat_params(&t);
                let other = nll(&mut q);
                assert!(other > best, "dim {j} nudged {nudge}: {other} <= {best}");
            }
        }
    }

    /// A linear expert a = W x + b (plus tiny noise) on random features: BC must recover it.
    #[test]
    fn bc_recovers_a_linear_expert() {
        let mut cfg = ModelConfig::tiny();
        cfg.kind = PolicyKind::Mlp;
        cfg.head_hidden = vec![];
        cfg.init_log_std = -1.0;
        let mut rng = Rng::new(1);
        let w = DMatrix::from_fn(3, 73, |i, j| {
            if j < 3 {
                [0.5, -0.3, 0.2][i] * (j as f64 + 1.0) / 3.0
            } else {
                0.0
            }
        });
        let b = [0.1, 0.4, 0.05];
        let episodes = (0..200)
            .map(|_| {
                let obs = DMatrix::from_fn(73, 16, |_, _| rng.normal());
                let mut act = &w * &obs;
                for j in 0..16 {
                    for i in 0..3 {
                        act[(i, j)] += b[i] + 0.01 * rng.normal();
                    }
                }
                ExpertEpisode {
                    obs,
                    actions: act,
                    style: 0,
                }
            })
            .collect();
        let data = ExpertData {
            episodes,
            memory: Vec::new(),
        };
        let mut policy = Policy::<f64>::new(&cfg);
        policy.set_normalizer(Normalizer::identity(73));
        let bc = BcConfig {
            epochs: 60,
            lr: 3e-3,
            batch_episodes: 20,
            frame_batch: 128,
            val_fraction: 0.1,
            patience: 40,
            grad_clip: 10.0,
            refit_log_std: true,
            shards: 2,
            min_epochs: None,
            global_build_reuse: 1,
            global_read_dropout: 0.0,
        };
        let report = behavioural_cloning(&mut policy, &data, &bc, Precision::F64, 3, |_| {});
        let best = report.val_nll[report.best_epoch];
        assert!(
            best < report.val_nll[0] - 3.0,
            "validation NLL {} → {best}",
            report.val_nll[0]
        );
        assert!(
            report.val_nll.iter().all(|v| *v >= best),
            "kept the best epoch"
        );
        // Predicted means on fresh inputs match the linear expert.
        let x = DMatrix::from_fn(73, 50, |_, _| rng.normal());
        let sb = SeqBatch::episode(x.clone());
        let (means, _) = magail_model::policy::GaussianPolicy::forward(&policy, &sb);
        let truth = &w * &x;
        let mut sq = 0.0f64;
        for j in 0..50 {
            for i in 0..3 {
                sq += (means[(i, j)] - truth[(i, j)] - b[i]).powi(2);
            }
        }
        // The expert's outputs have a spread of ~0.6; the clone is within a few percent.
        let err = (sq / 150.0).sqrt();
        assert!(
            err < 0.05,
            "RMS error of the cloned linear map: {err} (best epoch {} of {})",
            report.best_epoch,
            report.epochs
        );
    }
}
