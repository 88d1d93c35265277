//! Compiles the protocol (`proto/fusionloc.proto` at the workspace root)
//! with protox (pure Rust, no protoc) and prost.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "../../proto";
    println!("cargo:rerun-if-changed={proto}/fusionloc.proto");
    let fds = protox::compile([format!("{proto}/fusionloc.proto")], [proto])?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
