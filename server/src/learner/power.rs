//! Episodic PoWER, "Policy learning by Weighting Exploration with the Returns" (J. Kober and
//! J. Peters, "Policy search for motor primitives in robotics", Machine Learning 84, 2011), with
//! state-independent Gaussian exploration in parameter space.
//!
//! Each generation samples K = `rollouts_per_generation` candidates
//!
//! ```text
//! θ_k = θ + σ ⊙ ε_k,   ε_k ~ N(0, I)          (per-dimension standard deviations σ_i)
//! ```
//!
//! Every rollout (θ_k, R_k) enters a memory that keeps only the `n_best` highest-return rollouts
//! ever seen, from any generation (PoWER's importance sampling; ties keep the older rollout).
//! Over that memory, with S = Σ_j R_j, the EM-inspired update is (Kober & Peters 2011, the
//! PoWER algorithm with state-independent exploration ε_t = ε over the episode, so that the
//! state-action value Q^π of every step equals the episode's return R, together with their
//! reward-weighted variance update)
//!
//! ```text
//! θ'    = θ + Σ_j R_j (θ_j − θ) / S
//! σ_i'² = Σ_j R_j (θ_{j,i} − θ_i)² / S     (if variance_update; clamped below by min_sigma²)
//! ```
//!
//! where θ on the right is the mean before the update. If S = 0 (all remembered returns are
//! zero), mean and σ are kept. A failed rollout (no return, see
//! [`super::EpisodicLearner::tell_outcomes`]) counts as R = 0: it has no weight. Returns must be non-negative (they act as improper probabilities);
//! numerically the weights R_j / max_j R_j are used, which is the same update without overflow.

use super::{EpisodicLearner, LearnerError, LearnerStatus, Stats, check_outcomes, exact};
use crate::limits::Limits;
use crate::service::ServiceError;
use grl_proto::v1 as pb;
use nalgebra::DVector;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// Settings of [`Power`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct PowerSettings {
    /// Initial mean θ₀ (length `dim`); `None` = zeros.
    pub mean0: Option<Vec<f64>>,
    /// Initial exploration standard deviation, the same in every dimension (> 0, finite).
    /// Default 0.3.
    pub sigma0: f64,
    /// Number of rollouts (candidates) per generation (≥ 1). Default 10.
    pub rollouts_per_generation: usize,
    /// Importance-sampling memory: the number of best rollouts ever seen that the update uses
    /// (≥ 1). Default 10.
    pub n_best: usize,
    /// Whether to adapt the per-dimension exploration variance. Default true.
    pub variance_update: bool,
    /// Lower bound on every per-dimension standard deviation (finite, ≥ 0). Default 1e-6.
    pub min_sigma: f64,
    /// Seed of the ChaCha8 random number generator. Default 0.
    pub seed: u64,
}

impl Default for PowerSettings {
    fn default() -> Self {
        PowerSettings {
            mean0: None,
            sigma0: 0.3,
            rollouts_per_generation: 10,
            n_best: 10,
            variance_update: true,
            min_sigma: 1e-6,
            seed: 0,
        }
    }
}

/// One remembered rollout.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Rollout {
    #[serde(with = "exact")]
    theta: DVector<f64>,
    #[serde(with = "exact")]
    ret: f64,
}

/// Serialised state of [`Power`].
#[derive(Debug, Clone, Serialize, Deserialize)]
struct PowerState {
    dim: usize,
    rollouts_per_generation: usize,
    n_best: usize,
    variance_update: bool,
    #[serde(with = "exact")]
    min_sigma: f64,
    #[serde(with = "exact")]
    mean: DVector<f64>,
    /// Per-dimension exploration standard deviations.
    #[serde(with = "exact")]
    sigma: DVector<f64>,
    /// The best rollouts ever seen, sorted by return, descending; at most `n_best`.
    memory: Vec<Rollout>,
    #[serde(with = "exact")]
    candidates: Vec<DVector<f64>>,
    stats: Stats,
    #[serde(with = "exact")]
    rng: ChaCha8Rng,
}

/// PoWER learner; see the module docs.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "PowerState", into = "PowerState")]
pub struct Power {
    s: Box<PowerState>,
}

impl From<Power> for PowerState {
    fn from(p: Power) -> Self {
        *p.s
    }
}

impl TryFrom<PowerState> for Power {
    type Error = String;
    fn try_from(s: PowerState) -> Result<Self, String> {
        let n = s.dim;
        let ok = n >= 1
            && s.rollouts_per_generation >= 1
            && s.n_best >= 1
            && s.mean.len() == n
            && s.sigma.len() == n
            && s.memory.len() <= s.n_best
            && s.memory.iter().all(|r| r.theta.len() == n)
            && s.candidates.len() == s.rollouts_per_generation
            && s.candidates.iter().all(|x| x.len() == n);
        let finite = |v: &DVector<f64>| v.iter().all(|x| x.is_finite());
        let values_ok = finite(&s.mean)
            && s.sigma.iter().all(|x| x.is_finite() && *x >= 0.0)
            && s.min_sigma.is_finite()
            && s.min_sigma >= 0.0
            && s.memory.iter().all(|r| finite(&r.theta) && r.ret.is_finite() && r.ret >= 0.0)
            && s.candidates.iter().all(finite);
        if ok && values_ok {
            Ok(Power { s: Box::new(s) })
        } else {
            Err("inconsistent PoWER state: dimensions or sizes do not match, or values are not finite".into())
        }
    }
}

/// A PoWER spec's sizes over `dim` parameters within `limits` (the rollouts per generation with
/// their default, `max_n_best`); its estimated memory in bytes ([`Power::memory_bytes`]).
pub(super) fn check_spec(p: &pb::PowerSpec, dim: usize, limits: &Limits) -> Result<usize, ServiceError> {
    let defaults = PowerSettings::default();
    let rollouts = if p.rollouts_per_generation == 0 {
        defaults.rollouts_per_generation
    } else {
        p.rollouts_per_generation as usize
    };
    limits.check_population("spec.learner.power.rollouts_per_generation", rollouts, dim)?;
    Limits::check_at_most("spec.learner.power.n_best", p.n_best as usize, limits.max_n_best, "max_n_best")?;
    let n_best = if p.n_best == 0 { defaults.n_best } else { p.n_best as usize };
    Ok(Power::memory_bytes(dim, rollouts, n_best))
}

impl Power {
    /// The PoWER learner a spec asks for over `dim` parameters (0 = the default of
    /// [`PowerSettings`]), seeded with `seed`; its sizes must have passed [`check_spec`].
    ///
    /// # Errors
    /// Settings the learner refuses (see [`Power::new`]).
    pub fn from_spec(p: &pb::PowerSpec, dim: usize, seed: u64) -> Result<Power, LearnerError> {
        let d = PowerSettings::default();
        let settings = PowerSettings {
            mean0: super::spec_mean0(&p.mean0),
            sigma0: if p.sigma0 == 0.0 { d.sigma0 } else { p.sigma0 },
            rollouts_per_generation: if p.rollouts_per_generation == 0 {
                d.rollouts_per_generation
            } else {
                p.rollouts_per_generation as usize
            },
            n_best: if p.n_best == 0 { d.n_best } else { p.n_best as usize },
            variance_update: !p.fixed_variance,
            min_sigma: if p.min_sigma == 0.0 { d.min_sigma } else { p.min_sigma },
            seed,
        };
        Power::new(dim, &settings)
    }

    /// The estimated memory of a PoWER learner over `dim` parameters with `rollouts` candidates
    /// per generation and an importance-sampling memory of `n_best`, in bytes:
    /// `8·(λn + n_best·n + 4n)` (the candidates, the memory of best rollouts, the mean and the
    /// per-dimension variances). What `crate::limits` bounds before a learner is built.
    #[must_use]
    pub fn memory_bytes(dim: usize, rollouts: usize, n_best: usize) -> usize {
        8usize.saturating_mul(rollouts.saturating_add(n_best).saturating_add(4).saturating_mul(dim))
    }

    /// A new PoWER learner for θ of length `dim`; the first generation is sampled immediately.
    pub fn new(dim: usize, settings: &PowerSettings) -> Result<Self, LearnerError> {
        let mean = super::initial_mean(settings.mean0.as_deref(), dim)?;
        super::check_sigma0(settings.sigma0)?;
        if settings.rollouts_per_generation == 0 {
            return Err(LearnerError::InvalidSettings("rollouts_per_generation must be at least 1".into()));
        }
        if settings.n_best == 0 {
            return Err(LearnerError::InvalidSettings("n_best must be at least 1".into()));
        }
        if !(settings.min_sigma.is_finite() && settings.min_sigma >= 0.0) {
            return Err(LearnerError::InvalidSettings(format!(
                "min_sigma must be finite and >= 0, got {}",
                settings.min_sigma
            )));
        }
        let mut p = Power {
            s: Box::new(PowerState {
                dim,
                rollouts_per_generation: settings.rollouts_per_generation,
                n_best: settings.n_best,
                variance_update: settings.variance_update,
                min_sigma: settings.min_sigma,
                mean,
                sigma: DVector::from_element(dim, settings.sigma0.max(settings.min_sigma)),
                memory: Vec::new(),
                candidates: Vec::new(),
                stats: Stats::new(),
                rng: ChaCha8Rng::seed_from_u64(settings.seed),
            }),
        };
        p.sample();
        Ok(p)
    }

    /// The per-dimension exploration standard deviations σ.
    pub fn sigma(&self) -> &DVector<f64> {
        &self.s.sigma
    }

    /// The remembered best rollouts (θ, return), best first; at most `n_best`.
    pub fn memory(&self) -> impl Iterator<Item = (&DVector<f64>, f64)> {
        self.s.memory.iter().map(|r| (&r.theta, r.ret))
    }

    /// The best rollout ever told and its return; `None` before the first generation.
    pub fn best(&self) -> Option<(&DVector<f64>, f64)> {
        self.s.memory.first().map(|r| (&r.theta, r.ret))
    }

    /// RMS of the per-dimension standard deviations.
    fn sigma_rms(&self) -> f64 {
        (self.s.sigma.norm_squared() / self.s.dim as f64).sqrt()
    }

    /// Samples θ_k = θ + σ ⊙ ε_k.
    fn sample(&mut self) {
        let s = &mut self.s;
        let n = s.dim;
        s.candidates = (0..s.rollouts_per_generation)
            .map(|_| {
                let eps = DVector::from_fn(n, |_, _| s.rng.sample::<f64, _>(StandardNormal));
                &s.mean + s.sigma.component_mul(&eps)
            })
            .collect();
    }
}

impl EpisodicLearner for Power {
    fn dim(&self) -> usize {
        self.s.dim
    }

    fn candidates(&self) -> &[DVector<f64>] {
        &self.s.candidates
    }

    /// Returns weight the rollouts as improper probabilities: `R ≥ 0`.
    fn check_return(&self, ret: f64) -> Result<(), LearnerError> {
        super::check_finite(&[ret])?;
        if ret < 0.0 {
            return Err(LearnerError::ReturnRefused {
                value: ret,
                why: "PoWER needs returns >= 0 (they weight its rollouts as improper probabilities)",
            });
        }
        Ok(())
    }

    /// A failed rollout (`None`) has return 0: no weight in the update, so it is left out of the
    /// memory (the same update).
    fn tell_outcomes(&mut self, outcomes: &[Option<f64>]) -> Result<LearnerStatus, LearnerError> {
        check_outcomes(outcomes, self.s.rollouts_per_generation)?;
        if let Some((index, value)) =
            outcomes.iter().enumerate().find_map(|(i, r)| r.filter(|r| *r < 0.0).map(|r| (i, r)))
        {
            return Err(LearnerError::NegativeReturn { index, value });
        }
        let s = &mut self.s;
        s.stats.record_outcomes(outcomes);

        // Importance sampling: keep the n_best best rollouts ever (stable sort: on ties the
        // older rollout stays ahead).
        let candidates = std::mem::take(&mut s.candidates);
        s.memory.extend(
            candidates.into_iter().zip(outcomes).filter_map(|(theta, ret)| ret.map(|ret| Rollout { theta, ret })),
        );
        s.memory.sort_by(|a, b| b.ret.total_cmp(&a.ret));
        s.memory.truncate(s.n_best);

        // Empty only when every rollout so far failed.
        let rmax = s.memory.first().map_or(0.0, |r| r.ret);
        if rmax > 0.0 {
            let n = s.dim;
            let mold = s.mean.clone();
            let mut wsum = 0.0;
            let mut step = DVector::zeros(n);
            let mut var = DVector::zeros(n);
            for r in &s.memory {
                let w = r.ret / rmax;
                let dev = &r.theta - &mold;
                wsum += w;
                step.axpy(w, &dev, 1.0);
                var.axpy(w, &dev.component_mul(&dev), 1.0);
            }
            s.mean = mold + step / wsum;
            if s.variance_update {
                let min_var = s.min_sigma * s.min_sigma;
                s.sigma = var.map(|v| (v / wsum).max(min_var).sqrt());
            }
        }
        self.sample();
        Ok(self.status())
    }

    fn mean(&self) -> &DVector<f64> {
        &self.s.mean
    }

    fn status(&self) -> LearnerStatus {
        self.s.stats.status(self.sigma_rms())
    }
}
