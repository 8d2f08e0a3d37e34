//! The activation math of the unary maps, CPU twin of `shaders/common/activation.wgsl` (same
//! formulas, except the rational tanh, which vectorises where the shader's exp form would not).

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
