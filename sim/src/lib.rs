//! `magail-sim`: a deterministic highway/track driving simulator.
//!
//! The pieces, from the ground up:
//! - [`track`]: closed circuits of straights and arcs, Frenet coordinates, ray casting;
//! - [`car`]: the ego car's bicycle model (kinematic at low speed, dynamic with saturating
//!   linear tyres at speed);
//! - [`driver`]: IDM and MOBIL, shared by the traffic and the scripted experts;
//! - [`traffic`]: the IDM + MOBIL traffic, including the cars joining from the merge ramp;
//! - [`env`]: the episode loop, collisions, off-road, damage and the per-frame record;
//! - [`obs`]: the TORCS-like "features" vector and the ego-centred camera raster;
//! - [`expert`]: the three scripted expert styles;
//! - [`demo`]: the versioned demonstration file format;
//! - [`metrics`]: per-frame driving quantities, emergent metrics and KL histograms;
//! - [`scenario`]: the named evaluation worlds and their overrides.
//!
//! Units are SI throughout (m, s, rad, m/s). One frame is 0.1 s; the car physics substeps.

pub mod car;
pub mod demo;
pub mod driver;
pub mod env;
pub mod error;
pub mod expert;
pub mod metrics;
pub mod obs;
pub mod scenario;
pub mod track;
pub mod traffic;

/// The workspace's random generator (`magail-rng`), so `magail_sim::rng::Rng` keeps its path.
/// The simulator draws with `normal_uncached`, `below_mul_shift` and `fork_stream`.
pub use magail_rng as rng;

pub use env::{Action, Env, FrameInfo, SimConfig, StartPosition, Tracks};
pub use error::SimError;
pub use expert::{Expert, Style};
pub use obs::{FEATURE_NAMES, N_FEATURES};
pub use track::Track;
