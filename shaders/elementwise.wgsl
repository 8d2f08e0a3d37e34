// Elementwise kernels: unary maps (with up to two scalar arguments) and broadcasting binary ops.
// CPU twin: src/backend/cpu/elementwise/ (same formulas); the op codes (UNARY_*, BINARY_*) are
// generated from the Rust enums into the prelude.

struct UnaryParams {
    op: u32,
    n: u32,
    a: f32,
    b: f32,
}

const WG: u32 = WG_1D;

fn apply_unary(op: u32, x: f32, a: f32, b: f32) -> f32 {
    switch op {
        case UNARY_NEG: { return -x; }
        case UNARY_RELU: { return max(x, 0.0); }
        case UNARY_GELU_ERF: { return 0.5 * x * (1.0 + erf_approx(x * FRAC_1_SQRT_2)); }
        case UNARY_GELU_TANH: { return 0.5 * x * (1.0 + stable_tanh(GELU_TANH_C * (x + GELU_TANH_A * x * x * x))); }
        case UNARY_SILU: { return x * sigmoid(x); }
        case UNARY_MISH: { return x * stable_tanh(softplus(x)); }
        case UNARY_EXP: { return exp(x); }
        case UNARY_LOG: { return log(x); }
        case UNARY_SQRT: { return sqrt(x); }
        case UNARY_RSQRT: { return inverseSqrt(x); }
        case UNARY_TANH: { return stable_tanh(x); }
        case UNARY_SIGMOID: { return sigmoid(x); }
        case UNARY_ABS: { return abs(x); }
        case UNARY_SQUARE: { return x * x; }
        case UNARY_RECIP: { return 1.0 / x; }
        case UNARY_SIN: { return sin(x); }
        case UNARY_COS: { return cos(x); }
        case UNARY_ADD_SCALAR: { return x + a; }
        case UNARY_MUL_SCALAR: { return x * a; }
        case UNARY_POW_SCALAR: { return pow(x, a); }
        case UNARY_CLAMP: { return clamp(x, a, b); }
        case UNARY_SOFTPLUS: { return softplus(x); }
        default: { return x; }
    }
}

fn apply_binary(op: u32, x: f32, y: f32) -> f32 {
    switch op {
        case BINARY_ADD: { return x + y; }
        case BINARY_SUB: { return x - y; }
        case BINARY_MUL: { return x * y; }
        case BINARY_DIV: { return x / y; }
        case BINARY_MAXIMUM: { return max(x, y); }
        case BINARY_MINIMUM: { return min(x, y); }
        default: { return x; }
    }
}

@group(0) @binding(0) var<storage, read> u_in: array<f32>;
@group(0) @binding(1) var<storage, read_write> u_out: array<f32>;
@group(0) @binding(2) var<uniform> up: UnaryParams;

@compute @workgroup_size(WG_1D)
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

@compute @workgroup_size(WG_1D)
fn binary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= bp.n) {
        return;
    }
    let o = broadcast_offsets(i);
    let ia = o.x;
    let ib = o.y;
    b_out[i] = apply_binary(bp.op, b_lhs[ia], b_rhs[ib]);
}
