//! Episodic learners: one ask/tell interface over CMA-ES, PoWER and an external algorithm.
//!
//! A learner holds a *generation* of candidate parameter vectors θ (already sampled, see
//! [`EpisodicLearner::candidates`]). Each candidate is rolled out once (one episode), and when all
//! returns of the generation are known they are passed to [`EpisodicLearner::tell`] in the same
//! order; the learner updates its search distribution and samples the next generation. Returns are
//! *maximised*.
//!
//! A candidate whose rollout *failed* — its action could not be formed in floating point (an SPD
//! action beyond what `f64` represents, see `grl_manifold::certify_spd`) — has no return; it is
//! told as `None` to [`EpisodicLearner::tell_outcomes`], and each learner scores it by a rule that
//! is sound for its update: CMA-ES, which uses only the ranking, ranks it below every reported
//! return (failed candidates among themselves in candidate order); PoWER, whose update weights
//! rollouts by their returns R ≥ 0, gives it R = 0, i.e. no weight (it does not enter the memory
//! of best rollouts, which is the same update). Failed candidates count as evaluations but not in
//! the mean or best return.
//!
//! All learner state, including the random number generator, is serde-serialisable, and a
//! checkpoint resumed from JSON continues with the bit-identical sequence of candidates. Because
//! `serde_json` (without its `float_roundtrip` feature) does not parse every `f64` back to the same
//! bits, and cannot store NaN or ±∞, floating-point state is stored as shortest round-trip decimal
//! strings (e.g. `"0.1"`, `"-3.5e-12"`, `"-inf"`), and the generator's 128-bit word position as a
//! decimal string.

use crate::limits::Limits;
use crate::service::ServiceError;
use grl_proto::v1 as pb;
use nalgebra::DVector;
use serde::{Deserialize, Serialize};

mod cmaes;
mod external;
mod power;

pub use cmaes::{Cmaes, CmaesParameters, CmaesSettings};
pub use external::External;
pub use power::{Power, PowerSettings};

/// Errors of the learners.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum LearnerError {
    /// Wrong number of returns for the generation.
    #[error("wrong number of returns: expected {expected}, got {got}")]
    ReturnCount {
        /// Number of candidates in the generation.
        expected: usize,
        /// Number of returns passed.
        got: usize,
    },
    /// A return is NaN or infinite.
    #[error("return #{index} is not finite")]
    NonFiniteReturn {
        /// Index of the first offending return.
        index: usize,
    },
    /// PoWER needs non-negative returns.
    #[error("PoWER needs non-negative returns, but return #{index} is {value}")]
    NegativeReturn {
        /// Index of the first offending return.
        index: usize,
        /// The negative value.
        value: f64,
    },
    /// A return the learner's update cannot take ([`EpisodicLearner::check_return`]).
    #[error("return {value} refused: {why}")]
    ReturnRefused {
        /// The refused return.
        value: f64,
        /// The learner's rule.
        why: &'static str,
    },
    /// Invalid settings, with a message naming the field.
    #[error("invalid learner settings: {0}")]
    InvalidSettings(String),
}

/// What a learner reports after each generation.
///
/// Non-finite values (`best_return` before any return, `mean_return` before the first generation)
/// serialise as the strings `"-inf"` / `"NaN"`; finite values as JSON numbers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LearnerStatus {
    /// Number of completed generations (successful calls of `tell`).
    pub generation: u64,
    /// Total number of returns received (episodes evaluated).
    pub evaluations: u64,
    /// Best return ever received; `f64::NEG_INFINITY` before any.
    #[serde(with = "lenient_f64")]
    pub best_return: f64,
    /// Mean return of the last told generation; NaN before the first.
    #[serde(with = "lenient_f64")]
    pub mean_return: f64,
    /// Overall step size: CMA-ES's σ; for PoWER the RMS of the per-dimension standard deviations;
    /// 0 for [`External`].
    #[serde(with = "lenient_f64")]
    pub sigma: f64,
}

/// One ask/tell interface; returns are maximised.
pub trait EpisodicLearner {
    /// Length of θ.
    fn dim(&self) -> usize;
    /// The current generation, already sampled; identical until a successful `tell`.
    fn candidates(&self) -> &[DVector<f64>];
    /// Reports one return per candidate, in the order of [`candidates`](Self::candidates), updates
    /// the distribution and samples the next generation. On `Err` the learner is unchanged.
    fn tell(&mut self, returns: &[f64]) -> Result<LearnerStatus, LearnerError> {
        let outcomes: Vec<Option<f64>> = returns.iter().copied().map(Some).collect();
        self.tell_outcomes(&outcomes)
    }
    /// As [`tell`](Self::tell), with `None` for a candidate whose rollout failed (see the module
    /// docs for how each learner scores it).
    fn tell_outcomes(&mut self, outcomes: &[Option<f64>]) -> Result<LearnerStatus, LearnerError>;
    /// Whether `ret` may be reported as a return (before it is journaled or told): finite, and
    /// whatever the learner's update needs of it (PoWER: `ret ≥ 0`). Reporting a return the rule
    /// refuses makes [`tell_outcomes`](Self::tell_outcomes) fail.
    fn check_return(&self, ret: f64) -> Result<(), LearnerError> {
        check_finite(&[ret])
    }
    /// Current distribution mean (the "greedy" policy).
    fn mean(&self) -> &DVector<f64>;
    /// Current status.
    fn status(&self) -> LearnerStatus;
}

/// Serialisable choice of learner; this is what sessions store and checkpoint.
///
/// Serialised internally tagged, e.g. `{"kind": "cmaes", ...}`.
#[derive(Serialize, Deserialize, Clone, Debug)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Learner {
    /// (μ/μ_w, λ)-CMA-ES with pycma's default strategy parameters.
    Cmaes(Cmaes),
    /// PoWER (Kober & Peters 2011).
    Power(Power),
    /// The client's own algorithm; only statistics are tracked.
    External(External),
}

impl Learner {
    /// The learner a spec asks for over `dim` parameters, seeded with `seed`, and its estimated
    /// memory in bytes. Its sizes are checked against `limits` first — each kind's own check:
    /// its population with its default, its own limits, its memory estimate within
    /// `limits.max_session_mib` — so nothing is allocated for a spec that is refused. The one
    /// place a learner kind of the proto meets its implementation.
    ///
    /// # Errors
    /// `INVALID_ARGUMENT` naming the field (a limit, or a setting the learner refuses).
    pub fn from_spec(
        spec: Option<&pb::LearnerSpec>,
        dim: usize,
        seed: u64,
        limits: &Limits,
    ) -> Result<(Learner, usize), ServiceError> {
        use pb::learner_spec::Kind;
        let kind = spec
            .and_then(|l| l.kind.as_ref())
            .ok_or_else(|| ServiceError::invalid("spec.learner: no learner given (cmaes, power or external)"))?;
        let bytes = match kind {
            Kind::External(_) => 0,
            Kind::Cmaes(c) => cmaes::check_spec(c, dim, limits)?,
            Kind::Power(p) => power::check_spec(p, dim, limits)?,
        };
        limits.check_learner_memory(bytes, dim)?;
        let learner = match kind {
            Kind::External(_) => Ok(Learner::External(External::new())),
            Kind::Cmaes(c) => Cmaes::from_spec(c, dim, seed).map(Learner::Cmaes),
            Kind::Power(p) => Power::from_spec(p, dim, seed).map(Learner::Power),
        };
        let learner = learner.map_err(|e| ServiceError::invalid(format!("spec.learner: {e}")))?;
        Ok((learner, bytes))
    }

    /// The inner learner as a trait object.
    pub fn as_dyn(&self) -> &dyn EpisodicLearner {
        match self {
            Learner::Cmaes(l) => l,
            Learner::Power(l) => l,
            Learner::External(l) => l,
        }
    }

    /// The inner learner as a mutable trait object.
    pub fn as_dyn_mut(&mut self) -> &mut dyn EpisodicLearner {
        match self {
            Learner::Cmaes(l) => l,
            Learner::Power(l) => l,
            Learner::External(l) => l,
        }
    }
}

impl EpisodicLearner for Learner {
    fn dim(&self) -> usize {
        self.as_dyn().dim()
    }
    fn candidates(&self) -> &[DVector<f64>] {
        self.as_dyn().candidates()
    }
    fn tell_outcomes(&mut self, outcomes: &[Option<f64>]) -> Result<LearnerStatus, LearnerError> {
        self.as_dyn_mut().tell_outcomes(outcomes)
    }
    fn check_return(&self, ret: f64) -> Result<(), LearnerError> {
        self.as_dyn().check_return(ret)
    }
    fn mean(&self) -> &DVector<f64> {
        self.as_dyn().mean()
    }
    fn status(&self) -> LearnerStatus {
        self.as_dyn().status()
    }
}

impl From<Cmaes> for Learner {
    fn from(l: Cmaes) -> Self {
        Learner::Cmaes(l)
    }
}

impl From<Power> for Learner {
    fn from(l: Power) -> Self {
        Learner::Power(l)
    }
}

impl From<External> for Learner {
    fn from(l: External) -> Self {
        Learner::External(l)
    }
}

/// Checks the number of outcomes and that the reported returns are finite.
fn check_outcomes(outcomes: &[Option<f64>], expected: usize) -> Result<(), LearnerError> {
    if outcomes.len() != expected {
        return Err(LearnerError::ReturnCount { expected, got: outcomes.len() });
    }
    match outcomes.iter().position(|r| r.is_some_and(|r| !r.is_finite())) {
        Some(index) => Err(LearnerError::NonFiniteReturn { index }),
        None => Ok(()),
    }
}

/// Checks that all returns are finite.
fn check_finite(returns: &[f64]) -> Result<(), LearnerError> {
    match returns.iter().position(|r| !r.is_finite()) {
        Some(index) => Err(LearnerError::NonFiniteReturn { index }),
        None => Ok(()),
    }
}

/// A spec's `mean0` (empty: none, the learner starts at zeros).
fn spec_mean0(v: &[f64]) -> Option<Vec<f64>> {
    (!v.is_empty()).then(|| v.to_vec())
}

/// Validates an optional initial mean against `dim` and returns it (zeros if `None`).
fn initial_mean(mean0: Option<&[f64]>, dim: usize) -> Result<DVector<f64>, LearnerError> {
    if dim == 0 {
        return Err(LearnerError::InvalidSettings("dim must be at least 1".into()));
    }
    match mean0 {
        None => Ok(DVector::zeros(dim)),
        Some(m) if m.len() != dim => {
            Err(LearnerError::InvalidSettings(format!("mean0 has length {}, expected dim = {dim}", m.len())))
        }
        Some(m) if m.iter().any(|x| !x.is_finite()) => {
            Err(LearnerError::InvalidSettings("mean0 must be finite".into()))
        }
        Some(m) => Ok(DVector::from_column_slice(m)),
    }
}

/// Validates `sigma0` (finite and > 0).
fn check_sigma0(sigma0: f64) -> Result<(), LearnerError> {
    if sigma0.is_finite() && sigma0 > 0.0 {
        Ok(())
    } else {
        Err(LearnerError::InvalidSettings(format!("sigma0 must be finite and > 0, got {sigma0}")))
    }
}

/// Running statistics shared by the learners: generation count, evaluations, best and mean return.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct Stats {
    generation: u64,
    evaluations: u64,
    #[serde(with = "exact")]
    best_return: f64,
    #[serde(with = "exact")]
    mean_return: f64,
}

impl Stats {
    fn new() -> Self {
        Stats { generation: 0, evaluations: 0, best_return: f64::NEG_INFINITY, mean_return: f64::NAN }
    }

    /// Records one generation of (finite, non-empty) returns; returns the index of the best one
    /// if it improves on the best ever.
    fn record(&mut self, returns: &[f64]) -> Option<usize> {
        let outcomes: Vec<Option<f64>> = returns.iter().copied().map(Some).collect();
        self.record_outcomes(&outcomes)
    }

    /// As [`Stats::record`], `None` for a failed candidate: it counts as an evaluation, not in
    /// the mean (NaN when every candidate failed) or the best.
    fn record_outcomes(&mut self, outcomes: &[Option<f64>]) -> Option<usize> {
        // Saturating: the counters come from checkpoints too, which may hold any value.
        self.generation = self.generation.saturating_add(1);
        self.evaluations = self.evaluations.saturating_add(outcomes.len() as u64);
        let reported: Vec<f64> = outcomes.iter().flatten().copied().collect();
        self.mean_return = reported.iter().sum::<f64>() / reported.len() as f64;
        let mut improved = None;
        for (i, r) in outcomes.iter().enumerate() {
            if let Some(r) = *r
                && r > self.best_return
            {
                self.best_return = r;
                improved = Some(i);
            }
        }
        improved
    }

    fn status(&self, sigma: f64) -> LearnerStatus {
        LearnerStatus {
            generation: self.generation,
            evaluations: self.evaluations,
            best_return: self.best_return,
            mean_return: self.mean_return,
            sigma,
        }
    }
}

/// serde helpers storing floating-point state exactly (see the module documentation).
///
/// Use as `#[serde(with = "exact")]` on fields of type `f64`, `Vec<f64>`, `DVector<f64>`,
/// `DMatrix<f64>`, `Vec<DVector<f64>>` or `ChaCha8Rng`.
mod exact {
    use nalgebra::{DMatrix, DVector};
    use rand_chacha::ChaCha8Rng;
    use serde::de::{self, Visitor};
    use serde::{Deserialize, Deserializer, Serialize, Serializer};
    use std::fmt;

    /// A value with an exact serde representation.
    pub(crate) trait Exact: Sized {
        fn ser<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error>;
        fn de<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error>;
    }

    pub(crate) fn serialize<T: Exact, S: Serializer>(v: &T, s: S) -> Result<S::Ok, S::Error> {
        v.ser(s)
    }

    pub(crate) fn deserialize<'de, T: Exact, D: Deserializer<'de>>(d: D) -> Result<T, D::Error> {
        T::de(d)
    }

    /// An `f64` serialised as its shortest round-trip decimal string (`{:?}`); deserialises from
    /// such a string or, leniently, from a JSON number.
    #[derive(Clone, Copy)]
    pub(crate) struct F64(pub(crate) f64);

    impl Serialize for F64 {
        fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            s.serialize_str(&format!("{:?}", self.0))
        }
    }

    struct F64Visitor;

    impl Visitor<'_> for F64Visitor {
        type Value = f64;
        fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
            f.write_str("a floating-point number or its decimal string")
        }
        fn visit_str<E: de::Error>(self, v: &str) -> Result<f64, E> {
            v.parse::<f64>().map_err(|_| E::invalid_value(de::Unexpected::Str(v), &self))
        }
        fn visit_f64<E: de::Error>(self, v: f64) -> Result<f64, E> {
            Ok(v)
        }
        fn visit_i64<E: de::Error>(self, v: i64) -> Result<f64, E> {
            Ok(v as f64)
        }
        fn visit_u64<E: de::Error>(self, v: u64) -> Result<f64, E> {
            Ok(v as f64)
        }
    }

    impl<'de> Deserialize<'de> for F64 {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            d.deserialize_any(F64Visitor).map(F64)
        }
    }

    pub(crate) fn deserialize_f64_any<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        d.deserialize_any(F64Visitor)
    }

    fn to_strs(xs: &[f64]) -> Vec<F64> {
        xs.iter().map(|&x| F64(x)).collect()
    }

    fn from_strs(xs: Vec<F64>) -> Vec<f64> {
        xs.into_iter().map(|x| x.0).collect()
    }

    impl Exact for f64 {
        fn ser<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            F64(*self).serialize(s)
        }
        fn de<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            F64::deserialize(d).map(|x| x.0)
        }
    }

    impl Exact for Vec<f64> {
        fn ser<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            to_strs(self).serialize(s)
        }
        fn de<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            Vec::<F64>::deserialize(d).map(from_strs)
        }
    }

    impl Exact for DVector<f64> {
        fn ser<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            to_strs(self.as_slice()).serialize(s)
        }
        fn de<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            Vec::<f64>::de(d).map(DVector::from_vec)
        }
    }

    impl Exact for Vec<DVector<f64>> {
        fn ser<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            let v: Vec<Vec<F64>> = self.iter().map(|x| to_strs(x.as_slice())).collect();
            v.serialize(s)
        }
        fn de<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            let v = Vec::<Vec<F64>>::deserialize(d)?;
            Ok(v.into_iter().map(|x| DVector::from_vec(from_strs(x))).collect())
        }
    }

    #[derive(Serialize, Deserialize)]
    struct MatrixRepr {
        rows: usize,
        cols: usize,
        /// Column-major entries.
        data: Vec<F64>,
    }

    impl Exact for DMatrix<f64> {
        fn ser<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            MatrixRepr { rows: self.nrows(), cols: self.ncols(), data: to_strs(self.as_slice()) }.serialize(s)
        }
        fn de<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            let m = MatrixRepr::deserialize(d)?;
            if m.rows.checked_mul(m.cols) != Some(m.data.len()) {
                return Err(de::Error::custom(format!("matrix of {}x{} has {} entries", m.rows, m.cols, m.data.len())));
            }
            Ok(DMatrix::from_vec(m.rows, m.cols, from_strs(m.data)))
        }
    }

    /// The ChaCha8 generator's complete state: seed, stream and 128-bit word position (as a
    /// decimal string, since `u128` does not survive serde's buffering of tagged enums).
    #[derive(Serialize, Deserialize)]
    struct RngRepr {
        /// 32-byte seed, hex.
        seed: String,
        stream: u64,
        word_pos: String,
    }

    impl Exact for ChaCha8Rng {
        fn ser<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            let seed: String = self.get_seed().iter().map(|b| format!("{b:02x}")).collect();
            RngRepr { seed, stream: self.get_stream(), word_pos: self.get_word_pos().to_string() }.serialize(s)
        }
        fn de<'de, D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            use rand::SeedableRng;
            let r = RngRepr::deserialize(d)?;
            let bad_seed = || de::Error::custom("rng seed must be 64 hex digits");
            if r.seed.len() != 64 || !r.seed.is_ascii() {
                return Err(bad_seed());
            }
            let mut seed = [0u8; 32];
            for (i, b) in seed.iter_mut().enumerate() {
                *b = u8::from_str_radix(&r.seed[2 * i..2 * i + 2], 16).map_err(|_| bad_seed())?;
            }
            let word_pos: u128 =
                r.word_pos.parse().map_err(|_| de::Error::custom("rng word_pos must be a decimal integer"))?;
            let mut rng = ChaCha8Rng::from_seed(seed);
            rng.set_stream(r.stream);
            rng.set_word_pos(word_pos);
            Ok(rng)
        }
    }
}

/// serde helper for reported (not checkpointed) floats: finite values as JSON numbers,
/// NaN / ±∞ as the strings `"NaN"`, `"inf"`, `"-inf"`; accepts numbers and such strings.
mod lenient_f64 {
    use serde::{Deserializer, Serializer};

    pub(crate) fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() { s.serialize_f64(*v) } else { s.serialize_str(&format!("{v:?}")) }
    }

    pub(crate) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        super::exact::deserialize_f64_any(d)
    }
}
