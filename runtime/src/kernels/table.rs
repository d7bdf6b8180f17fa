//! The kernel table: which kernel each op runs, chosen once per process.
//!
//! The pattern is tract's `linalg`: [`Kernels`] is a table of function
//! pointers (grouped by op family); the portable table is filled first, and
//! each instruction-set table starts from the one below it and overwrites
//! the entries its architecture module implements (x86_64: generic ->
//! AVX2 -> AVX-512 -> AVX-512 VNNI -> AMX; aarch64: generic -> NEON ->
//! NEON dotprod). The tables are `static`s built at compile time, so the
//! choice needs neither `std` nor an allocator: [`kernels`] returns the
//! table of the CPU's best [`KernelSet`] ([`super::cpu`] probes once),
//! within the [`limit_isa`] cap.
//!
//! Adding a kernel: write it in the architecture file of its op family,
//! add (or reuse) the entry in that family's table struct, and set the
//! entry in the family's `fill_*` for the set that first has it.

use super::activation::{self, ActivationKernels};
use super::attn_i8::{self, AttnI8Kernels};
use super::cpu::{self, Features};
use super::gemm::{self, GemmKernels};
use super::int8::{self, Int8Kernels};
use super::norm::{self, NormKernels};
use super::prep::{self, PrepKernels};
use super::softmax::{self, SoftmaxKernels};
use core::sync::atomic::{AtomicU8, Ordering};

/// Instruction-set class of the float kernels (what [`limit_isa`] caps).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// Portable Rust, no intrinsics (the reference).
    Generic,
    /// x86_64 AVX2 + FMA (+ F16C, which every AVX2 CPU has, for f16 weights).
    Avx2,
    /// x86_64 AVX-512F.
    Avx512,
    /// aarch64 Advanced SIMD.
    Neon,
}

impl Isa {
    /// Every instruction set, portable first.
    pub const ALL: [Isa; 4] = [Isa::Generic, Isa::Avx2, Isa::Avx512, Isa::Neon];

    /// Rank within its architecture: 0 portable, higher is wider (x86_64:
    /// AVX2 1, AVX-512 2; aarch64: NEON 1).
    const fn rank(self) -> u8 {
        match self {
            Isa::Generic => 0,
            Isa::Avx2 | Isa::Neon => 1,
            Isa::Avx512 => 2,
        }
    }

    /// Whether this build holds kernels for it (the portable ones always;
    /// AVX2 / AVX-512 on x86_64, NEON on aarch64).
    pub const fn built(self) -> bool {
        match self {
            Isa::Generic => true,
            Isa::Avx2 | Isa::Avx512 => cfg!(target_arch = "x86_64"),
            Isa::Neon => cfg!(target_arch = "aarch64"),
        }
    }

    /// Parses a name as written by `Debug` in lower case (`generic`,
    /// `avx2`, `avx512`, `neon`); `None` for anything else.
    pub fn from_name(name: &str) -> Option<Isa> {
        Isa::ALL.into_iter().find(|i| i.name().eq_ignore_ascii_case(name))
    }

    /// The lower-case name ([`Isa::from_name`] reads it back).
    pub const fn name(self) -> &'static str {
        match self {
            Isa::Generic => "generic",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
            Isa::Neon => "neon",
        }
    }
}

/// Instruction set an int8 kernel runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IsaI8 {
    /// Portable Rust (the reference).
    Generic,
    /// x86_64 AVX2 (`vpmaddubsw` with the sign trick).
    Avx2,
    /// x86_64 AVX-512F + BW + VNNI (`vpdpbusd`).
    Avx512Vnni,
    /// aarch64 Advanced SIMD (`smull` / `smlal` / `sadalp`).
    Neon,
    /// aarch64 Advanced SIMD with the dot-product extension (`sdot`).
    NeonDot,
    /// x86_64 AMX-INT8 (`tdpbssd` tiles, 32 x 32 blocks) for reductions that
    /// are a multiple of 64 and at least 128, the VNNI tile for the others (std on Linux:
    /// the process asks the kernel for the AMX state once).
    Amx,
}

impl IsaI8 {
    /// Every instruction set, in order of preference from the last.
    pub const ALL: [IsaI8; 6] =
        [IsaI8::Generic, IsaI8::Avx2, IsaI8::Avx512Vnni, IsaI8::Neon, IsaI8::NeonDot, IsaI8::Amx];

    /// Whether this build holds kernels for it.
    pub const fn built(self) -> bool {
        match self {
            IsaI8::Generic => true,
            IsaI8::Avx2 | IsaI8::Avx512Vnni | IsaI8::Amx => cfg!(target_arch = "x86_64"),
            IsaI8::Neon | IsaI8::NeonDot => cfg!(target_arch = "aarch64"),
        }
    }
}

/// One complete choice of kernels: a row of the table.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KernelSet {
    /// Portable Rust everywhere.
    Generic,
    /// x86_64 AVX2 + FMA + F16C + POPCNT.
    Avx2,
    /// x86_64 AVX-512F float kernels (int8 on AVX2).
    Avx512,
    /// x86_64 AVX-512F + BW + VNNI.
    Avx512Vnni,
    /// x86_64 AVX-512 VNNI plus AMX-INT8 tiles.
    Amx,
    /// aarch64 Advanced SIMD.
    Neon,
    /// aarch64 Advanced SIMD with the dot-product extension.
    NeonDot,
}

impl KernelSet {
    /// Every set, each after the sets it builds on.
    pub const ALL: [KernelSet; 7] = [
        KernelSet::Generic,
        KernelSet::Avx2,
        KernelSet::Avx512,
        KernelSet::Avx512Vnni,
        KernelSet::Amx,
        KernelSet::Neon,
        KernelSet::NeonDot,
    ];

    /// The lower-case name (`semradiff --version` prints it).
    pub const fn name(self) -> &'static str {
        match self {
            KernelSet::Generic => "generic",
            KernelSet::Avx2 => "avx2",
            KernelSet::Avx512 => "avx512",
            KernelSet::Avx512Vnni => "avx512-vnni",
            KernelSet::Amx => "amx",
            KernelSet::Neon => "neon",
            KernelSet::NeonDot => "neon-dotprod",
        }
    }

    /// The CPU features this set's kernels use.
    pub const fn requires(self) -> Features {
        const AVX2: Features = Features::AVX2.with(Features::FMA).with(Features::F16C).with(Features::POPCNT);
        const AVX512: Features = AVX2.with(Features::AVX512F);
        const VNNI: Features = AVX512.with(Features::AVX512BW).with(Features::AVX512VNNI);
        match self {
            KernelSet::Generic => Features::NONE,
            KernelSet::Avx2 => AVX2,
            KernelSet::Avx512 => AVX512,
            KernelSet::Avx512Vnni => VNNI,
            KernelSet::Amx => VNNI.with(Features::AMX_INT8),
            KernelSet::Neon => Features::NEON,
            KernelSet::NeonDot => Features::NEON.with(Features::DOTPROD),
        }
    }

    /// Whether this build holds the set's kernels.
    pub const fn built(self) -> bool {
        match self {
            KernelSet::Generic => true,
            KernelSet::Avx2 | KernelSet::Avx512 | KernelSet::Avx512Vnni | KernelSet::Amx => {
                cfg!(target_arch = "x86_64")
            }
            KernelSet::Neon | KernelSet::NeonDot => cfg!(target_arch = "aarch64"),
        }
    }

    /// Whether this CPU runs the set (built and every required feature
    /// present; the [`limit_isa`] cap is not consulted).
    pub fn runs_here(self) -> bool {
        self.built() && cpu::features().has(self.requires())
    }

    /// The float kernels' class.
    pub const fn isa(self) -> Isa {
        match self {
            KernelSet::Generic => Isa::Generic,
            KernelSet::Avx2 => Isa::Avx2,
            KernelSet::Avx512 | KernelSet::Avx512Vnni | KernelSet::Amx => Isa::Avx512,
            KernelSet::Neon | KernelSet::NeonDot => Isa::Neon,
        }
    }

    /// The int8 kernels' instruction set.
    pub const fn isa_i8(self) -> IsaI8 {
        match self {
            KernelSet::Generic => IsaI8::Generic,
            KernelSet::Avx2 | KernelSet::Avx512 => IsaI8::Avx2,
            KernelSet::Avx512Vnni => IsaI8::Avx512Vnni,
            KernelSet::Amx => IsaI8::Amx,
            KernelSet::Neon => IsaI8::Neon,
            KernelSet::NeonDot => IsaI8::NeonDot,
        }
    }

    /// This set's table where this CPU runs the set ([`KernelSet::runs_here`]),
    /// else the portable table: a table handed out is always safe to call,
    /// so a caller that picks a set (tests, benches) cannot reach kernels
    /// the CPU lacks.
    pub fn table(self) -> &'static Kernels {
        if self.runs_here() {
            self.built_table()
        } else {
            &GENERIC
        }
    }

    /// This set's table, runnable here or not (the portable table for a set
    /// this build lacks); only handed out by [`KernelSet::table`] and
    /// [`kernels`] where the CPU runs it. Crate tests read its choices
    /// (e.g. which tile family an entry picks) without calling a kernel.
    pub(crate) fn built_table(self) -> &'static Kernels {
        match self {
            #[cfg(target_arch = "x86_64")]
            KernelSet::Avx2 => &AVX2,
            #[cfg(target_arch = "x86_64")]
            KernelSet::Avx512 => &AVX512,
            #[cfg(target_arch = "x86_64")]
            KernelSet::Avx512Vnni => &AVX512_VNNI,
            #[cfg(target_arch = "x86_64")]
            KernelSet::Amx => &AMX,
            #[cfg(target_arch = "aarch64")]
            KernelSet::Neon => &NEON,
            #[cfg(target_arch = "aarch64")]
            KernelSet::NeonDot => &NEON_DOT,
            _ => &GENERIC,
        }
    }
}

/// The kernel table: one entry per op, grouped by op family. Every entry
/// is a safe function; an entry that wraps an instruction-set kernel is only
/// installed in the tables of sets that require that instruction set, and
/// a table is only handed out ([`kernels`], [`runnable_tables`]) where the
/// CPU runs its set.
#[derive(Clone, Copy, Debug)]
pub struct Kernels {
    /// The set this table implements.
    pub set: KernelSet,
    /// The radar pre-processing passes (alignment, voxelisation, selection).
    pub prep: PrepKernels,
    /// The f32 / f16 GEMM tiles.
    pub gemm: GemmKernels,
    /// The softmax exponentials.
    pub softmax: SoftmaxKernels,
    /// GELU.
    pub activation: ActivationKernels,
    /// LayerNorm / BatchNorm row passes.
    pub norm: NormKernels,
    /// The int8 GEMM tiles and the row quantizer.
    pub int8: Int8Kernels,
    /// The int8 attention core.
    pub attn_i8: AttnI8Kernels,
}

/// The portable table: every entry the reference kernel.
const PORTABLE: Kernels = Kernels {
    set: KernelSet::Generic,
    prep: prep::PORTABLE,
    gemm: gemm::PORTABLE,
    softmax: softmax::PORTABLE,
    activation: activation::PORTABLE,
    norm: norm::PORTABLE,
    int8: int8::PORTABLE,
    attn_i8: attn_i8::PORTABLE,
};

static GENERIC: Kernels = PORTABLE;

#[cfg(target_arch = "x86_64")]
static AVX2: Kernels = {
    let mut k = PORTABLE;
    k.set = KernelSet::Avx2;
    prep::fill_avx2(&mut k.prep);
    gemm::fill_avx2(&mut k.gemm);
    softmax::fill_avx2(&mut k.softmax);
    activation::fill_avx2(&mut k.activation);
    int8::fill_avx2(&mut k.int8);
    attn_i8::fill_avx2(&mut k.attn_i8);
    k
};

#[cfg(target_arch = "x86_64")]
static AVX512: Kernels = {
    let mut k = AVX2;
    k.set = KernelSet::Avx512;
    prep::fill_avx512(&mut k.prep);
    gemm::fill_avx512(&mut k.gemm);
    softmax::fill_avx512(&mut k.softmax);
    activation::fill_avx512(&mut k.activation);
    norm::fill_avx512(&mut k.norm);
    k
};

#[cfg(target_arch = "x86_64")]
static AVX512_VNNI: Kernels = {
    let mut k = AVX512;
    k.set = KernelSet::Avx512Vnni;
    int8::fill_avx512_vnni(&mut k.int8);
    attn_i8::fill_avx512_vnni(&mut k.attn_i8);
    k
};

#[cfg(target_arch = "x86_64")]
static AMX: Kernels = {
    let mut k = AVX512_VNNI;
    k.set = KernelSet::Amx;
    int8::fill_amx(&mut k.int8);
    attn_i8::fill_amx(&mut k.attn_i8);
    k
};

#[cfg(target_arch = "aarch64")]
static NEON: Kernels = {
    let mut k = PORTABLE;
    k.set = KernelSet::Neon;
    prep::fill_neon(&mut k.prep);
    gemm::fill_neon(&mut k.gemm);
    softmax::fill_neon(&mut k.softmax);
    int8::fill_neon(&mut k.int8);
    k
};

#[cfg(target_arch = "aarch64")]
static NEON_DOT: Kernels = {
    let mut k = NEON;
    k.set = KernelSet::NeonDot;
    int8::fill_neon_dot(&mut k.int8);
    attn_i8::fill_neon_dot(&mut k.attn_i8);
    k
};

/// [`CAP`] when no limit is set.
const CAP_NONE: u8 = u8::MAX;
static CAP: AtomicU8 = AtomicU8::new(CAP_NONE);

/// The CPU's best set: the last of [`KernelSet::ALL`] it runs.
pub fn best_set() -> KernelSet {
    let mut best = KernelSet::Generic;
    for s in KernelSet::ALL {
        if s.runs_here() {
            best = s;
        }
    }
    best
}

/// The set the process uses now: the CPU's best within the [`limit_isa`] cap.
pub fn kernel_set() -> KernelSet {
    let best = best_set();
    match CAP.load(Ordering::Relaxed) {
        CAP_NONE => best,
        cap if best.isa().rank() <= cap => best,
        // Only x86_64 has two ranks above the portable code.
        1 if best.isa() == Isa::Avx512 => KernelSet::Avx2,
        _ => KernelSet::Generic,
    }
}

/// The table every op dispatches through (see the module docs).
#[inline]
pub fn kernels() -> &'static Kernels {
    // `kernel_set` only names sets this CPU runs.
    kernel_set().built_table()
}

/// Forces (or stops forcing) the generic kernels for the whole process:
/// `limit_isa(Some(Isa::Generic))` / `limit_isa(None)`.
pub fn force_generic(on: bool) {
    limit_isa(if on { Some(Isa::Generic) } else { None });
}

/// Limits the kernels of the whole process to `cap` and narrower: with
/// `Some(Isa::Avx2)` an AVX-512 machine runs the AVX2 kernels (f32, int8 and
/// pre-processing), with `Some(Isa::Generic)` every machine runs the
/// portable ones. The int8 kernels of an `Avx512` cap are the machine's best
/// of that class (AVX-512 VNNI, or AMX where the CPU has it: AMX is not a
/// level above). A cap of another architecture (NEON on x86_64, AVX2 on
/// aarch64) or one the CPU lacks leaves the best kernels the CPU has up to
/// that rank, so [`isa`] always names kernels that can run. `None` lifts
/// the limit.
pub fn limit_isa(cap: Option<Isa>) {
    CAP.store(cap.map_or(CAP_NONE, Isa::rank), Ordering::Relaxed);
}

/// The float kernels' instruction set now.
pub fn isa() -> Isa {
    kernel_set().isa()
}

/// The int8 kernels' instruction set now (follows the [`limit_isa`] cap:
/// generic f32 means generic int8, AVX2 f32 means AVX2 int8).
pub fn isa_i8() -> IsaI8 {
    kernel_set().isa_i8()
}

/// Whether this machine runs `want` now (within the [`limit_isa`] cap).
pub fn available(want: Isa) -> bool {
    let have = isa();
    match want {
        Isa::Generic => true,
        Isa::Avx2 => matches!(have, Isa::Avx2 | Isa::Avx512),
        Isa::Avx512 | Isa::Neon => have == want,
    }
}

/// Whether this machine runs `want` now (the generic path always runs).
pub fn available_i8(want: IsaI8) -> bool {
    let have = isa_i8();
    match want {
        IsaI8::Generic => true,
        IsaI8::Avx2 => matches!(have, IsaI8::Avx2 | IsaI8::Avx512Vnni | IsaI8::Amx),
        IsaI8::Avx512Vnni => matches!(have, IsaI8::Avx512Vnni | IsaI8::Amx),
        IsaI8::Amx => have == IsaI8::Amx,
        IsaI8::Neon => matches!(have, IsaI8::Neon | IsaI8::NeonDot),
        IsaI8::NeonDot => have == IsaI8::NeonDot,
    }
}

/// Test support: the tables of every set this build holds and this CPU
/// runs (the cap not consulted), portable first. Each built set the CPU
/// cannot run is reported on stderr as not run (see [`report_not_run`]).
#[cfg(feature = "std")]
#[doc(hidden)]
pub fn runnable_tables(test: &str) -> std::vec::Vec<&'static Kernels> {
    let mut out = std::vec::Vec::new();
    for s in KernelSet::ALL {
        if s.runs_here() {
            out.push(s.built_table());
        } else if s.built() {
            report_not_run(test, s.name());
        }
    }
    out
}

/// Test support: the instruction sets of [`Isa::ALL`] this machine runs now.
/// Each one it cannot run is reported on stderr as not run (written past
/// the test harness's capture, so it shows in every log): a test that could
/// not exercise a kernel says so instead of passing on the portable code.
#[cfg(feature = "std")]
#[doc(hidden)]
pub fn runnable_isas(test: &str) -> std::vec::Vec<Isa> {
    let mut out = std::vec::Vec::new();
    for i in Isa::ALL {
        if available(i) {
            out.push(i);
        } else if i.built() {
            report_not_run(test, i.name());
        }
    }
    out
}

/// Test support: those of `list` this machine runs now; each other one is
/// reported on stderr as not run (see [`runnable_isas`]).
#[cfg(feature = "std")]
#[doc(hidden)]
pub fn runnable_i8(test: &str, list: &[IsaI8]) -> std::vec::Vec<IsaI8> {
    let mut out = std::vec::Vec::new();
    for &i in list {
        if available_i8(i) {
            out.push(i);
        } else if i.built() {
            report_not_run(test, &std::format!("{i:?} int8"));
        }
    }
    out
}

/// Writes "TEST: NOT RUN on this CPU: the KERNELS kernels" to stderr once
/// per (test, kernels) pair.
#[cfg(feature = "std")]
#[doc(hidden)]
pub fn report_not_run(test: &str, kernels: &str) {
    use std::io::Write;
    static SEEN: std::sync::Mutex<std::vec::Vec<std::string::String>> = std::sync::Mutex::new(std::vec::Vec::new());
    let key = std::format!("{test}: NOT RUN on this CPU: the {kernels} kernels");
    let mut seen = SEEN.lock().unwrap_or_else(|e| e.into_inner());
    if !seen.contains(&key) {
        let _ = writeln!(std::io::stderr(), "{key}");
        seen.push(key);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_table_names_its_set() {
        for s in KernelSet::ALL {
            if s.built() {
                assert_eq!(s.built_table().set, s, "{s:?}");
            } else {
                assert_eq!(s.built_table().set, KernelSet::Generic, "{s:?}");
            }
        }
    }

    #[test]
    fn a_set_the_cpu_cannot_run_hands_out_the_portable_table() {
        for s in KernelSet::ALL {
            let want = if s.runs_here() { s } else { KernelSet::Generic };
            assert_eq!(s.table().set, want, "{s:?}");
        }
    }

    #[test]
    fn best_set_runs_and_sets_above_it_do_not() {
        let best = best_set();
        assert!(best.runs_here());
        let pos = KernelSet::ALL.iter().position(|&s| s == best).unwrap();
        assert!(KernelSet::ALL[pos + 1..].iter().all(|s| !s.runs_here()));
    }
}
