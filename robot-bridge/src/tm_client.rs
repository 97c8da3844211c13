//! Asynchronous TCP clients of the controller: the Listen node (port 5890: `TMSCT` scripts,
//! `TMSTA` status and queue tags) and the Ethernet Slave (port 5891: `TMSVR` reads).
//!
//! Each client owns one TCP stream and a streaming [`Decoder`]; calls are sequential (`&mut
//! self`) and every read is cancel-safe, so a caller may `select!` a call against Ctrl-C or a lost
//! server and then send [`ListenNodeClient::stop`] on the same connection. Every wait is bounded:
//! connecting by [`ConnectOptions::connect_timeout`], each reply by
//! [`ConnectOptions::reply_timeout`]. Whatever the controller answers that is not success is a
//! typed [`RobotError`]: `CPERR` codes ([`ProtocolError`], `F1` = not in the Listen node),
//! `<id>,ERROR;l;…` (the script's bad lines), Ethernet Slave response codes, malformed packets.
//!
//! Unprompted packets are taken on the way: the `Listen1` greeting, and the `TMSTA 01,<tag>,true`
//! pushes that mark a queue tag done (remembered, so a tag that completed while the client waited
//! for something else is not missed). [`ListenNodeClient::wait_tag`] waits for the push and also
//! polls `TMSTA 01,<tag>` every [`ConnectOptions::tag_poll`], in case a push is lost.
//!
//! [`connect_with_backoff`] retries a connection with exponential backoff and jitter (bounded
//! attempts), for a bridge that waits for the robot to come back.

use crate::codec::{CodecError, DEFAULT_MAX_DATA_BYTES, Decoder, Header, Packet};
use crate::messages::{
    MessageError, ProtocolError, Script, ScriptOutcome, ScriptReply, StatusReply, StatusRequest, SvrRead, SvrReply,
    TagState,
};
use crate::pose::TmPose;
use crate::script;
use std::collections::HashMap;
use std::future::Future;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::time::{Instant, timeout_at};

/// The Listen node's port.
pub const LISTEN_NODE_PORT: u16 = 5890;
/// The Ethernet Slave's port.
pub const ETHERNET_SLAVE_PORT: u16 = 5891;

/// Timeouts and retry policy of a connection.
#[derive(Debug, Clone, PartialEq)]
pub struct ConnectOptions {
    /// Longest wait for the TCP connection.
    pub connect_timeout: Duration,
    /// Longest wait for the reply to one request.
    pub reply_timeout: Duration,
    /// How often [`ListenNodeClient::wait_tag`] polls a tag besides waiting for its push.
    pub tag_poll: Duration,
    /// First wait of [`connect_with_backoff`]; doubled after each failure.
    pub backoff_initial: Duration,
    /// Longest wait between attempts.
    pub backoff_max: Duration,
    /// Attempts before [`connect_with_backoff`] gives up.
    pub max_attempts: u32,
}

impl Default for ConnectOptions {
    fn default() -> Self {
        ConnectOptions {
            connect_timeout: Duration::from_secs(3),
            reply_timeout: Duration::from_secs(2),
            tag_poll: Duration::from_millis(200),
            backoff_initial: Duration::from_millis(200),
            backoff_max: Duration::from_secs(5),
            max_attempts: 10,
        }
    }
}

/// What went wrong talking to the controller.
#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    /// The TCP connection could not be made.
    #[error("cannot connect to the robot at {addr}: {source}")]
    Connect {
        /// The address tried.
        addr: String,
        /// Why.
        source: std::io::Error,
    },
    /// No connection within the connect timeout.
    #[error("no connection to the robot at {addr} within {after:?}")]
    ConnectTimeout {
        /// The address tried.
        addr: String,
        /// The timeout.
        after: Duration,
    },
    /// Reading or writing the stream failed.
    #[error("robot connection: {0}")]
    Io(#[from] std::io::Error),
    /// The controller closed the connection.
    #[error("the robot closed the connection")]
    Closed,
    /// No answer in time.
    #[error("no {what} from the robot within {after:?}")]
    Timeout {
        /// What was awaited.
        what: String,
        /// The timeout.
        after: Duration,
    },
    /// The controller answered `CPERR` (F1: the flow is not in the Listen node).
    #[error("robot protocol error: {0}")]
    Protocol(ProtocolError),
    /// The controller did not run a script: `<id>,ERROR;l;…`.
    #[error("the robot refused script {id}: errors on line(s) {lines:?}")]
    Script {
        /// The script's id.
        id: String,
        /// The lines with errors (1-based).
        lines: Vec<u32>,
    },
    /// An Ethernet Slave response code other than `00`.
    #[error("Ethernet Slave answered {code} {text} for {item}")]
    Svr {
        /// The item read.
        item: String,
        /// The response code (`04` NotExist, …).
        code: String,
        /// Its text.
        text: String,
    },
    /// A queue tag the controller no longer knows while waiting for it (the queue was cleared).
    #[error("queue tag {0} was cleared before it completed")]
    TagCleared(u8),
    /// The bytes from the robot are not a packet.
    #[error("malformed packet from the robot: {0}")]
    Codec(#[from] CodecError),
    /// A packet's DATA is not the message expected.
    #[error("unexpected message from the robot: {0}")]
    Message(#[from] MessageError),
    /// A well-formed answer that does not fit the request (e.g. a value of the wrong length).
    #[error("unexpected answer from the robot: {0}")]
    Unexpected(String),
}

impl RobotError {
    /// Whether the connection is gone (reconnect before the next call).
    #[must_use]
    pub fn is_connection_lost(&self) -> bool {
        matches!(self, RobotError::Io(_) | RobotError::Closed | RobotError::Timeout { .. })
    }
}

/// One framed TCP stream.
#[derive(Debug)]
struct Link {
    stream: TcpStream,
    decoder: Decoder,
    reply_timeout: Duration,
}

impl Link {
    async fn connect(addr: &str, options: &ConnectOptions) -> Result<Link, RobotError> {
        let stream = match tokio::time::timeout(options.connect_timeout, TcpStream::connect(addr)).await {
            Err(_) => return Err(RobotError::ConnectTimeout { addr: addr.into(), after: options.connect_timeout }),
            Ok(Err(source)) => return Err(RobotError::Connect { addr: addr.into(), source }),
            Ok(Ok(s)) => s,
        };
        stream.set_nodelay(true)?;
        Ok(Link { stream, decoder: Decoder::new(DEFAULT_MAX_DATA_BYTES), reply_timeout: options.reply_timeout })
    }

    /// One request per write, as the controller expects.
    async fn send(&mut self, p: &Packet) -> Result<(), RobotError> {
        self.stream.write_all(&p.encode()).await?;
        Ok(())
    }

    /// The next packet before `deadline` (cancel-safe: a cancelled read loses no bytes).
    async fn next(&mut self, deadline: Instant, what: &str) -> Result<Packet, RobotError> {
        let mut buf = [0u8; 4096];
        loop {
            if let Some(p) = self.decoder.next_packet() {
                return Ok(p?);
            }
            let n = match timeout_at(deadline, self.stream.read(&mut buf)).await {
                Err(_) => return Err(RobotError::Timeout { what: what.into(), after: self.reply_timeout }),
                Ok(r) => r?,
            };
            if n == 0 {
                return Err(RobotError::Closed);
            }
            self.decoder.push(&buf[..n]);
        }
    }
}

/// A prefix of script ids unique to one connection: the controller answers a request repeated
/// with the same id and script from memory without running it (a resend), so ids must not repeat
/// across connections or bridge restarts — a `StopAndClearBuffer()` after a reconnection would
/// otherwise be "answered" without stopping anything.
fn connection_prefix() -> String {
    use std::sync::atomic::{AtomicU64, Ordering};
    static CONNECTIONS: AtomicU64 = AtomicU64::new(0);
    let n = CONNECTIONS.fetch_add(1, Ordering::Relaxed);
    let nanos =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as u64).unwrap_or(0);
    let salt = (nanos ^ (u64::from(std::process::id()) << 40)).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 24;
    format!("grl{salt:x}n{n}s")
}

/// A client of the Listen node (port 5890).
#[derive(Debug)]
pub struct ListenNodeClient {
    link: Link,
    id_prefix: String,
    next_id: u64,
    tags: HashMap<u8, TagState>,
    tag_poll: Duration,
    greeted: Option<String>,
}

impl ListenNodeClient {
    /// Connects to `addr` (`host:5890`).
    ///
    /// # Errors
    /// [`RobotError::Connect`] / [`RobotError::ConnectTimeout`].
    pub async fn connect(addr: &str, options: &ConnectOptions) -> Result<ListenNodeClient, RobotError> {
        let link = Link::connect(addr, options).await?;
        Ok(ListenNodeClient {
            link,
            id_prefix: connection_prefix(),
            next_id: 1,
            tags: HashMap::new(),
            tag_poll: options.tag_poll,
            greeted: None,
        })
    }

    /// The node name of the last `Listen1`-style greeting seen, if any.
    #[must_use]
    pub fn greeting(&self) -> Option<&str> {
        self.greeted.as_deref()
    }

    /// Takes an unprompted packet (greeting, tag push); `false` if it is not one.
    fn take_unprompted(&mut self, p: &Packet) -> bool {
        if p.header == Header::Tmsct
            && let Some(name) = p.data.strip_prefix("0,")
        {
            self.greeted = Some(name.to_string());
            return true;
        }
        if p.header == Header::Tmsta
            && let Ok(StatusReply::QueueTag { tag, state }) = StatusReply::from_packet(p)
            && state == TagState::Done
            && let Ok(t) = u8::try_from(tag)
        {
            self.tags.insert(t, TagState::Done);
        }
        false
    }

    /// Runs a script and waits for its reply: `Ok(warning lines)` when the controller ran (for
    /// motion: queued) it.
    ///
    /// # Errors
    /// [`RobotError::Script`] for `ERROR;…`, [`RobotError::Protocol`] for `CPERR` (F1 outside
    /// the Listen node), a timeout or a lost connection.
    pub async fn run_script(&mut self, text: &str) -> Result<Vec<u32>, RobotError> {
        let id = format!("{}{}", self.id_prefix, self.next_id);
        self.next_id += 1;
        let script = Script::new(id.clone(), text)?;
        self.link.send(&script.to_packet()).await?;
        let deadline = Instant::now() + self.link.reply_timeout;
        loop {
            let p = self.link.next(deadline, &format!("reply to script {id}")).await?;
            if self.take_unprompted(&p) {
                continue;
            }
            match p.header {
                Header::Cperr => return Err(RobotError::Protocol(ProtocolError::from_packet(&p)?)),
                Header::Tmsct => {
                    let reply = ScriptReply::from_packet(&p)?;
                    if reply.id != id {
                        tracing::debug!(got = %reply.id, want = %id, "reply to another script ignored");
                        continue;
                    }
                    return match reply.outcome {
                        ScriptOutcome::Ok { warnings } => Ok(warnings),
                        ScriptOutcome::Error { lines } => Err(RobotError::Script { id, lines }),
                    };
                }
                _ => {}
            }
        }
    }

    /// Sends `StopAndClearBuffer()`: the motion stops and the queue is emptied.
    ///
    /// # Errors
    /// As [`ListenNodeClient::run_script`].
    pub async fn stop(&mut self) -> Result<(), RobotError> {
        self.run_script(script::STOP).await.map(|_| ())
    }

    /// Sends `ScriptExit()`: the flow leaves the Listen node.
    ///
    /// # Errors
    /// As [`ListenNodeClient::run_script`].
    pub async fn exit(&mut self) -> Result<(), RobotError> {
        self.run_script(script::EXIT).await.map(|_| ())
    }

    /// Asks `TMSTA 00`: whether the flow is in the Listen node, and the node's message.
    ///
    /// # Errors
    /// A timeout, a lost connection or an unexpected answer.
    pub async fn listen_node_status(&mut self) -> Result<(bool, String), RobotError> {
        self.link.send(&StatusRequest::ListenNode.to_packet()).await?;
        let deadline = Instant::now() + self.link.reply_timeout;
        loop {
            let p = self.link.next(deadline, "TMSTA 00 reply").await?;
            if self.take_unprompted(&p) {
                continue;
            }
            match p.header {
                Header::Cperr => return Err(RobotError::Protocol(ProtocolError::from_packet(&p)?)),
                Header::Tmsta => {
                    if let StatusReply::ListenNode { active, message } = StatusReply::from_packet(&p)? {
                        return Ok((active, message));
                    }
                }
                _ => {}
            }
        }
    }

    /// Asks `TMSTA 01,<tag>`.
    async fn query_tag(&mut self, tag: u8, deadline: Instant) -> Result<TagState, RobotError> {
        self.link.send(&StatusRequest::QueueTag(u32::from(tag)).to_packet()).await?;
        loop {
            let p = self.link.next(deadline, &format!("TMSTA 01 reply for tag {tag}")).await?;
            if p.header == Header::Cperr {
                return Err(RobotError::Protocol(ProtocolError::from_packet(&p)?));
            }
            if p.header == Header::Tmsta
                && let Ok(StatusReply::QueueTag { tag: t, state }) = StatusReply::from_packet(&p)
                && u32::from(tag) == t
            {
                self.tags.insert(tag, state);
                return Ok(state);
            }
            self.take_unprompted(&p);
        }
    }

    /// Forgets what is known of `tag` (before it is queued again).
    pub fn forget_tag(&mut self, tag: u8) {
        self.tags.remove(&tag);
    }

    /// Waits until queue tag `tag` is done (pushed or polled), at most `limit`.
    ///
    /// # Errors
    /// [`RobotError::TagCleared`] when the controller reports the tag unknown (the queue was
    /// cleared), a timeout, or a lost connection.
    pub async fn wait_tag(&mut self, tag: u8, limit: Duration) -> Result<(), RobotError> {
        let end = Instant::now() + limit;
        loop {
            if self.tags.get(&tag) == Some(&TagState::Done) {
                return Ok(());
            }
            let now = Instant::now();
            if now >= end {
                return Err(RobotError::Timeout { what: format!("queue tag {tag}"), after: limit });
            }
            let poll_at = (now + self.tag_poll).min(end);
            match self.link.next(poll_at, "tag push").await {
                Ok(p) => {
                    if p.header == Header::Cperr {
                        return Err(RobotError::Protocol(ProtocolError::from_packet(&p)?));
                    }
                    self.take_unprompted(&p);
                }
                Err(RobotError::Timeout { .. }) => {
                    match self.query_tag(tag, Instant::now() + self.link.reply_timeout).await? {
                        TagState::Done => return Ok(()),
                        TagState::Unknown => return Err(RobotError::TagCleared(tag)),
                        TagState::Pending => {}
                    }
                }
                Err(e) => return Err(e),
            }
        }
    }
}

/// A client of the Ethernet Slave (port 5891), reading items in string mode.
#[derive(Debug)]
pub struct EthernetSlaveClient {
    link: Link,
    next_id: u64,
}

impl EthernetSlaveClient {
    /// Connects to `addr` (`host:5891`).
    ///
    /// # Errors
    /// [`RobotError::Connect`] / [`RobotError::ConnectTimeout`].
    pub async fn connect(addr: &str, options: &ConnectOptions) -> Result<EthernetSlaveClient, RobotError> {
        Ok(EthernetSlaveClient { link: Link::connect(addr, options).await?, next_id: 1 })
    }

    /// Reads one item (`TMSVR <id>,12,<item>`) as numbers.
    ///
    /// # Errors
    /// [`RobotError::Svr`] for a response code (e.g. `04 NotExist`: the item is not ticked in
    /// the Ethernet Slave's data table), a timeout, a lost connection, a malformed answer.
    pub async fn read(&mut self, item: &str) -> Result<Vec<f64>, RobotError> {
        let id = format!("svr{}", self.next_id);
        self.next_id += 1;
        let read = SvrRead { id: id.clone(), item: item.to_string() };
        crate::messages::check_id(&id)?;
        self.link.send(&read.to_packet()).await?;
        let deadline = Instant::now() + self.link.reply_timeout;
        loop {
            let p = self.link.next(deadline, &format!("TMSVR reply for {item}")).await?;
            match p.header {
                Header::Cperr => return Err(RobotError::Protocol(ProtocolError::from_packet(&p)?)),
                Header::Tmsvr => match SvrReply::from_packet(&p)? {
                    SvrReply::Value { id: got, item: name, values } if got == id && name == item => return Ok(values),
                    SvrReply::Response { id: got, code, text } if got == id => {
                        return Err(RobotError::Svr { item: item.into(), code, text });
                    }
                    _ => {}
                },
                _ => {}
            }
        }
    }

    /// The tool pose in the robot base, `Coord_Robot_Tool`.
    ///
    /// # Errors
    /// As [`EthernetSlaveClient::read`]; [`RobotError::Unexpected`] unless six values come back.
    pub async fn tool_pose(&mut self) -> Result<TmPose, RobotError> {
        let v = self.read("Coord_Robot_Tool").await?;
        let v: [f64; 6] = v.try_into().map_err(|v: Vec<f64>| {
            RobotError::Unexpected(format!("Coord_Robot_Tool has {} values, expected 6", v.len()))
        })?;
        Ok(TmPose::from_values(v))
    }

    /// The joint angles in degrees, `Joint_Angle`.
    ///
    /// # Errors
    /// As [`EthernetSlaveClient::tool_pose`].
    pub async fn joint_angles_deg(&mut self) -> Result<[f64; 6], RobotError> {
        let v = self.read("Joint_Angle").await?;
        v.try_into()
            .map_err(|v: Vec<f64>| RobotError::Unexpected(format!("Joint_Angle has {} values, expected 6", v.len())))
    }
}

/// The wait before attempt `attempt` (0-based): `initial · 2^attempt`, at most `max`, scaled by
/// a jitter factor in [0.5, 1) drawn from `jitter` (a number in [0, 1)) so that many workers
/// do not retry in step.
#[must_use]
pub fn backoff_delay(options: &ConnectOptions, attempt: u32, jitter: f64) -> Duration {
    let base = options.backoff_initial.saturating_mul(1u32 << attempt.min(16)).min(options.backoff_max);
    base.mul_f64(0.5 + 0.5 * jitter.clamp(0.0, 1.0))
}

/// Calls `connect` until it succeeds, waiting [`backoff_delay`] between attempts, at most
/// [`ConnectOptions::max_attempts`] times; each failure is logged.
///
/// # Errors
/// The last attempt's error.
pub async fn connect_with_backoff<T, F, Fut>(
    what: &str,
    options: &ConnectOptions,
    mut connect: F,
) -> Result<T, RobotError>
where
    F: FnMut() -> Fut,
    Fut: Future<Output = Result<T, RobotError>>,
{
    let mut attempt = 0;
    loop {
        match connect().await {
            Ok(t) => return Ok(t),
            Err(e) if attempt + 1 >= options.max_attempts.max(1) => return Err(e),
            Err(e) => {
                // A cheap, dependency-free jitter: the sub-second clock.
                let nanos = std::time::SystemTime::now()
                    .duration_since(std::time::UNIX_EPOCH)
                    .map(|d| d.subsec_nanos())
                    .unwrap_or(0);
                let delay = backoff_delay(options, attempt, f64::from(nanos % 1000) / 1000.0);
                tracing::warn!(%e, attempt = attempt + 1, ?delay, "{what}: retrying");
                tokio::time::sleep(delay).await;
                attempt += 1;
            }
        }
    }
}
