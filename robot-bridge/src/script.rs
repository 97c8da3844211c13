//! The TM scripts the bridge sends: one script per RL step — a point-to-point move to a
//! [`SafePose`] ending in a queue tag, so the bridge waits for the tag (never streams; the
//! controller lags above ~15 packets per second) — and the two commands that run at once even
//! while a script blocks, `StopAndClearBuffer()` and `ScriptExit()`.
//!
//! `PTP("CPP", x, y, z, Rx, Ry, Rz, speed %, acceleration ms, blend %, disable precise)`: a
//! joint-interpolated move to a Cartesian pose (mm, degrees). The values are written in the
//! shortest decimal form that reads back to the same `f64` (no exponent), so the pose the
//! controller parses is the checked pose bit for bit: a pose clamped onto a limit of the
//! envelope stays on it, where rounding to a few decimals could push it past (by ~10 µdeg).
//!
//! `PTP("JPP", J1, …, J6, speed %, acceleration ms, blend %, disable precise)`: a move to joint
//! angles (degrees), same decimals — the reset's last move to home ([`joint_move`]).

use crate::envelope::SafePose;

/// Queue tags the controller knows: 1..=15.
pub const MAX_QUEUE_TAG: u8 = 15;

/// How a step moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionSettings {
    /// Speed in percent of the robot's maximum, 1..=100.
    pub speed_percent: u32,
    /// Time to reach that speed, in milliseconds.
    pub accel_ms: u32,
    /// Blending with the next motion, 0..=100 % (0: stop at the pose).
    pub blend_percent: u32,
    /// `true` disables precise positioning (faster, less exact).
    pub disable_precise: bool,
}

impl Default for MotionSettings {
    fn default() -> Self {
        MotionSettings { speed_percent: 20, accel_ms: 200, blend_percent: 0, disable_precise: false }
    }
}

/// Why a script cannot be written.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScriptError {
    /// A queue tag outside 1..=15.
    #[error("queue tag {0} is outside 1..={MAX_QUEUE_TAG}")]
    BadTag(u8),
    /// Speed outside 1..=100 % or blend over 100 %.
    #[error("motion setting {0} is out of range")]
    BadMotion(&'static str),
    /// A joint angle that is not finite or outside the TM5-900's range (J1 is joint 1).
    #[error("joint J{joint} at {angle_deg}° is not finite or outside its limits")]
    BadJoint {
        /// 1-based, as the controller counts.
        joint: usize,
        /// The angle asked for.
        angle_deg: f64,
    },
}

fn check(tag: u8, motion: &MotionSettings) -> Result<(), ScriptError> {
    if tag == 0 || tag > MAX_QUEUE_TAG {
        return Err(ScriptError::BadTag(tag));
    }
    if motion.speed_percent == 0 || motion.speed_percent > 100 {
        return Err(ScriptError::BadMotion("speed_percent"));
    }
    if motion.blend_percent > 100 {
        return Err(ScriptError::BadMotion("blend_percent"));
    }
    Ok(())
}

/// The script of one step: move to `pose`, then `QueueTag(tag)`.
///
/// # Errors
/// [`ScriptError`] for a tag outside 1..=15 or settings out of range.
pub fn step(pose: &SafePose, tag: u8, motion: &MotionSettings) -> Result<String, ScriptError> {
    check(tag, motion)?;
    let [x, y, z, a, b, c] = pose.pose().values();
    Ok(format!(
        "PTP(\"CPP\",{x},{y},{z},{a},{b},{c},{},{},{},{})\r\nQueueTag({tag})",
        motion.speed_percent, motion.accel_ms, motion.blend_percent, motion.disable_precise
    ))
}

/// A joint move: `PTP("JPP", J1, …, J6, …)` to `joints_deg` (degrees, J1 first), then
/// `QueueTag(tag)`, the angles in the shortest decimals that read back to the same `f64`.
///
/// The bridge's reset ends with it: a `PTP("CPP", …)` to a Cartesian pose leaves the choice of
/// the inverse-kinematics branch (shoulder, elbow, wrist flips; J1/J6 turns) to the controller,
/// which solves from wherever the arm happens to be; a joint target pins the arm's
/// configuration, so every episode starts from the same joints. The caller checks that the
/// joints are the envelope's home pose (the pose does not pass through the envelope here).
///
/// # Errors
/// [`ScriptError`] for a tag outside 1..=15, settings out of range, or a joint that is not
/// finite or outside `grl_manifold::tm5::JOINT_LIMITS`.
pub fn joint_move(joints_deg: [f64; 6], tag: u8, motion: &MotionSettings) -> Result<String, ScriptError> {
    check(tag, motion)?;
    for (i, (&angle_deg, &(lo, hi))) in joints_deg.iter().zip(&grl_manifold::tm5::JOINT_LIMITS).enumerate() {
        if !angle_deg.is_finite() || !(lo.to_degrees()..=hi.to_degrees()).contains(&angle_deg) {
            return Err(ScriptError::BadJoint { joint: i + 1, angle_deg });
        }
    }
    let [a, b, c, d, e, f] = joints_deg;
    Ok(format!(
        "PTP(\"JPP\",{a},{b},{c},{d},{e},{f},{},{},{},{})\r\nQueueTag({tag})",
        motion.speed_percent, motion.accel_ms, motion.blend_percent, motion.disable_precise
    ))
}

/// Stops the motion and clears the queue (runs at once, even while a script blocks).
pub const STOP: &str = "StopAndClearBuffer()";

/// Leaves the Listen node (runs at once).
pub const EXIT: &str = "ScriptExit()";

/// The six pose values of a `PTP("CPP", …)` line, as written (for the emulator and for tests
/// that check what is sent).
#[must_use]
pub fn ptp_pose(line: &str) -> Option<[f64; 6]> {
    let args = line.trim().strip_prefix("PTP(\"CPP\",")?.strip_suffix(')')?;
    let v: Vec<f64> = args.split(',').take(6).map(|x| x.trim().parse().ok()).collect::<Option<_>>()?;
    v.try_into().ok()
}
