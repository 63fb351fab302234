//! The reward of a GAIL iteration, one named function per term (docs/design.md §5.4):
//!
//! ```text
//! r_t = standardise(D_w(s̀_t, a_t)) [− min, if positive]   critic_score        (WGAN critic)
//!     − λ0 · (1 − cos(m^L_t, m^L_{t−1}))     (t > 0)       memory_smoothness   (MA-GAIL)
//!     + λ1 · log Q(c | s_t, a_t)                            information_term    (InfoGAIL)
//! V(lost car) = r_min / (1 − γ)   (absorbing = true)        absorbing_value     (DAC)
//! ```
//!
//! Each term is a per-frame vector in the column order of the shard it came from
//! (`t · batch + b`), so [`crate::gail::gail_update`] adds them frame by frame in the same
//! order as ever (same bits). The InfoGAIL posterior's own training step is here too
//! ([`fit_posterior`]): it is the other half of the information term.

use crate::config::{GailConfig, RewardForm};
use crate::gae::standardise;
use magail_model::nets::{Critic, Posterior};
use magail_model::normalizer::Normalizer;
use magail_model::optim::Adam;
use nalgebra::{DMatrix, DVectorView};

/// The critic-score term: `D_w(s̀, a)` of every policy frame, standardised over the batch
/// (zero mean, unit variance) — and with [`RewardForm::Positive`] shifted so the batch's
/// lowest frame scores 0 — and the raw mean score before standardising (the "policy score"
/// of the metrics log).
pub fn critic_score(
    critic: &Critic<f64>,
    states: &DMatrix<f64>,
    actions: &DMatrix<f64>,
    form: RewardForm,
) -> (Vec<f64>, f64) {
    let mut r: Vec<f64> = critic.score(states, actions).0.iter().copied().collect();
    let raw_mean = r.iter().sum::<f64>() / r.len().max(1) as f64;
    standardise(&mut r);
    if form == RewardForm::Positive {
        let lowest = r.iter().copied().fold(f64::INFINITY, f64::min);
        if lowest.is_finite() {
            r.iter_mut().for_each(|x| *x -= lowest);
        }
    }
    (r, raw_mean)
}

/// The memory-smoothness term of MA-GAIL's reward augmentation:
/// `−λ0 · (1 − cos(m^L_t, m^L_{t−1}))` at every frame t > 0 of each episode, 0 at its first
/// frame. `local_reads` holds the local-memory read m^L of a shard of `batch` lockstep
/// episodes (column `t · batch + b`). A zero read has cosine 1 with anything (no penalty).
pub fn memory_smoothness(local_reads: &DMatrix<f64>, batch: usize, lambda_ra: f64) -> Vec<f64> {
    let mut out = vec![0.0; local_reads.ncols()];
    for (col, r) in out.iter_mut().enumerate().skip(batch) {
        let c = cosine(local_reads.column(col), local_reads.column(col - batch));
        *r = -lambda_ra * (1.0 - c);
    }
    out
}

fn cosine(a: DVectorView<'_, f64>, b: DVectorView<'_, f64>) -> f64 {
    let (na, nb) = (a.norm(), b.norm());
    if na < 1e-12 || nb < 1e-12 {
        1.0
    } else {
        a.dot(&b) / (na * nb)
    }
}

/// The posterior's input: the observation, normalised as the policy normalises it.
fn posterior_input(obs: &DMatrix<f64>, normalizer: &Normalizer<f64>) -> DMatrix<f64> {
    let mut x = obs.clone();
    if normalizer.dim() == x.nrows() {
        normalizer.apply(&mut x);
    }
    x
}

/// InfoGAIL's information term `λ1 · log Q(c | s_t, a_t)` of a shard of `codes.len()`
/// lockstep episodes, each with its latent code; `actions` are the executed ones.
pub fn information_term(
    posterior: &Posterior<f64>,
    normalizer: &Normalizer<f64>,
    obs: &DMatrix<f64>,
    actions: &DMatrix<f64>,
    codes: &[usize],
    lambda_info: f64,
) -> Vec<f64> {
    let logq = posterior.log_probs(&posterior_input(obs, normalizer), actions);
    let batch = codes.len().max(1);
    (0..obs.ncols())
        .map(|col| lambda_info * logq[(codes[col % batch], col)])
        .collect()
}

/// Five Adam steps of the posterior's likelihood of the codes the shard's episodes were
/// driven with (the discriminating half of InfoGAIL's mutual-information bound).
pub fn fit_posterior(
    posterior: &mut Posterior<f64>,
    opt: &mut Adam,
    normalizer: &Normalizer<f64>,
    obs: &DMatrix<f64>,
    actions: &DMatrix<f64>,
    codes: &[usize],
) {
    let x = posterior_input(obs, normalizer);
    let batch = codes.len().max(1);
    let per_frame: Vec<usize> = (0..obs.ncols()).map(|col| codes[col % batch]).collect();
    for _ in 0..5 {
        posterior.nll_grad(&x, actions, &per_frame);
        opt.step_module(posterior);
    }
}

/// The value of the state after an episode that ended before the time limit (the car was
/// lost off the road). With `absorbing` off (the default), 0 — but rewards are standardised
/// to mean 0, so wherever the policy scores below average, ending the episode raises the
/// return: GAIL is not told that giving up is bad. With it on, the lost car sits in an
/// absorbing state forever (as in Kostrikov et al.'s Discriminator-Actor-Critic): the experts
/// never reach it, so an ideal critic would score it no higher than anything the policy did,
/// and it is given the batch's lowest per-frame reward for every remaining step,
/// r_min / (1 − γ). Off by default because in two quick MA-GAIL runs it did not help (seed 0:
/// 49.0 off-road frames against 6.7 without; seed 1: 66.1 against 56.3).
pub fn absorbing_value(rewards: &[f64], g: &GailConfig) -> f64 {
    let worst = rewards.iter().copied().fold(f64::INFINITY, f64::min);
    if !g.absorbing || !worst.is_finite() {
        return 0.0;
    }
    worst / (1.0 - g.gamma).max(1e-6)
}

#[cfg(test)]
mod tests {
    use super::*;
    use magail_model::layers::Act;

    #[test]
    fn a_lost_car_is_worth_the_worst_reward_forever() {
        let mut g = GailConfig {
            gamma: 0.9,
            absorbing: true,
            ..Default::default()
        };
        let r = [0.5, -2.0, 1.0];
        assert!((absorbing_value(&r, &g) - (-2.0 / 0.1)).abs() < 1e-12);
        // Ending early is then worse than going on at the worst per-frame reward: the
        // discounted sum of r_min over any finite horizon is above r_min / (1 − γ).
        let horizon: f64 = (0..50).map(|k| -2.0 * 0.9f64.powi(k)).sum();
        assert!(absorbing_value(&r, &g) < horizon);
        g.absorbing = false;
        assert_eq!(absorbing_value(&r, &g), 0.0);
        assert_eq!(absorbing_value(&[], &g), 0.0);
    }

    /// Closed form: reads that turn by a known angle between frames are penalised by
    /// λ0 (1 − cos angle); the first frame of each episode and a zero read are not.
    #[test]
    fn memory_smoothness_is_lambda_times_one_minus_the_cosine_of_consecutive_reads() {
        // Two lockstep episodes, three frames: columns t·2 + b.
        let angle = |k: f64| [k.cos(), k.sin()];
        let cols = [
            angle(0.0),
            [0.0, 0.0],
            angle(0.3),
            [1.0, 0.0],
            angle(0.9),
            [0.0, 2.0],
        ];
        let m = DMatrix::from_fn(2, 6, |r, c| cols[c][r]);
        let s = memory_smoothness(&m, 2, 0.5);
        assert_eq!(s[0], 0.0);
        assert_eq!(s[1], 0.0);
        assert!((s[2] - (-0.5 * (1.0 - 0.3f64.cos()))).abs() < 1e-12);
        assert_eq!(s[3], 0.0, "a zero read before: cosine taken as 1");
        assert!((s[4] - (-0.5 * (1.0 - 0.6f64.cos()))).abs() < 1e-12);
        assert!(
            (s[5] - (-0.5 * (1.0 - 0.0))).abs() < 1e-12,
            "orthogonal reads"
        );
        assert!(memory_smoothness(&m, 2, 0.0).iter().all(|&x| x == 0.0));
    }

    /// The critic term is the standardised score, and its raw mean is the critic's mean.
    #[test]
    fn critic_score_is_the_standardised_critic_output() {
        let critic = Critic::<f64>::new(4, 3, &[8], Act::Tanh, 5);
        let s = DMatrix::from_fn(4, 7, |r, c| (r as f64 - c as f64 * 0.3).sin());
        let a = DMatrix::from_fn(3, 7, |r, c| ((r + 2 * c) as f64).cos() * 0.5);
        let (r, raw) = critic_score(&critic, &s, &a, RewardForm::Standardised);
        let d: Vec<f64> = critic.score(&s, &a).0.iter().copied().collect();
        let mean = d.iter().sum::<f64>() / 7.0;
        assert!((raw - mean).abs() < 1e-15);
        let sd = (d.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 7.0).sqrt();
        for (ri, di) in r.iter().zip(&d) {
            assert!((ri - (di - mean) / sd).abs() < 1e-6, "{ri} vs {di}");
        }
        // The positive form: the same, shifted so the lowest frame scores exactly 0.
        let (p, _) = critic_score(&critic, &s, &a, RewardForm::Positive);
        let dmin = d.iter().copied().fold(f64::INFINITY, f64::min);
        for (pi, di) in p.iter().zip(&d) {
            assert!(*pi >= 0.0);
            assert!((pi - (di - dmin) / sd).abs() < 1e-6, "{pi} vs {di}");
        }
    }

    /// The information term is λ1 log Q(c | s, a) of each episode's own code, and the
    /// posterior's fit raises the likelihood of those codes.
    #[test]
    fn information_term_is_lambda_log_q_of_each_episodes_code() {
        let mut q = Posterior::<f64>::new(4, 3, 2, &[8], Act::Tanh, 9);
        let norm = Normalizer::identity(4);
        let obs = DMatrix::from_fn(4, 6, |r, c| ((r * 3 + c) as f64 * 0.7).sin());
        let act = DMatrix::from_fn(3, 6, |r, c| ((r + c) as f64 * 0.4).cos());
        let codes = [1, 0];
        let term = information_term(&q, &norm, &obs, &act, &codes, 0.25);
        let lq = q.log_probs(&obs, &act);
        for col in 0..6 {
            assert_eq!(term[col], 0.25 * lq[(codes[col % 2], col)]);
            assert!(term[col] <= 0.0, "a log-probability is ≤ 0");
        }
        let mut opt = Adam::new(magail_model::params::ModuleExt::num_params(&q), 1e-2);
        let before: f64 = term.iter().sum();
        for _ in 0..10 {
            fit_posterior(&mut q, &mut opt, &norm, &obs, &act, &codes);
        }
        let after: f64 = information_term(&q, &norm, &obs, &act, &codes, 0.25)
            .iter()
            .sum();
        assert!(after > before, "fitting raised log Q: {before} → {after}");
    }
}
