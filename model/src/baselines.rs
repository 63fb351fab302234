//! The non-neural baselines and their registry. Each baseline is one file: its model, its fit,
//! its snapshot, its [`FrameBaseline`] impl and its [`BaselineSpec`]; this file lists them.
//! Adding one is its file, a line below and (to appear in the report) a row in the CLI's
//! method list.
//!
//! - [`static_gaussian`]: SG, one Gaussian over actions.
//! - [`mixture`]: MR, Gaussian-mixture regression of actions on features.

mod gauss;
pub mod mixture;
pub mod spec;
pub mod static_gaussian;

pub use mixture::{Component, EmConfig, KIND_MR, MixtureRegression};
pub use spec::{BaselineError, BaselineSpec, FitData, FrameBaseline};
pub use static_gaussian::{KIND_SG, StaticGaussian};

use crate::snapshot::{Snapshot, SnapshotError};

/// Every baseline, in the order of the paper's tables.
pub const BASELINES: &[&BaselineSpec] = &[&static_gaussian::SPEC, &mixture::SPEC];

/// The baseline called `name` (`--algo NAME`).
pub fn by_name(name: &str) -> Option<&'static BaselineSpec> {
    BASELINES.iter().copied().find(|b| b.name == name)
}

/// Loads the baseline a snapshot holds; `None` if its kind is no baseline's (a policy).
pub fn load(snap: &Snapshot) -> Option<Result<Box<dyn FrameBaseline>, SnapshotError>> {
    BASELINES
        .iter()
        .find(|b| b.snapshot_kind == snap.kind)
        .map(|b| (b.load)(snap))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_snapshot_kinds_are_unique_and_never_a_policys() {
        for (i, a) in BASELINES.iter().enumerate() {
            assert_ne!(a.snapshot_kind, crate::snapshot::KIND_POLICY, "{}", a.name);
            for b in &BASELINES[i + 1..] {
                assert_ne!(a.name, b.name);
                assert_ne!(a.snapshot_kind, b.snapshot_kind);
            }
            assert_eq!(by_name(a.name), Some(*a));
        }
        assert_eq!(by_name("bc"), None);
    }
}
