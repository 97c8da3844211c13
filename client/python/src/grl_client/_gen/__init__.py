"""Generated protobuf and gRPC code of grl.v1 (do not edit; see client/python/tools/codegen.py)."""
