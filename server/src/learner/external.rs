//! The client's own algorithm (e.g. SB3 SAC/PPO): the server has no search distribution, only
//! statistics of the returns the client reports.

use super::{EpisodicLearner, LearnerError, LearnerStatus, Stats, check_finite};
use nalgebra::DVector;
use serde::{Deserialize, Serialize};

/// Placeholder learner for externally driven sessions: dimension 0, no candidates; every `tell`
/// (with at least one finite return) counts as one generation and updates best/mean return.
/// Its reported `sigma` is 0 (there is no search distribution).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct External {
    stats: Stats,
    #[serde(skip, default = "empty")]
    mean: DVector<f64>,
}

fn empty() -> DVector<f64> {
    DVector::zeros(0)
}

impl External {
    /// A new external learner with no returns yet.
    pub fn new() -> Self {
        External { stats: Stats::new(), mean: empty() }
    }
}

impl Default for External {
    fn default() -> Self {
        Self::new()
    }
}

impl EpisodicLearner for External {
    fn dim(&self) -> usize {
        0
    }

    fn candidates(&self) -> &[DVector<f64>] {
        &[]
    }

    /// Accepts any non-zero number of finite returns (e.g. the episodes finished since the last
    /// report); an empty slice is `ReturnCount { expected: 1, got: 0 }`.
    fn tell(&mut self, returns: &[f64]) -> Result<LearnerStatus, LearnerError> {
        if returns.is_empty() {
            return Err(LearnerError::ReturnCount { expected: 1, got: 0 });
        }
        check_finite(returns)?;
        self.stats.record(returns);
        Ok(self.status())
    }

    /// External sessions have no candidates, so nothing fails: the reported returns are told.
    fn tell_outcomes(&mut self, outcomes: &[Option<f64>]) -> Result<LearnerStatus, LearnerError> {
        let returns: Vec<f64> = outcomes.iter().flatten().copied().collect();
        self.tell(&returns)
    }

    fn mean(&self) -> &DVector<f64> {
        &self.mean
    }

    fn status(&self) -> LearnerStatus {
        self.stats.status(0.0)
    }
}
