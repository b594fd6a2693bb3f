//! 1. Generates the Rust message types from the ROS 2 interface files (see src/protocol/msgs/codegen.rs).
//! 2. Embeds every file under `data/` (city, scenarios, shipped policies) with its SHA-256, so an
//!    installed binary runs from any directory (see `ridematch::data::resolve_data_dir`).
//! 3. With the `rl` feature, embeds libtorch's directory as an rpath so the binaries and tests run
//!    without LD_LIBRARY_PATH (torch-sys tells dependents where it linked libtorch from).
#[path = "src/protocol/msgs/codegen.rs"]
mod msggen;

use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// Files under `dir`, relative paths sorted, hidden files skipped.
fn data_files(dir: &Path, rel: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir.join(rel))
        .unwrap_or_else(|e| panic!("{}: {e}", dir.join(rel).display()))
        .filter_map(|e| e.ok())
        .collect();
    entries.sort_by_key(|e| e.file_name());
    for e in entries {
        let name = e.file_name();
        if name.to_string_lossy().starts_with('.') {
            continue;
        }
        let path = rel.join(&name);
        if e.file_type().map(|t| t.is_dir()).unwrap_or(false) {
            data_files(dir, &path, out);
        } else {
            out.push(path);
        }
    }
}

/// `embedded_data.rs`: `FILES` (relative path, bytes) and `DIGEST` (SHA-256 over paths and bytes).
fn embed_data(root: &Path, out_dir: &Path) {
    println!("cargo:rerun-if-changed=data");
    let dir = root.join("data");
    let mut files = Vec::new();
    data_files(&dir, Path::new(""), &mut files);
    let mut digest = Sha256::new();
    let mut code = String::from("pub static FILES: &[(&str, &[u8])] = &[\n");
    for rel in &files {
        let rel_str = rel.to_str().expect("data file names are UTF-8");
        let bytes = std::fs::read(dir.join(rel)).expect("read data file");
        digest.update((rel_str.len() as u64).to_le_bytes());
        digest.update(rel_str.as_bytes());
        digest.update((bytes.len() as u64).to_le_bytes());
        digest.update(&bytes);
        code += &format!("    ({rel_str:?}, include_bytes!({:?})),\n", dir.join(rel));
    }
    let hex: String = digest
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    code += &format!("];\npub const DIGEST: &str = {hex:?};\n");
    std::fs::write(out_dir.join("embedded_data.rs"), code).expect("write embedded_data.rs");
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    println!("cargo:rerun-if-changed=msg");
    println!("cargo:rerun-if-changed=src/protocol/msgs/std");
    println!("cargo:rerun-if-changed=src/protocol/msgs/codegen.rs");
    let mut interfaces =
        msggen::read_package("ridematch_msgs", &root.join("msg")).unwrap_or_else(|e| panic!("{e}"));
    let std_dir = root.join("src/protocol/msgs/std");
    let mut packages: Vec<_> = std::fs::read_dir(&std_dir)
        .expect("src/protocol/msgs/std")
        .filter_map(|e| e.ok())
        .collect();
    packages.sort_by_key(|e| e.file_name());
    for p in packages {
        let name = p.file_name().to_string_lossy().to_string();
        interfaces.extend(msggen::read_package(&name, &p.path()).unwrap_or_else(|e| panic!("{e}")));
    }
    let code = msggen::generate(&interfaces).unwrap_or_else(|e| panic!("{e}"));
    let out_dir = PathBuf::from(std::env::var("OUT_DIR").unwrap());
    std::fs::write(out_dir.join("msgs.rs"), code).expect("write generated messages");
    embed_data(root, &out_dir);

    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Ok(dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
