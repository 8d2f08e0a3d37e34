//! Backward of the convolution: input and weight gradients.
//! GPU twin: `shaders/conv2d_backward.wgsl`.

use super::gemm::{sgemm_serial, GemmSplit};
use crate::backend::cpu::alloc::{assume_init, scratch, uninit_output};
use super::im2col::{im2col, TILE_COLS};
use super::winograd::winograd_backward_weight;
use super::{conv2d, winograd_eligible, OutPtr};
use crate::backend::desc::Conv2dGeom;
use rayon::prelude::*;

/// Partial weight-gradient accumulators: a fixed count (not the thread count), so the summation
/// order, and therefore the result, is the same on every machine.
pub(super) const BACKWARD_CHUNKS: usize = 8;

/// GEMM column groups for the backward passes: `(first image, images, first pixel, pixels)`.
/// Large maps split one image into pixel tiles; small maps batch whole images per item, capped
/// so there are at least about `BACKWARD_CHUNKS` items to spread over threads.
fn backward_items(g: &Conv2dGeom) -> Vec<(usize, usize, usize, usize)> {
    let p = g.pixels();
    if p * 2 >= TILE_COLS {
        let per_img = p.div_ceil(TILE_COLS);
        (0..g.b * per_img)
            .map(|t| {
                let p0 = (t % per_img) * TILE_COLS;
                (t / per_img, 1, p0, TILE_COLS.min(p - p0))
            })
            .collect()
    } else {
        let per = (TILE_COLS / p).clamp(1, g.b.div_ceil(BACKWARD_CHUNKS).max(1));
        (0..g.b.div_ceil(per)).map(|t| (t * per, per.min(g.b - t * per), 0, p)).collect()
    }
}

/// Copies `dy` of images `b0..b0 + imgs` (pixels `p0..p0 + n` each) into `dst` `[o, imgs * n]`.
fn gather_dy(dy: &[f32], g: &Conv2dGeom, item: (usize, usize, usize, usize), dst: &mut [f32]) {
    let (b0, imgs, p0, n) = item;
    let (p, ld) = (g.pixels(), imgs * n);
    for i in 0..imgs {
        for oc in 0..g.o {
            dst[oc * ld + i * n..][..n].copy_from_slice(&dy[((b0 + i) * g.o + oc) * p + p0..][..n]);
        }
    }
}

/// Adds the columns `col[row * ld + j]` (row = `(ci, ki, kj)`, pixels `p0..p0 + n`) back onto
/// the image gradient `img` `[c, h, w]`: the adjoint of `im2col` (taps in the padding dropped).
fn col2im_add(col: &[f32], g: &Conv2dGeom, p0: usize, n: usize, ld: usize, img: &mut [f32]) {
    let (s, pad) = (g.stride as isize, g.padding as isize);
    for ci in 0..g.c {
        let plane = &mut img[ci * g.h * g.w..][..g.h * g.w];
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = &col[((ci * g.kh + ki) * g.kw + kj) * ld..][..n];
                let off = kj as isize - pad;
                let lo = if off >= 0 { 0 } else { ((-off) + s - 1) / s } as usize;
                let hi = if (g.w as isize) <= off { 0 } else { ((g.w as isize - off + s - 1) / s) as usize };
                let (lo, hi) = (lo.min(g.wo), hi.min(g.wo).max(lo.min(g.wo)));
                let (mut j, mut pix) = (0, p0);
                while j < n {
                    let (oy, ox0) = (pix / g.wo, pix % g.wo);
                    let len = (g.wo - ox0).min(n - j);
                    let iy = oy as isize * s + ki as isize - pad;
                    if iy >= 0 && iy < g.h as isize {
                        let dst = &mut plane[iy as usize * g.w..][..g.w];
                        let (a, b) = (lo.clamp(ox0, ox0 + len), hi.clamp(ox0, ox0 + len));
                        if b > a {
                            let first = (a as isize * s + off) as usize;
                            let src = &row[j + a - ox0..j + b - ox0];
                            for (v, k) in src.iter().zip((first..).step_by(g.stride)) {
                                dst[k] += v;
                            }
                        }
                    }
                    j += len;
                    pix += len;
                }
            }
        }
    }
}

/// Input gradient `dx[b, c, iy, ix] = sum_{o, ki, kj} dy[b, o, oy, ox] * w[o, c, ki, kj]` over
/// the `(oy, ox)` with `oy*s + ki - p = iy`, `ox*s + kj - p = ix`. Square stride-1 kernels with
/// `padding < k` run as the forward conv of `dy` with the flipped, transposed kernel (padding
/// `k - 1 - p`, so 3x3 takes the Winograd path); others as `W^T dy` GEMMs plus `col2im`.
pub fn conv2d_backward_input(dy: &[f32], weight: &[f32], g: &Conv2dGeom) -> Vec<f32> {
    let img_len = g.c * g.h * g.w;
    let (k, p) = (g.depth(), g.pixels());
    if g.b * img_len == 0 || k == 0 || g.o == 0 || p == 0 {
        return vec![0f32; g.b * img_len];
    }
    if super::algorithm(g) == super::Algorithm::WholeMap {
        return super::whole_map::backward_input(dy, weight, g);
    }
    if g.stride == 1 && g.kh == g.kw && g.padding < g.kh {
        let (kh, kw) = (g.kh, g.kw);
        let mut wt = vec![0f32; g.c * g.o * kh * kw];
        for oc in 0..g.o {
            for ci in 0..g.c {
                for t in 0..kh * kw {
                    wt[(ci * g.o + oc) * kh * kw + kh * kw - 1 - t] = weight[(oc * g.c + ci) * kh * kw + t];
                }
            }
        }
        let gt = Conv2dGeom::new([g.b, g.o, g.ho, g.wo], [g.c, g.o, kh, kw], 1, kh - 1 - g.padding).expect("adjoint geometry fits");
        debug_assert_eq!((gt.ho, gt.wo), (g.h, g.w));
        return conv2d(dy, &wt, None, &gt);
    }
    let mut dx = vec![0f32; g.b * img_len];
    let items = backward_items(g);
    let out = OutPtr(dx.as_mut_ptr());
    // Items of one image (pixel tiles) must not run concurrently: group them per image.
    let per_img = if p * 2 >= TILE_COLS { p.div_ceil(TILE_COLS) } else { 1 };
    let groups = items.len().div_ceil(per_img);
    let split = GemmSplit::new(k, g.o, groups);
    split.run(
        groups,
        || (Vec::new(), Vec::new()),
        |(dyt, dcol): &mut (Vec<f32>, Vec<f32>), gi| {
            for &item in &items[gi * per_img..((gi + 1) * per_img).min(items.len())] {
                let (b0, imgs, p0, n) = item;
                let cols = imgs * n;
                dyt.resize(g.o * cols, 0.0);
                dcol.resize(k * cols, 0.0);
                gather_dy(dy, g, item, dyt);
                // SAFETY: dcol is k x cols, dyt o x cols, weight o x k (read transposed).
                unsafe {
                    split.sgemm(k, g.o, cols, 1.0, weight.as_ptr(), 1, k, dyt.as_ptr(), cols, 1, 0.0, dcol.as_mut_ptr(), cols);
                }
                let out = out;
                for i in 0..imgs {
                    // SAFETY: this group alone writes images b0..b0+imgs (an image's tiles share a group).
                    let img = unsafe { std::slice::from_raw_parts_mut(out.0.add((b0 + i) * img_len), img_len) };
                    col2im_add(&dcol[i * n..], g, p0, n, cols, img);
                }
            }
        },
    );
    dx
}

/// Weight gradient `dw[o, c, ki, kj] = sum_{b, oy, ox} dy[b, o, oy, ox] * x[b, c, oy*s + ki - p, ox*s + kj - p]`:
/// `dy [o, cols] x im2col(x)^T [cols, k]` GEMMs over column groups, accumulated in a fixed number
/// of partial sums that are added in order (deterministic).
pub fn conv2d_backward_weight(x: &[f32], dy: &[f32], g: &Conv2dGeom) -> Vec<f32> {
    let (k, p) = (g.depth(), g.pixels());
    let img_len = g.c * g.h * g.w;
    if g.o * k == 0 || g.b * p == 0 {
        return vec![0f32; g.o * k];
    }
    if super::algorithm(g) == super::Algorithm::WholeMap {
        return super::whole_map::backward_weight(x, dy, g);
    }
    if super::direct::weight_eligible(g) {
        return super::direct::backward_weight(x, dy, g);
    }
    if one_gemm_weight_gradient(g) {
        return backward_weight_one_gemm(x, dy, g);
    }
    if winograd_eligible(g) {
        return winograd_backward_weight(x, dy, g);
    }
    let items = backward_items(g);
    let per_chunk = items.len().div_ceil(BACKWARD_CHUNKS);
    let partials: Vec<Vec<f32>> = items
        .par_chunks(per_chunk)
        .map(|chunk| {
            let mut dw = vec![0f32; g.o * k];
            let (mut dyt, mut col) = (Vec::new(), Vec::new());
            for &item in chunk {
                let (b0, imgs, p0, n) = item;
                let cols = imgs * n;
                dyt.resize(g.o * cols, 0.0);
                col.resize(k * cols, 0.0);
                gather_dy(dy, g, item, &mut dyt);
                for i in 0..imgs {
                    im2col(&x[(b0 + i) * img_len..][..img_len], g, p0, n, &mut col[i * n..], cols);
                }
                // SAFETY: dyt is o x cols, col k x cols (read transposed), dw o x k.
                unsafe {
                    sgemm_serial(g.o, cols, k, 1.0, dyt.as_ptr(), cols, 1, col.as_ptr(), 1, cols, 1.0, dw.as_mut_ptr(), k);
                }
            }
            dw
        })
        .collect();
    let mut dw = partials[0].clone();
    for part in &partials[1..] {
        dw.iter_mut().zip(part).for_each(|(a, b)| *a += b);
    }
    dw
}

/// Whether [`conv2d_backward_weight`] runs as one GEMM over the whole batch: few columns (batch x
/// output pixels at most 4096) and a gradient too large to stay in L2 (at least 2^20 floats), so
/// that the partial sums of the other paths, each a whole gradient, cost more than the products.
/// Measured at fpv_mlp's shapes, batch 8 (`examples/conv_shapes.rs`, BENCHMARKS.md, session 14):
/// 512 channels at 4x4 11.7 -> 5.7 ms, the 256 -> 512 stride-2 conv 8.4 -> 3.0 ms; at the tiny
/// config's (gradients of at most 147k floats) the one GEMM was slower everywhere (1.5-2.8x).
pub fn one_gemm_weight_gradient(g: &Conv2dGeom) -> bool {
    g.b * g.pixels() <= 4096 && g.o * g.depth() >= 1 << 20
}

/// The weight gradient as one GEMM `dy [o, b p] x im2col(x)^T [b p, k]` over the whole batch, for
/// few output columns (late ResNet stages, small batches): there the partial sums of the other
/// paths each hold a whole `[o, k]` (or Winograd's `16 o c`) gradient for only a few columns of
/// depth, so zeroing and adding them costs more than the products. The GEMM splits the product
/// over blocks of output rows and columns, each summed over all of its depth in one fixed order,
/// so the result does not depend on the thread count.
fn backward_weight_one_gemm(x: &[f32], dy: &[f32], g: &Conv2dGeom) -> Vec<f32> {
    let (k, p) = (g.depth(), g.pixels());
    let (n, img_len) = (g.b * p, g.c * g.h * g.w);
    let (mut col, mut dyt) = (scratch(k * n), scratch(g.o * n));
    gather_dy(dy, g, (0, g.b, 0, p), &mut dyt);
    for i in 0..g.b {
        im2col(&x[i * img_len..][..img_len], g, 0, p, &mut col[i * p..], n);
    }
    let mut dw = uninit_output(g.o * k);
    // SAFETY: dyt is o x n, col k x n (read transposed), dw o x k, written in full (beta 0).
    unsafe {
        crate::backend::cpu::sgemm::sgemm(g.o, n, k, 1.0, dyt.as_ptr(), n as isize, 1, col.as_ptr(), 1, n as isize, 0.0, dw.as_mut_ptr() as *mut f32, k as isize, 1);
        assume_init(dw)
    }
}

#[cfg(test)]
mod backward_tests {
    use super::*;

    fn rand(n: usize, seed: u64) -> Vec<f32> {
        crate::testutil::rand_vec(n, seed, -1.0, 1.0)
    }

    /// Brute-force (dx, dw) in f64 straight from the forward's index formula.
    fn naive(x: &[f32], w: &[f32], dy: &[f32], g: &Conv2dGeom) -> (Vec<f32>, Vec<f32>) {
        let mut dx = vec![0f64; x.len()];
        let mut dw = vec![0f64; w.len()];
        for b in 0..g.b {
            for o in 0..g.o {
                for oy in 0..g.ho {
                    for ox in 0..g.wo {
                        let d = dy[((b * g.o + o) * g.ho + oy) * g.wo + ox] as f64;
                        for c in 0..g.c {
                            for ki in 0..g.kh {
                                for kj in 0..g.kw {
                                    let iy = (oy * g.stride + ki) as isize - g.padding as isize;
                                    let ix = (ox * g.stride + kj) as isize - g.padding as isize;
                                    if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
                                        continue;
                                    }
                                    let xi = ((b * g.c + c) * g.h + iy as usize) * g.w + ix as usize;
                                    let wi = ((o * g.c + c) * g.kh + ki) * g.kw + kj;
                                    dx[xi] += d * w[wi] as f64;
                                    dw[wi] += d * x[xi] as f64;
                                }
                            }
                        }
                    }
                }
            }
        }
        (dx.into_iter().map(|v| v as f32).collect(), dw.into_iter().map(|v| v as f32).collect())
    }

    fn close(got: &[f32], want: &[f32], what: &str) {
        assert_eq!(got.len(), want.len(), "{what}");
        for (i, (a, b)) in got.iter().zip(want).enumerate() {
            assert!((a - b).abs() <= 1e-4 + 1e-4 * b.abs(), "{what}[{i}]: {a} vs {b}");
        }
    }

    // Stem 7x7/2, 3x3/1 (Winograd adjoint, both small and large maps), 3x3/2, 1x1/2 downsample,
    // odd sizes, kernels wider than the padding allows for the flipped path.
    #[test]
    fn backward_matches_brute_force() {
        for (x, w, s, p) in [
            ([2, 3, 23, 21], [5, 3, 7, 7], 2, 3),
            ([3, 16, 9, 7], [16, 16, 3, 3], 1, 1),
            // Winograd weight gradient: paddings 0 and 2, several whole images per item and
            // several items per partial sum, tile-row items of a large map.
            ([1, 20, 9, 11], [17, 20, 3, 3], 1, 0),
            ([3, 16, 7, 6], [24, 16, 3, 3], 1, 2),
            ([5, 32, 3, 5], [16, 32, 3, 3], 1, 1),
            ([70, 16, 4, 4], [16, 16, 3, 3], 1, 1),
            ([40, 16, 16, 16], [16, 16, 3, 3], 1, 1),
            ([1, 64, 40, 36], [32, 64, 3, 3], 1, 1),
            ([2, 3, 70, 40], [4, 3, 3, 3], 1, 1),
            ([3, 4, 9, 8], [6, 4, 3, 3], 2, 1),
            ([5, 6, 7, 9], [4, 6, 1, 1], 2, 0),
            ([2, 3, 6, 5], [2, 3, 2, 3], 1, 0),
            ([1, 2, 5, 5], [3, 2, 3, 3], 1, 2),
            ([1, 2, 4, 4], [3, 2, 3, 3], 3, 2),
            // One GEMM over the batch (few columns, a gradient of 2^20 floats or more): 3x3/2
            // and 3x3/1 (which the rule takes from Winograd).
            ([2, 256, 7, 8], [512, 256, 3, 3], 2, 1),
            ([1, 512, 3, 3], [256, 512, 3, 3], 1, 1),
            // Whole-map convs from the rule's batch on (one dense GEMM each way, per-pair weight
            // GEMMs): 3x3 on 2x2 and 1x1 maps, a 3x2 kernel on a 2x1 map, 5x5/2 on 3x3.
            ([16, 8, 2, 2], [6, 8, 3, 3], 1, 1),
            ([17, 5, 1, 1], [4, 5, 3, 3], 1, 1),
            ([16, 3, 2, 1], [4, 3, 3, 2], 1, 1),
            ([16, 4, 3, 3], [5, 4, 5, 5], 1, 2),
            // Direct weight gradients (at most 16 input channels, 9+ taps, 8+ outputs, wo % 8 ==
            // 0): the 64 px stem, 13 outputs (a partial tile of 6), an odd depth (3 x 5 x 5),
            // stride 3, 16 channels at stride 2, more images than partial sums.
            ([3, 3, 64, 64], [16, 3, 7, 7], 2, 3),
            ([2, 2, 16, 15], [13, 2, 5, 5], 1, 2),
            ([2, 3, 23, 24], [8, 3, 5, 5], 3, 2),
            ([2, 16, 16, 16], [32, 16, 3, 3], 2, 1),
            ([19, 1, 8, 8], [8, 1, 3, 3], 1, 1),
        ] {
            let g = Conv2dGeom::new(x, w, s, p).unwrap();
            assert_eq!(one_gemm_weight_gradient(&g), g.o * g.depth() >= 1 << 20, "{g:?}");
            let xv = rand(x.iter().product(), 1);
            let wv = rand(w.iter().product(), 2);
            let dy = rand(g.b * g.o * g.pixels(), 3);
            let (dx, dw) = naive(&xv, &wv, &dy, &g);
            if g.c <= 16 && g.kh * g.kw >= 9 && g.depth() <= 256 && g.o >= 8 && g.wo % 8 == 0 && crate::backend::cpu::has_avx2_fma() {
                assert!(super::super::direct::weight_eligible(&g), "{g:?} should take the direct weight gradient");
            }
            close(&conv2d_backward_input(&dy, &wv, &g), &dx, &format!("dx {g:?}"));
            close(&conv2d_backward_weight(&xv, &dy, &g), &dw, &format!("dw {g:?}"));
        }
    }
}
