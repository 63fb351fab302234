//! The simulator's hot path never allocates: stepping, observing and rendering after a reset
//! only write into buffers sized at construction. A counting global allocator checks it.
#![allow(unsafe_code)] // a GlobalAlloc wrapper is unsafe by definition; it only counts.

use magail_sim::{Env, Expert, N_FEATURES, SimConfig, Style};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);
thread_local! {
    // Only the test's own thread is counted: the test harness's threads may allocate meanwhile.
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

fn counting() -> bool {
    COUNTING.try_with(Cell::get).unwrap_or(false)
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if counting() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: forwards the caller's layout to the system allocator unchanged.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if counting() {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        // SAFETY: as for `alloc`/`dealloc`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn step_features_camera_and_expert_do_not_allocate() {
    let mut env = Env::new(SimConfig::default(), 4).expect("env");
    let mut expert = Expert::new(Style::Aggressive, &env, 4);
    let mut features = [0.0f32; N_FEATURES];
    let mut camera = vec![0.0f32; env.camera_len()];
    COUNTING.with(|c| c.set(true));
    while !env.done() {
        env.features(&mut features);
        env.render_camera(&mut camera).expect("render");
        let a = expert.act(&env);
        env.step(a).expect("step");
    }
    COUNTING.with(|c| c.set(false));
    assert_eq!(
        ALLOCS.load(Ordering::SeqCst),
        0,
        "allocations during a 500-frame episode"
    );
    assert_eq!(env.frame(), 500);
}
