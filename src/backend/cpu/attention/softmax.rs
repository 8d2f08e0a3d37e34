//! The masked, numerically stable row softmax both CPU attention paths use (exp by a polynomial
//! that vectorises; AVX2 + FMA where the CPU has them).

/// In place over each row of `scores` ([rows, s]): p = exp(x - max) for kept entries, 0 for masked
/// ones; `sums[row]` receives the row's sum (0 when every entry is masked).
pub(super) fn softmax_rows(scores: &mut [f32], s: usize, mask: Option<&[u32]>, sums: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if crate::backend::cpu::has_avx2_fma() {
            // SAFETY: the CPU supports the features the function is compiled for (checked above).
            unsafe { softmax_rows_avx2(scores, s, mask, sums) };
            return;
        }
    }
    softmax_rows_generic::<false>(scores, s, mask, sums);
}

/// The same loop compiled with AVX2 + FMA so the exp polynomial and reductions vectorise 8-wide
/// and the polynomial's multiply-adds fuse.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_rows_avx2(scores: &mut [f32], s: usize, mask: Option<&[u32]>, sums: &mut [f32]) {
    softmax_rows_generic::<true>(scores, s, mask, sums)
}

#[inline(always)]
fn softmax_rows_generic<const FMA: bool>(scores: &mut [f32], s: usize, mask: Option<&[u32]>, sums: &mut [f32]) {
    for (r, (row, sum)) in scores.chunks_exact_mut(s).zip(sums.iter_mut()).enumerate() {
        *sum = match mask {
            None => softmax_row::<FMA>(row, None),
            Some(m) => softmax_row::<FMA>(row, Some(&m[r * s..(r + 1) * s])),
        };
    }
}

/// Lanes of the manual reductions: independent accumulators let LLVM vectorise max and sum (it
/// will not reorder a single serial float accumulator), two 8-wide vectors per step for overlap.
const LANES: usize = 8;

#[inline(always)]
pub(super) fn softmax_row<const FMA: bool>(row: &mut [f32], keep: Option<&[u32]>) -> f32 {
    let masked = |i: usize| keep.is_some_and(|k| k[i] == 0);
    // Row max over kept entries.
    let mut mx = [f32::NEG_INFINITY; LANES];
    let n8 = row.len() / LANES * LANES;
    match keep {
        None => {
            for c in row[..n8].chunks_exact(LANES) {
                for j in 0..LANES {
                    mx[j] = if c[j] > mx[j] { c[j] } else { mx[j] };
                }
            }
        }
        Some(kp) => {
            for (c, kc) in row[..n8].chunks_exact(LANES).zip(kp[..n8].chunks_exact(LANES)) {
                for j in 0..LANES {
                    let x = if kc[j] != 0 { c[j] } else { f32::NEG_INFINITY };
                    mx[j] = if x > mx[j] { x } else { mx[j] };
                }
            }
        }
    }
    let mut m = mx.iter().fold(f32::NEG_INFINITY, |a, &b| if b > a { b } else { a });
    for (i, &x) in row.iter().enumerate().skip(n8) {
        if !masked(i) && x > m {
            m = x;
        }
    }
    if m == f32::NEG_INFINITY {
        // Every key masked: the row contributes nothing (zeros out), by definition here.
        row.fill(0.0);
        return 0.0;
    }
    let mut acc = [0f32; LANES];
    match keep {
        None => {
            for c in row[..n8].chunks_exact_mut(LANES) {
                for j in 0..LANES {
                    c[j] = exp_le0::<FMA>(c[j] - m);
                    acc[j] += c[j];
                }
            }
        }
        Some(kp) => {
            for (c, kc) in row[..n8].chunks_exact_mut(LANES).zip(kp[..n8].chunks_exact(LANES)) {
                for j in 0..LANES {
                    let e = exp_le0::<FMA>(c[j] - m);
                    c[j] = if kc[j] != 0 { e } else { 0.0 };
                    acc[j] += c[j];
                }
            }
        }
    }
    let mut sum: f32 = acc.iter().sum();
    for i in n8..row.len() {
        row[i] = if masked(i) { 0.0 } else { exp_le0::<FMA>(row[i] - m) };
        sum += row[i];
    }
    sum
}

/// a * b + c, fused when the caller is compiled with FMA (a libm call otherwise, so not then).
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// e^x for x <= 0 (softmax arguments; results under e^-87 ~ 1.6e-38 flush to 0), branch-free so
/// it vectorises: x = n ln2 + r with |r| <= ln2/2, e^r = 1 + r + r^2 P(r) with Cephes' degree-5
/// minimax P (relative error ~1e-7), 2^n by building the exponent bits.
#[inline(always)]
pub(super) fn exp_le0<const FMA: bool>(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // 1.5 * 2^23: adding it rounds to the nearest integer and leaves n in the low mantissa bits.
    const MAGIC: f32 = 12_582_912.0;
    let x = if x < -87.0 { -87.0 } else { x };
    let x = if x > 88.0 { 88.0 } else { x };
    let t = madd::<FMA>(x, LOG2E, MAGIC);
    let n = t - MAGIC;
    let ni = t.to_bits().wrapping_sub(MAGIC.to_bits()) as i32;
    let r = madd::<FMA>(n, -LN2_LO, madd::<FMA>(n, -LN2_HI, x));
    let p = madd::<FMA>(1.987_569_1e-4, r, 1.398_199_9e-3);
    let p = madd::<FMA>(p, r, 8.333_452e-3);
    let p = madd::<FMA>(p, r, 4.166_579_6e-2);
    let p = madd::<FMA>(p, r, 1.666_666_5e-1);
    let p = madd::<FMA>(p, r, 5.000_000_1e-1);
    let e = madd::<FMA>(p, r * r, r) + 1.0;
    let e = e * f32::from_bits(((ni + 127) as u32) << 23);
    // x == -87 (clamped) stands for "far below": softmax weights that small are 0 in f32 anyway.
    if x <= -87.0 { 0.0 } else { e }
}
