//! The pre-processing conformance suite: every entry of every kernel set
//! this CPU runs ([`runnable_tables`]) against the generic table's entry,
//! bit for bit, on inputs around the edges of each kernel's contract; the
//! sets it cannot run are reported as NOT RUN. The portable entries are
//! checked against the documented per-point rules themselves.
// Test-only file: its parent declares it under `#[cfg(all(test, feature = "std"))]`; this says so here too.
#![cfg(all(test, feature = "std"))]

extern crate std;
use super::bucket::KeySplit;
use super::geometry::{Aligner, Bin, DivU32, Transform, OUTSIDE_FOV, OUTSIDE_GRID};
use super::{BinTables, Points, PointsMut, Staging};
use crate::kernels::{kernels, runnable_tables, KernelSet, Kernels};
use crate::math;
use crate::radar::{Pose, PreprocessConfig};
use std::vec;
use std::vec::Vec;

fn xorshift(seed: u64) -> impl FnMut() -> u64 {
    let mut x = seed | 1;
    move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    }
}

fn generic() -> &'static Kernels {
    KernelSet::Generic.table()
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// The table the process dispatches through holds the kernels of its set:
/// on aarch64 the NEON entries (so the qemu run executes NEON code in every
/// pre-processing test); on x86_64 the AVX2 and AVX-512 rows hold their
/// kernels (read from the static rows, not run) and the chosen row is not
/// the portable one where the CPU runs a SIMD set.
#[test]
fn the_chosen_table_holds_its_sets_kernels() {
    let k = kernels();
    let p = &k.prep;
    #[cfg(target_arch = "aarch64")]
    {
        assert!(matches!(k.set, KernelSet::Neon | KernelSet::NeonDot), "{:?}", k.set);
        assert_eq!(p.collect_candidates as usize, super::neon::collect_candidates as *const () as usize);
        assert_eq!(p.align_points as usize, super::neon::align_points as *const () as usize);
        assert_eq!(p.align_keys as usize, super::neon::align_keys as *const () as usize);
        assert_eq!(p.intensity as usize, super::neon::intensity as *const () as usize);
    }
    #[cfg(target_arch = "x86_64")]
    {
        let avx2 = KernelSet::Avx2.built_table();
        assert_eq!(avx2.prep.collect_candidates as usize, super::x86_avx2::collect_candidates as *const () as usize);
        assert_eq!(avx2.prep.align_points as usize, super::x86_avx2::align_points as *const () as usize);
        assert_eq!(avx2.prep.align_keys as usize, super::x86_avx2::align_keys as *const () as usize);
        assert_eq!(avx2.prep.intensity as usize, super::x86_avx2::intensity as *const () as usize);
        assert_eq!(avx2.prep.mark_detections as usize, super::x86_avx2::mark_detections as *const () as usize);
        let avx512 = KernelSet::Avx512.built_table();
        assert_eq!(avx512.prep.align_points as usize, super::x86_avx512::align_points as *const () as usize);
        assert_eq!(avx512.prep.bins_to_xyz as usize, super::x86_avx512::bins_to_xyz as *const () as usize);
        assert_eq!(avx512.prep.align_keys as usize, super::x86_avx2::align_keys as *const () as usize);
        if k.set != KernelSet::Generic {
            assert_eq!(p.align_points as usize, k.set.table().prep.align_points as usize);
            assert_ne!(p.align_points as usize, super::portable::align_points as *const () as usize, "{:?}", k.set);
        }
    }
    let g = &generic().prep;
    assert_eq!(g.align_points as usize, super::portable::align_points as *const () as usize);
    assert_eq!(g.collect_candidates as usize, super::portable::collect_candidates as *const () as usize);
}

/// The top-q streaming pass: the portable kernel collects exactly the bins
/// with signed bits >= est and flags exactly the bad values; every set
/// collects the same candidates and raises the same flag.
#[test]
fn collect_candidates_conforms() {
    let mut next = xorshift(99);
    for case in 0..80 {
        let n = 1 + (next() % 5000) as usize;
        let mut cube: Vec<f32> = (0..n).map(|_| (next() % 1000) as f32 * 0.25).collect();
        // Specials: -0.0, zeros, and (in some cases) one bad value anywhere.
        for _ in 0..5 {
            let i = (next() % n as u64) as usize;
            cube[i] = -0.0;
        }
        if case % 3 == 0 {
            let i = (next() % n as u64) as usize;
            cube[i] = [f32::NAN, -1.0, f32::INFINITY, f32::NEG_INFINITY, -f32::NAN][case % 5];
        }
        let est = 1 + (next() % 0x4480_0000) as u32;
        let base = (next() % 1000) as usize;
        let cap = n + 64;
        let run = |k: &Kernels| {
            let (mut flats, mut powers) = (vec![0u32; cap], vec![0u32; cap]);
            let (count, bad) = (k.prep.collect_candidates)(&cube, base, est, &mut flats, &mut powers);
            let count = count.unwrap_or(usize::MAX);
            flats.truncate(count);
            powers.truncate(count);
            (flats, powers, bad)
        };
        let want = run(generic());
        let want_bad = cube.iter().any(|v| !(*v >= 0.0 && v.is_finite()));
        assert_eq!(want.2, want_bad, "case {case}");
        if !want_bad {
            let thr = est as i32;
            let flats: Vec<u32> =
                (0..n).filter(|&i| cube[i].to_bits() as i32 >= thr).map(|i| (base + i) as u32).collect();
            assert_eq!(want.0, flats, "case {case}");
        }
        for k in runnable_tables("collect_candidates_conforms") {
            let got = run(k);
            assert_eq!(got.2, want.2, "{:?} case {case}", k.set);
            if !want_bad {
                assert_eq!((&got.0, &got.1), (&want.0, &want.1), "{:?} case {case}", k.set);
            }
        }
    }
}

/// The alignment kernels: the portable one is the documented per-point
/// computation (transform, branchy FOV reference, voxel index), and every
/// set gives its keys, drops and bucket counts, on random points around
/// (and exactly on) the FOV and grid edges, plus non-finite and huge ones.
#[test]
fn alignment_conforms() -> crate::Result<()> {
    let mut next_u = xorshift(7);
    let mut next = move || (next_u() >> 11) as f64 / (1u64 << 53) as f64;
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
        let h = (next() * 40.0 - 20.0).to_radians() / 2.0;
        let t = [next() * 4.0 - 2.0, next() - 0.5, next() - 0.5];
        let pose = Pose::from_translation_quaternion(t, [0.0, 0.0, h.sin(), h.cos()])?;
        // Every third case unmoved, so that the edge points below stay on their edges.
        let m = if case % 3 == 0 { Transform::IDENTITY.m } else { Pose::relative(&Pose::IDENTITY, &pose).m };
        let align = Aligner { m, fov, grid: grid.into() };
        let n = 1 + (next() * 3000.0) as usize;
        let mut pts: Vec<[f32; 3]> = (0..n)
            .map(|_| [(next() * 48.0 - 4.0) as f32, (next() * 50.0 - 25.0) as f32, (next() * 40.0 - 25.0) as f32])
            .collect();
        // Exact edges: grid corners and voxel boundaries.
        for (i, p) in pts.iter_mut().enumerate().take(n / 10) {
            *p = [grid.min[0] + (i % 3) as f32 * 0.24, grid.max[1], grid.min[2] + 0.3 * (i % 2) as f32];
        }
        // The f32 nearest to voxel edges of every axis, one axis at a time or all three.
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
        // Non-finite, huge and subnormal coordinates on the last points.
        let odd = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -1e30, 3e38, -3e38, 1e-40, -0.0];
        let tail = (n / 3).min(27);
        for (j, p) in pts.iter_mut().rev().take(tail).enumerate() {
            p[j % 3] = odd[j % odd.len()];
        }
        let xs: Vec<f32> = pts.iter().map(|p| p[0]).collect();
        let ys: Vec<f32> = pts.iter().map(|p| p[1]).collect();
        let zs: Vec<f32> = pts.iter().map(|p| p[2]).collect();
        let ps: Vec<f32> = (0..n).map(|i| i as f32 + 0.5).collect();
        let split = KeySplit::new(grid.voxels());
        let run = |k: &Kernels| {
            let (mut out, mut counts) = (vec![Bin::default(); n], vec![0u32; split.buckets + 1]);
            let mut spare = vec![7u32; 3 * (split.buckets + 1)];
            let points = Points { x: &xs, y: &ys, z: &zs, power: &ps };
            let staging = Staging { bins: &mut out, split: &split, counts: &mut counts, spare: &mut spare };
            let (kept, dropped) = (k.prep.align_points)(&align, points, staging);
            out.truncate(kept);
            let mut keys = vec![0u32; n];
            (k.prep.align_keys)(&align, &xs, &ys, &zs, &mut keys);
            (out, counts, dropped, keys)
        };
        let want = run(generic());
        let reference: Vec<Bin> = (0..n)
            .filter_map(|i| {
                let q = Transform { m: align.m }.apply(pts[i]);
                fov.contains_reference(q)
                    .then(|| grid.voxel_of(q))
                    .flatten()
                    .map(|v| Bin { flat: grid.flat(v), power: ps[i] })
            })
            .collect();
        assert_eq!(want.0, reference, "case {case}");
        let valid: Vec<u32> = want.3.iter().copied().filter(|&k| k < OUTSIDE_GRID).collect();
        assert_eq!(valid, reference.iter().map(|b| b.flat).collect::<Vec<_>>(), "case {case}");
        let outside = want.3.iter().filter(|&&k| k == OUTSIDE_FOV).count();
        assert_eq!(outside, want.2[0], "case {case}");
        for k in runnable_tables("alignment_conforms") {
            assert_eq!(run(k), want, "{:?} case {case}", k.set);
        }
    }
    Ok(())
}

/// The ring commit's bin -> xyz: every set gives the portable bits for
/// every bin of several sensors (A = 1, 2, 3, 177) in random order.
#[test]
fn bins_to_xyz_conforms() {
    for a_bins in [1usize, 2, 3, 177] {
        let mut cfg = PreprocessConfig::tiny();
        cfg.sensor.azimuth.bins = a_bins;
        let s = &cfg.sensor;
        let rows = s.range.bins * s.elevation.bins;
        let r_cos_el: Vec<f32> = (0..rows).map(|i| i as f32 * 0.37 + 1.0).collect();
        let r_sin_el: Vec<f32> = (0..rows).map(|i| i as f32 * -0.11 + 0.5).collect();
        let cos_az: Vec<f32> = (0..a_bins).map(|a| math::f64::cos(a as f64 * 0.01) as f32).collect();
        let sin_az: Vec<f32> = (0..a_bins).map(|a| math::f64::sin(a as f64 * 0.01) as f32).collect();
        let t = BinTables {
            r_cos_el: &r_cos_el,
            r_sin_el: &r_sin_el,
            cos_az: &cos_az,
            sin_az: &sin_az,
            div_a: DivU32::new(a_bins as u32),
        };
        let n = s.bins();
        let bins: Vec<Bin> =
            (0..n + 13).map(|i| Bin { flat: ((i * 7919 + 3) % n) as u32, power: i as f32 + 0.25 }).collect();
        let run = |k: &Kernels| {
            let (mut x, mut y, mut z, mut p) =
                (vec![0.0f32; n + 13], vec![0.0; n + 13], vec![0.0; n + 13], vec![0.0; n + 13]);
            (k.prep.bins_to_xyz)(&t, &bins, PointsMut { x: &mut x, y: &mut y, z: &mut z, power: &mut p });
            [bits(&x), bits(&y), bits(&z), bits(&p)]
        };
        let want = run(generic());
        for (i, b) in bins.iter().enumerate() {
            let (re, a) = (b.flat as usize / a_bins, b.flat as usize % a_bins);
            let xyz = [r_cos_el[re] * cos_az[a], r_cos_el[re] * sin_az[a], r_sin_el[re], b.power];
            assert_eq!([want[0][i], want[1][i], want[2][i], want[3][i]], xyz.map(f32::to_bits), "A {a_bins} bin {i}");
        }
        for k in runnable_tables("bins_to_xyz_conforms") {
            assert_eq!(run(k), want, "{:?} A {a_bins}", k.set);
        }
    }
}

/// The normalised log intensity: every set gives libm's bits (the portable
/// kernel) on a stride over every normal positive float plus the edges of
/// `logf`'s reduction, and on vectors with zero, subnormal, negative and
/// non-finite powers (where the SIMD kernels fall back).
#[test]
fn intensity_conforms() {
    let mut xs: Vec<f32> = (0x0080_0000u32..0x7f80_0000).step_by(257).map(f32::from_bits).collect();
    xs.extend([1.0, f32::MIN_POSITIVE, f32::MAX, 0.5, 2.0, core::f32::consts::SQRT_2, 0.70710677]);
    xs.extend((0..64).map(|i| f32::from_bits(0x3f35_04f3 + i - 32)));
    xs.extend([0.0, 1e-40, -1.0, f32::INFINITY, f32::NAN, 3.0, 4.0, 5.0, 6.0]);
    let (lo, hi) = (math::ln(0.25), math::ln(9.0e6));
    let run = |k: &Kernels| {
        let mut ic = vec![0.0f32; xs.len()];
        (k.prep.intensity)(&xs, lo, hi, &mut ic);
        bits(&ic)
    };
    let want = run(generic());
    for (w, &x) in want.iter().zip(&xs) {
        assert_eq!(*w, ((math::ln(x) - lo) / (hi - lo)).to_bits(), "{x:e}");
    }
    for k in runnable_tables("intensity_conforms") {
        assert_eq!(run(k), want, "{:?}", k.set);
    }
}

/// The detection lookup: every set marks the same voxels, counts the same
/// hits and leaves the bitmap all zero.
#[test]
fn mark_detections_conforms() {
    let keys: Vec<u32> = (0..3000u32).map(|i| i * 7 + (i % 5)).collect();
    let dets: Vec<u32> = (0..5000u32).map(|i| (i * 13) % 23_000).chain([OUTSIDE_FOV, OUTSIDE_GRID]).collect();
    let words = 23_000usize.div_ceil(64) + 1;
    let run = |k: &Kernels| {
        let (mut bitmap, mut rank, mut rpc) = (vec![0u64; words], vec![0u32; words], vec![0.0f32; keys.len() + 1]);
        let hits = (k.prep.mark_detections)(&keys, &dets, &mut bitmap, &mut rank, &mut rpc);
        assert!(bitmap.iter().all(|&w| w == 0), "{:?}", k.set);
        (hits, bits(&rpc))
    };
    let want = run(generic());
    let hits = dets.iter().filter(|d| keys.binary_search(d).is_ok()).count();
    assert_eq!(want.0, hits);
    for (i, k) in keys.iter().enumerate() {
        assert_eq!(want.1[i] == 1.0f32.to_bits(), dets.contains(k), "key {k}");
    }
    for k in runnable_tables("mark_detections_conforms") {
        assert_eq!(run(k), want, "{:?}", k.set);
    }
}
