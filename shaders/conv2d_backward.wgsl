// Convolution gradients (NCHW, groups = 1, zero padding), deterministic (no atomics).
// `conv2d_backward_input`: one invocation per input element, gathering
//   dx[b,c,iy,ix] = sum_{ki,kj,o} dy[b,o,oy,ox] * w[o,c,ki,kj]  over oy*s + ki - p = iy, ox*s + kj - p = ix.
// `conv2d_backward_weight`: one 64-thread workgroup per weight element, each thread summing a
// strided share of the b*ho*wo products dy[b,o,oy,ox] * x[b,c,oy*s+ki-p,ox*s+kj-p], then a
// fixed-order tree reduction in workgroup memory (workgroup_sum, shaders/common/reduce.wgsl).
// CPU twin: conv2d_backward_input / conv2d_backward_weight in src/backend/cpu/conv2d/backward.rs.

struct Params {
    b: u32,
    c: u32,
    h: u32,
    w: u32,
    o: u32,
    kh: u32,
    kw: u32,
    stride: u32,
    pad: u32,
    ho: u32,
    wo: u32,
    _p0: u32,
}

// The weight pass's workgroup (and tree-reduction) width; the input pass runs WG_1D threads.
const WG: u32 = 64u;

@group(0) @binding(0) var<storage, read> idy: array<f32>;
@group(0) @binding(1) var<storage, read> iw: array<f32>;
@group(0) @binding(2) var<storage, read_write> idx_out: array<f32>;
@group(0) @binding(3) var<uniform> ip: Params;

@compute @workgroup_size(WG_1D)
fn conv2d_backward_input(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * WG_1D;
    let hw = ip.h * ip.w;
    if (i >= ip.b * ip.c * hw) {
        return;
    }
    let bi = i / (ip.c * hw);
    let ci = (i / hw) % ip.c;
    let iy = (i % hw) / ip.w;
    let ix = i % ip.w;
    let ohw = ip.ho * ip.wo;
    var acc = 0.0;
    for (var ki = 0u; ki < ip.kh; ki++) {
        let ty = i32(iy + ip.pad) - i32(ki);
        if (ty < 0 || u32(ty) % ip.stride != 0u || u32(ty) / ip.stride >= ip.ho) {
            continue;
        }
        let oy = u32(ty) / ip.stride;
        for (var kj = 0u; kj < ip.kw; kj++) {
            let tx = i32(ix + ip.pad) - i32(kj);
            if (tx < 0 || u32(tx) % ip.stride != 0u || u32(tx) / ip.stride >= ip.wo) {
                continue;
            }
            let pix = oy * ip.wo + u32(tx) / ip.stride;
            var dyi = bi * ip.o * ohw + pix;
            var wi = (ci * ip.kh + ki) * ip.kw + kj;
            let wstep = ip.c * ip.kh * ip.kw;
            for (var oc = 0u; oc < ip.o; oc++) {
                acc += idy[dyi] * iw[wi];
                dyi += ohw;
                wi += wstep;
            }
        }
    }
    idx_out[i] = acc;
}

@group(0) @binding(0) var<storage, read> wx: array<f32>;
@group(0) @binding(1) var<storage, read> wdy: array<f32>;
@group(0) @binding(2) var<storage, read_write> wdw: array<f32>;
@group(0) @binding(3) var<uniform> wp: Params;

@compute @workgroup_size(WG)
fn conv2d_backward_weight(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(local_invocation_index) lid: u32,
    @builtin(num_workgroups) nwg: vec3<u32>,
) {
    let e = wid.x + wid.y * nwg.x;
    let kk = wp.kh * wp.kw;
    let total = wp.o * wp.c * kk;
    // `e` is the same for the whole workgroup, so this return keeps the barriers uniform.
    if (e >= total) {
        return;
    }
    let oc = e / (wp.c * kk);
    let ci = (e / kk) % wp.c;
    let ki = (e % kk) / wp.kw;
    let kj = e % wp.kw;
    let ohw = wp.ho * wp.wo;
    let n = wp.b * ohw;
    var acc = 0.0;
    for (var j = lid; j < n; j += WG) {
        let bi = j / ohw;
        let pix = j % ohw;
        let iy = i32((pix / wp.wo) * wp.stride + ki) - i32(wp.pad);
        let ix = i32((pix % wp.wo) * wp.stride + kj) - i32(wp.pad);
        if (iy >= 0 && ix >= 0 && u32(iy) < wp.h && u32(ix) < wp.w) {
            let xv = wx[((bi * wp.c + ci) * wp.h + u32(iy)) * wp.w + u32(ix)];
            acc += wdy[(bi * wp.o + oc) * ohw + pix] * xv;
        }
    }
    let sum = workgroup_sum(lid, acc);
    if (lid == 0u) {
        wdw[e] = sum;
    }
}
