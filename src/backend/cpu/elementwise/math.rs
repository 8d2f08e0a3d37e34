//! The activation math of the unary maps, CPU twin of `shaders/common/activation.wgsl` (same
//! formulas, except the rational tanh, which vectorises where the shader's exp form would not).

/// e^x from plain multiplies, adds and bit operations, so that loops over it vectorise (libm's
/// `expf` is a call per element, ~4 ns here): Cody-Waite reduction `x = n ln2 + r` with
/// |r| <= ln2 / 2, Cephes' degree-6 polynomial for e^r, and 2^n put into the exponent bits.
/// Relative error below 2e-7 against f64 on [-87, 88] (test `exp_poly_matches_f64`); 0 below
/// -87.3 (where e^x is denormal or zero in f32), NaN for NaN, and +inf from 88.37 on (2^n must
/// stay a normal f32, so this overflows 0.35 before f32 does: its callers, erf and GELU's
/// Gaussian, only pass x <= 0).
#[inline(always)]
pub fn exp_poly(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    // NaN becomes 0 for the arithmetic (the conversions below need a number) and comes back at
    // the end.
    let c = if x.is_nan() { 0.0 } else { x.clamp(-87.3, 88.37) };
    // n = floor(c log2 e + 1/2), from truncation (vectorises without SSE4.1's roundps).
    let v = c * LOG2E + 0.5;
    // SAFETY: |v| < 127.5 after the clamp, so the conversion is exact and in range.
    let t = unsafe { v.to_int_unchecked::<i32>() } as f32;
    let n = if t > v { t - 1.0 } else { t };
    let r = c - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let z = r * r;
    let mut p = 1.987_569_1e-4 * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 5.000_000_1e-1;
    let y = p * z + r + 1.0;
    // SAFETY: n is a whole number in [-126, 127], so 2^n is a normal f32.
    let scale = f32::from_bits(((unsafe { n.to_int_unchecked::<i32>() } + 127) << 23) as u32);
    let scaled = y * scale;
    if x < -87.3 {
        0.0
    } else if x >= 88.37 {
        f32::INFINITY
    } else if x.is_nan() {
        x
    } else {
        scaled
    }
}

/// erf by Abramowitz & Stegun 7.1.26 (the shader uses the same formula), with [`exp_poly`] for
/// its Gaussian factor.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let s = if x > 0.0 { 1.0 } else if x < 0.0 { -1.0 } else { 0.0 };
    let ax = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * ax);
    let y = 1.0
        - (((((1.061_405_4 * t - 1.453_152_1) * t) + 1.421_413_8) * t - 0.284_496_74) * t + 0.254_829_6)
            * t
            * exp_poly(-ax * ax);
    s * y
}

/// tanh as the ratio of an odd and an even polynomial, fitted on [-7.905, 7.905] (beyond it
/// tanh rounds to +-1 in f32) — the rational form Eigen and XLA use — and `x` itself for
/// |x| < 4e-4. |error| <= 5e-7 against f64 tanh (libm's `tanhf`: 1e-7), but plain multiplies
/// and adds, so loops over it vectorise where the libm call costs ~10 ns an element.
#[inline(always)]
pub fn tanh(a: f32) -> f32 {
    let x = a.clamp(-7.905_311, 7.905_311);
    let x2 = x * x;
    let mut p = x2 * -2.760_768_5e-16 + 2.000_187_9e-13;
    p = x2 * p + -8.604_671_5e-11;
    p = x2 * p + 5.122_297e-8;
    p = x2 * p + 1.485_722_4e-5;
    p = x2 * p + 6.372_619_3e-4;
    p = x2 * p + 4.893_524_6e-3;
    p *= x;
    let mut q = x2 * 1.198_258_4e-6 + 1.185_347_1e-4;
    q = x2 * q + 2.268_434_6e-3;
    q = x2 * q + 4.893_525e-3;
    if a.abs() < 4e-4 {
        a
    } else {
        p / q
    }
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
