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

@group(0) @binding(0) var<storage, read> mx: array<f32>;
@group(0) @binding(1) var<storage, read_write> my: array<f32>;
@group(0) @binding(2) var<storage, read_write> midx: array<u32>;
@group(0) @binding(3) var<uniform> mp: Params;

@compute @workgroup_size(WG_1D)
fn max_pool(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG;
    let per = mp.ho * mp.wo;
    if (i >= mp.planes * per) {
        return;
    }
    let plane = i / per;
    let r = i % per;
    let sy = span(r / mp.wo, mp.h, mp);
    let sx = span(r % mp.wo, mp.w, mp);
    let base = plane * mp.h * mp.w;
    var best = 0.0;
    var best_i = sy.x * mp.w + sx.x;
    var first = true;
    for (var iy = sy.x; iy < sy.y; iy++) {
        for (var ix = sx.x; ix < sx.y; ix++) {
            let k = iy * mp.w + ix;
            let v = mx[base + k];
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
    let per = apar.ho * apar.wo;
    if (i >= apar.planes * per) {
        return;
    }
    let plane = i / per;
    let r = i % per;
    let sy = span(r / apar.wo, apar.h, apar);
    let sx = span(r % apar.wo, apar.w, apar);
    let base = plane * apar.h * apar.w;
    var acc = 0.0;
    for (var iy = sy.x; iy < sy.y; iy++) {
        for (var ix = sx.x; ix < sx.y; ix++) {
            acc += ax[base + iy * apar.w + ix];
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
