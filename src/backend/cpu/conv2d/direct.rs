//! Direct convolution for shallow convs (the ResNet stems: 3 channels, 7x7, stride 2; 3x3 convs
//! over 16 channels), forward and weight gradient. im2col + GEMM copies each image `kh kw` times into
//! columns and the GEMM packs them once more, for a depth of only `c kh kw` (147 at the stem),
//! so the copies cost as much as the products. Here each image is copied once, zero-padded and
//! split into its `stride` column phases (`ph[c][row][phase][j] = xpad[c][row][j stride + phase]`),
//! and the GEMM's register tile reads its operand straight from those rows: for every tap
//! `(c, ki, kj)` the 16 outputs `ox0..ox0 + 16` of output row `oy` need `xpad[c][oy s + ki][ox s + kj]`,
//! which is the contiguous run `ph[c][oy s + ki][kj % s][ox0 + kj / s ..]`.
//! Forward: tiles of 6 output channels x 16 pixels (12 AVX accumulators, weights broadcast).
//! Weight gradient: tiles of 6 output channels x 2 taps, 8 pixels a vector, summed over the
//! pixels of each image and then over the images of a fixed chunk (as the other paths).
//! AVX2 + FMA only: without them [`eligible`] is false and the im2col path runs.

use super::backward::BACKWARD_CHUNKS;
use super::OutPtr;
use crate::backend::cpu::alloc::scratch;
use crate::backend::desc::Conv2dGeom;
use rayon::prelude::*;

/// Output channels per register tile.
const MR: usize = 6;
/// Output pixels per forward register tile (two AVX vectors).
const NX: usize = 16;

/// Whether the forward takes this path: at most 16 input channels under a kernel of at least 9
/// taps, a depth of at most 256 (the stems, 3 x 7 x 7; the first stage's 3x3 convs of the tiny
/// ResNets, 16 x 3 x 3), at least 8 output channels, and AVX2 + FMA. Measured per call at the
/// demo's shapes, batch 32, one thread (`examples/conv_shapes.rs`, BENCHMARKS.md, session 22):
/// the 64 px stem 8.6 -> 3.9 ms forward and 10.7 -> 5.0 ms weight gradient against im2col;
/// 16 -> 16 channels at 16x16 1.8 -> 1.05 ms against Winograd (all three passes alike); the
/// 1x1 downsample over 16 channels lost (0.28 -> 0.47 ms), hence the taps.
pub fn eligible(g: &Conv2dGeom) -> bool {
    g.c <= 16 && g.kh * g.kw >= 9 && g.depth() <= 256 && g.o >= 8 && crate::backend::cpu::has_avx2_fma()
}

/// Whether the weight gradient takes this path: [`eligible`] with output rows a whole number of
/// vectors (`wo % 8 == 0`), so that every lane of the pixel vectors is a real output pixel.
pub fn weight_eligible(g: &Conv2dGeom) -> bool {
    eligible(g) && g.wo % 8 == 0
}

/// Floats per phase row: the outputs rounded up to whole tiles plus the taps' reach.
fn phase_width(g: &Conv2dGeom) -> usize {
    g.wo.div_ceil(NX) * NX + (g.kw - 1) / g.stride
}

/// Floats of one image's phase rows: `c x (h + 2 padding) x stride x phase_width`.
fn phase_len(g: &Conv2dGeom) -> usize {
    g.c * (g.h + 2 * g.padding) * g.stride * phase_width(g)
}

/// Writes one image (`[c, h, w]`) into `dst` as zero-padded phase rows (see the module doc).
fn fill_phases(img: &[f32], g: &Conv2dGeom, dst: &mut [f32]) {
    let (s, hp, wpf) = (g.stride, g.h + 2 * g.padding, phase_width(g));
    let dst = &mut dst[..phase_len(g)];
    dst.fill(0.0);
    for ci in 0..g.c {
        for iy in 0..g.h {
            let src = &img[(ci * g.h + iy) * g.w..][..g.w];
            let row = ((ci * hp + iy + g.padding) * s) * wpf;
            for (ix, &v) in src.iter().enumerate() {
                let col = ix + g.padding;
                let j = col / s;
                // Columns past the last window's reach are never read.
                if j < wpf {
                    dst[row + (col % s) * wpf + j] = v;
                }
            }
        }
    }
}

/// Offset of each tap `(c, ki, kj)` (in weight order) in an image's phase rows, for output row 0
/// and pixel 0; output row `oy` adds `oy s s wpf`, pixel `ox` adds `ox`.
fn tap_offsets(g: &Conv2dGeom) -> Vec<usize> {
    let (s, hp, wpf) = (g.stride, g.h + 2 * g.padding, phase_width(g));
    let mut t = Vec::with_capacity(g.depth());
    for ci in 0..g.c {
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                t.push(((ci * hp + ki) * s + kj % s) * wpf + kj / s);
            }
        }
    }
    t
}

/// The forward, writing all of `out` (`[b, o, ho, wo]`): images in parallel.
pub(super) fn conv(x: &[f32], weight: &[f32], bias: Option<&[f32]>, g: &Conv2dGeom, out: OutPtr) {
    assert!(eligible(g), "direct conv: not eligible for {g:?}");
    let k = g.depth();
    let ob = g.o.div_ceil(MR);
    // Weights packed per tile of MR output channels: wpk[tile][tap][i], zero rows past `o`.
    let mut wpk = vec![0f32; ob * k * MR];
    for oc in 0..g.o {
        for t in 0..k {
            wpk[((oc / MR) * k + t) * MR + oc % MR] = weight[oc * k + t];
        }
    }
    let taps = tap_offsets(g);
    let img_len = g.c * g.h * g.w;
    // Tasks are bands of output rows, whole images from a batch of 8 on (small batches, as a
    // rollout's, still spread over the cores); each fills its image's phase rows.
    let bands = 8usize.div_ceil(g.b).min(g.ho);
    let band_rows = g.ho.div_ceil(bands);
    (0..g.b * bands).into_par_iter().for_each_init(
        || scratch(phase_len(g)),
        |ph, t| {
            let (bi, r0) = (t / bands, (t % bands) * band_rows);
            let rows = r0..(r0 + band_rows).min(g.ho);
            if rows.is_empty() {
                return;
            }
            fill_phases(&x[bi * img_len..][..img_len], g, ph);
            let out = out;
            // SAFETY: AVX2 + FMA were checked by `eligible`; rows `rows` of image bi's output are
            // written by this task alone; every read stays inside the phase rows (see `phase_width`).
            unsafe { forward_image(ph, &wpk, &taps, bias, g, rows, out.0.add(bi * g.o * g.pixels())) }
        },
    );
}

/// Output rows `rows` of one image's outputs `y` (`[o, ho, wo]`) from its phase rows.
///
/// # Safety
/// AVX2 and FMA; `ph` holds [`phase_len`] floats, `y` `o ho wo` writable floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn forward_image(ph: &[f32], wpk: &[f32], taps: &[usize], bias: Option<&[f32]>, g: &Conv2dGeom, rows: std::ops::Range<usize>, y: *mut f32) {
    use std::arch::x86_64::*;
    let (k, s, wpf) = (g.depth(), g.stride, phase_width(g));
    assert!(ph.len() >= phase_len(g) && taps.len() == k && wpk.len() == g.o.div_ceil(MR) * k * MR);
    let row_step = s * s * wpf;
    for tile in 0..g.o.div_ceil(MR) {
        let mr = MR.min(g.o - tile * MR);
        let a = wpk.as_ptr().add(tile * k * MR);
        for oy in rows.clone() {
            let rowp = ph.as_ptr().add(oy * row_step);
            for ox0 in (0..g.wo).step_by(NX) {
                let base = rowp.add(ox0);
                let mut c = [[_mm256_setzero_ps(); 2]; MR];
                for (t, &off) in taps.iter().enumerate() {
                    let p = base.add(off);
                    let b0 = _mm256_loadu_ps(p);
                    let b1 = _mm256_loadu_ps(p.add(8));
                    let at = a.add(t * MR);
                    for (i, ci) in c.iter_mut().enumerate() {
                        let w = _mm256_broadcast_ss(&*at.add(i));
                        ci[0] = _mm256_fmadd_ps(w, b0, ci[0]);
                        ci[1] = _mm256_fmadd_ps(w, b1, ci[1]);
                    }
                }
                let n = NX.min(g.wo - ox0);
                for (i, ci) in c.iter().enumerate().take(mr) {
                    let oc = tile * MR + i;
                    let mut tmp = [0f32; NX];
                    _mm256_storeu_ps(tmp.as_mut_ptr(), ci[0]);
                    _mm256_storeu_ps(tmp.as_mut_ptr().add(8), ci[1]);
                    let bv = bias.map_or(0.0, |b| b[oc]);
                    let dst = y.add((oc * g.ho + oy) * g.wo + ox0);
                    for (j, &v) in tmp.iter().enumerate().take(n) {
                        *dst.add(j) = v + bv;
                    }
                }
            }
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn forward_image(_: &[f32], _: &[f32], _: &[usize], _: Option<&[f32]>, _: &Conv2dGeom, _: std::ops::Range<usize>, _: *mut f32) {
    unreachable!("direct conv needs AVX2 (eligible is false elsewhere)")
}

/// Weight gradient `dw [o, c kh kw]`: images in [`BACKWARD_CHUNKS`] fixed chunks, each chunk's
/// sum formed image by image, the chunks added in order (the result does not depend on the
/// thread count).
pub(super) fn backward_weight(x: &[f32], dy: &[f32], g: &Conv2dGeom) -> Vec<f32> {
    assert!(weight_eligible(g), "direct conv weight gradient: not eligible for {g:?}");
    let (k, p) = (g.depth(), g.pixels());
    let img_len = g.c * g.h * g.w;
    let taps = tap_offsets(g);
    let per = g.b.div_ceil(BACKWARD_CHUNKS).max(1);
    let zeros = vec![0f32; p];
    let partials: Vec<Vec<f32>> = (0..g.b.div_ceil(per))
        .into_par_iter()
        .map(|chunk| {
            let mut dw = vec![0f32; g.o * k];
            let mut ph = scratch(phase_len(g));
            for bi in chunk * per..((chunk + 1) * per).min(g.b) {
                fill_phases(&x[bi * img_len..][..img_len], g, &mut ph);
                let dyi = &dy[bi * g.o * p..][..g.o * p];
                // SAFETY: AVX2 + FMA were checked by `weight_eligible`; reads stay inside the phase
                // rows, dy's rows for image bi and `zeros` (one map of p floats).
                unsafe { weight_image(&ph, dyi, &zeros, &taps, g, &mut dw) }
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

/// Adds one image's `sum_{oy, ox} dy[o, oy, ox] ph(tap, oy, ox)` into `dw [o, k]`.
///
/// # Safety
/// AVX2 and FMA; `g.wo % 8 == 0`; `dy` holds `o ho wo` floats, `zeros` `ho wo`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn weight_image(ph: &[f32], dy: &[f32], zeros: &[f32], taps: &[usize], g: &Conv2dGeom, dw: &mut [f32]) {
    use std::arch::x86_64::*;
    let (k, s, wpf, p) = (g.depth(), g.stride, phase_width(g), g.pixels());
    assert!(ph.len() >= phase_len(g) && taps.len() == k && dy.len() == g.o * p && zeros.len() >= p && g.wo % 8 == 0);
    let row_step = s * s * wpf;
    for tile in 0..g.o.div_ceil(MR) {
        let mr = MR.min(g.o - tile * MR);
        // Rows past `o` read zeros (their sums are dropped).
        let rows: [*const f32; MR] = std::array::from_fn(|i| if i < mr { dy.as_ptr().add((tile * MR + i) * p) } else { zeros.as_ptr() });
        for t in (0..k).step_by(2) {
            let t1 = if t + 1 < k { t + 1 } else { t };
            let mut c = [[_mm256_setzero_ps(); 2]; MR];
            for oy in 0..g.ho {
                let p0 = ph.as_ptr().add(oy * row_step + taps[t]);
                let p1 = ph.as_ptr().add(oy * row_step + taps[t1]);
                let d0 = oy * g.wo;
                for ox in (0..g.wo).step_by(8) {
                    let x0 = _mm256_loadu_ps(p0.add(ox));
                    let x1 = _mm256_loadu_ps(p1.add(ox));
                    for (ci, r) in c.iter_mut().zip(&rows) {
                        let d = _mm256_loadu_ps(r.add(d0 + ox));
                        ci[0] = _mm256_fmadd_ps(d, x0, ci[0]);
                        ci[1] = _mm256_fmadd_ps(d, x1, ci[1]);
                    }
                }
            }
            for (i, ci) in c.iter().enumerate().take(mr) {
                let oc = tile * MR + i;
                dw[oc * k + t] += hsum(ci[0]);
                if t1 != t {
                    dw[oc * k + t1] += hsum(ci[1]);
                }
            }
        }
    }
}

/// The sum of the 8 lanes of `v`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn hsum(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let q = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    let q = _mm_add_ps(q, _mm_movehl_ps(q, q));
    _mm_cvtss_f32(_mm_add_ss(q, _mm_shuffle_ps(q, q, 1)))
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn weight_image(_: &[f32], _: &[f32], _: &[f32], _: &[usize], _: &Conv2dGeom, _: &mut [f32]) {
    unreachable!("direct conv needs AVX2 (weight_eligible is false elsewhere)")
}
