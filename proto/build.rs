//! Generates the gRPC code from `tandem.proto` with protox (a pure-Rust
//! protobuf compiler), so no system `protoc` is needed.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=tandem.proto");
    let fds = protox::compile(["tandem.proto"], ["."])?;
    tonic_prost_build::configure().compile_fds(fds)?;
    Ok(())
}
