//! K-nearest-neighbour grouping on the CPU. GPU twin: `shaders/knn.wgsl` (same distances, same
//! order).
//!
//! Each cloud is laid out once in Morton-ordered blocks of 32 points with bounding boxes (the
//! layout the CPU FPS uses). Per centre: the box bound of every block (a lower bound of every
//! point distance in it, exactly, by monotonicity of f32 rounding); the blocks whose box holds
//! the centre are scanned first, then every block whose bound does not exceed the current K-th
//! distance. Each scanned point goes through a sorted insertion buffer ordered by (distance,
//! index). The result is the unique K smallest (distance, index) pairs, so it equals a brute
//! force sort and the shader's index-order scan bit for bit. Centres run in parallel.

use super::fps::{Blocks, BLOCK};
use rayon::prelude::*;

/// The K nearest points of every centre and their gathered neighbourhoods.
pub struct Knn {
    /// [B, M, K] point indices, nearest first.
    pub indices: Vec<u32>,
    /// [B, M, K] squared distances, ascending.
    pub dist2: Vec<f32>,
    /// [B, M, K, C]: xyz relative to the centre, other channels as they are.
    pub groups: Vec<f32>,
}

/// The squared distance both backends compute: `dx*dx + dy*dy + dz*dz`, in that order, no fma.
#[inline(always)]
pub fn dist2(px: f32, py: f32, pz: f32, cx: f32, cy: f32, cz: f32) -> f32 {
    let dx = px - cx;
    let dy = py - cy;
    let dz = pz - cz;
    dx * dx + dy * dy + dz * dz
}

/// A candidate as one integer whose order is the neighbour order: distance bits, then index.
/// Distances are sums of squares, so >= +0, where f32 bit patterns order like the values.
#[inline(always)]
fn key(d: f32, i: u32) -> u64 {
    (d.to_bits() as u64) << 32 | i as u64
}

/// Keeps the `k` smallest candidates (unsorted) and returns the k-th; `cand.len() >= k`.
#[inline(always)]
fn cut(cand: &mut Vec<u64>, k: usize) -> u64 {
    cand.select_nth_unstable(k - 1);
    cand.truncate(k);
    cand[k - 1]
}

/// Candidates (in units of K) that trigger a new cut and a tighter threshold.
const RECUT: usize = 2;

/// Per-thread scratch: block bounds and candidate keys.
#[derive(Default)]
struct Scratch {
    lb: Vec<f32>,
    bounds: Vec<u64>,
    cand: Vec<u64>,
}

/// For `b` clouds of `n` points with `c >= 3` channels and `m` centres each, the `k` nearest
/// points of each centre (caller checks `1 <= k <= n`, `c >= 3`).
#[allow(clippy::too_many_arguments)]
pub fn knn_group(points: &[f32], centers: &[f32], b: usize, n: usize, c: usize, m: usize, k: usize) -> Knn {
    let mut indices = vec![0u32; b * m * k];
    let mut dist = vec![0f32; b * m * k];
    let mut groups = vec![0f32; b * m * k * c];
    if b * m == 0 {
        return Knn { indices, dist2: dist, groups };
    }
    let blocks: Vec<Blocks> = (0..b).into_par_iter().map(|bi| Blocks::new(&points[bi * n * c..(bi + 1) * n * c], n, c)).collect();
    indices
        .par_chunks_mut(k)
        .zip(dist.par_chunks_mut(k))
        .zip(groups.par_chunks_mut(k * c))
        .enumerate()
        .with_min_len(4)
        .for_each_init(
            Scratch::default,
            |sc, (q, ((bi, bd), g))| {
                let cloud = q / m;
                let cen = &centers[q * 3..q * 3 + 3];
                select(&blocks[cloud], cen, sc, bi, bd);
                let pts = &points[cloud * n * c..(cloud + 1) * n * c];
                for (j, &idx) in bi.iter().enumerate() {
                    let p = &pts[idx as usize * c..idx as usize * c + c];
                    let o = &mut g[j * c..j * c + c];
                    o[0] = p[0] - cen[0];
                    o[1] = p[1] - cen[1];
                    o[2] = p[2] - cen[2];
                    o[3..].copy_from_slice(&p[3..]);
                }
            },
        );
    Knn { indices, dist2: dist, groups }
}

/// The `bi.len()` nearest points of `cen` into `bi` / `bd`.
fn select(bl: &Blocks, cen: &[f32], sc: &mut Scratch, bi: &mut [u32], bd: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { select_avx2(bl, cen, sc, bi, bd) };
        }
    }
    select_in(bl, cen, sc, bi, bd)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn select_avx2(bl: &Blocks, cen: &[f32], sc: &mut Scratch, bi: &mut [u32], bd: &mut [f32]) {
    select_in(bl, cen, sc, bi, bd)
}

/// Candidates are gathered without ordering and cut to the K best with `select_nth` whenever
/// there are many; a cut's K-th candidate `t` is an upper bound of the answer's K-th, so from
/// then on only points at or before `t` are kept and only blocks whose bound is <= t.0 visited.
#[inline(always)]
fn select_in(bl: &Blocks, cen: &[f32], sc: &mut Scratch, bi: &mut [u32], bd: &mut [f32]) {
    let k = bd.len();
    let (cx, cy, cz) = (cen[0], cen[1], cen[2]);
    let Scratch { lb, bounds, cand } = sc;
    bounds.clear();
    cand.clear();
    // A separate pass so that it vectorises.
    lb.resize(bl.nb, 0.0);
    for (b, l) in lb.iter_mut().enumerate() {
        *l = bl.bound(b, cx, cy, cz);
    }
    // Boxes holding the centre first (bound 0): they hold its nearest points.
    let mut t = None;
    for (b, &l) in lb.iter().enumerate() {
        if l == 0.0 {
            visit(bl, b, cx, cy, cz, t, cand);
            if t.is_none() && cand.len() >= k {
                t = Some(cut(cand, k));
            }
        }
    }
    let td = t.map_or(f32::INFINITY, |t| f32::from_bits((t >> 32) as u32));
    // Bounds are sums of squares too (>= +0), so (bound, block) sorts as one integer key.
    bounds.extend(lb.iter().enumerate().filter(|&(_, &l)| l != 0.0 && l.partial_cmp(&td) != Some(std::cmp::Ordering::Greater)).map(|(b, &l)| key(l, b as u32)));
    bounds.sort_unstable();
    for &lk in bounds.iter() {
        let (l, b) = (f32::from_bits((lk >> 32) as u32), lk as u32);
        // Ascending bounds: once one is past t, so are the rest (`<=` keeps equal-distance
        // points, which can still win on index).
        if t.is_some_and(|t| l > f32::from_bits((t >> 32) as u32)) {
            break;
        }
        visit(bl, b as usize, cx, cy, cz, t, cand);
        if cand.len() >= if t.is_none() { k } else { RECUT * k } {
            t = Some(cut(cand, k));
        }
    }
    cut(cand, k);
    cand.sort_unstable();
    for (j, &c) in cand.iter().enumerate() {
        bd[j] = f32::from_bits((c >> 32) as u32);
        bi[j] = c as u32;
    }
}

/// Appends block `b`'s points at or before `t` (all of them without `t`) to `cand`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn visit(bl: &Blocks, b: usize, cx: f32, cy: f32, cz: f32, t: Option<u64>, cand: &mut Vec<u64>) {
    let at = b * BLOCK;
    let (x, y, z, oi) = (&bl.x[at..at + BLOCK], &bl.y[at..at + BLOCK], &bl.z[at..at + BLOCK], &bl.oi[at..at + BLOCK]);
    let mut d = [0f32; BLOCK];
    for l in 0..BLOCK {
        d[l] = dist2(x[l], y[l], z[l], cx, cy, cz);
    }
    // Padding (u32::MAX) is not a point.
    let real = if at + BLOCK <= bl.n { u32::MAX } else { (1u32 << (bl.n - at)) - 1 };
    let mask = match t {
        None => real,
        Some(t) => {
            let td = f32::from_bits((t >> 32) as u32);
            let mut m = 0u32;
            for (l, &v) in d.iter().enumerate() {
                m |= ((v <= td) as u32) << l;
            }
            m & real
        }
    };
    let mut m = mask;
    while m != 0 {
        let l = m.trailing_zeros() as usize;
        m &= m - 1;
        let c = key(d[l], oi[l]);
        // At exactly the K-th distance only a lower index can still win.
        if t.is_none_or(|t| c <= t) {
            cand.push(c);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rnd_vec(n: usize, seed: u64, scale: f32, int: bool) -> Vec<f32> {
        let mut rng = crate::testutil::Rng::new(seed);
        (0..n)
            .map(|_| {
                let u = rng.unit();
                if int { (u * scale).floor() } else { (u * 2.0 - 1.0) * scale }
            })
            .collect()
    }

    /// Brute force: all N distances, sorted by (distance, index).
    fn brute(points: &[f32], centers: &[f32], b: usize, n: usize, c: usize, m: usize, k: usize) -> (Vec<u32>, Vec<f32>) {
        let (mut idx, mut dd) = (Vec::new(), Vec::new());
        for q in 0..b * m {
            let cb = q / m;
            let cen = &centers[q * 3..q * 3 + 3];
            let mut all: Vec<(f32, u32)> = (0..n)
                .map(|i| {
                    let p = &points[(cb * n + i) * c..];
                    ((p[0] - cen[0]) * (p[0] - cen[0]) + (p[1] - cen[1]) * (p[1] - cen[1]) + (p[2] - cen[2]) * (p[2] - cen[2]), i as u32)
                })
                .collect();
            all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            for &(d, i) in &all[..k] {
                idx.push(i);
                dd.push(d);
            }
        }
        (idx, dd)
    }

    #[test]
    fn matches_brute_force_sort() {
        // Integer coordinates make many exact ties, which must go to the lower index.
        for &(b, n, c, m, k, int) in &[
            (1usize, 5usize, 3usize, 2usize, 5usize, true),
            (2, 100, 3, 7, 16, true),
            (3, 257, 6, 11, 32, true),
            (2, 1000, 4, 5, 64, false),
            (1, 40, 3, 3, 1, false),
            (1, 77, 3, 9, 77, true),
        ] {
            let points = rnd_vec(b * n * c, (n * k) as u64, 5.0, int);
            let centers = rnd_vec(b * m * 3, (m + 7) as u64, 5.0, int);
            let got = knn_group(&points, &centers, b, n, c, m, k);
            let (want_i, want_d) = brute(&points, &centers, b, n, c, m, k);
            assert_eq!(got.indices, want_i, "indices b={b} n={n} c={c} m={m} k={k}");
            assert_eq!(got.dist2, want_d, "dist2 b={b} n={n} c={c} m={m} k={k}");
            for q in 0..b * m {
                for j in 0..k {
                    let p = &points[((q / m) * n + want_i[q * k + j] as usize) * c..][..c];
                    let g = &got.groups[(q * k + j) * c..][..c];
                    for ch in 0..c {
                        let want = if ch < 3 { p[ch] - centers[q * 3 + ch] } else { p[ch] };
                        assert_eq!(g[ch], want, "group value q={q} j={j} ch={ch}");
                    }
                }
            }
        }
    }

    #[test]
    fn block_pruning_is_exact_at_paper_sizes() {
        // 4096 points (uniform floats, then a small integer grid full of ties and duplicates),
        // centres on points and off them, K = 32: pruning must not change a single index.
        for (seed, int) in [(3u64, false), (4, true)] {
            let (n, m, k) = (4096, 64, 32);
            let points = rnd_vec(n * 3, seed, if int { 8.0 } else { 1.0 }, int);
            let mut centers: Vec<f32> = (0..m / 2).flat_map(|j| points[j * 61 * 3..j * 61 * 3 + 3].to_vec()).collect();
            centers.extend(rnd_vec(m / 2 * 3, seed + 10, if int { 8.0 } else { 1.5 }, int));
            let got = knn_group(&points, &centers, 1, n, 3, m, k);
            let (want_i, want_d) = brute(&points, &centers, 1, n, 3, m, k);
            assert_eq!(got.indices, want_i, "int={int}");
            assert_eq!(got.dist2, want_d, "int={int}");
        }
    }

    #[test]
    fn overflowing_and_nan_coordinates_do_not_panic() {
        // Squared distances that overflow to inf still order by index; NaN gives an
        // unspecified order but valid, distinct indices and no panic, even with K = N.
        let mut points: Vec<f32> = (0..300).flat_map(|i| [(i % 17) as f32 * 1e19, (i / 17) as f32 * 1e19, 0.0]).collect();
        let centers = [0.0, 0.0, 0.0, 5e19, 5e19, 0.0];
        let got = knn_group(&points, &centers, 1, 300, 3, 2, 40);
        let (want_i, _) = brute(&points, &centers, 1, 300, 3, 2, 40);
        assert_eq!(got.indices, want_i);
        points[5 * 3] = f32::NAN;
        points[7 * 3 + 1] = f32::INFINITY;
        for k in [10, 300] {
            let got = knn_group(&points, &[f32::NAN, 0.0, 0.0, 1.0, 2.0, 3.0], 1, 300, 3, 2, k);
            for q in 0..2 {
                let mut idx = got.indices[q * k..(q + 1) * k].to_vec();
                idx.sort();
                idx.dedup();
                assert_eq!(idx.len(), k);
                assert!(idx.iter().all(|&i| i < 300));
            }
        }
    }

    #[test]
    fn centre_that_is_a_point_comes_first() {
        // Points on a line at x = 0..9; centre at x = 4 (point 4): itself, then 3 and 5 tie (1) -> 3 first.
        let points: Vec<f32> = (0..10).flat_map(|i| [i as f32, 0.0, 0.0, 0.5, 0.25, 1.0]).collect();
        let got = knn_group(&points, &[4.0, 0.0, 0.0], 1, 10, 6, 1, 4);
        assert_eq!(got.indices, vec![4, 3, 5, 2]);
        assert_eq!(got.dist2, vec![0.0, 1.0, 1.0, 4.0]);
        // xyz centred, rgb gathered as is.
        assert_eq!(&got.groups[6..12], &[-1.0, 0.0, 0.0, 0.5, 0.25, 1.0]);
    }

    #[test]
    fn duplicate_points_keep_index_order() {
        let points = [1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0];
        let got = knn_group(&points, &[0.0, 0.0, 0.0], 1, 4, 3, 1, 4);
        assert_eq!(got.indices, vec![1, 3, 0, 2]);
        assert_eq!(got.dist2, vec![0.0, 0.0, 3.0, 3.0]);
    }
}
