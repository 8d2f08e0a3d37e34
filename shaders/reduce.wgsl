// Reductions over the middle axis of a tensor viewed as [outer, n, inner] (see ops::reduce).
// Output q = o * inner + i reduces x[o * n * inner + k * inner + i] for k in 0..n; elements whose
// flat index is >= len are skipped (sum_all's first stage cuts a flat array into uneven rows).
// *_group: one workgroup per output, strided loads and a tree reduction in workgroup memory (long
// axes); *_thread: one invocation per output (short axes, many outputs).

struct Params {
    outer: u32,
    n: u32,
    inner: u32,
    len: u32,
    divisor: f32,
}

const WG: u32 = WG_ROW;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> out: array<f32>;
@group(0) @binding(2) var<uniform> p: Params;
// max_*: values at 1, argmax at 2, params at 3.
@group(0) @binding(2) var<storage, read_write> out_idx: array<u32>;
@group(0) @binding(3) var<uniform> pm: Params;

var<workgroup> sval: array<f32, WG>;
var<workgroup> sidx: array<u32, WG>;

// NaN test on the bits: WGSL lets compilers assume `v != v` is false.
fn is_nan(v: f32) -> bool {
    return (bitcast<u32>(v) & 0x7fffffffu) > 0x7f800000u;
}

// Whether (a, ia) is a better maximum than (b, ib): NaN first, then larger, then lower index.
fn better(a: f32, ia: u32, b: f32, ib: u32) -> bool {
    let na = is_nan(a);
    let nb = is_nan(b);
    if (na || nb) {
        return na && (!nb || ia < ib);
    }
    return a > b || (a == b && ia < ib);
}

@compute @workgroup_size(WG_ROW)
fn sum_group(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let q = wid.x + wid.y * nwg.x;
    if (q >= p.outer * p.inner) {
        return;
    }
    let base = (q / p.inner) * p.n * p.inner + q % p.inner;
    var acc = 0.0;
    for (var k = lid; k < p.n; k += WG) {
        let e = base + k * p.inner;
        if (e < p.len) {
            acc += x[e];
        }
    }
    let total = workgroup_sum(lid, acc);
    if (lid == 0u) {
        out[q] = total / p.divisor;
    }
}

@compute @workgroup_size(WG_ROW)
fn sum_thread(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = gid.x + gid.y * nwg.x * WG;
    if (q >= p.outer * p.inner) {
        return;
    }
    let base = (q / p.inner) * p.n * p.inner + q % p.inner;
    var acc = 0.0;
    for (var k = 0u; k < p.n; k++) {
        acc += x[base + k * p.inner];
    }
    out[q] = acc / p.divisor;
}

@compute @workgroup_size(WG_ROW)
fn max_group(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let q = wid.x + wid.y * nwg.x;
    if (q >= pm.outer * pm.inner) {
        return;
    }
    let base = (q / pm.inner) * pm.n * pm.inner + q % pm.inner;
    // Invocations past the axis start from element 0, a real candidate, so they change nothing.
    let first = select(0u, lid, lid < pm.n);
    var best = x[base + first * pm.inner];
    var bi = first;
    for (var k = first + WG; k < pm.n; k += WG) {
        let v = x[base + k * pm.inner];
        if (better(v, k, best, bi)) {
            best = v;
            bi = k;
        }
    }
    sval[lid] = best;
    sidx[lid] = bi;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s && better(sval[lid + s], sidx[lid + s], sval[lid], sidx[lid])) {
            sval[lid] = sval[lid + s];
            sidx[lid] = sidx[lid + s];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        out[q] = sval[0];
        out_idx[q] = sidx[0];
    }
}

@compute @workgroup_size(WG_ROW)
fn max_thread(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = gid.x + gid.y * nwg.x * WG;
    if (q >= pm.outer * pm.inner) {
        return;
    }
    let base = (q / pm.inner) * pm.n * pm.inner + q % pm.inner;
    var best = x[base];
    var bi = 0u;
    for (var k = 1u; k < pm.n; k++) {
        let v = x[base + k * pm.inner];
        if (better(v, k, best, bi)) {
            best = v;
            bi = k;
        }
    }
    out[q] = best;
    out_idx[q] = bi;
}
