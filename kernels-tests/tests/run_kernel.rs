//! End-to-end runs of `examples/run_kernel.rs`: every op on the CPU and (lavapipe) GPU through
//! safetensors files, outputs compared across devices, and bad input exiting with code 2.

use kernels_tests::{assert_close, gpu_available, rand_vec};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    kernels_tests::repo_root()
}

/// The example binary, built on first use (the Makefile builds it before the tests).
fn binary() -> PathBuf {
    // Cargo's target folder: $CARGO_TARGET_DIR when set (relative to the workspace root), else target/.
    let target = std::env::var_os("CARGO_TARGET_DIR").map_or_else(|| root().join("target"), |d| root().join(d));
    let exe = target.join("release/examples/run_kernel");
    if !exe.exists() {
        let status = Command::new(env!("CARGO"))
            .args(["build", "--release", "--example", "run_kernel"])
            .current_dir(root())
            .status()
            .expect("cargo runs");
        assert!(status.success(), "building the run_kernel example failed");
    }
    exe
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("fpvnet-run-kernel-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

fn write_inputs(path: &Path, tensors: &[(&str, Vec<usize>, Vec<f32>)], mask: Option<(&str, Vec<usize>, Vec<u8>)>) {
    let blobs: Vec<(String, Vec<usize>, Vec<u8>, Dtype)> = tensors
        .iter()
        .map(|(n, s, v)| (n.to_string(), s.clone(), v.iter().flat_map(|x| x.to_le_bytes()).collect(), Dtype::F32))
        .chain(mask.map(|(n, s, v)| (n.to_string(), s, v, Dtype::U8)))
        .collect();
    let views: Vec<(String, TensorView)> =
        blobs.iter().map(|(n, s, b, d)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    std::fs::write(path, safetensors::serialize(views, None).unwrap()).unwrap();
}

/// Runs the example; returns (exit code, stdout, stderr).
fn run(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(binary()).args(args).output().expect("run_kernel starts");
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stdout).into(), String::from_utf8_lossy(&out.stderr).into())
}

fn read_f32(path: &Path, name: &str) -> (Vec<usize>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let t = st.tensor(name).unwrap_or_else(|_| panic!("{}: no output {name}", path.display()));
    let v = match t.dtype() {
        Dtype::F32 => t.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect(),
        Dtype::I64 => t.data().chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap()) as f32).collect(),
        d => panic!("{name}: unexpected dtype {d:?}"),
    };
    (t.shape().to_vec(), v)
}

fn r(n: usize, seed: u64) -> Vec<f32> {
    rand_vec(n, seed, -1.0, 1.0)
}

/// (op, inputs, mask, params, outputs, expected output shapes)
type Case = (&'static str, Vec<(&'static str, Vec<usize>, Vec<f32>)>, Option<(&'static str, Vec<usize>, Vec<u8>)>, Vec<&'static str>, Vec<(&'static str, Vec<usize>)>);

fn cases() -> Vec<Case> {
    vec![
        ("matmul", vec![("a", vec![2, 5, 7], r(70, 1)), ("b", vec![2, 7, 3], r(42, 2))], None, vec![], vec![("c", vec![2, 5, 3])]),
        ("softmax", vec![("x", vec![3, 11], r(33, 3))], None, vec![], vec![("y", vec![3, 11])]),
        (
            "layer_norm",
            vec![("x", vec![4, 9], r(36, 4)), ("weight", vec![9], r(9, 5)), ("bias", vec![9], r(9, 6))],
            None,
            vec!["eps=1e-5"],
            vec![("y", vec![4, 9])],
        ),
        (
            "adaln",
            vec![("x", vec![2, 5, 8], r(80, 7)), ("shift", vec![2, 8], r(16, 8)), ("scale", vec![2, 8], r(16, 9))],
            None,
            vec!["eps=1e-6"],
            vec![("y", vec![2, 5, 8])],
        ),
        (
            "attention",
            vec![("q", vec![1, 2, 5, 8], r(80, 10)), ("k", vec![1, 2, 6, 8], r(96, 11)), ("v", vec![1, 2, 6, 8], r(96, 12))],
            Some(("mask", vec![5, 6], (0..30).map(|i| (i % 4 != 1) as u8).collect())),
            vec![],
            vec![("out", vec![1, 2, 5, 8])],
        ),
        (
            "conv2d",
            vec![("x", vec![1, 3, 9, 7], r(189, 13)), ("weight", vec![4, 3, 3, 3], r(108, 14)), ("bias", vec![4], r(4, 15))],
            None,
            vec!["stride=2", "padding=1"],
            vec![("y", vec![1, 4, 5, 4])],
        ),
        ("fps", vec![("points", vec![2, 40, 3], r(240, 16))], None, vec!["m=10"], vec![("indices", vec![2, 10])]),
        (
            "knn_group",
            vec![("points", vec![1, 30, 6], r(180, 17)), ("centers", vec![1, 4, 3], r(12, 18))],
            None,
            vec!["k=5"],
            vec![("indices", vec![1, 4, 5]), ("dist2", vec![1, 4, 5]), ("groups", vec![1, 4, 5, 6])],
        ),
    ]
}

#[test]
fn every_op_runs_on_cpu_and_gpu_and_they_agree() {
    let gpu = gpu_available();
    for (op, tensors, mask, params, outputs) in cases() {
        let input = scratch(&format!("{op}-in.safetensors"));
        write_inputs(&input, &tensors, mask);
        let mut per_device = Vec::new();
        for device in if gpu { vec!["cpu", "gpu"] } else { vec!["cpu"] } {
            let out = scratch(&format!("{op}-{device}.safetensors"));
            let mut args = vec![op, input.to_str().unwrap(), out.to_str().unwrap(), "--device", device, "--repeat", "2"];
            for p in &params {
                args.push("--param");
                args.push(p);
            }
            let (code, stdout, stderr) = run(&args);
            assert_eq!(code, 0, "{op} on {device}: exit {code}\n{stderr}");
            let last = stdout.lines().last().unwrap_or("");
            let us: f64 = last.strip_prefix("median_us=").unwrap_or_else(|| panic!("{op}: last line {last:?}")).parse().unwrap();
            assert!(us > 0.0, "{op}: median_us {us}");
            let got: Vec<_> = outputs
                .iter()
                .map(|(name, shape)| {
                    let (s, v) = read_f32(&out, name);
                    assert_eq!(&s, shape, "{op} on {device}: output {name} shape");
                    v
                })
                .collect();
            per_device.push(got);
        }
        if per_device.len() == 2 {
            for (i, (c, g)) in per_device[0].iter().zip(&per_device[1]).enumerate() {
                // Same tolerance as the per-family parity tests' loosest (conv/attention sums).
                assert_close(g, c, 1e-4, 1e-4, &format!("run_kernel {op} output {i} gpu vs cpu"));
            }
        }
    }
}

#[test]
fn bad_input_exits_with_code_2_and_says_why() {
    let input = scratch("bad-in.safetensors");
    write_inputs(&input, &[("a", vec![2, 3, 4], r(24, 1)), ("b", vec![2, 5, 4], r(40, 2))], None);
    let out = scratch("bad-out.safetensors");
    let (o, i) = (out.to_str().unwrap(), input.to_str().unwrap());

    let (code, _, err) = run(&["nosuchop", i, o]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("unknown op") && err.contains("matmul"), "{err}");

    let (code, _, err) = run(&["softmax", i, o]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("missing input tensor \"x\""), "{err}");

    let (code, _, err) = run(&["matmul", i, o]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("matmul") && err.contains("[2, 3, 4]") && err.contains("[2, 5, 4]"), "{err}");
    assert!(!out.exists(), "a failed run must not write an output file");

    let (code, _, err) = run(&["fps", i, o, "--param", "m=3"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("points"), "{err}");
}

/// `--backward`: gradients for every listed op on both devices agree, and matmul's equal the
/// closed form grad_a = grad_c b^T, grad_b = a^T grad_c.
#[test]
fn backward_runs_on_both_devices_and_matches_closed_form() {
    let gpu = gpu_available();
    let with_grad = |op: &str, mut t: Vec<(&'static str, Vec<usize>, Vec<f32>)>, out: (&'static str, Vec<usize>)| {
        let n: usize = out.1.iter().product();
        let name: &'static str = Box::leak(format!("grad_{}", out.0).into_boxed_str());
        t.push((name, out.1.clone(), r(n, 99)));
        (op.to_string(), t)
    };
    let cases = vec![
        (with_grad("matmul", vec![("a", vec![2, 3, 4], r(24, 1)), ("b", vec![2, 4, 5], r(40, 2))], ("c", vec![2, 3, 5])), vec!["a", "b"], vec![]),
        (with_grad("softmax", vec![("x", vec![3, 7], r(21, 3))], ("y", vec![3, 7])), vec!["x"], vec![]),
        (
            with_grad("layer_norm", vec![("x", vec![4, 6], r(24, 4)), ("weight", vec![6], r(6, 5)), ("bias", vec![6], r(6, 6))], ("y", vec![4, 6])),
            vec!["x", "weight", "bias"],
            vec![],
        ),
        (
            with_grad("adaln", vec![("x", vec![2, 3, 6], r(36, 7)), ("shift", vec![2, 6], r(12, 8)), ("scale", vec![2, 6], r(12, 9))], ("y", vec![2, 3, 6])),
            vec!["x", "shift", "scale"],
            vec![],
        ),
        (
            with_grad("attention", vec![("q", vec![1, 2, 5, 8], r(80, 10)), ("k", vec![1, 2, 6, 8], r(96, 11)), ("v", vec![1, 2, 6, 8], r(96, 12))], ("out", vec![1, 2, 5, 8])),
            vec!["q", "k", "v"],
            vec![],
        ),
        (
            with_grad("conv2d", vec![("x", vec![1, 2, 6, 5], r(60, 13)), ("weight", vec![3, 2, 3, 3], r(54, 14)), ("bias", vec![3], r(3, 15))], ("y", vec![1, 3, 3, 3])),
            vec!["x", "weight", "bias"],
            vec!["stride=2", "padding=1"],
        ),
    ];
    for ((op, tensors), grads, params) in cases {
        let input = scratch(&format!("{op}-bw-in.safetensors"));
        write_inputs(&input, &tensors, None);
        let mut per_device = Vec::new();
        for device in if gpu { vec!["cpu", "gpu"] } else { vec!["cpu"] } {
            let out = scratch(&format!("{op}-bw-{device}.safetensors"));
            let mut args = vec![op.as_str(), input.to_str().unwrap(), out.to_str().unwrap(), "--device", device, "--backward"];
            for p in &params {
                args.push("--param");
                args.push(p);
            }
            let (code, _, stderr) = run(&args);
            assert_eq!(code, 0, "{op} --backward on {device}: exit {code}\n{stderr}");
            let got: Vec<Vec<f32>> = grads
                .iter()
                .map(|g| {
                    let (s, v) = read_f32(&out, &format!("grad_{g}"));
                    let want = &tensors.iter().find(|t| t.0 == *g).unwrap().1;
                    assert_eq!(&s, want, "{op} grad_{g} shape");
                    assert!(v.iter().any(|x| *x != 0.0) && v.iter().all(|x| x.is_finite()), "{op} grad_{g}: all zero or non-finite");
                    v
                })
                .collect();
            per_device.push(got);
        }
        if op == "matmul" {
            // grad_a[b,i,k] = sum_j gc[b,i,j] * bm[b,k,j]
            let (a, bm, gc) = (&tensors[0].2, &tensors[1].2, &tensors[2].2);
            let mut ga = vec![0f32; 24];
            let mut gb = vec![0f32; 40];
            for bb in 0..2 {
                for i in 0..3 {
                    for k in 0..4 {
                        for j in 0..5 {
                            ga[bb * 12 + i * 4 + k] += gc[bb * 15 + i * 5 + j] * bm[bb * 20 + k * 5 + j];
                            gb[bb * 20 + k * 5 + j] += a[bb * 12 + i * 4 + k] * gc[bb * 15 + i * 5 + j];
                        }
                    }
                }
            }
            assert_close(&per_device[0][0], &ga, 1e-5, 1e-5, "matmul grad_a closed form");
            assert_close(&per_device[0][1], &gb, 1e-5, 1e-5, "matmul grad_b closed form");
        }
        if per_device.len() == 2 {
            for (i, (c, g)) in per_device[0].iter().zip(&per_device[1]).enumerate() {
                assert_close(g, c, 2e-4, 1e-3, &format!("run_kernel {op} --backward grad {i} gpu vs cpu"));
            }
        }
    }
}
