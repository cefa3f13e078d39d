//! Cache-line-aligned storage for packed weights and activation panels.
//!
//! Owns [`AlignedBuf`], a heap buffer whose start is 64-byte aligned so that every AMX tile row and every
//! ZMM load of packed data stays inside one cache line, and the per-thread panel cache that lets repeated
//! products reuse one activation panel instead of faulting in fresh pages on each call. Nothing here knows
//! about layouts; the kernels decide what the bytes mean.

use std::cell::{Cell, RefCell};

/// One cache line; the unit the buffers are allocated in.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line([u8; 64]);

/// A zero-initialised, 64-byte aligned byte buffer.
#[derive(Default)]
pub(crate) struct AlignedBuf {
    lines: Vec<Line>,
}

impl AlignedBuf {
    /// A buffer of at least `bytes` bytes (rounded up to whole cache lines), all zero.
    pub(crate) fn zeroed(bytes: usize) -> Self {
        AlignedBuf {
            lines: vec![Line([0; 64]); bytes.div_ceil(64)],
        }
    }

    /// Capacity in bytes (a multiple of 64).
    pub(crate) fn bytes(&self) -> usize {
        self.lines.len() * 64
    }

    /// Makes the buffer hold at least `bytes` bytes, keeping its allocation when it is large enough.
    /// Contents are unspecified afterwards: callers overwrite what they read.
    pub(crate) fn reserve_bytes(&mut self, bytes: usize) {
        let lines = bytes.div_ceil(64);
        if self.lines.len() < lines {
            self.lines = vec![Line([0; 64]); lines];
        }
    }

    /// Start of the buffer.
    pub(crate) fn as_ptr(&self) -> *const u8 {
        self.lines.as_ptr().cast()
    }

    /// Start of the buffer, writable.
    pub(crate) fn as_mut_ptr(&mut self) -> *mut u8 {
        self.lines.as_mut_ptr().cast()
    }

    /// The buffer as bf16 bit patterns.
    pub(crate) fn as_u16(&self) -> &[u16] {
        // SAFETY: the Vec owns `bytes()` initialised bytes at 64-byte alignment, which satisfies u16's
        // alignment; every bit pattern is a valid u16; the borrow of `self` keeps the memory alive.
        unsafe { std::slice::from_raw_parts(self.as_ptr().cast(), self.bytes() / 2) }
    }

    /// The buffer as f32 values.
    pub(crate) fn as_f32(&self) -> &[f32] {
        // SAFETY: as in `as_u16`: 64-byte alignment satisfies f32's and every bit pattern is a
        // valid f32.
        unsafe { std::slice::from_raw_parts(self.as_ptr().cast(), self.bytes() / 4) }
    }

    /// The buffer as writable f32 values.
    pub(crate) fn as_f32_mut(&mut self) -> &mut [f32] {
        let len = self.bytes() / 4;
        // SAFETY: as in `as_f32`, and the exclusive borrow of `self` rules out aliasing.
        unsafe { std::slice::from_raw_parts_mut(self.as_mut_ptr().cast(), len) }
    }

    /// The buffer as writable bf16 bit patterns.
    pub(crate) fn as_u16_mut(&mut self) -> &mut [u16] {
        let len = self.bytes() / 2;
        // SAFETY: as in `as_u16`, and the exclusive borrow of `self` rules out aliasing.
        unsafe { std::slice::from_raw_parts_mut(self.as_mut_ptr().cast(), len) }
    }
}

thread_local! {
    /// One activation panel per thread, reused across calls. Taken out while in use, so a product that
    /// re-enters the kernels on the same thread (rayon work stealing) simply allocates its own.
    static PANEL: Cell<AlignedBuf> = Cell::new(AlignedBuf::default());
    /// One accumulator block per thread (the AMX kernel's C tiles), reused the same way.
    static ACCUM: Cell<AlignedBuf> = Cell::new(AlignedBuf::default());
}

thread_local! {
    /// Buffers of split weights dropped on this thread, for the next ones: attention packs two
    /// per head and layer (~50–100 KiB each), and allocating and zero-filling them afresh took
    /// 2–3% of a bf16 pass.
    static SPARES: RefCell<Vec<AlignedBuf>> = const { RefCell::new(Vec::new()) };
}

/// Most spare buffers a thread keeps (a causal head holds up to two per 64 keys at once).
const SPARES_KEPT: usize = 32;

/// A buffer of at least `bytes` bytes: one of this thread's spares when one is large enough,
/// else a new one. All zero when `zeroed`; otherwise the contents are unspecified and the caller
/// overwrites every byte it reads.
pub(crate) fn take_spare(bytes: usize, zeroed: bool) -> AlignedBuf {
    let spare = SPARES.with(|spares| {
        let mut spares = spares.borrow_mut();
        let at = spares.iter().position(|b| b.bytes() >= bytes)?;
        Some(spares.swap_remove(at))
    });
    match spare {
        Some(mut buf) => {
            if zeroed {
                buf.as_u16_mut().fill(0);
            }
            buf
        }
        None => AlignedBuf::zeroed(bytes),
    }
}

/// Keeps `buf` among this thread's spares (unless it already keeps [`SPARES_KEPT`]).
pub(crate) fn give_spare(buf: AlignedBuf) {
    SPARES.with(|spares| {
        let mut spares = spares.borrow_mut();
        if spares.len() < SPARES_KEPT {
            spares.push(buf);
        }
    });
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
    fn spares_come_back_large_enough_and_zeroed_when_asked() {
        let mut used = AlignedBuf::zeroed(4096);
        used.as_u16_mut().fill(0xABCD);
        give_spare(used);
        // Too large for the spare: a new buffer.
        assert!(take_spare(8192, false).bytes() >= 8192);
        let again = take_spare(1000, true);
        assert_eq!(again.bytes(), 4096, "the spare is reused");
        assert!(again.as_u16().iter().all(|&x| x == 0));
        give_spare(again);
        let stale = take_spare(64, false);
        assert!(stale.bytes() >= 64);
    }
}
