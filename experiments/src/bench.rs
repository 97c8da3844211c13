//! `grl-client bench`: round-trip latency and throughput of `Act` beside an empty `Echo` on the
//! same transport, measured in the same run, so the ratio shows what the G-RL work and the
//! session bookkeeping add over the transport's own floor.

use grl_client::{ClientResult, GrlClient};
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
    use grl_proto::spec;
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
    /// Also send a per-step reference (what the dashboard draws beside the action).
    reference: bool,
}

impl Worker {
    fn new(call: Call, session: &str) -> Self {
        Worker { call, session: session.to_string(), episode: String::new(), step: 0, reference: false }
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
                reference: if self.reference { vec![bench_reference(self.step)] } else { Vec::new() },
                ..Default::default()
            })
            .await?;
        self.episode = r.episode_id;
        self.step += 1;
        Ok(())
    }
}

/// The reference sent with `Act` by [`act_only`] when asked: a rotation about z that turns with
/// the step.
fn bench_reference(step: u32) -> pb::ManifoldPoint {
    let half = 0.05 * f64::from(step % 64);
    pb::ManifoldPoint {
        point: Some(pb::manifold_point::Point::Quaternion(pb::Quaternion {
            w: half.cos(),
            x: 0.0,
            y: 0.0,
            z: half.sin(),
        })),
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
    reference: bool,
) -> ClientResult<Measurement> {
    let worker = |call, session| Worker { reference, ..Worker::new(call, session) };
    // Latency: one call in flight.
    let mut w = worker(call, session);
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
        let (c, mut w) = (c.clone(), worker(call, session));
        tasks.spawn(async move {
            for _ in 0..plan.throughput_requests {
                w.call(&*c).await?;
            }
            ClientResult::Ok(())
        });
    }
    while let Some(r) = tasks.join_next().await {
        r.map_err(|e| grl_client::ClientError::Transport(format!("bench task: {e}")))??;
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
    let echo = measure(&c, plan, Call::Echo, "", false).await?;
    let act = act_only(c, plan, false).await?;
    Ok((echo, act))
}

/// Measures `Act` alone on a fresh S³ G-RL session (as in [`echo_vs_act`]), each call with a
/// per-step reference when `reference` is set: one side of the dashboard-on / dashboard-off
/// comparison of `grl-client bench --dashboard`.
pub async fn act_only<C: GrlClient + 'static>(
    c: Arc<C>,
    plan: BenchPlan,
    reference: bool,
) -> ClientResult<Measurement> {
    let session = c
        .create_session(pb::CreateSessionRequest { spec: Some(s3_external_spec()) })
        .await?
        .session
        .map(|s| s.session_id)
        .unwrap_or_default();
    let act = measure(&c, plan, Call::Act, &session, reference).await?;
    c.close_session(pb::CloseSessionRequest { session_id: session }).await?;
    Ok(act)
}

/// One line of the dashboard comparison: Act with the dashboard off and on (same transport,
/// same run), and the on/off throughput ratio (1 = no cost; the target is ≥ 0.9).
#[must_use]
pub fn format_dashboard_row(label: &str, off: &Measurement, on: &Measurement) -> String {
    let us = |d: Duration| d.as_secs_f64() * 1e6;
    format!(
        "| {label:<12} | {:>8.1} | {:>8.1} | {:>10.0} | {:>8.1} | {:>8.1} | {:>10.0} | {:>5.3} |",
        us(off.p50),
        us(off.p99),
        off.throughput,
        us(on.p50),
        us(on.p99),
        on.throughput,
        on.throughput / off.throughput,
    )
}

/// The header of [`format_dashboard_row`]'s table.
pub const DASHBOARD_TABLE_HEADER: &str = "| transport / round | off p50 µs | off p99 µs | off calls/s | on p50 µs | on p99 µs | on calls/s | on/off throughput |\n|---|---:|---:|---:|---:|---:|---:|---:|";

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
