//! The error of a training run, shared by every stage (setup, camera pre-training, BC, the
//! loop, checkpoints, evaluation).

use magail_actor::RolloutError;
use magail_sim::demo::DemoError;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum TrainError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Demo(#[from] DemoError),
    #[error(transparent)]
    Sim(#[from] magail_sim::SimError),
    #[error(transparent)]
    Rollout(#[from] RolloutError),
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("fitting {what} failed: {why}")]
    Fit { what: &'static str, why: String },
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error(
        "training was stopped after {iterations} iterations; `--resume` continues from the checkpoint"
    )]
    Interrupted { iterations: usize },
    #[error("demo file {path} was recorded with another simulator config than this run's")]
    DemoMismatch { path: String },
}
