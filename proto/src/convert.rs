//! Conversions between `magail_sim` domain types and the wire: per-frame info records,
//! emergent metrics, KL divergences, and the evaluation request.

use magail_sim::FrameInfo;
use magail_sim::env::N_INFO;
use magail_sim::metrics::{Emergent, Quantity};

use crate::v1::{EmergentMetrics, EvaluateRequest, KlDivergences, evaluate_request};

/// Flattens info records into the wire layout (`frames × 17`, [`FrameInfo::NAMES`] order).
pub fn frames_to_flat(frames: &[FrameInfo]) -> Vec<f32> {
    let mut flat = Vec::with_capacity(frames.len().saturating_mul(N_INFO));
    for f in frames {
        flat.extend_from_slice(&f.to_array());
    }
    flat
}

/// The flat info buffer does not hold whole records.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("info has {len} values, not a multiple of {N_INFO}")]
pub struct InfoLayoutError {
    pub len: usize,
}

/// Reads info records back from the wire layout. Values are taken as they are; use
/// [`crate::validate_trajectory`] for data from outside the process.
pub fn frames_from_flat(flat: &[f32]) -> Result<Vec<FrameInfo>, InfoLayoutError> {
    let (records, rest) = flat.as_chunks::<N_INFO>();
    if !rest.is_empty() {
        return Err(InfoLayoutError { len: flat.len() });
    }
    Ok(records.iter().map(FrameInfo::from_array).collect())
}

/// For a buffer whose length was already checked to be `frames × N_INFO`.
pub(crate) fn frames_from_valid_flat(flat: &[f32]) -> Vec<FrameInfo> {
    let (records, _) = flat.as_chunks::<N_INFO>();
    records.iter().map(FrameInfo::from_array).collect()
}

impl From<Emergent> for EmergentMetrics {
    fn from(e: Emergent) -> EmergentMetrics {
        EmergentMetrics {
            lane_changes: e.lane_changes,
            offroad_frames: e.offroad_frames,
            collisions: e.collisions,
            hard_brakes: e.hard_brakes,
            distance_km: e.distance_km,
        }
    }
}

impl From<EmergentMetrics> for Emergent {
    fn from(m: EmergentMetrics) -> Emergent {
        Emergent {
            lane_changes: m.lane_changes,
            offroad_frames: m.offroad_frames,
            collisions: m.collisions,
            hard_brakes: m.hard_brakes,
            distance_km: m.distance_km,
        }
    }
}

impl KlDivergences {
    /// Fills every quantity from `kl` (e.g. `|q| magail_sim::metrics::emergent_kl(q, &e, &m)`).
    pub fn from_fn(mut kl: impl FnMut(Quantity) -> Option<f64>) -> KlDivergences {
        let mut out = KlDivergences::default();
        for q in Quantity::ALL {
            *out.slot(q) = kl(q);
        }
        out
    }

    /// The divergence of one quantity, `None` when undefined.
    pub fn get(&self, q: Quantity) -> Option<f64> {
        match q {
            Quantity::Speed => self.speed,
            Quantity::Accel => self.acceleration,
            Quantity::TurnRate => self.turn_rate,
            Quantity::Jerk => self.jerk,
            Quantity::InverseTtc => self.inverse_ttc,
        }
    }

    fn slot(&mut self, q: Quantity) -> &mut Option<f64> {
        match q {
            Quantity::Speed => &mut self.speed,
            Quantity::Accel => &mut self.acceleration,
            Quantity::TurnRate => &mut self.turn_rate,
            Quantity::Jerk => &mut self.jerk,
            Quantity::InverseTtc => &mut self.inverse_ttc,
        }
    }
}

/// Which policy an evaluation runs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum PolicyRef {
    /// The learner's current policy.
    Current,
    /// A version the learner still holds.
    Version(u64),
    /// A checkpoint path relative to the learner's run directory (no `..`, not absolute).
    Checkpoint(std::path::PathBuf),
}

/// Server-side bounds on an evaluation request.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EvalLimits {
    /// Most episodes one request may ask for.
    pub max_episodes: u32,
    /// Longest episode one request may ask for (frames).
    pub max_frames: u32,
}

/// A checked evaluation request.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalSpec {
    pub policy: PolicyRef,
    /// In `1..=max_episodes`.
    pub episodes: u32,
    /// Seed of the first episode; episode i uses `seed + i` (wrapping).
    pub seed: u64,
    /// The world to drive, derived from the training world: a scenario name checked against
    /// `magail_sim::scenario::SCENARIOS`, a layout checked by name, the rest by the learner
    /// (`World::apply`). `world.frames`, when set, is in `1..=max_frames`.
    pub world: magail_sim::scenario::World,
    /// Reference expert style; `None` means all experts pooled.
    pub expert: Option<magail_sim::Style>,
}

/// Checks an `Evaluate` request against the learner's limits (INVALID_ARGUMENT naming the
/// field otherwise). Whether a version, checkpoint or scenario exists is the learner's call.
pub fn validate_evaluate(
    req: &EvaluateRequest,
    limits: &EvalLimits,
) -> Result<EvalSpec, tonic::Status> {
    let invalid = |m: String| tonic::Status::invalid_argument(m);
    if req.episodes == 0 || req.episodes > limits.max_episodes {
        return Err(invalid(format!(
            "episodes is {}, must be between 1 and {}",
            req.episodes, limits.max_episodes
        )));
    }
    if req.frames > limits.max_frames {
        return Err(invalid(format!(
            "frames is {}, above the limit of {}",
            req.frames, limits.max_frames
        )));
    }
    let policy = match &req.policy {
        None => PolicyRef::Current,
        Some(evaluate_request::Policy::Version(v)) => PolicyRef::Version(*v),
        Some(evaluate_request::Policy::Checkpoint(p)) => {
            let path = std::path::PathBuf::from(p);
            let escapes = path.components().any(|c| {
                !matches!(
                    c,
                    std::path::Component::Normal(_) | std::path::Component::CurDir
                )
            });
            if p.is_empty() || escapes || p.contains('\0') {
                return Err(invalid(format!(
                    "checkpoint {p:?} must be a non-empty path relative to the run directory \
                     without '..'"
                )));
            }
            PolicyRef::Checkpoint(path)
        }
    };
    let scenario = (!req.scenario.is_empty()).then(|| req.scenario.clone());
    if let Some(name) = &scenario {
        magail_sim::scenario::scenario(&magail_sim::SimConfig::default(), name)
            .map_err(|e| invalid(format!("scenario: {e}")))?;
    }
    let layout = (!req.layout.is_empty()).then(|| req.layout.clone());
    if let Some(name) = &layout {
        magail_sim::Track::check_layout(name).map_err(|e| invalid(format!("layout: {e}")))?;
    }
    if let Some(v) = req.speed_limit
        && !(v.is_finite() && (5.0..=80.0).contains(&v))
    {
        return Err(invalid(format!(
            "speed_limit is {v}, must be between 5 and 80 m/s"
        )));
    }
    if let Some(n) = req.traffic_cars
        && n > 200
    {
        return Err(invalid(format!("traffic_cars is {n}, at most 200")));
    }
    let start = if req.start.is_empty() {
        None
    } else {
        Some(
            req.start
                .parse::<magail_sim::StartPosition>()
                .map_err(|e| invalid(format!("start: {e}")))?,
        )
    };
    let world = magail_sim::scenario::World {
        scenario,
        layout,
        traffic_cars: req.traffic_cars.map(|n| n as usize),
        speed_limit: req.speed_limit,
        frames: (req.frames != 0).then_some(req.frames as usize),
        start,
    };
    let expert = if req.expert.is_empty() {
        None
    } else {
        Some(req.expert.parse::<magail_sim::Style>().map_err(|_| {
            invalid(format!(
                "expert is {:?}; expected cautious, normal, aggressive or empty",
                req.expert
            ))
        })?)
    };
    Ok(EvalSpec {
        policy,
        episodes: req.episodes,
        seed: req.seed,
        world,
        expert,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_info_round_trips_through_the_flat_layout() {
        let frames: Vec<FrameInfo> = (0..4)
            .map(|t| {
                let mut a = [0.0f32; N_INFO];
                for (i, v) in a.iter_mut().enumerate() {
                    *v = (t * N_INFO + i) as f32 - 0.5;
                }
                FrameInfo::from_array(&a)
            })
            .collect();
        let flat = frames_to_flat(&frames);
        assert_eq!(flat.len(), 4 * N_INFO);
        assert_eq!(flat[N_INFO + 5], frames[1].speed);
        assert_eq!(frames_from_flat(&flat).unwrap(), frames);
        assert_eq!(
            frames_from_flat(&flat[..N_INFO + 1]),
            Err(InfoLayoutError { len: N_INFO + 1 })
        );
        assert!(frames_from_flat(&[]).unwrap().is_empty());
        assert_eq!(crate::INFO_DIM, FrameInfo::NAMES.len());
    }

    #[test]
    fn emergent_metrics_and_kl_convert() {
        let e = Emergent {
            lane_changes: 1.5,
            offroad_frames: 2.0,
            collisions: 0.25,
            hard_brakes: 3.0,
            distance_km: 7.5,
        };
        let wire = EmergentMetrics::from(e);
        assert_eq!(Emergent::from(wire), e);
        let kl = KlDivergences::from_fn(|q| (q != Quantity::Jerk).then(|| q.range().1));
        assert_eq!(kl.speed, Some(50.0));
        assert_eq!(kl.acceleration, Some(10.0));
        assert_eq!(kl.jerk, None);
        for q in Quantity::ALL {
            assert_eq!(kl.get(q), (q != Quantity::Jerk).then(|| q.range().1));
        }
    }

    #[test]
    fn evaluate_requests_are_bounded() {
        let limits = EvalLimits {
            max_episodes: 20,
            max_frames: 1000,
        };
        let mut req = EvaluateRequest {
            policy: None,
            episodes: 20,
            seed: 77,
            scenario: String::new(),
            frames: 0,
            expert: String::new(),
            ..EvaluateRequest::default()
        };
        let spec = validate_evaluate(&req, &limits).unwrap();
        assert_eq!(spec.policy, PolicyRef::Current);
        assert_eq!((spec.episodes, spec.seed, spec.expert), (20, 77, None));
        assert_eq!(spec.world, magail_sim::scenario::World::default());

        req.policy = Some(evaluate_request::Policy::Version(3));
        req.scenario = "oval".into();
        req.expert = "aggressive".into();
        req.frames = 500;
        let spec = validate_evaluate(&req, &limits).unwrap();
        assert_eq!(spec.policy, PolicyRef::Version(3));
        assert_eq!(spec.world.scenario.as_deref(), Some("oval"));
        assert_eq!(spec.expert, Some(magail_sim::Style::Aggressive));
        assert_eq!(spec.world.frames, Some(500));
        // The CLI's scenario names are the wire's: dense and fast-traffic are accepted, and a
        // layout goes in its own field.
        for name in ["default", "dense", "fast-traffic", "technical"] {
            let mut r = req.clone();
            r.scenario = name.into();
            assert!(validate_evaluate(&r, &limits).is_ok(), "{name}");
        }
        let mut r = req.clone();
        (r.layout, r.traffic_cars, r.speed_limit) = ("generated:9".into(), Some(3), Some(22.0));
        let w = validate_evaluate(&r, &limits).unwrap().world;
        assert_eq!(
            (w.layout.as_deref(), w.traffic_cars, w.speed_limit),
            (Some("generated:9"), Some(3), Some(22.0))
        );
        r.start = "anywhere".into();
        assert_eq!(
            validate_evaluate(&r, &limits).unwrap().world.start,
            Some(magail_sim::StartPosition::Anywhere)
        );
        r.start = "near-merge".into();
        assert_eq!(
            validate_evaluate(&r, &limits).unwrap().world.start,
            Some(magail_sim::StartPosition::NearMerge)
        );

        req.policy = Some(evaluate_request::Policy::Checkpoint(
            "checkpoints/ckpt-12".into(),
        ));
        assert!(matches!(
            validate_evaluate(&req, &limits).unwrap().policy,
            PolicyRef::Checkpoint(_)
        ));

        let bad = |edit: fn(&mut EvaluateRequest), needle: &str| {
            let mut r = req.clone();
            edit(&mut r);
            let s = validate_evaluate(&r, &limits).unwrap_err();
            assert_eq!(s.code(), tonic::Code::InvalidArgument);
            assert!(
                s.message().contains(needle),
                "{needle:?} not in {}",
                s.message()
            );
        };
        bad(|r| r.episodes = 0, "episodes is 0");
        bad(|r| r.episodes = 21, "episodes is 21");
        bad(|r| r.frames = 1001, "frames is 1001");
        bad(|r| r.expert = "reckless".into(), "expert is \"reckless\"");
        bad(|r| r.scenario = "generated:3".into(), "unknown scenario");
        bad(|r| r.layout = "moon".into(), "unknown track layout");
        bad(
            |r| r.start = "pit-lane".into(),
            "start: unknown start position \"pit-lane\"",
        );
        bad(|r| r.speed_limit = Some(f64::NAN), "speed_limit is NaN");
        bad(|r| r.traffic_cars = Some(201), "traffic_cars is 201");
        for path in ["../etc/passwd", "/abs/ckpt", "a/../../b", ""] {
            let mut r = req.clone();
            r.policy = Some(evaluate_request::Policy::Checkpoint(path.into()));
            let s = validate_evaluate(&r, &limits).unwrap_err();
            assert!(
                s.message().contains("checkpoint"),
                "{path}: {}",
                s.message()
            );
        }
    }
}
