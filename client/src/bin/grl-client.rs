//! `grl-client`: command-line client of the G-RL training server.
//!
//! `grl-client bench` measures `Act` round trips against an empty `Echo` on gRPC and Zenoh.
//! Without `--grpc` / `--zenoh` it starts an embedded server on loopback ports in this process.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use grl_client::bench::{BenchPlan, TABLE_HEADER, echo_vs_act, format_row};
use grl_client::grpc::GrpcClient;
use grl_client::zenoh::ZenohClient;
use std::sync::Arc;

#[derive(Parser)]
#[command(name = "grl-client", version, about = "Client of the G-RL training server (gRPC and Zenoh).")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Act round-trip latency (p50/p99) and throughput beside an empty Echo on the same transport,
    /// in the same run, with the overhead ratios.
    ///
    /// The session is external with one S³ component, G-RL and a previous_action local base, so
    /// every Act parallel-transports to a new base and maps with exp there.
    Bench {
        /// Benchmark this gRPC server (host:port) instead of an embedded one.
        #[arg(long)]
        grpc: Option<String>,
        /// Benchmark this Zenoh endpoint (e.g. tcp/127.0.0.1:7447) instead of an embedded server.
        #[arg(long)]
        zenoh: Option<String>,
        /// Which transports: grpc, zenoh or both.
        #[arg(long, default_value = "both")]
        transport: String,
        /// Sequential calls per operation for the latency percentiles.
        #[arg(long, default_value_t = 20_000)]
        requests: usize,
        /// Calls discarded first.
        #[arg(long, default_value_t = 2_000)]
        warmup: usize,
        /// Concurrent callers for the throughput figure.
        #[arg(long, default_value_t = 4)]
        concurrency: usize,
        /// Calls per concurrent caller.
        #[arg(long, default_value_t = 10_000)]
        throughput_requests: usize,
    },
}

#[tokio::main(flavor = "multi_thread")]
async fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Bench { grpc, zenoh, transport, requests, warmup, concurrency, throughput_requests } => {
            let plan = BenchPlan { requests, warmup, concurrency, throughput_requests };
            let (want_grpc, want_zenoh) = match transport.as_str() {
                "both" => (true, true),
                "grpc" => (true, false),
                "zenoh" => (false, true),
                other => anyhow::bail!("--transport must be grpc, zenoh or both, not '{other}'"),
            };
            let embedded = if grpc.is_none() || zenoh.is_none() { Some(embedded::start().await?) } else { None };
            println!("{TABLE_HEADER}");
            if want_grpc {
                let addr = grpc
                    .clone()
                    .or_else(|| embedded.as_ref().map(|e| e.grpc_addr.clone()))
                    .context("no gRPC address")?;
                let c = Arc::new(GrpcClient::connect(&addr).await?);
                let (echo, act) = echo_vs_act(c, plan).await?;
                println!("{}", format_row("gRPC", &echo, &act));
            }
            if want_zenoh {
                let ep = zenoh
                    .clone()
                    .or_else(|| embedded.as_ref().map(|e| e.zenoh_endpoint.clone()))
                    .context("no Zenoh endpoint")?;
                let c = Arc::new(ZenohClient::connect(&[ep]).await?);
                let (echo, act) = echo_vs_act(c.clone(), plan).await?;
                println!("{}", format_row("Zenoh", &echo, &act));
            }
            if let Some(e) = embedded {
                e.stop().await;
            }
        }
    }
    Ok(())
}

/// An embedded server on loopback ephemeral ports (recording off).
mod embedded {
    use anyhow::Result;
    use grl_server::engine::{Engine, EngineConfig};
    use grl_server::service::GrlService;
    use grl_server::transport::zenoh::{ZenohServer, ZenohSettings};
    use std::sync::Arc;

    pub struct Embedded {
        pub grpc_addr: String,
        pub zenoh_endpoint: String,
        zenoh: ZenohServer,
        stop: tokio::sync::oneshot::Sender<()>,
    }

    pub async fn start() -> Result<Embedded> {
        let service: Arc<dyn GrlService> = Arc::new(Engine::new(EngineConfig::default()));
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let grpc_addr = listener.local_addr()?.to_string();
        let (stop, rx) = tokio::sync::oneshot::channel::<()>();
        let svc = service.clone();
        tokio::spawn(async move {
            let shutdown = async move {
                let _ = rx.await;
            };
            if let Err(e) = grl_server::transport::grpc::serve_with_listener(svc, listener, 4 << 20, shutdown).await {
                eprintln!("grl-client: embedded gRPC server failed: {e}");
            }
        });
        let settings = ZenohSettings { listen: vec!["tcp/127.0.0.1:0".into()], ..ZenohSettings::default() };
        let zenoh = grl_server::transport::zenoh::start(service, &settings).await?;
        let zenoh_endpoint = zenoh.locators().first().cloned().unwrap_or_default();
        Ok(Embedded { grpc_addr, zenoh_endpoint, zenoh, stop })
    }

    impl Embedded {
        pub async fn stop(self) {
            let _ = self.stop.send(());
            let _ = self.zenoh.close().await;
        }
    }
}
