//! Claimed sizes never drive allocation: measured with a counting global allocator.
//!
//! This test binary installs its own `#[global_allocator]`, which needs `unsafe impl
//! GlobalAlloc`; that is the only unsafe code in the workspace and it only forwards to
//! `System`. It counts allocations made on the thread that armed it.
#![allow(unsafe_code)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::HashSet;

use magail_proto::v1::RejectReason;
use magail_proto::v1::{SnapshotChunk, Trajectory};
use magail_proto::{
    AssemblyError, Bytes, Expectations, MAX_CHUNK_BYTES, SnapshotAssembler, validate_trajectory,
};
use prost::Message as _;

struct Counting;

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static LARGEST: Cell<usize> = const { Cell::new(0) };
    static TOTAL: Cell<usize> = const { Cell::new(0) };
}

fn note(size: usize) {
    let armed = ARMED.try_with(Cell::get).unwrap_or(false);
    if armed {
        let _ = LARGEST.try_with(|l| l.set(l.get().max(size)));
        let _ = TOTAL.try_with(|t| t.set(t.get() + size));
    }
}

// SAFETY: every method forwards to `System` with the caller's arguments unchanged; the
// bookkeeping touches only const-initialised thread-locals without destructors.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: forwarded contract.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        // SAFETY: forwarded contract.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        // SAFETY: forwarded contract.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded contract.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

/// Runs `f` and returns its result with (largest single allocation, total bytes allocated).
fn measured<T>(f: impl FnOnce() -> T) -> (T, usize, usize) {
    LARGEST.with(|l| l.set(0));
    TOTAL.with(|t| t.set(0));
    ARMED.with(|a| a.set(true));
    let out = f();
    ARMED.with(|a| a.set(false));
    (out, LARGEST.with(Cell::get), TOTAL.with(Cell::get))
}

#[test]
fn claims_of_huge_sizes_are_refused_without_allocating() {
    let known: HashSet<u64> = [1].into_iter().collect();
    let exp = Expectations {
        obs_dim: 73,
        action_dim: 3,
        max_frames: 500,
        current_version: 1,
        latent_codes: 0,
        known_actors: &known,
    };

    // 1. A well-formed message claiming 10^12 frames: refused by validation, which allocates
    //    only the rejection text.
    let claim = Trajectory {
        actor_id: 1,
        policy_version: 1,
        obs_dim: 73,
        action_dim: 3,
        info_dim: 17,
        frames: 1_000_000_000_000,
        observations: vec![0.0; 73],
        end: 1,
        ..Trajectory::default()
    };
    let bytes = claim.encode_to_vec();
    let (r, largest, total) = measured(|| {
        let msg = Trajectory::decode(bytes.as_slice()).ok()?;
        validate_trajectory(msg, &exp).err().map(|r| r.reason())
    });
    assert_eq!(r, Some(RejectReason::BadLength));
    // Decoding the 73 floats plus the rejection text; nothing sized by 10^12.
    assert!(
        largest < 4096 && total < 16 * 1024,
        "largest {largest} B, total {total} B"
    );
    println!("10^12-frame claim: refused, largest allocation {largest} B, total {total} B");

    // 2. Raw bytes whose packed `observations` field claims 10^12 bytes: prost refuses the
    //    length before reserving anything.
    let mut raw = Vec::new();
    prost::encoding::encode_key(9, prost::encoding::WireType::LengthDelimited, &mut raw);
    prost::encoding::encode_varint(1_000_000_000_000, &mut raw);
    raw.extend_from_slice(&[0u8; 64]);
    let (r, largest, _) = measured(|| Trajectory::decode(raw.as_slice()).is_err());
    assert!(r, "a length beyond the buffer must not decode");
    assert!(largest < 4096, "largest {largest} B");

    // 3. A snapshot chunk claiming 10^12 bytes: refused before any buffer exists.
    let chunk = SnapshotChunk {
        version: 1,
        index: 0,
        count: 1,
        total_bytes: 1_000_000_000_000,
        crc32: 0,
        data: Bytes::from_static(b"tiny"),
    };
    let mut a = SnapshotAssembler::new();
    let (r, largest, _) = measured(|| a.push(&chunk));
    assert!(matches!(r, Err(AssemblyError::TooLarge { .. })), "{r:?}");
    assert!(largest < 4096, "largest {largest} B");

    // 4. A legal 1 GiB claim (1024 chunks): the assembler reserves what arrived, not 1 GiB.
    let first = SnapshotChunk {
        version: 2,
        index: 0,
        count: 1024,
        total_bytes: 1 << 30,
        crc32: 0,
        data: Bytes::from(vec![7u8; MAX_CHUNK_BYTES]),
    };
    let (r, largest, _) = measured(|| a.push(&first));
    assert_eq!(r, Ok(None));
    assert!(largest <= MAX_CHUNK_BYTES, "largest {largest} B");
    assert_eq!(
        a.in_progress().map(|p| p.received_bytes),
        Some(MAX_CHUNK_BYTES as u64)
    );
}
