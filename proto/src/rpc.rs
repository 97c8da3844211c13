//! The one list of the service's RPCs, for code that needs a piece per RPC (the client and
//! service traits, the gRPC adapter, the Zenoh keys and dispatch, the in-process forwarding,
//! authorization, the retry rules).
//!
//! [`for_each_rpc!`](crate::for_each_rpc) calls the macro it is given once with every RPC of
//! `grl.v1.GrlService`. It is **generated** by `proto/build.rs` from the proto: the methods in
//! their order, their leading comments, and their options — protobuf's `idempotency_level` and
//! the project's `(grl.v1.rpc)` (`RpcRules`: role, per_session, blocking). One entry per RPC:
//!
//! ```text
//! /// doc
//! method(RequestType) -> ResponseType, OpVariant, "zenoh_key_segment", scope, run, role, retry;
//! ```
//!
//! - `scope`: `session` when the call names one session (Zenoh key
//!   `grl/v1/sessions/<id>/<op>`), else `global` (`grl/v1/<op>`);
//! - `run`: `blocking` when the call may wait for the disk (a transport runs it on a blocking
//!   thread), else `inline` (microseconds of CPU under a session lock);
//! - `role`: `worker` or `admin`, the least role that may call it when authentication is on;
//! - `retry`: `idempotent` / `no_side_effects` (retried after a transport error: doing it twice
//!   is harmless) or `refused_only` (`IDEMPOTENCY_UNKNOWN`: retried only after `UNAVAILABLE`).
//!
//! Request and response types are named unqualified: the expanding module imports
//! `grl_proto::v1::*` (or the types it uses).

include!(concat!(env!("OUT_DIR"), "/rpc_list.rs"));

#[cfg(test)]
mod tests {
    use prost::Message;

    macro_rules! names {
        ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident, $role:ident, $retry:ident;)*) => {
            vec![$((stringify!($op), stringify!($req), stringify!($resp))),*]
        };
    }

    #[test]
    fn the_list_is_the_proto_service() {
        let fds = prost_types_free_descriptor();
        let listed: Vec<(&str, &str, &str)> = for_each_rpc!(names);
        assert_eq!(
            fds,
            listed.iter().map(|(a, b, c)| (a.to_string(), b.to_string(), c.to_string())).collect::<Vec<_>>()
        );
    }

    include!("../descriptor_subset.rs");

    /// The service's methods `(name, input, output)` read from the encoded descriptor set with
    /// the minimal descriptor decoder build.rs uses.
    fn prost_types_free_descriptor() -> Vec<(String, String, String)> {
        let set = FileDescriptorSet::decode(crate::FILE_DESCRIPTOR_SET).expect("descriptor set");
        let service = set
            .file
            .iter()
            .filter(|f| f.package == "grl.v1")
            .flat_map(|f| &f.service)
            .find(|s| s.name == "GrlService")
            .expect("grl.v1.GrlService in the descriptor set");
        let short = |t: &str| t.rsplit('.').next().unwrap_or_default().to_string();
        service.method.iter().map(|m| (m.name.clone(), short(&m.input_type), short(&m.output_type))).collect()
    }
}
