//! The ROS 2 arm backend: any arm whose controller takes a Cartesian target as a
//! `geometry_msgs/PoseStamped` on a topic (the interface of common Cartesian pose controllers)
//! and reports its tool pose on `/tf` or on a pose topic, over Zenoh with rmw_zenoh's keys,
//! attachments and liveliness tokens ([`crate::ros2_node`]).
//!
//! Safety, as the TM5 backend:
//! - only an envelope-checked [`SafePose`] is ever published on the command topic (the hold
//!   target of [`RobotBackend::stop`] is the last such pose);
//! - a move waits until a pose received *after* the target was sent is within
//!   `bridge::POSE_TOLERANCE_MM` / `POSE_TOLERANCE_DEG` of it, at most the move timeout
//!   ([`ArmError::Timeout`]);
//! - a stale pose is a loss: no reading within `stale` while waiting ([`ArmError::Stale`]),
//!   and a reading whose stamp goes back in time is refused; malformed or non-unit quaternions
//!   are dropped as if not received.
//!
//! Poses are converted at the seam: ROS 2 metres and `(x, y, z, w)` quaternions ⇄ TM millimetres
//! and `Rz·Ry·Rx` degrees ([`crate::ros2_node::convert`]).

use crate::bridge::{EpisodeError, POSE_TOLERANCE_DEG, POSE_TOLERANCE_MM};
use crate::camera::now_ns;
use crate::envelope::{SafePose, rotation_angle_deg};
use crate::pose::TmPose;
use crate::robot::RobotBackend;
use crate::ros2_node::{Node, Publisher, Ros2Error, Subscription, convert};
use grl_ros2::keys::Qos;
use grl_ros2::msgs::geometry_msgs::PoseStamped;
use grl_ros2::msgs::tf2_msgs::TFMessage;
use std::time::Duration;
use tokio::sync::watch;

/// What went wrong with the arm.
#[derive(Debug, thiserror::Error)]
pub enum ArmError {
    /// No pose reading within the stale limit.
    #[error("no pose reading for {waited:?} (the last one {last_age:?} old): the arm is lost")]
    Stale {
        /// How long it waited.
        waited: Duration,
        /// The age of the last reading, if any.
        last_age: Option<Duration>,
    },
    /// Fresh readings, but the arm did not reach the target within the move timeout.
    #[error("the arm did not reach {target:?} within {waited:?} (last at {last:?})")]
    Timeout {
        /// The target (mm, degrees).
        target: [f64; 6],
        /// How long it waited.
        waited: Duration,
        /// The last reading (mm, degrees).
        last: [f64; 6],
    },
    /// Zenoh or a name.
    #[error(transparent)]
    Ros2(#[from] Ros2Error),
}

/// Where the reached pose comes from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Feedback {
    /// `/tf`: the transform `base_frame` → `tool_frame`.
    Tf,
    /// A `PoseStamped` topic.
    Pose(String),
}

/// The backend's settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmSettings {
    /// The target-pose topic.
    pub command_topic: String,
    /// Where the pose is read.
    pub feedback: Feedback,
    /// The frame of the poses (the `header.frame_id` sent, and expected on feedback).
    pub base_frame: String,
    /// The tool's frame on `/tf`.
    pub tool_frame: String,
    /// No reading within this: lost.
    pub stale: Duration,
    /// Longest wait for one move.
    pub move_timeout: Duration,
}

#[derive(Debug, Clone, Copy)]
struct Reading {
    pose: TmPose,
    /// Local clock (ns since the epoch) when it arrived.
    received_ns: u64,
    /// Its header stamp (ns).
    stamp_ns: u64,
    /// Arrival counter.
    n: u64,
}

/// The backend ([module docs](self)).
pub struct Ros2Arm {
    command: Publisher<PoseStamped>,
    latest: watch::Receiver<Option<Reading>>,
    settings: ArmSettings,
    last_sent: Option<TmPose>,
    _feedback: Subscription,
    _node: Node,
}

impl std::fmt::Debug for Ros2Arm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ros2Arm").field("settings", &self.settings).finish_non_exhaustive()
    }
}

/// Takes a reading if its stamp does not go back in time.
fn offer(tx: &watch::Sender<Option<Reading>>, pose: TmPose, stamp_ns: u64) {
    tx.send_modify(|cur| {
        let n = cur.map_or(1, |c| c.n + 1);
        if cur.is_none_or(|c| stamp_ns >= c.stamp_ns) {
            *cur = Some(Reading { pose, received_ns: now_ns(), stamp_ns, n });
        }
    });
}

impl Ros2Arm {
    /// Declares the command publisher and the feedback subscription on `node`.
    ///
    /// # Errors
    /// [`ArmError::Ros2`].
    pub async fn open(node: Node, settings: ArmSettings) -> Result<Ros2Arm, ArmError> {
        let command = node.publisher::<PoseStamped>(&settings.command_topic, Qos::keep_last(1)).await?;
        let (tx, latest) = watch::channel(None);
        let base = settings.base_frame.clone();
        let feedback = match &settings.feedback {
            Feedback::Pose(topic) => {
                node.subscribe::<PoseStamped, _>(topic, Qos::keep_last(10), move |m, _| {
                    if m.header.frame_id != base {
                        return;
                    }
                    if let Some(p) = convert::tm_pose_of(&m.pose) {
                        offer(&tx, p, convert::stamp_ns(&m.header.stamp));
                    }
                })
                .await?
            }
            Feedback::Tf => {
                let tool = settings.tool_frame.clone();
                node.subscribe::<TFMessage, _>("/tf", Qos::keep_last(100), move |m, _| {
                    for t in m.transforms.iter().filter(|t| t.header.frame_id == base && t.child_frame_id == tool) {
                        let v = &t.transform.translation;
                        if let Some(p) = convert::tm_pose([v.x, v.y, v.z], &t.transform.rotation) {
                            offer(&tx, p, convert::stamp_ns(&t.header.stamp));
                        }
                    }
                })
                .await?
            }
        };
        tracing::info!(command = %settings.command_topic, feedback = ?settings.feedback, "ROS 2 arm backend");
        Ok(Ros2Arm { command, latest, settings, last_sent: None, _feedback: feedback, _node: node })
    }

    fn stale(&self, waited: Duration) -> ArmError {
        let last_age = (*self.latest.borrow()).map(|r| Duration::from_nanos(now_ns().saturating_sub(r.received_ns)));
        ArmError::Stale { waited, last_age }
    }

    /// The next reading that arrived after reading number `after` (0: any) and within
    /// `stale` of now.
    async fn next_reading(&mut self, after: u64) -> Result<Reading, ArmError> {
        let stale = self.settings.stale;
        let deadline = tokio::time::Instant::now() + stale;
        let limit_ns = u64::try_from(stale.as_nanos()).unwrap_or(u64::MAX);
        loop {
            if let Some(r) = *self.latest.borrow_and_update()
                && r.n > after
                && now_ns().saturating_sub(r.received_ns) <= limit_ns
            {
                return Ok(r);
            }
            match tokio::time::timeout_at(deadline, self.latest.changed()).await {
                Ok(Ok(())) => {}
                Ok(Err(_)) | Err(_) => return Err(self.stale(stale)),
            }
        }
    }

    async fn publish(&mut self, pose: &TmPose) -> Result<(), ArmError> {
        let msg = PoseStamped {
            header: convert::header(now_ns(), &self.settings.base_frame),
            pose: convert::pose_of(pose).ok_or_else(|| Ros2Error::Zenoh("a non-finite pose".into()))?,
        };
        self.command.put(&msg).await?;
        self.last_sent = Some(*pose);
        Ok(())
    }
}

fn close_to(a: &TmPose, b: &TmPose) -> bool {
    let d_mm = (a.position_m() - b.position_m()).norm() * 1000.0;
    let d_deg = match (a.orientation(), b.orientation()) {
        (Ok(qa), Ok(qb)) => rotation_angle_deg(&qa, &qb),
        _ => f64::INFINITY,
    };
    d_mm <= POSE_TOLERANCE_MM && d_deg <= POSE_TOLERANCE_DEG
}

impl RobotBackend for Ros2Arm {
    fn kind(&self) -> &'static str {
        "ros2"
    }

    async fn tool_pose(&mut self) -> Result<TmPose, EpisodeError> {
        Ok(self.next_reading(0).await?.pose)
    }

    async fn move_to(&mut self, pose: &SafePose) -> Result<TmPose, EpisodeError> {
        let target = *pose.pose();
        let after = (*self.latest.borrow()).map_or(0, |r| r.n);
        self.publish(&target).await?;
        let deadline = tokio::time::Instant::now() + self.settings.move_timeout;
        let mut seen = after;
        loop {
            let r = self.next_reading(seen).await?;
            seen = r.n;
            if close_to(&r.pose, &target) {
                return Ok(r.pose);
            }
            if tokio::time::Instant::now() >= deadline {
                return Err(ArmError::Timeout {
                    target: target.values(),
                    waited: self.settings.move_timeout,
                    last: r.pose.values(),
                }
                .into());
            }
        }
    }

    /// A pose interface has no joint target: the move to `home`.
    async fn move_home(&mut self, home: &SafePose, _joints_deg: [f64; 6]) -> Result<TmPose, EpisodeError> {
        self.move_to(home).await
    }

    /// Holds: the last target sent again (a pose the envelope let through), so a controller
    /// that interpolates stops there.
    async fn stop(&mut self) {
        let Some(hold) = self.last_sent else { return };
        match self.publish(&hold).await {
            Ok(()) => tracing::info!(pose = ?hold.values(), "ROS 2 arm: holding at the last pose sent"),
            Err(e) => tracing::warn!(%e, "ROS 2 arm: hold not sent"),
        }
    }

    async fn shut_down(&mut self) {
        self.stop().await;
        tracing::info!("ROS 2 arm: no more targets (the command publisher goes with the bridge)");
    }

    /// Nothing is re-sent (a restarted controller has no target; a live one holds the last
    /// pose sent, which the envelope let through): waits for a fresh reading.
    async fn reconnect(&mut self) -> Result<TmPose, EpisodeError> {
        self.last_sent = None;
        let after = (*self.latest.borrow()).map_or(0, |r| r.n);
        Ok(self.next_reading(after).await?.pose)
    }
}
