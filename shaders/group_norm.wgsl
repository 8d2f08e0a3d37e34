// Group normalisation over [b, c, s] data: a (sample, group) is the contiguous run of its
// c / groups channels. `gn_stats` reduces each run in one workgroup (two passes) into
// (mean, 1 / sqrt(var + eps)); `gn_apply` normalises every element with the affine transform.
// CPU twin: src/backend/cpu/group_norm.rs.

struct StatParams {
    // Runs (b * groups), elements per run (c / groups * s), eps.
    runs: u32,
    len: u32,
    eps: f32,
    _pad: u32,
}

struct ApplyParams {
    n: u32,
    c: u32,
    s: u32,
    len: u32,
    // bit 0: weight present, bit 1: bias present.
    flags: u32,
    _p0: u32,
    _p1: u32,
    _p2: u32,
}

const WG: u32 = WG_1D;

@group(0) @binding(0) var<storage, read> sx: array<f32>;
@group(0) @binding(1) var<storage, read_write> s_stats: array<f32>;
@group(0) @binding(2) var<uniform> sp: StatParams;

@compute @workgroup_size(WG_1D)
fn gn_stats(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
            @builtin(local_invocation_index) lid: u32) {
    let run = wid.x + wid.y * nwg.x;
    if (run >= sp.runs) {
        return;
    }
    let base = run * sp.len;
    var acc = 0.0;
    for (var i = lid; i < sp.len; i += WG) {
        acc += sx[base + i];
    }
    let mean = workgroup_sum(lid, acc) / f32(sp.len);
    var sq = 0.0;
    for (var i = lid; i < sp.len; i += WG) {
        let d = sx[base + i] - mean;
        sq += d * d;
    }
    let variance = workgroup_sum(lid, sq) / f32(sp.len);
    if (lid == 0u) {
        s_stats[2u * run] = mean;
        s_stats[2u * run + 1u] = 1.0 / sqrt(variance + sp.eps);
    }
}

@group(0) @binding(0) var<storage, read> ax: array<f32>;
@group(0) @binding(1) var<storage, read> a_stats: array<f32>;
@group(0) @binding(2) var<storage, read> a_weight: array<f32>;
@group(0) @binding(3) var<storage, read> a_bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> ay: array<f32>;
@group(0) @binding(5) var<uniform> ap: ApplyParams;

@compute @workgroup_size(WG_1D)
fn gn_apply(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= ap.n) {
        return;
    }
    let run = i / ap.len;
    let ch = (i / ap.s) % ap.c;
    var scale = a_stats[2u * run + 1u];
    if ((ap.flags & 1u) != 0u) {
        scale *= a_weight[ch];
    }
    var shift = -a_stats[2u * run] * scale;
    if ((ap.flags & 2u) != 0u) {
        shift += a_bias[ch];
    }
    ay[i] = fma(ax[i], scale, shift);
}
