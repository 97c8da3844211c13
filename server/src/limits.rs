//! Every size a request controls, bounded before anything is allocated: the `[limits]` table of
//! the server's configuration.
//!
//! Two kinds of refusal:
//! - a value of one request beyond its limit (a population, a name, an `ActBatch`) is
//!   `INVALID_ARGUMENT`, whatever else the server holds;
//! - a request that would take more than the server has room for (sessions in all or per owner,
//!   open episodes, the learners' memory in all) is `RESOURCE_EXHAUSTED`: it may succeed later.
//!
//! Each message names the field, its value and the limit (and the config key that sets it), e.g.
//! ``spec.learner.cmaes.population = 4294967295 exceeds the limit of 10000 (limits.max_population)``.
//!
//! A learner's sizes are checked by the learner itself ([`crate::learner::Learner::from_spec`]
//! calls each kind's check with these limits, before anything is allocated): its population
//! with its own default, its own limits (`max_cmaes_params`, `max_n_best`) and its memory
//! estimate (the only part of a session whose size a request controls; the action map and the
//! policy are at most `limits.max_policy_params` numbers) within `max_session_mib`:
//! [`crate::learner::Cmaes::memory_bytes`] (`8·(3n² + 2λn + 8n)` bytes for `n` parameters and
//! population `λ`), [`crate::learner::Power::memory_bytes`] (`8·(λn + n_best·n + 4n)`), and 0 for
//! an external learner (it lives in the worker).
//!
//! Every default is in one place, [`Limits::DEFAULT`].

use crate::service::{ServiceError, StatusCode};
use serde::Deserialize;

/// The limits (`[limits]` in the config; every key optional). The defaults admit every session
/// the experiments and the paper's tasks create, with room to spare, and bound a session's
/// memory to 256 MiB and the server's to 4 GiB.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Most sessions at once.
    pub max_sessions: usize,
    /// Most sessions one owner (an authenticated identity; everyone, when authentication is off)
    /// may hold at once.
    pub max_sessions_per_owner: usize,
    /// Most episodes open at once in one session (they close with their report or lease).
    pub max_open_episodes: usize,
    /// Largest CMA-ES population λ and PoWER `rollouts_per_generation`.
    pub max_population: usize,
    /// Largest PoWER importance-sampling memory `n_best`.
    pub max_n_best: usize,
    /// Most parameters θ of a server-side policy.
    pub max_policy_params: usize,
    /// Most parameters of a CMA-ES session: its update is `O(λn²)` and its eigendecomposition
    /// `O(n³)`, under the session's lock; 512 keeps an update below about a tenth of a second on
    /// one core.
    pub max_cmaes_params: usize,
    /// Most candidate values (population × parameters) one learner holds at once.
    pub max_candidate_values: usize,
    /// Largest estimated learner memory of one session, in MiB (see the module docs).
    pub max_session_mib: usize,
    /// Largest estimated learner memory of all sessions together, in MiB.
    pub max_total_mib: usize,
    /// Longest `spec.name`, in bytes.
    pub max_name_bytes: usize,
    /// Most items (`requests` + `returns`) in one `ActBatch`.
    pub max_batch_items: usize,
    /// Most points (product components) in an `Act`'s `state` or `reference` (at most 64, the
    /// wire format's own bound).
    pub max_state_points: usize,
    /// Most items (`steps` + `returns`) in one `RecordSteps` batch.
    pub max_record_items: usize,
    /// Most clients recording steps (`RecordSteps` senders) one session remembers for
    /// idempotent retries; a new sender beyond it replaces one quiet for a lease, else waits
    /// (`RESOURCE_EXHAUSTED`).
    pub max_senders_per_session: usize,
    /// Longest an `Act` start may wait for a pending candidate (`ActRequest.wait_ms` is capped
    /// here), in milliseconds ([`crate::waiting`]).
    pub max_act_wait_ms: usize,
    /// Most `Act` starts of one session waiting for a candidate at once; one more is answered
    /// at once (`UNAVAILABLE` with its retry-after) instead of waiting.
    pub max_waiting_starts: usize,
}

impl Limits {
    /// The defaults of every limit (`[limits]` keys left out of the configuration).
    pub const DEFAULT: Limits = Limits {
        max_sessions: 1024,
        max_sessions_per_owner: 256,
        max_open_episodes: 65_536,
        max_population: 10_000,
        max_n_best: 10_000,
        max_policy_params: 4096,
        max_cmaes_params: 512,
        // 4 M candidate values (32 MiB); with max_policy_params (a 128 MiB covariance at most) it
        // bounds a session's memory before max_session_mib does.
        max_candidate_values: 1 << 22,
        max_session_mib: 256,
        max_total_mib: 4096,
        max_name_bytes: 256,
        max_batch_items: 4096,
        max_state_points: crate::convert::MAX_COMPONENTS,
        max_record_items: 4096,
        max_senders_per_session: 1024,
        max_act_wait_ms: 30_000,
        max_waiting_starts: 4096,
    };
}

impl Default for Limits {
    fn default() -> Self {
        Limits::DEFAULT
    }
}

const MIB: usize = 1 << 20;

/// The largest `limits.max_act_wait_ms` a configuration may set (ten minutes).
pub const MAX_ACT_WAIT_MS: usize = 600_000;

fn too_large(field: &str, value: impl std::fmt::Display, limit: usize, key: &str) -> ServiceError {
    ServiceError::invalid(format!("{field} = {value} exceeds the limit of {limit} (limits.{key})"))
}

impl Limits {
    /// Checks the values against each other and their hard bounds, naming the key.
    ///
    /// # Errors
    /// A message naming the first key that is out of range.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("max_sessions", self.max_sessions),
            ("max_sessions_per_owner", self.max_sessions_per_owner),
            ("max_open_episodes", self.max_open_episodes),
            ("max_population", self.max_population),
            ("max_n_best", self.max_n_best),
            ("max_policy_params", self.max_policy_params),
            ("max_cmaes_params", self.max_cmaes_params),
            ("max_candidate_values", self.max_candidate_values),
            ("max_session_mib", self.max_session_mib),
            ("max_total_mib", self.max_total_mib),
            ("max_name_bytes", self.max_name_bytes),
            ("max_batch_items", self.max_batch_items),
            ("max_state_points", self.max_state_points),
            ("max_record_items", self.max_record_items),
            ("max_senders_per_session", self.max_senders_per_session),
            ("max_waiting_starts", self.max_waiting_starts),
        ];
        if let Some((key, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(format!("limits.{key} must be at least 1"));
        }
        if self.max_state_points > crate::convert::MAX_COMPONENTS {
            return Err(format!(
                "limits.max_state_points = {} exceeds the wire format's bound of {}",
                self.max_state_points,
                crate::convert::MAX_COMPONENTS
            ));
        }
        if self.max_act_wait_ms > MAX_ACT_WAIT_MS {
            return Err(format!(
                "limits.max_act_wait_ms = {} exceeds {MAX_ACT_WAIT_MS} (ten minutes)",
                self.max_act_wait_ms
            ));
        }
        if self.max_session_mib > self.max_total_mib {
            return Err(format!(
                "limits.max_session_mib = {} exceeds limits.max_total_mib = {}",
                self.max_session_mib, self.max_total_mib
            ));
        }
        Ok(())
    }

    /// `spec.name` within `max_name_bytes`.
    ///
    /// # Errors
    /// `INVALID_ARGUMENT` naming `spec.name`.
    pub fn check_name(&self, name: &str) -> Result<(), ServiceError> {
        if name.len() > self.max_name_bytes {
            return Err(too_large("spec.name", format!("{} bytes", name.len()), self.max_name_bytes, "max_name_bytes"));
        }
        Ok(())
    }

    /// A server-side policy's parameter count within `max_policy_params`.
    ///
    /// # Errors
    /// `INVALID_ARGUMENT` naming `spec.policy`.
    pub fn check_policy_params(&self, n: usize) -> Result<(), ServiceError> {
        if n > self.max_policy_params {
            return Err(too_large("spec.policy parameters", n, self.max_policy_params, "max_policy_params"));
        }
        Ok(())
    }

    /// A count `value` of `field` within `limit` (`limits.key`).
    ///
    /// # Errors
    /// `INVALID_ARGUMENT` naming the field, the value and the limit.
    pub fn check_at_most(field: &str, value: usize, limit: usize, key: &str) -> Result<(), ServiceError> {
        if value > limit {
            return Err(too_large(field, value, limit, key));
        }
        Ok(())
    }

    /// A population of `n` candidates over `dim` parameters within `max_population` and
    /// `max_candidate_values`.
    ///
    /// # Errors
    /// `INVALID_ARGUMENT` naming `field` and the limit.
    pub fn check_population(&self, field: &str, n: usize, dim: usize) -> Result<(), ServiceError> {
        if n > self.max_population {
            return Err(too_large(field, n, self.max_population, "max_population"));
        }
        let values = n.saturating_mul(dim.max(1));
        if values > self.max_candidate_values {
            return Err(ServiceError::invalid(format!(
                "{field} = {n} × {dim} parameters = {values} candidate values exceed the limit of {} \
                 (limits.max_candidate_values)",
                self.max_candidate_values
            )));
        }
        Ok(())
    }

    /// A learner's estimated memory of `bytes` for `dim` parameters within `max_session_mib`.
    ///
    /// # Errors
    /// `INVALID_ARGUMENT` naming `spec.learner` and the limit.
    pub fn check_learner_memory(&self, bytes: usize, dim: usize) -> Result<(), ServiceError> {
        if bytes > self.max_session_mib.saturating_mul(MIB) {
            return Err(ServiceError::invalid(format!(
                "spec.learner needs about {:.1} MiB for {dim} parameters, more than the limit of {} MiB \
                 per session (limits.max_session_mib)",
                bytes as f64 / MIB as f64,
                self.max_session_mib
            )));
        }
        Ok(())
    }

    /// Room for one more session of `bytes` estimated memory, given what is held now.
    ///
    /// # Errors
    /// `RESOURCE_EXHAUSTED` naming the limit that is reached.
    pub fn check_room(
        &self,
        sessions: usize,
        of_owner: usize,
        owner: &str,
        held_bytes: usize,
        bytes: usize,
    ) -> Result<(), ServiceError> {
        if sessions >= self.max_sessions {
            return Err(ServiceError::new(
                StatusCode::ResourceExhausted,
                format!("the server already has {sessions} sessions, the limit (limits.max_sessions)"),
            ));
        }
        if of_owner >= self.max_sessions_per_owner {
            let who = if owner.is_empty() {
                "anonymous callers (authentication is off)".to_string()
            } else {
                format!("'{owner}'")
            };
            return Err(ServiceError::new(
                StatusCode::ResourceExhausted,
                format!(
                    "{who} already hold {of_owner} sessions, the limit per owner (limits.max_sessions_per_owner); \
                     close one first"
                ),
            ));
        }
        if held_bytes.saturating_add(bytes) > self.max_total_mib.saturating_mul(MIB) {
            return Err(ServiceError::new(
                StatusCode::ResourceExhausted,
                format!(
                    "the sessions hold about {:.1} MiB of learner state; {:.1} MiB more exceeds the limit of {} MiB \
                     (limits.max_total_mib)",
                    held_bytes as f64 / MIB as f64,
                    bytes as f64 / MIB as f64,
                    self.max_total_mib
                ),
            ));
        }
        Ok(())
    }

    /// An `ActBatch` of `items` requests + returns.
    ///
    /// # Errors
    /// `INVALID_ARGUMENT` naming the batch.
    pub fn check_batch(&self, items: usize) -> Result<(), ServiceError> {
        if items > self.max_batch_items {
            return Err(too_large(
                "ActBatch items (requests + returns)",
                items,
                self.max_batch_items,
                "max_batch_items",
            ));
        }
        Ok(())
    }

    /// A `RecordSteps` batch of `items` steps + returns.
    ///
    /// # Errors
    /// `INVALID_ARGUMENT` naming the batch.
    pub fn check_record_batch(&self, items: usize) -> Result<(), ServiceError> {
        if items > self.max_record_items {
            return Err(too_large(
                "RecordSteps items (steps + returns)",
                items,
                self.max_record_items,
                "max_record_items",
            ));
        }
        Ok(())
    }

    /// An `Act`'s `state` or `reference` of `points` points.
    ///
    /// # Errors
    /// `INVALID_ARGUMENT` naming the field.
    pub fn check_points(&self, field: &str, points: usize) -> Result<(), ServiceError> {
        if points > self.max_state_points {
            return Err(too_large(field, format!("{points} points"), self.max_state_points, "max_state_points"));
        }
        Ok(())
    }
}
