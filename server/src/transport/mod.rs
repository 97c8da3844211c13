//! Transport adapters over one [`GrlService`]: gRPC (tonic), Zenoh (queryables), and the
//! byte-level [`dispatch`] that both Zenoh and tests use.

use crate::service::{GrlService, ServiceError, ServiceResult};
use grl_proto::keys::Op;
use prost::Message;

pub mod grpc;
pub mod zenoh;

pub use grl_proto::DEFAULT_MAX_MESSAGE_BYTES;

fn decode<M: Message + Default>(op: Op, bytes: &[u8]) -> ServiceResult<M> {
    M::decode(bytes).map_err(|e| ServiceError::invalid(format!("{}: malformed request bytes: {e}", op.name())))
}

/// Decodes a request for `op`, calls the service, and encodes the response. `session_id` (from a
/// per-session key) must match the request's own `session_id` when both are set; an empty request
/// id is filled from the key.
pub fn dispatch(
    service: &dyn GrlService,
    op: Op,
    session_id: &str,
    bytes: &[u8],
    max_bytes: usize,
) -> ServiceResult<Vec<u8>> {
    if bytes.len() > max_bytes {
        return Err(ServiceError::new(
            crate::service::Code::ResourceExhausted,
            format!("{}: request of {} bytes exceeds the limit of {max_bytes}", op.name(), bytes.len()),
        ));
    }
    let check_id = |id: &mut String| -> ServiceResult<()> {
        if id.is_empty() {
            *id = session_id.to_string();
        } else if !session_id.is_empty() && id != session_id {
            return Err(ServiceError::invalid(format!(
                "session_id '{id}' in the request does not match the key's session '{session_id}'"
            )));
        }
        Ok(())
    };
    Ok(match op {
        Op::CreateSession => service.create_session(decode(op, bytes)?)?.encode_to_vec(),
        Op::GetSession => {
            let mut r: grl_proto::v1::GetSessionRequest = decode(op, bytes)?;
            check_id(&mut r.session_id)?;
            service.get_session(r)?.encode_to_vec()
        }
        Op::ListSessions => service.list_sessions(decode(op, bytes)?)?.encode_to_vec(),
        Op::CloseSession => {
            let mut r: grl_proto::v1::CloseSessionRequest = decode(op, bytes)?;
            check_id(&mut r.session_id)?;
            service.close_session(r)?.encode_to_vec()
        }
        Op::Act => {
            let mut r: grl_proto::v1::ActRequest = decode(op, bytes)?;
            check_id(&mut r.session_id)?;
            service.act(r)?.encode_to_vec()
        }
        Op::ActBatch => service.act_batch(decode(op, bytes)?)?.encode_to_vec(),
        Op::ReportReturn => {
            let mut r: grl_proto::v1::ReportReturnRequest = decode(op, bytes)?;
            check_id(&mut r.session_id)?;
            service.report_return(r)?.encode_to_vec()
        }
        Op::Checkpoint => service.checkpoint(decode(op, bytes)?)?.encode_to_vec(),
        Op::Echo => service.echo(decode(op, bytes)?)?.encode_to_vec(),
    })
}
