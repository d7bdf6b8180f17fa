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
//! 3. voxel keys are sorted (stable radix sort) and powers of equal keys are
//!    summed (non-coherent accumulation) — the summation order is fixed:
//!    oldest frame first, then ascending bin index, so the result has the same
//!    bits on every thread count and platform;
//! 4. the top M = floor(X Y Z q / 100) voxels by summed power are kept, ties
//!    by lower flat voxel key, output in ascending key `(x Y + y) Z + z`;
//! 5. `I_c = (ln P - ln P_min) / (ln P_max - ln P_min)` (1.0 when equal);
//! 6. CFAR detections of all ring frames, aligned the same way, mark
//!    `I_p = 1` on the kept voxels they fall in; the others are counted as dropped.
//!
//! Bins with zero power are never kept (no echo), so an all-zero cube yields
//! no points. Sums that would overflow f32 saturate at `f32::MAX`.

use super::cfar::Cfar;
use super::config::{PreprocessConfig, MAX_FRAMES};
use super::pose::{Pose, Transform};
use super::select::{self, Bin, Threshold, TopKScratch};
use crate::arena::{Arena, Plan};
use crate::error::{Error, Result};
use crate::math;
use heapless::{Deque, Vec};

/// Key pass markers (never valid voxel keys: grids have < 2^32 - 2 voxels).
const OUTSIDE_FOV: u32 = u32::MAX;
const OUTSIDE_GRID: u32 = u32::MAX - 1;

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

/// Per-axis bin-centre tables for spherical-to-Cartesian conversion.
struct Tables<'a> {
    range_m: &'a mut [f32],
    cos_el: &'a mut [f32],
    sin_el: &'a mut [f32],
    cos_az: &'a mut [f32],
    sin_az: &'a mut [f32],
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
    /// Voxel key per ring point in the current frame (scratch of `accumulate`).
    point_keys: &'a mut [u32],
    detections: &'a mut [[f32; 3]],
    samples: &'a mut [u32],
    candidates: &'a mut [Bin],
    kept: &'a mut [Bin],
    detected: &'a mut [Bin],
    cfar: Cfar<'a>,
    pairs: &'a mut [Bin],
    tmp: &'a mut [Bin],
    keys: &'a mut [u32],
    voxel_index: &'a mut [[u32; 3]],
    power: &'a mut [f32],
    intensity: &'a mut [f32],
    rpc: &'a mut [f32],
}

impl<'a> Pfa<'a> {
    /// Exact arena bytes [`Pfa::new`] carves for `cfg` (validates it first).
    pub fn plan(cfg: &PreprocessConfig) -> Result<Plan> {
        cfg.validate()?;
        let s = &cfg.sensor;
        let (k, p, d, m) = sizes(cfg);
        let scratch = TopKScratch::for_sizes(s.bins(), p);
        let mut plan = Plan::new();
        plan.add::<f32>(s.range.bins)
            .add::<f32>(s.elevation.bins)
            .add::<f32>(s.elevation.bins)
            .add::<f32>(s.azimuth.bins)
            .add::<f32>(s.azimuth.bins)
            .add::<f32>(k * p)
            .add::<f32>(k * p)
            .add::<f32>(k * p)
            .add::<f32>(k * p)
            .add::<u32>(k * p)
            .add::<[f32; 3]>(k * d)
            .add::<u32>(scratch.samples)
            .add::<Bin>(scratch.candidates)
            .add::<Bin>(p)
            .add::<Bin>(d)
            .add_plan(Cfar::plan(cfg))
            .add::<Bin>(k * p)
            .add::<Bin>(k * p)
            .add::<u32>(m)
            .add::<[u32; 3]>(m)
            .add::<f32>(m)
            .add::<f32>(m)
            .add::<f32>(m);
        Ok(plan)
    }

    /// Carves every buffer from `arena` (see [`Pfa::plan`]) and fills the tables.
    pub fn new(cfg: &PreprocessConfig, arena: &mut Arena<'a>) -> Result<Self> {
        cfg.validate()?;
        let s = &cfg.sensor;
        let (k, p, d, m) = sizes(cfg);
        let scratch = TopKScratch::for_sizes(s.bins(), p);
        let tables = Tables {
            range_m: arena.alloc("pfa.range_table", s.range.bins)?,
            cos_el: arena.alloc("pfa.elevation_table", s.elevation.bins)?,
            sin_el: arena.alloc("pfa.elevation_table", s.elevation.bins)?,
            cos_az: arena.alloc("pfa.azimuth_table", s.azimuth.bins)?,
            sin_az: arena.alloc("pfa.azimuth_table", s.azimuth.bins)?,
        };
        for (i, v) in tables.range_m.iter_mut().enumerate() {
            *v = s.range.centre(i) as f32;
        }
        for e in 0..s.elevation.bins {
            let el = s.elevation.centre_rad(e);
            tables.cos_el[e] = math::f64::cos(el) as f32;
            tables.sin_el[e] = math::f64::sin(el) as f32;
        }
        for a in 0..s.azimuth.bins {
            let az = s.azimuth.centre_rad(a);
            tables.cos_az[a] = math::f64::cos(az) as f32;
            tables.sin_az[a] = math::f64::sin(az) as f32;
        }
        Ok(Pfa {
            cfg: *cfg,
            threads: 1,
            tables,
            ring: Deque::new(),
            xs: arena.alloc("pfa.ring_points", k * p)?,
            ys: arena.alloc("pfa.ring_points", k * p)?,
            zs: arena.alloc("pfa.ring_points", k * p)?,
            ps: arena.alloc("pfa.ring_points", k * p)?,
            point_keys: arena.alloc("pfa.point_keys", k * p)?,
            detections: arena.alloc("pfa.ring_detections", k * d)?,
            samples: arena.alloc("pfa.filter_samples", scratch.samples)?,
            candidates: arena.alloc("pfa.filter_candidates", scratch.candidates)?,
            kept: arena.alloc("pfa.filter_kept", p)?,
            detected: arena.alloc("pfa.cfar_detections", d)?,
            cfar: Cfar::new(cfg, arena)?,
            pairs: arena.alloc("pfa.voxel_pairs", k * p)?,
            tmp: arena.alloc("pfa.sort_scratch", k * p)?,
            keys: arena.alloc("pfa.voxel_keys", m)?,
            voxel_index: arena.alloc("pfa.voxel_index", m)?,
            power: arena.alloc("pfa.power", m)?,
            intensity: arena.alloc("pfa.intensity", m)?,
            rpc: arena.alloc("pfa.rpc", m)?,
        })
    }

    /// The configuration this accumulator was built for.
    pub fn config(&self) -> &PreprocessConfig {
        &self.cfg
    }

    /// Worker threads for the per-cube passes (std only; 1 = no threads).
    /// Results are bit-identical for every value.
    pub fn set_threads(&mut self, threads: usize) {
        self.threads = threads.clamp(1, 16);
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
        self.commit(pose, kept, cfar.kept);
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
        for (slot, &flat) in self.detected.iter_mut().zip(detections) {
            *slot = Bin { flat, power: cube[flat as usize] };
        }
        self.commit(pose, kept, detections.len());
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

    /// Stores `self.kept[..kept]` and `self.detected[..detections]` as the newest frame.
    fn commit(&mut self, pose: &Pose, kept: usize, detections: usize) {
        let k = self.cfg.frames;
        let region = if self.ring.len() == k {
            // Full: the oldest frame's region is reused.
            self.ring.pop_front().map_or(0, |s| s.region)
        } else {
            self.ring.back().map_or(0, |s| (s.region + 1) % k)
        };
        let p = self.kept.len();
        let d = self.detected.len();
        let t = &self.tables;
        let s = &self.cfg.sensor;
        let to_xyz = |flat: u32| {
            let (r, e, a) = s.unflatten(flat as usize);
            let rc = t.range_m[r] * t.cos_el[e];
            [rc * t.cos_az[a], rc * t.sin_az[a], t.range_m[r] * t.sin_el[e]]
        };
        let base = region * p;
        for (i, b) in self.kept[..kept].iter().enumerate() {
            let [x, y, z] = to_xyz(b.flat);
            (self.xs[base + i], self.ys[base + i], self.zs[base + i], self.ps[base + i]) = (x, y, z, b.power);
        }
        for (dst, b) in self.detections[region * d..].iter_mut().zip(&self.detected[..detections]) {
            *dst = to_xyz(b.flat);
        }
        let slot = Slot { region, pose: *pose, points: kept, detections };
        // The ring holds at most K <= MAX_FRAMES slots and one was freed above if full.
        let _ = self.ring.push_back(slot);
    }

    /// Accumulates the ring into the Stage I input (steps 2-7 of the spec).
    pub fn accumulate(&mut self) -> Result<StageInput<'_>> {
        let newest = *self.ring.back().ok_or(Error::NoFrames)?;
        let grid = self.cfg.grid;
        let vsize = grid.voxel_size();
        let fov = self.cfg.sensor.fov();
        let (p, d) = (self.kept.len(), self.detected.len());
        let mut stats = PfaStats { frames: self.ring.len(), ..PfaStats::default() };

        // Align, FOV/grid filter, voxelise: a branch-free key per point, then compaction.
        for slot in self.ring.iter() {
            let _ = stats.points_per_frame.push(slot.points as u32);
            let range = slot.region * p..slot.region * p + slot.points;
            let transform = transform_to(&newest, slot).unwrap_or(Transform::IDENTITY);
            let (xs, ys, zs) = (&self.xs[range.clone()], &self.ys[range.clone()], &self.zs[range.clone()]);
            let keys = &mut self.point_keys[range];
            for i in 0..keys.len() {
                let q = transform.apply([xs[i], ys[i], zs[i]]);
                let key = grid.key_or(q, &vsize, OUTSIDE_GRID);
                keys[i] = if fov.contains(q) { key } else { OUTSIDE_FOV };
            }
        }
        let mut n = 0usize;
        for slot in self.ring.iter() {
            let range = slot.region * p..slot.region * p + slot.points;
            for (&key, &power) in self.point_keys[range.clone()].iter().zip(&self.ps[range]) {
                match key {
                    OUTSIDE_FOV => stats.dropped_fov += 1,
                    OUTSIDE_GRID => stats.dropped_grid += 1,
                    _ => {
                        self.pairs[n] = Bin { flat: key, power };
                        n += 1;
                    }
                }
            }
        }

        // Non-coherent accumulation: sort by key (stable), sum runs in order.
        let key_bits = u32::BITS - (grid.voxels() as u32 - 1).leading_zeros();
        select::radix_sort_by_key(&mut self.pairs[..n], self.tmp, key_bits);
        let mut unique = 0usize;
        for i in 0..n {
            let b = self.pairs[i];
            if unique > 0 && self.pairs[unique - 1].flat == b.flat {
                let sum = &mut self.pairs[unique - 1].power;
                *sum = (*sum + b.power).min(f32::MAX);
            } else {
                self.pairs[unique] = b;
                unique += 1;
            }
        }
        stats.nonempty_voxels = unique;

        // Top M, in key order; remember P_min / P_max for the normalisation.
        let sums = &self.pairs[..unique];
        let t = Threshold::of(self.keys.len(), unique, |i| select::rank(sums[i].power));
        let mut taken = 0;
        let mut m = 0;
        let (mut lo, mut hi) = (f32::MAX, 0.0f32);
        for b in sums {
            if t.keeps(select::rank(b.power), &mut taken) {
                self.keys[m] = b.flat;
                self.power[m] = b.power;
                lo = lo.min(b.power);
                hi = hi.max(b.power);
                m += 1;
            }
        }
        stats.voxels = m;
        crate::log::debug!("pfa: {} points -> {} voxels, M = {}", n, unique, m);
        let (ln_lo, ln_hi) = (math::ln(lo), math::ln(hi));
        for i in 0..m {
            self.voxel_index[i] = grid.unflat(self.keys[i]);
            self.intensity[i] = if hi > lo { (math::ln(self.power[i]) - ln_lo) / (ln_hi - ln_lo) } else { 1.0 };
            self.rpc[i] = 0.0;
        }

        // Radar point cloud: detections aligned the same way mark their voxel.
        let keys = &self.keys[..m];
        for slot in self.ring.iter() {
            let transform = transform_to(&newest, slot);
            for q in &self.detections[slot.region * d..slot.region * d + slot.detections] {
                stats.detections += 1;
                let xyz = transform.map_or(*q, |t| t.apply(*q));
                let hit = if fov.contains(xyz) { grid.voxel_of(xyz, &vsize) } else { None }
                    .and_then(|idx| keys.binary_search(&grid.flat(idx)).ok());
                match hit {
                    Some(i) => self.rpc[i] = 1.0,
                    None => stats.detections_dropped += 1,
                }
            }
        }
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

/// `(K, points per frame, detections per frame, M)`.
fn sizes(cfg: &PreprocessConfig) -> (usize, usize, usize, usize) {
    (cfg.frames, cfg.points_per_frame(), cfg.cfar.max_detections, cfg.voxels_kept())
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

    fn snapshot(out: &StageInput<'_>) -> (StdVec<[u32; 3]>, StdVec<u32>, StdVec<u32>, StdVec<u32>) {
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
}
