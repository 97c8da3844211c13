//! The gRPC transport's accept loop: a stream of accepted TCP connections that backs off when
//! the process runs out of file descriptors (or the kernel out of memory for sockets) instead of
//! spinning.
//!
//! # Why
//!
//! When `accept(2)` fails with `EMFILE` (this process's open-file limit), `ENFILE` (the
//! system's), `ENOBUFS` or `ENOMEM`, the connection stays in the kernel's queue and the listening
//! socket stays readable, so the next `accept` fails at once: a loop that just retries (tonic's
//! `TcpIncoming` under `serve_with_incoming`, which logs the error at `trace` and polls again)
//! burns a core doing nothing while it cannot accept. [`BackoffIncoming`] waits instead — 5 ms
//! after the first failure, doubling up to [`MAX_BACKOFF`] — and logs one warning when such an
//! episode begins and one line when it ends. Connections already accepted are unaffected, and as
//! soon as descriptors are free again (a connection closes) the next try accepts.
//!
//! Errors that concern one connection only (`ECONNABORTED`: the peer gave up while queued,
//! `ECONNRESET`, `EINTR`, …) are skipped at once, as before; any other error backs off the same
//! way, so no error makes the loop spin.

use std::io;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::net::{TcpListener, TcpStream};
use tokio::time::{Instant, Sleep};
use tonic::codegen::tokio_stream::Stream;

/// The first wait after an accept failure.
pub const FIRST_BACKOFF: Duration = Duration::from_millis(5);
/// The longest wait between two tries while accepting keeps failing: a bound on how long a
/// server that has descriptors again takes to notice.
pub const MAX_BACKOFF: Duration = Duration::from_millis(500);

/// Whether `e` is about this process or system (out of descriptors or socket memory) rather than
/// about one connection.
#[must_use]
pub fn is_resource_exhaustion(e: &io::Error) -> bool {
    #[cfg(unix)]
    {
        matches!(e.raw_os_error(), Some(libc::EMFILE | libc::ENFILE | libc::ENOBUFS | libc::ENOMEM))
    }
    #[cfg(not(unix))]
    {
        e.kind() == io::ErrorKind::OutOfMemory
    }
}

/// Whether `e` concerns only the connection being accepted (retry at once).
fn is_connection_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
            | io::ErrorKind::ConnectionRefused
            | io::ErrorKind::Interrupted
            | io::ErrorKind::WouldBlock
    )
}

/// An episode of failing accepts: when it began, how many tries failed.
#[derive(Debug)]
struct Episode {
    since: Instant,
    failures: u64,
}

/// The accepted connections of a listener (`TCP_NODELAY` set), for tonic's
/// `serve_with_incoming`; backs off on errors as the module docs say. Never ends and never
/// yields an error.
#[derive(Debug)]
pub struct BackoffIncoming {
    listener: TcpListener,
    nodelay: bool,
    backoff: Duration,
    sleep: Option<Pin<Box<Sleep>>>,
    episode: Option<Episode>,
    /// Named in the log lines, e.g. `gRPC 127.0.0.1:50051`.
    what: String,
}

impl BackoffIncoming {
    /// The connections of `listener`; `what` names it in the log (e.g. `gRPC 127.0.0.1:50051`).
    #[must_use]
    pub fn new(listener: TcpListener, what: impl Into<String>) -> Self {
        BackoffIncoming {
            listener,
            nodelay: true,
            backoff: FIRST_BACKOFF,
            sleep: None,
            episode: None,
            what: what.into(),
        }
    }

    /// Whether `TCP_NODELAY` is set on accepted connections (default: yes).
    #[must_use]
    pub fn with_nodelay(mut self, nodelay: bool) -> Self {
        self.nodelay = nodelay;
        self
    }

    fn failed(&mut self, e: &io::Error) {
        match &mut self.episode {
            Some(episode) => episode.failures += 1,
            None => {
                let limit =
                    crate::fdlimit::current().map_or_else(|_| "unknown".to_string(), |(soft, _)| soft.to_string());
                if is_resource_exhaustion(e) {
                    tracing::warn!(
                        "{}: cannot accept connections: {e} (open-file limit {limit}); retrying every {} ms at most \
                         until a connection closes",
                        self.what,
                        MAX_BACKOFF.as_millis()
                    );
                } else {
                    tracing::warn!("{}: cannot accept connections: {e}; retrying with a back-off", self.what);
                }
                self.episode = Some(Episode { since: Instant::now(), failures: 1 });
            }
        }
        self.sleep = Some(Box::pin(tokio::time::sleep(self.backoff)));
        self.backoff = (self.backoff * 2).min(MAX_BACKOFF);
    }

    fn accepted(&mut self) {
        self.backoff = FIRST_BACKOFF;
        if let Some(Episode { since, failures }) = self.episode.take() {
            tracing::info!(
                "{}: accepting connections again after {failures} failed tries in {:.1} s",
                self.what,
                since.elapsed().as_secs_f64()
            );
        }
    }
}

impl Stream for BackoffIncoming {
    type Item = io::Result<TcpStream>;

    fn poll_next(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        let this = self.get_mut();
        loop {
            if let Some(sleep) = &mut this.sleep {
                if sleep.as_mut().poll(cx).is_pending() {
                    return Poll::Pending;
                }
                this.sleep = None;
            }
            match this.listener.poll_accept(cx) {
                Poll::Pending => return Poll::Pending,
                Poll::Ready(Ok((stream, _))) => {
                    this.accepted();
                    if this.nodelay
                        && let Err(e) = stream.set_nodelay(true)
                    {
                        tracing::debug!(error = %e, "{}: cannot set TCP_NODELAY", this.what);
                    }
                    return Poll::Ready(Some(Ok(stream)));
                }
                Poll::Ready(Err(e)) if is_connection_error(&e) => {
                    tracing::debug!(error = %e, "{}: a connection failed while being accepted", this.what);
                }
                Poll::Ready(Err(e)) => this.failed(&e),
            }
        }
    }
}
