//! Owner-routed sessions: the queryables through which Zenoh delivers a session's queries to
//! the one server that holds it (see `transport::zenoh`, "Owner-routed sessions").
//!
//! For every session it holds, a server declares the *complete* queryable
//! `grl/v1/sessions/<id>/*`. A client queries a session's key with `QueryTarget::BestMatching`,
//! which zenoh (1.10, `net/routing/dispatcher/queries.rs`) routes to the nearest complete
//! queryable whose key expression *includes* the query's key, and only to it — so with one owner
//! a per-session call costs one delivery and one reply, whatever the number of servers. With no
//! complete queryable (no server holds the session) `BestMatching` falls back to every matching
//! queryable, i.e. every server's non-complete `grl/v1/**` fallback, which answers `NOT_FOUND`.
//!
//! [`Routes`] keeps the declared set in step with the service's sessions: a session created
//! over Zenoh is declared before its creator gets the reply (so the creator's first call is
//! already routed to it), a session closed over Zenoh is undeclared before the reply, and
//! everything else (sessions created or closed over gRPC or in process, idle expiry, resumed
//! sessions, a fenced engine that holds nothing any more) is caught up by [`Routes::reconcile`]
//! against [`crate::service::GrlService::held_sessions`], at start and then periodically.
//!
//! A session is marked declared *before* zenoh is told, and the fallback stays silent for marked
//! sessions. A query that arrives in between reaches no answering queryable on this server (it
//! is lost, and the client, seeing no holder answer, asks every server once more) instead of
//! being answered twice (which for `act` would hand out two candidates).

use std::collections::HashMap;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use zenoh::Wait;
use zenoh::query::{Query, Queryable};

/// Which of the transport's queryables a query came through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Entry {
    /// A session's own queryable: the query was routed here as the session's owner.
    Session,
    /// The global queryable or the fallback.
    Shared,
}

/// The answering callback every queryable of the transport shares.
pub(super) type Handler = Arc<dyn Fn(Query, Entry) + Send + Sync>;

/// The key expression of session `id`'s queryable: `grl/v1/sessions/<id>/*`.
#[must_use]
pub fn session_key(id: &str) -> String {
    format!("{}/sessions/{id}/*", grl_proto::keys::PREFIX)
}

/// The session queryables of one Zenoh transport.
pub(super) struct Routes {
    session: zenoh::Session,
    handler: Handler,
    /// The most sessions declared at once (the service's session limit bounds it anyway).
    max_declared: usize,
    /// Marked sessions: `None` while zenoh is being told, then the queryable.
    declared: Mutex<HashMap<String, Option<Queryable<()>>>>,
}

impl std::fmt::Debug for Routes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Routes").field("declared", &self.count()).field("max_declared", &self.max_declared).finish()
    }
}

impl Routes {
    pub(super) fn new(session: zenoh::Session, handler: Handler, max_declared: usize) -> Routes {
        Routes { session, handler, max_declared, declared: Mutex::new(HashMap::new()) }
    }

    /// The answering callback (for the transport's other queryables).
    pub(super) fn handler(&self) -> Handler {
        Arc::clone(&self.handler)
    }

    fn declared(&self) -> MutexGuard<'_, HashMap<String, Option<Queryable<()>>>> {
        self.declared.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Whether session `id` is marked declared (its queries reach its own queryable).
    pub(super) fn is_declared(&self, id: &str) -> bool {
        self.declared().contains_key(id)
    }

    /// How many sessions are declared.
    pub(super) fn count(&self) -> usize {
        self.declared().len()
    }

    /// Declares session `id`'s queryable (nothing when it is declared already). Blocks for as
    /// long as zenoh takes to register it locally and send the declaration (microseconds): call
    /// it from a pool or blocking thread.
    pub(super) fn declare(&self, id: &str) {
        {
            let mut declared = self.declared();
            if declared.contains_key(id) {
                return;
            }
            if declared.len() >= self.max_declared {
                // Its queries still reach this server through the fallback (all servers).
                tracing::warn!(
                    session = id,
                    limit = self.max_declared,
                    "too many session queryables; not routed to its owner"
                );
                return;
            }
            declared.insert(id.to_string(), None);
        }
        let key = session_key(id);
        let handler = Arc::clone(&self.handler);
        match self
            .session
            .declare_queryable(key.as_str())
            .complete(true)
            .callback(move |q| handler(q, Entry::Session))
            .wait()
        {
            Ok(queryable) => {
                let mut declared = self.declared();
                match declared.get_mut(id) {
                    Some(slot) => *slot = Some(queryable),
                    // Undeclared while zenoh was being told.
                    None => {
                        drop(declared);
                        undeclare_queryable(queryable, &key);
                    }
                }
                tracing::debug!(key, "session queryable declared");
            }
            Err(e) => {
                self.declared().remove(id);
                tracing::warn!(key, error = %e, "cannot declare the session queryable; its queries reach every server");
            }
        }
    }

    /// Undeclares session `id`'s queryable (nothing when it has none).
    pub(super) fn undeclare(&self, id: &str) {
        let removed = self.declared().remove(id);
        if let Some(Some(queryable)) = removed {
            undeclare_queryable(queryable, &session_key(id));
        }
    }

    /// Declares the queryables of the sessions in `held` that have none and undeclares those of
    /// the sessions not in it; returns how many it declared and undeclared.
    pub(super) fn reconcile(&self, held: &[String]) -> (usize, usize) {
        let held_set: std::collections::HashSet<&str> = held.iter().map(String::as_str).collect();
        let gone: Vec<String> = self.declared().keys().filter(|id| !held_set.contains(id.as_str())).cloned().collect();
        for id in &gone {
            self.undeclare(id);
        }
        let mut added = 0;
        for id in held {
            if !self.is_declared(id) {
                self.declare(id);
                added += 1;
            }
        }
        if added > 0 || !gone.is_empty() {
            tracing::debug!(declared = added, undeclared = gone.len(), "session queryables reconciled");
        }
        (added, gone.len())
    }

    /// Undeclares every session queryable (the transport is closing).
    pub(super) fn clear(&self) {
        let all: Vec<(String, Option<Queryable<()>>)> = self.declared().drain().collect();
        for (id, queryable) in all {
            if let Some(q) = queryable {
                undeclare_queryable(q, &session_key(&id));
            }
        }
    }
}

fn undeclare_queryable(queryable: Queryable<()>, key: &str) {
    if let Err(e) = queryable.undeclare().wait() {
        tracing::debug!(key, error = %e, "undeclaring a session queryable");
    }
}
