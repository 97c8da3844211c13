//! Transport adapters over one [`GrlService`]: gRPC (tonic), Zenoh (queryables), and the
//! byte-level [`dispatch`] that both Zenoh and tests use.

use crate::service::{GrlService, ServiceError, ServiceResult, StatusCode};
use grl_proto::keys::Op;
use prost::Message;
use std::sync::Arc;

pub mod accept;
pub mod grpc;
pub mod grpc_guard;
#[cfg(feature = "zenoh")]
pub mod zenoh;
#[cfg(feature = "zenoh")]
pub mod zenoh_routes;
mod zenoh_settings;

pub use zenoh_settings::{ZenohError, ZenohSettings, ZenohTlsSettings};

pub use grl_proto::DEFAULT_MAX_MESSAGE_BYTES;

/// What a transport serves: the service, the pool its calls run on ([`crate::pool`]), which
/// the app owns and hands to every transport of the server (`crate::app::start`), and the
/// counters every answered call goes into ([`crate::metrics`]). Without a pool the calls run
/// where they arrive: only for test services, whose calls are cheap.
#[derive(Clone)]
pub struct Served {
    /// The service every call goes to.
    pub service: Arc<dyn GrlService>,
    /// Where the calls run (`None`: on the transport's own thread).
    pub pool: Option<Arc<crate::pool::ServicePool>>,
    /// Where each answered call is counted (`None`: the metrics endpoint is off).
    pub metrics: Option<Arc<crate::metrics::RpcMetrics>>,
}

impl Served {
    /// `service`, its calls run on `pool`.
    #[must_use]
    pub fn on_pool(service: Arc<dyn GrlService>, pool: Arc<crate::pool::ServicePool>) -> Served {
        Served { service, pool: Some(pool), metrics: None }
    }

    /// These calls counted in `metrics` too.
    #[must_use]
    pub fn with_metrics(mut self, metrics: Option<Arc<crate::metrics::RpcMetrics>>) -> Served {
        self.metrics = metrics;
        self
    }
}

impl From<Arc<dyn GrlService>> for Served {
    /// A service whose calls run where they arrive (no pool).
    fn from(service: Arc<dyn GrlService>) -> Served {
        Served { service, pool: None, metrics: None }
    }
}

impl<S: GrlService> From<Arc<S>> for Served {
    /// A service whose calls run where they arrive (no pool).
    fn from(service: Arc<S>) -> Served {
        Served { service, pool: None, metrics: None }
    }
}

/// Decodes the request of `op` once [`crate::wire::check_request`] has bounded what decoding it
/// costs (the service's limits, or the defaults).
fn decode<M: Message + Default>(service: &dyn GrlService, op: Op, bytes: &[u8]) -> ServiceResult<M> {
    let defaults;
    let limits = match service.limits() {
        Some(l) => l,
        None => {
            defaults = crate::limits::Limits::default();
            &defaults
        }
    };
    crate::wire::check_request(op, bytes, limits)?;
    M::decode(bytes).map_err(|e| ServiceError::invalid(format!("{}: malformed request bytes: {e}", op.name())))
}

/// How long the encoded request `bytes` of `op` may wait for a candidate: an `Act` start's
/// `wait_ms` capped by the service's limits ([`crate::waiting::wait_of`]); zero for every other
/// call and for bytes that do not decode (the call itself then answers why).
#[must_use]
pub fn start_wait_of(service: &dyn GrlService, op: Op, bytes: &[u8], max_bytes: usize) -> std::time::Duration {
    if op != Op::Act || bytes.len() > max_bytes {
        return std::time::Duration::ZERO;
    }
    match decode::<grl_proto::v1::ActRequest>(service, op, bytes) {
        Ok(req) => crate::waiting::wait_of(&req, service.limits().unwrap_or(&crate::limits::Limits::DEFAULT)),
        Err(_) => std::time::Duration::ZERO,
    }
}

/// Decodes a request for `op`, calls the service, and encodes the response. `session_id` (from a
/// per-session key) must match the request's own `session_id` when both are set; an empty request
/// id is filled from the key. (`dispatch_as` with no owner.)
pub fn dispatch(
    service: &dyn GrlService,
    op: Op,
    session_id: &str,
    bytes: &[u8],
    max_bytes: usize,
) -> ServiceResult<Vec<u8>> {
    dispatch_as(service, "", op, session_id, bytes, max_bytes)
}

/// Calls one service method; `CreateSession` on behalf of `owner`; `ActBatch` with its items'
/// `NOT_FOUND`s marked where the service does not hold their session ([`act_batch_marked`]).
macro_rules! call_as {
    (create_session, $service:expr, $owner:expr, $req:expr) => {
        $service.create_session_for($owner, $req)
    };
    (act_batch, $service:expr, $owner:expr, $req:expr) => {{
        let _ = $owner;
        $crate::transport::act_batch_marked(&*$service, $req)
    }};
    ($name:ident, $service:expr, $owner:expr, $req:expr) => {{
        let _ = $owner;
        $service.$name($req)
    }};
}
pub(crate) use call_as;

/// `ActBatch`, with every item's `NOT_FOUND` about a session that `service` does not hold marked
/// `Error.session_unknown`, as the Zenoh transport marks a per-session call's: over Zenoh a batch
/// reaches every server, and a client that saw an item's session held and gets only such
/// answers for it knows the holder did not answer.
///
/// # Errors
/// The service's error for the whole batch.
pub fn act_batch_marked(
    service: &dyn GrlService,
    req: grl_proto::v1::ActBatchRequest,
) -> ServiceResult<grl_proto::v1::ActBatchResponse> {
    use grl_proto::v1::{act_result, return_result};
    let act_ids: Vec<String> = req.requests.iter().map(|r| r.session_id.clone()).collect();
    let return_ids: Vec<String> = req.returns.iter().map(|r| r.session_id.clone()).collect();
    let mut resp = service.act_batch(req)?;
    let mark = |id: &str, e: &mut grl_proto::v1::Error| {
        if e.status_code() == StatusCode::NotFound && service.holds_session(id) == Some(false) {
            e.session_unknown = true;
        }
    };
    for (r, id) in resp.results.iter_mut().zip(&act_ids) {
        if let Some(act_result::Result::Error(e)) = &mut r.result {
            mark(id, e);
        }
    }
    for (r, id) in resp.returns.iter_mut().zip(&return_ids) {
        if let Some(return_result::Result::Error(e)) = &mut r.result {
            mark(id, e);
        }
    }
    Ok(resp)
}

/// As [`dispatch`], with `CreateSession` made on behalf of `owner` (the authenticated caller's
/// name; `""` without authentication).
pub fn dispatch_as(
    service: &dyn GrlService,
    owner: &str,
    op: Op,
    session_id: &str,
    bytes: &[u8],
    max_bytes: usize,
) -> ServiceResult<Vec<u8>> {
    if bytes.len() > max_bytes {
        return Err(ServiceError::new(
            StatusCode::ResourceExhausted,
            format!("{}: request of {} bytes exceeds the limit of {max_bytes}", op.name(), bytes.len()),
        ));
    }
    let check_id = |id: &mut String| -> ServiceResult<()> {
        if id.is_empty() {
            *id = session_id.to_string();
        } else if !session_id.is_empty() && id != session_id {
            return Err(ServiceError::invalid(format!(
                "session_id '{}' in the request does not match the key's session '{}'",
                crate::service::shown_id(id),
                crate::service::shown_id(session_id)
            )));
        }
        Ok(())
    };
    macro_rules! dispatch_op {
        ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
            match op {
                $(Op::$op => {
                    #[allow(unused_mut)]
                    let mut r: grl_proto::v1::$req = decode(service, op, bytes)?;
                    check_scope!($scope, r, check_id);
                    call_as!($name, service, owner, r)?.encode_to_vec()
                })*
            }
        };
    }
    // Per-session requests carry the key's session id (checked or filled in).
    macro_rules! check_scope {
        (session, $r:ident, $check:ident) => {
            $check(&mut $r.session_id)?
        };
        (global, $r:ident, $check:ident) => {};
    }
    Ok(grl_proto::for_each_rpc!(dispatch_op))
}
