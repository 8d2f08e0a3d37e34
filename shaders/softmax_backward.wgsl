// Backward of softmax / log-softmax over the last axis (see ops::softmax), from the forward
// output y and the upstream gradient g, one workgroup per row of length d:
//   softmax:      dx = y * (g - sum_j g_j y_j)
//   log_softmax:  dx = g - exp(y) * sum_j g_j
// CPU twin: src/backend/cpu/softmax.rs (softmax_backward).

struct Params {
    rows: u32,
    d: u32,
    log: u32,
}

const WG: u32 = WG_ROW;

@group(0) @binding(0) var<storage, read> y: array<f32>;
@group(0) @binding(1) var<storage, read> g: array<f32>;
@group(0) @binding(2) var<storage, read_write> dx: array<f32>;
@group(0) @binding(3) var<uniform> p: Params;

@compute @workgroup_size(WG_ROW)
fn softmax_backward_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                         @builtin(local_invocation_index) lid: u32) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.d;
    let log_sm = p.log != 0u;
    var s = 0.0;
    for (var j = lid; j < p.d; j += WG) {
        s += select(g[base + j] * y[base + j], g[base + j], log_sm);
    }
    s = workgroup_sum(lid, s);
    for (var j = lid; j < p.d; j += WG) {
        let yj = y[base + j];
        let gj = g[base + j];
        dx[base + j] = select(yj * (gj - s), gj - exp(yj) * s, log_sm);
    }
}
