// Softmax / log-softmax over the last axis (see ops::softmax): one workgroup per row of length d,
// strided loads, workgroup tree reductions for the row max and the sum of exponentials.

struct Params {
    rows: u32,
    d: u32,
    log: u32,
}

const WG: u32 = 128u;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;
@group(0) @binding(2) var<uniform> p: Params;

var<workgroup> red: array<f32, WG>;

fn reduce_max(lid: u32, v: f32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            red[lid] = max(red[lid], red[lid + s]);
        }
        workgroupBarrier();
    }
    let r = red[0];
    // everyone reads red[0] before the next reduction overwrites it
    workgroupBarrier();
    return r;
}

fn reduce_sum(lid: u32, v: f32) -> f32 {
    red[lid] = v;
    workgroupBarrier();
    for (var s = WG / 2u; s > 0u; s >>= 1u) {
        if (lid < s) {
            red[lid] += red[lid + s];
        }
        workgroupBarrier();
    }
    let r = red[0];
    workgroupBarrier();
    return r;
}

@compute @workgroup_size(128)
fn softmax_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.d;
    // -inf without a const-expression (WGSL rejects non-finite constants)
    var m = bitcast<f32>(0xff800000u | (p.rows & 0u));
    for (var j = lid; j < p.d; j += WG) {
        m = max(m, x[base + j]);
    }
    m = reduce_max(lid, m);
    var s = 0.0;
    for (var j = lid; j < p.d; j += WG) {
        s += exp(x[base + j] - m);
    }
    s = reduce_sum(lid, s);
    if (p.log != 0u) {
        let lse = m + log(s);
        for (var j = lid; j < p.d; j += WG) {
            y[base + j] = x[base + j] - lse;
        }
    } else {
        let inv = 1.0 / s;
        for (var j = lid; j < p.d; j += WG) {
            y[base + j] = exp(x[base + j] - m) * inv;
        }
    }
}
