// Test-only file: its parent declares it under `#[cfg(test)]`; this says so here too.
#![cfg(test)]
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
fn latest_detections_are_the_newest_frames_bin_centres() {
    let cfg = small();
    let cube = vec![0.0f32; cfg.sensor.bins()];
    let (a, b) = (flat(&cfg, 10, 1, 1), flat(&cfg, 30, 1, 1));
    with_pfa(&cfg, |pfa| {
        assert_eq!(pfa.latest_detections(), [&[] as &[f32]; 3]);
        pfa.push_frame_with_detections(&cube, &Pose::IDENTITY, &[a as u32, b as u32]).unwrap();
        // A newer frame with one detection, moved 1 m: its own radar frame.
        pfa.push_frame_with_detections(&cube, &yaw(0.0, [1.0, 0.0, 0.0]), &[b as u32]).unwrap();
        let [x, y, z] = pfa.latest_detections();
        // r = 34.5 m straight ahead.
        assert_eq!((x, y, z), (&[34.5f32][..], &[0.0f32][..], &[0.0f32][..]));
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
            let fs = if cfar && next() % 2 == 0 {
                // The timed push: the same ring (checked against the
                // reference below), and both parts read the clock.
                let (fs, ticks) = pfa.push_frame_timed(&cube, &pose, &pool, counting_clock).unwrap();
                prop_assert!(ticks.filter >= 2 && ticks.cfar >= 1, "{:?}", ticks);
                fs
            } else if cfar {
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

/// A clock that advances by one on every read.
fn counting_clock() -> u64 {
    use core::sync::atomic::{AtomicU64, Ordering};
    static TICKS: AtomicU64 = AtomicU64::new(0);
    TICKS.fetch_add(1, Ordering::Relaxed)
}
