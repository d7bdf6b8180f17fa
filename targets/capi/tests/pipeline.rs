//! The C ABI gives, bit for bit, what the Rust `Pipeline` gives on the same
//! model, frames and seeds: through a path, copied bytes and a blob read in
//! caller storage; on one thread and on two; in exactly
//! `semradiff_pipeline_arena_bytes` of arena.
//!
//! std build only (the no_std paths: `src/nostd_tests.rs`).
#![cfg(feature = "std")]

mod common;

use common::*;
use semradiff::semradiff_status::*;
use semradiff::*;
use semradiff_runtime::kernels::Serial;
use semradiff_runtime::radar::Pose;
use semradiff_runtime::semradiff::model::{InferOptions, ModelLimits};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use semradiff_runtime::Arena;
use semradiff_tools::model_io::ModelFile;
use std::ptr;

const FRAMES: usize = 4;

/// Points (x, y, z bits and label) and (m, l, n) per frame, from Rust.
fn rust_reference(model: &str, frames: &Frames, seed0: u64) -> Vec<(Vec<[u32; 4]>, [u64; 3])> {
    let file = ModelFile::open(&model_path(model)).unwrap();
    let cfg = file.config().clone();
    let limits = ModelLimits { max_edm_steps: 1, precision: file.precision(), ..ModelLimits::for_config(&cfg, 1) };
    let mut buf = vec![0u8; Pipeline::plan(&cfg, &limits).unwrap().bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut pipe = Pipeline::new(&cfg, &limits, &file, &mut arena).unwrap();
    let mut out = Vec::new();
    for (i, (cube, p)) in frames.cubes.iter().zip(&frames.poses).enumerate() {
        let pose = Pose::from_translation_quaternion(p.translation_m, p.quaternion_xyzw).unwrap();
        pipe.push_frame(cube, &pose).unwrap();
        let opts = InferOptions { seed: seed0 + i as u64, sampler: None, clock: None, edm_on_student: false };
        let s = pipe.infer(&opts, &Serial).unwrap();
        let pts = pipe
            .points()
            .iter()
            .map(|p| [p.position[0].to_bits(), p.position[1].to_bits(), p.position[2].to_bits(), p.label])
            .collect();
        out.push((pts, [s.model.m as u64, s.model.l as u64, s.model.n as u64]));
    }
    out
}

/// The same through the C ABI on `m` with `limits`.
fn c_run(
    m: *const semradiff_model,
    limits: &semradiff_limits,
    frames: &Frames,
    seed0: u64,
) -> Vec<(Vec<[u32; 4]>, [u64; 3])> {
    let mut pipe = Pipe::new(m, limits);
    let mut out = Vec::new();
    for (i, (cube, pose)) in frames.cubes.iter().zip(&frames.poses).enumerate() {
        ok(pipe.push(cube, pose));
        assert!(pipe.points().is_empty(), "a push invalidates the points");
        let (st, stats) = pipe.infer(seed0 + i as u64, None);
        ok(st);
        let pts: Vec<[u32; 4]> =
            pipe.points().iter().map(|p| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits(), p.label]).collect();
        assert_eq!(stats.n as usize, pts.len(), "stats.n is the point count");
        assert_eq!(stats.frames as usize, (i + 1).min(5), "frames accumulated");
        assert_eq!(stats.voxels, stats.m);
        assert!(stats.stage1_ns > 0 && stats.stage2_ns > 0, "std times the stages: {stats:?}");
        out.push((pts, [stats.m, stats.l, stats.n]));
    }
    out
}

#[test]
fn the_c_abi_gives_the_rust_pipelines_points_bit_for_bit() {
    let frames = frames(21, FRAMES);
    let want = rust_reference("tiny-int8.srb", &frames, 100);
    assert!(want.iter().any(|(p, _)| !p.is_empty()), "the frames give points (else the test proves nothing)");
    let labels: std::collections::BTreeSet<u32> = want.iter().flat_map(|(p, _)| p.iter().map(|q| q[3])).collect();
    assert!(labels.iter().all(|l| (1..5).contains(l)), "{labels:?}");

    // By path.
    let m = open("tiny-int8.srb");
    let limits = default_limits(m);
    assert_eq!(limits.max_edm_steps, 1);
    assert_eq!(limits.threads, 1);
    assert_eq!(c_run(m, &limits, &frames, 100), want, "by path");
    // SAFETY: opened above, closed once.
    unsafe { semradiff_model_close(m) };

    // Copied bytes (any alignment: offset by one byte).
    let bytes = std::fs::read(model_path("tiny-int8.srb")).unwrap();
    let mut shifted = vec![0u8; bytes.len() + 1];
    shifted[1..].copy_from_slice(&bytes);
    let mut m = ptr::null_mut();
    // SAFETY: readable bytes, a writable out.
    ok(unsafe { semradiff_model_open_bytes(shifted[1..].as_ptr(), bytes.len(), &mut m) });
    drop(shifted);
    assert_eq!(c_run(m, &limits, &frames, 100), want, "copied bytes");
    // SAFETY: opened above, closed once.
    unsafe { semradiff_model_close(m) };

    // In place, in caller storage; the model closed right after create.
    let blob = Aligned::copy(&bytes);
    let mut storage = Aligned::zeroed(semradiff_model_storage_bytes());
    let mut m = ptr::null_mut();
    // SAFETY: aligned storage and blob that outlive the model.
    ok(unsafe { semradiff_model_init(storage.ptr(), storage.len(), blob.bytes().as_ptr(), blob.len(), &mut m) });
    assert_eq!(m.cast::<std::ffi::c_void>(), storage.ptr(), "the handle is in the storage");
    let mut pipe = Pipe::new(m, &limits);
    // SAFETY: init'ed above, closed once (drops in place).
    unsafe { semradiff_model_close(m) };
    drop(blob);
    for (i, (cube, pose)) in frames.cubes.iter().zip(&frames.poses).enumerate() {
        ok(pipe.push(cube, pose));
        ok(pipe.infer(100 + i as u64, None).0);
        let pts: Vec<[u32; 4]> =
            pipe.points().iter().map(|p| [p.x.to_bits(), p.y.to_bits(), p.z.to_bits(), p.label]).collect();
        assert_eq!(pts, want[i].0, "in place, frame {i}");
    }
}

#[test]
fn two_threads_give_the_bits_of_one() {
    let frames = frames(5, 3);
    let m = open("tiny-int8.srb");
    let one = default_limits(m);
    let two = semradiff_limits { threads: 2, ..one };
    let a = c_run(m, &one, &frames, 7);
    let b = c_run(m, &two, &frames, 7);
    assert!(a.iter().any(|(p, _)| !p.is_empty()));
    assert_eq!(a, b);
    // SAFETY: opened above, closed once.
    unsafe { semradiff_model_close(m) };
}

#[test]
fn arena_bytes_is_exactly_what_create_uses() {
    let m = open("tiny-int8.srb");
    for limits in [
        default_limits(m),
        semradiff_limits { max_edm_steps: 3, threads: 2, ..default_limits(m) },
        semradiff_limits {
            precision: semradiff_precision::SEMRADIFF_PRECISION_F32 as u32,
            max_voxels: 20_000,
            ..default_limits(m)
        },
    ] {
        let mut need = 0;
        // SAFETY: live model, readable limits, writable out.
        ok(unsafe { semradiff_pipeline_arena_bytes(m, &limits, &mut need) });
        let mut arena = Aligned::zeroed(need);
        let mut p = ptr::null_mut();
        // SAFETY: one byte short is refused before anything is written.
        let st = unsafe { semradiff_pipeline_create(m, &limits, arena.ptr(), need - 1, &mut p) };
        fails(st, SEMRADIFF_ERR_TOO_SMALL, &["`arena`"]);
        // SAFETY: an aligned arena of exactly `need` bytes.
        ok(unsafe { semradiff_pipeline_create(m, &limits, arena.ptr(), need, &mut p) });
        let mut used = 0;
        // SAFETY: live pipeline, writable out.
        ok(unsafe { semradiff_pipeline_arena_used(p, &mut used) });
        assert_eq!(used, need, "{limits:?}: the high-water mark is the plan");
        // SAFETY: created above, destroyed once, before the arena.
        unsafe { semradiff_pipeline_destroy(p) };
    }
    // More EDM steps plan a bigger sampler; F32 weights take more than int8.
    let size = |l: semradiff_limits| {
        let mut n = 0;
        // SAFETY: as above.
        ok(unsafe { semradiff_pipeline_arena_bytes(m, &l, &mut n) });
        n
    };
    let base = default_limits(m);
    assert!(size(semradiff_limits { max_edm_steps: 40, ..base }) > size(base));
    let f32 = semradiff_limits { precision: semradiff_precision::SEMRADIFF_PRECISION_F32 as u32, ..base };
    assert!(size(f32) > size(base));
    // SAFETY: opened above, closed once.
    unsafe { semradiff_model_close(m) };
}

#[test]
fn the_point_struct_is_16_bytes_xyz_then_label() {
    use std::mem::{offset_of, size_of};
    assert_eq!(size_of::<semradiff_point>(), 16);
    assert_eq!(
        [offset_of!(semradiff_point, x), offset_of!(semradiff_point, y), offset_of!(semradiff_point, z)],
        [0, 4, 8]
    );
    assert_eq!(offset_of!(semradiff_point, label), 12);
    assert_eq!(size_of::<semradiff_pose>(), 64);
    assert_eq!(size_of::<semradiff_limits>(), 24);
}

#[test]
fn model_queries_and_a_safetensors_model() {
    for (name, precision) in [
        ("tiny-int8.srb", semradiff_precision::SEMRADIFF_PRECISION_INT8),
        ("tiny.safetensors", semradiff_precision::SEMRADIFF_PRECISION_F32),
    ] {
        let m = open(name);
        let (mut shape, mut classes, mut p) =
            (semradiff_cube_shape::default(), 0u32, semradiff_precision::SEMRADIFF_PRECISION_MODEL);
        // SAFETY: live model, writable outs.
        unsafe {
            ok(semradiff_model_cube_shape(m, &mut shape));
            ok(semradiff_model_classes(m, &mut classes));
            ok(semradiff_model_precision(m, &mut p));
        }
        assert_eq!((shape.range_bins, shape.elevation_bins, shape.azimuth_bins), (48, 32, 64), "{name}");
        assert_eq!(classes, 5);
        assert_eq!(p, precision, "{name}");
        let limits = default_limits(m);
        assert_eq!(limits.precision, semradiff_precision::SEMRADIFF_PRECISION_MODEL as u32);
        let frames = frames(3, 1);
        let got = c_run(m, &limits, &frames, 1);
        assert_eq!(got, rust_reference(name, &frames, 1), "{name}");
        // SAFETY: opened above, closed once.
        unsafe { semradiff_model_close(m) };
    }
}
