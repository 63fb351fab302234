//! TensorBoard event files: the per-iteration figures of `metrics.jsonl` as scalars, so
//! `tensorboard --logdir runs/` shows every run directory as a run.
//!
//! Self-contained on purpose (no TensorFlow or protobuf crate): an event file is a sequence
//! of TFRecords — `u64` length, masked CRC-32C of the length, payload, masked CRC-32C of the
//! payload, all little-endian — whose payloads are `tensorflow.Event` protobufs, of which only
//! four fields are needed and are encoded by hand:
//!
//! ```text
//! Event   { double wall_time = 1; int64 step = 2; string file_version = 3; Summary summary = 5; }
//! Summary { repeated Value value = 1; }
//! Value   { string tag = 1; float simple_value = 2; }
//! ```
//!
//! The first record of a file is `file_version = "brain.Event:2"`, as TensorFlow writes it.
//! Wall times are the only non-deterministic content; `metrics.jsonl` stays the record of a
//! run, the event file is a view of it.

use crate::error::TrainError;
use crate::gail::IterationStats;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};
use thiserror::Error;

/// Why an event file could not be written.
#[derive(Debug, Error)]
pub enum TbError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} line {line}: {what}")]
    Metrics {
        path: String,
        line: usize,
        what: String,
    },
}

/// So a training loop can write `tb.write_iteration(&stats)?` next to `log_iteration`.
impl From<TbError> for TrainError {
    fn from(e: TbError) -> TrainError {
        match e {
            TbError::Io { path, source } => TrainError::Io { path, source },
            TbError::Metrics { path, line, what } => {
                TrainError::Config(format!("{path} line {line}: {what}"))
            }
        }
    }
}

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), byte-wise table.
const CRC32C_TABLE: [u32; 256] = {
    let mut t = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 {
                (c >> 1) ^ 0x82F6_3B78
            } else {
                c >> 1
            };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
};

pub fn crc32c(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c = CRC32C_TABLE[((c ^ u32::from(b)) & 0xFF) as usize] ^ (c >> 8);
    }
    !c
}

/// TFRecord's masked CRC: rotated and offset, so a CRC of data that itself holds CRCs is not
/// trivially zero.
pub fn masked_crc32c(bytes: &[u8]) -> u32 {
    crc32c(bytes).rotate_right(15).wrapping_add(0xA282_EAD8)
}

/// One TFRecord around `payload`.
pub fn tfrecord(payload: &[u8]) -> Vec<u8> {
    let len = (payload.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(payload.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(payload);
    out.extend_from_slice(&masked_crc32c(payload).to_le_bytes());
    out
}

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// A length-delimited field (`wire type 2`).
fn bytes_field(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    varint(out, u64::from(field << 3 | 2));
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

/// An `Event` with `wall_time`, `step` and either a file version or scalar values.
fn event(
    wall_time: f64,
    step: i64,
    file_version: Option<&str>,
    scalars: &[(&str, f64)],
) -> Vec<u8> {
    let mut e = Vec::new();
    e.push(1 << 3 | 1); // wall_time: fixed64
    e.extend_from_slice(&wall_time.to_le_bytes());
    e.push(2 << 3); // step: varint (int64, two's complement)
    varint(&mut e, step as u64);
    if let Some(v) = file_version {
        bytes_field(&mut e, 3, v.as_bytes());
    }
    if !scalars.is_empty() {
        let mut summary = Vec::new();
        for (tag, v) in scalars {
            let mut value = Vec::new();
            bytes_field(&mut value, 1, tag.as_bytes());
            value.push(2 << 3 | 5); // simple_value: fixed32 float
            value.extend_from_slice(&(*v as f32).to_le_bytes());
            bytes_field(&mut summary, 1, &value);
        }
        bytes_field(&mut e, 5, &summary);
    }
    e
}

fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Numeric leaves of a JSON object as `(tag, value)`, nested keys joined by `/` (so
/// `trpo.kl` is `trpo/kl`, grouped under "trpo" in TensorBoard); booleans are 0 or 1.
pub fn json_scalars(v: &serde_json::Value) -> Vec<(String, f64)> {
    fn walk(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, f64)>) {
        match v {
            serde_json::Value::Number(n) => {
                if let Some(x) = n.as_f64() {
                    out.push((prefix.to_string(), x));
                }
            }
            serde_json::Value::Bool(b) => out.push((prefix.to_string(), f64::from(u8::from(*b)))),
            serde_json::Value::Object(m) => {
                for (k, v) in m {
                    let tag = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}/{k}")
                    };
                    walk(&tag, v, out);
                }
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk("", v, &mut out);
    out
}

/// An open event file in a run directory.
#[derive(Debug)]
pub struct TbWriter {
    file: File,
    path: PathBuf,
}

impl TbWriter {
    /// Creates `run_dir/events.out.tfevents.<unix seconds>.magail.<pid>[.<n>]` (never an
    /// existing file: a resumed run adds a file, and TensorBoard reads them all) and writes
    /// the file-version record.
    pub fn create(run_dir: &Path) -> Result<TbWriter, TbError> {
        let io = |path: &Path| {
            let path = path.display().to_string();
            move |source| TbError::Io { path, source }
        };
        std::fs::create_dir_all(run_dir).map_err(io(run_dir))?;
        let t = now();
        let stem = format!(
            "events.out.tfevents.{}.magail.{}",
            t as u64,
            std::process::id()
        );
        let mut n = 0;
        let (file, path) = loop {
            let name = if n == 0 {
                stem.clone()
            } else {
                format!("{stem}.{n}")
            };
            let path = run_dir.join(name);
            match File::options().write(true).create_new(true).open(&path) {
                Ok(f) => break (f, path),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 1000 => n += 1,
                Err(e) => return Err(io(&path)(e)),
            }
        };
        let mut w = TbWriter { file, path };
        w.write_record(&event(t, 0, Some("brain.Event:2"), &[]))?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn write_record(&mut self, payload: &[u8]) -> Result<(), TbError> {
        // One write per record: a reader that polls the growing file sees whole records or
        // a short tail it retries, never interleaved pieces.
        self.file
            .write_all(&tfrecord(payload))
            .map_err(|source| TbError::Io {
                path: self.path.display().to_string(),
                source,
            })
    }

    /// One event at `step` holding every `(tag, value)` as a scalar (stored as `f32`, as
    /// TensorBoard's `simple_value` is).
    pub fn write_scalars(&mut self, step: u64, values: &[(&str, f64)]) -> Result<(), TbError> {
        let step = i64::try_from(step).unwrap_or(i64::MAX);
        self.write_record(&event(now(), step, None, values))
    }

    /// Every figure `metrics.jsonl` holds for this iteration, at step `stats.iteration`.
    pub fn write_iteration(&mut self, stats: &IterationStats) -> Result<(), TbError> {
        let v = serde_json::to_value(stats).map_err(|e| TbError::Metrics {
            path: self.path.display().to_string(),
            line: stats.iteration + 1,
            what: e.to_string(),
        })?;
        self.write_json(stats.iteration as u64, &v)
    }

    fn write_json(&mut self, step: u64, v: &serde_json::Value) -> Result<(), TbError> {
        let scalars = json_scalars(v);
        let refs: Vec<(&str, f64)> = scalars
            .iter()
            .filter(|(k, _)| k != "iteration")
            .map(|(k, v)| (k.as_str(), *v))
            .collect();
        self.write_scalars(step, &refs)
    }

    /// Writes an event file for a run that has none (or for another look): one event per line
    /// of `run_dir/metrics.jsonl`, at the step of its `iteration` field.
    pub fn from_metrics_log(run_dir: &Path) -> Result<TbWriter, TbError> {
        let log = run_dir.join("metrics.jsonl");
        let text = std::fs::read_to_string(&log).map_err(|source| TbError::Io {
            path: log.display().to_string(),
            source,
        })?;
        let mut w = TbWriter::create(run_dir)?;
        for (i, line) in text
            .lines()
            .enumerate()
            .filter(|(_, l)| !l.trim().is_empty())
        {
            let bad = |what: String| TbError::Metrics {
                path: log.display().to_string(),
                line: i + 1,
                what,
            };
            let v: serde_json::Value =
                serde_json::from_str(line).map_err(|e| bad(e.to_string()))?;
            let step = v
                .get("iteration")
                .and_then(serde_json::Value::as_u64)
                .ok_or_else(|| bad("no integer `iteration` field".into()))?;
            w.write_json(step, &v)?;
        }
        Ok(w)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Reads TFRecords back, checking both CRCs of every record.
    fn read_records(mut b: &[u8]) -> Result<Vec<Vec<u8>>, String> {
        let mut out = Vec::new();
        while !b.is_empty() {
            let head = b.get(..12).ok_or("truncated header")?;
            let len = u64::from_le_bytes(head[..8].try_into().map_err(|_| "len")?) as usize;
            let crc = u32::from_le_bytes(head[8..12].try_into().map_err(|_| "crc")?);
            if crc != masked_crc32c(&head[..8]) {
                return Err("length CRC mismatch".into());
            }
            let data = b.get(12..12 + len).ok_or("truncated payload")?;
            let tail = b.get(12 + len..16 + len).ok_or("truncated payload CRC")?;
            if u32::from_le_bytes(tail.try_into().map_err(|_| "crc")?) != masked_crc32c(data) {
                return Err("payload CRC mismatch".into());
            }
            out.push(data.to_vec());
            b = &b[16 + len..];
        }
        Ok(out)
    }

    fn read_varint(b: &mut &[u8]) -> u64 {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let (&x, rest) = b.split_first().expect("varint");
            *b = rest;
            v |= u64::from(x & 0x7F) << shift;
            if x & 0x80 == 0 {
                break;
            }
        }
        v
    }

    /// Fields of one protobuf message: (field number, wire type, raw value bytes or varint).
    fn fields(mut b: &[u8]) -> Vec<(u32, Vec<u8>)> {
        let mut out = Vec::new();
        while !b.is_empty() {
            let key = read_varint(&mut b);
            let (field, wire) = ((key >> 3) as u32, key & 7);
            let n = match wire {
                0 => {
                    let v = read_varint(&mut b);
                    out.push((field, v.to_le_bytes().to_vec()));
                    continue;
                }
                1 => 8,
                2 => read_varint(&mut b) as usize,
                5 => 4,
                w => panic!("unexpected wire type {w}"),
            };
            out.push((field, b[..n].to_vec()));
            b = &b[n..];
        }
        out
    }

    /// (step, file_version, [(tag, value)]) of an Event payload.
    fn decode(e: &[u8]) -> (i64, Option<String>, Vec<(String, f32)>) {
        let (mut step, mut version, mut values) = (0, None, Vec::new());
        for (f, v) in fields(e) {
            match f {
                2 => step = i64::from_le_bytes(v.try_into().expect("8 bytes")),
                3 => version = Some(String::from_utf8(v).expect("utf-8")),
                5 => {
                    for (_, value) in fields(&v) {
                        let mut tag = String::new();
                        let mut x = f32::NAN;
                        for (g, w) in fields(&value) {
                            match g {
                                1 => tag = String::from_utf8(w).expect("utf-8"),
                                2 => x = f32::from_le_bytes(w.try_into().expect("4 bytes")),
                                _ => {}
                            }
                        }
                        values.push((tag, x));
                    }
                }
                _ => {}
            }
        }
        (step, version, values)
    }

    #[test]
    fn crc32c_known_answers() {
        // The CRC-32C check value (RFC 3720 / iSCSI) and its TFRecord masking.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(b""), 0);
        // ((c >> 15) | (c << 17)) + 0xa282ead8, worked out by hand for c = 0xE3069283.
        assert_eq!(masked_crc32c(b"123456789"), 0xC78A_B0E5);
        // 32 zero bytes: RFC 3720 B.4.
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
    }

    #[test]
    fn scalars_read_back_with_valid_crcs() {
        let dir = tempfile::tempdir().expect("tempdir");
        let mut w = TbWriter::create(dir.path()).expect("create");
        w.write_scalars(0, &[("critic_loss", -0.25), ("trpo/kl", 0.0075)])
            .expect("write");
        w.write_scalars(1, &[("critic_loss", -0.5), ("trpo/kl", 1e-3)])
            .expect("write");
        let path = w.path().to_path_buf();
        let name = path.file_name().and_then(|n| n.to_str()).expect("name");
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        let bytes = std::fs::read(&path).expect("read");
        let records = read_records(&bytes).expect("records");
        assert_eq!(records.len(), 3);
        let (step, version, values) = decode(&records[0]);
        assert_eq!(
            (step, version.as_deref(), values.len()),
            (0, Some("brain.Event:2"), 0)
        );
        let (step, _, values) = decode(&records[2]);
        assert_eq!(step, 1);
        assert_eq!(
            values,
            vec![
                ("critic_loss".to_string(), -0.5),
                ("trpo/kl".to_string(), 1e-3)
            ]
        );
        // A second writer in the same directory and second gets a file of its own.
        let w2 = TbWriter::create(dir.path()).expect("second");
        assert_ne!(w2.path(), path);

        // Any flipped byte is caught by one of the two CRCs.
        for i in [0, 9, 14, bytes.len() - 1] {
            let mut bad = bytes.clone();
            bad[i] ^= 0x20;
            assert!(read_records(&bad).is_err(), "flip at {i} undetected");
        }
    }

    #[test]
    fn iteration_stats_become_every_numeric_field() {
        let stats = IterationStats {
            iteration: 4,
            critic_loss: 0.5,
            ..IterationStats::default()
        };
        let json = serde_json::to_value(&stats).expect("json");
        let expected: Vec<(String, f64)> = json_scalars(&json)
            .into_iter()
            .filter(|(k, _)| k != "iteration")
            .collect();
        assert!(expected.iter().any(|(k, _)| k == "trpo/kl"), "{expected:?}");
        assert!(
            expected.iter().any(|(k, _)| k == "trpo/accepted"),
            "{expected:?}"
        );

        let dir = tempfile::tempdir().expect("tempdir");
        let mut w = TbWriter::create(dir.path()).expect("create");
        w.write_iteration(&stats).expect("write");
        let records = read_records(&std::fs::read(w.path()).expect("read")).expect("records");
        let (step, _, values) = decode(&records[1]);
        assert_eq!(step, 4);
        let got: Vec<(String, f64)> = values
            .iter()
            .map(|(k, v)| (k.clone(), f64::from(*v)))
            .collect();
        let want: Vec<(String, f64)> = expected
            .into_iter()
            .map(|(k, v)| (k, f64::from(v as f32)))
            .collect();
        assert_eq!(got, want);

        // The same figures from a metrics.jsonl line.
        std::fs::write(
            dir.path().join("metrics.jsonl"),
            format!("{}\n", serde_json::to_string(&stats).expect("line")),
        )
        .expect("write log");
        let w = TbWriter::from_metrics_log(dir.path()).expect("from log");
        let records = read_records(&std::fs::read(w.path()).expect("read")).expect("records");
        assert_eq!(records.len(), 2);
        assert_eq!(decode(&records[1]), (4, None, values));
        std::fs::write(dir.path().join("metrics.jsonl"), "{\"episodes\": 1}\n").expect("write");
        let e = TbWriter::from_metrics_log(dir.path()).expect_err("no iteration");
        assert!(e.to_string().contains("line 1"), "{e}");
    }
}
