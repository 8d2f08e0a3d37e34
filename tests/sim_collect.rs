//! End to end: `fpv collect --demos 2` on a short task, then the file is read back and its
//! robomimic layout checked key by key; `fpv replay` and `fpv render` run on the result; a wrong
//! task name fails with the valid names. Small images and clouds keep it to seconds on 2 cores.
#![cfg(feature = "sim")]

use std::path::{Path, PathBuf};
use std::process::Command;

use hdf5::types::{FloatSize, IntSize, TypeDescriptor, VarLenUnicode};

const TASK: &str = "OpenDrawer";
const SIZE: usize = 32;
const POINTS: usize = 256;

fn fpv() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fpv"))
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fpv-sim-collect-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("spawn fpv");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "fpv failed: {text}");
    text
}

/// `fpv collect` of TASK at the tests' small image and cloud sizes into `out` (more args follow).
fn small_collect(out: &Path) -> Command {
    let mut c = fpv();
    c.args(["collect", "--task", TASK, "--image-size", &SIZE.to_string(), "--points", &POINTS.to_string(), "--out"]).arg(out);
    c
}

fn dtype(f: &hdf5::File, key: &str) -> TypeDescriptor {
    f.dataset(key).unwrap_or_else(|e| panic!("{key}: {e}")).dtype().unwrap().to_descriptor().unwrap()
}

fn shape(f: &hdf5::File, key: &str) -> Vec<usize> {
    f.dataset(key).unwrap_or_else(|e| panic!("{key}: {e}")).shape()
}

fn check_layout(path: &Path) {
    check_layout_of(path, TASK, 5);
}

fn check_layout_of(path: &Path, task: &str, seed: u64) {
    let f = hdf5::File::open(path).unwrap();
    let data = f.group("data").unwrap();
    let env: serde_json::Value = serde_json::from_str(data.attr("env_args").unwrap().read_scalar::<VarLenUnicode>().unwrap().as_str()).unwrap();
    assert_eq!(env["task"], task);
    assert_eq!(env["split"], "train");
    assert_eq!(env["seed"], seed);
    assert_eq!(env["control_freq"], 20.0);
    assert_eq!(env["camera_names"], serde_json::json!(["left_agentview", "right_agentview", "eye_in_hand"]));
    let mut demos = data.member_names().unwrap();
    demos.sort();
    assert_eq!(demos, ["demo_0", "demo_1"]);
    let mut total = 0;
    for d in &demos {
        let g = data.group(d).unwrap();
        let t = g.attr("num_samples").unwrap().read_scalar::<i64>().unwrap() as usize;
        let horizon = fpvnet::sim::tasks::task_by_name(task).unwrap().horizon;
        assert!(t > 1 && t <= horizon, "{d}: {t} steps (horizon {horizon})");
        total += t;
        let mjcf = g.attr("model_file").unwrap().read_scalar::<VarLenUnicode>().unwrap();
        assert!(mjcf.as_str().contains("<mujoco") && mjcf.as_str().contains("robot0_base"));
        let lang = g.attr("lang").unwrap().read_scalar::<VarLenUnicode>().unwrap();
        assert!(lang.as_str().split_whitespace().count() >= 3, "instruction `{}`", lang.as_str());
        if task == TASK {
            assert!(lang.as_str().contains("drawer"), "instruction `{}`", lang.as_str());
        }
        let k = |s: &str| format!("data/{d}/{s}");
        assert_eq!(shape(&f, &k("actions")), [t, 7]);
        assert_eq!(dtype(&f, &k("actions")), TypeDescriptor::Float(FloatSize::U4));
        for cam in ["left_agentview", "right_agentview", "eye_in_hand"] {
            assert_eq!(shape(&f, &k(&format!("obs/{cam}_image"))), [t, SIZE, SIZE, 3]);
            assert_eq!(dtype(&f, &k(&format!("obs/{cam}_image"))), TypeDescriptor::Unsigned(IntSize::U1));
            assert_eq!(shape(&f, &k(&format!("obs/{cam}_depth"))), [t, SIZE, SIZE, 1]);
            assert_eq!(dtype(&f, &k(&format!("obs/{cam}_depth"))), TypeDescriptor::Float(FloatSize::U4));
        }
        assert_eq!(shape(&f, &k("obs/point_cloud")), [t, POINTS, 6]);
        assert_eq!(shape(&f, &k("obs/robot0_eef_pos")), [t, 3]);
        assert_eq!(shape(&f, &k("obs/robot0_eef_quat")), [t, 4]);
        assert_eq!(shape(&f, &k("obs/robot0_gripper_qpos")), [t, 2]);
        let jp = shape(&f, &k("obs/robot0_joint_pos"));
        assert_eq!(jp[0], t);
        assert!(jp[1] == 6 || jp[1] == 7, "joint_pos {jp:?}");
        let st = shape(&f, &k("states"));
        assert_eq!(st[0], t);
        assert_eq!(dtype(&f, &k("states")), TypeDescriptor::Float(FloatSize::U8));
        assert_eq!(shape(&f, &k("rewards")), [t]);
        assert_eq!(shape(&f, &k("dones")), [t]);
        // Only successful episodes are kept: the last step is done and rewarded.
        let dones = f.dataset(&k("dones")).unwrap().read_raw::<i64>().unwrap();
        let rewards = f.dataset(&k("rewards")).unwrap().read_raw::<f64>().unwrap();
        assert_eq!((dones[t - 1], rewards[t - 1]), (1, 1.0));
        assert!(dones[..t - 1].iter().all(|&x| x == 0));
        // Point colours are in [0, 1]; depth is metric and positive.
        let pc = f.dataset(&k("obs/point_cloud")).unwrap().read_raw::<f32>().unwrap();
        assert!(pc.chunks(6).all(|p| p[3..].iter().all(|c| (0.0..=1.0).contains(c))));
        let depth = f.dataset(&k("obs/left_agentview_depth")).unwrap().read_raw::<f32>().unwrap();
        assert!(depth.iter().all(|&z| z > 0.0 && z.is_finite()));
    }
    assert_eq!(data.attr("total").unwrap().read_scalar::<i64>().unwrap() as usize, total);

    // The library reader agrees with the raw layout.
    let r = fpvnet::data::hdf5::DemoFile::open(path).unwrap();
    assert_eq!(r.len(), 2);
    let ep = r.read_demo(1).unwrap();
    assert_eq!((ep.height, ep.width, ep.num_points), (SIZE, SIZE, POINTS));
    assert_eq!(ep.cameras.len(), 3);
}

#[test]
fn collect_two_demos_then_replay_and_render() {
    let dir = tmpdir("collect");
    let out = dir.join("drawer.hdf5");
    let text = run_ok(fpv().args(["collect", "--task", TASK, "--demos", "2", "--split", "train", "--seed", "5"]).args([
        "--image-size",
        &SIZE.to_string(),
        "--points",
        &POINTS.to_string(),
        "--out",
        out.to_str().unwrap(),
    ]));
    assert!(text.contains("2 demos"), "{text}");
    assert!(out.exists(), "no {}", out.display());
    assert!(!dir.join("drawer.hdf5.partial").exists(), "the .partial must be renamed on success");
    check_layout(&out);

    let gif = dir.join("demo.gif");
    run_ok(fpv().args(["replay", out.to_str().unwrap(), "--demo", "1", "--size", "32", "--out", gif.to_str().unwrap()]));
    let bytes = std::fs::read(&gif).unwrap();
    assert!(bytes.starts_with(b"GIF89a") && bytes.len() > 200, "not a GIF: {} bytes", bytes.len());
    let bad = fpv().args(["replay", out.to_str().unwrap(), "--demo", "7", "--out", gif.to_str().unwrap()]).output().unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("out of range"));

    let pics = dir.join("render");
    run_ok(fpv().args(["render", "--task", TASK, "--seed", "1", "--image-size", "32", "--points", "256", "--out", pics.to_str().unwrap()]));
    for name in ["left_agentview.png", "right_agentview_depth.png", "eye_in_hand.png", "point_cloud.png"] {
        let b = std::fs::read(pics.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert!(b.starts_with(b"\x89PNG"), "{name} is not a PNG");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn unknown_task_lists_valid_names() {
    let dir = tmpdir("unknown");
    let out = fpv().args(["collect", "--task", "OpenTheFridge", "--demos", "1", "--out"]).arg(dir.join("x.hdf5")).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("OpenTheFridge") && err.contains("OpenDrawer") && err.contains("CoffeeServeMug"), "{err}");
    assert!(!dir.join("x.hdf5.partial").exists(), "a rejected run must not leave a file");
    std::fs::remove_dir_all(&dir).ok();
}

/// Issue 4's bar: for every one of the 24 tasks, `fpv collect --demos 2` writes a valid file.
#[test]
fn every_task_collects_two_demos() {
    let dir = tmpdir("all");
    for t in fpvnet::sim::tasks::all_tasks() {
        let out = dir.join(format!("{}.hdf5", t.name));
        let text = run_ok(fpv().args(["collect", "--task", t.name, "--demos", "2", "--split", "train", "--seed", "5"]).args([
            "--image-size",
            &SIZE.to_string(),
            "--points",
            &POINTS.to_string(),
            "--out",
            out.to_str().unwrap(),
        ]));
        assert!(text.contains("2 demos"), "{}: {text}", t.name);
        check_layout_of(&out, t.name, 5);
        std::fs::remove_file(&out).ok();
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `--jobs` changes how many episodes run at once, never what is collected: the same seeds give
/// the same demos in the same order, step for step (actions, clouds, proprioception, images).
#[test]
fn collect_output_does_not_depend_on_jobs() {
    let dir = tmpdir("jobs");
    let mut files = Vec::new();
    for jobs in ["1", "3"] {
        let out = dir.join(format!("jobs{jobs}.hdf5"));
        let text = run_ok(small_collect(&out).args(["--demos", "3", "--seed", "11", "--jobs", jobs]));
        assert!(text.contains("3 demos"), "--jobs {jobs}: {text}");
        files.push(fpvnet::data::hdf5::DemoFile::open(&out).unwrap());
    }
    assert_eq!(files[0].len(), files[1].len());
    assert_eq!(files[0].mask("train").unwrap(), files[1].mask("train").unwrap());
    for i in 0..files[0].len() {
        let (a, b) = (files[0].read_demo(i).unwrap(), files[1].read_demo(i).unwrap());
        assert_eq!(a.seed, b.seed, "demo {i}");
        assert_eq!(a.lang, b.lang, "demo {i}");
        assert_eq!(a.actions, b.actions, "demo {i}: actions");
        assert_eq!(a.point_cloud, b.point_cloud, "demo {i}: point clouds");
        assert_eq!(a.eef_pos, b.eef_pos, "demo {i}: proprioception");
        assert_eq!(a.images, b.images, "demo {i}: images");
    }
    let bad = fpv().args(["collect", "--task", TASK, "--demos", "1", "--jobs", "0", "--out"]).arg(dir.join("zero.hdf5")).output().unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--jobs 0: expected at least 1"), "{}", String::from_utf8_lossy(&bad.stderr));
    std::fs::remove_dir_all(&dir).ok();
}

/// `--noise-seed` perturbs the same kitchens differently: the first observation of each demo is
/// the same scene, the paths differ; the file records its noise seed, and resuming a file with
/// another noise seed is refused before anything is written.
#[test]
fn noise_seed_gives_other_demos_of_the_same_kitchens() {
    let dir = tmpdir("noise-seed");
    let mut files = Vec::new();
    for ns in ["0", "1"] {
        let out = dir.join(format!("noise{ns}.hdf5"));
        let text = run_ok(small_collect(&out).args(["--demos", "1", "--seed", "5", "--noise-seed", ns]));
        assert!(text.contains("1 demos"), "--noise-seed {ns}: {text}");
        let f = fpvnet::data::hdf5::DemoFile::open(&out).unwrap();
        assert_eq!(f.env_args().unwrap().noise_seed, ns.parse::<u64>().unwrap());
        files.push(f);
    }
    let (a, b) = (files[0].read_demo(0).unwrap(), files[1].read_demo(0).unwrap());
    assert_eq!((a.seed, &a.lang), (b.seed, &b.lang));
    let n = POINTS * fpvnet::data::POINT_DIM;
    assert_eq!(a.point_cloud[..n], b.point_cloud[..n], "the first observation is the same kitchen and state");
    assert_eq!(a.eef_pos[..3], b.eef_pos[..3]);
    assert_ne!(a.eef_pos, b.eef_pos, "other noise moves the hand along another path");
    drop(files); // HDF5 locks open files
    // Resuming with another noise seed would mix two noise streams in one file.
    let out = dir.join("noise1.hdf5");
    std::fs::rename(&out, dir.join("noise1.hdf5.partial")).unwrap();
    let bad = small_collect(&out).args(["--demos", "2", "--seed", "5", "--noise-seed", "2", "--resume"]).output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success(), "{err}");
    assert!(err.contains("noise_seed"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn resume_without_a_partial_collects_and_keeps_a_finished_file() {
    // As `fpv train --resume` without a checkpoint: nothing to resume starts from the first seed,
    // and a file that the same command finished is kept, so `--group ... --resume` goes on past
    // the tasks an interrupted run had finished.
    let dir = tmpdir("resume_fresh");
    let out = dir.join("d.hdf5");
    let first = run_ok(small_collect(&out).args(["--demos", "1", "--seed", "5", "--resume"]));
    assert!(first.contains("1 demos"), "{first}");
    let bytes = std::fs::read(&out).unwrap();
    let again = run_ok(small_collect(&out).args(["--demos", "1", "--seed", "5", "--resume"]));
    assert!(again.contains("already holds its 1 demos"), "{again}");
    assert_eq!(std::fs::read(&out).unwrap(), bytes, "a kept file is not rewritten");
    let other = small_collect(&out).args(["--demos", "1", "--seed", "6", "--resume"]).output().unwrap();
    let err = String::from_utf8_lossy(&other.stderr);
    assert!(!other.status.success() && err.contains("is finished"), "{err}");
    assert_eq!(std::fs::read(&out).unwrap(), bytes, "a refused --resume leaves the file as it was");
    std::fs::remove_dir_all(&dir).ok();
}
