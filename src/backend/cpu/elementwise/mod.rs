//! Elementwise kernels on the CPU: unary maps and broadcasting binary ops.
//! Files: `math.rs` (erf, tanh, sigmoid, softplus), `backward.rs` (gradients). GPU twin: `shaders/elementwise.wgsl` (same formulas and op codes).

mod backward;
mod math;

pub use backward::{binary_backward, binary_partial, sum_to, unary_backward, unary_derivative};
pub use math::{erf, exp_poly, sigmoid, softplus, tanh};

use super::alloc::{assume_init, uninit_output};
use crate::backend::desc::{Binary, Side, SumToPlan, Unary};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Elements per rayon task; below this a single thread is faster than the fork.
const PAR_CHUNK: usize = 1 << 15;

/// One unary map applied to one value.
#[inline(always)]
pub fn apply_unary(op: Unary, x: f32) -> f32 {
    use Unary::*;
    match op {
        Neg => -x,
        Relu => x.max(0.0),
        GeluErf => 0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2)),
        GeluTanh => 0.5 * x * (1.0 + tanh(0.797_884_6 * (x + 0.044_715 * x * x * x))),
        Silu => x * sigmoid(x),
        Mish => x * tanh(softplus(x)),
        Exp => x.exp(),
        Log => x.ln(),
        Sqrt => x.sqrt(),
        Rsqrt => 1.0 / x.sqrt(),
        Tanh => tanh(x),
        Sigmoid => sigmoid(x),
        Abs => x.abs(),
        Square => x * x,
        Recip => 1.0 / x,
        Sin => x.sin(),
        Cos => x.cos(),
        AddScalar(a) => x + a,
        MulScalar(a) => x * a,
        PowScalar(a) => x.powf(a),
        Clamp(lo, hi) => x.max(lo).min(hi),
        Softplus => softplus(x),
    }
}

#[inline(always)]
fn apply_binary(op: Binary, a: f32, b: f32) -> f32 {
    match op {
        Binary::Add => a + b,
        Binary::Sub => a - b,
        Binary::Mul => a * b,
        Binary::Div => a / b,
        Binary::Maximum => a.max(b),
        Binary::Minimum => a.min(b),
    }
}

/// Output chunks are uninitialised (`alloc::uninit_output`); every kernel below writes each
/// element of its chunk exactly once, which the `assume_init` calls rely on.
type Out = [MaybeUninit<f32>];

/// `o[i] = f(x[i])` (`x` at least as long as `o`).
#[inline(always)]
fn map1(o: &mut Out, x: &[f32], f: impl Fn(f32) -> f32) {
    debug_assert!(x.len() >= o.len());
    for (o, &v) in o.iter_mut().zip(x) {
        o.write(f(v));
    }
}

/// `o[i] = f(x[i], d[i])` (inputs at least as long as `o`).
#[inline(always)]
fn map2(o: &mut Out, x: &[f32], d: &[f32], f: impl Fn(f32, f32) -> f32) {
    debug_assert!(x.len() >= o.len() && d.len() >= o.len());
    for ((o, &v), &g) in o.iter_mut().zip(x).zip(d) {
        o.write(f(v, g));
    }
}

/// `op` over one chunk. The hot ops get a loop of their own, in which the formula is inlined
/// with the op known, so it vectorises (a loop that matches on `op` per element does not); with
/// AVX2 where the CPU has it (8 lanes instead of SSE2's 4; plain IEEE multiplies and adds either
/// way, no fused multiply-adds, so both paths give the same bits).
fn unary_chunk(o: &mut Out, x: &[f32], op: Unary) {
    #[cfg(target_arch = "x86_64")]
    if super::has_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA (checked above).
        return unsafe { unary_chunk_avx2(o, x, op) };
    }
    unary_chunk_generic(o, x, op)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn unary_chunk_avx2(o: &mut Out, x: &[f32], op: Unary) {
    unary_chunk_generic(o, x, op)
}

#[inline(always)]
fn unary_chunk_generic(o: &mut Out, x: &[f32], op: Unary) {
    use Unary::*;
    match op {
        Relu => map1(o, x, |v| apply_unary(Relu, v)),
        GeluTanh => map1(o, x, #[inline(always)] |v| apply_unary(GeluTanh, v)),
        GeluErf => map1(o, x, #[inline(always)] |v| apply_unary(GeluErf, v)),
        Tanh => map1(o, x, |v| apply_unary(Tanh, v)),
        Neg => map1(o, x, |v| apply_unary(Neg, v)),
        Square => map1(o, x, |v| apply_unary(Square, v)),
        AddScalar(a) => map1(o, x, |v| v + a),
        MulScalar(a) => map1(o, x, |v| v * a),
        _ => map1(o, x, |v| apply_unary(op, v)),
    }
}

/// `op` applied to every element.
pub fn unary(x: &[f32], op: Unary) -> Vec<f32> {
    let mut out = uninit_output(x.len());
    out.par_chunks_mut(PAR_CHUNK).zip(x.par_chunks(PAR_CHUNK)).for_each(|(o, i)| unary_chunk(o, i, op));
    // SAFETY: the chunks of out and x pair up one to one, and unary_chunk writes all of each.
    unsafe { assume_init(out) }
}

/// `op(a, b)` with numpy broadcasting: `sa` and `sb` are each input's strides over `out_shape`
/// (0 on broadcast axes).
pub fn binary(a: &[f32], b: &[f32], op: Binary, out_shape: &[usize], sa: &[usize], sb: &[usize]) -> Vec<f32> {
    let n: usize = out_shape.iter().product();
    if n == 0 {
        return Vec::new();
    }
    let mut out = uninit_output(n);
    if a.len() == n && b.len() == n {
        out.par_chunks_mut(PAR_CHUNK)
            .zip(a.par_chunks(PAR_CHUNK).zip(b.par_chunks(PAR_CHUNK)))
            .for_each(|(o, (x, y))| binary_row(o, x, 1, y, 1, op));
        // SAFETY: the chunks pair up one to one, and binary_row writes all of each.
        return unsafe { assume_init(out) };
    }
    // Broadcast: the innermost (merged) axis is walked in a tight loop with fixed strides.
    let (shape, sa, sb) = coalesce_broadcast(out_shape, sa, sb);
    let rank = shape.len();
    let inner = shape[rank - 1];
    let (ia, ib) = (sa[rank - 1], sb[rank - 1]);
    out.par_chunks_mut(inner).enumerate().with_min_len((PAR_CHUNK / inner).max(1)).for_each(|(row, o)| {
        let mut rem = row;
        let (mut oa, mut ob) = (0, 0);
        for d in (0..rank - 1).rev() {
            let c = rem % shape[d];
            rem /= shape[d];
            oa += c * sa[d];
            ob += c * sb[d];
        }
        binary_row(o, &a[oa..], ia, &b[ob..], ib, op);
    });
    // SAFETY: the rows cover out, and binary_row writes all of each.
    unsafe { assume_init(out) }
}

/// Drops size-1 axes and merges neighbours that are contiguous in the output and in both inputs
/// (strides `sa`, `sb` over `shape`, 0 on broadcast axes), so the inner loop runs as long as it
/// can: `[B, C, H, W] * [B, C, 1, 1]` walks rows of `H * W`. At least one axis remains.
pub fn coalesce_broadcast(shape: &[usize], sa: &[usize], sb: &[usize]) -> (Vec<usize>, Vec<usize>, Vec<usize>) {
    let (mut sh, mut a, mut b): (Vec<usize>, Vec<usize>, Vec<usize>) = (Vec::new(), Vec::new(), Vec::new());
    for d in 0..shape.len() {
        if shape[d] == 1 {
            continue;
        }
        if let (Some(n), Some(x), Some(y)) = (sh.last_mut(), a.last_mut(), b.last_mut()) {
            if *x == sa[d] * shape[d] && *y == sb[d] * shape[d] {
                *n *= shape[d];
                *x = sa[d];
                *y = sb[d];
                continue;
            }
        }
        sh.push(shape[d]);
        a.push(sa[d]);
        b.push(sb[d]);
    }
    if sh.is_empty() {
        return (vec![1], vec![0], vec![0]);
    }
    (sh, a, b)
}

/// `o[j] = f(a[j * ia], b[j * ib])`, with the unit / zero stride cases in plain loops that vectorise.
#[inline(always)]
fn binary_row_with(o: &mut Out, a: &[f32], ia: usize, b: &[f32], ib: usize, f: impl Fn(f32, f32) -> f32) {
    match (ia, ib) {
        (1, 1) => map2(o, a, b, f),
        (1, 0) => {
            let y = b[0];
            map1(o, a, |x| f(x, y))
        }
        (0, 1) => {
            let x = a[0];
            map1(o, b, |y| f(x, y))
        }
        _ => {
            for (j, o) in o.iter_mut().enumerate() {
                o.write(f(a[j * ia], b[j * ib]));
            }
        }
    }
}

/// One row of `op(a, b)` (see [`binary_row_with`]), the op's formula inlined per op.
fn binary_row(o: &mut Out, a: &[f32], ia: usize, b: &[f32], ib: usize, op: Binary) {
    match op {
        Binary::Add => binary_row_with(o, a, ia, b, ib, |x, y| x + y),
        Binary::Sub => binary_row_with(o, a, ia, b, ib, |x, y| x - y),
        Binary::Mul => binary_row_with(o, a, ia, b, ib, |x, y| x * y),
        Binary::Div => binary_row_with(o, a, ia, b, ib, |x, y| x / y),
        _ => binary_row_with(o, a, ia, b, ib, |x, y| apply_binary(op, x, y)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use super::backward::offset_of;

    #[test]
    fn erf_matches_known_values() {
        // Values from tables of erf to 7 digits.
        for (x, want) in [(0.0f32, 0.0f32), (0.5, 0.520_499_9), (1.0, 0.842_700_8), (2.0, 0.995_322_3), (-1.0, -0.842_700_8)] {
            assert!((erf(x) - want).abs() < 3e-7, "erf({x}) = {} want {want}", erf(x));
        }
    }

    #[test]
    fn exp_poly_matches_f64() {
        let mut worst = 0f64;
        for i in -870_000..=880_000 {
            let x = i as f32 * 1e-4; // [-87, 88]
            let want = (x as f64).exp();
            worst = worst.max(((exp_poly(x) as f64 - want) / want).abs());
        }
        assert!(worst < 2e-7, "max relative error {worst:e}");
        assert_eq!(exp_poly(0.0), 1.0);
        assert_eq!(exp_poly(-100.0), 0.0);
        assert_eq!(exp_poly(f32::NEG_INFINITY), 0.0);
        assert_eq!(exp_poly(100.0), f32::INFINITY);
        assert!(exp_poly(f32::NAN).is_nan());
    }

    #[test]
    fn rational_tanh_matches_f64() {
        let mut worst = 0f64;
        for i in -400_000..=400_000 {
            let x = i as f32 * 5e-5; // [-20, 20]
            worst = worst.max((tanh(x) as f64 - (x as f64).tanh()).abs());
        }
        assert!(worst < 5e-7, "max |error| {worst:e}");
        assert!((tanh(f32::INFINITY) - 1.0).abs() < 1e-6 && (tanh(f32::NEG_INFINITY) + 1.0).abs() < 1e-6);
        assert_eq!(tanh(0.0), 0.0);
        assert!(tanh(f32::NAN).is_nan());
    }

    #[test]
    fn activations_match_hand_values() {
        assert_eq!(unary(&[-2.0, 0.0, 3.0], Unary::Relu), vec![0.0, 0.0, 3.0]);
        let g = apply_unary(Unary::GeluErf, 1.0);
        assert!((g - 0.841_344_7).abs() < 1e-6, "gelu(1) = {g}");
        let gt = apply_unary(Unary::GeluTanh, 1.0);
        assert!((gt - 0.841_192).abs() < 1e-5, "gelu_tanh(1) = {gt}");
        let s = apply_unary(Unary::Silu, 1.0);
        assert!((s - 0.731_058_6).abs() < 1e-6, "silu(1) = {s}");
        let m = apply_unary(Unary::Mish, 1.0);
        assert!((m - 0.865_098_4).abs() < 1e-6, "mish(1) = {m}");
        assert!(apply_unary(Unary::Softplus, 100.0) == 100.0 && apply_unary(Unary::Sigmoid, -100.0) >= 0.0);
        assert_eq!(apply_unary(Unary::Clamp(-1.0, 1.0), 5.0), 1.0);
    }

    #[test]
    fn binary_broadcasts_rows_and_columns() {
        // a: [2,3], b: [3] -> row broadcast; c: [2,1] -> column broadcast.
        let a = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let b = [10.0, 20.0, 30.0];
        assert_eq!(binary(&a, &b, Binary::Add, &[2, 3], &[3, 1], &[0, 1]), vec![11.0, 22.0, 33.0, 14.0, 25.0, 36.0]);
        let c = [2.0, 3.0];
        assert_eq!(binary(&a, &c, Binary::Mul, &[2, 3], &[3, 1], &[1, 0]), vec![2.0, 4.0, 6.0, 12.0, 15.0, 18.0]);
        assert_eq!(binary(&a, &a, Binary::Sub, &[6], &[1], &[1]), vec![0.0; 6]);
    }

    #[test]
    fn broadcast_axes_are_merged() {
        // [2, 3, 4, 5] * [2, 3, 1, 1]: rows of 20 with the per-(b, c) scalar; size-1 axes dropped.
        assert_eq!(coalesce_broadcast(&[2, 3, 4, 5], &[60, 20, 5, 1], &[3, 1, 0, 0]), (vec![6, 20], vec![20, 1], vec![1, 0]));
        assert_eq!(coalesce_broadcast(&[1, 4], &[0, 1], &[0, 0]), (vec![4], vec![1], vec![0]));
        assert_eq!(coalesce_broadcast(&[1], &[0], &[0]), (vec![1], vec![0], vec![0]));
        let a: Vec<f32> = (0..24).map(|v| v as f32).collect();
        let got = binary(&a, &[1.0, 2.0], Binary::Mul, &[2, 3, 4], &[12, 4, 1], &[1, 0, 0]);
        let want: Vec<f32> = a.iter().enumerate().map(|(i, v)| v * if i < 12 { 1.0 } else { 2.0 }).collect();
        assert_eq!(got, want);
    }

    #[test]
    fn derivatives_match_central_differences() {
        use Unary::*;
        // f64 central differences of the f32 formula at points away from kinks; h = 1e-3 makes
        // the f32 rounding error of the quotient ~1e-4, so 2e-3 absolute + relative is the bound.
        let ops = [Neg, Relu, GeluErf, GeluTanh, Silu, Mish, Exp, Log, Sqrt, Rsqrt, Tanh, Sigmoid, Abs, Square, Recip, Sin, Cos, AddScalar(0.3), MulScalar(-2.0), PowScalar(1.7), Clamp(-0.5, 0.8), Softplus];
        for op in ops {
            for &x in &[0.37f32, 1.3, 2.1, -0.71, -1.9] {
                let positive_only = matches!(op, Log | Sqrt | Rsqrt | PowScalar(_));
                let x = if positive_only { x.abs() } else { x };
                let h = 1e-3f32;
                let num = (apply_unary(op, x + h) as f64 - apply_unary(op, x - h) as f64) / (2.0 * h as f64);
                let ana = unary_derivative(op, x) as f64;
                assert!((num - ana).abs() <= 2e-3 * (1.0 + ana.abs()), "{op:?} at {x}: analytic {ana} numeric {num}");
            }
        }
        assert_eq!(unary_backward(&[-1.0, 2.0], &[3.0, 4.0], Relu), vec![0.0, 4.0]);
    }

    #[test]
    fn binary_partials_and_ties() {
        assert_eq!(binary_partial(Binary::Div, Side::Rhs, 3.0, 2.0, 1.0), -0.75);
        assert_eq!(binary_partial(Binary::Maximum, Side::Lhs, 1.0, 1.0, 2.0), 1.0);
        assert_eq!(binary_partial(Binary::Maximum, Side::Rhs, 3.0, 1.0, 2.0), 0.0);
        assert_eq!(binary_partial(Binary::Minimum, Side::Rhs, 3.0, 1.0, 2.0), 2.0);
        // Broadcast b: [3] over [2, 3]; grad of b's side stays full-size here.
        let g = binary_backward(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[1.0, 2.0, 3.0], &[1.0; 6], Binary::Mul, Side::Rhs, &[2, 3], &[3, 1], &[0, 1]);
        assert_eq!(g, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }

    #[test]
    fn sum_to_reduces_broadcast_axes() {
        let x: Vec<f32> = (0..24).map(|v| v as f32).collect(); // [2, 3, 4]
        let p = SumToPlan::new(&[2, 3, 4], &[4]).unwrap();
        assert_eq!(sum_to(&x, &p), vec![60.0, 66.0, 72.0, 78.0]);
        let p = SumToPlan::new(&[2, 3, 4], &[3, 1]).unwrap();
        assert_eq!(sum_to(&x, &p), vec![60.0, 92.0, 124.0]);
        let p = SumToPlan::new(&[2, 3, 4], &[2, 1, 4]).unwrap();
        assert_eq!(sum_to(&x, &p), vec![12.0, 15.0, 18.0, 21.0, 48.0, 51.0, 54.0, 57.0]);
        let p = SumToPlan::new(&[2, 3, 4], &[]).unwrap();
        assert_eq!(sum_to(&x, &p), vec![276.0]);
        assert!(SumToPlan::new(&[2, 3], &[2]).is_none());
        assert!(SumToPlan::new(&[3], &[2, 3]).is_none());
        assert_eq!(SumToPlan::new(&[3], &[1, 3]).unwrap().summed.len(), 0);
        // Long sums (> 64 per output) take the row-walking path: compare with the direct formula.
        let big: Vec<f32> = (0..5 * 70 * 6).map(|v| ((v * 37) % 11) as f32 - 5.0).collect();
        for target in [&[6][..], &[5, 1, 1], &[1, 70, 1], &[5, 1, 6], &[]] {
            let p = SumToPlan::new(&[5, 70, 6], target).unwrap();
            let mut want = vec![0f32; p.n_out()];
            for (j, w) in want.iter_mut().enumerate() {
                let base = offset_of(j, &p.kept);
                *w = (0..p.n_sum()).map(|r| big[base + offset_of(r, &p.summed)]).sum();
            }
            assert_eq!(sum_to(&big, &p), want, "target {target:?}");
        }
    }
}
