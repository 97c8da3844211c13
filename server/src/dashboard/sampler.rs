//! Thinning of the drawn actions: at most `rate` `Act`s per session and second.

use super::DashboardError;
use std::collections::HashMap;
use std::sync::{Mutex, PoisonError};
use std::time::{Duration, Instant};

/// The default of [`super::DashboardConfig::actions_per_second`]: about a viewer's frame rate.
pub const DEFAULT_ACTIONS_PER_SECOND: f64 = 60.0;

/// Thins the drawn actions to at most `rate` per session and second: an `Act` is drawn when
/// none of its session was drawn in the last `1/rate` seconds (the first `Act` of a session
/// always is). Drawing every action of a 10 000 `Act`/s run would cost the logging thread more
/// CPU than the RPC path it watches (on 2 cores, 0.70 of the throughput) and show nothing a
/// viewer at 60 frames/s could not; on the `step` timeline the drawn actions of many episodes
/// still trace the whole trajectory.
#[derive(Debug)]
pub struct ActionSampler {
    /// `None`: every `Act` is drawn.
    min_interval: Option<Duration>,
    last_drawn: Mutex<HashMap<String, Instant>>,
}

impl ActionSampler {
    /// At most `rate` drawn `Act`s per session and second; `0` draws all.
    ///
    /// # Errors
    ///
    /// [`DashboardError::BadActionRate`] for a negative, NaN or infinite rate.
    pub fn new(rate: f64) -> Result<ActionSampler, DashboardError> {
        if !rate.is_finite() || rate < 0.0 {
            return Err(DashboardError::BadActionRate(rate));
        }
        let min_interval = (rate > 0.0).then(|| Duration::from_secs_f64(1.0 / rate));
        Ok(ActionSampler { min_interval, last_drawn: Mutex::new(HashMap::new()) })
    }

    /// Whether an `Act` of `session_id` at `now` is drawn (and if so, remembers `now`).
    pub fn take(&self, session_id: &str, now: Instant) -> bool {
        let Some(min) = self.min_interval else { return true };
        let mut last = self.last_drawn.lock().unwrap_or_else(PoisonError::into_inner);
        match last.get_mut(session_id) {
            Some(t) if now.saturating_duration_since(*t) < min => false,
            Some(t) => {
                *t = now;
                true
            }
            None => {
                last.insert(session_id.to_string(), now);
                true
            }
        }
    }

    /// Forgets a closed session.
    pub fn forget(&self, session_id: &str) {
        self.last_drawn.lock().unwrap_or_else(PoisonError::into_inner).remove(session_id);
    }
}
