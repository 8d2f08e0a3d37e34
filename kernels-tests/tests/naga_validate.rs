//! Every shader in `shaders/`, joined with its prelude, parses and validates with naga (no GPU
//! needed); every uniform struct matches its Rust twin; every shader family has its paired files.

use fpvnet::backend::gpu;

fn shader_dir() -> std::path::PathBuf {
    kernels_tests::repo_root().join("shaders")
}

fn parse_and_validate(name: &str, src: &str) -> naga::Module {
    let module = naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{name}.wgsl (joined with its prelude): parse error:\n{}", e.emit_to_string(src)));
    naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::all())
        .validate(&module)
        .unwrap_or_else(|e| panic!("{name}.wgsl (joined with its prelude): validation error:\n{}", e.emit_to_string(src)));
    module
}

/// Every shader file is registered with the backend, and its source joined with the prelude (what
/// the pipeline cache compiles) parses and validates and has a compute entry point.
#[test]
fn every_joined_shader_validates() {
    let registered: Vec<&str> = gpu::shaders().iter().map(|s| s.name).collect();
    let mut count = 0;
    for entry in std::fs::read_dir(shader_dir()).expect("shaders/ exists") {
        let path = entry.unwrap().path();
        if path.extension().and_then(|e| e.to_str()) != Some("wgsl") {
            continue;
        }
        let stem = path.file_stem().unwrap().to_str().unwrap();
        assert!(registered.contains(&stem), "{}: not in backend::gpu::shaders() (registered: {registered:?})", path.display());
        count += 1;
    }
    assert_eq!(count, registered.len(), "shaders() lists a shader with no file in {}", shader_dir().display());
    for shader in gpu::shaders() {
        let on_disk = std::fs::read_to_string(shader_dir().join(format!("{}.wgsl", shader.name))).unwrap();
        assert_eq!(shader.source, on_disk, "{}: the registered source is not the file's", shader.name);
        let module = parse_and_validate(shader.name, &shader.joined());
        assert!(
            module.entry_points.iter().any(|e| e.stage == naga::ShaderStage::Compute),
            "{}.wgsl: no @compute entry point",
            shader.name
        );
    }
}

/// The members of every `var<uniform>` struct of every shader, by name and byte offset, in order,
/// and the struct's size.
fn wgsl_uniforms(module: &naga::Module) -> Vec<(String, Vec<(String, usize)>, usize)> {
    let mut out = Vec::new();
    for (_, var) in module.global_variables.iter() {
        if var.space != naga::AddressSpace::Uniform {
            continue;
        }
        let ty = &module.types[var.ty];
        let naga::TypeInner::Struct { members, span } = &ty.inner else {
            panic!("uniform {:?} is not a struct", var.name);
        };
        let fields = members.iter().map(|m| (m.name.clone().unwrap_or_default(), m.offset as usize)).collect();
        let entry = (ty.name.clone().unwrap_or_default(), fields, *span as usize);
        if !out.contains(&entry) {
            out.push(entry);
        }
    }
    out
}

/// Every uniform struct a shader binds has a Rust `#[repr(C)]` twin (the struct the dispatch
/// uploads) with the same fields, by name and offset, in the same order, and the same size; and
/// every Rust uniform a shader lists is bound there.
#[test]
fn every_uniform_matches_its_rust_struct() {
    let mut problems = Vec::new();
    for shader in gpu::shaders() {
        let module = parse_and_validate(shader.name, &shader.joined());
        let wgsl = wgsl_uniforms(&module);
        for (name, fields, span) in &wgsl {
            let Some(rust) = shader.uniforms.iter().find(|u| u.wgsl == name) else {
                problems.push(format!("{}.wgsl: uniform struct {name} has no Rust struct in its Shader's uniforms", shader.name));
                continue;
            };
            let rust_fields: Vec<(String, usize)> = rust.fields.iter().map(|&(n, o)| (n.to_string(), o)).collect();
            if &rust_fields != fields {
                problems.push(format!(
                    "{}.wgsl: struct {name} has members (name, offset) {fields:?}, but Rust {} has fields {rust_fields:?}",
                    shader.name, rust.rust
                ));
            }
            if rust.size != *span {
                problems.push(format!("{}.wgsl: struct {name} is {span} bytes, Rust {} is {}", shader.name, rust.rust, rust.size));
            }
        }
        for rust in shader.uniforms {
            if !wgsl.iter().any(|(name, _, _)| name == rust.wgsl) {
                problems.push(format!("{}.wgsl: binds no uniform {} (Rust {} is listed for it)", shader.name, rust.wgsl, rust.rust));
            }
        }
    }
    assert!(problems.is_empty(), "uniform layouts disagree:\n{}", problems.join("\n"));
}

#[test]
fn every_family_is_paired_by_name() {
    let root = kernels_tests::repo_root();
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
            // A family split by algorithm is a folder: `<family>/mod.rs` stands for `<family>.rs`.
            let folder = want.strip_suffix(".rs").map(|s| format!("{s}/mod.rs")).unwrap();
            if !root.join(&want).exists() && !root.join(&folder).exists() {
                missing.push(format!("{stem}.wgsl: no {want} (or {folder})"));
            }
        }
    }
    assert!(missing.is_empty(), "unpaired kernel families:\n{}", missing.join("\n"));
}
