//! The three scripted expert drivers (cautious, normal, aggressive).
//!
//! Each is IDM (longitudinal) + MOBIL (lane choice) + a pure-pursuit lateral controller that
//! tracks lane centres with quintic lane-change profiles, mapping the desired acceleration to
//! throttle/brake through the car model, with small temporally correlated (Ornstein–Uhlenbeck)
//! noise. The styles differ in the IDM/MOBIL parameters of docs/design.md §3.4, their curve speed, their
//! lane-change duration and their behaviour at the merge: the cautious driver moves out of
//! lane 0 for merging cars, the normal driver slows to let them in, the aggressive driver does
//! neither.
//!
//! Experts read the simulator's state directly (they are part of the world, not learners).

use crate::car::{Surface, drive_force_limit, resistance};
use crate::driver::{
    IdmParams, LaneView, MobilDriver, MobilParams, Neighbours, idm_accel, mobil_choose_lane,
    smoothstep5,
};
use crate::env::{Action, Env, FRAME_DT};
use crate::rng::Rng;
use crate::track::{Section, SpeedProfile, Track};
use crate::traffic::{RAMP_LANE, Traffic};
use serde::{Deserialize, Serialize};
#[cfg(test)]
use std::sync::Arc;

/// Driving style of a scripted expert.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Style {
    Cautious,
    Normal,
    Aggressive,
}

/// What a style does when cars join from the merge ramp.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MergeBehaviour {
    /// Changes out of lane 0 ahead of the merge zone when ramp cars are waiting.
    MakeRoom,
    /// Stays in lane and slows to open a gap for a ramp car ahead.
    Yield,
    /// Ignores ramp cars until they are in lane 0.
    Ignore,
}

/// Every parameter that distinguishes one style from another.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StyleParams {
    pub idm: IdmParams,
    pub mobil: MobilParams,
    /// Lane-change duration (s).
    pub lane_change_time: f64,
    /// Lateral-acceleration budget in curves (m/s²).
    pub curve_lateral_accel: f64,
    pub merge: MergeBehaviour,
    /// Standard deviations of the OU noise on acceleration (m/s²) and steering (units of lock).
    pub accel_noise: f64,
    pub steer_noise: f64,
    /// Standard deviation (units of steering lock) of an OU perturbation added to the executed
    /// steering but not to the recorded command, so demonstrations show how the expert
    /// recovers from small deviations (DART, Laskey et al. 2017). With 0.03 the experts stay
    /// collision-free and on the road; 0.06 is too much.
    pub recovery_steer: f64,
    /// Standard deviation (m/s²) of the same kind of perturbation on the executed acceleration.
    /// Without it every demonstration cruises at its style's desired speed, so the data never
    /// shows the expert correcting a speed deficit; across styles the hold-speed throttle rises
    /// with speed, and a clone learns "slower → less throttle" and decays to a crawl.
    pub recovery_accel: f64,
}

impl Style {
    pub const ALL: [Style; 3] = [Style::Cautious, Style::Normal, Style::Aggressive];

    pub fn name(self) -> &'static str {
        match self {
            Style::Cautious => "cautious",
            Style::Normal => "normal",
            Style::Aggressive => "aggressive",
        }
    }

    pub fn index(self) -> u8 {
        self as u8
    }

    pub fn from_index(i: u8) -> Option<Style> {
        Style::ALL.get(i as usize).copied()
    }

    /// The style's parameters for a road with speed limit `limit` (m/s).
    pub fn params(self, limit: f64) -> StyleParams {
        let (t, s0, a, b, v0, p, th, lc, lat, merge, noise) = match self {
            Style::Cautious => (
                2.0,
                3.0,
                1.0,
                1.5,
                0.85,
                0.5,
                0.3,
                5.0,
                2.0,
                MergeBehaviour::MakeRoom,
                0.7,
            ),
            Style::Normal => (
                1.5,
                2.0,
                1.5,
                2.0,
                1.0,
                0.3,
                0.2,
                4.0,
                3.0,
                MergeBehaviour::Yield,
                1.0,
            ),
            Style::Aggressive => (
                1.0,
                1.0,
                2.5,
                3.0,
                1.15,
                0.0,
                0.1,
                3.0,
                4.0,
                MergeBehaviour::Ignore,
                1.3,
            ),
        };
        StyleParams {
            idm: IdmParams {
                desired_speed: v0 * limit,
                time_gap: t,
                min_gap: s0,
                accel: a,
                decel: b,
            },
            mobil: MobilParams {
                politeness: p,
                threshold: th,
                safe_decel: b,
                right_bias: 0.2,
            },
            lane_change_time: lc,
            curve_lateral_accel: lat,
            merge,
            accel_noise: 0.08 * noise,
            steer_noise: 0.004 * noise,
            recovery_steer: 0.03,
            recovery_accel: RECOVERY_ACCEL,
        }
    }
}

impl std::fmt::Display for Style {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Style {
    type Err = String;
    fn from_str(s: &str) -> Result<Style, String> {
        Style::ALL
            .into_iter()
            .find(|st| st.name() == s)
            .ok_or_else(|| {
                format!("unknown expert style {s:?}; expected cautious, normal or aggressive")
            })
    }
}

/// An ongoing lane change of the expert.
#[derive(Clone, Copy, Debug)]
struct LaneChange {
    from_d: f64,
    to_d: f64,
    to_lane: i32,
    from_lane: i32,
    start_frame: usize,
}

/// A scripted expert driving one episode.
#[derive(Clone, Debug)]
pub struct Expert {
    style: Style,
    params: StyleParams,
    profile: SpeedProfile,
    rng: Rng,
    lane: i32,
    change: Option<LaneChange>,
    last_change_frame: usize,
    accel_noise: f64,
    steer_noise: f64,
    recovery: f64,
    recovery_accel: f64,
    command: Action,
}

const DECISION_PERIOD: usize = 10;
const NOISE_TIME: f64 = 1.0;
/// See [`StyleParams::recovery_accel`].
pub const RECOVERY_ACCEL: f64 = 0.5;

impl Expert {
    /// An expert of `style` for the episode `env` has just been reset to; `seed` drives its noise.
    pub fn new(style: Style, env: &Env, seed: u64) -> Expert {
        let params = style.params(env.config().speed_limit);
        let profile = SpeedProfile::within_sight(
            env.track(),
            params.curve_lateral_accel,
            // Plan curve entries on less than the comfortable deceleration, so IDM's lag
            // behind the falling speed cap stays comfortable too.
            0.7 * params.idm.decel,
            params.idm.desired_speed,
            env.config().expert_sight,
        );
        Expert {
            style,
            params,
            profile,
            rng: Rng::new(seed ^ 0x6578_7065_7274),
            lane: env.lane(),
            change: None,
            last_change_frame: 0,
            accel_noise: 0.0,
            steer_noise: 0.0,
            recovery: 0.0,
            recovery_accel: 0.0,
            command: Action::default(),
        }
    }

    /// The same expert without the recovery perturbations (DART): it executes its own
    /// command. The experts' reference runs, which every evaluation scores against, drive this
    /// way; the perturbations exist only to put recoveries into the demonstrations. The noise
    /// streams are drawn as before, so the command noise (the style's own variability) is the
    /// same as in a perturbed run of the seed.
    pub fn without_recovery(mut self) -> Expert {
        self.params.recovery_steer = 0.0;
        self.params.recovery_accel = 0.0;
        self
    }

    pub fn style(&self) -> Style {
        self.style
    }

    pub fn params(&self) -> &StyleParams {
        &self.params
    }

    /// The command of the last [`Expert::act`]: the action the expert meant, without the
    /// recovery perturbation. Demonstrations record this.
    pub fn command(&self) -> Action {
        self.command
    }

    /// The action the expert executes in the current state of `env` (its command plus the
    /// recovery perturbation; see [`StyleParams::recovery_steer`]).
    pub fn act(&mut self, env: &Env) -> Action {
        let frame = env.frame();
        let track = env.track();
        let p = env.projection();
        let car = env.car();
        let cp = env.car_params();
        let v = car.vx;
        let hl = cp.length / 2.0;
        let traffic = env.traffic();

        if let Some(ch) = self.change {
            // Abort if a car is now moving into the target lane right beside us.
            let nb = traffic.neighbours_of(track, p.s, hl, ch.to_lane);
            let progress =
                (frame - ch.start_frame) as f64 * FRAME_DT / self.params.lane_change_time;
            let crowded = nb.leader.is_some_and(|(_, g)| g < 3.0)
                || nb.follower.is_some_and(|(_, g)| g < 3.0);
            if crowded && progress < 0.6 {
                let here = self.reference_d(env, frame);
                self.change = Some(LaneChange {
                    from_d: here,
                    to_d: track.lane_centre(ch.from_lane),
                    to_lane: ch.from_lane,
                    from_lane: ch.to_lane,
                    start_frame: frame,
                });
                self.lane = ch.from_lane;
            } else if progress >= 1.0 {
                self.change = None;
            }
        }

        // Longitudinal: IDM behind the leader(s) of the lanes we occupy or are moving into.
        let cap = self.profile.at(p.s);
        let mut lanes = [self.lane, self.lane];
        if let Some(ch) = self.change {
            lanes = [ch.from_lane, ch.to_lane];
        }
        let mut a_des = f64::INFINITY;
        for lane in lanes {
            let lead = traffic
                .neighbours_of(track, p.s, hl, lane)
                .leader
                .map(|(j, g)| (g, traffic.cars[j].v));
            a_des = a_des.min(idm_accel(&self.params.idm, v, cap, lead));
        }
        let in_merge_approach = {
            let to_start = track.delta(p.s, track.merge.start);
            (-(track.merge.end - track.merge.start)..150.0).contains(&to_start)
        };
        if self.params.merge == MergeBehaviour::Yield && self.lane == 0 && in_merge_approach {
            for c in &traffic.cars {
                if c.lane == RAMP_LANE || c.from_lane == RAMP_LANE {
                    let ds = track.delta(p.s, c.s);
                    if ds > cp.length + 1.0 && ds < 80.0 {
                        let gap = ds - (cp.length + c.length) / 2.0;
                        a_des = a_des.min(idm_accel(&self.params.idm, v, cap, Some((gap, c.v))));
                    }
                }
            }
        }

        if self.change.is_none()
            && frame.is_multiple_of(DECISION_PERIOD)
            && frame >= self.last_change_frame + 30
            && v > 8.0
            && track.section_at(p.s, p.segment) != Section::Turn
            && track.section_at(p.s + 2.0 * v, p.segment) != Section::Turn
        {
            self.consider_lane_change(env, a_des, cap, in_merge_approach);
        }

        // Lateral: pure pursuit of a preview point on the reference lateral profile.
        let lookahead = (1.0 * v).clamp(8.0, 35.0);
        let preview_frame = frame + (lookahead / v.max(1.0) / FRAME_DT).round() as usize;
        let d_target = self.reference_d(env, preview_frame);
        let (tx, ty, _) = track.pose(p.s + lookahead, d_target, p.segment);
        let (dx, dy) = (tx - car.x, ty - car.y);
        let dist = (dx * dx + dy * dy).sqrt().max(1.0);
        let alpha = crate::track::wrap_angle(dy.atan2(dx) - car.yaw);
        let wheelbase = cp.lf + cp.lr;
        let delta_kin = (2.0 * wheelbase * alpha.sin() / dist).atan();
        // Scale by the steady-state understeer of the dynamic model.
        let understeer = cp.mass / wheelbase * (cp.lr / cp.cf - cp.lf / cp.cr);
        let w = ((v - cp.blend_lo) / (cp.blend_hi - cp.blend_lo)).clamp(0.0, 1.0);
        let delta = delta_kin * (1.0 + w * understeer * v * v / wheelbase);

        let rho = (-FRAME_DT / NOISE_TIME).exp();
        let k = (1.0 - rho * rho).sqrt();
        self.accel_noise =
            rho * self.accel_noise + k * self.params.accel_noise * self.rng.normal_uncached();
        self.steer_noise =
            rho * self.steer_noise + k * self.params.steer_noise * self.rng.normal_uncached();
        let steer = (delta / cp.max_steer + self.steer_noise).clamp(-1.0, 1.0);

        let a_des = a_des + self.accel_noise;
        let pedals = |a: f64| {
            let force = cp.mass * a + resistance(cp, v, Surface::ROAD);
            if force >= 0.0 {
                ((force / drive_force_limit(cp, v)).clamp(0.0, 1.0), 0.0)
            } else {
                (
                    0.0,
                    (-force / (cp.mass * cp.max_brake_decel)).clamp(0.0, 1.0),
                )
            }
        };
        let (throttle, brake) = pedals(a_des);
        self.command =
            Action::clamped(&[steer as f32, throttle as f32, brake as f32]).unwrap_or_default();
        self.recovery =
            rho * self.recovery + k * self.params.recovery_steer * self.rng.normal_uncached();
        self.recovery_accel =
            rho * self.recovery_accel + k * self.params.recovery_accel * self.rng.normal_uncached();
        let executed = (steer + self.recovery).clamp(-1.0, 1.0);
        let (throttle, brake) = pedals(a_des + self.recovery_accel);
        Action::clamped(&[executed as f32, throttle as f32, brake as f32]).unwrap_or_default()
    }

    /// Reference lateral offset at `frame` (follows the lane change if one is under way).
    fn reference_d(&self, env: &Env, frame: usize) -> f64 {
        let track = env.track();
        match self.change {
            Some(ch) => {
                let t = frame.saturating_sub(ch.start_frame) as f64 * FRAME_DT
                    / self.params.lane_change_time;
                ch.from_d + (ch.to_d - ch.from_d) * smoothstep5(t)
            }
            None => track.lane_centre(self.lane),
        }
    }

    fn consider_lane_change(&mut self, env: &Env, own_now: f64, cap: f64, in_merge_approach: bool) {
        let track = env.track();
        let traffic = env.traffic();
        let p = env.projection();
        let v = env.car().vx;
        let length = env.car_params().length;
        let view = TrafficView {
            traffic,
            track,
            s: p.s,
            half_len: length / 2.0,
        };
        // The cautious style clears lane 0 for waiting ramp cars, like a courteous driver.
        let ramp_waiting = traffic
            .cars
            .iter()
            .any(|c| c.lane == RAMP_LANE && (0.0..150.0).contains(&track.delta(p.s, c.s)));
        let make_room = self.params.merge == MergeBehaviour::MakeRoom
            && self.lane == 0
            && in_merge_approach
            && ramp_waiting;
        let driver = MobilDriver {
            idm: &self.params.idm,
            mobil: &self.params.mobil,
            lane: self.lane,
            lanes: track.lanes,
            v,
            length,
            cap,
            own_now,
            // Experts want more room than traffic before they change lanes.
            min_leader_gap: (0.4 * v).max(6.0),
            min_follower_gap: 6.0,
        };
        let merge = self.params.merge;
        let target = mobil_choose_lane(&driver, &view, |target, gain| {
            // Only the cautious style steps aside, and only the aggressive one cuts into
            // lane 0 in front of waiting ramp cars.
            let gain = if make_room && target == 1 {
                gain + 1.0
            } else {
                gain
            };
            let blocks_ramp =
                in_merge_approach && target == 0 && merge != MergeBehaviour::Ignore && ramp_waiting;
            (!blocks_ramp).then_some(gain)
        });
        if let Some(target) = target {
            let frame = env.frame();
            self.change = Some(LaneChange {
                from_d: self.reference_d(env, frame),
                to_d: track.lane_centre(target),
                to_lane: target,
                from_lane: self.lane,
                start_frame: frame,
            });
            self.lane = target;
            self.last_change_frame = frame;
        }
    }
}

/// The traffic around an expert at arc length `s`, as MOBIL sees it (indices into
/// `traffic.cars`).
struct TrafficView<'a> {
    traffic: &'a Traffic,
    track: &'a Track,
    s: f64,
    half_len: f64,
}

impl LaneView for TrafficView<'_> {
    fn neighbours(&self, lane: i32) -> Neighbours {
        self.traffic
            .neighbours_of(self.track, self.s, self.half_len, lane)
    }
    fn speed(&self, j: usize) -> f64 {
        self.traffic.cars[j].v
    }
    fn follower_accel(&self, j: usize, leader: Option<(f64, f64)>) -> f64 {
        let c = &self.traffic.cars[j];
        idm_accel(&c.idm, c.v, self.traffic.profile().at(c.s), leader)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::demo::{generate, style_stats};
    use crate::env::{SimConfig, WHOLE_LOOP_SIGHT};

    /// The acceptance bar of issue #2 on the default demo set (3 styles × 50 demos × 500 frames).
    #[test]
    fn default_demo_set_is_clean_ordered_and_covers_every_sub_task() {
        let set = generate(&SimConfig::default(), &Style::ALL, 50, 0, |_| {}).expect("generate");
        let stats = style_stats(&set);
        let [c, n, a] = [&stats[0], &stats[1], &stats[2]];
        for s in &stats {
            assert_eq!(s.demos, 50);
            assert_eq!(s.frames, 25_000);
            assert_eq!(s.collisions, 0.0, "{} collided", s.style);
            assert_eq!(s.offroad_frames, 0.0, "{} went off-road", s.style);
            assert!(
                s.demos_with_lane_change > 0 && s.demos_with_overtake > 0,
                "{s:?}"
            );
            assert_eq!(
                s.demos_with_turn, 50,
                "every episode passes the tight turn: {s:?}"
            );
            assert_eq!(
                s.demos_with_merge, 50,
                "every episode passes the merge: {s:?}"
            );
        }
        assert!(
            a.mean_speed > n.mean_speed && n.mean_speed > c.mean_speed,
            "{stats:?}"
        );
        assert!(
            a.lane_changes_per_demo > n.lane_changes_per_demo
                && n.lane_changes_per_demo > c.lane_changes_per_demo,
            "{stats:?}"
        );
        // At the merge, the yielding styles let ramp cars in and the aggressive one does not,
        // and in lane 0 the aggressive driver keeps its speed where the normal one slows.
        assert!(c.merge_yields > 0.0 && n.merge_yields > 0.0, "{stats:?}");
        assert!(
            a.merge_yields < n.merge_yields.min(c.merge_yields),
            "{stats:?}"
        );
        assert!(a.merge_lane0_speed > n.merge_lane0_speed + 3.0, "{stats:?}");
    }

    #[test]
    fn experts_are_deterministic_per_seed() {
        let cfg = SimConfig::default();
        let track = Arc::new(cfg.build_tracks().expect("track"));
        let a = crate::demo::record_episode(&cfg, &track, Style::Normal, 42).expect("ep");
        let b = crate::demo::record_episode(&cfg, &track, Style::Normal, 42).expect("ep");
        let c = crate::demo::record_episode(&cfg, &track, Style::Normal, 43).expect("ep");
        assert_eq!(a, b);
        assert_ne!(a.actions, c.actions);
    }

    #[test]
    fn experts_keep_clean_on_other_layouts() {
        for layout in [
            "oval",
            "technical",
            "generated:3",
            "generated:8",
            "tight:1",
            "tight:2",
        ] {
            let cfg = SimConfig {
                layout: layout.into(),
                ..SimConfig::default()
            };
            let set = generate(&cfg, &Style::ALL, 6, 1, |_| {}).expect(layout);
            for s in style_stats(&set) {
                assert_eq!(s.collisions + s.offroad_frames, 0.0, "{layout}: {s:?}");
            }
        }
    }

    /// The circuit's tight corner (s = 600 m) is out of the range finders' view ≥ 200 m before
    /// it: an expert that sees 150 m keeps gaining speed there, while the default whole-loop
    /// planner is braking already.
    #[test]
    fn experts_slow_for_a_corner_once_it_is_in_sight() {
        let empty = SimConfig {
            traffic_cars: 0,
            ramp_cars: 0,
            ..SimConfig::default()
        };
        let speed_change_out_of_sight = |sight: f64, seed: u64| {
            let cfg = SimConfig {
                expert_sight: sight,
                ..empty.clone()
            };
            let track = Arc::new(cfg.build_tracks().expect("track"));
            let ep = crate::demo::reference_episode(&cfg, &track, Style::Aggressive, seed)
                .expect("episode");
            let speed_at = |before: f32| {
                let i = ep
                    .info
                    .iter()
                    .position(|f| f.s >= 600.0 - before && f.s < 600.0)
                    .expect("the episode reaches the corner");
                ep.info[i].speed
            };
            assert_eq!(ep.info.iter().map(|f| f.offroad).sum::<f32>(), 0.0);
            speed_at(160.0) - speed_at(260.0)
        };
        for seed in 0..8 {
            let sighted = speed_change_out_of_sight(150.0, seed);
            let whole_loop = speed_change_out_of_sight(WHOLE_LOOP_SIGHT, seed);
            assert!(sighted > 0.0, "seed {seed}: slowed by {} m/s", -sighted);
            assert!(whole_loop < -0.5, "seed {seed}: {whole_loop} m/s");
        }
    }

    #[test]
    fn executed_action_carries_the_recovery_perturbations_and_the_command_does_not() {
        let mut env = Env::new(SimConfig::default(), 12).expect("env");
        let mut expert = Expert::new(Style::Normal, &env, 12);
        let mut max_gap = 0.0f32;
        let mut pedal_frames = 0;
        while !env.done() {
            let executed = expert.act(&env);
            let command = expert.command();
            if executed.accel() != command.accel() || executed.brake() != command.brake() {
                pedal_frames += 1;
            }
            assert!(
                executed.accel() * executed.brake() == 0.0
                    && command.accel() * command.brake() == 0.0,
                "never both pedals"
            );
            max_gap = max_gap.max((executed.steer() - command.steer()).abs());
            env.step(executed).expect("step");
        }
        // An OU process with σ = 0.03 lock reaches a few σ over 500 frames, never a full turn.
        assert!(
            max_gap > 0.01 && max_gap < 0.2,
            "largest perturbation {max_gap}"
        );
        // The pedal perturbation acts on (almost) every frame, the command stays clean.
        assert!(
            pedal_frames > env.frame() * 9 / 10,
            "{pedal_frames} perturbed frames"
        );
    }

    #[test]
    fn style_names_round_trip() {
        for s in Style::ALL {
            assert_eq!(s.name().parse::<Style>().expect("parse"), s);
            assert_eq!(Style::from_index(s.index()), Some(s));
        }
        assert!("reckless".parse::<Style>().is_err());
    }
}
