//! The bad-input table: every class of `fpv collect` / `train` / `eval` argument (out-of-range and
//! overflowing numbers, unparsable values, unknown names, conflicting flags, paths that are
//! missing, duplicated, of the wrong kind or already taken, resumes that do not match) and every
//! file type the commands read (TOML config, HDF5 demos, safetensors checkpoint: zero-byte,
//! truncated, wrong type, missing key, wrong shape, NaN) -> the exit code and an error that names
//! what was expected and what was found. After every case, every file already on disk is
//! byte-for-byte what it was, and no output the refused command was pointed at exists.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn fpv() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_fpv"));
    // One compute thread and no fsync: on a loaded 2-core machine both cost minutes (see
    // fpvnet::fsio); neither changes what is tested (kills, not power loss; every run of a test
    // uses the same thread count).
    c.env("FPV_DEVICE", "cpu").env("RAYON_NUM_THREADS", "1").env("FPV_FSYNC", "0").env_remove("FPV_FAULT_PAUSE");
    c
}

fn run_ok(mut c: Command) {
    let o = c.output().unwrap();
    assert!(o.status.success(), "{c:?} failed ({}):\n{}", o.status, String::from_utf8_lossy(&o.stderr));
}

/// Every file under `dir` with its bytes.
fn snapshot(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(p.clone(), std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

/// One row of the table.
struct Case {
    what: String,
    args: Vec<String>,
    env: Vec<(&'static str, &'static str)>,
    code: i32,
    expect: Vec<&'static str>,
    /// Outputs the command names that must not exist afterwards.
    absent: Vec<PathBuf>,
}

fn case(what: &str, args: &[&str], code: i32, expect: &[&'static str]) -> Case {
    Case { what: what.into(), args: args.iter().map(|s| s.to_string()).collect(), env: Vec::new(), code, expect: expect.to_vec(), absent: Vec::new() }
}

fn s(p: &Path) -> String {
    p.to_string_lossy().into_owned()
}

/// Rewrites `data/demo_0/<key>` of the HDF5 file `path` (relative to the demo group): removed,
/// or replaced by `f32` data of `shape` (with `nan` at the first value when asked).
fn edit_demo(path: &Path, key: &str, replace: Option<(&[usize], bool)>) {
    let h = hdf5::File::open_rw(path).unwrap();
    let g = h.group("data/demo_0").unwrap();
    let old: Option<Vec<f32>> = g.dataset(key).ok().and_then(|d| d.read_raw::<f32>().ok());
    g.unlink(key).unwrap();
    if let Some((shape, nan)) = replace {
        let n: usize = shape.iter().product();
        let mut v: Vec<f32> = old.unwrap_or_default();
        v.resize(n, 0.0);
        if nan {
            v[0] = f32::NAN;
        }
        let arr = ndarray::ArrayD::from_shape_vec(shape.to_vec(), v).unwrap();
        g.new_dataset_builder().with_data(&arr).create(key).unwrap();
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        if p.is_file() {
            std::fs::copy(&p, to.join(p.file_name().unwrap())).unwrap();
        }
    }
}

#[test]
fn bad_inputs_are_refused_clearly_and_change_nothing() {
    if common::text().is_none() {
        return;
    }
    let root = std::env::temp_dir().join(format!("fpvnet-bad-inputs-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    // Good inputs: one tiny demo file, a tiny config, a finished one-epoch run.
    let good = root.join("good.hdf5");
    let mut c = fpv();
    c.args(["collect", "--task", "CloseDrawer", "--demos", "1", "--image-size", "32", "--points", "64", "--seed", "0", "--out"]).arg(&good);
    run_ok(c);
    let cfg = root.join("tiny.toml");
    std::fs::write(&cfg, common::TINY_CLI_CONFIG.replace("epochs = 3", "epochs = 1")).unwrap();
    let run = root.join("run");
    let mut c = fpv();
    c.arg("train").arg("--config").arg(&cfg).arg("--data").arg(&good).arg("--out").arg(&run);
    run_ok(c);
    let t = hdf5::File::open(&good).unwrap().dataset("data/demo_0/actions").unwrap().shape()[0];

    let mut cases: Vec<Case> = Vec::new();
    let new_out = root.join("new.hdf5");
    let collect = |extra: &[&str]| {
        let mut v = vec!["collect", "--task", "CloseDrawer"];
        // A base flag that the case sets itself is left out (clap refuses a repeated flag).
        for (flag, value) in [("--demos", "1"), ("--image-size", "32"), ("--points", "64")] {
            if !extra.contains(&flag) {
                v.extend([flag, value]);
            }
        }
        v.extend_from_slice(extra);
        v.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    let with_out = |mut v: Vec<String>, out: &Path| {
        v.push("--out".into());
        v.push(s(out));
        v
    };
    let mut add_collect = |what: &str, extra: &[&str], code: i32, expect: &[&'static str]| {
        let mut c = case(what, &[], code, expect);
        c.args = with_out(collect(extra), &new_out);
        c.absent = vec![new_out.clone(), fpvnet::data::hdf5::partial_path(&new_out)];
        cases.push(c);
    };
    // --- collect: numbers, names, boxes, flags.
    add_collect("collect --demos 0", &["--demos", "0"], 1, &["--demos must be at least 1"]);
    add_collect("collect --demos 2^63 (overflows the attempt limit)", &["--demos", "9223372036854775808"], 1, &["--demos 9223372036854775808", "overflows"]);
    add_collect("collect --demos abc", &["--demos", "abc"], 2, &["invalid value 'abc'", "--demos"]);
    add_collect("collect --seed u64::MAX (seeds would wrap)", &["--seed", "18446744073709551615"], 1, &["--seed 18446744073709551615", "u64::MAX"]);
    add_collect("collect --seed -1", &["--seed", "-1"], 2, &["unexpected argument '-1'"]);
    add_collect("collect --max-attempts 0", &["--max-attempts", "0"], 1, &["--max-attempts must be at least 1 (got 0)"]);
    add_collect("collect --image-size 0", &["--image-size", "0"], 1, &["at least 1", "got 0"]);
    add_collect("collect --split nope", &["--split", "nope"], 1, &["nope"]);
    add_collect("collect --crop with NaN", &["--crop", "nan,0,0,1,1,1"], 2, &["crop box", "NaN or infinity"]);
    add_collect("collect --crop empty box", &["--crop", "0,0,0,0,1,1"], 2, &["crop box", "empty box"]);
    add_collect("collect --crop five numbers", &["--crop", "0,0,0,1,1"], 2, &["six numbers", "found 5"]);
    add_collect("collect --crop outside the kitchen", &["--crop", "50,50,50,60,60,60"], 1, &["no point of the scene lies inside the crop box"]);
    add_collect("collect --task and --group", &["--group", "Drawer"], 2, &["--group", "cannot be used with"]);
    {
        let mut c = case("collect --task Nope", &[], 1, &["Nope"]);
        c.args = vec!["collect".into(), "--task".into(), "Nope".into(), "--out".into(), s(&new_out)];
        c.absent = vec![new_out.clone()];
        cases.push(c);
        let mut c = case("collect --group Nope", &[], 1, &["Nope"]);
        c.args = vec!["collect".into(), "--group".into(), "Nope".into(), "--out".into(), s(&root.join("newdir"))];
        c.absent = vec![root.join("newdir")];
        cases.push(c);
    }
    let mut c = case("collect over an existing .hdf5 without --force", &[], 1, &["already exists", "--force"]);
    c.args = with_out(collect(&[]), &good);
    cases.push(c);
    // --resume without a .partial keeps a file finished with the same settings, and refuses one
    // finished with others (here 1 demo, not 2) instead of touching it.
    let mut c = case("collect --resume over a finished file of other settings", &[], 1, &["--resume", "is finished, with 1 demos", "not the 2 demos"]);
    c.args = with_out(collect(&["--resume", "--demos", "2"]), &good);
    cases.push(c);
    let mut c = case("collect --task with --out an existing folder", &[], 1, &["is a folder", "--group"]);
    c.args = with_out(collect(&[]), &run);
    cases.push(c);
    let part_out = root.join("partial-run/CloseDrawer.hdf5");
    std::fs::create_dir_all(part_out.parent().unwrap()).unwrap();
    std::fs::copy(&good, fpvnet::data::hdf5::partial_path(&part_out)).unwrap();
    let mut c = case("collect --resume with another --seed", &[], 1, &["was collected with --seed 0, not 5"]);
    c.args = with_out(collect(&["--resume", "--seed", "5"]), &part_out);
    c.absent = vec![part_out.clone()];
    cases.push(c);
    let mut c = case("collect with FPV_DEVICE=quantum", &[], 2, &["FPV_DEVICE=\"quantum\"", "expected one of cpu, gpu, auto"]);
    c.args = with_out(collect(&[]), &new_out);
    c.env = vec![("FPV_DEVICE", "quantum")];
    c.absent = vec![new_out.clone()];
    cases.push(c);

    // --- train: configs, demo files, flags, resumes.
    let new_run = root.join("new-run");
    let train = |config: &Path, data: &[&Path], extra: &[&str]| {
        let mut v = vec!["train".to_string(), "--config".into(), s(config), "--data".into()];
        v.extend(data.iter().map(|d| s(d)));
        v.extend(["--out".to_string(), s(&new_run)]);
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    let bad_cfg = |name: &str, text: &[u8]| {
        let p = root.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let full_cfg = std::fs::read(&cfg).unwrap();
    let cfg_cases: Vec<(&str, PathBuf, Vec<&'static str>)> = vec![
        ("config missing", root.join("missing.toml"), vec!["missing.toml", "No such file"]),
        ("config zero-byte", bad_cfg("empty.toml", b""), vec!["empty.toml", "the file is empty", "expected a TOML config"]),
        ("config truncated", bad_cfg("cut.toml", &full_cfg[..full_cfg.windows(4).position(|w| w == b"[16,").unwrap() + 4]), vec!["cut.toml", "point_mlp"]),
        ("config wrong type (epochs = \"many\")", bad_cfg("type.toml", common::TINY_CLI_CONFIG.replace("epochs = 3", "epochs = \"many\"").as_bytes()), vec!["type.toml", "epochs", "expected usize"]),
        ("config unknown key", bad_cfg("unknown.toml", common::TINY_CLI_CONFIG.replace("epochs = 3", "epochz = 3").as_bytes()), vec!["unknown.toml", "unknown field `epochz`", "expected one of"]),
        ("config lr = nan", bad_cfg("nan.toml", common::TINY_CLI_CONFIG.replace("lr = 1e-3", "lr = nan").as_bytes()), vec!["nan.toml", "train.lr (NaN) must be positive"]),
        ("config wrong file type (HDF5)", good.clone(), vec!["good.hdf5"]),
    ];
    for (what, p, expect) in cfg_cases {
        let mut c = case(&format!("train: {what}"), &[], 1, &[]);
        c.args = train(&p, &[&good], &[]);
        c.expect = expect;
        c.absent = vec![new_run.clone()];
        cases.push(c);
    }
    // Demo files: each corruption of a copy of the good file.
    let demo = |name: &str, edit: &dyn Fn(&Path)| {
        let p = root.join(name);
        std::fs::copy(&good, &p).unwrap();
        edit(&p);
        p
    };
    let good_bytes = std::fs::read(&good).unwrap();
    let (tt, ttt) = (t, t - 3);
    let hdf5_cases: Vec<(&str, PathBuf, Vec<&'static str>)> = vec![
        ("demo file zero-byte", demo("zero.hdf5", &|p| std::fs::write(p, b"").unwrap()), vec!["zero.hdf5", "as HDF5"]),
        ("demo file truncated", demo("cut.hdf5", &|p| std::fs::write(p, &good_bytes[..good_bytes.len() / 2]).unwrap()), vec!["cut.hdf5"]),
        ("demo file wrong type (text)", demo("text.hdf5", &|p| std::fs::write(p, b"not an hdf5 file\n").unwrap()), vec!["text.hdf5", "as HDF5"]),
        ("demo file missing obs/point_cloud", demo("nopc.hdf5", &|p| edit_demo(p, "obs/point_cloud", None)), vec!["obs/point_cloud is missing", "needs point clouds"]),
        ("demo file missing actions", demo("noact.hdf5", &|p| edit_demo(p, "actions", None)), vec!["noact.hdf5", "actions", "missing"]),
        ("demo file actions [T, 6]", demo("act6.hdf5", &|p| edit_demo(p, "actions", Some((&[tt, 6], false)))), vec!["act6.hdf5", "actions", "6 columns, expected 7"]),
        ("demo file actions shorter than observations", demo("short.hdf5", &|p| edit_demo(p, "actions", Some((&[ttt, 7], false)))), vec!["short.hdf5", "steps but", "expected one action per observation"]),
        ("demo file NaN action", demo("nan.hdf5", &|p| edit_demo(p, "actions", Some((&[tt, 7], true)))), vec!["nan.hdf5", "actions", "NaN", "expected finite numbers"]),
        ("demo file NaN point", demo("nanpc.hdf5", &|p| edit_demo(p, "obs/point_cloud", Some((&[tt, 64, 6], true)))), vec!["nanpc.hdf5", "point_cloud", "NaN", "expected finite numbers"]),
    ];
    for (what, p, expect) in hdf5_cases {
        let mut c = case(&format!("train: {what}"), &[], 1, &[]);
        c.args = train(&cfg, &[&p], &[]);
        c.expect = expect;
        c.absent = vec![new_run.clone()];
        cases.push(c);
    }
    let empty_dir = root.join("empty-dir");
    std::fs::create_dir_all(&empty_dir).unwrap();
    let data_dir = root.join("data-dir");
    std::fs::create_dir_all(&data_dir).unwrap();
    std::fs::copy(&good, data_dir.join("good.hdf5")).unwrap();
    let alias = data_dir.join("../data-dir/good.hdf5");
    let train_cases: Vec<(&str, Vec<String>, i32, Vec<&'static str>, Vec<(&'static str, &'static str)>)> = vec![
        ("train --data missing", train(&cfg, &[&root.join("nope.hdf5")], &[]), 1, vec!["--data", "nope.hdf5", "no such file or folder"], vec![]),
        ("train --data an empty folder", train(&cfg, &[&empty_dir], &[]), 1, vec!["empty-dir", "holds no .hdf5 files"], vec![]),
        ("train --data the same file twice", train(&cfg, &[&good, &good], &[]), 1, vec!["more than once"], vec![]),
        ("train --data a file and its folder", train(&cfg, &[&data_dir, &alias], &[]), 1, vec!["more than once"], vec![]),
        ("train --device quantum", train(&cfg, &[&good], &["--device", "quantum"]), 1, vec!["--device quantum", "expected one of cpu, gpu, auto", "\"quantum\""], vec![]),
        ("train FPV_DEVICE=quantum", train(&cfg, &[&good], &[]), 2, vec!["FPV_DEVICE=\"quantum\"", "expected one of cpu, gpu, auto"], vec![("FPV_DEVICE", "quantum")]),
        ("train --max-steps -1", train(&cfg, &[&good], &["--max-steps", "-1"]), 2, vec!["unexpected argument '-1'"], vec![]),
        ("train --epochs x", train(&cfg, &[&good], &["--epochs", "x"]), 2, vec!["invalid value 'x'", "--epochs"], vec![]),
    ];
    for (what, args, code, expect, env) in train_cases {
        let mut c = case(what, &[], code, &[]);
        c.args = args;
        c.expect = expect;
        c.env = env;
        c.absent = vec![new_run.clone()];
        cases.push(c);
    }
    let on_run = |extra: &[&str], config: &Path| {
        let mut v = vec!["train".to_string(), "--config".into(), s(config), "--data".into(), s(&good), "--out".into(), s(&run)];
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    let other_model = bad_cfg("other-model.toml", common::TINY_CLI_CONFIG.replace("embed_dim = 32", "embed_dim = 16").as_bytes());
    let other_seed = bad_cfg("other-seed.toml", format!("{}seed = 7\n", common::TINY_CLI_CONFIG.replace("epochs = 3", "epochs = 1")).as_bytes());
    let mut c = case("train a new run into a finished one", &[], 1, &["already holds a run", "--resume"]);
    c.args = on_run(&[], &cfg);
    cases.push(c);
    let mut c = case("train --resume with another model", &[], 1, &["fpvnet.embed_dim: 32 in the run, 16 now"]);
    c.args = on_run(&["--resume"], &other_model);
    cases.push(c);
    let mut c = case("train --resume with another seed", &[], 1, &["train.seed: 0 in the run, 7 now"]);
    c.args = on_run(&["--resume"], &other_seed);
    cases.push(c);
    let mut c = case("train --resume --max-steps 1 on a finished run (exit 0, nothing written)", &[], 0, &["nothing to train", "nothing was written"]);
    c.args = on_run(&["--resume", "--max-steps", "1"], &cfg);
    cases.push(c);
    let mut c = case("train --max-steps 0 (exit 0, nothing written)", &[], 0, &["nothing to train", "nothing was written"]);
    c.args = train(&cfg, &[&good], &["--max-steps", "0"]);
    c.absent = vec![new_run.clone()];
    cases.push(c);
    let mut c = case("train --epochs 0 (exit 0, nothing written)", &[], 0, &["nothing to train", "nothing was written"]);
    c.args = train(&cfg, &[&good], &["--epochs", "0"]);
    c.absent = vec![new_run.clone()];
    cases.push(c);

    // --- eval: run folders with each corruption, and the arguments.
    let eval_out = root.join("eval-out");
    let eval = |run: &Path, extra: &[&str]| {
        let mut v = vec!["eval".to_string(), "--run".into(), s(run)];
        // A base flag that the case sets itself is left out (clap refuses a repeated flag).
        for (flag, value) in [("--tasks", "CloseDrawer"), ("--episodes", "1")] {
            if !extra.contains(&flag) {
                v.extend([flag.to_string(), value.to_string()]);
            }
        }
        v.extend(["--no-gif".to_string(), "--out".into(), s(&eval_out)]);
        v.extend(extra.iter().map(|x| x.to_string()));
        v
    };
    let ema = fpvnet::train::EMA_FILE;
    let ema_bytes = std::fs::read(run.join(ema)).unwrap();
    let bad_run = |name: &str, edit: &dyn Fn(&Path)| {
        let d = root.join(name);
        copy_dir(&run, &d);
        edit(&d);
        d
    };
    let rewrite_ema = |d: &Path, f: &dyn Fn(&mut Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>)| {
        let st = safetensors::SafeTensors::deserialize(&ema_bytes).unwrap();
        let (_, meta) = safetensors::SafeTensors::read_metadata(&ema_bytes).unwrap();
        let mut v: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = st.tensors().into_iter().map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        f(&mut v);
        let views: Vec<(String, safetensors::tensor::TensorView)> = v.iter().map(|(n, d, s, b)| (n.clone(), safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap())).collect();
        std::fs::write(d.join(ema), safetensors::serialize(views, meta.metadata().clone()).unwrap()).unwrap();
    };
    let eval_cases: Vec<(&str, PathBuf, Vec<&'static str>)> = vec![
        ("eval: no run folder", root.join("no-run"), vec!["no-run", "config.toml", "No such file"]),
        ("eval: run without config.toml", bad_run("run-nocfg", &|d| std::fs::remove_file(d.join("config.toml")).unwrap()), vec!["config.toml", "No such file"]),
        ("eval: ema zero-byte", bad_run("run-zero", &|d| std::fs::write(d.join(ema), b"").unwrap()), vec!["ema.safetensors", "corrupt"]),
        ("eval: ema truncated", bad_run("run-cut", &|d| std::fs::write(d.join(ema), &ema_bytes[..ema_bytes.len() / 2]).unwrap()), vec!["ema.safetensors", "corrupt"]),
        ("eval: ema wrong type (text)", bad_run("run-text", &|d| std::fs::write(d.join(ema), b"{\"not\": \"safetensors\"}").unwrap()), vec!["ema.safetensors", "corrupt"]),
        ("eval: ema missing a tensor", bad_run("run-missing", &|d| rewrite_ema(d, &|v| {
            v.remove(0);
        })), vec!["ema.safetensors", "missing from the file"]),
        ("eval: ema tensor of the wrong shape", bad_run("run-shape", &|d| std::fs::write(d.join("config.toml"), std::fs::read_to_string(d.join("config.toml")).unwrap().replace("embed_dim = 32", "embed_dim = 16")).unwrap()), vec!["does not match the model", "in file, model expects"]),
        ("eval: ema with a NaN weight", bad_run("run-nan", &|d| rewrite_ema(d, &|v| {
            let i = v.iter().position(|x| x.1 == safetensors::Dtype::F32 && !x.3.is_empty()).unwrap();
            v[i].3[..4].copy_from_slice(&f32::NAN.to_le_bytes());
        })), vec!["ema.safetensors", "non-finite", "expected finite weights"]),
    ];
    for (what, d, expect) in eval_cases {
        let mut c = case(what, &[], 1, &[]);
        c.args = eval(&d, &[]);
        c.expect = expect;
        c.absent = vec![eval_out.clone()];
        cases.push(c);
    }
    let eval_arg_cases: Vec<(&str, Vec<&str>, i32, Vec<&'static str>)> = vec![
        ("eval --points 100 (the run was trained on 64)", vec!["--points", "100"], 1, vec!["--points 100", "64 points per cloud"]),
        ("eval --render-size 33", vec!["--render-size", "33"], 1, vec!["--render-size 33", "multiple", "32"]),
        ("eval --episodes 0", vec!["--episodes", "0"], 1, vec!["--episodes must be at least 1"]),
        ("eval --seed u64::MAX with 2 episodes", vec!["--seed", "18446744073709551615", "--episodes", "2"], 1, vec!["u64::MAX"]),
        ("eval --tasks Nope", vec!["--tasks", "Nope"], 1, vec!["\"Nope\" is neither a task nor a group"]),
        ("eval --split nope", vec!["--split", "nope"], 1, vec!["nope"]),
        ("eval --device quantum", vec!["--device", "quantum"], 1, vec!["--device quantum", "expected one of cpu, gpu, auto"]),
        ("eval --episodes -3", vec!["--episodes", "-3"], 2, vec!["unexpected argument '-3'"]),
        ("eval --shadow-expert gain 2", vec!["--shadow-expert", "2,0.4,waypoints"], 2, vec!["--shadow-expert `2,0.4,waypoints`", "GAIN and MAX_ACTION in [0.01, 1]"]),
        ("eval --shadow-expert two fields", vec!["--shadow-expert", "0.3,0.4"], 2, vec!["expected GAIN,MAX_ACTION,APPROACH"]),
        ("eval --shadow-expert bad approach", vec!["--shadow-expert", "0.3,0.4,spiral"], 2, vec!["APPROACH `waypoints`, `funnel` or `push`"]),
    ];
    for (what, extra, code, expect) in eval_arg_cases {
        let mut c = case(what, &[], code, &[]);
        c.args = eval(&run, &extra);
        c.expect = expect;
        c.absent = vec![eval_out.clone()];
        cases.push(c);
    }
    let mut c = case("eval FPV_DEVICE=quantum", &[], 2, &["FPV_DEVICE=\"quantum\""]);
    c.args = eval(&run, &[]);
    c.env = vec![("FPV_DEVICE", "quantum")];
    c.absent = vec![eval_out.clone()];
    cases.push(c);

    // --- run the table.
    let mut failures = Vec::new();
    for c in &cases {
        let before = snapshot(&root);
        let mut cmd = fpv();
        cmd.args(&c.args);
        for (k, v) in &c.env {
            cmd.env(k, v);
        }
        let o = cmd.output().unwrap();
        let text = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        let mut why = Vec::new();
        if o.status.code() != Some(c.code) {
            why.push(format!("exit {:?}, expected {}", o.status.code(), c.code));
        }
        for e in &c.expect {
            if !text.contains(e) {
                why.push(format!("message lacks {e:?}"));
            }
        }
        if text.contains("panicked") {
            why.push("panicked".into());
        }
        if snapshot(&root) != before {
            why.push("files already on disk changed".into());
        }
        for p in &c.absent {
            if p.exists() {
                why.push(format!("{} was written", p.display()));
            }
        }
        if !why.is_empty() {
            failures.push(format!("{}: {}\n    output: {}", c.what, why.join("; "), text.trim()));
        }
    }
    eprintln!("bad inputs: {} cases tried, {} refused as expected", cases.len(), cases.len() - failures.len());
    assert!(failures.is_empty(), "{} of {} bad-input cases failed:\n{}", failures.len(), cases.len(), failures.join("\n"));
    let _ = std::fs::remove_dir_all(&root);
}
