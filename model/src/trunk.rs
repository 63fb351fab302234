//! The frozen camera trunk of the `camera` observation (docs/design.md §4.2, issue #10).
//!
//! A stack of conv(k4, s2, p1) → ReLU layers over the `[C, H, W]` camera raster. It is
//! pre-trained once by behavioural cloning on the demos (learner `camera` module) and then
//! frozen: a policy carries it for acting, but it is not among the policy's trainable
//! parameters (`Module::visit` of the policy skips it), so BC, TRPO and the critic never move
//! it. The policy's own input is the trunk output followed by auxiliary inputs taken from the
//! features vector (speed x/y/z, damage, the previous two actions): `out_dim` values, which the
//! policy's trainable encoder projects to the embedding `s_t`.

use crate::conv::{Conv2d, ConvCache, ConvShape};
use crate::layers::Act;
use crate::params::{Module, Param, visit_child, visit_child_mut};
use crate::real::Real;
use crate::rng::Rng;
use nalgebra::DMatrix;
use serde::{Deserialize, Serialize};

/// Indices into the sim's 73-value features vector of the auxiliary inputs: speed x/y/z (21–23),
/// damage (66), previous action (67–69) and the one before (70–72).
pub const AUX_FEATURES: [usize; 10] = [21, 22, 23, 66, 67, 68, 69, 70, 71, 72];

/// Geometry of the trunk (stored in the model config, so snapshots rebuild it).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrunkSpec {
    /// Camera channels.
    pub channels: usize,
    /// Camera height.
    pub height: usize,
    /// Camera width.
    pub width: usize,
    /// Output channels of each conv(k4, s2, p1) layer.
    pub conv: Vec<usize>,
    /// Indices of the auxiliary inputs in the features vector, appended after the trunk output.
    pub aux: Vec<usize>,
}

impl TrunkSpec {
    /// The conv layers' shapes in order.
    pub fn shapes(&self) -> Vec<ConvShape> {
        let (mut c, mut h, mut w) = (self.channels, self.height, self.width);
        let mut v = Vec::with_capacity(self.conv.len());
        for &co in &self.conv {
            let s = ConvShape {
                c_in: c,
                h,
                w,
                c_out: co,
                k: 4,
                stride: 2,
                pad: 1,
            };
            (c, h, w) = (co, s.h_out(), s.w_out());
            v.push(s);
        }
        v
    }
    /// Flattened camera length (`C·H·W`).
    pub fn camera_len(&self) -> usize {
        self.channels * self.height * self.width
    }
    /// Width of the conv output.
    pub fn conv_len(&self) -> usize {
        self.shapes()
            .last()
            .map_or(self.camera_len(), |s| s.out_len())
    }
    /// Width of what the policy sees: conv output then the auxiliary inputs.
    pub fn out_dim(&self) -> usize {
        self.conv_len() + self.aux.len()
    }
    /// Trunk parameters (frozen; not part of the policy's parameter count).
    pub fn num_params(&self) -> usize {
        self.shapes()
            .iter()
            .map(|s| s.c_in * s.k * s.k * s.c_out + s.c_out)
            .sum()
    }
    /// Checks the geometry (every layer keeps at least a 1×1 output and the camera is at least
    /// 4×4); returns a person-readable reason on failure.
    pub fn validate(&self) -> Result<(), String> {
        if self.channels == 0 || self.height < 4 || self.width < 4 {
            return Err(format!(
                "camera trunk input {}x{}x{} is too small (min 1x4x4)",
                self.channels, self.height, self.width
            ));
        }
        if self.conv.is_empty() || self.conv.iter().any(|&c| c == 0 || c > 256) {
            return Err("camera trunk conv widths must be 1..=256 and not empty".into());
        }
        if self.channels > 256 || self.camera_len() > 1 << 20 || self.conv.len() > 8 {
            return Err("camera trunk is too large".into());
        }
        if self.shapes().iter().any(|s| s.h < 2 || s.w < 2) {
            return Err(
                "camera trunk has more conv layers than the camera resolution allows".into(),
            );
        }
        Ok(())
    }
}

/// The conv stack.
#[derive(Clone, Debug)]
pub struct Trunk<T: Real> {
    /// Geometry.
    pub spec: TrunkSpec,
    /// Conv layers, each followed by a ReLU.
    pub convs: Vec<Conv2d<T>>,
}

/// Forward cache of [`Trunk::forward`]: each layer's conv cache and post-ReLU output.
#[derive(Clone, Debug)]
pub struct TrunkCache<T: Real> {
    layers: Vec<(ConvCache<T>, DMatrix<T>)>,
}

impl<T: Real> TrunkCache<T> {
    /// The trunk output (`conv_len × batch`).
    pub fn out(&self) -> Option<&DMatrix<T>> {
        self.layers.last().map(|(_, y)| y)
    }
}

impl<T: Real> Trunk<T> {
    /// He-initialised trunk (its own generator, so building one never shifts another
    /// network's initialisation).
    pub fn new(spec: &TrunkSpec, seed: u64) -> Self {
        let mut rng = Rng::new(seed ^ 0x7A0C_CA4E);
        let convs = spec
            .shapes()
            .into_iter()
            .map(|s| Conv2d::new(s, &mut rng))
            .collect();
        Trunk {
            spec: spec.clone(),
            convs,
        }
    }

    /// Forward keeping what backward needs (`camera_len × B` → `conv_len × B`).
    pub fn forward(&self, x: &DMatrix<T>) -> (DMatrix<T>, TrunkCache<T>) {
        let mut layers: Vec<(ConvCache<T>, DMatrix<T>)> = Vec::with_capacity(self.convs.len());
        for c in &self.convs {
            let input = layers.last().map_or(x, |(_, y)| y);
            let (mut y, k) = c.forward(input);
            Act::Relu.apply(&mut y);
            layers.push((k, y));
        }
        let out = layers.last().map_or_else(|| x.clone(), |(_, y)| y.clone());
        (out, TrunkCache { layers })
    }

    /// Forward only.
    pub fn encode(&self, x: &DMatrix<T>) -> DMatrix<T> {
        let mut y = x.clone();
        for c in &self.convs {
            let (mut z, _) = c.forward(&y);
            Act::Relu.apply(&mut z);
            y = z;
        }
        y
    }

    /// Backward from d(out): accumulates the conv gradients, returns d(camera).
    pub fn backward(&mut self, cache: &TrunkCache<T>, dout: &DMatrix<T>) -> DMatrix<T> {
        let mut d = dout.clone();
        for i in (0..self.convs.len()).rev() {
            let (k, y) = &cache.layers[i];
            Act::Relu.backward_inplace(y, &mut d);
            d = self.convs[i].backward(k, &d);
        }
        d
    }

    /// The policy input of one frame from the simulator's f32 buffers (benchmarks, tools).
    pub fn policy_input_one(&self, camera: &[f32], features: &[f32]) -> DMatrix<T> {
        let cam = DMatrix::from_iterator(camera.len(), 1, camera.iter().map(|v| T::c(*v as f64)));
        let f = DMatrix::from_iterator(features.len(), 1, features.iter().map(|v| T::c(*v as f64)));
        self.policy_input(&cam, &f)
    }

    /// The policy input of a batch: trunk output of `camera` (`camera_len × B`) stacked over
    /// the auxiliary rows picked from `features` (`73 × B`).
    pub fn policy_input(&self, camera: &DMatrix<T>, features: &DMatrix<T>) -> DMatrix<T> {
        let y = self.encode(camera);
        let n = y.nrows();
        let mut out = DMatrix::zeros(self.spec.out_dim(), camera.ncols());
        out.rows_mut(0, n).copy_from(&y);
        for (r, &i) in self.spec.aux.iter().enumerate() {
            if i < features.nrows() {
                out.row_mut(n + r).copy_from(&features.row(i));
            }
        }
        out
    }
}

impl<T: Real> Module<T> for Trunk<T> {
    fn visit(&self, f: &mut dyn FnMut(&str, &Param<T>)) {
        for (i, c) in self.convs.iter().enumerate() {
            visit_child(c, &format!("c{i}"), f);
        }
    }
    fn visit_mut(&mut self, f: &mut dyn FnMut(&str, &mut Param<T>)) {
        for (i, c) in self.convs.iter_mut().enumerate() {
            visit_child_mut(c, &format!("c{i}"), f);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::layers::gradcheck::*;
    use crate::params::ModuleExt;

    fn spec() -> TrunkSpec {
        TrunkSpec {
            channels: 2,
            height: 8,
            width: 6,
            conv: vec![3, 4],
            aux: vec![0, 2],
        }
    }

    #[test]
    fn trunk_gradients_match_finite_differences() {
        let s = spec();
        assert!(s.validate().is_ok());
        let mut rng = Rng::new(5);
        let mut t = Trunk::<f64>::new(&s, 3);
        // Non-zero biases so that ReLU kinks are away from the probe points.
        t.visit_mut(&mut |_, p| {
            if p.value.ncols() == 1 {
                p.value = DMatrix::from_fn(p.value.nrows(), 1, |_, _| 0.3 * rng.normal());
            }
        });
        assert_eq!(t.num_params(), s.num_params());
        let x = DMatrix::from_fn(s.camera_len(), 3, |_, _| rng.normal());
        let (y, _) = t.forward(&x);
        assert_eq!(y.shape(), (s.conv_len(), 3));
        assert_eq!(y, t.encode(&x));
        let r = DMatrix::from_fn(s.conv_len(), 3, |_, _| rng.normal());
        let err = check_params(
            &t,
            |m| m.forward(&x).0.component_mul(&r).sum(),
            |m| {
                let (_, c) = m.forward(&x);
                m.backward(&c, &r);
            },
        );
        assert!(err < 1e-6, "trunk param grad rel err {err:e}");
        let mut m = t.clone();
        let (_, c) = m.forward(&x);
        let dx = m.backward(&c, &r);
        let num = numeric(x.as_slice(), 1e-6, |v| {
            t.forward(&DMatrix::from_column_slice(s.camera_len(), 3, v))
                .0
                .component_mul(&r)
                .sum()
        });
        let err = rel_err(dx.as_slice(), &num);
        assert!(err < 1e-5, "trunk input grad rel err {err:e}");
    }

    #[test]
    fn policy_input_is_trunk_output_then_aux_rows() {
        let s = spec();
        let t = Trunk::<f64>::new(&s, 1);
        let mut rng = Rng::new(2);
        let cam = DMatrix::from_fn(s.camera_len(), 2, |_, _| rng.uniform());
        let feats = DMatrix::from_fn(4, 2, |r, c| (10 * r + c) as f64);
        let x = t.policy_input(&cam, &feats);
        assert_eq!(x.nrows(), s.out_dim());
        let n = s.conv_len();
        assert_eq!(x.rows(0, n), t.encode(&cam).rows(0, n));
        assert_eq!(x[(n, 1)], 1.0);
        assert_eq!(x[(n + 1, 0)], 20.0);
        let bad = TrunkSpec {
            conv: vec![4; 5],
            ..spec()
        };
        assert!(bad.validate().is_err());
    }
}
