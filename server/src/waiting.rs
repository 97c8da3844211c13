//! Waiting instead of polling: an `Act` that starts an episode (empty `episode_id`) with
//! `wait_ms > 0` is answered as soon as a candidate of its session is pending, instead of
//! `UNAVAILABLE` at once.
//!
//! A candidate becomes pending again when the generation's last return (or failure) starts the
//! next generation — every one of its `λ` candidates at once — or when an episode's lease
//! expires. The engine then wakes that many waiting starts of the session, the oldest first
//! ([`StartWaits::freed`]: each waiter has a ticket in arrival order and its own
//! `tokio::sync::Notify`), and each woken start tries again. A start that loses the race
//! (another caller took the candidate first) waits again **in its place**, so the oldest
//! waiters are served first and none starves; a wake-up its waiter did not use (it went away,
//! or got a candidate another way) passes to the next one.
//!
//! Where it waits: in the transport's async task, between two attempts that each run on the
//! service pool like any call ([`act_waiting`]), so a waiting start holds no pool thread, no
//! transport thread and no session lock — only a registration in its session's
//! [`StartWaits`] (a ticket and its own `Notify`). How long: `min(wait_ms,
//! limits.max_act_wait_ms)`; at the deadline one last attempt is made, and if it is refused too
//! the answer is that refusal, `UNAVAILABLE` with its `RetryAfter`. Leases expire lazily (the
//! next call to the session finds them), so a waiting start also tries again once per lease
//! without a wake-up: a candidate whose episode was abandoned reaches a waiter within a lease
//! of its expiry even when no other call comes. How many: at most `limits.max_waiting_starts` per session; one more
//! is not refused for that, it just does not wait (one attempt, answered at once).
//!
//! Cancelled cleanly: a waiting start is a future. When its caller goes away (a gRPC client
//! that disconnects or cancels: tonic drops the handler's future) the registration is dropped
//! with it ([`StartWaiter`]'s `Drop`) — it leaves the queue, and a wake-up it had received but
//! not used passes to the next waiter. An attempt already running on the pool finishes there; if it
//! opened an episode nobody continues, the episode's lease hands the candidate out again, as
//! for any start whose answer was lost. A Zenoh query has no cancellation: its wait ends at its
//! deadline. A closed session wakes all its waiters (they try again and get `NOT_FOUND`).

use crate::limits::Limits;
use crate::service::{GrlService, ServiceError, ServiceResult, StatusCode};
use grl_proto::v1 as pb;
use std::collections::BTreeMap;
use std::future::Future;
use std::sync::{Arc, Mutex, MutexGuard, PoisonError};
use std::time::Duration;
use tokio::sync::Notify;

/// The waiting starts of one session, in arrival order.
#[derive(Debug, Default)]
pub struct StartWaits {
    queue: Mutex<Queue>,
}

/// The waiters by ticket (arrival order).
#[derive(Debug, Default)]
struct Queue {
    next: u64,
    waiters: BTreeMap<u64, Waiting>,
}

/// One waiter: its own wake-up, and whether one was sent since its last attempt began.
#[derive(Debug)]
struct Waiting {
    notify: Arc<Notify>,
    woken: bool,
}

impl Queue {
    /// Wakes the `n` oldest waiters that have no wake-up pending.
    fn wake(&mut self, n: usize) {
        for w in self.waiters.values_mut().filter(|w| !w.woken).take(n) {
            w.woken = true;
            w.notify.notify_one();
        }
    }
}

impl StartWaits {
    fn queue(&self) -> MutexGuard<'_, Queue> {
        self.queue.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Registers one more waiting start, unless `max` wait already; it tries again at least
    /// every `recheck` (the session's lease: an expiry is found by a call, see the module docs).
    #[must_use]
    pub fn join(self: &Arc<Self>, max: usize, recheck: Duration) -> Option<StartWaiter> {
        let mut q = self.queue();
        if q.waiters.len() >= max {
            return None;
        }
        let ticket = q.next;
        q.next += 1;
        let notify = Arc::new(Notify::new());
        q.waiters.insert(ticket, Waiting { notify: Arc::clone(&notify), woken: false });
        Some(StartWaiter { waits: Arc::clone(self), ticket, notify, recheck })
    }

    /// Starts waiting now.
    #[must_use]
    pub fn waiting(&self) -> usize {
        self.queue().waiters.len()
    }

    /// `n` candidates became pending: wakes the `n` oldest waiting starts that have no wake-up
    /// pending (a start keeps its place while its attempts lose races, so none starves).
    pub fn freed(&self, n: usize) {
        self.queue().wake(n);
    }

    /// The session is gone: wakes every waiting start (each tries again and is answered).
    pub fn closed(&self) {
        let mut q = self.queue();
        for w in q.waiters.values_mut() {
            w.woken = true;
            w.notify.notify_one();
        }
    }
}

/// One waiting start's registration: its place in the queue. Dropping it (the call answered,
/// or its caller gone) unregisters it, and passes a wake-up it did not use to the next waiter,
/// so that no freed candidate is left without a start trying for it.
#[derive(Debug)]
pub struct StartWaiter {
    waits: Arc<StartWaits>,
    ticket: u64,
    notify: Arc<Notify>,
    recheck: Duration,
}

impl StartWaiter {
    /// Called as an attempt begins: a wake-up sent before now is used by this attempt.
    pub fn arm(&self) {
        if let Some(w) = self.waits.queue().waiters.get_mut(&self.ticket) {
            w.woken = false;
        }
    }

    /// Until this waiter is woken (at once when a wake-up came since the last one was
    /// awaited: `Notify` keeps it).
    pub async fn woken(&self) {
        self.notify.notified().await;
    }

    /// The longest it waits between two attempts without a wake-up.
    #[must_use]
    pub fn recheck(&self) -> Duration {
        self.recheck
    }
}

impl Drop for StartWaiter {
    fn drop(&mut self) {
        let mut q = self.waits.queue();
        if q.waiters.remove(&self.ticket).is_some_and(|w| w.woken) {
            q.wake(1);
        }
    }
}

/// Whether `e` is the refusal of a start because every candidate is in flight (the one refusal
/// waiting can end): `UNAVAILABLE` carrying a `RetryAfter`.
#[must_use]
pub fn is_no_candidate(e: &ServiceError) -> bool {
    e.code == StatusCode::Unavailable && matches!(e.detail, Some(crate::service::Detail::RetryAfter(_)))
}

/// How long the start `req` may wait under `limits` (zero: it does not wait — a later step, no
/// `wait_ms`, or a zero `max_act_wait_ms`).
#[must_use]
pub fn wait_of(req: &pb::ActRequest, limits: &Limits) -> Duration {
    if !req.episode_id.is_empty() {
        return Duration::ZERO;
    }
    let max = u64::try_from(limits.max_act_wait_ms).unwrap_or(u64::MAX);
    Duration::from_millis(u64::from(req.wait_ms).min(max))
}

/// An `Act` as the transports serve it: `attempt` runs the call (on the service pool); a start
/// with a wait (see [`wait_of`]) is served by [`wait_for_candidate`].
///
/// # Errors
///
/// The call's error.
pub async fn act_waiting<F, Fut>(
    service: &dyn GrlService,
    req: pb::ActRequest,
    mut attempt: F,
) -> ServiceResult<pb::ActResponse>
where
    F: FnMut(pb::ActRequest) -> Fut,
    Fut: Future<Output = ServiceResult<pb::ActResponse>>,
{
    let wait = wait_of(&req, service.limits().unwrap_or(&Limits::DEFAULT));
    if wait.is_zero() {
        return attempt(req).await;
    }
    let id = req.session_id.clone();
    wait_for_candidate(service, &id, wait, || attempt(req.clone())).await
}

/// A start of session `session_id` that may wait up to `wait`: `attempt` (the call, run on the
/// service pool) is made; while it is refused because every candidate is in flight
/// ([`is_no_candidate`]) the start waits — asynchronously, registered in its session's
/// [`StartWaits`] — for a candidate to be freed and tries again, until it gets one, another
/// answer, or `wait` passes (then one last attempt; its refusal is the answer). Without a
/// registration ([`GrlService::start_waiter`] says no) it is one attempt. See the module docs.
///
/// # Errors
///
/// The call's error.
pub async fn wait_for_candidate<T, F, Fut>(
    service: &dyn GrlService,
    session_id: &str,
    wait: Duration,
    mut attempt: F,
) -> ServiceResult<T>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = ServiceResult<T>>,
{
    let Some(waiter) = service.start_waiter(session_id).filter(|_| !wait.is_zero()) else {
        return attempt().await;
    };
    let deadline = tokio::time::Instant::now() + wait;
    let mut tries = 0u32;
    loop {
        waiter.arm();
        tries += 1;
        match attempt().await {
            Err(e) if is_no_candidate(&e) => {
                if tokio::time::Instant::now() >= deadline {
                    tracing::debug!(session = %crate::service::shown_id(session_id), tries, ?wait, "waiting start timed out");
                    return Err(e);
                }
                let until = deadline.min(tokio::time::Instant::now() + waiter.recheck().max(Duration::from_millis(1)));
                tokio::select! {
                    () = waiter.woken() => {}
                    () = tokio::time::sleep_until(until) => {}
                }
            }
            other => return other,
        }
    }
}
