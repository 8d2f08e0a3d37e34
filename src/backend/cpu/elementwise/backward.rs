//! Backward of the elementwise kernels: `dy * f'(x)` for unary maps, the operand gradients of
//! broadcasting binary ops, and `sum_to` (a gradient summed back over broadcast axes).
//! GPU twin: `shaders/elementwise_backward.wgsl`.

use super::*;

/// `dy * f'(x)` over one chunk, hot ops in loops of their own (see [`unary_chunk`]), with AVX2
/// where the CPU has it.
fn unary_backward_chunk(o: &mut Out, x: &[f32], dy: &[f32], op: Unary) {
    #[cfg(target_arch = "x86_64")]
    if crate::backend::cpu::has_avx2_fma() {
        // SAFETY: the CPU has AVX2 and FMA (checked above).
        return unsafe { unary_backward_chunk_avx2(o, x, dy, op) };
    }
    unary_backward_chunk_generic(o, x, dy, op)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn unary_backward_chunk_avx2(o: &mut Out, x: &[f32], dy: &[f32], op: Unary) {
    unary_backward_chunk_generic(o, x, dy, op)
}

#[inline(always)]
fn unary_backward_chunk_generic(o: &mut Out, x: &[f32], dy: &[f32], op: Unary) {
    use Unary::*;
    match op {
        Relu => map2(o, x, dy, |v, d| d * unary_derivative(Relu, v)),
        GeluTanh => map2(o, x, dy, #[inline(always)] |v, d| d * unary_derivative(GeluTanh, v)),
        GeluErf => map2(o, x, dy, #[inline(always)] |v, d| d * unary_derivative(GeluErf, v)),
        Tanh => map2(o, x, dy, |v, d| d * unary_derivative(Tanh, v)),
        Square => map2(o, x, dy, |v, d| d * unary_derivative(Square, v)),
        _ => map2(o, x, dy, |v, d| d * unary_derivative(op, v)),
    }
}

/// f'(x) of one unary map, the derivative of exactly the formula `apply_unary` computes (up to the
/// erf approximation, whose own error is below 1.5e-7). At kinks it takes PyTorch's choice:
/// relu'(0) = 0, abs'(0) = 0, clamp passes the gradient on the closed interval [lo, hi].
#[inline(always)]
pub fn unary_derivative(op: Unary, x: f32) -> f32 {
    use Unary::*;
    match op {
        Neg => -1.0,
        Relu => {
            if x > 0.0 {
                1.0
            } else {
                0.0
            }
        }
        GeluErf => {
            // d/dx [x Phi(x)] = Phi(x) + x phi(x).
            let cdf = 0.5 * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2));
            cdf + x * exp_poly(-0.5 * x * x) * 0.398_942_3
        }
        GeluTanh => {
            let c = 0.797_884_6;
            let t = tanh(c * (x + 0.044_715 * x * x * x));
            0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c * (1.0 + 3.0 * 0.044_715 * x * x)
        }
        Silu => {
            let s = sigmoid(x);
            s + x * s * (1.0 - s)
        }
        Mish => {
            let t = tanh(softplus(x));
            t + x * (1.0 - t * t) * sigmoid(x)
        }
        Exp => x.exp(),
        Log => 1.0 / x,
        Sqrt => 0.5 / x.sqrt(),
        Rsqrt => -0.5 / (x * x.sqrt()),
        Tanh => {
            let t = tanh(x);
            1.0 - t * t
        }
        Sigmoid => {
            let s = sigmoid(x);
            s * (1.0 - s)
        }
        Abs => {
            if x > 0.0 {
                1.0
            } else if x < 0.0 {
                -1.0
            } else {
                0.0
            }
        }
        Square => 2.0 * x,
        Recip => -1.0 / (x * x),
        Sin => x.cos(),
        Cos => -x.sin(),
        AddScalar(_) => 1.0,
        MulScalar(a) => a,
        PowScalar(a) => {
            if a == 0.0 {
                0.0
            } else {
                a * x.powf(a - 1.0)
            }
        }
        Clamp(lo, hi) => {
            if x >= lo && x <= hi {
                1.0
            } else {
                0.0
            }
        }
        Softplus => sigmoid(x),
    }
}

/// dy * f'(x) elementwise: the input gradient of a unary map.
pub fn unary_backward(x: &[f32], dy: &[f32], op: Unary) -> Vec<f32> {
    assert_eq!(x.len(), dy.len(), "unary_backward: x and dy lengths");
    let mut out = uninit_output(x.len());
    out.par_chunks_mut(PAR_CHUNK)
        .zip(x.par_chunks(PAR_CHUNK))
        .zip(dy.par_chunks(PAR_CHUNK))
        .for_each(|((o, xs), ds)| unary_backward_chunk(o, xs, ds, op));
    // SAFETY: the chunks of out, x and dy pair up one to one (equal lengths), and
    // unary_backward_chunk writes all of each.
    unsafe { assume_init(out) }
}

/// d op(a, b) / d(side) times dy, for one element. Ties of maximum/minimum split the gradient in
/// half between the operands, as PyTorch does.
#[inline(always)]
pub fn binary_partial(op: Binary, side: Side, a: f32, b: f32, dy: f32) -> f32 {
    let lhs = side == Side::Lhs;
    match op {
        Binary::Add => dy,
        Binary::Sub => {
            if lhs {
                dy
            } else {
                -dy
            }
        }
        Binary::Mul => {
            if lhs {
                dy * b
            } else {
                dy * a
            }
        }
        Binary::Div => {
            if lhs {
                dy / b
            } else {
                -dy * a / (b * b)
            }
        }
        Binary::Maximum | Binary::Minimum => {
            let a_wins = if op == Binary::Maximum { a > b } else { a < b };
            if a == b {
                0.5 * dy
            } else if a_wins == lhs {
                dy
            } else {
                0.0
            }
        }
    }
}

/// The per-element gradient of one operand over the broadcast output shape (before it is summed
/// back to the operand's shape): `sa`/`sb` as in [`binary`], `dy` contiguous over `out_shape`.
pub fn binary_backward(
    a: &[f32],
    b: &[f32],
    dy: &[f32],
    op: Binary,
    side: Side,
    out_shape: &[usize],
    sa: &[usize],
    sb: &[usize],
) -> Vec<f32> {
    let n: usize = out_shape.iter().product();
    if n == 0 {
        return Vec::new();
    }
    let mut out = uninit_output(n);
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
        let base = row * inner;
        for (j, o) in o.iter_mut().enumerate() {
            o.write(binary_partial(op, side, a[oa + j * ia], b[ob + j * ib], dy[base + j]));
        }
    });
    // SAFETY: the rows cover out, and each row writes all of its elements.
    unsafe { assume_init(out) }
}

pub(super) fn offset_of(mut i: usize, axes: &[(usize, usize)]) -> usize {
    let mut off = 0;
    for &(e, s) in axes.iter().rev() {
        off += (i % e) * s;
        i /= e;
    }
    off
}

/// Sums `src` over the plan's summed axes (f64 accumulation: this is the reference the GPU's
/// f32 tree sums are compared against). Long sums walk the source once in memory order, a row
/// at a time, into per-task f64 accumulators; short ones compute each output directly.
pub fn sum_to(src: &[f32], plan: &SumToPlan) -> Vec<f32> {
    let n_out = plan.n_out();
    let n_sum = plan.n_sum();
    if n_sum <= 64 {
        let mut out = vec![0.0; n_out];
        let work = |(j, o): (usize, &mut f32)| {
            let base = offset_of(j, &plan.kept);
            let mut acc = 0f64;
            for r in 0..n_sum {
                acc += src[base + offset_of(r, &plan.summed)] as f64;
            }
            *o = acc as f32;
        };
        if n_out * n_sum >= PAR_CHUNK && n_out > 1 {
            out.par_iter_mut().enumerate().for_each(work);
        } else {
            out.iter_mut().enumerate().for_each(work);
        }
        return out;
    }
    // Every non-trivial source axis as (extent, source stride, output stride); output strides are
    // row-major over the kept axes, 0 on summed ones. Sorted by source stride = memory order.
    let mut out_strides = vec![0usize; plan.kept.len()];
    let mut acc = 1;
    for (i, &(e, _)) in plan.kept.iter().enumerate().rev() {
        out_strides[i] = acc;
        acc *= e;
    }
    let mut axes: Vec<(usize, usize, usize)> = plan.kept.iter().zip(&out_strides).map(|(&(e, s), &o)| (e, s, o)).collect();
    axes.extend(plan.summed.iter().map(|&(e, s)| (e, s, 0)));
    axes.sort_by(|a, b| b.1.cmp(&a.1));
    let (inner, inner_stride, inner_out) = *axes.last().expect("n_sum > 64 implies an axis");
    debug_assert_eq!(inner_stride, 1);
    let outer = &axes[..axes.len() - 1];
    let rows = src.len() / inner;
    let row_out = |mut r: usize| {
        let mut off = 0;
        for &(e, _, o) in outer.iter().rev() {
            off += (r % e) * o;
            r /= e;
        }
        off
    };
    let rows_per_task = (PAR_CHUNK / inner).max(1);
    let sums = (0..rows.div_ceil(rows_per_task))
        .into_par_iter()
        .fold(
            || vec![0f64; n_out],
            |mut accum, task| {
                for r in task * rows_per_task..((task + 1) * rows_per_task).min(rows) {
                    let row = &src[r * inner..(r + 1) * inner];
                    let base = row_out(r);
                    if inner_out == 0 {
                        accum[base] += row.iter().map(|&v| v as f64).sum::<f64>();
                    } else {
                        for (a, &v) in accum[base..base + inner].iter_mut().zip(row) {
                            *a += v as f64;
                        }
                    }
                }
                accum
            },
        )
        .reduce(|| vec![0f64; n_out], |mut a, b| {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
            a
        });
    sums.into_iter().map(|v| v as f32).collect()
}
