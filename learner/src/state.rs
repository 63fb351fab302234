//! What the adversarial stage trains and carries from one iteration to the next: the policy,
//! the critic, the value net, InfoGAIL's posterior, their optimisers, the policy version and
//! the stage's random stream, and what model selection has seen. Checkpoints save exactly
//! this.

use crate::config::{BcAdam, TrainConfig};
use crate::selection::Selection;
use magail_model::Rng;
use magail_model::config::PolicyKind;
use magail_model::nets::{Critic, Policy, Posterior, ValueNet};
use magail_model::optim::{Adam, RmsProp};
use magail_model::params::ModuleExt;

/// Everything the adversarial stage trains, plus its counters.
#[derive(Clone, Debug)]
pub struct GailState {
    pub policy: Policy<f64>,
    pub critic: Critic<f64>,
    pub critic_opt: RmsProp,
    pub value: ValueNet<f64>,
    pub value_opt: Adam,
    pub posterior: Option<(Posterior<f64>, Adam)>,
    /// The BC steps' Adam under `gail.bc_adam = "carried"` (None: a fresh one every iteration).
    pub bc_opt: Option<Adam>,
    /// Policy version: bumped by every TRPO iteration.
    pub version: u64,
    pub iteration: usize,
    pub rng: Rng,
    /// The candidates scored on validation episodes so far and the best one's policy (empty
    /// without `[selection]`).
    pub selection: Selection,
}

impl GailState {
    /// The policy the run delivers: the one selection chose, or the last iterate without
    /// selection.
    pub fn result_policy(&self) -> (&Policy<f64>, u64) {
        match &self.selection.chosen {
            Some(c) => (&c.policy, c.score.version),
            None => (&self.policy, self.version),
        }
    }

    pub fn new(policy: Policy<f64>, cfg: &TrainConfig) -> GailState {
        let m = policy.config().clone();
        let state_dim = critic_state_dim(&policy);
        let critic = Critic::new(state_dim, m.act_dim, &m.critic_hidden, m.act, m.seed ^ 0xC1);
        let value = ValueNet::new(state_dim, &m.value_hidden, m.act, m.seed ^ 0xA1);
        let posterior = (m.code_dim > 0).then(|| {
            let q = Posterior::new(
                m.obs_dim(),
                m.act_dim,
                m.code_dim,
                &m.posterior_hidden,
                m.act,
                m.seed ^ 0x90,
            );
            let opt = Adam::new(q.num_params(), 1e-3);
            (q, opt)
        });
        let bc_opt = (cfg.gail.bc_adam == BcAdam::Carried)
            .then(|| Adam::new(policy.num_params(), cfg.gail.bc_lr()));
        GailState {
            bc_opt,
            critic_opt: RmsProp::new(critic.num_params(), cfg.gail.critic_lr),
            value_opt: Adam::new(value.num_params(), cfg.gail.value_lr),
            critic,
            value,
            posterior,
            policy,
            version: 1,
            iteration: 0,
            rng: Rng::new(cfg.seed ^ 0x6A11),
            selection: Selection::default(),
        }
    }
}

/// Width of what the critic and the value net see: s̀ for MA-GAIL, the normalised
/// observation for the other policies.
pub fn critic_state_dim(policy: &Policy<f64>) -> usize {
    let c = policy.config();
    if c.kind == PolicyKind::Magail {
        c.aug_dim
    } else {
        c.obs_dim()
    }
}
