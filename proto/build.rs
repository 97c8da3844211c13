//! Compiles `grl/v1/*.proto` with protox (pure Rust, no system `protoc`), generates the prost
//! messages and the tonic service, and writes the encoded FileDescriptorSet to
//! `$OUT_DIR/grl_descriptor.bin` (for gRPC reflection and MCAP schemas).

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["grl/v1/grl.proto"];
    for p in protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["."])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("grl_descriptor.bin"), fds.encode_to_vec())?;
    // No transport code (`connect`): the client builds its own `Channel`, and this crate need not
    // pull tonic's transport.
    tonic_prost_build::configure().build_client(true).build_server(true).build_transport(false).compile_fds(fds)?;
    Ok(())
}
