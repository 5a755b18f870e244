"""Generated protobuf and gRPC stubs for protos/replay/v1/replay.proto."""
