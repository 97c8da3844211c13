//! The safety envelope: every pose the bridge sends has passed it. A robot is not a simulator —
//! whatever the server answers (a huge action, a stale one, a bug), the robot only ever gets
//! poses inside the configured limits.
//!
//! The limits ([`EnvelopeConfig`]):
//! - **tilt**: the orientation stays within `max_tilt_deg` (geodesic rotation angle) of the home
//!   orientation;
//! - **step**: one step rotates by at most `max_step_deg` and moves by at most `max_step_mm`;
//! - **box**: the position stays inside `[box_min_mm, box_max_mm]` (per axis, robot base frame);
//! - **speed**: the step's rotation over its duration is at most `max_deg_per_s`, its translation
//!   at most `max_mm_per_s`.
//!
//! An action outside is **clamped** (the pose is moved onto the envelope along the geodesic /
//! the straight line, and what was clamped is reported) or **refused** ([`Violation`]), as
//! configured. A non-finite pose is always refused. The only way to get a [`SafePose`] — the
//! type the motion scripts take — is [`Envelope::check`], so an unchecked pose cannot be sent.
//!
//! Orientation distances are rotation angles, `2·arccos |⟨q₁, q₂⟩|` (the task distance on S³
//! doubled: a unit quaternion's half-angle), so `max_tilt_deg = 20` means "at most 20° away".

use crate::pose::TmPose;
use grl_manifold::{Manifold, Sphere3, UnitQuat};
use nalgebra::Vector3;

/// What to do with an action outside the envelope.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum OnViolation {
    /// Move it onto the envelope and send that (the default).
    #[default]
    Clamp,
    /// Send nothing for this step.
    Refuse,
}

/// The limits (see the module docs); angles in degrees, lengths in millimetres, times in seconds.
#[derive(Debug, Clone, PartialEq)]
pub struct EnvelopeConfig {
    /// The orientation every tilt is measured from.
    pub home: UnitQuat,
    /// Largest rotation angle from `home`.
    pub max_tilt_deg: f64,
    /// Largest rotation angle of one step.
    pub max_step_deg: f64,
    /// Largest translation of one step.
    pub max_step_mm: f64,
    /// The position box, lower corner.
    pub box_min_mm: [f64; 3],
    /// The position box, upper corner.
    pub box_max_mm: [f64; 3],
    /// Largest angular speed of a step.
    pub max_deg_per_s: f64,
    /// Largest linear speed of a step.
    pub max_mm_per_s: f64,
    /// Clamp or refuse.
    pub on_violation: OnViolation,
}

/// Why a configuration or a pose was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Violation {
    /// A limit is not positive and finite, or the box is empty.
    #[error("envelope setting {0} is not usable")]
    BadConfig(&'static str),
    /// A pose or duration holds NaN/∞ (always refused).
    #[error("the {0} is not finite")]
    NonFinite(&'static str),
    /// The step's duration is not positive.
    #[error("a step must take a positive time, got {0} s")]
    BadDuration(f64),
    /// Outside the envelope with `on_violation = refuse`.
    #[error("outside the safety envelope ({}): refused", limits.iter().map(|l| l.name()).collect::<Vec<_>>().join(", "))]
    Outside {
        /// The limits the pose broke.
        limits: Vec<Limit>,
    },
}

/// One limit of the envelope.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Limit {
    /// `max_tilt_deg`.
    Tilt,
    /// `max_step_deg` or `max_deg_per_s`.
    Rotation,
    /// `box_min_mm` / `box_max_mm`.
    Box,
    /// `max_step_mm` or `max_mm_per_s`.
    Translation,
}

impl Limit {
    /// The limit's name, as in the config.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Limit::Tilt => "tilt",
            Limit::Rotation => "rotation per step",
            Limit::Box => "position box",
            Limit::Translation => "translation per step",
        }
    }
}

/// A pose that passed the envelope; only [`Envelope::check`] makes one.
#[derive(Debug, Clone, PartialEq)]
pub struct SafePose {
    pose: TmPose,
    orientation: UnitQuat,
    position_mm: Vector3<f64>,
}

impl SafePose {
    /// The TM pose to send.
    #[must_use]
    pub fn pose(&self) -> &TmPose {
        &self.pose
    }

    /// Its orientation.
    #[must_use]
    pub fn orientation(&self) -> &UnitQuat {
        &self.orientation
    }

    /// Its position in millimetres.
    #[must_use]
    pub fn position_mm(&self) -> Vector3<f64> {
        self.position_mm
    }
}

/// What [`Envelope::check`] let through.
#[derive(Debug, Clone, PartialEq)]
pub struct Checked {
    /// The pose to send.
    pub pose: SafePose,
    /// The limits it was clamped to (empty: sent as asked).
    pub clamped: Vec<Limit>,
}

/// A checked envelope configuration.
#[derive(Debug, Clone, PartialEq)]
pub struct Envelope {
    config: EnvelopeConfig,
}

/// The rotation angle between two orientations, in degrees.
#[must_use]
pub fn rotation_angle_deg(a: &UnitQuat, b: &UnitQuat) -> f64 {
    (2.0 * a.antipodal_dist(b)).to_degrees()
}

/// The orientation `t` of the way from `a` to `b` along the (shorter) geodesic, `t ∈ [0, 1]`:
/// `Exp_a(t · Log_a(b))` with `b` on `a`'s hemisphere (slerp).
#[must_use]
pub fn toward(a: &UnitQuat, b: &UnitQuat, t: f64) -> UnitQuat {
    let b = b.to_hemisphere_of(a);
    match Sphere3.log(a, &b) {
        Ok(v) => Sphere3.exp(a, &(v * t)).unwrap_or(*a),
        Err(_) => *a,
    }
}

/// Slack for rounding when clamping onto a limit, so the clamped value passes the same test.
const SHRINK: f64 = 1.0 - 1e-9;

impl Envelope {
    /// An envelope with these limits.
    ///
    /// # Errors
    /// [`Violation::BadConfig`] for a non-positive or non-finite limit or an empty box.
    pub fn new(config: EnvelopeConfig) -> Result<Envelope, Violation> {
        let positive = |x: f64| x.is_finite() && x > 0.0;
        for (name, x) in [
            ("max_tilt_deg", config.max_tilt_deg),
            ("max_step_deg", config.max_step_deg),
            ("max_step_mm", config.max_step_mm),
            ("max_deg_per_s", config.max_deg_per_s),
            ("max_mm_per_s", config.max_mm_per_s),
        ] {
            if !positive(x) {
                return Err(Violation::BadConfig(name));
            }
        }
        if config.max_tilt_deg > 180.0 {
            return Err(Violation::BadConfig("max_tilt_deg"));
        }
        let finite = config.box_min_mm.iter().chain(&config.box_max_mm).all(|x| x.is_finite());
        if !finite || (0..3).any(|i| config.box_min_mm[i] > config.box_max_mm[i]) {
            return Err(Violation::BadConfig("box_min_mm / box_max_mm"));
        }
        Ok(Envelope { config })
    }

    /// The limits.
    #[must_use]
    pub fn config(&self) -> &EnvelopeConfig {
        &self.config
    }

    /// Whether `pose` (reached from `from` in `duration_s`) is inside every limit, and which it
    /// breaks.
    #[must_use]
    pub fn broken_limits(&self, from: &SafePose, pose: &TmPose, duration_s: f64) -> Vec<Limit> {
        let c = &self.config;
        let mut broken = Vec::new();
        let (Ok(q), p) = (pose.orientation(), pose_mm(pose)) else {
            return vec![Limit::Tilt, Limit::Rotation, Limit::Box, Limit::Translation];
        };
        if rotation_angle_deg(&c.home, &q) > c.max_tilt_deg {
            broken.push(Limit::Tilt);
        }
        if rotation_angle_deg(&from.orientation, &q) > self.max_rotation(duration_s) {
            broken.push(Limit::Rotation);
        }
        if (0..3).any(|i| p[i] < c.box_min_mm[i] || p[i] > c.box_max_mm[i]) {
            broken.push(Limit::Box);
        }
        if (p - from.position_mm).norm() > self.max_translation(duration_s) {
            broken.push(Limit::Translation);
        }
        broken
    }

    fn max_rotation(&self, duration_s: f64) -> f64 {
        self.config.max_step_deg.min(self.config.max_deg_per_s * duration_s)
    }

    fn max_translation(&self, duration_s: f64) -> f64 {
        self.config.max_step_mm.min(self.config.max_mm_per_s * duration_s)
    }

    /// The start of an episode: the home orientation at `position_mm`, which must be inside the
    /// box (a start pose is never clamped).
    ///
    /// # Errors
    /// [`Violation::NonFinite`], or [`Violation::Outside`] when the position is outside the box.
    pub fn home_at(&self, position_mm: [f64; 3]) -> Result<SafePose, Violation> {
        if position_mm.iter().any(|x| !x.is_finite()) {
            return Err(Violation::NonFinite("start position"));
        }
        let c = &self.config;
        if (0..3).any(|i| position_mm[i] < c.box_min_mm[i] || position_mm[i] > c.box_max_mm[i]) {
            return Err(Violation::Outside { limits: vec![Limit::Box] });
        }
        let p = Vector3::from(position_mm);
        Ok(SafePose {
            pose: TmPose::from_position_orientation(p / 1000.0, &c.home),
            orientation: c.home,
            position_mm: p,
        })
    }

    /// A pose the robot is observed at (e.g. when the bridge starts or reconnects): it must be
    /// within the tilt limit and the box; it is never clamped — a robot outside must be jogged
    /// back by the operator.
    ///
    /// # Errors
    /// [`Violation::NonFinite`], or [`Violation::Outside`] with the limits it breaks.
    pub fn admit(&self, observed: &TmPose) -> Result<SafePose, Violation> {
        if observed.values().iter().any(|x| !x.is_finite()) {
            return Err(Violation::NonFinite("observed pose"));
        }
        let q = observed.orientation().map_err(|_| Violation::NonFinite("observed orientation"))?;
        let p = pose_mm(observed);
        let c = &self.config;
        let mut limits = Vec::new();
        if rotation_angle_deg(&c.home, &q) > c.max_tilt_deg {
            limits.push(Limit::Tilt);
        }
        if (0..3).any(|i| p[i] < c.box_min_mm[i] || p[i] > c.box_max_mm[i]) {
            limits.push(Limit::Box);
        }
        if limits.is_empty() {
            Ok(SafePose { pose: *observed, orientation: q, position_mm: p })
        } else {
            Err(Violation::Outside { limits })
        }
    }

    /// Checks the move from `from` (the last pose sent) to `target` in `duration_s`: inside, it
    /// passes unchanged; outside, it is clamped (orientation first towards home to the tilt
    /// limit, then towards `from` to the rotation limit, both along geodesics; position into the
    /// box, then towards `from` to the translation limit) or refused.
    ///
    /// # Errors
    /// [`Violation::NonFinite`] / [`Violation::BadDuration`] always; [`Violation::Outside`] with
    /// `on_violation = refuse`.
    pub fn check(&self, from: &SafePose, target: &TmPose, duration_s: f64) -> Result<Checked, Violation> {
        if target.values().iter().any(|x| !x.is_finite()) {
            return Err(Violation::NonFinite("target pose"));
        }
        if !(duration_s.is_finite() && duration_s > 0.0) {
            return Err(Violation::BadDuration(duration_s));
        }
        let broken = self.broken_limits(from, target, duration_s);
        if broken.is_empty() {
            let orientation = target.orientation().map_err(|_| Violation::NonFinite("target orientation"))?;
            return Ok(Checked {
                pose: SafePose { pose: *target, orientation, position_mm: pose_mm(target) },
                clamped: Vec::new(),
            });
        }
        if self.config.on_violation == OnViolation::Refuse {
            return Err(Violation::Outside { limits: broken });
        }
        let c = &self.config;
        let mut q = target.orientation().map_err(|_| Violation::NonFinite("target orientation"))?;
        let tilt = rotation_angle_deg(&c.home, &q);
        if tilt > c.max_tilt_deg {
            q = toward(&c.home, &q, c.max_tilt_deg * SHRINK / tilt);
        }
        let step = rotation_angle_deg(&from.orientation, &q);
        let max_rot = self.max_rotation(duration_s);
        if step > max_rot {
            q = toward(&from.orientation, &q, max_rot * SHRINK / step);
        }
        let mut p = pose_mm(target);
        for i in 0..3 {
            p[i] = p[i].clamp(c.box_min_mm[i], c.box_max_mm[i]);
        }
        let d = p - from.position_mm;
        let max_t = self.max_translation(duration_s);
        if d.norm() > max_t {
            // `from` is inside the box and the box is convex: the shortened move stays inside.
            p = from.position_mm + d * (max_t * SHRINK / d.norm());
        }
        let pose = TmPose::from_position_orientation(p / 1000.0, &q);
        let still = self.broken_limits(from, &pose, duration_s);
        if !still.is_empty() {
            // Rounding or the two orientation limits pulling apart (home and `from` both at the
            // edge): never send a pose that is still outside.
            return Err(Violation::Outside { limits: still });
        }
        Ok(Checked { pose: SafePose { pose, orientation: q, position_mm: p }, clamped: broken })
    }
}

fn pose_mm(p: &TmPose) -> Vector3<f64> {
    Vector3::from(p.position_mm)
}
