// Backward of the normalisation itself (shared by layer_norm, rms_norm and adaln): given x and
// g = dL/dxhat for rows of length d, writes dx. The statistics are recomputed from x, as the
// forward computes them (shift by the row's first element, two passes).
//   layer norm: dx = rstd * (g - mean(g) - xhat * mean(g * xhat))
//   RMS norm:   dx = rstd * (g - xhat * mean(g * xhat))          (xhat = x * rstd)
// CPU twin: cpu::layer_norm::normalize_backward. flags: bit 2 = RMS norm.

// Params (rows, d, eps, flags) and WG: shaders/common/norm_params.wgsl.

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> g: array<f32>;
@group(0) @binding(2) var<storage, read_write> dx: array<f32>;
@group(0) @binding(3) var<uniform> p: Params;

@compute @workgroup_size(WG_ROW)
fn layer_norm_backward_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                            @builtin(local_invocation_index) lid: u32) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.d;
    let inv_d = 1.0 / f32(p.d);
    let rms = (p.flags & 4u) != 0u;
    let st = row_stats(lid, base, p.d, p.eps, rms);
    let c0 = st.x;
    let m = st.y;
    let rstd = st.z;
    var sg = 0.0;
    var sgx = 0.0;
    for (var j = lid; j < p.d; j += WG) {
        let xh = ((x[base + j] - c0) - m) * rstd;
        sg += g[base + j];
        sgx += g[base + j] * xh;
    }
    var mg = workgroup_sum(lid, sg) * inv_d;
    let mgx = workgroup_sum(lid, sgx) * inv_d;
    if (rms) {
        mg = 0.0;
    }
    for (var j = lid; j < p.d; j += WG) {
        let xh = ((x[base + j] - c0) - m) * rstd;
        dx[base + j] = rstd * (g[base + j] - mg - xh * mgx);
    }
}
