//! Farthest point sampling on the CPU. GPU twin: `shaders/fps.wgsl` (same arithmetic, same ties).
//!
//! Each cloud is reordered along a Morton curve (a counting sort over a 16x16x16 grid) and cut
//! into blocks of [`BLOCK`] spatially close points, stored SoA (x, y, z, min-distance). Each
//! block keeps its bounding box and its current best (max min-distance, lowest original index).
//! When a new point is chosen, a block whose box is at least its current max away cannot change
//! and is skipped — exactly, because correctly rounded f32 arithmetic is monotone, so the box
//! bound computed in f32 never exceeds any computed point distance. The blocks that are updated
//! run a packed-SIMD loop (AVX2 intrinsics on x86-64 when present, else a portable loop the
//! compiler vectorises). Results are bit-identical to the flat algorithm and the shader, since
//! both only depend on the exact f32 min-distances and the lowest-index tie rule. Clouds run in
//! parallel with rayon.

use rayon::prelude::*;

/// Points per block: four 8-lane vectors.
pub(crate) const BLOCK: usize = 32;
/// Grid cells per axis for the Morton ordering (4 bits each, 12-bit keys).
const GRID: usize = 16;

/// The starting min-distance. Finite (not inf) so the GPU, whose WGSL constants cannot be inf,
/// starts from the identical value.
pub const FAR: f32 = f32::MAX;

/// Min-distance of a chosen point (and of block padding): below every real distance (>= 0), so a
/// chosen point is never picked again, even when all that is left are its duplicates.
pub const CHOSEN: f32 = -1.0;

/// Farthest point sampling of `b` clouds of `n` points with `c >= 3` channels (xyz first):
/// `m` indices per cloud, the first being `start`. Caller checks `m <= n`, `start < n` when `m > 0`.
pub fn fps(points: &[f32], b: usize, n: usize, c: usize, m: usize, start: usize) -> Vec<u32> {
    let mut out = vec![0u32; b * m];
    if m == 0 {
        return out;
    }
    out.par_chunks_mut(m).enumerate().for_each(|(bi, o)| {
        fps_one(&points[bi * n * c..(bi + 1) * n * c], n, c, start, o);
    });
    out
}

/// A cloud in Morton-ordered SoA blocks of [`BLOCK`] points with their bounding boxes (also the
/// CPU KNN's search structure).
pub(crate) struct Blocks {
    /// Number of points.
    pub(crate) n: usize,
    /// Number of real blocks (the box arrays are padded to a multiple of 8 with empty boxes).
    pub(crate) nb: usize,
    /// Coordinates per sorted point (padding repeats its block's first point).
    pub(crate) x: Vec<f32>,
    pub(crate) y: Vec<f32>,
    pub(crate) z: Vec<f32>,
    /// FPS's running min-distance per sorted point.
    d: Vec<f32>,
    /// Original index per sorted point (`u32::MAX` for padding).
    pub(crate) oi: Vec<u32>,
    /// Sorted position per original index.
    pos: Vec<u32>,
    /// Block bounding boxes, SoA.
    lo: [Vec<f32>; 3],
    hi: [Vec<f32>; 3],
}

/// Spreads the 4 low bits of `v` to bits 0, 3, 6, 9 (for 12-bit Morton keys).
#[inline(always)]
fn spread4(v: u32) -> u32 {
    let v = (v | v << 4) & 0x0C3;
    (v | v << 2) & 0x249
}

#[inline(always)]
fn fmin(a: f32, b: f32) -> f32 {
    if b < a { b } else { a }
}

#[inline(always)]
fn fmax(a: f32, b: f32) -> f32 {
    if b > a { b } else { a }
}

impl Blocks {
    /// The layout of `n` points with `c >= 3` channels (xyz first).
    pub(crate) fn new(cloud: &[f32], n: usize, c: usize) -> Blocks {
        // SoA in the original order first, so the bounds and keys below are plain vector loops.
        let (mut x0, mut y0, mut z0) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
        for (i, p) in cloud.chunks_exact(c).take(n).enumerate() {
            (x0[i], y0[i], z0[i]) = (p[0], p[1], p[2]);
        }
        let bounds = |v: &[f32]| v.iter().fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &e| (fmin(l, e), fmax(h, e)));
        let cells = |v: &[f32]| -> Vec<u32> {
            let (lo, hi) = bounds(v);
            let scale = if hi > lo { GRID as f32 / (hi - lo) } else { 0.0 };
            // Adding 2^23 leaves round(t) in the low mantissa bits for t in [0, 2^22]: an f32 -> int
            // conversion that vectorises (`as u32` saturates lane by lane).
            v.iter().map(|&e| (fmin(fmax((e - lo) * scale, 0.0), (GRID - 1) as f32) + 8_388_608.0).to_bits() & 0xFF).collect()
        };
        let (qx, qy, qz) = (cells(&x0), cells(&y0), cells(&z0));
        // Counting sort by Morton key; stable, so equal keys keep index order.
        let keys: Vec<u32> = qx.iter().zip(&qy).zip(&qz).map(|((&a, &b), &c)| spread4(a) | spread4(b) << 1 | spread4(c) << 2).collect();
        let mut start = vec![0u32; GRID * GRID * GRID + 1];
        for &k in &keys {
            start[k as usize + 1] += 1;
        }
        for j in 1..start.len() {
            start[j] += start[j - 1];
        }
        let nb = n.div_ceil(BLOCK);
        let len = nb * BLOCK;
        let mut oi = vec![u32::MAX; len];
        let mut pos = vec![0u32; n];
        for (i, &k) in keys.iter().enumerate() {
            let p = start[k as usize] as usize;
            start[k as usize] += 1;
            oi[p] = i as u32;
            pos[i] = p as u32;
        }
        let (mut x, mut y, mut z) = (vec![0f32; len], vec![0f32; len], vec![0f32; len]);
        let mut d = vec![FAR; len];
        for p in 0..len {
            // Padding repeats the block's first point, so it leaves the box unchanged.
            let src = if oi[p] == u32::MAX {
                d[p] = CHOSEN;
                oi[p - p % BLOCK] as usize
            } else {
                oi[p] as usize
            };
            (x[p], y[p], z[p]) = (x0[src], y0[src], z0[src]);
        }
        let boxes = |v: &[f32]| -> (Vec<f32>, Vec<f32>) { v.chunks_exact(BLOCK).map(bounds).unzip() };
        let (mut lo, mut hi): (Vec<Vec<f32>>, Vec<Vec<f32>>) = [&x, &y, &z].into_iter().map(|v| boxes(v)).unzip();
        // Empty boxes pad the block count to a multiple of 8 for the vector scan: their bound is
        // +inf, so they are always skipped.
        for v in &mut lo {
            v.resize(nb.next_multiple_of(8), f32::INFINITY);
        }
        for v in &mut hi {
            v.resize(nb.next_multiple_of(8), f32::NEG_INFINITY);
        }
        let [lx, ly, lz]: [Vec<f32>; 3] = lo.try_into().unwrap();
        let [hx, hy, hz]: [Vec<f32>; 3] = hi.try_into().unwrap();
        Blocks { n, nb, x, y, z, d, oi, pos, lo: [lx, ly, lz], hi: [hx, hy, hz] }
    }
}

/// One cloud (`n` points of `c` channels); writes `out.len()` indices.
pub fn fps_one(cloud: &[f32], n: usize, c: usize, start: usize, out: &mut [u32]) {
    if out.is_empty() {
        return;
    }
    let mut bl = Blocks::new(cloud, n, c);
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { run_avx2(&mut bl, cloud, c, start, out) };
            return;
        }
    }
    run(&mut bl, cloud, c, start, out, scan);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn run_avx2(bl: &mut Blocks, cloud: &[f32], c: usize, start: usize, out: &mut [u32]) {
    run(bl, cloud, c, start, out, |bl, bmax, barg, forced, cx, cy, cz| {
        // SAFETY: AVX2 is available (this function is only entered when it is).
        unsafe { scan_avx2(bl, bmax, barg, forced, cx, cy, cz) }
    })
}

/// The sampling loop over blocks. `scan` updates every block the new point (cx, cy, cz) can
/// change (and block `forced` in any case), keeping each block's (max, lowest original index at
/// the max) in `bmax` / `barg`, and returns the winner over all blocks.
#[inline(always)]
fn run(
    bl: &mut Blocks,
    cloud: &[f32],
    c: usize,
    start: usize,
    out: &mut [u32],
    scan: impl Fn(&mut Blocks, &mut [f32], &mut [u32], usize, f32, f32, f32) -> u32,
) {
    let (nb, nb8) = (bl.nb, bl.lo[0].len());
    // Every point starts at FAR, so a block's best is its lowest original index; the padding
    // blocks can never win.
    let mut bmax = vec![f32::NEG_INFINITY; nb8];
    bmax[..nb].fill(FAR);
    let mut barg = vec![u32::MAX; nb8];
    for (b, o) in bl.oi.chunks(BLOCK).enumerate() {
        barg[b] = *o.iter().min().unwrap();
    }
    let mut cur = start;
    out[0] = cur as u32;
    let mut forced = bl.pos[cur] as usize;
    bl.d[forced] = CHOSEN;
    forced /= BLOCK;
    for o in out[1..].iter_mut() {
        let (cx, cy, cz) = (cloud[cur * c], cloud[cur * c + 1], cloud[cur * c + 2]);
        cur = scan(bl, &mut bmax, &mut barg, forced, cx, cy, cz) as usize;
        *o = cur as u32;
        let p = bl.pos[cur] as usize;
        bl.d[p] = CHOSEN;
        // Its block's stored best is now stale: recompute it next round whatever the bound says.
        forced = p / BLOCK;
    }
}

impl Blocks {
    /// Squared distance from (cx, cy, cz) to block `b`'s box: the same three-term f32 sum as the
    /// point distances over per-axis gaps that are <= the points' |dx|, so by monotonicity of
    /// rounding it is <= every computed point distance `dx*dx + dy*dy + dz*dz` in the block.
    #[inline(always)]
    pub(crate) fn bound(&self, b: usize, cx: f32, cy: f32, cz: f32) -> f32 {
        let ex = fmax(fmax(self.lo[0][b] - cx, cx - self.hi[0][b]), 0.0);
        let ey = fmax(fmax(self.lo[1][b] - cy, cy - self.hi[1][b]), 0.0);
        let ez = fmax(fmax(self.lo[2][b] - cz, cz - self.hi[2][b]), 0.0);
        ex * ex + ey * ey + ez * ez
    }
}

/// The portable scan (see [`run`]).
fn scan(bl: &mut Blocks, bmax: &mut [f32], barg: &mut [u32], forced: usize, cx: f32, cy: f32, cz: f32) -> u32 {
    let (mut bv, mut bi) = (f32::NEG_INFINITY, u32::MAX);
    for b in 0..bl.nb {
        // Skip iff bound >= max: then dist >= max >= d for every point and min() keeps d.
        // Negated so that a NaN bound updates rather than skips.
        #[allow(clippy::neg_cmp_op_on_partial_ord)]
        let update = b == forced || !(bl.bound(b, cx, cy, cz) >= bmax[b]);
        if update {
            (bmax[b], barg[b]) = update_block(bl, b, cx, cy, cz);
        }
        if bmax[b] > bv || (bmax[b] == bv && barg[b] < bi) {
            (bv, bi) = (bmax[b], barg[b]);
        }
    }
    bi
}

/// [`scan`] with AVX2: box bounds for 8 blocks at a time, then the updates the mask asks for,
/// then a vector argmax over the blocks.
///
/// # Safety
/// AVX2 must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn scan_avx2(bl: &mut Blocks, bmax: &mut [f32], barg: &mut [u32], forced: usize, cx: f32, cy: f32, cz: f32) -> u32 {
    use std::arch::x86_64::*;
    let nb8 = bmax.len();
    assert!(nb8.is_multiple_of(8) && barg.len() == nb8 && bl.lo.iter().chain(&bl.hi).all(|v| v.len() == nb8));
    let (vcx, vcy, vcz) = (_mm256_set1_ps(cx), _mm256_set1_ps(cy), _mm256_set1_ps(cz));
    let zero = _mm256_setzero_ps();
    let gap = |lo: &[f32], hi: &[f32], g: usize, c: __m256| {
        // SAFETY: g + 8 <= nb8 = the arrays' length (asserted above).
        let (l, h) = unsafe { (_mm256_loadu_ps(lo.as_ptr().add(g)), _mm256_loadu_ps(hi.as_ptr().add(g))) };
        _mm256_max_ps(_mm256_max_ps(_mm256_sub_ps(l, c), _mm256_sub_ps(c, h)), zero)
    };
    for g in (0..nb8).step_by(8) {
        let ex = gap(&bl.lo[0], &bl.hi[0], g, vcx);
        let ey = gap(&bl.lo[1], &bl.hi[1], g, vcy);
        let ez = gap(&bl.lo[2], &bl.hi[2], g, vcz);
        let lb = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(ex, ex), _mm256_mul_ps(ey, ey)), _mm256_mul_ps(ez, ez));
        // SAFETY: as above.
        let bm = unsafe { _mm256_loadu_ps(bmax.as_ptr().add(g)) };
        // Ordered >=: a NaN bound does not skip.
        let mut need = !_mm256_movemask_ps(_mm256_cmp_ps::<_CMP_GE_OQ>(lb, bm)) as u32 & 0xff;
        if (g..g + 8).contains(&forced) {
            need |= 1 << (forced - g);
        }
        while need != 0 {
            let b = g + need.trailing_zeros() as usize;
            // SAFETY: AVX2 is available; b < nb since padding blocks always skip.
            (bmax[b], barg[b]) = unsafe { update_block_avx2(bl, b, cx, cy, cz) };
            need &= need - 1;
        }
    }
    // SAFETY: all loads are within the nb8-long arrays.
    unsafe {
        let mut mx = _mm256_set1_ps(f32::NEG_INFINITY);
        for g in (0..nb8).step_by(8) {
            mx = _mm256_max_ps(mx, _mm256_loadu_ps(bmax.as_ptr().add(g)));
        }
        let hm = hmax_avx(mx);
        let mut best = _mm256_set1_epi32(-1);
        for g in (0..nb8).step_by(8) {
            let eq = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_EQ_OQ>(_mm256_loadu_ps(bmax.as_ptr().add(g)), hm));
            let a = _mm256_loadu_si256(barg.as_ptr().add(g) as *const __m256i);
            best = _mm256_min_epu32(best, _mm256_or_si256(_mm256_andnot_si256(eq, _mm256_set1_epi32(-1)), _mm256_and_si256(eq, a)));
        }
        hmin_epu32(best)
    }
}

/// The max of 8 lanes, broadcast to all lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn hmax_avx(v: std::arch::x86_64::__m256) -> std::arch::x86_64::__m256 {
    use std::arch::x86_64::*;
    let h = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let h = _mm_max_ps(h, _mm_shuffle_ps::<0b01_00_11_10>(h, h));
    let h = _mm_max_ps(h, _mm_shuffle_ps::<0b10_11_00_01>(h, h));
    _mm256_set_m128(h, h)
}

/// The unsigned min of 8 lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn hmin_epu32(v: std::arch::x86_64::__m256i) -> u32 {
    use std::arch::x86_64::*;
    let h = _mm_min_epu32(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
    let h = _mm_min_epu32(h, _mm_shuffle_epi32::<0b01_00_11_10>(h));
    let h = _mm_min_epu32(h, _mm_shuffle_epi32::<0b10_11_00_01>(h));
    _mm_cvtsi128_si32(h) as u32
}

/// Lowers block `b`'s min-distances by the distance to (cx, cy, cz), `dx*dx + dy*dy + dz*dz` in
/// that order (Rust never contracts to fma; the shader reproduces it bit for bit), and returns
/// the block's (max, lowest original index at the max).
#[inline(always)]
fn update_block(bl: &mut Blocks, b: usize, cx: f32, cy: f32, cz: f32) -> (f32, u32) {
    let r = b * BLOCK..(b + 1) * BLOCK;
    let (x, y, z, d) = (&bl.x[r.clone()], &bl.y[r.clone()], &bl.z[r.clone()], &mut bl.d[r.clone()]);
    let mut mx = f32::NEG_INFINITY;
    for l in 0..BLOCK {
        let dx = x[l] - cx;
        let dy = y[l] - cy;
        let dz = z[l] - cz;
        let dist = dx * dx + dy * dy + dz * dz;
        let nd = if dist < d[l] { dist } else { d[l] };
        d[l] = nd;
        mx = if nd > mx { nd } else { mx };
    }
    let oi = &bl.oi[r];
    let mut best = u32::MAX;
    for l in 0..BLOCK {
        if d[l] == mx && oi[l] < best {
            best = oi[l];
        }
    }
    (mx, best)
}

/// [`update_block`] with AVX2 intrinsics (four 8-lane vectors).
/// `_mm256_min_ps(dist, old)` is `dist < old ? dist : old`, the portable path's exact expression.
///
/// # Safety
/// AVX2 must be available.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn update_block_avx2(bl: &mut Blocks, b: usize, cx: f32, cy: f32, cz: f32) -> (f32, u32) {
    use std::arch::x86_64::*;
    const _: () = assert!(BLOCK == 32);
    let at = b * BLOCK;
    assert!(at + BLOCK <= bl.d.len() && at + BLOCK <= bl.oi.len());
    let (vcx, vcy, vcz) = (_mm256_set1_ps(cx), _mm256_set1_ps(cy), _mm256_set1_ps(cz));
    // SAFETY: every access below is within [at, at + 32) of arrays at least that long (the
    // coordinate arrays have the same length as d, checked above).
    unsafe {
        let (px, py, pz, pd) = (bl.x.as_ptr().add(at), bl.y.as_ptr().add(at), bl.z.as_ptr().add(at), bl.d.as_mut_ptr().add(at));
        let mut nd = [_mm256_setzero_ps(); 4];
        let mut mx = _mm256_set1_ps(f32::NEG_INFINITY);
        for (v, slot) in nd.iter_mut().enumerate() {
            let o = 8 * v;
            let dx = _mm256_sub_ps(_mm256_loadu_ps(px.add(o)), vcx);
            let dy = _mm256_sub_ps(_mm256_loadu_ps(py.add(o)), vcy);
            let dz = _mm256_sub_ps(_mm256_loadu_ps(pz.add(o)), vcz);
            let dist = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(dx, dx), _mm256_mul_ps(dy, dy)), _mm256_mul_ps(dz, dz));
            let m = _mm256_min_ps(dist, _mm256_loadu_ps(pd.add(o)));
            _mm256_storeu_ps(pd.add(o), m);
            mx = _mm256_max_ps(mx, m);
            *slot = m;
        }
        let hm = hmax_avx(mx);
        // Lowest original index among the lanes at the max.
        let po = bl.oi.as_ptr().add(at) as *const __m256i;
        let mut best = _mm256_set1_epi32(-1);
        for (v, &m) in nd.iter().enumerate() {
            let eq = _mm256_castps_si256(_mm256_cmp_ps::<_CMP_EQ_OQ>(m, hm));
            let cand = _mm256_or_si256(_mm256_andnot_si256(eq, _mm256_set1_epi32(-1)), _mm256_and_si256(eq, _mm256_loadu_si256(po.add(v))));
            best = _mm256_min_epu32(best, cand);
        }
        (_mm256_cvtss_f32(hm), hmin_epu32(best))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The textbook loop, written independently of the SIMD path (AoS, scalar, explicit exclusion).
    fn reference(points: &[[f32; 3]], m: usize, start: usize) -> Vec<u32> {
        let n = points.len();
        let mut dist = vec![f32::MAX; n];
        let mut chosen = vec![false; n];
        let mut out = vec![start as u32];
        chosen[start] = true;
        let mut cur = start;
        while out.len() < m {
            let mut best: Option<(f32, usize)> = None;
            for i in 0..n {
                let p = points[i];
                let q = points[cur];
                let dd = (p[0] - q[0]) * (p[0] - q[0]) + (p[1] - q[1]) * (p[1] - q[1]) + (p[2] - q[2]) * (p[2] - q[2]);
                dist[i] = dist[i].min(dd);
                if !chosen[i] && best.is_none_or(|(bv, _)| dist[i] > bv) {
                    best = Some((dist[i], i));
                }
            }
            cur = best.unwrap().1;
            chosen[cur] = true;
            out.push(cur as u32);
        }
        out
    }

    fn flat(points: &[[f32; 3]]) -> Vec<f32> {
        points.iter().flatten().copied().collect()
    }

    #[test]
    fn points_on_a_line() {
        // x = 0, 1, 2, 3, 10: from 0 the farthest is 10 (index 4); then 3 (min dist 9 to 0 vs 49
        // to 10 -> 9) vs 2 (4) vs 1 (1): index 3; then 1 and 2 tie at min-dist 1 -> lower index 1.
        let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0], [10.0, 0.0, 0.0]];
        assert_eq!(fps(&flat(&pts), 1, 5, 3, 5, 0), vec![0, 4, 3, 1, 2]);
        // From the far end: 0 (dist 100), then 3 (min(9, 49) beats min(4, 64) and min(1, 81)).
        assert_eq!(fps(&flat(&pts), 1, 5, 3, 3, 4), vec![4, 0, 3]);
    }

    #[test]
    fn square_corners_tie_to_lower_index() {
        // Unit square corners and its centre. From corner 0 the opposite corner 3 is farthest
        // (dist 2); then corners 1 and 2 tie (min dist 1) -> 1, then 2, then the centre.
        let pts = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0], [0.5, 0.5, 0.0]];
        assert_eq!(fps(&flat(&pts), 1, 5, 3, 5, 0), vec![0, 3, 1, 2, 4]);
        // From the centre all four corners tie (0.5) -> 0; then 1, 2, 3 tie again (min 0.5) -> 1.
        assert_eq!(fps(&flat(&pts), 1, 5, 3, 3, 4), vec![4, 0, 1]);
    }

    #[test]
    fn m_equal_n_is_a_permutation_even_with_duplicates() {
        let mut pts: Vec<[f32; 3]> = (0..37).map(|i| [(i % 5) as f32, (i % 3) as f32, 0.0]).collect();
        pts.push([0.0, 0.0, 0.0]);
        let n = pts.len();
        let got = fps(&flat(&pts), 1, n, 3, n, 0);
        let mut sorted = got.clone();
        sorted.sort();
        assert_eq!(sorted, (0..n as u32).collect::<Vec<_>>());
        assert_eq!(got, reference(&pts, n, 0));
    }

    #[test]
    fn duplicates_are_taken_after_the_distinct_points() {
        // Two copies of each of two points: the distinct ones first, then the copies (min-dist 0).
        let pts = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [4.0, 0.0, 0.0]];
        assert_eq!(fps(&flat(&pts), 1, 4, 3, 4, 0), vec![0, 2, 1, 3]);
        // All points identical: the start, then the others in index order.
        let same = [[1.0, 2.0, 3.0]; 5];
        assert_eq!(fps(&flat(&same), 1, 5, 3, 5, 2), vec![2, 0, 1, 3, 4]);
    }

    #[test]
    fn matches_reference_on_random_batches_and_extra_channels() {
        let mut rng = crate::testutil::Rng::from_state(12345u64);
        let mut rnd = move || rng.unit();
        for &(b, n, m, c) in &[(1usize, 1usize, 1usize, 3usize), (3, 17, 9, 3), (2, 100, 100, 6), (4, 333, 64, 4)] {
            let data: Vec<f32> = (0..b * n * c).map(|_| rnd() * 2.0 - 1.0).collect();
            let got = fps(&data, b, n, c, m, 0);
            for bi in 0..b {
                let pts: Vec<[f32; 3]> = (0..n).map(|i| {
                    let o = (bi * n + i) * c;
                    [data[o], data[o + 1], data[o + 2]]
                }).collect();
                let start = bi % n;
                assert_eq!(&got[bi * m..(bi + 1) * m], &reference(&pts, m, 0)[..], "b={b} n={n} m={m} c={c} cloud {bi}");
                let mut one = vec![0u32; m];
                fps_one(&data[bi * n * c..(bi + 1) * n * c], n, c, start, &mut one);
                assert_eq!(one, reference(&pts, m, start), "start {start}");
            }
        }
    }

    #[test]
    fn portable_path_matches_the_dispatched_one() {
        // On x86-64 with AVX2 fps_one takes the intrinsics path; the portable update must agree.
        let n = 1000usize;
        let data: Vec<f32> = (0..n * 3).map(|i| ((i * 7919) % 1013) as f32 * 0.01 - (i % 3) as f32).collect();
        let mut portable = vec![0u32; 300];
        run(&mut Blocks::new(&data, n, 3), &data, 3, 7, &mut portable, scan);
        let mut dispatched = vec![0u32; 300];
        fps_one(&data, n, 3, 7, &mut dispatched);
        assert_eq!(portable, dispatched);
        let pts: Vec<[f32; 3]> = data.chunks(3).map(|p| [p[0], p[1], p[2]]).collect();
        assert_eq!(portable, reference(&pts, 300, 7));
    }

    #[test]
    fn block_skipping_is_exact_on_large_and_tied_clouds() {
        // Large clouds make most blocks skippable; integer grids add exact ties across blocks.
        let mut rng = crate::testutil::Rng::from_state(99u64);
        let mut rnd = move || rng.unit();
        let uniform: Vec<[f32; 3]> = (0..4096).map(|_| [rnd(), rnd(), rnd()]).collect();
        let grid: Vec<[f32; 3]> = (0..1500).map(|_| [(rnd() * 6.0).floor(), (rnd() * 6.0).floor(), (rnd() * 3.0).floor()]).collect();
        // Two far-apart clusters and a flat sheet (degenerate box extents).
        let mixed: Vec<[f32; 3]> = (0..2000).map(|i| match i % 3 {
            0 => [rnd() * 0.01, rnd() * 0.01, rnd() * 0.01],
            1 => [100.0 + rnd(), 50.0 + rnd(), -3.0],
            _ => [rnd() * 10.0, 0.0, rnd() * 10.0],
        }).collect();
        for (name, pts, m) in [("uniform", &uniform, 256), ("grid", &grid, 1500), ("mixed", &mixed, 700)] {
            let got = fps(&flat(pts), 1, pts.len(), 3, m, 0);
            assert_eq!(got, reference(pts, m, 0), "{name}");
        }
    }

    #[test]
    fn overflowing_and_nan_coordinates_do_not_panic() {
        // Distances overflow to inf (they stay at FAR, so ties by index decide), and NaN gives
        // an unspecified order, but always M distinct valid indices.
        let mut pts: Vec<[f32; 3]> = (0..100).map(|i| [i as f32 * 1e19, (i % 7) as f32 * 3e19, 0.0]).collect();
        let got = fps(&flat(&pts), 1, 100, 3, 50, 3);
        assert_eq!(got, reference(&pts, 50, 3));
        pts[10] = [f32::NAN, 0.0, 0.0];
        pts[20] = [f32::INFINITY, f32::NEG_INFINITY, 1.0];
        let mut got = fps(&flat(&pts), 1, 100, 3, 100, 0);
        got.sort();
        assert_eq!(got, (0..100).collect::<Vec<u32>>());
    }

    #[test]
    fn zero_samples() {
        assert!(fps(&[0.0; 6], 2, 1, 3, 0, 0).is_empty());
    }
}
