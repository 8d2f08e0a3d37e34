// Backward kernels of the elementwise family: dy * f'(x) for unary maps, the per-element operand
// gradient of broadcasting binary ops, and `sum_to` (sum a gradient back over broadcast axes).
// CPU twin: src/backend/cpu/elementwise/backward.rs (unary_derivative, binary_partial, sum_to).

struct UnaryParams {
    op: u32,
    n: u32,
    a: f32,
    b: f32,
}

struct SumParams {
    n_out: u32,
    n_sum: u32,
    n_kept_axes: u32,
    n_sum_axes: u32,
    // (extent, source stride) of the kept axes and of the summed axes, outermost first.
    kept_e: array<vec4<u32>, MAX_RANK / 4u>,
    kept_s: array<vec4<u32>, MAX_RANK / 4u>,
    sum_e: array<vec4<u32>, MAX_RANK / 4u>,
    sum_s: array<vec4<u32>, MAX_RANK / 4u>,
}

const WG: u32 = WG_1D;

// f'(x) for each unary op (codes generated from `UnaryOp` into the prelude).
fn derivative(op: u32, x: f32, a: f32, b: f32) -> f32 {
    switch op {
        case UNARY_NEG: { return -1.0; }
        case UNARY_RELU: { return select(0.0, 1.0, x > 0.0); }
        case UNARY_GELU_ERF: {
            let cdf = 0.5 * (1.0 + erf_approx(x * FRAC_1_SQRT_2));
            return cdf + x * exp(-0.5 * x * x) * FRAC_1_SQRT_2PI;
        }
        case UNARY_GELU_TANH: {
            let c = GELU_TANH_C;
            let t = stable_tanh(c * (x + GELU_TANH_A * x * x * x));
            return 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * c * (1.0 + 3.0 * GELU_TANH_A * x * x);
        }
        case UNARY_SILU: {
            let s = sigmoid(x);
            return s + x * s * (1.0 - s);
        }
        case UNARY_MISH: {
            let t = stable_tanh(softplus(x));
            return t + x * (1.0 - t * t) * sigmoid(x);
        }
        case UNARY_EXP: { return exp(x); }
        case UNARY_LOG: { return 1.0 / x; }
        case UNARY_SQRT: { return 0.5 / sqrt(x); }
        case UNARY_RSQRT: { return -0.5 / (x * sqrt(x)); }
        case UNARY_TANH: {
            let t = stable_tanh(x);
            return 1.0 - t * t;
        }
        case UNARY_SIGMOID: {
            let s = sigmoid(x);
            return s * (1.0 - s);
        }
        case UNARY_ABS: { return sign(x); }
        case UNARY_SQUARE: { return 2.0 * x; }
        case UNARY_RECIP: { return -1.0 / (x * x); }
        case UNARY_SIN: { return cos(x); }
        case UNARY_COS: { return -sin(x); }
        case UNARY_ADD_SCALAR: { return 1.0; }
        case UNARY_MUL_SCALAR: { return a; }
        case UNARY_POW_SCALAR: {
            if (a == 0.0) {
                return 0.0;
            }
            return a * pow(x, a - 1.0);
        }
        case UNARY_CLAMP: { return select(0.0, 1.0, x >= a && x <= b); }
        case UNARY_SOFTPLUS: { return sigmoid(x); }
        default: { return 0.0; }
    }
}

// d op(a, b) / d(side) times dy; ties of maximum/minimum split the gradient in half.
fn partial(op: u32, side: u32, a: f32, b: f32, dy: f32) -> f32 {
    let lhs = side == SIDE_LHS;
    switch op {
        case BINARY_ADD: { return dy; }
        case BINARY_SUB: { return select(-dy, dy, lhs); }
        case BINARY_MUL: { return select(dy * a, dy * b, lhs); }
        case BINARY_DIV: { return select(-dy * a / (b * b), dy / b, lhs); }
        case BINARY_MAXIMUM, BINARY_MINIMUM: {
            if (a == b) {
                return 0.5 * dy;
            }
            var a_wins = a > b;
            if (op == BINARY_MINIMUM) {
                a_wins = a < b;
            }
            return select(0.0, dy, a_wins == lhs);
        }
        default: { return 0.0; }
    }
}

@group(0) @binding(0) var<storage, read> u_x: array<f32>;
@group(0) @binding(1) var<storage, read> u_dy: array<f32>;
@group(0) @binding(2) var<storage, read_write> u_out: array<f32>;
@group(0) @binding(3) var<uniform> up: UnaryParams;

@compute @workgroup_size(WG_1D)
fn unary_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= up.n) {
        return;
    }
    u_out[i] = u_dy[i] * derivative(up.op, u_x[i], up.a, up.b);
}

@group(0) @binding(0) var<storage, read> b_lhs: array<f32>;
@group(0) @binding(1) var<storage, read> b_rhs: array<f32>;
@group(0) @binding(2) var<storage, read> b_dy: array<f32>;
@group(0) @binding(3) var<storage, read_write> b_out: array<f32>;
@group(0) @binding(4) var<uniform> bp: BinaryParams;

@compute @workgroup_size(WG_1D)
fn binary_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= bp.n) {
        return;
    }
    let o = broadcast_offsets(i);
    let ia = o.x;
    let ib = o.y;
    b_out[i] = partial(bp.op, bp.side, b_lhs[ia], b_rhs[ib], b_dy[i]);
}

@group(0) @binding(0) var<storage, read> s_src: array<f32>;
@group(0) @binding(1) var<storage, read_write> s_out: array<f32>;
@group(0) @binding(2) var<uniform> sp: SumParams;

fn kept_offset(j: u32) -> u32 {
    var rem = j;
    var off = 0u;
    for (var d = i32(sp.n_kept_axes) - 1; d >= 0; d = d - 1) {
        let du = u32(d);
        let e = sp.kept_e[du / 4u][du % 4u];
        off = off + (rem % e) * sp.kept_s[du / 4u][du % 4u];
        rem = rem / e;
    }
    return off;
}

fn summed_offset(r: u32) -> u32 {
    var rem = r;
    var off = 0u;
    for (var d = i32(sp.n_sum_axes) - 1; d >= 0; d = d - 1) {
        let du = u32(d);
        let e = sp.sum_e[du / 4u][du % 4u];
        off = off + (rem % e) * sp.sum_s[du / 4u][du % 4u];
        rem = rem / e;
    }
    return off;
}

// One thread per output element: for short sums (few summed elements per output).
@compute @workgroup_size(WG_1D)
fn sum_to_thread(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = gid.x + gid.y * nwg.x * WG;
    if (j >= sp.n_out) {
        return;
    }
    let base = kept_offset(j);
    var acc = 0.0;
    for (var r = 0u; r < sp.n_sum; r = r + 1u) {
        acc = acc + s_src[base + summed_offset(r)];
    }
    s_out[j] = acc;
}

// One workgroup per output element: long sums (bias gradients, a whole-tensor sum).
@compute @workgroup_size(WG_1D)
fn sum_to_group(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) lid: u32, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = wid.x + wid.y * nwg.x;
    // Every invocation reaches the barriers; out-of-range groups just add zeros.
    var acc = 0.0;
    if (j < sp.n_out) {
        let base = kept_offset(j);
        for (var r = lid; r < sp.n_sum; r = r + WG) {
            acc = acc + s_src[base + summed_offset(r)];
        }
    }
    let total = workgroup_sum(lid, acc);
    if (lid == 0u && j < sp.n_out) {
        s_out[j] = total;
    }
}
