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
