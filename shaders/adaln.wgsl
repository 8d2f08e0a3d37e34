// AdaLN modulation and the gated residual (see ops::adaln).
// adaln_rows: one workgroup per row of x [B, L, D]; y = LN(x) * (1 + scale[b]) + shift[b], the
// layer norm without affine, statistics by row_stats (shaders/common/row_stats.wgsl).
// gated_residual: one invocation per element; out = x + gate[b] * y.

struct Params {
    rows: u32,
    d: u32,
    l: u32,
    eps: f32,
    numel: u32,
}

const WG: u32 = WG_ROW;

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> bvec: array<f32>;   // shift | gate
@group(0) @binding(2) var<storage, read> c: array<f32>;      // scale | y
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(4) var<uniform> p: Params;

@compute @workgroup_size(WG_ROW)
fn adaln_rows(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let row = wid.x + wid.y * nwg.x;
    if (row >= p.rows) {
        return;
    }
    let base = row * p.d;
    let bd = (row / p.l) * p.d;
    let st = row_stats(lid, base, p.d, p.eps, false);
    let c0 = st.x;
    let m = st.y;
    let rstd = st.z;
    for (var j = lid; j < p.d; j += WG) {
        out[base + j] = ((x[base + j] - c0) - m) * rstd * (1.0 + c[bd + j]) + bvec[bd + j];
    }
}

@compute @workgroup_size(WG_1D)
fn gated_residual(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let q = gid.x + gid.y * nwg.x * WG_1D;
    if (q >= p.numel) {
        return;
    }
    let j = q % p.d;
    let b = q / (p.l * p.d);
    out[q] = x[q] + bvec[b * p.d + j] * c[q];
}
