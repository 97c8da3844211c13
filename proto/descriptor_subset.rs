// The parts of google/protobuf/descriptor.proto that the RPC list needs, with the custom option
// `(grl.v1.rpc)`'s field (prost keeps the fields it knows and skips the rest). Included by
// build.rs, which generates `for_each_rpc!` from them, and by `src/rpc.rs`'s test, which reads
// the compiled descriptor back with them.

#[derive(Clone, PartialEq, Message)]
struct FileDescriptorSet {
    #[prost(message, repeated, tag = "1")]
    file: Vec<FileDescriptorProto>,
}
#[derive(Clone, PartialEq, Message)]
struct FileDescriptorProto {
    #[prost(string, tag = "2")]
    package: String,
    #[prost(message, repeated, tag = "6")]
    service: Vec<ServiceDescriptorProto>,
    #[prost(message, optional, tag = "9")]
    source_code_info: Option<SourceCodeInfo>,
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
    #[prost(message, optional, tag = "4")]
    options: Option<MethodOptions>,
}
#[derive(Clone, PartialEq, Message)]
struct MethodOptions {
    /// 0 IDEMPOTENCY_UNKNOWN, 1 NO_SIDE_EFFECTS, 2 IDEMPOTENT.
    #[prost(int32, tag = "34")]
    idempotency_level: i32,
    /// `(grl.v1.rpc)`: the extension number grl.proto gives it.
    #[prost(message, optional, tag = "51730")]
    rpc: Option<RpcRules>,
}
#[derive(Clone, PartialEq, Message)]
struct RpcRules {
    #[prost(int32, tag = "1")]
    role: i32,
    #[prost(bool, tag = "2")]
    per_session: bool,
    #[prost(bool, tag = "3")]
    blocking: bool,
    #[prost(string, tag = "4")]
    role_reason: String,
}
#[derive(Clone, PartialEq, Message)]
struct SourceCodeInfo {
    #[prost(message, repeated, tag = "1")]
    location: Vec<Location>,
}
#[derive(Clone, PartialEq, Message)]
struct Location {
    #[prost(int32, repeated, tag = "1")]
    path: Vec<i32>,
    #[prost(string, optional, tag = "3")]
    leading_comments: Option<String>,
}
