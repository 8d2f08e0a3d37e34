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
    let mut y = vec![T::default(); n];
    advise_huge_pages(y.as_mut_ptr() as usize, n * std::mem::size_of::<T>());
    y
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
