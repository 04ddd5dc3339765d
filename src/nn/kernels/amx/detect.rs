//! Runtime detection of AMX-BF16 (CPUID + XCR0) and the Linux permission
//! request for the AMX tile-data state component.

use std::sync::OnceLock;

static AVAILABLE: OnceLock<bool> = OnceLock::new();

/// `true` when this process may execute the AMX-BF16 kernel:
///
/// * the CPU reports AMX-TILE and AMX-BF16 (CPUID.(EAX=7,ECX=0):EDX bits 24 and 22)
///   plus AVX512F/BW/VL/BF16 (used by the converting packers),
/// * the OS enabled the XTILECFG/XTILEDATA state components in XCR0, and
/// * Linux granted `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`.
///
/// The check (including the permission request) runs once per process; later calls
/// are a load from a `OnceLock`. Always `false` on other architectures/OSes.
pub fn amx_available() -> bool {
    *AVAILABLE.get_or_init(detect)
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn detect() -> bool {
    use std::arch::x86_64::{__cpuid, __cpuid_count, __get_cpuid_max};

    if !(std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bw")
        && std::arch::is_x86_feature_detected!("avx512vl")
        && std::arch::is_x86_feature_detected!("avx512bf16")
        && std::arch::is_x86_feature_detected!("xsave"))
    {
        return false;
    }
    // `is_x86_feature_detected!("amx-tile")` is still unstable (x86_amx_intrinsics),
    // so read CPUID leaf 7 directly.
    let (max_leaf, _) = __get_cpuid_max(0);
    if max_leaf < 0xD {
        return false;
    }
    let l7 = __cpuid_count(7, 0);
    let amx_bf16 = (l7.edx >> 22) & 1 == 1;
    let amx_tile = (l7.edx >> 24) & 1 == 1;
    if !(amx_bf16 && amx_tile) {
        return false;
    }
    // OSXSAVE (CPUID.1:ECX bit 27) must be set before XGETBV may be executed.
    let l1 = __cpuid(1);
    if (l1.ecx >> 27) & 1 == 0 {
        return false;
    }
    // SAFETY: `xsave` was detected above and OSXSAVE is set, so XGETBV(0) is valid.
    let xcr0 = unsafe { xcr0() };
    const XTILE_BITS: u64 = (1 << 17) | (1 << 18); // XTILECFG | XTILEDATA
    if xcr0 & XTILE_BITS != XTILE_BITS {
        return false;
    }
    request_xtiledata_permission()
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
#[target_feature(enable = "xsave")]
unsafe fn xcr0() -> u64 {
    // SAFETY: caller guarantees XSAVE/OSXSAVE support.
    unsafe { std::arch::x86_64::_xgetbv(0) }
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
fn request_xtiledata_permission() -> bool {
    const ARCH_GET_XCOMP_PERM: libc::c_long = 0x1022;
    const ARCH_REQ_XCOMP_PERM: libc::c_long = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_long = 18;
    // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM, 18) takes two integer arguments and
    // touches no user memory; failure is reported through the return value.
    let r = unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) };
    if r != 0 {
        return false;
    }
    // Double check the permission bitmap (kernel >= 5.16).
    let mut bitmap: u64 = 0;
    // SAFETY: ARCH_GET_XCOMP_PERM writes one u64 to the pointer we pass, which points
    // to a live, properly aligned local.
    let r = unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_GET_XCOMP_PERM, &mut bitmap as *mut u64) };
    r == 0 && (bitmap >> XFEATURE_XTILEDATA) & 1 == 1
}

#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
fn detect() -> bool {
    false
}
