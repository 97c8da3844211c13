//! The service pool: where the transports run service calls, so that no call runs on a
//! transport thread and one slow session cannot take every thread (`[pool]` in the config). The
//! app owns one pool and hands it to every transport with the service
//! ([`crate::transport::Served`]); the service knows nothing of it.
//!
//! A call passes three gates, in this order:
//!
//! 1. **Admission** — at most [`PoolConfig::max_queued_calls`] calls are admitted (waiting or
//!    running) at a time; one more is refused at once with `RESOURCE_EXHAUSTED`
//!    ("server busy"), before anything is queued, so a flood of calls costs bounded memory.
//! 2. **Its session's lane** — at most [`PoolConfig::max_running_per_session`] calls of one
//!    session run at a time; the others wait (asynchronously, holding no thread) in that
//!    session's queue, in arrival order. A session whose calls are slow (a long learner update
//!    under its lock) therefore holds at most that many threads, and calls of other sessions
//!    keep going. Calls that name no single session (`CreateSession`, `ListSessions`, `Echo`,
//!    `ActBatch`) have no lane.
//! 3. **A thread** — at most [`PoolConfig::threads`] calls run at a time, each on tokio's
//!    blocking pool (never on an async worker thread, which would stall every connection that
//!    shares it, nor on a Zenoh callback thread).
//!
//! The health service and the transports' own I/O never pass through the pool, so they answer
//! however busy it is; nor does `Echo` over gRPC ([`answered_by_transport`]). Permits are released when the call's work ends, also when the caller
//! went away (a cancelled gRPC call): work that runs is always counted.

use crate::service::{ServiceError, ServiceResult, StatusCode};
use std::collections::HashMap;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// The `[pool]` table: how many service calls run and wait at a time.
#[derive(Debug, Clone, PartialEq, Eq, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PoolConfig {
    /// Service calls running at a time; 0 (the default) = twice the number of CPUs, at least 4.
    pub threads: usize,
    /// Calls admitted at a time, waiting or running (default 4096); one more is refused with
    /// `RESOURCE_EXHAUSTED`.
    pub max_queued_calls: usize,
    /// Calls of one session running at a time; 0 (the default) = half of `threads`, at least 1.
    pub max_running_per_session: usize,
}

impl Default for PoolConfig {
    fn default() -> Self {
        PoolConfig { threads: 0, max_queued_calls: 4096, max_running_per_session: 0 }
    }
}

impl PoolConfig {
    /// `threads` with 0 resolved.
    #[must_use]
    pub fn resolved_threads(&self) -> usize {
        if self.threads > 0 {
            return self.threads;
        }
        let cpus = std::thread::available_parallelism().map_or(2, std::num::NonZeroUsize::get);
        (2 * cpus).max(4)
    }

    /// `max_running_per_session` with 0 resolved.
    #[must_use]
    pub fn resolved_per_session(&self) -> usize {
        if self.max_running_per_session > 0 {
            return self.max_running_per_session;
        }
        (self.resolved_threads() / 2).max(1)
    }
}

/// One session's queue: its permits and how many calls use it (the entry goes when none does).
struct Lane {
    running: Arc<Semaphore>,
    users: usize,
}

/// Whether the gRPC transport answers `op` on its own async thread instead of on the pool: only
/// `Echo`, which does no work (the payload comes back) — the pool's thread hop (a
/// `spawn_blocking` and the wake-up of the waiting task) costs several times the whole call, and
/// an `Echo` that queued behind busy threads would no longer measure the transport it exists to
/// measure. Every [`crate::service::GrlService::echo`] must therefore return at once, without
/// blocking or locking (the engine's returns its request's payload). Every other call runs on
/// the pool as the module docs say.
#[must_use]
pub const fn answered_by_transport(op: grl_proto::keys::Op) -> bool {
    matches!(op, grl_proto::keys::Op::Echo)
}

/// Counters of a pool, for logs and tests.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PoolStats {
    /// Calls admitted now (waiting or running).
    pub admitted: usize,
    /// Calls refused because `max_queued_calls` were admitted.
    pub refused: usize,
    /// Sessions with a call admitted.
    pub lanes: usize,
}

/// Runs service calls behind the three gates of the module docs. Shared by every transport of
/// a server (`Arc`).
pub struct ServicePool {
    threads: Arc<Semaphore>,
    per_session: usize,
    max_queued: usize,
    admitted: Arc<AtomicUsize>,
    refused: AtomicUsize,
    lanes: Lanes,
}

impl std::fmt::Debug for ServicePool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServicePool")
            .field("per_session", &self.per_session)
            .field("max_queued", &self.max_queued)
            .field("stats", &self.stats())
            .finish_non_exhaustive()
    }
}

/// The lanes by session id.
type Lanes = Arc<Mutex<HashMap<String, Lane>>>;

/// Releases what a call holds when its work ends: its admission and its lane entry.
struct Admission {
    admitted: Arc<AtomicUsize>,
    lane: Option<(String, Lanes)>,
}

impl Drop for Admission {
    fn drop(&mut self) {
        if let Some((session, lanes)) = self.lane.take() {
            let mut lanes = lanes.lock().unwrap_or_else(PoisonError::into_inner);
            if let Some(lane) = lanes.get_mut(&session) {
                lane.users -= 1;
                if lane.users == 0 {
                    lanes.remove(&session);
                }
            }
        }
        self.admitted.fetch_sub(1, Ordering::AcqRel);
    }
}

impl ServicePool {
    /// A pool for `config` (0s resolved as [`PoolConfig`] says).
    #[must_use]
    pub fn new(config: &PoolConfig) -> ServicePool {
        ServicePool {
            threads: Arc::new(Semaphore::new(config.resolved_threads())),
            per_session: config.resolved_per_session(),
            max_queued: config.max_queued_calls.max(1),
            admitted: Arc::new(AtomicUsize::new(0)),
            refused: AtomicUsize::new(0),
            lanes: Arc::new(Mutex::new(HashMap::new())),
        }
    }

    /// The most calls admitted at once (`max_queued_calls`).
    #[must_use]
    pub fn max_queued(&self) -> usize {
        self.max_queued
    }

    /// The pool's counters now.
    #[must_use]
    pub fn stats(&self) -> PoolStats {
        PoolStats {
            admitted: self.admitted.load(Ordering::Acquire),
            refused: self.refused.load(Ordering::Relaxed),
            lanes: self.lanes.lock().unwrap_or_else(PoisonError::into_inner).len(),
        }
    }

    /// Runs `work` on the blocking pool once admitted, its session's lane has room (`session`:
    /// the one session the call is about, if any) and a thread is free; returns its result.
    ///
    /// # Errors
    ///
    /// `RESOURCE_EXHAUSTED` when `max_queued_calls` calls are admitted already; `INTERNAL` when
    /// the work panicked (the pool and every session but possibly the one the call was about go
    /// on).
    pub async fn run<T: Send + 'static>(
        &self,
        session: Option<&str>,
        work: impl FnOnce() -> ServiceResult<T> + Send + 'static,
    ) -> ServiceResult<T> {
        let ticket = self.ticket(session)?;
        let permits = match ticket.try_permits() {
            Some(permits) => permits,
            None => ticket.permits().await?,
        };
        let task = tokio::task::spawn_blocking(move || execute(work, ticket, permits));
        task.await
            .unwrap_or_else(|e| Err(ServiceError::new(StatusCode::Internal, format!("the service call failed: {e}"))))
    }

    /// As [`ServicePool::run`], for a caller that is not async (a Zenoh callback): returns at
    /// once and hands the result to `done` on the thread that ran the work. When the lane and a
    /// thread are free now (the usual case) the work goes straight to the blocking pool — one
    /// thread hop; otherwise a task on `runtime` waits for them (holding no thread). A refused
    /// call calls `done` before this returns.
    pub fn spawn<T: Send + 'static>(
        &self,
        runtime: &tokio::runtime::Handle,
        session: Option<&str>,
        work: impl FnOnce() -> ServiceResult<T> + Send + 'static,
        done: impl FnOnce(ServiceResult<T>) + Send + 'static,
    ) {
        let ticket = match self.ticket(session) {
            Ok(ticket) => ticket,
            Err(e) => return done(Err(e)),
        };
        if let Some(permits) = ticket.try_permits() {
            runtime.spawn_blocking(move || done(execute(work, ticket, permits)));
            return;
        }
        runtime.spawn(async move {
            match ticket.permits().await {
                Ok(permits) => {
                    let blocking = tokio::task::spawn_blocking(move || done(execute(work, ticket, permits)));
                    drop(blocking);
                }
                Err(e) => done(Err(e)),
            }
        });
    }

    /// Admits a call (the first gate) and names the semaphores of the other two.
    fn ticket(&self, session: Option<&str>) -> ServiceResult<Ticket> {
        let admission = self.admit(session)?;
        let lane = admission.lane.as_ref().and_then(|(id, lanes)| {
            let lanes = lanes.lock().unwrap_or_else(PoisonError::into_inner);
            lanes.get(id).map(|lane| Arc::clone(&lane.running))
        });
        Ok(Ticket { _admission: admission, lane, threads: Arc::clone(&self.threads) })
    }

    fn admit(&self, session: Option<&str>) -> ServiceResult<Admission> {
        let before = self.admitted.fetch_add(1, Ordering::AcqRel);
        let mut admission = Admission { admitted: Arc::clone(&self.admitted), lane: None };
        if before >= self.max_queued {
            drop(admission);
            let refused = self.refused.fetch_add(1, Ordering::Relaxed) + 1;
            if refused.is_power_of_two() {
                tracing::warn!(refused, limit = self.max_queued, "service pool full: refusing calls");
            }
            return Err(ServiceError::new(
                StatusCode::ResourceExhausted,
                format!(
                    "server busy: {} calls are already waiting or running (the limit, pool.max_queued_calls); retry later",
                    self.max_queued
                ),
            ));
        }
        let Some(id) = session.filter(|id| !id.is_empty()) else {
            return Ok(admission);
        };
        {
            let mut lanes = self.lanes.lock().unwrap_or_else(PoisonError::into_inner);
            let per_session = self.per_session;
            let lane = lanes
                .entry(id.to_string())
                .or_insert_with(|| Lane { running: Arc::new(Semaphore::new(per_session)), users: 0 });
            lane.users += 1;
        }
        admission.lane = Some((id.to_string(), Arc::clone(&self.lanes)));
        Ok(admission)
    }
}

/// An admitted call and the semaphores of its lane (if any) and of the threads.
struct Ticket {
    /// Held for its `Drop` (releases the admission and the lane entry).
    _admission: Admission,
    lane: Option<Arc<Semaphore>>,
    threads: Arc<Semaphore>,
}

/// A lane permit (calls without a lane have none) and a thread permit.
type Permits = (Option<OwnedSemaphorePermit>, OwnedSemaphorePermit);

impl Ticket {
    /// Both permits if they are free now (no call waits for them before this one).
    fn try_permits(&self) -> Option<Permits> {
        let lane = match &self.lane {
            Some(lane) => Some(Arc::clone(lane).try_acquire_owned().ok()?),
            None => None,
        };
        let thread = Arc::clone(&self.threads).try_acquire_owned().ok()?;
        Some((lane, thread))
    }

    /// Both permits, waiting in arrival order: the lane first, then a thread.
    async fn permits(&self) -> ServiceResult<Permits> {
        let lane = match &self.lane {
            Some(lane) => Some(acquire(Arc::clone(lane)).await?),
            None => None,
        };
        Ok((lane, acquire(Arc::clone(&self.threads)).await?))
    }
}

/// Runs `work` and then releases what the call holds; a panic becomes `INTERNAL` (logged).
fn execute<T>(work: impl FnOnce() -> ServiceResult<T>, ticket: Ticket, permits: Permits) -> ServiceResult<T> {
    let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(work)).unwrap_or_else(|panic| {
        let message = panic
            .downcast_ref::<&str>()
            .map(|s| (*s).to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "a panic".to_string());
        tracing::error!(panic = %message, "a service call panicked");
        Err(ServiceError::new(StatusCode::Internal, format!("the service call failed: {message}")))
    });
    drop((permits, ticket));
    result
}

async fn acquire(semaphore: Arc<Semaphore>) -> ServiceResult<OwnedSemaphorePermit> {
    semaphore.acquire_owned().await.map_err(|_| ServiceError::new(StatusCode::Internal, "the service pool is closed"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;
    use std::time::Duration;

    fn pool(threads: usize, per_session: usize, queued: usize) -> Arc<ServicePool> {
        Arc::new(ServicePool::new(&PoolConfig {
            threads,
            max_queued_calls: queued,
            max_running_per_session: per_session,
        }))
    }

    /// A slow session holds at most its lane's threads: with 4 threads, 2 per session and 6
    /// calls of session A blocked, a call of session B still runs (and finishes first).
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_slow_session_cannot_take_every_thread() {
        let pool = pool(4, 2, 64);
        let (release_tx, release_rx) = mpsc::channel::<()>();
        let release_rx = Arc::new(Mutex::new(release_rx));
        let (done_tx, mut done_rx) = tokio::sync::mpsc::unbounded_channel::<&'static str>();
        for _ in 0..6 {
            let (pool, rx, done) = (Arc::clone(&pool), Arc::clone(&release_rx), done_tx.clone());
            tokio::spawn(async move {
                pool.run(Some("A"), move || {
                    // Blocks its thread until the test releases it.
                    let _ = rx.lock().unwrap().recv();
                    Ok(())
                })
                .await
                .unwrap();
                done.send("A").unwrap();
            });
        }
        // Wait until A's calls are admitted (two running, four waiting in A's lane).
        while pool.stats().admitted < 6 {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        let b = pool.run(Some("B"), || Ok("B")).await.unwrap();
        done_tx.send(b).unwrap();
        assert_eq!(done_rx.recv().await, Some("B"), "B finished while A's calls were blocked");
        for _ in 0..6 {
            release_tx.send(()).unwrap();
        }
        for _ in 0..6 {
            assert_eq!(done_rx.recv().await, Some("A"));
        }
        assert_eq!(pool.stats(), PoolStats { admitted: 0, refused: 0, lanes: 0 });
    }

    /// Beyond `max_queued_calls` a call is refused at once with RESOURCE_EXHAUSTED naming the
    /// key; once the admitted calls end, calls are admitted again.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn calls_beyond_the_queue_limit_are_refused_and_the_pool_recovers() {
        let pool = pool(1, 1, 3);
        let (release_tx, release_rx) = mpsc::channel::<()>();
        let release_rx = Arc::new(Mutex::new(release_rx));
        let mut running = Vec::new();
        for _ in 0..3 {
            let (pool, rx) = (Arc::clone(&pool), Arc::clone(&release_rx));
            running.push(tokio::spawn(async move {
                pool.run(None, move || {
                    let _ = rx.lock().unwrap().recv();
                    Ok(1)
                })
                .await
            }));
        }
        while pool.stats().admitted < 3 {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        let refused = pool.run(None, || Ok(0)).await.unwrap_err();
        assert_eq!(refused.code, StatusCode::ResourceExhausted);
        assert!(refused.message.contains("pool.max_queued_calls"), "{}", refused.message);
        assert_eq!(pool.stats().refused, 1);
        for _ in 0..3 {
            release_tx.send(()).unwrap();
        }
        for task in running {
            assert_eq!(task.await.unwrap().unwrap(), 1);
        }
        assert_eq!(pool.run(Some("A"), || Ok(7)).await.unwrap(), 7);
        assert_eq!(pool.stats().admitted, 0);
    }

    /// A call that panics is INTERNAL; the pool's permits come back and it keeps serving.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_panicking_call_is_internal_and_releases_its_permits() {
        let pool = pool(1, 1, 4);
        let err = pool.run(Some("A"), || -> ServiceResult<()> { panic!("boom") }).await.unwrap_err();
        assert_eq!(err.code, StatusCode::Internal);
        assert_eq!(pool.run(Some("A"), || Ok(2)).await.unwrap(), 2);
        assert_eq!(pool.stats(), PoolStats { admitted: 0, refused: 0, lanes: 0 });
    }

    /// `spawn` (the callback form) delivers every result: a call whose lane and thread are free
    /// runs at once, one behind a busy lane waits for it (and a call of another session does
    /// not), a panicking call is INTERNAL, one beyond the admission limit is refused before
    /// `spawn` returns, and nothing stays admitted.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn spawn_delivers_every_result_on_both_paths() {
        type Done = tokio::sync::mpsc::UnboundedSender<ServiceResult<i32>>;
        let pool = pool(4, 1, 4);
        let runtime = tokio::runtime::Handle::current();
        let (done_tx, mut done_rx) = tokio::sync::mpsc::unbounded_channel::<ServiceResult<i32>>();
        let sender = |tx: &Done| {
            let tx = tx.clone();
            move |result| tx.send(result).unwrap()
        };
        let blocked = |value: i32| {
            let (release, wait) = mpsc::channel::<()>();
            let work = move || {
                let _ = wait.recv();
                Ok(value)
            };
            (release, work)
        };
        let (release_a, a1) = blocked(1);
        pool.spawn(&runtime, Some("A"), a1, sender(&done_tx));
        pool.spawn(&runtime, Some("A"), || Ok(2), sender(&done_tx));
        while pool.stats().admitted < 2 {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        pool.spawn(&runtime, Some("B"), || Ok(3), sender(&done_tx));
        assert_eq!(done_rx.recv().await.unwrap().unwrap(), 3, "B ran while A's lane was busy");
        pool.spawn(&runtime, None, || -> ServiceResult<i32> { panic!("boom") }, sender(&done_tx));
        assert_eq!(done_rx.recv().await.unwrap().unwrap_err().code, StatusCode::Internal);
        let (release_c, c) = blocked(6);
        let (release_d, d) = blocked(7);
        pool.spawn(&runtime, None, c, sender(&done_tx));
        pool.spawn(&runtime, None, d, sender(&done_tx));
        assert_eq!(pool.stats().admitted, 4);
        pool.spawn(&runtime, None, || Ok(8), sender(&done_tx));
        let refused = done_rx.try_recv().expect("answered before spawn returned").unwrap_err();
        assert_eq!(refused.code, StatusCode::ResourceExhausted);
        for release in [release_a, release_c, release_d] {
            release.send(()).unwrap();
        }
        let mut results = Vec::new();
        for _ in 0..4 {
            results.push(done_rx.recv().await.unwrap().unwrap());
        }
        results.sort_unstable();
        assert_eq!(results, [1, 2, 6, 7]);
        assert_eq!(pool.stats(), PoolStats { admitted: 0, refused: 1, lanes: 0 });
    }

    /// A cancelled caller (the future dropped while its work runs) keeps the work counted until
    /// it ends.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn a_cancelled_call_stays_counted_until_its_work_ends() {
        let pool = pool(2, 2, 8);
        let (release_tx, release_rx) = mpsc::channel::<()>();
        let (started_tx, started_rx) = mpsc::channel::<()>();
        let caller = {
            let pool = Arc::clone(&pool);
            tokio::spawn(async move {
                pool.run(Some("A"), move || {
                    started_tx.send(()).unwrap();
                    let _ = release_rx.recv();
                    Ok(())
                })
                .await
            })
        };
        tokio::task::spawn_blocking(move || started_rx.recv().unwrap()).await.unwrap();
        caller.abort();
        let _ = caller.await;
        assert_eq!(pool.stats().admitted, 1, "the running work is still admitted");
        release_tx.send(()).unwrap();
        while pool.stats().admitted > 0 {
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        assert_eq!(pool.stats().lanes, 0);
    }
}
