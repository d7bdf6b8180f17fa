//! The CPU feature probe: the one place that asks the CPU what it has.
//!
//! x86_64 reads CPUID and XCR0 directly (the same code with and without
//! `std`, so a `no_std` build on x86_64 detects at run time too); AMX also
//! needs the Linux kernel's permission for the tile state, asked once (std
//! on Linux only). aarch64 with `std` reads the OS's HWCAP through
//! `is_aarch64_feature_detected!`; bare metal (no `std`) uses the build's
//! target features (`-C target-feature=+dotprod`), as EL0/EL1 ID registers
//! are not uniformly readable there. Everything else has no features.
//!
//! [`super::table`] turns the features into the kernel set the process runs.

use core::sync::atomic::{AtomicU32, Ordering};

/// A set of CPU features (bit flags).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Features(u32);

impl Features {
    /// x86_64 AVX2 (with the OS saving the ymm state).
    pub const AVX2: Features = Features(1 << 0);
    /// x86_64 FMA3.
    pub const FMA: Features = Features(1 << 1);
    /// x86_64 F16C (half <-> single conversion).
    pub const F16C: Features = Features(1 << 2);
    /// x86_64 POPCNT.
    pub const POPCNT: Features = Features(1 << 3);
    /// x86_64 AVX-512 Foundation (with the OS saving the zmm / opmask state).
    pub const AVX512F: Features = Features(1 << 4);
    /// x86_64 AVX-512 byte/word instructions.
    pub const AVX512BW: Features = Features(1 << 5);
    /// x86_64 AVX-512 VNNI (`vpdpbusd`).
    pub const AVX512VNNI: Features = Features(1 << 6);
    /// x86_64 AMX-TILE + AMX-INT8, usable by this process.
    pub const AMX_INT8: Features = Features(1 << 7);
    /// aarch64 Advanced SIMD.
    pub const NEON: Features = Features(1 << 8);
    /// aarch64 dot product (`sdot` / `udot`).
    pub const DOTPROD: Features = Features(1 << 9);

    /// No features (the portable kernels only).
    pub const NONE: Features = Features(0);

    /// Every feature with its name (as `lscpu` / `/proc/cpuinfo` spell it).
    pub const NAMED: [(Features, &'static str); 10] = [
        (Features::AVX2, "avx2"),
        (Features::FMA, "fma"),
        (Features::F16C, "f16c"),
        (Features::POPCNT, "popcnt"),
        (Features::AVX512F, "avx512f"),
        (Features::AVX512BW, "avx512bw"),
        (Features::AVX512VNNI, "avx512vnni"),
        (Features::AMX_INT8, "amx-int8"),
        (Features::NEON, "neon"),
        (Features::DOTPROD, "dotprod"),
    ];

    /// Whether every feature of `f` is in `self`.
    pub const fn has(self, f: Features) -> bool {
        self.0 & f.0 == f.0
    }

    /// The union of both sets.
    pub const fn with(self, f: Features) -> Features {
        Features(self.0 | f.0)
    }

    /// The raw bits (bit `i` is the `i`-th entry of [`Features::NAMED`]).
    pub const fn bits(self) -> u32 {
        self.0
    }
}

/// Bit set in [`PROBED`] once the probe has run.
const PROBED_BIT: u32 = 1 << 31;
static PROBED: AtomicU32 = AtomicU32::new(0);

/// The features of this CPU (probed on the first call, then cached; racing
/// first calls probe twice and store the same value).
pub fn features() -> Features {
    let v = PROBED.load(Ordering::Relaxed);
    if v & PROBED_BIT != 0 {
        return Features(v & !PROBED_BIT);
    }
    let f = probe();
    PROBED.store(f.0 | PROBED_BIT, Ordering::Relaxed);
    f
}

#[cfg(target_arch = "x86_64")]
fn probe() -> Features {
    use core::arch::x86_64::{__cpuid_count, CpuidResult};
    let cpuid = |leaf: u32| -> CpuidResult {
        // SAFETY: CPUID exists on every x86_64 CPU; leaves above the maximum
        // are never asked for (checked below through leaf 0).
        #[allow(unused_unsafe)]
        unsafe {
            __cpuid_count(leaf, 0)
        }
    };
    let max_leaf = cpuid(0).eax;
    let l1 = cpuid(1);
    let l7 = if max_leaf >= 7 { cpuid(7) } else { CpuidResult { eax: 0, ebx: 0, ecx: 0, edx: 0 } };
    let bit = |reg: u32, b: u32| reg & (1 << b) != 0;
    // The OS must save the vector state it enables (XCR0), else the
    // instructions fault or lose state on a context switch.
    let xcr0 = if bit(l1.ecx, 27) { xgetbv0() } else { 0 };
    let os_avx = bit(l1.ecx, 28) && xcr0 & 0b110 == 0b110;
    let os_avx512 = os_avx && xcr0 & 0xe0 == 0xe0;
    let mut f = Features::NONE;
    if bit(l1.ecx, 23) {
        f = f.with(Features::POPCNT);
    }
    if os_avx {
        if bit(l1.ecx, 12) {
            f = f.with(Features::FMA);
        }
        if bit(l1.ecx, 29) {
            f = f.with(Features::F16C);
        }
        if bit(l7.ebx, 5) {
            f = f.with(Features::AVX2);
        }
    }
    if os_avx512 && bit(l7.ebx, 16) {
        f = f.with(Features::AVX512F);
        if bit(l7.ebx, 30) {
            f = f.with(Features::AVX512BW);
        }
        if bit(l7.ecx, 11) {
            f = f.with(Features::AVX512VNNI);
        }
        if bit(l7.edx, 24) && bit(l7.edx, 25) && request_permission() {
            f = f.with(Features::AMX_INT8);
        }
    }
    f
}

/// XCR0, the OS-enabled state components (call only when CPUID reports
/// OSXSAVE).
#[cfg(target_arch = "x86_64")]
fn xgetbv0() -> u64 {
    let (lo, hi): (u32, u32);
    // SAFETY: XGETBV with ECX = 0 reads XCR0; it is valid whenever CPUID
    // reports OSXSAVE (the caller checks), touches no memory and no flags.
    unsafe {
        core::arch::asm!("xgetbv", in("ecx") 0u32, out("eax") lo, out("edx") hi, options(nomem, nostack, preserves_flags));
    }
    (u64::from(hi) << 32) | u64::from(lo)
}

/// Asks Linux for this process's AMX tile state (called once by the CPU
/// probe, `cpu.rs`, when CPUID reports AMX-TILE and AMX-INT8). Off Linux, or
/// without std, there is no way to ask: never.
#[cfg(all(target_arch = "x86_64", not(all(feature = "std", target_os = "linux"))))]
fn request_permission() -> bool {
    false
}

/// `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`: Linux >= 5.16
/// enables the AMX tile data state for the whole process; true on success.
#[cfg(all(target_arch = "x86_64", feature = "std", target_os = "linux"))]
fn request_permission() -> bool {
    const SYS_ARCH_PRCTL: usize = 158;
    const ARCH_REQ_XCOMP_PERM: usize = 0x1023;
    const XFEATURE_XTILEDATA: usize = 18;
    let ret: isize;
    // SAFETY: a plain Linux x86_64 system call (number in rax, arguments in
    // rdi, rsi; rcx and r11 clobbered by `syscall`); it only changes the
    // process's permitted xsave features and returns 0 or -errno.
    unsafe {
        core::arch::asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL as isize => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    ret == 0
}

#[cfg(all(target_arch = "aarch64", feature = "std"))]
fn probe() -> Features {
    let mut f = Features::NONE;
    if std::arch::is_aarch64_feature_detected!("neon") {
        f = f.with(Features::NEON);
        if std::arch::is_aarch64_feature_detected!("dotprod") {
            f = f.with(Features::DOTPROD);
        }
    }
    f
}

#[cfg(all(target_arch = "aarch64", not(feature = "std")))]
fn probe() -> Features {
    let mut f = Features::NONE;
    if cfg!(target_feature = "neon") {
        f = f.with(Features::NEON);
        if cfg!(target_feature = "dotprod") {
            f = f.with(Features::DOTPROD);
        }
    }
    f
}

#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
fn probe() -> Features {
    Features::NONE
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CPUID probe agrees with the standard library's detection.
    #[cfg(target_arch = "x86_64")]
    #[test]
    fn cpuid_probe_matches_std_detection() {
        let f = features();
        assert_eq!(f.has(Features::AVX2), std::is_x86_feature_detected!("avx2"));
        assert_eq!(f.has(Features::FMA), std::is_x86_feature_detected!("fma"));
        assert_eq!(f.has(Features::F16C), std::is_x86_feature_detected!("f16c"));
        assert_eq!(f.has(Features::POPCNT), std::is_x86_feature_detected!("popcnt"));
        assert_eq!(f.has(Features::AVX512F), std::is_x86_feature_detected!("avx512f"));
        assert_eq!(f.has(Features::AVX512BW), std::is_x86_feature_detected!("avx512bw"));
        assert_eq!(f.has(Features::AVX512VNNI), std::is_x86_feature_detected!("avx512vnni"));
        assert!(!f.has(Features::NEON) && !f.has(Features::DOTPROD));
    }

    #[cfg(target_arch = "aarch64")]
    #[test]
    fn hwcap_probe_matches_std_detection() {
        let f = features();
        assert_eq!(f.has(Features::NEON), std::arch::is_aarch64_feature_detected!("neon"));
        assert!(!f.has(Features::AVX2));
    }

    #[test]
    fn names_cover_every_bit_once() {
        let mut all = 0;
        for (i, (f, _)) in Features::NAMED.iter().enumerate() {
            assert_eq!(f.bits(), 1 << i);
            all |= f.bits();
        }
        assert_eq!(all, (1 << Features::NAMED.len()) - 1);
    }
}
