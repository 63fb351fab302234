//! Tensors with hand-written forward and backward passes over nalgebra (issue #3, in progress).
