//! Car-following (IDM, Treiber et al. 2000) and lane-changing (MOBIL, Kesting et al. 2007)
//! models, shared by the traffic and the scripted experts.

/// Intelligent Driver Model parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct IdmParams {
    /// Desired speed (m/s).
    pub desired_speed: f64,
    /// Desired time gap T (s).
    pub time_gap: f64,
    /// Standstill gap s0 (m).
    pub min_gap: f64,
    /// Maximum acceleration a (m/s²).
    pub accel: f64,
    /// Comfortable deceleration b (m/s²).
    pub decel: f64,
}

/// The strongest deceleration any driver model asks for (m/s²).
pub const MAX_DECEL: f64 = 9.0;

/// IDM acceleration for speed `v`, optionally behind a leader at bumper gap `gap` with
/// speed `v_leader`; `speed_cap` lowers the desired speed (curves, ramp end).
#[inline]
pub fn idm_accel(p: &IdmParams, v: f64, speed_cap: f64, leader: Option<(f64, f64)>) -> f64 {
    let v0 = p.desired_speed.min(speed_cap).max(0.1);
    let ratio = v / v0;
    let r2 = ratio * ratio;
    let mut a = 1.0 - r2 * r2;
    if let Some((gap, v_leader)) = leader {
        let dv = v - v_leader;
        let s_star =
            p.min_gap + (v * p.time_gap + v * dv / (2.0 * (p.accel * p.decel).sqrt())).max(0.0);
        let gap = gap.max(0.1);
        a -= (s_star / gap) * (s_star / gap);
    }
    (p.accel * a).clamp(-MAX_DECEL, p.accel)
}

/// MOBIL lane-change parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MobilParams {
    pub politeness: f64,
    /// Δa_th (m/s²).
    pub threshold: f64,
    /// Largest deceleration a change may impose on the new follower (m/s²).
    pub safe_decel: f64,
    /// Bias towards the right lane (m/s²), keep-right rule.
    pub right_bias: f64,
}

/// Accelerations that MOBIL weighs for one candidate lane change.
#[derive(Clone, Copy, Debug)]
pub struct MobilCase {
    pub own_now: f64,
    pub own_after: f64,
    pub new_follower_now: f64,
    pub new_follower_after: f64,
    pub old_follower_now: f64,
    pub old_follower_after: f64,
    /// +1 for a change to the right, -1 to the left.
    pub to_right: bool,
}

/// The incentive of a lane change, or `None` if it is unsafe.
pub fn mobil_incentive(p: &MobilParams, c: &MobilCase) -> Option<f64> {
    if c.new_follower_after < -p.safe_decel || c.own_after < -p.safe_decel {
        return None;
    }
    let others =
        (c.new_follower_after - c.new_follower_now) + (c.old_follower_after - c.old_follower_now);
    let bias = if c.to_right {
        p.right_bias
    } else {
        -p.right_bias
    };
    Some(c.own_after - c.own_now + p.politeness * others + bias - p.threshold)
}

/// The nearest vehicles ahead and behind in one lane: `(vehicle index, bumper gap)`.
#[derive(Clone, Copy, Debug, Default)]
pub struct Neighbours {
    pub leader: Option<(usize, f64)>,
    pub follower: Option<(usize, f64)>,
}

/// The surroundings of one car making a MOBIL decision. Vehicle indices are the view's own
/// (the traffic's occupants, or its cars as the expert sees them).
pub trait LaneView {
    /// Nearest vehicles in `lane` ahead of and behind the deciding car.
    fn neighbours(&self, lane: i32) -> Neighbours;
    /// Speed of vehicle `j` (m/s).
    fn speed(&self, j: usize) -> f64;
    /// IDM acceleration vehicle `j` would have behind `leader` = (bumper gap, leader speed).
    fn follower_accel(&self, j: usize, leader: Option<(f64, f64)>) -> f64;
}

/// The car making a MOBIL decision, for [`mobil_choose_lane`].
#[derive(Clone, Copy, Debug)]
pub struct MobilDriver<'a> {
    pub idm: &'a IdmParams,
    pub mobil: &'a MobilParams,
    pub lane: i32,
    /// Main lanes are `0..lanes`.
    pub lanes: usize,
    /// Speed (m/s) and length (m).
    pub v: f64,
    pub length: f64,
    /// Speed cap at the car's position (curves), for its IDM.
    pub cap: f64,
    /// Its acceleration staying where it is.
    pub own_now: f64,
    /// A target lane is skipped when the new leader or follower is closer than these (m).
    pub min_leader_gap: f64,
    pub min_follower_gap: f64,
}

/// MOBIL's choice between the two adjacent main lanes: the one with the largest positive
/// incentive ([`mobil_incentive`]), or `None` to stay. Traffic and the scripted experts share
/// it; `adjust(target, gain)` lets a caller add a bonus to a lane's incentive or veto the lane
/// (`None`), and is called only for lanes that pass the gap and safety tests.
pub fn mobil_choose_lane(
    d: &MobilDriver<'_>,
    view: &impl LaneView,
    mut adjust: impl FnMut(i32, f64) -> Option<f64>,
) -> Option<i32> {
    // The old follower, now behind us and after we leave (then following our leader).
    let here = view.neighbours(d.lane);
    let (old_now, old_after) = match here.follower {
        Some((f, gap)) => {
            let bridged = here
                .leader
                .map(|(l, lgap)| (gap + lgap + d.length, view.speed(l)));
            (
                view.follower_accel(f, Some((gap, d.v))),
                view.follower_accel(f, bridged),
            )
        }
        None => (0.0, 0.0),
    };
    let mut best: Option<(i32, f64)> = None;
    for target in [d.lane + 1, d.lane - 1] {
        if target < 0 || target >= d.lanes as i32 {
            continue;
        }
        let nb = view.neighbours(target);
        if nb.leader.is_some_and(|(_, g)| g < d.min_leader_gap)
            || nb.follower.is_some_and(|(_, g)| g < d.min_follower_gap)
        {
            continue;
        }
        let own_after = idm_accel(
            d.idm,
            d.v,
            d.cap,
            nb.leader.map(|(j, g)| (g, view.speed(j))),
        );
        // The new follower, now (behind the new leader) and after we cut in.
        let (new_now, new_after) = match nb.follower {
            Some((f, gap)) => {
                let ahead_of_f = nb
                    .leader
                    .map(|(l, lgap)| (gap + lgap + d.length, view.speed(l)));
                (
                    view.follower_accel(f, ahead_of_f),
                    view.follower_accel(f, Some((gap, d.v))),
                )
            }
            None => (0.0, 0.0),
        };
        let case = MobilCase {
            own_now: d.own_now,
            own_after,
            new_follower_now: new_now,
            new_follower_after: new_after,
            old_follower_now: old_now,
            old_follower_after: old_after,
            to_right: target < d.lane,
        };
        let Some(gain) = mobil_incentive(d.mobil, &case).and_then(|g| adjust(target, g)) else {
            continue;
        };
        if gain > 0.0 && best.is_none_or(|(_, g)| gain > g) {
            best = Some((target, gain));
        }
    }
    best.map(|(target, _)| target)
}

/// Quintic smooth step on [0, 1] (zero velocity and acceleration at both ends).
#[inline]
pub fn smoothstep5(t: f64) -> f64 {
    let t = t.clamp(0.0, 1.0);
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Derivative of [`smoothstep5`] with respect to `t`.
#[inline]
pub fn smoothstep5_rate(t: f64) -> f64 {
    if !(0.0..=1.0).contains(&t) {
        return 0.0;
    }
    30.0 * t * t * (t - 1.0) * (t - 1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: IdmParams = IdmParams {
        desired_speed: 30.0,
        time_gap: 1.5,
        min_gap: 2.0,
        accel: 1.5,
        decel: 2.0,
    };

    #[test]
    fn idm_free_road_hand_computed() {
        // a (1 - (15/30)^4) = 1.5 * (1 - 1/16)
        assert!((idm_accel(&P, 15.0, f64::INFINITY, None) - 1.5 * 15.0 / 16.0).abs() < 1e-12);
        assert!(idm_accel(&P, 30.0, f64::INFINITY, None).abs() < 1e-12);
        // A lower speed cap acts as the desired speed.
        assert!(idm_accel(&P, 20.0, 20.0, None).abs() < 1e-12);
    }

    #[test]
    fn idm_following_hand_computed() {
        // v = 20, leader at 40 m doing 15: s* = 2 + 30 + 20*5/(2*sqrt(3)).
        let s_star = 2.0 + 30.0 + 100.0 / (2.0 * 3f64.sqrt());
        let expected = 1.5 * (1.0 - (20.0f64 / 30.0).powi(4) - (s_star / 40.0).powi(2));
        let got = idm_accel(&P, 20.0, f64::INFINITY, Some((40.0, 15.0)));
        assert!((got - expected).abs() < 1e-12, "{got} vs {expected}");
        // Equilibrium: at the gap s0 + vT behind an equal-speed leader, only free-road term left.
        let v: f64 = 20.0;
        let eq = idm_accel(&P, v, f64::INFINITY, Some((2.0 + v * 1.5, v)));
        assert!((eq - 1.5 * (-(v / 30.0).powi(4))).abs() < 1e-12);
        // Deceleration is bounded.
        assert_eq!(
            idm_accel(&P, 30.0, f64::INFINITY, Some((0.0, 0.0))),
            -MAX_DECEL
        );
    }

    #[test]
    fn mobil_safety_and_incentive() {
        let m = MobilParams {
            politeness: 0.5,
            threshold: 0.2,
            safe_decel: 4.0,
            right_bias: 0.1,
        };
        let mut c = MobilCase {
            own_now: -1.0,
            own_after: 0.5,
            new_follower_now: 0.0,
            new_follower_after: -0.4,
            old_follower_now: 0.0,
            old_follower_after: 0.2,
            to_right: false,
        };
        // 0.5 + 1.0 + 0.5 * (-0.4 + 0.2) - 0.1 - 0.2
        let g = mobil_incentive(&m, &c).expect("safe");
        assert!((g - 1.1).abs() < 1e-12, "{g}");
        c.new_follower_after = -4.5;
        assert!(mobil_incentive(&m, &c).is_none());
    }

    /// Cars at fixed positions on a straight: (lane, s, v), all with the IDM of `P`.
    struct Road(Vec<(i32, f64, f64)>);

    impl LaneView for Road {
        fn neighbours(&self, lane: i32) -> Neighbours {
            // The deciding car is at s = 0 with length 4; every car is 4 m long.
            let mut nb = Neighbours::default();
            for (j, &(l, s, _)) in self.0.iter().enumerate() {
                if l != lane {
                    continue;
                }
                let gap = s.abs() - 4.0;
                let slot = if s >= 0.0 {
                    &mut nb.leader
                } else {
                    &mut nb.follower
                };
                if slot.is_none_or(|(_, g)| gap < g) {
                    *slot = Some((j, gap));
                }
            }
            nb
        }
        fn speed(&self, j: usize) -> f64 {
            self.0[j].2
        }
        fn follower_accel(&self, j: usize, leader: Option<(f64, f64)>) -> f64 {
            idm_accel(&P, self.0[j].2, f64::INFINITY, leader)
        }
    }

    #[test]
    fn mobil_leaves_a_slow_leader_for_a_free_lane_unless_vetoed() {
        let mobil = MobilParams {
            politeness: 0.3,
            threshold: 0.2,
            safe_decel: 3.0,
            right_bias: 0.0,
        };
        // Lane 1: a slow car 20 m ahead. Lane 0 is free; lane 2 has a close follower.
        let road = Road(vec![(1, 20.0, 10.0), (2, -6.0, 25.0)]);
        let leader = Some((20.0 - 4.0, 10.0));
        let d = MobilDriver {
            idm: &P,
            mobil: &mobil,
            lane: 1,
            lanes: 3,
            v: 20.0,
            length: 4.0,
            cap: f64::INFINITY,
            own_now: idm_accel(&P, 20.0, f64::INFINITY, leader),
            min_leader_gap: 1.0,
            min_follower_gap: 6.0,
        };
        assert!(d.own_now < -1.0, "the slow leader brakes us: {}", d.own_now);
        let mut asked = Vec::new();
        let choice = mobil_choose_lane(&d, &road, |t, g| {
            asked.push(t);
            Some(g)
        });
        assert_eq!(choice, Some(0));
        assert_eq!(asked, [0], "lane 2's follower is within the minimum gap");
        assert_eq!(mobil_choose_lane(&d, &road, |_, _| None), None);
        // Two equally good lanes: the first candidate (left) wins a tie, a bonus decides.
        let road = Road(vec![(1, 20.0, 10.0)]);
        assert_eq!(mobil_choose_lane(&d, &road, |_, g| Some(g)), Some(2));
        let bonus = |t: i32, g: f64| Some(if t == 0 { g + 1.0 } else { g });
        assert_eq!(mobil_choose_lane(&d, &road, bonus), Some(0));
        // Nothing to gain on an empty road at the desired speed.
        let free = MobilDriver {
            v: 30.0,
            own_now: idm_accel(&P, 30.0, f64::INFINITY, None),
            ..d
        };
        assert_eq!(
            mobil_choose_lane(&free, &Road(vec![]), |_, g| Some(g)),
            None
        );
    }

    #[test]
    fn smoothstep_ends_and_rate() {
        assert_eq!(smoothstep5(0.0), 0.0);
        assert_eq!(smoothstep5(1.0), 1.0);
        assert!((smoothstep5(0.5) - 0.5).abs() < 1e-12);
        let h = 1e-6;
        let fd = (smoothstep5(0.3 + h) - smoothstep5(0.3 - h)) / (2.0 * h);
        assert!((fd - smoothstep5_rate(0.3)).abs() < 1e-6);
    }
}
