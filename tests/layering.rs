//! The layering rule of docs/DESIGN.md §2, enforced: the library's data flow is one line,
//! `sim -> data -> model -> train -> eval -> study`, over the compute core and `nn`, and a module
//! only uses modules below it. This test reads every file under `src/` (the `fpv` binary may use
//! anything) and fails naming each `crate::<module>` use that points upward or sideways, and each
//! "docs/DESIGN.md §n" citation whose section docs/DESIGN.md does not have.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// The layers, lowest first. A module may use any module of a lower layer; within a layer only
/// the compute core's four modules (which call each other by design: a tensor op dispatches to a
/// backend and records itself for autograd) and `testutil` (the core's test fixtures) may.
const LAYERS: &[&[&str]] = &[
    &["tensor", "backend", "ops", "autograd", "testutil", "fsio"],
    &["nn", "plot"],
    &["optim", "diffusion", "text"],
    &["sim"],
    &["data"],
    &["model"],
    &["train"],
    &["eval"],
    &["study"],
];
const CORE: &[&str] = &["tensor", "backend", "ops", "autograd", "testutil"];

fn layer(m: &str) -> Option<usize> {
    LAYERS.iter().position(|l| l.contains(&m))
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().and_then(|x| x.to_str()) == Some("rs") {
            out.push(p);
        }
    }
}

/// The code of `src` without `//` comments (doc links are not dependencies).
fn strip_comments(src: &str) -> String {
    src.lines().map(|l| match l.find("//") { Some(i) if !l[..i].contains('"') => &l[..i], _ => l }).collect::<Vec<_>>().join("\n")
}

/// The first path segment of every `crate::` path in `code`, including each item of a
/// `crate::{a::x, b}` group.
fn crate_uses(code: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let b = code.as_bytes();
    let mut i = 0;
    while let Some(off) = code[i..].find("crate::") {
        let start = i + off;
        i = start + "crate::".len();
        // `fpvnet_crate::` or `$crate::` are not ours.
        if start > 0 && (b[start - 1].is_ascii_alphanumeric() || b[start - 1] == b'_' || b[start - 1] == b'$') {
            continue;
        }
        if b.get(i) == Some(&b'{') {
            // Top-level items of the group, tracking nested braces.
            let (mut depth, mut item_start, mut j) = (0usize, i + 1, i + 1);
            while j < b.len() {
                match b[j] {
                    b'{' => depth += 1,
                    b'}' if depth == 0 => break,
                    b'}' => depth -= 1,
                    b',' if depth == 0 => {
                        out.insert(first_segment(&code[item_start..j]));
                        item_start = j + 1;
                    }
                    _ => {}
                }
                j += 1;
            }
            out.insert(first_segment(&code[item_start..j.min(b.len())]));
            i = j;
        } else {
            let seg = first_segment(&code[i..]);
            // `crate::uniform!` is an exported macro, not a module.
            if code[i + seg.len()..].trim_start().starts_with('!') {
                continue;
            }
            out.insert(seg);
        }
    }
    out.remove("");
    out
}

fn first_segment(s: &str) -> String {
    s.trim_start().chars().take_while(|c| c.is_ascii_alphanumeric() || *c == '_').collect()
}

#[test]
fn modules_only_use_modules_below_them() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    files.sort();
    let mut problems = Vec::new();
    let mut checked = 0;
    for f in &files {
        let rel = f.strip_prefix(&src).unwrap();
        let first = rel.components().next().unwrap().as_os_str().to_string_lossy().trim_end_matches(".rs").to_string();
        if first == "bin" || first == "lib" {
            continue;
        }
        let Some(own) = layer(&first) else {
            problems.push(format!("src/{}: module `{first}` has no layer in tests/layering.rs (add it where it belongs)", rel.display()));
            continue;
        };
        checked += 1;
        let code = strip_comments(&std::fs::read_to_string(f).unwrap());
        for used in crate_uses(&code) {
            if used == first {
                continue;
            }
            // Root re-exports (`crate::Tensor`, `crate::Result`, ...) start with a capital.
            if used.chars().next().is_some_and(|c| c.is_ascii_uppercase()) {
                continue;
            }
            let Some(theirs) = layer(&used) else {
                problems.push(format!("src/{}: uses `crate::{used}`, which has no layer in tests/layering.rs", rel.display()));
                continue;
            };
            let same_core = theirs == own && CORE.contains(&first.as_str()) && CORE.contains(&used.as_str());
            if theirs >= own && !same_core {
                problems.push(format!(
                    "src/{}: `{first}` (layer {own}) uses `crate::{used}` (layer {theirs}); expected only modules of lower layers",
                    rel.display()
                ));
            }
        }
    }
    assert!(checked > 50, "expected to check the library's files, found only {checked} under {}", src.display());
    assert!(problems.is_empty(), "the layering rule of docs/DESIGN.md §2 is broken:\n{}", problems.join("\n"));
}

#[test]
fn the_scanner_sees_grouped_and_nested_uses() {
    let code = "use crate::{data::X, ops::{a, b}, Tensor};\nfn f() { crate::eval::run(); $crate::no(); crate::uniform!(P {}); }";
    let got: Vec<String> = crate_uses(code).into_iter().collect();
    assert_eq!(got, ["Tensor", "data", "eval", "ops"]);
    assert_eq!(strip_comments("let a = 1; // crate::eval\n/// [`crate::sim`]"), "let a = 1; \n");
}

#[test]
fn design_citations_name_existing_sections() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let design = std::fs::read_to_string(root.join("docs/DESIGN.md")).expect("docs/DESIGN.md is the design document the code cites");
    let sections: BTreeSet<String> = design
        .lines()
        .filter_map(|l| l.strip_prefix("## "))
        .filter_map(|t| t.split('.').next().map(|n| n.trim().to_string()))
        .collect();
    let mut files = Vec::new();
    for d in ["src", "tests", "benches", "examples", "kernels-tests"] {
        if root.join(d).is_dir() {
            rust_files(&root.join(d), &mut files);
        }
    }
    let mut problems = Vec::new();
    let mut cites = 0;
    for f in &files {
        let text = std::fs::read_to_string(f).unwrap();
        if f.ends_with("tests/layering.rs") {
            continue;
        }
        for pat in ["DESIGN.md §", "DESIGN.md section "] {
            let mut rest = text.as_str();
            while let Some(i) = rest.find(pat) {
                rest = &rest[i + pat.len()..];
                let n: String = rest.chars().take_while(|c| c.is_ascii_alphanumeric()).collect();
                cites += 1;
                if !sections.contains(&n) {
                    problems.push(format!("{}: cites DESIGN.md section `{n}`; docs/DESIGN.md has {sections:?}", f.strip_prefix(root).unwrap().display()));
                }
            }
        }
    }
    assert!(cites > 0, "expected DESIGN.md citations in the code");
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}
