//! Elementwise kernels on the CPU: unary maps and broadcasting binary ops.
//! GPU twin: `shaders/elementwise.wgsl` (same formulas and op codes).

use rayon::prelude::*;

/// Elements per rayon task; below this a single thread is faster than the fork.
const PAR_CHUNK: usize = 1 << 15;

/// A unary map. The discriminant order is the GPU op code.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Unary {
    /// -x
    Neg,
    /// max(x, 0)
    Relu,
    /// 0.5 x (1 + erf(x / sqrt 2)), erf by Abramowitz & Stegun 7.1.26 (|error| <= 1.5e-7).
    GeluErf,
    /// 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))
    GeluTanh,
    /// x sigmoid(x)
    Silu,
    /// x tanh(softplus(x))
    Mish,
    /// e^x
    Exp,
    /// ln x
    Log,
    /// sqrt x
    Sqrt,
    /// 1 / sqrt x
    Rsqrt,
    /// tanh x
    Tanh,
    /// 1 / (1 + e^-x)
    Sigmoid,
    /// |x|
    Abs,
    /// x^2
    Square,
    /// 1 / x
    Recip,
    /// sin x
    Sin,
    /// cos x
    Cos,
    /// x + a
    AddScalar(f32),
    /// x * a
    MulScalar(f32),
    /// x^a
    PowScalar(f32),
    /// min(max(x, lo), hi)
    Clamp(f32, f32),
    /// ln(1 + e^x), computed stably
    Softplus,
}

impl Unary {
    /// The op code and scalar arguments the shader takes.
    pub fn code(self) -> (u32, f32, f32) {
        use Unary::*;
        match self {
            Neg => (0, 0.0, 0.0),
            Relu => (1, 0.0, 0.0),
            GeluErf => (2, 0.0, 0.0),
            GeluTanh => (3, 0.0, 0.0),
            Silu => (4, 0.0, 0.0),
            Mish => (5, 0.0, 0.0),
            Exp => (6, 0.0, 0.0),
            Log => (7, 0.0, 0.0),
            Sqrt => (8, 0.0, 0.0),
            Rsqrt => (9, 0.0, 0.0),
            Tanh => (10, 0.0, 0.0),
            Sigmoid => (11, 0.0, 0.0),
            Abs => (12, 0.0, 0.0),
            Square => (13, 0.0, 0.0),
            Recip => (14, 0.0, 0.0),
            Sin => (15, 0.0, 0.0),
            Cos => (16, 0.0, 0.0),
            AddScalar(a) => (17, a, 0.0),
            MulScalar(a) => (18, a, 0.0),
            PowScalar(a) => (19, a, 0.0),
            Clamp(lo, hi) => (20, lo, hi),
            Softplus => (21, 0.0, 0.0),
        }
    }
}

/// A binary op; the discriminant order is the GPU op code.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Binary {
    /// a + b
    Add,
    /// a - b
    Sub,
    /// a * b
    Mul,
    /// a / b
    Div,
    /// max(a, b)
    Maximum,
    /// min(a, b)
    Minimum,
}

/// erf by Abramowitz & Stegun 7.1.26 (the shader uses the same formula).
pub fn erf(x: f32) -> f32 {
    let s = if x > 0.0 { 1.0 } else if x < 0.0 { -1.0 } else { 0.0 };
    let ax = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * ax);
    let y = 1.0
        - (((((1.061_405_4 * t - 1.453_152_1) * t) + 1.421_413_8) * t - 0.284_496_74) * t + 0.254_829_6)
            * t
            * (-ax * ax).exp();
    s * y
}

/// Numerically stable logistic function.
pub fn sigmoid(x: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// ln(1 + e^x) without overflow.
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

/// One unary map applied to one value.
#[inline]
pub fn apply_unary(op: Unary, x: f32) -> f32 {
    use Unary::*;
    match op {
        Neg => -x,
        Relu => x.max(0.0),
        GeluErf => 0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2)),
        GeluTanh => 0.5 * x * (1.0 + (0.797_884_6 * (x + 0.044_715 * x * x * x)).tanh()),
        Silu => x * sigmoid(x),
        Mish => x * softplus(x).tanh(),
        Exp => x.exp(),
        Log => x.ln(),
        Sqrt => x.sqrt(),
        Rsqrt => 1.0 / x.sqrt(),
        Tanh => x.tanh(),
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

#[inline]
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

/// `op` applied to every element.
pub fn unary(x: &[f32], op: Unary) -> Vec<f32> {
    let mut out = vec![0.0; x.len()];
    out.par_chunks_mut(PAR_CHUNK).zip(x.par_chunks(PAR_CHUNK)).for_each(|(o, i)| {
        for (o, &v) in o.iter_mut().zip(i) {
            *o = apply_unary(op, v);
        }
    });
    out
}

/// `op(a, b)` with numpy broadcasting: `sa` and `sb` are each input's strides over `out_shape`
/// (0 on broadcast axes).
pub fn binary(a: &[f32], b: &[f32], op: Binary, out_shape: &[usize], sa: &[usize], sb: &[usize]) -> Vec<f32> {
    let n: usize = out_shape.iter().product();
    let mut out = vec![0.0; n];
    if a.len() == n && b.len() == n {
        out.par_chunks_mut(PAR_CHUNK).enumerate().for_each(|(c, o)| {
            let base = c * PAR_CHUNK;
            for (j, o) in o.iter_mut().enumerate() {
                *o = apply_binary(op, a[base + j], b[base + j]);
            }
        });
        return out;
    }
    // Broadcast: the innermost axis is walked in a tight loop with fixed strides.
    let rank = out_shape.len();
    let inner = out_shape[rank - 1];
    let (ia, ib) = (sa[rank - 1], sb[rank - 1]);
    out.par_chunks_mut(inner.max(1)).enumerate().for_each(|(row, o)| {
        let mut rem = row;
        let (mut oa, mut ob) = (0, 0);
        for d in (0..rank - 1).rev() {
            let c = rem % out_shape[d];
            rem /= out_shape[d];
            oa += c * sa[d];
            ob += c * sb[d];
        }
        for (j, o) in o.iter_mut().enumerate() {
            *o = apply_binary(op, a[oa + j * ia], b[ob + j * ib]);
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn erf_matches_known_values() {
        // Values from tables of erf to 7 digits.
        for (x, want) in [(0.0f32, 0.0f32), (0.5, 0.520_499_9), (1.0, 0.842_700_8), (2.0, 0.995_322_3), (-1.0, -0.842_700_8)] {
            assert!((erf(x) - want).abs() < 3e-7, "erf({x}) = {} want {want}", erf(x));
        }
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
}
