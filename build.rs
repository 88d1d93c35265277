//! Compiles proto/fusionloc.proto with protox (pure Rust, no protoc) and prost.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/fusionloc.proto");
    let fds = protox::compile(["proto/fusionloc.proto"], ["proto"])?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
