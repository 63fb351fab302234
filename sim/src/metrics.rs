//! Driving metrics (docs/design.md §7.2–§7.3): per-frame quantities, per-trajectory emergent metrics, and
//! KL divergences of 100-bin histograms with an add-one prior on the model's counts.

use crate::env::{FRAME_DT, FrameInfo};
use crate::track::wrap_angle;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Per-frame quantity whose emergent distribution is compared.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Quantity {
    Speed,
    Accel,
    TurnRate,
    Jerk,
    InverseTtc,
}

impl Quantity {
    pub const ALL: [Quantity; 5] = [
        Quantity::Speed,
        Quantity::Accel,
        Quantity::TurnRate,
        Quantity::Jerk,
        Quantity::InverseTtc,
    ];

    /// The fixed histogram range of docs/design.md §7.2.
    pub fn range(self) -> (f64, f64) {
        match self {
            Quantity::Speed => (0.0, 50.0),
            Quantity::Accel => (-10.0, 10.0),
            Quantity::TurnRate => (-2.0, 2.0),
            Quantity::Jerk => (-100.0, 100.0),
            Quantity::InverseTtc => (0.0, 10.0),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Quantity::Speed => "speed",
            Quantity::Accel => "accel",
            Quantity::TurnRate => "turn_rate",
            Quantity::Jerk => "jerk",
            Quantity::InverseTtc => "ittc",
        }
    }
}

/// Inverse time-to-collision from the bumper gap to the leader and the leader's speed minus
/// ours: overlapping bumpers are censored at 10, an opening (or no) gap gives 0, otherwise
/// `-Δv / gap` capped at 10 1/s. Frames without a leader carry `rel_speed = 0`.
pub fn inverse_ttc(gap: f64, rel_speed: f64) -> f64 {
    if gap < 0.0 {
        return 10.0;
    }
    if rel_speed >= 0.0 {
        return 0.0;
    }
    (-rel_speed / gap).min(10.0)
}

/// Per-frame series of one trajectory. Acceleration, turn rate and jerk are backward
/// differences, so they start at the second (third for jerk) frame.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Series {
    pub speed: Vec<f64>,
    pub accel: Vec<f64>,
    pub turn_rate: Vec<f64>,
    pub jerk: Vec<f64>,
    pub ittc: Vec<f64>,
}

impl Series {
    pub fn of(frames: &[FrameInfo]) -> Series {
        let speed: Vec<f64> = frames.iter().map(|f| f.speed as f64).collect();
        let accel: Vec<f64> = speed.windows(2).map(|w| (w[1] - w[0]) / FRAME_DT).collect();
        let turn_rate = frames
            .windows(2)
            .map(|w| wrap_angle(w[1].yaw as f64 - w[0].yaw as f64) / FRAME_DT)
            .collect();
        let jerk = accel.windows(2).map(|w| (w[1] - w[0]) / FRAME_DT).collect();
        let ittc = frames
            .iter()
            .map(|f| inverse_ttc(f.leader_gap as f64, f.leader_rel_speed as f64))
            .collect();
        Series {
            speed,
            accel,
            turn_rate,
            jerk,
            ittc,
        }
    }

    pub fn get(&self, q: Quantity) -> &[f64] {
        match q {
            Quantity::Speed => &self.speed,
            Quantity::Accel => &self.accel,
            Quantity::TurnRate => &self.turn_rate,
            Quantity::Jerk => &self.jerk,
            Quantity::InverseTtc => &self.ittc,
        }
    }
}

/// Emergent behaviour of one trajectory.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Emergent {
    pub lane_changes: f64,
    pub offroad_frames: f64,
    pub collisions: f64,
    pub hard_brakes: f64,
    pub distance_km: f64,
}

/// Acceleration below which a frame counts as a hard brake (m/s²).
pub const HARD_BRAKE: f64 = -3.0;

impl Emergent {
    pub fn of(frames: &[FrameInfo]) -> Emergent {
        let lane_changes = frames.windows(2).filter(|w| w[1].lane != w[0].lane).count() as f64;
        let offroad_frames = frames.iter().filter(|f| f.offroad > 0.5).count() as f64;
        let collisions = frames.iter().map(|f| f.collisions as f64).sum();
        let hard_brakes = frames
            .windows(2)
            .filter(|w| (w[1].speed as f64 - w[0].speed as f64) / FRAME_DT < HARD_BRAKE)
            .count() as f64;
        let distance_km = frames.last().map_or(0.0, |f| f.distance as f64 / 1000.0);
        Emergent {
            lane_changes,
            offroad_frames,
            collisions,
            hard_brakes,
            distance_km,
        }
    }

    /// Mean over trajectories.
    pub fn mean(all: &[Emergent]) -> Emergent {
        let n = all.len().max(1) as f64;
        let mut m = Emergent::default();
        for e in all {
            m.lane_changes += e.lane_changes / n;
            m.offroad_frames += e.offroad_frames / n;
            m.collisions += e.collisions / n;
            m.hard_brakes += e.hard_brakes / n;
            m.distance_km += e.distance_km / n;
        }
        m
    }
}

pub const BINS: usize = 100;

/// Equal-width histogram over a fixed range; values outside go to the end bins.
#[derive(Clone, Debug, PartialEq)]
pub struct Histogram {
    pub lo: f64,
    pub hi: f64,
    pub counts: Vec<f64>,
}

impl Histogram {
    pub fn new(lo: f64, hi: f64, prior: f64) -> Histogram {
        Histogram {
            lo,
            hi,
            counts: vec![prior; BINS],
        }
    }

    pub fn for_quantity(q: Quantity, prior: f64) -> Histogram {
        let (lo, hi) = q.range();
        Histogram::new(lo, hi, prior)
    }

    pub fn bin(&self, x: f64) -> usize {
        if x.is_nan() {
            return 0;
        }
        let t = (x - self.lo) / (self.hi - self.lo) * BINS as f64;
        (t.floor().max(0.0) as usize).min(BINS - 1)
    }

    pub fn add(&mut self, x: f64) {
        let b = self.bin(x);
        self.counts[b] += 1.0;
    }

    pub fn extend(&mut self, xs: &[f64]) {
        for &x in xs {
            self.add(x);
        }
    }
}

/// KL(P ‖ Q) of two histograms over the same bins: Σ_{p>0} p log(p / q).
/// Returns `None` when P is empty or Q puts no mass where P does (the caller gave Q no prior).
pub fn kl_divergence(p: &Histogram, q: &Histogram) -> Option<f64> {
    let sp: f64 = p.counts.iter().sum();
    let sq: f64 = q.counts.iter().sum();
    if sp <= 0.0 || sq <= 0.0 {
        return None;
    }
    let mut kl = 0.0;
    for (&cp, &cq) in p.counts.iter().zip(&q.counts) {
        if cp > 0.0 {
            if cq <= 0.0 {
                return None;
            }
            let (pp, qq) = (cp / sp, cq / sq);
            kl += pp * (pp / qq).ln();
        }
    }
    Some(kl)
}

/// KL(expert ‖ model) for one quantity, pooling every frame of every trajectory; the model's
/// counts start at 1 (add-one prior), the expert's at 0.
pub fn emergent_kl(q: Quantity, expert: &[Series], model: &[Series]) -> Option<f64> {
    let mut p = Histogram::for_quantity(q, 0.0);
    let mut m = Histogram::for_quantity(q, 1.0);
    for s in expert {
        p.extend(s.get(q));
    }
    for s in model {
        m.extend(s.get(q));
    }
    kl_divergence(&p, &m)
}

/// The §7 scores of a set of trajectories against a reference set (the experts driving the
/// same seeds). This is the one scoring function behind `magail eval`, a run's final
/// evaluation, the learner's Evaluate RPC and the Python package's `magail.metrics`.
#[derive(Clone, Debug, PartialEq)]
pub struct Scores {
    /// KL(reference ‖ frames) per [`Quantity::name`]; NaN where undefined (no frames).
    pub kl: BTreeMap<String, f64>,
    /// Emergent metrics of `frames`, averaged per trajectory.
    pub emergent: Emergent,
}

/// Scores trajectories against a reference: pooled-frame KL per quantity and mean emergent
/// metrics.
pub fn score<F: AsRef<[FrameInfo]>, R: AsRef<[FrameInfo]>>(
    frames: &[F],
    reference: &[R],
) -> Scores {
    let model: Vec<Series> = frames.iter().map(|f| Series::of(f.as_ref())).collect();
    let expert: Vec<Series> = reference.iter().map(|f| Series::of(f.as_ref())).collect();
    let kl = Quantity::ALL
        .iter()
        .map(|q| {
            let v = emergent_kl(*q, &expert, &model).unwrap_or(f64::NAN);
            (q.name().to_string(), v)
        })
        .collect();
    let per_trajectory: Vec<Emergent> = frames.iter().map(|f| Emergent::of(f.as_ref())).collect();
    Scores {
        kl,
        emergent: Emergent::mean(&per_trajectory),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(speed: f32, yaw: f32, lane: f32) -> FrameInfo {
        FrameInfo {
            speed,
            yaw,
            lane,
            leader_gap: 200.0,
            ..FrameInfo::default()
        }
    }

    #[test]
    fn series_are_backward_differences() {
        let frames = [
            frame(10.0, 0.0, 1.0),
            frame(10.5, 0.01, 1.0),
            frame(10.5, 0.03, 1.0),
            frame(10.0, 0.03, 1.0),
        ];
        let s = Series::of(&frames);
        let close = |a: &[f64], b: &[f64]| {
            a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5)
        };
        assert!(close(&s.accel, &[5.0, 0.0, -5.0]), "{:?}", s.accel);
        assert!(close(&s.jerk, &[-50.0, -50.0]), "{:?}", s.jerk);
        assert!(close(&s.turn_rate, &[0.1, 0.2, 0.0]), "{:?}", s.turn_rate);
        // Turn rate across the ±π seam is the short way round.
        let seam = Series::of(&[frame(10.0, 3.1, 0.0), frame(10.0, -3.1, 0.0)]);
        let expected = (2.0 * std::f64::consts::PI - 6.2) / 0.1;
        assert!(
            (seam.turn_rate[0] - expected).abs() < 1e-4,
            "{:?}",
            seam.turn_rate
        );
    }

    #[test]
    fn inverse_ttc_cases() {
        assert_eq!(inverse_ttc(200.0, 0.0), 0.0, "no leader");
        assert_eq!(inverse_ttc(20.0, 3.0), 0.0, "opening gap");
        assert!((inverse_ttc(20.0, -5.0) - 0.25).abs() < 1e-12);
        assert_eq!(inverse_ttc(0.1, -5.0), 10.0, "capped");
        assert_eq!(inverse_ttc(0.0, -5.0), 10.0, "touching");
        assert_eq!(inverse_ttc(-0.5, 0.0), 10.0, "overlap is censored");
    }

    #[test]
    fn emergent_counts_hand_made_trajectory() {
        let mut frames: Vec<FrameInfo> = (0..10).map(|_| frame(20.0, 0.0, 1.0)).collect();
        frames[3].lane = 2.0; // change 1→2 ...
        frames[4].lane = 2.0;
        frames[5].lane = 1.0; // ... and back: 2 changes, staying in 1 afterwards
        for f in &mut frames[5..] {
            f.lane = 1.0;
        }
        frames[6].speed = 19.0; // -10 m/s² then +10: one hard brake
        frames[2].offroad = 1.0;
        frames[8].offroad = 1.0;
        frames[7].collisions = 1.0;
        frames[9].distance = 1234.0;
        let e = Emergent::of(&frames);
        assert_eq!(e.lane_changes, 2.0);
        assert_eq!(e.offroad_frames, 2.0);
        assert_eq!(e.collisions, 1.0);
        assert_eq!(e.hard_brakes, 1.0);
        assert!((e.distance_km - 1.234).abs() < 1e-9);
        let m = Emergent::mean(&[e, Emergent::default()]);
        assert_eq!(m.lane_changes, 1.0);
    }

    #[test]
    fn histogram_bins_and_outliers() {
        let mut h = Histogram::new(0.0, 10.0, 0.0);
        h.extend(&[-5.0, 0.0, 0.05, 0.1, 9.99, 10.0, 50.0]);
        assert_eq!(h.counts[0], 3.0); // -5 (outlier), 0.0, 0.05
        assert_eq!(h.counts[1], 1.0);
        assert_eq!(h.counts[99], 3.0); // 9.99, 10.0, 50 (outlier)
    }

    #[test]
    fn kl_hand_computed() {
        // P = [0.5, 0.5, 0, ...], Q counts (with prior 1): two values in bin 0 → q0 = 3/102, others 1/102.
        let mut p = Histogram::new(0.0, 100.0, 0.0);
        p.extend(&[0.5, 1.5]);
        let mut q = Histogram::new(0.0, 100.0, 1.0);
        q.extend(&[0.2, 0.7]);
        let expected = 0.5 * (0.5f64 / (3.0 / 102.0)).ln() + 0.5 * (0.5f64 / (1.0 / 102.0)).ln();
        let kl = kl_divergence(&p, &q).expect("defined");
        assert!((kl - expected).abs() < 1e-12, "{kl} vs {expected}");
        // Identical distributions without prior have zero divergence.
        let mut a = Histogram::new(0.0, 1.0, 0.0);
        a.extend(&[0.1, 0.5, 0.5]);
        assert!(kl_divergence(&a, &a.clone()).expect("defined").abs() < 1e-15);
        // Q without mass where P has some: undefined.
        let b = Histogram::new(0.0, 1.0, 0.0);
        assert!(kl_divergence(&a, &b).is_none());
    }

    #[test]
    fn emergent_kl_is_zero_only_for_matching_shapes() {
        let expert = vec![Series {
            speed: vec![10.0; 50],
            ..Series::default()
        }];
        let same = vec![Series {
            speed: vec![10.0; 5000],
            ..Series::default()
        }];
        let other = vec![Series {
            speed: vec![30.0; 5000],
            ..Series::default()
        }];
        let near = emergent_kl(Quantity::Speed, &expert, &same).expect("kl");
        let far = emergent_kl(Quantity::Speed, &expert, &other).expect("kl");
        assert!(near < 0.03, "{near}");
        assert!(far > 3.0, "{far}");
    }
}
