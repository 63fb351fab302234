//! Two threads taking the halves of many small consecutive phases — a global-memory build's
//! lockstep steps — without parking between them.
//!
//! Why: a quick build step is ≈ 0.4 ms of work in four fork–joins. With `rayon::join` the idle
//! worker parks between them, and waking it costs about what the half it was woken for saves:
//! a quick build on two threads measured 1.08× one thread, with 15 % of its samples in the
//! scheduler (BENCHMARKS.md, session 28). Here the second thread stays for the whole build and
//! spins between halves.
//!
//! Invariants: [`Pair::join`] returns only after both halves have run, on whichever thread;
//! the caller never waits for a half the helper has not taken (it takes the half back and runs
//! it itself), so a helper that never starts — the pool's other workers busy, or one thread —
//! costs nothing but the compare-and-swap. Which thread runs a half never changes its result.

use std::any::Any;
use std::cell::UnsafeCell;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};

const EMPTY: u8 = 0;
const OFFERED: u8 = 1;
const TAKEN: u8 = 2;
const DONE: u8 = 3;

/// A half offered to the helper: a pointer to a [`StackJob`] on the caller's stack and the
/// function that runs it.
#[derive(Clone, Copy)]
struct JobRef {
    data: *const (),
    execute: unsafe fn(*const ()),
}

struct Shared {
    state: AtomicU8,
    job: UnsafeCell<Option<JobRef>>,
    panic: Mutex<Option<Box<dyn Any + Send>>>,
    exit: AtomicBool,
}

// SAFETY: `job` is written only by the caller while `state` is EMPTY (before it publishes
// OFFERED with Release) and read only by the helper after it moved `state` from OFFERED to
// TAKEN with Acquire; the job it points to is `Send` (see `Pair::join`).
#[allow(unsafe_code)]
unsafe impl Sync for Shared {}

/// The second half of a [`Pair::join`]: the closure and, once it ran, its result.
struct StackJob<B, R> {
    f: UnsafeCell<Option<B>>,
    result: UnsafeCell<Option<R>>,
}

/// Runs the [`StackJob`] behind `data` (once: a second call finds no closure).
///
/// # Safety
/// `data` points to a live `StackJob<B, R>` that no other thread touches during the call.
#[allow(unsafe_code)]
unsafe fn execute<B: FnOnce() -> R, R>(data: *const ()) {
    // SAFETY: the caller's contract.
    let job = unsafe { &*data.cast::<StackJob<B, R>>() };
    // SAFETY: exclusive access for the duration of the call (the caller's contract).
    if let Some(f) = unsafe { (*job.f.get()).take() } {
        let r = f();
        // SAFETY: as above.
        unsafe { *job.result.get() = Some(r) };
    }
}

/// A pair of threads for one stretch of phases (see [`with_pair`]).
pub(crate) struct Pair<'a> {
    shared: Option<&'a Shared>,
}

impl Pair<'_> {
    /// Runs `a` here and `b` on the helper if it takes it, else here after `a`; returns both
    /// results. Like `rayon::join`, but the helper spins instead of parking.
    pub(crate) fn join<A, B, RA, RB>(&self, a: A, b: B) -> (RA, RB)
    where
        A: FnOnce() -> RA,
        B: FnOnce() -> RB + Send,
        RB: Send,
    {
        let Some(sh) = self.shared else {
            let ra = a();
            return (ra, b());
        };
        let job = StackJob {
            f: UnsafeCell::new(Some(b)),
            result: UnsafeCell::new(None),
        };
        let job_ref = JobRef {
            data: std::ptr::from_ref(&job).cast(),
            execute: execute::<B, RB>,
        };
        #[allow(unsafe_code)]
        // SAFETY: `state` is EMPTY (every join leaves it so), so the helper does not read `job`.
        unsafe {
            *sh.job.get() = Some(job_ref)
        };
        sh.state.store(OFFERED, Ordering::Release);
        // A panic in `a` must not unwind past `job` while the helper may be running it.
        let ra = catch_unwind(AssertUnwindSafe(a));
        let taken = sh
            .state
            .compare_exchange(OFFERED, EMPTY, Ordering::Acquire, Ordering::Acquire)
            .is_err();
        if taken {
            // It is running on the helper, which marks it DONE (Release) when finished.
            while sh.state.load(Ordering::Acquire) != DONE {
                std::hint::spin_loop();
            }
            sh.state.store(EMPTY, Ordering::Relaxed);
            let panicked = sh.panic.lock().ok().and_then(|mut p| p.take());
            if let Some(payload) = panicked {
                resume_unwind(payload);
            }
        }
        let ra = ra.unwrap_or_else(|payload| resume_unwind(payload));
        if !taken {
            #[allow(unsafe_code)]
            // SAFETY: the helper can no longer take it; `job` lives on this frame.
            unsafe {
                execute::<B, RB>(job_ref.data)
            };
        }
        // `b` ran to completion on one thread or the other, so it stored a result.
        match job.result.into_inner() {
            Some(rb) => (ra, rb),
            None => unreachable!("a joined half ran without a result"),
        }
    }
}

/// The helper's loop: take offered halves until the caller's stretch is over.
fn help(sh: &Shared) {
    loop {
        if sh.state.load(Ordering::Relaxed) == OFFERED
            && sh
                .state
                .compare_exchange(OFFERED, TAKEN, Ordering::Acquire, Ordering::Relaxed)
                .is_ok()
        {
            #[allow(unsafe_code)]
            // SAFETY: written before OFFERED was published (Release), read after TAKEN (Acquire).
            let job = unsafe { *sh.job.get() };
            if let Some(job) = job {
                #[allow(unsafe_code)]
                // SAFETY: the caller waits for DONE before its `StackJob` goes out of scope, and
                // does not touch it meanwhile.
                let run = catch_unwind(AssertUnwindSafe(|| unsafe { (job.execute)(job.data) }));
                if let Err(payload) = run
                    && let Ok(mut p) = sh.panic.lock()
                {
                    *p = Some(payload);
                }
            }
            sh.state.store(DONE, Ordering::Release);
            continue;
        }
        if sh.exit.load(Ordering::Acquire) {
            return;
        }
        std::hint::spin_loop();
    }
}

/// Runs `body` with a [`Pair`]: with `shared` and a rayon pool of two or more threads, a second
/// worker spins beside it for the whole of `body`, taking the halves its joins offer; otherwise
/// every join runs both halves on the calling thread. Call it from inside the pool (as every
/// build is), and keep other rayon work out of `body`: the helper's worker is not free for it.
pub(crate) fn with_pair<R: Send>(shared: bool, body: impl FnOnce(&Pair<'_>) -> R + Send) -> R {
    if !shared || rayon::current_num_threads() < 2 {
        return body(&Pair { shared: None });
    }
    let sh = Shared {
        state: AtomicU8::new(EMPTY),
        job: UnsafeCell::new(None),
        panic: Mutex::new(None),
        exit: AtomicBool::new(false),
    };
    let (r, ()) = rayon::join(
        || {
            // Set `exit` even if `body` panics, so the helper (if it started) returns and the
            // panic reaches the caller instead of a hang.
            struct Exit<'a>(&'a AtomicBool);
            impl Drop for Exit<'_> {
                fn drop(&mut self) {
                    self.0.store(true, Ordering::Release);
                }
            }
            let _exit = Exit(&sh.exit);
            body(&Pair { shared: Some(&sh) })
        },
        || help(&sh),
    );
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pool(threads: usize) -> rayon::ThreadPool {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool")
    }

    /// Many joins in a row: both halves always run once, their results come back in place,
    /// and writes made by either half are seen after the join — on one thread, on two, and
    /// with the pair turned off.
    #[test]
    fn every_half_runs_once_and_its_writes_are_seen_after_the_join() {
        for (threads, shared) in [(1, true), (2, true), (2, false), (3, true)] {
            let total = pool(threads).install(|| {
                with_pair(shared, |pair| {
                    let mut left = vec![0u64; 64];
                    let mut right = vec![0u64; 64];
                    let mut total = 0u64;
                    for step in 0..20_000u64 {
                        let (a, b) = pair.join(
                            || {
                                left.iter_mut().for_each(|v| *v += step);
                                step
                            },
                            || {
                                right.iter_mut().for_each(|v| *v += 2 * step);
                                2 * step
                            },
                        );
                        assert_eq!((a, b), (step, 2 * step));
                        assert_eq!(right[63], right[0]);
                        total += a + b;
                    }
                    assert_eq!(left[0] * 2, right[0]);
                    total
                })
            });
            let n = 20_000u64;
            assert_eq!(
                total,
                3 * n * (n - 1) / 2,
                "threads {threads}, shared {shared}"
            );
        }
    }

    /// The helper does take halves when a second worker is free (else the pair would only
    /// ever run serially and measure nothing). It starts once the pool's other worker wakes,
    /// so the joins go on (boundedly) until one half has run there; the caller's half lasts
    /// 20 µs, as a build's halves do, or it would take its offer back before the helper looks.
    #[test]
    fn a_free_second_worker_takes_halves() {
        let on_helper = pool(2).install(|| {
            with_pair(true, |pair| {
                let here = std::thread::current().id();
                let started = std::time::Instant::now();
                while started.elapsed() < std::time::Duration::from_secs(20) {
                    let busy = || {
                        let t = std::time::Instant::now();
                        while t.elapsed() < std::time::Duration::from_micros(20) {
                            std::hint::spin_loop();
                        }
                    };
                    if pair.join(busy, || std::thread::current().id()).1 != here {
                        return true;
                    }
                }
                false
            })
        });
        assert!(on_helper, "no half ran on the helper in 20 s");
    }

    /// A panic in either half reaches the caller (no hang), and the pool still works after.
    #[test]
    fn a_panicking_half_reaches_the_caller() {
        let p = pool(2);
        for side in [0, 1] {
            let r = p.install(|| {
                catch_unwind(AssertUnwindSafe(|| {
                    with_pair(true, |pair| {
                        for step in 0..1000 {
                            pair.join(
                                || assert!(!(side == 0 && step == 500), "left half"),
                                || assert!(!(side == 1 && step == 500), "right half"),
                            );
                        }
                    })
                }))
            });
            assert!(r.is_err(), "side {side}: the panic was lost");
        }
        assert_eq!(p.install(|| rayon::join(|| 1, || 2)), (1, 2));
    }

    /// With the pool's other worker busy the helper never starts and the caller runs every
    /// half itself, without waiting for it.
    #[test]
    fn a_busy_second_worker_leaves_every_half_to_the_caller() {
        let p = pool(2);
        let release = AtomicBool::new(false);
        p.install(|| {
            rayon::join(
                || {
                    // Keep this worker busy until the pair below is done.
                    while !release.load(Ordering::Acquire) {
                        std::hint::spin_loop();
                    }
                },
                || {
                    let n = with_pair(true, |pair| {
                        (0..1000).map(|i| pair.join(|| i, || i).1).sum::<i32>()
                    });
                    release.store(true, Ordering::Release);
                    assert_eq!(n, 999 * 1000 / 2);
                },
            )
        });
    }
}
