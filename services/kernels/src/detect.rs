//! Run-time detection of the matrix units, done once per process.
//!
//! Owns the answer to "which kernels may run here, and if one may not, why". In: the CPU (CPUID, XCR0)
//! and the Linux kernel's permission for AMX tile state. Out: a cached [`Detection`] that
//! [`crate::best_kernel`], [`crate::available_kernels`], [`crate::detection_report`] and every
//! target-feature entry point consult, so no `#[target_feature]` function runs on a CPU that lacks it.
//!
//! - **AVX-512 BF16** needs `avx512f` and `avx512bf16` as reported by `is_x86_feature_detected!`, which
//!   also checks that the OS saves the ZMM and mask state.
//! - **AMX** needs CPUID.(7,0):EDX bits 24 (AMX-TILE) and 22 (AMX-BF16), the OS enabling XTILECFG and
//!   XTILEDATA in XCR0 (bits 17 and 18), and on Linux ≥ 5.16 an explicit, process-wide permission:
//!   `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`. Without it the first tile instruction raises
//!   SIGILL. Containers with a seccomp filter may refuse the call; AMX is then reported unavailable with
//!   the errno, and the next kernel is used. The AMX path also converts activations with AVX-512 BF16
//!   instructions, so it requires that kernel's features too (every AMX CPU has them).
//!   `is_x86_feature_detected!("amx-tile")` is still unstable, hence the direct CPUID read.

use std::sync::OnceLock;

/// What detection found for each accelerated kernel: `Ok(())` or the reason it cannot run.
#[derive(Debug, Clone)]
pub(crate) struct Detection {
    /// AMX tiles with BF16 dot products, permission included.
    pub(crate) amx: Result<(), String>,
    /// AVX-512 with the BF16 dot-product extension.
    pub(crate) avx512_bf16: Result<(), String>,
}

/// The process-wide detection result; the AMX permission request happens on the first call.
pub(crate) fn detection() -> &'static Detection {
    static DETECTION: OnceLock<Detection> = OnceLock::new();
    DETECTION.get_or_init(detect)
}

#[cfg(target_arch = "x86_64")]
fn detect() -> Detection {
    let avx512_bf16 = detect_avx512_bf16();
    let amx = match &avx512_bf16 {
        Ok(()) => detect_amx(),
        Err(why) => Err(format!(
            "the AMX path also needs AVX-512 BF16, which is missing ({why})"
        )),
    };
    Detection { amx, avx512_bf16 }
}

#[cfg(not(target_arch = "x86_64"))]
fn detect() -> Detection {
    let why = format!(
        "target architecture is {}, not x86_64",
        std::env::consts::ARCH
    );
    Detection {
        amx: Err(why.clone()),
        avx512_bf16: Err(why),
    }
}

#[cfg(target_arch = "x86_64")]
fn detect_avx512_bf16() -> Result<(), String> {
    let mut missing = Vec::new();
    if !is_x86_feature_detected!("avx512f") {
        missing.push("avx512f");
    }
    if !is_x86_feature_detected!("avx512bf16") {
        missing.push("avx512bf16");
    }
    if missing.is_empty() {
        Ok(())
    } else {
        Err(format!("CPU or OS lacks {}", missing.join(", ")))
    }
}

#[cfg(target_arch = "x86_64")]
fn detect_amx() -> Result<(), String> {
    use std::arch::x86_64::__cpuid_count;

    // `__cpuid_count` became a safe function in newer toolchains; the block keeps older ones compiling.
    #[allow(unused_unsafe)]
    // SAFETY: CPUID exists on every x86_64 CPU; reading any leaf has no side effects.
    let cpuid = |leaf, sub| unsafe { __cpuid_count(leaf, sub) };
    let max_leaf = cpuid(0, 0).eax;
    if max_leaf < 7 {
        return Err(format!(
            "CPUID maximum leaf is {max_leaf}, AMX flags live in leaf 7"
        ));
    }
    let edx = cpuid(7, 0).edx;
    let mut missing = Vec::new();
    if edx & (1 << 24) == 0 {
        missing.push("amx_tile");
    }
    if edx & (1 << 22) == 0 {
        missing.push("amx_bf16");
    }
    if !missing.is_empty() {
        return Err(format!("CPU lacks {}", missing.join(", ")));
    }
    let osxsave = cpuid(1, 0).ecx & (1 << 27) != 0;
    if !osxsave || !is_x86_feature_detected!("xsave") {
        return Err("OS has not enabled XSAVE (CPUID.1:ECX.OSXSAVE is clear)".to_string());
    }
    // SAFETY: `xsave` and OSXSAVE were both confirmed just above, which is what XGETBV requires.
    let xcr0 = unsafe { read_xcr0() };
    const XTILE_BITS: u64 = (1 << 17) | (1 << 18);
    if xcr0 & XTILE_BITS != XTILE_BITS {
        return Err(format!(
            "OS has not enabled tile state in XCR0 (XCR0 = {xcr0:#x}, needs bits 17 and 18)"
        ));
    }
    request_tile_permission()
}

/// Reads XCR0, the register listing the state components the OS saves on context switches.
///
/// # Safety
/// The CPU must support XSAVE and the OS must have set CR4.OSXSAVE.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "xsave")]
unsafe fn read_xcr0() -> u64 {
    std::arch::x86_64::_xgetbv(0)
}

/// Asks Linux for permission to use the AMX tile data state (process-wide, inherited by every thread).
#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_tile_permission() -> Result<(), String> {
    const ARCH_GET_XCOMP_PERM: libc::c_long = 0x1022;
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;

    // SAFETY: arch_prctl with ARCH_REQ_XCOMP_PERM takes a plain integer argument and touches no user
    // memory; on kernels without the call it fails with EINVAL, which is handled below.
    let ret = unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_REQ_XCOMP_PERM,
            XFEATURE_XTILEDATA,
        )
    };
    if ret != 0 {
        let err = std::io::Error::last_os_error();
        return Err(format!(
            "Linux refused arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA): {err} \
             (kernel older than 5.16, or a seccomp filter in a container)"
        ));
    }
    let mut granted: u64 = 0;
    // SAFETY: ARCH_GET_XCOMP_PERM writes one u64 bitmask through the pointer, which points to a live,
    // writable, properly aligned u64 on this stack frame.
    let ret = unsafe {
        libc::syscall(
            libc::SYS_arch_prctl,
            ARCH_GET_XCOMP_PERM,
            &mut granted as *mut u64,
        )
    };
    if ret != 0 {
        let err = std::io::Error::last_os_error();
        return Err(format!(
            "arch_prctl(ARCH_GET_XCOMP_PERM) failed after the request succeeded: {err}"
        ));
    }
    if granted & (1 << XFEATURE_XTILEDATA) == 0 {
        return Err(format!("Linux accepted the AMX permission request but the granted mask {granted:#x} lacks XTILEDATA"));
    }
    Ok(())
}

#[cfg(all(target_arch = "x86_64", not(target_os = "linux")))]
fn request_tile_permission() -> Result<(), String> {
    Err(format!(
        "AMX tile permission is only requested on Linux; this is {}",
        std::env::consts::OS
    ))
}

/// Whether the portable kernel may use its AVX2 build (faster loops, identical results).
#[cfg(target_arch = "x86_64")]
pub(crate) fn portable_has_avx2() -> bool {
    static AVX2: OnceLock<bool> = OnceLock::new();
    *AVX2.get_or_init(|| is_x86_feature_detected!("avx2"))
}
