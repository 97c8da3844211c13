//! The paper's simulated problems (section V-A) as rollout workers' environments.
//!
//! A [`Task`] is a seeded, deterministic list of per-step targets on S³ or SPD(3) and the
//! rewards a worker computes from the server's actions, as an environment would:
//! `r_t = exp(−d(target_t, action_t))`, so a perfect episode returns the number of steps.
//!
//! | task | targets | policy | methods |
//! |---|---|---|---|
//! | `wahba-quat` | N rotations, each seen through noisy vector pairs (zₖ = R yₖ + ε) | one-hot over the N targets | `grl` (L = P), `gpp` |
//! | `wahba-spd` | N stiffness matrices, each seen through spring forces (fₖ = K xₖ + ε) | one-hot | `grl` (L = P), `cholesky`, `mandel` |
//! | `track-quat` | a smooth orientation trajectory of T steps | state feedback `[rbf_time, coords_P(Log_P(x_t))]` | `grl` (L = previous action), `gpp` |
//! | `track-spd` | TM5-900 manipulability ellipsoids J Jᵀ along a C-shaped path | state feedback | `grl` (L = previous action), `cholesky`, `mandel` |
//!
//! Every method of a task is centred at the same point P (the identity for the Wahba problems,
//! the trajectory's start for the tracking problems) and starts from the same zero policy, so the
//! parameterization is the only difference. A [`Setup`] changes the conditions the study varies
//! (open loop, P at the Fréchet mean, L = P, the paper's SPD transport, a larger population), a
//! [`Spread`] the distribution of the Wahba targets.

pub mod tm5;

use grl_manifold::{Component, ComponentPoint, Manifold, Spd, SpdMatrix, SpdTransport, Sphere3, UnitQuat};
use grl_proto::convert::point_to_proto;
use grl_proto::spec;
use grl_proto::v1 as pb;
use nalgebra::{DMatrix, Matrix3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use std::fmt;
use std::str::FromStr;

/// Errors of task construction and evaluation.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TaskError {
    /// A name that is not a task, method or learner.
    #[error("unknown {what} '{name}' (expected one of: {expected})")]
    Unknown {
        /// "task", "method" or "learner".
        what: &'static str,
        /// The name given.
        name: String,
        /// The accepted names.
        expected: &'static str,
    },
    /// The task has no such parameterization (e.g. `cholesky` for a quaternion task).
    #[error("task {task} does not support method {method} (supported: {supported})")]
    UnsupportedMethod {
        /// The task.
        task: TaskKind,
        /// The method asked for.
        method: Method,
        /// What the task supports.
        supported: String,
    },
    /// A size outside the task's range.
    #[error("task {task}: size must be in {min}..={max}, got {size}")]
    Size {
        /// The task.
        task: TaskKind,
        /// The size asked for.
        size: usize,
        /// Smallest size.
        min: usize,
        /// Largest size.
        max: usize,
    },
    /// An action of the wrong manifold, or a step past the horizon.
    #[error("step {step}: {message}")]
    Action {
        /// The step.
        step: usize,
        /// What is wrong.
        message: String,
    },
    /// A target spread radius that is not positive and finite.
    #[error("target spread: the radius must be positive and finite, got {0}")]
    Spread(f64),
    /// The arm's inverse kinematics did not reach the path.
    #[error("TM5-900 inverse kinematics: {0}")]
    Kinematics(String),
}

macro_rules! named_enum {
    ($(#[$m:meta])* $name:ident, $what:literal { $($(#[$vm:meta])* $var:ident => $s:literal),* $(,)? }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub enum $name { $($(#[$vm])* $var),* }
        impl $name {
            /// Every value, in order.
            pub const ALL: &'static [$name] = &[$($name::$var),*];
            /// The command-line name.
            #[must_use]
            pub fn name(self) -> &'static str {
                match self { $($name::$var => $s),* }
            }
        }
        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.name())
            }
        }
        impl FromStr for $name {
            type Err = TaskError;
            fn from_str(s: &str) -> Result<Self, TaskError> {
                $name::ALL.iter().copied().find(|v| v.name() == s).ok_or_else(|| TaskError::Unknown {
                    what: $what,
                    name: s.to_string(),
                    expected: concat!($($s, " "),*),
                })
            }
        }
    };
}

named_enum!(
    /// The simulated problems.
    TaskKind, "task" {
        /// N target orientations (paper sizes 10, 12, 14, 16).
        WahbaQuat => "wahba-quat",
        /// N target stiffness matrices (paper sizes 3, 6, 9, 12).
        WahbaSpd => "wahba-spd",
        /// A smooth orientation trajectory.
        TrackQuat => "track-quat",
        /// A manipulability-ellipsoid trajectory of the TM5-900 along a C-shaped path.
        TrackSpd => "track-spd",
    }
);

named_enum!(
    /// How the learner's values become a manifold action (the server's parameterizations).
    Method, "method" {
        /// G-RL: tangent space at P, transported to L, exp at L.
        Grl => "grl",
        /// Gaussian policy + normalisation: q = normalise(P + x).
        Gpp => "gpp",
        /// S = (U_P + X)ᵀ(U_P + X) + floor·I.
        Cholesky => "cholesky",
        /// S = nearest_spd(P + mandel⁻¹(x)).
        Mandel => "mandel",
    }
);

named_enum!(
    /// The server-side episodic learners the paper evaluates.
    LearnerKind, "learner" {
        /// CMA-ES with pycma's defaults.
        Cmaes => "cmaes",
        /// PoWER (Kober & Peters 2011).
        Power => "power",
    }
);

impl LearnerKind {
    /// The label used in figures and tables.
    #[must_use]
    pub fn label(self) -> &'static str {
        match self {
            LearnerKind::Cmaes => "CMA-ES",
            LearnerKind::Power => "PoWER",
        }
    }
}

/// Where every method of a task is centred (P of G-RL, the centre of GPP, Cholesky and Mandel).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Centre {
    /// The identity for the Wahba problems, the trajectory's start for tracking.
    #[default]
    Default,
    /// The Fréchet (Karcher) mean of the task's targets ([`frechet_mean`]).
    FrechetMean,
}

/// Where G-RL's local base L sits on the tracking problems (Wahba always has L = P).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum GrlLocal {
    /// L₀ = the start, L_{t+1} = a_t: the policy's values are per-step increments.
    #[default]
    PreviousAction,
    /// L = P: the values are absolute tangent coordinates at P.
    Fixed,
}

/// The conditions of a task's sessions that the study varies (the default is the study's main
/// setting).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setup {
    /// Tracking: the policy sees the current state, `φ = [rbf_time(t), coords_P(Log_P(x_t))]`
    /// with x_t the current orientation / ellipsoid (the previous action; the start at t = 0).
    /// `false`: open loop, `φ = rbf_time(t)` only.
    pub state_feedback: bool,
    /// The centre P of every method.
    pub centre: Centre,
    /// G-RL's local base on the tracking problems.
    pub grl_local: GrlLocal,
    /// G-RL's SPD transport (true parallel transport, or the paper's printed isometry).
    pub spd_transport: SpdTransport,
    /// The learners' population (CMA-ES λ, PoWER rollouts per generation) in multiples of the
    /// default.
    pub population_factor: u32,
}

impl Default for Setup {
    fn default() -> Self {
        Setup {
            state_feedback: true,
            centre: Centre::Default,
            grl_local: GrlLocal::PreviousAction,
            spd_transport: SpdTransport::Parallel,
            population_factor: 1,
        }
    }
}

/// How the Wahba targets are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum Spread {
    /// The task's own distribution: Haar-uniform rotations; stiffness R diag(k) Rᵀ, k ∈ [0.5, 3].
    #[default]
    Default,
    /// Every target within task distance r of the identity: `Exp_I(v)` with v uniform in the
    /// tangent ball of radius r (S³: r in radians on S³, half the rotation angle; SPD: the
    /// affine-invariant distance at I, ‖log K‖_F).
    Within(f64),
}

impl TaskKind {
    /// The parameterizations compared on this task, G-RL first.
    #[must_use]
    pub fn methods(self) -> &'static [Method] {
        match self {
            TaskKind::WahbaQuat | TaskKind::TrackQuat => &[Method::Grl, Method::Gpp],
            TaskKind::WahbaSpd | TaskKind::TrackSpd => &[Method::Grl, Method::Cholesky, Method::Mandel],
        }
    }

    /// The default size: the number of targets (Wahba) or of steps (tracking).
    #[must_use]
    pub fn default_size(self) -> usize {
        match self {
            TaskKind::WahbaQuat => 10,
            TaskKind::WahbaSpd => 3,
            TaskKind::TrackQuat | TaskKind::TrackSpd => 50,
        }
    }

    fn size_range(self) -> (usize, usize) {
        match self {
            TaskKind::WahbaQuat | TaskKind::WahbaSpd => (1, 64),
            TaskKind::TrackQuat | TaskKind::TrackSpd => (5, 500),
        }
    }

    /// True for the trajectory-tracking problems (actions follow the previous action).
    #[must_use]
    pub fn is_tracking(self) -> bool {
        matches!(self, TaskKind::TrackQuat | TaskKind::TrackSpd)
    }
}

/// What each Wahba target is observed through (the vectors an estimator would see; the
/// one-hot policy does not use them, a state-based policy could).
#[derive(Debug, Clone, PartialEq)]
pub struct WahbaObservation {
    /// Random inputs: unit vectors yₖ (rotations) or displacements xₖ in metres (stiffness).
    pub inputs: Vec<Vector3<f64>>,
    /// Their noisy images: zₖ = R yₖ + ε (rotations) or forces fₖ = K xₖ + ε in newtons.
    pub images: Vec<Vector3<f64>>,
}

/// Vector pairs per Wahba target.
pub const WAHBA_VECTORS: usize = 10;
/// Standard deviation of the image noise ε (unit vectors: dimensionless; forces: N).
pub const WAHBA_NOISE: f64 = 0.01;

/// One seeded instance of a simulated problem.
#[derive(Debug, Clone)]
pub struct Task {
    /// Which problem.
    pub kind: TaskKind,
    /// Targets (Wahba) or steps (tracking).
    pub size: usize,
    /// The generator seed.
    pub seed: u64,
    /// The target at every step, `targets.len() == size`.
    pub targets: Vec<ComponentPoint>,
    /// Tracking: the state before step 0 (the trajectory's start, which is also P and L₀).
    pub start: Option<ComponentPoint>,
    /// Wahba: the vector pairs each target is observed through.
    pub observations: Vec<WahbaObservation>,
    /// track-spd: the end-effector position at every step, metres in the TM5-900 base frame.
    pub path: Vec<[f64; 3]>,
    /// The conditions of its sessions ([`Setup::default`] unless [`Task::with_setup`]).
    pub setup: Setup,
}

fn normal3(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    Vector3::new(rng.sample(StandardNormal), rng.sample(StandardNormal), rng.sample(StandardNormal))
}

fn unit3(rng: &mut ChaCha8Rng) -> Vector3<f64> {
    loop {
        let v = normal3(rng);
        let n = v.norm();
        if n > 1e-6 {
            return v / n;
        }
    }
}

/// A uniformly random rotation (Shoemake's method via a normalised 4-D Gaussian).
fn random_quat(rng: &mut ChaCha8Rng) -> UnitQuat {
    loop {
        let v = nalgebra::Vector4::new(
            rng.sample(StandardNormal),
            rng.sample(StandardNormal),
            rng.sample(StandardNormal),
            rng.sample(StandardNormal),
        );
        if let Ok(q) = UnitQuat::new_normalize(v) {
            // The hemisphere of the identity (w ≥ 0): the same rotation, the representative the
            // paper learns on.
            return q.to_hemisphere_of(&UnitQuat::identity());
        }
    }
}

/// A random stiffness matrix K = R diag(k) Rᵀ with k ∈ [0.5, 3] (a spring up to six times stiffer
/// along one axis than another) and a uniformly random R.
fn random_stiffness(rng: &mut ChaCha8Rng) -> SpdMatrix {
    let r = rotation_matrix(&random_quat(rng));
    let k = Matrix3::from_diagonal(&Vector3::new(
        rng.random_range(0.5..3.0),
        rng.random_range(0.5..3.0),
        rng.random_range(0.5..3.0),
    ));
    let m = r * k * r.transpose();
    let m = (m + m.transpose()) * 0.5;
    SpdMatrix::try_new(DMatrix::from_fn(3, 3, |i, j| m[(i, j)])).expect("R diag(k) Rᵀ with k > 0 is SPD")
}

impl Task {
    /// The instance of `kind` with `size` targets/steps generated from `seed`.
    ///
    /// # Errors
    /// [`TaskError::Size`] outside the task's range; [`TaskError::Kinematics`] if the arm cannot
    /// follow the path (not for the sizes and seeds used here).
    pub fn generate(kind: TaskKind, size: usize, seed: u64) -> Result<Task, TaskError> {
        Task::generate_with(kind, size, seed, Spread::Default)
    }

    /// [`Task::generate`] with the Wahba targets drawn as `spread` says (ignored for tracking).
    ///
    /// # Errors
    /// As [`Task::generate`]; [`TaskError::Spread`] for a radius that is not positive and finite.
    pub fn generate_with(kind: TaskKind, size: usize, seed: u64, spread: Spread) -> Result<Task, TaskError> {
        if let Spread::Within(r) = spread
            && !(r.is_finite() && r > 0.0)
        {
            return Err(TaskError::Spread(r));
        }
        let (min, max) = kind.size_range();
        if size < min || size > max {
            return Err(TaskError::Size { task: kind, size, min, max });
        }
        // A different stream per task kind, so the same seed gives unrelated instances.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9_7f4a_7c15_u64.wrapping_mul(kind as u64 + 1));
        let mut task = Task {
            kind,
            size,
            seed,
            targets: vec![],
            start: None,
            observations: vec![],
            path: vec![],
            setup: Setup::default(),
        };
        match kind {
            TaskKind::WahbaQuat => {
                for _ in 0..size {
                    let q = match spread {
                        Spread::Default => random_quat(&mut rng),
                        Spread::Within(r) => quat_within(&mut rng, r),
                    };
                    let inputs: Vec<_> = (0..WAHBA_VECTORS).map(|_| unit3(&mut rng)).collect();
                    let images = inputs.iter().map(|y| q.rotate(y) + normal3(&mut rng) * WAHBA_NOISE).collect();
                    task.observations.push(WahbaObservation { inputs, images });
                    task.targets.push(ComponentPoint::Quat(q));
                }
            }
            TaskKind::WahbaSpd => {
                for _ in 0..size {
                    let k = match spread {
                        Spread::Default => random_stiffness(&mut rng),
                        Spread::Within(r) => stiffness_within(&mut rng, r),
                    };
                    let km = k.matrix().fixed_view::<3, 3>(0, 0).into_owned();
                    // Displacements of up to a few centimetres.
                    let inputs: Vec<_> = (0..WAHBA_VECTORS).map(|_| normal3(&mut rng) * 0.05).collect();
                    let images = inputs.iter().map(|x| km * x + normal3(&mut rng) * WAHBA_NOISE).collect();
                    task.observations.push(WahbaObservation { inputs, images });
                    task.targets.push(ComponentPoint::Spd(k));
                }
            }
            TaskKind::TrackQuat => {
                let (start, targets) = smooth_orientation_trajectory(&mut rng, size);
                task.start = Some(ComponentPoint::Quat(start));
                task.targets = targets.into_iter().map(ComponentPoint::Quat).collect();
            }
            TaskKind::TrackSpd => {
                let path = tm5::c_path(&mut rng, size + 1);
                let ellipsoids = tm5::manipulability_along(&path).map_err(TaskError::Kinematics)?;
                let mut it = ellipsoids.into_iter().map(ComponentPoint::Spd);
                task.start = it.next();
                task.targets = it.collect();
                task.path = path[1..].to_vec();
            }
        }
        Ok(task)
    }

    /// Steps per episode.
    #[must_use]
    pub fn horizon(&self) -> usize {
        self.targets.len()
    }

    /// The return of a perfect episode (every reward e⁰ = 1).
    #[must_use]
    pub fn max_return(&self) -> f64 {
        self.horizon() as f64
    }

    /// The task distance between the target at `step` and an action: `arccos |⟨q, q̂⟩|` on S³
    /// (q and −q are the same rotation; paper eq. (dist)), the affine-invariant distance
    /// `‖log(W^{-1/2} Ŵ W^{-1/2})‖_F` on SPD (paper eq. (16)).
    ///
    /// # Errors
    /// [`TaskError::Action`] for a step past the horizon or an action on another manifold.
    pub fn distance(&self, step: usize, action: &ComponentPoint) -> Result<f64, TaskError> {
        let target = self
            .targets
            .get(step)
            .ok_or_else(|| TaskError::Action { step, message: format!("past the horizon {}", self.horizon()) })?;
        match (target, action) {
            (ComponentPoint::Quat(_), ComponentPoint::Quat(_)) | (ComponentPoint::Spd(_), ComponentPoint::Spd(_)) => {
                target.task_distance(action)
            }
            _ => None,
        }
        .ok_or_else(|| TaskError::Action { step, message: format!("{action:?} is not a point of the task's manifold") })
    }

    /// The reward `exp(−d)` of an action at `step`.
    ///
    /// # Errors
    /// As [`Task::distance`].
    pub fn reward(&self, step: usize, action: &ComponentPoint) -> Result<f64, TaskError> {
        Ok((-self.distance(step, action)?).exp())
    }

    /// The state the worker reports at `step` (tracking: the current orientation/ellipsoid, i.e.
    /// the previous action, or the start at step 0; Wahba: none).
    #[must_use]
    pub fn state_at(&self, step: usize, previous_action: Option<&ComponentPoint>) -> Option<ComponentPoint> {
        if !self.kind.is_tracking() {
            return None;
        }
        if step == 0 { self.start.clone() } else { previous_action.cloned().or_else(|| self.start.clone()) }
    }

    /// The same task with other session conditions.
    #[must_use]
    pub fn with_setup(mut self, setup: Setup) -> Task {
        self.setup = setup;
        self
    }

    /// The manifold the task's actions (and states) live on.
    #[must_use]
    pub fn manifold(&self) -> Component {
        match self.kind {
            TaskKind::WahbaQuat | TaskKind::TrackQuat => Component::Sphere3(Sphere3),
            TaskKind::WahbaSpd | TaskKind::TrackSpd => Component::Spd(Spd::new(3)),
        }
    }

    /// The centre P of every method: the start of a trajectory, the identity for Wahba
    /// (`None`: the server's default, the identity), or the targets' Fréchet mean.
    fn centre(&self) -> Option<pb::ManifoldPoint> {
        match self.setup.centre {
            Centre::Default => self.start.as_ref().map(point_to_proto),
            Centre::FrechetMean => Some(point_to_proto(&self.centre_point())),
        }
    }

    /// The centre P as a point (see [`Setup::centre`]).
    #[must_use]
    pub fn centre_point(&self) -> ComponentPoint {
        match self.setup.centre {
            Centre::FrechetMean => frechet_mean(&self.manifold(), &self.targets),
            Centre::Default => self.start.clone().unwrap_or_else(|| match self.manifold() {
                Component::Sphere3(_) => ComponentPoint::Quat(UnitQuat::identity()),
                _ => ComponentPoint::Spd(SpdMatrix::try_new(DMatrix::identity(3, 3)).expect("I is SPD")),
            }),
        }
    }

    /// The action space with `method`'s parameterization.
    ///
    /// # Errors
    /// [`TaskError::UnsupportedMethod`].
    pub fn action_space(&self, method: Method) -> Result<Vec<pb::ComponentSpec>, TaskError> {
        if !self.kind.methods().contains(&method) {
            return Err(TaskError::UnsupportedMethod {
                task: self.kind,
                method,
                supported: self.kind.methods().iter().map(|m| m.name()).collect::<Vec<_>>().join(", "),
            });
        }
        use pb::parameterization::Kind;
        let centre = self.centre();
        let mut manifold = match self.kind {
            TaskKind::WahbaQuat | TaskKind::TrackQuat => spec::sphere3(),
            TaskKind::WahbaSpd | TaskKind::TrackSpd => spec::spd(3),
        };
        if method == Method::Grl
            && self.setup.spd_transport == SpdTransport::PaperIsometry
            && let Some(pb::manifold_spec::Kind::Spd(s)) = manifold.kind.as_mut()
        {
            s.transport = pb::SpdTransport::PaperIsometry as i32;
        }
        let quat_centre = || match centre.as_ref().and_then(|p| p.point.clone()) {
            Some(pb::manifold_point::Point::Quaternion(q)) => Some(q),
            _ => None,
        };
        let spd_centre = || match centre.as_ref().and_then(|p| p.point.clone()) {
            Some(pb::manifold_point::Point::Spd(m)) => Some(m),
            _ => None,
        };
        let kind = match method {
            Method::Grl => {
                let local = if self.kind.is_tracking() && self.setup.grl_local == GrlLocal::PreviousAction {
                    // L₀ is where the trajectory starts, wherever P is.
                    let initial = self.start.as_ref().map(point_to_proto);
                    pb::local_base::Kind::PreviousAction(pb::PreviousActionBase { initial })
                } else {
                    pb::local_base::Kind::Fixed(pb::FixedBase {})
                };
                Kind::Grl(pb::Grl { base: centre.clone(), local: Some(pb::LocalBase { kind: Some(local) }) })
            }
            Method::Gpp => Kind::Gpp(pb::Gpp { base: quat_centre() }),
            Method::Cholesky => Kind::Cholesky(pb::Cholesky { base: spd_centre(), floor: 0.0 }),
            Method::Mandel => Kind::Mandel(pb::Mandel { base: spd_centre(), floor: 0.0 }),
        };
        Ok(vec![pb::ComponentSpec {
            manifold: Some(manifold),
            parameterization: Some(pb::Parameterization { kind: Some(kind) }),
        }])
    }

    /// The policy: a table over the targets (Wahba); for tracking, normalised Gaussian time
    /// features (one basis function per five steps, at least 5), concatenated with the current
    /// state's tangent coordinates at P when [`Setup::state_feedback`] (see
    /// `grl_server::policy::Features::StateRbfTime`).
    #[must_use]
    pub fn policy(&self) -> pb::PolicySpec {
        if !self.kind.is_tracking() {
            return spec::one_hot(self.horizon() as u32);
        }
        let time = pb::RbfTime { n: self.time_basis() as u32, width: 0.0 };
        if self.setup.state_feedback {
            let state_space = match self.kind {
                TaskKind::TrackQuat => spec::sphere3(),
                _ => spec::spd(3),
            };
            let base = vec![point_to_proto(&self.centre_point())];
            pb::PolicySpec {
                features: Some(pb::policy_spec::Features::State(pb::StateFeatures {
                    state_space: vec![state_space],
                    base,
                    time: Some(time),
                })),
            }
        } else {
            pb::PolicySpec { features: Some(pb::policy_spec::Features::RbfTime(time)) }
        }
    }

    /// Number of time basis functions of a tracking policy: one per five steps, at least 5.
    fn time_basis(&self) -> usize {
        (self.horizon() / 5).max(5)
    }

    /// Number of policy parameters of `method` (features × learner values per step).
    #[must_use]
    pub fn policy_params(&self, method: Method) -> usize {
        let manifold_dim = self.manifold().dim();
        let values = if method == Method::Gpp { 4 } else { manifold_dim };
        let features = if !self.kind.is_tracking() {
            self.horizon()
        } else if self.setup.state_feedback {
            self.time_basis() + manifold_dim
        } else {
            self.time_basis()
        };
        features * values
    }

    /// The initial exploration step size σ₀, the same for every method of the task: 0.3 for the
    /// Wahba problems (targets anywhere), 0.03 for tracking. With L = previous action G-RL's
    /// values are per-step increments of about 0.01–0.05; at σ₀ = 0.1 its CMA-ES mean ended
    /// below the zero policy on track-quat, at 0.03 every method learns.
    #[must_use]
    pub fn sigma0(&self) -> f64 {
        if self.kind.is_tracking() { 0.03 } else { 0.3 }
    }

    /// The session that trains `method` with `learner` on this task.
    ///
    /// # Errors
    /// [`TaskError::UnsupportedMethod`].
    pub fn session_spec(&self, method: Method, learner: LearnerKind, seed: u64) -> Result<pb::SessionSpec, TaskError> {
        self.session_spec_with_sigma0(method, learner, seed, self.sigma0())
    }

    /// [`Task::session_spec`] with another initial exploration step size.
    ///
    /// # Errors
    /// [`TaskError::UnsupportedMethod`].
    pub fn session_spec_with_sigma0(
        &self,
        method: Method,
        learner: LearnerKind,
        seed: u64,
        sigma0: f64,
    ) -> Result<pb::SessionSpec, TaskError> {
        let factor = self.setup.population_factor.max(1);
        let learner = match learner {
            LearnerKind::Cmaes => {
                let mut l = spec::cmaes(sigma0);
                if factor > 1
                    && let Some(pb::learner_spec::Kind::Cmaes(c)) = l.kind.as_mut()
                {
                    // pycma's default λ = 4 + ⌊3 ln n⌋, times the factor.
                    let n = self.policy_params(method) as f64;
                    c.population = factor * (4 + (3.0 * n.ln()).floor() as u32);
                }
                l
            }
            LearnerKind::Power => {
                let d = grl_server::learner::PowerSettings::default();
                let rollouts_per_generation = if factor > 1 { factor * d.rollouts_per_generation as u32 } else { 0 };
                pb::LearnerSpec {
                    kind: Some(pb::learner_spec::Kind::Power(pb::PowerSpec {
                        sigma0,
                        rollouts_per_generation,
                        ..Default::default()
                    })),
                }
            }
        };
        Ok(pb::SessionSpec {
            name: format!("{}-{}-{}-{}", self.kind, self.size, method, self.seed),
            action_space: self.action_space(method)?,
            policy: Some(self.policy()),
            learner: Some(learner),
            seed,
            horizon: self.horizon() as u32,
        })
    }
}

/// A uniformly random direction scaled to a radius uniform in the d-ball of radius r
/// (density ∝ ρ^{d−1}: ρ = r u^{1/d}).
fn in_ball(rng: &mut ChaCha8Rng, d: usize, r: f64) -> Vec<f64> {
    let v: Vec<f64> = loop {
        let v: Vec<f64> = (0..d).map(|_| rng.sample(StandardNormal)).collect();
        if v.iter().map(|x| x * x).sum::<f64>() > 1e-12 {
            break v;
        }
    };
    let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
    let rho = r * rng.random_range(0.0..1.0f64).powf(1.0 / d as f64);
    v.into_iter().map(|x| x * rho / n).collect()
}

/// A rotation within task distance r of the identity: `Exp_I(v)` on S³, v uniform in the
/// tangent ball ‖v‖ ≤ min(r, π/2) (beyond π/2 on S³ the antipode is closer).
fn quat_within(rng: &mut ChaCha8Rng, r: f64) -> UnitQuat {
    let s3 = Sphere3;
    let id = UnitQuat::identity();
    let coords = in_ball(rng, 3, r.min(std::f64::consts::FRAC_PI_2));
    let v = s3.from_coords(&id, &coords).expect("three coordinates");
    s3.exp(&id, &v).expect("exp on S³").to_hemisphere_of(&id)
}

/// A stiffness matrix within affine-invariant distance r of the identity: `Exp_I(V)` with V's
/// six intrinsic coordinates uniform in the ball of radius r.
fn stiffness_within(rng: &mut ChaCha8Rng, r: f64) -> SpdMatrix {
    let spd = Spd::new(3);
    let id = SpdMatrix::try_new(DMatrix::identity(3, 3)).expect("I is SPD");
    let coords = in_ball(rng, 6, r);
    let v = spd.from_coords(&id, &coords).expect("six coordinates");
    spd.exp(&id, &v).expect("exp on SPD(3)")
}

/// The Fréchet (Karcher) mean `argmin_m Σᵢ d(m, xᵢ)²` by the fixed-point iteration
/// `m ← Exp_m(mean_i Log_m(xᵢ))` (Karcher 1977; Pennec 2006), from the first point — on S³
/// from the chordal mean (the leading eigenvector of Σ qᵢ qᵢᵀ, Markley et al. 2007), every qᵢ
/// taken on the hemisphere of the current m (q and −q are one rotation). At most 200 steps,
/// stopping when the step is below 1e-12. An empty list gives the identity.
#[must_use]
pub fn frechet_mean(space: &Component, points: &[ComponentPoint]) -> ComponentPoint {
    let identity = match space {
        Component::Sphere3(_) => ComponentPoint::Quat(UnitQuat::identity()),
        Component::Spd(s) => {
            ComponentPoint::Spd(SpdMatrix::try_new(DMatrix::identity(s.d(), s.d())).expect("I is SPD"))
        }
        Component::Euclidean(e) => ComponentPoint::Vector(nalgebra::DVector::zeros(e.dim())),
    };
    if points.is_empty() {
        return identity;
    }
    let mut m = match (space, &points[0]) {
        (Component::Sphere3(_), _) => {
            let mut s = nalgebra::Matrix4::zeros();
            for p in points {
                if let ComponentPoint::Quat(q) = p {
                    s += q.as_vector() * q.as_vector().transpose();
                }
            }
            let eig = s.symmetric_eigen();
            let v = eig.eigenvectors.column(eig.eigenvalues.imax()).into_owned();
            UnitQuat::new_normalize(v).map_or(identity.clone(), ComponentPoint::Quat)
        }
        (_, p) => p.clone(),
    };
    let n = points.len() as f64;
    for _ in 0..200 {
        let mut sum = vec![0.0; space.dim()];
        for p in points {
            let p = match (&m, p) {
                (ComponentPoint::Quat(mq), ComponentPoint::Quat(q)) => ComponentPoint::Quat(q.to_hemisphere_of(mq)),
                _ => p.clone(),
            };
            let Ok(v) = space.log(&m, &p) else { continue };
            for (s, c) in sum.iter_mut().zip(space.to_coords(&m, &v).iter()) {
                *s += c / n;
            }
        }
        let step = sum.iter().map(|x| x * x).sum::<f64>().sqrt();
        let Ok(v) = space.from_coords(&m, &sum) else { break };
        match space.exp(&m, &v) {
            Ok(next) => m = next,
            Err(_) => break,
        }
        if step < 1e-12 {
            break;
        }
    }
    m
}

/// A smooth orientation trajectory: the start q₀ is random, the body angular velocity is
/// `ω(s) = a₀ + Σⱼ aⱼ sin(2π fⱼ s + φⱼ)` over the phase s ∈ [0, 1] (fⱼ ∈ {1, 2}), integrated as
/// `q_{t+1} = q_t ⊗ exp(ω Δs / 2)`, scaled so the whole trajectory turns by about 1.2 rad.
fn smooth_orientation_trajectory(rng: &mut ChaCha8Rng, steps: usize) -> (UnitQuat, Vec<UnitQuat>) {
    let start = random_quat(rng);
    let a0 = normal3(rng) * 0.8;
    let waves: Vec<(Vector3<f64>, f64, f64)> =
        (1..=2).map(|f| (normal3(rng) * 0.6, f as f64, rng.random_range(0.0..std::f64::consts::TAU))).collect();
    let ds = 1.0 / steps as f64;
    let mut q = start;
    let mut out = Vec::with_capacity(steps);
    for t in 0..steps {
        let s = (t as f64 + 0.5) * ds;
        let mut w = a0;
        for (a, f, phi) in &waves {
            w += a * (std::f64::consts::TAU * f * s + phi).sin();
        }
        let angle = w.norm() * ds * 1.2;
        if angle > 0.0 {
            let step = UnitQuat::from_axis_angle([w.x, w.y, w.z], angle).expect("non-zero axis");
            q = q.mul(&step).to_hemisphere_of(&q);
        }
        out.push(q);
    }
    (start, out)
}

/// The least-squares rotation of Wahba's problem from vector pairs (Markley's SVD method,
/// Markley 1988): B = Σ zₖ yₖᵀ = U S Vᵀ, R = U diag(1, 1, det U det V) Vᵀ. Used to check that a
/// target is what its observations say.
#[must_use]
pub fn wahba_svd(obs: &WahbaObservation) -> Matrix3<f64> {
    let mut b = Matrix3::zeros();
    for (y, z) in obs.inputs.iter().zip(&obs.images) {
        b += z * y.transpose();
    }
    let svd = b.svd(true, true);
    let (u, vt) = (svd.u.expect("u"), svd.v_t.expect("v_t"));
    let d = (u.determinant() * vt.determinant()).signum();
    u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d)) * vt
}

/// The rotation matrix of a unit quaternion (columns are the rotated axes).
#[must_use]
pub fn rotation_matrix(q: &UnitQuat) -> Matrix3<f64> {
    q.to_rotation_matrix()
}

/// The least-squares stiffness from displacement/force pairs, K = F Xᵀ (X Xᵀ)⁻¹, symmetrised —
/// the SPD analogue of [`wahba_svd`].
#[must_use]
pub fn stiffness_least_squares(obs: &WahbaObservation) -> Matrix3<f64> {
    let mut fx = Matrix3::zeros();
    let mut xx = Matrix3::zeros();
    for (x, f) in obs.inputs.iter().zip(&obs.images) {
        fx += f * x.transpose();
        xx += x * x.transpose();
    }
    let k = fx * xx.try_inverse().expect("10 random displacements span R³");
    (k + k.transpose()) * 0.5
}
