//! The Zenoh transport: [`ZenohClient`] sends each call as a zenoh query carrying the encoded
//! request, on the key of [`grl_proto::keys`].
//!
//! A success is a reply carrying the encoded response; a server error is an error reply whose
//! payload is an encoded [`grl_proto::v1::Error`], returned as [`ClientError::Status`] with the
//! server's code and message. No answer within the timeout (default [`DEFAULT_TIMEOUT`]) is a
//! [`ClientError::Transport`].
//!
//! Several servers may share a router; each call picks or merges the replies of the servers it
//! reaches (this is the routing rule, see also `grl_server::transport::zenoh`):
//!
//! - `get_session`, `close_session`, `act`, `report_return` (target `BestMatching`: zenoh routes
//!   the query to the session's owner alone, through the complete queryable the owner declares
//!   for it; with no owner, to every server): the first reply that is not `NOT_FOUND` — the
//!   server holding the session — returned as soon as it arrives; else `NOT_FOUND`. When only
//!   the server it was routed to says it no longer holds the session (`Error.session_moved`: a
//!   fenced owner whose queryable is still declared, a session closed through another
//!   transport), the only replies did not verify (a rogue queryable was routed to), or no holder
//!   answered a session this client has seen held (a declaration in flight), the query is sent
//!   once more with target `All`, to every server. A server that does not hold the session marks its `NOT_FOUND` as such
//!   (`Error.session_unknown`). When every reply says so for a session this client has seen a
//!   server hold (it created it, or a holder answered), the holder did not answer: the call
//!   fails with [`ClientError::Transport`] (its outcome is unknown — the holder may be down,
//!   partitioned or failing over, and may have acted), which `crate::retry::Retrying` retries;
//!   for a session never seen held it is `NOT_FOUND` as before.
//! - `echo` (`BestMatching`): the first reply.
//! - `create_session` (`BestMatching`): the first success; sessions that other servers created
//!   for the same call are closed before returning.
//! - `list_sessions` (`All`): the sessions of every server.
//! - `act_batch` (`All`): per item, the first result that is not `NOT_FOUND`; as for a
//!   per-session call, when every server that answered says it does not hold an item's session
//!   and this client has seen that session held, the whole call is a [`ClientError::Transport`]
//!   (the holder did not answer; it may have acted on the batch).
//! - `checkpoint` (`All`): any server's error, else the total `sessions` and the paths joined
//!   with `"; "`.
//!
//! Calls that merge wait until every reached server has answered; with one server that is its
//! single reply, so nothing waits longer than over gRPC. No consolidation is applied, and
//! session ids must be one key segment without wildcards (`/ * $ ? #` are refused locally with
//! `INVALID_ARGUMENT`).
//!
//! # Security
//!
//! [`ZenohClient::connect_with`] takes a [`ClientSecurity`]: `tls/` endpoints with its CA (and
//! client certificate), and its token (feature `tls`). With a token every query carries a
//! `grl-auth1` attachment ([`grl_proto::auth`]: the token's id, a fresh nonce and a MAC; the token
//! itself never travels), and **only replies whose MAC verifies with the token and that nonce are
//! accepted**: a queryable that does not know the token (a rogue one on the same key) is ignored,
//! with a debug log. If no reply verifies and one of the ignored replies was `UNAUTHENTICATED`
//! (the server could not authenticate this client, so it could not sign), that is the error.

use crate::security::ClientSecurity;
use crate::{ClientError, ClientResult, GrlClient, StatusCode};
use grl_proto::keys::{self, Op};
use grl_proto::prost::Message;
// Every request and response type: the RPC list's expansion below names them unqualified.
use grl_proto::v1::*;
use grl_proto::v1::{act_result, return_result};
use grl_proto::zenoh_config::{Node, TlsFiles};
use std::sync::Arc;
use std::time::Duration;
use zenoh::bytes::Encoding;
use zenoh::query::{ConsolidationMode, QueryTarget, Reply};

/// How long a call waits for its reply unless [`ZenohClient::with_timeout`] says otherwise.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(10);

/// A client of the G-RL server over Zenoh. Cloning is cheap; clones share one zenoh session.
#[derive(Debug, Clone)]
pub struct ZenohClient {
    session: zenoh::Session,
    timeout: Duration,
    token: Option<Arc<str>>,
    /// Sessions some server was seen holding (bounded; shared by clones).
    known: Arc<std::sync::Mutex<KnownSessions>>,
}

/// The ids of sessions a server was seen holding, at most [`KnownSessions::CAPACITY`] (the
/// oldest are forgotten first).
#[derive(Debug, Default)]
struct KnownSessions {
    ids: std::collections::HashSet<String>,
    order: std::collections::VecDeque<String>,
}

impl KnownSessions {
    const CAPACITY: usize = 4096;

    fn insert(&mut self, id: &str) {
        if id.is_empty() || self.ids.contains(id) {
            return;
        }
        if self.order.len() == Self::CAPACITY
            && let Some(old) = self.order.pop_front()
        {
            self.ids.remove(&old);
        }
        self.ids.insert(id.to_string());
        self.order.push_back(id.to_string());
    }

    fn remove(&mut self, id: &str) {
        if self.ids.remove(id) {
            self.order.retain(|k| k != id);
        }
    }
}

impl ZenohClient {
    /// Opens a zenoh session in client mode connected to one of `endpoints` (a server in peer or
    /// router mode, or a zenoh router), e.g. `["tcp/127.0.0.1:7447"]`, with multicast scouting
    /// off. Fails with [`ClientError::Transport`] if an endpoint is malformed ([`client_config`])
    /// or none can be reached. Needs a multi-threaded tokio runtime.
    pub async fn connect(endpoints: &[String]) -> ClientResult<Self> {
        Self::connect_with(endpoints, &ClientSecurity::default()).await
    }

    /// As [`ZenohClient::connect`] with `security`: `tls/` endpoints (the CA, and a client
    /// certificate for servers that require one) and the token (see the module docs). A TLS
    /// failure is a [`ClientError::Transport`] (zenoh cannot open the session).
    pub async fn connect_with(endpoints: &[String], security: &ClientSecurity) -> ClientResult<Self> {
        let config = client_config_with(endpoints, security)?;
        let session = zenoh::open(config)
            .await
            .map_err(|e| ClientError::Transport(format!("cannot connect to zenoh at {endpoints:?}: {e}")))?;
        tracing::debug!(?endpoints, zid = %session.zid(), "zenoh client connected");
        let client = Self::from_session(session);
        match &security.token {
            Some(token) => client.with_token(token),
            None => Ok(client),
        }
    }

    /// A client over an existing session (any mode; it must reach the servers).
    #[must_use]
    pub fn from_session(session: zenoh::Session) -> Self {
        ZenohClient { session, timeout: DEFAULT_TIMEOUT, token: None, known: Arc::default() }
    }

    /// Authenticates every query with `token` and accepts only replies signed with it.
    ///
    /// # Errors
    ///
    /// [`ClientError::Transport`] for an empty or non-ASCII token, or a build without the `tls`
    /// feature (the MACs need it).
    pub fn with_token(mut self, token: &str) -> ClientResult<Self> {
        ClientSecurity::default().with_token(token).check()?;
        if !cfg!(feature = "tls") {
            return Err(ClientError::Transport("a Zenoh token needs grl-client's `tls` feature".into()));
        }
        self.token = Some(Arc::from(token));
        Ok(self)
    }

    /// Sets how long each call waits for its reply.
    #[must_use]
    pub fn with_timeout(mut self, timeout: Duration) -> Self {
        self.timeout = timeout;
        self
    }

    /// How long each call waits for its reply.
    #[must_use]
    pub fn timeout(&self) -> Duration {
        self.timeout
    }

    /// The underlying zenoh session.
    #[must_use]
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Closes the zenoh session (for every clone of this client).
    pub async fn close(self) -> ClientResult<()> {
        self.session.close().await.map_err(|e| ClientError::Transport(format!("closing the zenoh session: {e}")))
    }

    /// Sends one query for `op` and collects its decoded replies in arrival order, until the
    /// reply stream ends (every reached server has answered), the timeout passes, or `enough`
    /// says the last reply settles the call.
    async fn gather<Req: Message + 'static, Resp: Message + Default>(
        &self,
        op: Op,
        session_id: &str,
        req: &Req,
        target: QueryTarget,
        enough: fn(&ClientResult<Resp>) -> bool,
    ) -> ClientResult<Gathered<Resp>> {
        if op.is_per_session() {
            check_session_id(op, session_id)?;
        }
        let key = keys::key(op, session_id);
        // An `Act` start that may wait for a candidate waits that much longer for its reply.
        let timeout = self.timeout + start_wait(req);
        let payload = req.encode_to_vec();
        let auth = self.sign(&key, &payload)?;
        let mut query = self
            .session
            .get(key.as_str())
            .payload(payload)
            .encoding(Encoding::APPLICATION_PROTOBUF)
            .target(target)
            .consolidation(ConsolidationMode::None)
            .timeout(timeout);
        if let Some(auth) = &auth {
            query = query.attachment(auth.attachment.clone());
        }
        let replies = query.await.map_err(|e| ClientError::Transport(format!("cannot query {key}: {e}")))?;
        // Zenoh ends the stream itself after its timeout; the deadline only guards against a
        // stream that never ends.
        let deadline = tokio::time::Instant::now() + timeout + Duration::from_secs(1);
        let mut answers = Vec::new();
        let mut not_held = Vec::new();
        let mut refused = None;
        let mut timed_out = false;
        let mut moved = false;
        let mut unverified = false;
        while let Ok(Ok(reply)) = tokio::time::timeout_at(deadline, replies.recv_async()).await {
            match decode_reply::<Resp>(&key, reply, auth.as_ref()) {
                Outcome::NotHeld(e, stale) => {
                    moved |= stale;
                    not_held.push(e);
                }
                Outcome::Answer(answer) => {
                    let settled = enough(&answer);
                    answers.push(answer);
                    if settled {
                        break;
                    }
                }
                Outcome::Unverified(e) => {
                    unverified = true;
                    tracing::debug!(key, error = ?e, "ignoring a zenoh reply without a valid MAC (not the server, or a server without this token)");
                    if let Some(e) = e.filter(|e| e.code() == Some(StatusCode::Unauthenticated)) {
                        refused.get_or_insert(e);
                    }
                }
                Outcome::TimedOut => {
                    timed_out = true;
                    break;
                }
            }
        }
        if answers.is_empty()
            && let Some(ClientError::Status { code, message, detail }) = refused
        {
            let message = format!("{message} (unsigned reply: the server could not authenticate this client's token)");
            answers.push(Err(ClientError::Status { code, message, detail }));
        }
        let known = op.is_per_session() && self.knows(session_id);
        if op.is_per_session() && !answers.is_empty() {
            self.known.lock().unwrap_or_else(std::sync::PoisonError::into_inner).insert(session_id);
        }
        Ok(Gathered { key, timeout, answers, not_held, known, timed_out, moved, unverified })
    }

    /// One `ActBatch` item of session `id`: when no server that answered holds it (`not_held`),
    /// a transport error if this client has seen it held; otherwise the session is now seen held.
    fn check_batch_item(&self, key: &str, id: &str, not_held: bool) -> ClientResult<()> {
        if !not_held {
            self.known.lock().unwrap_or_else(std::sync::PoisonError::into_inner).insert(id);
            return Ok(());
        }
        if self.knows(id) {
            return Err(ClientError::Transport(format!(
                "no server holding session '{id}' answered {key} (the servers that answered do not hold it; \
                 its server may be down, cut off or failing over, and may have acted on the batch)"
            )));
        }
        Ok(())
    }

    /// Whether a server was seen holding `session_id`.
    fn knows(&self, session_id: &str) -> bool {
        self.known.lock().unwrap_or_else(std::sync::PoisonError::into_inner).ids.contains(session_id)
    }

    /// The attachment of a query to `key` with `payload`, when this client has a token.
    #[cfg(feature = "tls")]
    fn sign(&self, key: &str, payload: &[u8]) -> ClientResult<Option<Signed>> {
        let Some(token) = &self.token else {
            return Ok(None);
        };
        let nonce = grl_proto::auth::new_nonce().map_err(|e| ClientError::Transport(e.to_string()))?;
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX));
        let attachment = grl_proto::auth::RequestAuth::sign(token, key, payload, nonce, now).encode();
        Ok(Some(Signed { token: Arc::clone(token), nonce, attachment }))
    }

    /// Without the `tls` feature a client has no token (see [`ZenohClient::with_token`]).
    #[cfg(not(feature = "tls"))]
    #[allow(clippy::unused_self, clippy::unnecessary_wraps)]
    fn sign(&self, _key: &str, _payload: &[u8]) -> ClientResult<Option<Signed>> {
        Ok(None)
    }

    /// A per-session call or `echo`: the first useful answer (see [`Gathered::choose`]).
    async fn first<Req: Message + 'static, Resp: Message + Default>(
        &self,
        op: Op,
        session_id: &str,
        req: &Req,
    ) -> ClientResult<Resp> {
        let settled = |a: &ClientResult<Resp>| !is_not_found(a);
        let gathered = self.gather(op, session_id, req, QueryTarget::BestMatching, settled).await?;
        // Routed to the owner alone (its complete queryable), or, when no server declares the
        // session, to every server. The server it was routed to no longer holds it (a fenced
        // owner still declared, a close through another transport), or the only replies were not
        // the server's (a rogue queryable routed to instead): ask every server once more.
        // Or the session is one this client saw held and no holder answered: its declaration may
        // have been in flight (a query that raced it reaches no answering queryable).
        let stale = gathered.moved || gathered.unverified || gathered.known;
        if op.is_per_session() && gathered.answers.is_empty() && stale && !gathered.timed_out {
            tracing::debug!(key = gathered.key, "no holder answered the owner-routed query; asking every server");
            return self.gather(op, session_id, req, QueryTarget::All, settled).await?.choose();
        }
        gathered.choose()
    }
}

/// The answers to one query.
struct Gathered<Resp> {
    key: String,
    timeout: Duration,
    /// Answers of servers that hold the session (or of servers that do not say).
    answers: Vec<ClientResult<Resp>>,
    /// `NOT_FOUND`s of servers that say they do not hold the session.
    not_held: Vec<ClientError>,
    /// A server was seen holding the session before this call.
    known: bool,
    /// The query's timeout passed before every reached server had answered.
    timed_out: bool,
    /// A server that was routed the query as the session's owner no longer holds it
    /// (`Error.session_moved`).
    moved: bool,
    /// A reply was ignored because its MAC did not verify (not the server's).
    unverified: bool,
}

impl<Resp> Gathered<Resp> {
    /// The first answer that is not `NOT_FOUND` (a success or another error); else the first
    /// `NOT_FOUND` of a holder; else — only servers that do not hold the session answered — a
    /// transport error for a session seen held before (its holder did not answer) or their
    /// `NOT_FOUND`; else "no reply".
    fn choose(self) -> ClientResult<Resp> {
        let no_reply = ClientError::Transport(format!("no reply from {} within {:?}", self.key, self.timeout));
        let mut not_found = None;
        for answer in self.answers {
            match answer {
                Err(e) if e.code() == Some(StatusCode::NotFound) => {
                    not_found.get_or_insert(e);
                }
                other => return other,
            }
        }
        if let Some(e) = not_found {
            return Err(e);
        }
        match self.not_held.into_iter().next() {
            Some(_) if self.known => Err(ClientError::Transport(format!(
                "no server holding the session answered {} (the servers that answered do not hold it; \
                 its server may be down, cut off or failing over, and may have acted on the call)",
                self.key
            ))),
            Some(e) => Err(e),
            None => Err(no_reply),
        }
    }

    /// The successful answers, or the chosen error when there are none.
    fn successes(self) -> ClientResult<Vec<Resp>> {
        if self.answers.iter().any(Result::is_ok) {
            Ok(self.answers.into_iter().filter_map(Result::ok).collect())
        } else {
            self.choose().map(|r| vec![r])
        }
    }
}

/// Item `i` of several servers' equally long answers: the first that is not `NOT_FOUND` (that
/// of the server holding its session), else the first server's.
fn merge_items<T: Default>(answers: Vec<Vec<T>>, not_found: impl Fn(&T) -> bool) -> Vec<T> {
    let n = answers.first().map_or(0, Vec::len);
    let mut columns: Vec<_> = answers.into_iter().map(Vec::into_iter).collect();
    (0..n)
        .map(|_| {
            let row: Vec<T> = columns.iter_mut().filter_map(Iterator::next).collect();
            let pick = row.iter().position(|r| !not_found(r)).unwrap_or(0);
            row.into_iter().nth(pick).unwrap_or_default()
        })
        .collect()
}

/// An `ActBatch` step's `NOT_FOUND` from a server that does not hold its session.
fn act_not_held(r: &ActResult) -> bool {
    matches!(&r.result, Some(act_result::Result::Error(e)) if e.status_code() == StatusCode::NotFound && e.session_unknown)
}

/// An `ActBatch` return's `NOT_FOUND` from a server that does not hold its session.
fn return_not_held(r: &ReturnResult) -> bool {
    matches!(&r.result, Some(return_result::Result::Error(e)) if e.status_code() == StatusCode::NotFound && e.session_unknown)
}

fn is_not_found<T>(answer: &ClientResult<T>) -> bool {
    matches!(answer, Err(e) if e.code() == Some(StatusCode::NotFound))
}

/// What one reply means.
enum Outcome<T> {
    /// A server's answer: the response, its error, or a reply that cannot be decoded.
    Answer(ClientResult<T>),
    /// A reply whose MAC does not verify (ignored); its error, if it was an error reply.
    Unverified(Option<ClientError>),
    /// Zenoh's own timeout marker.
    TimedOut,
    /// `NOT_FOUND` from a server that does not hold the session (`Error.session_unknown`), and
    /// whether it was routed the query as the session's owner (`Error.session_moved`).
    NotHeld(ClientError, bool),
}

/// The token and nonce of a signed query, to verify its replies with.
struct Signed {
    #[cfg_attr(not(feature = "tls"), allow(dead_code))]
    token: Arc<str>,
    #[cfg_attr(not(feature = "tls"), allow(dead_code))]
    nonce: [u8; 16],
    attachment: String,
}

/// Whether a reply (`ok` or error, `body`, the MAC it carries) is signed for `signed`'s query.
#[cfg(feature = "tls")]
fn verified(signed: &Signed, ok: bool, key: &str, body: &[u8], mac: Option<&[u8]>) -> bool {
    mac.is_some_and(|mac| grl_proto::auth::verify_reply(&signed.token, ok, &signed.nonce, key, body, mac))
}

#[cfg(not(feature = "tls"))]
fn verified(_: &Signed, _: bool, _: &str, _: &[u8], _: Option<&[u8]>) -> bool {
    false
}

fn decode_reply<Resp: Message + Default>(key: &str, reply: Reply, signed: Option<&Signed>) -> Outcome<Resp> {
    match reply.into_result() {
        Ok(sample) => {
            let bytes = sample.payload().to_bytes();
            if let Some(signed) = signed {
                #[cfg(feature = "tls")]
                let mac = sample.attachment().and_then(|a| grl_proto::auth::parse_reply_attachment(&a.to_bytes()));
                #[cfg(not(feature = "tls"))]
                let mac: Option<[u8; 32]> = None;
                if !verified(signed, true, key, &bytes, mac.as_ref().map(|m| &m[..])) {
                    return Outcome::Unverified(None);
                }
            }
            Outcome::Answer(Resp::decode(&*bytes).map_err(|e| ClientError::Decode(format!("reply from {key}: {e}"))))
        }
        Err(err) => {
            let mut bytes = err.payload().to_bytes();
            if *err.encoding() == Encoding::APPLICATION_PROTOBUF
                && let Some(signed) = signed
            {
                #[cfg(feature = "tls")]
                let split = grl_proto::auth::split_error_mac(&bytes).map(|(b, m)| (b.to_vec(), m.to_vec()));
                #[cfg(not(feature = "tls"))]
                let split: Option<(Vec<u8>, Vec<u8>)> = None;
                match split {
                    Some((body, mac)) if verified(signed, false, key, &body, Some(&mac)) => {
                        bytes = std::borrow::Cow::Owned(body);
                    }
                    _ => {
                        let error = grl_proto::v1::Error::decode(&*bytes).ok().map(ClientError::from_proto);
                        return Outcome::Unverified(error);
                    }
                }
            }
            if *err.encoding() != Encoding::APPLICATION_PROTOBUF {
                // Zenoh's timeout reply is the string "Timeout"; anything else is not a G-RL server.
                if bytes.as_ref() == b"Timeout" {
                    return Outcome::TimedOut;
                }
                return Outcome::Answer(Err(ClientError::Decode(format!(
                    "error reply from {key} is not a G-RL error ({}): {}",
                    err.encoding(),
                    String::from_utf8_lossy(&bytes)
                ))));
            }
            match grl_proto::v1::Error::decode(&*bytes) {
                Ok(e) if e.session_unknown && e.status_code() == StatusCode::NotFound => {
                    let moved = e.session_moved;
                    Outcome::NotHeld(ClientError::from_proto(e), moved)
                }
                Ok(e) => Outcome::Answer(Err(ClientError::from_proto(e))),
                Err(e) => Outcome::Answer(Err(ClientError::Decode(format!("error reply from {key}: {e}")))),
            }
        }
    }
}

/// How much longer than its timeout a call waits for its reply: an `Act` start's `wait_ms` (the
/// server may wait that long for a candidate before it answers); nothing for other calls.
fn start_wait<Req: 'static>(req: &Req) -> Duration {
    match (req as &dyn std::any::Any).downcast_ref::<ActRequest>() {
        Some(act) if act.episode_id.is_empty() => Duration::from_millis(u64::from(act.wait_ms)),
        _ => Duration::ZERO,
    }
}

/// A session id must be one key segment without wildcards (or it would address other sessions).
fn check_session_id(op: Op, id: &str) -> ClientResult<()> {
    let bad = if id.is_empty() {
        Some("is empty")
    } else if id.contains(['/', '*', '$', '?', '#']) {
        Some("contains one of / * $ ? #")
    } else {
        None
    };
    match bad {
        Some(why) => {
            Err(ClientError::status(StatusCode::InvalidArgument, format!("{}: session_id '{id}' {why}", op.name())))
        }
        None => Ok(()),
    }
}

/// The client-mode config [`ZenohClient::connect`] opens, made by the project's one builder
/// ([`grl_proto::zenoh_config::Node::client`]): connect to `endpoints`, no listening, no
/// multicast scouting, no admin space. Public so that a worker can open its own session the
/// same way (e.g. a robot bridge subscribing to a camera).
///
/// # Errors
/// [`ClientError::Transport`] for no endpoint or a malformed one (`tcp/<host>:<port>`; `tls/`
/// needs [`client_config_with`] and a CA).
pub fn client_config(endpoints: &[String]) -> ClientResult<zenoh::Config> {
    client_config_with(endpoints, &ClientSecurity::default())
}

/// As [`client_config`], with `tls/` endpoints allowed when `security` has a CA (feature `tls`):
/// zenoh's `transport/link/tls` settings get the CA (`root_ca_certificate`) and, for servers that
/// require client certificates, the certificate and key; server names are verified.
///
/// # Errors
/// As [`client_config`]; also a `tls/` endpoint without a CA, and TLS without the `tls` feature.
pub fn client_config_with(endpoints: &[String], security: &ClientSecurity) -> ClientResult<zenoh::Config> {
    security.check()?;
    let tls = security.ca.as_ref().map(|ca| TlsFiles {
        root_ca: Some(ca.clone()),
        cert: security.cert.clone(),
        key: security.key.clone(),
        mutual: security.cert.is_some(),
    });
    Node { tls, ..Node::client(endpoints) }.config().map_err(|e| ClientError::Transport(e.to_string()))
}

/// How a session-less call reaches the servers and merges their answers (see the module docs):
/// each global RPC says it here, so a new one is a compile error until it does. Per-session
/// calls all follow [`ZenohClient::first`].
trait GlobalCall: Message + Sized {
    /// The call's response.
    type Response;
    /// Sends the call through `client`.
    fn call(self, client: &ZenohClient) -> impl Future<Output = ClientResult<Self::Response>> + Send;
}

impl GlobalCall for CreateSessionRequest {
    type Response = CreateSessionResponse;

    /// Goes to one server where zenoh can tell (`BestMatching` on complete queryables); if
    /// several still create a session, the first success is kept and the others are closed.
    async fn call(self, client: &ZenohClient) -> ClientResult<CreateSessionResponse> {
        let gathered: Gathered<CreateSessionResponse> =
            client.gather(Op::CreateSession, "", &self, QueryTarget::BestMatching, |_| false).await?;
        let mut created = gathered.successes()?.into_iter();
        let kept = created.next().ok_or_else(|| ClientError::Transport("create_session: no answer".into()))?;
        if let Some(s) = &kept.session {
            client.known.lock().unwrap_or_else(std::sync::PoisonError::into_inner).insert(&s.session_id);
        }
        for extra in created.filter_map(|r| r.session.map(|s| s.session_id)) {
            tracing::debug!(session = %extra, "closing a duplicate session created by a second server");
            if let Err(e) = client.close_session(CloseSessionRequest { session_id: extra.clone() }).await {
                tracing::warn!(session = %extra, error = %e, "cannot close a duplicate session");
            }
        }
        Ok(kept)
    }
}

impl GlobalCall for ListSessionsRequest {
    type Response = ListSessionsResponse;

    /// The sessions of every server that answers.
    async fn call(self, client: &ZenohClient) -> ClientResult<ListSessionsResponse> {
        let lists: Vec<ListSessionsResponse> =
            client.gather(Op::ListSessions, "", &self, QueryTarget::All, |_| false).await?.successes()?;
        let mut seen = std::collections::HashSet::new();
        let sessions =
            lists.into_iter().flat_map(|l| l.sessions).filter(|s| seen.insert(s.session_id.clone())).collect();
        Ok(ListSessionsResponse { sessions })
    }
}

impl GlobalCall for ActBatchRequest {
    type Response = ActBatchResponse;

    /// Every server sees the batch; item `i` is the first result for it that is not `NOT_FOUND`
    /// (that of the server holding its session).
    async fn call(self, client: &ZenohClient) -> ClientResult<ActBatchResponse> {
        let gathered: Gathered<ActBatchResponse> =
            client.gather(Op::ActBatch, "", &self, QueryTarget::All, |_| false).await?;
        let key = gathered.key.clone();
        let batches = gathered.successes()?;
        let (n, m) = (self.requests.len(), self.returns.len());
        if let Some(bad) = batches.iter().find(|b| b.results.len() != n || b.returns.len() != m) {
            return Err(ClientError::Decode(format!(
                "reply from {key}: {} results for {n} requests and {} for {m} returns",
                bad.results.len(),
                bad.returns.len()
            )));
        }
        let act_ids = self.requests.iter().map(|r| r.session_id.as_str());
        let return_ids = self.returns.iter().map(|r| r.session_id.as_str());
        for (i, id) in act_ids.enumerate() {
            client.check_batch_item(&key, id, batches.iter().all(|b| act_not_held(&b.results[i])))?;
        }
        for (i, id) in return_ids.enumerate() {
            client.check_batch_item(&key, id, batches.iter().all(|b| return_not_held(&b.returns[i])))?;
        }
        let (results, returns): (Vec<_>, Vec<_>) = batches.into_iter().map(|b| (b.results, b.returns)).unzip();
        Ok(ActBatchResponse {
            results: merge_items(
                results,
                |r| matches!(&r.result, Some(act_result::Result::Error(e)) if e.status_code() == StatusCode::NotFound),
            ),
            returns: merge_items(
                returns,
                |r| matches!(&r.result, Some(return_result::Result::Error(e)) if e.status_code() == StatusCode::NotFound),
            ),
        })
    }
}

impl GlobalCall for CheckpointRequest {
    type Response = CheckpointResponse;

    /// Every server writes its checkpoint; any failure is returned, else `sessions` is the total
    /// and `path` the servers' paths joined with `"; "`.
    async fn call(self, client: &ZenohClient) -> ClientResult<CheckpointResponse> {
        let mut gathered: Gathered<CheckpointResponse> =
            client.gather(Op::Checkpoint, "", &self, QueryTarget::All, |_| false).await?;
        if let Some(i) = gathered.answers.iter().position(|a| a.is_err() && !is_not_found(a)) {
            return gathered.answers.swap_remove(i);
        }
        let done = gathered.successes()?;
        let paths: Vec<&str> = done.iter().map(|c| c.path.as_str()).collect();
        Ok(CheckpointResponse { path: paths.join("; "), sessions: done.iter().map(|c| c.sessions).sum() })
    }
}

impl GlobalCall for EchoRequest {
    type Response = EchoResponse;

    /// The first server's answer.
    async fn call(self, client: &ZenohClient) -> ClientResult<EchoResponse> {
        client.first(Op::Echo, "", &self).await
    }
}

/// A per-session call: [`ZenohClient::first`]; a closed session is forgotten.
macro_rules! zenoh_call {
    (session, $client:ident, $op:ident, $req:ident) => {{
        let answer = $client.first(Op::$op, &$req.session_id, &$req).await;
        if Op::$op == Op::CloseSession && answer.is_ok() {
            $client.known.lock().unwrap_or_else(std::sync::PoisonError::into_inner).remove(&$req.session_id);
        }
        answer
    }};
    (global, $client:ident, $op:ident, $req:ident) => {
        GlobalCall::call($req, $client).await
    };
}

macro_rules! zenoh_client {
    ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
        /// Every RPC (from [`grl_proto::for_each_rpc!`]): per-session ones through
        /// [`ZenohClient::first`], global ones by their [`GlobalCall`].
        impl GrlClient for ZenohClient {
            $(
                async fn $name(&self, req: $req) -> ClientResult<$resp> {
                    zenoh_call!($scope, self, $op, req)
                }
            )*
        }
    };
}

grl_proto::for_each_rpc!(zenoh_client);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn session_ids_are_one_segment() {
        assert!(check_session_id(Op::Act, "s-1").is_ok());
        for bad in ["", "a/b", "*", "a$*", "x?y", "x#y"] {
            let e = check_session_id(Op::Act, bad).unwrap_err();
            assert_eq!(e.code(), Some(StatusCode::InvalidArgument), "{bad}");
        }
    }

    #[test]
    fn endpoints_are_checked() {
        assert!(client_config(&["tcp/127.0.0.1:7447".into()]).is_ok());
        for bad in ["", "udp/127.0.0.1:7447", "tcp/127.0.0.1", "tcp/127.0.0.1:0", "tcp/\"x\":1"] {
            assert!(matches!(client_config(&[bad.into()]), Err(ClientError::Transport(_))), "{bad}");
        }
        assert!(client_config(&[]).is_err());
    }
}
