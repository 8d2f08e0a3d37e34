// Pooling input gradients over [planes, h, w], one invocation per INPUT element, each gathering
// from the windows that contain it (no atomics, deterministic, same order as the CPU twin in
// src/backend/cpu/pool.rs): `max_pool2d_backward` sums dy of the windows whose saved argmax is
// this element; `avg_pool2d_backward` sums dy / kernel^2 of every window containing it.
// `Params` and `WG`: shaders/common/pool_params.wgsl.

// Output positions [lo, hi) along one axis whose windows contain input coordinate `i`.
fn windows(i: u32, n_out: u32, p: Params) -> vec2<u32> {
    let top = i + p.pad;
    var lo = 0u;
    if (top + 1u > p.kernel) {
        lo = (top + 1u - p.kernel + p.stride - 1u) / p.stride;
    }
    let hi = min(top / p.stride + 1u, n_out);
    return vec2<u32>(min(lo, hi), hi);
}

@group(0) @binding(0) var<storage, read> mdy: array<f32>;
@group(0) @binding(1) var<storage, read> midx: array<u32>;
@group(0) @binding(2) var<storage, read_write> mdx: array<f32>;
@group(0) @binding(3) var<uniform> mp: Params;

@compute @workgroup_size(WG_1D)
fn max_pool2d_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    let hw = mp.h * mp.w;
    if (i >= mp.planes * hw) {
        return;
    }
    let plane = i / hw;
    let me = i % hw;
    let wy = windows(me / mp.w, mp.ho, mp);
    let wx = windows(me % mp.w, mp.wo, mp);
    let base = plane * mp.ho * mp.wo;
    var acc = 0.0;
    for (var oy = wy.x; oy < wy.y; oy++) {
        for (var ox = wx.x; ox < wx.y; ox++) {
            let o = base + oy * mp.wo + ox;
            if (midx[o] == me) {
                acc += mdy[o];
            }
        }
    }
    mdx[i] = acc;
}

@group(0) @binding(0) var<storage, read> ady: array<f32>;
@group(0) @binding(1) var<storage, read_write> adx: array<f32>;
@group(0) @binding(2) var<uniform> ap: Params;

@compute @workgroup_size(WG_1D)
fn avg_pool2d_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    let hw = ap.h * ap.w;
    if (i >= ap.planes * hw) {
        return;
    }
    let plane = i / hw;
    let me = i % hw;
    let wy = windows(me / ap.w, ap.ho, ap);
    let wx = windows(me % ap.w, ap.wo, ap);
    let base = plane * ap.ho * ap.wo;
    var acc = 0.0;
    for (var oy = wy.x; oy < wy.y; oy++) {
        var row = 0.0;
        for (var ox = wx.x; ox < wx.y; ox++) {
            row += ady[base + oy * ap.wo + ox];
        }
        acc += row;
    }
    adx[i] = acc / f32(ap.kernel * ap.kernel);
}
