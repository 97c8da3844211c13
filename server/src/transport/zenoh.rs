//! The Zenoh transport: queryables under `grl/v1` (one per held session, one for the
//! session-less operations, one fallback) answering the operations of [`grl_proto::keys`] with
//! the same protobuf bytes as gRPC.
//!
//! # Keys and payloads
//!
//! Session-less operations are queried at `grl/v1/<op>` (`create_session`, `list_sessions`,
//! `act_batch`, `checkpoint`, `echo`), operations on one session at
//! `grl/v1/sessions/<session_id>/<op>` (`get_session`, `close_session`, `act`, `report_return`).
//! The query payload is the encoded request (no payload decodes as the empty message); a success
//! is a `reply` on the query's key carrying the encoded response, a failure a `reply_err` whose
//! payload is an encoded [`grl_proto::v1::Error`] (gRPC code + message). Both use the encoding
//! `application/protobuf`, which tells them apart from zenoh's own `Timeout` error replies. Keys
//! under `grl/v1` that name no operation (or contain wildcards) get `INVALID_ARGUMENT` naming the
//! key; a payload over [`ZenohSettings::max_message_bytes`] gets `RESOURCE_EXHAUSTED`. Nothing
//! a peer sends can panic the server.
//!
//! # Owner-routed sessions, several servers on one router
//!
//! A server declares three kinds of queryables ([`super::zenoh_routes`]):
//!
//! * `grl/v1/sessions/<id>/*`, *complete*, for each session it holds — declared before the reply
//!   of the `create_session` that made it (or at start for resumed sessions, or within
//!   [`RECONCILE_INTERVAL`] of a session made over another transport), undeclared before the
//!   reply of its `close_session` (or within the interval of an expiry, a close over another
//!   transport, or the fence that ends this server's claim);
//! * `grl/v1/*`, *complete*, for the session-less operations;
//! * `grl/v1/**`, *not complete*: the fallback, which answers only what no other queryable of
//!   this server answers — per-session queries of sessions it has no queryable for
//!   (`NOT_FOUND` marked `session_unknown` when it does not hold them) and keys that name no
//!   operation (`INVALID_ARGUMENT`).
//!
//! Clients query a session's key with `QueryTarget::BestMatching`: zenoh routes it to the
//! nearest complete queryable whose key includes the query's key — the owner's — and to no one
//! else, so a per-session call costs one delivery and one reply however many servers share the
//! router. When no server holds the session, no complete queryable matches and zenoh hands the
//! query to every fallback, each answering `NOT_FOUND`. The client (`grl-client`'s
//! `ZenohClient`, and the Python client) keeps the rule it had when every query went to every
//! server — the first reply that is not `NOT_FOUND` wins, `NOT_FOUND` only when every server
//! says so — and, when only servers that do not hold the session answered and the one routed to
//! said it moved (`Error.session_moved`: a fenced owner whose queryables are still declared) or
//! the client has seen the session held (a query that raced its declaration), asks once more
//! with `QueryTarget::All`.
//!
//! Zenoh (1.10) chooses among complete queryables per routing region (a router's peers, its
//! clients, and its own local session are three regions): the routing is one delivery per call
//! when the servers all attach to one router the same way and the router holds no sessions;
//! a server that is itself the router costs one extra delivery per call in the other region.
//!
//! Session-less operations: `echo` and `create_session` use `BestMatching`, which reaches one
//! server per zenoh routing region (zenoh 1.10 applies it per region, so two servers can still
//! both see a `create_session`; the client keeps the first session and closes the others): the
//! session is placed on the server nearest to the client that asked. `list_sessions`,
//! `act_batch` and `checkpoint` go to every server and the client merges the replies (all
//! sessions; per item the first result that is not `NOT_FOUND`; every server's checkpoint).
//! Session ids are random, so they do not collide across servers.
//!
//! # Configuration and listening locators
//!
//! [`zenoh_config`] turns [`ZenohSettings`] into a `zenoh::Config` through the project's one
//! builder, [`grl_proto::zenoh_config`] (which the client and the robot bridge's camera use too):
//! the mode, the listen and connect endpoints (validated: `tcp/` or `tls/`), multicast scouting off unless asked
//! for, gossip only when connecting to someone, listening only where told (nowhere by default:
//! an explicit empty list, since zenoh's own peer default is every interface), the accept limits
//! ([`ZenohSettings::accept_timeout_ms`], [`ZenohSettings::accept_pending`],
//! [`ZenohSettings::max_sessions`]), and a receive limit per message of twice `max_message_bytes`
//! plus 64 KiB (bigger messages are dropped by zenoh itself, so they time out instead of getting
//! `RESOURCE_EXHAUSTED`; this bounds the memory a peer can make the server allocate).
//!
//! Zenoh's stable API does not tell which locators a session is bound to
//! (`SessionInfo::locators` needs the `unstable` feature, and the admin space filters loopback
//! addresses and is off by default). So [`start`] resolves a listen endpoint with port 0 itself
//! ([`resolve_port_zero`]): it binds a throw-away `std::net::TcpListener` to that address, reads
//! the port the OS chose, closes it and gives zenoh the concrete port. [`ZenohServer::locators`] are the listen
//! endpoints as given to zenoh. (Another process could take the port in between; zenoh's open then
//! fails with a clear "address in use" error rather than binding elsewhere.)
//!
//! # Where calls run
//!
//! Zenoh calls the queryable's callback on its own threads. The callback only authenticates and
//! routes the query; the call itself runs on the service's [`crate::pool::ServicePool`] (in the
//! lane of the key's session), and the reply is sent from there, so a slow call never holds a
//! Zenoh thread. `checkpoint` runs on tokio's blocking pool. An `act` start with `wait_ms`
//! waits for a candidate in a task on the runtime, between attempts on the pool
//! ([`crate::waiting`]); a Zenoh query cannot be cancelled, so its wait ends at its deadline.
//!
//! Zenoh needs a multi-threaded tokio runtime (`#[tokio::main]`, or
//! `#[tokio::test(flavor = "multi_thread")]`).

use crate::auth::TokenStore;
use crate::service::{GrlService, ServiceError, ServiceResult, StatusCode};
use crate::transport::{Served, dispatch_as};
use grl_proto::auth::{self as wire, RequestAuth};
use grl_proto::keys::{self, Op};
use grl_proto::zenoh_config::{LinkLimits, Mode, Node, TlsFiles, resolve_port_zero};
use prost::Message;
use std::future::Future;
use std::sync::{Arc, Weak};
use std::time::Instant;
use zenoh::bytes::Encoding;
use zenoh::query::{Query, Queryable};

use super::zenoh_routes::{Entry, Handler, Routes};
pub use super::zenoh_settings::{ZenohError, ZenohSettings};

/// The `zenoh::Config` of `settings`, made by the project's one builder
/// ([`grl_proto::zenoh_config::Node`]): mode, listen and connect endpoints (validated),
/// multicast scouting as asked (off by default), gossip only when connecting, admin space off,
/// a receive limit of `2 × max_message_bytes + 64 KiB` per message, the link lease
/// (`lease_ms`: how long the other nodes wait for this one before they drop its links and its
/// liveliness tokens), the accept limits (`accept_timeout_ms`, `accept_pending`,
/// `max_sessions`: zenoh's `transport/unicast` keys, chosen so that idle connections cannot keep
/// new clients out; see [`ZenohSettings`]) and `[zenoh.tls]`. `enabled` is not consulted; in
/// client mode the listen endpoints are ignored (with a warning).
///
/// # Errors
///
/// [`ZenohError::Settings`] naming the setting: an unknown mode, an endpoint that is not
/// `tcp/<host>:<port>` or `tls/<host>:<port>`, port 0 in `connect`, client mode without a
/// `connect` endpoint, a peer or router with neither `listen` nor `connect`,
/// `max_message_bytes == 0`, a lease outside 100 ms ..= 1 h, an accept timeout outside
/// 100 ms ..= 10 min, a zero `accept_pending` or `max_sessions`, `tls/` endpoints without the
/// `[zenoh.tls]` files they need.
pub fn zenoh_config(settings: &ZenohSettings) -> Result<zenoh::Config, ZenohError> {
    Ok(node(settings)?.config()?)
}

/// The node `settings` describe.
fn node(settings: &ZenohSettings) -> Result<Node, ZenohError> {
    let mode: Mode = settings.mode.parse()?;
    if mode == Mode::Client && !settings.listen.is_empty() {
        tracing::warn!(listen = ?settings.listen, "zenoh client mode does not listen; listen endpoints ignored");
    }
    Ok(Node {
        mode,
        listen: if mode == Mode::Client { Vec::new() } else { settings.listen.clone() },
        connect: settings.connect.clone(),
        multicast_scouting: settings.multicast_scouting,
        tls: settings.tls.as_ref().map(|tls| TlsFiles {
            root_ca: tls.root_ca.clone(),
            cert: tls.cert.clone(),
            key: tls.key.clone(),
            mutual: tls.client_auth,
        }),
        limits: Some(LinkLimits {
            max_message_bytes: settings.max_message_bytes,
            lease_ms: settings.lease_ms,
            accept_timeout_ms: settings.accept_timeout_ms,
            accept_pending: settings.accept_pending,
            max_sessions: settings.max_sessions,
        }),
    })
}

/// A running Zenoh transport: the open session and the task answering queries.
#[derive(Debug)]
pub struct ZenohServer {
    /// The session and the endpoints it listens on.
    open: OpenSession,
    /// The global queryable (`grl/v1/*`) and the fallback (`grl/v1/**`).
    queryables: Vec<Queryable<()>>,
    /// The per-session queryables ("Owner-routed sessions").
    routes: Arc<Routes>,
    /// The task that keeps `routes` in step with the service's sessions.
    reconciler: tokio::task::JoinHandle<()>,
    /// The failover liveliness token (`crate::failover::token_key`), when declared.
    token: Option<zenoh::liveliness::LivelinessToken>,
}

impl ZenohServer {
    /// The zenoh session the queryable is declared on.
    #[must_use]
    pub fn session(&self) -> &zenoh::Session {
        self.open.session()
    }

    /// The endpoints the session listens on, with any port 0 resolved to the real port (empty in
    /// client mode), e.g. `["tcp/127.0.0.1:40213"]`.
    #[must_use]
    pub fn locators(&self) -> &[String] {
        self.open.locators()
    }

    /// How many sessions this server has declared a queryable for (those its queries are routed
    /// to it alone for; "Owner-routed sessions").
    #[must_use]
    pub fn routed_sessions(&self) -> usize {
        self.routes.count()
    }

    /// Declares the liveliness token `key` (a failover group's `grl/v1/servers/<name>`), held
    /// until [`ZenohServer::withdraw_token`] or the close.
    ///
    /// # Errors
    ///
    /// [`ZenohError::Declare`] when zenoh refuses it.
    pub async fn declare_token(&mut self, key: &str) -> Result<(), ZenohError> {
        let token = self
            .open
            .session
            .liveliness()
            .declare_token(key)
            .await
            .map_err(|e| ZenohError::Declare { key: key.to_string(), message: e.to_string() })?;
        tracing::info!("liveliness token {key} declared");
        self.token = Some(token);
        Ok(())
    }

    /// Withdraws the liveliness token (a fenced server no longer claims to serve).
    pub async fn withdraw_token(&mut self) {
        if let Some(t) = self.token.take()
            && let Err(e) = t.undeclare().await
        {
            tracing::debug!(error = %e, "undeclaring the liveliness token");
        }
    }

    /// Stops answering queries, undeclares the queryable and closes the session. (Dropping the
    /// handle also stops the server, without waiting.)
    ///
    /// # Errors
    ///
    /// [`ZenohError::Close`] when zenoh fails to close the session.
    pub async fn close(mut self) -> Result<(), ZenohError> {
        self.withdraw_token().await;
        self.reconciler.abort();
        for q in std::mem::take(&mut self.queryables) {
            if let Err(e) = q.undeclare().await {
                tracing::debug!(error = %e, "undeclaring the zenoh queryable");
            }
        }
        let routes = Arc::clone(&self.routes);
        if let Err(e) = tokio::task::spawn_blocking(move || routes.clear()).await {
            tracing::debug!(error = %e, "undeclaring the session queryables");
        }
        self.open.session.close().await.map_err(|e| ZenohError::Close(e.to_string()))?;
        tracing::info!("zenoh transport closed");
        Ok(())
    }
}

impl Drop for ZenohServer {
    fn drop(&mut self) {
        self.reconciler.abort();
    }
}

/// Opens a zenoh session for `settings` (ignoring `enabled`), declares the queryables under
/// `grl/v1` ([module docs](self)) and answers queries with `service` until [`ZenohServer::close`].
///
/// # Errors
///
/// [`ZenohError::Settings`] for invalid settings, [`ZenohError::Open`] when zenoh cannot open the
/// session (e.g. the listen port is taken), [`ZenohError::Declare`] when the queryable cannot be
/// declared.
pub async fn start(served: impl Into<Served>, settings: &ZenohSettings) -> Result<ZenohServer, ZenohError> {
    start_with_auth(served, settings, None).await
}

/// As [`start`]; with `tokens`, every query must carry a `grl-auth1` attachment made with one of
/// them ([`grl_proto::auth`]), its role must allow the operation, and every reply to an
/// authenticated query carries the reply MAC.
///
/// # Errors
///
/// As [`start`].
pub async fn start_with_auth(
    served: impl Into<Served>,
    settings: &ZenohSettings,
    tokens: Option<Arc<TokenStore>>,
) -> Result<ZenohServer, ZenohError> {
    serve_on(open(settings).await?, served, tokens).await
}

/// A zenoh session opened for `settings` that answers no query yet ([`serve_on`] makes it
/// serve). A failover standby (`crate::failover`) watches its primary on it.
#[derive(Debug)]
pub struct OpenSession {
    session: zenoh::Session,
    locators: Vec<String>,
    settings: ZenohSettings,
}

impl OpenSession {
    /// The zenoh session.
    #[must_use]
    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// The endpoints it listens on (port 0 resolved; empty in client mode).
    #[must_use]
    pub fn locators(&self) -> &[String] {
        &self.locators
    }
}

/// Opens the zenoh session of `settings` (ignoring `enabled`) without answering queries.
///
/// # Errors
///
/// [`ZenohError::Settings`] for invalid settings, [`ZenohError::Open`] when zenoh cannot open the
/// session (e.g. the listen port is taken).
pub async fn open(settings: &ZenohSettings) -> Result<OpenSession, ZenohError> {
    let mut resolved = settings.clone();
    if resolved.mode != "client" {
        resolved.listen = settings.listen.iter().map(|e| resolve_port_zero(e)).collect::<Result<_, _>>()?;
    }
    let config = zenoh_config(&resolved)?;
    let locators = if resolved.mode == "client" { Vec::new() } else { resolved.listen.clone() };
    let session = zenoh::open(config).await.map_err(|e| ZenohError::Open(e.to_string()))?;
    Ok(OpenSession { session, locators, settings: resolved })
}

/// Declares the queryables under `grl/v1` of an [`OpenSession`] and answers queries with
/// `service` (authenticated with `tokens`, as [`start_with_auth`] says) until
/// [`ZenohServer::close`].
///
/// # Errors
///
/// [`ZenohError::Declare`] when the queryable cannot be declared (the session is closed then).
pub async fn serve_on(
    open: OpenSession,
    served: impl Into<Served>,
    tokens: Option<Arc<TokenStore>>,
) -> Result<ZenohServer, ZenohError> {
    let served = served.into();
    let (session, locators, resolved) = (&open.session, &open.locators, &open.settings);
    // Zenoh's callback (on zenoh's own threads) authenticates and routes a query; the call runs
    // on the pool it is served with, checkpoints (file I/O) on tokio's blocking pool ("Where calls run").
    let runtime = tokio::runtime::Handle::current();
    let max_bytes = resolved.max_message_bytes;
    let authenticated = tokens.is_some();
    let service = Arc::clone(&served.service);
    let max_declared = service.limits().map_or(crate::limits::Limits::default().max_sessions, |l| l.max_sessions);
    let routes = Arc::new_cyclic(|routes: &Weak<Routes>| {
        let routes = routes.clone();
        let handler: Handler = Arc::new(move |query: Query, entry: Entry| {
            answer(&served, tokens.as_deref(), &runtime, &routes, query, entry, max_bytes);
        });
        Routes::new(session.clone(), handler, max_declared)
    });
    // The sessions held now (resumed ones) are routed here before anything is answered.
    let held = service.held_sessions();
    if let Some(held) = held {
        let r = Arc::clone(&routes);
        let _ = tokio::task::spawn_blocking(move || r.reconcile(&held)).await;
    }
    let mut queryables = Vec::new();
    let globals = format!("{}/*", keys::PREFIX);
    let fallback_key = format!("{}/**", keys::PREFIX);
    let handler = routes.handler();
    let fallback_routes = Arc::downgrade(&routes);
    let fallback_handler = routes.handler();
    let declared = async {
        queryables.push(
            session
                .declare_queryable(globals.as_str())
                .complete(true)
                .callback(move |q| handler(q, Entry::Shared))
                .await?,
        );
        queryables.push(
            session
                .declare_queryable(fallback_key.as_str())
                .complete(false)
                .callback(move |q| fallback(&fallback_routes, &fallback_handler, q))
                .await?,
        );
        Ok::<_, zenoh::Error>(())
    };
    if let Err(e) = declared.await {
        routes.clear();
        let _ = session.close().await;
        return Err(ZenohError::Declare { key: fallback_key, message: e.to_string() });
    }
    let reconciler = tokio::spawn(reconcile_periodically(service, Arc::downgrade(&routes)));
    tracing::info!(
        mode = %resolved.mode,
        locators = ?locators,
        connect = ?resolved.connect,
        zid = %session.zid(),
        authenticated,
        sessions = routes.count(),
        "zenoh transport serving {globals}, {fallback_key} and one queryable per held session"
    );
    Ok(ZenohServer { open, queryables, routes, reconciler, token: None })
}

/// How often the session queryables are brought in step with the service's sessions (those
/// created or closed by another transport, expired, or gone with a fence).
pub const RECONCILE_INTERVAL: std::time::Duration = std::time::Duration::from_millis(200);

async fn reconcile_periodically(service: Arc<dyn GrlService>, routes: Weak<Routes>) {
    let mut tick = tokio::time::interval(RECONCILE_INTERVAL);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let Some(routes) = routes.upgrade() else { return };
        let service = Arc::clone(&service);
        // Declarations block briefly: off the async thread.
        let done = tokio::task::spawn_blocking(move || {
            if let Some(held) = service.held_sessions() {
                routes.reconcile(&held);
            }
        })
        .await;
        if done.is_err() {
            return;
        }
    }
}

/// The fallback queryable's callback (`grl/v1/**`, not complete): answers what no other
/// queryable of this server answers — per-session queries of sessions without a queryable here
/// (`NOT_FOUND` when this server does not hold them; the call itself when it holds one not yet
/// declared) and keys that name no operation — and stays silent for the rest, which this
/// server's global or session queryable answers (zenoh hands a query to every matching queryable
/// of a session).
fn fallback(routes: &Weak<Routes>, handler: &Handler, query: Query) {
    let key = query.key_expr().as_str();
    if !key.contains('*') && !key.contains('$') {
        let rest = key.strip_prefix(keys::PREFIX).and_then(|r| r.strip_prefix('/')).unwrap_or("");
        let chunks: Vec<&str> = rest.split('/').collect();
        let answered_elsewhere = match chunks.as_slice() {
            [_op] => true,
            ["sessions", id, _op] => routes.upgrade().is_some_and(|r| r.is_declared(id)),
            _ => false,
        };
        if answered_elsewhere {
            return;
        }
    }
    handler(query, Entry::Shared);
}

/// Keeps the session queryables in step with a call that made or ended a session, before its
/// reply is sent: a session created over Zenoh is routed to this server before its creator
/// learns its id, a closed one no longer is.
fn follow_membership(routes: &Weak<Routes>, op: Op, session_id: &str, result: &ServiceResult<Vec<u8>>) {
    let (Some(routes), Ok(bytes)) = (routes.upgrade(), result) else { return };
    match op {
        Op::CreateSession => {
            if let Some(info) =
                grl_proto::v1::CreateSessionResponse::decode(bytes.as_slice()).ok().and_then(|r| r.session)
            {
                routes.declare(&info.session_id);
            }
        }
        Op::CloseSession => routes.undeclare(session_id),
        _ => {}
    }
}

/// Serves Zenoh until `shutdown` resolves, then closes the session. When `settings.enabled` is
/// false nothing is opened and this just waits for `shutdown` (so it can sit in a `select!` or
/// `join!` beside the other transports).
///
/// # Errors
///
/// As [`start`] and [`ZenohServer::close`].
pub async fn serve(
    served: impl Into<Served>,
    settings: &ZenohSettings,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ZenohError> {
    if !settings.enabled {
        tracing::info!("zenoh transport disabled");
        shutdown.await;
        return Ok(());
    }
    let server = start(served, settings).await?;
    shutdown.await;
    server.close().await
}

/// How a reply is signed: the token and nonce of an authenticated query.
struct Signer {
    token: String,
    nonce: [u8; wire::NONCE_BYTES],
}

/// Answers one query (the callback of every queryable; the fallback's only for what no other
/// answers): authenticates it when `tokens` is set, routes it, and replies.
fn answer(
    served: &Served,
    tokens: Option<&TokenStore>,
    runtime: &tokio::runtime::Handle,
    routes: &Weak<Routes>,
    query: Query,
    entry: Entry,
    max_bytes: usize,
) {
    let service = &served.service;
    let started = Instant::now();
    let metrics = served.metrics.clone();
    let key = query.key_expr().as_str().to_owned();
    let bytes = payload(&query).unwrap_or_default();
    let (who, signer) = match tokens.map(|t| authenticate(t, &query, &key, &bytes)) {
        None => (None, None),
        Some(Ok((who, signer))) => (Some(who), Some(signer)),
        Some(Err(e)) => {
            tracing::debug!(key, code = %e.code, message = %e.message, "zenoh query refused");
            return respond(&query, &key, None, Err(e), None, Counted::new(metrics.as_deref(), started));
        }
    };
    let routed = route(&key).and_then(|(op, id)| {
        if let Some(who) = &who {
            crate::auth::authorize(who, op)?;
        }
        Ok((op, id))
    });
    let owner = who.map(|w| w.name).unwrap_or_default();
    let wait = match &routed {
        Ok((op, _)) if served.pool.is_some() => super::start_wait_of(&**service, *op, &bytes, max_bytes),
        _ => std::time::Duration::ZERO,
    };
    match routed {
        Err(e) => respond(&query, &key, None, Err(e), signer.as_ref(), Counted::new(metrics.as_deref(), started)),
        // A call that may wait for the disk (the RPC list's `blocking`) on a blocking thread.
        Ok((op, session_id)) if op.is_blocking() => {
            let service = Arc::clone(service);
            runtime.spawn_blocking(move || {
                let result = dispatch_as(&*service, &owner, op, &session_id, &bytes, max_bytes);
                respond(&query, &key, Some(op), result, signer.as_ref(), Counted::new(metrics.as_deref(), started));
            });
        }
        // An `Act` start that may wait for a candidate: in a task on the runtime, each attempt on
        // the pool, the reply sent from a blocking thread ([`crate::waiting`]).
        Ok((op, session_id)) if !wait.is_zero() => {
            let Some(pool) = served.pool.clone() else { return };
            let service = Arc::clone(service);
            let bytes = Arc::new(bytes);
            runtime.spawn(async move {
                let result = crate::waiting::wait_for_candidate(&*service, &session_id, wait, || {
                    let (service, pool, bytes) = (Arc::clone(&service), Arc::clone(&pool), Arc::clone(&bytes));
                    let (owner, id) = (owner.clone(), session_id.clone());
                    async move {
                        let lane = id.clone();
                        pool.run(Some(&lane), move || dispatch_as(&*service, &owner, op, &id, &bytes, max_bytes)).await
                    }
                })
                .await;
                let answered = tokio::task::spawn_blocking(move || {
                    let result = mark_not_held(&*service, op, &session_id, entry, result);
                    respond(&query, &key, Some(op), result, signer.as_ref(), Counted::new(metrics.as_deref(), started));
                });
                drop(answered);
            });
        }
        Ok((op, session_id)) if served.pool.is_some() => {
            // Off the Zenoh callback thread: on the pool it is served with, in the session's lane; the
            // reply is sent from the thread that ran the call.
            let Some(pool) = &served.pool else { return };
            let (work_service, answer_service) = (Arc::clone(service), Arc::clone(service));
            let (lane, work_id) = (session_id.clone(), session_id.clone());
            let routes = routes.clone();
            pool.spawn(
                runtime,
                Some(&lane),
                move || dispatch_as(&*work_service, &owner, op, &work_id, &bytes, max_bytes),
                move |result| {
                    follow_membership(&routes, op, &session_id, &result);
                    let result = mark_not_held(&*answer_service, op, &session_id, entry, result);
                    respond(&query, &key, Some(op), result, signer.as_ref(), Counted::new(metrics.as_deref(), started));
                },
            );
        }
        Ok((op, session_id)) => {
            let result = dispatch_as(&**service, &owner, op, &session_id, &bytes, max_bytes);
            follow_membership(routes, op, &session_id, &result);
            let result = mark_not_held(&**service, op, &session_id, entry, result);
            respond(&query, &key, Some(op), result, signer.as_ref(), Counted::new(metrics.as_deref(), started));
        }
    }
}

/// A call's outcome as the reply carries it: a `NOT_FOUND` of a per-session call whose session
/// this server does not hold is marked `session_unknown` (another server may hold it; see
/// "Owner-routed sessions"), and `session_moved` too when the query came through the session's
/// own queryable (a stale route: the client asks every server).
fn mark_not_held(
    service: &dyn GrlService,
    op: Op,
    session_id: &str,
    entry: Entry,
    result: ServiceResult<Vec<u8>>,
) -> Result<Vec<u8>, Failure> {
    result.map_err(|error| {
        let not_held = op.is_per_session()
            && error.code == StatusCode::NotFound
            && service.holds_session(session_id) == Some(false);
        Failure { error, not_held, moved: not_held && entry == Entry::Session }
    })
}

/// A failed call, whether its session is held elsewhere (if anywhere), and whether it was routed
/// here as the session's owner.
struct Failure {
    error: ServiceError,
    not_held: bool,
    moved: bool,
}

impl From<ServiceError> for Failure {
    fn from(error: ServiceError) -> Self {
        Failure { error, not_held: false, moved: false }
    }
}

/// The identity of an authenticated query and how to sign its replies, or `UNAUTHENTICATED`.
fn authenticate(
    tokens: &TokenStore,
    query: &Query,
    key: &str,
    bytes: &[u8],
) -> ServiceResult<(crate::auth::Identity, Signer)> {
    let parsed = match query.attachment() {
        None => None,
        Some(a) => Some(
            RequestAuth::parse(&a.to_bytes())
                .map_err(|e| ServiceError::new(StatusCode::Unauthenticated, e.to_string()))?,
        ),
    };
    let (who, token) = tokens.authenticate_zenoh(parsed.as_ref(), key, bytes, crate::auth::unix_ms())?;
    let nonce = parsed.map(|p| p.nonce).unwrap_or_default();
    Ok((who, Signer { token: token.to_string(), nonce }))
}

/// The operation and session of a query's key, or `INVALID_ARGUMENT` naming the key.
fn route(key: &str) -> ServiceResult<(Op, String)> {
    if key.contains('*') || key.contains('$') {
        return Err(ServiceError::invalid(format!(
            "key '{}' is a wildcard expression, not an operation; query grl/v1/<op> or grl/v1/sessions/<id>/<op>",
            crate::service::shown_id(key)
        )));
    }
    keys::parse(key).ok_or_else(|| {
        let names = |per_session: bool| -> String {
            let names: Vec<&str> =
                Op::ALL.into_iter().filter(|op| op.is_per_session() == per_session).map(Op::name).collect();
            names.join(", ")
        };
        ServiceError::invalid(format!(
            "unknown key '{}': expected grl/v1/<op> ({}) or grl/v1/sessions/<id>/<op> ({})",
            crate::service::shown_id(key),
            names(false),
            names(true)
        ))
    })
}

/// The query's payload as one contiguous buffer (`None`: the query had none). Its size is bounded
/// by zenoh's receive limit; the request limit is checked by [`dispatch`].
fn payload(query: &Query) -> Option<Vec<u8>> {
    query.payload().map(|p| p.to_bytes().into_owned())
}

/// Where an answered query is counted ([`crate::metrics`]), and when it arrived.
struct Counted<'a> {
    metrics: Option<&'a crate::metrics::RpcMetrics>,
    started: Instant,
}

impl<'a> Counted<'a> {
    fn new(metrics: Option<&'a crate::metrics::RpcMetrics>, started: Instant) -> Self {
        Counted { metrics, started }
    }
}

/// Sends the reply (or the error reply) of one query, with its MAC when `signer` is set (see
/// [`grl_proto::auth`]), and counts it.
fn respond(
    query: &Query,
    key: &str,
    op: Option<Op>,
    result: Result<Vec<u8>, impl Into<Failure>>,
    signer: Option<&Signer>,
    counted: Counted<'_>,
) {
    use zenoh::Wait;
    let result = result.map_err(Into::into);
    if let Some(m) = counted.metrics {
        let code = result.as_ref().map_or_else(|f| f.error.code, |_| StatusCode::Ok);
        m.observe(crate::metrics::Transport::Zenoh, op, code, counted.started.elapsed());
    }
    let sent = match result {
        Ok(bytes) => {
            tracing::debug!(key, op = op.map(Op::name), bytes = bytes.len(), "zenoh query answered");
            let mac = signer.map(|s| wire::reply_attachment(&wire::reply_mac(&s.token, true, &s.nonce, key, &bytes)));
            let reply = query.reply(query.key_expr().clone(), bytes).encoding(Encoding::APPLICATION_PROTOBUF);
            match mac {
                Some(mac) => reply.attachment(mac).wait(),
                None => reply.wait(),
            }
        }
        Err(Failure { error: e, not_held, moved }) => {
            tracing::debug!(key, op = op.map(Op::name), code = %e.code, message = %e.message, not_held, "zenoh query failed");
            let mut bytes = grl_proto::v1::Error { session_unknown: not_held, session_moved: moved, ..e.to_proto() }
                .encode_to_vec();
            if let Some(s) = signer {
                let mac = wire::reply_mac(&s.token, false, &s.nonce, key, &bytes);
                wire::append_error_mac(&mut bytes, &mac);
            }
            query.reply_err(bytes).encoding(Encoding::APPLICATION_PROTOBUF).wait()
        }
    };
    if let Err(e) = sent {
        tracing::warn!(key, error = %e, "cannot send the zenoh reply");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::StatusCode;

    #[test]
    fn default_settings_listen_nowhere_and_make_a_config_once_told_where() {
        let s = ZenohSettings::default();
        assert_eq!(s.mode, "peer");
        assert!(s.listen.is_empty() && s.connect.is_empty(), "{s:?}");
        assert!(!s.multicast_scouting);
        assert_eq!(s.max_message_bytes, 4 * 1024 * 1024);
        assert!(!s.serves(), "nowhere to listen or connect: no Zenoh session");
        assert!(ZenohSettings { connect: vec!["tcp/10.0.0.5:7447".into()], ..s.clone() }.serves());
        assert!(ZenohSettings { multicast_scouting: true, ..s.clone() }.serves());
        assert!(!ZenohSettings { enabled: false, listen: vec!["tcp/127.0.0.1:0".into()], ..s.clone() }.serves());
        let s = ZenohSettings { listen: vec!["tcp/127.0.0.1:7447".into()], ..s };
        assert!(s.serves());
        let c = zenoh_config(&s).unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"peer\"");
        assert_eq!(c.get_json("listen/endpoints").unwrap(), "[\"tcp/127.0.0.1:7447\"]");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(c.get_json("scouting/gossip/enabled").unwrap(), "false");
        // The accept limits reach zenoh (its own defaults are 10 000 ms and 100).
        assert_eq!(c.get_json("transport/unicast/accept_timeout").unwrap(), "3000");
        assert_eq!(c.get_json("transport/unicast/accept_pending").unwrap(), "4096");
        assert_eq!(c.get_json("transport/unicast/max_sessions").unwrap(), "1000");
    }

    #[test]
    fn a_peer_connecting_to_a_router_listens_on_nothing() {
        let s = ZenohSettings { connect: vec!["tcp/10.0.0.5:7447".into()], ..ZenohSettings::default() };
        let c = zenoh_config(&s).unwrap();
        // An explicit empty list: zenoh's own peer default would be tcp/[::]:0, every interface.
        assert_eq!(c.get_json("listen/endpoints").unwrap(), "[]");
        assert_eq!(c.get_json("connect/endpoints").unwrap(), "[\"tcp/10.0.0.5:7447\"]");
    }

    #[test]
    fn bad_settings_are_named() {
        let bad = |f: &dyn Fn(&mut ZenohSettings)| {
            let mut s = ZenohSettings { listen: vec!["tcp/127.0.0.1:7447".into()], ..ZenohSettings::default() };
            f(&mut s);
            match zenoh_config(&s) {
                Err(e @ ZenohError::Settings(_)) => e.to_string(),
                other => panic!("expected a config error, got {other:?}"),
            }
        };
        assert!(bad(&|s| s.mode = "server".into()).contains("'server'"));
        assert!(bad(&|s| s.listen = vec!["udp/127.0.0.1:7447".into()]).contains("protocol 'udp'"));
        assert!(bad(&|s| s.listen = vec!["127.0.0.1:7447".into()]).contains("listen endpoint '127.0.0.1:7447'"));
        assert!(bad(&|s| s.listen = vec!["tcp/127.0.0.1".into()]).contains("<host>:<port>"));
        assert!(bad(&|s| s.listen = vec!["tcp/127.0.0.1:99999".into()]).contains("port '99999'"));
        assert!(bad(&|s| s.connect = vec!["tcp/127.0.0.1:0".into()]).contains("port 0"));
        assert!(bad(&|s| s.connect = vec!["tcp/\"x\":1".into()]).contains("quote"));
        assert!(bad(&|s| s.mode = "client".into()).contains("connect endpoint"));
        assert!(bad(&|s| s.listen.clear()).contains("unreachable"));
        assert!(bad(&|s| s.max_message_bytes = 0).contains("max_message_bytes"));
        assert!(bad(&|s| s.accept_timeout_ms = 50).contains("accept_timeout_ms = 50"));
        assert!(bad(&|s| s.accept_pending = 0).contains("accept_pending"));
        assert!(bad(&|s| s.max_sessions = 0).contains("max_sessions"));
    }

    #[test]
    fn client_mode_and_connect() {
        let s = ZenohSettings {
            mode: "client".into(),
            connect: vec!["tcp/127.0.0.1:7447".into()],
            ..ZenohSettings::default()
        };
        let c = zenoh_config(&s).unwrap();
        assert_eq!(c.get_json("listen/endpoints").unwrap(), "[]");
        assert_eq!(c.get_json("scouting/gossip/enabled").unwrap(), "true");
    }

    #[test]
    fn routes() {
        assert_eq!(route("grl/v1/sessions/s1/act").unwrap(), (Op::Act, "s1".to_string()));
        assert_eq!(route("grl/v1/echo").unwrap(), (Op::Echo, String::new()));
        let e = route("grl/v1/nope").unwrap_err();
        assert_eq!(e.code, StatusCode::InvalidArgument);
        assert!(e.message.contains("'grl/v1/nope'"), "{}", e.message);
        assert!(route("grl/v1/sessions/*/act").unwrap_err().message.contains("wildcard"));
    }
}
