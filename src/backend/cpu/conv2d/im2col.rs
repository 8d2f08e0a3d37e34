//! The im2col + GEMM convolution: im2col over column tiles that fit in cache, then
//! the backend's GEMM (`cpu::sgemm`); unpadded stride-1 1x1 convs read the input directly as the GEMM's
//! right operand.

use super::gemm::GemmSplit;
use super::OutPtr;
use crate::backend::cpu::alloc::scratch;
use crate::backend::desc::Conv2dGeom;

/// GEMM columns (output pixels) per tile: big enough for an efficient GEMM, small enough that
/// the im2col tile (`C*kh*kw` x this) stays in the last-level cache instead of going to memory.
pub(super) const TILE_COLS: usize = 2048;

/// Writes the im2col columns of output pixels `p0..p0 + n` of one image (`img`: `[c, h, w]`)
/// into `col[row * ld + j]`, row = `(ci, ki, kj)`, zero where the tap falls in the padding.
/// The input rows the tile reads are first copied, per channel, into zero-padded rows split
/// into their `stride` column phases (`x[j * stride + ph]`): then every tap row of an output row
/// is one contiguous copy, with no edge clipping and no strided gather.
pub(super) fn im2col(img: &[f32], g: &Conv2dGeom, p0: usize, n: usize, col: &mut [f32], ld: usize) {
    thread_local! {
        static PHASES: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    if n == 0 {
        return;
    }
    let (s, pad) = (g.stride, g.padding);
    // Padded phase rows: phase column j holds input column (j - lpad) * s + ph, and every tap's
    // window of output columns lies inside the row.
    let lpad = pad.div_ceil(s);
    let wp = lpad + g.wo + (g.kw - 1) / s + 1;
    // Input rows touched by output rows oy0..=oy1 of this tile.
    let (oy0, oy1) = (p0 / g.wo, (p0 + n - 1) / g.wo);
    let iy_lo = (oy0 * s).saturating_sub(pad).min(g.h);
    let iy_hi = (oy1 * s + g.kh).saturating_sub(pad).clamp(iy_lo, g.h);
    let rows = iy_hi - iy_lo;
    PHASES.with(|cell| {
        let mut phases = cell.borrow_mut();
        phases.resize(s * rows * wp, 0.0);
        for ci in 0..g.c {
            let plane = &img[ci * g.h * g.w..][..g.h * g.w];
            phases.fill(0.0);
            // Only the rows some tap reads (with kh < stride, as a 1x1/2 conv, others are skipped)
            // and only the phases some tap column falls in.
            for iy in (iy_lo..iy_hi).filter(|&iy| (0..g.kh).any(|ki| (iy + pad).checked_sub(ki).is_some_and(|t| t % s == 0))) {
                let src = &plane[iy * g.w..][..g.w];
                for ph in (0..s).filter(|&ph| (0..g.kw).any(|kj| (kj as isize - pad as isize).rem_euclid(s as isize) as usize == ph)) {
                    let dst = &mut phases[(ph * rows + iy - iy_lo) * wp + lpad..][..wp - lpad];
                    if s == 1 {
                        let m = g.w.min(dst.len());
                        dst[..m].copy_from_slice(&src[..m]);
                    } else {
                        for (d, &v) in dst.iter_mut().zip(src.iter().skip(ph).step_by(s)) {
                            *d = v;
                        }
                    }
                }
            }
            let phases = &*phases;
            for ki in 0..g.kh {
                for kj in 0..g.kw {
                    let row = &mut col[((ci * g.kh + ki) * g.kw + kj) * ld..][..n];
                    // Tap column kj - pad = q s + ph: output column ox reads phase column ox + q + lpad.
                    let off = kj as isize - pad as isize;
                    let (q, ph) = (off.div_euclid(s as isize), off.rem_euclid(s as isize) as usize);
                    let start = (q + lpad as isize) as usize;
                    let (mut j, mut p) = (0, p0);
                    while j < n {
                        let (oy, ox0) = (p / g.wo, p % g.wo);
                        let len = (g.wo - ox0).min(n - j);
                        let dst = &mut row[j..j + len];
                        let iy = (oy * s + ki) as isize - pad as isize;
                        if iy < 0 || iy >= g.h as isize {
                            dst.fill(0.0);
                        } else {
                            let r = (ph * rows + iy as usize - iy_lo) * wp + start + ox0;
                            copy_row(dst, &phases[r..r + len]);
                        }
                        j += len;
                        p += len;
                    }
                }
            }
        }
    });
}

/// `dst.copy_from_slice(src)` for the short rows of small maps: 8 floats at a time inline
/// (a memcpy call per 32-float row costs more than the copy).
#[inline(always)]
fn copy_row(dst: &mut [f32], src: &[f32]) {
    if dst.len() > 64 {
        dst.copy_from_slice(src);
        return;
    }
    let src = &src[..dst.len()];
    let mut d8 = dst.chunks_exact_mut(8);
    let mut s8 = src.chunks_exact(8);
    for (d, s) in (&mut d8).zip(&mut s8) {
        let block: [f32; 8] = s.try_into().expect("8 floats");
        d.copy_from_slice(&block);
    }
    for (d, &v) in d8.into_remainder().iter_mut().zip(s8.remainder()) {
        *d = v;
    }
}

/// Columns per tile of the large-map forward: [`TILE_COLS`], except for shallow convs (depth
/// `k` at most 256: the 7x7 stems over 3 channels), whose few output rows reuse each column only
/// `o` times, so the columns should stay in L2 from im2col through packing to the kernel: tiles
/// of about 192 KB. The ResNet stem at 64 px, batch 32: 3.19 -> 2.22 ms; at 128 px, batch 8: 6.15
/// -> 5.16 ms (`examples/conv_shapes.rs`, session 14). Column tiles leave every output's sum, so the
/// result, unchanged.
pub(super) fn tile_cols(k: usize) -> usize {
    if k <= 256 {
        ((48 * 1024 / k.max(1)) / 64 * 64).clamp(64, TILE_COLS)
    } else {
        TILE_COLS
    }
}

/// `c = weight [o, k] x b [k, n]` (+ bias per row), `b` and `c` row strides given.
///
/// # Safety
/// `b` must address `k` rows of `n` floats at stride `rsb`, `c` `o` rows of `n` at stride `rsc`.
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn gemm_bias(g: &Conv2dGeom, split: &GemmSplit, weight: &[f32], bias: Option<&[f32]>, b: *const f32, rsb: usize, n: usize, c: *mut f32, rsc: usize) {
    let k = g.depth();
    split.sgemm(g.o, k, n, 1.0, weight.as_ptr(), k, 1, b, rsb, 1, 0.0, c, rsc);
    if let Some(bias) = bias {
        for (oc, &bv) in bias.iter().enumerate() {
            let row = std::slice::from_raw_parts_mut(c.add(oc * rsc), n);
            row.iter_mut().for_each(|v| *v += bv);
        }
    }
}

/// The im2col + GEMM paths of [`conv2d`], writing all of `out` (`[b, o, ho, wo]`).
pub(super) fn im2col_conv(x: &[f32], weight: &[f32], bias: Option<&[f32]>, g: &Conv2dGeom, out: OutPtr) {
    let (p, k) = (g.pixels(), g.depth());
    let img_len = g.c * g.h * g.w;
    let pointwise = g.kh == 1 && g.kw == 1 && g.stride == 1 && g.padding == 0;
    if p * 2 >= TILE_COLS || pointwise {
        // Tiles are pixel ranges of one image; the GEMM writes straight into the output.
        let tcols = if pointwise { TILE_COLS } else { tile_cols(k) };
        let per_img = p.div_ceil(tcols);
        let items = g.b * per_img;
        let split = GemmSplit::new(g.o, k, items);
        split.run(
            items,
            // The columns come from the thread's scratch pool: im2col writes every one it hands on.
            || scratch(if pointwise { 0 } else { k * tcols.min(p) }),
            |col, t| {
                let (bi, p0) = (t / per_img, (t % per_img) * tcols);
                let n = tcols.min(p - p0);
                let img = &x[bi * img_len..][..img_len];
                let out = out;
                // SAFETY: tile t owns output columns p0..p0+n of image bi in every channel row.
                unsafe {
                    let c = out.0.add(bi * g.o * p + p0);
                    if pointwise {
                        gemm_bias(g, &split, weight, bias, img.as_ptr().add(p0), p, n, c, p);
                    } else {
                        im2col(img, g, p0, n, col, n);
                        gemm_bias(g, &split, weight, bias, col.as_ptr(), n, n, c, p);
                    }
                }
            },
        );
    } else {
        // Small maps: several whole images per tile, GEMM into a scratch [o, imgs * p], scattered.
        // In parallel: at least 4 tiles where the batch allows. In order: the widest tiles.
        let widest = (TILE_COLS / p).max(1);
        let split = GemmSplit::new(g.o, k, g.b.div_ceil(widest.min(g.b.div_ceil(4))));
        let per_tile = if split.par { widest.min(g.b.div_ceil(4)) } else { widest };
        let tiles = g.b.div_ceil(per_tile);
        split.run(
            tiles,
            // Scratch: im2col writes all of col, and the GEMM (beta 0) all of tmp before it is read.
            || (scratch(k * per_tile * p), scratch(g.o * per_tile * p)),
            |(col, tmp), t| {
                let b0 = t * per_tile;
                let imgs = per_tile.min(g.b - b0);
                let n = imgs * p;
                for i in 0..imgs {
                    let img = &x[(b0 + i) * img_len..][..img_len];
                    im2col(img, g, 0, p, &mut col[i * p..], n);
                }
                let out = out;
                // SAFETY: tile t owns images b0..b0+imgs of the output; tmp holds o x n floats.
                unsafe {
                    gemm_bias(g, &split, weight, bias, col.as_ptr(), n, n, tmp.as_mut_ptr(), n);
                    for i in 0..imgs {
                        for oc in 0..g.o {
                            let src = &tmp[oc * n + i * p..][..p];
                            std::ptr::copy_nonoverlapping(src.as_ptr(), out.0.add(((b0 + i) * g.o + oc) * p), p);
                        }
                    }
                }
            },
        );
    }
}
