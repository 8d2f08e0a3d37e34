// 2-D pooling over [planes, h, w] data, one invocation per output element:
// `max_pool` (window max and the flat in-plane index of its first maximal element; padding is
// -inf, so it never wins), `avg_pool` (window sum with padded taps as 0, divided by kernel^2:
// PyTorch's count_include_pad=True), `global_avg` (mean of each plane).
// CPU twin: src/backend/cpu/pool.rs. `Params` and `WG`: shaders/common/pool_params.wgsl.

struct GlobalParams {
    planes: u32,
    hw: u32,
    _p0: u32,
    _p1: u32,
}

// The window's [start, end) along one axis of extent `n`, clipped to the input.
fn span(o: u32, n: u32, p: Params) -> vec2<u32> {
    let start = i32(o * p.stride) - i32(p.pad);
    let end = min(start + i32(p.kernel), i32(n));
    return vec2<u32>(u32(max(start, 0)), u32(max(end, 0)));
}

// The input window of output element `i` (of planes * ho * wo).
fn window_of(i: u32, p: Params) -> Window {
    let per = p.ho * p.wo;
    let r = i % per;
    return Window((i / per) * p.h * p.w, span(r / p.wo, p.h, p), span(r % p.wo, p.w, p), r);
}

@group(0) @binding(0) var<storage, read> mx: array<f32>;
@group(0) @binding(1) var<storage, read_write> my: array<f32>;
@group(0) @binding(2) var<storage, read_write> midx: array<u32>;
@group(0) @binding(3) var<uniform> mp: Params;

@compute @workgroup_size(WG_1D)
fn max_pool(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= mp.planes * mp.ho * mp.wo) {
        return;
    }
    let win = window_of(i, mp);
    var best = 0.0;
    var best_i = win.ys.x * mp.w + win.xs.x;
    var first = true;
    for (var iy = win.ys.x; iy < win.ys.y; iy++) {
        for (var ix = win.xs.x; ix < win.xs.y; ix++) {
            let k = iy * mp.w + ix;
            let v = mx[win.base + k];
            if (first || v > best) {
                best = v;
                best_i = k;
                first = false;
            }
        }
    }
    my[i] = best;
    midx[i] = best_i;
}

@group(0) @binding(0) var<storage, read> ax: array<f32>;
@group(0) @binding(1) var<storage, read_write> ay: array<f32>;
@group(0) @binding(2) var<uniform> apar: Params;

@compute @workgroup_size(WG_1D)
fn avg_pool(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= apar.planes * apar.ho * apar.wo) {
        return;
    }
    let win = window_of(i, apar);
    var acc = 0.0;
    for (var iy = win.ys.x; iy < win.ys.y; iy++) {
        for (var ix = win.xs.x; ix < win.xs.y; ix++) {
            acc += ax[win.base + iy * apar.w + ix];
        }
    }
    ay[i] = acc / f32(apar.kernel * apar.kernel);
}

@group(0) @binding(0) var<storage, read> gx: array<f32>;
@group(0) @binding(1) var<storage, read_write> gy: array<f32>;
@group(0) @binding(2) var<uniform> gp: GlobalParams;

@compute @workgroup_size(WG_1D)
fn global_avg(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    if (i >= gp.planes) {
        return;
    }
    var acc = 0.0;
    for (var k = 0u; k < gp.hw; k++) {
        acc += gx[i * gp.hw + k];
    }
    gy[i] = acc / f32(gp.hw);
}
