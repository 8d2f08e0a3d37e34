//! 2-D convolution on the CPU (NCHW, groups = 1, zero padding). 3x3 stride-1 convs with enough
//! channels use Winograd F(2x2, 3x3) (2.25x fewer multiplies; the CPU is GEMM-bound, so this is
//! the lever that matters), for the forward, the input gradient (the forward of the flipped
//! kernel) and the weight gradient alike; other convs im2col over column tiles that fit in
//! cache, then `matrixmultiply::sgemm`; unpadded stride-1 1x1 convs read the input directly as
//! the GEMM's right operand. Work items go to rayon with each GEMM kept on its thread where its
//! shape allows, or run in order with matrixmultiply threading the GEMM ([`GemmSplit`]).
//! GPU twin: `shaders/conv2d.wgsl` (direct implicit GEMM).

use super::layer_norm::{assume_init, uninit_output};
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// GEMM columns (output pixels) per tile: big enough for an efficient GEMM, small enough that
/// the im2col tile (`C*kh*kw` x this) stays in the last-level cache instead of going to memory.
const TILE_COLS: usize = 2048;

/// The sizes of one convolution, checked by `ops::conv2d` before any kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dGeom {
    /// Batch.
    pub b: usize,
    /// Input channels.
    pub c: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Output channels.
    pub o: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding (both sides of both axes).
    pub padding: usize,
    /// Output height, `(h + 2 padding - kh) / stride + 1`.
    pub ho: usize,
    /// Output width, `(w + 2 padding - kw) / stride + 1`.
    pub wo: usize,
}

impl Conv2dGeom {
    /// The geometry, or `None` when the kernel is larger than the padded input or stride is 0.
    pub fn new(x: [usize; 4], weight: [usize; 4], stride: usize, padding: usize) -> Option<Conv2dGeom> {
        let [b, c, h, w] = x;
        let [o, _, kh, kw] = weight;
        if stride == 0 || kh == 0 || kw == 0 || h + 2 * padding < kh || w + 2 * padding < kw {
            return None;
        }
        let ho = (h + 2 * padding - kh) / stride + 1;
        let wo = (w + 2 * padding - kw) / stride + 1;
        Some(Conv2dGeom { b, c, h, w, o, kh, kw, stride, padding, ho, wo })
    }
    /// Output pixels per image.
    pub fn pixels(&self) -> usize {
        self.ho * self.wo
    }
    /// The GEMM depth, `c * kh * kw`.
    pub fn depth(&self) -> usize {
        self.c * self.kh * self.kw
    }
}

/// A raw output pointer shared by rayon tasks that write disjoint regions.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

/// `s` as initialised floats.
///
/// # Safety
/// Every element of `s` must have been written.
unsafe fn init_ref(s: &[MaybeUninit<f32>]) -> &[f32] {
    // SAFETY: MaybeUninit<f32> has f32's layout; the caller guarantees initialisation.
    unsafe { &*(s as *const [MaybeUninit<f32>] as *const [f32]) }
}

/// Largest `m*k + k*n` that matrixmultiply multiplies on the calling thread: from 2^15 on it
/// splits a product over its own pool of threads.
const MM_SERIAL: usize = (1 << 15) - 1;

/// How a loop over work items shares the cores with the `m x k` by `k x n` GEMMs it runs.
/// Called from rayon tasks that already occupy every core, a GEMM that matrixmultiply threads
/// can oversubscribe them (the ResNet stem ran 3x slower). So with enough items, the items go to
/// rayon and each GEMM runs in column blocks small enough to stay on the calling thread (blocks
/// of columns leave every output's summation, and so the result, unchanged), unless the product
/// is too deep for useful blocks; with few items, the items run in order and matrixmultiply
/// threads each GEMM itself.
#[derive(Clone, Copy, Debug)]
struct GemmSplit {
    /// Items in parallel on rayon.
    par: bool,
    /// Columns per sgemm call.
    cols: usize,
}

impl GemmSplit {
    fn new(m: usize, k: usize, items: usize) -> GemmSplit {
        let cols = if m * k + 64 * k <= MM_SERIAL { (MM_SERIAL - m * k) / k.max(1) } else { 0 };
        let enough = items >= rayon::current_num_threads().max(2);
        if cols >= 64 && enough {
            GemmSplit { par: true, cols }
        } else if enough {
            // Too deep for column blocks: items still on rayon, each GEMM as matrixmultiply
            // decides (measured faster than items in order, 3.8 vs 4.6 ms for a 64 -> 128 3x3/2
            // conv at 64 px).
            GemmSplit { par: true, cols: usize::MAX }
        } else {
            GemmSplit { par: false, cols: usize::MAX }
        }
    }

    /// `C = alpha A B + beta C` (strides as `matrixmultiply::sgemm`, C's column stride 1) in
    /// blocks of `self.cols` columns.
    ///
    /// # Safety
    /// As `matrixmultiply::sgemm` for the whole product.
    #[allow(clippy::too_many_arguments)]
    unsafe fn sgemm(&self, m: usize, k: usize, n: usize, alpha: f32, a: *const f32, rsa: usize, csa: usize, b: *const f32, rsb: usize, csb: usize, beta: f32, c: *mut f32, rsc: usize) {
        let mut j0 = 0;
        while j0 < n {
            let nn = self.cols.min(n - j0);
            matrixmultiply::sgemm(m, k, nn, alpha, a, rsa as isize, csa as isize, b.add(j0 * csb), rsb as isize, csb as isize, beta, c.add(j0), rsc as isize, 1);
            j0 += nn;
        }
    }

    /// `body(scratch, item)` for every item, on rayon (one `init()` scratch per task) or in order.
    fn run<S: Send>(&self, items: usize, init: impl Fn() -> S + Sync + Send, body: impl Fn(&mut S, usize) + Sync + Send) {
        if self.par {
            (0..items).into_par_iter().for_each_init(init, body);
        } else {
            let mut scratch = init();
            (0..items).for_each(|t| body(&mut scratch, t));
        }
    }
}

/// `C = alpha A B + beta C` on the calling thread alone, whatever the size: blocks of at most
/// 256 columns and of a depth that keeps each call below [`MM_SERIAL`], depth blocks after the
/// first accumulating. For GEMMs inside rayon tasks whose summation order is fixed anyway by
/// the caller's blocking (the weight gradients' partial sums), so the split is a function of
/// the sizes alone and the result the same on every machine.
///
/// # Safety
/// As `matrixmultiply::sgemm` for the whole product (C's column stride 1).
#[allow(clippy::too_many_arguments)]
unsafe fn sgemm_serial(m: usize, k: usize, n: usize, alpha: f32, a: *const f32, rsa: usize, csa: usize, b: *const f32, rsb: usize, csb: usize, beta: f32, c: *mut f32, rsc: usize) {
    let nb = n.clamp(1, 256);
    let kb = (MM_SERIAL / (m + nb)).max(1);
    let mut j0 = 0;
    while j0 < n {
        let nn = nb.min(n - j0);
        let mut k0 = 0;
        loop {
            let kk = kb.min(k - k0);
            let b0 = if k0 == 0 { beta } else { 1.0 };
            matrixmultiply::sgemm(m, kk, nn, alpha, a.add(k0 * csa), rsa as isize, csa as isize, b.add(k0 * rsb + j0 * csb), rsb as isize, csb as isize, b0, c.add(j0), rsc as isize, 1);
            k0 += kk;
            if k0 >= k {
                break;
            }
        }
        j0 += nn;
    }
}

/// Writes the im2col columns of output pixels `p0..p0 + n` of one image (`img`: `[c, h, w]`)
/// into `col[row * ld + j]`, row = `(ci, ki, kj)`, zero where the tap falls in the padding.
/// The input rows the tile reads are first copied, per channel, into zero-padded rows split
/// into their `stride` column phases (`x[j * stride + ph]`): then every tap row of an output row
/// is one contiguous copy, with no edge clipping and no strided gather.
fn im2col(img: &[f32], g: &Conv2dGeom, p0: usize, n: usize, col: &mut [f32], ld: usize) {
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

/// `c = weight [o, k] x b [k, n]` (+ bias per row), `b` and `c` row strides given.
///
/// # Safety
/// `b` must address `k` rows of `n` floats at stride `rsb`, `c` `o` rows of `n` at stride `rsc`.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_bias(g: &Conv2dGeom, split: &GemmSplit, weight: &[f32], bias: Option<&[f32]>, b: *const f32, rsb: usize, n: usize, c: *mut f32, rsc: usize) {
    let k = g.depth();
    split.sgemm(g.o, k, n, 1.0, weight.as_ptr(), k, 1, b, rsb, 1, 0.0, c, rsc);
    if let Some(bias) = bias {
        for (oc, &bv) in bias.iter().enumerate() {
            let row = std::slice::from_raw_parts_mut(c.add(oc * rsc), n);
            row.iter_mut().for_each(|v| *v += bv);
        }
    }
}

/// `y[b, o, oy, ox] = bias[o] + sum_{c, ki, kj} x[b, c, oy*s + ki - p, ox*s + kj - p] * w[o, c, ki, kj]`
/// (taps outside the input read 0). `x` is `[b, c, h, w]`, `weight` `[o, c, kh, kw]`, `bias` `[o]`.
pub fn conv2d(x: &[f32], weight: &[f32], bias: Option<&[f32]>, g: &Conv2dGeom) -> Vec<f32> {
    let p = g.pixels();
    let k = g.depth();
    if g.b * g.o * p == 0 {
        return Vec::new();
    }
    if k == 0 {
        return (0..g.b * g.o * p).map(|i| bias.map_or(0.0, |b| b[(i / p) % g.o])).collect();
    }
    // Every path below writes each output element (Winograd: every pixel of every tile row;
    // GEMM paths: every column block of every channel row), so the buffer starts uninitialised.
    let mut y = uninit_output(g.b * g.o * p);
    let out = OutPtr(y.as_mut_ptr() as *mut f32);
    if use_winograd(g) {
        winograd_3x3(x, weight, bias, g, out);
    } else {
        im2col_conv(x, weight, bias, g, out);
    }
    // SAFETY: see above.
    unsafe { assume_init(y) }
}

/// The im2col + GEMM paths of [`conv2d`], writing all of `out` (`[b, o, ho, wo]`).
fn im2col_conv(x: &[f32], weight: &[f32], bias: Option<&[f32]>, g: &Conv2dGeom, out: OutPtr) {
    let (p, k) = (g.pixels(), g.depth());
    let img_len = g.c * g.h * g.w;
    let pointwise = g.kh == 1 && g.kw == 1 && g.stride == 1 && g.padding == 0;
    if p * 2 >= TILE_COLS || pointwise {
        // Tiles are pixel ranges of one image; the GEMM writes straight into the output.
        let per_img = p.div_ceil(TILE_COLS);
        let items = g.b * per_img;
        let split = GemmSplit::new(g.o, k, items);
        split.run(
            items,
            || if pointwise { Vec::new() } else { vec![0f32; k * TILE_COLS.min(p)] },
            |col, t| {
                let (bi, p0) = (t / per_img, (t % per_img) * TILE_COLS);
                let n = TILE_COLS.min(p - p0);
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
            || (vec![0f32; k * per_tile * p], vec![0f32; g.o * per_tile * p]),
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

/// Whether `g` takes the Winograd path: 3x3, stride 1, and channels enough that the GEMMs
/// (depth `c`) stay efficient and the transforms are amortised.
pub fn use_winograd(g: &Conv2dGeom) -> bool {
    g.kh == 3 && g.kw == 3 && g.stride == 1 && g.c >= 16 && g.o >= 16
}

/// Winograd F(2x2, 3x3): per 2x2 output tile, `Y = A^T [sum_c (G g G^T) .* (B^T d B)] A` over the
/// 4x4 input patch `d`; the channel sum is 16 GEMMs `[o, c] x [c, tiles]`, one per patch position.
/// Work items are runs of whole tile rows, so both transforms run along contiguous rows.
fn winograd_3x3(x: &[f32], weight: &[f32], bias: Option<&[f32]>, g: &Conv2dGeom, out: OutPtr) {
    let (c, o) = (g.c, g.o);
    let us = xi_stride(o * c);
    let u = winograd_weights(weight, o, c, us);
    let plan = WinoPlan::new(g);
    let (tw, tc) = (plan.tw, plan.tc);
    let npix = g.pixels();
    (0..plan.items).into_par_iter().for_each_init(
        // V and M start uninitialised: an item writes (and then reads) only their first n
        // columns, and zeroing them per rayon job cost a memset of up to 2 MB each.
        || (uninit_output(16 * plan.vs), uninit_output(16 * plan.ms), WinoScratch::new(&plan)),
        |(v, m, scratch), item| {
            let it = plan.item(g, item);
            let (b0, nimg, ty0, nrows) = it;
            let n = nimg * nrows * tw;
            winograd_input(x, g, &plan, it, v, scratch);
            // m[xi] = u[xi] v[xi]: u[xi] is o x c, v[xi] c x n (stride tc), m[xi] o x n (stride tc).
            plan.per_position(m, plan.ms, |xi, mx| {
                // SAFETY: mx holds o rows of tc >= n floats; u and v hold the slices named above.
                unsafe {
                    matrixmultiply::sgemm(
                        o, c, n, 1.0,
                        u.as_ptr().add(xi * us), c as isize, 1,
                        v.as_ptr().add(xi * plan.vs) as *const f32, tc as isize, 1,
                        0.0,
                        mx.as_mut_ptr() as *mut f32, tc as isize, 1,
                    );
                }
            });
            // Y = A^T M A, A^T = [[1,1,1,0],[0,1,-1,-1]]: the four outputs of each tile over all
            // the item's tiles of one image and channel at once, then into the output rows
            // (tiles past the edge clipped).
            let out = out;
            let len = nrows * tw;
            let (y00, rest) = scratch.quads.split_at_mut(len);
            let (y01, rest) = rest.split_at_mut(len);
            let (y10, rest) = rest.split_at_mut(len);
            let y11 = &mut rest[..len];
            for (im, oc) in (0..nimg).flat_map(|im| (0..o).map(move |oc| (im, oc))) {
                let bv = bias.map_or(0.0, |b| b[oc]);
                // SAFETY: the GEMM above wrote these n columns (len of them per image) of m[xi].
                let mr = |xi: usize| unsafe { init_ref(&m[xi * plan.ms + oc * tc + im * len..][..len]) };
                let (m0, m1, m2, m3) = (mr(0), mr(1), mr(2), mr(3));
                let (m4, m5, m6, m7) = (mr(4), mr(5), mr(6), mr(7));
                let (m8, m9, m10, m11) = (mr(8), mr(9), mr(10), mr(11));
                let (m12, m13, m14, m15) = (mr(12), mr(13), mr(14), mr(15));
                for t in 0..len {
                    // rows of A^T M: s0k = M0k + M1k + M2k, s1k = M1k - M2k - M3k
                    let (s00, s01, s02, s03) = (m0[t] + m4[t] + m8[t], m1[t] + m5[t] + m9[t], m2[t] + m6[t] + m10[t], m3[t] + m7[t] + m11[t]);
                    let (s10, s11, s12, s13) = (m4[t] - m8[t] - m12[t], m5[t] - m9[t] - m13[t], m6[t] - m10[t] - m14[t], m7[t] - m11[t] - m15[t]);
                    y00[t] = s00 + s01 + s02 + bv;
                    y01[t] = s01 - s02 - s03 + bv;
                    y10[t] = s10 + s11 + s12 + bv;
                    y11[t] = s11 - s12 - s13 + bv;
                }
                // SAFETY: this item alone writes the output rows of its tile rows in its images.
                let dst = unsafe { std::slice::from_raw_parts_mut(out.0.add(((b0 + im) * o + oc) * npix) as *mut MaybeUninit<f32>, npix) };
                for r in 0..nrows {
                    let oy = 2 * (ty0 + r);
                    for (half, (ev, od)) in [(&*y00, &*y01), (&*y10, &*y11)].into_iter().enumerate().take(g.ho - oy) {
                        let (ev, od) = (&ev[r * tw..][..tw], &od[r * tw..][..tw]);
                        let row = &mut dst[(oy + half) * g.wo..][..g.wo];
                        for (pair, (&a, &b)) in row.chunks_exact_mut(2).zip(ev.iter().zip(od)) {
                            pair[0].write(a);
                            pair[1].write(b);
                        }
                        if g.wo % 2 == 1 {
                            row[g.wo - 1].write(ev[tw - 1]);
                        }
                    }
                }
            }
        },
    );
}

/// One Winograd work item: `(first image, images, first tile row, tile rows)`.
type WinoItem = (usize, usize, usize, usize);

/// How the Winograd passes (forward and weight gradient) split the 2x2 output tiles into work
/// items. Tiles per item: the V and M chunks (16 x (c + o) x tc floats) fit in about 2 MB. An
/// item is a run of tile rows of one image, or, for small maps, several whole images, so that the
/// GEMMs stay wide (ResNet's late stages have only 1..16 tiles per image).
#[derive(Clone, Copy, Debug)]
struct WinoPlan {
    /// Tile rows and columns of one image.
    th: usize,
    tw: usize,
    /// Tile rows per item (all `th` when `whole`).
    rows: usize,
    /// Images per item (1 unless `whole`).
    ipi: usize,
    /// Tile columns of one item's V and M chunks.
    tc: usize,
    /// Items per image (1 when `whole`).
    per_img: usize,
    /// Number of items.
    items: usize,
    /// Items are groups of whole images.
    whole: bool,
    /// Run the 16 per-position GEMMs of an item in parallel: too few items to fill the threads.
    par_positions: bool,
    /// Input channels.
    c: usize,
    /// Floats between the 16 per-position matrices of V (`c x tc`) and of M (`o x tc`).
    vs: usize,
    ms: usize,
}

/// Floats between consecutive per-position matrices of `len` floats: padded by one cache line,
/// so that the 16 rows a transform reads or writes at once do not all map to the same L1 set
/// (power-of-two sizes, as ResNet's, put them exactly 4 KiB multiples apart).
fn xi_stride(len: usize) -> usize {
    len + 16
}

impl WinoPlan {
    fn new(g: &Conv2dGeom) -> WinoPlan {
        let (th, tw) = (g.ho.div_ceil(2), g.wo.div_ceil(2));
        let target = (32768 / (g.c + g.o)).clamp(16, 256);
        let tiles = th * tw;
        let whole = tiles * 2 <= target;
        // Whole images per item: as many as fit the target, but at most a quarter of the batch
        // (so that there are items for every thread) as long as the GEMMs keep 16 columns (one
        // AVX-512 panel of matrixmultiply).
        let quarter = g.b.div_ceil(4).max(1);
        let ipi = (target / tiles).min(g.b.max(1)).min(if quarter * tiles >= 16 { quarter } else { 16usize.div_ceil(tiles) }).max(1);
        let (rows, ipi) = if whole { (th, ipi) } else { ((target / tw).clamp(1, th), 1) };
        let per_img = th.div_ceil(rows);
        let items = if whole { g.b.div_ceil(ipi) } else { g.b * per_img };
        let par_positions = items < 2 * rayon::current_num_threads();
        let tc = ipi * rows * tw;
        WinoPlan { th, tw, rows, ipi, tc, per_img, items, whole, par_positions, c: g.c, vs: xi_stride(g.c * tc), ms: xi_stride(g.o * tc) }
    }

    fn item(&self, g: &Conv2dGeom, item: usize) -> WinoItem {
        if self.whole {
            (item * self.ipi, self.ipi.min(g.b - item * self.ipi), 0, self.th)
        } else {
            let ty0 = (item % self.per_img) * self.rows;
            (item / self.per_img, 1, ty0, self.rows.min(self.th - ty0))
        }
    }

    /// `f(xi, chunk xi of buf)` for the 16 patch positions, `buf` split into chunks of `len`:
    /// in parallel when the items alone would not fill the threads.
    fn per_position<T: Send>(&self, buf: &mut [T], len: usize, f: impl Fn(usize, &mut [T]) + Sync + Send) {
        let buf = &mut buf[..16 * len];
        if self.par_positions {
            buf.par_chunks_mut(len).enumerate().for_each(|(xi, b)| f(xi, b));
        } else {
            buf.chunks_mut(len).enumerate().for_each(|(xi, b)| f(xi, b));
        }
    }
}

/// Buffers of the Winograd transforms of one item.
struct WinoScratch {
    /// The zero-padded input rows an item reads, `(2 rows + 2) x (2 tw + 2)` per image and channel.
    plane: Vec<f32>,
    /// The four row combinations of one tile row (or, for the gradient, four dy half-rows).
    rows: Vec<f32>,
    /// The four outputs of every tile of one item row block, `4 x rows x tw`.
    quads: Vec<f32>,
}

impl WinoScratch {
    fn new(p: &WinoPlan) -> WinoScratch {
        let wp = 2 * p.tw + 2;
        WinoScratch { plane: vec![0f32; p.ipi * p.c * (2 * p.rows + 2) * wp], rows: vec![0f32; 4 * wp], quads: vec![0f32; 4 * p.rows * p.tw] }
    }
}

/// The input transform of one item: `V[xi][c][t] = (B^T d B)[xi]` of every tile's 4x4 input patch
/// `d` (zero outside the image), B^T = [[1,0,-1,0],[0,1,1,0],[0,-1,1,0],[0,1,0,-1]]. Per input
/// plane the rows the item reads are copied once into a zero-padded block; per tile row the row
/// combination then runs along whole padded rows, the column one over the tiles. Column of tile
/// (image im of the item, tile row r, tx) in V: `(im * nrows + r) * tw + tx`.
fn winograd_input(x: &[f32], g: &Conv2dGeom, p: &WinoPlan, (b0, nimg, ty0, nrows): WinoItem, v: &mut [MaybeUninit<f32>], s: &mut WinoScratch) {
    let (c, tw, tc, pad) = (g.c, p.tw, p.tc, g.padding);
    // Padded row width: every tile's 4 columns lie inside it.
    let wp = 2 * tw + 2;
    let hp = 2 * nrows + 2;
    let len = g.w.min(wp - pad);
    // One zeroing pass for the padded planes of all the item's images and channels (small maps
    // have tiny planes, for which a fill per plane costs more in calls than in stores).
    let planes = &mut s.plane[..nimg * c * hp * wp];
    planes.fill(0.0);
    let rc = &mut s.rows[..4 * wp];
    for (im, ci) in (0..nimg).flat_map(|im| (0..c).map(move |ci| (im, ci))) {
        let plane = &x[((b0 + im) * c + ci) * g.h * g.w..][..g.h * g.w];
        // pp[q][j] = plane[2 ty0 + q - pad][j - pad], 0 outside.
        let pp = &mut planes[(im * c + ci) * hp * wp..][..hp * wp];
        for q in 0..hp {
            let iy = (2 * ty0 + q) as isize - pad as isize;
            if iy >= 0 && iy < g.h as isize {
                pp[q * wp + pad..][..len].copy_from_slice(&plane[iy as usize * g.w..][..len]);
            }
        }
        let pp = &*pp;
        for r in 0..nrows {
            let d = &pp[2 * r * wp..][..4 * wp];
            let (d0, d1, d2, d3) = (&d[..wp], &d[wp..2 * wp], &d[2 * wp..3 * wp], &d[3 * wp..]);
            // Row combinations of B^T d, as even / odd column halves of h = tw + 1 each.
            let h = tw + 1;
            {
                let (lo, hi) = rc.split_at_mut(4 * h);
                let [e0, o0, e1, o1] = four_mut(lo, [0, h, 2 * h, 3 * h], h);
                let [e2, o2, e3, o3] = four_mut(hi, [0, h, 2 * h, 3 * h], h);
                for j in 0..h {
                    let (a, b, c2, e) = ((d0[2 * j], d0[2 * j + 1]), (d1[2 * j], d1[2 * j + 1]), (d2[2 * j], d2[2 * j + 1]), (d3[2 * j], d3[2 * j + 1]));
                    (e0[j], o0[j]) = (a.0 - c2.0, a.1 - c2.1);
                    (e1[j], o1[j]) = (b.0 + c2.0, b.1 + c2.1);
                    (e2[j], o2[j]) = (c2.0 - b.0, c2.1 - b.1);
                    (e3[j], o3[j]) = (b.0 - e.0, b.1 - e.1);
                }
            }
            let col = ci * tc + (im * nrows + r) * tw;
            for i in 0..4 {
                let (e, od) = (&rc[2 * i * h..][..h], &rc[(2 * i + 1) * h..][..h]);
                let [v0, v1, v2, v3] = four_mut(v, [0, 1, 2, 3].map(|jj| (i * 4 + jj) * p.vs + col), tw);
                for tx in 0..tw {
                    v0[tx].write(e[tx] - e[tx + 1]);
                    v1[tx].write(od[tx] + e[tx + 1]);
                    v2[tx].write(e[tx + 1] - od[tx]);
                    v3[tx].write(od[tx] - od[tx + 1]);
                }
            }
        }
    }
}

/// Four disjoint windows of `len` elements of `buf` at increasing offsets `at` (each window
/// ending before the next begins), borrowed together so that loops over them vectorise.
fn four_mut<T>(buf: &mut [T], at: [usize; 4], len: usize) -> [&mut [T]; 4] {
    let (a, rest) = buf.split_at_mut(at[1]);
    let (b, rest) = rest.split_at_mut(at[2] - at[1]);
    let (c, d) = rest.split_at_mut(at[3] - at[2]);
    [&mut a[at[0]..at[0] + len], &mut b[..len], &mut c[..len], &mut d[..len]]
}

/// The output-gradient transform of one item, the adjoint of the forward's output transform:
/// `M[xi][o][t] = (A dY A^T)[xi]` of every tile's 2x2 block of `dy` (0 past the edge), with
/// A^T = [[1,1,1,0],[0,1,-1,-1]]. Columns as in [`winograd_input`].
fn winograd_grad(dy: &[f32], g: &Conv2dGeom, p: &WinoPlan, (b0, nimg, ty0, nrows): WinoItem, m: &mut [MaybeUninit<f32>], s: &mut WinoScratch) {
    let (o, tw, tc, npix) = (g.o, p.tw, p.tc, g.pixels());
    let (e0, rest) = s.rows.split_at_mut(tw);
    let (o0, rest) = rest.split_at_mut(tw);
    let (e1, rest) = rest.split_at_mut(tw);
    let o1 = &mut rest[..tw];
    // Even / odd columns of output row oy of a plane into (e, od), zeros past the edge.
    let split = |plane: &[f32], oy: usize, e: &mut [f32], od: &mut [f32]| {
        if oy >= g.ho {
            e.fill(0.0);
            od.fill(0.0);
            return;
        }
        let row = &plane[oy * g.wo..][..g.wo];
        for ((pair, ev), ov) in row.chunks_exact(2).zip(e.iter_mut()).zip(od.iter_mut()) {
            *ev = pair[0];
            *ov = pair[1];
        }
        if g.wo % 2 == 1 {
            e[tw - 1] = row[g.wo - 1];
            od[tw - 1] = 0.0;
        }
    };
    for (im, oc) in (0..nimg).flat_map(|im| (0..o).map(move |oc| (im, oc))) {
        let plane = &dy[((b0 + im) * o + oc) * npix..][..npix];
        for r in 0..nrows {
            let oy = 2 * (ty0 + r);
            split(plane, oy, e0, o0);
            split(plane, oy + 1, e1, o1);
            let col = (im * nrows + r) * tw;
            // Row i of A q for each tile, as its two columns (a, b): q0, q0 + q1, q0 - q1, -q1.
            for i in 0..4 {
                let mi = four_mut(m, [0, 1, 2, 3].map(|jj| (i * 4 + jj) * p.ms + oc * tc + col), tw);
                match i {
                    0 => put_grad_row(mi, |tx| (e0[tx], o0[tx])),
                    1 => put_grad_row(mi, |tx| (e0[tx] + e1[tx], o0[tx] + o1[tx])),
                    2 => put_grad_row(mi, |tx| (e0[tx] - e1[tx], o0[tx] - o1[tx])),
                    _ => put_grad_row(mi, |tx| (-e1[tx], -o1[tx])),
                }
            }
        }
    }
}

/// `(a, a + b, a - b, -b)` of each tile's row `(a, b) = f(tx)` into the four M rows of one row
/// of `A q A^T`.
#[inline(always)]
fn put_grad_row(m: [&mut [MaybeUninit<f32>]; 4], f: impl Fn(usize) -> (f32, f32)) {
    let [m0, m1, m2, m3] = m;
    for tx in 0..m0.len() {
        let (a, b) = f(tx);
        m0[tx].write(a);
        m1[tx].write(a + b);
        m2[tx].write(a - b);
        m3[tx].write(-b);
    }
}

/// Weight gradient of a Winograd-eligible conv ([`use_winograd`]): with U = G f G^T the forward
/// is linear in U, so `dw = G^T [sum over tiles of V .* (A dY A^T)] G`: per patch position a GEMM
/// `[o, tiles] x [tiles, c]`, 2.25x fewer multiplies than the im2col GEMM. Items are accumulated
/// in [`BACKWARD_CHUNKS`] fixed partial sums added in order (deterministic).
fn winograd_backward_weight(x: &[f32], dy: &[f32], g: &Conv2dGeom) -> Vec<f32> {
    let (c, o) = (g.c, g.o);
    let plan = WinoPlan::new(g);
    let (tw, tc) = (plan.tw, plan.tc);
    let ss = xi_stride(o * c);
    let items: Vec<usize> = (0..plan.items).collect();
    let per_chunk = items.len().div_ceil(BACKWARD_CHUNKS);
    let partials: Vec<Vec<f32>> = items
        .par_chunks(per_chunk)
        .map(|chunk| {
            let mut s = vec![0f32; 16 * ss];
            // Uninitialised: each item writes the n columns its GEMMs read.
            let (mut v, mut m) = (uninit_output(16 * plan.vs), uninit_output(16 * plan.ms));
            let mut scratch = WinoScratch::new(&plan);
            for &item in chunk {
                let it = plan.item(g, item);
                let n = it.1 * it.3 * tw;
                winograd_input(x, g, &plan, it, &mut v, &mut scratch);
                winograd_grad(dy, g, &plan, it, &mut m, &mut scratch);
                plan.per_position(&mut s, ss, |xi, sx| {
                    // SAFETY: m[xi] is o x n (stride tc), v[xi] c x n (stride tc, read transposed),
                    // sx o x c.
                    unsafe {
                        sgemm_serial(o, n, c, 1.0, m.as_ptr().add(xi * plan.ms) as *const f32, tc, 1, v.as_ptr().add(xi * plan.vs) as *const f32, 1, tc, 1.0, sx.as_mut_ptr(), c);
                    }
                });
            }
            s
        })
        .collect();
    let mut s = partials[0].clone();
    for part in &partials[1..] {
        s.iter_mut().zip(part).for_each(|(a, b)| *a += b);
    }
    winograd_weight_grad(&s, o, c, ss)
}

/// `(a, b, d) -> (a, (a + b + d) / 2, (a - b + d) / 2, d)` elementwise: G = [[1,0,0],[.5,.5,.5],
/// [.5,-.5,.5],[0,0,1]] applied to columns held as three slices, into four consecutive rows of
/// `out`. Slices, not per-filter scalars, so the filter transforms vectorise over channels.
#[inline(always)]
fn apply_g(a: &[f32], b: &[f32], d: &[f32], out: &mut [f32]) {
    let n = a.len();
    let (b, d) = (&b[..n], &d[..n]);
    let (o0, rest) = out.split_at_mut(n);
    let (o1, rest) = rest.split_at_mut(n);
    let (o2, o3) = rest.split_at_mut(n);
    let o3 = &mut o3[..n];
    for i in 0..n {
        let (x, y, z) = (a[i], b[i], d[i]);
        o0[i] = x;
        o1[i] = 0.5 * (x + y + z);
        o2[i] = 0.5 * (x - y + z);
        o3[i] = z;
    }
}

/// `(s0, s1, s2, s3) -> (s0 + (s1 + s2) / 2, (s1 - s2) / 2, (s1 + s2) / 2 + s3)` elementwise:
/// G^T applied to columns held as four slices, into three consecutive rows of `out`.
#[inline(always)]
fn apply_gt(s0: &[f32], s1: &[f32], s2: &[f32], s3: &[f32], out: &mut [f32]) {
    let n = s0.len();
    let (s1, s2, s3) = (&s1[..n], &s2[..n], &s3[..n]);
    let (o0, rest) = out.split_at_mut(n);
    let (o1, o2) = rest.split_at_mut(n);
    let o2 = &mut o2[..n];
    for i in 0..n {
        let h = 0.5 * (s1[i] + s2[i]);
        o0[i] = s0[i] + h;
        o1[i] = 0.5 * (s1[i] - s2[i]);
        o2[i] = h + s3[i];
    }
}

/// `u[xi][oc][ci] = (G f G^T)[xi]` for every 3x3 filter `f = weight[oc][ci]`, the 16 matrices
/// `us` floats apart. Per output channel over all input channels at once: taps gathered into
/// rows, G applied along the filter's columns and then its rows, 16 contiguous rows copied out.
fn winograd_weights(weight: &[f32], o: usize, c: usize, us: usize) -> Vec<f32> {
    let mut u = vec![0f32; 16 * us];
    let (mut taps, mut gf, mut uo) = (vec![0f32; 9 * c], vec![0f32; 12 * c], vec![0f32; 16 * c]);
    for oc in 0..o {
        for (ci, f) in weight[oc * c * 9..][..c * 9].chunks_exact(9).enumerate() {
            for (t, &v) in f.iter().enumerate() {
                taps[t * c + ci] = v;
            }
        }
        let tap = |t: usize| &taps[t * c..][..c];
        // gf[(j * 4 + i) * c + ci] = (G f)[i][j]: G down each filter column j.
        for j in 0..3 {
            apply_g(tap(j), tap(3 + j), tap(6 + j), &mut gf[j * 4 * c..][..4 * c]);
        }
        // uo[(i * 4 + j) * c + ci] = (G f G^T)[i][j]: G along each row i of G f.
        for i in 0..4 {
            let row = |j: usize| &gf[(j * 4 + i) * c..][..c];
            apply_g(row(0), row(1), row(2), &mut uo[i * 4 * c..][..4 * c]);
        }
        for xi in 0..16 {
            u[xi * us + oc * c..][..c].copy_from_slice(&uo[xi * c..][..c]);
        }
    }
    u
}

/// `dw[oc][ci] = G^T S[oc][ci] G` (3x3) from the 16 per-position sums `s[xi][oc][ci]` (`ss`
/// floats apart), G^T = [[1,.5,.5,0],[0,.5,-.5,0],[0,.5,.5,1]]; vectorised over input channels
/// as [`winograd_weights`].
fn winograd_weight_grad(s: &[f32], o: usize, c: usize, ss: usize) -> Vec<f32> {
    let mut dw = vec![0f32; o * c * 9];
    let (mut t, mut fo) = (vec![0f32; 12 * c], vec![0f32; 9 * c]);
    for oc in 0..o {
        let sv = |i: usize, j: usize| &s[(i * 4 + j) * ss + oc * c..][..c];
        // t[(j * 3 + i) * c + ci] = (G^T S)[i][j]: G^T down each column j of S.
        for j in 0..4 {
            apply_gt(sv(0, j), sv(1, j), sv(2, j), sv(3, j), &mut t[j * 3 * c..][..3 * c]);
        }
        // fo[(i * 3 + j) * c + ci] = (G^T S G)[i][j]: G^T along each row i of G^T S.
        for i in 0..3 {
            let col = |j: usize| &t[(j * 3 + i) * c..][..c];
            apply_gt(col(0), col(1), col(2), col(3), &mut fo[i * 3 * c..][..3 * c]);
        }
        for (ci, f) in dw[oc * c * 9..][..c * 9].chunks_exact_mut(9).enumerate() {
            for (k, v) in f.iter_mut().enumerate() {
                *v = fo[k * c + ci];
            }
        }
    }
    dw
}

/// The definition, loop by loop: the reference the fast path is tested against.
pub fn conv2d_naive(x: &[f32], weight: &[f32], bias: Option<&[f32]>, g: &Conv2dGeom) -> Vec<f32> {
    let mut y = vec![0f32; g.b * g.o * g.pixels()];
    for bi in 0..g.b {
        for oc in 0..g.o {
            for oy in 0..g.ho {
                for ox in 0..g.wo {
                    let mut acc = bias.map_or(0.0, |b| b[oc] as f64);
                    for ci in 0..g.c {
                        for ki in 0..g.kh {
                            for kj in 0..g.kw {
                                let iy = (oy * g.stride + ki) as isize - g.padding as isize;
                                let ix = (ox * g.stride + kj) as isize - g.padding as isize;
                                if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
                                    continue;
                                }
                                let xv = x[((bi * g.c + ci) * g.h + iy as usize) * g.w + ix as usize];
                                let wv = weight[((oc * g.c + ci) * g.kh + ki) * g.kw + kj];
                                acc += xv as f64 * wv as f64;
                            }
                        }
                    }
                    y[((bi * g.o + oc) * g.ho + oy) * g.wo + ox] = acc as f32;
                }
            }
        }
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rand(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    #[test]
    fn box_filter_stride2_pad1_hand_computed() {
        // x = 0..16 on a 4x4 image; 3x3 box of ones, stride 2, padding 1 -> 2x2 output.
        let x: Vec<f32> = (0..16).map(|v| v as f32).collect();
        let w = vec![1.0; 9];
        let g = Conv2dGeom::new([1, 1, 4, 4], [1, 1, 3, 3], 2, 1).unwrap();
        assert_eq!((g.ho, g.wo), (2, 2));
        // (0,0): rows -1..1, cols -1..1 -> x[0,0..2] + x[1,0..2] = 0+1+4+5 = 10
        // (0,1): rows -1..1, cols 1..3 -> 1+2+3+5+6+7 = 24
        // (1,0): rows 1..3, cols -1..1 -> 4+5+8+9+12+13 = 51
        // (1,1): rows 1..3, cols 1..3 -> 5+6+7+9+10+11+13+14+15 = 90
        let want = vec![10.0, 24.0, 51.0, 90.0];
        assert_eq!(conv2d(&x, &w, None, &g), want);
        assert_eq!(conv2d_naive(&x, &w, None, &g), want);
        assert_eq!(conv2d(&x, &w, Some(&[0.5]), &g), vec![10.5, 24.5, 51.5, 90.5]);
    }

    fn check(x: [usize; 4], w: [usize; 4], stride: usize, padding: usize, bias: bool) {
        let g = Conv2dGeom::new(x, w, stride, padding).unwrap();
        let xv = rand(x.iter().product(), 1);
        let wv = rand(w.iter().product(), 2);
        let bv = rand(w[0], 3);
        let b = bias.then_some(&bv[..]);
        let got = conv2d(&xv, &wv, b, &g);
        let want = conv2d_naive(&xv, &wv, b, &g);
        for (i, (a, e)) in got.iter().zip(&want).enumerate() {
            assert!((a - e).abs() <= 1e-4 + 1e-4 * e.abs(), "{x:?} {w:?} s{stride} p{padding}: [{i}] {a} vs {e}");
        }
    }

    #[test]
    fn matches_naive_on_odd_shapes() {
        check([2, 3, 17, 13], [5, 3, 3, 3], 1, 1, true);
        check([2, 3, 17, 13], [4, 3, 5, 5], 2, 2, false);
        check([1, 5, 9, 11], [3, 5, 1, 1], 1, 0, true);
        check([3, 5, 9, 11], [3, 5, 1, 1], 2, 0, true);
        check([2, 2, 6, 7], [3, 2, 3, 2], 3, 2, true);
        check([1, 1, 3, 3], [1, 1, 5, 5], 1, 1, false);
    }

    #[test]
    fn winograd_matches_naive() {
        // Odd output sizes (partial 2x2 tiles), paddings 0..2, tile chunks split across images.
        for (x, w, p) in [
            ([2, 16, 17, 13], [16, 16, 3, 3], 1),
            ([1, 20, 9, 11], [17, 20, 3, 3], 0),
            ([3, 16, 7, 6], [24, 16, 3, 3], 2),
            ([1, 64, 40, 36], [32, 64, 3, 3], 1),
            // Small maps: several whole images per work item, and a partial last item.
            ([7, 16, 4, 4], [16, 16, 3, 3], 1),
            ([5, 32, 3, 5], [16, 32, 3, 3], 1),
            ([70, 16, 4, 4], [16, 16, 3, 3], 1),
        ] {
            assert!(use_winograd(&Conv2dGeom::new(x, w, 1, p).unwrap()));
            check(x, w, 1, p, true);
            check(x, w, 1, p, false);
        }
    }

    #[test]
    fn large_maps_use_pixel_tiles() {
        // 50x50 = 2500 pixels > TILE_COLS / 2: the per-image tiled path with a partial last tile.
        check([2, 3, 50, 50], [4, 3, 3, 3], 1, 1, true);
        check([1, 4, 70, 64], [2, 4, 1, 1], 1, 0, false);
    }

    #[test]
    fn rejects_zero_stride_and_oversized_kernel() {
        assert!(Conv2dGeom::new([1, 1, 4, 4], [1, 1, 3, 3], 0, 0).is_none());
        assert!(Conv2dGeom::new([1, 1, 2, 2], [1, 1, 5, 5], 1, 1).is_none());
        assert!(Conv2dGeom::new([1, 1, 2, 2], [1, 1, 4, 4], 1, 1).is_some());
    }
}

// ---- Backward (issue 3): input and weight gradients. GPU twin: shaders/conv2d_backward.wgsl. ----

/// Partial weight-gradient accumulators: a fixed count (not the thread count), so the summation
/// order, and therefore the result, is the same on every machine.
const BACKWARD_CHUNKS: usize = 8;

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
    if use_winograd(g) {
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

#[cfg(test)]
mod backward_tests {
    use super::*;

    fn rand(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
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
        ] {
            let g = Conv2dGeom::new(x, w, s, p).unwrap();
            let xv = rand(x.iter().product(), 1);
            let wv = rand(w.iter().product(), 2);
            let dy = rand(g.b * g.o * g.pixels(), 3);
            let (dx, dw) = naive(&xv, &wv, &dy, &g);
            close(&conv2d_backward_input(&dy, &wv, &g), &dx, &format!("dx {g:?}"));
            close(&conv2d_backward_weight(&xv, &dy, &g), &dw, &format!("dw {g:?}"));
        }
    }
}
