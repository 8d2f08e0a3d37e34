//! Fault injection on the `fpv` binary: `fpv collect`, `fpv train` and `fpv eval` are killed
//! (SIGKILL, SIGINT) at chosen points — before the first checkpoint, mid-epoch, inside each phase
//! of a checkpoint write, between demos, before results are written — and a size-limited file
//! (RLIMIT_FSIZE, the "disk full" case) makes a checkpoint write fail. After each fault the
//! command is resumed or rerun and its files are compared with an uninterrupted run: checkpoints
//! bit for bit, metrics line for line (every step exactly once), demo files demo for demo (every
//! dataset and attribute equal), results byte for byte.
//!
//! The points are reached deterministically through the `FPV_FAULT_PAUSE` hook
//! (`fpvnet::fsio::fault_point`): the process stops there and creates a marker file; the test
//! then kills it. Everything is tiny (2 demos at 32 px, a 1-block model), so the suite takes a
//! few minutes on 2 cores.

mod common;

use common::{assert_same_checkpoints, metrics_of};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::sync::OnceLock;

const CONFIG: &str = common::TINY_CLI_CONFIG;

fn fpv() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fpv"));
    // One compute thread and no fsync: on a loaded 2-core machine both cost minutes (see
    // fpvnet::fsio); neither changes what is tested (kills, not power loss; every run of a test
    // uses the same thread count).
    c.env("FPV_DEVICE", "cpu").env("RAYON_NUM_THREADS", "1").env("FPV_FSYNC", "0").env_remove("FPV_FAULT_PAUSE").env_remove("FPV_FAULT_MARKER");
    c
}

fn root() -> &'static Path {
    static ROOT: OnceLock<PathBuf> = OnceLock::new();
    ROOT.get_or_init(|| {
        let d = std::env::temp_dir().join(format!("fpvnet-faults-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    })
}

fn run_ok(mut c: Command) -> String {
    let o = c.output().unwrap();
    assert!(o.status.success(), "{c:?} failed ({}):\n{}", o.status, String::from_utf8_lossy(&o.stderr));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn collect_cmd(out: &Path, demos: usize) -> Command {
    let mut c = fpv();
    c.args(["collect", "--task", "CloseDrawer", "--demos", &demos.to_string(), "--image-size", "32", "--points", "64", "--seed", "0", "--out"]).arg(out);
    // A crop other than the kitchen's: `fpv fit --first-frames` then also checks that evaluation
    // builds its clouds with the crop the demos record (before, it always used the kitchen's).
    c.arg("--crop=-0.9,-0.6,-0.5,0.9,0.3,0.2");
    c
}

/// Collects `demos` reference-style demos with the extra flags `extra` into a fresh file `name`
/// under the test root, and opens it.
fn collect_fresh(name: &str, demos: usize, extra: &[&str]) -> fpvnet::data::hdf5::DemoFile {
    let out = root().join(name);
    let _ = std::fs::remove_file(&out);
    let mut c = collect_cmd(&out, demos);
    c.args(extra);
    run_ok(c);
    fpvnet::data::hdf5::DemoFile::open(&out).unwrap()
}

/// Runs a one-demo collect with the extra flags `extra`, which must be refused; returns its stderr.
fn collect_refused(name: &str, extra: &[&str]) -> String {
    let mut bad = collect_cmd(&root().join(name), 1);
    bad.args(extra);
    let o = bad.output().unwrap();
    assert!(!o.status.success(), "collect {extra:?} was not refused");
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The reference demo file (2 demos, collected once, never interrupted).
fn demos() -> &'static Path {
    static DATA: OnceLock<PathBuf> = OnceLock::new();
    DATA.get_or_init(|| {
        let dir = root().join("data");
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("CloseDrawer.hdf5");
        run_ok(collect_cmd(&f, 2));
        f
    })
}

fn config() -> &'static Path {
    static CFG: OnceLock<PathBuf> = OnceLock::new();
    CFG.get_or_init(|| {
        let p = root().join("faults.toml");
        std::fs::write(&p, CONFIG).unwrap();
        p
    })
}

fn train_cmd(out: &Path, resume: bool) -> Command {
    let mut c = fpv();
    c.arg("train").arg("--config").arg(config()).arg("--data").arg(demos()).arg("--out").arg(out);
    if resume {
        c.arg("--resume");
    }
    c
}

/// Starts `c` with the fault hook at `point` and returns it paused there (the marker exists).
fn paused_at(mut c: Command, point: &str) -> (Child, PathBuf) {
    let marker = root().join(format!("marker-{}", point.replace([':', '#'], "_")));
    let _ = std::fs::remove_file(&marker);
    c.env("FPV_FAULT_PAUSE", point).env("FPV_FAULT_MARKER", &marker).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::piped());
    let mut child = c.spawn().unwrap();
    while !marker.exists() {
        if let Some(status) = child.try_wait().unwrap() {
            let mut err = String::new();
            use std::io::Read;
            child.stderr.take().unwrap().read_to_string(&mut err).unwrap();
            panic!("{c:?} ended ({status}) before reaching the fault point {point}:\n{err}");
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    (child, marker)
}

#[derive(Clone, Copy, Debug)]
enum Fault {
    Kill,
    Interrupt,
}

/// Injects `fault` into a process paused at its fault point and returns how it ended.
fn inject(mut child: Child, marker: &Path, fault: Fault) -> ExitStatus {
    match fault {
        Fault::Kill => {
            child.kill().unwrap();
        }
        Fault::Interrupt => {
            // A child inherits an ignored SIGINT (as every command started with `&` from a
            // script does), and then cannot be interrupted: say so instead of failing below.
            let ignored = std::fs::read_to_string("/proc/self/status").ok().and_then(|s| {
                let mask = s.lines().find_map(|l| l.strip_prefix("SigIgn:"))?.trim().to_string();
                u64::from_str_radix(&mask, 16).ok()
            });
            assert!(
                ignored.is_none_or(|m| m & 2 == 0),
                "SIGINT is ignored in this test process (inherited, e.g. from a `make test &` in a script), so no child can be \
                 interrupted: run the tests in the foreground"
            );
            let s = Command::new("kill").args(["-INT", &child.id().to_string()]).status().unwrap();
            assert!(s.success(), "kill -INT failed");
        }
    }
    // Let an interrupted process go on from the pause (to checkpoint and stop, or to die).
    std::fs::remove_file(marker).unwrap();
    child.wait().unwrap()
}

fn listing(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    v.sort();
    v
}

/// The uninterrupted training run everything is compared with.
fn reference_run() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let out = root().join("ref-run");
        run_ok(train_cmd(&out, false));
        out
    })
}

fn steps_per_epoch() -> u64 {
    let (steps, ends) = metrics_of(reference_run());
    assert_eq!(ends, [1, 2, 3]);
    let n = steps.len() as u64 / 3;
    assert!(n >= 3, "the fault points need at least 3 steps per epoch, found {n}");
    n
}

/// Resumes `out` to the end and checks it against the reference: same checkpoints bit for bit,
/// same metrics (each step once), same files (no temporary or staged file left).
fn resume_and_compare(out: &Path, what: &str) {
    let stdout = run_ok(train_cmd(out, true));
    assert!(stdout.contains("trained"), "{what}: {stdout}");
    assert_same_checkpoints(reference_run(), out);
    assert_eq!(metrics_of(out), metrics_of(reference_run()), "{what}: metrics.jsonl differs from the uninterrupted run");
    assert_eq!(listing(out), listing(reference_run()), "{what}: the run folder holds other files");
}

#[test]
fn train_survives_kills_interrupts_and_a_full_disk() {
    if common::text().is_none() {
        return;
    }
    let per_epoch = steps_per_epoch();
    let mut injected = 0;
    // (fault point, fault): before the first checkpoint, mid-epoch after one, inside each phase
    // of the second checkpoint's write, and at an epoch's last step.
    let cases: Vec<(String, Fault)> = vec![
        ("train:step-2".into(), Fault::Kill),
        ("train:step-2".into(), Fault::Interrupt),
        (format!("train:step-{}", per_epoch + 2), Fault::Kill),
        (format!("train:step-{}", per_epoch + 2), Fault::Interrupt),
        (format!("train:step-{}", per_epoch), Fault::Kill),
        ("set:staged#2".into(), Fault::Kill),
        ("set:committed#2".into(), Fault::Kill),
        ("set:renamed-one#2".into(), Fault::Kill),
        ("set:committed#1".into(), Fault::Interrupt),
        ("set:staged#1".into(), Fault::Kill),
    ];
    for (i, (point, fault)) in cases.iter().enumerate() {
        let out = root().join(format!("train-fault-{i}"));
        let (child, marker) = paused_at(train_cmd(&out, false), point);
        let status = inject(child, &marker, *fault);
        injected += 1;
        match fault {
            // Ctrl-C: the step finishes, a checkpoint is written, the exit code says "interrupted".
            Fault::Interrupt => assert_eq!(status.code(), Some(130), "{point}: SIGINT must exit 130, got {status}"),
            Fault::Kill => assert!(!status.success(), "{point}: a killed run cannot succeed"),
        }
        resume_and_compare(&out, &format!("{point} {fault:?}"));
    }
    // Killed twice in one run (mid-epoch, then inside the next checkpoint), resumed each time.
    let out = root().join("train-fault-twice");
    let (child, marker) = paused_at(train_cmd(&out, false), &format!("train:step-{}", per_epoch + 1));
    inject(child, &marker, Fault::Kill);
    let (child, marker) = paused_at(train_cmd(&out, true), "set:committed#1");
    inject(child, &marker, Fault::Kill);
    injected += 2;
    resume_and_compare(&out, "killed twice");

    // Disk full: a file-size limit below a checkpoint's size makes the second checkpoint's write
    // fail (SIGXFSZ kills the process; with it ignored, the write fails with EFBIG and fpv
    // reports it). Either way the first checkpoint stays whole and loadable, and the run resumes
    // to the reference result.
    for ignore_signal in [false, true] {
        let out = root().join(format!("train-diskfull-{ignore_signal}"));
        let mut first = train_cmd(&out, false);
        first.args(["--max-steps", &per_epoch.to_string()]);
        run_ok(first);
        let before: Vec<_> = fpvnet::train::CHECKPOINT_SET.iter().map(|f| std::fs::read(out.join(f)).unwrap()).collect();
        let smallest = before.iter().map(|b| b.len()).min().unwrap();
        let limit_kib = (smallest / 1024 / 2).max(1);
        let c = train_cmd(&out, true);
        let mut args: Vec<String> = vec![c.get_program().to_string_lossy().into_owned()];
        args.extend(c.get_args().map(|a| a.to_string_lossy().into_owned()));
        let trap = if ignore_signal { "trap '' XFSZ; " } else { "" };
        let o = Command::new("bash")
            .arg("-c")
            .arg(format!("{trap}ulimit -f {limit_kib}; exec \"$@\""))
            .arg("fpv")
            .args(&args)
            .env("FPV_DEVICE", "cpu")
            .env("RAYON_NUM_THREADS", "1")
            .env("FPV_FSYNC", "0")
            .output()
            .unwrap();
        injected += 1;
        assert!(!o.status.success(), "a checkpoint write past the file-size limit must fail");
        let err = String::from_utf8_lossy(&o.stderr);
        if ignore_signal {
            assert_eq!(o.status.code(), Some(1), "{err}");
            assert!(err.contains("File too large") && err.contains("previous checkpoint is kept"), "{err}");
            assert!(listing(&out).iter().all(|f| !f.starts_with('.')), "staged files left: {:?}", listing(&out));
        }
        let after: Vec<_> = fpvnet::train::CHECKPOINT_SET.iter().map(|f| std::fs::read(out.join(f)).unwrap()).collect();
        assert!(before == after, "the previous checkpoint changed after a failed write");
        fpvnet::train::load_run(&out, fpvnet::Device::Cpu, true).expect("the previous checkpoint must load");
        resume_and_compare(&out, &format!("disk full (SIGXFSZ ignored: {ignore_signal})"));
    }
    eprintln!("train: {injected} faults injected, every run resumed bit-identical");
}

#[test]
fn collect_survives_kills_and_interrupts() {
    let reference = demos();
    let read_all = |p: &Path| {
        let f = fpvnet::data::hdf5::DemoFile::open(p).unwrap();
        (0..f.len()).map(|i| f.read_demo(i).unwrap()).collect::<Vec<_>>()
    };
    let want_eps = read_all(reference);
    let mut injected = 0;
    for (i, (point, fault)) in [("collect:demo#1", Fault::Kill), ("collect:demo#1", Fault::Interrupt), ("collect:finish", Fault::Kill), ("collect:finish", Fault::Interrupt)].iter().enumerate() {
        let out = root().join(format!("collect-fault-{i}/CloseDrawer.hdf5"));
        std::fs::create_dir_all(out.parent().unwrap()).unwrap();
        let (child, marker) = paused_at(collect_cmd(&out, 2), point);
        let status = inject(child, &marker, *fault);
        injected += 1;
        assert!(!status.success(), "{point}: an interrupted collection must not succeed ({status})");
        assert!(!out.exists(), "{point}: the final file must not exist before the collection finished");
        let mut resume = collect_cmd(&out, 2);
        resume.arg("--resume");
        run_ok(resume);
        let eps = read_all(&out);
        assert_eq!(eps.len(), want_eps.len());
        for (a, b) in eps.iter().zip(&want_eps) {
            assert!(a == b, "{point}: a resumed demo differs from the uninterrupted one");
        }
        // (Not compared byte for byte: reopening an HDF5 file read-write rewrites some of its
        // internal metadata, so a resumed file has the same content in other bytes.)
        assert_eq!(listing(out.parent().unwrap()), ["CloseDrawer.hdf5"], "{point}: files left behind");
    }
    eprintln!("collect: {injected} faults injected, every file resumed with the same demos");
}

#[test]
fn eval_survives_kills_and_interrupts() {
    if common::text().is_none() {
        return;
    }
    let run = reference_run();
    let eval_cmd = |out: &Path| {
        let mut c = fpv();
        c.arg("eval").arg("--run").arg(run).args(["--tasks", "CloseDrawer", "--episodes", "1", "--split", "eval", "--no-gif", "--out"]).arg(out);
        c
    };
    let reference = root().join("eval-ref");
    run_ok(eval_cmd(&reference));
    let want = std::fs::read(reference.join("results.json")).unwrap();
    let mut injected = 0;
    for (i, fault) in [Fault::Kill, Fault::Interrupt].into_iter().enumerate() {
        let out = root().join(format!("eval-fault-{i}"));
        let (child, marker) = paused_at(eval_cmd(&out), "eval:results");
        let status = inject(child, &marker, fault);
        injected += 1;
        assert!(!status.success(), "{fault:?}: {status}");
        let left = if out.exists() { listing(&out) } else { Vec::new() };
        assert!(left.is_empty(), "{fault:?}: an interrupted eval left {left:?}");
        run_ok(eval_cmd(&out));
        assert_eq!(std::fs::read(out.join("results.json")).unwrap(), want, "{fault:?}: results differ from the uninterrupted eval");
        assert_eq!(listing(&out), listing(&reference));
    }
    eprintln!("eval: {injected} faults injected, results identical after a rerun");
}

/// The demos record their expert's style, the run keeps it, and `fpv eval` gives it to the shadow
/// expert; with `--drive-expert` that expert acts, so on the demos' own kitchens every episode
/// succeeds whatever the (barely trained) policy would do, and the policy is only scored.
#[test]
fn eval_drive_expert_uses_the_demos_expert() {
    if common::text().is_none() {
        return;
    }
    let out = root().join("eval-drive-expert");
    let mut c = fpv();
    c.arg("eval").arg("--run").arg(reference_run()).args(["--tasks", "CloseDrawer", "--episodes", "2", "--split", "train", "--seed", "0", "--no-gif", "--drive-expert", "--out"]).arg(&out);
    let o = c.output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{c:?} failed:\n{err}");
    // collect_cmd uses collect's default expert: gain 0.8, commands capped at 1, waypoints.
    assert!(err.contains("shadow expert: the demos' (gain 0.8, commands capped at 1, waypoints approach)"), "{err}");
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("results.json")).unwrap()).unwrap();
    let eps = r["episodes"].as_array().unwrap();
    assert_eq!(eps.len(), 2);
    for e in eps {
        assert_eq!(e["success"], true, "the expert drove, so {e} should have succeeded");
        let rmse = e["action_rmse"].as_f64().unwrap();
        assert!(rmse.is_finite() && rmse > 0.0, "the policy was still asked at every step: {e}");
    }
}

/// `fpv collect --expert-approach push`: CloseDrawer is demonstrated by pushing, and the file says
/// so (evaluation's shadow expert then judges in that style); an unknown approach is refused.
#[test]
fn collect_records_the_push_approach() {
    let f = collect_fresh("push.hdf5", 1, &["--expert-approach", "push", "--expert-gain", "0.3", "--expert-max-action", "0.4"]);
    assert_eq!(f.env_args().unwrap().expert, Some(fpvnet::data::ExpertRecord { gain: 0.3, max_action: 0.4, funnel: false, push: true }));
    let ep = f.read_demo(0).unwrap();
    assert!(ep.actions.chunks(7).all(|a| a[6] == 1.0), "the pushing expert keeps the hand closed");
    let err = collect_refused("spiral.hdf5", &["--expert-approach", "spiral"]);
    assert!(err.contains("spiral") && err.contains("push"), "{err}");
}

/// `fpv collect --detour K`: a demo starts with a sideways detour that the file labels with the
/// expert's own command. The same kitchens and expert noise as the reference demos, so each
/// demo's first label is theirs (same state, clean command) while the hand's next position is
/// not wherever a detour was drawn (each attempt draws 0..=15 steps: both at 0 has p = 1/256).
#[test]
fn collect_detour_executes_sideways_and_records_the_expert() {
    let f = collect_fresh("detour.hdf5", 2, &["--detour", "15"]);
    assert_eq!(f.env_args().unwrap().detour, 15);
    let reference = fpvnet::data::hdf5::DemoFile::open(demos()).unwrap();
    assert_eq!(reference.env_args().unwrap().detour, 0);
    let mut detoured = 0;
    for i in 0..2 {
        let (d, r) = (f.read_demo(i).unwrap(), reference.read_demo(i).unwrap());
        assert_eq!(d.seed, r.seed, "demo {i}: the detour made the expert fail its kitchen");
        assert_eq!(d.actions[..7], r.actions[..7], "demo {i}: the first label must be the expert's clean command");
        let moved = (0..3).map(|k| (d.eef_pos[3 + k] - r.eef_pos[3 + k]).abs()).fold(0f32, f32::max);
        if moved > 1e-3 {
            detoured += 1;
        }
    }
    assert!(detoured > 0, "neither demo detoured");
    // With a policy driving (DAgger) there is no detour to make: refused, not silently recorded.
    let mut both = collect_cmd(&root().join("detour-policy.hdf5"), 1);
    both.args(["--detour", "3", "--policy"]).arg(root().join("any-run"));
    let o = both.output().unwrap();
    assert!(!o.status.success(), "--detour with --policy was accepted");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--detour") && err.contains("--policy"), "{err}");
}

/// `fpv collect --miss-grasp 1`: every demo first closes the hand short of the handle and pulls
/// back, then the expert comes down again and grasps; the labels of the missed stretch are the
/// expert's (the gripper open: go back), and the file records the setting.
#[test]
fn collect_miss_grasp_closes_short_then_recovers() {
    let f = collect_fresh("miss.hdf5", 2, &["--miss-grasp", "1"]);
    assert_eq!(f.env_args().unwrap().miss_grasp, 1.0);
    assert_eq!(fpvnet::data::hdf5::DemoFile::open(demos()).unwrap().env_args().unwrap().miss_grasp, 0.0);
    for i in 0..2 {
        let d = f.read_demo(i).unwrap();
        // The fingers (gripper_qpos[0], 0.05 open at the start) shut on nothing (below 3 mm),
        // open again, and close on the handle (stopped by the bar, above 3 mm) later.
        let q: Vec<f32> = d.gripper_qpos.chunks(2).map(|g| g[0]).collect();
        let shut = q.iter().position(|&x| x < 0.003).unwrap_or_else(|| panic!("demo {i}: the hand never closed on nothing: {q:?}"));
        let reopened = shut + q[shut..].iter().position(|&x| x > 0.02).unwrap_or_else(|| panic!("demo {i}: never opened again: {q:?}"));
        assert!(q[reopened..].iter().any(|&x| (0.003..0.02).contains(&x)), "demo {i}: no grasp on the handle after the miss: {q:?}");
        // While it was shut on nothing the labels say open (the expert's answer), until the grasp.
        let labels: Vec<f32> = d.actions.chunks(7).map(|a| a[6]).collect();
        assert!(labels[shut..reopened].iter().all(|&g| g < 0.0), "demo {i}: labels {:?}", &labels[shut..reopened]);
        assert!(labels[reopened..].iter().any(|&g| g > 0.0), "demo {i}: the expert's own grasp is not labelled");
    }
    let err = collect_refused("miss-bad.hdf5", &["--miss-grasp", "1.5"]);
    assert!(err.contains("--miss-grasp") && err.contains("1.5"), "{err}");
}

/// `fpv collect --hand-points K`: the file records K, the last K points of every cloud lie within
/// `HAND_RADIUS` of the hand (the stored eef position, moved into the cloud's base frame) at the
/// steps where anything is that near, the others still cover the scene, and K >= --points is
/// refused naming both.
#[test]
fn collect_hand_points_samples_near_the_hand() {
    let f = collect_fresh("hand.hdf5", 1, &["--hand-points", "16"]);
    assert_eq!(f.env_args().unwrap().hand_points, 16);
    let d = f.read_demo(0).unwrap();
    assert_eq!((d.hand_points, d.num_points), (16, 64));
    let base = fpvnet::data::ROBOT_BASE_POS;
    let r = fpvnet::sim::pointcloud::HAND_RADIUS + 1e-4;
    let mut near = 0;
    for t in 0..d.len() {
        let cloud = &d.point_cloud[t * 64 * 6..(t + 1) * 64 * 6];
        let hand: Vec<f32> = (0..3).map(|k| d.eef_pos[t * 3 + k] - base[k] as f32).collect();
        let dist = |p: &[f32]| (0..3).map(|k| (p[k] - hand[k]).powi(2)).sum::<f32>().sqrt();
        near += cloud[48 * 6..].chunks(6).all(|p| dist(p) <= r) as usize;
        assert!(cloud[..48 * 6].chunks(6).any(|p| dist(p) > 0.3), "step {t}: the crop's points all lie near the hand");
    }
    assert!(near * 10 >= d.len() * 9, "the tail lay near the hand at only {near} of {} steps", d.len());
    let err = collect_refused("hand-bad.hdf5", &["--hand-points", "64"]);
    assert!(err.contains("--hand-points 64") && err.contains("--points 64"), "{err}");
}

/// `fpv collect --policy RUN` (DAgger): the run's policy drives, the episode is kept whether or
/// not it succeeds, and its file records the labelling expert. The barely trained policy of the
/// reference run does not retrace the expert's demo of the same kitchen.
#[test]
fn collect_with_a_policy_keeps_its_episodes() {
    if common::text().is_none() {
        return;
    }
    let out = root().join("dagger.hdf5");
    let _ = std::fs::remove_file(&out);
    let mut c = collect_cmd(&out, 1);
    c.arg("--policy").arg(reference_run()).args(["--execute", "5", "--max-attempts", "1"]).env("FPV_DEVICE", "cpu");
    run_ok(c);
    let f = fpvnet::data::hdf5::DemoFile::open(&out).unwrap();
    assert_eq!(f.len(), 1, "every policy episode is kept (one attempt, one demo)");
    assert_eq!(f.env_args().unwrap().expert, Some(fpvnet::data::ExpertRecord { gain: 0.8, max_action: 1.0, funnel: false, push: false }));
    let policy_ep = f.read_demo(0).unwrap();
    let expert_ep = fpvnet::data::hdf5::DemoFile::open(demos()).unwrap().read_demo(0).unwrap();
    assert_eq!(policy_ep.seed, Some(0));
    assert_eq!(expert_ep.seed, Some(0));
    let (n, m) = (policy_ep.len(), expert_ep.len());
    let differs = n != m || policy_ep.eef_pos.iter().zip(&expert_ep.eef_pos).any(|(a, b)| (a - b).abs() > 1e-3);
    assert!(differs, "the policy's episode ({n} steps) retraces the expert's demo ({m} steps): did the expert drive?");
    // Labels are the expert's clean commands: motion components within its cap of 1.
    assert!(policy_ep.actions.iter().all(|a| a.is_finite() && a.abs() <= 1.0 + 1e-6));
    // Each step is labelled with the expert's look-ahead chunk of the policy's horizon: it starts
    // with the action the expert took at that state, and it is not the labels recorded after it
    // (those answer the policy's states, not the expert's own).
    let c = policy_ep.chunk_len;
    assert_eq!(c, fpvnet::train::open_run(&reference_run(), fpvnet::Device::Cpu, true).unwrap().model.cfg().model.horizon);
    let chunk = |t: usize| &policy_ep.action_chunks[t * c * 7..(t + 1) * c * 7];
    for t in 0..n {
        assert_eq!(&chunk(t)[..7], &policy_ep.actions[t * 7..t * 7 + 7], "step {t}: the plan starts with the expert's action");
    }
    let sequential = |t: usize| -> Vec<f32> { (t..t + c).flat_map(|k| policy_ep.actions[k.min(n - 1) * 7..k.min(n - 1) * 7 + 7].to_vec()).collect() };
    assert!((0..n).any(|t| chunk(t) != sequential(t).as_slice()), "the chunk labels are just the next recorded actions");
}

/// `fpv train --eval-every K` stops at every multiple of K to roll the EMA policy out, then
/// resumes: the weights and the loss log are those of the uninterrupted run, and OUT/evals.jsonl
/// holds one line per evaluation (at each multiple of K and at the end).
#[test]
fn training_with_evaluations_trains_the_same_weights() {
    if common::text().is_none() {
        return;
    }
    let k = steps_per_epoch();
    let out = root().join("eval-every");
    let mut c = train_cmd(&out, false);
    c.args(["--eval-every", &k.to_string(), "--eval-episodes", "1", "--eval-execute", "10"]);
    let stdout = run_ok(c);
    assert_same_checkpoints(reference_run(), &out);
    assert_eq!(metrics_of(&out), metrics_of(reference_run()), "metrics.jsonl differs from the run without evaluations");
    let lines: Vec<serde_json::Value> =
        std::fs::read_to_string(out.join("evals.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let steps: Vec<u64> = lines.iter().map(|l| l["step"].as_u64().unwrap()).collect();
    let total = metrics_of(reference_run()).0.len() as u64;
    assert_eq!(steps, (1..=total / k).map(|i| i * k).collect::<Vec<_>>(), "evaluation steps");
    for l in &lines {
        let rate = l["success"].as_f64().unwrap();
        assert!((0.0..=1.0).contains(&rate) && l["tasks"]["CloseDrawer"].as_f64() == Some(rate), "{l}");
        assert_eq!(l["split"], "eval");
    }
    assert_eq!(stdout.matches("eval at step").count(), lines.len(), "{stdout}");
    let bad = fpv().args(["train", "--config"]).arg(config()).arg("--data").arg(demos()).arg("--out").arg(root().join("eval-zero")).args(["--eval-every", "0"]).output().unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("--eval-every 0"), "{}", String::from_utf8_lossy(&bad.stderr));
}

/// `fpv fit --first-frames`: the eval's rebuild of each demo's kitchen gives exactly the stored
/// first observation, and the open-loop table covers every demo.
#[test]
fn fit_compares_first_frames_and_reports_every_demo() {
    if common::text().is_none() {
        return;
    }
    let mut c = fpv();
    c.arg("fit").arg("--run").arg(reference_run()).arg("--data").arg(demos()).arg("--first-frames");
    let out = run_ok(c);
    let frames: Vec<&str> = out.lines().filter(|l| l.starts_with("CloseDrawer ")).collect();
    assert_eq!(frames.len(), 2, "{out}");
    for l in frames {
        let v: Vec<f64> = l.split_whitespace().skip(2).map(|x| x.parse().unwrap()).collect();
        assert_eq!(v, [0.0; 4], "the first observation differs from the stored one: {l}");
    }
    assert!(out.contains("demo 0") && out.contains("demo 1") && out.lines().any(|l| l.starts_with("all ")), "{out}");
}

/// Training samples clouds larger than the model's down when it loads them, but the run records
/// the demos' own cloud size, which `fpv eval` renders by default (the policy then samples it
/// down as in training).
#[test]
fn a_run_records_its_demos_cloud_size_not_the_models() {
    let dir = root().join("points96");
    std::fs::create_dir_all(&dir).unwrap();
    let data = dir.join("CloseDrawer.hdf5");
    let mut c = fpv();
    c.args(["collect", "--task", "CloseDrawer", "--demos", "1", "--image-size", "32", "--points", "96", "--seed", "0", "--out"]).arg(&data);
    run_ok(c);
    let run = dir.join("run");
    let mut c = fpv();
    c.arg("train").arg("--config").arg(config()).arg("--data").arg(&data).arg("--out").arg(&run).args(["--max-steps", "1"]);
    run_ok(c);
    assert!(CONFIG.contains("num_points = 64"), "the config must read fewer points than the demos hold");
    let meta = fpvnet::nn::checkpoint::read_checkpoint_meta(&run.join("model.safetensors")).unwrap();
    assert_eq!(meta.config["data_points"].as_u64(), Some(96), "{}", meta.config);
}

/// `collect --policy --takeover K`: the policy drives for its first k <= K steps, then the expert;
/// only the expert's part is recorded, so a demo starts where the policy left the hand (not at
/// the kitchen's initial state) and every stored action is the expert's.
#[test]
fn collect_with_a_takeover_records_the_experts_part() {
    if common::text().is_none() {
        return;
    }
    let out = root().join("takeover.hdf5");
    let _ = std::fs::remove_file(&out);
    let mut c = collect_cmd(&out, 1);
    c.arg("--policy").arg(reference_run()).args(["--takeover", "4", "--max-attempts", "4"]);
    run_ok(c);
    let f = fpvnet::data::hdf5::DemoFile::open(&out).unwrap();
    assert_eq!(f.len(), 1);
    let ep = f.read_demo(0).unwrap();
    let seed = ep.seed.unwrap();
    // The expert's own demo of the same kitchen, from its initial state.
    let fresh = root().join(format!("takeover-ref-{seed}.hdf5"));
    let _ = std::fs::remove_file(&fresh);
    let mut c = fpv();
    c.args(["collect", "--task", "CloseDrawer", "--demos", "1", "--max-attempts", "1", "--image-size", "32", "--points", "64", "--noise", "0"]);
    c.args(["--seed", &seed.to_string(), "--crop=-0.9,-0.6,-0.5,0.9,0.3,0.2", "--out"]).arg(&fresh);
    run_ok(c);
    let start = fpvnet::data::hdf5::DemoFile::open(&fresh).unwrap().read_demo(0).unwrap();
    let moved: f32 = (0..3).map(|i| (ep.eef_pos[i] - start.eef_pos[i]).powi(2)).sum::<f32>().sqrt();
    assert!(moved > 1e-4, "the recorded demo must start after the policy's steps, {moved} m from the initial hand");
    assert!(ep.len() < start.len() + 250 && ep.actions.iter().all(|a| a.is_finite() && a.abs() <= 1.0 + 1e-6));
    assert_eq!(ep.chunk_len, 0, "a taken-over demo is the expert's own: its next actions are its chunks");
    let mut bad = collect_cmd(&root().join("t0.hdf5"), 1);
    let bad = bad.arg("--policy").arg(reference_run()).args(["--takeover", "0"]).output().unwrap();
    assert!(!bad.status.success() && String::from_utf8_lossy(&bad.stderr).contains("--takeover must be at least 1"), "{}", String::from_utf8_lossy(&bad.stderr));
}
