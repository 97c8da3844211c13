//! The `run` and `reproduce` subcommands of `grl-client` (the binary only parses and calls these).

use crate::report;
use crate::reproduce::{self, ExperimentPlan, ReproduceSettings};
use crate::runner::{self, RunSettings};
use crate::tasks::{LearnerKind, Method, Task, TaskKind};
use anyhow::{Context, Result};
use grl_client::GrlClient;
use grl_client::grpc::GrpcClient;
use grl_client::inprocess::InProcessClient;
use grl_client::zenoh::ZenohClient;
use grl_server::dashboard::{Dashboard, DashboardConfig};
use grl_server::engine::{Engine, EngineConfig};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// Where the server is: embedded (default), or remote over gRPC or Zenoh.
#[derive(Debug, Clone, clap::Args)]
pub struct ServerArgs {
    /// Train on this gRPC server (host:port) instead of an embedded one.
    #[arg(long, conflicts_with = "zenoh")]
    pub grpc: Option<String>,
    /// Train on the server behind this Zenoh endpoint (e.g. tcp/127.0.0.1:7447).
    #[arg(long)]
    pub zenoh: Option<String>,
    /// Live dashboard of the embedded server, as `grl-server --dashboard`: off, spawn,
    /// connect[=URL], serve[=ADDR:PORT] or save=FILE.rrd (a remote server has its own).
    #[arg(long, default_value = "off", conflicts_with_all = ["grpc", "zenoh"])]
    pub dashboard: String,
    /// Most Acts per session and second whose action the embedded dashboard draws (0: every
    /// Act); every return is logged regardless.
    #[arg(long, default_value_t = grl_server::dashboard::DEFAULT_ACTIONS_PER_SECOND)]
    pub dashboard_actions_per_second: f64,
    /// The CA of the remote server's certificate (PEM): connect with TLS (gRPC, or tls/ Zenoh
    /// endpoints); see docs/security.md.
    #[arg(long, value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,
    /// A client certificate (PEM) for servers that require one (with --tls-key).
    #[arg(long, value_name = "FILE", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, value_name = "FILE", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,
    /// The token to authenticate with (prefer --token-file or the GRL_TOKEN variable: flags show
    /// in `ps`).
    #[arg(long, value_name = "TOKEN", conflicts_with = "token_file")]
    pub token: Option<String>,
    /// A file whose first line is the token (else GRL_TOKEN, else no token).
    #[arg(long, value_name = "FILE")]
    pub token_file: Option<PathBuf>,
}

impl ServerArgs {
    /// The TLS and token settings of the flags (and `GRL_TOKEN`).
    ///
    /// # Errors
    ///
    /// An unreadable or empty token file, or a certificate without its CA.
    pub fn security(&self) -> Result<grl_client::security::ClientSecurity> {
        let security = grl_client::security::ClientSecurity {
            ca: self.tls_ca.clone(),
            cert: self.tls_cert.clone(),
            key: self.tls_key.clone(),
            domain: None,
            token: grl_client::security::resolve_token(self.token.as_deref(), self.token_file.as_deref())?,
        };
        security.check()?;
        Ok(security)
    }
}

/// `grl-client run`: one task, method and learner, over one or more seeds.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// wahba-quat | wahba-spd | track-quat | track-spd.
    #[arg(long)]
    pub task: TaskKind,
    /// grl | gpp (quaternion tasks) | cholesky | mandel (SPD tasks).
    #[arg(long, default_value = "grl")]
    pub method: Method,
    /// cmaes | power.
    #[arg(long, default_value = "cmaes")]
    pub learner: LearnerKind,
    /// Targets (Wahba) or steps (tracking); the task's default when absent (10, 3, 50, 50).
    #[arg(long)]
    pub size: Option<usize>,
    /// Learner seeds, comma-separated (one run each).
    #[arg(long, value_delimiter = ',', default_value = "0")]
    pub seeds: Vec<u64>,
    /// The task instance's seed (targets, observations, path).
    #[arg(long, default_value_t = 0)]
    pub task_seed: u64,
    /// Rollouts (episodes) per run.
    #[arg(long, default_value_t = 1000)]
    pub rollouts: usize,
    /// Concurrent rollout workers.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Initial exploration step size σ₀ (default: the task's, 0.3 Wahba, 0.03 tracking).
    #[arg(long)]
    pub sigma0: Option<f64>,
    /// Directory for returns.csv and errors.csv.
    #[arg(long, default_value = "runs")]
    pub out: PathBuf,
    /// The server to train on.
    #[command(flatten)]
    pub server: ServerArgs,
}

/// `grl-client reproduce`: the paper's PoWER and CMA-ES experiments.
#[derive(Debug, Clone, clap::Args)]
pub struct ReproduceArgs {
    /// The reduced version (one size per task, fewer rollouts, two seeds): a few minutes.
    #[arg(long)]
    pub quick: bool,
    /// Learner seeds per method (5 for the full run, 2 with --quick).
    #[arg(long)]
    pub seeds: Option<u64>,
    /// Only experiments whose id contains this text (e.g. `cmaes-wahba-quat`).
    #[arg(long)]
    pub only: Option<String>,
    /// Concurrent rollout workers per run.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// Output directory: PNGs, CSVs and results.md.
    #[arg(long, default_value = "results")]
    pub out: PathBuf,
    /// The server to train on.
    #[command(flatten)]
    pub server: ServerArgs,
}

fn progress(total: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} rollouts ({eta}) {msg}")
            .expect("valid template"),
    );
    bar.set_message(what.to_string());
    bar
}

/// The embedded server (with its dashboard when asked for) and a client of it.
/// A per-rollout callback that advances `bar`.
fn tick_of(bar: &ProgressBar) -> Arc<dyn Fn() + Send + Sync> {
    let bar = bar.clone();
    Arc::new(move || bar.inc(1))
}

fn embedded_client(server: &ServerArgs) -> Result<(Arc<InProcessClient>, Option<Dashboard>)> {
    let mut config = DashboardConfig { actions_per_second: server.dashboard_actions_per_second, ..Default::default() };
    config.apply_flag(&server.dashboard)?;
    let dashboard = Dashboard::start(&config)?;
    let mut engine_config = EngineConfig::default();
    if let Some(d) = &dashboard {
        engine_config = engine_config.observed_by(d.clone());
    }
    let engine = Engine::new(engine_config);
    Ok((Arc::new(InProcessClient::new(Arc::new(engine))), dashboard))
}

/// Calls `$body` with `$client` bound to the client `$server` names.
macro_rules! with_client {
    ($server:expr, |$client:ident| $body:expr) => {{
        let server: &ServerArgs = $server;
        if let Some(addr) = &server.grpc {
            let security = server.security()?;
            let $client = Arc::new(
                GrpcClient::connect_with(addr, &security).await.with_context(|| format!("connecting to {addr}"))?,
            );
            $body.await
        } else if let Some(ep) = &server.zenoh {
            let $client = Arc::new(
                ZenohClient::connect_with(std::slice::from_ref(ep), &server.security()?)
                    .await
                    .with_context(|| format!("connecting to {ep}"))?,
            );
            $body.await
        } else {
            let ($client, dashboard) = embedded_client(server)?;
            let result = $body.await;
            if let Some(d) = dashboard {
                // Drain the queue and flush the sink (a saved .rrd is complete).
                let stats = d.finish();
                tracing::info!(?stats, "dashboard finished");
            }
            result
        }
    }};
}

/// Runs `grl-client run`.
///
/// # Errors
/// Bad settings, server errors, unwritable output.
pub async fn run(args: RunArgs) -> Result<()> {
    with_client!(&args.server.clone(), |client| run_with(client, &args))
}

async fn run_with<C: GrlClient + 'static>(client: Arc<C>, args: &RunArgs) -> Result<()> {
    let size = args.size.unwrap_or(args.task.default_size());
    let task = Arc::new(Task::generate(args.task, size, args.task_seed)?);
    task.action_space(args.method)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let bar =
        progress((args.rollouts * args.seeds.len()) as u64, &format!("{} {} {}", args.task, args.method, args.learner));
    let tick = tick_of(&bar);
    let mut returns = format!("{}\n", runner::RETURNS_HEADER);
    let mut errors = format!("{}\n", runner::ERRORS_HEADER);
    let mut summary = Vec::new();
    for &seed in &args.seeds {
        let settings = RunSettings {
            method: args.method,
            learner: args.learner,
            seed,
            rollouts: args.rollouts,
            workers: args.workers,
            record_errors: true,
            sigma0: args.sigma0,
        };
        let outcome = runner::run(client.clone(), task.clone(), &settings, tick.clone()).await?;
        runner::returns_rows(&mut returns, &task, &settings, &outcome);
        runner::error_rows(&mut errors, &task, &settings, &outcome);
        summary.push(format!(
            "seed {seed}: greedy return {:.4} / {} (mean distance {:.4}), best rollout {:.4}, {} generations, σ {:.3e}, {:.1} s",
            outcome.final_policy.episode_return,
            task.max_return(),
            outcome.final_policy.errors.iter().sum::<f64>() / task.horizon() as f64,
            outcome.status.best_return,
            outcome.status.generation,
            outcome.status.sigma,
            outcome.elapsed.as_secs_f64()
        ));
    }
    bar.finish_and_clear();
    write(&args.out.join("returns.csv"), &returns)?;
    write(&args.out.join("errors.csv"), &errors)?;
    println!("{} {} {} size {size}:", args.task, args.method, args.learner);
    for line in summary {
        println!("  {line}");
    }
    println!("wrote {} and {}", args.out.join("returns.csv").display(), args.out.join("errors.csv").display());
    Ok(())
}

fn write(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Runs `grl-client reproduce`.
///
/// # Errors
/// Server errors, unwritable output, an `--only` that matches nothing.
pub async fn reproduce(args: ReproduceArgs) -> Result<()> {
    with_client!(&args.server.clone(), |client| reproduce_with(client, &args))
}

async fn reproduce_with<C: GrlClient + 'static>(client: Arc<C>, args: &ReproduceArgs) -> Result<()> {
    let mut plan: Vec<ExperimentPlan> = if args.quick { reproduce::quick_plan() } else { reproduce::full_plan() };
    if let Some(only) = &args.only {
        plan.retain(|e| e.id().contains(only.as_str()));
        anyhow::ensure!(!plan.is_empty(), "--only '{only}' matches no experiment");
    }
    let seeds = args.seeds.unwrap_or(if args.quick { 2 } else { 5 });
    anyhow::ensure!(seeds >= 2, "--seeds must be at least 2 (the table reports std and Welch tests)");
    let settings = ReproduceSettings { seeds: (0..seeds).collect(), task_seed: 0, workers: args.workers };
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let started = Instant::now();
    let bar = progress(reproduce::total_rollouts(&plan, seeds as usize), "");
    let tick = tick_of(&bar);
    let mut results = Vec::new();
    for e in &plan {
        bar.set_message(e.id());
        let exp = reproduce::run_experiment(client.clone(), e, &settings, tick.clone()).await?;
        let files = report::write_experiment(&args.out, &exp)?;
        bar.println(format!(
            "{}: {}",
            e.id(),
            files.iter().map(|f| f.display().to_string()).collect::<Vec<_>>().join(", ")
        ));
        results.push(exp);
    }
    bar.finish_and_clear();
    let wall = started.elapsed();
    let notes = reproduce::notes(args.quick, seeds, wall, &plan);
    let table = report::results_markdown(&results, &notes);
    write(&args.out.join("results.md"), &table)?;
    println!("{table}");
    println!("wrote {} ({:.1} s)", args.out.join("results.md").display(), wall.as_secs_f64());
    Ok(())
}
