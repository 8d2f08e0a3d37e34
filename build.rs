//! Build script: with the `sim` feature, bake an rpath to the fetched libmujoco into every
//! binary, test and example, so they run without LD_LIBRARY_PATH (see scripts/fetch_mujoco.sh).

use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if std::env::var_os("CARGO_FEATURE_SIM").is_none() {
        return;
    }
    // Same folder mujoco-rs links against; .cargo/config.toml sets it (absolute via relative=true).
    let dir = match std::env::var_os("MUJOCO_DYNAMIC_LINK_DIR") {
        Some(d) => PathBuf::from(d),
        None => {
            let root = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_default());
            root.join("third_party").join("mujoco").join("lib")
        }
    };
    if !dir.join("libmujoco.so").exists() {
        println!(
            "cargo:warning=libmujoco.so not found in {}; run scripts/fetch_mujoco.sh (make setup)",
            dir.display()
        );
    }
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
}
