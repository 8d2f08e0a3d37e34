//! Cross-framework parity harness: run one fpvnet op on tensors from a safetensors file and write
//! its outputs to another, so they can be compared with another framework's on the same inputs.
//!
//! ```text
//! cargo run --release --example run_kernel -- <op> <inputs.safetensors> <outputs.safetensors>
//!     [--device cpu|gpu] [--param key=value ...] [--repeat N]
//! ```
//! Ops: matmul, softmax, layer_norm, adaln, attention, conv2d, fps, knn_group (tensor names in
//! README.md). `--repeat N` runs the op N more times and prints `median_us=<...>` last (GPU:
//! including the wait for completion, excluding upload and read-back). Bad input exits with 2.
//! `--backward` (matmul, softmax, layer_norm, adaln, attention, conv2d): the inputs file also holds
//! `grad_<output>`; the outputs are `grad_<input>` for every differentiable input (and `--repeat`
//! times forward + backward).

use fpvnet::backend::gpu;
use fpvnet::ops;
use fpvnet::{Device, Tensor};
use safetensors::{Dtype, SafeTensors};
use std::collections::HashMap;
use std::process::ExitCode;
use std::time::Instant;

/// A user-facing failure: message and exit code (2 = bad input, 1 = internal).
struct Failure(String, u8);

fn bad(msg: impl Into<String>) -> Failure {
    Failure(msg.into(), 2)
}

impl From<fpvnet::Error> for Failure {
    fn from(e: fpvnet::Error) -> Self {
        // Shape, dtype and argument errors come from the inputs the user gave.
        let code = match e {
            fpvnet::Error::Gpu(_) => 1,
            fpvnet::Error::Invalid { op: "backward", .. } => 1,
            _ => 2,
        };
        Failure(e.to_string(), code)
    }
}

const OPS: &[&str] = &["matmul", "softmax", "layer_norm", "adaln", "attention", "conv2d", "fps", "knn_group"];

struct Args {
    op: String,
    input: String,
    output: String,
    device: Device,
    params: HashMap<String, String>,
    repeat: usize,
    backward: bool,
}

fn parse_args() -> Result<Args, Failure> {
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let mut pos = Vec::new();
    let mut device = Device::Cpu;
    let mut params = HashMap::new();
    let mut repeat = 0;
    let mut backward = false;
    let mut i = 0;
    while i < argv.len() {
        let a = &argv[i];
        let mut value = |name: &str| -> Result<String, Failure> {
            i += 1;
            argv.get(i).cloned().ok_or_else(|| bad(format!("{name} needs a value")))
        };
        match a.as_str() {
            "--device" => {
                let v = value("--device")?;
                device = match v.as_str() {
                    "cpu" => Device::Cpu,
                    "gpu" => {
                        gpu::context().map_err(|e| Failure(format!("--device gpu: {e}"), 1))?;
                        Device::Gpu
                    }
                    other => return Err(bad(format!("--device: expected cpu or gpu, found {other:?}"))),
                }
            }
            "--param" => {
                let v = value("--param")?;
                let (k, val) = v.split_once('=').ok_or_else(|| bad(format!("--param: expected key=value, found {v:?}")))?;
                params.insert(k.to_string(), val.to_string());
            }
            "--repeat" => {
                let v = value("--repeat")?;
                repeat = v.parse().map_err(|_| bad(format!("--repeat: expected a count, found {v:?}")))?;
            }
            "--backward" => backward = true,
            "-h" | "--help" => {
                println!("usage: run_kernel <op> <inputs.safetensors> <outputs.safetensors> [--device cpu|gpu] [--param key=value ...] [--repeat N] [--backward]\nops: {}", OPS.join(", "));
                std::process::exit(0);
            }
            _ if a.starts_with("--") => return Err(bad(format!("unknown flag {a:?}"))),
            _ => pos.push(a.clone()),
        }
        i += 1;
    }
    if pos.len() != 3 {
        return Err(bad(format!("expected <op> <inputs.safetensors> <outputs.safetensors>, found {} positional arguments", pos.len())));
    }
    if !OPS.contains(&pos[0].as_str()) {
        return Err(bad(format!("unknown op {:?}; expected one of {}", pos[0], OPS.join(", "))));
    }
    if backward && matches!(pos[0].as_str(), "fps" | "knn_group") {
        return Err(bad(format!("--backward: {} has no gradient (its indices are not differentiable)", pos[0])));
    }
    Ok(Args { op: pos[0].clone(), input: pos[1].clone(), output: pos[2].clone(), device, params, repeat, backward })
}

/// The named inputs, converted to tensors on `device`.
struct Inputs<'a> {
    st: SafeTensors<'a>,
    device: Device,
    op: String,
}

impl Inputs<'_> {
    fn f32(&self, name: &str) -> Result<Tensor, Failure> {
        let view = self.st.tensor(name).map_err(|_| bad(format!("{}: missing input tensor {name:?} (found: {:?})", self.op, self.st.names())))?;
        if view.dtype() != Dtype::F32 {
            return Err(bad(format!("{}: tensor {name:?} must be F32, found {:?}", self.op, view.dtype())));
        }
        let data: Vec<f32> = view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        Ok(Tensor::from_vec(data, view.shape(), self.device)?)
    }

    fn mask(&self, name: &str) -> Result<Option<Tensor>, Failure> {
        let Ok(view) = self.st.tensor(name) else { return Ok(None) };
        let data: Vec<u32> = match view.dtype() {
            Dtype::U8 | Dtype::BOOL => view.data().iter().map(|&b| (b != 0) as u32).collect(),
            other => return Err(bad(format!("{}: tensor {name:?} must be U8 or BOOL (1 = keep), found {other:?}", self.op))),
        };
        Ok(Some(Tensor::from_u32(data, view.shape(), self.device)?))
    }

    fn expect_rank(&self, name: &str, t: &Tensor, rank: usize) -> Result<(), Failure> {
        if t.rank() != rank {
            return Err(bad(format!("{}: tensor {name:?} must be {rank}-D, found shape {:?}", self.op, t.shape())));
        }
        Ok(())
    }
}

fn param<T: std::str::FromStr>(params: &HashMap<String, String>, op: &str, key: &str, default: Option<T>) -> Result<T, Failure> {
    match params.get(key) {
        Some(v) => v.parse().map_err(|_| bad(format!("{op}: param {key}={v:?} is not a valid number"))),
        None => default.ok_or_else(|| bad(format!("{op}: missing required --param {key}=..."))),
    }
}

/// An op ready to run repeatedly on fixed inputs.
type Runner = Box<dyn Fn() -> fpvnet::Result<Vec<(String, Tensor)>>>;

/// The op's runner and its differentiable inputs by name.
fn build(args: &Args, inp: &Inputs) -> Result<(Runner, Vec<(String, Tensor)>), Failure> {
    let p = &args.params;
    let op = args.op.as_str();
    let mut diff: Vec<(String, Tensor)> = Vec::new();
    let mut named = |name: &str, t: Tensor| -> Tensor {
        diff.push((name.to_string(), t.clone()));
        t
    };
    let runner: Runner = match op {
        "matmul" => {
            let (a, b) = (named("a", inp.f32("a")?), named("b", inp.f32("b")?));
            Box::new(move || Ok(vec![("c".into(), ops::matmul::matmul(&a, &b)?)]))
        }
        "softmax" => {
            let x = named("x", inp.f32("x")?);
            Box::new(move || Ok(vec![("y".into(), ops::softmax::softmax(&x)?)]))
        }
        "layer_norm" => {
            let (x, w, b) = (named("x", inp.f32("x")?), named("weight", inp.f32("weight")?), named("bias", inp.f32("bias")?));
            let eps: f32 = param(p, op, "eps", Some(1e-5))?;
            Box::new(move || Ok(vec![("y".into(), ops::layer_norm::layer_norm(&x, Some(&w), Some(&b), eps)?)]))
        }
        "adaln" => {
            let (x, shift, scale) = (named("x", inp.f32("x")?), named("shift", inp.f32("shift")?), named("scale", inp.f32("scale")?));
            let eps: f32 = param(p, op, "eps", Some(1e-6))?;
            Box::new(move || Ok(vec![("y".into(), ops::adaln::adaln(&x, &shift, &scale, eps)?)]))
        }
        "attention" => {
            let (q, k, v) = (named("q", inp.f32("q")?), named("k", inp.f32("k")?), named("v", inp.f32("v")?));
            let mask = inp.mask("mask")?;
            Box::new(move || Ok(vec![("out".into(), ops::attention::attention(&q, &k, &v, mask.as_ref())?)]))
        }
        "conv2d" => {
            let (x, w) = (named("x", inp.f32("x")?), named("weight", inp.f32("weight")?));
            let bias = if inp.st.tensor("bias").is_ok() { Some(named("bias", inp.f32("bias")?)) } else { None };
            let stride: usize = param(p, op, "stride", Some(1))?;
            let padding: usize = param(p, op, "padding", Some(0))?;
            Box::new(move || Ok(vec![("y".into(), ops::conv2d::conv2d(&x, &w, bias.as_ref(), stride, padding)?)]))
        }
        "fps" => {
            let points = inp.f32("points")?;
            inp.expect_rank("points", &points, 3)?;
            let m: usize = param(p, op, "m", None)?;
            let start: Option<usize> = p.get("start").map(|_| param(p, op, "start", None)).transpose()?;
            Box::new(move || Ok(vec![("indices".into(), ops::fps::fps(&points, m, start)?)]))
        }
        "knn_group" => {
            let (points, centers) = (inp.f32("points")?, inp.f32("centers")?);
            let k: usize = param(p, op, "k", None)?;
            Box::new(move || {
                let g = ops::knn::knn_group(&points, &centers, k)?;
                Ok(vec![("indices".into(), g.indices), ("dist2".into(), g.dist2), ("groups".into(), g.groups)])
            })
        }
        _ => unreachable!("op names are checked in parse_args"),
    };
    Ok((runner, diff))
}

/// Wraps `runner` so that it returns the gradients of sum(output * grad_output) with respect to
/// every differentiable input, named `grad_<input>`.
fn backward_runner(runner: Runner, diff: Vec<(String, Tensor)>, inp: &Inputs, args: &Args) -> Result<Runner, Failure> {
    let probe = fpvnet::autograd::no_grad(|| runner())?;
    let (out_name, out) = &probe[0];
    let gname = format!("grad_{out_name}");
    let g = inp.f32(&gname)?;
    if g.shape() != out.shape() {
        return Err(bad(format!("{}: {gname} must have the output's shape {:?}, found {:?}", args.op, out.shape(), g.shape())));
    }
    for (_, t) in &diff {
        t.set_requires_grad(true);
    }
    Ok(Box::new(move || {
        let outs = runner()?;
        let grads = fpvnet::autograd::backward_with(&outs[0].1, &g)?;
        diff.iter()
            .map(|(name, t)| {
                // Every listed input feeds the output, so a missing gradient is a missing backward.
                let gt = grads.get(t).cloned().ok_or_else(|| {
                    fpvnet::Error::invalid("backward", format!("no gradient reached input {name:?}: the op's backward is not recorded"))
                })?;
                Ok((format!("grad_{name}"), gt))
            })
            .collect()
    }))
}

fn write_outputs(path: &str, outs: &[(String, Tensor)]) -> Result<(), Failure> {
    let mut blobs: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, t) in outs {
        let (dtype, bytes) = match t.dtype() {
            fpvnet::DType::F32 => (Dtype::F32, t.to_vec_f32()?.iter().flat_map(|v| v.to_le_bytes()).collect()),
            // Indices go out as i64, the dtype torch and numpy index with.
            fpvnet::DType::U32 => (Dtype::I64, t.to_vec_u32()?.iter().flat_map(|&v| (v as i64).to_le_bytes()).collect()),
        };
        blobs.push((name.clone(), dtype, t.shape().to_vec(), bytes));
    }
    let views: Vec<(String, safetensors::tensor::TensorView)> = blobs
        .iter()
        .map(|(n, d, s, b)| Ok((n.clone(), safetensors::tensor::TensorView::new(*d, s.clone(), b).map_err(|e| Failure(e.to_string(), 1))?)))
        .collect::<Result<_, Failure>>()?;
    let bytes = safetensors::serialize(views, None).map_err(|e| Failure(format!("serialize: {e}"), 1))?;
    // Write next to the target and rename, so a failed run never leaves a half-written file.
    fpvnet::fsio::atomic_write(std::path::Path::new(path), &bytes).map_err(|e| Failure(e.to_string(), 1))?;
    Ok(())
}

fn run() -> Result<(), Failure> {
    let args = parse_args()?;
    let bytes = std::fs::read(&args.input).map_err(|e| bad(format!("reading {}: {e}", args.input)))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| bad(format!("{}: not a valid safetensors file: {e}", args.input)))?;
    let inputs = Inputs { st, device: args.device, op: args.op.clone() };
    let (runner, diff) = build(&args, &inputs)?;
    let runner = if args.backward { backward_runner(runner, diff, &inputs, &args)? } else { runner };
    let outs = runner()?;
    if args.repeat > 0 {
        let sync = || -> fpvnet::Result<()> {
            if args.device == Device::Gpu {
                gpu::context()?.sync()?;
            }
            Ok(())
        };
        sync()?;
        let mut times = Vec::with_capacity(args.repeat);
        for _ in 0..args.repeat {
            let t0 = Instant::now();
            let o = runner()?;
            sync()?;
            times.push(t0.elapsed().as_secs_f64() * 1e6);
            drop(o);
        }
        write_outputs(&args.output, &outs)?;
        times.sort_by(|a, b| a.total_cmp(b));
        println!("median_us={:.1}", times[times.len() / 2]);
    } else {
        write_outputs(&args.output, &outs)?;
    }
    Ok(())
}

fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(Failure(msg, code)) => {
            eprintln!("run_kernel: error: {msg}");
            ExitCode::from(code)
        }
    }
}
