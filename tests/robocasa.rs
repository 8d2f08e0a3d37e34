//! robomimic / RoboCasa file compatibility, end to end through the `fpv` binary:
//! * a tiny synthetic file in RoboCasa's naming (its cameras, 12-wide `actions` with the arm's
//!   part in `action_dict/`, x-y-z-w quaternions, `ep_meta` instructions, a `mask/train` written
//!   the way h5py writes it) trains for a few steps with `configs/robocasa_rgb_tiny.toml`, on the
//!   masked demos only; a point-cloud model is refused with the missing key named;
//! * a freshly collected file has what robomimic's loaders read by default (`next_obs`,
//!   `mask/train` / `mask/valid`, `env_args["type"]`), and with `next_obs` and `mask/` deleted (a
//!   file written before they existed) it still trains, on every demo.
#![cfg(feature = "sim")]

use std::path::{Path, PathBuf};
use std::process::Command;

use hdf5::types::{FixedAscii, VarLenUnicode};

fn fpv() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fpv"))
}

fn tmpdir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fpv-robocasa-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(cmd: &mut Command) -> (bool, String) {
    let out = cmd.output().expect("spawn fpv");
    (out.status.success(), format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr)))
}

/// Whether `fpv train` can run here: it needs the text model (skipped without it unless
/// `REQUIRE_MODEL=1` or `CI` ask for a failure, as in the other training tests).
fn have_text_model() -> bool {
    match fpvnet::text::TextEncoder::load_default() {
        Ok(_) => true,
        Err(e) => {
            if std::env::var("REQUIRE_MODEL").as_deref() == Ok("1") || std::env::var("CI").is_ok() {
                panic!("the text model is required here: {e}");
            }
            eprintln!("skipping: {e}");
            false
        }
    }
}

fn put<T: hdf5::H5Type>(g: &hdf5::Group, name: &str, data: &[T], shape: &[usize]) {
    let v = ndarray::ArrayViewD::from_shape(ndarray::IxDyn(shape), data).unwrap();
    g.new_dataset_builder().with_data(v).create(name).unwrap_or_else(|e| panic!("{name}: {e}"));
}

fn str_attr(loc: &hdf5::Location, name: &str, value: &str) {
    let v: VarLenUnicode = value.parse().unwrap();
    loc.new_attr::<VarLenUnicode>().shape(()).create(name).unwrap().as_writer().write_scalar(&v).unwrap();
}

const CAMS: [&str; 3] = ["robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand"];

/// Three demos of 7, 8 and 9 steps in RoboCasa's layout at 64 px; `mask/train` lists demo_0 and
/// demo_2 (fixed-length strings, as robomimic's `create_hdf5_filter_key` writes them).
fn write_robocasa_file(path: &Path) {
    let h = hdf5::File::create(path).unwrap();
    let data = h.create_group("data").unwrap();
    str_attr(
        &data,
        "env_args",
        r#"{"env_name": "OpenSingleDoor", "type": 1, "env_kwargs": {"robots": "PandaOmron", "camera_names": ["robot0_agentview_left", "robot0_agentview_right", "robot0_eye_in_hand"], "camera_heights": 64, "camera_widths": 64}}"#,
    );
    let mut total = 0;
    for d in 0..3usize {
        let t = 7 + d;
        total += t;
        let g = data.create_group(&format!("demo_{d}")).unwrap();
        let obs = g.create_group("obs").unwrap();
        let ad = g.create_group("action_dict").unwrap();
        let wave = |k: usize, s: f64| (0..t).flat_map(move |i| (0..k).map(move |j| ((i * 7 + j * 3 + d) as f64 * s).sin())).collect::<Vec<f64>>();
        put(&g, "actions", &wave(12, 0.3), &[t, 12]);
        put(&ad, "rel_pos", &wave(3, 0.2), &[t, 3]);
        put(&ad, "rel_rot_axis_angle", &wave(3, 0.1), &[t, 3]);
        put(&ad, "gripper", &(0..t).map(|i| if i > 3 { 1.0 } else { -1.0 }).collect::<Vec<f64>>(), &[t, 1]);
        put(&ad, "base", &vec![0.0f64; t * 3], &[t, 3]);
        for (c, cam) in CAMS.iter().enumerate() {
            let img: Vec<u8> = (0..t * 64 * 64 * 3).map(|i| ((i / 3 + c * 50 + d * 13) % 253) as u8).collect();
            put(&obs, &format!("{cam}_image"), &img, &[t, 64, 64, 3]);
        }
        put(&obs, "robot0_eef_pos", &wave(3, 0.05), &[t, 3]);
        put(&obs, "robot0_eef_quat", &(0..t).flat_map(|_| [0.0f64, 0.0, 0.0, 1.0]).collect::<Vec<_>>(), &[t, 4]);
        put(&obs, "robot0_gripper_qpos", &wave(2, 0.02), &[t, 2]);
        put(&obs, "robot0_joint_pos", &wave(7, 0.01), &[t, 7]);
        put(&obs, "robot0_base_to_eef_pos", &wave(3, 0.04), &[t, 3]);
        put(&g, "states", &wave(20, 0.01), &[t, 20]);
        put(&g, "rewards", &vec![0.0f64; t], &[t]);
        put(&g, "dones", &(0..t).map(|i| (i + 1 == t) as i64).collect::<Vec<_>>(), &[t]);
        str_attr(&g, "model_file", "<mujoco model=\"robocasa\"/>");
        let lang = if d == 1 { "close the door" } else { "open the cabinet door" };
        str_attr(&g, "ep_meta", &format!(r#"{{"lang": "{lang}", "layout_id": {d}, "style_id": 1}}"#));
        g.new_attr::<i64>().shape(()).create("num_samples").unwrap().as_writer().write_scalar(&(t as i64)).unwrap();
    }
    data.new_attr::<i64>().shape(()).create("total").unwrap().as_writer().write_scalar(&(total as i64)).unwrap();
    let mask = h.create_group("mask").unwrap();
    let names = |v: &[&str]| v.iter().map(|s| FixedAscii::<6>::from_ascii(s.as_bytes()).unwrap()).collect::<Vec<_>>();
    mask.new_dataset_builder().with_data(&names(&["demo_0", "demo_2"])[..]).create("train").unwrap();
    mask.new_dataset_builder().with_data(&names(&["demo_1"])[..]).create("valid").unwrap();
}

fn config(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("configs").join(name).display().to_string()
}

fn losses(run: &Path) -> Vec<f64> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    // Step records carry "loss"; epoch records ("epoch_end") do not.
    text.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["loss"].as_f64()).collect()
}

#[test]
fn robocasa_named_file_trains_through_the_key_map() {
    if !have_text_model() {
        return;
    }
    let dir = tmpdir("train");
    let file = dir.join("robocasa.hdf5");
    write_robocasa_file(&file);
    let out = dir.join("run");
    let (ok, text) = run(fpv().args(["train", "--config", &config("robocasa_rgb_tiny.toml"), "--device", "cpu", "--max-steps", "2"]).args([
        "--data",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    assert!(ok, "fpv train failed: {text}");
    // mask/train holds demo_0 (7 steps) and demo_2 (9 steps): 2 demos, 16 steps.
    assert!(text.contains("2 of 3 demos (mask/train)") && text.contains("2 demos, 16 samples"), "{text}");
    let l = losses(&out);
    assert_eq!(l.len(), 2, "two optimiser steps: {l:?}");
    assert!(l.iter().all(|v| v.is_finite() && *v > 0.0), "{l:?}");
    let stored = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(stored.contains("robot0_agentview_left_image") && stored.contains("xyzw"), "the run keeps its key map: {stored}");

    // The same file and key map with a point-cloud model (the tiny FPV-Net): refused before
    // training, naming the key.
    let rc = std::fs::read_to_string(config("robocasa_rgb_tiny.toml")).unwrap();
    let tiny = std::fs::read_to_string(config("tiny.toml")).unwrap() + &rc[rc.find("[data]").unwrap()..];
    let tiny_cfg = dir.join("tiny_robocasa.toml");
    std::fs::write(&tiny_cfg, tiny).unwrap();
    let (ok, text) = run(fpv().args(["train", "--config", tiny_cfg.to_str().unwrap(), "--device", "cpu", "--max-steps", "1"]).args([
        "--data",
        file.to_str().unwrap(),
        "--out",
        dir.join("run-points").to_str().unwrap(),
    ]));
    assert!(!ok, "a point model must not train without point clouds: {text}");
    assert!(text.contains("obs/point_cloud") && text.contains("needs point clouds") && text.contains("rgb_only"), "{text}");
    // Our default names are not in a RoboCasa file: the error says which key is missing.
    let cfg = dir.join("default_keys.toml");
    std::fs::write(&cfg, "name = \"ours\"\n[model]\nimage_size = 64\n[fpvnet]\nvariant = \"rgb_only\"\nresnet_width = 8\nembed_dim = 32\nblocks = 1\n").unwrap();
    let (ok, text) = run(fpv().args(["train", "--config", cfg.to_str().unwrap(), "--device", "cpu", "--max-steps", "1"]).args([
        "--data",
        file.to_str().unwrap(),
        "--out",
        dir.join("run-ours").to_str().unwrap(),
    ]));
    assert!(!ok && text.contains("data/demo_0/actions") && text.contains("12 columns"), "{text}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn collected_file_has_robomimic_groups_and_still_trains_without_them() {
    let dir = tmpdir("collect");
    let file = dir.join("drawer.hdf5");
    let (ok, text) = run(fpv().args(["collect", "--task", "OpenDrawer", "--demos", "2", "--seed", "3", "--image-size", "32", "--points", "256", "--valid-fraction", "0.5"]).args(["--out", file.to_str().unwrap()]));
    assert!(ok, "fpv collect failed: {text}");
    {
        let h = hdf5::File::open(&file).unwrap();
        let env: serde_json::Value = serde_json::from_str(h.group("data").unwrap().attr("env_args").unwrap().read_scalar::<VarLenUnicode>().unwrap().as_str()).unwrap();
        assert_eq!((env["type"].as_i64(), env["env_name"].as_str()), (Some(1), Some("OpenDrawer")));
        for d in ["demo_0", "demo_1"] {
            let obs = h.group(&format!("data/{d}/obs")).unwrap().member_names().unwrap();
            assert_eq!(h.group(&format!("data/{d}/next_obs")).unwrap().member_names().unwrap(), obs);
            let o = h.dataset(&format!("data/{d}/obs/left_agentview_image")).unwrap().read_raw::<u8>().unwrap();
            let n = h.dataset(&format!("data/{d}/next_obs/left_agentview_image")).unwrap().read_raw::<u8>().unwrap();
            let step = 32 * 32 * 3;
            let t = o.len() / step;
            assert_eq!(n[..(t - 1) * step], o[step..], "{d}: next_obs is obs one step later");
            assert_eq!(n[(t - 1) * step..], o[(t - 1) * step..], "{d}: the last step repeats");
        }
    }
    let f = fpvnet::data::hdf5::DemoFile::open(&file).unwrap();
    assert_eq!((f.mask("train").unwrap(), f.mask("valid").unwrap()), (Some(vec![0]), Some(vec![1])), "--valid-fraction 0.5");
    drop(f);
    {
        let h = hdf5::File::open_rw(&file).unwrap();
        h.unlink("mask").unwrap();
        for d in ["demo_0", "demo_1"] {
            h.group(&format!("data/{d}")).unwrap().unlink("next_obs").unwrap();
        }
    }
    let f = fpvnet::data::hdf5::DemoFile::open(&file).unwrap();
    assert_eq!(f.mask("train").unwrap(), None);
    assert_eq!(f.read_demo(1).unwrap().num_points, 256);
    drop(f);
    if !have_text_model() {
        return;
    }
    let cfg = dir.join("small.toml");
    std::fs::write(
        &cfg,
        "name = \"small\"\n[model]\nimage_size = 32\nnum_points = 256\n[fpvnet]\nnum_groups = 16\ngroup_size = 8\npoint_mlp = [16, 32]\nembed_dim = 32\nblocks = 1\nresnet_width = 8\ncond_layers = 1\n[train]\nbatch_size = 8\n",
    )
    .unwrap();
    let out = dir.join("run");
    let (ok, text) = run(fpv().args(["train", "--config", cfg.to_str().unwrap(), "--device", "cpu", "--max-steps", "1"]).args([
        "--data",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]));
    assert!(ok, "fpv train on a file without next_obs and mask/: {text}");
    assert!(text.contains("(2 demos,") && !text.contains("mask/train"), "every demo, no mask: {text}");
    assert_eq!(losses(&out).len(), 1);
    std::fs::remove_dir_all(&dir).ok();
}
