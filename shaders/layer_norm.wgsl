// Layer norm and RMS norm over the last axis (see ops::layer_norm): one workgroup per row of
// length d. Statistics take two passes over the row (mean, then mean of squared deviations; the
// row stays in cache), both over x shifted by its first element as on the CPU.
// flags: bit 0 = weight given, bit 1 = bias given, bit 2 = RMS norm. An absent weight or bias is
// bound to the context's placeholder buffer; the flags keep it from being read.

// Params (rows, d, eps, flags) and WG: shaders/common/norm_params.wgsl.

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> w: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<uniform> p: Params;

@compute @workgroup_size(WG_ROW)
fn layer_norm_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.d;
    let rms = (p.flags & 4u) != 0u;
    let st = row_stats(lid, base, p.d, p.eps, rms);
    let c0 = st.x;
    let m = st.y;
    let rstd = st.z;
    let has_w = (p.flags & 1u) != 0u;
    let has_b = (p.flags & 2u) != 0u && !rms;
    for (var j = lid; j < p.d; j += WG) {
        var v = ((x[base + j] - c0) - m) * rstd;
        if (has_w) {
            v *= w[j];
        }
        if (has_b) {
            v += b[j];
        }
        y[base + j] = v;
    }
}
