//! Snapshot broadcast: cutting a snapshot into chunks on the learner, reassembling and
//! verifying it on the actor.
//!
//! A snapshot of N bytes travels as `count = max(1, ceil(N / 1 MiB))` chunks with indices
//! `0..count` in order, each repeating the version, the chunk count, N and the CRC-32 of the
//! whole payload. [`SnapshotAssembler`] yields the payload only when every chunk arrived in
//! order, their lengths add up to N and the checksum matches. Any error discards the partial
//! snapshot, so what the assembler holds is always a prefix of one well-described snapshot.

use prost::bytes::Bytes;

use crate::v1::{Goodbye, GoodbyeReason, SnapshotChunk, SnapshotEvent, snapshot_event};

/// Most payload bytes in one chunk (1 MiB).
pub const MAX_CHUNK_BYTES: usize = 1 << 20;

/// Largest snapshot accepted by default (1 GiB); the paper-size snapshot is about 30 MB.
pub const MAX_SNAPSHOT_BYTES: u64 = 1 << 30;

/// The snapshot is larger than [`MAX_SNAPSHOT_BYTES`], so no receiver would accept it.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("snapshot v{version} is {len} bytes, above the limit of {MAX_SNAPSHOT_BYTES}")]
pub struct SnapshotTooLarge {
    pub version: u64,
    pub len: u64,
}

/// Cuts `payload` into chunks of at most [`MAX_CHUNK_BYTES`]. The chunks share `payload`'s
/// buffer (no copy), and cloning them for each actor is cheap.
pub fn chunk_snapshot(
    version: u64,
    payload: impl Into<Bytes>,
) -> Result<Vec<SnapshotChunk>, SnapshotTooLarge> {
    let payload: Bytes = payload.into();
    let len = payload.len() as u64;
    if len > MAX_SNAPSHOT_BYTES {
        return Err(SnapshotTooLarge { version, len });
    }
    let crc32 = crc32fast::hash(&payload);
    let count = payload.len().div_ceil(MAX_CHUNK_BYTES).max(1);
    // count <= 1024 because len <= 1 GiB.
    let count_u32 = u32::try_from(count).map_err(|_| SnapshotTooLarge { version, len })?;
    let mut chunks = Vec::with_capacity(count);
    for index in 0..count_u32 {
        let start = (index as usize) * MAX_CHUNK_BYTES;
        let end = (start + MAX_CHUNK_BYTES).min(payload.len());
        chunks.push(SnapshotChunk {
            version,
            index,
            count: count_u32,
            total_bytes: len,
            crc32,
            data: payload.slice(start..end),
        });
    }
    Ok(chunks)
}

impl From<SnapshotChunk> for SnapshotEvent {
    fn from(chunk: SnapshotChunk) -> SnapshotEvent {
        SnapshotEvent {
            event: Some(snapshot_event::Event::Chunk(chunk)),
        }
    }
}

impl SnapshotEvent {
    /// The last event of a `WatchSnapshots` stream when the learner stops on purpose.
    pub fn goodbye(reason: GoodbyeReason, message: impl Into<String>) -> SnapshotEvent {
        SnapshotEvent {
            event: Some(snapshot_event::Event::Goodbye(Goodbye {
                reason: reason as i32,
                message: message.into(),
            })),
        }
    }
}

/// Why a chunk was refused. After any of these the assembler holds nothing; it waits for
/// chunk 0 of a snapshot.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum AssemblyError {
    #[error("snapshot v{version} chunk {index}: count is 0")]
    ZeroCount { version: u64, index: u32 },
    #[error("snapshot v{version} chunk {index}: index is not below count {count}")]
    IndexOutOfRange {
        version: u64,
        index: u32,
        count: u32,
    },
    #[error("snapshot v{version}: total_bytes {total} is above the limit of {max}")]
    TooLarge { version: u64, total: u64, max: u64 },
    #[error("snapshot v{version} chunk {index}: {len} bytes, above the 1 MiB chunk limit")]
    ChunkTooLarge {
        version: u64,
        index: u32,
        len: usize,
    },
    #[error(
        "snapshot v{version}: {count} chunks cannot carry total_bytes {total} \
         (too few for 1 MiB chunks, or more than needed)"
    )]
    InconsistentCount {
        version: u64,
        count: u32,
        total: u64,
    },
    #[error(
        "snapshot v{version} chunk {index} arrived without chunk 0 (the start was missed, \
         or the assembly was abandoned)"
    )]
    MissingStart { version: u64, index: u32 },
    #[error(
        "snapshot v{version}: expected chunk {expected}, got chunk {got} (missing or reordered)"
    )]
    OutOfOrder {
        version: u64,
        expected: u32,
        got: u32,
    },
    #[error("chunk of snapshot v{got} (index {index}) arrived while assembling v{expected}")]
    VersionMismatch { expected: u64, got: u64, index: u32 },
    #[error("snapshot v{version} chunk {index}: count, total_bytes or crc32 differ from chunk 0's")]
    HeaderMismatch { version: u64, index: u32 },
    #[error("snapshot v{version} chunk {index}: bytes exceed total_bytes {total}")]
    Overflow {
        version: u64,
        index: u32,
        total: u64,
    },
    #[error(
        "snapshot v{version}: all {count} chunks arrived with {received} bytes, expected {total}"
    )]
    LengthMismatch {
        version: u64,
        count: u32,
        received: u64,
        total: u64,
    },
    #[error("snapshot v{version}: checksum {actual:#010x} does not match {expected:#010x}")]
    ChecksumMismatch {
        version: u64,
        expected: u32,
        actual: u32,
    },
}

/// A complete snapshot whose bytes matched their checksum. Only [`SnapshotAssembler`] makes
/// one.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct AssembledSnapshot {
    version: u64,
    crc32: u32,
    bytes: Vec<u8>,
}

impl AssembledSnapshot {
    pub fn version(&self) -> u64 {
        self.version
    }
    /// CRC-32 of [`Self::bytes`] (verified).
    pub fn crc32(&self) -> u32 {
        self.crc32
    }
    pub fn bytes(&self) -> &[u8] {
        &self.bytes
    }
    pub fn into_bytes(self) -> Vec<u8> {
        self.bytes
    }
}

/// How far an unfinished assembly got.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PartialSnapshot {
    pub version: u64,
    pub received_chunks: u32,
    pub count: u32,
    pub received_bytes: u64,
    pub total_bytes: u64,
}

#[derive(Debug)]
struct Partial {
    version: u64,
    count: u32,
    total: u64,
    crc32: u32,
    next_index: u32,
    buf: Vec<u8>,
}

impl Partial {
    fn progress(&self) -> PartialSnapshot {
        PartialSnapshot {
            version: self.version,
            received_chunks: self.next_index,
            count: self.count,
            received_bytes: self.buf.len() as u64,
            total_bytes: self.total,
        }
    }
}

/// Reassembles one snapshot at a time from a `WatchSnapshots` stream.
///
/// Rules: chunks of one snapshot must arrive in index order with identical headers; chunk 0 of
/// a *newer* version abandons the snapshot in progress and starts the new one; anything else
/// that does not fit (an older version, a skipped or repeated index, a bad header, too many
/// bytes, a wrong checksum) is an error and discards the partial snapshot. Memory grows with
/// the bytes actually received, never with the claimed `total_bytes`, which is checked against
/// the limit first. Call [`SnapshotAssembler::reset`] when the stream is re-opened.
#[derive(Debug)]
pub struct SnapshotAssembler {
    max_total: u64,
    partial: Option<Partial>,
    abandoned: u64,
}

impl Default for SnapshotAssembler {
    fn default() -> Self {
        SnapshotAssembler::new()
    }
}

impl SnapshotAssembler {
    /// An assembler accepting snapshots up to [`MAX_SNAPSHOT_BYTES`].
    pub fn new() -> SnapshotAssembler {
        SnapshotAssembler::with_limit(MAX_SNAPSHOT_BYTES)
    }

    /// An assembler accepting snapshots up to `max_total_bytes` (capped at
    /// [`MAX_SNAPSHOT_BYTES`]).
    pub fn with_limit(max_total_bytes: u64) -> SnapshotAssembler {
        SnapshotAssembler {
            max_total: max_total_bytes.min(MAX_SNAPSHOT_BYTES),
            partial: None,
            abandoned: 0,
        }
    }

    /// The snapshot being assembled, if any.
    pub fn in_progress(&self) -> Option<PartialSnapshot> {
        self.partial.as_ref().map(Partial::progress)
    }

    /// Partial snapshots dropped so far (superseded, failed or reset).
    pub fn abandoned(&self) -> u64 {
        self.abandoned
    }

    /// Drops the snapshot in progress (e.g. the stream ended) and says how far it got.
    pub fn reset(&mut self) -> Option<PartialSnapshot> {
        let p = self.partial.take().map(|p| p.progress());
        if p.is_some() {
            self.abandoned += 1;
        }
        p
    }

    /// Feeds the next chunk. `Ok(Some(_))` when it completed a verified snapshot, `Ok(None)`
    /// when more chunks are needed, `Err` when it was refused (the assembler is then empty).
    pub fn push(
        &mut self,
        chunk: &SnapshotChunk,
    ) -> Result<Option<AssembledSnapshot>, AssemblyError> {
        let r = self.push_inner(chunk);
        if r.is_err() {
            self.reset();
        }
        r
    }

    fn check_header(&self, c: &SnapshotChunk) -> Result<(), AssemblyError> {
        let (version, index) = (c.version, c.index);
        if c.count == 0 {
            return Err(AssemblyError::ZeroCount { version, index });
        }
        if index >= c.count {
            return Err(AssemblyError::IndexOutOfRange {
                version,
                index,
                count: c.count,
            });
        }
        if c.total_bytes > self.max_total {
            return Err(AssemblyError::TooLarge {
                version,
                total: c.total_bytes,
                max: self.max_total,
            });
        }
        if c.data.len() > MAX_CHUNK_BYTES {
            return Err(AssemblyError::ChunkTooLarge {
                version,
                index,
                len: c.data.len(),
            });
        }
        // Exactly as many chunks as 1 MiB pieces need (one for an empty snapshot).
        let needed = c.total_bytes.div_ceil(MAX_CHUNK_BYTES as u64).max(1);
        if u64::from(c.count) != needed {
            return Err(AssemblyError::InconsistentCount {
                version,
                count: c.count,
                total: c.total_bytes,
            });
        }
        Ok(())
    }

    fn push_inner(
        &mut self,
        c: &SnapshotChunk,
    ) -> Result<Option<AssembledSnapshot>, AssemblyError> {
        self.check_header(c)?;
        match &self.partial {
            Some(p) if c.version == p.version => {
                if c.index != p.next_index {
                    return Err(AssemblyError::OutOfOrder {
                        version: c.version,
                        expected: p.next_index,
                        got: c.index,
                    });
                }
                if c.count != p.count || c.total_bytes != p.total || c.crc32 != p.crc32 {
                    return Err(AssemblyError::HeaderMismatch {
                        version: c.version,
                        index: c.index,
                    });
                }
            }
            Some(p) if c.version > p.version && c.index == 0 => {
                // A newer snapshot supersedes the one in progress.
                self.reset();
                self.start(c);
            }
            Some(p) => {
                return Err(AssemblyError::VersionMismatch {
                    expected: p.version,
                    got: c.version,
                    index: c.index,
                });
            }
            None if c.index == 0 => self.start(c),
            None => {
                return Err(AssemblyError::MissingStart {
                    version: c.version,
                    index: c.index,
                });
            }
        }
        let Some(p) = self.partial.as_mut() else {
            // `start` or the same-version branch left a partial in place.
            return Err(AssemblyError::MissingStart {
                version: c.version,
                index: c.index,
            });
        };
        let received = p.buf.len() as u64 + c.data.len() as u64;
        if received > p.total {
            return Err(AssemblyError::Overflow {
                version: c.version,
                index: c.index,
                total: p.total,
            });
        }
        p.buf.extend_from_slice(&c.data);
        p.next_index += 1;
        if p.next_index < p.count {
            return Ok(None);
        }
        // Last chunk.
        if received != p.total {
            return Err(AssemblyError::LengthMismatch {
                version: p.version,
                count: p.count,
                received,
                total: p.total,
            });
        }
        let actual = crc32fast::hash(&p.buf);
        if actual != p.crc32 {
            return Err(AssemblyError::ChecksumMismatch {
                version: p.version,
                expected: p.crc32,
                actual,
            });
        }
        let Some(done) = self.partial.take() else {
            return Ok(None);
        };
        Ok(Some(AssembledSnapshot {
            version: done.version,
            crc32: done.crc32,
            bytes: done.buf,
        }))
    }

    fn start(&mut self, c: &SnapshotChunk) {
        // Reserve what the first chunk tells us is certainly coming, not the claimed total.
        let first = c.data.len().min(MAX_CHUNK_BYTES);
        self.partial = Some(Partial {
            version: c.version,
            count: c.count,
            total: c.total_bytes,
            crc32: c.crc32,
            next_index: 0,
            buf: Vec::with_capacity(first),
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn payload(len: usize, salt: u8) -> Vec<u8> {
        (0..len)
            .map(|i| (i as u32).wrapping_mul(2_654_435_761).to_le_bytes()[3] ^ salt)
            .collect()
    }

    const MIB: usize = 1 << 20;

    fn feed(
        a: &mut SnapshotAssembler,
        chunks: &[SnapshotChunk],
    ) -> Result<Option<AssembledSnapshot>, AssemblyError> {
        let mut out = None;
        for c in chunks {
            if let Some(s) = a.push(c)? {
                out = Some(s);
            }
        }
        Ok(out)
    }

    #[test]
    fn two_and_a_half_mib_is_three_chunks_and_reassembles_bit_exact() {
        let p = payload(5 * MIB / 2, 7);
        let chunks = chunk_snapshot(3, p.clone()).unwrap();
        assert_eq!(chunks.len(), 3);
        assert!(chunks.iter().all(|c| c.data.len() <= MAX_CHUNK_BYTES));
        assert_eq!(chunks[2].data.len(), MIB / 2);
        for (i, c) in chunks.iter().enumerate() {
            assert_eq!((c.version, c.index, c.count), (3, i as u32, 3));
            assert_eq!(c.total_bytes, p.len() as u64);
            assert_eq!(c.crc32, crc32fast::hash(&p));
        }
        let mut a = SnapshotAssembler::new();
        assert_eq!(a.push(&chunks[0]).unwrap(), None);
        assert_eq!(a.push(&chunks[1]).unwrap(), None);
        let progress = a.in_progress().unwrap();
        assert_eq!((progress.received_chunks, progress.count), (2, 3));
        let s = a.push(&chunks[2]).unwrap().unwrap();
        assert_eq!(s.version(), 3);
        assert_eq!(s.crc32(), crc32fast::hash(&p));
        assert_eq!(s.bytes(), p.as_slice());
        assert!(a.in_progress().is_none());
        assert_eq!(s.into_bytes(), p);
    }

    #[test]
    fn chunk_counts_at_the_boundaries() {
        for (len, count) in [(0, 1), (1, 1), (MIB, 1), (MIB + 1, 2), (3 * MIB, 3)] {
            let p = payload(len, 1);
            let chunks = chunk_snapshot(1, p.clone()).unwrap();
            assert_eq!(chunks.len(), count, "len {len}");
            let mut a = SnapshotAssembler::new();
            let s = feed(&mut a, &chunks).unwrap().unwrap();
            assert_eq!(s.bytes(), p.as_slice());
        }
    }

    #[test]
    fn paper_size_snapshot_round_trips() {
        // Global memory 25 000 × 256 f32 plus a few MB of weights.
        let p = payload(25_000 * 256 * 4 + 3 * MIB + 12_345, 9);
        let chunks = chunk_snapshot(12, p.clone()).unwrap();
        assert_eq!(chunks.len(), p.len().div_ceil(MIB));
        let mut a = SnapshotAssembler::new();
        assert_eq!(feed(&mut a, &chunks).unwrap().unwrap().into_bytes(), p);
    }

    #[test]
    fn flipped_byte_fails_the_checksum() {
        let p = payload(5 * MIB / 2, 3);
        let mut chunks = chunk_snapshot(4, p).unwrap();
        let mut d = chunks[1].data.to_vec();
        d[777] ^= 0x10;
        chunks[1].data = Bytes::from(d);
        let mut a = SnapshotAssembler::new();
        let err = feed(&mut a, &chunks).unwrap_err();
        assert!(
            matches!(err, AssemblyError::ChecksumMismatch { version: 4, .. }),
            "{err}"
        );
        assert!(err.to_string().contains("checksum"), "{err}");
        assert!(a.in_progress().is_none());
        assert_eq!(a.abandoned(), 1);
    }

    #[test]
    fn missing_chunk_is_out_of_order() {
        let chunks = chunk_snapshot(4, payload(5 * MIB / 2, 3)).unwrap();
        let mut a = SnapshotAssembler::new();
        a.push(&chunks[0]).unwrap();
        let err = a.push(&chunks[2]).unwrap_err();
        assert_eq!(
            err,
            AssemblyError::OutOfOrder {
                version: 4,
                expected: 1,
                got: 2
            }
        );
        assert!(err.to_string().contains("missing or reordered"));
        assert!(a.in_progress().is_none());
    }

    #[test]
    fn reordered_or_repeated_chunks_are_refused() {
        let chunks = chunk_snapshot(4, payload(5 * MIB / 2, 3)).unwrap();
        // 0, 2, 1
        let mut a = SnapshotAssembler::new();
        let err = feed(
            &mut a,
            &[chunks[0].clone(), chunks[2].clone(), chunks[1].clone()],
        )
        .unwrap_err();
        assert!(matches!(err, AssemblyError::OutOfOrder { .. }), "{err}");
        // 1 first: the start is missing.
        let mut a = SnapshotAssembler::new();
        let err = a.push(&chunks[1]).unwrap_err();
        assert_eq!(
            err,
            AssemblyError::MissingStart {
                version: 4,
                index: 1
            }
        );
        // 0, 0
        let mut a = SnapshotAssembler::new();
        a.push(&chunks[0]).unwrap();
        assert!(matches!(
            a.push(&chunks[0]),
            Err(AssemblyError::OutOfOrder {
                expected: 1,
                got: 0,
                ..
            })
        ));
        // After any error a clean run still assembles.
        assert!(feed(&mut a, &chunks).unwrap().is_some());
    }

    #[test]
    fn chunk_of_another_version_mid_assembly() {
        let v4 = chunk_snapshot(4, payload(5 * MIB / 2, 3)).unwrap();
        let v5 = chunk_snapshot(5, payload(2 * MIB, 5)).unwrap();
        let v3 = chunk_snapshot(3, payload(2 * MIB, 6)).unwrap();
        // Older version mid-assembly: refused, partial dropped.
        let mut a = SnapshotAssembler::new();
        a.push(&v4[0]).unwrap();
        let err = a.push(&v3[1]).unwrap_err();
        assert_eq!(
            err,
            AssemblyError::VersionMismatch {
                expected: 4,
                got: 3,
                index: 1
            }
        );
        assert!(a.in_progress().is_none());
        let mut a = SnapshotAssembler::new();
        a.push(&v4[0]).unwrap();
        assert!(matches!(
            a.push(&v3[0]),
            Err(AssemblyError::VersionMismatch { .. })
        ));
        // Newer version without its start: refused.
        let mut a = SnapshotAssembler::new();
        a.push(&v4[0]).unwrap();
        assert!(matches!(
            a.push(&v5[1]),
            Err(AssemblyError::VersionMismatch { got: 5, .. })
        ));
        // Chunk 0 of a newer version: the old one is abandoned and the new one completes.
        let mut a = SnapshotAssembler::new();
        a.push(&v4[0]).unwrap();
        a.push(&v4[1]).unwrap();
        assert_eq!(a.push(&v5[0]).unwrap(), None);
        assert_eq!(a.abandoned(), 1);
        assert_eq!(a.in_progress().unwrap().version, 5);
        let s = a.push(&v5[1]).unwrap().unwrap();
        assert_eq!(s.version(), 5);
        assert_eq!(s.bytes(), payload(2 * MIB, 5).as_slice());
        // The rest of the superseded v4 is refused, not mixed in.
        assert!(a.push(&v4[2]).is_err());
    }

    #[test]
    fn truncated_stream_never_yields() {
        let chunks = chunk_snapshot(8, payload(5 * MIB / 2, 3)).unwrap();
        let mut a = SnapshotAssembler::new();
        assert_eq!(feed(&mut a, &chunks[..2]).unwrap(), None);
        // The stream ends: reset says how far it got.
        let p = a.reset().unwrap();
        assert_eq!(
            p,
            PartialSnapshot {
                version: 8,
                received_chunks: 2,
                count: 3,
                received_bytes: 2 * MIB as u64,
                total_bytes: (5 * MIB / 2) as u64
            }
        );
        assert_eq!(a.reset(), None);
        // A last chunk cut short.
        let mut cut = chunks.clone();
        cut[2].data = cut[2].data.slice(..100);
        let err = feed(&mut a, &cut).unwrap_err();
        assert!(
            matches!(err, AssemblyError::LengthMismatch { received, .. } if received == 2 * MIB as u64 + 100),
            "{err}"
        );
        assert!(a.in_progress().is_none());
    }

    #[test]
    fn bad_headers_are_refused_before_allocating() {
        let good = chunk_snapshot(2, payload(3 * MIB / 2, 1)).unwrap();
        let mk = |f: fn(&mut SnapshotChunk)| {
            let mut c = good[0].clone();
            f(&mut c);
            c
        };
        let mut a = SnapshotAssembler::new();
        let err = a.push(&mk(|c| c.total_bytes = 1 << 40)).unwrap_err();
        assert!(matches!(err, AssemblyError::TooLarge { .. }), "{err}");
        assert!(a.in_progress().is_none());
        assert!(matches!(
            a.push(&mk(|c| c.count = 0)),
            Err(AssemblyError::ZeroCount { .. })
        ));
        assert!(matches!(
            a.push(&mk(|c| c.index = 2)),
            Err(AssemblyError::IndexOutOfRange { .. })
        ));
        assert!(matches!(
            a.push(&mk(|c| c.count = 3)),
            Err(AssemblyError::InconsistentCount { .. })
        ));
        assert!(matches!(
            a.push(&mk(|c| c.data = Bytes::from(vec![0u8; MAX_CHUNK_BYTES + 1]))),
            Err(AssemblyError::ChunkTooLarge { .. })
        ));
        // A smaller configured limit.
        let mut small = SnapshotAssembler::with_limit(MIB as u64);
        assert!(
            matches!(small.push(&good[0]), Err(AssemblyError::TooLarge { max, .. }) if max == MIB as u64)
        );
        // A header that changes between chunks.
        let mut a = SnapshotAssembler::new();
        a.push(&good[0]).unwrap();
        let mut c1 = good[1].clone();
        c1.crc32 ^= 1;
        assert_eq!(
            a.push(&c1),
            Err(AssemblyError::HeaderMismatch {
                version: 2,
                index: 1
            })
        );
        // More bytes than claimed.
        let mut a = SnapshotAssembler::new();
        let mut c0 = good[0].clone();
        c0.total_bytes = MIB as u64 + 10;
        a.push(&c0).unwrap();
        let mut c1 = good[1].clone();
        c1.total_bytes = c0.total_bytes;
        assert!(matches!(a.push(&c1), Err(AssemblyError::Overflow { .. })));
    }

    #[test]
    fn oversize_payload_is_not_chunked() {
        // calloc'd and never touched: cheap.
        let big = vec![0u8; MAX_SNAPSHOT_BYTES as usize + 1];
        let err = chunk_snapshot(1, big).unwrap_err();
        assert_eq!(err.len, MAX_SNAPSHOT_BYTES + 1);
    }

    #[test]
    fn events_wrap_chunks_and_goodbyes() {
        let c = chunk_snapshot(1, vec![1u8, 2, 3]).unwrap().remove(0);
        let e = SnapshotEvent::from(c.clone());
        assert_eq!(e.event, Some(snapshot_event::Event::Chunk(c)));
        let g = SnapshotEvent::goodbye(GoodbyeReason::TrainingFinished, "done");
        assert!(matches!(
            g.event,
            Some(snapshot_event::Event::Goodbye(Goodbye { reason: 1, .. }))
        ));
    }
}
