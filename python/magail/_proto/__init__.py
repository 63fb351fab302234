"""gRPC stubs generated from proto/magail.proto by python/gen_proto.py; do not edit."""
