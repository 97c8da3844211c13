//! The `tm-emulator` command line, here rather than in the binary so that tests can parse it
//! ([`Args::try_parse_from`]) without starting anything.
//!
//! Lists take the comma form `--start-pose 400,-120,400,180,0,90` (as `--help` shows) or the
//! space form `--start-pose 400 -120 400 180 0 90`; negative numbers are values, not flags. A
//! comma list that *starts* with a negative number needs `=`: `--ball-start=-0.05,0.02` (clap
//! only takes a dash-led token as a value when the whole token is a number).

use crate::emulator::{self, CameraSim, Clock, EmulatorConfig};
use crate::plate::{Ball, PlateConfig};
use crate::pose::TmPose;
pub use clap::Parser;
use clap::ValueEnum;

/// How time runs (`--clock`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ClockArg {
    /// Wall time × --time-scale.
    Realtime,
    /// Motions run at once; the ball rolls --dwell after each queue tag (deterministic).
    Lockstep,
}

/// The camera preset (`--camera`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum CameraArg {
    /// The emulator's historical camera ([`CameraSim::default`]).
    Default,
    /// [`CameraSim::clean`].
    Clean,
    /// [`CameraSim::realistic`].
    Realistic,
}

impl CameraArg {
    /// The preset's settings.
    #[must_use]
    pub fn sim(self) -> CameraSim {
        match self {
            CameraArg::Default => CameraSim::default(),
            CameraArg::Clean => CameraSim::clean(),
            CameraArg::Realistic => CameraSim::realistic(),
        }
    }
}

/// The ball (`--ball`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum BallArg {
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
#[command(name = "tm-emulator", version)]
pub struct Args {
    /// The robot's name in Zenoh keys.
    #[arg(long, default_value = "tm5")]
    pub robot: String,
    /// Listen node address (port 0: any free port; the bound one is printed).
    #[arg(long, default_value = "127.0.0.1:5890")]
    pub listen_node: String,
    /// Ethernet Slave address.
    #[arg(long, default_value = "127.0.0.1:5891")]
    pub ethernet_slave: String,
    /// Zenoh endpoint to listen on for the camera and control (repeatable; port 0: any free port).
    #[arg(long, default_value = "tcp/127.0.0.1:7448")]
    pub zenoh_listen: Vec<String>,
    /// Zenoh endpoint to connect to, e.g. a router (repeatable).
    #[arg(long)]
    pub zenoh_connect: Vec<String>,
    /// How time runs.
    #[arg(long, value_enum, default_value = "realtime")]
    pub clock: ClockArg,
    /// Emulated seconds per wall second (realtime clock).
    #[arg(long, default_value_t = 1.0)]
    pub time_scale: f64,
    /// Seconds the ball rolls after each queue tag (lockstep clock).
    #[arg(long, default_value_t = 0.3)]
    pub dwell: f64,
    /// The camera's preset: `default` (50 Hz, 1 mm, 30 ms in realtime, no losses), `clean`
    /// (200 Hz, 1 mm, no latency, no losses) or `realistic` (a 30 fps vision system: 3 mm,
    /// 2 frames of latency, 3 % of frames lost; docs/robot-bridge.md). The options below
    /// override single values of it.
    #[arg(long, value_enum, default_value = "default")]
    pub camera: CameraArg,
    /// Camera frames per second (realtime: wall time; lockstep: the frame period a lost frame
    /// falls back by).
    #[arg(long)]
    pub camera_rate: Option<f64>,
    /// Camera noise, standard deviation per axis in metres.
    #[arg(long)]
    pub camera_noise: Option<f64>,
    /// Capture-to-delivery latency in emulated seconds (realtime: to publication; lockstep: the
    /// age of the position shown).
    #[arg(long)]
    pub camera_latency: Option<f64>,
    /// Probability that a camera frame is lost, in [0, 0.5].
    #[arg(long)]
    pub camera_drop: Option<f64>,
    /// The ball.
    #[arg(long, value_enum, default_value = "shell")]
    pub ball: BallArg,
    /// Rolling resistance coefficient.
    #[arg(long, default_value_t = PlateConfig::default().rolling_resistance)]
    pub rolling_resistance: f64,
    /// Where the ball starts, x,y in metres in the plate frame.
    // `num_args` counts the tokens before they are split at the commas: one token `x,y` or two.
    #[arg(long, value_delimiter = ',', num_args = 1..=2, allow_negative_numbers = true,
          value_name = "X,Y", default_values_t = [0.06, 0.03])]
    pub ball_start: Vec<f64>,
    /// The tool's start pose x,y,z (mm), Rx,Ry,Rz (degrees).
    #[arg(long, value_delimiter = ',', num_args = 1..=6, allow_negative_numbers = true,
          value_name = "X,Y,Z,RX,RY,RZ", default_values_t = emulator::DEFAULT_START_POSE.values())]
    pub start_pose: Vec<f64>,
    /// Seed of the camera noise and lost frames.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Greet every new Listen-node connection with $TMSCT,9,0,Listen1,*4C (by default the
    /// greeting goes only to the clients connected when the flow enters the node).
    #[arg(long)]
    pub greet_on_connect: bool,
    /// Also be a ROS 2 arm over Zenoh: targets as geometry_msgs/PoseStamped on --ros2-command,
    /// the tool pose on /tf and --ros2-pose, the joints on /joint_states (rmw_zenoh keys and
    /// liveliness tokens; the ROS 2 arm simulator).
    #[arg(long)]
    pub ros2: bool,
    /// ROS_DOMAIN_ID of the ROS 2 topics.
    #[arg(long, default_value_t = 0)]
    pub ros2_domain_id: u32,
    /// Use zenoh-bridge-ros2dds' key layout (bare topic names, no tokens) instead of rmw_zenoh's.
    #[arg(long)]
    pub ros2_dds_bridge: bool,
    /// The target-pose topic.
    #[arg(long, default_value = "/target_pose")]
    pub ros2_command: String,
    /// The tool-pose topic.
    #[arg(long, default_value = "/tool_pose")]
    pub ros2_pose: String,
    /// The base and tool frames, BASE,TOOL.
    #[arg(long, value_delimiter = ',', num_args = 2, default_values_t = ["base".to_string(), "tool".to_string()])]
    pub ros2_frames: Vec<String>,
    /// ROS 2 feedback publications per second (wall time).
    #[arg(long, default_value_t = 100.0)]
    pub ros2_rate: f64,
}

/// A list option with the wrong number of values.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("--{option} takes {expected} numbers, got {got}")]
pub struct CountError {
    /// The option, without dashes.
    pub option: &'static str,
    /// How many it takes.
    pub expected: usize,
    /// How many were given.
    pub got: usize,
}

fn exactly<const N: usize>(option: &'static str, v: &[f64]) -> Result<[f64; N], CountError> {
    v.try_into().map_err(|_| CountError { option, expected: N, got: v.len() })
}

impl Args {
    /// The camera: the preset with the single values given overriding it.
    #[must_use]
    pub fn camera_sim(&self) -> CameraSim {
        let preset = self.camera.sim();
        CameraSim {
            rate_hz: self.camera_rate.unwrap_or(preset.rate_hz),
            noise_m: self.camera_noise.unwrap_or(preset.noise_m),
            latency_s: self.camera_latency.unwrap_or(preset.latency_s),
            drop_rate: self.camera_drop.unwrap_or(preset.drop_rate),
        }
    }

    /// The emulator's configuration.
    ///
    /// # Errors
    /// [`CountError`] when `--start-pose` does not have 6 numbers or `--ball-start` not 2.
    pub fn config(&self) -> Result<EmulatorConfig, CountError> {
        let clock = match self.clock {
            ClockArg::Realtime => Clock::Realtime { time_scale: self.time_scale },
            ClockArg::Lockstep => Clock::Lockstep { dwell_s: self.dwell },
        };
        let plate = PlateConfig {
            ball: match self.ball {
                BallArg::Shell => Ball::Shell,
                BallArg::Solid => Ball::Solid,
            },
            rolling_resistance: self.rolling_resistance,
            ..PlateConfig::default()
        };
        Ok(EmulatorConfig {
            robot: self.robot.clone(),
            listen_node_addr: self.listen_node.clone(),
            ethernet_slave_addr: self.ethernet_slave.clone(),
            start_pose: TmPose::from_values(exactly::<6>("start-pose", &self.start_pose)?),
            clock,
            plate,
            ball_start_m: exactly::<2>("ball-start", &self.ball_start)?,
            camera: self.camera_sim(),
            zenoh_listen: self.zenoh_listen.clone(),
            zenoh_connect: self.zenoh_connect.clone(),
            seed: self.seed,
            greet_on_connect: self.greet_on_connect,
            ros2: self.ros2.then(|| emulator::Ros2Sim {
                layout: if self.ros2_dds_bridge {
                    grl_ros2::keys::KeyLayout::Ros2DdsBridge
                } else {
                    grl_ros2::keys::KeyLayout::RmwZenoh { domain_id: self.ros2_domain_id }
                },
                command_topic: self.ros2_command.clone(),
                pose_topic: self.ros2_pose.clone(),
                base_frame: self.ros2_frames.first().cloned().unwrap_or_else(|| "base".into()),
                tool_frame: self.ros2_frames.get(1).cloned().unwrap_or_else(|| "tool".into()),
                rate_hz: self.ros2_rate,
                ..emulator::Ros2Sim::default()
            }),
            ..EmulatorConfig::default()
        })
    }
}
