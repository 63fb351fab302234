//! Bad input (issue #7): arbitrary bytes and arbitrary messages through decoding + validation,
//! and arbitrary chunk streams through the snapshot assembler. Nothing may panic; whatever is
//! accepted must satisfy the domain invariants; whatever is refused gets a gRPC code that
//! says why.
//!
//! The proptest cases run `CASES` inputs per property (the count is in each test's name). The
//! deterministic loop runs `MAGAIL_FUZZ_INPUTS` inputs (default 200 000) and prints how many it
//! tried: `cargo test -p magail-proto --test fuzz -- --nocapture`.

#![allow(clippy::unwrap_used)] // test-only helpers outside #[test] functions

use std::collections::HashSet;

use magail_proto::v1::{SnapshotChunk, Trajectory};
use magail_proto::{
    Bytes, Ending, Expectations, SnapshotAssembler, TrajectoryBuilder, TrajectoryHeader,
    ValidTrajectory, chunk_snapshot, validate_trajectory,
};
use magail_sim::FrameInfo;
use proptest::prelude::*;
use prost::Message as _;

const CASES: u32 = 2048;
const OBS: usize = 5;
const VERSION: u64 = 3;
const ACTOR: u64 = 11;

fn config(cases: u32) -> ProptestConfig {
    ProptestConfig {
        cases,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

fn known() -> HashSet<u64> {
    [ACTOR].into_iter().collect()
}

fn expectations(known: &HashSet<u64>) -> Expectations<'_> {
    Expectations {
        obs_dim: OBS,
        action_dim: 3,
        max_frames: 64,
        current_version: VERSION,
        latent_codes: 0,
        known_actors: known,
    }
}

fn valid_message(frames: usize) -> Trajectory {
    let header = TrajectoryHeader {
        actor_id: ACTOR,
        sequence: 1,
        policy_version: VERSION,
        episode_seed: 99,
        obs_dim: OBS,
        action_dim: 3,
        latent_code: None,
    };
    let mut b = TrajectoryBuilder::new(header, frames).unwrap();
    for t in 0..frames {
        let obs = [t as f32; OBS];
        b.push_frame(&obs, &[0.1, 0.2, 0.3], -0.5, &FrameInfo::default())
            .unwrap();
    }
    b.finish(Ending::TimeLimit, 0.1)
}

/// What every accepted trajectory must satisfy, checked from the outside.
fn assert_invariants(v: &ValidTrajectory) {
    assert!(v.frames() >= 1 && v.frames() <= 64);
    assert_eq!(v.observations().len(), v.frames() * OBS);
    assert_eq!(v.actions().len(), v.frames() * 3);
    assert_eq!(v.log_probs().len(), v.frames());
    assert_eq!(v.info().len(), v.frames());
    assert!(v.observations().iter().all(|x| x.is_finite()));
    assert!(v.actions().iter().all(|x| x.is_finite()));
    assert!(v.log_probs().iter().all(|x| x.is_finite()));
    assert!(
        v.info()
            .iter()
            .all(|f| f.to_array().iter().all(|x| x.is_finite()))
    );
    assert_eq!(v.policy_version(), VERSION);
    assert_eq!(v.actor_id(), ACTOR);
}

/// Decode + validate; returns whether it was accepted.
fn check_bytes(bytes: &[u8]) -> bool {
    let Ok(msg) = Trajectory::decode(bytes) else {
        return false;
    };
    let k = known();
    match validate_trajectory(msg, &expectations(&k)) {
        Ok(v) => {
            assert_invariants(&v);
            true
        }
        Err(r) => {
            let code = r.code();
            assert!(
                matches!(
                    code,
                    tonic::Code::InvalidArgument | tonic::Code::FailedPrecondition
                ),
                "{r} -> {code:?}"
            );
            assert!(!r.detail().is_empty());
            false
        }
    }
}

fn float() -> impl Strategy<Value = f32> {
    prop_oneof![
        8 => -10.0f32..10.0,
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => any::<f32>(),
    ]
}

fn message() -> impl Strategy<Value = Trajectory> {
    let frames = prop_oneof![4 => 0u64..6, 1 => any::<u64>()];
    let dim = |d: u32| prop_oneof![6 => Just(d), 1 => any::<u32>(), 1 => 0u32..8];
    (
        (
            prop_oneof![4 => Just(ACTOR), 1 => any::<u64>()],
            prop_oneof![4 => Just(VERSION), 1 => any::<u64>()],
            frames,
            dim(OBS as u32),
            dim(3),
            dim(17),
        ),
        (
            proptest::collection::vec(float(), 0..40),
            proptest::collection::vec(float(), 0..20),
            proptest::collection::vec(float(), 0..8),
            proptest::collection::vec(float(), 0..120),
            proptest::option::weighted(0.2, any::<u32>()),
            prop_oneof![4 => Just(1i32), 1 => any::<i32>()],
            float(),
        ),
    )
        .prop_map(
            |((actor_id, policy_version, frames, obs_dim, action_dim, info_dim), bufs)| {
                let (observations, actions, log_probs, info, latent_code, end, secs) = bufs;
                Trajectory {
                    actor_id,
                    sequence: 0,
                    policy_version,
                    episode_seed: 0,
                    obs_dim,
                    action_dim,
                    info_dim,
                    frames,
                    observations,
                    actions,
                    log_probs,
                    info,
                    latent_code,
                    end,
                    rollout_seconds: secs,
                }
            },
        )
}

/// Random messages that are consistent in shape, so some are accepted and the invariants are
/// exercised on real acceptances.
fn shaped_message() -> impl Strategy<Value = Trajectory> {
    (
        1usize..8,
        proptest::collection::vec(float(), 8 * (OBS + 3 + 1 + 17)),
    )
        .prop_map(|(frames, pool)| {
            let mut m = valid_message(frames);
            let mut it = pool.into_iter();
            for x in m
                .observations
                .iter_mut()
                .chain(m.actions.iter_mut())
                .chain(m.log_probs.iter_mut())
                .chain(m.info.iter_mut())
            {
                *x = it.next().unwrap_or(0.0);
            }
            m
        })
}

proptest! {
    #![proptest_config(config(CASES))]

    #[test]
    fn arbitrary_bytes_decode_and_validate_2048_cases(
        bytes in proptest::collection::vec(any::<u8>(), 0..2048)
    ) {
        check_bytes(&bytes);
    }

    #[test]
    fn mutated_valid_encodings_2048_cases(
        frames in 1usize..10,
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..6),
        cut in any::<prop::sample::Index>(),
        do_cut in any::<bool>(),
    ) {
        let mut bytes = valid_message(frames).encode_to_vec();
        for (at, x) in flips {
            let i = at.index(bytes.len());
            bytes[i] ^= x;
        }
        if do_cut {
            bytes.truncate(cut.index(bytes.len() + 1));
        }
        check_bytes(&bytes);
    }

    #[test]
    fn arbitrary_messages_validate_consistently_2048_cases(msg in message()) {
        let bytes = msg.encode_to_vec();
        let accepted = check_bytes(&bytes);
        // Direct validation agrees with the decoded path.
        let k = known();
        prop_assert_eq!(validate_trajectory(msg, &expectations(&k)).is_ok(), accepted);
    }

    #[test]
    fn shaped_messages_accept_exactly_the_finite_ones_2048_cases(msg in shaped_message()) {
        let all_finite = msg
            .observations
            .iter()
            .chain(&msg.actions)
            .chain(&msg.log_probs)
            .chain(&msg.info)
            .all(|x| x.is_finite());
        let k = known();
        let r = validate_trajectory(msg, &expectations(&k));
        prop_assert_eq!(r.is_ok(), all_finite);
        if let Ok(v) = r {
            assert_invariants(&v);
        }
    }

    #[test]
    fn arbitrary_chunks_never_panic_2048_cases(
        chunks in proptest::collection::vec(
            (0u64..4, 0u32..4, 0u32..4, prop_oneof![0u64..5000, any::<u64>()], any::<u32>(),
             proptest::collection::vec(any::<u8>(), 0..64)),
            0..12,
        )
    ) {
        let mut a = SnapshotAssembler::new();
        for (version, index, count, total_bytes, crc32, data) in chunks {
            let c = SnapshotChunk { version, index, count, total_bytes, crc32, data: Bytes::from(data) };
            if let Ok(Some(s)) = a.push(&c) {
                prop_assert_eq!(crc32fast::hash(s.bytes()), s.crc32());
                prop_assert_eq!(s.bytes().len() as u64, c.total_bytes);
            }
        }
    }
}

/// Streams of real chunks of three snapshots, in random version order, then dropped,
/// duplicated, swapped and corrupted: anything the assembler yields is bit-identical to the
/// snapshot of that version.
#[test]
fn mangled_chunk_streams_yield_only_intact_snapshots_512_cases() {
    let payloads: Vec<Vec<u8>> = (0..3u8)
        .map(|v| {
            (0..(5usize << 19) + v as usize * 1000)
                .map(|i| (i as u8) ^ v.wrapping_mul(37))
                .collect()
        })
        .collect();
    let chunked: Vec<Vec<SnapshotChunk>> = payloads
        .iter()
        .enumerate()
        .map(|(v, p)| chunk_snapshot(v as u64 + 1, p.clone()).unwrap())
        .collect();
    let mut runner = proptest::test_runner::TestRunner::new(config(512));
    let edit = (
        0u8..7,
        any::<prop::sample::Index>(),
        any::<prop::sample::Index>(),
        any::<u8>(),
    );
    let case = (
        proptest::collection::vec(0usize..3, 1..5),
        proptest::collection::vec(edit, 0..3),
    );
    let yielded = std::sync::atomic::AtomicU64::new(0);
    let refused = std::sync::atomic::AtomicU64::new(0);
    runner
        .run(&case, |(order, edits)| {
            let mut stream: Vec<SnapshotChunk> = order
                .iter()
                .flat_map(|&v| chunked[v].iter().cloned())
                .collect();
            for (kind, a, b, x) in edits {
                let (i, j) = (a.index(stream.len()), b.index(stream.len()));
                match kind {
                    0 => {
                        stream.remove(i);
                    }
                    1 => {
                        let c = stream[i].clone();
                        stream.insert(j, c);
                    }
                    2 => stream.swap(i, j),
                    3 => {
                        let mut d = stream[i].data.to_vec();
                        if !d.is_empty() {
                            let k = b.index(d.len());
                            d[k] ^= x | 1;
                            stream[i].data = Bytes::from(d);
                        }
                    }
                    4 => stream[i].crc32 ^= u32::from(x) | 1,
                    5 => {
                        stream[i].total_bytes = stream[i].total_bytes.wrapping_add(u64::from(x) + 1)
                    }
                    _ => stream[i].data = stream[i].data.slice(..b.index(stream[i].data.len())),
                }
                if stream.is_empty() {
                    break;
                }
            }
            let mut a = SnapshotAssembler::new();
            for c in &stream {
                match a.push(c) {
                    Ok(Some(s)) => {
                        yielded.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                        let idx = (s.version() - 1) as usize;
                        prop_assert_eq!(s.bytes(), payloads[idx].as_slice());
                    }
                    Ok(None) => {}
                    Err(_) => {
                        refused.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    }
                }
            }
            Ok(())
        })
        .unwrap();
    println!(
        "mangled chunk streams: 512 cases, {} intact snapshots yielded, {} chunks refused",
        yielded.into_inner(),
        refused.into_inner()
    );
}

/// A deterministic xorshift loop over raw bytes and over mutations of valid encodings.
/// `MAGAIL_FUZZ_INPUTS` sets the count (default 200 000).
#[test]
fn deterministic_random_bytes_loop_200k_inputs() {
    let n: u64 = std::env::var("MAGAIL_FUZZ_INPUTS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(200_000);
    let mut s = 0x9E37_79B9_7F4A_7C15u64;
    let mut next = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        s
    };
    let valid: Vec<Vec<u8>> = (1..6).map(|f| valid_message(f).encode_to_vec()).collect();
    let (mut decoded, mut accepted) = (0u64, 0u64);
    let mut buf = Vec::with_capacity(1024);
    for i in 0..n {
        buf.clear();
        if i % 2 == 0 {
            let len = (next() % 512) as usize;
            buf.extend((0..len).map(|_| next() as u8));
        } else {
            buf.extend_from_slice(&valid[(next() % valid.len() as u64) as usize]);
            for _ in 0..(next() % 4) {
                let j = (next() as usize) % buf.len();
                buf[j] ^= next() as u8;
            }
            if next() % 3 == 0 {
                let cut = (next() as usize) % (buf.len() + 1);
                buf.truncate(cut);
            }
        }
        if Trajectory::decode(buf.as_slice()).is_ok() {
            decoded += 1;
        }
        if check_bytes(&buf) {
            accepted += 1;
        }
    }
    println!(
        "deterministic fuzz: tried {n} inputs, {decoded} decoded as Trajectory, {accepted} accepted"
    );
    // The unmutated encodings are among the inputs often enough that some must pass.
    assert!(accepted > 0);
}
