//! Criterion benchmarks of the operator's metrics (`grl_server::metrics`): what one answered RPC
//! costs the transport that counts it, and what one scrape costs with a full server (1024
//! sessions, every RPC series in use). Run with
//! `cargo bench -p grl-server --bench metrics --profile test` (the test profile reuses the test
//! build's dependencies).

use criterion::{Criterion, black_box, criterion_group, criterion_main};
use grl_proto::keys::Op;
use grl_proto::{StatusCode, spec, v1 as pb};
use grl_server::engine::{Engine, EngineConfig};
use grl_server::limits::Limits;
use grl_server::metrics::{self, RpcMetrics, Sources, Transport};
use grl_server::pool::{PoolConfig, ServicePool};
use grl_server::service::GrlService;
use std::sync::Arc;
use std::time::Duration;

fn observe(c: &mut Criterion) {
    let m = RpcMetrics::new();
    let mut g = c.benchmark_group("metrics");
    g.bench_function("rpc_observe", |b| {
        b.iter(|| {
            m.observe(
                black_box(Transport::Grpc),
                black_box(Some(Op::Act)),
                black_box(StatusCode::Ok),
                black_box(Duration::from_micros(80)),
            )
        })
    });
    g.finish();
}

fn scrape(c: &mut Criterion) {
    let limits = Limits { max_sessions: 1024, max_sessions_per_owner: 1024, ..Limits::default() };
    let engine = Arc::new(Engine::new(EngineConfig { limits, ..EngineConfig::default() }));
    for i in 0..1024 {
        let spec = spec::wahba_cmaes(&format!("bench-{i}"), 4, i);
        engine.create_session(pb::CreateSessionRequest { spec: Some(spec) }).unwrap();
    }
    let rpc = Arc::new(RpcMetrics::new());
    for transport in [Transport::Grpc, Transport::Zenoh] {
        for op in Op::ALL {
            for code in [StatusCode::Ok, StatusCode::NotFound, StatusCode::Unavailable] {
                rpc.observe(transport, Some(op), code, Duration::from_micros(100));
            }
        }
    }
    let pool = Arc::new(ServicePool::new(&PoolConfig::default()));
    let registry = metrics::registry(Sources { rpc, engine, pool, recorder: None });
    let bytes = metrics::render(&registry).unwrap().len();
    let mut g = c.benchmark_group("metrics");
    g.sample_size(20);
    g.bench_function(format!("scrape_1024_sessions_{}_kib", bytes / 1024), |b| {
        b.iter(|| metrics::render(black_box(&registry)).unwrap())
    });
    g.finish();
}

criterion_group!(benches, observe, scrape);
criterion_main!(benches);
