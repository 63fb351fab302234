//! The simulator's error type.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum SimError {
    #[error("unknown track layout {name:?}; known layouts: {known}")]
    UnknownLayout { name: String, known: String },
    #[error("invalid track: {0}")]
    BadTrack(String),
    #[error("invalid simulator config: {0}")]
    BadConfig(String),
    #[error("action component {name} is {value}, which is not a finite number")]
    ActionNotFinite { name: &'static str, value: f32 },
    #[error("action component {name} is {value}, outside its range [{lo}, {hi}]")]
    ActionOutOfRange {
        name: &'static str,
        value: f32,
        lo: f32,
        hi: f32,
    },
    #[error("action has {got} components, expected 3 (steer, accel, brake)")]
    ActionLength { got: usize },
    #[error("the episode is over (frame {frame}); call reset before stepping again")]
    EpisodeOver { frame: usize },
    #[error("camera buffer has {got} values, expected {expected}")]
    CameraBuffer { got: usize, expected: usize },
}
