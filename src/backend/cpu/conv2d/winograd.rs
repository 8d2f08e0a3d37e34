//! Winograd F(2x2, 3x3) for 3x3 stride-1 convs with enough channels (2.25x fewer multiplies;
//! the CPU is GEMM-bound, so this is the lever that matters): the forward (and so the input
//! gradient, the forward of the flipped kernel) and the weight gradient.

use crate::backend::cpu::alloc::uninit_output;
use super::backward::BACKWARD_CHUNKS;
use super::gemm::sgemm_serial;
use super::{init_ref, OutPtr};
use crate::backend::desc::Conv2dGeom;
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Winograd F(2x2, 3x3): per 2x2 output tile, `Y = A^T [sum_c (G g G^T) .* (B^T d B)] A` over the
/// 4x4 input patch `d`; the channel sum is 16 GEMMs `[o, c] x [c, tiles]`, one per patch position.
/// Work items are runs of whole tile rows, so both transforms run along contiguous rows.
pub(super) fn winograd_3x3(x: &[f32], weight: &[f32], bias: Option<&[f32]>, g: &Conv2dGeom, out: OutPtr) {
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
                    crate::backend::cpu::sgemm::sgemm(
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
        // 16-column panel of the GEMM).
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

/// Weight gradient of a Winograd-eligible conv ([`winograd_eligible`](super::winograd_eligible)): with U = G f G^T the forward
/// is linear in U, so `dw = G^T [sum over tiles of V .* (A dY A^T)] G`: per patch position a GEMM
/// `[o, tiles] x [tiles, c]`, 2.25x fewer multiplies than the im2col GEMM. Items are accumulated
/// in [`BACKWARD_CHUNKS`] fixed partial sums added in order (deterministic).
pub(super) fn winograd_backward_weight(x: &[f32], dy: &[f32], g: &Conv2dGeom) -> Vec<f32> {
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
