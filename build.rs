//! 1. Generates the Rust message types from the ROS 2 interface files (see src/msgs/codegen.rs).
//! 2. With the `rl` feature, embeds libtorch's directory as an rpath so the binaries and tests run
//!    without LD_LIBRARY_PATH (torch-sys tells dependents where it linked libtorch from).
#[path = "src/msgs/codegen.rs"]
mod msggen;

use std::path::Path;

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    println!("cargo:rerun-if-changed=msg");
    println!("cargo:rerun-if-changed=src/msgs/std");
    println!("cargo:rerun-if-changed=src/msgs/codegen.rs");
    let mut interfaces =
        msggen::read_package("ridematch_msgs", &root.join("msg")).unwrap_or_else(|e| panic!("{e}"));
    let std_dir = root.join("src/msgs/std");
    let mut packages: Vec<_> = std::fs::read_dir(&std_dir)
        .expect("src/msgs/std")
        .filter_map(|e| e.ok())
        .collect();
    packages.sort_by_key(|e| e.file_name());
    for p in packages {
        let name = p.file_name().to_string_lossy().to_string();
        interfaces.extend(msggen::read_package(&name, &p.path()).unwrap_or_else(|e| panic!("{e}")));
    }
    let code = msggen::generate(&interfaces).unwrap_or_else(|e| panic!("{e}"));
    let out = Path::new(&std::env::var("OUT_DIR").unwrap()).join("msgs.rs");
    std::fs::write(out, code).expect("write generated messages");

    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
