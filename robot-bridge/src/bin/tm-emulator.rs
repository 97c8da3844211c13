//! `tm-emulator`: a TM5-900 in a running Listen node, on loopback, with a ball on its plate.

use anyhow::Context;
use clap::{Parser, ValueEnum};
use grl_robot_bridge::emulator::{self, CameraSim, Clock, EmulatorConfig};
use grl_robot_bridge::plate::{Ball, PlateConfig};
use grl_robot_bridge::pose::TmPose;

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ClockArg {
    /// Wall time × --time-scale.
    Realtime,
    /// Motions run at once; the ball rolls --dwell after each queue tag (deterministic).
    Lockstep,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum BallArg {
    /// A thin shell (ping-pong ball): a = 3/5 g sin θ.
    Shell,
    /// A solid ball: a = 5/7 g sin θ.
    Solid,
}

/// Emulates a Techman TM5-900 in a running TMflow Listen node: the Listen node (TMSCT, TMSTA,
/// CPERR) and the Ethernet Slave (TMSVR) over TCP, the arm's kinematics and joint limits, a ball
/// rolling on a plate held by the tool, and a camera publishing the ball over Zenoh on
/// grl/robot/<robot>/ball. Control queries (grl/robot/<robot>/emulator/{place,camera,enter,state})
/// place the ball, stop the camera, re-enter the Listen node and read the true state.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// The robot's name in Zenoh keys.
    #[arg(long, default_value = "tm5")]
    robot: String,
    /// Listen node address (port 0: any free port; the bound one is printed).
    #[arg(long, default_value = "127.0.0.1:5890")]
    listen_node: String,
    /// Ethernet Slave address.
    #[arg(long, default_value = "127.0.0.1:5891")]
    ethernet_slave: String,
    /// Zenoh endpoint to listen on for the camera and control (repeatable; port 0: any free port).
    #[arg(long, default_value = "tcp/127.0.0.1:7448")]
    zenoh_listen: Vec<String>,
    /// Zenoh endpoint to connect to, e.g. a router (repeatable).
    #[arg(long)]
    zenoh_connect: Vec<String>,
    /// How time runs.
    #[arg(long, value_enum, default_value = "realtime")]
    clock: ClockArg,
    /// Emulated seconds per wall second (realtime clock).
    #[arg(long, default_value_t = 1.0)]
    time_scale: f64,
    /// Seconds the ball rolls after each queue tag (lockstep clock).
    #[arg(long, default_value_t = 0.3)]
    dwell: f64,
    /// Camera readings per second (wall time).
    #[arg(long, default_value_t = 50.0)]
    camera_rate: f64,
    /// Camera noise, standard deviation per axis in metres.
    #[arg(long, default_value_t = 0.001)]
    camera_noise: f64,
    /// Capture-to-publication latency in emulated seconds (realtime clock).
    #[arg(long, default_value_t = 0.03)]
    camera_latency: f64,
    /// The ball.
    #[arg(long, value_enum, default_value = "shell")]
    ball: BallArg,
    /// Rolling resistance coefficient.
    #[arg(long, default_value_t = PlateConfig::default().rolling_resistance)]
    rolling_resistance: f64,
    /// Where the ball starts, x,y in metres in the plate frame.
    #[arg(long, value_delimiter = ',', num_args = 2, default_values_t = [0.06, 0.03])]
    ball_start: Vec<f64>,
    /// The tool's start pose x,y,z (mm), Rx,Ry,Rz (degrees).
    #[arg(long, value_delimiter = ',', num_args = 6, allow_negative_numbers = true,
          default_values_t = emulator::DEFAULT_START_POSE.values())]
    start_pose: Vec<f64>,
    /// Seed of the camera noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Greet every new Listen-node connection with $TMSCT,9,0,Listen1,*4C (by default the
    /// greeting goes only to the clients connected when the flow enters the node).
    #[arg(long)]
    greet_on_connect: bool,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let a = Args::parse();
    let clock = match a.clock {
        ClockArg::Realtime => Clock::Realtime { time_scale: a.time_scale },
        ClockArg::Lockstep => Clock::Lockstep { dwell_s: a.dwell },
    };
    let plate = PlateConfig {
        ball: match a.ball {
            BallArg::Shell => Ball::Shell,
            BallArg::Solid => Ball::Solid,
        },
        rolling_resistance: a.rolling_resistance,
        ..PlateConfig::default()
    };
    let start: [f64; 6] =
        a.start_pose.clone().try_into().map_err(|_| anyhow::anyhow!("--start-pose takes 6 numbers"))?;
    let config = EmulatorConfig {
        robot: a.robot,
        listen_node_addr: a.listen_node,
        ethernet_slave_addr: a.ethernet_slave,
        start_pose: TmPose::from_values(start),
        clock,
        plate,
        ball_start_m: [a.ball_start[0], a.ball_start[1]],
        camera: CameraSim { rate_hz: a.camera_rate, noise_m: a.camera_noise, latency_s: a.camera_latency },
        zenoh_listen: a.zenoh_listen,
        zenoh_connect: a.zenoh_connect,
        seed: a.seed,
        greet_on_connect: a.greet_on_connect,
        ..EmulatorConfig::default()
    };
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
