// Batch normalisation over [b, c, s] data (s = H * W): `bn_stats` reduces each channel over the
// batch and spatial axes in one workgroup (two passes: mean, then the mean squared deviation,
// the biased variance); `bn_apply` normalises every element with given per-channel mean / var
// (batch statistics in training, running statistics in inference).
// CPU twin: src/backend/cpu/batch_norm.rs.

struct StatParams {
    b: u32,
    c: u32,
    s: u32,
    _pad: u32,
}

struct ApplyParams {
    n: u32,
    c: u32,
    s: u32,
    // bit 0: weight present, bit 1: bias present.
    flags: u32,
    eps: f32,
    _p0: u32,
    _p1: u32,
    _p2: u32,
}

const WG: u32 = WG_1D;

@group(0) @binding(0) var<storage, read> sx: array<f32>;
@group(0) @binding(1) var<storage, read_write> s_mean: array<f32>;
@group(0) @binding(2) var<storage, read_write> s_var: array<f32>;
@group(0) @binding(3) var<uniform> sp: StatParams;

@compute @workgroup_size(WG_1D)
fn bn_stats(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    // Uniform across the workgroup, so the early return keeps barriers uniform.
    let ch = wid.x + wid.y * nwg.x;
    if (ch >= sp.c) {
        return;
    }
    let total = sp.b * sp.s;
    var acc = 0.0;
    for (var i = lid; i < total; i += WG) {
        acc += sx[((i / sp.s) * sp.c + ch) * sp.s + i % sp.s];
    }
    let mean = workgroup_sum(lid, acc) / f32(total);
    var sq = 0.0;
    for (var i = lid; i < total; i += WG) {
        let d = sx[((i / sp.s) * sp.c + ch) * sp.s + i % sp.s] - mean;
        sq += d * d;
    }
    let variance = workgroup_sum(lid, sq) / f32(total);
    if (lid == 0u) {
        s_mean[ch] = mean;
        s_var[ch] = variance;
    }
}

@group(0) @binding(0) var<storage, read> ax: array<f32>;
@group(0) @binding(1) var<storage, read> a_mean: array<f32>;
@group(0) @binding(2) var<storage, read> a_var: array<f32>;
@group(0) @binding(3) var<storage, read> a_weight: array<f32>;
@group(0) @binding(4) var<storage, read> a_bias: array<f32>;
@group(0) @binding(5) var<storage, read_write> ay: array<f32>;
@group(0) @binding(6) var<uniform> ap: ApplyParams;

@compute @workgroup_size(WG_1D)
fn bn_apply(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= ap.n) {
        return;
    }
    let ch = (i / ap.s) % ap.c;
    var scale = 1.0 / sqrt(a_var[ch] + ap.eps);
    if ((ap.flags & 1u) != 0u) {
        scale *= a_weight[ch];
    }
    var shift = -a_mean[ch] * scale;
    if ((ap.flags & 2u) != 0u) {
        shift += a_bias[ch];
    }
    ay[i] = fma(ax[i], scale, shift);
}
