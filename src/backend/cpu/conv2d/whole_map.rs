//! Whole-map convolutions: stride-1 convs on maps so small that every input pixel lies in every
//! output pixel's window (the tiny preset's last ResNet stage, 3x3 convs with padding 1 on 2x2
//! maps). Such a conv is one dense linear map from an image's `C * H * W` values to its
//! `O * Ho * Wo` outputs, so in NCHW, where both are contiguous rows, the batch is a single GEMM
//! `y [B, O Ho Wo] = x [B, C H W] * Wt [C H W, O Ho Wo]`, with `Wt` assembled from the kernel taps
//! and no im2col, Winograd transform or scatter. On a 2x2 map with a 3x3 kernel it multiplies
//! 4 of every 9 im2col products (the same count as Winograd F(2x2, 3x3)) in one GEMM of depth
//! `4 C` instead of Winograd's 16 of depth `C`. The input gradient reads `Wt` transposed and the
//! weight gradient is the GEMM `x^T dy` folded back onto the taps.

use crate::backend::cpu::alloc::{assume_init, uninit_output};
use crate::backend::cpu::sgemm::sgemm;
use crate::backend::desc::Conv2dGeom;

/// Whether `g` is a whole-map conv: stride 1 and, along both axes, every (output, input) pixel
/// pair inside the kernel (`padding >= out - 1` and `in + padding <= kernel`).
pub fn is_whole_map(g: &Conv2dGeom) -> bool {
    g.stride == 1 && g.padding + 1 >= g.ho && g.padding + 1 >= g.wo && g.h + g.padding <= g.kh && g.w + g.padding <= g.kw && g.ho * g.wo > 0
}

/// The kernel tap `(ki, kj)` flattened, that joins input pixel `p` to output pixel `q`.
#[inline]
fn tap(g: &Conv2dGeom, q: usize, p: usize) -> usize {
    let (oy, ox, iy, ix) = (q / g.wo, q % g.wo, p / g.w, p % g.w);
    (iy + g.padding - oy) * g.kw + (ix + g.padding - ox)
}

/// `Wt [(c, p), (o, q)] = w[o, c, tap(q, p)]`, row-major `[C H W, O Ho Wo]`: for each (o, c), its
/// contiguous taps are read once and written as `H W` runs of `Ho Wo` consecutive floats.
fn dense_weight(weight: &[f32], g: &Conv2dGeom) -> Vec<f32> {
    let (pi, po, kk) = (g.h * g.w, g.ho * g.wo, g.kh * g.kw);
    let taps: Vec<usize> = (0..pi).flat_map(|p| (0..po).map(move |q| (p, q))).map(|(p, q)| tap(g, q, p)).collect();
    let n = g.o * po;
    let mut wt = uninit_output(g.c * pi * n);
    for o in 0..g.o {
        for c in 0..g.c {
            let wk = &weight[(o * g.c + c) * kk..][..kk];
            for p in 0..pi {
                let run = &mut wt[(c * pi + p) * n + o * po..][..po];
                for (d, &t) in run.iter_mut().zip(&taps[p * po..(p + 1) * po]) {
                    d.write(wk[t]);
                }
            }
        }
    }
    // SAFETY: every (o, c, p) run covers po entries; together they cover all c pi rows of n.
    unsafe { assume_init(wt) }
}

/// The forward: `y^T [O Ho Wo, B] = Wt^T x^T (+ bias)`, written into `y [B, O Ho Wo]` through
/// strides. This orientation puts the weights (`4 C` deep, `4 O` rows) on the GEMM's row side,
/// read in place, and the batch on its column panels, instead of packing all of `Wt` for only
/// `B` rows of reuse.
pub(super) fn conv(x: &[f32], weight: &[f32], bias: Option<&[f32]>, g: &Conv2dGeom, y: *mut f32) {
    let (k, n) = (g.c * g.h * g.w, g.o * g.ho * g.wo);
    let wt = dense_weight(weight, g);
    // SAFETY: wt is k x n (read transposed: n x k), x B x k (read transposed: k x B), y B x n
    // (addressed transposed: n x B), written in full (beta 0).
    unsafe { sgemm(n, k, g.b, 1.0, wt.as_ptr(), 1, n as isize, x.as_ptr(), 1, k as isize, 0.0, y, 1, n as isize) };
    if let Some(bias) = bias {
        let po = g.ho * g.wo;
        // SAFETY: y holds B x n floats, all written above.
        let ys = unsafe { std::slice::from_raw_parts_mut(y, g.b * n) };
        for (i, r) in ys.chunks_exact_mut(po).enumerate() {
            let bv = bias[i % g.o];
            r.iter_mut().for_each(|v| *v += bv);
        }
    }
}

/// The input gradient: `dx^T [C H W, B] = Wt dy^T`, written into `dx [B, C H W]`.
pub(super) fn backward_input(dy: &[f32], weight: &[f32], g: &Conv2dGeom) -> Vec<f32> {
    let (k, n) = (g.c * g.h * g.w, g.o * g.ho * g.wo);
    let wt = dense_weight(weight, g);
    let mut dx = uninit_output(g.b * k);
    // SAFETY: wt is k x n, dy B x n (read transposed: n x B), dx B x k (addressed transposed),
    // written in full (beta 0).
    unsafe {
        sgemm(k, n, g.b, 1.0, wt.as_ptr(), n as isize, 1, dy.as_ptr(), 1, n as isize, 0.0, dx.as_mut_ptr() as *mut f32, 1, k as isize);
        assume_init(dx)
    }
}

/// The weight gradient: for each (output pixel q, input pixel p) pair, in a fixed order, the
/// GEMM `dy[:, :, q]^T [O, B] x[:, :, p] [B, C]` added onto its tap's `[O, C]` sum (each sum
/// stays in cache, where one `x^T dy` product would write the whole `[C H W, O Ho Wo]`), then the
/// taps interleaved into `dw [O, C, kh, kw]`.
pub(super) fn backward_weight(x: &[f32], dy: &[f32], g: &Conv2dGeom) -> Vec<f32> {
    let (pi, po, kk) = (g.h * g.w, g.ho * g.wo, g.kh * g.kw);
    let oc = g.o * g.c;
    // Zeroed, so every pair accumulates (beta 1) and the taps no pair joins stay 0.
    let mut acc = vec![0f32; kk * oc];
    for q in 0..po {
        for p in 0..pi {
            let t = tap(g, q, p);
            // SAFETY: A (o, b) = dy[b, o, q] and B (b, c) = x[b, c, p] stay inside dy and x; C is
            // tap t's o x c block of acc.
            unsafe {
                sgemm(
                    g.o, g.b, g.c, 1.0,
                    dy.as_ptr().add(q), po as isize, (g.o * po) as isize,
                    x.as_ptr().add(p), (g.c * pi) as isize, pi as isize,
                    1.0,
                    acc.as_mut_ptr().add(t * oc), g.c as isize, 1,
                );
            }
        }
    }
    let mut dw = vec![0f32; oc * kk];
    for (t, block) in acc.chunks_exact(oc).enumerate() {
        for (j, &v) in block.iter().enumerate() {
            dw[j * kk + t] = v;
        }
    }
    dw
}
