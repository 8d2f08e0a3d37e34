//! Backward of the CPU attention (FlashAttention-2 style: P recomputed per block of query rows).
//! GPU twin: `shaders/attention_backward.wgsl`.

#[cfg(target_arch = "x86_64")]
use super::fused;
use super::softmax::softmax_rows;
use crate::backend::cpu::matmul::sgemm_strided;
use crate::backend::desc::AttnShape;
use rayon::prelude::*;

/// Query rows per backward block: the recomputed [rows, S] score and dP strips (2 x 64 x 267
/// floats at the paper's size, ~140 KB) stay in L2 between the five GEMMs that use them.
const BW_ROWS: usize = 64;

/// Backward of [`attention`] (FlashAttention-2 style, nothing saved but the inputs and `o`):
/// per (b, h) and block of query rows, P is recomputed from q and k (same masking: masked
/// entries and fully masked rows have P = 0), then dV += P^T dO, dP = dO V^T,
/// dS = P * (dP - rowsum(dO * O)), dQ = dS K / sqrt(D), dK += dS^T Q / sqrt(D).
/// `o` is the forward output, `d_o` its gradient; `dq` is [bh, L, D], `dk` and `dv` [bh, S, D]
/// (all overwritten). Heads run in parallel; with fewer heads than threads the rows of a head
/// are split into chunks whose dK / dV partials are summed in chunk order (deterministic).
#[allow(clippy::too_many_arguments)]
pub fn attention_backward(
    sh: &AttnShape,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    mask: Option<&[u32]>,
    o: &[f32],
    d_o: &[f32],
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
) {
    let AttnShape { bh, l, s, d } = *sh;
    assert_eq!(q.len(), bh * l * d, "attention_backward: q length");
    assert_eq!(k.len(), bh * s * d, "attention_backward: k length");
    assert_eq!(v.len(), bh * s * d, "attention_backward: v length");
    assert!(o.len() == bh * l * d && d_o.len() == bh * l * d && dq.len() == bh * l * d, "attention_backward: o / dO / dQ length");
    assert!(dk.len() == bh * s * d && dv.len() == bh * s * d, "attention_backward: dK / dV length");
    if let Some(m) = mask {
        assert_eq!(m.len(), l * s, "attention_backward: mask length");
    }
    let threads = rayon::current_num_threads();
    // Chunks of query rows per head: one when the heads alone fill the threads.
    let want = if bh >= 2 * threads { 1 } else { (2 * threads).div_ceil(bh) };
    backward_chunked(sh, q, k, v, mask, o, d_o, dq, dk, dv, want, true);
}

/// [`attention_backward`] with up to `want` row chunks per head (at least 8 rows each); `fast`
/// allows the AVX2 path (taken when D % 8 == 0 and the CPU has AVX2 + FMA).
#[allow(clippy::too_many_arguments)]
pub(super) fn backward_chunked(
    sh: &AttnShape,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    mask: Option<&[u32]>,
    o: &[f32],
    d_o: &[f32],
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
    want: usize,
    fast: bool,
) {
    let AttnShape { bh, l, s, d } = *sh;
    dq.fill(0.0);
    dk.fill(0.0);
    dv.fill(0.0);
    if bh * l * s * d == 0 {
        return;
    }
    let scale = 1.0 / (d as f32).sqrt();
    #[cfg(target_arch = "x86_64")]
    let fast = fast && d.is_multiple_of(8) && crate::backend::cpu::has_avx2_fma();
    let rpc = l.div_ceil(want.min(l.div_ceil(8)).max(1));
    let nc = l.div_ceil(rpc);
    let task = |z: usize, r0: usize, dq: &mut [f32], dk: &mut [f32], dv: &mut [f32], bufs: &mut [Vec<f32>; 5]| {
        let rows = dq.len() / d;
        let (qh, kh, vh) = (&q[z * l * d..(z + 1) * l * d], &k[z * s * d..(z + 1) * s * d], &v[z * s * d..(z + 1) * s * d]);
        let base = z * l * d + r0 * d;
        let mrows = mask.map(|m| &m[r0 * s..(r0 + rows) * s]);
        let (qr, or, dor) = (&qh[r0 * d..(r0 + rows) * d], &o[base..base + rows * d], &d_o[base..base + rows * d]);
        #[cfg(target_arch = "x86_64")]
        if fast {
            fused::rows_backward(s, d, scale, qr, kh, vh, mrows, or, dor, dq, dk, dv, bufs);
            return;
        }
        let _ = fast;
        head_rows_backward(s, d, scale, qr, kh, vh, mrows, or, dor, dq, dk, dv, bufs);
    };
    let init = || std::array::from_fn::<Vec<f32>, 5, _>(|_| Vec::new());
    if nc == 1 {
        dq.par_chunks_mut(l * d)
            .zip(dk.par_chunks_mut(s * d).zip(dv.par_chunks_mut(s * d)))
            .enumerate()
            .for_each_init(init, |bufs, (z, (dqh, (dkh, dvh)))| task(z, 0, dqh, dkh, dvh, bufs));
        return;
    }
    let mut dkp = vec![0f32; bh * nc * s * d];
    let mut dvp = vec![0f32; bh * nc * s * d];
    // Row chunks within each head (nc = ceil(L / rpc) of them), each with its own dK / dV partial.
    dq.par_chunks_mut(l * d).zip(dkp.par_chunks_mut(nc * s * d).zip(dvp.par_chunks_mut(nc * s * d))).enumerate().for_each(
        |(z, (dqh, (dkh, dvh)))| {
            dqh.par_chunks_mut(rpc * d)
                .zip(dkh.par_chunks_mut(s * d).zip(dvh.par_chunks_mut(s * d)))
                .enumerate()
                .for_each_init(init, |bufs, (c, (dqc, (dkc, dvc)))| task(z, c * rpc, dqc, dkc, dvc, bufs));
        },
    );
    let sum = |dst: &mut [f32], parts: &[f32]| {
        for (c, part) in parts.chunks_exact(s * d).enumerate() {
            if c == 0 {
                dst.copy_from_slice(part);
            } else {
                dst.iter_mut().zip(part).for_each(|(a, &b)| *a += b);
            }
        }
    };
    dk.par_chunks_mut(s * d).zip(dkp.par_chunks(nc * s * d)).for_each(|(dst, parts)| sum(dst, parts));
    dv.par_chunks_mut(s * d).zip(dvp.par_chunks(nc * s * d)).for_each(|(dst, parts)| sum(dst, parts));
}

/// Rows `q` ([rows, D]) of one head against all its keys: writes their dQ, adds their share of
/// dK and dV ([S, D]). `bufs` is per-thread scratch (scores / P, dP / dS, row sums).
#[allow(clippy::too_many_arguments)]
fn head_rows_backward(
    s: usize,
    d: usize,
    scale: f32,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    mask: Option<&[u32]>,
    o: &[f32],
    d_o: &[f32],
    dq: &mut [f32],
    dk: &mut [f32],
    dv: &mut [f32],
    bufs: &mut [Vec<f32>; 5],
) {
    let rows_all = q.len() / d;
    let [p, ds, sums, ..] = bufs;
    p.resize(BW_ROWS * s, 0.0);
    ds.resize(BW_ROWS * s, 0.0);
    sums.resize(BW_ROWS, 0.0);
    let mut i0 = 0;
    while i0 < rows_all {
        let r = (rows_all - i0).min(BW_ROWS);
        let (qb, ob, dob) = (&q[i0 * d..(i0 + r) * d], &o[i0 * d..(i0 + r) * d], &d_o[i0 * d..(i0 + r) * d]);
        let (p, ds) = (&mut p[..r * s], &mut ds[..r * s]);
        // P: the forward's softmax, recomputed (unnormalised, then scaled by 1 / row sum).
        sgemm_strided(r, d, s, scale, qb, d, 1, k, 1, d, 0.0, p, s);
        softmax_rows(p, s, mask.map(|m| &m[i0 * s..(i0 + r) * s]), &mut sums[..r]);
        for (row, &sum) in p.chunks_exact_mut(s).zip(sums.iter()) {
            let inv = if sum > 0.0 { 1.0 / sum } else { 0.0 };
            row.iter_mut().for_each(|x| *x *= inv);
        }
        // dV += P^T dO (P^T read through strides).
        sgemm_strided(s, r, d, 1.0, p, 1, s, dob, d, 1, 1.0, dv, d);
        // dP = dO V^T, then dS = P (dP - delta) in place, delta_i = dO_i . O_i.
        sgemm_strided(r, d, s, 1.0, dob, d, 1, v, 1, d, 0.0, ds, s);
        for ((dsr, pr), (dor, or)) in ds.chunks_exact_mut(s).zip(p.chunks_exact(s)).zip(dob.chunks_exact(d).zip(ob.chunks_exact(d))) {
            let delta: f32 = dor.iter().zip(or).map(|(a, b)| a * b).sum();
            dsr.iter_mut().zip(pr).for_each(|(x, &pp)| *x = pp * (*x - delta));
        }
        // dQ = scale dS K; dK += scale dS^T Q.
        sgemm_strided(r, s, d, scale, ds, s, 1, k, d, 1, 0.0, &mut dq[i0 * d..(i0 + r) * d], d);
        sgemm_strided(s, r, d, scale, ds, 1, s, qb, d, 1, 1.0, dk, d);
        i0 += r;
    }
}
