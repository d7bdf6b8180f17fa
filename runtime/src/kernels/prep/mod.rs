//! Radar pre-processing kernels: the `prep` group of the kernel table
//! ([`super::table`]). `radar::pfa` and `radar::select` call every hot loop
//! of the pre-processing through [`PrepKernels`], so `limit_isa` /
//! `force_generic` reach them and a no_std build gets the SIMD paths too.
//!
//! * [`geometry`]: the per-point rules (transform, FOV test, voxel index,
//!   exact divider) and the [`Bin`] record, written once.
//! * [`bucket`]: key buckets and their counts.
//! * [`portable`]: the reference kernels (the generic table's entries).
//! * `x86_avx2`, `x86_avx512`, `neon`: the same kernels with intrinsics,
//!   the portable bits on every input; each set's `fill_*` installs them.
//!
//! Every entry's contract is its portable kernel's doc comment.

pub mod bucket;
#[cfg(all(test, feature = "std"))]
mod conformance;
pub mod geometry;
#[cfg(target_arch = "aarch64")]
mod neon;
pub mod portable;
#[cfg(target_arch = "x86_64")]
mod x86_avx2;
#[cfg(target_arch = "x86_64")]
mod x86_avx512;

use bucket::KeySplit;
pub use geometry::{Aligner, Bin, DivU32};

/// Points as structure of arrays: coordinates in metres and linear power,
/// one entry per point (the shortest slice counts).
#[derive(Clone, Copy)]
pub struct Points<'a> {
    /// x, metres.
    pub x: &'a [f32],
    /// y, metres.
    pub y: &'a [f32],
    /// z, metres.
    pub z: &'a [f32],
    /// Linear power.
    pub power: &'a [f32],
}

/// Where [`Points`] are written (same layout).
pub struct PointsMut<'a> {
    /// x, metres.
    pub x: &'a mut [f32],
    /// y, metres.
    pub y: &'a mut [f32],
    /// z, metres.
    pub z: &'a mut [f32],
    /// Linear power.
    pub power: &'a mut [f32],
}

/// The output of [`portable::align_points`]: the kept `(key, power)` bins
/// (at least as long as the input points), their bucket counts
/// (`split.buckets + 1`, added to) and scratch the SIMD kernels count into
/// (any content; `3 * (split.buckets + 1)` to be used).
pub struct Staging<'a> {
    /// Kept bins, in input order.
    pub bins: &'a mut [Bin],
    /// The key buckets.
    pub split: &'a KeySplit,
    /// Counts per bucket (added to).
    pub counts: &'a mut [u32],
    /// Spare count arrays (scratch).
    pub spare: &'a mut [u32],
}

/// Bin-centre tables for spherical-to-Cartesian conversion of flat cube
/// bins `(r E + e) A + a`: `x = (r cos el) cos az`, `y = (r cos el) sin az`,
/// `z = r sin el`, with the f32 products `r cos el` and `r sin el`
/// tabulated per (range, elevation) row `r E + e`.
#[derive(Clone, Copy)]
pub struct BinTables<'a> {
    /// `range_m[r] * cos_el[e]` at `r E + e` (R*E).
    pub r_cos_el: &'a [f32],
    /// `range_m[r] * sin_el[e]` at `r E + e` (R*E).
    pub r_sin_el: &'a [f32],
    /// `cos az[a]` (A).
    pub cos_az: &'a [f32],
    /// `sin az[a]` (A).
    pub sin_az: &'a [f32],
    /// Divider by A (flat bin -> (row, a)).
    pub div_a: DivU32,
}

impl BinTables<'_> {
    /// Centre of flat bin `flat` (below R*E*A), metres; a bin beyond the
    /// tables reads their last entries (never out of bounds).
    #[inline(always)]
    pub fn xyz(&self, flat: u32) -> [f32; 3] {
        let (re, a) = self.div_a.div_rem(flat);
        let re = (re as usize).min(self.r_cos_el.len().min(self.r_sin_el.len()).saturating_sub(1));
        let a = (a as usize).min(self.cos_az.len().min(self.sin_az.len()).saturating_sub(1));
        let rc = self.r_cos_el.get(re).copied().unwrap_or(0.0);
        let ca = self.cos_az.get(a).copied().unwrap_or(0.0);
        let sa = self.sin_az.get(a).copied().unwrap_or(0.0);
        [rc * ca, rc * sa, self.r_sin_el.get(re).copied().unwrap_or(0.0)]
    }
}

/// [`portable::collect_candidates`]: `(chunk, its first flat index, est,
/// flats, powers) -> (Some(count) | None on overflow, saw a bad value)`.
pub type CollectCandidatesFn = fn(&[f32], usize, u32, &mut [u32], &mut [u32]) -> (Option<usize>, bool);
/// [`portable::align_keys`]: `(aligner, x, y, z, keys out)`.
pub type AlignKeysFn = fn(&Aligner, &[f32], &[f32], &[f32], &mut [u32]);
/// [`portable::mark_detections`]: `(kept keys, detection keys, bitmap,
/// prefix counts, rpc out) -> hits`.
pub type MarkDetectionsFn = fn(&[u32], &[u32], &mut [u64], &mut [u32], &mut [f32]) -> usize;

/// The pre-processing entries of the kernel table (contracts: the
/// [`portable`] kernel of the same name).
#[derive(Clone, Copy, Debug)]
pub struct PrepKernels {
    /// Top-q streaming pass ([`portable::collect_candidates`]).
    pub collect_candidates: CollectCandidatesFn,
    /// Alignment, FOV / grid test, voxel key, bucket count ([`portable::align_points`]).
    pub align_points: fn(&Aligner, Points<'_>, Staging<'_>) -> (usize, [usize; 2]),
    /// Alignment into keys only ([`portable::align_keys`]).
    pub align_keys: AlignKeysFn,
    /// Ring commit, bin -> xyz ([`portable::bins_to_xyz`]).
    pub bins_to_xyz: fn(&BinTables<'_>, &[Bin], PointsMut<'_>),
    /// Normalised log intensity ([`portable::intensity`]).
    pub intensity: fn(&[f32], f32, f32, &mut [f32]),
    /// Detections -> kept voxels, popcount lookups ([`portable::mark_detections`]).
    pub mark_detections: MarkDetectionsFn,
}

/// The portable entries.
pub(crate) const PORTABLE: PrepKernels = PrepKernels {
    collect_candidates: portable::collect_candidates,
    align_points: portable::align_points,
    align_keys: portable::align_keys,
    bins_to_xyz: portable::bins_to_xyz,
    intensity: portable::intensity,
    mark_detections: portable::mark_detections,
};

/// Installs the AVX2 (+ POPCNT) entries.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx2(k: &mut PrepKernels) {
    k.collect_candidates = x86_avx2::collect_candidates;
    k.align_points = x86_avx2::align_points;
    k.align_keys = x86_avx2::align_keys;
    k.intensity = x86_avx2::intensity;
    k.mark_detections = x86_avx2::mark_detections;
}

/// Installs the AVX-512F entries (the others stay AVX2).
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx512(k: &mut PrepKernels) {
    k.align_points = x86_avx512::align_points;
    k.bins_to_xyz = x86_avx512::bins_to_xyz;
}

/// Installs the NEON entries.
#[cfg(target_arch = "aarch64")]
pub(crate) const fn fill_neon(k: &mut PrepKernels) {
    k.collect_candidates = neon::collect_candidates;
    k.align_points = neon::align_points;
    k.align_keys = neon::align_keys;
    k.intensity = neon::intensity;
}
