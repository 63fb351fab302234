//! Model selection on validation episodes (`[selection]`, [`SelectionConfig`]): which of a
//! GAIL run's iterates is its result.
//!
//! The validation episodes are evaluation episodes of another base seed
//! ([`validation_seeds`]): the same world and action mode as the held-out evaluation, but
//! never its episodes, so the held-out score of the chosen policy stays an unbiased estimate.
//! `magail eval --run DIR --seed S+100` drives the same episodes (S the run's seed).

use crate::config::SelectionConfig;
use crate::eval::eval_seeds;
use magail_model::nets::Policy;
use magail_sim::metrics::Emergent;
use serde::{Deserialize, Serialize};

/// Validation seeds are the evaluation seeds of `seed + VALIDATION_SEED_OFFSET`.
pub const VALIDATION_SEED_OFFSET: u64 = 100;

/// The validation episodes' seeds of a run with base seed `base`: evaluation seeds (top bit
/// set, so never a demo or training seed) of another base than the held-out evaluation's.
pub fn validation_seeds(base: u64, n: usize) -> Vec<u64> {
    eval_seeds(base.wrapping_add(VALIDATION_SEED_OFFSET), n)
}

/// One candidate's score on the validation episodes (means per trajectory).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValidationScore {
    /// GAIL iterations completed when it was scored (0 = the BC start).
    pub iteration: usize,
    pub version: u64,
    pub distance_km: f64,
    pub offroad_frames: f64,
    pub collisions: f64,
}

impl ValidationScore {
    pub fn new(iteration: usize, version: u64, e: &Emergent) -> ValidationScore {
        ValidationScore {
            iteration,
            version,
            distance_km: e.distance_km,
            offroad_frames: e.offroad_frames,
            collisions: e.collisions,
        }
    }

    /// The selection rule, with `floor_km` the distance floor (0 = none): a candidate that
    /// reaches the floor beats one that does not; of two that do, fewer off-road frames win,
    /// then the longer distance; of two that do not, the longer distance. Equal scores keep the
    /// earlier candidate (a strict order, so the choice never depends on ties).
    pub fn beats(&self, other: &ValidationScore, floor_km: f64) -> bool {
        let (mine, theirs) = (self.distance_km >= floor_km, other.distance_km >= floor_km);
        if mine != theirs {
            return mine;
        }
        if !mine {
            return self.distance_km > other.distance_km;
        }
        self.offroad_frames < other.offroad_frames
            || (self.offroad_frames == other.offroad_frames && self.distance_km > other.distance_km)
    }
}

/// What selection has seen so far: every candidate's score, and the best one's policy. Part of
/// [`crate::state::GailState`], so checkpoints carry it and `--resume` keeps the best so far.
#[derive(Clone, Debug, Default)]
pub struct Selection {
    /// Oldest first.
    pub candidates: Vec<ValidationScore>,
    pub chosen: Option<Chosen>,
}

/// The distance floor in km: `min_distance` × the experts' mean distance on the validation
/// episodes (a fraction of what is drivable there, so one setting serves every world).
pub fn distance_floor_km(cfg: &SelectionConfig, experts_km: f64) -> f64 {
    cfg.min_distance * experts_km
}

/// The best candidate so far.
#[derive(Clone, Debug)]
pub struct Chosen {
    pub score: ValidationScore,
    pub policy: Policy<f64>,
}

impl Selection {
    /// Records a candidate; returns whether it is the new choice under the distance floor
    /// `floor_km` ([`distance_floor_km`]; the same for every candidate of a run).
    pub fn offer(&mut self, score: ValidationScore, policy: &Policy<f64>, floor_km: f64) -> bool {
        self.candidates.push(score);
        let better = self
            .chosen
            .as_ref()
            .is_none_or(|c| score.beats(&c.score, floor_km));
        if better {
            self.chosen = Some(Chosen {
                score,
                policy: policy.clone(),
            });
        }
        better
    }

    /// Whether the policy after `iteration` completed iterations still needs scoring.
    pub fn wants(&self, cfg: &SelectionConfig, iteration: usize, total: usize) -> bool {
        cfg.due(iteration, total)
            && self
                .candidates
                .last()
                .is_none_or(|c| c.iteration < iteration)
    }

    /// The summary `eval.json` carries.
    pub fn summary(&self, cfg: &SelectionConfig, floor_km: f64) -> Option<SelectionSummary> {
        let chosen = self.chosen.as_ref()?;
        Some(SelectionSummary {
            every: cfg.every,
            episodes: cfg.episodes,
            min_distance_km: floor_km,
            chosen: chosen.score,
            candidates: self.candidates.clone(),
        })
    }
}

/// Which iterate a run chose and what every candidate scored (in `eval.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SelectionSummary {
    pub every: usize,
    pub episodes: usize,
    /// The distance floor the choice was made under (km per validation trajectory; absent in
    /// runs before the floor existed, which chose without one).
    #[serde(default)]
    pub min_distance_km: f64,
    pub chosen: ValidationScore,
    pub candidates: Vec<ValidationScore>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn score(iteration: usize, offroad_frames: f64, distance_km: f64) -> ValidationScore {
        ValidationScore {
            iteration,
            version: iteration as u64 + 1,
            distance_km,
            offroad_frames,
            collisions: 0.0,
        }
    }

    #[test]
    fn fewer_off_road_frames_win_then_the_longer_distance_then_the_earlier() {
        let policy = Policy::<f64>::new(&magail_model::config::ModelConfig::tiny());
        let mut sel = Selection::default();
        assert!(sel.offer(score(0, 5.0, 0.9), &policy, 0.0));
        assert!(
            !sel.offer(score(2, 6.0, 1.0), &policy, 0.0),
            "more off-road frames lose"
        );
        assert!(
            sel.offer(score(4, 1.0, 0.5), &policy, 0.0),
            "fewer off-road frames win"
        );
        assert!(
            !sel.offer(score(6, 1.0, 0.4), &policy, 0.0),
            "a tie goes to the longer distance"
        );
        assert!(sel.offer(score(8, 1.0, 0.6), &policy, 0.0));
        assert!(
            !sel.offer(score(10, 1.0, 0.6), &policy, 0.0),
            "an exact tie keeps the earlier"
        );
        assert_eq!(sel.chosen.as_ref().map(|c| c.score.iteration), Some(8));
        assert_eq!(sel.candidates.len(), 6);
    }

    /// With a distance floor, a candidate that crawls loses to one that drives far enough
    /// whatever their off-road frames; below the floor the longer distance wins; at or above
    /// it the rule without a floor applies.
    #[test]
    fn below_the_distance_floor_only_the_distance_counts() {
        let policy = Policy::<f64>::new(&magail_model::config::ModelConfig::tiny());
        let floor = 0.85;
        let mut sel = Selection::default();
        assert!(sel.offer(score(0, 0.0, 0.6), &policy, floor));
        assert!(
            sel.offer(score(2, 0.0, 0.7), &policy, floor),
            "below the floor the longer distance wins"
        );
        assert!(
            !sel.offer(score(4, 9.0, 0.65), &policy, floor),
            "below the floor a shorter distance loses"
        );
        assert!(
            sel.offer(score(6, 12.0, 0.85), &policy, floor),
            "reaching the floor beats crawling clean"
        );
        assert!(
            !sel.offer(score(8, 0.0, 0.84), &policy, floor),
            "and crawling clean never takes it back"
        );
        assert!(
            sel.offer(score(10, 3.0, 0.9), &policy, floor),
            "above the floor fewer off-road frames win"
        );
        assert!(!sel.offer(score(12, 3.0, 0.88), &policy, floor));
        assert_eq!(sel.chosen.as_ref().map(|c| c.score.iteration), Some(10));
        // The floor is a fraction of the experts' distance; 0 is the rule without one.
        let cfg = SelectionConfig::default();
        assert_eq!(distance_floor_km(&cfg, 1.0), cfg.min_distance);
        let none = SelectionConfig {
            min_distance: 0.0,
            ..cfg
        };
        assert_eq!(distance_floor_km(&none, 1.0), 0.0);
    }

    #[test]
    fn candidates_are_every_nth_iterate_the_bc_start_and_the_last_each_scored_once() {
        let cfg = SelectionConfig {
            every: 3,
            episodes: 2,
            enabled: None,
            ..SelectionConfig::default()
        };
        let due: Vec<usize> = (0..=7).filter(|&n| cfg.due(n, 7)).collect();
        assert_eq!(due, vec![0, 3, 6, 7]);
        let off = SelectionConfig {
            every: 0,
            episodes: 2,
            enabled: None,
            ..SelectionConfig::default()
        };
        assert!((0..=7).all(|n| !off.due(n, 7)));
        let disabled = SelectionConfig {
            enabled: Some(false),
            ..cfg.clone()
        };
        assert!((0..=7).all(|n| !disabled.due(n, 7)));
        let policy = Policy::<f64>::new(&magail_model::config::ModelConfig::tiny());
        let mut sel = Selection::default();
        assert!(sel.wants(&cfg, 3, 7));
        sel.offer(score(3, 1.0, 1.0), &policy, 0.0);
        assert!(
            !sel.wants(&cfg, 3, 7),
            "a resumed run does not score an iterate twice"
        );
        assert!(sel.wants(&cfg, 6, 7));
    }

    #[test]
    fn validation_episodes_are_never_evaluation_demo_or_training_episodes() {
        for base in [0u64, 1, 4, 99, 1_000, u64::MAX - 50] {
            let validation = validation_seeds(base, 100);
            let evaluation = eval_seeds(base, 100);
            assert!(
                validation.iter().all(|s| !evaluation.contains(s)),
                "base {base}"
            );
            // Demo and training seeds have the top bit clear; evaluation seeds have it set.
            assert!(validation.iter().all(|s| s >> 63 == 1));
            let training = crate::gail::train_seeds(base, 3, 100);
            assert!(training.iter().all(|s| !validation.contains(s)));
        }
    }
}
