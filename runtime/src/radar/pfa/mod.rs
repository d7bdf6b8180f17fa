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
//!   kernel per point; points outside are dropped as they are found. It,
//!   the ring commit (bin -> xyz), `ln` for I_c, the detection lookup and
//!   the top-q streaming pass are entries of the kernel table
//!   (`kernels().prep`, see `kernels::prep`: AVX2 / AVX-512F / NEON where
//!   the CPU runs them, within `limit_isa`): every SIMD entry gives the
//!   portable kernel's bits.
//! * Step 3 needs no full sort: the aligned points, in ring order, are cut
//!   into contiguous *streams* (`LANES` per thread); each stream is scattered
//!   stably into buckets of the key's high bits ([`select::KeySplit`]); then
//!   every bucket is summed in a dense block indexed by the key's low bits,
//!   visiting the streams in order ([`key_sum::sum_bucket`](super::key_sum::sum_bucket)). Within a voxel
//!   this is exactly ring order, whatever the number of threads or streams.
//! * Step 4 selects by radix digits of the sums' ranks: the first digit's
//!   histogram is built while summing, and only sums at or above a guessed
//!   first digit (last frame's, minus one) are written out; if the M-th
//!   largest turns out lower, the buckets are summed again writing all.
//! * I_p: a bitmap of the kept voxels with per-word prefix counts turns each
//!   detection into one lookup.
//! * On an [`Executor`] with several workers ([`Pfa::push_frame_on`],
//!   [`Pfa::accumulate_on`]), the cube pass, the CFAR, the alignment, the
//!   summation and the tail are split into tasks of that executor (whose
//!   boundaries depend on the sizes and the worker count only, never on who
//!   runs them); no thread is created here. The plain methods run on the
//!   calling thread ([`Serial`]).

mod accumulate;

use super::cfar::Cfar;
use super::config::{PreprocessConfig, MAX_FRAMES};
use super::key_sum::{self, DenseBlock};
use super::pose::{Pose, Transform};
use super::select::{self, Bin, KeySplit, Threshold, TopKScratch, TOP_BUCKETS};
use super::sensor::DivU32;
use crate::arena::{Arena, Carver, Plan};
use crate::error::{Error, Result};
use crate::kernels::parallel::{join, run_each};
use crate::kernels::prep::geometry::Aligner;
use crate::kernels::prep::{BinTables, Points, PointsMut, Staging};
use crate::kernels::{kernels, Executor, Serial};
use crate::math;
use heapless::{Deque, Vec};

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

/// Where [`Pfa::push_frame_timed`] spent its time, in ticks of its clock.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct PushTicks {
    /// The top-q filter and the ring update (pose, kept bins, detections).
    pub filter: u64,
    /// The CFAR over the whole cube.
    pub cfar: u64,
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
    /// The tables as the bin -> xyz kernels read them.
    fn view(&self) -> BinTables<'_> {
        BinTables {
            r_cos_el: self.r_cos_el,
            r_sin_el: self.r_sin_el,
            cos_az: self.cos_az,
            sin_az: self.sin_az,
            div_a: self.div_a,
        }
    }
}

/// Sizes derived from a configuration (for [`Pfa::carve`]).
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
    /// Exact arena bytes [`Pfa::new`] carves for `cfg` (validates it first):
    /// [`Pfa::carve`] counted, not carved.
    pub fn plan(cfg: &PreprocessConfig) -> Result<Plan> {
        let mut planner = Carver::plan();
        Self::carve(cfg, &mut planner)?;
        Ok(planner.planned())
    }

    /// Carves every buffer from `arena` (see [`Pfa::plan`]) and fills the tables.
    pub fn new(cfg: &PreprocessConfig, arena: &mut Arena<'a>) -> Result<Self> {
        let mut pfa = Self::carve(cfg, &mut Carver::arena(arena))?;
        let s = &cfg.sensor;
        let tables = &mut pfa.tables;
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
        // Dense blocks start (and are always left) at -0.0: see `key_sum::sum_bucket`.
        pfa.dense.fill(-0.0);
        Ok(pfa)
    }

    /// The one list of the accumulator's buffers, in carve order (validates
    /// `cfg`): [`Pfa::plan`] runs it on a planner, [`Pfa::new`] on the arena.
    fn carve(cfg: &PreprocessConfig, from: &mut Carver<'_, 'a>) -> Result<Self> {
        let s = &cfg.sensor;
        let l = Layout::of(cfg)?;
        let (k, p, d, m) = (l.k, l.p, l.d, l.m);
        let streams = ACC_THREADS * LANES;
        let g = &cfg.grid;
        // Bin and voxel counts fit u32 (checked by `validate`).
        let rows = s.range.bins * s.elevation.bins;
        let tables = Tables {
            r_cos_el: from.alloc("pfa.range_elevation_table", rows)?,
            r_sin_el: from.alloc("pfa.range_elevation_table", rows)?,
            cos_az: from.alloc("pfa.azimuth_table", s.azimuth.bins)?,
            sin_az: from.alloc("pfa.azimuth_table", s.azimuth.bins)?,
            div_a: DivU32::new(s.azimuth.bins as u32),
            div_z: DivU32::new(g.dims[2] as u32),
            div_y: DivU32::new(g.dims[1] as u32),
        };
        Ok(Pfa {
            cfg: *cfg,
            tables,
            ring: Deque::new(),
            xs: from.alloc("pfa.ring_points", k * p)?,
            ys: from.alloc("pfa.ring_points", k * p)?,
            zs: from.alloc("pfa.ring_points", k * p)?,
            ps: from.alloc("pfa.ring_points", k * p)?,
            det_x: from.alloc("pfa.ring_detections", k * d)?,
            det_y: from.alloc("pfa.ring_detections", k * d)?,
            det_z: from.alloc("pfa.ring_detections", k * d)?,
            det_keys: from.alloc("pfa.detection_keys", k * d)?,
            samples: from.alloc("pfa.filter_samples", l.scratch.samples)?,
            candidates: from.alloc("pfa.filter_candidates", l.scratch.candidates)?,
            kept: from.alloc("pfa.filter_kept", p)?,
            detected: from.alloc("pfa.cfar_detections", d)?,
            cfar: Cfar::carve(cfg, from)?,
            pairs: from.alloc("pfa.voxel_pairs", k * p)?,
            tmp: from.alloc("pfa.sort_scratch", k * p)?,
            split: l.split,
            offsets: from.alloc("pfa.bucket_offsets", streams * (l.split.buckets + 1))?,
            top_guess: 0,
            dense: from.alloc("pfa.dense_sums", ACC_THREADS * l.split.block())?,
            marks: from.alloc("pfa.dense_marks", ACC_THREADS * l.split.mark_words())?,
            summary: from.alloc("pfa.dense_marks", ACC_THREADS * l.split.summary_words())?,
            kept_bits: from.alloc("pfa.voxel_lookup", l.bitmap_words)?,
            kept_rank: from.alloc("pfa.voxel_lookup", l.bitmap_words)?,
            keys: from.alloc("pfa.voxel_keys", m)?,
            voxel_index: from.alloc("pfa.voxel_index", m)?,
            power: from.alloc("pfa.power", m)?,
            intensity: from.alloc("pfa.intensity", m)?,
            // One spare slot: the target of detections that miss (see `mark_detections`).
            rpc: from.alloc("pfa.rpc", m + 1)?,
        })
    }

    /// The configuration this accumulator was built for.
    pub fn config(&self) -> &PreprocessConfig {
        &self.cfg
    }

    /// Frames currently in the ring (<= K).
    pub fn frames(&self) -> usize {
        self.ring.len()
    }

    /// The CFAR detections kept for the newest frame in the ring (at most
    /// `cfar.max_detections`): bin centres in that frame's radar frame,
    /// metres, as `[x, y, z]` slices of one length (empty ring: empty).
    pub fn latest_detections(&self) -> [&[f32]; 3] {
        let Some(s) = self.ring.back() else { return [&[], &[], &[]] };
        let d = self.cfg.cfar.max_detections;
        let range = s.region * d..s.region * d + s.detections;
        [&self.det_x[range.clone()], &self.det_y[range.clone()], &self.det_z[range]]
    }

    /// Empties the ring (keeps all memory).
    pub fn reset(&mut self) {
        self.ring.clear();
    }

    /// Filters a new cube (`R*E*A` linear powers, `[range][el][az]`) taken at
    /// `pose` (world_from_radar) and runs the configured CFAR on it. The cube
    /// is only borrowed. On error the ring is unchanged.
    pub fn push_frame(&mut self, cube: &[f32], pose: &Pose) -> Result<FrameStats> {
        self.push_frame_on(cube, pose, &Serial)
    }

    /// [`Pfa::push_frame`] with the top-q pass and the CFAR split into tasks
    /// of `exec` (the same results for every executor).
    pub fn push_frame_on(&mut self, cube: &[f32], pose: &Pose, exec: &dyn Executor) -> Result<FrameStats> {
        self.push_frame_timed(cube, pose, exec, || 0).map(|(stats, _)| stats)
    }

    /// [`Pfa::push_frame_on`] that also reads `clock` (any monotonic tick
    /// counter, e.g. nanoseconds) around its two parts: the top-q filter with
    /// the ring update, and the CFAR. Same results as `push_frame_on`.
    pub fn push_frame_timed(
        &mut self,
        cube: &[f32],
        pose: &Pose,
        exec: &dyn Executor,
        clock: fn() -> u64,
    ) -> Result<(FrameStats, PushTicks)> {
        self.check_frame(cube, pose)?;
        let t0 = clock();
        let kept = self.filter(cube, exec)?;
        let t1 = clock();
        let cfar = self.cfar.detect(cube, self.detected, exec)?;
        let t2 = clock();
        let detected = core::mem::take(&mut self.detected);
        self.commit(pose, kept, detected[..cfar.kept].iter().map(|b| b.flat));
        self.detected = detected;
        let t3 = clock();
        let ticks = PushTicks { filter: t1.wrapping_sub(t0) + t3.wrapping_sub(t2), cfar: t2.wrapping_sub(t1) };
        Ok((FrameStats { points: kept, detections_found: cfar.detections, detections_kept: cfar.kept }, ticks))
    }

    /// Like [`Pfa::push_frame`] but with detections computed elsewhere (e.g. by
    /// the radar's own processor): `detections` are flat cube bin indices,
    /// at most `cfar.max_detections`, each `< R*E*A`.
    pub fn push_frame_with_detections(&mut self, cube: &[f32], pose: &Pose, detections: &[u32]) -> Result<FrameStats> {
        self.push_frame_with_detections_on(cube, pose, detections, &Serial)
    }

    /// [`Pfa::push_frame_with_detections`] with the top-q pass on `exec`.
    pub fn push_frame_with_detections_on(
        &mut self,
        cube: &[f32],
        pose: &Pose,
        detections: &[u32],
        exec: &dyn Executor,
    ) -> Result<FrameStats> {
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
        let kept = self.filter(cube, exec)?;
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
    fn filter(&mut self, cube: &[f32], exec: &dyn Executor) -> Result<usize> {
        let p = self.kept.len();
        select::top_k_bins(cube, p, self.samples, self.candidates, self.kept, exec)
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
        let t = self.tables.view();
        let range = region * p..region * p + kept;
        let out = PointsMut {
            x: &mut self.xs[range.clone()],
            y: &mut self.ys[range.clone()],
            z: &mut self.zs[range.clone()],
            power: &mut self.ps[range],
        };
        (kernels().prep.bins_to_xyz)(&t, &self.kept[..kept], out);
        let detections = detections.min(d);
        let range = region * d..region * d + detections;
        let (xs, ys, zs) = (&mut self.det_x[range.clone()], &mut self.det_y[range.clone()], &mut self.det_z[range]);
        for (i, flat) in detections_iter.take(detections).enumerate() {
            [xs[i], ys[i], zs[i]] = t.xyz(flat);
        }
        let slot = Slot { region, pose: *pose, points: kept, detections };
        // The ring holds at most K <= MAX_FRAMES slots and one was freed above if full.
        let _ = self.ring.push_back(slot);
    }

    /// The naive reference: forgets the ring, re-filters every given cube
    /// (oldest first, at most K) and accumulates. Same output as the
    /// incremental path; used by the tests and as the bench baseline.
    pub fn recompute(&mut self, cubes: &[&[f32]], poses: &[Pose]) -> Result<StageInput<'_>> {
        self.recompute_on(cubes, poses, &Serial)
    }

    /// [`Pfa::recompute`] on `exec`.
    pub fn recompute_on(&mut self, cubes: &[&[f32]], poses: &[Pose], exec: &dyn Executor) -> Result<StageInput<'_>> {
        if cubes.len() != poses.len() {
            return Err(Error::ShapeMismatch { what: "poses", expected: cubes.len(), got: poses.len() });
        }
        self.reset();
        let skip = cubes.len().saturating_sub(self.cfg.frames);
        for (cube, pose) in cubes.iter().zip(poses).skip(skip) {
            self.push_frame_on(cube, pose, exec)?;
        }
        self.accumulate_on(exec)
    }
}
#[cfg(test)]
mod tests;
