//! What a non-neural baseline is: a driver fitted to the demonstrations that acts frame by
//! frame from the current features, saved as a snapshot `magail eval` can load. The registry in
//! [`crate::baselines`] lists every one; training, evaluation, the actor's rollouts and the CLI
//! find them there by name or snapshot kind, so none of them names a baseline.

use crate::config::ModelConfig;
use crate::rng::Rng;
use crate::snapshot::{Snapshot, SnapshotError};
use nalgebra::DMatrix;
use thiserror::Error;

/// Baseline fitting errors.
#[derive(Debug, Error, PartialEq)]
pub enum BaselineError {
    /// Not enough samples for the requested model.
    #[error("need at least {need} samples, got {got}")]
    TooFewSamples {
        /// Minimum.
        need: usize,
        /// Given.
        got: usize,
    },
    /// A covariance stayed non-positive-definite even after regularisation.
    #[error("covariance of component {0} is not positive definite even after regularisation")]
    NotPositiveDefinite(usize),
    /// Inputs of mismatched sizes.
    #[error("features have {0} samples but actions have {1}")]
    Mismatch(usize, usize),
}

/// The demonstrations a baseline is fitted to: every expert frame, one per column.
#[derive(Clone, Copy, Debug)]
pub struct FitData<'a> {
    /// Features (observation width × frames).
    pub obs: &'a DMatrix<f64>,
    /// Actions (3 × frames).
    pub actions: &'a DMatrix<f64>,
    /// The run's seed (for fits with random initialisation).
    pub seed: u64,
}

/// A fitted baseline, ready to drive.
pub trait FrameBaseline: std::fmt::Debug + Send + Sync {
    /// The action for the current frame's features: the model's mean with `rng = None`, a
    /// sample otherwise (drawn from `rng` only, so a seeded rollout is reproducible).
    fn act(&self, features: &[f32], rng: Option<&mut Rng>) -> [f64; 3];

    /// The fitted parameters as a snapshot (its `kind` is the spec's
    /// [`BaselineSpec::snapshot_kind`]).
    fn to_snapshot(&self, config: &ModelConfig, version: u64) -> Snapshot;
}

/// One baseline of the registry: its name, how to fit it and how to load it back.
pub struct BaselineSpec {
    /// The algorithm's name on the command line and in configs (`magail train --algo NAME`).
    pub name: &'static str,
    /// `kind` of its snapshots.
    pub snapshot_kind: &'static str,
    /// What the progress display says while it fits.
    pub fitting: &'static str,
    /// Fits it to the demonstrations.
    pub fit: fn(FitData<'_>) -> Result<Box<dyn FrameBaseline>, BaselineError>,
    /// Loads it from a snapshot of its kind.
    pub load: fn(&Snapshot) -> Result<Box<dyn FrameBaseline>, SnapshotError>,
}

impl std::fmt::Debug for BaselineSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_tuple("BaselineSpec").field(&self.name).finish()
    }
}

// Specs are told apart by name (comparing function pointers is not meaningful).
impl PartialEq for BaselineSpec {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name
    }
}

impl Eq for BaselineSpec {}

impl std::hash::Hash for BaselineSpec {
    fn hash<H: std::hash::Hasher>(&self, h: &mut H) {
        self.name.hash(h);
    }
}
