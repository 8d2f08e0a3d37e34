//! How the convolution GEMMs share the cores: items over rayon with each GEMM on its thread, or
//! items in order with the GEMM splitting each product over rayon ([`GemmSplit`]), and a GEMM that never
//! threads ([`sgemm_serial`]) for the deterministic weight-gradient partial sums.

use rayon::prelude::*;

/// Largest `m*k + k*n` that the GEMM (`cpu::sgemm`) always multiplies on the calling thread: from
/// 2^15 on it may split a product over rayon (matrixmultiply's rule, which it keeps).
pub(super) const MM_SERIAL: usize = (1 << 15) - 1;

/// How a loop over work items shares the cores with the `m x k` by `k x n` GEMMs it runs.
/// Called from rayon tasks that already occupy every core, a GEMM that threads itself competes
/// with them (with matrixmultiply's own pool the ResNet stem ran 3x slower). So with enough items, the items go to
/// rayon and each GEMM runs in column blocks small enough to stay on the calling thread (blocks
/// of columns leave every output's summation, and so the result, unchanged), unless the product
/// is too deep for useful blocks; with few items, the items run in order and the GEMM splits
/// itself.
#[derive(Clone, Copy, Debug)]
pub(super) struct GemmSplit {
    /// Items in parallel on rayon.
    pub(super) par: bool,
    /// Columns per sgemm call.
    cols: usize,
}

impl GemmSplit {
    pub(super) fn new(m: usize, k: usize, items: usize) -> GemmSplit {
        let cols = if m * k + 64 * k <= MM_SERIAL { (MM_SERIAL - m * k) / k.max(1) } else { 0 };
        let enough = items >= rayon::current_num_threads().max(2);
        if cols >= 64 && enough {
            GemmSplit { par: true, cols }
        } else if enough {
            // Too deep for column blocks: items still on rayon, each GEMM as it decides (measured faster than items in order, 3.8 vs 4.6 ms for a 64 -> 128 3x3/2
            // conv at 64 px).
            GemmSplit { par: true, cols: usize::MAX }
        } else {
            GemmSplit { par: false, cols: usize::MAX }
        }
    }

    /// `C = alpha A B + beta C` (strides as `cpu::sgemm::sgemm`, C's column stride 1) in
    /// blocks of `self.cols` columns.
    ///
    /// # Safety
    /// As `cpu::sgemm::sgemm` for the whole product.
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn sgemm(&self, m: usize, k: usize, n: usize, alpha: f32, a: *const f32, rsa: usize, csa: usize, b: *const f32, rsb: usize, csb: usize, beta: f32, c: *mut f32, rsc: usize) {
        let mut j0 = 0;
        while j0 < n {
            let nn = self.cols.min(n - j0);
            crate::backend::cpu::sgemm::sgemm(m, k, nn, alpha, a, rsa as isize, csa as isize, b.add(j0 * csb), rsb as isize, csb as isize, beta, c.add(j0), rsc as isize, 1);
            j0 += nn;
        }
    }

    /// `body(scratch, item)` for every item, on rayon (one `init()` scratch per task) or in order.
    pub(super) fn run<S: Send>(&self, items: usize, init: impl Fn() -> S + Sync + Send, body: impl Fn(&mut S, usize) + Sync + Send) {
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
/// As `cpu::sgemm::sgemm` for the whole product (C's column stride 1).
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn sgemm_serial(m: usize, k: usize, n: usize, alpha: f32, a: *const f32, rsa: usize, csa: usize, b: *const f32, rsb: usize, csb: usize, beta: f32, c: *mut f32, rsc: usize) {
    let nb = n.clamp(1, 256);
    let kb = (MM_SERIAL / (m + nb)).max(1);
    let mut j0 = 0;
    while j0 < n {
        let nn = nb.min(n - j0);
        let mut k0 = 0;
        loop {
            let kk = kb.min(k - k0);
            let b0 = if k0 == 0 { beta } else { 1.0 };
            crate::backend::cpu::sgemm::sgemm(m, kk, nn, alpha, a.add(k0 * csa), rsa as isize, csa as isize, b.add(k0 * rsb + j0 * csb), rsb as isize, csb as isize, b0, c.add(j0), rsc as isize, 1);
            k0 += kk;
            if k0 >= k {
                break;
            }
        }
        j0 += nn;
    }
}
