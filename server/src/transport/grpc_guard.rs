//! What a `grl.v1.GrlService` call must pass before tonic decodes it: the token, then a bounded
//! body.
//!
//! [`Guard`] wraps the tonic service and, for every call of a `grl.v1` method, in this order:
//!
//! 1. **authenticates** the caller from the request headers (with tokens on): no, a malformed or
//!    an unknown token is `UNAUTHENTICATED`, a role that may not call the method
//!    `PERMISSION_DENIED` — before one byte of the body is read, so a caller without a token
//!    costs the server its headers and nothing more. The identity travels to the handler in the
//!    request's extensions ([`Caller`]);
//! 2. **reads the body** within [`BODY_TIMEOUT`] and the server-wide [`BodyBudget`] of bytes held
//!    by bodies not yet decoded (small messages have a budget of their own): a body that stalls
//!    is answered `DEADLINE_EXCEEDED` when the time is up (the timer is set only for a body that
//!    is not all there with its headers; the usual small call, whose one data frame came with
//!    them, needs none, and its frame is handed on without a copy), one that would take the budget beyond its size `RESOURCE_EXHAUSTED` at once (it may
//!    succeed later); a message whose length prefix exceeds `max_message_bytes` is refused from the
//!    prefix, before its bytes are read;
//! 3. **pre-scans** the message ([`crate::wire::check_request`]): repeated fields beyond their
//!    limits are `INVALID_ARGUMENT`, messages that would decode to more than the bound
//!    `RESOURCE_EXHAUSTED` — before prost allocates.
//!
//! Only then does tonic see the call, with the body already in memory. Other paths (health,
//! reflection, unknown methods) pass untouched.

use crate::auth::TokenStore;
use crate::limits::Limits;
use crate::transport::grpc::to_status;
use grl_proto::keys::Op;
use std::convert::Infallible;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::Status;
use tonic::codegen::http::{Request as HttpRequest, Response as HttpResponse};
use tonic::codegen::{BoxFuture, Bytes, Service};
use tonic::server::NamedService;

/// How long a call's body may take to arrive once its headers have: 30 s carries a 4 MiB body
/// over a 1 Mbit/s link; a stream that sends its headers (or part of its body) and then goes
/// silent is answered `DEADLINE_EXCEEDED` and its buffer freed.
pub const BODY_TIMEOUT: Duration = Duration::from_secs(30);

/// Bytes that bodies being received may hold at once, server-wide, at least: 32 MiB is eight
/// 4 MiB messages at once (the default `max_message_bytes`); the budget is never below twice the
/// configured `max_message_bytes` ([`BodyBudget::for_max_message`]).
pub const BODY_BUDGET_BYTES: usize = 32 << 20;

/// A message of at most this many bytes is *small*: it draws from its own [`SMALL_BUDGET_BYTES`],
/// so that `Act`s, reports and batches of a few hundred items go on while large bodies stall
/// (64 KiB is a batch of ~800 one-point steps).
pub const SMALL_MESSAGE_BYTES: usize = 64 << 10;

/// Bytes that small bodies being received may hold at once, server-wide: 8 MiB is 128 small
/// messages of the largest size, thousands of typical `Act`s.
pub const SMALL_BUDGET_BYTES: usize = 8 << 20;

/// The 5-byte prefix of a gRPC message: a compression flag and a big-endian length.
const PREFIX: usize = 5;

/// The authenticated caller of a call, put into its extensions by [`Guard`] when authentication
/// is on (without it the adapter takes the caller as `""`).
#[derive(Debug, Clone)]
pub struct Caller(pub String);

/// When [`Guard`] received a call's headers, put into its extensions when metrics are on: the
/// adapter measures the call's latency from it ([`crate::metrics`]), so the time its body took
/// is part of it.
#[derive(Debug, Clone, Copy)]
pub struct Arrived(pub std::time::Instant);

/// The server-wide budget of request-body bytes received but not yet decoded: every byte a body
/// holds is taken from it as it arrives and given back when the call ends. What hostile streams
/// can hold is the budget, however many there are. Small messages ([`SMALL_MESSAGE_BYTES`]) draw
/// from a budget of their own, which large bodies cannot exhaust.
#[derive(Debug, Clone)]
pub struct BodyBudget {
    large: Arc<Semaphore>,
    small: Arc<Semaphore>,
    bytes: usize,
}

impl BodyBudget {
    /// A budget of `bytes` for large bodies (and [`SMALL_BUDGET_BYTES`] for small ones).
    #[must_use]
    pub fn new(bytes: usize) -> Self {
        let bytes = bytes.min(Semaphore::MAX_PERMITS);
        BodyBudget {
            large: Arc::new(Semaphore::new(bytes)),
            small: Arc::new(Semaphore::new(SMALL_BUDGET_BYTES)),
            bytes,
        }
    }

    /// [`BODY_BUDGET_BYTES`], or twice `max_message_bytes` when that is more.
    #[must_use]
    pub fn for_max_message(max_message_bytes: usize) -> Self {
        Self::new(BODY_BUDGET_BYTES.max(max_message_bytes.saturating_mul(2)))
    }

    /// Bytes of the large bodies' budget not held by any body now.
    #[must_use]
    pub fn available(&self) -> usize {
        self.large.available_permits()
    }

    /// `n` bytes of a message of `len` bytes (`None`: its prefix has not arrived yet), or
    /// `RESOURCE_EXHAUSTED` when its budget does not have them.
    fn take(&self, path: &str, len: Option<usize>, n: usize) -> Result<OwnedSemaphorePermit, Status> {
        let (pool, which, size) = match len {
            Some(len) if len > SMALL_MESSAGE_BYTES => (&self.large, "large", self.bytes),
            _ => (&self.small, "small", SMALL_BUDGET_BYTES),
        };
        let n = u32::try_from(n).unwrap_or(u32::MAX);
        Arc::clone(pool).try_acquire_many_owned(n).map_err(|_| {
            Status::resource_exhausted(format!(
                "{path}: the server is receiving {} bytes of other {which} requests, its budget for them; try again",
                size - pool.available_permits()
            ))
        })
    }
}

/// Wraps the `grl.v1.GrlService` tonic service (see the module docs).
#[derive(Clone)]
pub struct Guard<S> {
    inner: S,
    tokens: Option<Arc<TokenStore>>,
    limits: Arc<Limits>,
    max_message_bytes: usize,
    budget: BodyBudget,
    body_timeout: Duration,
    /// Where the calls this guard refuses are counted (the others reach the adapter, which
    /// counts them).
    metrics: Option<Arc<crate::metrics::RpcMetrics>>,
}

impl<S> Guard<S> {
    /// Guards `inner`: `tokens` (none: no authentication), the service's `limits` for the
    /// pre-scan, requests of at most `max_message_bytes`, bodies within `budget` and
    /// `body_timeout`.
    pub fn new(
        inner: S,
        tokens: Option<Arc<TokenStore>>,
        limits: Limits,
        max_message_bytes: usize,
        budget: BodyBudget,
        body_timeout: Duration,
    ) -> Self {
        Guard { inner, tokens, limits: Arc::new(limits), max_message_bytes, budget, body_timeout, metrics: None }
    }

    /// The calls this guard refuses counted in `metrics` ([`crate::metrics`]).
    #[must_use]
    pub fn with_metrics(mut self, metrics: Option<Arc<crate::metrics::RpcMetrics>>) -> Self {
        self.metrics = metrics;
        self
    }
}

impl<S: NamedService> NamedService for Guard<S> {
    const NAME: &'static str = S::NAME;
}

/// The `grl.v1` operation of a request path (`/grl.v1.GrlService/Act`), if it is one.
pub(crate) fn op_of(path: &str) -> Option<Op> {
    let method = path.strip_prefix('/')?.strip_prefix(crate::transport::grpc::SERVICE_NAME)?.strip_prefix('/')?;
    macro_rules! ops {
        ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
            match method {
                $(stringify!($op) => Some(Op::$op),)*
                _ => None,
            }
        };
    }
    grl_proto::for_each_rpc!(ops)
}

/// A trailers-only answer of `status`.
fn refuse<RB: Default>(status: Status) -> HttpResponse<RB> {
    status.into_http()
}

/// A body read in full, with the budget it holds.
struct Received {
    bytes: Bytes,
    held: Vec<OwnedSemaphorePermit>,
}

/// Reads a unary call's body: one message of at most `max` bytes, its bytes taken from `budget`
/// as they arrive. A body that ends early is handed on as it is (tonic refuses it).
async fn read_body<B>(mut body: B, path: &str, max: usize, budget: &BodyBudget) -> Result<Received, Status>
where
    B: tonic::codegen::Body<Data = Bytes> + Unpin,
    B::Error: std::fmt::Display,
{
    let mut bytes: Vec<u8> = Vec::new();
    let mut held = Vec::with_capacity(1);
    let mut expected: Option<usize> = None;
    while let Some(frame) = std::future::poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await {
        let frame = frame.map_err(|e| Status::cancelled(format!("{path}: the request body failed: {e}")))?;
        let Ok(data) = frame.into_data() else { continue };
        if data.is_empty() {
            continue;
        }
        // The usual unary call: the whole message in the first data frame, handed on as it is
        // (no copy), once its prefix is checked as below.
        if bytes.is_empty() && expected.is_none() && data.len() >= PREFIX {
            let len = u32::from_be_bytes([data[1], data[2], data[3], data[4]]) as usize;
            if len <= max && data.len() == PREFIX + len {
                held.push(budget.take(path, Some(len), data.len())?);
                return Ok(Received { bytes: data, held });
            }
        }
        if expected.is_none() && bytes.len() + data.len() >= PREFIX {
            let mut prefix = [0u8; PREFIX];
            let have = bytes.len();
            prefix[..have].copy_from_slice(&bytes);
            prefix[have..].copy_from_slice(&data[..PREFIX - have]);
            let len = u32::from_be_bytes([prefix[1], prefix[2], prefix[3], prefix[4]]) as usize;
            if len > max {
                return Err(Status::resource_exhausted(format!(
                    "{path}: request too large: found {len} bytes, the limit is: {max} bytes"
                )));
            }
            expected = Some(PREFIX + len);
            // Reserved, not touched: the pages count once the bytes arrive.
            bytes.reserve_exact(PREFIX + len - bytes.len());
        }
        held.push(budget.take(path, expected.map(|total| total - PREFIX), data.len())?);
        if let Some(total) = expected
            && bytes.len() + data.len() > total
        {
            return Err(Status::invalid_argument(format!("{path}: a unary request carries one message")));
        }
        if bytes.len() + data.len() > PREFIX + max {
            return Err(Status::resource_exhausted(format!("{path}: request too large")));
        }
        bytes.extend_from_slice(&data);
        if expected == Some(bytes.len()) {
            break;
        }
    }
    Ok(Received { bytes: Bytes::from(bytes), held })
}

/// The whole of a body read by [`read_body`], handed to tonic.
struct Whole(Option<Bytes>);

impl http_body::Body for Whole {
    type Data = Bytes;
    type Error = Infallible;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        _cx: &mut Context<'_>,
    ) -> Poll<Option<Result<http_body::Frame<Bytes>, Infallible>>> {
        Poll::Ready(self.0.take().map(|b| Ok(http_body::Frame::data(b))))
    }

    fn is_end_stream(&self) -> bool {
        self.0.is_none()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        http_body::SizeHint::with_exact(self.0.as_ref().map_or(0, |b| b.len() as u64))
    }
}

impl<S, RB> Service<HttpRequest<tonic::body::Body>> for Guard<S>
where
    S: Service<HttpRequest<tonic::body::Body>, Response = HttpResponse<RB>, Error = Infallible>
        + Clone
        + Send
        + 'static,
    S::Future: Send + 'static,
    RB: Default + Send + 'static,
{
    type Response = HttpResponse<RB>;
    type Error = Infallible;
    type Future = BoxFuture<Self::Response, Self::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: HttpRequest<tonic::body::Body>) -> Self::Future {
        let Some(op) = op_of(req.uri().path()) else {
            return Box::pin(self.inner.call(req));
        };
        // The service that was made ready serves this call; its clone waits for the next.
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let (tokens, limits, budget) = (self.tokens.clone(), Arc::clone(&self.limits), self.budget.clone());
        let (max, timeout) = (self.max_message_bytes, self.body_timeout);
        let (metrics, started) = (self.metrics.clone(), std::time::Instant::now());
        Box::pin(async move {
            let uri = req.uri().clone();
            let path = uri.path();
            // A refusal, counted as the adapter counts the calls it answers.
            let refuse = |status: Status| {
                if let Some(m) = &metrics {
                    let code = grl_proto::StatusCode::from_number(status.code() as u32);
                    m.observe(crate::metrics::Transport::Grpc, Some(op), code, started.elapsed());
                }
                refuse(status)
            };
            let caller = match &tokens {
                None => None,
                Some(tokens) => Some({
                    let header = req.headers().get("authorization").map(|v| v.to_str().unwrap_or_default());
                    let who = match tokens.authenticate_bearer(header) {
                        Ok(who) => who,
                        Err(e) => return Ok(refuse(to_status(e))),
                    };
                    if let Err(e) = crate::auth::authorize(&who, op) {
                        return Ok(refuse(to_status(e)));
                    }
                    who.name
                }),
            };
            let (mut parts, body) = req.into_parts();
            // The body of a small call is usually here with its headers: read at once, it needs
            // no timer; one that is not gets `timeout` from now.
            let mut read = std::pin::pin!(read_body(body, path, max, &budget));
            let first = std::future::poll_fn(|cx| Poll::Ready(read.as_mut().poll(cx))).await;
            let read = match first {
                Poll::Ready(done) => Ok(done),
                Poll::Pending => tokio::time::timeout(timeout, read).await,
            };
            let received = match read {
                Ok(Ok(received)) => received,
                Ok(Err(status)) => return Ok(refuse(status)),
                Err(_) => {
                    return Ok(refuse(Status::deadline_exceeded(format!(
                        "{path}: the request body did not arrive within {} s",
                        timeout.as_secs_f64()
                    ))));
                }
            };
            // (A compressed message, flag 1, is tonic's to refuse: the server accepts none.)
            if received.bytes.len() >= PREFIX
                && received.bytes[0] == 0
                && let Err(e) = crate::wire::check_request(op, &received.bytes[PREFIX..], &limits)
            {
                return Ok(refuse(to_status(e.into())));
            }
            // Only what the adapter reads (each insert allocates): without authentication it
            // finds no caller and takes `""`, without metrics it measures nothing.
            if let Some(caller) = caller {
                parts.extensions.insert(Caller(caller));
            }
            if metrics.is_some() {
                parts.extensions.insert(Arrived(started));
            }
            let Received { bytes, held } = received;
            let req = HttpRequest::from_parts(parts, tonic::body::Body::new(Whole(Some(bytes))));
            let response = inner.call(req).await;
            // The budget is given back once the call is done: its bytes were decoded meanwhile.
            drop(held);
            response
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use http_body::Body as _;
    use std::sync::Mutex;

    /// A body of the given frames, then (`stall`) one that never ends.
    struct Frames {
        frames: std::collections::VecDeque<Bytes>,
        stall: bool,
    }

    impl http_body::Body for Frames {
        type Data = Bytes;
        type Error = Infallible;

        fn poll_frame(
            mut self: Pin<&mut Self>,
            _cx: &mut Context<'_>,
        ) -> Poll<Option<Result<http_body::Frame<Bytes>, Infallible>>> {
            match self.frames.pop_front() {
                Some(b) => Poll::Ready(Some(Ok(http_body::Frame::data(b)))),
                None if self.stall => Poll::Pending,
                None => Poll::Ready(None),
            }
        }
    }

    /// The guarded service: keeps the bodies it is handed (read in full) and answers 200.
    #[derive(Clone, Default)]
    struct Keep(Arc<Mutex<Vec<Vec<u8>>>>);

    impl Service<HttpRequest<tonic::body::Body>> for Keep {
        type Response = HttpResponse<tonic::body::Body>;
        type Error = Infallible;
        type Future = BoxFuture<Self::Response, Self::Error>;

        fn poll_ready(&mut self, _cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
            Poll::Ready(Ok(()))
        }

        fn call(&mut self, req: HttpRequest<tonic::body::Body>) -> Self::Future {
            let kept = Arc::clone(&self.0);
            Box::pin(async move {
                let mut body = req.into_body();
                let mut all = Vec::new();
                while let Some(frame) = std::future::poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await {
                    if let Ok(data) = frame.expect("the guard's body does not fail").into_data() {
                        all.extend_from_slice(&data);
                    }
                }
                kept.lock().unwrap().push(all);
                Ok(HttpResponse::new(tonic::body::Body::default()))
            })
        }
    }

    /// An `Echo` request with `payload`, framed as gRPC sends it.
    fn echo_message(payload: &[u8]) -> Vec<u8> {
        let body = prost::Message::encode_to_vec(&grl_proto::v1::EchoRequest { payload: payload.to_vec() });
        let mut framed = vec![0];
        framed.extend_from_slice(&(body.len() as u32).to_be_bytes());
        framed.extend_from_slice(&body);
        framed
    }

    async fn call(guard: &mut Guard<Keep>, frames: Vec<Vec<u8>>, stall: bool) -> HttpResponse<tonic::body::Body> {
        let body = Frames { frames: frames.into_iter().map(Bytes::from).collect(), stall };
        let req = HttpRequest::builder()
            .uri("/grl.v1.GrlService/Echo")
            .body(tonic::body::Body::new(body))
            .expect("a valid request");
        guard.call(req).await.unwrap()
    }

    /// A body that is all there at once (one frame, the usual call), one split over frames, and
    /// one whose rest never comes (answered `DEADLINE_EXCEEDED` when the body timeout is up,
    /// without reaching the service) — the first needs no timer, the others go through it.
    #[tokio::test]
    async fn bodies_are_handed_on_whole_and_a_stalled_one_times_out() {
        let keep = Keep::default();
        let timeout = Duration::from_millis(20);
        let mut guard = Guard::new(keep.clone(), None, Limits::default(), 1 << 20, BodyBudget::new(1 << 20), timeout);
        let message = echo_message(b"whole");
        let ok = call(&mut guard, vec![message.clone()], false).await;
        assert_eq!(ok.status(), 200);
        let split = echo_message(b"split over three frames");
        let parts = vec![split[..3].to_vec(), split[3..9].to_vec(), split[9..].to_vec()];
        assert_eq!(call(&mut guard, parts, false).await.status(), 200);
        assert_eq!(*keep.0.lock().unwrap(), vec![message, split.clone()]);

        let stalled = call(&mut guard, vec![split[..8].to_vec()], true).await;
        let status = Status::from_header_map(stalled.headers()).expect("a trailers-only status");
        assert_eq!(status.code(), tonic::Code::DeadlineExceeded, "{}", status.message());
        assert!(
            status.message().contains("/grl.v1.GrlService/Echo: the request body did not arrive"),
            "{}",
            status.message()
        );
        assert_eq!(keep.0.lock().unwrap().len(), 2, "the stalled call never reached the service");
        assert_eq!(guard.budget.small.available_permits(), SMALL_BUDGET_BYTES, "every body's budget is back");
    }

    #[test]
    fn paths_name_their_operation() {
        assert_eq!(op_of("/grl.v1.GrlService/ActBatch"), Some(Op::ActBatch));
        assert_eq!(op_of("/grl.v1.GrlService/CreateSession"), Some(Op::CreateSession));
        assert_eq!(op_of("/grl.v1.GrlService/Nope"), None);
        assert_eq!(op_of("/grpc.health.v1.Health/Check"), None);
    }

    #[test]
    fn the_budget_is_at_least_twice_the_message_limit_and_small_messages_have_their_own() {
        assert_eq!(BodyBudget::for_max_message(4 << 20).available(), BODY_BUDGET_BYTES);
        assert_eq!(BodyBudget::for_max_message(64 << 20).available(), 128 << 20);
        let budget = BodyBudget::new(1 << 20);
        let large = budget.take("/p", Some(SMALL_MESSAGE_BYTES + 1), 1 << 20).unwrap();
        let err = budget.take("/p", Some(2 << 20), 1).unwrap_err();
        assert_eq!(err.code(), tonic::Code::ResourceExhausted);
        assert!(err.message().contains("1048576 bytes of other large requests"), "{}", err.message());
        let small = budget.take("/p", Some(100), 100).expect("the small budget is untouched");
        drop((large, small));
        assert_eq!(budget.available(), 1 << 20);
    }
}
