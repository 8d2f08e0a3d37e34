// Backward of shaders/attention.wgsl (FlashAttention-2 style: P is recomputed from q, k and the
// row log-sum-exp; no L x S matrix is stored, no float atomics). CPU twin:
// attention_backward in src/backend/cpu/attention/backward.rs. Three passes:
//   attention_backward_stats: per query row i, lse_i = log sum_j exp(s_ij) over kept keys
//     (NEG_BIG when none is kept: that row's P is 0) and delta_i = dO_i . O_i.
//   attention_backward_dkdv: one thread per key j loops over query tiles:
//     dV_j = sum_i P_ij dO_i, dK_j = scale sum_i dS_ij q_i, dS_ij = P_ij (dO_i . v_j - delta_i).
//   attention_backward_dq: one thread per query row loops over key tiles: dQ_i = scale sum_j dS_ij k_j.
// s_ij = scale q_i . k_j, scale = 1 / sqrt(D); D <= DMAX; D is padded to vec4s with zeros.
// `Params`: shaders/common/attn_params.wgsl.

const WG: u32 = ATTN_BW_ROWS;
const T: u32 = 16u;      // rows (keys or queries) per workgroup-memory tile
const DMAX4: u32 = ATTN_MAX_HEAD_DIM / 4u;

// Two tiles of T rows x DMAX4 vec4s, staged per loop step. Padding lanes are written as 0.
var<workgroup> ta: array<vec4<f32>, 512>;
var<workgroup> tb: array<vec4<f32>, 512>;
var<workgroup> tlse: array<f32, 16>;
var<workgroup> tdelta: array<f32, 16>;

// ---- attention_backward_stats: q, k, mask, o, dout -> stats [bh, L, 2] (lse, delta)
@group(0) @binding(0) var<storage, read> sq: array<f32>;
@group(0) @binding(1) var<storage, read> sk: array<f32>;
@group(0) @binding(2) var<storage, read> smask: array<u32>;
@group(0) @binding(3) var<storage, read> so: array<f32>;
@group(0) @binding(4) var<storage, read> sdo: array<f32>;
@group(0) @binding(5) var<storage, read_write> sstats: array<f32>;
@group(0) @binding(6) var<uniform> ps: Params;

@compute @workgroup_size(WG, 1, 1)
fn attention_backward_stats(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let bh = wid.y + ps.bh0;
    let row = wid.x * WG + lid.x;
    let valid = row < ps.l;
    let d = ps.d;
    let d4 = (d + 3u) / 4u;
    var qr: array<vec4<f32>, 32>;
    let q_base = (bh * ps.l + row) * d;
    var delta = 0.0;
    for (var c4 = 0u; c4 < d4; c4++) {
        var x = vec4<f32>(0.0);
        if (valid) {
            for (var t = 0u; t < 4u; t++) {
                let c = c4 * 4u + t;
                if (c < d) {
                    x[t] = sq[q_base + c] * ps.scale;
                    delta += sdo[q_base + c] * so[q_base + c];
                }
            }
        }
        qr[c4] = x;
    }
    var m = NEG_BIG;
    var lsum = 0.0;
    let kv_base = bh * ps.s * d;
    for (var s0 = 0u; s0 < ps.s; s0 += T) {
        let nk = min(T, ps.s - s0);
        for (var e = lid.x; e < T * d4 * 4u; e += WG) {
            let j = e / (d4 * 4u);
            let c = e - j * d4 * 4u;
            var x = 0.0;
            if (j < nk && c < d) {
                x = sk[kv_base + (s0 + j) * d + c];
            }
            ta[j * d4 + c / 4u][c % 4u] = x;
        }
        workgroupBarrier();
        for (var j = 0u; j < nk; j++) {
            var kept = valid;
            if (valid && ps.has_mask != 0u) {
                kept = smask[row * ps.s + s0 + j] != 0u;
            }
            if (kept) {
                var acc = 0.0;
                for (var c4 = 0u; c4 < d4; c4++) {
                    acc += dot(qr[c4], ta[j * d4 + c4]);
                }
                let m_new = max(m, acc);
                lsum = lsum * exp(m - m_new) + exp(acc - m_new);
                m = m_new;
            }
        }
        workgroupBarrier();
    }
    if (valid) {
        var lse = NEG_BIG;
        if (lsum > 0.0) {
            lse = m + log(lsum);
        }
        sstats[(bh * ps.l + row) * 2u] = lse;
        sstats[(bh * ps.l + row) * 2u + 1u] = delta;
    }
}

// ---- attention_backward_dkdv: q, k, v, mask, dout, stats -> dk, dv [bh, S, D]
@group(0) @binding(0) var<storage, read> kq: array<f32>;
@group(0) @binding(1) var<storage, read> kk: array<f32>;
@group(0) @binding(2) var<storage, read> kv: array<f32>;
@group(0) @binding(3) var<storage, read> kmask: array<u32>;
@group(0) @binding(4) var<storage, read> kdo: array<f32>;
@group(0) @binding(5) var<storage, read> kstats: array<f32>;
@group(0) @binding(6) var<storage, read_write> kdk: array<f32>;
@group(0) @binding(7) var<storage, read_write> kdv: array<f32>;
@group(0) @binding(8) var<uniform> pk: Params;

@compute @workgroup_size(WG, 1, 1)
fn attention_backward_dkdv(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let bh = wid.y + pk.bh0;
    let key = wid.x * WG + lid.x;
    let valid = key < pk.s;
    let d = pk.d;
    let d4 = (d + 3u) / 4u;
    var kr: array<vec4<f32>, 32>;
    var vr: array<vec4<f32>, 32>;
    var dk: array<vec4<f32>, 32>;
    var dv: array<vec4<f32>, 32>;
    let k_base = (bh * pk.s + key) * d;
    for (var c4 = 0u; c4 < d4; c4++) {
        var x = vec4<f32>(0.0);
        var y = vec4<f32>(0.0);
        if (valid) {
            for (var t = 0u; t < 4u; t++) {
                let c = c4 * 4u + t;
                if (c < d) {
                    x[t] = kk[k_base + c] * pk.scale;
                    y[t] = kv[k_base + c];
                }
            }
        }
        kr[c4] = x;
        vr[c4] = y;
        dk[c4] = vec4<f32>(0.0);
        dv[c4] = vec4<f32>(0.0);
    }
    let q_base = bh * pk.l * d;
    for (var i0 = 0u; i0 < pk.l; i0 += T) {
        let nq = min(T, pk.l - i0);
        for (var e = lid.x; e < T * d4 * 4u; e += WG) {
            let i = e / (d4 * 4u);
            let c = e - i * d4 * 4u;
            var x = 0.0;
            var y = 0.0;
            if (i < nq && c < d) {
                x = kq[q_base + (i0 + i) * d + c];
                y = kdo[q_base + (i0 + i) * d + c];
            }
            ta[i * d4 + c / 4u][c % 4u] = x;
            tb[i * d4 + c / 4u][c % 4u] = y;
        }
        if (lid.x < nq) {
            tlse[lid.x] = kstats[(bh * pk.l + i0 + lid.x) * 2u];
            tdelta[lid.x] = kstats[(bh * pk.l + i0 + lid.x) * 2u + 1u];
        }
        workgroupBarrier();
        for (var i = 0u; i < nq; i++) {
            var kept = valid && tlse[i] != NEG_BIG;
            if (kept && pk.has_mask != 0u) {
                kept = kmask[(i0 + i) * pk.s + key] != 0u;
            }
            if (kept) {
                var sc = 0.0;
                var dp = 0.0;
                for (var c4 = 0u; c4 < d4; c4++) {
                    sc += dot(ta[i * d4 + c4], kr[c4]);
                    dp += dot(tb[i * d4 + c4], vr[c4]);
                }
                let pij = exp(sc - tlse[i]);
                let ds = pij * (dp - tdelta[i]);
                for (var c4 = 0u; c4 < d4; c4++) {
                    dv[c4] = fma(vec4<f32>(pij), tb[i * d4 + c4], dv[c4]);
                    dk[c4] = fma(vec4<f32>(ds), ta[i * d4 + c4], dk[c4]);
                }
            }
        }
        workgroupBarrier();
    }
    if (valid) {
        for (var c = 0u; c < d; c++) {
            kdk[k_base + c] = dk[c / 4u][c % 4u] * pk.scale;
            kdv[k_base + c] = dv[c / 4u][c % 4u];
        }
    }
}

// ---- attention_backward_dq: q, k, v, mask, dout, stats -> dq [bh, L, D]
@group(0) @binding(0) var<storage, read> qq: array<f32>;
@group(0) @binding(1) var<storage, read> qk: array<f32>;
@group(0) @binding(2) var<storage, read> qv: array<f32>;
@group(0) @binding(3) var<storage, read> qmask: array<u32>;
@group(0) @binding(4) var<storage, read> qdo: array<f32>;
@group(0) @binding(5) var<storage, read> qstats: array<f32>;
@group(0) @binding(6) var<storage, read_write> qdq: array<f32>;
@group(0) @binding(7) var<uniform> pq: Params;

@compute @workgroup_size(WG, 1, 1)
fn attention_backward_dq(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let bh = wid.y + pq.bh0;
    let row = wid.x * WG + lid.x;
    let valid = row < pq.l;
    let d = pq.d;
    let d4 = (d + 3u) / 4u;
    var qr: array<vec4<f32>, 32>;
    var dor: array<vec4<f32>, 32>;
    var dq: array<vec4<f32>, 32>;
    let q_base = (bh * pq.l + row) * d;
    var lse = NEG_BIG;
    var delta = 0.0;
    if (valid) {
        lse = qstats[(bh * pq.l + row) * 2u];
        delta = qstats[(bh * pq.l + row) * 2u + 1u];
    }
    for (var c4 = 0u; c4 < d4; c4++) {
        var x = vec4<f32>(0.0);
        var y = vec4<f32>(0.0);
        if (valid) {
            for (var t = 0u; t < 4u; t++) {
                let c = c4 * 4u + t;
                if (c < d) {
                    x[t] = qq[q_base + c] * pq.scale;
                    y[t] = qdo[q_base + c];
                }
            }
        }
        qr[c4] = x;
        dor[c4] = y;
        dq[c4] = vec4<f32>(0.0);
    }
    let live = valid && lse != NEG_BIG;
    let kv_base = bh * pq.s * d;
    for (var s0 = 0u; s0 < pq.s; s0 += T) {
        let nk = min(T, pq.s - s0);
        for (var e = lid.x; e < T * d4 * 4u; e += WG) {
            let j = e / (d4 * 4u);
            let c = e - j * d4 * 4u;
            var x = 0.0;
            var y = 0.0;
            if (j < nk && c < d) {
                x = qk[kv_base + (s0 + j) * d + c];
                y = qv[kv_base + (s0 + j) * d + c];
            }
            ta[j * d4 + c / 4u][c % 4u] = x;
            tb[j * d4 + c / 4u][c % 4u] = y;
        }
        workgroupBarrier();
        for (var j = 0u; j < nk; j++) {
            var kept = live;
            if (kept && pq.has_mask != 0u) {
                kept = qmask[row * pq.s + s0 + j] != 0u;
            }
            if (kept) {
                var sc = 0.0;
                var dp = 0.0;
                for (var c4 = 0u; c4 < d4; c4++) {
                    sc += dot(qr[c4], ta[j * d4 + c4]);
                    dp += dot(dor[c4], tb[j * d4 + c4]);
                }
                let ds = exp(sc - lse) * (dp - delta);
                for (var c4 = 0u; c4 < d4; c4++) {
                    dq[c4] = fma(vec4<f32>(ds), ta[j * d4 + c4], dq[c4]);
                }
            }
        }
        workgroupBarrier();
    }
    if (valid) {
        for (var c = 0u; c < d; c++) {
            qdq[q_base + c] = dq[c / 4u][c % 4u] * pq.scale;
        }
    }
}
