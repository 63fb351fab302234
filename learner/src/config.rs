//! Training configuration: one struct for every algorithm, with named presets.

use crate::trpo::TrpoConfig;
use magail_model::baselines::BaselineSpec;
use magail_model::config::{GlobalRead, ModelConfig, ObsSpec, PolicyKind};
use magail_model::trunk::{AUX_FEATURES, TrunkSpec};
use magail_sim::{SimConfig, StartPosition};
use serde::{Deserialize, Serialize};

/// The algorithms of the paper's comparison: the non-neural baselines of
/// [`magail_model::baselines`]' registry, behavioural cloning and the three GAIL methods.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Algo {
    /// A non-neural baseline fitted to the demonstrations (SG, MR, … — see
    /// [`magail_model::baselines::BASELINES`]).
    Baseline(&'static BaselineSpec),
    /// Behavioural cloning of an MLP Gaussian policy.
    Bc,
    /// GAIL with a GRU policy.
    GailGru,
    /// InfoGAIL: latent code per episode, posterior Q(c|s,a), λ1 log Q reward.
    InfoGail,
    /// MA-GAIL: local + global memory, memory-smoothness reward.
    MaGail,
}

impl Algo {
    /// Static Gaussian over actions (maximum likelihood).
    pub const SG: Algo = Algo::Baseline(&magail_model::baselines::static_gaussian::SPEC);
    /// Mixture regression: GMM over [features; action], actions by GMR.
    pub const MR: Algo = Algo::Baseline(&magail_model::baselines::mixture::SPEC);

    /// Every algorithm: the registered baselines, then the neural methods.
    pub fn all() -> Vec<Algo> {
        magail_model::baselines::BASELINES
            .iter()
            .map(|b| Algo::Baseline(b))
            .chain([Algo::Bc, Algo::GailGru, Algo::InfoGail, Algo::MaGail])
            .collect()
    }

    pub fn name(self) -> &'static str {
        match self {
            Algo::Baseline(b) => b.name,
            Algo::Bc => "bc",
            Algo::GailGru => "gail-gru",
            Algo::InfoGail => "info-gail",
            Algo::MaGail => "ma-gail",
        }
    }

    pub fn is_gail(self) -> bool {
        matches!(self, Algo::GailGru | Algo::InfoGail | Algo::MaGail)
    }

    /// The fitted baseline's registry entry, for a non-neural method.
    pub fn baseline(self) -> Option<&'static BaselineSpec> {
        match self {
            Algo::Baseline(b) => Some(b),
            _ => None,
        }
    }

    pub fn policy_kind(self) -> Option<PolicyKind> {
        match self {
            Algo::Baseline(_) => None,
            Algo::Bc | Algo::InfoGail => Some(PolicyKind::Mlp),
            Algo::GailGru => Some(PolicyKind::Gru),
            Algo::MaGail => Some(PolicyKind::Magail),
        }
    }
}

impl std::str::FromStr for Algo {
    type Err = String;
    fn from_str(s: &str) -> Result<Algo, String> {
        let all = Algo::all();
        all.iter().copied().find(|a| a.name() == s).ok_or_else(|| {
            let names: Vec<&str> = all.iter().map(|a| a.name()).collect();
            format!(
                "unknown algorithm {s:?}; expected one of {}",
                names.join(", ")
            )
        })
    }
}

// By name, as configs and summaries have always spelled it ("sg", "gail-gru", …).
impl Serialize for Algo {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for Algo {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Algo, D::Error> {
        let name = String::deserialize(d)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

/// Behavioural cloning.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BcConfig {
    pub epochs: usize,
    pub lr: f64,
    /// Episodes per minibatch (recurrent policies).
    pub batch_episodes: usize,
    /// Frames per minibatch (feed-forward policies).
    pub frame_batch: usize,
    /// Share of the demos held out for validation (by episode).
    pub val_fraction: f64,
    /// Stop after this many epochs without a better validation loss.
    pub patience: usize,
    /// Early stopping may end BC only once this many epochs have run; the best epoch is still
    /// the one kept. Unset: MA-GAIL runs all `epochs` (its validation loss is read through a
    /// freshly drawn M^G each epoch and is noisy: stopping on it kept a first epoch on one
    /// seed, and over the 24 quick seeds running every epoch gave better GAIL results;
    /// RESULTS.md, session 24), every other method stops as soon as `patience` says (0).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub min_epochs: Option<usize>,
    pub grad_clip: f64,
    /// After each epoch, set log σ to its maximum-likelihood value given the means (the RMS
    /// residual on the training split) instead of leaving it to Adam.
    pub refit_log_std: bool,
    /// Parts each minibatch is split into and evaluated in parallel on the learner's cores
    /// (by episodes; by frames for feed-forward policies). The gradient is the minibatch's
    /// gradient to rounding and does not depend on the thread count; 1 reproduces the
    /// unsharded arithmetic bit for bit. More parts than cores only adds overhead.
    pub shards: usize,
    /// MA-GAIL: minibatches one global-memory build serves. Every minibatch trains the global
    /// controllers through the last writes of a build of M^G; with 1 each builds its own
    /// (from its own draw of demos), with R > 1 the first of R consecutive minibatches builds
    /// and the next R − 1 rerun only its traced window from the state the first one reached,
    /// with their own controllers and encoder (the untraced head, almost all of a build's
    /// work, then comes from parameters up to R − 1 Adam steps old). 1 is the exact build.
    #[serde(skip_serializing_if = "is_one")]
    pub global_build_reuse: usize,
    /// MA-GAIL: share p of the training frames, drawn afresh for every minibatch, whose
    /// global read m^G enters the augmented state as zeros (here and in GAIL's BC steps), so
    /// the head cannot lean on the read alone. Validation losses, rollouts, TRPO and
    /// evaluation always read. 0 (the default, not written) = no dropout; within [0, 1).
    #[serde(skip_serializing_if = "is_zero_f64")]
    pub global_read_dropout: f64,
}

fn is_zero_f64(v: &f64) -> bool {
    *v == 0.0
}

fn is_one(v: &usize) -> bool {
    *v == 1
}

impl Default for BcConfig {
    fn default() -> Self {
        BcConfig {
            epochs: 30,
            lr: 1e-3,
            batch_episodes: 8,
            frame_batch: 256,
            val_fraction: 0.1,
            patience: 5,
            min_epochs: None,
            grad_clip: 5.0,
            refit_log_std: true,
            shards: 2,
            global_build_reuse: 1,
            global_read_dropout: 0.0,
        }
    }
}

/// The adversarial stage.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GailConfig {
    pub iterations: usize,
    /// On-policy episodes per iteration.
    pub batch_episodes: usize,
    /// RMSprop steps of the critic per iteration.
    pub n_critic: usize,
    /// Extra critic steps in the first iteration only, before its first reward: the critic
    /// then starts from a fit of BC's rollouts against the experts instead of from noise,
    /// and the first TRPO steps follow a signal rather than the critic's initialisation.
    pub critic_warmup: usize,
    /// Behavioural-cloning steps after every TRPO step (0 = none): Adam steps of
    /// `bc_lr` on minibatches of `bc.batch_episodes` expert episodes (the BC stage's NLL,
    /// split in `bc.shards`), log σ left to TRPO. A BC term that keeps the adversarial stage
    /// near the demonstrations (as in Jena et al. 2020, "Augmenting GAIL with BC"), here
    /// interleaved rather than added to the surrogate so TRPO's trust region is unchanged.
    /// Unset, each method takes its own default ([`GailConfig::bc_defaults`], applied by
    /// [`TrainConfig::for_algo`]): chosen per method by the 5-seed evidence in RESULTS.md.
    /// 0 gives the plain GAIL update.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bc_steps: Option<usize>,
    /// Step size of those BC steps (a fresh Adam every iteration, so no optimiser state
    /// crosses a checkpoint). Unset: the method's default, as `bc_steps`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bc_lr: Option<f64>,
    /// Expert episodes per BC step (unset: `bc.batch_episodes`, the BC stage's minibatch).
    /// The BC steps are most of a memory policy's update, and their cost is proportional to
    /// this; unset keeps the BC stage's minibatch, so config.json gains the key only when set.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub bc_batch_episodes: Option<usize>,
    /// Where the BC steps' Adam moments live: `fresh` (a new Adam every iteration) or
    /// `carried` (one Adam for the whole GAIL stage, saved in checkpoints). A fresh Adam's first
    /// step is `bc_lr · sign(g)` on every coordinate whatever the gradient's size; a carried one
    /// scales each coordinate by its gradient's history. `fresh` by evidence: carried, the
    /// steps fit the demos better (lower BC NLL on 5 of 5 quick seeds) but the chosen policies
    /// left the road +3.8 frames [+1.4, +6.9] more and were further in KL on 4 of 5 (RESULTS.md,
    /// session 35). Written to config.json only when not `fresh`.
    #[serde(skip_serializing_if = "BcAdam::is_fresh")]
    pub bc_adam: BcAdam,
    /// Which policy actions the critic compares with the experts' recorded commands.
    pub critic_actions: CriticActions,
    pub critic_lr: f64,
    /// Frames per side in each critic minibatch.
    pub critic_batch: usize,
    /// WGAN weight clipping (±c).
    pub weight_clip: f64,
    /// WGAN-GP weight λ of `λ · mean (‖∇D‖ − 1)²` at random interpolates of policy and expert
    /// pairs (`gail::train_critic`); 0 = off. Usually paired with `weight_clip = 0`.
    pub grad_penalty: f64,
    /// The critic term's form: `standardised` (zero mean, unit variance over the batch) or
    /// `positive` (the same, shifted so the batch's lowest frame scores 0: every frame on the
    /// road then earns a reward, so ending an episode early never raises the return).
    pub reward_form: RewardForm,
    /// σ of the GAIL policy's exploration relative to BC's refitted σ (log σ + ln scale),
    /// applied once as the adversarial stage starts; the BC start (`ckpt-000000`) keeps BC's
    /// own σ. Why an option: BC refits σ to the experts' residuals, and that much independent
    /// noise every frame drives a quick MA-GAIL BC start off the road in 88 frames per episode
    /// where its mean action leaves it for 15 (seed 0): the rollouts GAIL learns from are not
    /// the policy it is evaluated as. 1 = off.
    pub exploration_scale: f64,
    /// λ0: weight of the memory-smoothness reward (0 = the /RA ablation).
    pub lambda_ra: f64,
    /// λ1: weight of the InfoGAIL log Q(c|s,a) reward.
    pub lambda_info: f64,
    pub gamma: f64,
    pub gae_lambda: f64,
    /// Episodes that end early (the car lost off the road) continue in an absorbing state
    /// worth the batch's lowest per-frame reward per step; off (the default) = a terminal
    /// value of 0 (see `rewards::absorbing_value`).
    pub absorbing: bool,
    /// Passes of the value fit over the batch per iteration.
    pub value_epochs: usize,
    /// Frames per value-fit Adam step (shuffled each epoch); 0 = one full-batch step per
    /// epoch. Minibatches give the value net many more steps for the same passes, so it
    /// tracks the returns instead of lagging far behind them.
    pub value_batch: usize,
    pub value_lr: f64,
    /// Rebuild the global memory every this many iterations.
    pub global_refresh: usize,
    /// Expert demos whose augmented states the critic sees per iteration.
    pub expert_episodes: usize,
    /// Environments stepped in lockstep per rollout thread.
    pub lockstep: usize,
    /// Number of InfoGAIL latent codes.
    pub codes: usize,
    /// Episodes per shard of parallel work (forward, surrogate, Fisher-vector products).
    pub shard_episodes: usize,
    /// Share of the shards the Fisher-vector products use (1 = all; 0.5 = every other).
    pub fvp_fraction: f64,
}

impl GailConfig {
    /// Each method's BC steps per iteration and their step size, when the config sets none:
    /// 20 at 1e-3 for MA-GAIL, 10 at 3e-4 for the others. Chosen over 5 seeds each
    /// (RESULTS.md, session 9): the stronger setting took MA-GAIL from 13.8 to 5.5 off-road
    /// frames per trajectory but InfoGAIL from 7.5 to 30.1 and GAIL-GRU from 5.7 to 15.0.
    pub fn bc_defaults(algo: Algo) -> (usize, f64) {
        match algo {
            Algo::MaGail => (20, 1e-3),
            _ => (10, 3e-4),
        }
    }

    /// BC steps per iteration (unset: the non-MA-GAIL default; resolved configs always set it).
    pub fn bc_steps(&self) -> usize {
        self.bc_steps.unwrap_or(GailConfig::bc_defaults(Algo::Bc).0)
    }

    /// Step size of the BC steps (unset: as [`GailConfig::bc_steps`]).
    pub fn bc_lr(&self) -> f64 {
        self.bc_lr.unwrap_or(GailConfig::bc_defaults(Algo::Bc).1)
    }

    /// Expert episodes per BC step: `bc_batch_episodes`, else the BC stage's `bc_stage_batch`.
    pub fn bc_batch_episodes(&self, bc_stage_batch: usize) -> usize {
        self.bc_batch_episodes.unwrap_or(bc_stage_batch)
    }
}

impl Default for GailConfig {
    fn default() -> Self {
        GailConfig {
            iterations: 20,
            batch_episodes: 8,
            n_critic: 20,
            critic_warmup: 0,
            bc_steps: None,
            bc_lr: None,
            bc_batch_episodes: None,
            bc_adam: BcAdam::Fresh,
            critic_actions: CriticActions::Executed,
            critic_lr: 5e-5,
            critic_batch: 512,
            weight_clip: 0.01,
            grad_penalty: 0.0,
            reward_form: RewardForm::Standardised,
            exploration_scale: 1.0,
            lambda_ra: 0.1,
            lambda_info: 0.1,
            gamma: 0.99,
            gae_lambda: 0.97,
            absorbing: false,
            value_epochs: 20,
            value_batch: 256,
            value_lr: 1e-3,
            global_refresh: 5,
            expert_episodes: 8,
            lockstep: 4,
            codes: 3,
            shard_episodes: 2,
            fvp_fraction: 0.5,
        }
    }
}

/// Where GAIL's BC steps keep Adam's moments ([`GailConfig::bc_adam`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BcAdam {
    /// A new Adam every iteration: nothing crosses a TRPO step or a checkpoint.
    #[default]
    Fresh,
    /// One Adam for the whole GAIL stage (`opt.bc.*` in checkpoints).
    Carried,
}

impl BcAdam {
    pub fn is_fresh(&self) -> bool {
        *self == BcAdam::Fresh
    }
}

/// How the critic's scores become the per-frame reward (`rewards::critic_score`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RewardForm {
    #[default]
    Standardised,
    Positive,
}

/// The policy actions the WGAN critic sees.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CriticActions {
    /// Clamped into the simulator's ranges, as the car executed them.
    #[default]
    Executed,
    /// As sampled from the Gaussian policy, before the clamp. The experts' side is their clean
    /// recorded command, so clamping the policy's exploration noise on pedals that rest at 0
    /// would shift the policy side's mean pedal by σ/√(2π) — a difference the critic can score
    /// that no change of the policy's mean removes.
    Sampled,
}

/// The `camera` observation (issue #10): the conv trunk over the camera raster, pre-trained by
/// behavioural cloning on the demos and then frozen. Present in a config only for camera runs
/// (`--obs camera`, or a `[camera]` table in the config file).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    /// Output channels of each conv(k4, s2, p1) layer of the trunk.
    pub conv: Vec<usize>,
    /// Demo frames (evenly subsampled) the trunk is pre-trained on.
    pub pretrain_frames: usize,
    /// Passes over those frames.
    pub pretrain_epochs: usize,
    /// Frames per Adam step.
    pub pretrain_batch: usize,
    pub pretrain_lr: f64,
    /// Hidden width of the action head used only while pre-training.
    pub pretrain_hidden: usize,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig::preset("quick")
    }
}

impl CameraConfig {
    /// The camera settings of a preset (the `quick` ones for an unknown name).
    pub fn preset(name: &str) -> CameraConfig {
        match name {
            "tiny" => CameraConfig {
                conv: vec![4, 4, 4],
                pretrain_frames: 96,
                pretrain_epochs: 1,
                pretrain_batch: 32,
                pretrain_lr: 1e-3,
                pretrain_hidden: 8,
            },
            "paper" => CameraConfig {
                conv: vec![16, 32, 32],
                pretrain_frames: 20_000,
                pretrain_epochs: 4,
                pretrain_batch: 64,
                pretrain_lr: 1e-3,
                pretrain_hidden: 128,
            },
            _ => CameraConfig {
                conv: vec![8, 16, 16],
                pretrain_frames: 4_000,
                pretrain_epochs: 3,
                pretrain_batch: 64,
                pretrain_lr: 1e-3,
                pretrain_hidden: 64,
            },
        }
    }
}

/// Which observation the neural methods learn from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObsChoice {
    /// The 73-value features vector.
    Features,
    /// The camera raster through the frozen trunk, plus speed, damage and the last two actions.
    Camera,
}

impl ObsChoice {
    /// The name the command line and `FromStr` use.
    pub fn name(self) -> &'static str {
        match self {
            ObsChoice::Features => "features",
            ObsChoice::Camera => "camera",
        }
    }
}

impl std::str::FromStr for ObsChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<ObsChoice, String> {
        match s {
            "features" => Ok(ObsChoice::Features),
            "camera" => Ok(ObsChoice::Camera),
            _ => Err(format!(
                "unknown observation {s:?}; expected features or camera"
            )),
        }
    }
}

/// Floating-point precision of the learner's policy update.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Everything in f64 (the default; the reference numerics).
    #[default]
    F64,
    /// The value fit and the policy's TRPO passes in f32 (CG, Adam, the line search and every
    /// cross-shard sum stay f64): the kernels crate's engines for MLP policies (`mlp32`), the
    /// model's generic passes at f32 for the GRU and MA-GAIL policies (`shards32`), whose BC
    /// stage runs at f32 as well (GAIL's per-iteration BC steps stay f64: see
    /// `gail::bc_regularisation`).
    F32,
}

impl Precision {
    /// The method's precision when `[learner] precision` is unset: f32 for MA-GAIL, f64 for
    /// every other method. MA-GAIL by 8 paired quick seeds with model selection (RESULTS.md,
    /// session 20): f32 − f64 distance −1.1 points [−3.5, +1.3], off-road frames −1.3 [−6.8,
    /// +5.0], held-out `dense` −4.9 [−14.7, +4.0] — equal within their intervals — at 1.28× the
    /// speed of the README launch. Its last iterates are worse (+11.5 off-road frames): f32
    /// leans on model selection; with selection off, set f64.
    pub fn default_for(algo: Algo) -> Precision {
        match algo {
            Algo::MaGail => Precision::F32,
            _ => Precision::F64,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::F64 => "f64",
            Precision::F32 => "f32",
        }
    }
}

/// The learner's numerics.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LearnerConfig {
    /// Unset: the method's default ([`Precision::default_for`]), which resolving the config
    /// for the method writes in when it is not f64.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub precision: Option<Precision>,
}

impl LearnerConfig {
    pub fn is_default(&self) -> bool {
        *self == LearnerConfig::default()
    }

    /// The precision of the policy update (unset: f64; resolved configs set the method's).
    pub fn precision(&self) -> Precision {
        self.precision.unwrap_or_default()
    }
}

/// How the agents act in an evaluation: every method in the same mode.
///
/// The default is `Mean`, by evidence (RESULTS.md, 2026-12-17): sampled neural policies add
/// independent Gaussian noise every frame, which no expert does (their own variability is slow
/// OU noise on the command), and it is what their scores then measure — on two quick MA-GAIL
/// BC starts, sampled vs mean: jerk KL 0.99/1.06 vs 0.03/0.02, off-road frames 74.4/25.3 vs
/// 14.7/20.6. `magail eval --actions sampled` gives the other mode.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EvalActions {
    /// Sampled from the action distribution (neural policies: μ + σ·z; SG and MR: draws of
    /// their generative models), with a fixed noise seed.
    Sampled,
    /// The distribution's mean (neural policies: μ; MR: E[a | s]; SG: its constant mean).
    #[default]
    Mean,
}

impl EvalActions {
    pub fn parse(s: &str) -> Result<EvalActions, String> {
        match s {
            "sampled" => Ok(EvalActions::Sampled),
            "mean" => Ok(EvalActions::Mean),
            other => Err(format!(
                "unknown action mode '{other}' (expected sampled or mean)"
            )),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            EvalActions::Sampled => "sampled",
            EvalActions::Mean => "mean",
        }
    }
}

/// Model selection on validation episodes (`[selection]`): every `every` GAIL iterations — and
/// on the BC start and the last iteration — the policy drives `episodes` validation episodes
/// (seeds disjoint from the demos', the training rollouts' and the held-out evaluation's), and
/// the run's result is the candidate with the fewest off-road frames per trajectory there of
/// those that drive at least `min_distance` of the experts' distance (ties: the longer
/// distance; then the earlier; if none drives that far, the longest). Why: GAIL's iterates fluctuate — on 5 quick
/// seeds 21 of 50 MA-GAIL checkpoints at iterations 2–20 left the road for more than 15 frames
/// per trajectory — so the last iterate is one draw from that sequence (RESULTS.md, sessions
/// 18–19). The training itself is unchanged: selection draws no random number of the run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SelectionConfig {
    /// Score a candidate every this many iterations; 0 = off (the result is the last iterate).
    pub every: usize,
    /// Validation episodes per candidate (≈ 1 s each at quick on 2 cores).
    pub episodes: usize,
    /// Whether this run selects at all. Unset, each method takes its own default
    /// ([`SelectionConfig::default_for`], applied by [`TrainConfig::for_algo`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub enabled: Option<bool>,
    /// The distance floor, as a fraction of the experts' mean distance on the same validation
    /// episodes: a candidate that drives less is chosen only when none drives that far (then
    /// the longest). 0 = no floor (the fewest off-road frames whatever the distance).
    pub min_distance: f64,
    /// Where the validation episodes start (unset: before the merge, as the held-out
    /// evaluation's). `anywhere` scores each candidate on episodes that meet every corner of
    /// the loop at every speed and time, not only the protocol's first kilometre.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub start: Option<StartPosition>,
}

impl Default for SelectionConfig {
    fn default() -> Self {
        SelectionConfig {
            every: 0,
            // 40, not 20: the minimum of 11 noisy 20-episode scores chose an iterate above 15
            // off-road frames on 2 of 15 seeds; on the 10 seeds scored both ways, 40 episodes
            // chose none above 2.2 (RESULTS.md, session 19).
            episodes: 40,
            enabled: None,
            // Without a floor the fewest off-road frames chose iterates that crawl (0.61 and
            // 0.69 km of the experts' 1.01) in 2 of 22 runs; with 0.85 no run's choice drove
            // below 85 % of the experts, at ≤ 5 off-road frames per trajectory over seeds
            // (RESULTS.md, session 20).
            min_distance: 0.85,
            start: None,
        }
    }
}

impl SelectionConfig {
    /// Each GAIL method's default, by 5 seeds each at quick (RESULTS.md, session 19): on for
    /// MA-GAIL and InfoGAIL (off-road frames per trajectory, mean over seeds, of the chosen
    /// against the last iterate: 3.0 against 4.5 and 1.6 against 7.5), off for GAIL-GRU (15.2
    /// against 5.7: its validation and held-out scores of one checkpoint disagree too often).
    pub fn default_for(algo: Algo) -> bool {
        algo != Algo::GailGru
    }

    pub fn is_off(&self) -> bool {
        self.every == 0 || self.enabled == Some(false)
    }

    /// Nothing set: not written into `config.json`.
    pub fn is_unset(&self) -> bool {
        self.every == 0 && self.enabled.is_none()
    }

    /// Whether the policy after `iteration` of `total` iterations is a candidate.
    pub fn due(&self, iteration: usize, total: usize) -> bool {
        !self.is_off() && (iteration.is_multiple_of(self.every) || iteration == total)
    }
}

/// `[global_memory]`: what MA-GAIL's global memory M^G is written from. Unset (the paper's):
/// the training demonstrations. With `layouts`, expert demos driven on those tracks and used
/// for nothing else: the policy then never reads a memory of the track it drives, in training
/// as on a held-out track, and cannot learn to look up "what the experts did at this corner".
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GlobalMemoryConfig {
    /// Track layouts of the memory's demos (names as `[sim] layout`); each demo drives one,
    /// chosen by its seed. Empty: the training demos.
    pub layouts: Vec<String>,
    /// Memory demos per expert style (0: the training run's `demos_per_style`).
    pub demos_per_style: usize,
}

impl GlobalMemoryConfig {
    /// Nothing set: not written into `config.json`.
    pub fn is_unset(&self) -> bool {
        self.layouts.is_empty() && self.demos_per_style == 0
    }

    /// The world the memory's demos drive: `sim` on `layouts`, or `None` when unset.
    pub fn world(&self, sim: &SimConfig) -> Option<SimConfig> {
        let (first, rest) = self.layouts.split_first()?;
        let mut world = sim.clone();
        world.layout = first.clone();
        world.layouts = rest.to_vec();
        Some(world)
    }

    /// The memory's demos in `sim`'s world on `layouts` (`None` when unset): `per_style` per
    /// expert style, seeded from `seed` apart from the training demos of a run of that seed.
    pub fn demos(
        &self,
        sim: &SimConfig,
        per_style: usize,
        seed: u64,
    ) -> Result<Option<magail_sim::demo::DemoSet>, magail_sim::SimError> {
        /// Mixed into the seed so that memory demos are never a training demo's episode.
        const MEMORY_DEMO_SEEDS: u64 = 0x6D65_6D6F_7279_0000;
        let Some(world) = self.world(sim) else {
            return Ok(None);
        };
        magail_sim::demo::generate(
            &world,
            &magail_sim::Style::ALL,
            per_style,
            seed ^ MEMORY_DEMO_SEEDS,
            |_| {},
        )
        .map(Some)
    }
}

/// `[eval]`: the world the run is measured in — its held-out evaluation (`eval.json`,
/// `eval-frames.csv`, the report's tables and the experts' reference runs), model selection's
/// validation episodes, and the base of `magail eval --run`'s scenarios. Unset: the training
/// world (`[sim]`), as the paper measures. With `layout`, a run can train on a mix of tracks
/// (`[sim] layouts`) and be measured, and its iterate chosen, on one of them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalWorldConfig {
    /// Track layout every evaluation and validation episode drives (names as `[sim] layout`);
    /// everything else is the training world's.
    pub layout: Option<String>,
}

impl EvalWorldConfig {
    /// Nothing set: not written into `config.json`.
    pub fn is_unset(&self) -> bool {
        self.layout.is_none()
    }
}

/// Everything one training run is configured by.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    pub sim: SimConfig,
    pub model: ModelConfig,
    /// Demos per expert style.
    pub demos_per_style: usize,
    pub bc: BcConfig,
    pub gail: GailConfig,
    pub trpo: TrpoConfig,
    /// `[learner] precision = "f64" | "f32"`. Not written when default, so the `config.json`
    /// of an f64 run is byte-identical to one written before the key existed (`magail report`
    /// reuses a method's run only on a byte-equal config).
    #[serde(skip_serializing_if = "LearnerConfig::is_default")]
    pub learner: LearnerConfig,
    /// Held-out evaluation episodes at the end of training.
    pub eval_episodes: usize,
    /// How every method acts in the held-out evaluation (the same for all, so the comparison
    /// is like for like).
    pub eval_actions: EvalActions,
    /// Model selection on validation episodes (GAIL methods). Not written when off, so the
    /// `config.json` of a run without it is unchanged; and absent means off (not the quick
    /// preset's value, which a container default would give), so such a file reads back as
    /// written.
    #[serde(default, skip_serializing_if = "SelectionConfig::is_unset")]
    pub selection: SelectionConfig,
    /// Write a checkpoint every this many GAIL iterations (and at the end).
    pub checkpoint_every: usize,
    /// Checkpoints kept on disk.
    pub keep_checkpoints: usize,
    pub seed: u64,
    /// Observation features the policy does not see (names of feature groups such as
    /// `prev_action_1`, or single features such as `prev_steer_1`): their normalised input is
    /// ≈ 0 whatever the raw value. For testing how much a policy leans on them (the previous actions invite
    /// behavioural cloning to copy the last action). Features observation only; not written
    /// when empty.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub hide_features: Vec<String>,
    /// The camera observation's trunk settings; absent (and not serialised, so a features
    /// run's config.json is unchanged) = the features observation.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraConfig>,
    /// What MA-GAIL's global memory is written from; not written when unset.
    #[serde(skip_serializing_if = "GlobalMemoryConfig::is_unset")]
    pub global_memory: GlobalMemoryConfig,
    /// `[eval]`: the world the run is measured in; not written when unset, and absent means
    /// unset (not the quick preset's circuit), so such a file reads back as written.
    #[serde(default, skip_serializing_if = "EvalWorldConfig::is_unset")]
    pub eval: EvalWorldConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig::preset("quick").unwrap_or_else(|| TrainConfig::base(ModelConfig::quick()))
    }
}

pub const PRESETS: [&str; 3] = ["tiny", "quick", "paper"];

/// The quick preset's training mix, after `[sim] layout = "circuit"`: half the episodes (demos
/// and rollouts) drive the circuit, the other half five tracks of four tight corners each
/// (`tight:SEED`: 35–120 m, the first 350–700 m out), one track per episode by its seed. The
/// circuit's one tight corner always comes at the same place; with corners at many distances
/// the policies keep ≈ 85 % of the experts' distance on the held-out `technical` track instead
/// of ≈ 62 %, for ≈ 3 points less on the circuit (RESULTS.md, sessions 31–33).
pub const TIGHT_MIX: [&str; 9] = [
    "circuit", "circuit", "circuit", "circuit", "tight:1", "tight:2", "tight:3", "tight:4",
    "tight:5",
];

impl TrainConfig {
    fn base(model: ModelConfig) -> TrainConfig {
        TrainConfig {
            sim: SimConfig::default(),
            model,
            demos_per_style: 50,
            bc: BcConfig::default(),
            gail: GailConfig::default(),
            trpo: TrpoConfig::default(),
            learner: LearnerConfig::default(),
            eval_episodes: 20,
            eval_actions: EvalActions::default(),
            selection: SelectionConfig::default(),
            checkpoint_every: 5,
            keep_checkpoints: 3,
            seed: 0,
            hide_features: Vec::new(),
            camera: None,
            global_memory: GlobalMemoryConfig::default(),
            eval: EvalWorldConfig::default(),
        }
    }

    /// `tiny` (tests: seconds), `quick` (the default run: minutes on 2 cores), `paper`.
    pub fn preset(name: &str) -> Option<TrainConfig> {
        let model = ModelConfig::preset(name)?;
        let mut c = TrainConfig::base(model);
        match name {
            "tiny" => {
                c.sim.episode_frames = c.model.local_slots;
                c.demos_per_style = 4;
                c.bc = BcConfig {
                    epochs: 3,
                    batch_episodes: 4,
                    patience: 2,
                    ..BcConfig::default()
                };
                c.gail = GailConfig {
                    iterations: 2,
                    batch_episodes: 4,
                    n_critic: 3,
                    critic_batch: 32,
                    value_epochs: 3,
                    global_refresh: 1,
                    expert_episodes: 4,
                    lockstep: 2,
                    fvp_fraction: 1.0,
                    ..GailConfig::default()
                };
                c.eval_episodes = 3;
                c.checkpoint_every = 1;
            }
            "quick" => {
                // Sized to finish on 2 cores in well under 20 minutes (BENCHMARKS.md).
                c.bc.epochs = 8;
                c.bc.patience = 2;
                c.bc.lr = 3e-3;
                c.bc.batch_episodes = 4;
                c.gail.fvp_fraction = 0.25;
                c.gail.value_epochs = 10;
                // 30 rather than 20: selection then chose a later iterate on 6 of 12 MA-GAIL
                // seeds, +1.3 circuit distance points [+0.2, +2.5], the one seed above 15
                // off-road frames at 0, for −3.7 [−9.4, +1.2] on `technical` and +5.4 off-road
                // frames [+1.2, +10.6] in `dense` (RESULTS.md, session 35).
                c.gail.iterations = 30;
                // Every other iterate, as in the 5-seed study that chose it (RESULTS.md).
                c.selection.every = 2;
                // Trained on the tight mix, measured (and its iterate chosen) on the circuit.
                c.sim.layouts = TIGHT_MIX.map(String::from).to_vec();
                c.eval.layout = Some("circuit".into());
            }
            "paper" => {
                c.gail.iterations = 300;
                c.gail.batch_episodes = 16;
                c.gail.expert_episodes = 16;
                c.selection.every = 10;
            }
            _ => return None,
        }
        Some(c)
    }

    /// The world the run is measured in: the training world as the evaluation protocol
    /// drives it ([`SimConfig::evaluation_world`]), on `[eval] layout` when set.
    pub fn evaluation_world(&self) -> SimConfig {
        let mut world = self.sim.evaluation_world();
        if let Some(layout) = &self.eval.layout {
            world.set_layout(layout);
        }
        world
    }

    /// The world model selection's validation episodes drive: the evaluation world, started
    /// where `[selection] start` says.
    pub fn validation_world(&self) -> SimConfig {
        let mut world = self.evaluation_world();
        if let Some(start) = self.selection.start {
            world.start = start;
        }
        world
    }

    /// The observation this config trains on.
    pub fn obs(&self) -> ObsChoice {
        if self.camera.is_some() {
            ObsChoice::Camera
        } else {
            ObsChoice::Features
        }
    }

    /// Switches the observation; camera settings come from `preset` unless already set.
    pub fn with_obs(mut self, obs: ObsChoice, preset: &str) -> TrainConfig {
        match obs {
            ObsChoice::Features => self.camera = None,
            ObsChoice::Camera => {
                if self.camera.is_none() {
                    self.camera = Some(CameraConfig::preset(preset));
                }
            }
        }
        self
    }

    /// Applies the algorithm's requirements and the ablation switches to the model config.
    pub fn for_algo(
        mut self,
        algo: Algo,
        no_reward_aug: bool,
        no_local: bool,
        no_global: bool,
    ) -> TrainConfig {
        if let Some(kind) = algo.policy_kind() {
            self.model.kind = kind;
        }
        self.model.code_dim = if algo == Algo::InfoGail {
            self.gail.codes
        } else {
            0
        };
        if algo != Algo::MaGail || no_reward_aug {
            self.gail.lambda_ra = 0.0;
        }
        if algo != Algo::InfoGail {
            self.gail.lambda_info = 0.0;
        }
        if algo == Algo::MaGail {
            self.bc.min_epochs.get_or_insert(self.bc.epochs);
        }
        let (steps, lr) = GailConfig::bc_defaults(algo);
        self.gail.bc_steps.get_or_insert(steps);
        self.gail.bc_lr.get_or_insert(lr);
        if self.learner.precision.is_none() && Precision::default_for(algo) != Precision::F64 {
            self.learner.precision = Some(Precision::default_for(algo));
        }
        if algo.is_gail() && self.selection.every > 0 {
            self.selection
                .enabled
                .get_or_insert(SelectionConfig::default_for(algo));
        }
        self.model.use_local = !no_local;
        self.model.use_global = !no_global;
        if self.model.kind != PolicyKind::Magail || !self.model.use_global {
            // How M^G is read means nothing to a policy without one: one config file serves
            // every method of a report, the /M^G ablation included.
            self.model.global_read = GlobalRead::Recurrent;
            self.global_memory = GlobalMemoryConfig::default();
        }
        if let (Some(cam), Some(_)) = (&self.camera, algo.policy_kind()) {
            let spec = TrunkSpec {
                channels: 3,
                height: self.sim.camera.height,
                width: self.sim.camera.width,
                conv: cam.conv.clone(),
                aux: AUX_FEATURES.to_vec(),
            };
            self.model.obs = ObsSpec::Features {
                dim: spec.out_dim(),
            };
            self.model.trunk = Some(spec);
        }
        if self.model.kind == PolicyKind::Magail && self.model.use_local {
            // The local memory holds one slot per frame of the episode.
            self.model.local_slots = self.sim.episode_frames;
        }
        self
    }

    /// Checks what only the resolved config (after [`TrainConfig::for_algo`]) can tell.
    pub fn validate_resolved(&self) -> Result<(), String> {
        self.validate()?;
        self.validate_global_slots()
    }

    /// MA-GAIL's global memory is built from whole demonstrations (docs/design.md §4.4:
    /// k_G = episode length × B_G demos, streamed in lockstep), or from the first k_G frames of
    /// one. Any other slot count used to fill the remainder with all-zero observations, or to
    /// build a memory narrower than the model, whose checkpoints then could not be loaded.
    fn validate_global_slots(&self) -> Result<(), String> {
        if self.model.kind != PolicyKind::Magail || !self.model.use_global {
            return Ok(());
        }
        let (k, len) = (self.model.global_slots, self.sim.episode_frames);
        let styles = magail_sim::Style::ALL.len();
        let memory = &self.global_memory;
        if !memory.is_unset() && memory.layouts.is_empty() {
            return Err(
                "global_memory.demos_per_style is set but global_memory.layouts is empty: name \
                 the tracks the memory's demos drive (or drop the section to write M^G from the \
                 training demos)"
                    .into(),
            );
        }
        if let Some(world) = memory.world(&self.sim) {
            world
                .build_tracks()
                .map_err(|e| format!("global_memory.layouts: {e}"))?;
            if self.camera.is_some() {
                return Err(
                    "global_memory.layouts works with the features observation only \
                     (a camera run would need its trunk's outputs on the memory's tracks)"
                        .into(),
                );
            }
        }
        let demos = self.demos_per_style * styles;
        // Behavioural cloning builds M^G from its training split only (the held-out demos
        // must not sit in the memory it validates with), so that split must fill it — or,
        // with `[global_memory] layouts`, the memory's own demos must.
        let (held_out, training) = if memory.layouts.is_empty() {
            let held_out = crate::data::validation_count(demos, self.bc.val_fraction);
            (held_out, demos - held_out)
        } else {
            (0, self.memory_demos_per_style() * styles)
        };
        let too_few = |needs: String, key: &str| {
            if memory.layouts.is_empty() {
                format!(
                    "{needs}, and behavioural cloning trains on {training} (demos_per_style = \
                     {} × {styles} styles, less the {held_out} that bc.val_fraction = {} holds \
                     out): raise demos_per_style or lower {key}",
                    self.demos_per_style, self.bc.val_fraction
                )
            } else {
                format!(
                    "{needs}, and global_memory.layouts has {training} (global_memory.\
                     demos_per_style = {} × {styles} styles): raise global_memory.\
                     demos_per_style or lower {key}",
                    self.memory_demos_per_style()
                )
            }
        };
        if let Some(n) = self.model.global_demos {
            if n == 0 || !k.is_multiple_of(n) {
                return Err(format!(
                    "model.global_demos = {n} must be a positive divisor of \
                     model.global_slots = {k}: every demo writes the same number of slots"
                ));
            }
            if k / n > len {
                return Err(format!(
                    "model.global_slots = {k} over model.global_demos = {n} gives windows of {} \
                     frames, longer than a demo (sim.episode_frames = {len}): raise \
                     global_demos to at least {}",
                    k / n,
                    k.div_ceil(len)
                ));
            }
            if n > training {
                return Err(too_few(
                    format!("model.global_demos = {n} needs {n} demonstrations"),
                    "global_demos",
                ));
            }
            return Ok(());
        }
        if k <= len || (k % len == 0 && k / len <= training) {
            return Ok(());
        }
        if k % len != 0 {
            return Err(format!(
                "model.global_slots = {k} does not hold whole demonstrations of \
                 sim.episode_frames = {len} frames: the global memory is built from whole \
                 demos, so use a multiple of {len} (or at most {len})"
            ));
        }
        Err(too_few(
            format!(
                "model.global_slots = {k} needs {} demonstrations of {len} frames",
                k / len
            ),
            "global_slots",
        ))
    }

    /// Memory demos per style under `[global_memory] layouts` (its own count, or the
    /// training run's).
    pub fn memory_demos_per_style(&self) -> usize {
        match self.global_memory.demos_per_style {
            0 => self.demos_per_style,
            n => n,
        }
    }

    /// The observation indices `hide_features` names (a group name covers the group).
    pub fn hidden_feature_indices(&self) -> Result<Vec<usize>, String> {
        let mut out = Vec::new();
        for name in &self.hide_features {
            if let Some(&(_, start, len)) = magail_sim::obs::FEATURE_GROUPS
                .iter()
                .find(|(g, _, _)| g == name)
            {
                out.extend(start..start + len);
            } else if let Some(i) = magail_sim::FEATURE_NAMES.iter().position(|f| f == name) {
                out.push(i);
            } else {
                let groups: Vec<&str> = magail_sim::obs::FEATURE_GROUPS
                    .iter()
                    .map(|g| g.0)
                    .collect();
                return Err(format!(
                    "hide_features: unknown feature {name:?}; expected a group ({}) or a \
                     feature name",
                    groups.join(", ")
                ));
            }
        }
        out.sort_unstable();
        out.dedup();
        Ok(out)
    }

    /// Checks the combination of values, naming the first bad one.
    pub fn validate(&self) -> Result<(), String> {
        self.sim.validate().map_err(|e| e.to_string())?;
        if self.eval.layout.is_some() {
            self.evaluation_world()
                .build_tracks()
                .map_err(|e| format!("eval.layout: {e}"))?;
        }
        let g = &self.gail;
        if g.batch_episodes == 0 || g.iterations > 1_000_000 {
            return Err("gail.batch_episodes must be positive".into());
        }
        if !(0.0..=1.0).contains(&g.gamma) || !(0.0..=1.0).contains(&g.gae_lambda) {
            return Err(format!(
                "gail.gamma and gail.gae_lambda must be within [0, 1] (got {}, {})",
                g.gamma, g.gae_lambda
            ));
        }
        if let Some(lr) = g.bc_lr
            && !(lr > 0.0 && lr.is_finite())
        {
            return Err(format!("gail.bc_lr must be positive (got {lr})"));
        }
        if g.bc_batch_episodes == Some(0) {
            return Err("gail.bc_batch_episodes must be at least 1 episode per BC step".into());
        }
        if !(g.exploration_scale > 0.0 && g.exploration_scale.is_finite()) {
            return Err(format!(
                "gail.exploration_scale must be positive (got {})",
                g.exploration_scale
            ));
        }
        if !(self.trpo.max_kl > 0.0 && self.trpo.max_kl.is_finite()) {
            return Err(format!(
                "trpo.max_kl must be positive (got {})",
                self.trpo.max_kl
            ));
        }
        if let Some(min) = self.bc.min_epochs
            && min > self.bc.epochs
        {
            return Err(format!(
                "bc.min_epochs = {min} exceeds bc.epochs = {}: BC runs at most bc.epochs epochs",
                self.bc.epochs
            ));
        }
        if !(0.0..1.0).contains(&self.bc.global_read_dropout) {
            return Err(format!(
                "bc.global_read_dropout must be within [0, 1): the share of frames whose global \
                 read is dropped (got {})",
                self.bc.global_read_dropout
            ));
        }
        if self.bc.global_build_reuse == 0 || self.bc.global_build_reuse > 1024 {
            return Err(format!(
                "bc.global_build_reuse must be within 1..=1024 minibatches per build (got {})",
                self.bc.global_build_reuse
            ));
        }
        if self.bc.shards == 0 || self.bc.shards > 1024 {
            return Err(format!(
                "bc.shards must be within 1..=1024 (got {})",
                self.bc.shards
            ));
        }
        if !(0.0..0.9).contains(&self.bc.val_fraction) {
            return Err(format!(
                "bc.val_fraction must be within [0, 0.9) (got {})",
                self.bc.val_fraction
            ));
        }
        if let Some(c) = &self.camera
            && (c.pretrain_batch == 0
                || c.pretrain_frames == 0
                || c.pretrain_lr.is_nan()
                || c.pretrain_lr <= 0.0)
        {
            return Err(
                "camera.pretrain_batch, pretrain_frames and pretrain_lr must be positive".into(),
            );
        }
        if !self.hide_features.is_empty() {
            if self.camera.is_some() {
                return Err("hide_features applies to the features observation only".into());
            }
            self.hidden_feature_indices()?;
        }
        if self.demos_per_style == 0 {
            return Err("demos_per_style must be positive".into());
        }
        if !(0.0..=1.5).contains(&self.selection.min_distance) {
            return Err(format!(
                "selection.min_distance must be a fraction of the experts' distance within 0..=1.5 (got {})",
                self.selection.min_distance
            ));
        }
        if !self.selection.is_off() && !(1..=1_000).contains(&self.selection.episodes) {
            return Err(format!(
                "selection.episodes must be within 1..=1000 when selection.every is set (got {})",
                self.selection.episodes
            ));
        }
        self.validate_knobs()?;
        self.model.validate().map_err(|e| format!("model: {e}"))
    }

    /// Every count, step size and weight in its range, by key. Why: a zero count or a NaN,
    /// negative or zero step size used to train a whole run that meant nothing (a critic of
    /// `critic_lr = nan`, BC with `grad_clip = 0` zeroing every gradient, a negative
    /// `trpo.damping` breaking conjugate gradient) and report it like any other.
    fn validate_knobs(&self) -> Result<(), String> {
        let (g, bc, trpo) = (&self.gail, &self.bc, &self.trpo);
        let counts = [
            ("gail.n_critic", g.n_critic),
            ("gail.critic_batch", g.critic_batch),
            ("gail.value_epochs", g.value_epochs),
            ("gail.expert_episodes", g.expert_episodes),
            ("gail.lockstep", g.lockstep),
            ("gail.codes", g.codes),
            ("gail.shard_episodes", g.shard_episodes),
            ("bc.batch_episodes", bc.batch_episodes),
            ("bc.frame_batch", bc.frame_batch),
            ("trpo.cg_iters", trpo.cg_iters),
        ];
        if let Some((key, v)) = counts.iter().find(|(_, v)| *v == 0) {
            return Err(format!("{key} must be at least 1 (got {v})"));
        }
        let step_sizes = [
            ("gail.critic_lr", g.critic_lr),
            ("gail.value_lr", g.value_lr),
            ("bc.lr", bc.lr),
        ];
        if let Some((key, v)) = step_sizes
            .iter()
            .find(|(_, v)| !(*v > 0.0 && v.is_finite()))
        {
            return Err(format!("{key} must be a positive step size (got {v})"));
        }
        let weights = [
            ("gail.weight_clip", g.weight_clip, "0 = no clipping"),
            ("gail.grad_penalty", g.grad_penalty, "0 = off"),
            ("gail.lambda_ra", g.lambda_ra, "0 = the /RA ablation"),
            ("gail.lambda_info", g.lambda_info, "0 = off"),
            ("trpo.damping", trpo.damping, "0 = none"),
        ];
        if let Some((key, v, zero)) = weights
            .iter()
            .find(|(_, v, _)| !(*v >= 0.0 && v.is_finite()))
        {
            return Err(format!(
                "{key} must be finite and at least 0 ({zero}; got {v})"
            ));
        }
        if bc.grad_clip.is_nan() || bc.grad_clip <= 0.0 {
            return Err(format!(
                "bc.grad_clip must be a positive gradient norm, or inf for none (got {})",
                bc.grad_clip
            ));
        }
        if !(g.fvp_fraction > 0.0 && g.fvp_fraction <= 1.0) {
            return Err(format!(
                "gail.fvp_fraction must be within (0, 1]: the share of shards the Fisher-vector \
                 products use (got {})",
                g.fvp_fraction
            ));
        }
        if !(trpo.kl_slack >= 1.0 && trpo.kl_slack.is_finite()) {
            return Err(format!(
                "trpo.kl_slack must be finite and at least 1: a step within trpo.max_kl is always \
                 accepted (got {})",
                trpo.kl_slack
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run's `config.json` (and the TOML a preset is merged through) reads back as the
    /// config written, for every preset: a field left out when it has its "off" value must
    /// read back as off, not as the quick preset's value.
    #[test]
    fn every_preset_reads_back_as_written_from_json_and_toml() {
        for name in PRESETS {
            let cfg = TrainConfig::preset(name).expect("preset");
            let json = serde_json::to_string(&cfg).expect("json");
            let back: TrainConfig = serde_json::from_str(&json).expect("read json");
            assert_eq!(back, cfg, "{name} via JSON");
            let table = toml::Table::try_from(&cfg).expect("toml");
            let back: TrainConfig = toml::Value::Table(table).try_into().expect("read toml");
            assert_eq!(back, cfg, "{name} via TOML");
        }
        assert!(
            TrainConfig::preset("tiny")
                .expect("tiny")
                .selection
                .is_off()
        );
        assert_eq!(
            TrainConfig::preset("quick").expect("quick").selection.every,
            2
        );
    }

    #[test]
    fn selection_defaults_per_method_and_an_explicit_setting_wins() {
        let quick = TrainConfig::preset("quick").expect("quick");
        let on = |cfg: &TrainConfig, algo| {
            !cfg.clone()
                .for_algo(algo, false, false, false)
                .selection
                .is_off()
        };
        assert!(on(&quick, Algo::MaGail) && on(&quick, Algo::InfoGail));
        assert!(!on(&quick, Algo::GailGru));
        let mut forced = quick.clone();
        forced.selection.enabled = Some(true);
        assert!(on(&forced, Algo::GailGru));
        forced.selection.enabled = Some(false);
        assert!(!on(&forced, Algo::MaGail));
        let tiny = TrainConfig::preset("tiny").expect("tiny");
        assert!(
            !on(&tiny, Algo::MaGail),
            "every = 0 is off whatever the method"
        );
        // Resolved, the choice is written, so the run's config.json says what it did.
        let gru = quick.for_algo(Algo::GailGru, false, false, false);
        let json = serde_json::to_string(&gru).expect("json");
        let back: TrainConfig = serde_json::from_str(&json).expect("read");
        assert_eq!(back.selection, gru.selection);
        assert_eq!(back.selection.enabled, Some(false));
    }

    #[test]
    fn selection_start_moves_only_the_validation_world_and_is_written_only_when_set() {
        let cfg = TrainConfig::preset("quick").expect("quick");
        assert_eq!(cfg.selection.start, None);
        assert_eq!(
            cfg.validation_world(),
            cfg.evaluation_world(),
            "unset: the held-out evaluation's world"
        );
        let json = |c: &TrainConfig| serde_json::to_string(c).expect("json");
        assert!(!json(&cfg).contains("\"start\":\"anywhere\""));
        let parsed: TrainConfig =
            toml::from_str("[selection]\nstart = \"anywhere\"\n").expect("toml");
        assert_eq!(parsed.selection.start, Some(StartPosition::Anywhere));
        let world = parsed.validation_world();
        assert_eq!(world.start, StartPosition::Anywhere);
        assert_eq!(
            SimConfig {
                start: StartPosition::BeforeMerge,
                ..world
            },
            parsed.evaluation_world(),
            "nothing else moves"
        );
        let mut anywhere = cfg.clone();
        anywhere.selection.start = parsed.selection.start;
        assert!(json(&anywhere).contains("\"start\":\"anywhere\""));
        let err = toml::from_str::<TrainConfig>("[selection]\nstart = \"somewhere\"\n")
            .expect_err("an unknown start");
        assert!(err.to_string().contains("somewhere"), "{err}");
    }

    /// 30 GAIL iterations at quick for every GAIL method (chosen over 12 paired seeds,
    /// RESULTS.md session 35); `tiny` and `paper` keep theirs.
    #[test]
    fn the_quick_preset_runs_30_gail_iterations_for_every_gail_method() {
        for algo in [Algo::MaGail, Algo::GailGru, Algo::InfoGail] {
            let c = TrainConfig::preset("quick")
                .expect("quick")
                .for_algo(algo, false, false, false);
            assert_eq!(c.gail.iterations, 30, "{}", algo.name());
        }
        let iterations = |p: &str| TrainConfig::preset(p).expect(p).gail.iterations;
        assert_eq!((iterations("tiny"), iterations("paper")), (2, 300));
    }

    #[test]
    fn the_quick_preset_trains_on_the_tight_mix_and_is_measured_on_the_circuit() {
        let quick = TrainConfig::preset("quick").expect("quick");
        quick.validate().expect("valid");
        let trained: Vec<&str> = quick.sim.all_layouts().collect();
        assert_eq!(trained.len(), 10);
        assert_eq!(
            trained.iter().filter(|l| **l == "circuit").count(),
            5,
            "half"
        );
        for k in 1..=5 {
            assert!(
                trained.contains(&format!("tight:{k}").as_str()),
                "tight:{k}"
            );
        }
        assert!(!trained.contains(&"technical"), "technical stays held out");
        let measured = quick.evaluation_world();
        assert_eq!(measured.all_layouts().collect::<Vec<_>>(), ["circuit"]);
        assert_eq!(quick.validation_world().all_layouts().count(), 1);
        let back: TrainConfig =
            serde_json::from_str(&serde_json::to_string(&quick).expect("json")).expect("read");
        assert_eq!(
            back, quick,
            "config.json carries the mix and the evaluation track"
        );
        for other in ["tiny", "paper"] {
            let c = TrainConfig::preset(other).expect(other);
            assert!(
                c.sim.layouts.is_empty() && c.eval.is_unset(),
                "{other}: one track"
            );
        }
    }

    #[test]
    fn an_eval_layout_moves_only_the_measured_worlds_layout_and_is_written_only_when_set() {
        let tiny = TrainConfig::preset("tiny").expect("tiny");
        assert!(tiny.eval.is_unset());
        assert_eq!(tiny.evaluation_world(), tiny.sim.evaluation_world());
        let json = |c: &TrainConfig| serde_json::to_string(c).expect("json");
        assert!(
            !json(&tiny).contains("\"eval\""),
            "unset: not in config.json"
        );
        let back: TrainConfig = serde_json::from_str(&json(&tiny)).expect("read back");
        assert!(
            back.eval.is_unset(),
            "absent reads back unset, not as the quick preset's circuit"
        );
        assert_eq!(back, tiny);
        let text = "[sim]\nlayouts = [\"oval\", \"tight:3\"]\ntraffic_cars = 9\n\
                    [selection]\nstart = \"anywhere\"\n[eval]\nlayout = \"technical\"\n";
        let mix: TrainConfig = toml::from_str(text).expect("toml");
        mix.validate().expect("valid");
        let world = mix.evaluation_world();
        assert_eq!(world.all_layouts().collect::<Vec<_>>(), ["technical"]);
        assert_eq!(world.start, StartPosition::BeforeMerge);
        assert_eq!(world.traffic_cars, 9, "the rest is the training world's");
        let mut expected = mix.sim.evaluation_world();
        expected.set_layout("technical");
        assert_eq!(world, expected, "only the layout moves");
        assert_eq!(
            mix.validation_world(),
            SimConfig {
                start: StartPosition::Anywhere,
                ..world
            },
            "validation drives the measured world, started where [selection] says"
        );
        assert_eq!(mix.sim.layouts.len(), 2, "training still drives the mix");
        let back: TrainConfig = serde_json::from_str(&json(&mix)).expect("read back");
        assert_eq!(back.eval, mix.eval);
        let bad: TrainConfig = toml::from_str("[eval]\nlayout = \"atlantis\"\n").expect("toml");
        let err = bad.validate().expect_err("an unknown layout");
        assert!(
            err.contains("eval.layout") && err.contains("atlantis"),
            "{err}"
        );
        let err = toml::from_str::<TrainConfig>("[eval]\nlayouts = [\"oval\"]\n")
            .expect_err("an unknown key");
        assert!(err.to_string().contains("layouts"), "{err}");
    }

    /// Every count, step size and weight, and the model's sizes, are refused out of range by
    /// their key — before this each of these trained a whole run silently (or, for a zero
    /// memory or embedding width, panicked inside nalgebra) — while the edge values that mean
    /// something (a zero weight = off, `grad_clip = inf` = no clipping, `kl_slack = 1`) pass.
    #[test]
    fn every_count_step_size_and_weight_is_refused_out_of_range_by_its_key() {
        type Edit = fn(&mut TrainConfig);
        let bad: &[(&str, Edit)] = &[
            ("gail.n_critic", |c| c.gail.n_critic = 0),
            ("gail.critic_batch", |c| c.gail.critic_batch = 0),
            ("gail.value_epochs", |c| c.gail.value_epochs = 0),
            ("gail.expert_episodes", |c| c.gail.expert_episodes = 0),
            ("gail.lockstep", |c| c.gail.lockstep = 0),
            ("gail.codes", |c| c.gail.codes = 0),
            ("gail.shard_episodes", |c| c.gail.shard_episodes = 0),
            ("bc.batch_episodes", |c| c.bc.batch_episodes = 0),
            ("bc.frame_batch", |c| c.bc.frame_batch = 0),
            ("trpo.cg_iters", |c| c.trpo.cg_iters = 0),
            ("gail.critic_lr", |c| c.gail.critic_lr = -1.0),
            ("gail.critic_lr", |c| c.gail.critic_lr = f64::NAN),
            ("gail.value_lr", |c| c.gail.value_lr = f64::INFINITY),
            ("bc.lr", |c| c.bc.lr = 0.0),
            ("gail.weight_clip", |c| c.gail.weight_clip = -0.1),
            ("gail.grad_penalty", |c| c.gail.grad_penalty = -1.0),
            ("gail.lambda_ra", |c| c.gail.lambda_ra = f64::NAN),
            ("gail.lambda_info", |c| c.gail.lambda_info = -1.0),
            ("trpo.damping", |c| c.trpo.damping = -1.0),
            ("bc.grad_clip", |c| c.bc.grad_clip = 0.0),
            ("bc.grad_clip", |c| c.bc.grad_clip = f64::NAN),
            ("gail.fvp_fraction", |c| c.gail.fvp_fraction = 0.0),
            ("gail.fvp_fraction", |c| c.gail.fvp_fraction = 2.0),
            ("trpo.kl_slack", |c| c.trpo.kl_slack = 0.5),
            ("model: global_slots", |c| c.model.global_slots = 0),
            ("model: local_slots", |c| c.model.local_slots = 0),
            ("model: embed_dim", |c| c.model.embed_dim = 0),
            ("model: bptt_window", |c| c.model.bptt_window = 0),
            ("model: critic_hidden", |c| {
                c.model.critic_hidden = vec![16, 0]
            }),
            ("model: value_hidden", |c| c.model.value_hidden = vec![0]),
            ("model: posterior_hidden", |c| {
                c.model.posterior_hidden = vec![0]
            }),
            ("model: init_log_std", |c| c.model.init_log_std = f64::NAN),
        ];
        for name in PRESETS {
            let base = TrainConfig::preset(name).expect("preset");
            assert_eq!(base.validate(), Ok(()), "{name}");
            for (key, edit) in bad {
                let mut cfg = base.clone();
                edit(&mut cfg);
                let err = cfg.validate().expect_err(key);
                assert!(err.contains(key), "{name}, {key}: {err}");
            }
        }
        let fine: &[Edit] = &[
            |c| c.gail.weight_clip = 0.0,
            |c| c.gail.grad_penalty = 0.0,
            |c| c.gail.lambda_ra = 0.0,
            |c| c.trpo.damping = 0.0,
            |c| c.bc.grad_clip = f64::INFINITY,
            |c| c.gail.fvp_fraction = 1.0,
            |c| c.trpo.kl_slack = 1.0,
            |c| c.gail.value_batch = 0,
            |c| c.gail.global_refresh = 0,
            |c| c.trpo.backtracks = 0,
            |c| c.bc.epochs = 0,
        ];
        for edit in fine {
            let mut cfg = TrainConfig::preset("quick").expect("quick");
            edit(&mut cfg);
            assert_eq!(cfg.validate(), Ok(()));
        }
    }

    #[test]
    fn selection_episodes_are_checked_when_selection_is_on() {
        let mut cfg = TrainConfig::preset("quick").expect("quick");
        cfg.selection.episodes = 0;
        let err = cfg.validate().expect_err("no episodes");
        assert!(err.contains("selection.episodes"), "{err}");
        cfg.selection.every = 0;
        assert_eq!(cfg.validate(), Ok(()), "off: the episode count is not used");
        let mut cfg = TrainConfig::preset("quick").expect("quick");
        assert_eq!(cfg.selection.min_distance, 0.85);
        for bad in [-0.1, f64::NAN, 2.0] {
            cfg.selection.min_distance = bad;
            let err = cfg.validate().expect_err("a bad floor");
            assert!(err.contains("selection.min_distance"), "{bad}: {err}");
        }
        cfg.selection.min_distance = 0.0;
        assert_eq!(cfg.validate(), Ok(()), "0 = no floor");
    }

    #[test]
    fn gail_bc_adam_is_fresh_unless_set_and_written_only_when_carried() {
        let mut cfg = TrainConfig::preset("quick").expect("quick").for_algo(
            Algo::MaGail,
            false,
            false,
            false,
        );
        assert_eq!(cfg.gail.bc_adam, BcAdam::Fresh);
        let json = |c: &TrainConfig| serde_json::to_string(c).expect("json");
        assert!(!json(&cfg).contains("bc_adam"), "fresh: not written");
        let parsed: TrainConfig = toml::from_str("[gail]\nbc_adam = \"carried\"\n").expect("toml");
        assert_eq!(parsed.gail.bc_adam, BcAdam::Carried);
        cfg.gail.bc_adam = BcAdam::Carried;
        assert!(json(&cfg).contains("\"bc_adam\":\"carried\""));
        let e = toml::from_str::<TrainConfig>("[gail]\nbc_adam = \"kept\"\n")
            .expect_err("unknown variant");
        assert!(e.to_string().contains("kept"), "{e}");
    }

    #[test]
    fn gail_bc_batch_episodes_defaults_to_the_bc_stages_and_is_written_only_when_set() {
        let mut cfg = TrainConfig::preset("quick").expect("quick").for_algo(
            Algo::MaGail,
            false,
            false,
            false,
        );
        assert_eq!(cfg.gail.bc_batch_episodes(cfg.bc.batch_episodes), 4);
        let json = |c: &TrainConfig| serde_json::to_string(c).expect("json");
        assert!(
            !json(&cfg).contains("bc_batch_episodes"),
            "unset: not written"
        );
        let parsed: TrainConfig = toml::from_str("[gail]\nbc_batch_episodes = 2\n").expect("toml");
        assert_eq!(parsed.gail.bc_batch_episodes(parsed.bc.batch_episodes), 2);
        cfg.gail.bc_batch_episodes = Some(2);
        assert!(json(&cfg).contains("\"bc_batch_episodes\":2"));
        assert_eq!(cfg.validate(), Ok(()));
        cfg.gail.bc_batch_episodes = Some(0);
        let err = cfg.validate().expect_err("zero episodes");
        assert!(err.contains("gail.bc_batch_episodes"), "{err}");
    }

    #[test]
    fn bc_global_build_reuse_is_written_only_when_set_and_is_bounded() {
        let mut cfg = TrainConfig::preset("quick").expect("quick");
        assert_eq!(cfg.bc.global_build_reuse, 1, "the exact build");
        let json = |c: &TrainConfig| serde_json::to_string(c).expect("json");
        assert!(
            !json(&cfg).contains("global_build_reuse"),
            "1 is not written: old configs stay byte-equal"
        );
        let parsed: TrainConfig = toml::from_str("[bc]\nglobal_build_reuse = 4\n").expect("toml");
        assert_eq!(parsed.bc.global_build_reuse, 4);
        cfg.bc.global_build_reuse = 4;
        assert!(json(&cfg).contains("\"global_build_reuse\":4"));
        assert_eq!(cfg.validate(), Ok(()));
        for bad in [0, 1025] {
            cfg.bc.global_build_reuse = bad;
            let err = cfg.validate().expect_err("out of range");
            assert!(err.contains("bc.global_build_reuse"), "{bad}: {err}");
        }
    }

    #[test]
    fn bc_global_read_dropout_is_written_only_when_set_and_is_a_share() {
        let mut cfg = TrainConfig::preset("quick").expect("quick");
        let json = |c: &TrainConfig| serde_json::to_string(c).expect("json");
        assert!(!json(&cfg).contains("global_read_dropout"));
        let parsed: TrainConfig =
            toml::from_str("[bc]\nglobal_read_dropout = 0.25\n").expect("toml");
        assert_eq!(parsed.bc.global_read_dropout, 0.25);
        cfg.bc.global_read_dropout = 0.25;
        assert!(json(&cfg).contains("\"global_read_dropout\":0.25"));
        assert_eq!(cfg.validate(), Ok(()));
        for bad in [1.0, -0.1, f64::NAN] {
            cfg.bc.global_read_dropout = bad;
            let err = cfg.validate().expect_err("outside [0, 1)");
            assert!(err.contains("bc.global_read_dropout"), "{bad}: {err}");
        }
    }

    #[test]
    fn bc_min_epochs_defaults_per_method_is_written_only_when_set_and_is_bounded() {
        let mut cfg = TrainConfig::preset("quick").expect("quick");
        assert_eq!(
            (cfg.bc.epochs, cfg.bc.patience, cfg.bc.min_epochs),
            (8, 2, None)
        );
        let json = serde_json::to_string(&cfg).expect("json");
        assert!(
            !json.contains("min_epochs"),
            "unset is not written: old configs stay byte-equal"
        );
        // MA-GAIL's BC runs every epoch; the other methods stop by patience alone.
        let ma = cfg.clone().for_algo(Algo::MaGail, false, false, false);
        assert_eq!(ma.bc.min_epochs, Some(8));
        for algo in [Algo::Bc, Algo::InfoGail, Algo::GailGru] {
            let other = cfg.clone().for_algo(algo, false, false, false);
            assert_eq!(other.bc.min_epochs, None, "{algo:?}");
            assert!(
                !serde_json::to_string(&other)
                    .expect("json")
                    .contains("min_epochs")
            );
        }
        // An explicit setting wins, for MA-GAIL too.
        cfg.bc.min_epochs = Some(4);
        let ma = cfg.clone().for_algo(Algo::MaGail, false, false, false);
        assert_eq!(ma.bc.min_epochs, Some(4));
        assert_eq!(cfg.validate(), Ok(()));
        cfg.bc.min_epochs = Some(cfg.bc.epochs + 1);
        let err = cfg.validate().expect_err("more than the epochs");
        assert!(
            err.contains("bc.min_epochs") && err.contains("bc.epochs"),
            "{err}"
        );
    }

    #[test]
    fn hidden_features_are_named_by_group_or_feature_and_checked() {
        let mut cfg = TrainConfig::preset("tiny").expect("preset");
        assert_eq!(cfg.hidden_feature_indices(), Ok(vec![]));
        cfg.hide_features = vec!["prev_action_2".into(), "prev_steer_1".into()];
        assert_eq!(cfg.hidden_feature_indices(), Ok(vec![67, 70, 71, 72]));
        assert_eq!(cfg.validate(), Ok(()));
        cfg.hide_features.push("prev_gear".into());
        let err = cfg.validate().expect_err("unknown name");
        assert!(
            err.contains("\"prev_gear\"") && err.contains("prev_action_1"),
            "{err}"
        );
        // Not written when empty: a features run's config.json is unchanged.
        let plain = TrainConfig::preset("tiny").expect("preset");
        assert!(
            !serde_json::to_string(&plain)
                .expect("json")
                .contains("hide_features")
        );
    }

    #[test]
    fn bc_steps_default_per_method_and_an_explicit_setting_wins() {
        let cfg = TrainConfig::preset("quick").expect("quick");
        assert_eq!((cfg.gail.bc_steps, cfg.gail.bc_lr), (None, None));
        let ma = cfg.clone().for_algo(Algo::MaGail, false, false, false);
        assert_eq!((ma.gail.bc_steps, ma.gail.bc_lr), (Some(20), Some(1e-3)));
        for algo in [Algo::GailGru, Algo::InfoGail] {
            let r = cfg.clone().for_algo(algo, false, false, false);
            assert_eq!(
                (r.gail.bc_steps(), r.gail.bc_lr()),
                (10, 3e-4),
                "{}",
                algo.name()
            );
        }
        // A config's own value is kept, for every method; the resolved config records it.
        let mut mine = cfg.clone();
        mine.gail.bc_steps = Some(0);
        let r = mine.for_algo(Algo::MaGail, false, false, false);
        assert_eq!((r.gail.bc_steps(), r.gail.bc_lr()), (0, 1e-3));
        let json = serde_json::to_value(&r).expect("json");
        assert_eq!(json["gail"]["bc_steps"], 0);
        // An unresolved config writes no key, and reads back unset.
        let unresolved = serde_json::to_value(&cfg).expect("json");
        assert!(unresolved["gail"].get("bc_steps").is_none());
        let back: TrainConfig = serde_json::from_value(unresolved).expect("back");
        assert_eq!(back.gail.bc_steps, None);
        let mut bad = cfg;
        bad.gail.bc_lr = Some(-1.0);
        assert!(bad.validate().expect_err("negative").contains("gail.bc_lr"));
    }

    #[test]
    fn precision_defaults_per_method_and_f32_serves_every_policy() {
        let cfg = TrainConfig::preset("tiny").expect("preset");
        assert_eq!(cfg.learner.precision, None);
        assert_eq!(cfg.learner.precision(), Precision::F64);
        // Resolved: f32 for MA-GAIL (its ablations too), f64 (and not written) for the rest; an
        // explicit setting wins.
        for (algo, want) in [
            (Algo::MaGail, Some(Precision::F32)),
            (Algo::GailGru, None),
            (Algo::InfoGail, None),
            (Algo::Bc, None),
        ] {
            let r = cfg.clone().for_algo(algo, false, false, false);
            assert_eq!(r.learner.precision, want, "{}", algo.name());
            assert_eq!(r.learner.precision(), want.unwrap_or(Precision::F64));
            let json = serde_json::to_value(&r).expect("json");
            assert_eq!(
                json.get("learner").map(|l| l["precision"].clone()),
                want.map(|p| serde_json::json!(p.name())),
                "{}",
                algo.name()
            );
        }
        let ablated = cfg.clone().for_algo(Algo::MaGail, true, true, false);
        assert_eq!(ablated.learner.precision(), Precision::F32);
        let mut mine = cfg.clone();
        mine.learner.precision = Some(Precision::F64);
        let r = mine.for_algo(Algo::MaGail, false, false, false);
        assert_eq!(r.learner.precision(), Precision::F64);
        assert_eq!(
            serde_json::to_value(&r).expect("json")["learner"]["precision"],
            "f64"
        );
        // A config written before the key existed still reads, as f64.
        let mut old = serde_json::to_value(&cfg).expect("json");
        old.as_object_mut().expect("object").remove("learner");
        let back: TrainConfig = serde_json::from_value(old).expect("config without [learner]");
        assert_eq!(back, cfg);
        // ... and an f64 config writes no [learner] table; an f32 one does.
        assert!(
            serde_json::to_value(&cfg)
                .expect("json")
                .get("learner")
                .is_none()
        );
        let f32_cfg: TrainConfig = serde_json::from_value(serde_json::json!({
            "learner": { "precision": "f32" }
        }))
        .expect("precision f32");
        assert_eq!(f32_cfg.learner.precision(), Precision::F32);
        assert_eq!(
            serde_json::to_value(&f32_cfg).expect("json")["learner"]["precision"],
            "f32"
        );
        assert!(
            serde_json::from_value::<LearnerConfig>(serde_json::json!({ "precision": "f16" }))
                .is_err()
        );
        for algo in [Algo::InfoGail, Algo::GailGru, Algo::MaGail] {
            let resolved = f32_cfg.clone().for_algo(algo, false, false, false);
            assert_eq!(resolved.validate_resolved(), Ok(()), "{}", algo.name());
        }
    }

    /// The global memory holds whole demonstrations or a prefix of one; other slot counts
    /// are refused naming the keys, and only where a global memory is built.
    #[test]
    fn global_slots_must_hold_whole_demonstrations() {
        let resolve = |c: &TrainConfig, algo: Algo, no_global: bool| {
            c.clone()
                .for_algo(algo, false, false, no_global)
                .validate_resolved()
        };
        for name in PRESETS {
            let c = TrainConfig::preset(name).expect("preset");
            assert_eq!(resolve(&c, Algo::MaGail, false), Ok(()), "{name}");
        }
        // tiny: 16-frame episodes, 32 slots (two demos); 10-frame episodes do not divide it
        let mut c = TrainConfig::preset("tiny").expect("tiny");
        c.sim.episode_frames = 10;
        let e = resolve(&c, Algo::MaGail, false).expect_err("32 slots of 10-frame demos");
        assert!(
            e.contains("model.global_slots = 32") && e.contains("sim.episode_frames = 10"),
            "{e}"
        );
        // what no global memory is built for is not checked
        assert_eq!(resolve(&c, Algo::MaGail, true), Ok(()));
        assert_eq!(resolve(&c, Algo::GailGru, false), Ok(()));
        let mut c = TrainConfig::preset("tiny").expect("tiny");
        c.model.global_slots = 40;
        assert!(
            resolve(&c, Algo::MaGail, false).is_err(),
            "40 slots of 16-frame demos"
        );
        c.model.global_slots = 12;
        assert_eq!(
            resolve(&c, Algo::MaGail, false),
            Ok(()),
            "a prefix of one demo"
        );
        // paper: 50 whole demos, and 10 per style are 30
        let mut c = TrainConfig::preset("paper").expect("paper");
        c.demos_per_style = 10;
        let e = resolve(&c, Algo::MaGail, false).expect_err("30 demos for 50");
        assert!(
            e.contains("needs 50 demonstrations") && e.contains("trains on 27"),
            "{e}"
        );
        // 51 demos hold 50, but behavioural cloning's training split (46) does not
        c.demos_per_style = 17;
        let e = resolve(&c, Algo::MaGail, false).expect_err("46 training demos for 50");
        assert!(
            e.contains("trains on 46") && e.contains("bc.val_fraction = 0.1"),
            "{e}"
        );
        c.bc.val_fraction = 0.0;
        assert_eq!(
            resolve(&c, Algo::MaGail, false),
            Ok(()),
            "51 demos, none held out"
        );
    }

    /// `model.global_demos` windows must divide the slots, fit in a demo, and come from
    /// distinct training demos.
    #[test]
    fn global_demos_must_divide_the_slots_into_windows_of_training_demos() {
        // tiny: 32 slots, 16-frame demos, 12 demos of which BC trains on 11
        let with = |n: usize| {
            let mut c = TrainConfig::preset("tiny").expect("tiny");
            c.model.global_demos = Some(n);
            c.for_algo(Algo::MaGail, false, false, false)
                .validate_resolved()
        };
        for n in [2, 4, 8] {
            assert_eq!(with(n), Ok(()), "{n} windows of {} frames", 32 / n);
        }
        let e = with(3).expect_err("32 slots in 3 windows");
        assert!(
            e.contains("global_demos = 3") && e.contains("global_slots = 32"),
            "{e}"
        );
        assert!(with(0).is_err(), "no demos");
        let e = with(1).expect_err("a 32-frame window of a 16-frame demo");
        assert!(
            e.contains("sim.episode_frames = 16") && e.contains("at least 2"),
            "{e}"
        );
        let e = with(16).expect_err("16 demos of 11");
        assert!(e.contains("trains on 11"), "{e}");
    }

    /// `[global_memory]` is read from TOML, written to config.json only when set, dropped for
    /// methods without a global memory, and refused with a reason when it cannot fill M^G.
    #[test]
    fn global_memory_layouts_are_optional_checked_and_only_for_a_global_memory() {
        let tiny = || TrainConfig::preset("tiny").expect("tiny");
        let written = serde_json::to_string(&tiny()).expect("json");
        assert!(!written.contains("global_memory"), "{written}");
        let mut c: TrainConfig = toml::from_str(
            "[global_memory]\nlayouts = [\"oval\", \"generated:3\"]\ndemos_per_style = 2\n",
        )
        .expect("toml");
        c.model = tiny().model;
        c.sim.episode_frames = tiny().sim.episode_frames;
        let world = c.global_memory.world(&c.sim).expect("a memory world");
        assert_eq!((world.layout.as_str(), world.layouts.len()), ("oval", 1));
        assert_eq!(c.memory_demos_per_style(), 2);
        let ma = c.clone().for_algo(Algo::MaGail, false, false, false);
        assert_eq!(ma.validate_resolved(), Ok(()));
        assert!(
            serde_json::to_string(&ma)
                .expect("json")
                .contains("generated:3")
        );
        for (algo, no_global) in [(Algo::GailGru, false), (Algo::MaGail, true)] {
            let other = c.clone().for_algo(algo, false, false, no_global);
            assert!(other.global_memory.is_unset(), "{}", algo.name());
        }
        // tiny's 32 slots hold two 16-frame demos; one per style would be 3, none would not do
        let mut few = ma.clone();
        few.model.global_slots = 4 * 16;
        few.global_memory.demos_per_style = 1;
        let e = few.validate_resolved().expect_err("4 demos of 3");
        assert!(
            e.contains("global_memory.layouts has 3")
                && e.contains("global_memory.demos_per_style"),
            "{e}"
        );
        let mut bad = ma.clone();
        bad.global_memory.layouts = vec!["nowhere".into()];
        let e = bad.validate_resolved().expect_err("unknown layout");
        assert!(
            e.contains("global_memory.layouts") && e.contains("nowhere"),
            "{e}"
        );
        let mut no_layouts = ma;
        no_layouts.global_memory.layouts.clear();
        let e = no_layouts
            .validate_resolved()
            .expect_err("a count without layouts");
        assert!(e.contains("global_memory.layouts is empty"), "{e}");
    }
}
