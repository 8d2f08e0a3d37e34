//! K-nearest-neighbour grouping on the CPU. GPU twin: `shaders/knn.wgsl` (same distances, same
//! order).
//!
//! Points are copied to SoA (x, y, z) per cloud; for each centre one vectorised pass writes all N
//! squared distances, then a bounded selection keeps a sorted list of the K best (distance, index)
//! pairs, skipping whole chunks whose minimum cannot enter the list. Centres run in parallel.

use rayon::prelude::*;

/// Chunk of distances tested against the current K-th best before any scalar work.
const CHUNK: usize = 16;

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

/// Inserts (d, i) into the sorted list `bd`/`bi` of `cnt` entries (capacity `bd.len()`), after
/// entries of equal distance (they have lower indices, since points are visited in order).
/// Returns the new count. The shader's insertion is the same loop.
#[inline(always)]
fn insert(bd: &mut [f32], bi: &mut [u32], cnt: usize, d: f32, i: u32) -> usize {
    let k = bd.len();
    let mut pos = cnt.min(k - 1);
    while pos > 0 && bd[pos - 1] > d {
        bd[pos] = bd[pos - 1];
        bi[pos] = bi[pos - 1];
        pos -= 1;
    }
    bd[pos] = d;
    bi[pos] = i;
    (cnt + 1).min(k)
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
    // SoA per cloud: [b][x | y | z][n].
    let mut soa = vec![0f32; b * 3 * n];
    soa.par_chunks_mut(3 * n).enumerate().for_each(|(bi, s)| {
        let (x, yz) = s.split_at_mut(n);
        let (y, z) = yz.split_at_mut(n);
        let cloud = &points[bi * n * c..(bi + 1) * n * c];
        for i in 0..n {
            x[i] = cloud[i * c];
            y[i] = cloud[i * c + 1];
            z[i] = cloud[i * c + 2];
        }
    });
    indices
        .par_chunks_mut(k)
        .zip(dist.par_chunks_mut(k))
        .zip(groups.par_chunks_mut(k * c))
        .enumerate()
        .with_min_len(4)
        .for_each_init(
            || vec![0f32; n],
            |scratch, (q, ((bi, bd), g))| {
                let cloud = q / m;
                let s = &soa[cloud * 3 * n..(cloud + 1) * 3 * n];
                let cen = &centers[q * 3..q * 3 + 3];
                select(s, n, cen, scratch, bi, bd);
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

/// Selects the `bi.len()` nearest points of `cen` from the SoA cloud `s` (x | y | z).
fn select(s: &[f32], n: usize, cen: &[f32], scratch: &mut [f32], bi: &mut [u32], bd: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            unsafe { distances_avx2(s, n, cen, scratch) };
            return select_from(scratch, bi, bd);
        }
    }
    distances(s, n, cen, scratch);
    select_from(scratch, bi, bd)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn distances_avx2(s: &[f32], n: usize, cen: &[f32], out: &mut [f32]) {
    distances(s, n, cen, out)
}

#[inline(always)]
fn distances(s: &[f32], n: usize, cen: &[f32], out: &mut [f32]) {
    let (x, yz) = s.split_at(n);
    let (y, z) = yz.split_at(n);
    let (cx, cy, cz) = (cen[0], cen[1], cen[2]);
    for (((o, &px), &py), &pz) in out.iter_mut().zip(x).zip(y).zip(z) {
        *o = dist2(px, py, pz, cx, cy, cz);
    }
}

/// The K smallest (distance, index) pairs of `d`, in order, into `bd` / `bi`.
fn select_from(d: &[f32], bi: &mut [u32], bd: &mut [f32]) {
    let k = bd.len();
    let mut cnt = 0;
    for (i, &v) in d[..k].iter().enumerate() {
        cnt = insert(bd, bi, cnt, v, i as u32);
    }
    let rest = &d[k..];
    let mut chunks = rest.chunks_exact(CHUNK);
    let mut base = k;
    for ch in &mut chunks {
        let worst = bd[k - 1];
        // A chunk enters only if some distance is strictly below the K-th best (an equal one
        // has a higher index, so it loses the tie).
        let lo = ch.iter().fold(f32::INFINITY, |a, &v| if v < a { v } else { a });
        if lo < worst {
            for (j, &v) in ch.iter().enumerate() {
                if v < bd[k - 1] {
                    cnt = insert(bd, bi, cnt, v, (base + j) as u32);
                }
            }
        }
        base += CHUNK;
    }
    for (j, &v) in chunks.remainder().iter().enumerate() {
        if v < bd[k - 1] {
            cnt = insert(bd, bi, cnt, v, (base + j) as u32);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rnd_vec(n: usize, seed: u64, scale: f32, int: bool) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                let u = (s >> 40) as f32 / (1u64 << 24) as f32;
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
