//! Linear-in-features policies `a_P = Wᵀ φ(s)` (docs/architecture.md, "Policies and learners").
//!
//! θ is W stored **feature-major**: `θ[i · out_dim + j] = W_ij`, so for a one-hot table row i of
//! θ is the action for discrete state i. The policy output lives in the parameterization tangent
//! space (or the baseline's Euclidean space); an [`crate::parameterization::ActionMap`] turns it
//! into a manifold action.

use grl_manifold::{ComponentPoint, Manifold, ManifoldError, Product};
use nalgebra::DVector;
use serde::{Deserialize, Serialize};

/// Errors computing features or actions.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PolicyError {
    /// θ has the wrong length.
    #[error("policy parameters: expected {expected} values, got {got}")]
    ParamLength {
        /// `feature_dim · out_dim`.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// The observation lacks what the features need, or is out of range.
    #[error("observation: {0}")]
    BadObservation(String),
    /// Invalid feature settings.
    #[error("invalid features: {0}")]
    InvalidFeatures(String),
    /// The state could not be expressed in tangent coordinates.
    #[error("state: {0}")]
    State(#[from] ManifoldError),
}

/// A feature map φ(s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Features {
    /// A table: `φ = e_k` for discrete state k ∈ [0, n) (the observation's `discrete`, or the
    /// step index when absent — e.g. Wahba with n targets, one per step).
    OneHot {
        /// Number of discrete states.
        n: usize,
    },
    /// Normalised Gaussian basis over the rollout phase `s = t/(T−1) ∈ [0, 1]`:
    /// `ψᵢ = exp(−(s − cᵢ)²/(2 width²))`, centres `cᵢ = i/(n−1)`, `φ = ψ/Σψ` (the usual DMP /
    /// PoWER basis).
    RbfTime {
        /// Number of basis functions.
        n: usize,
        /// Standard deviation of each Gaussian, in phase units.
        width: f64,
    },
    /// Tangent coordinates of the state at the state base (see [`StateEncoder`]) plus a bias 1.
    State {
        /// Number of state coordinates (without the bias).
        dim: usize,
    },
    /// State feedback with a time-varying bias: the concatenation
    /// `φ = [ψ(s)/Σψ ; coords_P(Log_P(state))]` of the [`Features::RbfTime`] basis (n values,
    /// which sum to 1 and so replace the bias) and the state's tangent coordinates (dim values).
    /// The policy is `a = Bᵀ ψ̂(s) + Kᵀ x`: an open-loop feed-forward term plus one constant
    /// feedback gain K. With K = 0 it is exactly the `rbf_time` policy with the same rows B.
    /// (A tensor product `ψ ⊗ [x, 1]` would give time-varying gains but (dim + 1)·n rows instead
    /// of n + dim.) With G-RL and L = the previous action, K = −I turns the per-step increment
    /// into a set point: `a_P ≈ b(t) − Log_P(x_t)` gives `x_{t+1} ≈ Exp_P(b(t))` to first order,
    /// the correction an open-loop policy cannot make (paper §V-A: "the current state at time t
    /// is an input to the policy").
    StateRbfTime {
        /// Number of time basis functions.
        n: usize,
        /// Standard deviation of each Gaussian, in phase units.
        width: f64,
        /// Number of state coordinates.
        dim: usize,
    },
}

impl Features {
    /// Length of φ.
    #[must_use]
    pub fn dim(&self) -> usize {
        match self {
            Features::OneHot { n } | Features::RbfTime { n, .. } => *n,
            Features::State { dim } => dim + 1,
            Features::StateRbfTime { n, dim, .. } => n + dim,
        }
    }

    fn validate(&self) -> Result<(), PolicyError> {
        match self {
            Features::OneHot { n } if *n == 0 => Err(PolicyError::InvalidFeatures("one_hot needs n ≥ 1".into())),
            Features::RbfTime { n, .. } | Features::StateRbfTime { n, .. } if *n == 0 => {
                Err(PolicyError::InvalidFeatures("rbf_time needs n ≥ 1".into()))
            }
            Features::RbfTime { width, .. } | Features::StateRbfTime { width, .. }
                if !(width.is_finite() && *width > 0.0) =>
            {
                Err(PolicyError::InvalidFeatures(format!("rbf_time width must be positive and finite, got {width}")))
            }
            _ => Ok(()),
        }
    }

    /// φ for an observation.
    pub fn eval(&self, obs: &Observation<'_>) -> Result<DVector<f64>, PolicyError> {
        match self {
            Features::OneHot { n } => {
                let k = obs.discrete.unwrap_or(obs.step);
                if k >= *n {
                    return Err(PolicyError::BadObservation(format!("one_hot index {k} out of range 0..{n}")));
                }
                let mut phi = DVector::zeros(*n);
                phi[k] = 1.0;
                Ok(phi)
            }
            Features::RbfTime { n, width } => rbf_time(*n, *width, obs),
            Features::State { dim } => {
                let c = state_coords(*dim, obs)?;
                let mut phi = DVector::from_element(dim + 1, 1.0);
                phi.rows_mut(0, *dim).copy_from_slice(c);
                Ok(phi)
            }
            Features::StateRbfTime { n, width, dim } => {
                let c = state_coords(*dim, obs)?;
                let psi = rbf_time(*n, *width, obs)?;
                let mut phi = DVector::zeros(n + dim);
                phi.rows_mut(0, *n).copy_from(&psi);
                phi.rows_mut(*n, *dim).copy_from_slice(c);
                Ok(phi)
            }
        }
    }
}

/// The normalised Gaussian time basis of [`Features::RbfTime`].
fn rbf_time(n: usize, width: f64, obs: &Observation<'_>) -> Result<DVector<f64>, PolicyError> {
    if obs.horizon == 0 || obs.step >= obs.horizon {
        return Err(PolicyError::BadObservation(format!(
            "rbf_time needs step < horizon, got step {} of horizon {}",
            obs.step, obs.horizon
        )));
    }
    let s = if obs.horizon == 1 { 0.0 } else { obs.step as f64 / (obs.horizon - 1) as f64 };
    let centre = |i: usize| {
        if n == 1 { 0.5 } else { i as f64 / (n - 1) as f64 }
    };
    let psi = DVector::from_fn(n, |i, _| (-(s - centre(i)).powi(2) / (2.0 * width * width)).exp());
    let sum = psi.sum();
    Ok(if sum > 0.0 { psi / sum } else { DVector::from_element(n, 1.0 / n as f64) })
}

/// The observation's state coordinates, checked: present, `dim` long, finite.
fn state_coords<'a>(dim: usize, obs: &Observation<'a>) -> Result<&'a [f64], PolicyError> {
    let c = obs.state_coords.ok_or_else(|| PolicyError::BadObservation("state features need the state".into()))?;
    if c.len() != dim {
        return Err(PolicyError::BadObservation(format!("state coordinates: expected {dim}, got {}", c.len())));
    }
    if c.iter().any(|v| !v.is_finite()) {
        return Err(PolicyError::BadObservation("state coordinates are not finite".into()));
    }
    Ok(c)
}

/// What the policy sees at one step.
#[derive(Debug, Clone, Copy, Default)]
pub struct Observation<'a> {
    /// Step index t within the episode.
    pub step: usize,
    /// Episode length T (for the time phase).
    pub horizon: usize,
    /// A discrete state index (one-hot features).
    pub discrete: Option<usize>,
    /// The state's tangent coordinates (state features), from [`StateEncoder::encode`].
    pub state_coords: Option<&'a [f64]>,
}

/// `a = Wᵀ φ(s)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinearPolicy {
    features: Features,
    out_dim: usize,
}

impl LinearPolicy {
    /// A linear policy with `out_dim` outputs.
    pub fn new(features: Features, out_dim: usize) -> Result<Self, PolicyError> {
        features.validate()?;
        if out_dim == 0 {
            return Err(PolicyError::InvalidFeatures("the policy needs at least one output".into()));
        }
        Ok(LinearPolicy { features, out_dim })
    }

    /// The feature map.
    #[must_use]
    pub fn features(&self) -> &Features {
        &self.features
    }

    /// Number of outputs.
    #[must_use]
    pub fn out_dim(&self) -> usize {
        self.out_dim
    }

    /// Length of θ: `feature_dim · out_dim`.
    #[must_use]
    pub fn n_params(&self) -> usize {
        self.features.dim() * self.out_dim
    }

    /// `Wᵀ φ(obs)` with W read feature-major from θ.
    pub fn act(&self, theta: &[f64], obs: &Observation<'_>) -> Result<DVector<f64>, PolicyError> {
        if theta.len() != self.n_params() {
            return Err(PolicyError::ParamLength { expected: self.n_params(), got: theta.len() });
        }
        let phi = self.features.eval(obs)?;
        let mut a = DVector::zeros(self.out_dim);
        for (i, &p) in phi.iter().enumerate() {
            if p != 0.0 {
                let row = &theta[i * self.out_dim..(i + 1) * self.out_dim];
                for (aj, &w) in a.iter_mut().zip(row) {
                    *aj += w * p;
                }
            }
        }
        Ok(a)
    }
}

/// Expresses a state (a product point) as `log_P` coordinates at a fixed state base P, the
/// Euclidean parts included (as `s − P`), as the paper feeds states to the policy (§IV).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateEncoder {
    space: Product,
    base: Vec<ComponentPoint>,
}

impl StateEncoder {
    /// An encoder at base `base` (checked against `space`).
    pub fn new(space: Product, base: Vec<ComponentPoint>) -> Result<Self, ManifoldError> {
        space.check_point(&base)?;
        Ok(StateEncoder { space, base })
    }

    /// Number of coordinates.
    #[must_use]
    pub fn dim(&self) -> usize {
        self.space.dim()
    }

    /// `coords_P(Log_P(s))`.
    pub fn encode(&self, state: &[ComponentPoint]) -> Result<DVector<f64>, ManifoldError> {
        self.space.check_point(state)?;
        let v = self.space.log(&self.base, &state.to_vec())?;
        Ok(self.space.to_coords(&self.base, &v))
    }
}
