//! Retrying calls that may be retried, with jittered exponential backoff: [`Retrying`] wraps
//! any [`GrlClient`] and is one itself, so a worker rides out a server restart, a lost link or a
//! failover to a standby without being restarted.
//!
//! What is retried (after a [`ClientError::Transport`] error, or an `UNAVAILABLE` status, the
//! server's "not now") follows each RPC's `idempotency_level` in the proto
//! ([`Op::retry_after_transport_error`]; `docs/protocol.md`'s RPC table, generated from the
//! proto, lists it per RPC): `NO_SIDE_EFFECTS` and `IDEMPOTENT` calls after either, because doing
//! them twice is harmless (a repeated `Act` step answers the same response again; a retried
//! `RecordSteps` batch is recognised by its sender and sequence; a checkpoint written twice is the
//! same checkpoint); `IDEMPOTENCY_UNKNOWN` calls (`CreateSession`, `CloseSession`) only after
//! `UNAVAILABLE`, because after a transport error the server may have done it. A lost *start* of
//! an episode (empty episode id) may have bound a candidate that nobody reports; the server's
//! episode lease hands it out again. A `ReportReturn` that was counted but whose answer was lost is
//! answered `NOT_FOUND` ("already reported") on the retry; that outcome is returned as the
//! original transport error, saying the report was most likely counted.
//!
//! Every other error (invalid arguments, `NOT_FOUND`, `RESOURCE_EXHAUSTED`, authentication, a
//! malformed reply) is returned at once. Attempts are bounded ([`RetryPolicy::max_attempts`]); the
//! wait before attempt k + 1 is drawn uniformly from ½…1½ × min(initial · 2^(k−1), max), so many
//! workers that lost the same server do not come back in lockstep — except after a refusal that
//! says when to come back (`UNAVAILABLE` with a `RetryAfter` detail: an `Act` start while every
//! candidate is in flight): then the wait is drawn from 1…1½ × min(retry-after, max), never
//! earlier than the server said. (A start that sets `ActRequest.wait_ms` is not refused while
//! the server can wait for it.)

use crate::{ClientError, ClientResult, GrlClient, StatusCode};
use grl_proto::keys::Op;
use grl_proto::v1::*;
use std::future::Future;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// How often and how long to retry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RetryPolicy {
    /// Tries in all, the first included (at least 1; 1 = no retry).
    pub max_attempts: u32,
    /// The mean wait before the second try.
    pub initial_backoff: Duration,
    /// The largest mean wait (the doubling stops there).
    pub max_backoff: Duration,
}

impl Default for RetryPolicy {
    /// 8 tries, waits of about 50 ms doubling to at most 2 s: about 6 s in all, longer than a
    /// server restart on loopback and a Zenoh router's reconnection.
    fn default() -> Self {
        RetryPolicy { max_attempts: 8, initial_backoff: Duration::from_millis(50), max_backoff: Duration::from_secs(2) }
    }
}

impl RetryPolicy {
    /// The mean wait after failed attempt `attempt` (1-based): `initial · 2^(attempt−1)`, at most
    /// `max_backoff`.
    #[must_use]
    pub fn mean_backoff(&self, attempt: u32) -> Duration {
        let factor = 2u32.saturating_pow(attempt.saturating_sub(1).min(30));
        self.initial_backoff.saturating_mul(factor).min(self.max_backoff)
    }
}

/// Which failures of a call may be retried.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Safety {
    /// Transport errors and `UNAVAILABLE`: doing the call twice is harmless.
    Idempotent,
    /// `UNAVAILABLE` only: the server refused, so it did nothing.
    RefusedOnly,
}

impl Safety {
    /// What the proto says of `op` (`idempotency_level`, [`grl_proto::keys::Op::retry_after_transport_error`]).
    fn of(op: grl_proto::keys::Op) -> Safety {
        if op.retry_after_transport_error() { Safety::Idempotent } else { Safety::RefusedOnly }
    }

    fn retries(self, e: &ClientError) -> bool {
        match e {
            ClientError::Transport(_) => self == Safety::Idempotent,
            ClientError::Status { code: c, .. } => *c == StatusCode::Unavailable,
            ClientError::Decode(_) => false,
        }
    }
}

/// A [`GrlClient`] that retries as the module docs say.
#[derive(Debug)]
pub struct Retrying<C> {
    inner: C,
    policy: RetryPolicy,
    jitter: AtomicU64,
    sleep: fn(Duration) -> std::pin::Pin<Box<dyn Future<Output = ()> + Send>>,
}

impl<C: GrlClient> Retrying<C> {
    /// `inner` with `policy`, sleeping on tokio's timer.
    #[must_use]
    pub fn new(inner: C, policy: RetryPolicy) -> Self {
        let seed =
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as u64);
        Retrying { inner, policy, jitter: AtomicU64::new(seed | 1), sleep: |d| Box::pin(tokio::time::sleep(d)) }
    }

    /// The wrapped client.
    pub fn inner(&self) -> &C {
        &self.inner
    }

    /// A uniform number in [0, 1) (splitmix64 of a shared counter; jitter only).
    fn uniform(&self) -> f64 {
        let mut z = self.jitter.fetch_add(0x9E37_79B9_7F4A_7C15, Ordering::Relaxed);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }

    /// The wait after failed attempt `attempt`: ½…1½ × [`RetryPolicy::mean_backoff`].
    fn backoff(&self, attempt: u32) -> Duration {
        self.policy.mean_backoff(attempt).mul_f64(0.5 + self.uniform())
    }

    /// The wait after failed attempt `attempt` that failed with `e`: after the server's
    /// retry-after `t`, 1…1½ × min(t, max_backoff); else [`Retrying::backoff`].
    fn wait_after(&self, attempt: u32, e: &ClientError) -> Duration {
        match retry_after(e) {
            Some(t) => t.min(self.policy.max_backoff).mul_f64(1.0 + 0.5 * self.uniform()),
            None => self.backoff(attempt),
        }
    }

    /// Runs `call` until it succeeds, fails in a way `safety` does not retry, or the attempts
    /// are used up (the last error is returned).
    async fn run<T, F, Fut>(&self, what: &str, safety: Safety, mut call: F) -> ClientResult<T>
    where
        F: FnMut() -> Fut,
        Fut: Future<Output = ClientResult<T>>,
    {
        let attempts = self.policy.max_attempts.max(1);
        let mut attempt = 1;
        loop {
            match call().await {
                Ok(v) => return Ok(v),
                Err(e) if attempt < attempts && safety.retries(&e) => {
                    let wait = self.wait_after(attempt, &e);
                    tracing::debug!(rpc = what, attempt, error = %e, ?wait, "retrying");
                    (self.sleep)(wait).await;
                    attempt += 1;
                }
                Err(e) => return Err(e),
            }
        }
    }
}

impl<C: GrlClient> Retrying<C> {
    /// [`Retrying::run`] under `op`'s retry rule ([`Safety::of`]), then [`settle_lost_answer`]
    /// when an earlier attempt lost its answer.
    async fn call<T, F, Fut>(&self, op: Op, mut call: F) -> ClientResult<T>
    where
        F: FnMut() -> Fut,
        Fut: Future<Output = ClientResult<T>>,
    {
        let lost = std::sync::Mutex::new(None::<String>);
        let result = self
            .run(op.grpc_name(), Safety::of(op), || {
                let attempt = call();
                let lost = &lost;
                async move {
                    let result = attempt.await;
                    if let Err(ClientError::Transport(m)) = &result {
                        lost.lock().unwrap_or_else(std::sync::PoisonError::into_inner).get_or_insert_with(|| m.clone());
                    }
                    result
                }
            })
            .await;
        settle_lost_answer(op, result, lost.into_inner().unwrap_or_else(std::sync::PoisonError::into_inner))
    }
}

/// The server's retry-after of a refusal (`UNAVAILABLE` with a `RetryAfter` detail).
#[must_use]
pub fn retry_after(e: &ClientError) -> Option<Duration> {
    match e {
        ClientError::Status { code: StatusCode::Unavailable, detail: Some(error::Detail::RetryAfter(r)), .. } => {
            Some(Duration::from_millis(u64::from(r.millis)))
        }
        _ => None,
    }
}

/// The outcome of a retried call whose earlier attempt lost its answer (`lost`, the first
/// transport error). `ReportReturn`: a retry that finds the episode closed (`NOT_FOUND`) means the
/// lost attempt was most likely counted, so the caller gets the transport error with that said,
/// not a `NOT_FOUND` it would take for a rejected report. Every other call: the result as it is.
fn settle_lost_answer<T>(op: Op, result: ClientResult<T>, lost: Option<String>) -> ClientResult<T> {
    match (op, result, lost) {
        (Op::ReportReturn, Err(ClientError::Status { code: StatusCode::NotFound, message, .. }), Some(first)) => {
            Err(ClientError::Transport(format!(
                "{first} (the answer was lost; a retry found the episode closed — {message} — so this report was \
                 most likely counted)"
            )))
        }
        (_, result, _) => result,
    }
}

macro_rules! retrying_client {
    ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
        /// Every RPC under its retry rule (from [`grl_proto::for_each_rpc!`]).
        #[allow(clippy::clone_on_copy)] // some requests are `Copy`; the expansion is uniform
        impl<C: GrlClient> GrlClient for Retrying<C> {
            $(
                async fn $name(&self, req: $req) -> ClientResult<$resp> {
                    self.call(Op::$op, || self.inner.$name(req.clone())).await
                }
            )*
        }
    };
}

grl_proto::for_each_rpc!(retrying_client);

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::VecDeque;
    use std::sync::Mutex;

    /// A client whose calls answer from a script (one outcome per call, `Ok` when it runs out)
    /// and that counts them.
    #[derive(Default)]
    struct Scripted {
        outcomes: Mutex<VecDeque<ClientResult<()>>>,
        calls: Mutex<Vec<&'static str>>,
    }

    impl Scripted {
        fn new(outcomes: Vec<ClientResult<()>>) -> Self {
            Scripted { outcomes: Mutex::new(outcomes.into()), calls: Mutex::default() }
        }
        fn next(&self, rpc: &'static str) -> ClientResult<()> {
            self.calls.lock().unwrap().push(rpc);
            self.outcomes.lock().unwrap().pop_front().unwrap_or(Ok(()))
        }
        fn calls(&self) -> usize {
            self.calls.lock().unwrap().len()
        }
    }

    macro_rules! scripted_impl {
        ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
            impl GrlClient for Scripted {
                $(
                    async fn $name(&self, _req: $req) -> ClientResult<$resp> {
                        self.next(stringify!($op)).map(|()| $resp::default())
                    }
                )*
            }
        };
    }
    grl_proto::for_each_rpc!(scripted_impl);

    fn transport() -> ClientError {
        ClientError::Transport("connection reset".into())
    }
    fn status(c: StatusCode) -> ClientError {
        ClientError::status(c, format!("code {c}"))
    }
    fn client(outcomes: Vec<ClientResult<()>>, max_attempts: u32) -> Retrying<Scripted> {
        let policy = RetryPolicy {
            max_attempts,
            initial_backoff: Duration::from_millis(1),
            max_backoff: Duration::from_millis(4),
        };
        let mut c = Retrying::new(Scripted::new(outcomes), policy);
        c.sleep = |_| Box::pin(std::future::ready(()));
        c
    }

    #[tokio::test]
    async fn idempotent_calls_ride_out_transport_errors_and_unavailable() {
        let c = client(vec![Err(transport()), Err(status(StatusCode::Unavailable)), Err(transport())], 8);
        c.act(ActRequest::default()).await.unwrap();
        assert_eq!(c.inner().calls(), 4, "three failures, then the success");
    }

    #[tokio::test]
    async fn attempts_are_bounded_and_the_last_error_is_returned() {
        let c = client(vec![Err(transport()); 10], 3);
        let e = c.get_session(GetSessionRequest::default()).await.unwrap_err();
        assert!(matches!(e, ClientError::Transport(_)), "{e:?}");
        assert_eq!(c.inner().calls(), 3);
    }

    #[tokio::test]
    async fn other_errors_are_returned_at_once() {
        for c_ in [
            StatusCode::InvalidArgument,
            StatusCode::NotFound,
            StatusCode::ResourceExhausted,
            StatusCode::Unauthenticated,
        ] {
            let c = client(vec![Err(status(c_))], 8);
            assert_eq!(c.act(ActRequest::default()).await.unwrap_err().code(), Some(c_));
            assert_eq!(c.inner().calls(), 1, "code {c_} is not retried");
        }
        let c = client(vec![Err(ClientError::Decode("garbage".into()))], 8);
        assert!(c.echo(EchoRequest::default()).await.is_err());
        assert_eq!(c.inner().calls(), 1);
    }

    #[tokio::test]
    async fn create_and_close_are_retried_only_when_the_server_refused() {
        let c = client(vec![Err(transport())], 8);
        assert!(matches!(c.create_session(CreateSessionRequest::default()).await, Err(ClientError::Transport(_))));
        assert_eq!(c.inner().calls(), 1, "a CreateSession whose answer was lost may have created the session");
        let c = client(vec![Err(transport())], 8);
        assert!(c.close_session(CloseSessionRequest::default()).await.is_err());
        assert_eq!(c.inner().calls(), 1);
        let c = client(vec![Err(status(StatusCode::Unavailable)), Err(status(StatusCode::Unavailable))], 8);
        c.create_session(CreateSessionRequest::default()).await.unwrap();
        assert_eq!(c.inner().calls(), 3);
    }

    #[tokio::test]
    async fn a_report_found_closed_after_a_lost_answer_stays_a_transport_error() {
        let c = client(vec![Err(transport()), Err(status(StatusCode::NotFound))], 8);
        match c.report_return(ReportReturnRequest::default()).await {
            Err(ClientError::Transport(m)) => assert!(m.contains("most likely counted"), "{m}"),
            other => panic!("expected the ambiguous transport error, got {other:?}"),
        }
        assert_eq!(c.inner().calls(), 2);
        // Without a lost answer first, NOT_FOUND is the server's plain answer.
        let c = client(vec![Err(status(StatusCode::NotFound))], 8);
        assert_eq!(
            c.report_return(ReportReturnRequest::default()).await.unwrap_err().code(),
            Some(StatusCode::NotFound)
        );
    }

    #[test]
    fn a_retry_after_is_honoured_never_early_and_capped_at_the_max_backoff() {
        let policy = RetryPolicy {
            max_attempts: 4,
            initial_backoff: Duration::from_millis(50),
            max_backoff: Duration::from_secs(2),
        };
        let c = Retrying::new(Scripted::default(), policy);
        let refusal = |millis| ClientError::Status {
            code: StatusCode::Unavailable,
            message: "all candidates in flight".into(),
            detail: Some(error::Detail::RetryAfter(RetryAfter { millis })),
        };
        assert_eq!(retry_after(&refusal(300)), Some(Duration::from_millis(300)));
        assert_eq!(retry_after(&status(StatusCode::Unavailable)), None, "no detail: no hint");
        for _ in 0..500 {
            let w = c.wait_after(1, &refusal(300)).as_secs_f64();
            assert!((0.3..0.45).contains(&w), "within 1…1½ of the hint, not the 25–75 ms backoff: {w}");
            let w = c.wait_after(1, &refusal(60_000)).as_secs_f64();
            assert!((2.0..3.0).contains(&w), "capped at max_backoff: {w}");
            let w = c.wait_after(1, &status(StatusCode::Unavailable)).as_secs_f64();
            assert!((0.025..0.075).contains(&w), "no hint: the backoff: {w}");
        }
    }

    #[tokio::test]
    async fn a_refused_start_is_retried_after_the_hint() {
        let refusal = ClientError::Status {
            code: StatusCode::Unavailable,
            message: "all candidates in flight".into(),
            detail: Some(error::Detail::RetryAfter(RetryAfter { millis: 3 })),
        };
        // The test policy's max backoff is 4 ms: a 3 ms hint is used as it is.
        let mut c = client(vec![Err(refusal.clone()), Err(refusal)], 8);
        static WAITS: Mutex<Vec<Duration>> = Mutex::new(Vec::new());
        c.sleep = |d| {
            WAITS.lock().unwrap().push(d);
            Box::pin(std::future::ready(()))
        };
        c.act(ActRequest::default()).await.unwrap();
        assert_eq!(c.inner().calls(), 3);
        let waits = WAITS.lock().unwrap().clone();
        assert_eq!(waits.len(), 2);
        assert!(
            waits.iter().all(|w| (Duration::from_millis(3)..Duration::from_micros(4_500)).contains(w)),
            "{waits:?}"
        );
    }

    #[test]
    fn backoff_doubles_to_the_cap_with_jitter_in_half_to_one_and_a_half() {
        let policy = RetryPolicy {
            max_attempts: 10,
            initial_backoff: Duration::from_millis(50),
            max_backoff: Duration::from_secs(2),
        };
        let means: Vec<u128> = (1..=8).map(|k| policy.mean_backoff(k).as_millis()).collect();
        assert_eq!(means, [50, 100, 200, 400, 800, 1600, 2000, 2000]);
        assert_eq!(policy.mean_backoff(u32::MAX), Duration::from_secs(2), "no overflow");
        let c = Retrying::new(Scripted::default(), policy);
        let waits: Vec<f64> = (0..2000).map(|_| c.backoff(3).as_secs_f64() / 0.2).collect();
        assert!(waits.iter().all(|w| (0.5..1.5).contains(w)), "every wait within ½…1½ of the mean");
        let mean = waits.iter().sum::<f64>() / waits.len() as f64;
        assert!((mean - 1.0).abs() < 0.03, "uniform: mean {mean}");
        let low = waits.iter().filter(|w| **w < 1.0).count();
        assert!((900..1100).contains(&low), "half of the waits below the mean: {low}");
    }
}
