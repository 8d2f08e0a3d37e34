// Optimiser kernels: one fused AdamW step (decoupled weight decay, bias correction, an optional
// device-side gradient scale for global-norm clipping) and the EMA update of a parameter copy.
// CPU twin: src/backend/cpu/adamw.rs (same formulas, same order of operations).

struct AdamWParams {
    n: u32,
    use_scale: u32,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
    // 1 - beta1^t and sqrt(1 - beta2^t), computed on the host in f64.
    bias_correction1: f32,
    bias_correction2_sqrt: f32,
}

struct EmaParams {
    n: u32,
    decay: f32,
}

const WG: u32 = WG_1D;

@group(0) @binding(0) var<storage, read> a_p: array<f32>;
@group(0) @binding(1) var<storage, read> a_g: array<f32>;
@group(0) @binding(2) var<storage, read> a_m: array<f32>;
@group(0) @binding(3) var<storage, read> a_v: array<f32>;
@group(0) @binding(4) var<storage, read> a_scale: array<f32>;
@group(0) @binding(5) var<storage, read_write> a_p_out: array<f32>;
@group(0) @binding(6) var<storage, read_write> a_m_out: array<f32>;
@group(0) @binding(7) var<storage, read_write> a_v_out: array<f32>;
@group(0) @binding(8) var<uniform> ap: AdamWParams;

@compute @workgroup_size(WG_1D)
fn adamw(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= ap.n) {
        return;
    }
    // Without a scale tensor the host binds the gradient buffer here; the value is then unused.
    let s = select(1.0, a_scale[0], ap.use_scale == 1u);
    let g = a_g[i] * s;
    let m = ap.beta1 * a_m[i] + (1.0 - ap.beta1) * g;
    let v = ap.beta2 * a_v[i] + (1.0 - ap.beta2) * g * g;
    let p = a_p[i] * (1.0 - ap.lr * ap.weight_decay);
    let denom = sqrt(v) / ap.bias_correction2_sqrt + ap.eps;
    a_p_out[i] = p - (ap.lr / ap.bias_correction1) * (m / denom);
    a_m_out[i] = m;
    a_v_out[i] = v;
}

@group(0) @binding(0) var<storage, read> e_shadow: array<f32>;
@group(0) @binding(1) var<storage, read> e_p: array<f32>;
@group(0) @binding(2) var<storage, read_write> e_out: array<f32>;
@group(0) @binding(3) var<uniform> ep: EmaParams;

@compute @workgroup_size(WG_1D)
fn ema(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= ep.n) {
        return;
    }
    let s = e_shadow[i];
    e_out[i] = s + (1.0 - ep.decay) * (e_p[i] - s);
}
