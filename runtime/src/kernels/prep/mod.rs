//! Radar pre-processing kernels (alignment, voxelisation, selection): the
//! `prep` group of the kernel table ([`super::table`]).

/// The pre-processing entries of the kernel table.
#[derive(Clone, Copy, Debug)]
pub struct PrepKernels {}

/// The portable entries.
pub(crate) const PORTABLE: PrepKernels = PrepKernels {};

/// Installs the AVX2 entries.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx2(k: &mut PrepKernels) {
    let _ = k;
}

/// Installs the AVX-512 entries.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx512(k: &mut PrepKernels) {
    let _ = k;
}

/// Installs the NEON entries.
#[cfg(target_arch = "aarch64")]
pub(crate) const fn fill_neon(k: &mut PrepKernels) {
    let _ = k;
}
