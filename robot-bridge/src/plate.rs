//! A simulated plate held by the robot's tool with a ball rolling on it — the paper's
//! "ball-in-a-hole" task: a plate with a hole in the middle on the end-effector, a rim so the
//! ball cannot leave, a ping-pong ball; the robot only changes the tool orientation.
//!
//! Pure and deterministic: no I/O, no randomness, no clock; the caller passes the tool rotation
//! and the elapsed time.
//!
//! ## Frames
//!
//! The plate frame is the tool frame: the plate's in-plane axes are the tool's x and y axes, its
//! centre (and the rim's) is the tool origin, the hole is at [`PlateConfig::hole_m`] (the centre
//! by default). The tool rotation `R` maps tool coordinates to the robot base, whose z axis
//! points up, so gravity is `g_base = (0, 0, −g)` and in the plate frame
//!
//! `g_plate = Rᵀ g_base`, `g_inplane = (g_plate,x, g_plate,y)`, `cos θ = g_plate,z / g`,
//!
//! with θ the plate's tilt from level ([`inplane_gravity`]). At the usual home orientation the
//! tool z axis points down (`R = Rx(180°) = diag(1, −1, −1)`): `g_plate = (0, 0, g)`, the plate is
//! level. The plate's own angular velocity and the tool's acceleration are neglected (the tilt
//! is quasi-static, as in the Moab simulator).
//!
//! ## Dynamics
//!
//! A ball of mass m, radius r and moment of inertia I rolling without slipping on a plane
//! tilted by θ accelerates with `a = g sin θ / (1 + I/(m r²))` (the standard rigid-body result
//! for rolling down an incline, e.g. Kleppner & Kolenkow, *An Introduction to Mechanics*).
//! Written as `a = k g sin θ`: `k = 5/7` for a solid ball (`I = 2/5 m r²`), `k = 3/5` for a thin
//! shell such as a ping-pong ball (`I = 2/3 m r²`) — [`Ball::inertia_factor`]. In the plane the
//! drive is the vector `k g_inplane` (|g_inplane| = g sin θ). Rolling resistance is a
//! deceleration of magnitude `c_rr g |cos θ|` opposite the motion; a ball at rest stays at rest
//! while `|k g_inplane| ≤ c_rr g |cos θ|`:
//!
//! `a = k g_inplane − c_rr g |cos θ| v/|v|`.
//!
//! **Rim.** The ball's centre stays within `plate_radius − ball_radius` of the plate centre
//! ([`Plate::rim_limit_m`]). On contact the position is projected back onto that circle and the
//! outward radial velocity `v_r = v·n̂` is reflected and scaled by the coefficient of restitution
//! e: `v ← v − (1 + e) v_r n̂`; the tangential velocity is kept. With `e ≤ 1` a bounce never adds
//! kinetic energy.
//!
//! **Hole.** When the ball's centre is within `hole_radius` of the hole and its speed is below
//! `capture_speed`, it is captured: `in_hole`, velocity 0, position the hole. It stays captured
//! whatever the tilt until [`Plate::place`]d again. A faster ball rolls over the hole.
//!
//! **Integration.** [`Plate::step`] splits `dt` into `n = ⌈dt / max_substep⌉` equal substeps
//! `h = dt / n`, the rotation held for the whole step. Each substep, from `(x, v)`:
//!
//! 1. drive: `v' = v + k g_inplane h`;
//! 2. rolling resistance, implicitly: `|v'|` is reduced by `c_rr g |cos θ| h`, to 0 if smaller
//!    (friction never reverses the ball, so a ball below the threshold stops without jitter);
//! 3. position: `x ← x + h (v + v')/2`, `v ← v'`;
//! 4. rim, then hole, as above.
//!
//! Steps 1 and 3 are velocity Verlet (Störmer–Verlet) for an acceleration that is constant over
//! the substep, a symplectic scheme like semi-implicit Euler but exact for constant
//! acceleration: a ball rolling from rest along a fixed tilt follows `s(t) = ½ a t²` to rounding,
//! whatever the substep, where semi-implicit Euler (`x ← x + h v'`) would be off by `½ a t h`. With
//! equal substeps, `step(R, 0.1)` and ten `step(R, 0.01)` compute the same thing.
//!
//! ## Defaults
//!
//! [`PlateConfig::default`] takes the numbers of Microsoft's open-source Project Moab
//! ball-balancing simulator: plate diameter 225 mm, ping-pong ball radius 20 mm (a thin shell),
//! coefficient of restitution 0.89; g = 9.81 m/s², a 20 mm hole at the centre capturing a ball
//! slower than 0.15 m/s, rolling resistance 0.01, substeps of at most 1 ms.

use nalgebra::{Matrix3, Vector2, Vector3};

/// More substeps than this in one [`Plate::step`] are refused (a `dt` of hours, or a typo).
pub const MAX_SUBSTEPS_PER_STEP: f64 = 1e7;

/// What the ball is: its moment of inertia sets how fast it rolls.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Ball {
    /// A solid ball, `I = 2/5 m r²`: `k = 5/7`.
    Solid,
    /// A thin shell (a ping-pong ball), `I = 2/3 m r²`: `k = 3/5`.
    #[default]
    Shell,
}

impl Ball {
    /// `k = 1 / (1 + I/(m r²))`, the fraction of `g sin θ` a rolling ball accelerates with:
    /// 5/7 for [`Ball::Solid`], 3/5 for [`Ball::Shell`].
    #[must_use]
    pub fn inertia_factor(self) -> f64 {
        match self {
            Ball::Solid => 5.0 / 7.0,
            Ball::Shell => 3.0 / 5.0,
        }
    }
}

/// The plate, the ball and the hole (SI units; see the module docs for the defaults' source).
#[derive(Debug, Clone, PartialEq)]
pub struct PlateConfig {
    /// Radius of the plate's rim (m); default 0.1125 (225 mm diameter).
    pub plate_radius_m: f64,
    /// Radius of the ball (m), less than the plate's; default 0.02.
    pub ball_radius_m: f64,
    /// Solid ball or thin shell; default [`Ball::Shell`].
    pub ball: Ball,
    /// Rolling-resistance coefficient `c_rr ≥ 0` (deceleration `c_rr g |cos θ|`); default 0.01.
    pub rolling_resistance: f64,
    /// Coefficient of restitution of the rim, in [0, 1]; default 0.89.
    pub restitution: f64,
    /// The ball is captured when its centre is closer than this to the hole (m); default 0.02.
    pub hole_radius_m: f64,
    /// … and its speed is below this (m/s, ≥ 0; 0 never captures); default 0.15.
    pub capture_speed_m_s: f64,
    /// The hole's centre in the plate frame (m); default the plate centre.
    pub hole_m: [f64; 2],
    /// Gravitational acceleration g > 0 (m/s²); default 9.81.
    pub gravity_m_s2: f64,
    /// The longest integration substep (s); default 0.001.
    pub max_substep_s: f64,
}

impl Default for PlateConfig {
    fn default() -> Self {
        PlateConfig {
            plate_radius_m: 0.1125,
            ball_radius_m: 0.02,
            ball: Ball::Shell,
            rolling_resistance: 0.01,
            restitution: 0.89,
            hole_radius_m: 0.02,
            capture_speed_m_s: 0.15,
            hole_m: [0.0, 0.0],
            gravity_m_s2: 9.81,
            max_substep_s: 0.001,
        }
    }
}

impl PlateConfig {
    /// `plate_radius − ball_radius`: how far the ball's centre can be from the plate centre.
    #[must_use]
    pub fn rim_limit_m(&self) -> f64 {
        self.plate_radius_m - self.ball_radius_m
    }

    /// Checks every field.
    ///
    /// # Errors
    /// [`PlateError::BadConfig`] naming the first unusable field.
    pub fn validate(&self) -> Result<(), PlateError> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        let non_negative = |v: f64| v.is_finite() && v >= 0.0;
        let check = |ok: bool, field: &'static str| if ok { Ok(()) } else { Err(PlateError::BadConfig(field)) };
        check(positive(self.plate_radius_m), "plate_radius_m")?;
        check(positive(self.ball_radius_m) && self.ball_radius_m < self.plate_radius_m, "ball_radius_m")?;
        check(non_negative(self.rolling_resistance), "rolling_resistance")?;
        check(non_negative(self.restitution) && self.restitution <= 1.0, "restitution")?;
        check(positive(self.hole_radius_m) && self.hole_radius_m < self.plate_radius_m, "hole_radius_m")?;
        check(non_negative(self.capture_speed_m_s), "capture_speed_m_s")?;
        let hole = Vector2::from(self.hole_m);
        // The hole is cut inside the plate, and the ball's centre can reach its centre.
        check(
            hole.iter().all(|v| v.is_finite())
                && hole.norm() + self.hole_radius_m <= self.plate_radius_m
                && hole.norm() <= self.rim_limit_m(),
            "hole_m",
        )?;
        check(positive(self.gravity_m_s2), "gravity_m_s2")?;
        check(positive(self.max_substep_s), "max_substep_s")?;
        Ok(())
    }
}

/// Why a plate could not be built, placed or stepped.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlateError {
    /// A configuration field is NaN/∞ or out of its range.
    #[error("plate setting {0} is not usable")]
    BadConfig(&'static str),
    /// An input (a position, the tool rotation) holds NaN/∞.
    #[error("the {0} is not finite")]
    NonFinite(&'static str),
    /// A ball placed beyond the rim circle.
    #[error("the ball's centre at {radius_m} m from the plate centre is beyond the rim limit {limit_m} m")]
    OffPlate {
        /// Distance of the requested position from the plate centre (m).
        radius_m: f64,
        /// [`Plate::rim_limit_m`] (m).
        limit_m: f64,
    },
    /// A step's duration is NaN/∞, negative, or needs more than [`MAX_SUBSTEPS_PER_STEP`].
    #[error("a step must take a finite, non-negative time, got {0} s")]
    BadStep(f64),
}

/// Where the ball is and how it moves, in the plate frame.
#[derive(Debug, Clone, PartialEq)]
pub struct BallState {
    /// The ball centre's in-plane position (m).
    pub position_m: Vector2<f64>,
    /// Its in-plane velocity (m/s).
    pub velocity_m_s: Vector2<f64>,
    /// Captured by the hole (then at rest at the hole until placed again).
    pub in_hole: bool,
}

/// The plate with its ball (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct Plate {
    config: PlateConfig,
    state: BallState,
}

/// The in-plane gravity `g_inplane` (m/s²) and `cos θ` for a tool rotation: with
/// `g_plate = Rᵀ (0, 0, −g)`, `g_inplane = (g_plate,x, g_plate,y)` and `cos θ = g_plate,z / g`
/// (`g > 0`; `R` a rotation, tool → base). At `R = diag(1, −1, −1)` (tool z down): `(0, 0)`, 1.
#[must_use]
pub fn inplane_gravity(tool_rotation: &Matrix3<f64>, g: f64) -> (Vector2<f64>, f64) {
    let gp = tool_rotation.transpose() * Vector3::new(0.0, 0.0, -g);
    (Vector2::new(gp[0], gp[1]), gp[2] / g)
}

impl Plate {
    /// A plate with the ball at rest at `start_m`.
    ///
    /// # Errors
    /// [`PlateError::BadConfig`] for an unusable field, [`PlateError::NonFinite`] or
    /// [`PlateError::OffPlate`] for the start.
    pub fn new(config: PlateConfig, start_m: Vector2<f64>) -> Result<Plate, PlateError> {
        config.validate()?;
        let mut plate = Plate {
            config,
            state: BallState { position_m: Vector2::zeros(), velocity_m_s: Vector2::zeros(), in_hole: false },
        };
        plate.place(start_m)?;
        Ok(plate)
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &PlateConfig {
        &self.config
    }

    /// Puts the ball at rest at `position_m`, released from the hole. A ball placed inside the
    /// capture zone is captured by the next [`Plate::step`] (it is at rest, slower than any
    /// capture speed > 0).
    ///
    /// # Errors
    /// [`PlateError::NonFinite`] for NaN/∞, [`PlateError::OffPlate`] beyond [`Plate::rim_limit_m`];
    /// the state is then unchanged.
    pub fn place(&mut self, position_m: Vector2<f64>) -> Result<(), PlateError> {
        if !position_m.iter().all(|v| v.is_finite()) {
            return Err(PlateError::NonFinite("position_m"));
        }
        let (radius_m, limit_m) = (position_m.norm(), self.rim_limit_m());
        if radius_m > limit_m {
            return Err(PlateError::OffPlate { radius_m, limit_m });
        }
        self.state = BallState { position_m, velocity_m_s: Vector2::zeros(), in_hole: false };
        Ok(())
    }

    /// Advances the ball by `dt_s` seconds with the tool held at `tool_rotation` (tool → base),
    /// in substeps of at most `max_substep_s` (module docs). `dt_s = 0` does nothing; a captured
    /// ball does not move.
    ///
    /// # Errors
    /// [`PlateError::BadStep`] for a NaN/∞ or negative `dt_s` or one needing more than
    /// [`MAX_SUBSTEPS_PER_STEP`] substeps; [`PlateError::NonFinite`] for a NaN/∞ rotation. The
    /// state is then unchanged.
    pub fn step(&mut self, tool_rotation: &Matrix3<f64>, dt_s: f64) -> Result<(), PlateError> {
        if !(dt_s.is_finite() && dt_s >= 0.0) {
            return Err(PlateError::BadStep(dt_s));
        }
        if !tool_rotation.iter().all(|v| v.is_finite()) {
            return Err(PlateError::NonFinite("tool_rotation"));
        }
        let ratio = dt_s / self.config.max_substep_s;
        if ratio > MAX_SUBSTEPS_PER_STEP {
            return Err(PlateError::BadStep(dt_s));
        }
        if dt_s == 0.0 || self.state.in_hole {
            return Ok(());
        }
        // ⌈dt / max_substep⌉, forgiving the last bits of rounding (0.1 / 0.001 is 100.00000000000001).
        let n = (ratio * (1.0 - 1e-12)).ceil().max(1.0) as u64;
        let h = dt_s / n as f64;
        let g = self.config.gravity_m_s2;
        let (g_in, cos_theta) = inplane_gravity(tool_rotation, g);
        let drive = g_in * self.config.ball.inertia_factor();
        let resistance = self.config.rolling_resistance * g * cos_theta.abs();
        for _ in 0..n {
            self.substep(&drive, resistance, h);
            if self.state.in_hole {
                break;
            }
        }
        Ok(())
    }

    /// One substep: drive, implicit rolling resistance, Verlet position, rim, hole.
    fn substep(&mut self, drive: &Vector2<f64>, resistance: f64, h: f64) {
        let c = &self.config;
        let limit = c.plate_radius_m - c.ball_radius_m;
        let s = &mut self.state;
        let v0 = s.velocity_m_s;
        let mut v1 = v0 + drive * h;
        let speed = v1.norm();
        let slow_down = resistance * h;
        v1 = if speed > slow_down { v1 * ((speed - slow_down) / speed) } else { Vector2::zeros() };
        s.position_m += (v0 + v1) * (0.5 * h);
        s.velocity_m_s = v1;
        let r = s.position_m.norm();
        if r > limit {
            let n = s.position_m / r;
            s.position_m = n * limit;
            let v_r = s.velocity_m_s.dot(&n);
            if v_r > 0.0 {
                s.velocity_m_s -= n * ((1.0 + c.restitution) * v_r);
            }
        }
        let hole = Vector2::from(c.hole_m);
        if (s.position_m - hole).norm() < c.hole_radius_m && s.velocity_m_s.norm() < c.capture_speed_m_s {
            *s = BallState { position_m: hole, velocity_m_s: Vector2::zeros(), in_hole: true };
        }
    }

    /// The ball's state.
    #[must_use]
    pub fn state(&self) -> &BallState {
        &self.state
    }

    /// Distance of the ball's centre from the hole's centre (m).
    #[must_use]
    pub fn distance_to_hole_m(&self) -> f64 {
        (self.state.position_m - Vector2::from(self.config.hole_m)).norm()
    }

    /// `plate_radius − ball_radius` (m): the ball's centre stays within this of the plate centre.
    #[must_use]
    pub fn rim_limit_m(&self) -> f64 {
        self.config.rim_limit_m()
    }
}
