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

// The output windows containing input element `i` (of planes * h * w).
fn windows_of(i: u32, p: Params) -> Window {
    let hw = p.h * p.w;
    let me = i % hw;
    return Window((i / hw) * p.ho * p.wo, windows(me / p.w, p.ho, p), windows(me % p.w, p.wo, p), me);
}

@group(0) @binding(0) var<storage, read> mdy: array<f32>;
@group(0) @binding(1) var<storage, read> midx: array<u32>;
@group(0) @binding(2) var<storage, read_write> mdx: array<f32>;
@group(0) @binding(3) var<uniform> mp: Params;

@compute @workgroup_size(WG_1D)
fn max_pool2d_backward(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= mp.planes * mp.h * mp.w) {
        return;
    }
    let win = windows_of(i, mp);
    var acc = 0.0;
    for (var oy = win.ys.x; oy < win.ys.y; oy++) {
        for (var ox = win.xs.x; ox < win.xs.y; ox++) {
            let o = win.base + oy * mp.wo + ox;
            if (midx[o] == win.at) {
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
    if (i >= ap.planes * ap.h * ap.w) {
        return;
    }
    let win = windows_of(i, ap);
    var acc = 0.0;
    for (var oy = win.ys.x; oy < win.ys.y; oy++) {
        var row = 0.0;
        for (var ox = win.xs.x; ox < win.xs.y; ox++) {
            row += ady[win.base + oy * ap.wo + ox];
        }
        acc += row;
    }
    adx[i] = acc / f32(ap.kernel * ap.kernel);
}
