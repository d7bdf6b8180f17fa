//! Parallel frame accumulation (paper Algorithm 1, spec "Pre-processing").
//!
//! [`Pfa`] keeps a ring of the last K *filtered* frames: each new cube is
//! filtered once on [`Pfa::push_frame`] (top-q bins -> radar-frame points with
//! their power, plus its CFAR detections) and the cube itself is not kept.
//! [`Pfa::accumulate`] then runs steps 2-7 over the ring:
//!
//! 1. every point of frame i is moved into the newest frame K by
//!    `T_K^-1 T_i` (the newest frame's points are used as they are);
//! 2. points outside the current FOV ([`super::sensor::Fov`]) or the grid are
//!    dropped and counted;
//! 3. powers of equal voxel keys are summed (non-coherent accumulation) — the
//!    summation order is fixed: oldest frame first, then ascending bin index,
//!    so the result has the same bits on every thread count and platform;
//! 4. the top M = floor(X Y Z q / 100) voxels by summed power are kept, ties
//!    by lower flat voxel key, output in ascending key `(x Y + y) Z + z`;
//! 5. `I_c = (ln P - ln P_min) / (ln P_max - ln P_min)` (1.0 when equal);
//! 6. CFAR detections of all ring frames, aligned the same way, mark
//!    `I_p = 1` on the kept voxels they fall in; the others are counted as dropped.
//!
//! Bins with zero power are never kept (no echo), so an all-zero cube yields
//! no points. Sums that would overflow f32 saturate at `f32::MAX`.
//!
//! How it is computed (the same bits as the straightforward algorithm of
//! docs/preprocessing.md, which the tests keep as the reference):
//!
//! * Alignment, FOV and grid tests and the voxel key are one branch-free
//!   kernel per point (AVX-512F or AVX2 when the CPU has it, the same IEEE
//!   operations in the same order otherwise); points outside are dropped as
//!   they are found. The ring commit (bin -> xyz, AVX-512F) and `ln` for I_c
//!   (libm's `logf` on 8 lanes, AVX2) are vectorised the same way: every SIMD
//!   path gives the portable code's bits.
//! * Step 3 needs no full sort: the aligned points, in ring order, are cut
//!   into contiguous *streams* (`LANES` per thread); each stream is scattered
//!   stably into buckets of the key's high bits ([`select::KeySplit`]); then
//!   every bucket is summed in a dense block indexed by the key's low bits,
//!   visiting the streams in order ([`select::sum_bucket`]). Within a voxel
//!   this is exactly ring order, whatever the number of threads or streams.
//! * Step 4 selects by radix digits of the sums' ranks: the first digit's
//!   histogram is built while summing, and only sums at or above a guessed
//!   first digit (last frame's, minus one) are written out; if the M-th
//!   largest turns out lower, the buckets are summed again writing all.
//! * I_p: a bitmap of the kept voxels with per-word prefix counts turns each
//!   detection into one lookup.
//! * With [`Pfa::set_threads`] > 1 (std), the cube pass, the alignment,
//!   the summation and the tail are split over persistent helper threads with
//!   work-stealing joins (`select::pool`): a helper that is not scheduled in
//!   time costs nothing, its share runs on the caller.

use super::cfar::Cfar;
use super::config::{PreprocessConfig, MAX_FRAMES};
use super::pose::{Pose, Transform};
use super::select::{self, Bin, DenseBlock, KeySplit, Threshold, TopKScratch, TOP_BUCKETS};
use super::sensor::{CartesianGrid, DivU32, Fov};
use crate::arena::{Arena, Plan};
use crate::error::{Error, Result};
use crate::math;
use heapless::{Deque, Vec};

/// Key pass markers (never valid voxel keys: grids have < 2^32 - 2 voxels).
const OUTSIDE_FOV: u32 = u32::MAX;
const OUTSIDE_GRID: u32 = u32::MAX - 1;

/// Threads [`Pfa::accumulate`] uses at most (its per-thread scratch is
/// planned for this many); 1 without `std`.
const ACC_THREADS: usize = if cfg!(feature = "std") { 8 } else { 1 };
/// Interleaved streams per thread in the bucket scatter: independent offset
/// chains, so consecutive points of one bucket do not serialise on one counter.
const LANES: usize = 2;
/// Below this many ring points per thread, extra threads cost more than they save.
const MIN_POINTS_PER_THREAD: usize = 16_384;

/// Per-frame bookkeeping of the ring.
#[derive(Clone, Copy, Debug)]
struct Slot {
    region: usize,
    pose: Pose,
    points: usize,
    detections: usize,
}

/// What [`Pfa::push_frame`] kept of one cube.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct FrameStats {
    /// Bins kept by the top-q filter (<= points_per_frame).
    pub points: usize,
    /// CFAR detections before the per-frame cap.
    pub detections_found: usize,
    /// CFAR detections kept (<= cfar.max_detections).
    pub detections_kept: usize,
}

/// Counts of one accumulation.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct PfaStats {
    /// Frames accumulated (<= K), oldest first in the vectors below.
    pub frames: usize,
    /// Filtered points per frame, oldest first.
    pub points_per_frame: Vec<u32, MAX_FRAMES>,
    /// Points dropped by the current frame's FOV test.
    pub dropped_fov: usize,
    /// Points inside the FOV but outside the Cartesian grid.
    pub dropped_grid: usize,
    /// Distinct voxels hit before the top-M selection.
    pub nonempty_voxels: usize,
    /// M: voxels kept.
    pub voxels: usize,
    /// CFAR detections of all frames.
    pub detections: usize,
    /// Detections outside the FOV, the grid or the kept voxels.
    pub detections_dropped: usize,
}

/// The Stage I input: `voxel_index` V_c (M x 3, unique, ascending key),
/// `intensity` I_c (M, in [0, 1]) and `rpc` I_p (M, 0.0 or 1.0), plus the
/// accumulated linear `power` (M) the intensity was computed from.
#[derive(Debug)]
pub struct StageInput<'b> {
    /// Voxel coordinates `[x, y, z]` in the grid.
    pub voxel_index: &'b [[u32; 3]],
    /// Accumulated (summed) linear power per voxel.
    pub power: &'b [f32],
    /// Normalised log intensity per voxel.
    pub intensity: &'b [f32],
    /// 1.0 where a CFAR detection falls in the voxel.
    pub rpc: &'b [f32],
    /// Counts.
    pub stats: PfaStats,
}

/// Bin-centre tables for spherical-to-Cartesian conversion:
/// `x = (r cos el) cos az`, `y = (r cos el) sin az`, `z = r sin el`, with the
/// f32 products `r cos el` and `r sin el` tabulated per (range, elevation) row
/// (the same products, computed once).
struct Tables<'a> {
    /// `range_m[r] * cos_el[e]` at `r E + e`.
    r_cos_el: &'a mut [f32],
    /// `range_m[r] * sin_el[e]` at `r E + e`.
    r_sin_el: &'a mut [f32],
    cos_az: &'a mut [f32],
    sin_az: &'a mut [f32],
    /// Dividers by A (flat bin -> (row, a)) and by Z and Y (key -> voxel).
    div_a: DivU32,
    div_z: DivU32,
    div_y: DivU32,
}

impl Tables<'_> {
    /// `commit`'s bin -> (x, y, z, power) on 16 bins at a time with AVX-512F
    /// (the exact multiply-high division of [`DivU32`] on 64-bit lanes, table
    /// gathers, the same f32 products); returns how many bins it did (whole
    /// vectors; 0 when A = 1), the caller does the rest. Bins must be below
    /// R*E*A (indices are clamped to the tables, so any input stays in bounds).
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[target_feature(enable = "avx512f")]
    fn to_xyz_avx512(&self, bins: &[Bin], xs: &mut [f32], ys: &mut [f32], zs: &mut [f32], ps: &mut [f32]) -> usize {
        use core::arch::x86_64::*;
        let (d, m) = (self.div_a.divisor(), self.div_a.multiplier());
        let (rows, az) = (self.r_cos_el.len().min(self.r_sin_el.len()), self.cos_az.len().min(self.sin_az.len()));
        if d < 2 || rows == 0 || az == 0 || rows > i32::MAX as usize || az > i32::MAX as usize {
            return 0;
        }
        let n = bins.len().min(xs.len()).min(ys.len()).min(zs.len()).min(ps.len());
        let (chunks, _) = bins[..n].as_chunks::<16>();
        let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
        let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
        let (m_lo, m_hi) = (_mm512_set1_epi64((m & 0xffff_ffff) as i64), _mm512_set1_epi64((m >> 32) as i64));
        let dv = _mm512_set1_epi32(d as i32);
        let (row_max, az_max) = (_mm512_set1_epi32(rows as i32 - 1), _mm512_set1_epi32(az as i32 - 1));
        // floor(n / d) = (M n) >> 64 on the 64-bit lanes holding n in their
        // low half: M n = m_hi n 2^32 + m_lo n, and m_hi n + (m_lo n >> 32)
        // < 2^64, so ((m_lo n >> 32) + m_hi n) >> 32 is exact.
        let div = |v: __m512i| {
            let lo = _mm512_srli_epi64::<32>(_mm512_mul_epu32(v, m_lo));
            _mm512_srli_epi64::<32>(_mm512_add_epi64(lo, _mm512_mul_epu32(v, m_hi)))
        };
        for (i, c) in chunks.iter().enumerate() {
            // SAFETY: `c` is 16 contiguous bins = two 64-byte vectors
            // (unaligned loads).
            let (v0, v1) = unsafe {
                let p = c.as_ptr().cast::<__m512i>();
                (_mm512_loadu_si512(p), _mm512_loadu_si512(p.add(1)))
            };
            let flat = _mm512_permutex2var_epi32(v0, even, v1);
            let power = _mm512_permutex2var_epi32(v0, odd, v1);
            // Quotients of the even lanes in the low halves, of the odd lanes
            // (shifted down first) moved up into the high halves.
            let q_even = div(flat);
            let q_odd = div(_mm512_srli_epi64::<32>(flat));
            let q = _mm512_mask_blend_epi32(0xaaaa, q_even, _mm512_slli_epi64::<32>(q_odd));
            let a = _mm512_sub_epi32(flat, _mm512_mullo_epi32(q, dv));
            let (q, a) = (_mm512_min_epu32(q, row_max), _mm512_min_epu32(a, az_max));
            let j = i * 16;
            // SAFETY: q < rows and a < az after the clamps, so every gathered
            // 4-byte lane lies inside its table; j + 16 <= n, the length of
            // all four outputs (unaligned 64-byte stores).
            unsafe {
                let rc = _mm512_i32gather_ps::<4>(q, self.r_cos_el.as_ptr());
                let rs = _mm512_i32gather_ps::<4>(q, self.r_sin_el.as_ptr());
                let ca = _mm512_i32gather_ps::<4>(a, self.cos_az.as_ptr());
                let sa = _mm512_i32gather_ps::<4>(a, self.sin_az.as_ptr());
                _mm512_storeu_ps(xs.as_mut_ptr().add(j), _mm512_mul_ps(rc, ca));
                _mm512_storeu_ps(ys.as_mut_ptr().add(j), _mm512_mul_ps(rc, sa));
                _mm512_storeu_ps(zs.as_mut_ptr().add(j), rs);
                _mm512_storeu_si512(ps.as_mut_ptr().add(j).cast(), power);
            }
        }
        chunks.len() * 16
    }
}

/// Sizes derived from a configuration (shared by [`Pfa::plan`] and [`Pfa::new`]).
struct Layout {
    k: usize,
    p: usize,
    d: usize,
    m: usize,
    scratch: TopKScratch,
    split: KeySplit,
    /// Words of the kept-voxel bitmap (one spare).
    bitmap_words: usize,
}

impl Layout {
    /// Validates `cfg` too.
    fn of(cfg: &PreprocessConfig) -> Result<Layout> {
        cfg.validate()?;
        let s = &cfg.sensor;
        let (k, p, d, m) = (cfg.frames, cfg.points_per_frame(), cfg.cfar.max_detections, cfg.voxels_kept());
        if k.saturating_mul(p) >= u32::MAX as usize {
            // Ring positions are u32 in the accumulation (32 GiB of points).
            return Err(Error::BadConfig { field: "q_percent", reason: "K x points per frame must be below 2^32" });
        }
        let voxels = cfg.grid.voxels();
        Ok(Layout {
            k,
            p,
            d,
            m,
            scratch: TopKScratch::for_sizes(s.bins(), p),
            split: KeySplit::new(voxels),
            bitmap_words: voxels.div_ceil(64) + 1,
        })
    }
}

/// The parallel frame accumulator; all memory comes from one arena.
pub struct Pfa<'a> {
    cfg: PreprocessConfig,
    threads: usize,
    tables: Tables<'a>,
    ring: Deque<Slot, MAX_FRAMES>,
    /// Filtered points of the ring, structure of arrays (x, y, z metres in
    /// their own radar frame; linear power), K regions of P.
    xs: &'a mut [f32],
    ys: &'a mut [f32],
    zs: &'a mut [f32],
    ps: &'a mut [f32],
    /// Detections of the ring (x, y, z metres), K regions of D.
    det_x: &'a mut [f32],
    det_y: &'a mut [f32],
    det_z: &'a mut [f32],
    /// Voxel key per ring detection in the current frame (scratch of `accumulate`).
    det_keys: &'a mut [u32],
    samples: &'a mut [u32],
    candidates: &'a mut [Bin],
    kept: &'a mut [Bin],
    detected: &'a mut [Bin],
    cfar: Cfar<'a>,
    /// Aligned (key, power) in ring order, then the per-voxel sums.
    pairs: &'a mut [Bin],
    /// `pairs` scattered by key bucket.
    tmp: &'a mut [Bin],
    split: KeySplit,
    /// Bucket offsets, `split.buckets + 1` per stream.
    offsets: &'a mut [u32],
    /// Rank of 80 % of the M-th largest voxel sum last time (0: none): the
    /// summation writes out only sums at or above it (see `accumulate`).
    top_guess: u32,
    /// Dense summation blocks, one per thread.
    dense: &'a mut [f32],
    marks: &'a mut [u64],
    summary: &'a mut [u64],
    /// Kept-voxel bitmap (zero between calls) and its per-word prefix counts.
    kept_bits: &'a mut [u64],
    kept_rank: &'a mut [u32],
    keys: &'a mut [u32],
    voxel_index: &'a mut [[u32; 3]],
    power: &'a mut [f32],
    intensity: &'a mut [f32],
    rpc: &'a mut [f32],
}

impl<'a> Pfa<'a> {
    /// Exact arena bytes [`Pfa::new`] carves for `cfg` (validates it first).
    pub fn plan(cfg: &PreprocessConfig) -> Result<Plan> {
        let s = &cfg.sensor;
        let l = Layout::of(cfg)?;
        let (k, p, d, m) = (l.k, l.p, l.d, l.m);
        let streams = ACC_THREADS * LANES;
        let mut plan = Plan::new();
        plan.add::<f32>(s.range.bins * s.elevation.bins)
            .add::<f32>(s.range.bins * s.elevation.bins)
            .add::<f32>(s.azimuth.bins)
            .add::<f32>(s.azimuth.bins)
            .add::<f32>(k * p)
            .add::<f32>(k * p)
            .add::<f32>(k * p)
            .add::<f32>(k * p)
            .add::<f32>(k * d)
            .add::<f32>(k * d)
            .add::<f32>(k * d)
            .add::<u32>(k * d)
            .add::<u32>(l.scratch.samples)
            .add::<Bin>(l.scratch.candidates)
            .add::<Bin>(p)
            .add::<Bin>(d)
            .add_plan(Cfar::plan(cfg))
            .add::<Bin>(k * p)
            .add::<Bin>(k * p)
            .add::<u32>(streams * (l.split.buckets + 1))
            .add::<f32>(ACC_THREADS * l.split.block())
            .add::<u64>(ACC_THREADS * l.split.mark_words())
            .add::<u64>(ACC_THREADS * l.split.summary_words())
            .add::<u64>(l.bitmap_words)
            .add::<u32>(l.bitmap_words)
            .add::<u32>(m)
            .add::<[u32; 3]>(m)
            .add::<f32>(m)
            .add::<f32>(m)
            .add::<f32>(m + 1);
        Ok(plan)
    }

    /// Carves every buffer from `arena` (see [`Pfa::plan`]) and fills the tables.
    pub fn new(cfg: &PreprocessConfig, arena: &mut Arena<'a>) -> Result<Self> {
        let s = &cfg.sensor;
        let l = Layout::of(cfg)?;
        let (k, p, d, m) = (l.k, l.p, l.d, l.m);
        let streams = ACC_THREADS * LANES;
        let g = &cfg.grid;
        // Bin and voxel counts fit u32 (checked by `validate`).
        let rows = s.range.bins * s.elevation.bins;
        let tables = Tables {
            r_cos_el: arena.alloc("pfa.range_elevation_table", rows)?,
            r_sin_el: arena.alloc("pfa.range_elevation_table", rows)?,
            cos_az: arena.alloc("pfa.azimuth_table", s.azimuth.bins)?,
            sin_az: arena.alloc("pfa.azimuth_table", s.azimuth.bins)?,
            div_a: DivU32::new(s.azimuth.bins as u32),
            div_z: DivU32::new(g.dims[2] as u32),
            div_y: DivU32::new(g.dims[1] as u32),
        };
        for e in 0..s.elevation.bins {
            let el = s.elevation.centre_rad(e);
            let (cos_el, sin_el) = (math::f64::cos(el) as f32, math::f64::sin(el) as f32);
            for r in 0..s.range.bins {
                let range = s.range.centre(r) as f32;
                tables.r_cos_el[r * s.elevation.bins + e] = range * cos_el;
                tables.r_sin_el[r * s.elevation.bins + e] = range * sin_el;
            }
        }
        for a in 0..s.azimuth.bins {
            let az = s.azimuth.centre_rad(a);
            tables.cos_az[a] = math::f64::cos(az) as f32;
            tables.sin_az[a] = math::f64::sin(az) as f32;
        }
        let pfa = Pfa {
            cfg: *cfg,
            threads: 1,
            tables,
            ring: Deque::new(),
            xs: arena.alloc("pfa.ring_points", k * p)?,
            ys: arena.alloc("pfa.ring_points", k * p)?,
            zs: arena.alloc("pfa.ring_points", k * p)?,
            ps: arena.alloc("pfa.ring_points", k * p)?,
            det_x: arena.alloc("pfa.ring_detections", k * d)?,
            det_y: arena.alloc("pfa.ring_detections", k * d)?,
            det_z: arena.alloc("pfa.ring_detections", k * d)?,
            det_keys: arena.alloc("pfa.detection_keys", k * d)?,
            samples: arena.alloc("pfa.filter_samples", l.scratch.samples)?,
            candidates: arena.alloc("pfa.filter_candidates", l.scratch.candidates)?,
            kept: arena.alloc("pfa.filter_kept", p)?,
            detected: arena.alloc("pfa.cfar_detections", d)?,
            cfar: Cfar::new(cfg, arena)?,
            pairs: arena.alloc("pfa.voxel_pairs", k * p)?,
            tmp: arena.alloc("pfa.sort_scratch", k * p)?,
            split: l.split,
            offsets: arena.alloc("pfa.bucket_offsets", streams * (l.split.buckets + 1))?,
            top_guess: 0,
            dense: arena.alloc("pfa.dense_sums", ACC_THREADS * l.split.block())?,
            marks: arena.alloc("pfa.dense_marks", ACC_THREADS * l.split.mark_words())?,
            summary: arena.alloc("pfa.dense_marks", ACC_THREADS * l.split.summary_words())?,
            kept_bits: arena.alloc("pfa.voxel_lookup", l.bitmap_words)?,
            kept_rank: arena.alloc("pfa.voxel_lookup", l.bitmap_words)?,
            keys: arena.alloc("pfa.voxel_keys", m)?,
            voxel_index: arena.alloc("pfa.voxel_index", m)?,
            power: arena.alloc("pfa.power", m)?,
            intensity: arena.alloc("pfa.intensity", m)?,
            // One spare slot: the target of detections that miss (see `mark_detections`).
            rpc: arena.alloc("pfa.rpc", m + 1)?,
        };
        // Dense blocks start (and are always left) at -0.0: see `select::sum_bucket`.
        pfa.dense.fill(-0.0);
        Ok(pfa)
    }

    /// The configuration this accumulator was built for.
    pub fn config(&self) -> &PreprocessConfig {
        &self.cfg
    }

    /// Worker threads for the per-cube passes and the accumulation (std
    /// only; 1 = no threads). Results are bit-identical for every value.
    /// With std the `threads - 1` persistent helper threads start here, so
    /// frames pushed afterwards spawn and allocate nothing.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.clamp(1, 16);
        #[cfg(feature = "std")]
        super::select::pool::start(self.threads - 1);
    }

    /// Frames currently in the ring (<= K).
    pub fn frames(&self) -> usize {
        self.ring.len()
    }

    /// Empties the ring (keeps all memory).
    pub fn reset(&mut self) {
        self.ring.clear();
    }

    /// Filters a new cube (`R*E*A` linear powers, `[range][el][az]`) taken at
    /// `pose` (world_from_radar) and runs the configured CFAR on it. The cube
    /// is only borrowed. On error the ring is unchanged.
    pub fn push_frame(&mut self, cube: &[f32], pose: &Pose) -> Result<FrameStats> {
        self.check_frame(cube, pose)?;
        let kept = self.filter(cube)?;
        let cfar = self.cfar.detect(cube, self.detected, self.threads)?;
        let detected = core::mem::take(&mut self.detected);
        self.commit(pose, kept, detected[..cfar.kept].iter().map(|b| b.flat));
        self.detected = detected;
        Ok(FrameStats { points: kept, detections_found: cfar.detections, detections_kept: cfar.kept })
    }

    /// Like [`Pfa::push_frame`] but with detections computed elsewhere (e.g. by
    /// the radar's own processor): `detections` are flat cube bin indices,
    /// at most `cfar.max_detections`, each `< R*E*A`.
    pub fn push_frame_with_detections(&mut self, cube: &[f32], pose: &Pose, detections: &[u32]) -> Result<FrameStats> {
        self.check_frame(cube, pose)?;
        let cap = self.detected.len();
        if detections.len() > cap {
            return Err(Error::CapacityExceeded { what: "detections", capacity: cap });
        }
        let bins = self.cfg.sensor.bins();
        if let Some(index) = detections.iter().position(|&f| f as usize >= bins) {
            return Err(Error::OutOfRange {
                what: "detections",
                index,
                value: detections[index] as usize,
                limit: bins,
            });
        }
        let kept = self.filter(cube)?;
        self.commit(pose, kept, detections.iter().copied());
        Ok(FrameStats { points: kept, detections_found: detections.len(), detections_kept: detections.len() })
    }

    fn check_frame(&self, cube: &[f32], pose: &Pose) -> Result<()> {
        let bins = self.cfg.sensor.bins();
        if cube.len() != bins {
            return Err(Error::ShapeMismatch { what: "cube", expected: bins, got: cube.len() });
        }
        pose.validate()
    }

    /// Top-q filter into `self.kept`; validates every power.
    fn filter(&mut self, cube: &[f32]) -> Result<usize> {
        let p = self.kept.len();
        select::top_k_bins(cube, p, self.samples, self.candidates, self.kept, self.threads)
    }

    /// Stores `self.kept[..kept]` and the `detections` (flat bins, at most
    /// `cfar.max_detections`) as the newest frame.
    fn commit(&mut self, pose: &Pose, kept: usize, detections: impl ExactSizeIterator<Item = u32>) {
        let detections_iter = detections;
        let detections = detections_iter.len();
        let k = self.cfg.frames;
        let region = if self.ring.len() == k {
            // Full: the oldest frame's region is reused.
            self.ring.pop_front().map_or(0, |s| s.region)
        } else {
            self.ring.back().map_or(0, |s| (s.region + 1) % k)
        };
        let p = self.kept.len();
        // Detections per ring region (`self.detected` may be lent out here).
        let d = self.cfg.cfar.max_detections;
        let t = &self.tables;
        #[inline(always)]
        fn to_xyz(t: &Tables<'_>, flat: u32) -> [f32; 3] {
            let (re, a) = t.div_a.div_rem(flat);
            let (re, a) = (re as usize, a as usize);
            let rc = t.r_cos_el[re];
            [rc * t.cos_az[a], rc * t.sin_az[a], t.r_sin_el[re]]
        }
        let range = region * p..region * p + kept;
        let (xs, ys, zs, ps) = (
            &mut self.xs[range.clone()],
            &mut self.ys[range.clone()],
            &mut self.zs[range.clone()],
            &mut self.ps[range],
        );
        let bins = &self.kept[..kept];
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        let done = if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports AVX-512F (checked just above), the only
            // requirement of this `#[target_feature]` function.
            unsafe { t.to_xyz_avx512(bins, xs, ys, zs, ps) }
        } else {
            0
        };
        #[cfg(not(all(feature = "std", target_arch = "x86_64")))]
        let done = 0;
        let rest = bins.iter().zip(xs.iter_mut().zip(ys.iter_mut())).zip(zs.iter_mut().zip(ps.iter_mut())).skip(done);
        for ((b, (x, y)), (z, p)) in rest {
            [*x, *y, *z] = to_xyz(t, b.flat);
            *p = b.power;
        }
        let detections = detections.min(d);
        let range = region * d..region * d + detections;
        let (xs, ys, zs) = (&mut self.det_x[range.clone()], &mut self.det_y[range.clone()], &mut self.det_z[range]);
        for (i, flat) in detections_iter.take(detections).enumerate() {
            [xs[i], ys[i], zs[i]] = to_xyz(t, flat);
        }
        let slot = Slot { region, pose: *pose, points: kept, detections };
        // The ring holds at most K <= MAX_FRAMES slots and one was freed above if full.
        let _ = self.ring.push_back(slot);
    }

    /// Accumulates the ring into the Stage I input (steps 2-7 of the spec).
    pub fn accumulate(&mut self) -> Result<StageInput<'_>> {
        let newest = *self.ring.back().ok_or(Error::NoFrames)?;
        let grid = self.cfg.grid;
        let fov = self.cfg.sensor.fov();
        let (p, d_cap) = (self.kept.len(), self.detected.len());
        let mut stats = PfaStats { frames: self.ring.len(), ..PfaStats::default() };
        let mut frames: Vec<Frame, MAX_FRAMES> = Vec::new();
        let mut total = 0usize;
        for slot in self.ring.iter() {
            let _ = stats.points_per_frame.push(slot.points as u32);
            let t = transform_to(&newest, slot).unwrap_or(Transform::IDENTITY);
            let align = Aligner { m: t.m, fov, grid };
            // At most K <= MAX_FRAMES slots.
            let _ = frames.push(Frame { src: slot.region * p, len: slot.points, at: total, align });
            total += slot.points;
        }
        let threads = self.threads.min(ACC_THREADS).min(total / MIN_POINTS_PER_THREAD).max(1);
        let split = self.split;
        let nb = split.buckets + 1;

        // Align, FOV/grid filter, voxelise, scatter by bucket: each thread
        // takes a contiguous piece of the ring order.
        let per = total.div_ceil(threads).max(1);
        let src = Sources { xs: self.xs, ys: self.ys, zs: self.zs, ps: self.ps, frames: &frames };
        let mut items: Vec<_, ACC_THREADS> = Vec::new();
        let pieces = self.pairs[..total].chunks_mut(per).zip(self.tmp[..total].chunks_mut(per));
        for (t, ((staged, tmp), offsets)) in pieces.zip(self.offsets.chunks_mut(LANES * nb)).enumerate() {
            let _ = items.push((t * per, staged, tmp, offsets));
        }
        let mut streamed = [Streamed::default(); ACC_THREADS];
        fork_join(items, &mut streamed, |(lo, staged, tmp, offsets), out| {
            *out = align_and_scatter(&src, &split, lo, staged, tmp, offsets);
        });
        let used = total.div_ceil(per);
        // Stream q's start, bucket b's end in stream q is offsets[q * nb + b].
        let streams = used * LANES;
        let mut stream_start = [0u32; ACC_THREADS * LANES];
        for (t, st) in streamed[..used].iter().enumerate() {
            stats.dropped_fov += st.dropped[0];
            stats.dropped_grid += st.dropped[1];
            stream_start[t * LANES..(t + 1) * LANES].copy_from_slice(&st.starts);
        }
        let valid = total - stats.dropped_fov - stats.dropped_grid;
        let offsets = &*self.offsets;
        let bucket_start = |q: usize, b: usize| if b == 0 { stream_start[q] } else { offsets[q * nb + b - 1] };
        let bucket_len =
            |b: usize| (0..streams).map(|q| (offsets[q * nb + b] - bucket_start(q, b)) as usize).sum::<usize>();

        // Sum every bucket; thread t takes buckets [cut[t], cut[t + 1]) with
        // about valid / threads points, writing its sums from out_at[t].
        let mut cut = [split.buckets; ACC_THREADS + 1];
        let mut out_at = [0usize; ACC_THREADS + 1];
        cut[0] = 0;
        let mut seen = 0usize;
        let mut t = 1;
        for b in 0..split.buckets {
            while t < threads && seen >= valid * t / threads {
                (cut[t], out_at[t]) = (b, seen);
                t += 1;
            }
            seen += bucket_len(b);
        }
        while t <= threads {
            (cut[t], out_at[t]) = (split.buckets, seen);
            t += 1;
        }
        // Only sums at or above the guess are written out (and histogrammed);
        // the top M of them is the top M of all sums when at least M were
        // written (or all were), else the buckets are summed again writing
        // everything. The output never depends on the guess.
        let m_cap = self.keys.len();
        let mut min_rank = self.top_guess;
        let (written, unique, top) = loop {
            let tmp = &*self.tmp;
            let mut items: Vec<_, ACC_THREADS> = Vec::new();
            let mut rest = &mut self.pairs[..valid];
            let mut dense = self.dense.chunks_mut(split.block());
            let mut marks = self.marks.chunks_mut(split.mark_words());
            let mut summary = self.summary.chunks_mut(split.summary_words());
            for t in 0..threads {
                let (out, tail) = core::mem::take(&mut rest).split_at_mut(out_at[t + 1] - out_at[t]);
                rest = tail;
                let block = DenseBlock {
                    sums: dense.next().unwrap_or_default(),
                    marks: marks.next().unwrap_or_default(),
                    summary: summary.next().unwrap_or_default(),
                };
                let _ = items.push((cut[t]..cut[t + 1], out, block));
            }
            // Per thread: sums written, distinct voxels, first-pass rank histogram.
            let mut sums = [(0usize, 0usize, [0u32; TOP_BUCKETS]); ACC_THREADS];
            fork_join(items, &mut sums, |(buckets, out, mut block), (count, distinct, top)| {
                for b in buckets {
                    let parts = (0..streams).map(|q| &tmp[bucket_start(q, b) as usize..offsets[q * nb + b] as usize]);
                    let (w, u) = select::sum_bucket(&split, b, parts, &mut block, min_rank, &mut out[*count..], top);
                    *count += w;
                    *distinct += u;
                }
            });
            let (first, others) = sums.split_at_mut(1);
            let (mut written, mut unique, top) = (first[0].0, first[0].1, first[0].2);
            let mut top = top;
            for (t, (count, distinct, part)) in others[..threads - 1].iter().enumerate() {
                self.pairs.copy_within(out_at[t + 1]..out_at[t + 1] + count, written);
                written += count;
                unique += distinct;
                for (a, b) in top.iter_mut().zip(part.iter()) {
                    *a += b;
                }
            }
            if written >= m_cap || written == unique {
                break (written, unique, top);
            }
            min_rank = 0;
        };
        stats.nonempty_voxels = unique;

        // Detection keys (a helper thread when there is one) meanwhile the top M.
        let mut n = 0usize;
        let mut m = 0usize;
        {
            let (ring, det_keys) = (&self.ring, &mut *self.det_keys);
            let (det_x, det_y, det_z) = (&*self.det_x, &*self.det_y, &*self.det_z);
            let frames = &frames;
            let n = &mut n;
            let detection_keys = move || {
                for (slot, f) in ring.iter().zip(frames) {
                    let r = slot.region * d_cap..slot.region * d_cap + slot.detections;
                    let keys = &mut det_keys[*n..*n + slot.detections];
                    align_keys(&f.align, &det_x[r.clone()], &det_y[r.clone()], &det_z[r], keys);
                    *n += slot.detections;
                }
            };
            let (candidates, ties) = (&self.pairs[..written], bytemuck::cast_slice_mut::<Bin, u32>(self.tmp));
            let (keys, power) = (&mut *self.keys, &mut *self.power);
            let m = &mut m;
            let guess = &mut self.top_guess;
            join2(threads > 1, detection_keys, || {
                let value;
                (*m, value) = top_m(candidates, ties, keys, power, &top);
                // 80 % of the M-th largest sum (0 when fewer than M are positive).
                *guess = select::rank(f32::from_bits(value) * 0.8);
            });
        }
        stats.voxels = m;
        stats.detections = n;
        let (lo, hi) = min_max(&self.power[..m]);
        crate::log::debug!("pfa: {} points -> {} voxels, M = {}", valid, unique, m);

        // Normalisation and voxel coordinates (a helper thread when there is
        // one) meanwhile I_p: detections aligned the same way mark their voxel.
        let (ln_lo, ln_hi) = (math::ln(lo), math::ln(hi));
        let tb = &self.tables;
        let norm = Norm { grid_z: tb.div_z, grid_y: tb.div_y, ln_lo, ln_hi, spread: hi > lo };
        let (keys, power) = (&self.keys[..m], &self.power[..m]);
        let (vi, ic) = (&mut self.voxel_index[..m], &mut self.intensity[..m]);
        let (rpc, det_keys) = (&mut self.rpc[..m + 1], &self.det_keys[..n]);
        let (bits, rank) = (&mut *self.kept_bits, &mut *self.kept_rank);
        let mut hits = 0usize;
        let h = &mut hits;
        join2(
            threads > 1,
            || norm.run(keys, power, vi, ic),
            || {
                rpc.fill(0.0);
                *h = mark_detections(keys, det_keys, bits, rank, rpc);
            },
        );
        stats.detections_dropped = n - hits;
        Ok(StageInput {
            voxel_index: &self.voxel_index[..m],
            power: &self.power[..m],
            intensity: &self.intensity[..m],
            rpc: &self.rpc[..m],
            stats,
        })
    }

    /// The naive reference: forgets the ring, re-filters every given cube
    /// (oldest first, at most K) and accumulates. Same output as the
    /// incremental path; used by the tests and as the bench baseline.
    pub fn recompute(&mut self, cubes: &[&[f32]], poses: &[Pose]) -> Result<StageInput<'_>> {
        if cubes.len() != poses.len() {
            return Err(Error::ShapeMismatch { what: "poses", expected: cubes.len(), got: poses.len() });
        }
        self.reset();
        let skip = cubes.len().saturating_sub(self.cfg.frames);
        for (cube, pose) in cubes.iter().zip(poses).skip(skip) {
            self.push_frame(cube, pose)?;
        }
        self.accumulate()
    }
}

/// `None` for the newest frame itself (its points are used unchanged: the
/// identity transform reproduces them bit for bit).
fn transform_to(newest: &Slot, slot: &Slot) -> Option<Transform> {
    (slot.region != newest.region).then(|| Pose::relative(&newest.pose, &slot.pose))
}

/// Runs `work` on every item with its result slot: item 0 on the calling
/// thread, the others on helper threads when they are free in time (std;
/// in order without). See `select::pool`.
fn fork_join<I: Send, R: Send>(items: Vec<I, ACC_THREADS>, results: &mut [R], work: impl Fn(I, &mut R) + Sync) {
    #[cfg(feature = "std")]
    if items.len() > 1 {
        let jobs: Vec<_, ACC_THREADS> =
            items.into_iter().zip(results.iter_mut()).map(|job| std::sync::Mutex::new(Some(job))).collect();
        select::pool::run(jobs.len(), |i| {
            let job = jobs[i].lock().unwrap_or_else(|e| e.into_inner()).take();
            if let Some((item, slot)) = job {
                work(item, slot);
            }
        });
        return;
    }
    for (item, slot) in items.into_iter().zip(results.iter_mut()) {
        work(item, slot);
    }
}

/// One ring frame in the concatenated ring order.
#[derive(Clone, Copy)]
struct Frame {
    /// First point in the ring arrays.
    src: usize,
    len: usize,
    /// Position in the ring order.
    at: usize,
    align: Aligner,
}

/// The ring's points and frames, shared by the alignment threads.
struct Sources<'s> {
    xs: &'s [f32],
    ys: &'s [f32],
    zs: &'s [f32],
    ps: &'s [f32],
    frames: &'s [Frame],
}

/// What one thread's [`align_and_scatter`] produced.
#[derive(Clone, Copy, Default)]
struct Streamed {
    /// Points dropped by the FOV and by the grid.
    dropped: [usize; 2],
    /// Ring-order position where each of its streams starts in `tmp`.
    starts: [u32; LANES],
}

/// One thread's share of the first accumulation phase: points `lo..` (ring
/// order, `staged.len()` of them) are cut into `LANES` streams; each is
/// aligned into `staged` as (key, power), keeping only the points inside the
/// FOV and the grid, in order, while its buckets are counted; then the
/// streams are scattered stably by bucket into `tmp` (interleaved, so their
/// offset chains run in parallel). Afterwards `offsets[l * nb + b]` is the
/// end (ring-order position in `tmp`) of bucket b of stream l.
fn align_and_scatter(
    src: &Sources<'_>,
    split: &KeySplit,
    lo: usize,
    staged: &mut [Bin],
    tmp: &mut [Bin],
    offsets: &mut [u32],
) -> Streamed {
    let nb = split.buckets + 1;
    let n = staged.len();
    let lane = n.div_ceil(LANES);
    let mut out = Streamed::default();
    let mut ends = [0usize; LANES];
    let mut w = 0usize;
    for (l, counts) in offsets.chunks_mut(nb).take(LANES).enumerate() {
        counts.fill(0);
        out.starts[l] = w as u32;
        let (a_in, b_in) = (lo + (l * lane).min(n), lo + ((l + 1) * lane).min(n));
        for f in src.frames {
            let (a, b) = (f.at.max(a_in), (f.at + f.len).min(b_in));
            if a >= b {
                continue;
            }
            let r = f.src + (a - f.at)..f.src + (b - f.at);
            let dst = &mut staged[w..w + (b - a)];
            let (kept, dropped) = align_points(
                &f.align,
                &src.xs[r.clone()],
                &src.ys[r.clone()],
                &src.zs[r.clone()],
                &src.ps[r],
                dst,
                split,
                counts,
                bytemuck::cast_slice_mut::<Bin, u32>(&mut *tmp),
            );
            w += kept;
            out.dropped[0] += dropped[0];
            out.dropped[1] += dropped[1];
        }
        ends[l] = w;
    }
    let mut lanes: [&[Bin]; LANES] = [&[]; LANES];
    let mut offs: [&mut [u32]; LANES] = Default::default();
    for (l, (off, slot)) in offsets.chunks_mut(nb).zip(offs.iter_mut()).enumerate() {
        select::exclusive_offsets(off, out.starts[l]);
        lanes[l] = &staged[out.starts[l] as usize..ends[l]];
        *slot = off;
    }
    // Interleave the streams so their offset chains run in parallel.
    let common = lanes.iter().map(|l| l.len()).min().unwrap_or(0);
    #[allow(clippy::needless_range_loop)] // i walks all streams at once
    for i in 0..common {
        for l in 0..LANES {
            let b = lanes[l][i];
            let o = &mut offs[l][split.bucket(b.flat)];
            tmp[*o as usize] = b;
            *o += 1;
        }
    }
    for l in 0..LANES {
        select::scatter_by_bucket(split, &lanes[l][common..], offs[l], tmp);
    }
    // Local positions -> ring-order positions.
    for o in offsets.iter_mut() {
        *o += lo as u32;
    }
    for s in out.starts.iter_mut() {
        *s += lo as u32;
    }
    out
}

/// Normalisation of the kept voxels (shared by the threads).
struct Norm {
    grid_z: DivU32,
    grid_y: DivU32,
    ln_lo: f32,
    ln_hi: f32,
    /// `P_max > P_min` (else every intensity is 1.0).
    spread: bool,
}

impl Norm {
    fn run(&self, keys: &[u32], power: &[f32], vi: &mut [[u32; 3]], ic: &mut [f32]) {
        for (&key, v) in keys.iter().zip(vi.iter_mut()) {
            let (xy, z) = self.grid_z.div_rem(key);
            let (x, y) = self.grid_y.div_rem(xy);
            *v = [x, y, z];
        }
        if !self.spread {
            ic.fill(1.0);
            return;
        }
        #[cfg(all(feature = "std", target_arch = "x86_64"))]
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above), the only
            // requirement of this `#[target_feature]` function.
            return unsafe { self.intensity_avx2(power, ic) };
        }
        self.intensity_scalar(power, ic);
    }

    /// `I_c` of every power (`spread` only).
    #[inline(always)]
    fn intensity_scalar(&self, power: &[f32], ic: &mut [f32]) {
        for (&p, c) in power.iter().zip(ic.iter_mut()) {
            *c = (math::ln(p) - self.ln_lo) / (self.ln_hi - self.ln_lo);
        }
    }

    /// [`Norm::intensity_scalar`] with AVX2: libm's `logf` on 8 lanes
    /// ([`avx2::ln`], the same f32 operations in the same order), so the
    /// same bits; vectors holding a zero, subnormal, negative or non-finite
    /// power (never the case for kept sums, which are positive) go to the
    /// scalar code.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[target_feature(enable = "avx2")]
    fn intensity_avx2(&self, power: &[f32], ic: &mut [f32]) {
        use core::arch::x86_64::*;
        let n = power.len().min(ic.len());
        let (power, ic) = (&power[..n], &mut ic[..n]);
        let (pc, pr) = power.as_chunks::<8>();
        let (cc, cr) = ic.as_chunks_mut::<8>();
        let (lo, spread) = (_mm256_set1_ps(self.ln_lo), _mm256_set1_ps(self.ln_hi - self.ln_lo));
        for (pv, cv) in pc.iter().zip(cc.iter_mut()) {
            // SAFETY: each chunk is 8 contiguous f32 (unaligned 32-byte load).
            let x = unsafe { _mm256_loadu_ps(pv.as_ptr()) };
            match avx2::ln(x) {
                // SAFETY: 8 contiguous f32 (unaligned 32-byte store).
                Some(l) => unsafe { _mm256_storeu_ps(cv.as_mut_ptr(), _mm256_div_ps(_mm256_sub_ps(l, lo), spread)) },
                None => self.intensity_scalar(pv, cv),
            }
        }
        self.intensity_scalar(pr, cr);
    }
}

/// The top M voxels into `keys` / `power` (capacity M), in key order;
/// returns how many and the M-th largest rank. `candidates` (ascending key)
/// are every voxel sum at or above some rank, at least M of them (or all
/// sums); `top` is their first-pass rank histogram. The top M of all sums are
/// among them, so their exact threshold is that of all sums. Ranks whose
/// first digit is above the M-th largest's digit d are kept for sure, below
/// it never: the remaining radix passes only need the ranks with digit d
/// (gathered in `ties`).
fn top_m(
    candidates: &[Bin],
    ties: &mut [u32],
    keys: &mut [u32],
    power: &mut [f32],
    top: &[u32; TOP_BUCKETS],
) -> (usize, u32) {
    let m_cap = keys.len();
    let d = select::top_digit(m_cap, top);
    let mut tie = 0usize;
    for b in candidates {
        let r = select::rank(b.power);
        ties[tie] = r;
        tie += (r >> select::TOP_SHIFT == d) as usize;
    }
    let t = Threshold::from_top_histogram(m_cap, tie, top, |i| ties[i]);
    let (mut taken, mut m) = (0, 0);
    let (keys, power) = (&mut keys[..t.kept], &mut power[..t.kept]);
    for b in candidates {
        if m == t.kept {
            break;
        }
        let keep = t.keeps_branchless(select::rank(b.power), &mut taken);
        keys[m] = b.flat;
        power[m] = b.power;
        m += keep as usize;
    }
    (m, t.value)
}

/// Runs `a` on a helper thread (std, when `parallel` and a helper is free
/// in time) while the caller runs `b`; in sequence otherwise.
fn join2(parallel: bool, a: impl FnOnce() + Send, b: impl FnOnce() + Send) {
    #[cfg(feature = "std")]
    if parallel {
        let (a, b) = (std::sync::Mutex::new(Some(a)), std::sync::Mutex::new(Some(b)));
        select::pool::run(2, |i| {
            if i == 0 {
                if let Some(b) = b.lock().unwrap_or_else(|e| e.into_inner()).take() {
                    b();
                }
            } else if let Some(a) = a.lock().unwrap_or_else(|e| e.into_inner()).take() {
                a();
            }
        });
        return;
    }
    let _ = parallel;
    a();
    b();
}

/// `(min, max)` of positive powers (`(f32::MAX, 0.0)` when empty); eight
/// independent lanes, so no long dependency chain (min and max of a set do
/// not depend on the visiting order).
fn min_max(power: &[f32]) -> (f32, f32) {
    let (mut lo, mut hi) = ([f32::MAX; 8], [0.0f32; 8]);
    let (chunks, rest) = power.as_chunks::<8>();
    for c in chunks {
        for i in 0..8 {
            lo[i] = lo[i].min(c[i]);
            hi[i] = hi[i].max(c[i]);
        }
    }
    for (i, &p) in rest.iter().enumerate() {
        lo[i] = lo[i].min(p);
        hi[i] = hi[i].max(p);
    }
    (lo.iter().fold(f32::MAX, |a, &b| a.min(b)), hi.iter().fold(0.0, |a, &b| a.max(b)))
}

/// Sets `rpc[i] = 1.0` for every kept voxel `keys[i]` (ascending) that holds
/// one of `detections` (voxel keys or outside markers); returns how many
/// detections hit a kept voxel. `rpc` has one spare slot at the end, which
/// the misses write. A bitmap over all voxels (`bits`, one spare zero word at
/// the end, left all zero) with per-word prefix counts (`rank`) turns each
/// lookup into one load, a popcount and one store, without branches.
fn mark_detections(keys: &[u32], detections: &[u32], bits: &mut [u64], rank: &mut [u32], rpc: &mut [f32]) -> usize {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if std::is_x86_feature_detected!("popcnt") {
        // SAFETY: the CPU supports POPCNT (checked just above), the only
        // requirement of this `#[target_feature]` function.
        return unsafe { mark_detections_popcnt(keys, detections, bits, rank, rpc) };
    }
    mark_detections_portable(keys, detections, bits, rank, rpc)
}

/// [`mark_detections`] compiled with the POPCNT instruction (same results).
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "popcnt")]
fn mark_detections_popcnt(
    keys: &[u32],
    detections: &[u32],
    bits: &mut [u64],
    rank: &mut [u32],
    rpc: &mut [f32],
) -> usize {
    mark_detections_portable(keys, detections, bits, rank, rpc)
}

#[inline(always)]
fn mark_detections_portable(
    keys: &[u32],
    detections: &[u32],
    bits: &mut [u64],
    rank: &mut [u32],
    rpc: &mut [f32],
) -> usize {
    let words = bits.len();
    if keys.is_empty() || words == 0 {
        return 0;
    }
    for &k in keys {
        bits[(k >> 6) as usize] |= 1 << (k & 63);
    }
    let mut sum = 0u32;
    for (r, &w) in rank.iter_mut().zip(bits.iter()) {
        *r = sum;
        sum += w.count_ones();
    }
    // Keys beyond the grid (outside markers) read the spare zero word.
    let spare = ((words - 1) * 64) as u32;
    let miss = keys.len().min(rpc.len() - 1);
    let mut hits = 0usize;
    for &d in detections {
        let d = d.min(spare);
        let (w, b) = ((d >> 6) as usize, d & 63);
        let word = bits[w];
        let hit = (word >> b) & 1 == 1;
        let i = (rank[w] + (word & ((1u64 << b) - 1)).count_ones()) as usize;
        rpc[if hit { i } else { miss }] = 1.0;
        hits += hit as usize;
    }
    for &k in keys {
        bits[(k >> 6) as usize] = 0;
    }
    hits
}

/// A frame's alignment into the newest frame plus the FOV and grid tests.
#[derive(Clone, Copy)]
struct Aligner {
    m: [[f32; 4]; 3],
    fov: Fov,
    grid: CartesianGrid,
}

impl Aligner {
    /// Voxel key of a point in its own frame, or an outside marker.
    #[inline(always)]
    fn key(&self, x: f32, y: f32, z: f32) -> u32 {
        let q = Transform { m: self.m }.apply([x, y, z]);
        let key = self.grid.key_or(q, OUTSIDE_GRID);
        if self.fov.contains(q) {
            key
        } else {
            OUTSIDE_FOV
        }
    }
}

/// Aligns points into `(key, power)` bins, keeping only those inside the FOV
/// and the grid (in order) and counting them per bucket into `counts`;
/// returns `(kept, [dropped_fov, dropped_grid])`. `out` must be at least as
/// long as the inputs. Dispatches to AVX2 code when the CPU has it (the same
/// IEEE operations in the same order, so the same bits).
#[allow(clippy::too_many_arguments)]
fn align_points(
    a: &Aligner,
    x: &[f32],
    y: &[f32],
    z: &[f32],
    p: &[f32],
    out: &mut [Bin],
    split: &KeySplit,
    counts: &mut [u32],
    spare: &mut [u32],
) -> (usize, [usize; 2]) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("popcnt") {
        // SAFETY: the CPU supports AVX-512F and POPCNT (checked just above),
        // the only requirement of this `#[target_feature]` function.
        return unsafe { align_points_avx512(a, x, y, z, p, out, split, counts, spare) };
    }
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("popcnt") {
        // SAFETY: the CPU supports AVX2 and POPCNT (checked just above), the
        // only requirement of this `#[target_feature]` function.
        return unsafe { align_points_avx2(a, x, y, z, p, out, split, counts, spare) };
    }
    let _ = spare;
    align_points_scalar(a, x, y, z, p, out, split, counts)
}

#[allow(clippy::too_many_arguments)]
fn align_points_scalar(
    a: &Aligner,
    x: &[f32],
    y: &[f32],
    z: &[f32],
    p: &[f32],
    out: &mut [Bin],
    split: &KeySplit,
    counts: &mut [u32],
) -> (usize, [usize; 2]) {
    let mut w = 0;
    let mut dropped = [0usize; 2];
    for (((&x, &y), &z), &p) in x.iter().zip(y).zip(z).zip(p).take(out.len()) {
        let k = a.key(x, y, z);
        dropped[0] += (k == OUTSIDE_FOV) as usize;
        dropped[1] += (k == OUTSIDE_GRID) as usize;
        if k < OUTSIDE_GRID {
            out[w] = Bin { flat: k, power: p };
            counts[split.bucket(k)] += 1;
            w += 1;
        }
    }
    (w, dropped)
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2,popcnt")]
#[allow(clippy::too_many_arguments)]
fn align_points_avx2(
    a: &Aligner,
    x: &[f32],
    y: &[f32],
    z: &[f32],
    p: &[f32],
    out: &mut [Bin],
    split: &KeySplit,
    counts: &mut [u32],
    spare: &mut [u32],
) -> (usize, [usize; 2]) {
    use core::arch::x86_64::*;
    let n = out.len().min(x.len()).min(y.len()).min(z.len()).min(p.len());
    let (x, y, z, p) = (&x[..n], &y[..n], &z[..n], &p[..n]);
    let c = avx2::Consts::new(a);
    let (xc, xr) = x.as_chunks::<8>();
    let (yc, _) = y.as_chunks::<8>();
    let (zc, _) = z.as_chunks::<8>();
    let (pc, _) = p.as_chunks::<8>();
    let (mut fov_out, mut grid_out) = (_mm256_setzero_si256(), _mm256_setzero_si256());
    let mut w = 0usize;
    for (((xv, yv), zv), pv) in xc.iter().zip(yc).zip(zc).zip(pc) {
        // SAFETY: each input chunk is 8 contiguous f32 (unaligned 32-byte loads).
        let (xv, yv, zv, pw) = unsafe {
            (
                _mm256_loadu_ps(xv.as_ptr()),
                _mm256_loadu_ps(yv.as_ptr()),
                _mm256_loadu_ps(zv.as_ptr()),
                _mm256_loadu_si256(pv.as_ptr().cast()),
            )
        };
        let k = c.key(xv, yv, zv);
        let (is_fov, is_grid) = (_mm256_cmpeq_epi32(k, c.outside_fov), _mm256_cmpeq_epi32(k, c.outside_grid));
        fov_out = _mm256_sub_epi32(fov_out, is_fov);
        grid_out = _mm256_sub_epi32(grid_out, is_grid);
        let outside = _mm256_movemask_ps(_mm256_castsi256_ps(_mm256_or_si256(is_fov, is_grid))) as usize;
        let inside = !outside & 0xff;
        // Left-pack the inside lanes, interleave (key, power), store 8 bins.
        let perm = _mm256_cvtepu8_epi32(_mm_cvtsi64_si128(select::PACK[inside] as i64));
        let (kp, pp) = (_mm256_permutevar8x32_epi32(k, perm), _mm256_permutevar8x32_epi32(pw, perm));
        let (lo, hi) = (_mm256_unpacklo_epi32(kp, pp), _mm256_unpackhi_epi32(kp, pp));
        // SAFETY: w never exceeds the number of points before this chunk and
        // the chunk ends at or before n <= out.len(), so out[w..w + 8] is in
        // bounds (64 bytes, unaligned stores). Lanes past the popcount are
        // overwritten later or lie beyond the returned count.
        unsafe {
            let dst = out.as_mut_ptr().add(w).cast::<__m256i>();
            _mm256_storeu_si256(dst, _mm256_permute2x128_si256::<0x20>(lo, hi));
            _mm256_storeu_si256(dst.add(1), _mm256_permute2x128_si256::<0x31>(lo, hi));
        }
        w += inside.count_ones() as usize;
    }
    let mut dropped = [avx2::sum_lanes(fov_out), avx2::sum_lanes(grid_out)];
    let done = n - xr.len();
    // Bucket counts of the kept points (the tail counts its own).
    select::count_buckets_split(split, &out[..w], counts, spare);
    let (kept, d) =
        align_points_scalar(a, &x[done..], &y[done..], &z[done..], &p[done..], &mut out[w..], split, counts);
    dropped[0] += d[0];
    dropped[1] += d[1];
    (w + kept, dropped)
}

/// [`align_points_avx2`] on 16 lanes with AVX-512F: the same kernel
/// ([`avx512::Consts::key`], the same IEEE operations in the same order), the
/// inside lanes left-packed with `vpcompressd` into registers.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx512f,popcnt")]
#[allow(clippy::too_many_arguments)]
fn align_points_avx512(
    a: &Aligner,
    x: &[f32],
    y: &[f32],
    z: &[f32],
    p: &[f32],
    out: &mut [Bin],
    split: &KeySplit,
    counts: &mut [u32],
    spare: &mut [u32],
) -> (usize, [usize; 2]) {
    use core::arch::x86_64::*;
    let n = out.len().min(x.len()).min(y.len()).min(z.len()).min(p.len());
    let (x, y, z, p) = (&x[..n], &y[..n], &z[..n], &p[..n]);
    let c = avx512::Consts::new(a);
    let (xc, xr) = x.as_chunks::<16>();
    let (yc, _) = y.as_chunks::<16>();
    let (zc, _) = z.as_chunks::<16>();
    let (pc, _) = p.as_chunks::<16>();
    // Bin i of the 16 packed keys / powers -> (key, power) pairs in order.
    let lo_idx = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let hi_idx = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    let (mut fov_out, mut grid_out) = (0usize, 0usize);
    let mut w = 0usize;
    for (((xv, yv), zv), pv) in xc.iter().zip(yc).zip(zc).zip(pc) {
        // SAFETY: each input chunk is 16 contiguous f32 (unaligned 64-byte loads).
        let (xv, yv, zv, pw) = unsafe {
            (
                _mm512_loadu_ps(xv.as_ptr()),
                _mm512_loadu_ps(yv.as_ptr()),
                _mm512_loadu_ps(zv.as_ptr()),
                _mm512_loadu_si512(pv.as_ptr().cast()),
            )
        };
        let k = c.key(xv, yv, zv);
        let is_fov = _mm512_cmpeq_epi32_mask(k, c.outside_fov);
        let is_grid = _mm512_cmpeq_epi32_mask(k, c.outside_grid);
        fov_out += is_fov.count_ones() as usize;
        grid_out += is_grid.count_ones() as usize;
        let inside = !(is_fov | is_grid);
        let (kp, pp) = (_mm512_maskz_compress_epi32(inside, k), _mm512_maskz_compress_epi32(inside, pw));
        // SAFETY: w never exceeds the number of points before this chunk and
        // the chunk ends at or before n <= out.len(), so out[w..w + 16] is in
        // bounds (128 bytes, unaligned stores). Lanes past the popcount are
        // overwritten later or lie beyond the returned count.
        unsafe {
            let dst = out.as_mut_ptr().add(w).cast::<__m512i>();
            _mm512_storeu_si512(dst, _mm512_permutex2var_epi32(kp, lo_idx, pp));
            _mm512_storeu_si512(dst.add(1), _mm512_permutex2var_epi32(kp, hi_idx, pp));
        }
        w += inside.count_ones() as usize;
    }
    let mut dropped = [fov_out, grid_out];
    let done = n - xr.len();
    // Bucket counts of the kept points (the tail counts its own).
    select::count_buckets_split(split, &out[..w], counts, spare);
    let (kept, d) =
        align_points_scalar(a, &x[done..], &y[done..], &z[done..], &p[done..], &mut out[w..], split, counts);
    dropped[0] += d[0];
    dropped[1] += d[1];
    (w + kept, dropped)
}

/// Aligns points into voxel keys (outside markers included).
fn align_keys(a: &Aligner, x: &[f32], y: &[f32], z: &[f32], out: &mut [u32]) {
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    if std::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2 (checked just above), the only
        // requirement of this `#[target_feature]` function.
        return unsafe { align_keys_avx2(a, x, y, z, out) };
    }
    align_keys_scalar(a, x, y, z, out)
}

#[cfg(all(feature = "std", target_arch = "x86_64"))]
#[target_feature(enable = "avx2")]
fn align_keys_avx2(a: &Aligner, x: &[f32], y: &[f32], z: &[f32], out: &mut [u32]) {
    use core::arch::x86_64::*;
    let n = out.len().min(x.len()).min(y.len()).min(z.len());
    let (x, y, z, out) = (&x[..n], &y[..n], &z[..n], &mut out[..n]);
    let c = avx2::Consts::new(a);
    let (xc, xr) = x.as_chunks::<8>();
    let (yc, _) = y.as_chunks::<8>();
    let (zc, _) = z.as_chunks::<8>();
    let (oc, orest) = out.as_chunks_mut::<8>();
    for (((xv, yv), zv), ov) in xc.iter().zip(yc).zip(zc).zip(oc.iter_mut()) {
        // SAFETY: each chunk is 8 contiguous 4-byte lanes (unaligned 32-byte load / store).
        unsafe {
            let k = c.key(_mm256_loadu_ps(xv.as_ptr()), _mm256_loadu_ps(yv.as_ptr()), _mm256_loadu_ps(zv.as_ptr()));
            _mm256_storeu_si256(ov.as_mut_ptr().cast::<__m256i>(), k);
        }
    }
    let done = n - xr.len();
    for (i, o) in orest.iter_mut().enumerate() {
        let j = done + i;
        *o = a.key(x[j], y[j], z[j]);
    }
}

/// The alignment kernel on 8 points at a time: the operations of
/// [`Aligner::key`] (`Transform::apply`, `CartesianGrid::key_or`,
/// `Fov::contains`) one for one, in the same order, so the same bits.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod avx2 {
    use super::{Aligner, OUTSIDE_FOV, OUTSIDE_GRID};
    use core::arch::x86_64::*;

    pub(super) struct Consts {
        m: [[__m256; 4]; 3],
        min: [__m256d; 3],
        extent: [__m256d; 3],
        dims: [__m256d; 3],
        dims_i: [__m256i; 3],
        dim_y: __m256i,
        dim_z: __m256i,
        r2_min: __m256,
        r2_max: __m256,
        tan_az_min: __m256,
        tan_az_max: __m256,
        tan_el_min: __m256,
        tan_el_max: __m256,
        el_min_below: bool,
        el_max_above: bool,
        pub(super) outside_fov: __m256i,
        pub(super) outside_grid: __m256i,
    }

    impl Consts {
        #[target_feature(enable = "avx2")]
        pub(super) fn new(a: &Aligner) -> Consts {
            let s = |v: f32| _mm256_set1_ps(v);
            let (g, f) = (&a.grid, &a.fov);
            Consts {
                m: a.m.map(|row| row.map(s)),
                min: g.min.map(|v| _mm256_set1_pd(v as f64)),
                extent: core::array::from_fn(|i| _mm256_set1_pd(g.max[i] as f64 - g.min[i] as f64)),
                dims: g.dims.map(|d| _mm256_set1_pd(d as f64)),
                dims_i: g.dims.map(|d| _mm256_set1_epi32(d as i32)),
                dim_y: _mm256_set1_epi32(g.dims[1] as i32),
                dim_z: _mm256_set1_epi32(g.dims[2] as i32),
                r2_min: s(f.r2_min),
                r2_max: s(f.r2_max),
                tan_az_min: s(f.tan_az_min),
                tan_az_max: s(f.tan_az_max),
                tan_el_min: s(f.tan_el_min),
                tan_el_max: s(f.tan_el_max),
                el_min_below: f.el_min_below,
                el_max_above: f.el_max_above,
                outside_fov: _mm256_set1_epi32(OUTSIDE_FOV as i32),
                outside_grid: _mm256_set1_epi32(OUTSIDE_GRID as i32),
            }
        }

        /// Keys of 8 points (same results as `Aligner::key` lane by lane).
        #[inline]
        #[target_feature(enable = "avx2")]
        pub(super) fn key(&self, x: __m256, y: __m256, z: __m256) -> __m256i {
            let (add, mul) = (_mm256_add_ps, _mm256_mul_ps);
            // Transform::apply: ((m0 x + m1 y) + m2 z) + m3.
            let q: [__m256; 3] = core::array::from_fn(|i| {
                let m = &self.m[i];
                add(add(add(mul(m[0], x), mul(m[1], y)), mul(m[2], z)), m[3])
            });
            // CartesianGrid::key_or: v = ((q - min) * dims) / extent in f64
            // (4 lanes per half); ok = v >= 0 & v < dims, tested as
            // 0 <= floor(v) < dims on the i32 lanes: the same for every v
            // (NaN and |v| >= 2^31 convert to i32::MIN, outside), and in
            // range floor(v) is `v as i32`.
            let mut ok = _mm256_set1_epi32(-1);
            let mut idx = [_mm256_setzero_si256(); 3];
            for i in 0..3 {
                let floor = |w: __m128| {
                    let t = _mm256_mul_pd(_mm256_sub_pd(_mm256_cvtps_pd(w), self.min[i]), self.dims[i]);
                    _mm256_cvttpd_epi32(_mm256_floor_pd(_mm256_div_pd(t, self.extent[i])))
                };
                let (lo, hi) = (_mm256_castps256_ps128(q[i]), _mm256_extractf128_ps::<1>(q[i]));
                let v = _mm256_set_m128i(floor(hi), floor(lo));
                let inside = _mm256_and_si256(
                    _mm256_cmpgt_epi32(v, _mm256_set1_epi32(-1)),
                    _mm256_cmpgt_epi32(self.dims_i[i], v),
                );
                ok = _mm256_and_si256(ok, inside);
                idx[i] = v;
            }
            let key = _mm256_add_epi32(
                _mm256_mullo_epi32(_mm256_add_epi32(_mm256_mullo_epi32(idx[0], self.dim_y), idx[1]), self.dim_z),
                idx[2],
            );
            let key = _mm256_castps_si256(_mm256_blendv_ps(
                _mm256_castsi256_ps(self.outside_grid),
                _mm256_castsi256_ps(key),
                _mm256_castsi256_ps(ok),
            ));
            // Fov::contains.
            let [x, y, z] = q;
            let rho2 = add(mul(x, x), mul(y, y));
            let r2 = add(rho2, mul(z, z));
            let z2 = mul(z, z);
            let zero = _mm256_setzero_ps();
            let and = _mm256_and_ps;
            let or = _mm256_or_ps;
            let range_ok = and(
                and(_mm256_cmp_ps::<_CMP_GE_OQ>(r2, self.r2_min), _mm256_cmp_ps::<_CMP_LE_OQ>(r2, self.r2_max)),
                _mm256_cmp_ps::<_CMP_GT_OQ>(x, zero),
            );
            let az_ok = and(
                _mm256_cmp_ps::<_CMP_GE_OQ>(y, mul(self.tan_az_min, x)),
                _mm256_cmp_ps::<_CMP_LE_OQ>(y, mul(self.tan_az_max, x)),
            );
            let lo2 = mul(mul(self.tan_el_min, self.tan_el_min), rho2);
            let z_up = _mm256_cmp_ps::<_CMP_GE_OQ>(z, zero);
            let lo_ok = if self.el_min_below {
                or(z_up, _mm256_cmp_ps::<_CMP_LE_OQ>(z2, lo2))
            } else {
                and(z_up, _mm256_cmp_ps::<_CMP_GE_OQ>(z2, lo2))
            };
            let hi2 = mul(mul(self.tan_el_max, self.tan_el_max), rho2);
            let z_down = _mm256_cmp_ps::<_CMP_LE_OQ>(z, zero);
            let hi_ok = if self.el_max_above {
                or(z_down, _mm256_cmp_ps::<_CMP_LE_OQ>(z2, hi2))
            } else {
                and(z_down, _mm256_cmp_ps::<_CMP_GE_OQ>(z2, hi2))
            };
            let inside = and(and(range_ok, az_ok), and(lo_ok, hi_ok));
            _mm256_castps_si256(_mm256_blendv_ps(
                _mm256_castsi256_ps(self.outside_fov),
                _mm256_castsi256_ps(key),
                inside,
            ))
        }
    }

    /// libm's `logf` (FreeBSD `e_logf.c`) on 8 lanes, the same f32
    /// operations in the same order, for normal positive finite inputs
    /// (`None` when a lane is not: zero, subnormal, negative, inf or NaN).
    /// `x = 1` needs no special case: the general formula gives `+0.0` too.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub(super) fn ln(x: __m256) -> Option<__m256> {
        // libm's constants, by their bits.
        const LN2_HI: f32 = f32::from_bits(0x3f31_7180);
        const LN2_LO: f32 = f32::from_bits(0x3717_f7d1);
        const LG1: f32 = f32::from_bits(0x3f2a_aaaa);
        const LG2: f32 = f32::from_bits(0x3ecc_ce13);
        const LG3: f32 = f32::from_bits(0x3e91_e9ee);
        const LG4: f32 = f32::from_bits(0x3e78_9e26);
        let s = _mm256_set1_ps;
        let (add, sub, mul) = (_mm256_add_ps, _mm256_sub_ps, _mm256_mul_ps);
        let ix = _mm256_castps_si256(x);
        // Normal: 0x0080_0000 <= bits < 0x7f80_0000 (as i32; negatives fail).
        let normal = _mm256_and_si256(
            _mm256_cmpgt_epi32(ix, _mm256_set1_epi32(0x007f_ffff)),
            _mm256_cmpgt_epi32(_mm256_set1_epi32(0x7f80_0000), ix),
        );
        if _mm256_movemask_ps(_mm256_castsi256_ps(normal)) != 0xff {
            return None;
        }
        // Reduce x into [sqrt(2)/2, sqrt(2)].
        let ix = _mm256_add_epi32(ix, _mm256_set1_epi32(0x3f80_0000 - 0x3f35_04f3));
        let k = _mm256_sub_epi32(_mm256_srli_epi32::<23>(ix), _mm256_set1_epi32(0x7f));
        let ix = _mm256_add_epi32(_mm256_and_si256(ix, _mm256_set1_epi32(0x007f_ffff)), _mm256_set1_epi32(0x3f35_04f3));
        let x = _mm256_castsi256_ps(ix);
        let f = sub(x, s(1.0));
        let sv = _mm256_div_ps(f, add(s(2.0), f));
        let z = mul(sv, sv);
        let w = mul(z, z);
        let t1 = mul(w, add(s(LG2), mul(w, s(LG4))));
        let t2 = mul(z, add(s(LG1), mul(w, s(LG3))));
        let r = add(t2, t1);
        let hfsq = mul(mul(s(0.5), f), f);
        let dk = _mm256_cvtepi32_ps(k);
        // s * (hfsq + r) + dk * LN2_LO - hfsq + f + dk * LN2_HI, left to right.
        let acc = add(mul(sv, add(hfsq, r)), mul(dk, s(LN2_LO)));
        Some(add(add(sub(acc, hfsq), f), mul(dk, s(LN2_HI))))
    }

    /// Sum of the 8 lanes (counts).
    #[target_feature(enable = "avx2")]
    pub(super) fn sum_lanes(v: __m256i) -> usize {
        let s = _mm_add_epi32(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b01_00_11_10>(s));
        let s = _mm_add_epi32(s, _mm_shuffle_epi32::<0b10_11_00_01>(s));
        _mm_cvtsi128_si32(s) as u32 as usize
    }
}

/// The alignment kernel on 16 points at a time with AVX-512F: the
/// operations of [`avx2::Consts::key`] one for one (comparisons give masks
/// instead of lane masks), so the same bits.
#[cfg(all(feature = "std", target_arch = "x86_64"))]
mod avx512 {
    use super::{Aligner, OUTSIDE_FOV, OUTSIDE_GRID};
    use core::arch::x86_64::*;

    pub(super) struct Consts {
        m: [[__m512; 4]; 3],
        min: [__m512d; 3],
        extent: [__m512d; 3],
        dims: [__m512d; 3],
        dim_y: __m512i,
        dim_z: __m512i,
        r2_min: __m512,
        r2_max: __m512,
        tan_az_min: __m512,
        tan_az_max: __m512,
        lo2_coef: __m512,
        hi2_coef: __m512,
        el_min_below: bool,
        el_max_above: bool,
        pub(super) outside_fov: __m512i,
        pub(super) outside_grid: __m512i,
    }

    impl Consts {
        #[target_feature(enable = "avx512f")]
        pub(super) fn new(a: &Aligner) -> Consts {
            let s = |v: f32| _mm512_set1_ps(v);
            let (g, f) = (&a.grid, &a.fov);
            Consts {
                m: a.m.map(|row| row.map(s)),
                min: g.min.map(|v| _mm512_set1_pd(v as f64)),
                extent: core::array::from_fn(|i| _mm512_set1_pd(g.max[i] as f64 - g.min[i] as f64)),
                dims: g.dims.map(|d| _mm512_set1_pd(d as f64)),
                dim_y: _mm512_set1_epi32(g.dims[1] as i32),
                dim_z: _mm512_set1_epi32(g.dims[2] as i32),
                r2_min: s(f.r2_min),
                r2_max: s(f.r2_max),
                tan_az_min: s(f.tan_az_min),
                tan_az_max: s(f.tan_az_max),
                // tan * tan, the first product of `lo2` / `hi2` (a constant).
                lo2_coef: s(f.tan_el_min * f.tan_el_min),
                hi2_coef: s(f.tan_el_max * f.tan_el_max),
                el_min_below: f.el_min_below,
                el_max_above: f.el_max_above,
                outside_fov: _mm512_set1_epi32(OUTSIDE_FOV as i32),
                outside_grid: _mm512_set1_epi32(OUTSIDE_GRID as i32),
            }
        }

        /// Keys of 16 points (same results as `Aligner::key` lane by lane).
        #[inline]
        #[target_feature(enable = "avx512f")]
        pub(super) fn key(&self, x: __m512, y: __m512, z: __m512) -> __m512i {
            let (add, mul) = (_mm512_add_ps, _mm512_mul_ps);
            // Transform::apply: ((m0 x + m1 y) + m2 z) + m3.
            let q: [__m512; 3] = core::array::from_fn(|i| {
                let m = &self.m[i];
                add(add(add(mul(m[0], x), mul(m[1], y)), mul(m[2], z)), m[3])
            });
            // CartesianGrid::key_or: v = ((q - min) * dims) / extent in f64
            // (8 lanes per half); ok = v >= 0 & v < dims.
            let mut ok: __mmask16 = 0xffff;
            let mut idx = [_mm512_setzero_si512(); 3];
            for i in 0..3 {
                let half = |w: __m256| {
                    let t = _mm512_mul_pd(_mm512_sub_pd(_mm512_cvtps_pd(w), self.min[i]), self.dims[i]);
                    let v = _mm512_div_pd(t, self.extent[i]);
                    let inside = _mm512_cmp_pd_mask::<_CMP_GE_OQ>(v, _mm512_setzero_pd())
                        & _mm512_cmp_pd_mask::<_CMP_LT_OQ>(v, self.dims[i]);
                    // In range (the only lanes kept) truncation equals `v as i32`.
                    (inside, _mm512_cvttpd_epi32(v))
                };
                let lo = half(_mm512_castps512_ps256(q[i]));
                let hi = half(_mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(_mm512_castps_pd(q[i]))));
                ok &= lo.0 as __mmask16 | (hi.0 as __mmask16) << 8;
                idx[i] = _mm512_inserti64x4::<1>(_mm512_castsi256_si512(lo.1), hi.1);
            }
            let key = _mm512_add_epi32(
                _mm512_mullo_epi32(_mm512_add_epi32(_mm512_mullo_epi32(idx[0], self.dim_y), idx[1]), self.dim_z),
                idx[2],
            );
            // Fov::contains.
            let [x, y, z] = q;
            let rho2 = add(mul(x, x), mul(y, y));
            let r2 = add(rho2, mul(z, z));
            let z2 = mul(z, z);
            let zero = _mm512_setzero_ps();
            let range_ok = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(r2, self.r2_min)
                & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(r2, self.r2_max)
                & _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, zero);
            let az_ok = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(y, mul(self.tan_az_min, x))
                & _mm512_cmp_ps_mask::<_CMP_LE_OQ>(y, mul(self.tan_az_max, x));
            let lo2 = mul(self.lo2_coef, rho2);
            let z_up = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(z, zero);
            let lo_ok = if self.el_min_below {
                z_up | _mm512_cmp_ps_mask::<_CMP_LE_OQ>(z2, lo2)
            } else {
                z_up & _mm512_cmp_ps_mask::<_CMP_GE_OQ>(z2, lo2)
            };
            let hi2 = mul(self.hi2_coef, rho2);
            let z_down = _mm512_cmp_ps_mask::<_CMP_LE_OQ>(z, zero);
            let hi_ok = if self.el_max_above {
                z_down | _mm512_cmp_ps_mask::<_CMP_LE_OQ>(z2, hi2)
            } else {
                z_down & _mm512_cmp_ps_mask::<_CMP_GE_OQ>(z2, hi2)
            };
            let inside = range_ok & az_ok & lo_ok & hi_ok;
            let key = _mm512_mask_blend_epi32(ok, self.outside_grid, key);
            _mm512_mask_blend_epi32(inside, self.outside_fov, key)
        }
    }
}

#[inline(always)]
fn align_keys_scalar(a: &Aligner, x: &[f32], y: &[f32], z: &[f32], out: &mut [u32]) {
    for (((&x, &y), &z), o) in x.iter().zip(y).zip(z).zip(out.iter_mut()) {
        *o = a.key(x, y, z);
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::arena::AlignedBuffer;
    use crate::radar::sensor::{AngleAxis, BinSpacing, RangeAxis, SensorGeometry};
    use proptest::prelude::*;
    use std::vec;
    use std::vec::Vec as StdVec;

    /// 36 x 3 x 3 bins: range centres 4.5, 5.5, ... m; angle centres -16.67, 0, +16.67 deg.
    fn small() -> PreprocessConfig {
        let axis = |lim: f32| AngleAxis { bins: 3, min_deg: -lim, max_deg: lim, spacing: BinSpacing::UniformAngle };
        let mut cfg = PreprocessConfig::tiny();
        cfg.sensor = SensorGeometry {
            range: RangeAxis { bins: 36, min_m: 4.0, max_m: 40.0 },
            elevation: axis(45.0),
            azimuth: axis(25.0),
        };
        cfg.q_percent = 2.0; // 6 points per frame; M = 2621 on the tiny grid
        cfg
    }

    fn with_pfa<R>(cfg: &PreprocessConfig, f: impl FnOnce(&mut Pfa<'_>) -> R) -> R {
        let plan = Pfa::plan(cfg).unwrap();
        let mut buf = vec![0u8; plan.bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut pfa = Pfa::new(cfg, &mut arena).unwrap();
        assert_eq!(arena.high_water(), plan.bytes(), "planned bytes == carved bytes");
        f(&mut pfa)
    }

    fn flat(cfg: &PreprocessConfig, r: usize, e: usize, a: usize) -> usize {
        (r * cfg.sensor.elevation.bins + e) * cfg.sensor.azimuth.bins + a
    }

    fn yaw(deg: f64, t: [f64; 3]) -> Pose {
        let h = deg.to_radians() / 2.0;
        Pose::from_translation_quaternion(t, [0.0, 0.0, h.sin(), h.cos()]).unwrap()
    }

    #[test]
    fn single_strong_bin_lands_in_its_voxel() {
        let cfg = small();
        let mut cube = vec![0.0f32; cfg.sensor.bins()];
        cube[flat(&cfg, 10, 1, 1)] = 100.0; // r = 14.5 m straight ahead -> (14.5, 0, 0)
        with_pfa(&cfg, |pfa| {
            pfa.push_frame(&cube, &Pose::IDENTITY).unwrap();
            let out = pfa.accumulate().unwrap();
            // x: (14.5 - 4) / 0.5625 = 18.67; y: 20 / 0.625 = 32; z: 20 / 0.9375 = 21.33.
            assert_eq!(out.voxel_index, &[[18, 32, 21]]);
            assert_eq!(out.intensity, &[1.0]);
            assert_eq!(out.power, &[100.0]);
            assert_eq!(out.stats.voxels, 1);
            assert_eq!(out.stats.points_per_frame.as_slice(), &[1]);
        });
    }

    #[test]
    fn paper_boresight_column_lands_above_its_voxel_edge() {
        // Azimuth bin 88 of the paper sensor is centred at exactly 0 rad, so
        // its points have y = 0: the edge between y-voxels 74 and 75 of the
        // paper grid (-20 + 75 * 40 / 150). The exact rule puts them in 75;
        // dividing by the f32 voxel size (0.26666668 > 4/15) gave 74.
        let cfg = PreprocessConfig::paper();
        let s = cfg.sensor;
        assert_eq!(s.azimuth.centre_rad(88), 0.0);
        let mut cube = vec![0.0f32; s.bins()];
        let mut placed = 0usize;
        for r in (0..s.range.bins).step_by(5) {
            for e in (0..s.elevation.bins).step_by(3) {
                placed += 1;
                cube[flat(&cfg, r, e, 88)] = placed as f32;
                // The neighbour column (y < 0), off the edge.
                cube[flat(&cfg, r, e, 87)] = 0.5 * placed as f32;
            }
        }
        with_pfa(&cfg, |pfa| {
            pfa.push_frame(&cube, &Pose::IDENTITY).unwrap();
            let slot = *pfa.ring.back().unwrap();
            let at = slot.region * pfa.kept.len();
            assert_eq!(slot.points, 2 * placed);
            // The independent rule (integer floor) on the ring's own points.
            let (grid, fov) = (cfg.grid, cfg.sensor.fov());
            let mut want: StdVec<[u32; 3]> = StdVec::new();
            let mut on_edge = 0;
            for i in at..at + slot.points {
                let q = [pfa.xs[i], pfa.ys[i], pfa.zs[i]];
                on_edge += usize::from(q[1] == 0.0);
                let idx: Option<StdVec<u32>> = (0..3)
                    .map(|a| crate::radar::sensor::tests::exact_index(q[a], grid.min[a], grid.max[a], grid.dims[a]))
                    .collect();
                if let (true, Some(v)) = (fov.contains_reference(q), idx) {
                    want.push([v[0], v[1], v[2]]);
                }
            }
            assert_eq!(on_edge, placed, "the bin-88 column is exactly y = 0");
            want.sort_by_key(|v| grid.flat(*v));
            want.dedup();
            let out = pfa.accumulate().unwrap();
            assert_eq!(out.voxel_index, want.as_slice());
            // y = 0 is voxel 75; bin 87 (y < 0) lies below it.
            let column = out.voxel_index.iter().filter(|v| v[1] == 75).count();
            assert!(column > 100, "{column} boresight voxels");
            assert!(out.voxel_index.iter().all(|v| v[1] <= 75));
        });
    }

    #[test]
    fn pose_shift_moves_past_points_by_whole_voxels() {
        let cfg = small();
        let mut cube = vec![0.0f32; cfg.sensor.bins()];
        cube[flat(&cfg, 10, 1, 1)] = 100.0;
        with_pfa(&cfg, |pfa| {
            pfa.push_frame(&cube, &Pose::IDENTITY).unwrap();
            // 1.125 m forward = 2 voxels of 0.5625 m: the old return is now 2 voxels closer.
            pfa.push_frame(&cube, &Pose::from_translation([1.125, 0.0, 0.0])).unwrap();
            let out = pfa.accumulate().unwrap();
            assert_eq!(out.voxel_index, &[[16, 32, 21], [18, 32, 21]]);
            assert_eq!(out.power, &[100.0, 100.0]);
        });
    }

    #[test]
    fn fov_filter_drops_exactly_the_points_outside() {
        let cfg = small();
        let mut cube = vec![0.0f32; cfg.sensor.bins()];
        for a in 0..3 {
            cube[flat(&cfg, 10, 1, a)] = 10.0 + a as f32;
        }
        with_pfa(&cfg, |pfa| {
            pfa.push_frame(&cube, &Pose::IDENTITY).unwrap();
            // Turned 20 deg left: past azimuths -16.7, 0, 16.7 become -36.7 (out), -20, -3.3.
            pfa.push_frame(&vec![0.0; cube.len()], &yaw(20.0, [0.0; 3])).unwrap();
            let out = pfa.accumulate().unwrap();
            assert_eq!(out.stats.dropped_fov, 1);
            assert_eq!(out.stats.dropped_grid, 0);
            assert_eq!(out.voxel_index.len(), 2);
            let mut powers = out.power.to_vec();
            powers.sort_by(f32::total_cmp);
            assert_eq!(powers, vec![11.0, 12.0]);
        });
    }

    #[test]
    fn top_q_keeps_lowest_flat_indices_on_ties() {
        let cfg = small();
        let cube = vec![1.0f32; cfg.sensor.bins()]; // 324 equal bins, 6 kept
        with_pfa(&cfg, |pfa| {
            let s = pfa.push_frame(&cube, &Pose::IDENTITY).unwrap();
            assert_eq!(s.points, 6);
            let out = pfa.accumulate().unwrap();
            // Flat 0..6 = range bin 0 (r = 4.5 m), (e, a) = (0, 0)..(1, 2). The three at
            // el = -30 deg have x = 4.5 cos(30) cos(az) < 4 m: outside the grid. The three
            // at el = 0 stay, all in the first x slab (x < 4.5625 m).
            assert_eq!(out.stats.points_per_frame.as_slice(), &[6]);
            assert_eq!((out.stats.dropped_fov, out.stats.dropped_grid), (0, 3));
            assert_eq!(out.voxel_index.len(), 3);
            assert!(out.voxel_index.iter().all(|v| v[0] == 0 && v[2] == 21));
        });
    }

    #[test]
    fn same_point_over_k_frames_sums_k_times() {
        let cfg = small();
        let mut cube = vec![0.0f32; cfg.sensor.bins()];
        cube[flat(&cfg, 20, 1, 1)] = 3.0;
        cube[flat(&cfg, 5, 1, 1)] = 1.0;
        with_pfa(&cfg, |pfa| {
            for _ in 0..7 {
                pfa.push_frame(&cube, &Pose::IDENTITY).unwrap();
            }
            let out = pfa.accumulate().unwrap();
            assert_eq!(out.stats.frames, 5);
            assert_eq!(out.power, &[5.0, 15.0]);
            // ln-min-max: the weaker voxel is 0, the stronger 1.
            assert_eq!(out.intensity, &[0.0, 1.0]);
        });
    }

    #[test]
    fn detections_mark_kept_voxels_and_count_the_rest() {
        let cfg = small();
        let mut cube = vec![0.0f32; cfg.sensor.bins()];
        let strong = flat(&cfg, 10, 1, 1);
        cube[strong] = 100.0;
        with_pfa(&cfg, |pfa| {
            let far = flat(&cfg, 30, 1, 1) as u32; // a detection where nothing was kept
            pfa.push_frame_with_detections(&cube, &Pose::IDENTITY, &[strong as u32, far]).unwrap();
            let out = pfa.accumulate().unwrap();
            assert_eq!(out.rpc, &[1.0]);
            assert_eq!((out.stats.detections, out.stats.detections_dropped), (2, 1));
        });
    }

    #[test]
    fn all_zero_cubes_give_an_empty_input() {
        let cfg = small();
        let cube = vec![0.0f32; cfg.sensor.bins()];
        with_pfa(&cfg, |pfa| {
            for threads in [1, 2] {
                pfa.set_threads(threads);
                pfa.push_frame_with_detections(&cube, &Pose::IDENTITY, &[3, 7]).unwrap();
                let out = pfa.accumulate().unwrap();
                assert!(out.voxel_index.is_empty() && out.intensity.is_empty() && out.rpc.is_empty());
                assert_eq!((out.stats.voxels, out.stats.nonempty_voxels), (0, 0));
                assert_eq!(out.stats.detections, out.stats.detections_dropped);
            }
        });
    }

    #[test]
    fn bad_input_is_typed_and_leaves_the_ring_alone() {
        let cfg = small();
        let good = vec![1.0f32; cfg.sensor.bins()];
        with_pfa(&cfg, |pfa| {
            assert!(matches!(pfa.accumulate(), Err(Error::NoFrames)));
            let e = pfa.push_frame(&good[1..], &Pose::IDENTITY).unwrap_err();
            assert_eq!(e, Error::ShapeMismatch { what: "cube", expected: 324, got: 323 });
            let mut bad = good.clone();
            bad[17] = f32::NAN;
            assert!(matches!(pfa.push_frame(&bad, &Pose::IDENTITY), Err(Error::BadValue { index: 17, .. })));
            let mut pose = Pose::IDENTITY;
            pose.translation[1] = f64::NAN;
            assert!(matches!(pfa.push_frame(&good, &pose), Err(Error::BadPose { .. })));
            let e = pfa.push_frame_with_detections(&good, &Pose::IDENTITY, &[400]).unwrap_err();
            assert!(matches!(e, Error::OutOfRange { what: "detections", index: 0, .. }));
            assert_eq!(pfa.frames(), 0);
        });
    }

    #[test]
    fn arena_too_small_is_an_error() {
        let cfg = small();
        let plan = Pfa::plan(&cfg).unwrap();
        let mut buf = AlignedBuffer::<4096>::new();
        let mut arena = Arena::new(&mut buf.0);
        assert!(plan.bytes() > 4096);
        match Pfa::new(&cfg, &mut arena) {
            Err(Error::ArenaTooSmall { got, .. }) => assert_eq!(got, 4096),
            other => panic!("expected ArenaTooSmall, got {:?}", other.err()),
        }
    }

    type Snapshot = (StdVec<[u32; 3]>, StdVec<u32>, StdVec<u32>, StdVec<u32>);

    fn snapshot(out: &StageInput<'_>) -> Snapshot {
        (
            out.voxel_index.to_vec(),
            out.power.iter().map(|v| v.to_bits()).collect(),
            out.intensity.iter().map(|v| v.to_bits()).collect(),
            out.rpc.iter().map(|v| v.to_bits()).collect(),
        )
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        /// The incremental ring gives the same bits as re-filtering the last K cubes.
        #[test]
        fn ring_equals_recompute(seed in 0u64..1000, frames in 1usize..12, k in 1usize..6) {
            let mut cfg = PreprocessConfig::tiny();
            cfg.frames = k;
            let n = cfg.sensor.bins();
            let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
            let mut next = move || { x ^= x << 13; x ^= x >> 7; x ^= x << 17; (x >> 11) as f64 / (1u64 << 53) as f64 };
            let mut cubes = StdVec::new();
            let mut poses = StdVec::new();
            for i in 0..frames {
                cubes.push((0..n).map(|_| (-libm::log(next().max(1e-12))) as f32).collect::<StdVec<f32>>());
                poses.push(yaw(next() * 6.0 - 3.0, [i as f64 * 0.8 + next(), next() - 0.5, next() * 0.2]));
            }
            let plan = Pfa::plan(&cfg).unwrap();
            let mut buf_a = vec![0u8; plan.bytes_unaligned()];
            let mut buf_b = vec![0u8; plan.bytes_unaligned()];
            let mut arena_a = Arena::new(&mut buf_a);
            let mut arena_b = Arena::new(&mut buf_b);
            let mut ring = Pfa::new(&cfg, &mut arena_a).unwrap();
            let mut fresh = Pfa::new(&cfg, &mut arena_b).unwrap();
            fresh.set_threads(2);
            for (c, p) in cubes.iter().zip(&poses) {
                ring.push_frame(c, p).unwrap();
            }
            let a = snapshot(&ring.accumulate().unwrap());
            let refs: StdVec<&[f32]> = cubes.iter().map(|c| c.as_slice()).collect();
            let b = snapshot(&fresh.recompute(&refs, &poses).unwrap());
            prop_assert!(!a.0.is_empty());
            prop_assert_eq!(a, b);
        }
    }

    /// The straightforward algorithm (the contract of docs/preprocessing.md):
    /// per-point transform, FOV and grid tests, a stable sort by key, run-length
    /// sums, top M by sorting, log min-max, binary-searched detections.
    fn reference(pfa: &Pfa<'_>) -> (Snapshot, [usize; 6]) {
        let newest = *pfa.ring.back().unwrap();
        let (grid, fov) = (pfa.cfg.grid, pfa.cfg.sensor.fov());
        let (p, d) = (pfa.kept.len(), pfa.detected.len());
        let (mut pairs, mut dropped_fov, mut dropped_grid) = (StdVec::new(), 0, 0);
        let transform = |slot: &Slot| (slot.region != newest.region).then(|| Pose::relative(&newest.pose, &slot.pose));
        for slot in pfa.ring.iter() {
            let t = transform(slot).unwrap_or(Transform::IDENTITY);
            for i in slot.region * p..slot.region * p + slot.points {
                let q = t.apply([pfa.xs[i], pfa.ys[i], pfa.zs[i]]);
                if !fov.contains_reference(q) {
                    dropped_fov += 1;
                } else if let Some(v) = grid.voxel_of(q) {
                    pairs.push(Bin { flat: grid.flat(v), power: pfa.ps[i] });
                } else {
                    dropped_grid += 1;
                }
            }
        }
        pairs.sort_by_key(|b| b.flat);
        let mut sums: StdVec<Bin> = StdVec::new();
        for b in pairs {
            match sums.last_mut() {
                Some(last) if last.flat == b.flat => last.power = (last.power + b.power).min(f32::MAX),
                _ => sums.push(b),
            }
        }
        let unique = sums.len();
        let mut order = sums.clone();
        order.sort_by(|a, b| b.power.total_cmp(&a.power).then(a.flat.cmp(&b.flat)));
        let mut kept: StdVec<Bin> = order.into_iter().take(pfa.keys.len()).filter(|b| b.power > 0.0).collect();
        kept.sort_by_key(|b| b.flat);
        let lo = kept.iter().fold(f32::MAX, |a, b| a.min(b.power));
        let hi = kept.iter().fold(0.0f32, |a, b| a.max(b.power));
        let (ln_lo, ln_hi) = (math::ln(lo), math::ln(hi));
        let intensity: StdVec<u32> = kept
            .iter()
            .map(|b| if hi > lo { (math::ln(b.power) - ln_lo) / (ln_hi - ln_lo) } else { 1.0 }.to_bits())
            .collect();
        let keys: StdVec<u32> = kept.iter().map(|b| b.flat).collect();
        let mut rpc = vec![0.0f32; kept.len()];
        let (mut detections, mut det_dropped) = (0, 0);
        for slot in pfa.ring.iter() {
            let t = transform(slot);
            for i in slot.region * d..slot.region * d + slot.detections {
                detections += 1;
                let q = [pfa.det_x[i], pfa.det_y[i], pfa.det_z[i]];
                let xyz = t.map_or(q, |t| t.apply(q));
                let hit = if fov.contains_reference(xyz) { grid.voxel_of(xyz) } else { None }
                    .and_then(|v| keys.binary_search(&grid.flat(v)).ok());
                match hit {
                    Some(j) => rpc[j] = 1.0,
                    None => det_dropped += 1,
                }
            }
        }
        let snap = (
            keys.iter().map(|&k| grid.unflat(k)).collect(),
            kept.iter().map(|b| b.power.to_bits()).collect(),
            intensity,
            rpc.iter().map(|v| v.to_bits()).collect(),
        );
        (snap, [dropped_fov, dropped_grid, unique, kept.len(), detections, det_dropped])
    }

    fn counts(s: &PfaStats) -> [usize; 6] {
        [s.dropped_fov, s.dropped_grid, s.nonempty_voxels, s.voxels, s.detections, s.detections_dropped]
    }

    /// Spherical-to-Cartesian from the geometry directly (f32 products in the
    /// documented order), for the ring points stored by `commit`.
    #[test]
    fn ring_points_are_the_documented_bin_centres() {
        let cfg = PreprocessConfig::tiny();
        let s = cfg.sensor;
        let cube: StdVec<f32> = (0..s.bins()).map(|i| ((i * 7919) % 1009) as f32 + 1.0).collect();
        with_pfa(&cfg, |pfa| {
            pfa.push_frame_with_detections(&cube, &Pose::IDENTITY, &[0, 5, s.bins() as u32 - 1]).unwrap();
            let (p, slot) = (pfa.kept.len(), *pfa.ring.back().unwrap());
            let centre = |flat: usize| {
                let (r, e, a) = s.unflatten(flat);
                let range = s.range.centre(r) as f32;
                let (el, az) = (s.elevation.centre_rad(e), s.azimuth.centre_rad(a));
                let rc = range * math::f64::cos(el) as f32;
                [rc * math::f64::cos(az) as f32, rc * math::f64::sin(az) as f32, range * math::f64::sin(el) as f32]
            };
            for (i, b) in pfa.kept[..slot.points].iter().enumerate() {
                let j = slot.region * p + i;
                let got = [pfa.xs[j], pfa.ys[j], pfa.zs[j]].map(f32::to_bits);
                assert_eq!(got, centre(b.flat as usize).map(f32::to_bits), "bin {}", b.flat);
            }
            let d = pfa.detected.len();
            for (i, flat) in [0usize, 5, s.bins() - 1].into_iter().enumerate() {
                let j = slot.region * d + i;
                let got = [pfa.det_x[j], pfa.det_y[j], pfa.det_z[j]].map(f32::to_bits);
                assert_eq!(got, centre(flat).map(f32::to_bits));
            }
        });
    }

    /// The POPCNT build of `mark_detections` equals the portable one.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[test]
    fn mark_detections_paths_agree() {
        if !std::is_x86_feature_detected!("popcnt") {
            crate::kernels::report_not_run("mark_detections_paths_agree", "popcnt");
            return;
        }
        let keys: StdVec<u32> = (0..3000u32).map(|i| i * 7 + (i % 5)).collect();
        let dets: StdVec<u32> = (0..5000u32).map(|i| (i * 13) % 23_000).chain([OUTSIDE_FOV, OUTSIDE_GRID]).collect();
        let words = 23_000usize.div_ceil(64) + 1;
        let run = |popcnt: bool| {
            let (mut bits, mut rank, mut rpc) = (vec![0u64; words], vec![0u32; words], vec![0.0f32; keys.len() + 1]);
            let hits = if popcnt {
                // SAFETY (test): POPCNT checked above.
                unsafe { mark_detections_popcnt(&keys, &dets, &mut bits, &mut rank, &mut rpc) }
            } else {
                mark_detections_portable(&keys, &dets, &mut bits, &mut rank, &mut rpc)
            };
            assert!(bits.iter().all(|&w| w == 0));
            (hits, rpc.iter().map(|v| v.to_bits()).collect::<StdVec<_>>())
        };
        let want = run(false);
        assert!(want.0 > 0);
        assert_eq!(run(true), want);
    }

    /// The AVX-512 bin -> xyz kernel of `commit` gives the scalar bits for
    /// every bin of several sensors (A = 2, 3, 177) in random order.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[test]
    fn simd_bin_centres_match_scalar() {
        if !std::is_x86_feature_detected!("avx512f") {
            crate::kernels::report_not_run("simd_bin_centres_match_scalar", "avx512f");
            return;
        }
        for a_bins in [2usize, 3, 177] {
            let mut cfg = PreprocessConfig::tiny();
            cfg.sensor.azimuth.bins = a_bins;
            with_pfa(&cfg, |pfa| {
                let t = &pfa.tables;
                let n = cfg.sensor.bins();
                let bins: StdVec<Bin> =
                    (0..n + 13).map(|i| Bin { flat: ((i * 7919 + 3) % n) as u32, power: i as f32 + 0.25 }).collect();
                let (mut x, mut y, mut z, mut p) =
                    (vec![0.0f32; n + 13], vec![0.0; n + 13], vec![0.0; n + 13], vec![0.0; n + 13]);
                // SAFETY (test): AVX-512F checked above.
                let done = unsafe { t.to_xyz_avx512(&bins, &mut x, &mut y, &mut z, &mut p) };
                assert_eq!(done, (n + 13) / 16 * 16);
                for (i, b) in bins[..done].iter().enumerate() {
                    let (re, a) = t.div_a.div_rem(b.flat);
                    let (re, a) = (re as usize, a as usize);
                    let want = [t.r_cos_el[re] * t.cos_az[a], t.r_cos_el[re] * t.sin_az[a], t.r_sin_el[re], b.power];
                    assert_eq!(
                        [x[i], y[i], z[i], p[i]].map(f32::to_bits),
                        want.map(f32::to_bits),
                        "A {a_bins} bin {}",
                        b.flat
                    );
                }
            });
        }
    }

    /// The vectorised `ln` gives libm's bits on every normal positive float
    /// tried (a stride over all of them plus the edges), and the intensity
    /// kernel falls back to the scalar code on the other inputs.
    #[cfg(all(feature = "std", target_arch = "x86_64"))]
    #[test]
    fn simd_intensity_matches_scalar() {
        if !std::is_x86_feature_detected!("avx2") {
            crate::kernels::report_not_run("simd_intensity_matches_scalar", "avx2");
            return;
        }
        let mut xs: StdVec<f32> = (0x0080_0000u32..0x7f80_0000).step_by(257).map(f32::from_bits).collect();
        xs.extend([1.0, f32::MIN_POSITIVE, f32::MAX, 0.5, 2.0, core::f32::consts::SQRT_2, 0.70710677]);
        xs.extend((0..64).map(|i| f32::from_bits(0x3f35_04f3 + i - 32)));
        for chunk in xs.chunks(8) {
            let mut v = [1.0f32; 8];
            v[..chunk.len()].copy_from_slice(chunk);
            // SAFETY (test): AVX2 checked above; 8 f32 loads / stores.
            let got = unsafe {
                let l = avx2::ln(core::arch::x86_64::_mm256_loadu_ps(v.as_ptr())).unwrap();
                let mut o = [0.0f32; 8];
                core::arch::x86_64::_mm256_storeu_ps(o.as_mut_ptr(), l);
                o
            };
            for (g, x) in got.iter().zip(v) {
                assert_eq!(g.to_bits(), math::ln(x).to_bits(), "ln({x:e})");
            }
        }
        let div = DivU32::new(7);
        let norm = Norm { grid_z: div, grid_y: div, ln_lo: math::ln(0.25), ln_hi: math::ln(9.0e6), spread: true };
        let mut power: StdVec<f32> = xs.iter().copied().step_by(97).collect();
        power.extend([0.0, 1e-40, -1.0, f32::INFINITY, f32::NAN, 3.0, 4.0, 5.0, 6.0]);
        let mut want = vec![0.0f32; power.len()];
        norm.intensity_scalar(&power, &mut want);
        let mut got = vec![0.0f32; power.len()];
        // SAFETY (test): AVX2 checked above.
        unsafe { norm.intensity_avx2(&power, &mut got) };
        assert_eq!(
            got.iter().map(|v| v.to_bits()).collect::<StdVec<_>>(),
            want.iter().map(|v| v.to_bits()).collect::<StdVec<_>>()
        );
    }

    /// The vectorised alignment kernels give the scalar kernel's keys, drops and
    /// counts, on random points around (and exactly on) the FOV and grid edges.
    #[test]
    fn alignment_kernels_agree() {
        let mut x = 7u64;
        let mut next = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64
        };
        for case in 0..40 {
            let mut cfg = if case % 8 < 6 { PreprocessConfig::paper() } else { PreprocessConfig::tiny() };
            if case % 2 == 1 {
                cfg.sensor.elevation.min_deg = 5.0 + 10.0 * next() as f32;
                cfg.sensor.elevation.max_deg = 40.0;
            }
            if case % 4 == 2 {
                cfg.sensor.elevation.min_deg = -60.0;
                cfg.sensor.elevation.max_deg = -10.0;
            }
            let (grid, fov) = (cfg.grid, cfg.sensor.fov());
            let pose = yaw(next() * 40.0 - 20.0, [next() * 4.0 - 2.0, next() - 0.5, next() - 0.5]);
            // Every third case unmoved, so that the edge points below stay on their edges.
            let m = if case % 3 == 0 { Transform::IDENTITY.m } else { Pose::relative(&Pose::IDENTITY, &pose).m };
            let align = Aligner { m, fov, grid };
            let n = 1 + (next() * 3000.0) as usize;
            let mut pts: StdVec<[f32; 3]> = (0..n)
                .map(|_| [(next() * 48.0 - 4.0) as f32, (next() * 50.0 - 25.0) as f32, (next() * 40.0 - 25.0) as f32])
                .collect();
            // Exact edges: grid corners and voxel boundaries.
            for (i, p) in pts.iter_mut().enumerate().take(n / 10) {
                *p = [grid.min[0] + (i % 3) as f32 * 0.24, grid.max[1], grid.min[2] + 0.3 * (i % 2) as f32];
            }
            // The f32 nearest to voxel edges of every axis (exact where the
            // edge is an f32, e.g. y = 0 on the paper grid), one axis at a time
            // or all three.
            for (i, p) in pts.iter_mut().enumerate().skip(n / 10).take(n / 4) {
                let edge = |a: usize| {
                    let (lo, hi, d) = (grid.min[a] as f64, grid.max[a] as f64, grid.dims[a]);
                    let k = (i * (2 * a + 7) + case) % (d + 1);
                    (lo + k as f64 * (hi - lo) / d as f64) as f32
                };
                match i % 4 {
                    3 => *p = core::array::from_fn(edge),
                    a => p[a] = edge(a),
                }
            }
            // Non-finite, huge and subnormal coordinates on the last points
            // (a valid sensor never makes them, but every kernel must still
            // give the scalar answer: outside, or the same voxel).
            let odd = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30, 3e38, -3e38, 1e-40, -0.0];
            let tail = (n / 3).min(27);
            for (j, p) in pts.iter_mut().rev().take(tail).enumerate() {
                p[j % 3] = odd[j % odd.len()];
            }
            let (xs, ys, zs): (StdVec<f32>, StdVec<f32>, StdVec<f32>) = (
                pts.iter().map(|p| p[0]).collect(),
                pts.iter().map(|p| p[1]).collect(),
                pts.iter().map(|p| p[2]).collect(),
            );
            let ps: StdVec<f32> = (0..n).map(|i| i as f32 + 0.5).collect();
            let split = KeySplit::new(grid.voxels());
            type Kernel<'k> = &'k dyn Fn(&mut [Bin], &mut [u32]) -> (usize, [usize; 2]);
            let run = |f: Kernel<'_>| {
                let (mut out, mut counts) = (vec![Bin::default(); n], vec![0u32; split.buckets + 1]);
                let (kept, dropped) = f(&mut out, &mut counts);
                out.truncate(kept);
                (out, counts, dropped)
            };
            let scalar = run(&|o, c| align_points_scalar(&align, &xs, &ys, &zs, &ps, o, &split, c));
            // The scalar kernel is the documented per-point computation.
            let want: StdVec<Bin> = (0..n)
                .filter_map(|i| {
                    let q = Transform { m: align.m }.apply(pts[i]);
                    fov.contains_reference(q)
                        .then(|| grid.voxel_of(q))
                        .flatten()
                        .map(|v| Bin { flat: grid.flat(v), power: ps[i] })
                })
                .collect();
            assert_eq!(scalar.0, want, "case {case}");
            let mut keys = vec![0u32; n];
            align_keys(&align, &xs, &ys, &zs, &mut keys);
            let valid: StdVec<u32> = keys.iter().copied().filter(|&k| k < OUTSIDE_GRID).collect();
            assert_eq!(valid, want.iter().map(|b| b.flat).collect::<StdVec<_>>());
            #[cfg(target_arch = "x86_64")]
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("popcnt") {
                let spare = vec![7u32; 3 * (split.buckets + 1)];
                let avx2 = run(&|o, c| unsafe {
                    align_points_avx2(&align, &xs, &ys, &zs, &ps, o, &split, c, &mut spare.clone())
                });
                assert_eq!(avx2, scalar, "case {case}");
                let mut k2 = vec![0u32; n];
                unsafe { align_keys_avx2(&align, &xs, &ys, &zs, &mut k2) };
                assert_eq!(k2, keys);
            } else {
                crate::kernels::report_not_run("alignment_kernels_agree", "avx2 alignment");
            }
            #[cfg(target_arch = "x86_64")]
            if std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("popcnt") {
                let spare = vec![7u32; 3 * (split.buckets + 1)];
                let avx512 = run(&|o, c| unsafe {
                    align_points_avx512(&align, &xs, &ys, &zs, &ps, o, &split, c, &mut spare.clone())
                });
                assert_eq!(avx512, scalar, "case {case}");
            } else {
                crate::kernels::report_not_run("alignment_kernels_agree", "avx512 alignment");
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(40))]
        /// The accumulator equals the straightforward reference bit for bit, on
        /// random sensors, grids, FOVs, cubes (with ties and zeros), poses,
        /// detections and thread counts.
        #[test]
        fn accumulate_equals_reference(seed in 0u64..100_000, frames in 1usize..9, k in 1usize..6,
                                       threads in 1usize..4, levels in 2u32..400, q in 1u32..8,
                                       grid_scale in 1usize..4, el_case in 0usize..3, cfar in proptest::bool::ANY) {
            let mut cfg = PreprocessConfig::tiny();
            cfg.frames = k;
            cfg.q_percent = q as f32;
            cfg.grid.dims = [20 * grid_scale + 3, 17 * grid_scale, 9 * grid_scale + 1];
            match el_case {
                1 => (cfg.sensor.elevation.min_deg, cfg.sensor.elevation.max_deg) = (5.0, 40.0),
                2 => (cfg.sensor.elevation.min_deg, cfg.sensor.elevation.max_deg) = (-50.0, -5.0),
                _ => {}
            }
            let n = cfg.sensor.bins();
            let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
            let mut next = move || { x ^= x << 13; x ^= x >> 7; x ^= x << 17; x };
            let plan = Pfa::plan(&cfg).unwrap();
            let mut buf = vec![0u8; plan.bytes_unaligned()];
            let mut arena = Arena::new(&mut buf);
            let mut pfa = Pfa::new(&cfg, &mut arena).unwrap();
            pfa.set_threads(threads);
            // Detections kept per pushed frame, to check what the ring stored.
            let mut kept_dets: StdVec<usize> = StdVec::new();
            for i in 0..frames {
                // Power scale jumps between frames, so the summation's digit
                // guess (from the previous accumulation) is sometimes too high.
                let scale = [1.0f32, 1e-3, 1e3][(next() % 3) as usize];
                let cube: StdVec<f32> = (0..n).map(|_| {
                    let v = next() % levels as u64;
                    if v < levels as u64 / 4 { 0.0 } else { v as f32 * 0.5 * scale }
                }).collect();
                let u = |v: u64| (v % 10_000) as f64 / 10_000.0;
                let pose = yaw(u(next()) * 10.0 - 5.0, [i as f64 * 0.9 + u(next()), u(next()) - 0.5, u(next()) * 0.3]);
                let fs = if cfar {
                    pfa.push_frame(&cube, &pose).unwrap()
                } else {
                    let dets: StdVec<u32> = (0..(next() % 300)).map(|_| (next() % n as u64) as u32).collect();
                    pfa.push_frame_with_detections(&cube, &pose, &dets).unwrap()
                };
                kept_dets.push(fs.detections_kept);
                if i + 1 == frames || next() % 2 == 0 {
                    let (want, want_counts) = reference(&pfa);
                    let out = pfa.accumulate().unwrap();
                    let ring_dets: usize = kept_dets.iter().rev().take(k).sum();
                    prop_assert_eq!(out.stats.detections, ring_dets);
                    prop_assert_eq!(counts(&out.stats), want_counts);
                    prop_assert_eq!(snapshot(&out), want);
                }
            }
        }
    }
}
