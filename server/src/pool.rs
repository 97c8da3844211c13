//! The service pool: where the transports run service calls, so that no call runs on a
//! transport thread and one slow session cannot take every thread (`[pool]` in the config).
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
//! however busy it is. Permits are released when the call's work ends, also when the caller
//! went away (a cancelled gRPC call): work that runs is always counted.

use crate::service::{Code, ServiceError, ServiceResult};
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
        let admission = self.admit(session)?;
        let lane_permit = match &admission.lane {
            Some((id, lanes)) => {
                let running = {
                    let lanes = lanes.lock().unwrap_or_else(PoisonError::into_inner);
                    lanes.get(id).map(|lane| Arc::clone(&lane.running))
                };
                match running {
                    Some(running) => Some(acquire(running).await?),
                    None => None,
                }
            }
            None => None,
        };
        let thread_permit = acquire(Arc::clone(&self.threads)).await?;
        let task = tokio::task::spawn_blocking(move || {
            let result = work();
            drop((thread_permit, lane_permit, admission));
            result
        });
        match task.await {
            Ok(result) => result,
            Err(e) => {
                tracing::error!(error = %e, "a service call panicked");
                Err(ServiceError::new(Code::Internal, format!("the service call failed: {e}")))
            }
        }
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
                Code::ResourceExhausted,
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

async fn acquire(semaphore: Arc<Semaphore>) -> ServiceResult<OwnedSemaphorePermit> {
    semaphore.acquire_owned().await.map_err(|_| ServiceError::new(Code::Internal, "the service pool is closed"))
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
        assert_eq!(refused.code, Code::ResourceExhausted);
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
        assert_eq!(err.code, Code::Internal);
        assert_eq!(pool.run(Some("A"), || Ok(2)).await.unwrap(), 2);
        assert_eq!(pool.stats(), PoolStats { admitted: 0, refused: 0, lanes: 0 });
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
