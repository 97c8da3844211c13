//! The robot seam of the bridge: what the episode loop ([`crate::bridge`]) asks of a robot,
//! whatever protocol it speaks. Two backends implement it: [`Tm5`] (TMflow's Listen node and
//! Ethernet Slave over TCP) and [`crate::ros2_robot::Ros2Arm`] (any ROS 2 arm with a Cartesian
//! pose interface, over Zenoh).
//!
//! The contract every backend keeps (the loop relies on it for safety):
//! - [`RobotBackend::move_to`] takes only an [`SafePose`] — a pose the envelope let through — and
//!   returns only once the robot reports where it is after the move (or an error: a lost link,
//!   a timeout, a stale reading), bounded by the configured move timeout;
//! - [`RobotBackend::tool_pose`] answers a *fresh* reading or an error (a stale pose is a loss);
//! - [`RobotBackend::reconnect`], after a loss, first makes sure nothing sent before the loss
//!   still runs, then returns the pose observed (which the loop admits through the envelope);
//! - [`RobotBackend::stop`] and [`RobotBackend::shut_down`] are best effort and never fail.

use crate::bridge::{EpisodeError, Robot};
use crate::envelope::SafePose;
use crate::pose::TmPose;
use crate::script::{self, MAX_QUEUE_TAG, MotionSettings};
use crate::tm_client::ConnectOptions;
use std::future::Future;
use std::time::Duration;

/// A robot the episode loop can drive (see the module docs).
pub trait RobotBackend: Send {
    /// The backend's name in logs (`tm5`, `ros2`).
    fn kind(&self) -> &'static str;

    /// The tool pose now, fresh.
    fn tool_pose(&mut self) -> impl Future<Output = Result<TmPose, EpisodeError>> + Send;

    /// Sends `pose` and waits until the move is over; returns the pose the robot reports then.
    fn move_to(&mut self, pose: &SafePose) -> impl Future<Output = Result<TmPose, EpisodeError>> + Send;

    /// The reset's last move, to `home` whose joints are `joints_deg` (a backend that can
    /// command joints pins the configuration with them; a pose-only one moves to `home`).
    fn move_home(
        &mut self,
        home: &SafePose,
        joints_deg: [f64; 6],
    ) -> impl Future<Output = Result<TmPose, EpisodeError>> + Send;

    /// Stops the motion (best effort, logged).
    fn stop(&mut self) -> impl Future<Output = ()> + Send;

    /// Ctrl-C: stops and leaves the robot's command mode (best effort, logged).
    fn shut_down(&mut self) -> impl Future<Output = ()> + Send;

    /// After a loss: reconnects, stops whatever was sent before the loss, returns the observed
    /// pose.
    fn reconnect(&mut self) -> impl Future<Output = Result<TmPose, EpisodeError>> + Send;

    /// The joints (radians, J1 first) if the robot reports them, for `/joint_states`.
    fn joints_rad(&mut self) -> impl Future<Output = Option<Vec<f64>>> + Send {
        std::future::ready(None)
    }
}

/// The TM5-900 backend: one `PTP` script per move ending in a queue tag on the Listen node
/// (5890), the pose read back from the Ethernet Slave (5891).
#[derive(Debug)]
pub struct Tm5 {
    robot: Robot,
    motion: MotionSettings,
    move_timeout: Duration,
    next_tag: u8,
    listen_addr: String,
    slave_addr: String,
    options: ConnectOptions,
}

impl Tm5 {
    /// The backend over connected `robot`; `listen_addr` / `slave_addr` / `options` are for
    /// reconnecting.
    #[must_use]
    pub fn new(
        robot: Robot,
        motion: MotionSettings,
        move_timeout: Duration,
        listen_addr: String,
        slave_addr: String,
        options: ConnectOptions,
    ) -> Tm5 {
        Tm5 { robot, motion, move_timeout, next_tag: 1, listen_addr, slave_addr, options }
    }

    fn tag(&mut self) -> u8 {
        let t = self.next_tag;
        self.next_tag = if t >= MAX_QUEUE_TAG { 1 } else { t + 1 };
        t
    }

    /// Runs a motion script ending in `QueueTag(tag)`, waits for the tag, reads the pose back.
    async fn run_to(&mut self, text: &str, tag: u8) -> Result<TmPose, EpisodeError> {
        self.robot.listen.forget_tag(tag);
        self.robot.listen.run_script(text).await?;
        self.robot.listen.wait_tag(tag, self.move_timeout).await?;
        Ok(self.robot.slave.tool_pose().await?)
    }
}

impl RobotBackend for Tm5 {
    fn kind(&self) -> &'static str {
        "tm5"
    }

    async fn tool_pose(&mut self) -> Result<TmPose, EpisodeError> {
        Ok(self.robot.slave.tool_pose().await?)
    }

    async fn move_to(&mut self, pose: &SafePose) -> Result<TmPose, EpisodeError> {
        let tag = self.tag();
        let text = script::step(pose, tag, &self.motion).map_err(|e| EpisodeError::Protocol(e.to_string()))?;
        self.run_to(&text, tag).await
    }

    /// `PTP("JPP", …)` to the home joints.
    async fn move_home(&mut self, _home: &SafePose, joints_deg: [f64; 6]) -> Result<TmPose, EpisodeError> {
        let tag = self.tag();
        let text =
            script::joint_move(joints_deg, tag, &self.motion).map_err(|e| EpisodeError::Protocol(e.to_string()))?;
        self.run_to(&text, tag).await
    }

    /// `StopAndClearBuffer()`, twice if the first is lost in a half-written packet.
    async fn stop(&mut self) {
        for _ in 0..2 {
            match self.robot.listen.stop().await {
                Ok(()) => {
                    tracing::info!("StopAndClearBuffer(): motion stopped, queue cleared");
                    return;
                }
                Err(e) => tracing::warn!(%e, "StopAndClearBuffer() not confirmed"),
            }
        }
    }

    /// Stop, then `ScriptExit()`.
    async fn shut_down(&mut self) {
        self.stop().await;
        if let Err(e) = self.robot.listen.exit().await {
            tracing::warn!(%e, "ScriptExit() not confirmed");
        }
    }

    /// Both ports again; the flow must be in the Listen node; `StopAndClearBuffer()` first.
    async fn reconnect(&mut self) -> Result<TmPose, EpisodeError> {
        let options = ConnectOptions { max_attempts: 1, ..self.options.clone() };
        let mut robot = Robot::connect(&self.listen_addr, &self.slave_addr, &options).await?;
        let (active, _) = robot.listen.listen_node_status().await?;
        if !active {
            return Err(crate::tm_client::RobotError::Protocol(crate::messages::ProtocolError::NotInListenNode).into());
        }
        robot.listen.stop().await?;
        let observed = robot.slave.tool_pose().await?;
        self.robot = robot;
        Ok(observed)
    }

    async fn joints_rad(&mut self) -> Option<Vec<f64>> {
        match self.robot.slave.joint_angles_deg().await {
            Ok(j) => Some(j.iter().map(|d| d.to_radians()).collect()),
            Err(e) => {
                tracing::debug!(%e, "joint angles not read");
                None
            }
        }
    }
}
