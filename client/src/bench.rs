//! `grl-client bench`: round-trip latency and throughput of `Act` beside an empty `Echo` on the
//! same transport, measured in the same run, so the ratio shows what the G-RL work and the
//! session bookkeeping add over the transport's own floor.

use crate::{ClientResult, GrlClient};
use grl_proto::v1 as pb;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Latency and throughput of one operation.
#[derive(Debug, Clone, Copy)]
pub struct Measurement {
    /// Median round trip with one call in flight.
    pub p50: Duration,
    /// 99th percentile round trip with one call in flight.
    pub p99: Duration,
    /// Calls per second with `concurrency` calls in flight.
    pub throughput: f64,
}

/// What to measure.
#[derive(Debug, Clone, Copy)]
pub struct BenchPlan {
    /// Sequential calls for the latency percentiles (after `warmup`).
    pub requests: usize,
    /// Calls made and discarded first.
    pub warmup: usize,
    /// Tasks calling at once for the throughput figure.
    pub concurrency: usize,
    /// Calls per task for the throughput figure.
    pub throughput_requests: usize,
}

/// An external session over one S³ component with G-RL and `previous_action` local base, so
/// every `Act` transports to a new L and maps with exp there.
#[must_use]
pub fn s3_external_spec() -> pb::SessionSpec {
    use crate::spec;
    pb::SessionSpec {
        name: "bench-s3-grl".into(),
        action_space: vec![pb::ComponentSpec {
            manifold: Some(spec::sphere3()),
            parameterization: Some(spec::grl_previous_action(None)),
        }],
        learner: Some(spec::external()),
        ..Default::default()
    }
}

/// What a bench worker calls.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Call {
    Echo,
    Act,
}

/// One worker: for `Act`, its own long episode, each call the next step.
struct Worker {
    call: Call,
    session: String,
    episode: String,
    step: u32,
}

impl Worker {
    fn new(call: Call, session: &str) -> Self {
        Worker { call, session: session.to_string(), episode: String::new(), step: 0 }
    }

    async fn call<C: GrlClient>(&mut self, c: &C) -> ClientResult<()> {
        if self.call == Call::Echo {
            return c.echo(pb::EchoRequest { payload: Vec::new() }).await.map(|_| ());
        }
        let x = 0.01 * f64::from(self.step % 7);
        let r = c
            .act(pb::ActRequest {
                session_id: self.session.clone(),
                episode_id: self.episode.clone(),
                step: self.step,
                tangent_action: vec![x, -x, 0.5 * x],
                ..Default::default()
            })
            .await?;
        self.episode = r.episode_id;
        self.step += 1;
        Ok(())
    }
}

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    sorted[((sorted.len() as f64 - 1.0) * p).round() as usize]
}

async fn measure<C: GrlClient + 'static>(
    c: &Arc<C>,
    plan: BenchPlan,
    call: Call,
    session: &str,
) -> ClientResult<Measurement> {
    // Latency: one call in flight.
    let mut w = Worker::new(call, session);
    for _ in 0..plan.warmup {
        w.call(&**c).await?;
    }
    let mut samples = Vec::with_capacity(plan.requests);
    for _ in 0..plan.requests {
        let t = Instant::now();
        w.call(&**c).await?;
        samples.push(t.elapsed());
    }
    samples.sort_unstable();
    // Throughput: `concurrency` workers at once.
    let mut tasks = tokio::task::JoinSet::new();
    let start = Instant::now();
    for _ in 0..plan.concurrency {
        let (c, mut w) = (c.clone(), Worker::new(call, session));
        tasks.spawn(async move {
            for _ in 0..plan.throughput_requests {
                w.call(&*c).await?;
            }
            ClientResult::Ok(())
        });
    }
    while let Some(r) = tasks.join_next().await {
        r.map_err(|e| crate::ClientError::Transport(format!("bench task: {e}")))??;
    }
    let throughput = (plan.concurrency * plan.throughput_requests) as f64 / start.elapsed().as_secs_f64();
    Ok(Measurement { p50: percentile(&samples, 0.5), p99: percentile(&samples, 0.99), throughput })
}

/// Measures `Echo` (empty payload), then `Act` on a fresh S³ G-RL session (each worker its own
/// long episode). Returns (echo, act).
pub async fn echo_vs_act<C: GrlClient + 'static>(
    c: Arc<C>,
    plan: BenchPlan,
) -> ClientResult<(Measurement, Measurement)> {
    let echo = measure(&c, plan, Call::Echo, "").await?;
    let session = c
        .create_session(pb::CreateSessionRequest { spec: Some(s3_external_spec()) })
        .await?
        .session
        .map(|s| s.session_id)
        .unwrap_or_default();
    let act = measure(&c, plan, Call::Act, &session).await?;
    c.close_session(pb::CloseSessionRequest { session_id: session }).await?;
    Ok((echo, act))
}

/// One line of the results table.
#[must_use]
pub fn format_row(transport: &str, echo: &Measurement, act: &Measurement) -> String {
    let us = |d: Duration| d.as_secs_f64() * 1e6;
    format!(
        "| {transport:<8} | {:>8.1} | {:>8.1} | {:>10.0} | {:>8.1} | {:>8.1} | {:>10.0} | {:>5.2}× | {:>5.2}× | {:>5.2}× |",
        us(echo.p50),
        us(echo.p99),
        echo.throughput,
        us(act.p50),
        us(act.p99),
        act.throughput,
        us(act.p50) / us(echo.p50),
        us(act.p99) / us(echo.p99),
        echo.throughput / act.throughput,
    )
}

/// The table's header.
pub const TABLE_HEADER: &str = "| transport | echo p50 µs | echo p99 µs | echo calls/s | act p50 µs | act p99 µs | act calls/s | p50 ratio | p99 ratio | throughput ratio |\n|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|";
