//! The episode loop: the ego car among the traffic, collisions, off-road, damage, and the
//! per-frame record ([`FrameInfo`]) that metrics and demo statistics are computed from.
//!
//! Invariant: [`Env::step`] never allocates; every buffer is sized in [`Env::new`] / `reset`.
//! Same config + same seed + same actions → bit-identical states.

use crate::car::{self, CarParams, CarState, Surface};
use crate::error::SimError;
use crate::rng::Rng;
use crate::track::{Projection, Track};
use crate::traffic::{EGO_ASSUMED_IDM, Occupant, RAMP_LANE, Traffic, TrafficSpec};
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Frame length (s): the simulator and the policies run at 10 Hz.
pub const FRAME_DT: f64 = 0.1;

/// Everything that defines a simulated world, apart from the seed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimConfig {
    /// Track layout: `circuit`, `oval`, `technical` `generated:SEED` or `tight:SEED`.
    pub layout: String,
    /// More layouts for the episodes to drive (a training mix): each episode drives one of
    /// `layout` and these, chosen by its seed. Empty (the default): every episode drives
    /// `layout`.
    pub layouts: Vec<String>,
    pub lanes: usize,
    pub lane_width: f64,
    pub traffic_cars: usize,
    /// How many of the traffic cars are kept on the merge ramp.
    pub ramp_cars: usize,
    /// Road speed limit (m/s); the expert styles' desired speeds are relative to it.
    pub speed_limit: f64,
    /// Traffic desired speeds, as fractions of the limit.
    pub traffic_speed_min: f64,
    pub traffic_speed_max: f64,
    pub episode_frames: usize,
    /// Where an episode starts on the loop. Evaluation worlds always start before the merge
    /// ([`SimConfig::evaluation_world`]), so every method is measured on the same episodes.
    pub start: StartPosition,
    /// How far ahead along the road the scripted experts see curves when they choose their
    /// speed (m). The default, [`WHOLE_LOOP_SIGHT`], plans for every curve of the loop, so an
    /// expert starts braking for the circuit's tight corner 240–280 m before it, further than
    /// the range finders' 200 m show; 150 m keeps every braking onset inside the observation
    /// (tried over five seeds: worse on the circuit, the same on `technical`; RESULTS.md).
    /// Not written when default, so a run's `config.json` and its demo file's header are the
    /// bytes they were before the field existed.
    #[serde(skip_serializing_if = "is_whole_loop")]
    pub expert_sight: f64,
    pub camera: CameraConfig,
}

/// The default [`SimConfig::expert_sight`]: longer than any loop, so the experts plan for every
/// curve of it (a config without the field, such as a run's `config.json` from before the field
/// existed, means this too).
pub const WHOLE_LOOP_SIGHT: f64 = 1e6;

fn is_whole_loop(sight: &f64) -> bool {
    *sight == WHOLE_LOOP_SIGHT
}

/// Where on the loop an episode starts (the lane and the traffic are seeded either way).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StartPosition {
    /// 40–80 m before the merge zone: every episode drives the same first kilometre, the
    /// merge and then the layout's first corners (the evaluation protocol).
    #[default]
    BeforeMerge,
    /// Anywhere on the loop, uniformly: episodes meet every corner at every time, so a policy
    /// cannot learn *when* to brake instead of *where* (a training-data option).
    Anywhere,
    /// From [`NEAR_MERGE_BEFORE`] m before to [`NEAR_MERGE_AFTER`] m after the protocol's
    /// start: the episodes still drive the merge's stretch and the corner after it, but meet
    /// that corner anywhere from ≈ 7 to ≈ 40 s in (a training-data option, the protocol's
    /// places at other times; `anywhere` spreads the same demos over the whole loop).
    NearMerge,
}

/// How far before the protocol's start a `near-merge` start may be (m).
pub const NEAR_MERGE_BEFORE: f64 = 250.0;
/// How far after the protocol's start a `near-merge` start may be (m).
pub const NEAR_MERGE_AFTER: f64 = 400.0;

impl StartPosition {
    pub fn name(self) -> &'static str {
        match self {
            StartPosition::BeforeMerge => "before-merge",
            StartPosition::Anywhere => "anywhere",
            StartPosition::NearMerge => "near-merge",
        }
    }
}

impl std::str::FromStr for StartPosition {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "before-merge" => Ok(StartPosition::BeforeMerge),
            "anywhere" => Ok(StartPosition::Anywhere),
            "near-merge" => Ok(StartPosition::NearMerge),
            _ => Err(format!(
                "unknown start position {s:?}; expected before-merge, near-merge or anywhere"
            )),
        }
    }
}

/// Size and scale of the ego-centred camera raster.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraConfig {
    pub width: usize,
    pub height: usize,
    /// Metres per pixel.
    pub resolution: f64,
    /// Rows of the image that lie behind the ego car.
    pub rows_behind: usize,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            width: 32,
            height: 32,
            resolution: 1.5,
            rows_behind: 6,
        }
    }
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            layout: "circuit".into(),
            layouts: Vec::new(),
            lanes: 3,
            lane_width: 4.0,
            traffic_cars: 20,
            ramp_cars: 3,
            speed_limit: 30.0,
            traffic_speed_min: 0.6,
            traffic_speed_max: 0.9,
            episode_frames: 500,
            start: StartPosition::BeforeMerge,
            expert_sight: WHOLE_LOOP_SIGHT,
            camera: CameraConfig::default(),
        }
    }
}

impl SimConfig {
    /// Checks every field, naming the first that is out of bounds.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |what: String| Err(SimError::BadConfig(what));
        if self.lanes == 0 || self.lanes > 6 {
            return bad(format!("lanes must be within 1..=6 (got {})", self.lanes));
        }
        if self.traffic_cars > 200 {
            return bad(format!(
                "traffic_cars must be at most 200 (got {})",
                self.traffic_cars
            ));
        }
        if self.ramp_cars > self.traffic_cars {
            return bad(format!(
                "ramp_cars ({}) cannot exceed traffic_cars ({})",
                self.ramp_cars, self.traffic_cars
            ));
        }
        if !(self.speed_limit.is_finite() && (5.0..=80.0).contains(&self.speed_limit)) {
            return bad(format!(
                "speed_limit must be within 5..=80 m/s (got {})",
                self.speed_limit
            ));
        }
        let (lo, hi) = (self.traffic_speed_min, self.traffic_speed_max);
        if !(lo.is_finite() && hi.is_finite() && 0.1 <= lo && lo <= hi && hi <= 1.5) {
            return bad(format!(
                "traffic speed fractions must satisfy 0.1 <= min <= max <= 1.5 (got {lo}, {hi})"
            ));
        }
        if self.episode_frames == 0 || self.episode_frames > 100_000 {
            return bad(format!(
                "episode_frames must be within 1..=100000 (got {})",
                self.episode_frames
            ));
        }
        if !(self.expert_sight.is_finite() && self.expert_sight >= 20.0) {
            return bad(format!(
                "expert_sight must be a distance of at least 20 m (got {}); a value of at least \
                 the loop's length, e.g. 1e6, lets the experts plan for the whole loop",
                self.expert_sight
            ));
        }
        if self.layouts.len() > MAX_MIXED_LAYOUTS {
            return bad(format!(
                "layouts must list at most {MAX_MIXED_LAYOUTS} layouts (got {})",
                self.layouts.len()
            ));
        }
        for name in &self.layouts {
            Track::check_layout(name).map_err(|e| SimError::BadConfig(format!("layouts: {e}")))?;
        }
        let c = &self.camera;
        if c.width == 0
            || c.height == 0
            || c.width > 256
            || c.height > 256
            || c.rows_behind >= c.height
        {
            return bad(format!(
                "camera must be 1..=256 pixels a side with rows_behind < height (got {}x{}, {} behind)",
                c.width, c.height, c.rows_behind
            ));
        }
        if !(c.resolution.is_finite() && c.resolution > 0.05 && c.resolution < 20.0) {
            return bad(format!(
                "camera resolution must be within 0.05..20 m/px (got {})",
                c.resolution
            ));
        }
        Ok(())
    }

    /// Builds the tracks this config's episodes drive: `layout`, then `layouts`.
    pub fn build_tracks(&self) -> Result<Tracks, SimError> {
        self.validate()?;
        let list = std::iter::once(&self.layout)
            .chain(&self.layouts)
            .map(|name| Track::named(name, self.lanes, self.lane_width).map(Arc::new))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Tracks { list })
    }

    /// Every episode drives `name` (a training mix, if any, is dropped).
    pub fn set_layout(&mut self, name: &str) {
        self.layout = name.to_string();
        self.layouts.clear();
    }

    /// The world the evaluation protocol drives for this training world: the same, but every
    /// episode starts before the merge (a training start distribution is not the protocol).
    pub fn evaluation_world(&self) -> SimConfig {
        SimConfig {
            start: StartPosition::BeforeMerge,
            ..self.clone()
        }
    }

    /// Every layout the episodes drive: `layout`, then `layouts`.
    pub fn all_layouts(&self) -> impl Iterator<Item = &str> {
        std::iter::once(self.layout.as_str()).chain(self.layouts.iter().map(String::as_str))
    }
}

/// Most layouts a training mix may list.
pub const MAX_MIXED_LAYOUTS: usize = 64;

/// The tracks of a config (`SimConfig::build_tracks`), built once and shared by its worlds;
/// each episode drives the one its seed picks.
#[derive(Clone, Debug)]
pub struct Tracks {
    list: Vec<Arc<Track>>,
}

impl Tracks {
    /// One track, driven by every episode.
    pub fn single(track: Track) -> Tracks {
        Tracks {
            list: vec![Arc::new(track)],
        }
    }

    /// The track the episode of `seed` drives. With one track no randomness is involved, so
    /// a config without a mix drives exactly what it drove before mixes existed.
    pub fn for_episode(&self, seed: u64) -> &Arc<Track> {
        if self.list.len() == 1 {
            return &self.list[0];
        }
        let pick = Rng::new(seed ^ 0x6c61_796f_7574_0000).below(self.list.len());
        &self.list[pick]
    }

    /// The config's `layout` (the first track).
    pub fn first(&self) -> &Arc<Track> {
        &self.list[0]
    }

    pub fn len(&self) -> usize {
        self.list.len()
    }

    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }

    pub fn iter(&self) -> impl Iterator<Item = &Arc<Track>> {
        self.list.iter()
    }
}

/// A driving command: `steer ∈ [-1, 1]` (+1 full left), `accel ∈ [0, 1]`, `brake ∈ [0, 1]`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Action {
    steer: f32,
    accel: f32,
    brake: f32,
}

pub const ACTION_NAMES: [&str; 3] = ["steer", "accel", "brake"];
const ACTION_RANGES: [(f32, f32); 3] = [(-1.0, 1.0), (0.0, 1.0), (0.0, 1.0)];

impl Action {
    /// A validated action: non-finite or out-of-range components are an error.
    pub fn new(steer: f32, accel: f32, brake: f32) -> Result<Action, SimError> {
        let v = [steer, accel, brake];
        for i in 0..3 {
            let (lo, hi) = ACTION_RANGES[i];
            if !v[i].is_finite() {
                return Err(SimError::ActionNotFinite {
                    name: ACTION_NAMES[i],
                    value: v[i],
                });
            }
            if v[i] < lo || v[i] > hi {
                return Err(SimError::ActionOutOfRange {
                    name: ACTION_NAMES[i],
                    value: v[i],
                    lo,
                    hi,
                });
            }
        }
        Ok(Action {
            steer,
            accel,
            brake,
        })
    }

    /// Validates a slice `[steer, accel, brake]`.
    pub fn from_slice(v: &[f32]) -> Result<Action, SimError> {
        match v {
            [s, a, b] => Action::new(*s, *a, *b),
            _ => Err(SimError::ActionLength { got: v.len() }),
        }
    }

    /// Clamps finite components into range (for samples of a Gaussian policy); a non-finite
    /// component is still an error.
    pub fn clamped(v: &[f32]) -> Result<Action, SimError> {
        if v.len() != 3 {
            return Err(SimError::ActionLength { got: v.len() });
        }
        let mut c = [0.0f32; 3];
        for i in 0..3 {
            if !v[i].is_finite() {
                return Err(SimError::ActionNotFinite {
                    name: ACTION_NAMES[i],
                    value: v[i],
                });
            }
            c[i] = v[i].clamp(ACTION_RANGES[i].0, ACTION_RANGES[i].1);
        }
        Ok(Action {
            steer: c[0],
            accel: c[1],
            brake: c[2],
        })
    }

    pub fn steer(&self) -> f32 {
        self.steer
    }
    pub fn accel(&self) -> f32 {
        self.accel
    }
    pub fn brake(&self) -> f32 {
        self.brake
    }
    pub fn to_array(&self) -> [f32; 3] {
        [self.steer, self.accel, self.brake]
    }
}

/// What happened in one frame: the state the frame's action led to, and the frame's events.
/// This is the record every driving metric is computed from.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FrameInfo {
    /// Arc length along the track (wrapped) and lateral offset (m, + left).
    pub s: f32,
    pub d: f32,
    pub x: f32,
    pub y: f32,
    pub yaw: f32,
    pub speed: f32,
    pub yaw_rate: f32,
    /// Lane index with hysteresis (0 = rightmost, -1 = ramp side or beyond).
    pub lane: f32,
    /// 1 when the car's centre is more than 1 m outside the nearest outer marker.
    pub offroad: f32,
    /// Collisions that began in this frame.
    pub collisions: f32,
    pub damage: f32,
    /// Bumper gap to the leader in the ego lane (m; negative when overlapping), 200 when there
    /// is none within sensor range.
    pub leader_gap: f32,
    /// Leader speed minus ego speed (m/s), 0 when there is no leader within range.
    pub leader_rel_speed: f32,
    /// Traffic cars the ego car passed in this frame.
    pub overtakes: f32,
    /// Ramp cars that merged into lane 0 ahead of the ego car, within [`MERGE_YIELD_RANGE`],
    /// while it was in lane 0 (the ego car let them in).
    pub merge_yields: f32,
    /// [`Section`] of the track (0 straight, 1 turn, 2 merge zone).
    pub section: f32,
    /// Distance travelled along the track since the episode start (m).
    pub distance: f32,
}

pub const N_INFO: usize = 17;

impl FrameInfo {
    pub const NAMES: [&'static str; N_INFO] = [
        "s",
        "d",
        "x",
        "y",
        "yaw",
        "speed",
        "yaw_rate",
        "lane",
        "offroad",
        "collisions",
        "damage",
        "leader_gap",
        "leader_rel_speed",
        "overtakes",
        "merge_yields",
        "section",
        "distance",
    ];

    pub fn to_array(&self) -> [f32; N_INFO] {
        [
            self.s,
            self.d,
            self.x,
            self.y,
            self.yaw,
            self.speed,
            self.yaw_rate,
            self.lane,
            self.offroad,
            self.collisions,
            self.damage,
            self.leader_gap,
            self.leader_rel_speed,
            self.overtakes,
            self.merge_yields,
            self.section,
            self.distance,
        ]
    }

    pub fn from_array(a: &[f32; N_INFO]) -> FrameInfo {
        FrameInfo {
            s: a[0],
            d: a[1],
            x: a[2],
            y: a[3],
            yaw: a[4],
            speed: a[5],
            yaw_rate: a[6],
            lane: a[7],
            offroad: a[8],
            collisions: a[9],
            damage: a[10],
            leader_gap: a[11],
            leader_rel_speed: a[12],
            overtakes: a[13],
            merge_yields: a[14],
            section: a[15],
            distance: a[16],
        }
    }
}

/// How far off the road (beyond the outer marker) the car may go before the episode ends.
const LOST_DISTANCE: f64 = 40.0;
/// Damage per m/s of impact speed, and per metre driven on grass.
const IMPACT_DAMAGE: f64 = 50.0;
const SCRAPE_DAMAGE: f64 = 1.0;
/// How far ahead of the ego car a merging ramp car counts as let in (m).
pub const MERGE_YIELD_RANGE: f64 = 100.0;

/// One simulated world with an ego car.
#[derive(Clone, Debug)]
pub struct Env {
    pub(crate) cfg: SimConfig,
    pub(crate) tracks: Arc<Tracks>,
    /// The track of the current episode (one of `tracks`).
    pub(crate) track: Arc<Track>,
    pub(crate) car_params: CarParams,
    pub(crate) car: CarState,
    pub(crate) traffic: Traffic,
    pub(crate) proj: Projection,
    pub(crate) lane: i32,
    pub(crate) frame: usize,
    pub(crate) damage: f64,
    pub(crate) prev_actions: [[f32; 3]; 2],
    pub(crate) contacts: Vec<bool>,
    pub(crate) ahead: Vec<bool>,
    pub(crate) distance: f64,
    pub(crate) info: FrameInfo,
    pub(crate) done: bool,
    pub(crate) near_segments: Vec<usize>,
    pub(crate) seed: u64,
}

impl Env {
    /// A world for `cfg`, reset with `seed`.
    pub fn new(cfg: SimConfig, seed: u64) -> Result<Env, SimError> {
        let tracks = Arc::new(cfg.build_tracks()?);
        Env::with_tracks(cfg, tracks, seed)
    }

    /// Like [`Env::new`] but sharing already built tracks (`cfg.build_tracks()`).
    pub fn with_tracks(cfg: SimConfig, tracks: Arc<Tracks>, seed: u64) -> Result<Env, SimError> {
        cfg.validate()?;
        if tracks.len() != 1 + cfg.layouts.len() {
            return Err(SimError::BadConfig(format!(
                "{} tracks given for a config of {} layouts",
                tracks.len(),
                1 + cfg.layouts.len()
            )));
        }
        let track = Arc::clone(tracks.for_episode(seed));
        // Sized for the longest track so that no episode's step allocates.
        let segments = tracks.iter().map(|t| t.segments.len()).max().unwrap_or(0);
        let placeholder = Traffic::spawn(
            &track,
            TrafficSpec {
                cars: 0,
                ramp_cars: 0,
                speed_limit: cfg.speed_limit,
                speed_range: (0.6, 0.9),
            },
            &mut Rng::new(0),
            0.0,
        );
        let mut env = Env {
            proj: track.project(0.0, 0.0, 0),
            near_segments: Vec::with_capacity(segments),
            cfg,
            tracks,
            track,
            car_params: CarParams::default(),
            car: CarState::default(),
            traffic: placeholder,
            lane: 0,
            frame: 0,
            damage: 0.0,
            prev_actions: [[0.0; 3]; 2],
            contacts: Vec::new(),
            ahead: Vec::new(),
            distance: 0.0,
            info: FrameInfo::default(),
            done: false,
            seed,
        };
        env.reset(seed);
        Ok(env)
    }

    /// Starts a new episode. The ego car starts 40–80 m before the merge zone, so every
    /// episode drives through the merge and the turn after it.
    pub fn reset(&mut self, seed: u64) {
        let mut rng = Rng::new(seed);
        self.track = Arc::clone(self.tracks.for_episode(seed));
        let track = Arc::clone(&self.track);
        let s0 = match self.cfg.start {
            StartPosition::BeforeMerge => track.wrap(track.merge.start - rng.range(40.0, 80.0)),
            StartPosition::Anywhere => track.wrap(rng.range(0.0, track.length)),
            StartPosition::NearMerge => track.wrap(
                track.merge.start - rng.range(40.0, 80.0)
                    + rng.range(-NEAR_MERGE_BEFORE, NEAR_MERGE_AFTER),
            ),
        };
        let lane = rng.below_mul_shift(track.lanes) as i32;
        let d0 = track.lane_centre(lane);
        let (x, y, h) = track.pose(s0, d0, 0);
        // A start inside a corner rolls at no more than 4 m/s² of lateral acceleration, so
        // that no episode begins in a slide (before the merge every layout is straight).
        let vx = match self.cfg.start {
            StartPosition::BeforeMerge => 20.0,
            StartPosition::Anywhere | StartPosition::NearMerge => {
                let k = track.curvature_at(s0, track.segment_at(s0, 0)).abs();
                if k > 0.0 {
                    (4.0 / k).sqrt().min(20.0)
                } else {
                    20.0
                }
            }
        };
        self.car = CarState {
            x,
            y,
            yaw: h,
            vx,
            ..Default::default()
        };
        self.proj = track.project(x, y, track.segment_at(s0, 0));
        let spec = TrafficSpec {
            cars: self.cfg.traffic_cars,
            ramp_cars: self.cfg.ramp_cars,
            speed_limit: self.cfg.speed_limit,
            speed_range: (self.cfg.traffic_speed_min, self.cfg.traffic_speed_max),
        };
        let mut traffic_rng = rng.fork_stream(1);
        self.traffic = Traffic::spawn(&track, spec, &mut traffic_rng, s0);
        let n = self.traffic.cars.len();
        self.contacts.clear();
        self.contacts.resize(n, false);
        self.ahead.clear();
        self.ahead
            .extend(self.traffic.cars.iter().map(|c| track.delta(s0, c.s) > 0.0));
        self.lane = lane;
        self.frame = 0;
        self.damage = 0.0;
        self.prev_actions = [[0.0; 3]; 2];
        self.distance = 0.0;
        self.done = false;
        self.seed = seed;
        self.traffic.update_poses(&track, s0, 210.0);
        self.info = self.frame_info(0.0, 0.0, 0.0);
    }

    pub fn config(&self) -> &SimConfig {
        &self.cfg
    }
    /// The track of the current episode.
    pub fn track(&self) -> &Arc<Track> {
        &self.track
    }
    pub fn car(&self) -> &CarState {
        &self.car
    }
    pub fn car_params(&self) -> &CarParams {
        &self.car_params
    }
    pub fn traffic(&self) -> &Traffic {
        &self.traffic
    }
    /// The ego car's projection onto the track.
    pub fn projection(&self) -> Projection {
        self.proj
    }
    /// The ego lane (with hysteresis).
    pub fn lane(&self) -> i32 {
        self.lane
    }
    pub fn frame(&self) -> usize {
        self.frame
    }
    pub fn seed(&self) -> u64 {
        self.seed
    }
    pub fn done(&self) -> bool {
        self.done
    }
    /// The record of the last frame (or of the start state after a reset).
    pub fn info(&self) -> &FrameInfo {
        &self.info
    }

    /// Lanes the ego car's body overlaps, as an occupant of the traffic's neighbour queries.
    pub(crate) fn ego_occupant(&self) -> Occupant {
        let t = &self.track;
        let half_w = self.car_params.width / 2.0;
        let lo = t.lane_of(self.proj.d - half_w);
        let hi = t.lane_of(self.proj.d + half_w);
        Occupant {
            s: self.proj.s,
            v: self.car.vx,
            lane_lo: lo,
            lane_hi: hi,
            half_len: self.car_params.length / 2.0,
            idm: EGO_ASSUMED_IDM,
        }
    }

    /// Applies one action for one frame.
    pub fn step(&mut self, action: Action) -> Result<&FrameInfo, SimError> {
        if self.done {
            return Err(SimError::EpisodeOver { frame: self.frame });
        }
        let action = Action::new(action.steer, action.accel, action.brake)?;
        let track = Arc::clone(&self.track);
        let (right, left) = track.edges_at(self.proj.s, self.proj.segment);
        let outside = (self.proj.d - left).max(right - self.proj.d);
        let surface = if outside > track.shoulder {
            Surface::GRASS
        } else {
            Surface::ROAD
        };
        car::step(
            &self.car_params,
            &mut self.car,
            action.steer as f64,
            action.accel as f64,
            action.brake as f64,
            surface,
            FRAME_DT,
        );
        let s_before = self.proj.s;
        self.proj = track.project(self.car.x, self.car.y, self.proj.segment);
        self.traffic
            .step(&track, self.frame, FRAME_DT, self.ego_occupant());
        self.traffic.update_poses(&track, self.proj.s, 210.0);
        let (collisions, impact) = self.resolve_collisions();
        if collisions > 0 || impact > 0.0 {
            self.proj = track.project(self.car.x, self.car.y, self.proj.segment);
        }
        self.damage += IMPACT_DAMAGE * impact;
        if surface == Surface::GRASS {
            self.damage += SCRAPE_DAMAGE * self.car.speed() * FRAME_DT;
        }
        self.distance += track.delta(s_before, self.proj.s);

        // Lane with hysteresis, so a car riding a lane line does not count as changing lanes.
        let w = track.lane_width;
        let centre = track.lane_centre(self.lane);
        if (self.proj.d - centre).abs() > w / 2.0 + 0.3 {
            self.lane = track.lane_of(self.proj.d);
        }

        let mut overtakes = 0.0;
        for (i, c) in self.traffic.cars.iter().enumerate() {
            let ds = track.delta(self.proj.s, c.s);
            let ahead = ds > 0.0;
            if self.ahead[i] && !ahead && ds > -30.0 && c.lane != RAMP_LANE {
                overtakes += 1.0;
            }
            self.ahead[i] = ahead;
        }
        let mut merge_yields = 0.0;
        if self.lane == 0 {
            for &i in &self.traffic.merges {
                let ds = track.delta(self.proj.s, self.traffic.cars[i].s);
                if ds > 0.0 && ds <= MERGE_YIELD_RANGE {
                    merge_yields += 1.0;
                }
            }
        }
        self.prev_actions[1] = self.prev_actions[0];
        self.prev_actions[0] = action.to_array();
        self.frame += 1;
        self.info = self.frame_info(collisions as f64, overtakes, merge_yields);
        if self.frame >= self.cfg.episode_frames || outside > LOST_DISTANCE {
            self.done = true;
        }
        Ok(&self.info)
    }

    fn frame_info(&self, collisions: f64, overtakes: f64, merge_yields: f64) -> FrameInfo {
        let t = &self.track;
        let (right, left) = t.edges_at(self.proj.s, self.proj.segment);
        let offroad = self.proj.d > left + 1.0 || self.proj.d < right - 1.0;
        let nb =
            self.traffic
                .neighbours_of(t, self.proj.s, self.car_params.length / 2.0, self.lane);
        let range = crate::track::SENSOR_RANGE;
        let (gap, rel) = match nb.leader {
            Some((j, gap)) if gap < range => (gap, self.traffic.cars[j].v - self.car.vx),
            _ => (range, 0.0),
        };
        FrameInfo {
            s: self.proj.s as f32,
            d: self.proj.d as f32,
            x: self.car.x as f32,
            y: self.car.y as f32,
            yaw: crate::track::wrap_angle(self.car.yaw) as f32,
            speed: self.car.speed() as f32,
            yaw_rate: self.car.yaw_rate as f32,
            lane: self.lane as f32,
            offroad: if offroad { 1.0 } else { 0.0 },
            collisions: collisions as f32,
            damage: self.damage as f32,
            leader_gap: gap as f32,
            leader_rel_speed: rel as f32,
            overtakes: overtakes as f32,
            merge_yields: merge_yields as f32,
            section: t.section_at(self.proj.s, self.proj.segment) as u8 as f32,
            distance: self.distance as f32,
        }
    }

    /// Separates the ego car from every traffic car it overlaps, exchanging momentum along the
    /// contact normal. Returns the collisions that began this frame and the summed impact speed.
    fn resolve_collisions(&mut self) -> (usize, f64) {
        let p = self.car_params;
        let mut began = 0;
        let mut impact = 0.0;
        for i in 0..self.traffic.cars.len() {
            let c = &self.traffic.cars[i];
            let near = c.pose_valid
                && self.track.delta(self.proj.s, c.s).abs() < 8.0
                && (c.d - self.proj.d).abs() < 4.0;
            let (ex, ey) = self.car.world_velocity();
            let (hs, hc) = c.heading.sin_cos();
            let (cx, cy) = (c.v * hc, c.v * hs);
            let hit = if near {
                box_overlap(
                    (
                        self.car.x,
                        self.car.y,
                        self.car.yaw,
                        p.length / 2.0,
                        p.width / 2.0,
                    ),
                    (c.x, c.y, c.heading, c.length / 2.0, c.width / 2.0),
                    (ex - cx, ey - cy),
                )
            } else {
                None
            };
            let Some((nx, ny, depth)) = hit else {
                self.contacts[i] = false;
                continue;
            };
            if !self.contacts[i] {
                began += 1;
            }
            self.contacts[i] = true;
            let vn = (ex - cx) * nx + (ey - cy) * ny;
            if vn < 0.0 {
                let restitution = 0.2;
                let j = -(1.0 + restitution) * vn / 2.0;
                self.car.set_world_velocity(ex + j * nx, ey + j * ny);
                let (cvx, cvy) = (cx - j * nx, cy - j * ny);
                self.traffic.cars[i].v = (cvx * hc + cvy * hs).max(0.0);
                impact += -vn;
            }
            self.car.x += nx * (depth + 0.01);
            self.car.y += ny * (depth + 0.01);
        }
        (began, impact)
    }
}

/// Separating-axis test of two oriented boxes `(x, y, heading, half_length, half_width)`.
/// Returns the unit normal pointing from `b` to `a` and the penetration depth on overlap.
/// The contact axis is the one along which the boxes came together most recently given their
/// relative velocity `rel` (a fast car can cross most of a box in one frame, so the axis of
/// least overlap would be the side); with `rel = 0` it is the axis of least overlap.
pub fn box_overlap(
    a: (f64, f64, f64, f64, f64),
    b: (f64, f64, f64, f64, f64),
    rel: (f64, f64),
) -> Option<(f64, f64, f64)> {
    let (sa, ca) = a.2.sin_cos();
    let (sb, cb) = b.2.sin_cos();
    let axes = [(ca, sa), (-sa, ca), (cb, sb), (-sb, cb)];
    let (dx, dy) = (a.0 - b.0, a.1 - b.1);
    let mut best = (0.0, 0.0, f64::INFINITY);
    let mut best_time = f64::INFINITY;
    for (ux, uy) in axes {
        let ra = a.3 * (ca * ux + sa * uy).abs() + a.4 * (-sa * ux + ca * uy).abs();
        let rb = b.3 * (cb * ux + sb * uy).abs() + b.4 * (-sb * ux + cb * uy).abs();
        let dist = dx * ux + dy * uy;
        let overlap = ra + rb - dist.abs();
        if overlap <= 0.0 {
            return None;
        }
        let closing = (rel.0 * ux + rel.1 * uy).abs().max(1e-3);
        let time = overlap / closing;
        if time < best_time {
            best_time = time;
            let sign = if dist >= 0.0 { 1.0 } else { -1.0 };
            best = (ux * sign, uy * sign, overlap);
        }
    }
    Some(best)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn actions_are_validated_at_the_boundary() {
        assert!(Action::new(0.0, 0.5, 0.0).is_ok());
        let e = Action::new(f32::NAN, 0.0, 0.0).expect_err("nan");
        assert!(
            e.to_string().contains("steer") && e.to_string().contains("NaN"),
            "{e}"
        );
        let e = Action::new(0.0, 1.5, 0.0).expect_err("range");
        assert!(
            e.to_string().contains("accel") && e.to_string().contains("1.5"),
            "{e}"
        );
        let e = Action::new(0.0, 0.0, -0.1).expect_err("range");
        assert!(e.to_string().contains("brake"), "{e}");
        let e = Action::from_slice(&[0.0, 0.0]).expect_err("length");
        assert!(e.to_string().contains("2 components"), "{e}");
        let c = Action::clamped(&[3.0, -1.0, 0.5]).expect("finite");
        assert_eq!(c.to_array(), [1.0, 0.0, 0.5]);
        assert!(Action::clamped(&[0.0, f32::INFINITY, 0.0]).is_err());
    }

    #[test]
    fn stepping_past_the_end_is_an_error() {
        let cfg = SimConfig {
            episode_frames: 3,
            ..SimConfig::default()
        };
        let mut env = Env::new(cfg, 1).expect("env");
        let a = Action::new(0.0, 0.3, 0.0).expect("action");
        for _ in 0..3 {
            env.step(a).expect("step");
        }
        assert!(env.done());
        let e = env.step(a).expect_err("over");
        assert!(e.to_string().contains("reset"), "{e}");
    }

    #[test]
    fn the_whole_loop_experts_are_the_default_and_are_not_written() {
        let mut old = serde_json::to_value(SimConfig::default()).expect("json");
        old.as_object_mut().expect("object").remove("expert_sight");
        let old: SimConfig = serde_json::from_value(old).expect("old config");
        assert_eq!(old, SimConfig::default());
        assert_eq!(old.expert_sight, WHOLE_LOOP_SIGHT);
        let written = serde_json::to_string(&SimConfig::default()).expect("json");
        assert!(!written.contains("expert_sight"), "{written}");
        let read: SimConfig = serde_json::from_str(&written).expect("read");
        assert_eq!(read, SimConfig::default());
        let sighted = SimConfig {
            expert_sight: 150.0,
            ..SimConfig::default()
        };
        let written = serde_json::to_string(&sighted).expect("json");
        let read: SimConfig = serde_json::from_str(&written).expect("read");
        assert_eq!(read.expert_sight, 150.0);
    }

    #[test]
    fn bad_configs_name_the_field() {
        for (cfg, what) in [
            (
                SimConfig {
                    lanes: 0,
                    ..SimConfig::default()
                },
                "lanes",
            ),
            (
                SimConfig {
                    ramp_cars: 30,
                    ..SimConfig::default()
                },
                "ramp_cars",
            ),
            (
                SimConfig {
                    speed_limit: f64::NAN,
                    ..SimConfig::default()
                },
                "speed_limit",
            ),
            (
                SimConfig {
                    episode_frames: 0,
                    ..SimConfig::default()
                },
                "episode_frames",
            ),
            (
                SimConfig {
                    expert_sight: 5.0,
                    ..SimConfig::default()
                },
                "expert_sight must be a distance of at least 20 m (got 5)",
            ),
            (
                SimConfig {
                    expert_sight: f64::INFINITY,
                    ..SimConfig::default()
                },
                "expert_sight",
            ),
            (
                SimConfig {
                    layout: "nowhere".into(),
                    ..SimConfig::default()
                },
                "nowhere",
            ),
            (
                SimConfig {
                    layouts: vec!["oval".into(), "generated:x".into()],
                    ..SimConfig::default()
                },
                "layouts: unknown track layout \"generated:x\"",
            ),
            (
                SimConfig {
                    layouts: vec!["oval".into(); MAX_MIXED_LAYOUTS + 1],
                    ..SimConfig::default()
                },
                "layouts must list at most",
            ),
        ] {
            let e = Env::new(cfg, 0).expect_err(what);
            assert!(e.to_string().contains(what), "{e} should mention {what}");
        }
    }

    #[test]
    fn same_seed_same_episode_different_seed_different_episode() {
        let run = |seed| {
            let mut env = Env::new(SimConfig::default(), seed).expect("env");
            let mut out = Vec::new();
            for t in 0..200 {
                let steer = 0.02 * ((t as f32) * 0.05).sin();
                let info = env
                    .step(Action::new(steer, 0.25, 0.0).expect("a"))
                    .expect("step");
                out.push(info.to_array());
            }
            out
        };
        let a = run(5);
        assert_eq!(a, run(5));
        assert_ne!(a, run(6));
    }

    /// A training mix: each episode drives the track its seed picks, the same one on every
    /// reset with that seed and whichever world it is reset in; over seeds every layout is
    /// driven; the first steps of an episode equal those of a single-layout world of the
    /// picked track; the world's tracks must be the config's.
    /// Before the merge (the protocol) every episode starts in the same 40 m stretch; near
    /// the merge, from 250 m before it to 400 m after it; anywhere, the starts cover the
    /// whole loop; either way a seed gives one start.
    #[test]
    fn episodes_start_where_the_config_says() {
        let starts = |start| {
            let cfg = SimConfig {
                start,
                ..SimConfig::default()
            };
            let mut env = Env::new(cfg, 0).expect("env");
            let length = env.track().length;
            let merge = env.track().merge.start;
            let s: Vec<f64> = (0..64u64)
                .map(|seed| {
                    env.reset(seed);
                    env.projection().s
                })
                .collect();
            env.reset(5);
            assert_eq!(env.projection().s, s[5], "same seed, same start");
            (s, length, merge)
        };
        let (s, length, merge) = starts(StartPosition::BeforeMerge);
        for &s in &s {
            let before = (merge - s).rem_euclid(length);
            assert!(
                (39.9..=80.1).contains(&before),
                "{before} m before the merge"
            );
        }
        let (s, length, _) = starts(StartPosition::Anywhere);
        let mut quarters = [0usize; 4];
        for &s in &s {
            quarters[((s / length * 4.0) as usize).min(3)] += 1;
        }
        assert!(quarters.iter().all(|&n| n >= 8), "{quarters:?}");
        let (s, length, merge) = starts(StartPosition::NearMerge);
        let (lo, hi) = (40.0 - NEAR_MERGE_AFTER, 80.0 + NEAR_MERGE_BEFORE);
        let before: Vec<f64> = s
            .iter()
            .map(|&s| {
                let b = (merge - s).rem_euclid(length);
                if b > length / 2.0 { b - length } else { b }
            })
            .collect();
        for &b in &before {
            assert!((lo - 0.1..=hi + 0.1).contains(&b), "{b} m before the merge");
        }
        // both sides of the protocol's stretch, and well beyond it on each
        assert!(before.iter().any(|&b| b < -200.0), "{before:?}");
        assert!(before.iter().any(|&b| b > 200.0), "{before:?}");
        let e = "nowhere".parse::<StartPosition>().expect_err("unknown");
        assert!(e.contains("nowhere") && e.contains("anywhere"), "{e}");
        assert!(e.contains("near-merge"), "{e}");
        let cfg: SimConfig = serde_json::from_str(r#"{"start": "anywhere"}"#).expect("json");
        assert_eq!(cfg.start, StartPosition::Anywhere);
    }

    #[test]
    fn a_layout_mix_drives_the_track_each_seed_picks() {
        let mix = SimConfig {
            layouts: vec!["oval".into(), "technical".into(), "generated:3".into()],
            ..SimConfig::default()
        };
        let tracks = Arc::new(mix.build_tracks().expect("tracks"));
        assert_eq!(tracks.len(), 4);
        let mut env = Env::with_tracks(mix.clone(), Arc::clone(&tracks), 0).expect("env");
        let mut seen = std::collections::BTreeMap::new();
        for seed in 0..64u64 {
            env.reset(seed);
            let name = env.track().name.clone();
            assert_eq!(name, tracks.for_episode(seed).name);
            *seen.entry(name).or_insert(0) += 1;
        }
        let names: Vec<&str> = mix.all_layouts().collect();
        assert_eq!(seen.len(), 4, "{seen:?}");
        assert!(seen.keys().all(|k| names.contains(&k.as_str())));
        assert!(seen.values().all(|&n| n >= 8), "{seen:?}");
        let drive = |env: &mut Env| {
            (0..50)
                .map(|_| {
                    env.step(Action::new(0.01, 0.3, 0.0).expect("a"))
                        .expect("step")
                        .to_array()
                })
                .collect::<Vec<_>>()
        };
        for seed in [1u64, 2, 7] {
            let name = tracks.for_episode(seed).name.clone();
            let mut mixed = Env::with_tracks(mix.clone(), Arc::clone(&tracks), seed).expect("m");
            let mut alone = SimConfig::default();
            alone.set_layout(&name);
            let mut single = Env::new(alone, seed).expect("single");
            assert_eq!(
                drive(&mut mixed),
                drive(&mut single),
                "seed {seed} on {name}"
            );
        }
        let one = Arc::new(SimConfig::default().build_tracks().expect("one"));
        assert!(Env::with_tracks(mix, one, 0).is_err());
    }

    #[test]
    fn box_overlap_closed_form() {
        // Two axis-aligned 4.6 x 1.9 boxes 4.0 m apart lengthwise overlap by 0.6 m.
        let (nx, ny, depth) = box_overlap(
            (4.0, 0.0, 0.0, 2.3, 0.95),
            (0.0, 0.0, 0.0, 2.3, 0.95),
            (0.0, 0.0),
        )
        .expect("overlap");
        assert!((depth - 0.6).abs() < 1e-12 && (nx - 1.0).abs() < 1e-12 && ny.abs() < 1e-12);
        assert!(
            box_overlap(
                (4.7, 0.0, 0.0, 2.3, 0.95),
                (0.0, 0.0, 0.0, 2.3, 0.95),
                (0.0, 0.0)
            )
            .is_none()
        );
        // Rotated by 90°, the second box's half length lies across: separated at 3.3 m.
        assert!(
            box_overlap(
                (3.3, 0.0, 0.0, 2.3, 0.95),
                (0.0, 0.0, std::f64::consts::FRAC_PI_2, 2.3, 0.95),
                (0.0, 0.0)
            )
            .is_none()
        );
        assert!(
            box_overlap(
                (3.1, 0.0, 0.0, 2.3, 0.95),
                (0.0, 0.0, std::f64::consts::FRAC_PI_2, 2.3, 0.95),
                (0.0, 0.0)
            )
            .is_some()
        );
        // A deep overlap entered at speed along x resolves along x, not along the shallower y.
        let (nx, _, _) = box_overlap(
            (2.8, 0.3, 0.0, 2.3, 0.95),
            (0.0, 0.0, 0.0, 2.3, 0.95),
            (-20.0, 0.0),
        )
        .expect("hit");
        assert!((nx - 1.0).abs() < 1e-12, "normal x {nx}");
    }

    #[test]
    fn driving_into_a_stopped_car_is_a_collision_with_damage() {
        let mut env = Env::new(
            SimConfig {
                traffic_cars: 1,
                ramp_cars: 0,
                ..SimConfig::default()
            },
            3,
        )
        .expect("env");
        // Put the only traffic car, stopped, 30 m ahead in the ego lane.
        let s = env.track.wrap(env.proj.s + 30.0);
        let lane = env.lane;
        {
            let c = &mut env.traffic.cars[0];
            c.s = s;
            c.lane = lane;
            c.from_lane = lane;
            c.d = env.track.lane_centre(lane);
            c.v = 0.0;
            c.idm.desired_speed = 0.1;
        }
        let mut collisions = 0.0;
        for _ in 0..40 {
            let info = *env
                .step(Action::new(0.0, 0.5, 0.0).expect("a"))
                .expect("step");
            collisions += info.collisions;
        }
        assert!(collisions >= 1.0, "no collision recorded");
        assert!(env.info().damage > 0.0);
        // The impact took the ego car's speed: it ends behind the stopped car, not past it.
        let ds = env.track.delta(env.proj.s, env.traffic.cars[0].s);
        assert!(ds > 0.0, "ego passed through the car: {ds}");
    }
}
