//! `grl bench --routing N,N,...`: `Act` over Zenoh with N servers behind one router, each
//! holding one session, to show that a per-session call reaches its owner alone however many
//! servers there are ("Owner-routed sessions" in `grl_server::transport::zenoh`).
//!
//! One process, loopback only: a bare Zenoh router (a session in router mode, no G-RL service),
//! N servers (each an [`Engine`] served by the Zenoh transport on its own service pool, as a
//! peer connected to the router) and one client connected to the router. The sessions are
//! created in process on each engine (as a gRPC create would), so each server owns exactly one;
//! the client then calls `Act` on them in turn, one call in flight. Every server counts the Zenoh
//! queries it answers ([`RpcMetrics`]); their sum over the calls made is the deliveries per call
//! (1 when routed to the owner alone; N when every query reaches every server, as before owner
//! routing).

use crate::bench::{Call, Worker, percentile, s3_external_spec};
use grl_client::GrlClient;
use grl_client::zenoh::ZenohClient;
use grl_proto::v1 as pb;
use grl_server::engine::{Engine, EngineConfig};
use grl_server::metrics::RpcMetrics;
use grl_server::pool::{PoolConfig, ServicePool};
use grl_server::service::GrlService;
use grl_server::transport::Served;
use grl_server::transport::zenoh::{self as zenoh_transport, ZenohServer, ZenohSettings};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// One row: `servers` servers behind the router.
#[derive(Debug, Clone, Copy)]
pub struct RoutingRow {
    /// Servers behind the router.
    pub servers: usize,
    /// `Act` calls measured.
    pub calls: usize,
    /// Median round trip, one call in flight.
    pub p50: Duration,
    /// 99th percentile round trip.
    pub p99: Duration,
    /// Queries the servers answered during the measured calls, per call (all codes).
    pub deliveries_per_call: f64,
}

/// The header of [`format_routing_row`]'s table.
pub const ROUTING_TABLE_HEADER: &str =
    "| servers | act calls | act p50 µs | act p99 µs | deliveries per call |\n|---:|---:|---:|---:|---:|";

/// One Markdown row of `row`.
#[must_use]
pub fn format_routing_row(row: &RoutingRow) -> String {
    format!(
        "| {} | {} | {:.1} | {:.1} | {:.2} |",
        row.servers,
        row.calls,
        row.p50.as_secs_f64() * 1e6,
        row.p99.as_secs_f64() * 1e6,
        row.deliveries_per_call
    )
}

/// A server of the bench: its engine, its transport and its counters.
struct BenchServer {
    engine: Arc<Engine>,
    zenoh: ZenohServer,
    metrics: Arc<RpcMetrics>,
}

impl BenchServer {
    /// Every call this server answered (between two readings only `Act`s are made).
    fn answered(&self) -> u64 {
        self.metrics.total()
    }
}

/// Measures `calls` sequential `Act`s (after `warmup`) spread over `servers` sessions, one per
/// server.
///
/// # Errors
///
/// When a server or the router cannot start, a session is never reached, or a call fails.
pub async fn routing_row(servers: usize, calls: usize, warmup: usize) -> anyhow::Result<RoutingRow> {
    anyhow::ensure!((1..=64).contains(&servers), "--routing takes 1..=64 servers, not {servers}");
    let router = zenoh_transport::open(&ZenohSettings {
        mode: "router".into(),
        listen: vec!["tcp/127.0.0.1:0".into()],
        ..ZenohSettings::default()
    })
    .await?;
    let peer = ZenohSettings { mode: "peer".into(), connect: router.locators().to_vec(), ..ZenohSettings::default() };
    let mut fleet = Vec::with_capacity(servers);
    for _ in 0..servers {
        let engine = Arc::new(Engine::new(EngineConfig::default()));
        let metrics = Arc::new(RpcMetrics::new());
        let pool = Arc::new(ServicePool::new(&PoolConfig::default()));
        let served =
            Served::on_pool(Arc::clone(&engine) as Arc<dyn GrlService>, pool).with_metrics(Some(Arc::clone(&metrics)));
        let zenoh = zenoh_transport::start(served, &peer).await?;
        fleet.push(BenchServer { engine, zenoh, metrics });
    }
    let mut sessions = Vec::with_capacity(servers);
    for s in &fleet {
        let created = s.engine.create_session(pb::CreateSessionRequest { spec: Some(s3_external_spec()) })?;
        sessions.push(created.session.map(|s| s.session_id).unwrap_or_default());
    }
    let client = ZenohClient::connect(router.locators()).await?.with_timeout(Duration::from_secs(5));
    // Every session routed to its server (declared, and the declaration at the router).
    let deadline = Instant::now() + Duration::from_secs(20);
    for (s, id) in fleet.iter().zip(&sessions) {
        while s.zenoh.routed_sessions() < 1
            || client.get_session(pb::GetSessionRequest { session_id: id.clone() }).await.is_err()
        {
            anyhow::ensure!(Instant::now() < deadline, "session {id} was never routed to its server");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    let mut workers: Vec<Worker> = sessions.iter().map(|id| Worker::new(Call::Act, id)).collect();
    for i in 0..warmup {
        workers[i % servers].call(&client).await?;
    }
    let before: u64 = fleet.iter().map(BenchServer::answered).sum();
    let mut samples = Vec::with_capacity(calls);
    for i in 0..calls {
        let t = Instant::now();
        workers[i % servers].call(&client).await?;
        samples.push(t.elapsed());
    }
    let after: u64 = fleet.iter().map(BenchServer::answered).sum();
    samples.sort_unstable();
    client.close().await?;
    for s in fleet {
        s.zenoh.close().await?;
    }
    drop(router);
    Ok(RoutingRow {
        servers,
        calls,
        p50: percentile(&samples, 0.5),
        p99: percentile(&samples, 0.99),
        deliveries_per_call: (after - before) as f64 / calls.max(1) as f64,
    })
}
