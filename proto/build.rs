//! Compiles `dvac/v1/*.proto` with protox (a pure-Rust protobuf compiler, so no system `protoc`
//! is needed) and generates the prost messages and tonic client and server.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["dvac/v1/learner.proto"];
    for proto in protos {
        println!("cargo:rerun-if-changed={proto}");
    }
    let descriptors = protox::compile(protos, ["."])?;
    // Our codec: prost's, with decode errors typed (see src/codec.rs).
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .codec_path("crate::codec::TypedCodec")
        .compile_fds(descriptors)?;
    Ok(())
}
