//! Observations: the TORCS/SCR-like "features" vector and the ego-centred camera raster.
//!
//! ## Features layout (73 values, `f32`, SI units)
//!
//! | index | name | meaning |
//! |---|---|---|
//! | 0 | `angle` | track-axis heading minus car heading (rad, in (-π, π]) |
//! | 1–19 | `track_00`..`track_18` | range to the outer markers along beams at −90°, −80°, …, +90° from the car's heading (m, ≤ 200; −1 when the car is outside the markers, as in SCR) |
//! | 20 | `track_pos` | lateral offset / half carriageway width: −1 right marker, +1 left marker |
//! | 21–23 | `speed_x`, `speed_y`, `speed_z` | body-frame velocity (m/s; z is 0 on this flat world) |
//! | 24–27 | `wheel_spin_fr`, `_fl`, `_rr`, `_rl` | wheel-spin velocities (rad/s) |
//! | 28, 29 | `front_distance`, `back_distance` | bumper gap to the nearest car ahead / behind in the lanes the car overlaps (m, ≤ 200) |
//! | 30–65 | `opponent_00`..`opponent_35` | centre distance to the nearest car in each 10° sector of bearing, sector i covering [−180° + 10i, −170° + 10i) counter-clockwise from the heading (m, 200 when empty) |
//! | 66 | `damage` | accumulated damage points |
//! | 67–69 | `prev_steer_1`, `prev_accel_1`, `prev_brake_1` | the previous action |
//! | 70–72 | `prev_steer_2`, `prev_accel_2`, `prev_brake_2` | the action before that |
//!
//! ## Camera raster
//!
//! `3 × height × width` values in [0, 1], channel-major: road surface (paved road, ramp and
//! shoulders), markings (lane lines and outer markers), vehicles. The image is aligned with the
//! car: rows run from far ahead (row 0) to behind, columns from left to right, the car sits at
//! column `width / 2`, `rows_behind` rows from the bottom.

use crate::env::Env;
use crate::error::SimError;
use crate::track::wrap_angle;

pub const N_FEATURES: usize = 73;
pub const RANGE_FINDERS: usize = 19;
pub const OPPONENT_SECTORS: usize = 36;
pub use crate::track::SENSOR_RANGE;

/// Named groups of the features vector: `(name, first index, count)`.
pub const FEATURE_GROUPS: [(&str, usize, usize); 11] = [
    ("angle", 0, 1),
    ("track", 1, RANGE_FINDERS),
    ("track_pos", 20, 1),
    ("speed", 21, 3),
    ("wheel_spin", 24, 4),
    ("front_distance", 28, 1),
    ("back_distance", 29, 1),
    ("opponent", 30, OPPONENT_SECTORS),
    ("damage", 66, 1),
    ("prev_action_1", 67, 3),
    ("prev_action_2", 70, 3),
];

/// Name of every feature, in layout order.
pub static FEATURE_NAMES: std::sync::LazyLock<Vec<String>> = std::sync::LazyLock::new(|| {
    let mut v = vec!["angle".to_string()];
    v.extend((0..RANGE_FINDERS).map(|i| format!("track_{i:02}")));
    v.push("track_pos".into());
    v.extend(["speed_x", "speed_y", "speed_z"].map(String::from));
    v.extend(
        [
            "wheel_spin_fr",
            "wheel_spin_fl",
            "wheel_spin_rr",
            "wheel_spin_rl",
        ]
        .map(String::from),
    );
    v.extend(["front_distance", "back_distance"].map(String::from));
    v.extend((0..OPPONENT_SECTORS).map(|i| format!("opponent_{i:02}")));
    v.push("damage".into());
    for k in 1..=2 {
        v.extend(["steer", "accel", "brake"].map(|a| format!("prev_{a}_{k}")));
    }
    v
});

impl Env {
    /// Writes the features observation of the current state into `out`.
    pub fn features(&mut self, out: &mut [f32; N_FEATURES]) {
        let track = std::sync::Arc::clone(&self.track);
        let car = self.car;
        let p = self.proj;
        out[0] = wrap_angle(p.heading - car.yaw) as f32;

        let (right, left) = track.edges_at(p.s, p.segment);
        let inside = p.d <= left && p.d >= right;
        if inside {
            track.segments_near(car.x, car.y, SENSOR_RANGE, &mut self.near_segments);
            for i in 0..RANGE_FINDERS {
                let beam = car.yaw + (i as f64 * 10.0 - 90.0).to_radians();
                let (sy, cy) = beam.sin_cos();
                out[1 + i] =
                    track.ray_to_edge(car.x, car.y, cy, sy, &self.near_segments, SENSOR_RANGE)
                        as f32;
            }
        } else {
            out[1..1 + RANGE_FINDERS].fill(-1.0);
        }
        out[20] = (p.d / track.half_width()) as f32;
        out[21] = car.vx as f32;
        out[22] = car.vy as f32;
        out[23] = 0.0;
        for k in 0..4 {
            out[24 + k] = car.wheel_spin[k] as f32;
        }

        let ego = self.ego_occupant();
        let (mut front, mut back) = (SENSOR_RANGE, SENSOR_RANGE);
        for lane in ego.lane_lo..=ego.lane_hi {
            let nb = self.traffic.neighbours_of(&track, p.s, ego.half_len, lane);
            if let Some((_, g)) = nb.leader {
                front = front.min(g.max(0.0));
            }
            if let Some((_, g)) = nb.follower {
                back = back.min(g.max(0.0));
            }
        }
        out[28] = front as f32;
        out[29] = back as f32;

        let sectors = &mut out[30..30 + OPPONENT_SECTORS];
        sectors.fill(SENSOR_RANGE as f32);
        let sector_width = 10f64.to_radians();
        for c in &self.traffic.cars {
            if !c.pose_valid {
                continue;
            }
            let (dx, dy) = (c.x - car.x, c.y - car.y);
            let dist = (dx * dx + dy * dy).sqrt();
            if dist >= SENSOR_RANGE {
                continue;
            }
            let bearing = wrap_angle(dy.atan2(dx) - car.yaw);
            let k = (((bearing + std::f64::consts::PI) / sector_width) as usize)
                .min(OPPONENT_SECTORS - 1);
            sectors[k] = sectors[k].min(dist as f32);
        }
        out[66] = self.damage as f32;
        out[67..70].copy_from_slice(&self.prev_actions[0]);
        out[70..73].copy_from_slice(&self.prev_actions[1]);
    }

    /// Number of values in one camera frame (`3 × height × width`).
    pub fn camera_len(&self) -> usize {
        3 * self.cfg.camera.width * self.cfg.camera.height
    }

    /// Renders the camera raster of the current state into `out` (length [`Env::camera_len`]).
    pub fn render_camera(&mut self, out: &mut [f32]) -> Result<(), SimError> {
        let cam = self.cfg.camera;
        let (w, h) = (cam.width, cam.height);
        if out.len() != 3 * w * h {
            return Err(SimError::CameraBuffer {
                got: out.len(),
                expected: 3 * w * h,
            });
        }
        let track = std::sync::Arc::clone(&self.track);
        let car = self.car;
        let (sy, cy) = car.yaw.sin_cos();
        let res = cam.resolution;
        let plane = w * h;
        let (road, rest) = out.split_at_mut(plane);
        let (marks, cars) = rest.split_at_mut(plane);
        let half_w = track.half_width();
        let lw = track.lane_width;
        let mark_half = 0.5 * res.max(0.3);
        let mut hint = self.proj.segment;
        for row in 0..h {
            // Forward distance of the pixel centre from the car.
            let fwd = ((h - cam.rows_behind) as f64 - row as f64 - 0.5) * res;
            let mut row_hint = hint;
            for col in 0..w {
                let left = ((w as f64) / 2.0 - col as f64 - 0.5) * res;
                let x = car.x + fwd * cy - left * sy;
                let y = car.y + fwd * sy + left * cy;
                let pr = track.project(x, y, row_hint);
                row_hint = pr.segment;
                if col == 0 {
                    hint = pr.segment;
                }
                let seg = &track.segments[pr.segment];
                let idx = row * w + col;
                let paved = pr.d <= seg.left_edge + track.shoulder
                    && pr.d >= seg.right_edge - track.shoulder;
                road[idx] = if paved { 1.0 } else { 0.0 };
                // Lane lines at every multiple of the lane width from the right marker.
                let from_right = pr.d + half_w;
                let nearest_line = (from_right / lw).round() * lw - half_w;
                let on_line = (pr.d - nearest_line).abs() <= mark_half
                    && nearest_line <= seg.left_edge + 1e-9
                    && nearest_line >= seg.right_edge - 1e-9;
                marks[idx] = if on_line { 1.0 } else { 0.0 };
                cars[idx] = 0.0;
            }
        }
        // Vehicles: test the pixels inside each nearby car's bounding box.
        let reach = res * (w.max(h) as f64);
        for c in &self.traffic.cars {
            if !c.pose_valid {
                continue;
            }
            let (dx, dy) = (c.x - car.x, c.y - car.y);
            if dx * dx + dy * dy > reach * reach {
                continue;
            }
            // Car centre in image coordinates.
            let fwd = dx * cy + dy * sy;
            let left = -dx * sy + dy * cy;
            let col_c = (w as f64) / 2.0 - left / res - 0.5;
            let row_c = (h - cam.rows_behind) as f64 - fwd / res - 0.5;
            let r = (c.length / 2.0).hypot(c.width / 2.0) / res + 1.0;
            let (r0, r1) = (
                (row_c - r).floor().max(0.0) as usize,
                (row_c + r).ceil().min(h as f64 - 1.0),
            );
            let (c0, c1) = (
                (col_c - r).floor().max(0.0) as usize,
                (col_c + r).ceil().min(w as f64 - 1.0),
            );
            if r1 < 0.0 || c1 < 0.0 {
                continue;
            }
            let (sh, ch) = c.heading.sin_cos();
            for row in r0..=(r1 as usize) {
                for col in c0..=(c1 as usize) {
                    let f = ((h - cam.rows_behind) as f64 - row as f64 - 0.5) * res;
                    let l = ((w as f64) / 2.0 - col as f64 - 0.5) * res;
                    let (px, py) = (car.x + f * cy - l * sy - c.x, car.y + f * sy + l * cy - c.y);
                    let along = px * ch + py * sh;
                    let across = -px * sh + py * ch;
                    if along.abs() <= c.length / 2.0 && across.abs() <= c.width / 2.0 {
                        cars[row * w + col] = 1.0;
                    }
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{Action, SimConfig};

    #[test]
    fn names_match_layout() {
        assert_eq!(FEATURE_NAMES.len(), N_FEATURES);
        let total: usize = FEATURE_GROUPS.iter().map(|g| g.2).sum();
        assert_eq!(total, N_FEATURES);
        for w in FEATURE_GROUPS.windows(2) {
            assert_eq!(w[0].1 + w[0].2, w[1].1, "groups are contiguous");
        }
        assert_eq!(FEATURE_NAMES[20], "track_pos");
        assert_eq!(FEATURE_NAMES[66], "damage");
    }

    #[test]
    fn features_at_start_are_consistent_with_the_state() {
        let mut env = Env::new(SimConfig::default(), 9).expect("env");
        env.step(Action::new(0.0, 0.2, 0.0).expect("a"))
            .expect("step");
        let mut f = [0.0f32; N_FEATURES];
        env.features(&mut f);
        assert!(f.iter().all(|v| v.is_finite()));
        let track = env.track().clone();
        let d = env.projection().d;
        assert!((f[20] as f64 - d / track.half_width()).abs() < 1e-6);
        // Beams at ±90° measure the distance to the markers on either side (near-zero heading
        // error at the start, on a straight).
        let left = f[19] as f64;
        let (right_edge, left_edge) = track.edges_at(env.projection().s, 0);
        assert!(
            (left - (left_edge - d)).abs() < 0.05,
            "left beam {left}, d {d}"
        );
        assert!(
            (f[1] as f64 - (d - right_edge)).abs() < 0.05,
            "right beam {}",
            f[1]
        );
        assert!((f[21] - env.car().vx as f32).abs() < 1e-6);
        assert_eq!(&f[67..70], &[0.0, 0.2, 0.0]);
        assert!(f[30..66].iter().all(|&v| v > 0.0 && v <= 200.0));
    }

    #[test]
    fn camera_shows_road_markings_and_cars() {
        let mut env = Env::new(SimConfig::default(), 2).expect("env");
        let mut img = vec![0.0f32; env.camera_len()];
        env.render_camera(&mut img).expect("render");
        let plane = 32 * 32;
        let road: f32 = img[..plane].iter().sum();
        let marks: f32 = img[plane..2 * plane].iter().sum();
        assert!(road > 100.0 && road < plane as f32, "road pixels {road}");
        assert!(marks > 10.0, "marking pixels {marks}");
        // The pixel under the car is road.
        let under = (32 - 6 - 1) * 32 + 16;
        assert_eq!(img[under], 1.0);
        let mut small = vec![0.0f32; 10];
        assert!(env.render_camera(&mut small).is_err());

        // A traffic car placed 10 m straight ahead appears as a blob ahead of the car.
        let s = env.track.wrap(env.proj.s + 10.0);
        let d = env.proj.d;
        {
            let c = &mut env.traffic.cars[0];
            c.s = s;
            c.d = d;
        }
        let ego_s = env.proj.s;
        env.traffic.update_poses(&env.track.clone(), ego_s, 210.0);
        env.render_camera(&mut img).expect("render");
        let cars = &img[2 * plane..];
        // 10 m ahead at 1.5 m/px is ~7 rows above the car's row (25), around the centre column.
        let ahead_rows = (14..22).flat_map(|r| (13..19).map(move |c| r * 32 + c));
        let hits = ahead_rows.filter(|&i| cars[i] == 1.0).count();
        assert!(hits >= 4, "car pixels ahead: {hits}");
        let total: f32 = cars.iter().sum();
        // A 4.6 m x 1.9 m car covers about 4 pixels at 1.5 m/px (plus any other car in view).
        assert!(total >= 4.0, "{total}");
    }
}
