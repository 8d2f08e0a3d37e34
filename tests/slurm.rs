//! `fpv eval --shard` on a real SLURM: scripts/slurm_start.sh starts a one-node cluster on
//! localhost (munged, slurmctld, slurmd from Debian's slurm-wlm and munge), a 3-task array of eval
//! shards runs with `sbatch --wait`, `fpv eval --merge` combines them, and the merged table must
//! equal an unsharded evaluation of the same run on the same seeds, byte for byte. The daemons are
//! stopped by their pid files however the test ends.
//!
//! A cluster that cannot start FAILS the test (it needs root and apt for the packages); only
//! `FPV_SKIP_SLURM=1` skips it, for machines where that is known and accepted.
#![cfg(feature = "sim")]

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");
const FPV: &str = env!("CARGO_BIN_EXE_fpv");

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("spawning {cmd:?}: {e}"));
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{cmd:?} failed: {text}");
    text
}

/// Stops the cluster when dropped (also when an assertion fails).
struct Cluster(PathBuf);

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = Command::new("bash").arg(Path::new(ROOT).join("scripts/slurm_stop.sh")).arg(&self.0).status();
    }
}

#[test]
fn eval_shards_on_slurm_merge_to_the_unsharded_table() {
    if std::env::var("FPV_SKIP_SLURM").as_deref() == Ok("1") {
        eprintln!("skipping: FPV_SKIP_SLURM=1");
        return;
    }
    if common::text().is_none() {
        return;
    }
    let dir = std::env::temp_dir().join(format!("fpv-slurm-test-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();

    // A run to evaluate: 2 demos and 3 training steps of a micro FPV-Net (the policy's quality is
    // irrelevant; the episodes only have to be the same however they are split).
    let demos = dir.join("demos.hdf5");
    run_ok(Command::new(FPV).args(["collect", "--task", "CoffeePressButton", "--demos", "2", "--image-size", "64", "--points", "512", "--out"]).arg(&demos));
    let cfg = dir.join("micro.toml");
    let tiny = std::fs::read_to_string(Path::new(ROOT).join("configs/tiny.toml")).unwrap();
    let micro = tiny
        .replace("num_points = 1024", "num_points = 128")
        .replace("num_groups = 64", "num_groups = 16")
        .replace("group_size = 16", "group_size = 8")
        .replace("point_mlp = [32, 64, 128]", "point_mlp = [16, 32]")
        .replace("embed_dim = 64", "embed_dim = 32")
        .replace("blocks = 4", "blocks = 1")
        .replace("heads = 4", "heads = 2")
        .replace("image_size = 64", "image_size = 32")
        .replace("resnet_width = 16", "resnet_width = 4")
        .replace("batch_size = 32", "batch_size = 8");
    assert_ne!(micro, tiny);
    std::fs::write(&cfg, micro).unwrap();
    let run = dir.join("run");
    run_ok(Command::new(FPV).args(["train", "--config"]).arg(&cfg).arg("--data").arg(&demos).arg("--out").arg(&run).args(["--device", "cpu", "--max-steps", "3"]));
    let eval_args = |out: &Path| -> Vec<String> {
        let mut v: Vec<String> = ["eval", "--run", run.to_str().unwrap(), "--tasks", "CoffeePressButton", "--episodes", "5", "--split", "eval", "--seed", "1000000"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        v.extend(["--render-size", "64", "--points", "512", "--device", "cpu", "--no-gif", "--out", out.to_str().unwrap()].iter().map(|s| s.to_string()));
        v
    };
    let whole = dir.join("whole");
    run_ok(Command::new(FPV).args(eval_args(&whole)));

    // The cluster.
    let cluster = Cluster(dir.join("slurm"));
    let log = run_ok(Command::new("bash").arg(Path::new(ROOT).join("scripts/slurm_start.sh")).arg(&cluster.0));
    assert!(log.contains("SLURM is up"), "{log}");
    let conf = cluster.0.join("slurm.conf");
    let sinfo = run_ok(Command::new("sinfo").env("SLURM_CONF", &conf).args(["-h", "-o", "%t"]));
    assert!(sinfo.trim() == "idle" || sinfo.trim() == "mix", "node state: {sinfo}");

    // 3 array tasks; each takes its shard from SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT.
    let parts = dir.join("parts");
    let quoted: Vec<String> = eval_args(&parts).iter().map(|a| format!("'{a}'")).collect();
    let wrap = format!("'{FPV}' {} --shard", quoted.join(" "));
    let out = run_ok(
        Command::new("sbatch")
            .env("SLURM_CONF", &conf)
            .args(["--wait", "--array=0-2", "--cpus-per-task=1", "--chdir"])
            .arg(&dir)
            .arg(format!("--output={}/slurm-%A_%a.out", dir.display()))
            .arg("--wrap")
            .arg(&wrap),
    );
    assert!(out.contains("Submitted batch job"), "{out}");
    for i in 0..3 {
        assert!(parts.join(format!("shard-{i}-of-3.json")).exists(), "shard {i} wrote nothing; sbatch said: {out}");
    }
    drop(cluster);

    run_ok(Command::new(FPV).args(eval_args(&parts)).arg("--merge"));
    let merged = std::fs::read_to_string(parts.join("results.json")).unwrap();
    assert_eq!(merged, std::fs::read_to_string(whole.join("results.json")).unwrap(), "merged shards differ from the unsharded run");
    assert_eq!(std::fs::read_to_string(parts.join("results.md")).unwrap(), std::fs::read_to_string(whole.join("results.md")).unwrap());
    let v: serde_json::Value = serde_json::from_str(&merged).unwrap();
    assert_eq!(v["episodes"].as_array().map(|a| a.len()), Some(5));
    let _ = std::fs::remove_dir_all(&dir);
}
