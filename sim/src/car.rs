//! The ego car: a bicycle model that is kinematic at low speed and dynamic with saturating
//! linear tyres at speed, so lateral speed and skids exist.
//!
//! The two regimes are blended between [`CarParams::blend_lo`] and [`CarParams::blend_hi`]
//! because the dynamic model's slip angles are singular as the speed goes to zero.

/// Physical parameters (defaults: a mid-size saloon; axle geometry of Kong et al. 2015).
#[derive(Clone, Copy, Debug)]
pub struct CarParams {
    pub mass: f64,
    pub yaw_inertia: f64,
    /// Centre of gravity to front / rear axle (m).
    pub lf: f64,
    pub lr: f64,
    /// Cornering stiffness per axle (N/rad).
    pub cf: f64,
    pub cr: f64,
    /// Steering angle at full lock (rad), for `steer = ±1`.
    pub max_steer: f64,
    pub max_drive_force: f64,
    pub max_power: f64,
    /// Deceleration at full brake on a dry road (m/s²).
    pub max_brake_decel: f64,
    /// ½ ρ C_d A (kg/m).
    pub drag: f64,
    pub wheel_radius: f64,
    /// Half the track width (m), for the wheel-spin velocities.
    pub half_track: f64,
    pub length: f64,
    pub width: f64,
    pub blend_lo: f64,
    pub blend_hi: f64,
    pub substeps: usize,
}

impl Default for CarParams {
    fn default() -> Self {
        CarParams {
            mass: 1500.0,
            yaw_inertia: 2250.0,
            lf: 1.105,
            lr: 1.738,
            cf: 80_000.0,
            cr: 95_000.0,
            max_steer: 0.366,
            max_drive_force: 6_000.0,
            max_power: 120_000.0,
            max_brake_decel: 9.0,
            drag: 0.42,
            wheel_radius: 0.33,
            half_track: 0.8,
            length: 4.6,
            width: 1.9,
            blend_lo: 5.0,
            blend_hi: 10.0,
            substeps: 10,
        }
    }
}

pub const GRAVITY: f64 = 9.81;

/// Road surface under the car.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Surface {
    pub friction: f64,
    pub rolling: f64,
}

impl Surface {
    pub const ROAD: Surface = Surface {
        friction: 1.0,
        rolling: 0.015,
    };
    pub const GRASS: Surface = Surface {
        friction: 0.55,
        rolling: 0.12,
    };
}

/// Dynamic state of the car in the world frame (pose) and body frame (velocities).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CarState {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    /// Body-frame longitudinal and lateral velocity (m/s); `vx ≥ 0` (there is no reverse gear).
    pub vx: f64,
    pub vy: f64,
    pub yaw_rate: f64,
    /// Wheel-spin velocities (rad/s): front-right, front-left, rear-right, rear-left.
    pub wheel_spin: [f64; 4],
}

impl CarState {
    pub fn speed(&self) -> f64 {
        (self.vx * self.vx + self.vy * self.vy).sqrt()
    }

    /// World-frame velocity.
    pub fn world_velocity(&self) -> (f64, f64) {
        let (s, c) = self.yaw.sin_cos();
        (self.vx * c - self.vy * s, self.vx * s + self.vy * c)
    }

    /// Sets the body-frame velocity from a world-frame one.
    pub fn set_world_velocity(&mut self, wx: f64, wy: f64) {
        let (s, c) = self.yaw.sin_cos();
        self.vx = (wx * c + wy * s).max(0.0);
        self.vy = -wx * s + wy * c;
    }
}

/// Total driving force available at speed `v` for full throttle.
#[inline]
pub fn drive_force_limit(p: &CarParams, v: f64) -> f64 {
    p.max_drive_force.min(p.max_power / v.max(1.0))
}

/// Resistance (rolling + aerodynamic) at speed `v` on `surface`.
#[inline]
pub fn resistance(p: &CarParams, v: f64, surface: Surface) -> f64 {
    if v <= 0.0 {
        0.0
    } else {
        surface.rolling * p.mass * GRAVITY + p.drag * v * v
    }
}

/// Advances the car by `dt` seconds under `(steer, throttle, brake)` (already validated).
pub fn step(
    p: &CarParams,
    st: &mut CarState,
    steer: f64,
    throttle: f64,
    brake: f64,
    surface: Surface,
    dt: f64,
) {
    let delta = steer * p.max_steer;
    let (sin_d, cos_d) = delta.sin_cos();
    let wheelbase = p.lf + p.lr;
    let h = dt / p.substeps as f64;
    let mu = surface.friction;
    let fz_front = p.mass * GRAVITY * p.lr / wheelbase;
    let fz_rear = p.mass * GRAVITY * p.lf / wheelbase;
    // Kinematic regime: velocity along the slip angle β, tan β = l_r tan δ / L.
    let tan_beta = p.lr * delta.tan() / wheelbase;
    let yaw_per_vx = delta.tan() / wheelbase;
    let mut drive = 0.0;
    let mut braking = 0.0;
    for _ in 0..p.substeps {
        let v = st.vx;
        drive = (throttle * drive_force_limit(p, v)).min(mu * fz_rear);
        braking = if v > 0.0 {
            (brake * p.max_brake_decel * p.mass).min(mu * p.mass * GRAVITY)
        } else {
            0.0
        };
        let fx = drive - braking - resistance(p, v, surface);
        let w = ((v - p.blend_lo) / (p.blend_hi - p.blend_lo)).clamp(0.0, 1.0);

        // Dynamic model with linear tyres saturating at the friction limit.
        let (mut vy_dyn, mut r_dyn, mut fyf) = (st.vy, st.yaw_rate, 0.0);
        if w > 0.0 {
            let vxs = v.max(1.0);
            let alpha_f = (st.vy + p.lf * st.yaw_rate) / vxs - delta;
            let alpha_r = (st.vy - p.lr * st.yaw_rate) / vxs;
            let lim_f = mu * fz_front;
            let lim_r = mu * fz_rear;
            fyf = (-p.cf * alpha_f).clamp(-lim_f, lim_f);
            let fyr = (-p.cr * alpha_r).clamp(-lim_r, lim_r);
            vy_dyn += h * ((fyf * cos_d + fyr) / p.mass - v * st.yaw_rate);
            r_dyn += h * ((p.lf * fyf * cos_d - p.lr * fyr) / p.yaw_inertia);
        }
        let ax = (fx - w * fyf * sin_d) / p.mass + w * st.vy * st.yaw_rate;
        let vx_new = (v + h * ax).max(0.0);
        let vy_kin = vx_new * tan_beta;
        let r_kin = vx_new * yaw_per_vx;
        st.vx = vx_new;
        st.vy = w * vy_dyn + (1.0 - w) * vy_kin;
        st.yaw_rate = w * r_dyn + (1.0 - w) * r_kin;
        let (sin_y, cos_y) = st.yaw.sin_cos();
        st.x += h * (st.vx * cos_y - st.vy * sin_y);
        st.y += h * (st.vx * sin_y + st.vy * cos_y);
        st.yaw += h * st.yaw_rate;
    }
    // Longitudinal slip from the net wheel torque, so the spin velocities carry the pedals.
    let slip_front = -(braking * 0.6) / (12.0 * fz_front.max(1.0));
    let slip_rear = (drive - braking * 0.4) / (12.0 * fz_rear.max(1.0));
    let side = p.half_track * st.yaw_rate;
    let rw = p.wheel_radius;
    st.wheel_spin = [
        (st.vx + side) * (1.0 + slip_front.clamp(-1.0, 1.0)) / rw,
        (st.vx - side) * (1.0 + slip_front.clamp(-1.0, 1.0)) / rw,
        (st.vx + side) * (1.0 + slip_rear.clamp(-1.0, 1.0)) / rw,
        (st.vx - side) * (1.0 + slip_rear.clamp(-1.0, 1.0)) / rw,
    ];
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(steer: f64, throttle: f64, brake: f64, v0: f64, secs: f64) -> CarState {
        let p = CarParams::default();
        let mut st = CarState {
            vx: v0,
            ..Default::default()
        };
        for _ in 0..(secs / 0.1).round() as usize {
            step(&p, &mut st, steer, throttle, brake, Surface::ROAD, 0.1);
        }
        st
    }

    #[test]
    fn coasting_straight_slows_by_resistance_only() {
        let st = run(0.0, 0.0, 0.0, 20.0, 1.0);
        let p = CarParams::default();
        let decel = resistance(&p, 20.0, Surface::ROAD) / p.mass;
        assert!((20.0 - st.vx - decel).abs() < 0.02, "vx {}", st.vx);
        assert!(st.y.abs() < 1e-12 && st.yaw.abs() < 1e-12);
    }

    #[test]
    fn full_brake_stops_without_reversing() {
        let st = run(0.0, 0.0, 1.0, 20.0, 5.0);
        assert_eq!(st.vx, 0.0);
        // 20 m/s at ~9 m/s² stops in about 22 m.
        assert!(st.x > 18.0 && st.x < 25.0, "stopping distance {}", st.x);
    }

    #[test]
    fn low_speed_turn_matches_kinematic_radius() {
        let p = CarParams::default();
        let delta: f64 = 0.2 * p.max_steer;
        let st = run(0.2, 0.02, 0.0, 3.0, 3.0);
        let beta = (p.lr * delta.tan() / (p.lf + p.lr)).atan();
        let radius = (p.lf + p.lr) / (delta.tan() * beta.cos());
        let measured = st.speed() / st.yaw_rate;
        assert!(
            (measured - radius).abs() / radius < 0.01,
            "{measured} vs {radius}"
        );
    }

    #[test]
    fn high_speed_turn_is_dynamic_and_too_much_lock_skids() {
        // Moderate steer at 25 m/s: steady-state yaw rate close to the linear bicycle's.
        let p = CarParams::default();
        let st = run(0.05, 0.0, 0.0, 25.0, 4.0);
        let l = p.lf + p.lr;
        let under = p.mass / l * (p.lr / p.cf - p.lf / p.cr);
        let v = st.vx;
        let expected = v * 0.05 * p.max_steer / (l + under * v * v);
        assert!(
            (st.yaw_rate - expected).abs() / expected < 0.05,
            "{} vs {expected}",
            st.yaw_rate
        );
        // Full lock at 30 m/s exceeds the friction limit: lateral acceleration saturates near μg.
        let st = run(1.0, 0.0, 0.0, 30.0, 1.0);
        let lat_acc = st.vx * st.yaw_rate;
        assert!(lat_acc < 1.3 * GRAVITY, "lateral acceleration {lat_acc}");
        assert!(st.vy.abs() > 0.5, "the car slides: vy {}", st.vy);
    }

    #[test]
    fn throttle_accelerates_and_spins_rear_wheels_faster() {
        let st = run(0.0, 1.0, 0.0, 10.0, 2.0);
        assert!(st.vx > 15.0, "vx {}", st.vx);
        assert!(st.wheel_spin[2] > st.wheel_spin[0]);
    }
}
