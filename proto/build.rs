//! Compiles `magail.proto` without a system `protoc`: `protox` parses it into a
//! `FileDescriptorSet` in pure Rust, `tonic-prost-build` generates messages, client and server
//! from that set, and the encoded set is written beside them for gRPC reflection.

use std::path::PathBuf;

use prost::Message as _;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let manifest_dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    let proto = manifest_dir.join("magail.proto");
    println!("cargo:rerun-if-changed={}", proto.display());
    println!("cargo:rerun-if-changed=build.rs");

    let fds = protox::compile([&proto], [&manifest_dir])?;
    std::fs::write(out_dir.join("magail_descriptor.bin"), fds.encode_to_vec())?;

    tonic_prost_build::configure()
        // The learner and actor build their own `Endpoint`/`Channel` (TLS, timeouts, backoff),
        // so the generated `connect` helper, and with it tonic's transport, is not needed here.
        .build_transport(false)
        // Snapshot chunks are sliced out of one shared buffer and cloned per actor: `Bytes`
        // makes both free.
        .bytes(".magail.v1.SnapshotChunk.data")
        .emit_rerun_if_changed(false)
        .compile_fds(fds)?;
    Ok(())
}
