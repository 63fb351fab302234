//! A small 2-D convolution (im2col + gemm) for the camera encoder.
//!
//! A sample is one column holding a `[C, H, W]` image (index `c·H·W + y·W + x`); the output is
//! `[C_out, H_out, W_out]` in the same layout, so layers chain and a Linear can follow.

use crate::linalg::{Tr, gemm, matmul};
use crate::params::{Module, Param, randn};
use crate::real::Real;
use crate::rng::Rng;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// Geometry of a convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ConvShape {
    /// Input channels.
    pub c_in: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Output channels.
    pub c_out: usize,
    /// Square kernel size.
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Zero padding on every side.
    pub pad: usize,
}

impl ConvShape {
    /// Output height.
    pub fn h_out(&self) -> usize {
        (self.h + 2 * self.pad).saturating_sub(self.k) / self.stride.max(1) + 1
    }
    /// Output width.
    pub fn w_out(&self) -> usize {
        (self.w + 2 * self.pad).saturating_sub(self.k) / self.stride.max(1) + 1
    }
    /// Flattened input length.
    pub fn in_len(&self) -> usize {
        self.c_in * self.h * self.w
    }
    /// Flattened output length.
    pub fn out_len(&self) -> usize {
        self.c_out * self.h_out() * self.w_out()
    }
}

/// Convolution layer. Weight is stored `(C_in·k·k) × C_out` so that per sample
/// `out (P × C_out) = colᵀ (P × C_in·k·k) · W` lands directly in `[C_out, H_out, W_out]` order.
#[derive(Clone, Debug)]
pub struct Conv2d<T: Real> {
    /// Geometry.
    pub shape: ConvShape,
    /// Kernel, (C_in·k·k) × C_out.
    pub w: Param<T>,
    /// Bias, C_out × 1.
    pub b: Param<T>,
}

/// Forward cache: the unfolded input of every sample.
#[derive(Clone, Debug)]
pub struct ConvCache<T: Real> {
    cols: Vec<DMatrix<T>>,
}

impl<T: Real> Conv2d<T> {
    /// He-normal init (the encoder uses ReLU).
    pub fn new(shape: ConvShape, rng: &mut Rng) -> Self {
        let fan_in = shape.c_in * shape.k * shape.k;
        let std = (2.0 / fan_in.max(1) as f64).sqrt();
        Conv2d {
            shape,
            w: Param::new(randn(fan_in, shape.c_out, std, rng)),
            b: Param::zeros(shape.c_out, 1),
        }
    }

    fn im2col(&self, x: &[T], col: &mut DMatrix<T>) {
        let s = self.shape;
        let (ho, wo) = (s.h_out(), s.w_out());
        let p_n = ho * wo;
        for c in 0..s.c_in {
            for ky in 0..s.k {
                for kx in 0..s.k {
                    let r = (c * s.k + ky) * s.k + kx;
                    for oy in 0..ho {
                        let iy = (oy * s.stride + ky) as isize - s.pad as isize;
                        for ox in 0..wo {
                            let ix = (ox * s.stride + kx) as isize - s.pad as isize;
                            let v =
                                if iy >= 0 && ix >= 0 && (iy as usize) < s.h && (ix as usize) < s.w
                                {
                                    x[c * s.h * s.w + iy as usize * s.w + ix as usize]
                                } else {
                                    T::c(0.0)
                                };
                            col[(oy * wo + ox, r)] = v;
                        }
                    }
                }
            }
        }
        debug_assert_eq!(col.nrows(), p_n);
    }

    fn col2im_add(&self, dcol: &DMatrix<T>, dx: &mut [T]) {
        let s = self.shape;
        let (ho, wo) = (s.h_out(), s.w_out());
        for c in 0..s.c_in {
            for ky in 0..s.k {
                for kx in 0..s.k {
                    let r = (c * s.k + ky) * s.k + kx;
                    for oy in 0..ho {
                        let iy = (oy * s.stride + ky) as isize - s.pad as isize;
                        for ox in 0..wo {
                            let ix = (ox * s.stride + kx) as isize - s.pad as isize;
                            if iy >= 0 && ix >= 0 && (iy as usize) < s.h && (ix as usize) < s.w {
                                dx[c * s.h * s.w + iy as usize * s.w + ix as usize] +=
                                    dcol[(oy * wo + ox, r)];
                            }
                        }
                    }
                }
            }
        }
    }

    /// Forward over a batch (`in_len × B` → `out_len × B`).
    pub fn forward(&self, x: &DMatrix<T>) -> (DMatrix<T>, ConvCache<T>) {
        let s = self.shape;
        let p_n = s.h_out() * s.w_out();
        let mut y = DMatrix::zeros(s.out_len(), x.ncols());
        let mut cols = Vec::with_capacity(x.ncols());
        let mut o = DMatrix::zeros(p_n, s.c_out);
        for bi in 0..x.ncols() {
            let mut col = DMatrix::zeros(p_n, s.c_in * s.k * s.k);
            self.im2col(x.column(bi).as_slice(), &mut col);
            gemm(
                T::c(0.0),
                &mut o,
                T::c(1.0),
                &col,
                Tr::N,
                &self.w.value,
                Tr::N,
            );
            let yc = y.column_mut(bi);
            let ys = yc.data.into_slice_mut();
            for co in 0..s.c_out {
                let bias = self.b.value[(co, 0)];
                for p in 0..p_n {
                    ys[co * p_n + p] = o[(p, co)] + bias;
                }
            }
            cols.push(col);
        }
        (y, ConvCache { cols })
    }

    /// Backward; accumulates kernel/bias gradients, returns dx.
    pub fn backward(&mut self, cache: &ConvCache<T>, dy: &DMatrix<T>) -> DMatrix<T> {
        let s = self.shape;
        let p_n = s.h_out() * s.w_out();
        let mut dx = DMatrix::zeros(s.in_len(), dy.ncols());
        for bi in 0..dy.ncols() {
            let d = DMatrix::from_column_slice(p_n, s.c_out, dy.column(bi).as_slice());
            gemm(
                T::c(1.0),
                &mut self.w.grad,
                T::c(1.0),
                &cache.cols[bi],
                Tr::T,
                &d,
                Tr::N,
            );
            for co in 0..s.c_out {
                let mut acc = T::c(0.0);
                for p in 0..p_n {
                    acc += d[(p, co)];
                }
                self.b.grad[(co, 0)] += acc;
            }
            let dcol = matmul(&d, Tr::N, &self.w.value, Tr::T);
            let dxc = dx.column_mut(bi);
            self.col2im_add(&dcol, dxc.data.into_slice_mut());
        }
        dx
    }
}

impl<T: Real> Module<T> for Conv2d<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        f("w", &self.w);
        f("b", &self.b);
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        f("w", &mut self.w);
        f("b", &mut self.b);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::gradcheck::*;

    #[test]
    fn conv_matches_direct_convolution_and_gradients() {
        let mut rng = Rng::new(21);
        let shape = ConvShape {
            c_in: 2,
            h: 7,
            w: 6,
            c_out: 3,
            k: 3,
            stride: 2,
            pad: 1,
        };
        let mut conv = Conv2d::<f64>::new(shape, &mut rng);
        conv.b.value = DMatrix::from_fn(3, 1, |_, _| rng.normal());
        let x = DMatrix::from_fn(shape.in_len(), 2, |_, _| rng.normal());
        let (y, _) = conv.forward(&x);
        // direct definition
        let (ho, wo) = (shape.h_out(), shape.w_out());
        assert_eq!((ho, wo), (4, 3));
        for bi in 0..2 {
            for co in 0..3 {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let mut acc = conv.b.value[(co, 0)];
                        for c in 0..2 {
                            for ky in 0..3 {
                                for kx in 0..3 {
                                    let iy = (oy * 2 + ky) as isize - 1;
                                    let ix = (ox * 2 + kx) as isize - 1;
                                    if iy >= 0 && ix >= 0 && iy < 7 && ix < 6 {
                                        acc += conv.w.value[((c * 3 + ky) * 3 + kx, co)]
                                            * x[(c * 42 + iy as usize * 6 + ix as usize, bi)];
                                    }
                                }
                            }
                        }
                        let got = y[(co * ho * wo + oy * wo + ox, bi)];
                        assert!(
                            (got - acc).abs() < 1e-12,
                            "conv value mismatch {got} vs {acc}"
                        );
                    }
                }
            }
        }
        let r = DMatrix::from_fn(shape.out_len(), 2, |_, _| rng.normal());
        let err = check_params(
            &conv,
            |m| m.forward(&x).0.component_mul(&r).sum(),
            |m| {
                let (_, c) = m.forward(&x);
                m.backward(&c, &r);
            },
        );
        eprintln!("GRADCHECK conv2d params: {err:e}");
        assert!(err < 1e-6, "conv param grad rel err {err:e}");
        let mut m = conv.clone();
        let (_, c) = m.forward(&x);
        let dx = m.backward(&c, &r);
        let num = numeric(x.as_slice(), 1e-5, |v| {
            conv.forward(&DMatrix::from_column_slice(shape.in_len(), 2, v))
                .0
                .component_mul(&r)
                .sum()
        });
        let err = rel_err(dx.as_slice(), &num);
        eprintln!("GRADCHECK conv2d inputs: {err:e}");
        assert!(err < 1e-6, "conv input grad rel err {err:e}");
    }
}
