//! IDM + MOBIL traffic on the circuit, including the cars that join from the merge ramp.
//!
//! Traffic cars live in Frenet coordinates; their world poses are derived on demand for the
//! sensors and for collisions with the ego car. The ego car takes part in every neighbour query
//! (as the last [`Occupant`]), so traffic brakes for it, yields to it and refuses lane changes
//! that would cut it off.
//!
//! Invariant: after [`Traffic::spawn`], stepping never allocates: every buffer is sized once.
//! Traffic cars do not collide with one another: IDM keeps the gaps and MOBIL's safety test
//! (which sees cars that are mid-change in both of their lanes) guards every lane change.

pub use crate::driver::Neighbours;
use crate::driver::{
    IdmParams, LaneView, MobilDriver, MobilParams, idm_accel, mobil_choose_lane, smoothstep5,
};
use crate::rng::Rng;
use crate::track::{SpeedProfile, Track};

/// Index of the merge ramp in lane numbering (lane 0 is the rightmost main lane).
pub const RAMP_LANE: i32 = -1;

/// Lane-change duration for traffic (s).
const TRAFFIC_CHANGE_TIME: f64 = 4.0;
/// Frames between two MOBIL decisions of one car (1 s).
const DECISION_PERIOD: usize = 10;

/// One traffic car.
#[derive(Clone, Debug)]
pub struct TrafficCar {
    pub s: f64,
    pub d: f64,
    pub v: f64,
    pub accel: f64,
    /// Lane the car is in or changing into.
    pub lane: i32,
    /// Lane the car is changing from (equal to `lane` when not changing).
    pub from_lane: i32,
    /// Progress of the current lane change in [0, 1].
    pub change_progress: f64,
    pub idm: IdmParams,
    pub mobil: MobilParams,
    /// Frame phase of this car's MOBIL decisions.
    pub phase: usize,
    pub last_change_frame: usize,
    /// World pose, valid when `pose_valid`.
    pub x: f64,
    pub y: f64,
    pub heading: f64,
    pub pose_valid: bool,
    pub segment: usize,
    pub length: f64,
    pub width: f64,
}

impl TrafficCar {
    pub fn changing(&self) -> bool {
        self.lane != self.from_lane
    }
    pub fn on_ramp(&self) -> bool {
        self.lane == RAMP_LANE && self.from_lane == RAMP_LANE
    }
    fn lanes(&self) -> (i32, i32) {
        (self.lane.min(self.from_lane), self.lane.max(self.from_lane))
    }
}

/// A vehicle as the neighbour queries see it.
#[derive(Clone, Copy, Debug)]
pub struct Occupant {
    pub s: f64,
    pub v: f64,
    pub lane_lo: i32,
    pub lane_hi: i32,
    pub half_len: f64,
    pub idm: IdmParams,
}

/// Nearest occupants of `lane` ahead of and behind arc length `s`, skipping index `skip`.
pub fn find_neighbours(
    occupants: &[Occupant],
    track_len: f64,
    s: f64,
    half_len: f64,
    lane: i32,
    skip: usize,
) -> Neighbours {
    let half_lap = track_len / 2.0;
    let mut best_ahead = f64::INFINITY;
    let mut best_behind = f64::INFINITY;
    let mut out = Neighbours::default();
    for (j, o) in occupants.iter().enumerate() {
        if j == skip || lane < o.lane_lo || lane > o.lane_hi {
            continue;
        }
        let mut ds = o.s - s;
        if ds > half_lap {
            ds -= track_len;
        } else if ds <= -half_lap {
            ds += track_len;
        }
        let gap = ds.abs() - half_len - o.half_len;
        if ds >= 0.0 {
            if ds < best_ahead {
                best_ahead = ds;
                out.leader = Some((j, gap));
            }
        } else if -ds < best_behind {
            best_behind = -ds;
            out.follower = Some((j, gap));
        }
    }
    out
}

/// Traffic car `me` at `s` as MOBIL sees it: every occupant, the ego car included.
struct OccupantView<'a> {
    occupants: &'a [Occupant],
    profile: &'a SpeedProfile,
    track_len: f64,
    s: f64,
    half_len: f64,
    me: usize,
}

impl LaneView for OccupantView<'_> {
    fn neighbours(&self, lane: i32) -> Neighbours {
        find_neighbours(
            self.occupants,
            self.track_len,
            self.s,
            self.half_len,
            lane,
            self.me,
        )
    }
    fn speed(&self, j: usize) -> f64 {
        self.occupants[j].v
    }
    fn follower_accel(&self, j: usize, leader: Option<(f64, f64)>) -> f64 {
        let o = &self.occupants[j];
        idm_accel(&o.idm, o.v, self.profile.at(o.s), leader)
    }
}

/// Parameters of the traffic population.
#[derive(Clone, Copy, Debug)]
pub struct TrafficSpec {
    pub cars: usize,
    pub ramp_cars: usize,
    pub speed_limit: f64,
    /// Desired speeds are drawn uniformly from this range, as fractions of the limit.
    pub speed_range: (f64, f64),
}

/// All traffic cars plus the buffers their update needs.
#[derive(Clone, Debug)]
pub struct Traffic {
    pub cars: Vec<TrafficCar>,
    pub occupants: Vec<Occupant>,
    accels: Vec<f64>,
    /// Cars that began merging from the ramp during the last step.
    pub merges: Vec<usize>,
    profile: SpeedProfile,
    spec: TrafficSpec,
}

/// IDM parameters assumed for the ego car when traffic reasons about it as a follower.
pub const EGO_ASSUMED_IDM: IdmParams = IdmParams {
    desired_speed: 30.0,
    time_gap: 1.5,
    min_gap: 2.0,
    accel: 1.5,
    decel: 2.0,
};

impl Traffic {
    /// Places the traffic for a new episode, keeping clear of the ego car at `ego_s`.
    pub fn spawn(track: &Track, spec: TrafficSpec, rng: &mut Rng, ego_s: f64) -> Traffic {
        let profile = SpeedProfile::new(track, 2.5, 1.5, spec.speed_limit * 1.3);
        let mut cars: Vec<TrafficCar> = Vec::with_capacity(spec.cars);
        let ramp = spec.ramp_cars.min(spec.cars);
        let mut attempts = 0;
        while cars.len() < spec.cars && attempts < 10_000 {
            attempts += 1;
            let on_ramp = cars.len() < ramp;
            let (s, lane) = if on_ramp {
                // Timed so the ramp cars reach the merge point about when the ego car does.
                let span = (0.2 * (track.merge.end - track.merge.start)).max(10.0);
                (track.merge.start + rng.range(0.0, span), RAMP_LANE)
            } else {
                (
                    rng.range(0.0, track.length),
                    rng.below_mul_shift(track.lanes) as i32,
                )
            };
            if !on_ramp && track.delta(ego_s, s).abs() < 45.0 {
                continue;
            }
            let spacing = if on_ramp { 12.0 } else { 30.0 };
            let clear = cars
                .iter()
                .all(|c| c.lane != lane || track.delta(c.s, s).abs() > spacing);
            if !clear {
                continue;
            }
            let v0 = spec.speed_limit * rng.range(spec.speed_range.0, spec.speed_range.1);
            let idm = IdmParams {
                desired_speed: v0,
                time_gap: rng.range(1.2, 2.0),
                min_gap: 2.0,
                accel: rng.range(1.0, 2.0),
                decel: rng.range(1.5, 2.5),
            };
            let mobil = MobilParams {
                politeness: rng.range(0.1, 0.5),
                threshold: rng.range(0.15, 0.35),
                safe_decel: 3.0,
                right_bias: 0.15,
            };
            let v = if on_ramp {
                rng.range(10.0, 15.0)
            } else {
                v0.min(profile.at(s))
            };
            let phase = rng.below_mul_shift(DECISION_PERIOD);
            cars.push(TrafficCar {
                s,
                d: track.lane_centre(lane),
                v,
                accel: 0.0,
                lane,
                from_lane: lane,
                change_progress: 1.0,
                idm,
                mobil,
                phase,
                last_change_frame: 0,
                x: 0.0,
                y: 0.0,
                heading: 0.0,
                pose_valid: false,
                segment: track.segment_at(s, 0),
                length: 4.6,
                width: 1.9,
            });
        }
        let n = cars.len();
        Traffic {
            cars,
            occupants: Vec::with_capacity(n + 1),
            accels: vec![0.0; n],
            merges: Vec::with_capacity(n),
            profile,
            spec,
        }
    }

    /// Advances all traffic by one frame of `dt` seconds; `ego` is the ego car's occupancy.
    pub fn step(&mut self, track: &Track, frame: usize, dt: f64, ego: Occupant) {
        let n = self.cars.len();
        self.occupants.clear();
        for c in &self.cars {
            let (lo, hi) = c.lanes();
            self.occupants.push(Occupant {
                s: c.s,
                v: c.v,
                lane_lo: lo,
                lane_hi: hi,
                half_len: c.length / 2.0,
                idm: c.idm,
            });
        }
        self.occupants.push(ego);
        self.merges.clear();
        let len = track.length;

        for i in 0..n {
            let car = &self.cars[i];
            let cap = self.profile.at(car.s);
            let hl = car.length / 2.0;
            let lead = |lane: i32| {
                find_neighbours(&self.occupants, len, car.s, hl, lane, i)
                    .leader
                    .map(|(j, gap)| (gap, self.occupants[j].v))
            };
            let mut a = idm_accel(&car.idm, car.v, cap, lead(car.lane));
            if car.changing() {
                a = a.min(idm_accel(&car.idm, car.v, cap, lead(car.from_lane)));
            }
            if car.lane == RAMP_LANE {
                // The ramp ends: behave as if a stopped car stood at its end.
                let to_end = track.delta(car.s, track.merge.end) - hl;
                if to_end > -hl {
                    a = a.min(idm_accel(&car.idm, car.v, cap, Some((to_end, 0.0))));
                }
            }
            self.accels[i] = a;
        }

        for i in 0..n {
            if self.cars[i].changing() {
                continue;
            }
            if self.cars[i].on_ramp() {
                self.consider_merge(track, i, frame);
            } else if frame % DECISION_PERIOD == self.cars[i].phase
                && frame >= self.cars[i].last_change_frame + 5 * DECISION_PERIOD
                && track
                    .curvature_at(self.cars[i].s, self.cars[i].segment)
                    .abs()
                    < track.turn_curvature
            {
                self.consider_lane_change(track, i, frame);
            }
        }

        for i in 0..n {
            let a = self.accels[i];
            let c = &mut self.cars[i];
            c.accel = a;
            let v_new = (c.v + a * dt).max(0.0);
            let seg = track.segment_at(c.s, c.segment);
            let k = track.segments[seg].curvature;
            c.s = track.wrap(c.s + 0.5 * (c.v + v_new) * dt / (1.0 - k * c.d).max(0.5));
            c.segment = track.segment_at(c.s, seg);
            c.v = v_new;
            if c.changing() {
                c.change_progress = (c.change_progress + dt / TRAFFIC_CHANGE_TIME).min(1.0);
                let d0 = track.lane_centre(c.from_lane);
                let d1 = track.lane_centre(c.lane);
                c.d = d0 + (d1 - d0) * smoothstep5(c.change_progress);
                if c.change_progress >= 1.0 {
                    c.from_lane = c.lane;
                    c.d = d1;
                }
            }
            c.pose_valid = false;
        }
        if frame.is_multiple_of(DECISION_PERIOD) {
            self.respawn_onto_ramp(track, ego.s);
        }
    }

    /// Acceleration follower `f` would have behind a leader at `gap` moving at `v_leader`.
    fn follower_accel(&self, f: usize, leader: Option<(f64, f64)>) -> f64 {
        let o = &self.occupants[f];
        idm_accel(&o.idm, o.v, self.profile.at(o.s), leader)
    }

    fn consider_merge(&mut self, track: &Track, i: usize, frame: usize) {
        let car = &self.cars[i];
        // Ramp drivers use the first half of the ramp to pick up speed before merging.
        if track.delta(track.merge.start, car.s) < 0.5 * (track.merge.end - track.merge.start) {
            return;
        }
        let hl = car.length / 2.0;
        let nb = find_neighbours(&self.occupants, track.length, car.s, hl, 0, i);
        let to_end = track.delta(car.s, track.merge.end);
        // Near the end of the ramp a merging driver accepts a harder squeeze.
        let safe = if to_end < 60.0 { 4.0 } else { 2.5 };
        let cap = self.profile.at(car.s);
        let own_after = idm_accel(
            &car.idm,
            car.v,
            cap,
            nb.leader.map(|(j, gap)| (gap, self.occupants[j].v)),
        );
        if nb.leader.is_some_and(|(_, gap)| gap < 2.0) || own_after < -safe {
            return;
        }
        if let Some((f, gap)) = nb.follower
            && (gap < 2.0 || self.follower_accel(f, Some((gap, car.v))) < -safe)
        {
            return;
        }
        self.start_change(i, 0, frame);
        self.merges.push(i);
    }

    fn consider_lane_change(&mut self, track: &Track, i: usize, frame: usize) {
        let car = &self.cars[i];
        let view = OccupantView {
            occupants: &self.occupants,
            profile: &self.profile,
            track_len: track.length,
            s: car.s,
            half_len: car.length / 2.0,
            me: i,
        };
        let driver = MobilDriver {
            idm: &car.idm,
            mobil: &car.mobil,
            lane: car.lane,
            lanes: track.lanes,
            v: car.v,
            length: car.length,
            cap: self.profile.at(car.s),
            own_now: self.accels[i],
            min_leader_gap: 1.0,
            min_follower_gap: 1.0,
        };
        if let Some(target) = mobil_choose_lane(&driver, &view, |_, gain| Some(gain)) {
            self.start_change(i, target, frame);
        }
    }

    fn start_change(&mut self, i: usize, target: i32, frame: usize) {
        let c = &mut self.cars[i];
        c.from_lane = c.lane;
        c.lane = target;
        c.change_progress = 0.0;
        c.last_change_frame = frame;
        let o = &mut self.occupants[i];
        o.lane_lo = c.lane.min(c.from_lane);
        o.lane_hi = c.lane.max(c.from_lane);
    }

    /// Keeps the ramp supplied: a main-lane car far from the ego car reappears at the ramp's
    /// start, out of the ego car's sight, whenever the ramp has fewer cars than configured.
    fn respawn_onto_ramp(&mut self, track: &Track, ego_s: f64) {
        let on_ramp = self.cars.iter().filter(|c| c.lane == RAMP_LANE).count();
        if on_ramp >= self.spec.ramp_cars {
            return;
        }
        let spawn_s = track.merge.start + 5.0;
        let ego_to_spawn = track.delta(ego_s, spawn_s);
        if ego_to_spawn.abs() < 250.0
            || (ego_to_spawn < 0.0 && track.delta(ego_s, track.merge.end) > -50.0)
        {
            return;
        }
        if self
            .cars
            .iter()
            .any(|c| c.lane == RAMP_LANE && track.delta(spawn_s, c.s) < 30.0)
        {
            return;
        }
        let candidate = self
            .cars
            .iter()
            .enumerate()
            .filter(|(_, c)| !c.changing() && c.lane == 0 && track.delta(ego_s, c.s).abs() > 300.0)
            .filter(|(_, c)| track.delta(spawn_s, c.s).abs() > 300.0)
            .max_by(|a, b| {
                track
                    .delta(ego_s, a.1.s)
                    .abs()
                    .total_cmp(&track.delta(ego_s, b.1.s).abs())
            })
            .map(|(i, _)| i);
        if let Some(i) = candidate {
            let c = &mut self.cars[i];
            c.s = spawn_s;
            c.segment = track.segment_at(spawn_s, c.segment);
            c.lane = RAMP_LANE;
            c.from_lane = RAMP_LANE;
            c.d = track.lane_centre(RAMP_LANE);
            c.v = c.v.min(15.0);
            c.change_progress = 1.0;
            c.pose_valid = false;
        }
    }

    /// Computes world poses of the cars within `range` metres (along the track) of `centre_s`.
    pub fn update_poses(&mut self, track: &Track, centre_s: f64, range: f64) {
        for c in &mut self.cars {
            if track.delta(centre_s, c.s).abs() > range {
                c.pose_valid = false;
                continue;
            }
            let (x, y, h) = track.pose(c.s, c.d, c.segment);
            let lateral_rate = if c.changing() {
                let d0 = track.lane_centre(c.from_lane);
                let d1 = track.lane_centre(c.lane);
                (d1 - d0) * crate::driver::smoothstep5_rate(c.change_progress) / TRAFFIC_CHANGE_TIME
            } else {
                0.0
            };
            c.x = x;
            c.y = y;
            c.heading = h + (lateral_rate / c.v.max(1.0)).atan();
            c.pose_valid = true;
        }
    }

    /// Nearest traffic cars occupying `lane` ahead of and behind `s` (indices into `cars`),
    /// from their current positions.
    pub fn neighbours_of(&self, track: &Track, s: f64, half_len: f64, lane: i32) -> Neighbours {
        let mut out = Neighbours::default();
        let (mut best_ahead, mut best_behind) = (f64::INFINITY, f64::INFINITY);
        for (j, c) in self.cars.iter().enumerate() {
            let (lo, hi) = c.lanes();
            if lane < lo || lane > hi {
                continue;
            }
            let ds = track.delta(s, c.s);
            let gap = ds.abs() - half_len - c.length / 2.0;
            if ds >= 0.0 {
                if ds < best_ahead {
                    best_ahead = ds;
                    out.leader = Some((j, gap));
                }
            } else if -ds < best_behind {
                best_behind = -ds;
                out.follower = Some((j, gap));
            }
        }
        out
    }

    /// The traffic's curve-speed profile.
    pub fn profile(&self) -> &SpeedProfile {
        &self.profile
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn occ(s: f64, lane: i32) -> Occupant {
        Occupant {
            s,
            v: 20.0,
            lane_lo: lane,
            lane_hi: lane,
            half_len: 2.3,
            idm: EGO_ASSUMED_IDM,
        }
    }

    #[test]
    fn neighbours_wrap_around_the_lap() {
        let occupants = [occ(990.0, 1), occ(20.0, 1), occ(50.0, 0), occ(500.0, 1)];
        let nb = find_neighbours(&occupants, 1000.0, 5.0, 2.3, 1, usize::MAX);
        let (l, gap) = nb.leader.expect("leader");
        assert_eq!(l, 1);
        assert!((gap - (15.0 - 4.6)).abs() < 1e-9);
        let (f, gap) = nb.follower.expect("follower");
        assert_eq!(f, 0, "the car at 990 is 15 m behind across the finish line");
        assert!((gap - (15.0 - 4.6)).abs() < 1e-9);
    }

    #[test]
    fn a_car_changing_lanes_occupies_both() {
        let mut o = occ(30.0, 0);
        o.lane_hi = 1;
        let occupants = [o];
        assert!(
            find_neighbours(&occupants, 1000.0, 0.0, 2.3, 0, 9)
                .leader
                .is_some()
        );
        assert!(
            find_neighbours(&occupants, 1000.0, 0.0, 2.3, 1, 9)
                .leader
                .is_some()
        );
        assert!(
            find_neighbours(&occupants, 1000.0, 0.0, 2.3, 2, 9)
                .leader
                .is_none()
        );
    }

    #[test]
    fn traffic_alone_never_overlaps_and_ramp_cars_merge() {
        let track = Track::named("circuit", 3, 4.0).expect("circuit");
        let spec = TrafficSpec {
            cars: 20,
            ramp_cars: 3,
            speed_limit: 30.0,
            speed_range: (0.6, 0.9),
        };
        let mut rng = Rng::new(11);
        let mut t = Traffic::spawn(&track, spec, &mut rng, 0.0);
        assert_eq!(t.cars.len(), 20);
        let ghost = Occupant {
            s: 0.0,
            v: 0.0,
            lane_lo: 100,
            lane_hi: 100,
            half_len: 2.3,
            idm: EGO_ASSUMED_IDM,
        };
        let mut merges = 0;
        for frame in 0..3000 {
            t.step(&track, frame, 0.1, ghost);
            merges += t.merges.len();
            for (i, a) in t.cars.iter().enumerate() {
                for b in &t.cars[i + 1..] {
                    let (alo, ahi) = a.lanes();
                    let (blo, bhi) = b.lanes();
                    if alo <= bhi && blo <= ahi {
                        let gap = track.delta(a.s, b.s).abs();
                        assert!(gap > 4.6, "frame {frame}: cars overlap, centre gap {gap}");
                    }
                }
            }
        }
        assert!(merges >= 3, "only {merges} merges in 5 minutes");
    }
}
