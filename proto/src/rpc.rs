//! The one list of the service's RPCs, for code that needs a piece per RPC (the client and
//! service traits, the gRPC adapter, the Zenoh keys and dispatch, the in-process forwarding).
//!
//! [`for_each_rpc!`](crate::for_each_rpc) calls the macro it is given once with every RPC of
//! `grl.v1.GrlService` (the proto file is the source; a test checks the list against the
//! descriptor), one entry per RPC:
//!
//! ```text
//! /// doc
//! method(RequestType) -> ResponseType, OpVariant, "zenoh_key_segment", scope, run;
//! ```
//!
//! - `scope`: `session` when the call names one session (Zenoh key
//!   `grl/v1/sessions/<id>/<op>`), else `global` (`grl/v1/<op>`);
//! - `run`: `blocking` when the call may wait for the disk (a transport runs it on a blocking
//!   thread), else `inline` (microseconds of CPU under a session lock).
//!
//! Request and response types are named unqualified: the expanding module imports
//! `grl_proto::v1::*` (or the types it uses).

/// Calls `$callback! { … }` with every RPC (see the [module docs](crate::rpc)).
#[macro_export]
macro_rules! for_each_rpc {
    ($callback:ident) => {
        $callback! {
            /// `CreateSession`: a new session from its spec.
            create_session(CreateSessionRequest) -> CreateSessionResponse, CreateSession, "create_session", global, inline;
            /// `GetSession`: one session's info.
            get_session(GetSessionRequest) -> GetSessionResponse, GetSession, "get_session", session, inline;
            /// `ListSessions`: every session's info.
            list_sessions(ListSessionsRequest) -> ListSessionsResponse, ListSessions, "list_sessions", global, inline;
            /// `CloseSession`: drops a session's state (it stays in the recording).
            close_session(CloseSessionRequest) -> CloseSessionResponse, CloseSession, "close_session", session, inline;
            /// `Act`: one step of one episode.
            act(ActRequest) -> ActResponse, Act, "act", session, inline;
            /// `ActBatch`: several returns and steps in one round trip, one result each.
            act_batch(ActBatchRequest) -> ActBatchResponse, ActBatch, "act_batch", global, inline;
            /// `ReportReturn`: closes an episode with its return.
            report_return(ReportReturnRequest) -> ReportReturnResponse, ReportReturn, "report_return", session, inline;
            /// `Checkpoint`: writes every session's state to the checkpoint file.
            checkpoint(CheckpointRequest) -> CheckpointResponse, Checkpoint, "checkpoint", global, blocking;
            /// `Echo`: returns the payload (the benchmark floor).
            echo(EchoRequest) -> EchoResponse, Echo, "echo", global, inline;
            /// `RecordSteps`: steps a client mapped itself, recorded as if they had been Acts.
            record_steps(RecordStepsRequest) -> RecordStepsResponse, RecordSteps, "record_steps", session, inline;
        }
    };
}

#[cfg(test)]
mod tests {
    use prost::Message;

    macro_rules! names {
        ($($(#[$doc:meta])* $name:ident($req:ident) -> $resp:ident, $op:ident, $key:literal, $scope:ident, $run:ident;)*) => {
            vec![$((stringify!($op), stringify!($req), stringify!($resp))),*]
        };
    }

    #[test]
    fn the_list_is_the_proto_service() {
        let fds = prost_types_free_descriptor();
        let listed: Vec<(&str, &str, &str)> = crate::for_each_rpc!(names);
        assert_eq!(
            fds,
            listed.iter().map(|(a, b, c)| (a.to_string(), b.to_string(), c.to_string())).collect::<Vec<_>>()
        );
    }

    /// The service's methods `(name, input, output)` read from the encoded descriptor set with
    /// a minimal hand-written decoder of the three descriptor messages involved.
    fn prost_types_free_descriptor() -> Vec<(String, String, String)> {
        #[derive(Clone, PartialEq, Message)]
        struct FileDescriptorSet {
            #[prost(message, repeated, tag = "1")]
            file: Vec<FileDescriptorProto>,
        }
        #[derive(Clone, PartialEq, Message)]
        struct FileDescriptorProto {
            #[prost(message, repeated, tag = "6")]
            service: Vec<ServiceDescriptorProto>,
        }
        #[derive(Clone, PartialEq, Message)]
        struct ServiceDescriptorProto {
            #[prost(string, tag = "1")]
            name: String,
            #[prost(message, repeated, tag = "2")]
            method: Vec<MethodDescriptorProto>,
        }
        #[derive(Clone, PartialEq, Message)]
        struct MethodDescriptorProto {
            #[prost(string, tag = "1")]
            name: String,
            #[prost(string, tag = "2")]
            input_type: String,
            #[prost(string, tag = "3")]
            output_type: String,
        }
        let set = FileDescriptorSet::decode(crate::FILE_DESCRIPTOR_SET).expect("descriptor set");
        let service = set
            .file
            .iter()
            .flat_map(|f| &f.service)
            .find(|s| s.name == "GrlService")
            .expect("grl.v1.GrlService in the descriptor set");
        let short = |t: &str| t.rsplit('.').next().unwrap_or_default().to_string();
        service.method.iter().map(|m| (m.name.clone(), short(&m.input_type), short(&m.output_type))).collect()
    }
}
