//! Allocator tuning for the forward passes: freed activation buffers stay with the process.
//!
//! A forward pass allocates and frees buffers of tens of MB per layer (the fused `qkv` and MLP
//! outputs of a 1.7B replan are 10–25 MB each). glibc's malloc serves such sizes with `mmap` and
//! gives them back with `munmap` on free, or trims them off the heap top, so every layer took
//! fresh pages from the kernel: page faults and kernel page zeroing were about a fifth of a bf16
//! replan's CPU time in the profile. [`keep_freed_buffers`] raises glibc's mmap and trim
//! thresholds once per process, so freed buffers are reused by the next layer instead. Nothing
//! is computed differently; the resident set stays at the largest working set instead of
//! shrinking between layers (a few hundred MB at batch 1).
//!
//! Called by every model load ([`WeightFile::weights_with`](crate::weights::WeightFile::weights_with)).
//! The other side of the trade: memory a dropped model freed stays with the process until
//! [`release_free_memory`] hands it back (a process that loads one model for its lifetime, like a
//! worker, never needs to). On other C libraries both do nothing.

use std::sync::Once;

/// Buffers below this size come from the heap and are recycled there.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const MMAP_THRESHOLD: libc::c_int = 512 << 20;
/// Free memory at the top of the heap is returned to the kernel only beyond this.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
const TRIM_THRESHOLD: libc::c_int = 1 << 30;

/// Raises glibc's mmap and trim thresholds (once per process; later calls do nothing).
pub fn keep_freed_buffers() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        // SAFETY: mallopt only changes allocator parameters; it is called before the buffers
        // it affects are allocated and does not touch existing allocations.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
            libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
        }
    });
}

/// Returns the heap's free memory to the kernel (`malloc_trim(0)`), e.g. after dropping a model
/// before loading another in the same process, so the resident set reflects what is live.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only releases free pages of the allocator's own heaps.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// A reusable activation buffer whose contents start on a cache line.
///
/// The forward passes keep one per intermediate and reuse it from layer to layer. The AMX
/// kernel stores its finished C tiles straight into an output that starts on a 64-byte line
/// (and loads them from it when accumulating), because its tiles are then whole lines, which
/// saves copying every result through a separate accumulator; a `Vec`'s own alignment is only
/// that of `f32`, so the buffer keeps a few spare values and starts its slice at the first
/// line boundary.
#[derive(Debug, Default)]
pub struct ScratchBuf(Vec<f32>);

impl ScratchBuf {
    /// Values kept spare so that some start within them is 64-byte aligned.
    const SPARE: usize = 64 / std::mem::size_of::<f32>() - 1;

    /// The first `len` values, grown (zero-filled) when shorter. Callers overwrite them all.
    pub fn sized(&mut self, len: usize) -> &mut [f32] {
        if self.0.len() < len + Self::SPARE {
            self.0.resize(len + Self::SPARE, 0.0);
        }
        let at = self.start();
        &mut self.0[at..at + len]
    }

    /// The first `len` values as last written through [`ScratchBuf::sized`].
    pub fn get(&self, len: usize) -> &[f32] {
        let at = self.start();
        &self.0[at..at + len]
    }

    fn start(&self) -> usize {
        self.0.as_ptr().align_offset(64).min(Self::SPARE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scratch_slices_start_on_a_cache_line_and_keep_their_values() {
        let mut buf = ScratchBuf::default();
        for len in [1, 15, 16, 1000, 3] {
            let s = buf.sized(len);
            assert_eq!(s.len(), len);
            assert_eq!(s.as_ptr() as usize % 64, 0, "len {len}");
            for (i, v) in s.iter_mut().enumerate() {
                *v = i as f32;
            }
            assert_eq!(buf.get(len)[len - 1], (len - 1) as f32);
        }
    }
}
