//! Farthest point sampling on the CPU. GPU twin: `shaders/fps.wgsl` (same arithmetic, same ties).
//!
//! Each cloud is copied to an SoA layout (x, y, z arrays padded to a multiple of [`LANES`]) so that
//! the inner loop — min-distance update fused with a per-lane argmax — compiles to packed SIMD.
//! On x86-64 the same loop is also compiled with AVX2 and picked at run time. Clouds run in
//! parallel with rayon.

use rayon::prelude::*;

/// Lanes of the argmax: each lane keeps its own best, so ties are settled once at the end.
const LANES: usize = 16;

/// The starting min-distance. Finite (not inf) so the GPU, whose WGSL constants cannot be inf,
/// starts from the identical value.
pub const FAR: f32 = f32::MAX;

/// Min-distance of a chosen point (and of the SoA padding): below every real distance (>= 0), so
/// a chosen point is never picked again, even when all that is left are its duplicates.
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

/// One cloud (`n` points of `c` channels); writes `out.len()` indices.
pub fn fps_one(cloud: &[f32], n: usize, c: usize, start: usize, out: &mut [u32]) {
    let padded = n.next_multiple_of(LANES);
    let mut xs = vec![0f32; padded];
    let mut ys = vec![0f32; padded];
    let mut zs = vec![0f32; padded];
    let mut d = vec![CHOSEN; padded];
    for i in 0..n {
        xs[i] = cloud[i * c];
        ys[i] = cloud[i * c + 1];
        zs[i] = cloud[i * c + 2];
        d[i] = FAR;
    }
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { run_avx2(&xs, &ys, &zs, &mut d, cloud, c, start, out) };
            return;
        }
    }
    run(&xs, &ys, &zs, &mut d, cloud, c, start, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
unsafe fn run_avx2(xs: &[f32], ys: &[f32], zs: &[f32], d: &mut [f32], cloud: &[f32], c: usize, start: usize, out: &mut [u32]) {
    run(xs, ys, zs, d, cloud, c, start, out)
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn run(xs: &[f32], ys: &[f32], zs: &[f32], d: &mut [f32], cloud: &[f32], c: usize, start: usize, out: &mut [u32]) {
    let Some((first, rest)) = out.split_first_mut() else { return };
    let mut cur = start;
    *first = cur as u32;
    d[cur] = CHOSEN;
    for o in rest {
        let next = step(xs, ys, zs, d, cloud[cur * c], cloud[cur * c + 1], cloud[cur * c + 2]);
        d[next] = CHOSEN;
        *o = next as u32;
        cur = next;
    }
}

/// Lowers every min-distance by the distance to (cx, cy, cz) and returns the argmax, lowest
/// index on ties. Distances are `dx*dx + dy*dy + dz*dz`, evaluated in that order (Rust never
/// contracts to fma), which the shader reproduces bit for bit.
#[inline(always)]
fn step(xs: &[f32], ys: &[f32], zs: &[f32], d: &mut [f32], cx: f32, cy: f32, cz: f32) -> usize {
    let mut bv = [f32::NEG_INFINITY; LANES];
    let mut bi = [0u32; LANES];
    let chunks = xs.chunks_exact(LANES).zip(ys.chunks_exact(LANES)).zip(zs.chunks_exact(LANES)).zip(d.chunks_exact_mut(LANES));
    for (k, (((x, y), z), dd)) in chunks.enumerate() {
        let base = (k * LANES) as u32;
        for l in 0..LANES {
            let dx = x[l] - cx;
            let dy = y[l] - cy;
            let dz = z[l] - cz;
            let dist = dx * dx + dy * dy + dz * dz;
            let nd = if dist < dd[l] { dist } else { dd[l] };
            dd[l] = nd;
            // Strictly greater: within a lane indices only grow, so the first maximum stays.
            let better = nd > bv[l];
            bv[l] = if better { nd } else { bv[l] };
            bi[l] = if better { base + l as u32 } else { bi[l] };
        }
    }
    let mut best = (bv[0], bi[0]);
    for l in 1..LANES {
        if bv[l] > best.0 || (bv[l] == best.0 && bi[l] < best.1) {
            best = (bv[l], bi[l]);
        }
    }
    best.1 as usize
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
        let mut s = 12345u64;
        let mut rnd = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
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
    fn zero_samples() {
        assert!(fps(&[0.0; 6], 2, 1, 3, 0, 0).is_empty());
    }
}
