//! Snapshots: named tensors + config + normaliser + global memory as safetensors bytes, with a
//! format version and a CRC-32 of the payload in the metadata. The same bytes go into
//! checkpoints and onto the wire.
//!
//! Layout: tensors are stored row-major with shape `[rows, cols]` (what any safetensors reader
//! expects), in the model's dtype. Names: `policy.<param>`, `norm.mean`, `norm.std`,
//! `global_memory`, plus any extra modules under their own prefix (`critic.`, `value.`, …).
//! Metadata: `format`, `format_version`, `version` (policy version), `dtype`, `config` (JSON),
//! `extra` (free-form JSON for the caller), `crc32` (hex).
//!
//! The CRC covers a canonical encoding of every metadata field except itself and of every
//! tensor (name, shape, bytes, in name order), so a flipped byte anywhere is detected: either
//! the safetensors header no longer parses, or the CRC no longer matches.

use crate::config::ModelConfig;
use crate::nets::Policy;
use crate::normalizer::Normalizer;
use crate::params::{Module, ModuleExt};
use crate::policy::GaussianPolicy;
use crate::real::Real;
use nalgebra::DMatrix;
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use std::collections::BTreeMap;
use thiserror::Error;

/// `kind` of a policy snapshot.
pub const KIND_POLICY: &str = "policy";

/// Snapshot format written by this build.
pub const FORMAT_VERSION: u32 = 1;
const FORMAT_NAME: &str = "magail-snapshot";

/// Everything that can be wrong with snapshot bytes. Messages name the offending item.
#[derive(Debug, Error, PartialEq)]
pub enum SnapshotError {
    /// Not parseable as safetensors (truncated, corrupted header, …).
    #[error(
        "snapshot bytes are not a valid safetensors file ({0}); the file is truncated or corrupt"
    )]
    Format(String),
    /// A required metadata field is missing.
    #[error("snapshot metadata has no `{0}` field; not a magail snapshot or corrupt")]
    MissingField(&'static str),
    /// Wrong format name or version.
    #[error(
        "snapshot format `{found}` is not supported (this build reads {FORMAT_NAME} v{FORMAT_VERSION})"
    )]
    UnsupportedFormat {
        /// What the metadata says.
        found: String,
    },
    /// The payload does not match its checksum.
    #[error(
        "snapshot checksum mismatch: metadata says {expected}, payload hashes to {actual:08x}; the file is corrupt"
    )]
    Checksum {
        /// Stored CRC (as written).
        expected: String,
        /// Recomputed CRC.
        actual: u32,
    },
    /// A metadata field has an unparseable value.
    #[error("snapshot metadata field `{field}` is invalid: {msg}")]
    BadField {
        /// Field name.
        field: &'static str,
        /// Parse error.
        msg: String,
    },
    /// A tensor the model needs is absent.
    #[error("snapshot has no tensor `{0}` but the model needs it")]
    MissingTensor(String),
    /// The snapshot holds a tensor the model does not have.
    #[error("snapshot has tensor `{0}` that the model does not have")]
    UnexpectedTensor(String),
    /// Shape mismatch.
    #[error("tensor `{name}` has shape {found:?} in the snapshot, the model expects {expected:?}")]
    Shape {
        /// Tensor name.
        name: String,
        /// Snapshot shape.
        found: Vec<usize>,
        /// Model shape.
        expected: Vec<usize>,
    },
    /// Unsupported dtype.
    #[error("tensor `{name}` has dtype {found}; only F32 and F64 are supported")]
    Dtype {
        /// Tensor name.
        name: String,
        /// Found dtype.
        found: String,
    },
    /// NaN or infinity inside a tensor.
    #[error("tensor `{0}` contains NaN or infinite values")]
    NonFinite(String),
}

/// One stored tensor (values column-major in memory, like nalgebra).
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor {
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
    /// Values widened to f64 (exact for f32 sources) — column-major.
    pub data: Vec<f64>,
    /// Dtype it is stored as.
    pub dtype: StoredDtype,
}

/// Element type on disk.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StoredDtype {
    /// 32-bit float.
    F32,
    /// 64-bit float.
    F64,
}

impl Tensor {
    /// From a matrix of the model's dtype.
    pub fn from_matrix<T: Real>(m: &DMatrix<T>) -> Self {
        Tensor {
            rows: m.nrows(),
            cols: m.ncols(),
            data: m.iter().map(|v| v.f()).collect(),
            dtype: if T::BYTES == 4 {
                StoredDtype::F32
            } else {
                StoredDtype::F64
            },
        }
    }
    /// To a matrix (f64 → f32 rounds when loading an f64 snapshot into an f32 model).
    pub fn to_matrix<T: Real>(&self) -> DMatrix<T> {
        DMatrix::from_iterator(self.rows, self.cols, self.data.iter().map(|v| T::c(*v)))
    }
    fn row_major_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.rows * self.cols * 8);
        for r in 0..self.rows {
            for c in 0..self.cols {
                let v = self.data[r + c * self.rows];
                match self.dtype {
                    StoredDtype::F32 => out.extend_from_slice(&(v as f32).to_le_bytes()),
                    StoredDtype::F64 => out.extend_from_slice(&v.to_le_bytes()),
                }
            }
        }
        out
    }
}

struct Stored {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl safetensors::View for &Stored {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

/// A decoded (or to-be-encoded) snapshot.
#[derive(Clone, Debug, PartialEq)]
pub struct Snapshot {
    /// What the tensors describe: `policy`, `static_gaussian` or `mixture_regression`.
    pub kind: String,
    /// Policy version (bumped every TRPO iteration).
    pub version: u64,
    /// Model config.
    pub config: ModelConfig,
    /// Free-form JSON the caller wants to carry (e.g. learner state).
    pub extra: String,
    /// Named tensors.
    pub tensors: BTreeMap<String, Tensor>,
}

fn crc_payload(
    kind: &str,
    version: &str,
    config: &str,
    extra: &str,
    dtype: &str,
    tensors: &[(String, Vec<usize>, &[u8])],
) -> u32 {
    let mut h = crc32fast::Hasher::new();
    for field in [
        FORMAT_NAME,
        &FORMAT_VERSION.to_string(),
        kind,
        version,
        dtype,
        config,
        extra,
    ] {
        h.update(&(field.len() as u64).to_le_bytes());
        h.update(field.as_bytes());
    }
    for (name, shape, bytes) in tensors {
        h.update(&(name.len() as u64).to_le_bytes());
        h.update(name.as_bytes());
        h.update(&(shape.len() as u64).to_le_bytes());
        for s in shape {
            h.update(&(*s as u64).to_le_bytes());
        }
        h.update(&(bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    }
    h.finalize()
}

/// `plain` (safetensors bytes without metadata) with `meta` as its `__metadata__`, keys in
/// sorted order, as the first entry of the header. Tensor offsets count from the end of the
/// header, so they stay valid; the header is padded with spaces to a multiple of 8 bytes, as
/// safetensors itself does.
fn with_metadata(plain: &[u8], meta: &BTreeMap<&str, String>) -> Result<Vec<u8>, SnapshotError> {
    let bad = |m: &str| SnapshotError::Format(format!("re-encoding the header: {m}"));
    let n = plain
        .get(..8)
        .and_then(|b| <[u8; 8]>::try_from(b).ok())
        .map(u64::from_le_bytes)
        .and_then(|n| usize::try_from(n).ok())
        .ok_or_else(|| bad("no header length"))?;
    let header = plain
        .get(8..8usize.saturating_add(n))
        .and_then(|h| std::str::from_utf8(h).ok())
        .ok_or_else(|| bad("header out of range"))?;
    let tensors = header
        .trim_end()
        .strip_prefix('{')
        .and_then(|h| h.strip_suffix('}'))
        .ok_or_else(|| bad("header is not a JSON object"))?;
    let meta_json = serde_json::to_string(meta).map_err(|e| bad(&e.to_string()))?;
    let mut out_header = format!("{{\"__metadata__\":{meta_json}");
    if !tensors.is_empty() {
        out_header.push(',');
        out_header.push_str(tensors);
    }
    out_header.push('}');
    let padded = out_header.len().next_multiple_of(8);
    let mut out = Vec::with_capacity(8 + padded + plain.len() - 8 - n);
    out.extend_from_slice(&(padded as u64).to_le_bytes());
    out.extend_from_slice(out_header.as_bytes());
    out.resize(8 + padded, b' ');
    out.extend_from_slice(&plain[8 + n..]);
    Ok(out)
}

impl Snapshot {
    /// Snapshot a policy: its parameters, normaliser and global memory.
    pub fn from_policy<T: Real>(policy: &Policy<T>, version: u64) -> Self {
        let mut tensors = BTreeMap::new();
        policy.visit(&mut |n, p| {
            tensors.insert(format!("policy.{n}"), Tensor::from_matrix(&p.value));
        });
        let norm = policy.normalizer();
        tensors.insert("norm.mean".into(), Tensor::from_matrix(&norm.mean));
        tensors.insert("norm.std".into(), Tensor::from_matrix(&norm.std));
        if let Some(g) = policy.global_memory() {
            tensors.insert("global_memory".into(), Tensor::from_matrix(g));
        }
        // The frozen camera trunk travels with the policy (actors and resume need it).
        if let Some(t) = policy.trunk() {
            t.visit(&mut |n, p| {
                tensors.insert(format!("trunk.{n}"), Tensor::from_matrix(&p.value));
            });
        }
        Snapshot {
            kind: KIND_POLICY.into(),
            version,
            config: policy.config().clone(),
            extra: String::new(),
            tensors,
        }
    }

    /// Store every tensor as f32 (rounding), e.g. to ship an f64-trained policy to f32 actors
    /// with half the bytes.
    pub fn into_f32(mut self) -> Self {
        for t in self.tensors.values_mut() {
            t.dtype = StoredDtype::F32;
            t.data.iter_mut().for_each(|v| *v = *v as f32 as f64);
        }
        self
    }

    /// Add another module (critic, value net, posterior) under `prefix.`.
    pub fn add_module<T: Real, M: Module<T> + ?Sized>(&mut self, prefix: &str, m: &M) {
        m.visit(&mut |n, p| {
            self.tensors
                .insert(format!("{prefix}.{n}"), Tensor::from_matrix(&p.value));
        });
    }

    /// Encode as safetensors bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>, SnapshotError> {
        let config = serde_json::to_string(&self.config).map_err(|e| SnapshotError::BadField {
            field: "config",
            msg: e.to_string(),
        })?;
        let dtype = match self.tensors.values().next().map(|t| t.dtype) {
            Some(StoredDtype::F32) => "F32",
            _ => "F64",
        };
        let stored: BTreeMap<String, Stored> = self
            .tensors
            .iter()
            .map(|(n, t)| {
                let dt = match t.dtype {
                    StoredDtype::F32 => Dtype::F32,
                    StoredDtype::F64 => Dtype::F64,
                };
                (
                    n.clone(),
                    Stored {
                        dtype: dt,
                        shape: vec![t.rows, t.cols],
                        bytes: t.row_major_bytes(),
                    },
                )
            })
            .collect();
        let version = self.version.to_string();
        let items: Vec<(String, Vec<usize>, &[u8])> = stored
            .iter()
            .map(|(n, s)| (n.clone(), s.shape.clone(), s.bytes.as_slice()))
            .collect();
        let crc = crc_payload(&self.kind, &version, &config, &self.extra, dtype, &items);
        let mut meta = BTreeMap::new();
        meta.insert("format", FORMAT_NAME.to_string());
        meta.insert("format_version", FORMAT_VERSION.to_string());
        meta.insert("kind", self.kind.clone());
        meta.insert("version", version);
        meta.insert("dtype", dtype.to_string());
        meta.insert("config", config);
        meta.insert("extra", self.extra.clone());
        meta.insert("crc32", format!("{crc:08x}"));
        // safetensors takes the metadata as a HashMap and writes it in hash order, which
        // differs between maps; written without it and spliced in sorted, the same snapshot
        // always gives the same bytes.
        let plain = safetensors::serialize(stored.iter().map(|(n, s)| (n.as_str(), s)), None)
            .map_err(|e| SnapshotError::Format(e.to_string()))?;
        with_metadata(&plain, &meta)
    }

    /// Decode and verify bytes (format, version, checksum, dtypes, finiteness). Never panics.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, SnapshotError> {
        let st =
            SafeTensors::deserialize(bytes).map_err(|e| SnapshotError::Format(e.to_string()))?;
        let (_, header) =
            SafeTensors::read_metadata(bytes).map_err(|e| SnapshotError::Format(e.to_string()))?;
        let meta = header
            .metadata()
            .clone()
            .ok_or(SnapshotError::MissingField("format"))?;
        let get = |k: &'static str| meta.get(k).cloned().ok_or(SnapshotError::MissingField(k));
        let format = get("format")?;
        let fv = get("format_version")?;
        if format != FORMAT_NAME || fv != FORMAT_VERSION.to_string() {
            return Err(SnapshotError::UnsupportedFormat {
                found: format!("{format} v{fv}"),
            });
        }
        let (kind, version_s, dtype, config_s, extra, crc_s) = (
            get("kind")?,
            get("version")?,
            get("dtype")?,
            get("config")?,
            get("extra")?,
            get("crc32")?,
        );
        let mut names: Vec<String> = st.names().iter().map(|s| s.to_string()).collect();
        names.sort();
        let mut views: Vec<(String, TensorView<'_>)> = Vec::with_capacity(names.len());
        for n in names {
            let v = st
                .tensor(&n)
                .map_err(|e| SnapshotError::Format(e.to_string()))?;
            views.push((n, v));
        }
        let items: Vec<(String, Vec<usize>, &[u8])> = views
            .iter()
            .map(|(n, v)| (n.clone(), v.shape().to_vec(), v.data()))
            .collect();
        let actual = crc_payload(&kind, &version_s, &config_s, &extra, &dtype, &items);
        if u32::from_str_radix(&crc_s, 16).ok() != Some(actual) {
            return Err(SnapshotError::Checksum {
                expected: crc_s,
                actual,
            });
        }
        let version = version_s
            .parse::<u64>()
            .map_err(|e| SnapshotError::BadField {
                field: "version",
                msg: e.to_string(),
            })?;
        let config: ModelConfig =
            serde_json::from_str(&config_s).map_err(|e| SnapshotError::BadField {
                field: "config",
                msg: e.to_string(),
            })?;
        let mut tensors = BTreeMap::new();
        for (name, v) in views {
            let shape = v.shape();
            let (rows, cols) = match *shape {
                [r, c] => (r, c),
                _ => {
                    return Err(SnapshotError::Shape {
                        name,
                        found: shape.to_vec(),
                        expected: vec![0, 0],
                    });
                }
            };
            let (dt, width) = match v.dtype() {
                Dtype::F32 => (StoredDtype::F32, 4),
                Dtype::F64 => (StoredDtype::F64, 8),
                other => {
                    return Err(SnapshotError::Dtype {
                        name,
                        found: format!("{other:?}"),
                    });
                }
            };
            let raw = v.data();
            let mut data = vec![0.0f64; rows * cols];
            for (i, chunk) in raw.chunks_exact(width).enumerate() {
                let val = if width == 4 {
                    f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]) as f64
                } else {
                    f64::from_le_bytes([
                        chunk[0], chunk[1], chunk[2], chunk[3], chunk[4], chunk[5], chunk[6],
                        chunk[7],
                    ])
                };
                if !val.is_finite() {
                    return Err(SnapshotError::NonFinite(name));
                }
                let (r, c) = (i / cols.max(1), i % cols.max(1));
                data[r + c * rows] = val;
            }
            tensors.insert(
                name,
                Tensor {
                    rows,
                    cols,
                    data,
                    dtype: dt,
                },
            );
        }
        Ok(Snapshot {
            kind,
            version,
            config,
            extra,
            tensors,
        })
    }

    /// The tensor `name` as a matrix of exactly `expected` (rows, columns).
    pub fn take<T: Real>(
        &self,
        name: &str,
        expected: (usize, usize),
    ) -> Result<DMatrix<T>, SnapshotError> {
        let t = self
            .tensors
            .get(name)
            .ok_or_else(|| SnapshotError::MissingTensor(name.to_string()))?;
        if (t.rows, t.cols) != expected {
            return Err(SnapshotError::Shape {
                name: name.to_string(),
                found: vec![t.rows, t.cols],
                expected: vec![expected.0, expected.1],
            });
        }
        Ok(t.to_matrix())
    }

    /// Load parameters of `m` from tensors under `prefix.` (names and shapes must match
    /// exactly; every `prefix.` tensor in the snapshot must belong to `m`).
    pub fn load_module<T: Real, M: Module<T> + ?Sized>(
        &self,
        prefix: &str,
        m: &mut M,
    ) -> Result<(), SnapshotError> {
        let wanted = m.param_shapes();
        let mut values = Vec::with_capacity(wanted.len());
        for (n, shape) in &wanted {
            values.push(self.take::<T>(&format!("{prefix}.{n}"), *shape)?);
        }
        let pre = format!("{prefix}.");
        for name in self.tensors.keys().filter(|k| k.starts_with(&pre)) {
            let rest = &name[pre.len()..];
            if !wanted.iter().any(|(n, _)| n == rest) {
                return Err(SnapshotError::UnexpectedTensor(name.clone()));
            }
        }
        let mut it = values.into_iter();
        m.visit_mut(&mut |_, p| {
            if let Some(v) = it.next() {
                p.value = v;
            }
        });
        Ok(())
    }

    /// Refuses a snapshot of another kind, naming both.
    pub fn expect_kind(&self, kind: &str) -> Result<(), SnapshotError> {
        if self.kind != kind {
            return Err(SnapshotError::BadField {
                field: "kind",
                msg: format!("snapshot holds a `{}`, expected a `{kind}`", self.kind),
            });
        }
        Ok(())
    }

    /// Rebuild the policy: config → architecture, then parameters, normaliser, global memory.
    pub fn load_policy<T: Real>(&self) -> Result<Policy<T>, SnapshotError> {
        self.expect_kind(KIND_POLICY)?;
        // Check sizes before allocating anything the config asks for.
        self.config
            .validate()
            .map_err(|msg| SnapshotError::BadField {
                field: "config",
                msg,
            })?;
        let stored: usize = self
            .tensors
            .iter()
            .filter(|(n, _)| n.starts_with("policy."))
            .map(|(_, t)| t.rows * t.cols)
            .sum();
        let implied = self.config.num_params().unwrap_or(usize::MAX);
        // Only a guard against absurd allocations; exact names/shapes are checked below.
        let bound = |n: usize| n.saturating_mul(2).saturating_add(1 << 16);
        if implied > bound(stored) {
            return Err(SnapshotError::BadField {
                field: "config",
                msg: format!(
                    "config implies {implied} policy parameters but the snapshot holds {stored}"
                ),
            });
        }
        if self.config.kind == crate::config::PolicyKind::Magail && self.config.use_global {
            let g = self
                .tensors
                .get("global_memory")
                .map_or(0, |t| t.rows * t.cols);
            if self
                .config
                .embed_dim
                .checked_mul(self.config.global_slots)
                .is_none_or(|n| n > bound(g))
            {
                return Err(SnapshotError::Shape {
                    name: "global_memory".into(),
                    found: self
                        .tensors
                        .get("global_memory")
                        .map_or(vec![], |t| vec![t.rows, t.cols]),
                    expected: vec![self.config.embed_dim, self.config.global_slots],
                });
            }
        }
        let mut p = Policy::<T>::new(&self.config);
        self.load_module("policy", &mut p)?;
        let d = self.config.obs_dim();
        let mean = self.take::<T>("norm.mean", (d, 1))?;
        let std = self.take::<T>("norm.std", (d, 1))?;
        if std.iter().any(|s| *s <= T::c(0.0)) {
            return Err(SnapshotError::BadField {
                field: "norm.std",
                msg: "non-positive standard deviation".into(),
            });
        }
        p.set_normalizer(Normalizer { mean, std });
        let want_global = p.global_memory().map(|g| g.shape());
        match want_global {
            Some(shape) => {
                let g = self.take::<T>("global_memory", shape)?;
                if let Some(dst) = p.global_memory_mut() {
                    *dst = g;
                }
            }
            None if self.tensors.contains_key("global_memory") => {
                return Err(SnapshotError::UnexpectedTensor("global_memory".into()));
            }
            None => {}
        }
        match &self.config.trunk {
            Some(spec) => {
                // Bounded by validate() (at most 8 layers of ≤ 256 channels on ≤ 2^20 values).
                let mut t = crate::trunk::Trunk::<T>::new(spec, self.config.seed);
                self.load_module("trunk", &mut t)?;
                p.set_trunk(t);
            }
            None => {
                if let Some(name) = self.tensors.keys().find(|k| k.starts_with("trunk.")) {
                    return Err(SnapshotError::UnexpectedTensor(name.clone()));
                }
            }
        }
        debug_assert_eq!(p.act_dim(), self.config.act_dim);
        Ok(p)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::PolicyKind;
    use crate::nets::Critic;
    use crate::rng::Rng;

    fn policy_f32() -> Policy<f32> {
        let mut p = Policy::<f32>::new(&ModelConfig::tiny());
        let mut rng = Rng::new(1);
        let x = DMatrix::from_fn(73, 40, |_, _| rng.normal() as f32 * 3.0 + 1.0);
        p.set_normalizer(Normalizer::fit(&x));
        p.rebuild_global(&DMatrix::from_fn(73, 32, |_, _| rng.normal() as f32), 2);
        p
    }

    #[test]
    fn round_trip_is_bit_exact_f32_and_f64() {
        let p = policy_f32();
        let mut snap = Snapshot::from_policy(&p, 17);
        let critic = Critic::<f32>::new(8, 3, &[16], crate::layers::Act::Relu, 4);
        snap.add_module("critic", &critic);
        snap.extra = "{\"iteration\":3}".into();
        let bytes = snap.to_bytes().expect("encode");
        let back = Snapshot::from_bytes(&bytes).expect("decode");
        assert_eq!(back, snap);
        assert_eq!(back.version, 17);
        let q: Policy<f32> = back.load_policy().expect("load");
        let (a, b) = (p.flat_params(), q.flat_params());
        assert!(
            a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()),
            "params not bit-exact"
        );
        assert_eq!(p.global_memory(), q.global_memory());
        assert_eq!(p.normalizer(), q.normalizer());
        let mut c2 = Critic::<f32>::new(8, 3, &[16], crate::layers::Act::Relu, 99);
        back.load_module("critic", &mut c2).expect("critic");
        assert_eq!(c2.flat_params(), critic.flat_params());
        // Bytes are deterministic: the same policy loaded back encodes to the same bytes.
        assert_eq!(
            Snapshot::from_policy(&q, 17).to_bytes().expect("e"),
            Snapshot::from_policy(&p, 17).to_bytes().expect("e")
        );
        for kind in [PolicyKind::Gru, PolicyKind::Mlp] {
            let p = Policy::<f64>::new(&ModelConfig::tiny().with_kind(kind));
            let bytes = Snapshot::from_policy(&p, 1).to_bytes().expect("encode");
            let q: Policy<f64> = Snapshot::from_bytes(&bytes)
                .and_then(|s| s.load_policy())
                .expect("load");
            assert!(
                p.flat_params()
                    .iter()
                    .zip(q.flat_params())
                    .all(|(x, y)| x.to_bits() == y.to_bits())
            );
        }
    }

    /// safetensors writes a HashMap's metadata in that map's hash order, and every map has
    /// its own hash keys: encoding the same snapshot many times used to give headers with the
    /// keys in different orders (and so different file hashes).
    #[test]
    fn the_same_snapshot_always_encodes_to_the_same_bytes() {
        let mut snap = Snapshot::from_policy(&policy_f32(), 5);
        snap.extra = "{\"iteration\":4}".into();
        let first = snap.to_bytes().expect("encode");
        for _ in 0..32 {
            assert_eq!(snap.clone().to_bytes().expect("encode"), first);
        }
        // The metadata comes first in the header, keys sorted; the file still reads back.
        let n = u64::from_le_bytes(first[..8].try_into().expect("8 bytes")) as usize;
        assert_eq!(n % 8, 0);
        let header = std::str::from_utf8(&first[8..8 + n]).expect("utf-8");
        assert!(
            header.starts_with("{\"__metadata__\":{\"config\":"),
            "{header}"
        );
        let keys = [
            "config",
            "crc32",
            "dtype",
            "extra",
            "format",
            "format_version",
            "kind",
            "version",
        ];
        let at: Vec<usize> = keys
            .iter()
            .map(|k| header.find(&format!("\"{k}\":")).expect("key"))
            .collect();
        assert!(at.windows(2).all(|w| w[0] < w[1]), "{header}");
        assert_eq!(Snapshot::from_bytes(&first).expect("decode"), snap);
        // A snapshot without tensors too.
        let empty = Snapshot {
            tensors: BTreeMap::new(),
            ..snap.clone()
        };
        let bytes = empty.to_bytes().expect("encode");
        assert_eq!(Snapshot::from_bytes(&bytes).expect("decode"), empty);
    }

    #[test]
    fn every_flipped_byte_and_truncation_is_detected() {
        let p = Policy::<f32>::new(&ModelConfig {
            global_slots: 4,
            global_demos: None,
            global_read: crate::config::GlobalRead::Recurrent,
            local_slots: 4,
            ..ModelConfig::tiny()
        });
        let bytes = Snapshot::from_policy(&p, 2).to_bytes().expect("encode");
        // flip one bit at many positions spread over header and payload
        let step = (bytes.len() / 997).max(1);
        let mut positions: Vec<usize> = (0..bytes.len()).step_by(step).collect();
        positions.extend([0, 7, 8, 9, bytes.len() - 1]);
        for pos in positions {
            let mut b = bytes.clone();
            b[pos] ^= 0x10;
            let r = Snapshot::from_bytes(&b);
            assert!(r.is_err(), "flip at {pos} of {} not detected", bytes.len());
        }
        let mut b = bytes.clone();
        let last = b.len() - 5;
        b[last] ^= 1;
        match Snapshot::from_bytes(&b) {
            Err(e @ SnapshotError::Checksum { .. }) => {
                assert!(e.to_string().contains("checksum mismatch"))
            }
            other => panic!("payload flip gave {other:?}"),
        }
        for cut in [0, 4, 8, 100, bytes.len() / 2, bytes.len() - 1] {
            let r = Snapshot::from_bytes(&bytes[..cut]);
            match r {
                Err(e) => assert!(
                    e.to_string().contains("truncated or corrupt"),
                    "cut {cut}: {e}"
                ),
                Ok(_) => panic!("truncation at {cut} not detected"),
            }
        }
    }

    #[test]
    fn wrong_shape_missing_and_unexpected_tensors_are_named() {
        let p = Policy::<f64>::new(&ModelConfig::tiny());
        let mut snap = Snapshot::from_policy(&p, 1);
        let t = snap.tensors.get_mut("policy.fc.w").expect("fc.w");
        t.cols += 1;
        t.data.extend(vec![0.0; t.rows]);
        let bytes = snap.to_bytes().expect("encode");
        let err = Snapshot::from_bytes(&bytes)
            .and_then(|s| s.load_policy::<f64>())
            .expect_err("must fail");
        assert!(
            matches!(err, SnapshotError::Shape { ref name, .. } if name == "policy.fc.w"),
            "{err}"
        );
        assert!(
            err.to_string().contains("policy.fc.w") && err.to_string().contains("expects"),
            "{err}"
        );
        let mut snap = Snapshot::from_policy(&p, 1);
        snap.tensors.remove("policy.log_std");
        let err = snap.load_policy::<f64>().expect_err("missing");
        assert_eq!(err, SnapshotError::MissingTensor("policy.log_std".into()));
        let mut snap = Snapshot::from_policy(&p, 1);
        snap.tensors.insert(
            "policy.bogus".into(),
            Tensor::from_matrix(&DMatrix::<f64>::zeros(1, 1)),
        );
        let err = snap.load_policy::<f64>().expect_err("unexpected");
        assert_eq!(err, SnapshotError::UnexpectedTensor("policy.bogus".into()));
        // The camera trunk: carried bit-exactly, required when the config has one, refused
        // when it does not.
        let spec = crate::trunk::TrunkSpec {
            channels: 3,
            height: 8,
            width: 8,
            conv: vec![2, 2],
            aux: vec![0, 1],
        };
        let mut cfg = ModelConfig::tiny();
        cfg.obs = crate::config::ObsSpec::Features {
            dim: spec.out_dim(),
        };
        cfg.trunk = Some(spec.clone());
        let mut cam = Policy::<f64>::new(&cfg);
        let mut t = crate::trunk::Trunk::<f64>::new(&spec, 99);
        t.visit_mut(&mut |_, p| p.value.iter_mut().for_each(|v| *v += 0.25));
        cam.set_trunk(t.clone());
        let bytes = Snapshot::from_policy(&cam, 2).to_bytes().expect("encode");
        let back = Snapshot::from_bytes(&bytes)
            .and_then(|s| s.load_policy::<f64>())
            .expect("camera snapshot");
        assert_eq!(back.trunk().expect("trunk").flat_params(), t.flat_params());
        let mut snap = Snapshot::from_policy(&cam, 2);
        snap.tensors.remove("trunk.c1.b");
        let err = snap.load_policy::<f64>().expect_err("missing trunk");
        assert_eq!(err, SnapshotError::MissingTensor("trunk.c1.b".into()));
        let mut snap = Snapshot::from_policy(&p, 1);
        snap.tensors.insert(
            "trunk.c0.w".into(),
            Tensor::from_matrix(&DMatrix::<f64>::zeros(1, 1)),
        );
        let err = snap.load_policy::<f64>().expect_err("stray trunk");
        assert_eq!(err, SnapshotError::UnexpectedTensor("trunk.c0.w".into()));
        // same element count, transposed shape
        let mut snap = Snapshot::from_policy(&p, 1);
        let t = snap.tensors.get_mut("policy.head.l0.w").expect("w");
        std::mem::swap(&mut t.rows, &mut t.cols);
        let err = snap.load_policy::<f64>().expect_err("transposed");
        assert!(
            matches!(err, SnapshotError::Shape { ref name, .. } if name == "policy.head.l0.w"),
            "{err}"
        );
        // a config asking for far more than is stored is refused before allocating
        let mut snap = Snapshot::from_policy(&p, 1);
        snap.config.global_slots = usize::MAX / 4;
        let bytes = snap.to_bytes().expect("encode");
        let err = Snapshot::from_bytes(&bytes)
            .and_then(|s| s.load_policy::<f64>())
            .expect_err("huge");
        assert!(
            err.to_string().contains("global_memory") || err.to_string().contains("config"),
            "{err}"
        );
        let mut snap = Snapshot::from_policy(&p, 1);
        snap.config.enc_hidden = vec![1 << 30];
        assert!(matches!(
            snap.load_policy::<f64>(),
            Err(SnapshotError::BadField {
                field: "config",
                ..
            })
        ));
        // f32 conversion for shipping
        let small = Snapshot::from_policy(&p, 1).into_f32();
        let b64 = Snapshot::from_policy(&p, 1).to_bytes().expect("e").len();
        assert!(small.to_bytes().expect("e").len() < b64 * 6 / 10);
        // f64 snapshot loads into an f32 model (rounded)
        let q: Policy<f32> = Snapshot::from_policy(&p, 1).load_policy().expect("convert");
        assert_eq!(q.num_params(), p.num_params());
        assert!(Snapshot::from_bytes(b"not a snapshot at all").is_err());
    }
}
