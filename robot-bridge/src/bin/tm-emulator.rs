//! `tm-emulator`: a TM5-900 in a running Listen node, on loopback, with a ball on its plate.
//! The command line is [`grl_robot_bridge::emulator_cli::Args`].

use anyhow::Context;
use grl_robot_bridge::emulator;
use grl_robot_bridge::emulator_cli::{Args, Parser};

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let config = args.config()?;
    let running = emulator::start(config).await.context("starting the emulator")?;
    // One line on stdout for scripts and tests that start the emulator.
    println!(
        "tm-emulator ready listen_node={} ethernet_slave={} zenoh={}",
        running.listen_node_addr,
        running.ethernet_slave_addr,
        running.zenoh_locators.join(",")
    );
    tokio::signal::ctrl_c().await.context("waiting for Ctrl-C")?;
    tracing::info!("shutting down");
    running.shutdown().await;
    Ok(())
}
