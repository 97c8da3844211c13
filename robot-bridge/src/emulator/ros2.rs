//! The ROS 2 arm simulator: the emulator's arm (the TM5-900's kinematics, joint limits and
//! motion in time, [`crate::world`]) behind ROS 2 topics over Zenoh, as a ROS 2 arm with a
//! Cartesian pose controller presents itself:
//!
//! - it subscribes to `geometry_msgs/PoseStamped` targets on the command topic (in the base
//!   frame; other frames are refused and logged) and moves to each as the Listen node moves to a
//!   `PTP("CPP", …)` — the same trapezoid, the same limits; an unreachable target stops the
//!   project as on the TM5 (the arm stays, nothing more moves until `enter`);
//! - it publishes, at `rate_hz` (wall time), the tool pose on `/tf` (`base_frame` →
//!   `tool_frame`), on the pose topic (`PoseStamped`) and the joints on `/joint_states`;
//!   the control `feedback` (`off` / `on`) stops and restarts these (a stale pose for tests).
//!
//! The node's tokens (`NN`, `MS` on the command topic, `MP` on the three it publishes) are
//! declared under rmw_zenoh's layout.

use super::{Clock, Shared};
use crate::messages::Script;
use crate::pose::TmPose;
use crate::ros2_node::{Node, Ros2Error, convert};
use crate::telemetry::JOINT_NAMES;
use grl_ros2::keys::{KeyLayout, Qos};
use grl_ros2::msgs::geometry_msgs::{PoseStamped, TransformStamped};
use grl_ros2::msgs::sensor_msgs::JointState;
use grl_ros2::msgs::tf2_msgs::TFMessage;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;
use tokio::sync::mpsc;

/// The simulator's topics and rate.
#[derive(Debug, Clone, PartialEq)]
pub struct Ros2Sim {
    /// rmw_zenoh (with a domain id) or the DDS bridge's layout.
    pub layout: KeyLayout,
    /// The node's namespace.
    pub namespace: String,
    /// The node's name.
    pub node: String,
    /// Targets in.
    pub command_topic: String,
    /// The tool pose out.
    pub pose_topic: String,
    /// The base frame.
    pub base_frame: String,
    /// The tool frame.
    pub tool_frame: String,
    /// Publications per wall second.
    pub rate_hz: f64,
    /// The speed of each move, % of the joints' top speeds (the bridge's `motion.speed_percent`
    /// default).
    pub speed_percent: u32,
    /// The acceleration time of each move (ms).
    pub accel_ms: u32,
}

impl Default for Ros2Sim {
    fn default() -> Self {
        Ros2Sim {
            layout: KeyLayout::RmwZenoh { domain_id: 0 },
            namespace: "/".into(),
            node: "tm5_arm".into(),
            command_topic: "/target_pose".into(),
            pose_topic: "/tool_pose".into(),
            base_frame: "base".into(),
            tool_frame: "tool".into(),
            rate_hz: 100.0,
            speed_percent: 20,
            accel_ms: 200,
        }
    }
}

/// The Listen-node connection id the ROS 2 commands come in on (no TCP client has it).
const ROS_CONN: crate::listen_node::ConnId = u64::MAX;

/// Starts the node; the returned tasks run until aborted.
pub(super) async fn start(
    session: zenoh::Session,
    sim: Ros2Sim,
    shared: Arc<Shared>,
) -> Result<Vec<tokio::task::JoinHandle<()>>, Ros2Error> {
    if !(sim.rate_hz.is_finite() && sim.rate_hz > 0.0 && sim.rate_hz <= 1000.0) {
        return Err(Ros2Error::Zenoh(format!("ros2 rate_hz = {}: must be in (0, 1000]", sim.rate_hz)));
    }
    let node = Node::open(session, sim.layout, &sim.namespace, &sim.node).await?;
    let (tx, mut targets) = mpsc::channel::<PoseStamped>(64);
    let subscription = node
        .subscribe::<PoseStamped, _>(&sim.command_topic, Qos::keep_last(1), move |m, _| {
            if tx.try_send(m).is_err() {
                tracing::warn!("ROS 2 targets arrive faster than they are taken: one dropped");
            }
        })
        .await?;
    let tf = node.publisher::<TFMessage>("/tf", Qos::keep_last(100)).await?;
    let pose = node.publisher::<PoseStamped>(&sim.pose_topic, Qos::keep_last(10)).await?;
    let joints = node.publisher::<JointState>("/joint_states", Qos::keep_last(10)).await?;
    shared.lock().node.connect(ROS_CONN);
    tracing::info!(command = %sim.command_topic, pose = %sim.pose_topic, layout = ?sim.layout, "ROS 2 arm simulator running");

    let base = sim.base_frame.clone();
    let (speed, accel) = (sim.speed_percent.clamp(1, 100), sim.accel_ms.min(10_000));
    let commands = Arc::clone(&shared);
    let command_task = tokio::spawn(async move {
        let _keep = subscription;
        let mut n = 0u64;
        while let Some(m) = targets.recv().await {
            if m.header.frame_id != base {
                tracing::warn!(frame = %m.header.frame_id, "ROS 2 target refused: not in the base frame {base}");
                continue;
            }
            let Some(target) = convert::tm_pose_of(&m.pose) else {
                tracing::warn!("ROS 2 target refused: not a finite pose with a unit quaternion");
                continue;
            };
            n += 1;
            tracing::info!(pose = ?target.values(), "ROS 2 target received");
            move_to(&commands, &target, n, (speed, accel));
        }
    });

    let period = Duration::from_secs_f64(1.0 / sim.rate_hz);
    let feedback_task = tokio::spawn(async move {
        let _node = node;
        let mut interval = tokio::time::interval(period);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            interval.tick().await;
            if !shared.feedback_on.load(Ordering::Relaxed) {
                continue;
            }
            let (tool, q) = {
                let w = shared.lock();
                (*w.node.pose(), *w.joints())
            };
            let now = crate::camera::now_ns();
            let (Some(p), Some(t)) = (convert::pose_of(&tool), convert::transform_of(&tool)) else { continue };
            let header = convert::header(now, &sim.base_frame);
            let tf_msg = TFMessage {
                transforms: vec![TransformStamped {
                    header: header.clone(),
                    child_frame_id: sim.tool_frame.clone(),
                    transform: t,
                }],
            };
            let js = JointState {
                header: convert::header(now, ""),
                name: JOINT_NAMES.iter().map(|n| (*n).to_string()).collect(),
                position: q.iter().copied().collect(),
                velocity: vec![],
                effort: vec![],
            };
            let sent = async {
                tf.put(&tf_msg).await?;
                pose.put(&PoseStamped { header, pose: p }).await?;
                joints.put(&js).await
            };
            if let Err(e) = sent.await {
                tracing::warn!(%e, "ROS 2 feedback not published");
            }
        }
    });
    Ok(vec![command_task, feedback_task])
}

/// Runs one target as the Listen node runs `PTP("CPP", pose, speed %, accel ms, 0, false)` and
/// a queue tag (in lockstep, to its end and the dwell at once).
fn move_to(shared: &Shared, target: &TmPose, n: u64, (speed, accel): (u32, u32)) {
    let v = target.values().map(|x| format!("{x}"));
    let text = format!("PTP(\"CPP\",{},{speed},{accel},0,false)\r\nQueueTag(1)", v.join(","));
    let Ok(script) = Script::new(format!("ros2_{n}"), text) else { return };
    let events = {
        let mut w = shared.lock();
        if !w.node.is_active() {
            tracing::warn!("ROS 2 target ignored: the project is stopped (control `enter`)");
            return;
        }
        let _replies = w.node.handle(ROS_CONN, Ok(script.to_packet()));
        let mut events = match shared.clock {
            Clock::Lockstep { dwell_s } => w.run_queue(dwell_s),
            Clock::Realtime { .. } => super::Events::default(),
        };
        events.replies.extend(w.node.take_outbox());
        events
    };
    shared.publish(events);
}
