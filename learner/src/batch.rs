//! On-policy trajectories batched for the learner's update: shards of equal-length episodes in
//! lockstep with the policy's forward pass at the old θ and what the critic and the value net
//! see (docs/design.md §5.2). Every per-frame vector of an update runs in this batch order.

use crate::config::{Precision, TrainConfig};
use magail_actor::Trajectory;
use magail_model::gaussian;
use magail_model::layers::MlpCache;
use magail_model::nets::{Policy, PolicyCache};
use magail_model::policy::{GaussianPolicy, SeqBatch, weighted_log_prob_grad};
use nalgebra::DMatrix;
use rayon::prelude::*;

/// Whether `cfg` updates `policy` in f32 (`[learner] precision = "f32"`, MLP policies; the
/// other policies are refused by [`TrainConfig::validate_resolved`]).
pub fn f32_update(cfg: &TrainConfig, policy: &Policy<f64>) -> bool {
    cfg.learner.precision() == Precision::F32 && matches!(policy, Policy::Mlp(_))
}

/// Episodes of equal length batched in lockstep, with everything TRPO needs at the old θ.
#[derive(Debug)]
pub(crate) struct Group {
    pub(crate) batch: SeqBatch<f64>,
    /// Actions as sampled (the log-probabilities refer to these).
    pub(crate) actions: DMatrix<f64>,
    /// Actions as executed (clamped into range): what the critic sees.
    pub(crate) executed: DMatrix<f64>,
    pub(crate) codes: Vec<usize>,
    pub(crate) old_means: DMatrix<f64>,
    pub(crate) old_logp: Vec<f64>,
    pub(crate) cache: PolicyCache<f64>,
    pub(crate) critic_states: DMatrix<f64>,
    pub(crate) local_reads: Option<DMatrix<f64>>,
}

/// Trajectory indices grouped by episode length, with the length.
fn group_trajectories(trajs: &[Trajectory]) -> Vec<(Vec<usize>, usize)> {
    let mut by_len: Vec<(usize, Vec<usize>)> = Vec::new();
    for (i, t) in trajs.iter().enumerate() {
        match by_len.iter_mut().find(|(l, _)| *l == t.frames()) {
            Some((_, v)) => v.push(i),
            None => by_len.push((t.frames(), vec![i])),
        }
    }
    by_len
        .into_iter()
        .filter(|(l, _)| *l > 0)
        .map(|(l, v)| (v, l))
        .collect()
}

fn build_group(
    policy: &Policy<f64>,
    trajs: &[Trajectory],
    members: Vec<usize>,
    steps: usize,
    inputs_only: bool,
) -> Group {
    let batch = members.len();
    let dim = trajs[members[0]].obs_dim;
    let code_dim = policy.config().code_dim;
    let mut obs = DMatrix::zeros(dim, steps * batch);
    let mut actions = DMatrix::zeros(3, steps * batch);
    let mut executed = DMatrix::zeros(3, steps * batch);
    let ranges = [(-1.0, 1.0), (0.0, 1.0), (0.0, 1.0)];
    // Column slices rather than element indexing: this copy is on every iteration's path.
    let (o, a_s, e_s) = (
        obs.as_mut_slice(),
        actions.as_mut_slice(),
        executed.as_mut_slice(),
    );
    for (b, &i) in members.iter().enumerate() {
        let t = &trajs[i];
        for f in 0..steps {
            let col = f * batch + b;
            for (d, s) in o[col * dim..(col + 1) * dim]
                .iter_mut()
                .zip(&t.obs[f * dim..(f + 1) * dim])
            {
                *d = *s as f64;
            }
            for k in 0..3 {
                let a = t.actions[f * 3 + k] as f64;
                a_s[col * 3 + k] = a;
                e_s[col * 3 + k] = a.clamp(ranges[k].0, ranges[k].1);
            }
        }
    }
    let codes: Vec<usize> = members
        .iter()
        .map(|&i| trajs[i].code.unwrap_or(0))
        .collect();
    let mut sb = SeqBatch::new(obs, steps, batch);
    if code_dim > 0 {
        sb = sb.with_code(DMatrix::from_fn(code_dim, batch, |k, b| {
            if codes[b] == k { 1.0 } else { 0.0 }
        }));
    }
    let (old_means, old_logp, cache) = match (inputs_only, policy) {
        // The f32 path runs its own forward at θ_old: keep the network input only.
        (true, Policy::Mlp(p)) => (
            DMatrix::zeros(p.cfg.act_dim, 0),
            Vec::new(),
            PolicyCache::Mlp(Box::new(MlpCache {
                xs: vec![p.input(&sb)],
            })),
        ),
        _ => {
            let (old_means, cache) = policy.forward(&sb);
            let old_logp = gaussian::log_prob(&old_means, policy.log_std(), &actions);
            (old_means, old_logp, cache)
        }
    };
    let critic_states = critic_states(policy, &sb, &cache);
    let local_reads = cache.local_reads();
    Group {
        batch: sb,
        actions,
        executed,
        codes,
        old_means,
        old_logp,
        cache,
        critic_states,
        local_reads,
    }
}

pub(crate) fn critic_states(
    policy: &Policy<f64>,
    sb: &SeqBatch<f64>,
    cache: &PolicyCache<f64>,
) -> DMatrix<f64> {
    match cache.augmented() {
        Some(aug) => aug.clone(),
        // An MLP's input is the normalised observation (then the code, if any): the same
        // numbers, without normalising again.
        None if let PolicyCache::Mlp(c) = cache
            && policy.normalizer().dim() == sb.obs.nrows()
            && c.xs.first().is_some_and(|x| x.nrows() >= sb.obs.nrows()) =>
        {
            c.xs[0].rows(0, sb.obs.nrows()).into_owned()
        }
        None => {
            let mut x = sb.obs.clone();
            if policy.normalizer().dim() == x.nrows() {
                policy.normalizer().apply(&mut x);
            }
            x
        }
    }
}

/// On-policy trajectories batched for the learner: shards of a few equal-length episodes in
/// lockstep (the unit of parallel work on the rayon pool), each with the policy's forward pass
/// at the old θ, plus the states and executed actions the critic and the value net see. Every
/// per-frame vector of the update (rewards, values, advantages) runs in *batch order*: shard
/// after shard, column `t·batch + b` within a shard.
#[derive(Debug)]
pub struct PolicyBatch {
    pub(crate) groups: Vec<Group>,
    /// Critic and value-net inputs (s̀ or the normalised observation), batch order.
    pub states: DMatrix<f64>,
    /// Actions as executed (clamped into range), batch order.
    pub executed: DMatrix<f64>,
    /// Actions as sampled from the policy (before the simulator's clamp), batch order.
    pub sampled: DMatrix<f64>,
    /// Built by [`PolicyBatch::for_update`] for the f32 path: no f64 forward at θ_old.
    pub(crate) inputs_only: bool,
}

impl PolicyBatch {
    /// Groups `trajs` by length into shards of at most `shard_episodes` episodes and runs the
    /// policy forward on every shard (in parallel). Empty trajectories are skipped.
    pub fn new(policy: &Policy<f64>, trajs: &[Trajectory], shard_episodes: usize) -> PolicyBatch {
        PolicyBatch::build(policy, trajs, shard_episodes, false)
    }

    /// The batch [`crate::update::policy_update`] needs under `cfg`: [`PolicyBatch::new`], except that on the
    /// f32 path (`[learner] precision = "f32"`, MLP policy) the f64 forward at θ_old is
    /// skipped — that path runs its own — and each shard keeps only the network input.
    pub fn for_update(
        policy: &Policy<f64>,
        trajs: &[Trajectory],
        cfg: &TrainConfig,
    ) -> PolicyBatch {
        PolicyBatch::build(
            policy,
            trajs,
            cfg.gail.shard_episodes,
            f32_update(cfg, policy),
        )
    }

    fn build(
        policy: &Policy<f64>,
        trajs: &[Trajectory],
        shard_episodes: usize,
        inputs_only: bool,
    ) -> PolicyBatch {
        let shards: Vec<(Vec<usize>, usize)> = group_trajectories(trajs)
            .into_iter()
            .flat_map(|(members, steps)| {
                members
                    .chunks(shard_episodes.max(1))
                    .map(|c| (c.to_vec(), steps))
                    .collect::<Vec<_>>()
            })
            .collect();
        let groups: Vec<Group> = shards
            .into_par_iter()
            .map(|(members, steps)| build_group(policy, trajs, members, steps, inputs_only))
            .collect();
        let states = crate::data::hcat(groups.iter().map(|gr| &gr.critic_states));
        let executed = crate::data::hcat(groups.iter().map(|gr| &gr.executed));
        let sampled = crate::data::hcat(groups.iter().map(|gr| &gr.actions));
        PolicyBatch {
            groups,
            states,
            executed,
            sampled,
            inputs_only,
        }
    }

    /// Frames in the batch.
    pub fn frames(&self) -> usize {
        self.groups.iter().map(|gr| gr.batch.len()).sum()
    }

    /// Shards (lockstep groups of equal-length episodes).
    pub fn shards(&self) -> usize {
        self.groups.len()
    }

    /// Per shard, in batch order: the forward cache at the old θ and the sampled actions
    /// (what the f32 path of [`crate::update::policy_update`] starts from).
    pub(crate) fn mlp_inputs(&self) -> impl Iterator<Item = (&PolicyCache<f64>, &DMatrix<f64>)> {
        self.groups.iter().map(|gr| (&gr.cache, &gr.actions))
    }

    /// One forward and one backward pass of the policy's log-likelihood over every shard (in
    /// parallel, like the update), returning the mean log-likelihood of the sampled actions.
    /// This is the unit `magail bench learner` measures a whole iteration against.
    pub fn forward_backward(&self, policy: &Policy<f64>) -> f64 {
        let n = self.frames().max(1) as f64;
        self.groups
            .par_iter()
            .map(|gr| {
                let mut p = policy.clone();
                let w = vec![1.0 / n; gr.batch.len()];
                let (lp, _) = weighted_log_prob_grad(&mut p, &gr.batch, &gr.actions, &w);
                lp.iter().sum::<f64>() / n
            })
            .sum()
    }
}
