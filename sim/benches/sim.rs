//! Criterion benches of the simulator's inner loop: one frame with the features observation,
//! one frame with the camera raster.

use criterion::{Criterion, criterion_group, criterion_main};
use magail_sim::{Action, Env, N_FEATURES, SimConfig};

fn frames(c: &mut Criterion) {
    let mut env = Env::new(SimConfig::default(), 1).expect("env");
    let action = Action::new(0.0, 0.25, 0.0).expect("action");
    let mut f = [0.0f32; N_FEATURES];
    c.bench_function("frame_features_20_cars", |b| {
        b.iter(|| {
            if env.done() {
                env.reset(1);
            }
            env.features(&mut f);
            env.step(action).expect("step");
        })
    });
    let mut img = vec![0.0f32; env.camera_len()];
    c.bench_function("frame_camera_20_cars", |b| {
        b.iter(|| {
            if env.done() {
                env.reset(1);
            }
            env.render_camera(&mut img).expect("render");
            env.step(action).expect("step");
        })
    });
}

criterion_group!(benches, frames);
criterion_main!(benches);
