//! `fpv study` end to end on studies/smoke.toml (2 micro variants, 1 task, 40 steps, 2 episodes):
//! a run killed mid-training resumes from the cell's checkpoint, a finished cell is never redone,
//! a changed plan is refused naming the field, study shards merge into the unsharded tables, and
//! `fpv eval --shard` / `--merge` (flag and SLURM environment) equal an unsharded eval exactly.
#![cfg(feature = "sim")]

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn fpv() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fpv"));
    c.env("FPV_DEVICE", "cpu");
    c
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fpv-study-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn output(cmd: &mut Command) -> (bool, String) {
    let out = cmd.output().expect("spawn fpv");
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

fn run_ok(cmd: &mut Command) -> String {
    let (ok, text) = output(cmd);
    assert!(ok, "fpv failed: {text}");
    text
}

fn smoke() -> PathBuf {
    Path::new(ROOT).join("studies/smoke.toml")
}

/// The smoke plan with `edit` applied, in `dir` (paths made absolute so it works from there).
fn edited_plan(dir: &Path, name: &str, edit: &dyn Fn(String) -> String) -> PathBuf {
    let text = std::fs::read_to_string(smoke()).unwrap();
    let text = text.replace("\"../configs/", &format!("\"{ROOT}/configs/")).replace("\"paper.toml\"", &format!("\"{ROOT}/studies/paper.toml\""));
    let edited = edit(text.clone());
    assert_ne!(edited, text, "the edit must change the plan");
    let p = dir.join(name);
    std::fs::write(&p, edited).unwrap();
    p
}

fn study(plan: &Path, out: &Path) -> Command {
    let mut c = fpv();
    c.args(["study", "--plan"]).arg(plan).arg("--out").arg(out).args(["--device", "cpu"]);
    c
}

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

fn mtime(p: &Path) -> std::time::SystemTime {
    std::fs::metadata(p).unwrap_or_else(|e| panic!("{}: {e}", p.display())).modified().unwrap()
}

#[test]
fn study_runs_resumes_refuses_shards_and_merges() {
    if common::text().is_none() {
        return;
    }
    let root = tmpdir("main");
    let out = root.join("a");
    let fpv_cell = out.join("cells/fpv/seed0/Drawer");
    let pc_cell = out.join("cells/pc_only/seed0/Drawer");

    // 1. Start, and kill (SIGKILL: no chance to checkpoint) once the first cell has written its
    // first epoch's checkpoint but has not finished.
    let mut child = study(&smoke(), &out).stdout(Stdio::null()).stderr(Stdio::null()).spawn().unwrap();
    let t0 = Instant::now();
    loop {
        if fpv_cell.join("ema.safetensors").exists() {
            break;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("fpv study ended ({status}) before the first checkpoint");
        }
        assert!(t0.elapsed() < Duration::from_secs(1200), "no checkpoint after 20 min");
        std::thread::sleep(Duration::from_millis(50));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(!fpv_cell.join("cell.json").exists(), "the kill came too late: the cell had finished");
    let killed_steps = std::fs::read_to_string(fpv_cell.join("metrics.jsonl")).unwrap().lines().filter(|l| l.contains("\"step\"")).count();
    assert!(killed_steps < 40, "the first cell ran all its steps before the kill ({killed_steps})");

    // 2. Run again: the cell resumes from its checkpoint (its step 1 is logged once, not twice)
    // and the study finishes with both variants' tables.
    let log = run_ok(&mut study(&smoke(), &out));
    assert!(log.contains("cell 1/2 (fpv seed 0 Drawer): resuming training"), "{log}");
    assert!(log.contains("cell 2/2 (pc_only seed 0 Drawer): training"), "{log}");
    assert!(log.contains("ETA") || log.contains("left"), "progress line with the remaining time: {log}");
    assert!(log.contains("CloseDrawer-n0.hdf5: 4 of 4 demos") && log.contains("CloseDrawer-n1.hdf5: 4 of 4 demos"), "the cells train on both noise seeds' files: {log}");
    let metrics = std::fs::read_to_string(fpv_cell.join("metrics.jsonl")).unwrap();
    let steps: Vec<u64> = metrics.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()?.get("step")?.as_u64()).collect();
    assert_eq!(steps.iter().filter(|&&s| s == 1).count(), 1, "the resumed cell must continue, not restart:\n{metrics}");
    assert_eq!(steps.iter().max(), Some(&40), "the cell trains its 40 steps");
    for f in ["study.md", "study.json", "study.png", "plan.lock.json", "data/CloseDrawer-n0.hdf5", "data/CloseDrawer-n1.hdf5"] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    // Two noise seeds: two files of the same kitchens, perturbed differently.
    assert_ne!(std::fs::read(out.join("data/CloseDrawer-n0.hdf5")).unwrap(), std::fs::read(out.join("data/CloseDrawer-n1.hdf5")).unwrap());
    let lock = json(&out.join("plan.lock.json"));
    assert_eq!(lock["collect"]["expert_gain"], 0.3, "{lock}");
    assert_eq!((lock["collect"]["noise_seeds"].as_u64(), lock["execute"].as_u64()), (Some(2), Some(5)), "{lock}");
    let png = std::fs::read(out.join("study.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let report = json(&out.join("study.json"));
    let variants = report["variants"].as_array().unwrap();
    assert_eq!(variants.iter().map(|v| v["name"].as_str().unwrap()).collect::<Vec<_>>(), ["fpv", "pc_only"]);
    for v in variants {
        assert_eq!(v["average"]["episodes"], 2, "{v}");
        assert_eq!(v["groups"][0]["name"], "Drawer");
        // The paper's CloseDrawer numbers (Table 1) sit beside ours.
        assert!(v["tasks"][0]["paper"].as_f64().is_some(), "{v}");
    }
    assert_eq!(variants[0]["tasks"][0]["paper"].as_f64(), Some(0.9));
    // Every cell's training time and last loss are on record, the resumed one's included.
    for c in report["cells"].as_array().unwrap() {
        assert!(c["train_seconds"].as_f64().is_some_and(|t| t > 0.0) && c["last_loss"].as_f64().is_some_and(f64::is_finite), "{c}");
    }
    let md = std::fs::read_to_string(out.join("study.md")).unwrap();
    assert!(md.contains("| fpv |") && md.contains("| pc_only |") && md.contains("(paper 90.0%)"), "{md}");

    // 3. A third run redoes nothing.
    let (cell_a, cell_b) = (mtime(&fpv_cell.join("cell.json")), mtime(&pc_cell.join("cell.json")));
    let metrics_len = std::fs::metadata(fpv_cell.join("metrics.jsonl")).unwrap().len();
    let log = run_ok(&mut study(&smoke(), &out));
    assert!(!log.contains("): training") && !log.contains("resuming training") && !log.contains("evaluating"), "finished cells must not run again: {log}");
    assert_eq!((mtime(&fpv_cell.join("cell.json")), mtime(&pc_cell.join("cell.json"))), (cell_a, cell_b));
    assert_eq!(std::fs::metadata(fpv_cell.join("metrics.jsonl")).unwrap().len(), metrics_len);

    // 4. Plans that would invalidate finished cells are refused, naming the field.
    let more = edited_plan(&root, "more.toml", &|t| t.replace("episodes = 2\n", "episodes = 3\n"));
    let (ok, text) = output(&mut study(&more, &out));
    assert!(!ok && text.contains("episodes: 2 -> 3"), "{text}");
    let wider = edited_plan(&root, "wider.toml", &|t| t.replacen("embed_dim = 32", "embed_dim = 16", 1));
    let (ok, text) = output(&mut study(&wider, &out));
    assert!(!ok && text.contains("variants.fpv.config.fpvnet.embed_dim: 32 -> 16"), "{text}");
    let noisier = edited_plan(&root, "noisier.toml", &|t| t.replace("noise_seeds = 2\n", "noise_seeds = 3\n"));
    let (ok, text) = output(&mut study(&noisier, &out));
    assert!(!ok && text.contains("noise_seeds: 2 -> 3") && text.contains("collected demos"), "{text}");
    // A misspelt task is refused before anything runs, with the valid names.
    let bad_task = edited_plan(&root, "bad.toml", &|t| t.replace("tasks = [\"CloseDrawer\"]", "tasks = [\"CloseDrawr\"]"));
    let (ok, text) = output(&mut study(&bad_task, &out));
    assert!(!ok && text.contains("CloseDrawr") && text.contains("CloseDrawer"), "an unknown task lists the valid ones: {text}");

    // 5. The same plan in two shards, then --merge: the same tables as the unsharded run.
    let sharded = root.join("b");
    for i in 0..2 {
        let log = run_ok(study(&smoke(), &sharded).arg("--shard").arg(format!("{i}/2")));
        assert!(log.contains(&format!("shard {i}/2")), "{log}");
    }
    assert!(!sharded.join("study.json").exists(), "a shard does not write the tables");
    let e = output(study(&smoke(), &sharded).arg("--shard").arg("2/2")).1;
    assert!(e.contains("not below"), "{e}");
    run_ok(study(&smoke(), &sharded).arg("--merge"));
    let merged = json(&sharded.join("study.json"));
    assert_eq!(merged["variants"], report["variants"], "merged shards must give the unsharded tables");
    assert_eq!(merged["fingerprint"], report["fingerprint"]);
    // Episode by episode too (seeds do not depend on the split).
    for v in ["fpv", "pc_only"] {
        let a = json(&out.join(format!("cells/{v}/seed0/Drawer/cell.json")));
        let b = json(&sharded.join(format!("cells/{v}/seed0/Drawer/cell.json")));
        assert_eq!(a["episodes"], b["episodes"], "{v}");
    }
    // Shards of another plan, or a missing shard, are refused.
    let (ok, text) = output(study(&more, &sharded).arg("--merge"));
    assert!(!ok && text.contains("another plan") && text.contains("episodes: 2 -> 3"), "{text}");
    std::fs::remove_file(sharded.join("shards/shard-1-of-2.json")).unwrap();
    let (ok, text) = output(study(&smoke(), &sharded).arg("--merge"));
    assert!(!ok && text.contains("shard 1/2 is missing"), "{text}");

    // 6. `fpv eval` of a trained cell: 2 shards (one by flag, one from SLURM's variables), merged,
    // equal the unsharded evaluation file for file.
    let eval_seed = |out_dir: &Path, seed: &str| {
        let mut c = fpv();
        c.args(["eval", "--run"]).arg(&fpv_cell).args(["--tasks", "CloseDrawer", "--episodes", "3", "--split", "eval", "--seed", seed]);
        c.args(["--render-size", "64", "--points", "512", "--device", "cpu", "--no-gif", "--out"]).arg(out_dir);
        c
    };
    let eval = |out_dir: &Path| eval_seed(out_dir, "2000");
    let whole = root.join("eval-whole");
    run_ok(&mut eval(&whole));
    let parts = root.join("eval-parts");
    run_ok(eval(&parts).args(["--shard", "0/2"]));
    assert!(!parts.join("results.json").exists());
    let log = run_ok(eval(&parts).arg("--shard").env("SLURM_ARRAY_TASK_ID", "1").env("SLURM_ARRAY_TASK_COUNT", "2"));
    assert!(log.contains("shard 1/2: 1 of 3 episodes"), "{log}");
    run_ok(eval(&parts).arg("--merge"));
    assert_eq!(std::fs::read_to_string(parts.join("results.json")).unwrap(), std::fs::read_to_string(whole.join("results.json")).unwrap());
    assert_eq!(std::fs::read_to_string(parts.join("results.md")).unwrap(), std::fs::read_to_string(whole.join("results.md")).unwrap());
    assert_eq!(json(&whole.join("results.json"))["episodes"].as_array().unwrap().len(), 3);
    // Merging under other arguments is refused, naming the argument.
    let (ok, text) = output(eval_seed(&parts, "2001").arg("--merge"));
    assert!(!ok && text.contains("seed (--seed) is 2000 in the shards, 2001 here"), "{text}");
    let _ = std::fs::remove_dir_all(&root);
}
