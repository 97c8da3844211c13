"""Generated protobuf and gRPC code of grl.v1 (do not edit; see grl_client.codegen)."""
