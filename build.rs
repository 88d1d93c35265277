//! Compiles a frozen copy of the first released schema
//! (tests/fixtures/fusionloc-v1-2026-12.proto) into `$OUT_DIR/compat/` with
//! protox and prost, so a test can decode today's replies with yesterday's
//! generated code. (Today's schema is compiled by `crates/wire`.)

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let compat = "tests/fixtures/fusionloc-v1-2026-12.proto";
    println!("cargo:rerun-if-changed={compat}");
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?).join("compat");
    std::fs::create_dir_all(&out)?;
    let fds = protox::compile(["fusionloc-v1-2026-12.proto"], ["tests/fixtures"])?;
    prost_build::Config::new().out_dir(&out).compile_fds(fds)?;
    Ok(())
}
