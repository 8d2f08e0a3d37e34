// Activation math shared by the forward and backward elementwise kernels, joined in front of
// their sources (src/backend/gpu/prelude.rs). CPU twins: erf, tanh, sigmoid and softplus in
// src/backend/cpu/elementwise/math.rs (same formulas).

// 1 / sqrt(2), the GELU (erf form) argument scale.
const FRAC_1_SQRT_2 = 0.70710678118654752;
// 1 / sqrt(2 pi), the standard normal density at 0.
const FRAC_1_SQRT_2PI = 0.3989422804014327;
// sqrt(2 / pi) and the cubic coefficient of the tanh form of GELU.
const GELU_TANH_C = 0.79788456080286536;
const GELU_TANH_A = 0.044715;

fn erf_approx(x: f32) -> f32 {
    // Abramowitz & Stegun 7.1.26, |error| <= 1.5e-7; the CPU twin uses the same formula.
    let s = sign(x);
    let ax = abs(x);
    let t = 1.0 / (1.0 + 0.3275911 * ax);
    let y = 1.0 - (((((1.061405429 * t - 1.453152027) * t) + 1.421413741) * t - 0.284496736) * t + 0.254829592) * t * exp(-ax * ax);
    return s * y;
}

fn stable_tanh(x: f32) -> f32 {
    let e = exp(-2.0 * abs(x));
    return sign(x) * (1.0 - e) / (1.0 + e);
}

fn sigmoid(x: f32) -> f32 {
    if (x >= 0.0) {
        return 1.0 / (1.0 + exp(-x));
    }
    let e = exp(x);
    return e / (1.0 + e);
}

fn softplus(x: f32) -> f32 {
    return max(x, 0.0) + log(1.0 + exp(-abs(x)));
}
