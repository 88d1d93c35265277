//! Compiles proto/fusionloc.proto with protox (pure Rust, no protoc) and prost.
//! Also compiles a frozen copy of the first released schema
//! (tests/fixtures/fusionloc-v1-2026-12.proto) into `$OUT_DIR/compat/`, so a
//! test can decode today's replies with yesterday's generated code.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/fusionloc.proto");
    let fds = protox::compile(["proto/fusionloc.proto"], ["proto"])?;
    prost_build::Config::new().compile_fds(fds)?;

    let compat = "tests/fixtures/fusionloc-v1-2026-12.proto";
    println!("cargo:rerun-if-changed={compat}");
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?).join("compat");
    std::fs::create_dir_all(&out)?;
    let fds = protox::compile(["fusionloc-v1-2026-12.proto"], ["tests/fixtures"])?;
    prost_build::Config::new().out_dir(&out).compile_fds(fds)?;
    Ok(())
}
