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
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ScriptError {
    /// A queue tag outside 1..=15.
    #[error("queue tag {0} is outside 1..={MAX_QUEUE_TAG}")]
    BadTag(u8),
    /// Speed outside 1..=100 % or blend over 100 %.
    #[error("motion setting {0} is out of range")]
    BadMotion(&'static str),
}

/// The script of one step: move to `pose`, then `QueueTag(tag)`.
///
/// # Errors
/// [`ScriptError`] for a tag outside 1..=15 or settings out of range.
pub fn step(pose: &SafePose, tag: u8, motion: &MotionSettings) -> Result<String, ScriptError> {
    if tag == 0 || tag > MAX_QUEUE_TAG {
        return Err(ScriptError::BadTag(tag));
    }
    if motion.speed_percent == 0 || motion.speed_percent > 100 {
        return Err(ScriptError::BadMotion("speed_percent"));
    }
    if motion.blend_percent > 100 {
        return Err(ScriptError::BadMotion("blend_percent"));
    }
    let [x, y, z, a, b, c] = pose.pose().values();
    Ok(format!(
        "PTP(\"CPP\",{x},{y},{z},{a},{b},{c},{},{},{},{})\r\nQueueTag({tag})",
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
