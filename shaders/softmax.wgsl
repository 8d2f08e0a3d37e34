// Softmax / log-softmax over the last axis (see ops::softmax): one workgroup per row of length d,
// strided loads, workgroup tree reductions for the row max and the sum of exponentials.

struct Params {
    rows: u32,
    d: u32,
    log: u32,
}

const WG: u32 = WG_ROW;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;
@group(0) @binding(2) var<uniform> p: Params;

@compute @workgroup_size(WG_ROW)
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
    m = workgroup_max(lid, m);
    var s = 0.0;
    for (var j = lid; j < p.d; j += WG) {
        s += exp(x[base + j] - m);
    }
    s = workgroup_sum(lid, s);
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
