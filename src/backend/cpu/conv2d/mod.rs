//! 2-D convolution on the CPU (NCHW, groups = 1, zero padding). Shallow convs (at most 16
//! input channels, 9+ taps: the ResNet stems, the tiny ResNets' first stage) run direct, from
//! one padded copy of each image, for the forward and the weight gradient. 3x3 stride-1 convs with enough
//! channels use Winograd F(2x2, 3x3) (2.25x fewer multiplies; the CPU is GEMM-bound, so this is
//! the lever that matters), for the forward, the input gradient (the forward of the flipped
//! kernel) and the weight gradient alike; other convs im2col over column tiles that fit in
//! cache, then the backend's GEMM (`cpu::sgemm`); unpadded stride-1 1x1 convs read the input
//! directly as the GEMM's right operand; convs whose window covers the whole map (3x3 on the
//! tiny preset's 2x2 maps) are one dense GEMM over a training batch. Work items go to rayon with
//! each GEMM kept on its thread where its shape allows, or run in order with the GEMM splitting
//! itself over rayon.
//! Files: `direct.rs`, `winograd.rs`, `im2col.rs`, `whole_map.rs` (the algorithms), `gemm.rs` (how their GEMMs share the
//! cores), `backward.rs` (input and weight gradients); which algorithm runs is decided once, by
//! [`algorithm`]. GPU twin: `shaders/conv2d.wgsl` (direct implicit GEMM).

mod backward;
mod direct;
mod gemm;
mod im2col;
mod whole_map;
mod winograd;

pub use backward::{conv2d_backward_input, conv2d_backward_weight, one_gemm_weight_gradient};
pub use whole_map::is_whole_map;

use super::alloc::{assume_init, uninit_output};
use crate::backend::desc::Conv2dGeom;
use std::mem::MaybeUninit;

/// How a convolution (its forward, and its weight gradient) is computed on the CPU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Algorithm {
    /// Direct, from zero-padded phase rows of each image (`direct.rs`): few input channels.
    Direct,
    /// Winograd F(2x2, 3x3) (`winograd.rs`).
    Winograd,
    /// im2col tiles + GEMM, or the input itself as the GEMM operand for pointwise convs (`im2col.rs`).
    Im2col,
    /// One dense GEMM over the batch for convs whose window covers the whole map (`whole_map.rs`).
    WholeMap,
}

/// Whether a conv can take Winograd: 3x3 stride 1 with channels enough that the GEMMs (depth
/// `c`) stay efficient. The weight gradient ([`conv2d_backward_weight`]) takes it whenever it can.
pub fn winograd_eligible(g: &Conv2dGeom) -> bool {
    g.kh == 3 && g.kw == 3 && g.stride == 1 && g.c >= 16 && g.o >= 16
}

/// Smallest batch that takes [`Algorithm::WholeMap`]. `examples/conv_algorithms` at 128 channels
/// on 2x2 maps, one thread (BENCHMARKS.md, session 18): at batch 32 it took 0.72-1.08 ms against
/// Winograd's 1.04-1.28; at 8 and 16 about the same as the others; at 1 and 2 it lost 4-10x to
/// im2col, whose GEMM is a few columns wide while this one assembles the whole dense weight.
pub const WHOLE_MAP_MIN_BATCH: usize = 16;

/// The one place the forward's algorithm (and so the input gradient's, the forward of the
/// flipped kernel) is chosen: Winograd for eligible convs when the batch is big enough to pay
/// for transforming the weights (`16 o c` floats per call) with GEMMs only `b x tiles` columns
/// wide, im2col otherwise. Measured per call at ResNet-18's stage shapes on the 2-vCPU AMD EPYC
/// VM (`cargo run --release --example conv_algorithms`, BENCHMARKS.md, sessions 13 and 15): from
/// batch 2 Winograd wins once the columns reach 32 and `o c / 2048` (512 channels at 4x4: 0.76x
/// at batch 32, 1.23x slower at batch 8); at batch 1, since the backend's own GEMM (session 15),
/// it wins from 64 channels on the same column rule (64 channels at 32x32: 0.45-0.57x of im2col's
/// time, 128 at 16x16: 0.76-0.92x, on 2 threads) and loses below (16 at 16x16: 1.2-1.9x).
/// Whole-map convs ([`is_whole_map`]) from [`WHOLE_MAP_MIN_BATCH`] on take [`Algorithm::WholeMap`]
/// for all three passes (its input and weight gradients follow this choice too). Shallow convs
/// ([`direct_eligible`]: at most 16 input channels, 9+ taps, depth at most 256, 8+ outputs)
/// take [`Algorithm::Direct`] on CPUs with AVX2 + FMA, ahead of Winograd.
pub fn algorithm(g: &Conv2dGeom) -> Algorithm {
    let cols = g.b * g.ho.div_ceil(2) * g.wo.div_ceil(2);
    if is_whole_map(g) && g.b >= WHOLE_MAP_MIN_BATCH {
        Algorithm::WholeMap
    } else if direct::eligible(g) {
        Algorithm::Direct
    } else if winograd_eligible(g) && (g.b >= 2 || g.c >= 64) && cols >= (g.o * g.c / 2048).max(32) {
        Algorithm::Winograd
    } else {
        Algorithm::Im2col
    }
}

/// Whether [`Algorithm::Direct`] can compute this conv on this CPU (see [`algorithm`]).
pub fn direct_eligible(g: &Conv2dGeom) -> bool {
    direct::eligible(g)
}

/// `y[b, o, oy, ox] = bias[o] + sum_{c, ki, kj} x[b, c, oy*s + ki - p, ox*s + kj - p] * w[o, c, ki, kj]`
/// (taps outside the input read 0). `x` is `[b, c, h, w]`, `weight` `[o, c, kh, kw]`, `bias` `[o]`.
pub fn conv2d(x: &[f32], weight: &[f32], bias: Option<&[f32]>, g: &Conv2dGeom) -> Vec<f32> {
    conv2d_using(algorithm(g), x, weight, bias, g)
}

/// [`conv2d`] by the algorithm `alg` instead of the one [`algorithm`] picks (benches and tests
/// compare the two). Winograd needs a 3x3 stride-1 geometry: others panic.
pub fn conv2d_using(alg: Algorithm, x: &[f32], weight: &[f32], bias: Option<&[f32]>, g: &Conv2dGeom) -> Vec<f32> {
    assert!(alg != Algorithm::Winograd || (g.kh == 3 && g.kw == 3 && g.stride == 1), "conv2d_using: Winograd needs a 3x3 stride-1 conv, found {g:?}");
    assert!(alg != Algorithm::WholeMap || is_whole_map(g), "conv2d_using: WholeMap needs a window over the whole map, found {g:?}");
    assert!(alg != Algorithm::Direct || direct::eligible(g), "conv2d_using: Direct needs at most 16 input channels, 9+ taps, 8+ outputs and AVX2, found {g:?}");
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
    match alg {
        Algorithm::Direct => direct::conv(x, weight, bias, g, out),
        Algorithm::Winograd => winograd::winograd_3x3(x, weight, bias, g, out),
        Algorithm::Im2col => im2col::im2col_conv(x, weight, bias, g, out),
        Algorithm::WholeMap => whole_map::conv(x, weight, bias, g, out.0),
    }
    // SAFETY: see above.
    unsafe { assume_init(y) }
}

/// A raw output pointer shared by rayon tasks that write disjoint regions.
#[derive(Clone, Copy)]
pub(super) struct OutPtr(pub(super) *mut f32);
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
        crate::testutil::rand_vec(n, seed, -1.0, 1.0)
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
        check_using(algorithm(&g), x, w, stride, padding, bias);
    }

    fn check_using(alg: Algorithm, x: [usize; 4], w: [usize; 4], stride: usize, padding: usize, bias: bool) {
        let g = Conv2dGeom::new(x, w, stride, padding).unwrap();
        let xv = rand(x.iter().product(), 1);
        let wv = rand(w.iter().product(), 2);
        let bv = rand(w[0], 3);
        let b = bias.then_some(&bv[..]);
        let got = conv2d_using(alg, &xv, &wv, b, &g);
        let want = conv2d_naive(&xv, &wv, b, &g);
        for (i, (a, e)) in got.iter().zip(&want).enumerate() {
            assert!((a - e).abs() <= 1e-4 + 1e-4 * e.abs(), "{alg:?} {x:?} {w:?} s{stride} p{padding}: [{i}] {a} vs {e}");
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
            assert!(winograd_eligible(&Conv2dGeom::new(x, w, 1, p).unwrap()));
            for alg in [Algorithm::Winograd, Algorithm::Im2col] {
                check_using(alg, x, w, 1, p, true);
                check_using(alg, x, w, 1, p, false);
            }
        }
    }

    #[test]
    fn direct_matches_naive() {
        // The stems (64 and 128 px; batch 1 in row bands), partial register tiles (13 outputs;
        // widths not a multiple of 16), strides 1-3, paddings 0-3, 1 to 16 input channels.
        let shapes: [([usize; 4], [usize; 4], usize, usize); 8] = [
            ([2, 3, 64, 64], [16, 3, 7, 7], 2, 3),
            ([1, 3, 128, 128], [8, 3, 7, 7], 2, 3),
            ([2, 2, 17, 13], [13, 2, 3, 3], 1, 1),
            ([3, 1, 9, 11], [8, 1, 5, 5], 3, 2),
            ([2, 3, 23, 21], [8, 3, 7, 7], 2, 0),
            ([1, 4, 7, 40], [12, 4, 3, 4], 2, 1),
            ([3, 16, 16, 16], [16, 16, 3, 3], 1, 1),
            ([2, 16, 9, 16], [32, 16, 3, 3], 2, 1),
        ];
        for (x, w, s, p) in shapes {
            let g = Conv2dGeom::new(x, w, s, p).unwrap();
            if !crate::backend::cpu::has_avx2_fma() {
                assert!(!direct_eligible(&g));
                continue;
            }
            assert_eq!(algorithm(&g), Algorithm::Direct, "{g:?}");
            check_using(Algorithm::Direct, x, w, s, p, true);
            check_using(Algorithm::Direct, x, w, s, p, false);
        }
        // Not for 17+ input channels, fewer than 9 taps or fewer than 8 outputs.
        assert_ne!(algorithm(&Conv2dGeom::new([2, 17, 9, 9], [8, 17, 3, 3], 1, 1).unwrap()), Algorithm::Direct);
        assert_ne!(algorithm(&Conv2dGeom::new([2, 4, 9, 9], [8, 4, 1, 1], 1, 0).unwrap()), Algorithm::Direct);
        assert_ne!(algorithm(&Conv2dGeom::new([2, 3, 9, 9], [7, 3, 3, 3], 1, 1).unwrap()), Algorithm::Direct);
    }

    #[test]
    fn forward_algorithm_follows_batch_and_tiles() {
        let pick = |b: usize, c: usize, s: usize| algorithm(&Conv2dGeom::new([b, c, s, s], [c, c, 3, 3], 1, 1).unwrap());
        // Batch 1 (a rollout's inference): Winograd for the first two ResNet-18 stages of a 128 px
        // view (64 and 128 channels, 256 and 64 tiles), im2col for the last two (16 and 4 tiles)
        // and for the tiny preset's narrow stages.
        for (c, s, alg) in [(64, 32, Algorithm::Winograd), (128, 16, Algorithm::Winograd), (256, 8, Algorithm::Im2col), (512, 4, Algorithm::Im2col), (32, 8, Algorithm::Im2col)] {
            assert_eq!(pick(1, c, s), alg, "b1 {c}@{s}");
        }
        // A training batch: Winograd at the tiny preset's stages from 32 ch at 8x8 to 64 at 4x4,
        // the dense whole-map GEMM at its last (128 at 2x2), which batch 1 leaves to im2col.
        for (c, s) in [(32, 8), (64, 4)] {
            assert_eq!(pick(32, c, s), Algorithm::Winograd, "b32 {c}@{s}");
        }
        // The first stage (16 channels) goes direct at every batch where the CPU allows.
        for b in [1, 32] {
            assert_eq!(pick(b, 16, 16) == Algorithm::Direct, crate::backend::cpu::has_avx2_fma(), "b{b} 16@16");
        }
        assert_eq!(pick(32, 128, 2), Algorithm::WholeMap);
        assert_eq!(pick(WHOLE_MAP_MIN_BATCH, 128, 2), Algorithm::WholeMap);
        assert_ne!(pick(WHOLE_MAP_MIN_BATCH - 1, 128, 2), Algorithm::WholeMap);
        assert_eq!(pick(1, 128, 2), Algorithm::Im2col);
        assert_eq!(pick(8, 512, 4), Algorithm::Im2col); // 32 columns of 512 x 512 GEMMs
        assert_eq!(pick(32, 512, 4), Algorithm::Winograd); // 128 columns
        assert_eq!(pick(4, 64, 4), Algorithm::Im2col); // 16 columns
        assert_eq!(pick(8, 64, 4), Algorithm::Winograd); // 32 columns, small weights
        // Never for what Winograd cannot compute.
        assert_eq!(algorithm(&Conv2dGeom::new([32, 64, 16, 16], [64, 64, 3, 3], 2, 1).unwrap()), Algorithm::Im2col);
        assert_ne!(algorithm(&Conv2dGeom::new([32, 8, 16, 16], [64, 8, 3, 3], 1, 1).unwrap()), Algorithm::Winograd);
    }

    #[test]
    fn whole_map_convs_are_recognised_and_match_naive() {
        let whole = |x: [usize; 4], w: [usize; 4], s: usize, p: usize| is_whole_map(&Conv2dGeom::new(x, w, s, p).unwrap());
        assert!(whole([1, 4, 2, 2], [4, 4, 3, 3], 1, 1));
        assert!(whole([1, 4, 1, 1], [4, 4, 3, 3], 1, 1));
        assert!(whole([1, 4, 3, 3], [4, 4, 5, 5], 1, 2));
        assert!(whole([1, 4, 2, 1], [4, 4, 3, 2], 1, 1));
        assert!(!whole([1, 4, 4, 4], [4, 4, 3, 3], 1, 1)); // corner outputs miss the far inputs
        assert!(!whole([1, 4, 3, 3], [4, 4, 3, 3], 1, 1));
        assert!(!whole([1, 4, 2, 2], [4, 4, 3, 3], 2, 1)); // stride 2
        assert!(!whole([1, 4, 2, 2], [4, 4, 1, 1], 1, 0)); // 1x1: each output sees one input
        assert!(!whole([1, 4, 2, 2], [4, 4, 3, 3], 1, 2)); // 4x4 output: far taps fall outside
        // Forced at every batch (the rule takes it from WHOLE_MAP_MIN_BATCH on), with and without bias.
        for (x, w, p) in [([1, 5, 2, 2], [4, 5, 3, 3], 1), ([3, 5, 2, 2], [7, 5, 3, 3], 1), ([2, 3, 1, 1], [4, 3, 3, 3], 1), ([2, 3, 2, 1], [4, 3, 3, 2], 1), ([2, 4, 3, 3], [5, 4, 5, 5], 2)] {
            check_using(Algorithm::WholeMap, x, w, 1, p, true);
            check_using(Algorithm::WholeMap, x, w, 1, p, false);
        }
        check([WHOLE_MAP_MIN_BATCH + 1, 6, 2, 2], [5, 6, 3, 3], 1, 1, true);
    }

    #[test]
    fn large_maps_use_pixel_tiles() {
        // 50x50 = 2500 pixels > TILE_COLS / 2: the per-image tiled path with a partial last tile.
        check([2, 3, 50, 50], [4, 3, 3, 3], 1, 1, true);
        check([1, 4, 70, 64], [2, 4, 1, 1], 1, 0, false);
        // The stem's shape: depth 147 takes L2-sized tiles of 320 columns (1024 = 3 x 320 + 64).
        check([2, 3, 64, 64], [16, 3, 7, 7], 2, 3, true);
    }

    #[test]
    fn rejects_zero_stride_and_oversized_kernel() {
        assert!(Conv2dGeom::new([1, 1, 4, 4], [1, 1, 3, 3], 0, 0).is_none());
        assert!(Conv2dGeom::new([1, 1, 2, 2], [1, 1, 5, 5], 1, 1).is_none());
        assert!(Conv2dGeom::new([1, 1, 2, 2], [1, 1, 4, 4], 1, 1).is_some());
    }
}
