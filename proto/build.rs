//! Compiles `proto/piggyback/v1/*.proto` with protox (pure Rust, no system `protoc`) and prost.
//! The FileDescriptorSet is also written to `$OUT_DIR/piggyback_v1.fds`: it is the schema that
//! every MCAP channel of ours carries, so the recording decodes with no `.proto` at hand.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let files = ["piggyback/v1/piggyback.proto"];
    for f in files {
        println!("cargo:rerun-if-changed=proto/{f}");
    }
    let fds = protox::compile(files, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(out.join("piggyback_v1.fds"), prost::Message::encode_to_vec(&fds))?;
    prost_build::Config::new()
        .enable_type_names()
        .type_name_domain(["."], "type.googleapis.com")
        .compile_fds(fds)?;
    Ok(())
}
