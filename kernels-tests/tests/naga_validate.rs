//! Every shader in `shaders/` parses and validates with naga (no GPU needed), and every shader
//! family has its paired files (DESIGN.md §2).

use std::path::Path;

fn shader_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join("shaders")
}

#[test]
fn every_wgsl_file_validates() {
    let mut count = 0;
    for entry in std::fs::read_dir(shader_dir()).expect("shaders/ exists") {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("wgsl") {
            continue;
        }
        let src = std::fs::read_to_string(&path).unwrap();
        let module = naga::front::wgsl::parse_str(&src)
            .unwrap_or_else(|e| panic!("{}: parse error:\n{}", path.display(), e.emit_to_string(&src)));
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all())
            .validate(&module)
            .unwrap_or_else(|e| panic!("{}: validation error:\n{}", path.display(), e.emit_to_string(&src)));
        assert!(
            module.entry_points.iter().any(|e| e.stage == naga::ShaderStage::Compute),
            "{}: no @compute entry point",
            path.display()
        );
        count += 1;
    }
    assert!(count >= 1, "no shaders found in {}", shader_dir().display());
}

#[test]
fn every_family_is_paired_by_name() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut missing = Vec::new();
    for entry in std::fs::read_dir(shader_dir()).unwrap() {
        let path = entry.unwrap().path();
        let Some(stem) = path.file_stem().and_then(|s| s.to_str()) else { continue };
        if path.extension().and_then(|e| e.to_str()) != Some("wgsl") {
            continue;
        }
        let family = stem.strip_suffix("_backward").unwrap_or(stem);
        for want in [
            format!("src/backend/cpu/{family}.rs"),
            format!("src/backend/gpu/{family}.rs"),
            format!("src/ops/{family}.rs"),
            format!("kernels-tests/tests/{family}.rs"),
            format!("benches/kernels/{family}.rs"),
        ] {
            if !root.join(&want).exists() {
                missing.push(format!("{stem}.wgsl: no {want}"));
            }
        }
    }
    assert!(missing.is_empty(), "unpaired kernel families:\n{}", missing.join("\n"));
}
