//! Criterion benches of the f32 learner path's matrix products on its layer shapes (64-wide
//! layers, 512-column blocks): `gemm32::gemm` (packing-free AVX-512 kernels where the CPU has
//! them) beside matrixmultiply on the same operands (`gemm_slices`), in one run.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use magail_kernels::gemm32;
use magail_model::linalg::{Tr, gemm_slices};
use magail_model::rng::Rng;

fn products(c: &mut Criterion) {
    let mut rng = Rng::new(3);
    let mut random = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.normal() as f32).collect() };
    // (name, m, n, k, B layout): the forward W x of the first and second layers, and the
    // weight gradient dy xᵀ of the first layer over one block.
    let shapes = [
        ("forward_64x73_x512", 64, 512, 73, Tr::N),
        ("forward_64x64_x512", 64, 512, 64, Tr::N),
        ("weight_grad_64x73_k512", 64, 73, 512, Tr::T),
    ];
    eprintln!("gemm32 runs the {} on this CPU", gemm32::kernel_name());
    let mut group = c.benchmark_group("f32_products");
    for (name, m, n, k, tb) in shapes {
        let a = random(m * k);
        let b = random(k * n);
        let mut out = vec![0.0f32; m * n];
        let (br, bc) = if tb == Tr::N { (k, n) } else { (n, k) };
        group.throughput(Throughput::Elements((2 * m * n * k) as u64));
        group.bench_function(format!("{name}/gemm32"), |bch| {
            bch.iter(|| gemm32::gemm(0.0, &mut out, m, n, k, &a, &b, tb))
        });
        group.bench_function(format!("{name}/matrixmultiply"), |bch| {
            bch.iter(|| gemm_slices(0.0, &mut out, m, n, 1.0, &a, m, k, Tr::N, &b, br, bc, tb))
        });
    }
    group.finish();
}

criterion_group!(benches, products);
criterion_main!(benches);
