//! 2-D max / average pooling and global average pooling on the CPU over `[b, c, h, w]` data
//! (any leading planes). GPU twin: `shaders/pool.wgsl` (one thread per output element).

use crate::backend::desc::PoolGeom;
use rayon::prelude::*;

impl PoolGeom {
    /// The window's rows (or columns) inside the input for output coordinate `o` along an axis
    /// of extent `n`: `[start, end)` after clipping away the padding.
    fn span(&self, o: usize, n: usize) -> (usize, usize) {
        let start = (o * self.stride) as isize - self.padding as isize;
        let end = (start + self.kernel as isize).min(n as isize);
        (start.max(0) as usize, end.max(0) as usize)
    }
}

/// Planes per rayon task for `work` element visits per plane: about 32k visits per task, since
/// a task costs microseconds to schedule (more on a busy machine) and planes are often tiny.
fn planes_per_task(work: usize) -> usize {
    (32768 / work.max(1)).max(1)
}

/// Window maximum and the flat index `iy * w + ix` of its first (row-major) maximal element
/// within the input plane; padding never wins (PyTorch pads with -inf). Needs padding <= kernel / 2
/// (checked by `ops::pool`), which keeps every window non-empty.
pub fn max_pool2d(x: &[f32], g: &PoolGeom) -> (Vec<f32>, Vec<u32>) {
    let (hw, out) = (g.h * g.w, g.ho * g.wo);
    let mut y = vec![0f32; g.planes * out];
    let mut idx = vec![0u32; g.planes * out];
    if y.is_empty() {
        return (y, idx);
    }
    let min_len = planes_per_task(out * g.kernel * g.kernel);
    y.par_chunks_mut(out).zip(idx.par_chunks_mut(out)).enumerate().with_min_len(min_len).for_each(|(pl, (yp, ip))| {
        let xp = &x[pl * hw..][..hw];
        for oy in 0..g.ho {
            let (y0, y1) = g.span(oy, g.h);
            for ox in 0..g.wo {
                let (x0, x1) = g.span(ox, g.w);
                // Windows are never empty (padding <= kernel / 2), so the first element seeds it.
                let mut bi = y0 * g.w + x0;
                let mut best = xp[bi];
                for iy in y0..y1 {
                    for (k, &v) in xp[iy * g.w + x0..iy * g.w + x1].iter().enumerate() {
                        if v > best {
                            best = v;
                            bi = iy * g.w + x0 + k;
                        }
                    }
                }
                let bi = bi as u32;
                yp[oy * g.wo + ox] = best;
                ip[oy * g.wo + ox] = bi;
            }
        }
    });
    (y, idx)
}

/// Window mean with padded taps counted as zeros, always divided by `kernel^2`
/// (PyTorch's `count_include_pad=True`; with padding <= kernel/2 no window passes the padding).
pub fn avg_pool2d(x: &[f32], g: &PoolGeom) -> Vec<f32> {
    let (hw, out) = (g.h * g.w, g.ho * g.wo);
    let inv = 1.0 / (g.kernel * g.kernel) as f32;
    let mut y = vec![0f32; g.planes * out];
    if y.is_empty() {
        return y;
    }
    let min_len = planes_per_task(out * g.kernel * g.kernel);
    y.par_chunks_mut(out).enumerate().with_min_len(min_len).for_each(|(pl, yp)| {
        let xp = &x[pl * hw..][..hw];
        for oy in 0..g.ho {
            let (y0, y1) = g.span(oy, g.h);
            for ox in 0..g.wo {
                let (x0, x1) = g.span(ox, g.w);
                let mut acc = 0f32;
                for iy in y0..y1 {
                    acc += xp[iy * g.w + x0..iy * g.w + x1].iter().sum::<f32>();
                }
                yp[oy * g.wo + ox] = acc * inv;
            }
        }
    });
    y
}

/// Mean of each of `planes` contiguous planes of `hw` elements.
pub fn global_avg_pool(x: &[f32], planes: usize, hw: usize) -> Vec<f32> {
    if hw == 0 {
        return vec![f32::NAN; planes];
    }
    x.par_chunks(hw).with_min_len(planes_per_task(hw)).map(|p| p.iter().sum::<f32>() / hw as f32).collect()
}

/// The output positions `[lo, hi)` along one axis whose windows contain input coordinate `i`
/// (windows start at `o * stride - padding` and span `kernel`), clipped to `0..n_out`.
pub fn windows_containing(i: usize, kernel: usize, stride: usize, padding: usize, n_out: usize) -> (usize, usize) {
    let top = i + padding;
    let lo = if top + 1 > kernel { (top + 1 - kernel).div_ceil(stride) } else { 0 };
    let hi = (top / stride + 1).min(n_out);
    (lo.min(hi), hi)
}

/// Input gradient of `max_pool2d`: each input element sums `dy` of the windows whose saved
/// argmax (`idx`, flat in-plane index) is that element, in row-major window order — the same
/// deterministic order as the GPU twin `max_pool2d_backward` in `shaders/pool_backward.wgsl`,
/// which gathers per input element; here each plane scatters its windows in that order instead
/// (one pass over the outputs rather than a window search per input element).
pub fn max_pool2d_backward(dy: &[f32], idx: &[u32], g: &PoolGeom) -> Vec<f32> {
    let (hw, out) = (g.h * g.w, g.ho * g.wo);
    let mut dx = vec![0f32; g.planes * hw];
    if dx.is_empty() || out == 0 {
        return dx;
    }
    let min_len = planes_per_task(hw + out);
    dx.par_chunks_mut(hw).enumerate().with_min_len(min_len).for_each(|(pl, dxp)| {
        let (dyp, ip) = (&dy[pl * out..][..out], &idx[pl * out..][..out]);
        for (&d, &i) in dyp.iter().zip(ip) {
            dxp[i as usize] += d;
        }
    });
    dx
}

/// Input gradient of `avg_pool2d` (count_include_pad): each input element gathers `dy / kernel^2`
/// of every window containing it. GPU twin: `avg_pool2d_backward` in `shaders/pool_backward.wgsl`.
pub fn avg_pool2d_backward(dy: &[f32], g: &PoolGeom) -> Vec<f32> {
    let (hw, out) = (g.h * g.w, g.ho * g.wo);
    let inv = 1.0 / (g.kernel * g.kernel) as f32;
    let mut dx = vec![0f32; g.planes * hw];
    if dx.is_empty() || out == 0 {
        return dx;
    }
    let min_len = planes_per_task(hw * 4);
    dx.par_chunks_mut(hw).enumerate().with_min_len(min_len).for_each(|(pl, dxp)| {
        let dyp = &dy[pl * out..][..out];
        for iy in 0..g.h {
            let (oy0, oy1) = windows_containing(iy, g.kernel, g.stride, g.padding, g.ho);
            for ix in 0..g.w {
                let (ox0, ox1) = windows_containing(ix, g.kernel, g.stride, g.padding, g.wo);
                let mut acc = 0f32;
                for oy in oy0..oy1 {
                    acc += dyp[oy * g.wo + ox0..oy * g.wo + ox1].iter().sum::<f32>();
                }
                dxp[iy * g.w + ix] = acc * inv;
            }
        }
    });
    dx
}

#[cfg(test)]
mod tests {
    use super::*;

    fn geom(planes: usize, h: usize, w: usize, kernel: usize, stride: usize, padding: usize) -> PoolGeom {
        let ho = (h + 2 * padding - kernel) / stride + 1;
        let wo = (w + 2 * padding - kernel) / stride + 1;
        PoolGeom { planes, h, w, kernel, stride, padding, ho, wo }
    }

    #[test]
    fn max_pool_3x3_s2_p1_hand_computed() {
        // 4x4 image 0..16: each window's max is its bottom-right valid element.
        let x: Vec<f32> = (0..16).map(|v| v as f32).collect();
        let g = geom(1, 4, 4, 3, 2, 1);
        let (y, i) = max_pool2d(&x, &g);
        assert_eq!(y, vec![5.0, 7.0, 13.0, 15.0]);
        assert_eq!(i, vec![5, 7, 13, 15]);
    }

    #[test]
    fn max_pool_ties_take_first_and_padding_never_wins() {
        // All-negative input: the padded zeros must not be chosen; ties go to the lowest index.
        let x = vec![-1.0; 9];
        let (y, i) = max_pool2d(&x, &geom(1, 3, 3, 2, 1, 1));
        assert_eq!(y.len(), 16);
        assert!(y.iter().all(|&v| v == -1.0));
        // output (1,1) covers rows 0..2, cols 0..2 -> first index 0; (3,3) only sees element 8
        assert_eq!(i[5], 0);
        assert_eq!(i[0], 0);
        assert_eq!(i[15], 8);
    }

    #[test]
    fn avg_pool_counts_padding() {
        let x = vec![1.0; 4]; // 2x2 of ones, 2x2 window, stride 2, padding 1 -> 2x2 output
        let y = avg_pool2d(&x, &geom(1, 2, 2, 2, 2, 1));
        assert_eq!(y, vec![0.25; 4]);
        let x: Vec<f32> = (0..16).map(|v| v as f32).collect();
        let y = avg_pool2d(&x, &geom(1, 4, 4, 2, 2, 0));
        assert_eq!(y, vec![2.5, 4.5, 10.5, 12.5]);
    }

    #[test]
    fn global_avg_of_planes() {
        assert_eq!(global_avg_pool(&[1.0, 2.0, 3.0, 10.0, 20.0, 30.0], 2, 3), vec![2.0, 20.0]);
    }
}
