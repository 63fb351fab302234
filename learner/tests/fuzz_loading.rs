//! Robustness of everything loaded from disk (issue #7): learner checkpoints, policy
//! snapshots and demo files, fed random bytes and mutations of valid files (bit flips, byte
//! overwrites, truncations, extensions, edits of the safetensors header length). Nothing may
//! panic; a mutated checkpoint is either refused or decodes to exactly the original state
//! (mutations of unprotected padding are harmless).
//!
//! A seeded loop (xoshiro, so the inputs are the same on every run) tries
//! `MAGAIL_FUZZ_INPUTS` inputs per format (default 5000 in CI) and prints the counts:
//! `MAGAIL_FUZZ_INPUTS=50000 cargo test -p magail-learner --test fuzz_loading -- --nocapture`.

#![allow(clippy::unwrap_used)]

use magail_learner::checkpoint;
use magail_learner::config::{Algo, TrainConfig};
use magail_learner::gail::GailState;
use magail_model::Rng;
use magail_model::nets::Policy;
use magail_model::snapshot::Snapshot;
use magail_sim::demo::{DemoSet, generate};

fn inputs() -> usize {
    std::env::var("MAGAIL_FUZZ_INPUTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5000)
}

/// The `k`-th input derived from `valid`: random bytes, or one of several mutations.
fn mutate(valid: &[u8], rng: &mut Rng) -> Vec<u8> {
    let mut b = valid.to_vec();
    match rng.below(7) {
        0 => {
            let n = rng.below(4096);
            return (0..n).map(|_| rng.next_u64() as u8).collect();
        }
        1 => {
            for _ in 0..1 + rng.below(4) {
                let i = rng.below(b.len());
                b[i] ^= 1 << rng.below(8);
            }
        }
        2 => {
            for _ in 0..1 + rng.below(16) {
                let i = rng.below(b.len());
                b[i] = rng.next_u64() as u8;
            }
        }
        3 => b.truncate(rng.below(b.len())),
        4 => b.extend((0..1 + rng.below(64)).map(|_| rng.next_u64() as u8)),
        5 => {
            // The safetensors header length (first 8 bytes, little endian), set to anything.
            let claims = match rng.below(3) {
                0 => rng.next_u64(),
                1 => rng.below(b.len() + 16) as u64,
                _ => 1_000_000_000_000,
            };
            let k = 8.min(b.len());
            b[..k].copy_from_slice(&claims.to_le_bytes()[..k]);
        }
        _ => {
            // Edits inside the header only (JSON: names, shapes, offsets, metadata).
            let header = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
            for _ in 0..1 + rng.below(3) {
                let i = 8 + rng.below(header.min(b.len() - 8));
                b[i] = b"0123456789,:[]{}\"e-"[rng.below(19)];
            }
        }
    }
    b
}

fn tiny_state() -> (GailState, TrainConfig) {
    let cfg = TrainConfig::preset("tiny")
        .unwrap()
        .for_algo(Algo::MaGail, false, false, false);
    let mut s = GailState::new(Policy::<f64>::new(&cfg.model), &cfg);
    s.iteration = 5;
    s.version = 6;
    (s, cfg)
}

#[test]
fn checkpoints_from_random_and_mutated_bytes_never_panic() {
    let (state, cfg) = tiny_state();
    let valid = checkpoint::encode(&state).unwrap();
    let mut rng = Rng::new(0xC4EC);
    let (mut refused, mut harmless) = (0usize, 0usize);
    let n = inputs();
    for _ in 0..n {
        let bytes = mutate(&valid, &mut rng);
        match checkpoint::decode(&bytes, &cfg) {
            Err(e) => {
                assert!(!e.to_string().is_empty());
                refused += 1;
            }
            Ok(_) => {
                // Only a mutation the payload does not depend on can pass: same state.
                checkpoint::same_state(&bytes, &valid)
                    .unwrap_or_else(|e| panic!("a mutated checkpoint decoded to other state: {e}"));
                harmless += 1;
            }
        }
    }
    println!("checkpoints: {n} inputs, {refused} refused, {harmless} harmless mutations accepted");
    assert!(refused > n / 2);
}

#[test]
fn snapshots_from_random_and_mutated_bytes_never_panic() {
    let (state, _) = tiny_state();
    let valid = Snapshot::from_policy(&state.policy, 2)
        .into_f32()
        .to_bytes()
        .unwrap();
    let mut rng = Rng::new(0x5AA9);
    let (mut refused, mut loaded) = (0usize, 0usize);
    let n = inputs();
    for _ in 0..n {
        let bytes = mutate(&valid, &mut rng);
        match Snapshot::from_bytes(&bytes).and_then(|s| s.load_policy::<f32>()) {
            Err(_) => refused += 1,
            Ok(p) => {
                assert_eq!(p.config(), state.policy.config());
                loaded += 1;
            }
        }
    }
    println!("snapshots: {n} inputs, {refused} refused, {loaded} loaded");
    assert!(refused > n / 2);
}

#[test]
fn demo_files_from_random_and_mutated_bytes_never_panic() {
    let cfg = TrainConfig::preset("tiny").unwrap();
    let set = generate(&cfg.sim, &magail_sim::Style::ALL, 1, 7, |_| {}).unwrap();
    let valid = set.to_bytes();
    let mut rng = Rng::new(0xDE30);
    let (mut refused, mut loaded) = (0usize, 0usize);
    let n = inputs();
    for _ in 0..n {
        // Demo files are not safetensors; the header mutations still edit their first bytes.
        let bytes = mutate(&valid, &mut rng);
        match std::panic::catch_unwind(|| DemoSet::from_bytes(&bytes, "fuzz")) {
            Ok(Err(_)) => refused += 1,
            Ok(Ok(d)) => {
                assert_eq!(d.meta.sim, set.meta.sim);
                loaded += 1;
            }
            Err(_) => panic!("DemoSet::from_bytes panicked"),
        }
    }
    println!("demo files: {n} inputs, {refused} refused, {loaded} loaded");
    assert!(refused > n / 2);
}
