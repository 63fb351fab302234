//! The learner's f32 kernels: packing-free matrix products ([`gemm32`], AVX-512 where the CPU
//! has it, matrixmultiply elsewhere) and the MLP policy's and value net's f32 passes built on
//! them ([`mlp32`]: value loss and gradient, surrogate gradient, Fisher-vector products,
//! line-search evaluations).
//!
//! Invariants: no algorithm lives here (no GAE, CG, line search or rewards: those are the
//! learner's, and call these engines through its backend traits); every reduction that decides
//! a TRPO step is accumulated in f64; blocks are summed in a fixed order, so a given thread
//! count always gives the same bits.

pub mod gemm32;
pub mod mlp32;
