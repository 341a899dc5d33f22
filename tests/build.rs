//! Generates a `dvac.v1` client from `proto/dvac/v1/learner.proto` alone (protox, no system
//! `protoc`), independent of the product's `dvac-proto` crate.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "../proto/dvac/v1/learner.proto";
    println!("cargo:rerun-if-changed={proto}");
    let descriptors = protox::compile(["dvac/v1/learner.proto"], ["../proto"])?;
    tonic_prost_build::configure().build_client(true).build_server(false).compile_fds(descriptors)?;
    Ok(())
}
