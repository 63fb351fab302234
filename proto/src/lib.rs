//! Wire types of the `magail.v1` gRPC protocol.
//!
//! The protocol itself (`proto/magail.proto`, compiled with `protox` so no system `protoc` is
//! needed) arrives with the service work (issue #5). Until then this crate deliberately exports
//! nothing: no type here pretends to be a wire message.
