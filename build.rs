//! Generates the gRPC code of `proto/advice/v1/advice.proto` with tonic-prost-build, using the
//! protoc shipped by `protoc-bin-vendored` (no system protoc is needed), and writes the file
//! descriptor set that the reflection service serves.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=proto/advice/v1/advice.proto");
    let protoc = protoc_bin_vendored::protoc_bin_path()?;
    // prost-build runs the protoc named by PROTOC.
    std::env::set_var("PROTOC", protoc);
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .emit_rerun_if_changed(false)
        .file_descriptor_set_path(out_dir.join("advice_v1_descriptor.bin"))
        .compile_protos(&["proto/advice/v1/advice.proto"], &["proto"])?;
    Ok(())
}
