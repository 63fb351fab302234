//! Would fusing the write-mode backward's slot loops pay? `MemoryModule::backward_seq` sweeps
//! each memory's slots in three loops per step; the last loop of step t (the read's and the
//! write's gradients into dL/dM) and the first of step t − 1 (the slot update's backward) both
//! touch every slot of dL/dM, so they could be one sweep with the same arithmetic in the same
//! order (same bits). This times the two orders on the loops' own code (`linalg::dot`, `axpy`)
//! at the quick local memory (k = 500 slots) and the quick global build (k = 2 000), l = 64,
//! alternated over rounds, and checks that both give the same bits.
//!
//!   cargo run --release -p magail-bench --example slot_loops [ROUNDS]
use magail_model::linalg::{axpy, dot};
use magail_model::rng::Rng;
use std::time::Instant;

/// Step t's last loop: dq += dα̃_j M_j; dM_j += dα̃_j q + α_j dm.
struct ReadBackward<'a> {
    mem: &'a [f64],
    alpha: &'a [f64],
    dscores: &'a [f64],
    q: &'a [f64],
    dm: &'a [f64],
}

/// Step t − 1's first loop: dα_j = m̀ · dM_j − M_j · dM_j; dm̀ += α_j dM_j; dM_j *= 1 − α_j.
struct WriteBackward<'a> {
    mem: &'a [f64],
    alpha: &'a [f64],
    mw: &'a [f64],
}

fn read_slot(r: &ReadBackward, j: usize, l: usize, dmj: &mut [f64], dq: &mut [f64]) {
    axpy(r.dscores[j], &r.mem[j * l..(j + 1) * l], dq);
    axpy(r.dscores[j], r.q, dmj);
    axpy(r.alpha[j], r.dm, dmj);
}

fn write_slot(w: &WriteBackward, j: usize, l: usize, dmj: &mut [f64], dmw: &mut [f64]) -> f64 {
    let d = dot(w.mw, dmj) - dot(&w.mem[j * l..(j + 1) * l], dmj);
    axpy(w.alpha[j], dmj, dmw);
    let keep = 1.0 - w.alpha[j];
    dmj.iter_mut().for_each(|v| *v *= keep);
    d
}

#[inline(never)]
fn separate(r: &ReadBackward, w: &WriteBackward, l: usize, dmem: &mut [f64], out: &mut Out) {
    for (j, dmj) in dmem.chunks_exact_mut(l).enumerate() {
        read_slot(r, j, l, dmj, &mut out.dq);
    }
    for (j, dmj) in dmem.chunks_exact_mut(l).enumerate() {
        out.dalpha[j] = write_slot(w, j, l, dmj, &mut out.dmw);
    }
}

#[inline(never)]
fn fused(r: &ReadBackward, w: &WriteBackward, l: usize, dmem: &mut [f64], out: &mut Out) {
    for (j, dmj) in dmem.chunks_exact_mut(l).enumerate() {
        read_slot(r, j, l, dmj, &mut out.dq);
        out.dalpha[j] = write_slot(w, j, l, dmj, &mut out.dmw);
    }
}

type Order = fn(&ReadBackward, &WriteBackward, usize, &mut [f64], &mut Out);

struct Out {
    dq: Vec<f64>,
    dmw: Vec<f64>,
    dalpha: Vec<f64>,
}

fn bits(out: &Out, dmem: &[f64]) -> Vec<u64> {
    [&out.dq, &out.dmw, &out.dalpha, &dmem.to_vec()]
        .iter()
        .flat_map(|v| v.iter().map(|x| x.to_bits()))
        .collect()
}

fn main() {
    let rounds: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let l = 64;
    println!("slot loops of one write-mode backward step, l = {l}, best of {rounds} rounds (µs)");
    for k in [500usize, 2000] {
        let mut rng = Rng::new(k as u64);
        let mut v = |n: usize, scale: f64| -> Vec<f64> {
            (0..n).map(|_| scale * rng.range(-1.0, 1.0)).collect()
        };
        let (mem_t, mem_p, dmem0) = (v(l * k, 1.0), v(l * k, 1.0), v(l * k, 1.0));
        let (alpha_t, dscores, alpha_p) = (v(k, 1.0 / k as f64), v(k, 1.0), v(k, 1.0 / k as f64));
        let (q, dm, mw) = (v(l, 1.0), v(l, 1.0), v(l, 1.0));
        let alpha_t: Vec<f64> = alpha_t.iter().map(|a| a.abs()).collect();
        let alpha_p: Vec<f64> = alpha_p.iter().map(|a| a.abs()).collect();
        let r = ReadBackward {
            mem: &mem_t,
            alpha: &alpha_t,
            dscores: &dscores,
            q: &q,
            dm: &dm,
        };
        let w = WriteBackward {
            mem: &mem_p,
            alpha: &alpha_p,
            mw: &mw,
        };
        let reps = 2_000_000 / k;
        let mut best = [f64::INFINITY; 2];
        let mut results: [Option<Vec<u64>>; 2] = [None, None];
        for _ in 0..rounds {
            let orders: [Order; 2] = [separate, fused];
            for (which, f) in orders.into_iter().enumerate() {
                let mut dmem = dmem0.clone();
                let mut out = Out {
                    dq: vec![0.0; l],
                    dmw: vec![0.0; l],
                    dalpha: vec![0.0; k],
                };
                let started = Instant::now();
                for _ in 0..reps {
                    dmem.copy_from_slice(&dmem0);
                    f(&r, &w, l, &mut dmem, &mut out);
                }
                let each = started.elapsed().as_secs_f64() / reps as f64;
                best[which] = best[which].min(each * 1e6);
                results[which] = Some(bits(&out, &dmem));
            }
        }
        assert_eq!(
            results[0], results[1],
            "the fused loop must give the same bits"
        );
        println!(
            "k = {k:5}: separate {:8.1}, fused {:8.1}, separate / fused {:.3} (same bits)",
            best[0],
            best[1],
            best[0] / best[1]
        );
    }
}
