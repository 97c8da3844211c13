//! The emulated robot's world without I/O: the [`ListenNode`] state machine, the TM5-900 arm
//! that runs its motion queue in time, and the [`Plate`] with the ball that the tool holds.
//! The `tm-emulator` puts it behind TCP and Zenoh; tests drive it directly.
//!
//! Motion, as the controller runs it:
//! - `PTP("CPP", …)`: the target pose is solved with the TM5-900's inverse kinematics
//!   ([`grl_manifold::tm5::inverse_pose`], warm-started from the current joints; joint limits
//!   checked) and the joints move together (synchronised) along a trapezoidal speed profile.
//!   Each joint `j` may reach `v_j = speed% · v_max,j` ([`tm5::MAX_JOINT_SPEED`]) after the
//!   acceleration time `t_a`; a joint travelling `d_j` needs `T_j = d_j / v_j + t_a` (or
//!   `2·√(d_j t_a / v_j)` when it never reaches `v_j`); the move takes `T = max_j T_j`.
//! - `Line("CPP", …)`: the tool moves on a straight line with the orientation slerped, at
//!   `speed% ·` [`MAX_LINEAR_SPEED_MM_S`] / [`MAX_ANGULAR_SPEED_DEG_S`] with the same profile;
//!   the joints follow by IK at every sub-step.
//! - `Move_PTP("CPP"|"TPP", …)`: resolved against the pose when the move starts, then as `PTP`;
//!   a PVT point (`PVTPoint` in `PVTEnter(1)` … `PVTExit()`): a straight line with the
//!   orientation slerped, taking exactly its duration (constant speed; the point's velocities
//!   are not used).
//! - An unreachable pose or a joint limit faults the project ([`ListenNode::fault`]): the queue
//!   is cleared and the flow leaves the Listen node, as a TMflow project stops on an error.
//! - `StopAndClearBuffer()` (and `ScriptExit()`, a fault) halts the move being run where the arm
//!   is, besides emptying the queue.
//! - When a move ends, the tool pose is set to the commanded pose exactly (so a pose read back
//!   equals the one sent), and a queue tag completes when the motion before it has ended.
//!
//! Time is advanced by the caller: [`World::advance`] by a duration (the emulator's clock, scaled
//! or not), or [`World::run_queue`] runs everything queued at once and then lets the ball roll
//! for a dwell — the *lockstep* clock, which makes runs deterministic. The ball is stepped at
//! most [`MOTION_SUBSTEP_S`] at a time along the motion, so it feels the tilt as it changes.

use crate::codec::Packet;
use crate::listen_node::{ConnId, ListenNode, Motion, Move, Path, Speed, Target};
use crate::plate::{Plate, PlateError};
use crate::pose::TmPose;
use grl_manifold::UnitQuat;
use grl_manifold::tm5;
use nalgebra::{Vector2, Vector3, Vector6};

/// Largest ball sub-step along a motion (s).
pub const MOTION_SUBSTEP_S: f64 = 0.005;
/// `Line` speed at 100 % (mm/s) — the TM5-900's rated tool speed is 1.1 m/s; 1 m/s is used.
pub const MAX_LINEAR_SPEED_MM_S: f64 = 1000.0;
/// `Line` angular speed at 100 % (°/s).
pub const MAX_ANGULAR_SPEED_DEG_S: f64 = 180.0;
/// Most poses [`World::commanded`] keeps.
pub const COMMANDED_HISTORY: usize = 100_000;

/// Why the world could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WorldError {
    /// The start pose cannot be reached by the arm.
    #[error("the start pose {pose:?} is not reachable: {why}")]
    Unreachable {
        /// The pose.
        pose: [f64; 6],
        /// The IK's reason.
        why: String,
    },
    /// The plate's configuration or start position.
    #[error("plate: {0}")]
    Plate(#[from] PlateError),
}

/// The move being run.
#[derive(Debug, Clone)]
struct Running {
    path: Path,
    to_pose: TmPose,
    from_q: Vector6<f64>,
    to_q: Vector6<f64>,
    from_pose: TmPose,
    from_orientation: UnitQuat,
    to_orientation: UnitQuat,
    duration_s: f64,
    elapsed_s: f64,
    ramp: f64,
}

/// A motion fault (the emulator logs it).
#[derive(Debug, Clone, PartialEq)]
pub struct Fault {
    /// The pose asked for.
    pub pose: TmPose,
    /// Why it cannot be reached.
    pub why: String,
}

/// What one [`World::advance`] / [`World::run_queue`] produced.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Events {
    /// Packets to push to every Listen-node client (queue tags done).
    pub pushes: Vec<Packet>,
    /// Replies of scripts that finished after their packet was answered (held by a wait), each
    /// for the connection that sent the script.
    pub replies: Vec<(ConnId, Packet)>,
    /// Faults (the flow left the Listen node).
    pub faults: Vec<Fault>,
}

/// The emulated controller, arm and plate (see the module docs).
#[derive(Debug, Clone)]
pub struct World {
    /// The controller's protocol state.
    pub node: ListenNode,
    /// The ball on the plate.
    pub plate: Plate,
    joints: Vector6<f64>,
    running: Option<Running>,
    time_s: f64,
    version: u64,
    commanded: Vec<TmPose>,
    history: BallHistory,
}

/// The ball's recent path in emulated time, for a camera whose picture lags
/// ([`World::ball_at`]): `(time, position)` after every roll of at most [`MOTION_SUBSTEP_S`],
/// kept for `window_s` (0: nothing is kept and rolls are not split, as without a camera lag).
#[derive(Debug, Clone, Default)]
struct BallHistory {
    window_s: f64,
    samples: std::collections::VecDeque<(f64, Vector2<f64>)>,
}

impl BallHistory {
    fn record(&mut self, time_s: f64, position: Vector2<f64>) {
        if self.window_s <= 0.0 {
            return;
        }
        self.samples.push_back((time_s, position));
        // Keep one sample at or before the window's start, so any time in it can be looked up.
        while self.samples.len() > 2 && self.samples[1].0 <= time_s - self.window_s {
            self.samples.pop_front();
        }
    }

    /// Linear interpolation between the samples around `t`; before the first sample, the first.
    fn at(&self, t: f64) -> Option<Vector2<f64>> {
        let first = self.samples.front()?;
        if t <= first.0 {
            return Some(first.1);
        }
        let i = self.samples.partition_point(|(ti, _)| *ti <= t);
        if i >= self.samples.len() {
            return self.samples.back().map(|s| s.1);
        }
        let ((t0, p0), (t1, p1)) = (self.samples[i - 1], self.samples[i]);
        let w = if t1 > t0 { (t - t0) / (t1 - t0) } else { 1.0 };
        Some(p0 + (p1 - p0) * w)
    }
}

fn rotation_of(pose: &TmPose) -> nalgebra::Matrix3<f64> {
    pose.rotation()
}

/// The normalised trapezoidal profile: progress `s ∈ [0, 1]` at phase `τ ∈ [0, 1]` with ramps
/// of fraction `ρ ≤ ½` at both ends (peak speed `1 / (1 − ρ)`).
#[must_use]
pub fn trapezoid(tau: f64, ramp: f64) -> f64 {
    let tau = tau.clamp(0.0, 1.0);
    let r = ramp.clamp(0.0, 0.5);
    if r == 0.0 {
        return tau;
    }
    let v = 1.0 / (1.0 - r);
    if tau < r {
        v * tau * tau / (2.0 * r)
    } else if tau <= 1.0 - r {
        v * (tau - r / 2.0)
    } else {
        1.0 - v * (1.0 - tau) * (1.0 - tau) / (2.0 * r)
    }
}

/// Time to travel `d` at top speed `v` with acceleration time `t_a` (see the module docs).
#[must_use]
pub fn travel_time(d: f64, v: f64, t_a: f64) -> f64 {
    if d <= 0.0 {
        0.0
    } else if t_a <= 0.0 {
        d / v
    } else if d >= v * t_a {
        d / v + t_a
    } else {
        2.0 * (d * t_a / v).sqrt()
    }
}

impl World {
    /// A controller in the Listen node `node_name` with the arm at `start` (solved by IK from
    /// [`tm5::HOME`]) and the ball at `ball_start_m` on the plate.
    ///
    /// # Errors
    /// [`WorldError`] if the pose is unreachable or the plate refuses its configuration.
    pub fn new(node_name: &str, start: TmPose, plate: Plate) -> Result<World, WorldError> {
        let joints =
            tm5::inverse_pose(&start.position_m(), &rotation_of(&start), &Vector6::from_column_slice(&tm5::HOME))
                .map_err(|e| WorldError::Unreachable { pose: start.values(), why: e.to_string() })?;
        let mut node = ListenNode::new(node_name, start);
        node.set_state(start, Some(joints_deg(&joints)));
        Ok(World {
            node,
            plate,
            joints,
            running: None,
            time_s: 0.0,
            version: 0,
            commanded: Vec::new(),
            history: BallHistory::default(),
        })
    }

    /// Emulated seconds since the start.
    #[must_use]
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// Keeps the ball's path of the last `window_s` emulated seconds for [`World::ball_at`]
    /// (a camera with a latency); `0` keeps nothing. Non-finite or negative: `0`.
    pub fn keep_ball_history(&mut self, window_s: f64) {
        self.history.window_s = if window_s.is_finite() { window_s.max(0.0) } else { 0.0 };
        self.history.samples.clear();
        self.history.record(self.time_s, self.plate.state().position_m);
    }

    /// Where the ball was at emulated time `t_s`: linearly interpolated between the positions
    /// recorded after each roll (at most [`MOTION_SUBSTEP_S`] apart), the oldest kept one before
    /// the history (a ball placed is taken to have been there), the current one after now or
    /// without a history ([`World::keep_ball_history`]).
    #[must_use]
    pub fn ball_at(&self, t_s: f64) -> Vector2<f64> {
        let now = self.plate.state().position_m;
        if t_s >= self.time_s {
            return now;
        }
        self.history.at(t_s).unwrap_or(now)
    }

    /// Counts the changes of the world the lockstep clock makes (a new camera noise sample each).
    #[must_use]
    pub fn version(&self) -> u64 {
        self.version
    }

    /// The joint angles (rad).
    #[must_use]
    pub fn joints(&self) -> &Vector6<f64> {
        &self.joints
    }

    /// Every pose the controller was commanded to move to, oldest first: what the robot was sent,
    /// for tests and audits. A pose is recorded when its `PTP`/`Line` is taken from the queue to
    /// run — reachable or not (an unreachable one faults the project right after) — so motions
    /// cleared by `StopAndClearBuffer()` before they started are not in it. At most
    /// [`COMMANDED_HISTORY`] poses are kept: when full, the oldest tenth is dropped at once.
    #[must_use]
    pub fn commanded(&self) -> &[TmPose] {
        &self.commanded
    }

    /// Records a pose taken from the queue (see [`World::commanded`]).
    fn record_commanded(&mut self, pose: TmPose) {
        if self.commanded.len() >= COMMANDED_HISTORY {
            self.commanded.drain(..COMMANDED_HISTORY / 10);
        }
        self.commanded.push(pose);
    }

    /// Whether a move is running or queued.
    #[must_use]
    pub fn is_moving(&self) -> bool {
        self.running.is_some() || !self.node.queued().is_empty()
    }

    /// Places the ball at rest (the emulator's reset; on a robot the operator does it).
    ///
    /// # Errors
    /// [`PlateError`] for a position off the plate.
    pub fn place_ball(&mut self, position_m: Vector2<f64>) -> Result<(), PlateError> {
        self.plate.place(position_m)?;
        self.version += 1;
        // The ball was put down: no path before it.
        self.history.samples.clear();
        self.history.record(self.time_s, self.plate.state().position_m);
        Ok(())
    }

    /// Starts the next queued motion, completing tags on the way; `false` when nothing runs.
    fn start_next(&mut self, events: &mut Events) -> bool {
        while self.running.is_none() {
            match self.node.pop_motion() {
                None => return false,
                Some(Motion::Tag(t)) => events.pushes.push(self.node.complete_tag(t)),
                Some(motion) => {
                    if !self.begin(&motion, events) {
                        return false;
                    }
                }
            }
        }
        true
    }

    /// Starts a motion (not a tag): records it as commanded and plans it; a pose the arm cannot
    /// reach faults the project (`false`).
    fn begin(&mut self, motion: &Motion, events: &mut Events) -> bool {
        let (m, fixed) = self.as_move(motion);
        match self.plan(&m, fixed) {
            Ok(r) => {
                self.record_commanded(r.to_pose);
                self.running = Some(r);
                true
            }
            Err((pose, why)) => {
                self.record_commanded(pose);
                events.faults.push(Fault { pose, why });
                self.node.fault();
                false
            }
        }
    }

    /// Moves the running motion on by at most `limit` (and [`MOTION_SUBSTEP_S`]) and rolls the
    /// ball along; the time taken, or `None` when the move left the arm's reach (a fault).
    fn substep(&mut self, limit: f64, events: &mut Events) -> Option<f64> {
        let r = self.running.as_mut()?;
        let h = limit.min(MOTION_SUBSTEP_S).min((r.duration_s - r.elapsed_s).max(0.0));
        r.elapsed_s += h;
        if let Err(why) = self.follow() {
            let pose = self.running.take().map_or(*self.node.pose(), |r| r.to_pose);
            events.faults.push(Fault { pose, why });
            self.node.fault();
            return None;
        }
        self.roll(h);
        Some(h)
    }

    /// A motion as an absolute move (a relative one from where the arm is now), with the fixed
    /// duration of a PVT point.
    fn as_move(&self, motion: &Motion) -> (Move, Option<f64>) {
        match motion {
            Motion::To(m) => (*m, None),
            Motion::Relative(r) => (r.resolve(self.node.pose(), &joints_deg(&self.joints)), None),
            Motion::Timed { target, duration_s } => {
                let path = if matches!(target, Target::Joints(_)) { Path::Joint } else { Path::Line };
                (Move { target: *target, path, speed: Speed::Percent(100.0), accel_ms: 0.0 }, Some(*duration_s))
            }
            // Tags are completed by the callers; never planned.
            Motion::Tag(_) => (
                Move {
                    target: Target::Pose(*self.node.pose()),
                    path: Path::Joint,
                    speed: Speed::Percent(100.0),
                    accel_ms: 0.0,
                },
                Some(0.0),
            ),
        }
    }

    /// Plans a move from where the arm is: its joints and pose at the end and its duration; the
    /// pose it was sent to and why, when the arm cannot get there.
    fn plan(&self, m: &Move, fixed_duration_s: Option<f64>) -> Result<Running, (TmPose, String)> {
        let from_pose = *self.node.pose();
        let (to_q, to_pose) = match m.target {
            Target::Pose(pose) => {
                let q = tm5::inverse_pose(&pose.position_m(), &pose.rotation(), &self.joints)
                    .map_err(|e| (pose, e.to_string()))?;
                (q, pose)
            }
            Target::Joints(deg) => {
                let q = Vector6::from_iterator(deg.iter().map(|d| d.to_radians()));
                let pose = pose_of(&q).map_err(|e| (from_pose, e))?;
                if let Some(j) = (0..6).find(|&j| !(tm5::JOINT_LIMITS[j].0..=tm5::JOINT_LIMITS[j].1).contains(&q[j])) {
                    let (lo, hi) = tm5::JOINT_LIMITS[j];
                    return Err((
                        pose,
                        format!(
                            "joint {} = {:.3}° is outside its limits [{:.1}°, {:.1}°]",
                            j + 1,
                            deg[j],
                            lo.to_degrees(),
                            hi.to_degrees()
                        ),
                    ));
                }
                (q, pose)
            }
        };
        let from_orientation = from_pose.orientation().map_err(|e| (to_pose, e.to_string()))?;
        let to_orientation = to_pose.orientation().map_err(|e| (to_pose, e.to_string()))?;
        let t_a = m.accel_ms / 1000.0;
        let duration_s = match (m.path, m.speed) {
            (Path::Joint, speed) => {
                let frac = match speed {
                    Speed::Percent(p) => p / 100.0,
                    Speed::MmPerS(v) => (v / MAX_LINEAR_SPEED_MM_S).min(1.0),
                };
                (0..6)
                    .map(|j| travel_time((to_q[j] - self.joints[j]).abs(), frac * tm5::MAX_JOINT_SPEED[j], t_a))
                    .fold(0.0, f64::max)
            }
            (Path::Line, speed) => {
                let (linear, angular) = match speed {
                    Speed::Percent(p) => (p / 100.0 * MAX_LINEAR_SPEED_MM_S, p / 100.0 * MAX_ANGULAR_SPEED_DEG_S),
                    Speed::MmPerS(v) => (v, MAX_ANGULAR_SPEED_DEG_S),
                };
                let d_mm = (to_pose.position_m() - from_pose.position_m()).norm() * 1000.0;
                let angle_deg = crate::envelope::rotation_angle_deg(&from_orientation, &to_orientation);
                travel_time(d_mm, linear, t_a).max(travel_time(angle_deg, angular, t_a))
            }
        };
        let (duration_s, t_a) = match fixed_duration_s {
            Some(d) => (d, 0.0),
            None => (duration_s, t_a),
        };
        let ramp = if duration_s > 0.0 { (t_a / duration_s).min(0.5) } else { 0.0 };
        Ok(Running {
            path: m.path,
            to_pose,
            from_q: self.joints,
            to_q,
            from_pose,
            from_orientation,
            to_orientation,
            duration_s,
            elapsed_s: 0.0,
            ramp,
        })
    }

    /// Moves the arm along the running motion to its elapsed time; `Err` for a `Line` that
    /// leaves the arm's reach.
    fn follow(&mut self) -> Result<(), String> {
        let Some(r) = &self.running else { return Ok(()) };
        let s = if r.duration_s > 0.0 { trapezoid(r.elapsed_s / r.duration_s, r.ramp) } else { 1.0 };
        let done = r.elapsed_s >= r.duration_s;
        if done {
            let (pose, q) = (r.to_pose, r.to_q);
            self.joints = q;
            self.node.set_state(pose, Some(joints_deg(&q)));
            self.running = None;
            return Ok(());
        }
        match r.path {
            Path::Joint => {
                let q = r.from_q + (r.to_q - r.from_q) * s;
                let pose = pose_of(&q)?;
                self.joints = q;
                self.node.set_state(pose, Some(joints_deg(&q)));
            }
            Path::Line => {
                let p = r.from_pose.position_m() + (r.to_pose.position_m() - r.from_pose.position_m()) * s;
                let q_unit = crate::envelope::toward(&r.from_orientation, &r.to_orientation, s);
                let pose = TmPose::from_position_orientation(p, &q_unit);
                let q = tm5::inverse_pose(&p, &pose.rotation(), &self.joints).map_err(|e| e.to_string())?;
                self.joints = q;
                self.node.set_state(pose, Some(joints_deg(&q)));
            }
        }
        Ok(())
    }

    /// Drops the move being run if the controller halted since the last look
    /// ([`ListenNode::take_halt`]): the arm stays where it is, as after `StopAndClearBuffer()`.
    fn halt_if_stopped(&mut self) {
        if self.node.take_halt() {
            self.running = None;
        }
    }

    /// Advances the emulated clock by `dt_s`: runs the queue in time and rolls the ball.
    pub fn advance(&mut self, dt_s: f64) -> Events {
        self.halt_if_stopped();
        let mut events = Events::default();
        let mut left = dt_s.max(0.0);
        while left > 0.0 {
            // Paused: the arm holds where it is, the ball rolls on.
            if self.node.is_paused() || !self.start_next(&mut events) {
                self.roll(left);
                break;
            }
            if let Some(h) = self.substep(left, &mut events) {
                left -= h;
            }
        }
        // Tags right after the last move complete at once.
        if !self.node.is_paused() {
            self.start_next(&mut events);
        }
        events.replies.extend(self.node.take_outbox());
        events
    }

    /// The lockstep clock: runs everything queued to its end in emulated time, and after each
    /// queue tag lets the ball roll `dwell_s` more before the tag completes.
    pub fn run_queue(&mut self, dwell_s: f64) -> Events {
        self.halt_if_stopped();
        let mut events = Events::default();
        while !self.node.is_paused() {
            while self.running.is_some() && self.substep(f64::INFINITY, &mut events).is_some() {}
            match self.node.pop_motion() {
                None => break,
                Some(Motion::Tag(t)) => {
                    self.roll(dwell_s);
                    self.version += 1;
                    events.pushes.push(self.node.complete_tag(t));
                }
                Some(motion) => {
                    self.begin(&motion, &mut events);
                }
            }
        }
        events.replies.extend(self.node.take_outbox());
        events
    }

    /// Rolls the ball for `dt_s` under the current tool orientation.
    /// With a ball history kept, in pieces of at most [`MOTION_SUBSTEP_S`], each recorded.
    fn roll(&mut self, dt_s: f64) {
        if dt_s <= 0.0 {
            return;
        }
        let rotation = self.node.pose().rotation();
        let pieces = if self.history.window_s > 0.0 {
            (dt_s / MOTION_SUBSTEP_S * (1.0 - 1e-12)).ceil().max(1.0) as u64
        } else {
            1
        };
        let h = dt_s / pieces as f64;
        for _ in 0..pieces {
            if let Err(e) = self.plate.step(&rotation, h) {
                tracing::error!(%e, "ball simulation step refused");
            }
            self.time_s += h;
            self.history.record(self.time_s, self.plate.state().position_m);
        }
        self.node.set_time(self.time_s);
    }
}

/// The tool pose at joints `q` (forward kinematics).
fn pose_of(q: &Vector6<f64>) -> Result<TmPose, String> {
    let frame = tm5::forward_pose(q);
    let p = Vector3::new(frame[(0, 3)], frame[(1, 3)], frame[(2, 3)]);
    let rot = frame.fixed_view::<3, 3>(0, 0).into_owned();
    let q_unit = UnitQuat::from_rotation_matrix(&rot).map_err(|e| e.to_string())?;
    Ok(TmPose::from_position_orientation(p, &q_unit))
}

fn joints_deg(q: &Vector6<f64>) -> [f64; 6] {
    [q[0], q[1], q[2], q[3], q[4], q[5]].map(f64::to_degrees)
}
