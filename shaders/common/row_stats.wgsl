// Row statistics of a normalisation (layer norm, RMS norm, AdaLN; forward and backward), joined in
// front of a family's source (src/backend/gpu/prelude.rs) together with reduce.wgsl. The family
// declares `x: array<f32>`, the rows, and `const WG`; every invocation of the workgroup calls this
// in uniform control flow. Two passes over the row (it stays in cache), both over x shifted by its
// first element c0, as on the CPU (cpu::layer_norm), so a row with a large mean keeps its digits;
// RMS norm uses no shift and no mean. Returns (c0, m, rstd): xhat_j = ((x[base + j] - c0) - m) * rstd,
// the mean c0 + m is never formed.
fn row_stats(lid: u32, base: u32, d: u32, eps: f32, rms: bool) -> vec3<f32> {
    let inv_d = 1.0 / f32(d);
    var c0 = 0.0;
    var m = 0.0;
    if (!rms) {
        c0 = x[base];
        var s = 0.0;
        for (var j = lid; j < d; j += WG) {
            s += x[base + j] - c0;
        }
        m = workgroup_sum(lid, s) * inv_d;
    }
    var s2 = 0.0;
    for (var j = lid; j < d; j += WG) {
        let v = (x[base + j] - c0) - m;
        s2 += v * v;
    }
    let rstd = inverseSqrt(workgroup_sum(lid, s2) * inv_d + eps);
    return vec3<f32>(c0, m, rstd);
}
