//! `fpv train --device gpu` and `fpv eval --device gpu` end to end, on whatever wgpu adapter
//! there is (lavapipe in CI): a micro FPV-Net with both modalities trains 3 steps on one collected
//! demo on the GPU and on the CPU from the same seed, and the per-step losses agree; then the GPU
//! run is evaluated for one episode on the GPU. Without an adapter the test skips, unless
//! `REQUIRE_GPU_ADAPTER=1` (as `make test` sets), where it fails.
#![cfg(feature = "sim")]

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

fn fpv() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fpv"))
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fpv-train-gpu-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("spawn fpv");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{cmd:?} failed:\n{text}");
    text
}

/// The per-step losses of a run's `metrics.jsonl`.
fn losses(run: &Path) -> Vec<f64> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    text.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"].as_f64()).collect()
}

/// FPV-Net (cond_on_rgb: image CLS condition, point tokens) small enough for a software adapter.
const MICRO: &str = r#"name = "micro_gpu"
[model]
image_size = 32
num_points = 128
[fpvnet]
variant = "cond_on_rgb"
image_tokens = "local8x8"
num_groups = 16
group_size = 8
point_mlp = [16, 32]
embed_dim = 32
blocks = 1
heads = 2
resnet_width = 8
cond_layers = 1
[train]
batch_size = 4
lr = 1e-3
warmup_steps = 1
"#;

#[test]
fn train_and_eval_on_the_gpu_match_the_cpu() {
    if !fpvnet::testutil::gpu_available() {
        return; // skipped (gpu_available panics instead when REQUIRE_GPU_ADAPTER=1)
    }
    if common::text().is_none() {
        return; // skipped (common::text panics instead when REQUIRE_MODEL=1 or CI)
    }
    let dir = tmpdir("run");
    let data = dir.join("drawer.hdf5");
    run_ok(fpv().args(["collect", "--task", "OpenDrawer", "--demos", "1", "--seed", "3", "--image-size", "32", "--points", "256", "--valid-fraction", "0", "--jobs", "1"]).arg("--out").arg(&data));
    let cfg = dir.join("micro.toml");
    std::fs::write(&cfg, MICRO).unwrap();
    let train = |device: &str| -> PathBuf {
        let out = dir.join(format!("run-{device}"));
        run_ok(fpv().args(["train", "--device", device, "--max-steps", "3"]).arg("--config").arg(&cfg).arg("--data").arg(&data).arg("--out").arg(&out));
        out
    };
    let (cpu, gpu) = (train("cpu"), train("gpu"));
    let (lc, lg) = (losses(&cpu), losses(&gpu));
    eprintln!("losses: cpu {lc:?}\n        gpu {lg:?}");
    assert_eq!((lc.len(), lg.len()), (3, 3), "three optimiser steps each: cpu {lc:?} gpu {lg:?}");
    for (i, (c, g)) in lc.iter().zip(&lg).enumerate() {
        // Same data order, noise and initial weights; only the summation orders differ.
        assert!(c.is_finite() && (c - g).abs() <= 1e-4 * c.abs().max(1e-3), "step {}: cpu loss {c} vs gpu {g} (cpu {lc:?}, gpu {lg:?})", i + 1);
    }
    let eval_out = dir.join("eval-gpu");
    let text = run_ok(fpv().args(["eval", "--device", "gpu", "--tasks", "OpenDrawer", "--episodes", "1", "--no-gif"]).arg("--run").arg(&gpu).arg("--out").arg(&eval_out));
    let results = std::fs::read_dir(&eval_out).unwrap().filter_map(|e| e.ok()).map(|e| e.path()).find(|p| p.extension().is_some_and(|x| x == "json"));
    let results = results.unwrap_or_else(|| panic!("no JSON results in {}:\n{text}", eval_out.display()));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&results).unwrap()).unwrap();
    assert!(v.to_string().contains("OpenDrawer"), "{v}");
    std::fs::remove_dir_all(&dir).ok();
}
