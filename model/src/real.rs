//! The scalar type every layer is generic over.
//!
//! Choice (documented in ARCHITECTURE.md): all layers, memories and policies are generic over
//! `T: Real` (f32 or f64). Gradient and Fisher tests instantiate f64 (central differences need
//! the precision); actors act in f64 by default, so a launch is `magail train`'s run, and in f32
//! on request (`magail actor --precision f32`: twice the gemm rate, half the memory traffic),
//! as the acting benchmarks do. Snapshots record the dtype and convert on load.

use nalgebra::RealField;

/// f32 or f64. `c` converts a literal, `f` widens to f64 for reporting.
pub trait Real: RealField + Copy + Default + Send + Sync + std::fmt::Debug + 'static {
    /// Bytes per element.
    const BYTES: usize;
    /// Name of the dtype in snapshots ("F32" / "F64").
    const NAME: &'static str;
    /// Convert an f64 constant.
    fn c(x: f64) -> Self;
    /// Widen to f64.
    fn f(self) -> f64;
    /// Little-endian bytes of one value, appended to `out`.
    fn push_le(self, out: &mut Vec<u8>);
    /// `x ← exp(x)` over a slice. f64 uses the libm `exp` (gradient tests need a smooth
    /// exact exp); f32 uses a vectorisable Cephes-style polynomial (≈2 ulp) because the
    /// softmax over 25 000 global slots is otherwise a large share of an acting step.
    fn exp_inplace(xs: &mut [Self]) {
        for x in xs {
            *x = x.exp();
        }
    }
    /// `x ← tanh(x)` over a slice (the hidden activation of every MLP). f32 uses libm; f64
    /// uses [`fast_tanh`] (within a few ulp of libm, branch-free so the loop vectorises):
    /// libm's `tanh` + `expm1` were ~30 % of a learner iteration on the 64×64 MLP.
    fn tanh_inplace(xs: &mut [Self]) {
        for x in xs {
            *x = x.tanh();
        }
    }
}

impl Real for f32 {
    const BYTES: usize = 4;
    const NAME: &'static str = "F32";
    #[inline(always)]
    fn c(x: f64) -> Self {
        x as f32
    }
    #[inline(always)]
    fn f(self) -> f64 {
        self as f64
    }
    fn push_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
    fn exp_inplace(xs: &mut [Self]) {
        for x in xs {
            *x = fast_expf(*x);
        }
    }
}

/// exp for f32 without a libm call, so loops over it vectorise (Cephes `expf` polynomial,
/// range reduction by round-to-nearest via the 1.5·2²³ trick, which needs no SSE4.1 `floor`).
#[inline(always)]
pub fn fast_expf(x: f32) -> f32 {
    let x = x.clamp(-87.3, 88.7);
    let fx = x * std::f32::consts::LOG2_E;
    // t's low mantissa bits hold round(fx) as an integer: 2^n is built from them with plain
    // integer ops (an `as i32` cast is saturating and blocks vectorisation).
    let t = fx + 12_582_912.0;
    let n = t - 12_582_912.0;
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let z = r * r;
    let p = ((((1.987_569_2e-4 * r + 1.398_2e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * z + r + 1.0;
    y * f32::from_bits(t.to_bits().wrapping_sub(0x4B40_0000).wrapping_add(127) << 23)
}

impl Real for f64 {
    const BYTES: usize = 8;
    const NAME: &'static str = "F64";
    #[inline(always)]
    fn c(x: f64) -> Self {
        x
    }
    #[inline(always)]
    fn f(self) -> f64 {
        self
    }
    fn push_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
    fn tanh_inplace(xs: &mut [Self]) {
        for x in xs {
            *x = fast_tanh(*x);
        }
    }
}

/// tanh for f64 without a libm call: tanh|x| = −m / (2 + m) with m = expm1(−2|x|) ∈ (−1, 0].
/// expm1 by range reduction u = n·ln 2 + r, |r| ≤ ln 2 / 2 (Cody–Waite split of ln 2), and the
/// degree-13 Taylor polynomial of expm1(r) (truncation < 1e-17 relative), recombined as
/// 2ⁿ·expm1(r) + (2ⁿ − 1): exact for n = 0 (small |x|, no cancellation), and |m| > 0.29
/// otherwise. |x| is capped at 20 (tanh 20 rounds to 1); NaN stays NaN.
#[inline(always)]
pub fn fast_tanh(x: f64) -> f64 {
    const LN2_HI: f64 = 6.931_471_803_691_238e-1;
    const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;
    // 1.5·2⁵²: adding it rounds to an integer held in the low mantissa bits.
    const MAGIC: f64 = 6_755_399_441_055_744.0;
    let a = x.abs();
    let a = if a < 20.0 { a } else { 20.0 };
    let u = -2.0 * a;
    let t = u * std::f64::consts::LOG2_E + MAGIC;
    let n = t - MAGIC;
    let r = (u - n * LN2_HI) - n * LN2_LO;
    let mut p = 1.0 / 6_227_020_800.0; // 1/13!
    for d in [
        479_001_600.0, // 12!
        39_916_800.0,
        3_628_800.0,
        362_880.0,
        40_320.0,
        5_040.0,
        720.0,
        120.0,
        24.0,
        6.0,
        2.0,
        1.0,
    ] {
        p = p * r + 1.0 / d;
    }
    let p = p * r; // expm1(r)
    let k = t.to_bits().wrapping_sub(MAGIC.to_bits()); // n as a two's-complement integer
    let two_n = f64::from_bits(k.wrapping_add(1023) << 52);
    let m = two_n * p + (two_n - 1.0);
    let y = (-m / (2.0 + m)).copysign(x);
    if x.is_nan() { x } else { y }
}

/// Logistic sigmoid, written to stay finite for large |x|.
#[inline(always)]
pub fn sigmoid<T: Real>(x: T) -> T {
    if x >= T::c(0.0) {
        T::c(1.0) / (T::c(1.0) + (-x).exp())
    } else {
        let e = x.exp();
        e / (T::c(1.0) + e)
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn fast_expf_is_accurate() {
        let mut worst = 0.0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let e = (x as f64).exp();
            let rel = ((super::fast_expf(x) as f64) - e).abs() / e;
            worst = worst.max(rel);
            x += 0.013;
        }
        assert!(worst < 5e-7, "fast_expf max rel err {worst:e}");
    }

    #[test]
    fn fast_tanh_matches_libm_to_a_few_ulp() {
        let mut worst = 0.0f64;
        let mut x = -25.0f64;
        while x < 25.0 {
            for v in [x, x * 1e-3, x * 1e-9] {
                let e = v.tanh();
                let rel = if e == 0.0 {
                    super::fast_tanh(v).abs()
                } else {
                    (super::fast_tanh(v) - e).abs() / e.abs()
                };
                worst = worst.max(rel);
            }
            x += 0.000_731;
        }
        assert!(worst < 1e-15, "fast_tanh max rel err {worst:e}");
        assert_eq!(super::fast_tanh(0.0), 0.0);
        assert_eq!(super::fast_tanh(f64::INFINITY), 1.0);
        assert_eq!(super::fast_tanh(f64::NEG_INFINITY), -1.0);
        assert_eq!(super::fast_tanh(1e-300), 1e-300);
        assert!(super::fast_tanh(f64::NAN).is_nan());
    }
}
