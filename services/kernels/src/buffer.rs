//! Aligned storage for packed weights and activation panels.
//!
//! Owns [`AlignedBuf`], a zero-initialised heap buffer whose start is 64-byte aligned so that every AMX
//! tile row and every ZMM load of packed data stays inside one cache line, and the per-thread panel
//! cache that lets repeated products reuse one activation panel instead of faulting in fresh pages on
//! each call. Nothing here knows about layouts; the kernels decide what the bytes mean.
//!
//! Packed weights ([`AlignedBuf::zeroed_weights`]) are also 2 MiB aligned and offered to Linux's
//! transparent huge pages before their first touch. A replan streams every weight of a stage from
//! memory once per pass (the flow head's 0.6 GB eight times), and with 4 KiB pages that is a TLB miss
//! every 4 KiB of the stream; with 2 MiB pages it is one per 2 MiB. Where THP is off (`never`) the
//! advice is ignored and nothing else changes.

use std::alloc::Layout;
use std::cell::Cell;
use std::ptr::NonNull;

/// One cache line: the alignment (and allocation granule) of every buffer.
const LINE: usize = 64;
/// The x86-64 huge page size weights are aligned to.
const HUGE_PAGE: usize = 2 << 20;

/// A zero-initialised, 64-byte aligned byte buffer (2 MiB aligned for weights).
pub(crate) struct AlignedBuf {
    ptr: NonNull<u8>,
    bytes: usize,
    align: usize,
}

// SAFETY: the buffer owns its allocation exclusively (no interior sharing); moving it to or sharing
// `&AlignedBuf` across threads is as safe as for a `Vec<u8>`.
unsafe impl Send for AlignedBuf {}
// SAFETY: see `Send`; `&self` methods only read.
unsafe impl Sync for AlignedBuf {}

impl Default for AlignedBuf {
    fn default() -> Self {
        AlignedBuf {
            ptr: NonNull::<Line>::dangling().cast(),
            bytes: 0,
            align: LINE,
        }
    }
}

/// The alignment unit of an empty buffer's dangling pointer.
#[repr(C, align(64))]
struct Line([u8; 64]);

impl Drop for AlignedBuf {
    fn drop(&mut self) {
        if self.bytes > 0 {
            // SAFETY: allocated in `allocate` with exactly this size and alignment, freed once.
            unsafe {
                std::alloc::dealloc(
                    self.ptr.as_ptr(),
                    Layout::from_size_align_unchecked(self.bytes, self.align),
                )
            };
        }
    }
}

impl AlignedBuf {
    /// A buffer of at least `bytes` bytes (rounded up to whole cache lines), all zero.
    pub(crate) fn zeroed(bytes: usize) -> Self {
        Self::allocate(bytes, LINE, false)
    }

    /// Like [`AlignedBuf::zeroed`] for long-lived packed weights: buffers of a huge page or more
    /// start on a 2 MiB boundary and are advised to use transparent huge pages.
    pub(crate) fn zeroed_weights(bytes: usize) -> Self {
        if bytes >= HUGE_PAGE {
            Self::allocate(bytes, HUGE_PAGE, true)
        } else {
            Self::zeroed(bytes)
        }
    }

    fn allocate(bytes: usize, align: usize, huge: bool) -> Self {
        let bytes = bytes.div_ceil(LINE) * LINE;
        if bytes == 0 {
            return AlignedBuf::default();
        }
        let layout = Layout::from_size_align(bytes, align).unwrap_or_else(|_| {
            panic!("{bytes} bytes at alignment {align} exceed the address space")
        });
        // SAFETY: `layout` has a non-zero size.
        let raw = unsafe {
            if huge {
                // Not zeroed by the allocator: the advice must come before the first touch, or the
                // range is already backed by small pages.
                std::alloc::alloc(layout)
            } else {
                std::alloc::alloc_zeroed(layout)
            }
        };
        let Some(ptr) = NonNull::new(raw) else {
            std::alloc::handle_alloc_error(layout)
        };
        if huge {
            advise_huge_pages_raw(ptr.as_ptr(), bytes);
            // SAFETY: `ptr` is valid for `bytes` bytes of writes, freshly allocated.
            unsafe { ptr.as_ptr().write_bytes(0, bytes) };
        }
        AlignedBuf { ptr, bytes, align }
    }

    /// Capacity in bytes (a multiple of 64).
    pub(crate) fn bytes(&self) -> usize {
        self.bytes
    }

    /// Makes the buffer hold at least `bytes` bytes, keeping its allocation when it is large enough.
    /// Contents are unspecified afterwards: callers overwrite what they read.
    pub(crate) fn reserve_bytes(&mut self, bytes: usize) {
        if self.bytes < bytes {
            *self = AlignedBuf::zeroed(bytes);
        }
    }

    /// Start of the buffer.
    pub(crate) fn as_ptr(&self) -> *const u8 {
        self.ptr.as_ptr()
    }

    /// Start of the buffer, writable.
    pub(crate) fn as_mut_ptr(&mut self) -> *mut u8 {
        self.ptr.as_ptr()
    }

    /// The buffer as bf16 bit patterns.
    pub(crate) fn as_u16(&self) -> &[u16] {
        // SAFETY: the allocation holds `bytes` initialised (zeroed, then written) bytes at 64-byte
        // alignment, which satisfies u16's; every bit pattern is a valid u16; the borrow of `self`
        // keeps the memory alive. An empty buffer's dangling pointer is aligned and non-null.
        unsafe { std::slice::from_raw_parts(self.as_ptr().cast(), self.bytes / 2) }
    }

    /// The buffer as f32 values.
    pub(crate) fn as_f32(&self) -> &[f32] {
        // SAFETY: as in `as_u16`: 64-byte alignment satisfies f32's, every bit pattern is a valid
        // f32, and the bytes are initialised.
        unsafe { std::slice::from_raw_parts(self.as_ptr().cast(), self.bytes / 4) }
    }

    /// The buffer as writable f32 values.
    pub(crate) fn as_f32_mut(&mut self) -> &mut [f32] {
        let len = self.bytes / 4;
        // SAFETY: as in `as_f32`, and the exclusive borrow of `self` rules out aliasing.
        unsafe { std::slice::from_raw_parts_mut(self.as_mut_ptr().cast(), len) }
    }

    /// The buffer as writable bf16 bit patterns.
    pub(crate) fn as_u16_mut(&mut self) -> &mut [u16] {
        let len = self.bytes / 2;
        // SAFETY: as in `as_u16`, and the exclusive borrow of `self` rules out aliasing.
        unsafe { std::slice::from_raw_parts_mut(self.as_mut_ptr().cast(), len) }
    }
}

/// Asks Linux to back the whole 2 MiB pages inside `memory` with transparent huge pages when they
/// are first touched: for large, long-lived buffers such as weights, called before they are
/// written (see the module documentation). Advice only: a kernel without THP, or with it set to
/// `never`, refuses or ignores it and the memory keeps small pages; nothing is computed
/// differently either way.
pub fn advise_huge_pages<T>(memory: &mut [std::mem::MaybeUninit<T>]) {
    advise_huge_pages_raw(memory.as_mut_ptr().cast(), std::mem::size_of_val(memory));
}

/// `madvise(MADV_HUGEPAGE)` on the whole 2 MiB pages of `[ptr, ptr + bytes)`.
fn advise_huge_pages_raw(ptr: *mut u8, bytes: usize) {
    let start = (ptr as usize).next_multiple_of(HUGE_PAGE);
    let end = (ptr as usize).saturating_add(bytes) / HUGE_PAGE * HUGE_PAGE;
    if end <= start {
        return;
    }
    #[cfg(target_os = "linux")]
    // SAFETY: the range lies inside memory the caller owns; MADV_HUGEPAGE changes no contents and
    // no mapping, only how future faults are backed. The result is deliberately ignored (advice).
    unsafe {
        libc::madvise(start as *mut libc::c_void, end - start, libc::MADV_HUGEPAGE);
    }
}

thread_local! {
    /// One activation panel per thread, reused across calls. Taken out while in use, so a product that
    /// re-enters the kernels on the same thread (rayon work stealing) simply allocates its own.
    static PANEL: Cell<AlignedBuf> = Cell::new(AlignedBuf::default());
    /// One accumulator block per thread (the AMX kernel's C tiles), reused the same way.
    static ACCUM: Cell<AlignedBuf> = Cell::new(AlignedBuf::default());
}

/// Which per-thread buffer to borrow.
#[derive(Clone, Copy)]
pub(crate) enum Slot {
    /// The converted activation block.
    Panel,
    /// The AMX kernel's accumulator tiles.
    Accum,
}

fn with_slot<R>(slot: Slot, f: impl FnOnce(&Cell<AlignedBuf>) -> R) -> R {
    match slot {
        Slot::Panel => PANEL.with(f),
        Slot::Accum => ACCUM.with(f),
    }
}

/// Borrows this thread's cached buffer for `slot` with room for `bytes` bytes.
pub(crate) fn take(slot: Slot, bytes: usize) -> AlignedBuf {
    let mut buf = with_slot(slot, |c| c.take());
    buf.reserve_bytes(bytes);
    buf
}

/// Returns a buffer to this thread's cache for `slot`, keeping the larger of it and whatever is cached.
pub(crate) fn give_back(slot: Slot, buf: AlignedBuf) {
    with_slot(slot, |c| {
        let cached = c.take();
        c.set(if cached.bytes() > buf.bytes() {
            cached
        } else {
            buf
        });
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weight_buffers_are_zeroed_and_huge_page_aligned() {
        let buf = AlignedBuf::zeroed_weights(HUGE_PAGE + 100);
        assert_eq!(buf.as_ptr() as usize % HUGE_PAGE, 0);
        assert_eq!(buf.bytes(), (HUGE_PAGE + 100).div_ceil(LINE) * LINE);
        assert!(buf.as_u16().iter().all(|&x| x == 0));
        let small = AlignedBuf::zeroed_weights(1000);
        assert_eq!(small.as_ptr() as usize % LINE, 0);
        assert_eq!(small.bytes(), 1024);
        assert!(small.as_u16().iter().all(|&x| x == 0));
    }

    #[test]
    fn reserving_keeps_a_large_enough_buffer_and_grows_a_small_one() {
        let mut buf = AlignedBuf::zeroed(256);
        let first = buf.as_ptr();
        buf.reserve_bytes(128);
        assert_eq!((buf.as_ptr(), buf.bytes()), (first, 256));
        buf.reserve_bytes(4096);
        assert!(buf.bytes() >= 4096);
        assert_eq!(buf.as_ptr() as usize % LINE, 0);
        let empty = AlignedBuf::default();
        assert_eq!((empty.bytes(), empty.as_u16().len()), (0, 0));
    }
}
