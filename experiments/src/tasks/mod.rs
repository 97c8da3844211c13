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

//!
//! The files: `kinds.rs` (the names), `sample.rs` (the random draws), `solve.rs` (reference
//! solutions), `session.rs` (the session specs); this one holds [`Task`] itself.

mod kinds;
mod sample;
mod session;
mod solve;
pub mod tm5;

pub use kinds::{Centre, GrlLocal, LearnerKind, Method, Setup, Spread, TaskKind};
pub use solve::{frechet_mean, rotation_matrix, stiffness_least_squares, wahba_svd};

use grl_manifold::{Component, ComponentPoint, Spd, Sphere3};
use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use sample::{
    normal3, quat_within, random_quat, random_stiffness, smooth_orientation_trajectory, stiffness_within, unit3,
};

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
}
