//! Compiles the .proto files with protox (pure Rust, no system protoc) and generates tonic code.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["proto/cogmap/v1/env.proto", "proto/cogmap/v1/learner.proto"];
    for p in &protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("cogmap_descriptor.bin"), prost::Message::encode_to_vec(&fds))?;
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        // chunk and weight payloads are large: `Bytes` lets them be sliced out of the receive buffer
        .bytes(".cogmap.v1.ChunkMessage.payload")
        .bytes(".cogmap.v1.WeightsMessage.data")
        .compile_fds(fds)?;
    Ok(())
}
