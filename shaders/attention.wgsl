// Fused scaled dot-product attention with an online softmax (flash-attention style).
// CPU twin: src/backend/cpu/attention/ (fused.rs). out[bh, i] = sum_j softmax_j(q_i.k_j / sqrt(D)) v_j over
// kept keys j (mask[i, j] != 0 when a mask is bound); a row with no kept key is all zeros.
// One thread owns one query row (its scaled q and its output accumulator live in registers);
// a workgroup of BR rows walks S in tiles of BC keys staged in workgroup memory, keeping a
// running max and running sum, so the L x S score matrix never exists. D <= DMAX.
// `Params`: shaders/common/attn_params.wgsl.

@group(0) @binding(0) var<storage, read> q: array<f32>;
@group(0) @binding(1) var<storage, read> k: array<f32>;
@group(0) @binding(2) var<storage, read> v: array<f32>;
@group(0) @binding(3) var<storage, read> mask: array<u32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
@group(0) @binding(5) var<uniform> p: Params;

const BR: u32 = ATTN_ROWS;
const BC: u32 = 16u;
const DMAX: u32 = ATTN_MAX_HEAD_DIM;

// [BC][d4] vec4s: a tile of keys / values with D padded to whole vec4s. Workgroup memory starts
// zeroed and the padding lanes are never written, so they stay 0 and drop out of the dots.
var<workgroup> Ks: array<vec4<f32>, 512>;
var<workgroup> Vs: array<vec4<f32>, 512>;

@compute @workgroup_size(BR, 1, 1)
fn attention(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let bh = wid.y + p.bh0;
    let row = wid.x * BR + lid.x;
    let valid = row < p.l;
    let d = p.d;
    let d4 = (d + 3u) / 4u;

    // This thread's scaled query row and output accumulator, D padded with zeros to vec4s.
    var qr: array<vec4<f32>, 32>;
    var o: array<vec4<f32>, 32>;
    let q_base = (bh * p.l + row) * d;
    for (var c4 = 0u; c4 < d4; c4++) {
        var x = vec4<f32>(0.0);
        if (valid) {
            for (var t = 0u; t < 4u; t++) {
                let c = c4 * 4u + t;
                if (c < d) {
                    x[t] = q[q_base + c] * p.scale;
                }
            }
        }
        qr[c4] = x;
        o[c4] = vec4<f32>(0.0);
    }
    var m = NEG_BIG;
    var lsum = 0.0;
    let kv_base = bh * p.s * d;

    for (var s0 = 0u; s0 < p.s; s0 += BC) {
        let nk = min(BC, p.s - s0);
        for (var e = lid.x; e < nk * d; e += BR) {
            let g = kv_base + s0 * d + e;
            let j = e / d;
            let c = e - j * d;
            let w = j * d4 + c / 4u;
            Ks[w][c % 4u] = k[g];
            Vs[w][c % 4u] = v[g];
        }
        workgroupBarrier();

        // Scores of this tile, which keys are kept (bit j), and the tile max.
        var sc: array<f32, 16>;
        var keep = 0u;
        var tmax = NEG_BIG;
        for (var j = 0u; j < nk; j++) {
            var kept = valid;
            if (valid && p.has_mask != 0u) {
                kept = mask[row * p.s + s0 + j] != 0u;
            }
            var acc = 0.0;
            if (kept) {
                for (var c4 = 0u; c4 < d4; c4++) {
                    acc += dot(qr[c4], Ks[j * d4 + c4]);
                }
                keep |= 1u << j;
                tmax = max(tmax, acc);
            }
            sc[j] = acc;
        }

        if (keep != 0u) {
            let m_new = max(m, tmax);
            // Rescale what was accumulated under the old max (nothing yet when m is NEG_BIG).
            let corr = select(exp(m - m_new), 0.0, m == NEG_BIG);
            lsum *= corr;
            for (var c4 = 0u; c4 < d4; c4++) {
                o[c4] *= corr;
            }
            for (var j = 0u; j < nk; j++) {
                if ((keep & (1u << j)) != 0u) {
                    let pj = exp(sc[j] - m_new);
                    lsum += pj;
                    for (var c4 = 0u; c4 < d4; c4++) {
                        o[c4] = fma(vec4<f32>(pj), Vs[j * d4 + c4], o[c4]);
                    }
                }
            }
            m = m_new;
        }
        workgroupBarrier();
    }

    if (valid) {
        var inv = 0.0;
        if (lsum > 0.0) {
            inv = 1.0 / lsum;
        }
        for (var c = 0u; c < d; c++) {
            out[q_base + c] = o[c / 4u][c % 4u] * inv;
        }
    }
}
