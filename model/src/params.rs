//! Named parameters and the flat parameter vector TRPO works on.

use crate::real::Real;
use nalgebra::DMatrix;
use thiserror::Error;

/// A trainable tensor and its accumulated gradient (same shape).
#[derive(Clone, Debug)]
pub struct Param<T: Real> {
    /// Current value.
    pub value: DMatrix<T>,
    /// Accumulated gradient; backward passes add into it, `zero_grad` clears it.
    pub grad: DMatrix<T>,
}

impl<T: Real> Param<T> {
    /// Wrap a value with a zero gradient.
    pub fn new(value: DMatrix<T>) -> Self {
        let grad = DMatrix::zeros(value.nrows(), value.ncols());
        Param { value, grad }
    }
    /// All zeros.
    pub fn zeros(r: usize, c: usize) -> Self {
        Param::new(DMatrix::zeros(r, c))
    }
}

/// Errors from flat-vector operations.
#[derive(Debug, Error, PartialEq)]
pub enum ParamError {
    /// The flat vector has the wrong length.
    #[error("flat parameter vector has length {got}, the model has {expected} parameters")]
    Length {
        /// Model size.
        expected: usize,
        /// Given length.
        got: usize,
    },
}

/// Anything with named parameters. Names are dotted paths (`enc.l0.w`); the visit order is
/// fixed and defines the layout of the flat vector.
pub trait Module<T: Real> {
    /// Visit every parameter in a fixed order.
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>));
    /// Visit every parameter mutably, in the same order.
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>));
}

/// Helpers every `Module` gets: flat get/set, flat gradient, names and shapes.
pub trait ModuleExt<T: Real>: Module<T> {
    /// Total number of scalars.
    fn num_params(&self) -> usize {
        let mut n = 0;
        self.visit(&mut |_, p| n += p.value.len());
        n
    }
    /// Names and `(rows, cols)` shapes in visit order.
    fn param_shapes(&self) -> Vec<(String, (usize, usize))> {
        let mut v = Vec::new();
        self.visit(&mut |n, p| v.push((n.to_string(), p.value.shape())));
        v
    }
    /// θ as one vector (each tensor column-major, tensors in visit order).
    fn flat_params(&self) -> Vec<T> {
        let mut v = Vec::with_capacity(self.num_params());
        self.visit(&mut |_, p| v.extend_from_slice(p.value.as_slice()));
        v
    }
    /// Set θ from a flat vector.
    fn set_flat_params(&mut self, theta: &[T]) -> Result<(), ParamError> {
        let expected = self.num_params();
        if theta.len() != expected {
            return Err(ParamError::Length {
                expected,
                got: theta.len(),
            });
        }
        let mut off = 0;
        self.visit_mut(&mut |_, p| {
            let n = p.value.len();
            p.value.as_mut_slice().copy_from_slice(&theta[off..off + n]);
            off += n;
        });
        Ok(())
    }
    /// The accumulated gradient as one vector.
    fn flat_grad(&self) -> Vec<T> {
        let mut v = Vec::with_capacity(self.num_params());
        self.visit(&mut |_, p| v.extend_from_slice(p.grad.as_slice()));
        v
    }
    /// Clear all gradients.
    fn zero_grad(&mut self) {
        self.visit_mut(&mut |_, p| p.grad.fill(T::c(0.0)));
    }
}

impl<T: Real, M: Module<T> + ?Sized> ModuleExt<T> for M {}

/// Visit a child module under a name prefix.
pub fn visit_child<T: Real, M: Module<T> + ?Sized>(
    m: &M,
    prefix: &str,
    f: &mut dyn FnMut(&str, &Param<T>),
) {
    m.visit(&mut |n, p| f(&format!("{prefix}.{n}"), p));
}

/// Mutable counterpart of [`visit_child`].
pub fn visit_child_mut<T: Real, M: Module<T> + ?Sized>(
    m: &mut M,
    prefix: &str,
    f: &mut dyn FnMut(&str, &mut Param<T>),
) {
    m.visit_mut(&mut |n, p| f(&format!("{prefix}.{n}"), p));
}

/// Splits a flat direction v (laid out like θ) into per-tensor tangents, module by module,
/// in visit order (for forward-mode passes).
#[derive(Debug)]
pub struct Tangents<'a, T: Real> {
    v: &'a [T],
    off: usize,
}

impl<'a, T: Real> Tangents<'a, T> {
    /// Start at the beginning of v.
    pub fn new(v: &'a [T]) -> Self {
        Tangents { v, off: 0 }
    }
    /// The next `r × c` tensor (zeros past the end of v).
    pub fn take(&mut self, r: usize, c: usize) -> DMatrix<T> {
        let n = r * c;
        let m = match self.v.get(self.off..self.off + n) {
            Some(s) => DMatrix::from_column_slice(r, c, s),
            None => DMatrix::zeros(r, c),
        };
        self.off += n;
        m
    }
    /// Tangents of every parameter of `m`, in its visit order.
    pub fn take_module<M: Module<T> + ?Sized>(&mut self, m: &M) -> Vec<DMatrix<T>> {
        let mut shapes = Vec::new();
        m.visit(&mut |_, p| shapes.push(p.value.shape()));
        shapes.into_iter().map(|(r, c)| self.take(r, c)).collect()
    }
}

/// Random matrix with N(0, std²) entries.
pub fn randn<T: Real>(r: usize, c: usize, std: f64, rng: &mut crate::rng::Rng) -> DMatrix<T> {
    DMatrix::from_fn(r, c, |_, _| T::c(rng.normal() * std))
}
