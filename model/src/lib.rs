//! magail-model: tensors with hand-written forward and backward passes over nalgebra (issue #3).
//!
//! No deep-learning framework: every layer has an explicit forward pass, a backward pass over
//! cached activations, and a finite-difference gradient test (f64, central differences).
//!
//! - Layout: column-major `nalgebra::DMatrix`; a batch is one sample per column; a sequence
//!   batch ([`policy::SeqBatch`]) stores frame t of sequence b in column `t·B + b`.
//! - Products: [`linalg::gemm`] (nalgebra `gemm` → matrixmultiply), transposes as strided
//!   views; nalgebra's `tr_mul` / `gemm_tr` are never used.
//! - Precision: everything is generic over [`Real`] (f32 / f64). Gradient and Fisher tests use
//!   f64; acting and benchmarks use f32.
//! - Determinism: every initialisation takes an explicit seed ([`Rng`], xoshiro256**).
//! - θ is a flat, named parameter list ([`params::ModuleExt`]); for Gaussian policies the
//!   log-std is always the last `act_dim` entries.
//!
//! Modules: [`linalg`] gemm helpers · [`layers`] Linear/activations/MLP · [`lstm`] LSTM & GRU
//! cells · [`conv`] conv2d · [`attention`] softmax attention over slots · [`gaussian`]
//! log-likelihood/KL · [`memory`] the neural memory (local/global, truncated BPTT, global
//! build) · [`nets`] encoders, policies, critic, value, posterior · [`policy`] TRPO/BC maths
//! (surrogate, KL, Fisher-vector products) · [`act`] allocation-free lockstep acting ·
//! [`optim`] Adam/RMSprop/clipping · [`baselines`] Static Gaussian and Mixture Regression ·
//! [`normalizer`] · [`snapshot`] safetensors snapshots · [`config`] presets · [`bench`](mod@bench).

pub mod act;
pub mod attention;
pub mod baselines;
pub mod config;
pub mod conv;
pub mod gaussian;
pub mod layers;
pub mod linalg;
pub mod lstm;
pub mod memory;
pub mod nets;
pub mod normalizer;
pub mod optim;
pub mod params;
pub mod policy;
pub mod real;
pub mod snapshot;
mod spin_pair;
mod thin_gemm;
pub mod trunk;

/// The workspace's random generator (`magail-rng`), so `magail_model::rng::Rng` keeps its
/// path. The model draws with `normal`, `below` and `fork`.
pub use magail_rng as rng;

pub use config::{ModelConfig, ObsSpec, PolicyKind};
pub use nets::{Critic, Policy, Posterior, ValueNet};
pub use params::{Module, ModuleExt, Param};
pub use policy::{GaussianPolicy, SeqBatch};
pub use real::Real;
pub use rng::Rng;
pub use snapshot::{Snapshot, SnapshotError};
