//! 2-D convolution on the CPU (NCHW, groups = 1, zero padding). 3x3 stride-1 convs with enough
//! channels use Winograd F(2x2, 3x3) (2.25x fewer multiplies; the CPU is GEMM-bound, so this is
//! the lever that matters); other convs im2col over column tiles that fit in cache, then
//! `matrixmultiply::sgemm`; unpadded stride-1 1x1 convs read the input directly as the GEMM's
//! right operand. GPU twin: `shaders/conv2d.wgsl` (direct implicit GEMM).

use rayon::prelude::*;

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

/// Writes the im2col columns of output pixels `p0..p0 + n` of one image (`img`: `[c, h, w]`)
/// into `col[row * ld + j]`, row = `(ci, ki, kj)`, zero where the tap falls in the padding.
fn im2col(img: &[f32], g: &Conv2dGeom, p0: usize, n: usize, col: &mut [f32], ld: usize) {
    let (s, pad) = (g.stride as isize, g.padding as isize);
    for ci in 0..g.c {
        let plane = &img[ci * g.h * g.w..][..g.h * g.w];
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = &mut col[((ci * g.kh + ki) * g.kw + kj) * ld..][..n];
                // Output x range whose input x = ox*s + kj - pad lies inside [0, w).
                let off = kj as isize - pad;
                let lo = if off >= 0 { 0 } else { ((-off) + s - 1) / s } as usize;
                let hi = if (g.w as isize) <= off { 0 } else { ((g.w as isize - off + s - 1) / s) as usize };
                let (lo, hi) = (lo.min(g.wo), hi.min(g.wo).max(lo.min(g.wo)));
                let mut j = 0;
                let mut p = p0;
                while j < n {
                    let oy = p / g.wo;
                    let ox0 = p % g.wo;
                    let len = (g.wo - ox0).min(n - j);
                    let dst = &mut row[j..j + len];
                    let iy = oy as isize * s + ki as isize - pad;
                    if iy < 0 || iy >= g.h as isize {
                        dst.fill(0.0);
                    } else {
                        let src = &plane[iy as usize * g.w..][..g.w];
                        let (a, b) = (lo.clamp(ox0, ox0 + len), hi.clamp(ox0, ox0 + len));
                        dst[..a - ox0].fill(0.0);
                        dst[b - ox0..].fill(0.0);
                        if b > a {
                            let first = (a as isize * s + off) as usize;
                            if s == 1 {
                                dst[a - ox0..b - ox0].copy_from_slice(&src[first..first + (b - a)]);
                            } else {
                                for (d, k) in dst[a - ox0..b - ox0].iter_mut().zip((first..).step_by(g.stride)) {
                                    *d = src[k];
                                }
                            }
                        }
                    }
                    j += len;
                    p += len;
                }
            }
        }
    }
}

/// `c = weight [o, k] x b [k, n]` (+ bias per row), `b` and `c` row strides given.
///
/// # Safety
/// `b` must address `k` rows of `n` floats at stride `rsb`, `c` `o` rows of `n` at stride `rsc`.
unsafe fn gemm_bias(g: &Conv2dGeom, weight: &[f32], bias: Option<&[f32]>, b: *const f32, rsb: usize, n: usize, c: *mut f32, rsc: usize) {
    let k = g.depth();
    matrixmultiply::sgemm(g.o, k, n, 1.0, weight.as_ptr(), k as isize, 1, b, rsb as isize, 1, 0.0, c, rsc as isize, 1);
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
    let mut y = vec![0f32; g.b * g.o * p];
    if y.is_empty() {
        return y;
    }
    if k == 0 {
        if let Some(bias) = bias {
            for (i, v) in y.iter_mut().enumerate() {
                *v = bias[(i / p) % g.o];
            }
        }
        return y;
    }
    if use_winograd(g) {
        winograd_3x3(x, weight, bias, g, &mut y);
        return y;
    }
    let img_len = g.c * g.h * g.w;
    let out = OutPtr(y.as_mut_ptr());
    let pointwise = g.kh == 1 && g.kw == 1 && g.stride == 1 && g.padding == 0;
    if p * 2 >= TILE_COLS || pointwise {
        // Tiles are pixel ranges of one image; the GEMM writes straight into the output.
        let per_img = p.div_ceil(TILE_COLS);
        (0..g.b * per_img).into_par_iter().for_each_init(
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
                        gemm_bias(g, weight, bias, img.as_ptr().add(p0), p, n, c, p);
                    } else {
                        im2col(img, g, p0, n, col, n);
                        gemm_bias(g, weight, bias, col.as_ptr(), n, n, c, p);
                    }
                }
            },
        );
    } else {
        // Small maps: several whole images per tile, GEMM into a scratch [o, imgs * p], scattered.
        let per_tile = (TILE_COLS / p).max(1);
        let tiles = g.b.div_ceil(per_tile);
        (0..tiles).into_par_iter().for_each_init(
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
                    gemm_bias(g, weight, bias, col.as_ptr(), n, n, tmp.as_mut_ptr(), n);
                    for i in 0..imgs {
                        for oc in 0..g.o {
                            let src = &tmp[oc * n + i * p..][..p];
                            let dst = std::slice::from_raw_parts_mut(out.0.add(((b0 + i) * g.o + oc) * p), p);
                            dst.copy_from_slice(src);
                        }
                    }
                }
            },
        );
    }
    y
}

/// Whether `g` takes the Winograd path: 3x3, stride 1, and channels enough that the GEMMs
/// (depth `c`) stay efficient and the transforms are amortised.
pub fn use_winograd(g: &Conv2dGeom) -> bool {
    g.kh == 3 && g.kw == 3 && g.stride == 1 && g.c >= 16 && g.o >= 16
}

/// Winograd F(2x2, 3x3): per 2x2 output tile, `Y = A^T [sum_c (G g G^T) .* (B^T d B)] A` over the
/// 4x4 input patch `d`; the channel sum is 16 GEMMs `[o, c] x [c, tiles]`, one per patch position.
/// Work items are runs of whole tile rows, so both transforms run along contiguous rows.
fn winograd_3x3(x: &[f32], weight: &[f32], bias: Option<&[f32]>, g: &Conv2dGeom, y: &mut [f32]) {
    let (c, o) = (g.c, g.o);
    let (th, tw) = (g.ho.div_ceil(2), g.wo.div_ceil(2));
    // u[xi][o][c] = (G f G^T)[xi] with G = [[1,0,0],[.5,.5,.5],[.5,-.5,.5],[0,0,1]].
    let mut u = vec![0f32; 16 * o * c];
    for oc in 0..o {
        for ci in 0..c {
            let f = &weight[(oc * c + ci) * 9..][..9];
            let mut gf = [[0f32; 3]; 4];
            for j in 0..3 {
                let (a, b, d) = (f[j], f[3 + j], f[6 + j]);
                gf[0][j] = a;
                gf[1][j] = 0.5 * (a + b + d);
                gf[2][j] = 0.5 * (a - b + d);
                gf[3][j] = d;
            }
            for (i, r) in gf.iter().enumerate() {
                let row = [r[0], 0.5 * (r[0] + r[1] + r[2]), 0.5 * (r[0] - r[1] + r[2]), r[2]];
                for (j, v) in row.into_iter().enumerate() {
                    u[((i * 4 + j) * o + oc) * c + ci] = v;
                }
            }
        }
    }
    // Tiles per work item: V and M chunks (16 x (c + o) x tc floats) fit in about 2 MB. An item
    // is a run of tile rows of one image, or, for small maps, several whole images, so that the
    // GEMMs stay wide (ResNet's late stages have only 4..16 tiles per image).
    let target = (32768 / (c + o)).clamp(16, 256);
    let tiles = th * tw;
    let whole = tiles * 2 <= target;
    let (rows, ipi) = if whole { (th, target / tiles) } else { ((target / tw).clamp(1, th), 1) };
    let tc = ipi * rows * tw;
    let per_img = th.div_ceil(rows);
    let items = if whole { g.b.div_ceil(ipi) } else { g.b * per_img };
    // Padded input row width: every tile's 4 columns lie inside it.
    let wp = 2 * tw + 2;
    let out = OutPtr(y.as_mut_ptr());
    let npix = g.pixels();
    (0..items).into_par_iter().for_each_init(
        || (vec![0f32; 16 * c * tc], vec![0f32; 16 * o * tc], vec![0f32; 4 * wp], vec![0f32; 2 * (tw + 1)], vec![0f32; 10 * tw]),
        |(v, m, prow, eo, sy), item| {
            let (b0, nimg, ty0) =
                if whole { (item * ipi, ipi.min(g.b - item * ipi), 0) } else { (item / per_img, 1, (item % per_img) * rows) };
            let nrows = rows.min(th - ty0);
            let n = nimg * nrows * tw;
            // V[xi][c][t] = (B^T d B)[xi], B^T = [[1,0,-1,0],[0,1,1,0],[0,-1,1,0],[0,1,0,-1]]:
            // the row combination runs on whole padded rows, the column one on even/odd halves.
            // Column of tile (image im, row r, tx) in V and M: (im * nrows + r) * tw + tx.
            for (im, ci) in (0..nimg).flat_map(|im| (0..c).map(move |ci| (im, ci))) {
                let rb = im * nrows;
                let plane = &x[((b0 + im) * c + ci) * g.h * g.w..][..g.h * g.w];
                for r in 0..nrows {
                    let ty = ty0 + r;
                    for k in 0..4 {
                        let dst = &mut prow[k * wp..][..wp];
                        let iy = (2 * ty + k) as isize - g.padding as isize;
                        if iy < 0 || iy >= g.h as isize {
                            dst.fill(0.0);
                        } else {
                            let len = g.w.min(wp - g.padding);
                            dst[..g.padding].fill(0.0);
                            dst[g.padding..g.padding + len].copy_from_slice(&plane[iy as usize * g.w..][..len]);
                            dst[g.padding + len..].fill(0.0);
                        }
                    }
                    let (p0, rest) = prow.split_at(wp);
                    let (p1, rest) = rest.split_at(wp);
                    let (p2, p3) = rest.split_at(wp);
                    for i in 0..4 {
                        let (e, od) = eo.split_at_mut(tw + 1);
                        let (e, od) = (&mut e[..tw + 1], &mut od[..tw + 1]);
                        match i {
                            0 => row_comb(p0, p2, e, od, |a, b| a - b),
                            1 => row_comb(p1, p2, e, od, |a, b| a + b),
                            2 => row_comb(p2, p1, e, od, |a, b| a - b),
                            _ => row_comb(p1, p3, e, od, |a, b| a - b),
                        }
                        let at = |jj: usize| ((i * 4 + jj) * c + ci) * tc + (rb + r) * tw;
                        let v0 = &mut v[at(0)..][..tw];
                        for (tx, d) in v0.iter_mut().enumerate() {
                            *d = e[tx] - e[tx + 1];
                        }
                        let v1 = &mut v[at(1)..][..tw];
                        for (tx, d) in v1.iter_mut().enumerate() {
                            *d = od[tx] + e[tx + 1];
                        }
                        let v2 = &mut v[at(2)..][..tw];
                        for (tx, d) in v2.iter_mut().enumerate() {
                            *d = e[tx + 1] - od[tx];
                        }
                        let v3 = &mut v[at(3)..][..tw];
                        for (tx, d) in v3.iter_mut().enumerate() {
                            *d = od[tx] - od[tx + 1];
                        }
                    }
                }
            }
            for xi in 0..16 {
                // SAFETY: u[xi] is o x c, v[xi] c x n (stride tc), m[xi] o x n (stride tc).
                unsafe {
                    matrixmultiply::sgemm(
                        o, c, n, 1.0,
                        u.as_ptr().add(xi * o * c), c as isize, 1,
                        v.as_ptr().add(xi * c * tc), tc as isize, 1,
                        0.0,
                        m.as_mut_ptr().add(xi * o * tc), tc as isize, 1,
                    );
                }
            }
            // Y = A^T M A, A^T = [[1,1,1,0],[0,1,-1,-1]], a tile row at a time into even / odd
            // output columns, then interleaved; tiles past the edge are clipped.
            let out = out;
            let (s, yr) = sy.split_at_mut(8 * tw);
            for (im, oc) in (0..nimg).flat_map(|im| (0..o).map(move |oc| (im, oc))) {
                let rb = im * nrows;
                let bv = bias.map_or(0.0, |b| b[oc]);
                // SAFETY: this item alone writes the output rows of its tile rows in its images.
                let dst = unsafe { std::slice::from_raw_parts_mut(out.0.add(((b0 + im) * o + oc) * npix), npix) };
                for r in 0..nrows {
                    let mr = |xi: usize| &m[(xi * o + oc) * tc + (rb + r) * tw..][..tw];
                    for k in 0..4 {
                        let (a, b, cc, d) = (mr(k), mr(4 + k), mr(8 + k), mr(12 + k));
                        let (s0, s1) = s[2 * k * tw..(2 * k + 2) * tw].split_at_mut(tw);
                        for tx in 0..tw {
                            s0[tx] = a[tx] + b[tx] + cc[tx];
                            s1[tx] = b[tx] - cc[tx] - d[tx];
                        }
                    }
                    let sk = |k: usize, half: usize| &s[(2 * k + half) * tw..][..tw];
                    let oy = 2 * (ty0 + r);
                    for half in 0..2.min(g.ho - oy) {
                        let (q0, q1, q2, q3) = (sk(0, half), sk(1, half), sk(2, half), sk(3, half));
                        let (ev, od) = yr[..2 * tw].split_at_mut(tw);
                        for tx in 0..tw {
                            ev[tx] = q0[tx] + q1[tx] + q2[tx] + bv;
                            od[tx] = q1[tx] - q2[tx] - q3[tx] + bv;
                        }
                        let row = &mut dst[(oy + half) * g.wo..][..g.wo];
                        for (pair, (&a, &b)) in row.chunks_exact_mut(2).zip(ev.iter().zip(od.iter())) {
                            pair[0] = a;
                            pair[1] = b;
                        }
                        if g.wo % 2 == 1 {
                            row[g.wo - 1] = ev[tw - 1];
                        }
                    }
                }
            }
        },
    );
}

/// One row of `B^T d`: `f(p, q)` over a pair of padded rows, split into even and odd columns
/// (the column step of the transform then reads both halves contiguously).
#[inline(always)]
fn row_comb(p: &[f32], q: &[f32], e: &mut [f32], od: &mut [f32], f: impl Fn(f32, f32) -> f32) {
    for (k, (pp, qq)) in p.chunks_exact(2).zip(q.chunks_exact(2)).enumerate().take(e.len()) {
        e[k] = f(pp[0], qq[0]);
        od[k] = f(pp[1], qq[1]);
    }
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
    items.par_chunks(per_img).for_each_init(
        || (Vec::new(), Vec::new()),
        |(dyt, dcol): &mut (Vec<f32>, Vec<f32>), group| {
            for &item in group {
                let (b0, imgs, p0, n) = item;
                let cols = imgs * n;
                dyt.resize(g.o * cols, 0.0);
                dcol.resize(k * cols, 0.0);
                gather_dy(dy, g, item, dyt);
                // SAFETY: dcol is k x cols, dyt o x cols, weight o x k (read transposed).
                unsafe {
                    matrixmultiply::sgemm(k, g.o, cols, 1.0, weight.as_ptr(), 1, k as isize, dyt.as_ptr(), cols as isize, 1, 0.0, dcol.as_mut_ptr(), cols as isize, 1);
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
                    matrixmultiply::sgemm(g.o, cols, k, 1.0, dyt.as_ptr(), cols as isize, 1, col.as_ptr(), 1, cols as isize, 1.0, dw.as_mut_ptr(), k as isize, 1);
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
