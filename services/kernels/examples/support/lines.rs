//! The operand buffers of the kernel probes (`amx_probe`, `avx512_probe`).

/// A buffer of `bytes` (at least a page) starting on a cache line, every page written: pages
/// that are allocated zeroed and never written all map to the kernel's one zero page, which
/// turns a stream from L2 into L1 hits (a first version of `amx_probe` measured nearly no cost
/// for L2 operands that way). Every 16-bit lane holds a bf16 value in [0.5, 1): finite
/// operands, no subnormals.
pub struct Lines(Vec<u8>, usize);

impl Lines {
    pub fn new(bytes: usize) -> Self {
        let v: Vec<u8> = (0..bytes.max(4096) + 64)
            .map(|i| {
                if i % 2 == 0 {
                    (i * 37 % 251) as u8
                } else {
                    0x3f
                }
            })
            .collect();
        let skew = v.as_ptr().align_offset(64);
        Lines(v, skew)
    }

    pub fn at(&self, offset: usize) -> *const u8 {
        self.0[self.1 + offset..].as_ptr()
    }

    pub fn at_mut(&mut self, offset: usize) -> *mut u8 {
        self.0[self.1 + offset..].as_mut_ptr()
    }
}
