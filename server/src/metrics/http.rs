//! The `/metrics` endpoint's HTTP/1.1 responder: enough of HTTP for a scraper, written over
//! tokio so that the server links no HTTP/1 server besides tonic's HTTP/2.
//!
//! Each connection gets one answer and is closed (`Connection: close`; Prometheus opens a new
//! connection per scrape then). Everything a client controls is bounded:
//!
//! - the request head (request line and headers) is at most [`MAX_REQUEST_BYTES`]; a longer one
//!   is answered `431` and a request with a body (`Content-Length` > 0 or chunked) `413`, without
//!   reading further;
//! - the head must arrive within [`READ_TIMEOUT`] (else `408`), and the answer must be taken
//!   within [`WRITE_TIMEOUT`] (else the connection is dropped);
//! - at most [`MAX_CONNECTIONS`] connections are served at once; one more is closed at once;
//! - the accept loop backs off when the process is out of file descriptors
//!   ([`crate::transport::accept::BackoffIncoming`]).
//!
//! `GET` or `HEAD /metrics` (any query string) is `200` with the exposition; another path is
//! `404`, another method `405`, a malformed request `400` (checked in that order after the head
//! parses). The exposition is encoded on tokio's
//! blocking pool (it locks each session briefly), never on the async thread.

use prometheus_client::registry::Registry;
use std::future::Future;
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Semaphore;
use tonic::codegen::tokio_stream::StreamExt;

/// The longest request head read.
pub const MAX_REQUEST_BYTES: usize = 8 * 1024;
/// How long a client has to send its request head.
pub const READ_TIMEOUT: Duration = Duration::from_secs(5);
/// How long a client has to take the answer.
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(10);
/// After answering, how long and how much of what the client still sends is read before the
/// connection is closed.
const DRAIN_TIMEOUT: Duration = Duration::from_secs(1);
const DRAIN_BYTES: usize = 64 * 1024;
/// Connections served at once.
pub const MAX_CONNECTIONS: usize = 16;

/// Why the metrics endpoint could not start.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    /// The address could not be bound (in use, not local, no permission).
    #[error("cannot listen for metrics on {addr}: {source}")]
    Bind {
        /// The address asked for.
        addr: SocketAddr,
        /// The operating system's reason.
        source: std::io::Error,
    },
}

/// Why a request was not answered `200`: each is one status line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RequestError {
    /// The request line or a header is not HTTP/1.x.
    #[error("malformed request: {0}")]
    Malformed(&'static str),
    /// The head is longer than [`MAX_REQUEST_BYTES`].
    #[error("request head over {MAX_REQUEST_BYTES} bytes")]
    TooLarge,
    /// The request has a body (a scrape has none).
    #[error("request with a body")]
    Body,
    /// The head did not arrive within [`READ_TIMEOUT`].
    #[error("request head not received within {READ_TIMEOUT:?}")]
    Timeout,
    /// A method other than `GET` or `HEAD`.
    #[error("method not allowed")]
    Method,
    /// A path other than `/metrics`.
    #[error("not found")]
    NotFound,
}

impl RequestError {
    /// The status line's code and reason.
    #[must_use]
    pub fn status(self) -> (u16, &'static str) {
        match self {
            RequestError::Malformed(_) => (400, "Bad Request"),
            RequestError::TooLarge => (431, "Request Header Fields Too Large"),
            RequestError::Body => (413, "Content Too Large"),
            RequestError::Timeout => (408, "Request Timeout"),
            RequestError::Method => (405, "Method Not Allowed"),
            RequestError::NotFound => (404, "Not Found"),
        }
    }
}

/// A request the endpoint answers with the exposition.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scrape {
    /// `GET /metrics`: headers and body.
    Get,
    /// `HEAD /metrics`: headers only.
    Head,
}

/// Where the end of the head (`\r\n\r\n`, or a bare `\n\n`) is in `buf`, just past it.
fn head_end(buf: &[u8]) -> Option<usize> {
    let crlf = buf.windows(4).position(|w| w == b"\r\n\r\n").map(|i| i + 4);
    let lf = buf.windows(2).position(|w| w == b"\n\n").map(|i| i + 2);
    match (crlf, lf) {
        (Some(a), Some(b)) => Some(a.min(b)),
        (a, b) => a.or(b),
    }
}

/// Parses a complete request head (what [`read_head`] returns).
///
/// # Errors
///
/// The [`RequestError`] to answer with.
pub fn parse(head: &[u8]) -> Result<Scrape, RequestError> {
    let text = std::str::from_utf8(head).map_err(|_| RequestError::Malformed("not UTF-8"))?;
    let mut lines = text.split('\n').map(|l| l.strip_suffix('\r').unwrap_or(l));
    let request_line = lines.next().unwrap_or_default();
    let mut parts = request_line.split(' ');
    let (Some(method), Some(target), Some(version), None) = (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err(RequestError::Malformed("the request line is not METHOD TARGET VERSION"));
    };
    if !matches!(version, "HTTP/1.0" | "HTTP/1.1") {
        return Err(RequestError::Malformed("not HTTP/1.0 or HTTP/1.1"));
    }
    if method.is_empty() || !method.bytes().all(|b| b.is_ascii_uppercase()) {
        return Err(RequestError::Malformed("bad method"));
    }
    let mut body = false;
    for header in lines.take_while(|l| !l.is_empty()) {
        let Some((name, value)) = header.split_once(':') else {
            return Err(RequestError::Malformed("a header without a colon"));
        };
        body |= (name.eq_ignore_ascii_case("content-length") && value.trim() != "0")
            || name.eq_ignore_ascii_case("transfer-encoding");
    }
    let path = target.split_once('?').map_or(target, |(path, _)| path);
    if path != "/metrics" {
        return Err(RequestError::NotFound);
    }
    let scrape = match method {
        "GET" => Scrape::Get,
        "HEAD" => Scrape::Head,
        _ => return Err(RequestError::Method),
    };
    if body {
        return Err(RequestError::Body);
    }
    Ok(scrape)
}

/// Reads a request head of at most [`MAX_REQUEST_BYTES`] (bytes after it, if any, are ignored).
///
/// # Errors
///
/// [`RequestError::TooLarge`] past the limit, [`RequestError::Malformed`] when the peer closes
/// before the head ends (or the read fails).
pub async fn read_head(stream: &mut (impl AsyncReadExt + Unpin)) -> Result<Vec<u8>, RequestError> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        let n = stream.read(&mut chunk).await.map_err(|_| RequestError::Malformed("read failed"))?;
        if n == 0 {
            return Err(RequestError::Malformed("the connection closed before the request head ended"));
        }
        // Look for the end from a little before the new bytes (it may straddle two reads).
        let from = buf.len().saturating_sub(3);
        buf.extend_from_slice(&chunk[..n]);
        if let Some(end) = head_end(&buf[from..]) {
            buf.truncate(from + end);
            return Ok(buf);
        }
        if buf.len() >= MAX_REQUEST_BYTES {
            return Err(RequestError::TooLarge);
        }
    }
}

/// The bytes of a response: status line, headers (`Content-Length`, `Connection: close`) and,
/// unless `head_only`, the body.
fn response(code: u16, reason: &str, content_type: &str, body: &[u8], extra: &str, head_only: bool) -> Vec<u8> {
    let mut out = format!(
        "HTTP/1.1 {code} {reason}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n{extra}\r\n",
        body.len()
    )
    .into_bytes();
    if !head_only {
        out.extend_from_slice(body);
    }
    out
}

/// Answers one connection (see the module docs).
async fn answer(mut stream: TcpStream, registry: Arc<Registry>) {
    let request = match tokio::time::timeout(READ_TIMEOUT, read_head(&mut stream)).await {
        Ok(Ok(head)) => parse(&head),
        Ok(Err(e)) => Err(e),
        Err(_) => Err(RequestError::Timeout),
    };
    let bytes = match request {
        Ok(scrape) => match tokio::task::spawn_blocking(move || super::render(&registry)).await {
            Ok(Ok(text)) => response(200, "OK", super::CONTENT_TYPE, text.as_bytes(), "", scrape == Scrape::Head),
            Ok(Err(e)) => {
                tracing::warn!("metrics: cannot encode: {e}");
                response(500, "Internal Server Error", "text/plain; charset=utf-8", b"cannot encode\n", "", false)
            }
            Err(e) => {
                tracing::warn!("metrics: the encoding task failed: {e}");
                response(500, "Internal Server Error", "text/plain; charset=utf-8", b"encoding failed\n", "", false)
            }
        },
        Err(e) => {
            tracing::debug!("metrics: {e}");
            let (code, reason) = e.status();
            let extra = if e == RequestError::Method { "Allow: GET, HEAD\r\n" } else { "" };
            let body = format!("{e}\n");
            response(code, reason, "text/plain; charset=utf-8", body.as_bytes(), extra, false)
        }
    };
    let write = async {
        stream.write_all(&bytes).await?;
        stream.shutdown().await
    };
    match tokio::time::timeout(WRITE_TIMEOUT, write).await {
        Ok(Ok(())) => {}
        Ok(Err(e)) => return tracing::debug!("metrics: cannot send the answer: {e}"),
        Err(_) => return tracing::debug!("metrics: the client did not take the answer within {WRITE_TIMEOUT:?}"),
    }
    // Closing with unread bytes (a refused head's rest) would reset the connection and could
    // destroy the answer before the client reads it: take what it still sends, boundedly, until
    // it closes.
    let drain = async {
        let (mut sink, mut total) = ([0u8; 4096], 0);
        while total < DRAIN_BYTES {
            match stream.read(&mut sink).await {
                Ok(0) | Err(_) => break,
                Ok(n) => total += n,
            }
        }
    };
    let _ = tokio::time::timeout(DRAIN_TIMEOUT, drain).await;
}

/// Binds the endpoint's listener (before the rest of the server starts, so a port in use fails
/// the start early).
///
/// # Errors
///
/// [`MetricsError::Bind`].
pub async fn bind(addr: SocketAddr) -> Result<TcpListener, MetricsError> {
    TcpListener::bind(addr).await.map_err(|source| MetricsError::Bind { addr, source })
}

/// Serves `registry` at `/metrics` on `listener` until `shutdown` completes (connections being
/// answered then finish on their own, within the time limits).
pub async fn serve(listener: TcpListener, registry: Arc<Registry>, shutdown: impl Future<Output = ()>) {
    let local = listener.local_addr().map_or_else(|_| "?".to_string(), |a| a.to_string());
    tracing::info!(addr = %local, "metrics: serving /metrics");
    let mut incoming = crate::transport::accept::BackoffIncoming::new(listener, format!("metrics {local}"));
    let permits = Arc::new(Semaphore::new(MAX_CONNECTIONS));
    tokio::pin!(shutdown);
    loop {
        let stream = tokio::select! {
            () = &mut shutdown => break,
            next = incoming.next() => match next {
                Some(Ok(stream)) => stream,
                Some(Err(e)) => {
                    tracing::debug!("metrics: accept: {e}");
                    continue;
                }
                None => break,
            },
        };
        let Ok(permit) = Arc::clone(&permits).try_acquire_owned() else {
            tracing::debug!("metrics: {MAX_CONNECTIONS} connections open; closing a new one");
            drop(stream);
            continue;
        };
        let registry = Arc::clone(&registry);
        tokio::spawn(async move {
            answer(stream, registry).await;
            drop(permit);
        });
    }
    tracing::info!(addr = %local, "metrics: stopped");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scrapes_and_refusals() {
        assert_eq!(parse(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n"), Ok(Scrape::Get));
        assert_eq!(parse(b"HEAD /metrics?x=1 HTTP/1.0\r\n\r\n"), Ok(Scrape::Head));
        assert_eq!(parse(b"GET /metrics HTTP/1.1\n\n"), Ok(Scrape::Get));
        assert_eq!(parse(b"GET / HTTP/1.1\r\n\r\n"), Err(RequestError::NotFound));
        assert_eq!(parse(b"GET /metrics/x HTTP/1.1\r\n\r\n"), Err(RequestError::NotFound));
        assert_eq!(parse(b"POST /metrics HTTP/1.1\r\n\r\n"), Err(RequestError::Method));
        assert_eq!(parse(b"POST / HTTP/1.1\r\nContent-Length: 5\r\n\r\n"), Err(RequestError::NotFound));
        assert_eq!(parse(b"POST /metrics HTTP/1.1\r\nContent-Length: 5\r\n\r\n"), Err(RequestError::Method));
        assert_eq!(parse(b"GET /metrics HTTP/1.1\r\nContent-Length: 5\r\n\r\n"), Err(RequestError::Body));
        assert_eq!(parse(b"GET /metrics HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n"), Err(RequestError::Body));
        assert_eq!(parse(b"GET /metrics HTTP/1.1\r\nContent-Length: 0\r\n\r\n"), Ok(Scrape::Get));
        for bad in [
            &b"GET /metrics\r\n\r\n"[..],
            b"GET /metrics HTTP/2\r\n\r\n",
            b"GET  /metrics HTTP/1.1\r\n\r\n",
            b"get /metrics HTTP/1.1\r\n\r\n",
            b"GET /metrics HTTP/1.1\r\nno colon\r\n\r\n",
            b"\xff\xfe\r\n\r\n",
        ] {
            assert!(matches!(parse(bad), Err(RequestError::Malformed(_))), "{bad:?}");
        }
    }

    #[tokio::test]
    async fn the_head_is_read_across_reads_and_bounded() {
        let (mut client, mut server) = tokio::io::duplex(64 * 1024);
        client.write_all(b"GET /metrics HTTP/1.1\r\nHost: x\r").await.unwrap();
        client.write_all(b"\n\r\nignored body").await.unwrap();
        let head = read_head(&mut server).await.unwrap();
        assert_eq!(head, b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n");

        let (mut client, mut server) = tokio::io::duplex(64 * 1024);
        client.write_all(&[b'a'; MAX_REQUEST_BYTES + 10]).await.unwrap();
        assert_eq!(read_head(&mut server).await, Err(RequestError::TooLarge));

        let (mut client, mut server) = tokio::io::duplex(1024);
        client.write_all(b"GET /metrics HTTP/1.1\r\n").await.unwrap();
        drop(client);
        assert!(matches!(read_head(&mut server).await, Err(RequestError::Malformed(_))));
    }
}
