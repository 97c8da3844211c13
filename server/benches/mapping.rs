//! Criterion benchmarks of a full G-RL action mapping (coordinates at P → transport to L →
//! exp at L), the hot path of every `Act`. Run with `cargo bench -p grl-server`.
//!
//! `previous_action` local bases make every step transport to a new L, so the benchmark pays
//! the transport and, for SPD, the factorisation of each new L once (as a real rollout does).

use criterion::{BatchSize, Criterion, black_box, criterion_group, criterion_main};
use grl_manifold::{Component, Manifold, Product, Spd, Sphere3};
use grl_server::parameterization::{ActionMap, ComponentParam, LocalBase};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn grl_map(c: &mut Criterion, name: &str, component: Component, x: Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let p = component.random_point(&mut rng);
    let l0 = component.random_point(&mut rng);
    let map = ActionMap::new(
        Product::new(vec![component]),
        vec![ComponentParam::Grl { base: p.clone(), local: LocalBase::PreviousAction { initial: Some(l0) } }],
    )
    .unwrap();
    let mut g = c.benchmark_group("grl_mapping");
    // A fresh episode per iteration: L0 ≠ P, so transport and exp both do real work.
    g.bench_function(name, |b| {
        b.iter_batched_ref(
            || map.start_episode(),
            |bases| map.map(black_box(&x), bases, None).unwrap(),
            BatchSize::SmallInput,
        )
    });
    let fixed =
        ActionMap::new(Product::new(vec![component]), vec![ComponentParam::Grl { base: p, local: LocalBase::Fixed }])
            .unwrap();
    let mut bases = fixed.start_episode();
    g.bench_function(format!("{name}_fixed_local_base"), |b| {
        b.iter(|| fixed.map(black_box(&x), &mut bases, None).unwrap())
    });
    g.finish();
}

fn benches(c: &mut Criterion) {
    grl_map(c, "s3", Component::Sphere3(Sphere3), vec![0.1, -0.2, 0.3]);
    grl_map(c, "spd3", Component::Spd(Spd::new(3)), vec![0.1, -0.2, 0.3, 0.05, 0.0, -0.1]);
}

criterion_group!(all, benches);
criterion_main!(all);
