// Elementwise kernels: unary maps (with up to two scalar arguments) and broadcasting binary ops.
// CPU twin: src/backend/cpu/elementwise.rs (same formulas, same op codes).

struct UnaryParams {
    op: u32,
    n: u32,
    a: f32,
    b: f32,
}

struct BinaryParams {
    op: u32,
    n: u32,
    rank: u32,
    _pad: u32,
    // Output shape, and the strides of each input in elements (0 on broadcast axes), 8 slots each.
    shape: array<vec4<u32>, 2>,
    sa: array<vec4<u32>, 2>,
    sb: array<vec4<u32>, 2>,
}

const WG: u32 = 256u;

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

fn apply_unary(op: u32, x: f32, a: f32, b: f32) -> f32 {
    switch op {
        case 0u: { return -x; }
        case 1u: { return max(x, 0.0); }
        case 2u: { return 0.5 * x * (1.0 + erf_approx(x * 0.70710678118654752)); }
        case 3u: { return 0.5 * x * (1.0 + stable_tanh(0.79788456080286536 * (x + 0.044715 * x * x * x))); }
        case 4u: { return x * sigmoid(x); }
        case 5u: { return x * stable_tanh(softplus(x)); }
        case 6u: { return exp(x); }
        case 7u: { return log(x); }
        case 8u: { return sqrt(x); }
        case 9u: { return inverseSqrt(x); }
        case 10u: { return stable_tanh(x); }
        case 11u: { return sigmoid(x); }
        case 12u: { return abs(x); }
        case 13u: { return x * x; }
        case 14u: { return 1.0 / x; }
        case 15u: { return sin(x); }
        case 16u: { return cos(x); }
        case 17u: { return x + a; }
        case 18u: { return x * a; }
        case 19u: { return pow(x, a); }
        case 20u: { return clamp(x, a, b); }
        case 21u: { return softplus(x); }
        default: { return x; }
    }
}

fn apply_binary(op: u32, x: f32, y: f32) -> f32 {
    switch op {
        case 0u: { return x + y; }
        case 1u: { return x - y; }
        case 2u: { return x * y; }
        case 3u: { return x / y; }
        case 4u: { return max(x, y); }
        case 5u: { return min(x, y); }
        default: { return x; }
    }
}

@group(0) @binding(0) var<storage, read> u_in: array<f32>;
@group(0) @binding(1) var<storage, read_write> u_out: array<f32>;
@group(0) @binding(2) var<uniform> up: UnaryParams;

@compute @workgroup_size(256)
fn unary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= up.n) {
        return;
    }
    u_out[i] = apply_unary(up.op, u_in[i], up.a, up.b);
}

@group(0) @binding(0) var<storage, read> b_lhs: array<f32>;
@group(0) @binding(1) var<storage, read> b_rhs: array<f32>;
@group(0) @binding(2) var<storage, read_write> b_out: array<f32>;
@group(0) @binding(3) var<uniform> bp: BinaryParams;

@compute @workgroup_size(256)
fn binary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= bp.n) {
        return;
    }
    var rem = i;
    var ia = 0u;
    var ib = 0u;
    for (var d = i32(bp.rank) - 1; d >= 0; d = d - 1) {
        let du = u32(d);
        let extent = bp.shape[du / 4u][du % 4u];
        let c = rem % extent;
        rem = rem / extent;
        ia = ia + c * bp.sa[du / 4u][du % 4u];
        ib = ib + c * bp.sb[du / 4u][du % 4u];
    }
    b_out[i] = apply_binary(bp.op, b_lhs[ia], b_rhs[ib]);
}
