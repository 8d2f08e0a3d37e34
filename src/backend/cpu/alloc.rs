//! CPU output buffers: zeroed or uninitialised op outputs, with transparent huge pages for the
//! large ones (fresh multi-MB allocations otherwise fault in 4 KiB pages, which costs more than
//! the op). Every CPU kernel family allocates its outputs here.

use std::mem::MaybeUninit;

/// Outputs at least this many elements (16 MB) are streamed past the caches: they cannot stay
/// cached for the next op anyway, while smaller ones should.
pub const NT_MIN_ELEMS: usize = 4 << 20;

/// A zeroed f32 buffer for a large op output. A fresh allocation of tens of MB comes straight from
/// `mmap`, and faulting it in 4 KiB pages costs more than the op itself (about 10 ms for 35 MB
/// here); asking for transparent huge pages before the first touch cuts that to a few faults.
pub fn zeroed_output(n: usize) -> Vec<f32> {
    zeroed(n)
}

/// [`zeroed_output`] for any plain element type (`T::default()` must be all-zero bits, as for
/// f32 and u32, so the allocation comes zeroed from the system).
pub fn zeroed<T: Clone + Default>(n: usize) -> Vec<T> {
    keep_freed_memory();
    let mut y = vec![T::default(); n];
    advise_huge_pages(y.as_mut_ptr() as usize, n * std::mem::size_of::<T>());
    y
}

/// Tells glibc's malloc, once per process, to keep freed memory for reuse: blocks up to 32 MB
/// (its largest mmap threshold) come from the heap instead of fresh `mmap`s, and the heap's top is
/// never given back to the system. With glibc's defaults a training step's activations (0.1-16
/// MB each, freed and allocated again every step) kept returning to the kernel and faulting back
/// in: 12 tiny-FPV-Net steps took 159k page faults and 277 ms a step, against 66k and 265 ms with
/// these settings (BENCHMARKS.md). The cost is that the process keeps its peak heap, which a
/// training or evaluation loop reaches again on every step anyway. Called by the CPU backend's
/// allocation functions; a no-op elsewhere than Linux with glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            extern "C" {
                fn mallopt(param: i32, value: i32) -> i32;
            }
            const M_TRIM_THRESHOLD: i32 = -1;
            const M_MMAP_THRESHOLD: i32 = -3;
            // SAFETY: mallopt only changes the allocator's thresholds; a refused value (return 0)
            // leaves the default, which is harmless.
            unsafe {
                mallopt(M_MMAP_THRESHOLD, 32 << 20);
                mallopt(M_TRIM_THRESHOLD, i32::MAX);
            }
        });
    }
}

/// Asks for transparent huge pages for a buffer of at least 4 MiB before its first touch.
fn advise_huge_pages(start: usize, bytes: usize) {
    #[cfg(target_os = "linux")]
    if bytes >= 4 << 20 {
        extern "C" {
            fn madvise(addr: *mut std::ffi::c_void, len: usize, advice: i32) -> i32;
        }
        const MADV_HUGEPAGE: i32 = 14;
        const PAGE: usize = 4096;
        let aligned = start.next_multiple_of(PAGE);
        let len = (start + bytes - aligned) / PAGE * PAGE;
        // SAFETY: the range lies inside the caller's allocation; the advice changes how pages are
        // backed, never their contents. Failure is harmless.
        unsafe {
            madvise(aligned as *mut std::ffi::c_void, len, MADV_HUGEPAGE);
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (start, bytes);
}

/// An op output of `n` floats that the op writes in full, left uninitialised: zeroing it first
/// (a memset of reused heap memory, or the kernel clearing fresh pages) costs a whole extra pass,
/// as much as a simple op itself. Huge outputs get huge pages as in [`zeroed`]. Once every element
/// is written, [`assume_init`] makes it the output.
pub fn uninit_output(n: usize) -> Vec<MaybeUninit<f32>> {
    keep_freed_memory();
    let mut y: Vec<MaybeUninit<f32>> = Vec::with_capacity(n);
    // SAFETY: the capacity is n, and MaybeUninit elements need no initialisation.
    unsafe { y.set_len(n) };
    advise_huge_pages(y.as_mut_ptr() as usize, n * 4);
    y
}

/// The finished output of [`uninit_output`].
///
/// # Safety
/// Every element of `y` must have been written.
pub unsafe fn assume_init(y: Vec<MaybeUninit<f32>>) -> Vec<f32> {
    let mut y = std::mem::ManuallyDrop::new(y);
    // SAFETY: same allocation, length and capacity; MaybeUninit<f32> has f32's layout, and the
    // caller guarantees every element is initialised.
    unsafe { Vec::from_raw_parts(y.as_mut_ptr() as *mut f32, y.len(), y.capacity()) }
}

/// Scratch buffers larger than this many floats (64 MB) are not kept for reuse.
const SCRATCH_KEEP_MAX: usize = 16 << 20;
/// Scratch buffers a thread keeps for reuse: enough for the distinct sizes of a training step's
/// convolutions (forward and backward, every stage), so that they stop churning.
const SCRATCH_KEEP: usize = 8;

thread_local! {
    static SCRATCH: std::cell::RefCell<Vec<Vec<f32>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A kernel's working buffer of `len` floats, taken from this thread's pool and given back when
/// dropped: a hot loop's per-job buffers (the im2col columns of every conv of every step) are
/// allocated, zeroed and faulted in once per thread instead of once per call. Its contents are
/// whatever its last user left there, so a caller must write every element it reads.
pub struct Scratch {
    buf: Vec<f32>,
    len: usize,
}

/// A [`Scratch`] of `len` floats (contents unspecified, but initialised f32 values): the
/// smallest pooled buffer that holds `len`, else a fresh zeroed one (never a grown pooled one,
/// whose growth would copy its old contents).
pub fn scratch(len: usize) -> Scratch {
    if len == 0 {
        // Nothing to hold: leave the pool's buffers to the callers that need them.
        return Scratch { buf: Vec::new(), len };
    }
    let pooled = SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        let best = s.iter().enumerate().filter(|(_, b)| b.len() >= len).min_by_key(|(_, b)| b.len()).map(|(i, _)| i);
        best.map(|i| s.swap_remove(i))
    });
    Scratch { buf: pooled.unwrap_or_else(|| zeroed(len)), len }
}

impl std::ops::Deref for Scratch {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.buf[..self.len]
    }
}

impl std::ops::DerefMut for Scratch {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.buf[..self.len]
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.buf);
        if buf.len() > SCRATCH_KEEP_MAX || buf.is_empty() {
            return;
        }
        // `try_with`: a Scratch dropped during thread teardown just frees its buffer. A full pool
        // keeps the larger buffers (they serve every smaller request).
        let _ = SCRATCH.try_with(|s| {
            let mut s = s.borrow_mut();
            s.push(buf);
            if s.len() > SCRATCH_KEEP {
                let smallest = (0..s.len()).min_by_key(|&i| s[i].len()).expect("non-empty");
                s.swap_remove(smallest);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scratch_is_reused_after_drop_and_distinct_while_held() {
        let a = scratch(1000);
        let pa = a.as_ptr();
        assert_eq!(a.len(), 1000);
        let b = scratch(10);
        assert_ne!(b.as_ptr(), pa, "two live scratches must not share memory");
        drop(b);
        drop(a);
        // A smaller request reuses a larger buffer (the smallest that fits: not b's 10 floats).
        let c = scratch(500);
        assert_eq!(c.as_ptr(), pa);
        assert_eq!(c.len(), 500);
        drop(c);
        // A larger request than any pooled buffer gets a fresh one; the pool keeps both after.
        let mut d = scratch(5000);
        assert_eq!(d.len(), 5000);
        assert_ne!(d.as_ptr(), pa);
        d[4999] = 1.0;
        assert_eq!(d[4999], 1.0);
        drop(d);
        // Best fit: 800 floats come from the 1000-float buffer, not the 5000-float one.
        assert_eq!(scratch(800).as_ptr(), pa);
    }

    #[test]
    fn huge_scratch_is_not_kept() {
        let h = scratch(SCRATCH_KEEP_MAX + 1);
        let ph = h.as_ptr();
        drop(h);
        let s = scratch(1);
        assert_ne!(s.as_ptr(), ph);
    }
}
