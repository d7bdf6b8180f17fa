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
//!   visiting the streams in order ([`select::sum_bucket`]). Within a voxel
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

use super::carve::{Carve, Planner};
use super::cfar::Cfar;
use super::config::{PreprocessConfig, MAX_FRAMES};
use super::pose::{Pose, Transform};
use super::select::{self, Bin, DenseBlock, KeySplit, Threshold, TopKScratch, TOP_BUCKETS};
use super::sensor::DivU32;
use crate::arena::{Arena, Plan};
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
        let mut planner = Planner::default();
        Self::carve(cfg, &mut planner)?;
        Ok(planner.0)
    }

    /// Carves every buffer from `arena` (see [`Pfa::plan`]) and fills the tables.
    pub fn new(cfg: &PreprocessConfig, arena: &mut Arena<'a>) -> Result<Self> {
        let mut pfa = Self::carve(cfg, arena)?;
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
        // Dense blocks start (and are always left) at -0.0: see `select::sum_bucket`.
        pfa.dense.fill(-0.0);
        Ok(pfa)
    }

    /// The one list of the accumulator's buffers, in carve order (validates
    /// `cfg`): [`Pfa::plan`] runs it on a planner, [`Pfa::new`] on the arena.
    fn carve(cfg: &PreprocessConfig, from: &mut impl Carve<'a>) -> Result<Self> {
        let s = &cfg.sensor;
        let l = Layout::of(cfg)?;
        let (k, p, d, m) = (l.k, l.p, l.d, l.m);
        let streams = ACC_THREADS * LANES;
        let g = &cfg.grid;
        // Bin and voxel counts fit u32 (checked by `validate`).
        let rows = s.range.bins * s.elevation.bins;
        let tables = Tables {
            r_cos_el: from.take("pfa.range_elevation_table", rows)?,
            r_sin_el: from.take("pfa.range_elevation_table", rows)?,
            cos_az: from.take("pfa.azimuth_table", s.azimuth.bins)?,
            sin_az: from.take("pfa.azimuth_table", s.azimuth.bins)?,
            div_a: DivU32::new(s.azimuth.bins as u32),
            div_z: DivU32::new(g.dims[2] as u32),
            div_y: DivU32::new(g.dims[1] as u32),
        };
        Ok(Pfa {
            cfg: *cfg,
            tables,
            ring: Deque::new(),
            xs: from.take("pfa.ring_points", k * p)?,
            ys: from.take("pfa.ring_points", k * p)?,
            zs: from.take("pfa.ring_points", k * p)?,
            ps: from.take("pfa.ring_points", k * p)?,
            det_x: from.take("pfa.ring_detections", k * d)?,
            det_y: from.take("pfa.ring_detections", k * d)?,
            det_z: from.take("pfa.ring_detections", k * d)?,
            det_keys: from.take("pfa.detection_keys", k * d)?,
            samples: from.take("pfa.filter_samples", l.scratch.samples)?,
            candidates: from.take("pfa.filter_candidates", l.scratch.candidates)?,
            kept: from.take("pfa.filter_kept", p)?,
            detected: from.take("pfa.cfar_detections", d)?,
            cfar: Cfar::carve(cfg, from)?,
            pairs: from.take("pfa.voxel_pairs", k * p)?,
            tmp: from.take("pfa.sort_scratch", k * p)?,
            split: l.split,
            offsets: from.take("pfa.bucket_offsets", streams * (l.split.buckets + 1))?,
            top_guess: 0,
            dense: from.take("pfa.dense_sums", ACC_THREADS * l.split.block())?,
            marks: from.take("pfa.dense_marks", ACC_THREADS * l.split.mark_words())?,
            summary: from.take("pfa.dense_marks", ACC_THREADS * l.split.summary_words())?,
            kept_bits: from.take("pfa.voxel_lookup", l.bitmap_words)?,
            kept_rank: from.take("pfa.voxel_lookup", l.bitmap_words)?,
            keys: from.take("pfa.voxel_keys", m)?,
            voxel_index: from.take("pfa.voxel_index", m)?,
            power: from.take("pfa.power", m)?,
            intensity: from.take("pfa.intensity", m)?,
            // One spare slot: the target of detections that miss (see `mark_detections`).
            rpc: from.take("pfa.rpc", m + 1)?,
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
        self.check_frame(cube, pose)?;
        let kept = self.filter(cube, exec)?;
        let cfar = self.cfar.detect(cube, self.detected, exec)?;
        let detected = core::mem::take(&mut self.detected);
        self.commit(pose, kept, detected[..cfar.kept].iter().map(|b| b.flat));
        self.detected = detected;
        Ok(FrameStats { points: kept, detections_found: cfar.detections, detections_kept: cfar.kept })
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

    /// Accumulates the ring into the Stage I input (steps 2-7 of the spec).
    pub fn accumulate(&mut self) -> Result<StageInput<'_>> {
        self.accumulate_on(&Serial)
    }

    /// [`Pfa::accumulate`] split into tasks of `exec` (at most 8 parts, and
    /// only with enough ring points per part); the same bits for every executor.
    pub fn accumulate_on(&mut self, exec: &dyn Executor) -> Result<StageInput<'_>> {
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
            let align = Aligner { m: t.m, fov, grid: grid.into() };
            // At most K <= MAX_FRAMES slots.
            let _ = frames.push(Frame { src: slot.region * p, len: slot.points, at: total, align });
            total += slot.points;
        }
        let threads = exec.workers().min(ACC_THREADS).min(total / MIN_POINTS_PER_THREAD).max(1);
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
        run_each(exec, items, &mut streamed, |(lo, staged, tmp, offsets), out| {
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
            run_each(exec, items, &mut sums, |(buckets, out, mut block), (count, distinct, top)| {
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
                    (kernels().prep.align_keys)(&f.align, &det_x[r.clone()], &det_y[r.clone()], &det_z[r], keys);
                    *n += slot.detections;
                }
            };
            let (candidates, ties) = (&self.pairs[..written], bytemuck::cast_slice_mut::<Bin, u32>(self.tmp));
            let (keys, power) = (&mut *self.keys, &mut *self.power);
            let m = &mut m;
            let guess = &mut self.top_guess;
            join(exec, threads > 1, detection_keys, || {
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
        join(
            exec,
            threads > 1,
            || norm.run(keys, power, vi, ic),
            || {
                rpc.fill(0.0);
                *h = (kernels().prep.mark_detections)(keys, det_keys, bits, rank, rpc);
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

/// `None` for the newest frame itself (its points are used unchanged: the
/// identity transform reproduces them bit for bit).
fn transform_to(newest: &Slot, slot: &Slot) -> Option<Transform> {
    (slot.region != newest.region).then(|| Pose::relative(&newest.pose, &slot.pose))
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
            let points =
                Points { x: &src.xs[r.clone()], y: &src.ys[r.clone()], z: &src.zs[r.clone()], power: &src.ps[r] };
            let staging = Staging { bins: dst, split, counts, spare: bytemuck::cast_slice_mut::<Bin, u32>(&mut *tmp) };
            let (kept, dropped) = (kernels().prep.align_points)(&f.align, points, staging);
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
        (kernels().prep.intensity)(power, self.ln_lo, self.ln_hi, ic);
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
                let pool = crate::kernels::ThreadPool::new(threads).unwrap();
                pfa.push_frame_with_detections_on(&cube, &Pose::IDENTITY, &[3, 7], &pool).unwrap();
                let out = pfa.accumulate_on(&pool).unwrap();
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

    /// The planner and the carver walk the same list: the planned bytes are
    /// the arena's high water (and the CFAR's part is `Cfar::plan`) on
    /// presets, a cross-range CFAR, one frame and an odd grid.
    #[test]
    fn planned_bytes_are_the_carved_bytes() {
        use crate::radar::config::CrossRangeCfar;
        let mut cross = PreprocessConfig::tiny();
        cross.cfar.cross_range = Some(CrossRangeCfar { guard: 1, train: 3 });
        let mut one = PreprocessConfig::tiny();
        one.frames = 1;
        one.grid.dims = [7, 5, 3];
        for cfg in [PreprocessConfig::tiny(), PreprocessConfig::paper(), cross, one, small()] {
            let plan = Pfa::plan(&cfg).unwrap();
            let mut buf = vec![0u8; plan.bytes_unaligned()];
            let mut arena = Arena::new(&mut buf);
            Pfa::new(&cfg, &mut arena).unwrap();
            assert_eq!(arena.high_water(), plan.bytes(), "{cfg:?}");
            let cfar = Cfar::plan(&cfg);
            let mut buf = vec![0u8; cfar.bytes_unaligned()];
            let mut arena = Arena::new(&mut buf);
            Cfar::new(&cfg, &mut arena).unwrap();
            assert_eq!(arena.high_water(), cfar.bytes(), "{cfg:?}");
        }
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
            let pool = crate::kernels::ThreadPool::new(2).unwrap();
            for (c, p) in cubes.iter().zip(&poses) {
                ring.push_frame(c, p).unwrap();
            }
            let a = snapshot(&ring.accumulate().unwrap());
            let refs: StdVec<&[f32]> = cubes.iter().map(|c| c.as_slice()).collect();
            let b = snapshot(&fresh.recompute_on(&refs, &poses, &pool).unwrap());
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
            let pool = crate::kernels::ThreadPool::new(threads).unwrap();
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
                    pfa.push_frame_on(&cube, &pose, &pool).unwrap()
                } else {
                    let dets: StdVec<u32> = (0..(next() % 300)).map(|_| (next() % n as u64) as u32).collect();
                    pfa.push_frame_with_detections_on(&cube, &pose, &dets, &pool).unwrap()
                };
                kept_dets.push(fs.detections_kept);
                if i + 1 == frames || next() % 2 == 0 {
                    let (want, want_counts) = reference(&pfa);
                    let out = pfa.accumulate_on(&pool).unwrap();
                    let ring_dets: usize = kept_dets.iter().rev().take(k).sum();
                    prop_assert_eq!(out.stats.detections, ring_dets);
                    prop_assert_eq!(counts(&out.stats), want_counts);
                    prop_assert_eq!(snapshot(&out), want);
                }
            }
        }
    }
}
