//! Criterion benchmarks of the manifold kernels: S³ exp/log/transport, SPD(3)
//! exp/log/transport/dist, and the fused G-RL map `exp_transported_coords` (coordinates at P →
//! transport to L → exp at L). Run with `cargo bench -p grl-manifold`.

use criterion::{Criterion, black_box, criterion_group, criterion_main};
use grl_manifold::{Manifold, Spd, Sphere3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn sphere(c: &mut Criterion) {
    let m = Sphere3;
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let x = m.random_point(&mut rng);
    let y = m.random_point(&mut rng).to_hemisphere_of(&x);
    let v = m.random_tangent(&x, 0.5, &mut rng);
    let mut g = c.benchmark_group("s3");
    g.bench_function("exp", |b| b.iter(|| m.exp(black_box(&x), black_box(&v))));
    g.bench_function("log", |b| b.iter(|| m.log(black_box(&x), black_box(&y))));
    g.bench_function("transport", |b| b.iter(|| m.transport(black_box(&x), black_box(&y), black_box(&v))));
    g.bench_function("dist", |b| b.iter(|| m.dist(black_box(&x), black_box(&y))));
    let c = [0.1, -0.2, 0.3];
    g.bench_function("grl_map", |b| b.iter(|| m.exp_transported_coords(black_box(&x), black_box(&y), black_box(&c))));
    g.finish();
}

fn spd3(c: &mut Criterion) {
    let m = Spd::new(3);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let x = m.random_point(&mut rng);
    let y = m.random_point(&mut rng);
    let v = m.random_tangent(&x, 0.5, &mut rng);
    // Warm the cached square roots of the bases, as a long-lived base P or L has them.
    let _ = (x.sqrt(), y.sqrt());
    let mut g = c.benchmark_group("spd3");
    g.bench_function("exp", |b| b.iter(|| m.exp(black_box(&x), black_box(&v))));
    g.bench_function("log", |b| b.iter(|| m.log(black_box(&x), black_box(&y))));
    g.bench_function("transport", |b| b.iter(|| m.transport(black_box(&x), black_box(&y), black_box(&v))));
    g.bench_function("dist", |b| b.iter(|| m.dist(black_box(&x), black_box(&y))));
    let c = [0.1, -0.2, 0.3, 0.05, 0.0, -0.1];
    g.bench_function("grl_map", |b| b.iter(|| m.exp_transported_coords(black_box(&x), black_box(&y), black_box(&c))));
    g.bench_function("grl_map_fixed_base", |b| {
        b.iter(|| m.exp_transported_coords(black_box(&x), black_box(&x), black_box(&c)))
    });
    g.finish();
}

criterion_group!(benches, sphere, spd3);
criterion_main!(benches);
