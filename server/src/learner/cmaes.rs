//! (μ/μ_w, λ)-CMA-ES with pycma's default strategy parameters (Hansen 2016, "The CMA Evolution
//! Strategy: A Tutorial", arXiv:1604.00772; pycma 4.x, `cma.CMAEvolutionStrategy`).
//!
//! Returns are maximised, i.e. CMA-ES minimises f = −return; a failed candidate (no return, see
//! [`super::EpisodicLearner::tell_outcomes`]) ranks last. One generation of λ candidates
//! x_k = m + σ B D z_k, z_k ~ N(0, I), is sampled ahead; [`tell`](EpisodicLearner::tell) ranks
//! them by return (descending, ties in candidate order) and performs, with y_k = (x_k − m)/σ and
//! x_{i:λ} the i-th best,
//!
//! ```text
//! m'  = Σ_{i≤μ} w_i x_{i:λ}                                         (c_m = 1)
//! p_σ = (1 − c_σ) p_σ + √(c_σ(2 − c_σ) μ_eff) C^{-1/2} (m' − m)/σ
//! h_σ = [ ‖p_σ‖² / (1 − (1 − c_σ)^{2g}) / n − 1 < 1 + 4/(n + 1) ]   (pycma's test, g = generation)
//! p_c = (1 − c_c) p_c + h_σ √(c_c(2 − c_c) μ_eff) (m' − m)/σ
//! C   = (1 − c_1a − c_μ Σw) C + c_1 p_c p_cᵀ + c_μ Σ_{i≤μ} w_i y_{i:λ} y_{i:λ}ᵀ,
//!       c_1a = c_1 (1 − (1 − h_σ) c_c (2 − c_c))
//! σ   = σ exp(clip((c_σ/d_σ)(‖p_σ‖/E‖N(0,I)‖ − 1), −1, 1))
//! ```
//!
//! Initially C = diag(exp(10⁻⁴ i/n)) ≈ I, p_c = p_σ = 0, as pycma.
//!
//! No active CMA (negative weights are zero), no mirrored sampling (pycma's default only for
//! λ < 6, i.e. n = 1), no termination criteria (the learner runs until the session stops it).
//! C is decomposed with [`SymmetricEigen`] when at least 1/(c_1 + c_μ)/n/10 generations passed
//! since the last decomposition (pycma's `lazy_update_gap`; every generation for n ≤ 80).
//!
//! Safeguards that pycma does not have by default (pycma stops instead): the condition number of
//! C is kept ≤ 10¹⁴ by adding a multiple of I, and σ is kept within [1e-300, 1e300].

use super::{EpisodicLearner, LearnerError, LearnerStatus, Stats, check_outcomes, exact};
use crate::limits::Limits;
use crate::service::ServiceError;
use grl_proto::v1 as pb;
use nalgebra::{DMatrix, DVector, SymmetricEigen};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// Settings of [`Cmaes`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct CmaesSettings {
    /// Initial mean m₀ (length `dim`); `None` = zeros.
    pub mean0: Option<Vec<f64>>,
    /// Initial step size σ₀ (> 0, finite). Default 0.3.
    pub sigma0: f64,
    /// Population size λ (≥ 2); `None` = pycma's default 4 + ⌊3 ln n⌋.
    pub population: Option<usize>,
    /// Seed of the ChaCha8 random number generator. Default 0.
    pub seed: u64,
}

impl Default for CmaesSettings {
    fn default() -> Self {
        CmaesSettings { mean0: None, sigma0: 0.3, population: None, seed: 0 }
    }
}

/// CMA-ES strategy parameters, as pycma computes them by default (`es.sp` and `es.adapt_sigma`
/// of `cma.CMAEvolutionStrategy`, pycma 4.6) for the non-active, non-mirrored algorithm.
#[derive(Debug, Clone, PartialEq)]
pub struct CmaesParameters {
    /// Population size λ = 4 + ⌊3 ln n⌋ unless given.
    pub lambda: usize,
    /// Number of parents μ = ⌊λ/2⌋ (the number of positive raw weights).
    pub mu: usize,
    /// Positive recombination weights w_i ∝ ln((λ + 1)/2) − ln i, i = 1..μ, normalised to Σ w_i = 1.
    pub weights: Vec<f64>,
    /// Variance-effective selection mass μ_eff = 1 / Σ w_i².
    pub mu_eff: f64,
    /// Cumulation constant of the σ path: c_σ = min(1/2, (μ_eff + 2)/(n + μ_eff + 3))
    /// (pycma; the tutorial has n + μ_eff + 5 and no cap).
    pub c_sigma: f64,
    /// Damping of σ, pycma 4.6's `compute_damps`:
    /// d_σ = 1/2 + min(1, (λ_mirr/(0.159 λ) − 1)²)/2 + 2 max(0, a √((μ_eff − 1)/(n + 1)) − 1) + c_σ
    /// with λ_mirr = 0 (no mirrors) and a = max(1, 3 (1 − 2^{−n/9})), that is
    /// d_σ = 1 + 2 max(0, a √((μ_eff − 1)/(n + 1)) − 1) + c_σ. The tutorial has a = 1, which
    /// gives the same value unless μ_eff is large (big populations).
    pub d_sigma: f64,
    /// Cumulation constant of the rank-one path: c_c = (4 + μ_eff/n)/(n + 4 + 2 μ_eff/n).
    pub c_c: f64,
    /// Rank-one learning rate: c_1 = min(1, λ/6) · 2/((n + 1.3)² + μ_eff)
    /// (pycma; the tutorial has no min(1, λ/6) factor).
    pub c_1: f64,
    /// Rank-μ learning rate: c_μ = min(1 − c_1, 2 (1/4 + μ_eff − 2 + 1/μ_eff)/((n + 2)² + μ_eff))
    /// (pycma's rank-μ offset 1/4; the tutorial has none).
    pub c_mu: f64,
    /// E‖N(0, I)‖ = √2 Γ((n + 1)/2)/Γ(n/2), exact for n ≤ 100 as in pycma (computed by the
    /// recursion E_{k+1} = k/E_k, E_1 = √(2/π)), else √n (1 − 1/(4n) + 1/(32 n²)).
    pub chi_n: f64,
}

impl CmaesParameters {
    /// pycma's default strategy parameters for dimension `n` and population size `population`
    /// (`None` = 4 + ⌊3 ln n⌋). Errors if n = 0 or λ < 2.
    pub fn default_for(n: usize, population: Option<usize>) -> Result<Self, LearnerError> {
        if n == 0 {
            return Err(LearnerError::InvalidSettings("dim must be at least 1".into()));
        }
        let nf = n as f64;
        let lambda = population.unwrap_or_else(|| Cmaes::default_population(n));
        if lambda < 2 {
            return Err(LearnerError::InvalidSettings(format!("population must be at least 2, got {lambda}")));
        }
        // Raw log weights; the positive ones are normalised to sum 1 (pycma RecombinationWeights).
        let lf = lambda as f64;
        let raw: Vec<f64> = (1..=lambda).map(|i| ((lf + 1.0) / 2.0).ln() - (i as f64).ln()).collect();
        let mu = raw.iter().filter(|&&w| w > 0.0).count();
        let spos: f64 = raw[..mu].iter().sum();
        let weights: Vec<f64> = raw[..mu].iter().map(|w| w / spos).collect();
        let mu_eff = 1.0 / weights.iter().map(|w| w * w).sum::<f64>();

        let c_c = (4.0 + mu_eff / nf) / (nf + (4.0 + 2.0 * mu_eff / nf));
        let c_1 = (lf / 6.0).min(1.0) * 2.0 / ((nf + 1.3).powi(2) + mu_eff);
        let alpha_cov = 2.0;
        let c_mu = (1.0 - c_1)
            .min(alpha_cov * (0.25 + mu_eff + 1.0 / mu_eff - 2.0) / ((nf + 2.0).powi(2) + alpha_cov * mu_eff / 2.0));
        let c_sigma = 0.5_f64.min((mu_eff + 2.0) / (nf + (mu_eff + 3.0)));
        // pycma CMAAdaptSigmaCSA.compute_damps with lam_mirr = 0.
        let damp_in = 3.0_f64;
        let ref_dim = 9.0_f64;
        let damp_in_eff = (damp_in * (1.0 - 0.5_f64.powf(nf / ref_dim))).max(1.0);
        let lam_mirr = 0.0;
        let d_sigma = 0.5
            + (lam_mirr / (0.159 * lf) - 1.0_f64).powi(2).min(1.0) / 2.0
            + 2.0 * (damp_in_eff * ((mu_eff - 1.0) / (nf + 1.0)).sqrt() - 1.0).max(0.0)
            + c_sigma;
        Ok(CmaesParameters { lambda, mu, weights, mu_eff, c_sigma, d_sigma, c_c, c_1, c_mu, chi_n: chi_n(n) })
    }
}

/// E‖N(0, I_n)‖, as pycma's `Mh.chiN`.
fn chi_n(n: usize) -> f64 {
    if n <= 100 {
        let mut e = (2.0 / std::f64::consts::PI).sqrt();
        for k in 1..n {
            e = k as f64 / e;
        }
        e
    } else {
        let nf = n as f64;
        nf.sqrt() * (1.0 - 1.0 / (4.0 * nf) + 1.0 / (32.0 * nf * nf))
    }
}

/// Upper bound on the condition number of C.
const MAX_CONDITION: f64 = 1e14;
/// Bounds on σ.
const SIGMA_MIN: f64 = 1e-300;
const SIGMA_MAX: f64 = 1e300;

/// Serialised state of [`Cmaes`] (everything but the strategy parameters, which are recomputed).
#[derive(Debug, Clone, Serialize, Deserialize)]
struct CmaesState {
    dim: usize,
    population: Option<usize>,
    #[serde(with = "exact")]
    mean: DVector<f64>,
    #[serde(with = "exact")]
    sigma: f64,
    /// Covariance matrix C.
    #[serde(with = "exact")]
    c: DMatrix<f64>,
    /// Eigenvectors of C (columns), from the last decomposition.
    #[serde(with = "exact")]
    b: DMatrix<f64>,
    /// Square roots of the eigenvalues of C, from the last decomposition.
    #[serde(with = "exact")]
    d: DVector<f64>,
    #[serde(with = "exact")]
    pc: DVector<f64>,
    #[serde(with = "exact")]
    ps: DVector<f64>,
    /// Generation of the last eigendecomposition.
    eigen_generation: u64,
    #[serde(with = "exact")]
    candidates: Vec<DVector<f64>>,
    /// Best candidate ever (empty before any return).
    #[serde(with = "exact")]
    best_theta: DVector<f64>,
    stats: Stats,
    #[serde(with = "exact")]
    rng: ChaCha8Rng,
}

/// (μ/μ_w, λ)-CMA-ES learner with pycma's default strategy parameters; see the module docs.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "CmaesState", into = "CmaesState")]
pub struct Cmaes {
    params: CmaesParameters,
    s: Box<CmaesState>,
}

impl From<Cmaes> for CmaesState {
    fn from(c: Cmaes) -> Self {
        *c.s
    }
}

impl TryFrom<CmaesState> for Cmaes {
    type Error = String;
    fn try_from(s: CmaesState) -> Result<Self, String> {
        // Before the strategy parameters, which allocate one weight per candidate.
        if s.population.is_some_and(|p| p != s.candidates.len()) {
            return Err("inconsistent CMA-ES state: the population is not the number of candidates".into());
        }
        let params = CmaesParameters::default_for(s.dim, s.population).map_err(|e| e.to_string())?;
        let n = s.dim;
        let ok = s.mean.len() == n
            && s.c.shape() == (n, n)
            && s.b.shape() == (n, n)
            && s.d.len() == n
            && s.pc.len() == n
            && s.ps.len() == n
            && s.candidates.len() == params.lambda
            && s.candidates.iter().all(|x| x.len() == n)
            && (s.best_theta.is_empty() || s.best_theta.len() == n);
        if !ok {
            return Err("inconsistent CMA-ES state: dimensions do not match".into());
        }
        if !(s.sigma.is_finite() && s.sigma > 0.0) {
            return Err("inconsistent CMA-ES state: sigma must be finite and > 0".into());
        }
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        let ok = finite(s.mean.as_slice())
            && finite(s.c.as_slice())
            && finite(s.b.as_slice())
            && s.d.iter().all(|d| d.is_finite() && *d > 0.0)
            && finite(s.pc.as_slice())
            && finite(s.ps.as_slice())
            && s.candidates.iter().all(|x| finite(x.as_slice()))
            && finite(s.best_theta.as_slice());
        if !ok {
            return Err("inconsistent CMA-ES state: non-finite values (or an eigenvalue <= 0)".into());
        }
        Ok(Cmaes { params, s: Box::new(s) })
    }
}

/// A CMA-ES spec's sizes over `dim` parameters within `limits` (`max_cmaes_params`, the
/// population with its default); its estimated memory in bytes ([`Cmaes::memory_bytes`]).
pub(super) fn check_spec(c: &pb::CmaesSpec, dim: usize, limits: &Limits) -> Result<usize, ServiceError> {
    Limits::check_at_most("spec.learner.cmaes: policy parameters", dim, limits.max_cmaes_params, "max_cmaes_params")?;
    let lambda = if c.population == 0 { Cmaes::default_population(dim) } else { c.population as usize };
    limits.check_population("spec.learner.cmaes.population", lambda, dim)?;
    Ok(Cmaes::memory_bytes(dim, lambda))
}

impl Cmaes {
    /// The CMA-ES a spec asks for over `dim` parameters (0 = the default: σ₀ 0.3, pycma's
    /// population), seeded with `seed`; its sizes must have passed [`check_spec`].
    ///
    /// # Errors
    /// Settings the learner refuses (see [`Cmaes::new`]).
    pub fn from_spec(c: &pb::CmaesSpec, dim: usize, seed: u64) -> Result<Cmaes, LearnerError> {
        let settings = CmaesSettings {
            mean0: super::spec_mean0(&c.mean0),
            sigma0: if c.sigma0 == 0.0 { CmaesSettings::default().sigma0 } else { c.sigma0 },
            population: (c.population != 0).then_some(c.population as usize),
            seed,
        };
        Cmaes::new(dim, &settings)
    }

    /// pycma's default population for `n` parameters: λ = 4 + ⌊3 ln n⌋ (n ≥ 1).
    #[must_use]
    pub fn default_population(n: usize) -> usize {
        4 + (3.0 * (n.max(1) as f64).ln()).floor() as usize
    }

    /// The estimated memory of a CMA-ES over `dim` parameters with population `lambda`, in bytes:
    /// `8·(3n² + 2λn + 8n)` (the covariance C, its eigenvectors B and one `n×n` temporary of the
    /// update; the candidates and their steps; the mean, paths and eigenvalues). What
    /// `crate::limits` bounds before a learner is built.
    #[must_use]
    pub fn memory_bytes(dim: usize, lambda: usize) -> usize {
        8usize.saturating_mul(
            3usize
                .saturating_mul(dim.saturating_mul(dim))
                .saturating_add(2usize.saturating_mul(lambda).saturating_mul(dim))
                .saturating_add(8usize.saturating_mul(dim)),
        )
    }

    /// A new CMA-ES for θ of length `dim`; the first generation is sampled immediately.
    pub fn new(dim: usize, settings: &CmaesSettings) -> Result<Self, LearnerError> {
        let mean = super::initial_mean(settings.mean0.as_deref(), dim)?;
        super::check_sigma0(settings.sigma0)?;
        if let Some(p) = settings.population {
            if p < 2 {
                return Err(LearnerError::InvalidSettings(format!("population must be at least 2, got {p}")));
            }
        }
        let params = CmaesParameters::default_for(dim, settings.population)?;
        // As pycma: C₀ = diag(exp(10⁻⁴ i/n)), i = 0..n−1, a tiny perturbation of I that avoids
        // exactly equal eigenvalues.
        let c0 = DVector::from_fn(dim, |i, _| (1e-4 / dim as f64 * i as f64).exp());
        let mut c = Cmaes {
            params,
            s: Box::new(CmaesState {
                dim,
                population: settings.population,
                mean,
                sigma: settings.sigma0,
                c: DMatrix::from_diagonal(&c0),
                b: DMatrix::identity(dim, dim),
                d: c0.map(f64::sqrt),
                pc: DVector::zeros(dim),
                ps: DVector::zeros(dim),
                eigen_generation: 0,
                candidates: Vec::new(),
                best_theta: DVector::zeros(0),
                stats: Stats::new(),
                rng: ChaCha8Rng::seed_from_u64(settings.seed),
            }),
        };
        c.sample();
        Ok(c)
    }

    /// The strategy parameters in use.
    pub fn parameters(&self) -> &CmaesParameters {
        &self.params
    }

    /// The current step size σ.
    pub fn sigma(&self) -> f64 {
        self.s.sigma
    }

    /// The current covariance matrix C (the sampling covariance is σ² C).
    pub fn covariance(&self) -> &DMatrix<f64> {
        &self.s.c
    }

    /// The best candidate ever told and its return; `None` before the first generation.
    pub fn best(&self) -> Option<(&DVector<f64>, f64)> {
        (self.s.stats.generation > 0).then_some((&self.s.best_theta, self.s.stats.best_return))
    }

    /// Replaces the current generation by `candidates` (λ vectors of length `dim`), which are then
    /// told like sampled ones. Meant for replaying a reference implementation's samples in tests.
    #[doc(hidden)]
    pub fn replace_candidates(&mut self, candidates: Vec<DVector<f64>>) -> Result<(), LearnerError> {
        if candidates.len() != self.params.lambda
            || candidates.iter().any(|x| x.len() != self.s.dim || x.iter().any(|v| !v.is_finite()))
        {
            return Err(LearnerError::InvalidSettings(format!(
                "candidates must be {} finite vectors of length {}",
                self.params.lambda, self.s.dim
            )));
        }
        self.s.candidates = candidates;
        Ok(())
    }

    /// The evolution paths (p_c, p_σ).
    pub fn paths(&self) -> (&DVector<f64>, &DVector<f64>) {
        (&self.s.pc, &self.s.ps)
    }

    /// Samples the next generation x_k = m + σ B D z_k.
    fn sample(&mut self) {
        let s = &mut self.s;
        let n = s.dim;
        s.candidates = (0..self.params.lambda)
            .map(|_| {
                let z = DVector::from_fn(n, |_, _| s.rng.sample::<f64, _>(StandardNormal));
                let y = &s.b * s.d.component_mul(&z);
                &s.mean + y * s.sigma
            })
            .collect();
    }

    /// Eigendecomposition of C with the condition-number safeguard; keeps the previous
    /// decomposition (and C) if it fails.
    fn decompose(&mut self, previous_c: DMatrix<f64>) {
        let s = &mut self.s;
        let n = s.dim;
        let c = (&s.c + s.c.transpose()) * 0.5;
        let eig = if c.iter().all(|x| x.is_finite()) {
            SymmetricEigen::try_new(c.clone(), f64::EPSILON, 100 * n.max(10))
        } else {
            None
        };
        let Some(eig) = eig else {
            s.c = previous_c;
            return;
        };
        let mut values = eig.eigenvalues;
        let lmax = values.max();
        let lmin = values.min();
        if !(lmax.is_finite() && lmax > 0.0) {
            s.c = previous_c;
            return;
        }
        let mut c = c;
        if lmin < lmax / MAX_CONDITION {
            let eps = (lmax - MAX_CONDITION * lmin) / (MAX_CONDITION - 1.0);
            for i in 0..n {
                c[(i, i)] += eps;
            }
            values.add_scalar_mut(eps);
        }
        s.c = c;
        s.b = eig.eigenvectors;
        s.d = values.map(|v| v.max(0.0).sqrt());
        s.eigen_generation = s.stats.generation;
    }
}

impl EpisodicLearner for Cmaes {
    fn dim(&self) -> usize {
        self.s.dim
    }

    fn candidates(&self) -> &[DVector<f64>] {
        &self.s.candidates
    }

    /// A failed candidate (`None`) ranks below every reported return; CMA-ES uses only the
    /// ranking, so no made-up return is needed.
    fn tell_outcomes(&mut self, outcomes: &[Option<f64>]) -> Result<LearnerStatus, LearnerError> {
        let p = &self.params;
        check_outcomes(outcomes, p.lambda)?;
        let n = self.s.dim;
        let nf = n as f64;

        // Rank by return, descending, failed candidates last (stable: ties keep candidate order).
        let mut order: Vec<usize> = (0..p.lambda).collect();
        order.sort_by(|&a, &b| match (outcomes[a], outcomes[b]) {
            (Some(x), Some(y)) => y.total_cmp(&x),
            (Some(_), None) => std::cmp::Ordering::Less,
            (None, Some(_)) => std::cmp::Ordering::Greater,
            (None, None) => std::cmp::Ordering::Equal,
        });

        let s = &mut self.s;
        let sigma = s.sigma;
        let mold = s.mean.clone();
        let mut mean = DVector::zeros(n);
        for (w, &k) in p.weights.iter().zip(&order) {
            mean.axpy(*w, &s.candidates[k], 1.0);
        }
        let dm = &mean - &mold;

        // σ path, with C^{-1/2} = B D^{-1} Bᵀ from before the C update.
        let bt_dm = s.b.tr_mul(&dm);
        let dinv_bt_dm = bt_dm.zip_map(&s.d, |x, d| x / d);
        let c_inv_sqrt_dm = &s.b * dinv_bt_dm;
        let cs = p.c_sigma;
        s.ps *= 1.0 - cs;
        s.ps.axpy((cs * (2.0 - cs) * p.mu_eff).sqrt() / sigma, &c_inv_sqrt_dm, 1.0);

        let g = s.stats.generation.saturating_add(1);
        let ps2 = s.ps.norm_squared();
        let hsig = ps2 / (1.0 - (1.0 - cs).powf(2.0 * g as f64)) / nf - 1.0 < 1.0 + 4.0 / (nf + 1.0);
        let h = if hsig { 1.0 } else { 0.0 };

        let cc = p.c_c;
        s.pc *= 1.0 - cc;
        s.pc.axpy(h * (cc * (2.0 - cc) * p.mu_eff).sqrt() / sigma, &dm, 1.0);

        let c1a = p.c_1 * (1.0 - (1.0 - h * h) * cc * (2.0 - cc));
        let wsum: f64 = p.weights.iter().sum();
        let previous_c = s.c.clone();
        s.c *= 1.0 - c1a - p.c_mu * wsum;
        s.c.ger(p.c_1, &s.pc, &s.pc, 1.0);
        for (w, &k) in p.weights.iter().zip(&order) {
            let y = (&s.candidates[k] - &mold) / sigma;
            s.c.ger(p.c_mu * w, &y, &y, 1.0);
        }

        let step = (cs / p.d_sigma) * (s.ps.norm() / p.chi_n - 1.0);
        s.sigma = (sigma * step.clamp(-1.0, 1.0).exp()).clamp(SIGMA_MIN, SIGMA_MAX);
        s.mean = mean;

        if let Some(i) = s.stats.record_outcomes(outcomes) {
            s.best_theta = s.candidates[i].clone();
        }

        // pycma's lazy_update_gap (in generations); < 1 for n ≤ 80 (every generation).
        let gap = 1.0 / (p.c_1 + p.c_mu + 1e-23) / nf / 10.0;
        if s.stats.generation.saturating_sub(s.eigen_generation) as f64 >= gap {
            self.decompose(previous_c);
        } else {
            let s = &mut self.s;
            s.c = (&s.c + s.c.transpose()) * 0.5;
        }
        self.sample();
        Ok(self.status())
    }

    fn mean(&self) -> &DVector<f64> {
        &self.s.mean
    }

    fn status(&self) -> LearnerStatus {
        self.s.stats.status(self.s.sigma)
    }
}
