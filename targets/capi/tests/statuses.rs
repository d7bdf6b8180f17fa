//! Every status of the C ABI, produced through the `extern "C"` functions,
//! with its message (what and where). UNSUPPORTED is the no_std build's
//! (see `src/nostd_tests.rs`, run with `--no-default-features`).
//!
//! std build only (the no_std paths: `src/nostd_tests.rs`).
#![cfg(feature = "std")]

mod common;

use common::*;
use semradiff::semradiff_status::*;
use semradiff::*;
use std::ffi::CString;
use std::ptr;

#[test]
fn every_status_has_its_name_and_unknown_values_are_unknown() {
    let name = |v: u32| {
        // SAFETY: a static NUL-terminated string.
        unsafe { std::ffi::CStr::from_ptr(semradiff_status_name(v)) }.to_str().unwrap().to_string()
    };
    let all = [
        (SEMRADIFF_OK, "SEMRADIFF_OK"),
        (SEMRADIFF_ERR_NULL, "SEMRADIFF_ERR_NULL"),
        (SEMRADIFF_ERR_MISALIGNED, "SEMRADIFF_ERR_MISALIGNED"),
        (SEMRADIFF_ERR_TOO_SMALL, "SEMRADIFF_ERR_TOO_SMALL"),
        (SEMRADIFF_ERR_MODEL, "SEMRADIFF_ERR_MODEL"),
        (SEMRADIFF_ERR_LIMITS, "SEMRADIFF_ERR_LIMITS"),
        (SEMRADIFF_ERR_CUBE, "SEMRADIFF_ERR_CUBE"),
        (SEMRADIFF_ERR_POSE, "SEMRADIFF_ERR_POSE"),
        (SEMRADIFF_ERR_ARGUMENT, "SEMRADIFF_ERR_ARGUMENT"),
        (SEMRADIFF_ERR_NO_FRAMES, "SEMRADIFF_ERR_NO_FRAMES"),
        (SEMRADIFF_ERR_IO, "SEMRADIFF_ERR_IO"),
        (SEMRADIFF_ERR_UNSUPPORTED, "SEMRADIFF_ERR_UNSUPPORTED"),
        (SEMRADIFF_ERR_INTERNAL, "SEMRADIFF_ERR_INTERNAL"),
    ];
    for (i, (s, n)) in all.iter().enumerate() {
        assert_eq!(*s as u32, i as u32, "{n} has value {i}");
        assert_eq!(name(*s as u32), *n);
    }
    for v in [13, 99, u32::MAX] {
        assert_eq!(name(v), "unknown");
    }
}

#[test]
fn version_abi_and_kernels_are_static_strings() {
    // SAFETY: static NUL-terminated strings.
    let (v, k) =
        unsafe { (std::ffi::CStr::from_ptr(semradiff_version()), std::ffi::CStr::from_ptr(semradiff_kernels())) };
    assert_eq!(v.to_str().unwrap(), env!("CARGO_PKG_VERSION"));
    assert_eq!(semradiff_abi_version(), SEMRADIFF_ABI_VERSION);
    assert_eq!(k.to_str().unwrap(), semradiff_runtime::kernels::kernel_set().name());
}

#[test]
fn null_pointers_are_refused_by_name() {
    let m = open("tiny-int8.srb");
    let limits = default_limits(m);
    let mut pipe = Pipe::new(m, &limits);
    let (mut model_out, mut pipe_out) = (ptr::null_mut(), ptr::null_mut());
    let mut storage = Aligned::zeroed(semradiff_model_storage_bytes());
    let blob = Aligned::copy(&std::fs::read(model_path("tiny-int8.srb")).unwrap());
    let (mut n, mut u, mut shape, mut prec) =
        (0usize, 0u32, semradiff_cube_shape::default(), semradiff_precision::SEMRADIFF_PRECISION_MODEL);
    let mut l = limits;
    let mut arena = Aligned::zeroed(64);
    let cube = vec![0.0f32; tiny_cube_len(m)];
    let pose = pose_at(0.0);
    let (mut pts, mut count) = (ptr::null(), 0usize);
    let null = SEMRADIFF_ERR_NULL;
    // SAFETY: every pointer is valid or NULL; the library checks NULL first.
    unsafe {
        let s = storage.ptr();
        let b = blob.bytes().as_ptr();
        let bl = blob.len();
        let sl = storage.len();
        fails(
            semradiff_model_init(ptr::null_mut(), sl, b, bl, &mut model_out),
            null,
            &["semradiff_model_init", "`storage`"],
        );
        fails(semradiff_model_init(s, sl, ptr::null(), bl, &mut model_out), null, &["`bytes`"]);
        fails(semradiff_model_init(s, sl, b, bl, ptr::null_mut()), null, &["`out`"]);
        fails(
            semradiff_model_open_bytes(ptr::null(), 10, &mut model_out),
            null,
            &["semradiff_model_open_bytes", "`bytes`"],
        );
        fails(semradiff_model_open_bytes(b, bl, ptr::null_mut()), null, &["`out`"]);
        fails(semradiff_model_open_path(ptr::null(), &mut model_out), null, &["semradiff_model_open_path", "`path`"]);
        let path = CString::new("x").unwrap();
        fails(semradiff_model_open_path(path.as_ptr(), ptr::null_mut()), null, &["`out`"]);
        fails(semradiff_model_cube_shape(ptr::null(), &mut shape), null, &["semradiff_model_cube_shape", "`model`"]);
        fails(semradiff_model_cube_shape(m, ptr::null_mut()), null, &["`out`"]);
        fails(semradiff_model_default_limits(ptr::null(), &mut l), null, &["`model`"]);
        fails(semradiff_model_default_limits(m, ptr::null_mut()), null, &["semradiff_model_default_limits", "`out`"]);
        fails(semradiff_model_precision(ptr::null(), &mut prec), null, &["semradiff_model_precision", "`model`"]);
        fails(semradiff_model_precision(m, ptr::null_mut()), null, &["`out`"]);
        fails(semradiff_model_classes(ptr::null(), &mut u), null, &["semradiff_model_classes", "`model`"]);
        fails(semradiff_model_classes(m, ptr::null_mut()), null, &["`out`"]);
        fails(
            semradiff_pipeline_arena_bytes(ptr::null(), &limits, &mut n),
            null,
            &["semradiff_pipeline_arena_bytes", "`model`"],
        );
        fails(semradiff_pipeline_arena_bytes(m, ptr::null(), &mut n), null, &["`limits`"]);
        fails(semradiff_pipeline_arena_bytes(m, &limits, ptr::null_mut()), null, &["`out_bytes`"]);
        let a = arena.ptr();
        fails(
            semradiff_pipeline_create(ptr::null(), &limits, a, 64, &mut pipe_out),
            null,
            &["semradiff_pipeline_create", "`model`"],
        );
        fails(semradiff_pipeline_create(m, ptr::null(), a, 64, &mut pipe_out), null, &["`limits`"]);
        fails(semradiff_pipeline_create(m, &limits, ptr::null_mut(), 64, &mut pipe_out), null, &["`arena`"]);
        fails(semradiff_pipeline_create(m, &limits, a, 64, ptr::null_mut()), null, &["`out`"]);
        let p = pipe.p;
        fails(
            semradiff_pipeline_push_frame(ptr::null_mut(), cube.as_ptr(), cube.len(), &pose),
            null,
            &["semradiff_pipeline_push_frame", "`pipeline`"],
        );
        fails(semradiff_pipeline_push_frame(p, ptr::null(), cube.len(), &pose), null, &["`cube`"]);
        fails(semradiff_pipeline_push_frame(p, cube.as_ptr(), cube.len(), ptr::null()), null, &["`pose`"]);
        fails(
            semradiff_pipeline_infer(ptr::null_mut(), 1, ptr::null(), ptr::null_mut()),
            null,
            &["semradiff_pipeline_infer", "`pipeline`"],
        );
        fails(
            semradiff_pipeline_points(ptr::null(), &mut pts, &mut count),
            null,
            &["semradiff_pipeline_points", "`pipeline`"],
        );
        fails(semradiff_pipeline_points(p, ptr::null_mut(), &mut count), null, &["`points`"]);
        fails(semradiff_pipeline_points(p, &mut pts, ptr::null_mut()), null, &["`count`"]);
        fails(semradiff_pipeline_reset(ptr::null_mut()), null, &["semradiff_pipeline_reset", "`pipeline`"]);
        fails(semradiff_pipeline_frames(ptr::null(), &mut n), null, &["semradiff_pipeline_frames", "`pipeline`"]);
        fails(semradiff_pipeline_frames(p, ptr::null_mut()), null, &["`out`"]);
        fails(
            semradiff_pipeline_arena_used(ptr::null(), &mut n),
            null,
            &["semradiff_pipeline_arena_used", "`pipeline`"],
        );
        fails(semradiff_pipeline_arena_used(p, ptr::null_mut()), null, &["`out`"]);
        // The void functions accept NULL.
        semradiff_pipeline_destroy(ptr::null_mut());
        semradiff_model_close(ptr::null_mut());
        // Stats may be NULL (after a push, infer succeeds without them).
        ok(pipe.push(&cube, &pose));
        ok(semradiff_pipeline_infer(p, 1, ptr::null(), ptr::null_mut()));
    }
    drop(pipe);
    // SAFETY: opened above, closed once.
    unsafe { semradiff_model_close(m) };
}

#[test]
fn storage_and_arenas_must_be_aligned_and_long_enough() {
    let bytes = std::fs::read(model_path("tiny-int8.srb")).unwrap();
    let blob = Aligned::copy(&bytes);
    let need = semradiff_model_storage_bytes();
    let mut storage = Aligned::zeroed(need + 64);
    let mut m = ptr::null_mut();
    // SAFETY: valid buffers; misaligned / short ones are refused before use.
    unsafe {
        let s = storage.ptr();
        let b = blob.bytes().as_ptr();
        fails(
            semradiff_model_init(s.cast::<u8>().add(8).cast(), need, b, blob.len(), &mut m),
            SEMRADIFF_ERR_MISALIGNED,
            &["`storage`", "64-byte aligned"],
        );
        let msg =
            fails(semradiff_model_init(s, need - 1, b, blob.len(), &mut m), SEMRADIFF_ERR_TOO_SMALL, &["`storage`"]);
        assert!(msg.contains(&format!("has {} bytes", need - 1)) && msg.contains(&format!("= {need} needed")), "{msg}");
        // A blob read in place must be 64-byte aligned.
        let mut off = Aligned::zeroed(bytes.len() + 1);
        off.bytes_mut()[1..].copy_from_slice(&bytes);
        fails(
            semradiff_model_init(s, need, off.bytes().as_ptr().add(1), bytes.len(), &mut m),
            SEMRADIFF_ERR_MISALIGNED,
            &["`bytes`", "not 64-byte aligned"],
        );
        assert!(m.is_null(), "no handle on failure");
        m = ptr::NonNull::<semradiff_model>::dangling().as_ptr();
        fails(
            semradiff_model_init(s, need, off.bytes().as_ptr().add(1), bytes.len(), &mut m),
            SEMRADIFF_ERR_MISALIGNED,
            &["`bytes`"],
        );
        assert!(m.is_null(), "a failed init writes NULL to `*out`");
        ok(semradiff_model_init(s, need, b, blob.len(), &mut m));
    }
    let limits = default_limits(m);
    let mut need = 0;
    // SAFETY: live model, readable limits, writable out.
    ok(unsafe { semradiff_pipeline_arena_bytes(m, &limits, &mut need) });
    let mut arena = Aligned::zeroed(need + 64);
    // A failed create writes NULL over whatever `*out` held.
    let mut p = ptr::NonNull::<semradiff_pipeline>::dangling().as_ptr();
    // SAFETY: as above.
    unsafe {
        let a = arena.ptr();
        fails(
            semradiff_pipeline_create(m, &limits, a.cast::<u8>().add(32).cast(), need, &mut p),
            SEMRADIFF_ERR_MISALIGNED,
            &["`arena`"],
        );
        let msg = fails(
            semradiff_pipeline_create(m, &limits, a, need - 1, &mut p),
            SEMRADIFF_ERR_TOO_SMALL,
            &["semradiff_pipeline_create", "`arena`"],
        );
        assert!(msg.contains(&format!("has {} bytes", need - 1)) && msg.contains(&format!("= {need} needed")), "{msg}");
        assert!(p.is_null());
        semradiff_model_close(m);
    }
}

#[test]
fn refused_model_bytes_are_model_errors() {
    let bytes = std::fs::read(model_path("tiny-int8.srb")).unwrap();
    let open_bytes = |b: &[u8]| {
        let mut m = ptr::null_mut();
        // SAFETY: `b.len()` readable bytes, a writable out.
        let st = unsafe { semradiff_model_open_bytes(b.as_ptr(), b.len(), &mut m) };
        assert!(m.is_null() || st == SEMRADIFF_OK);
        st
    };
    let model = SEMRADIFF_ERR_MODEL;
    fails(open_bytes(&bytes[..1000]), model, &["semradiff_model_open_bytes", "invalid blob", "truncated"]);
    let mut corrupt = bytes.clone();
    let at = corrupt.len() - 100;
    corrupt[at] ^= 0x40;
    fails(open_bytes(&corrupt), model, &["invalid blob", "corrupt", "CRC-32"]);
    fails(open_bytes(b"this is not a model file at all"), model, &["not a safetensors file or blob"]);
    fails(open_bytes(&[]), model, &["not a safetensors file or blob"]);
    // The same checks on a blob read in place.
    let blob = Aligned::copy(&corrupt);
    let mut storage = Aligned::zeroed(semradiff_model_storage_bytes());
    let mut m = ptr::null_mut();
    // SAFETY: aligned storage and bytes of the given lengths, a writable out.
    let st = unsafe { semradiff_model_init(storage.ptr(), storage.len(), blob.bytes().as_ptr(), blob.len(), &mut m) };
    fails(st, model, &["semradiff_model_init", "corrupt"]);

    // safetensors: a stray tensor name, a NaN weight, a bad configuration,
    // then tensors that do not fit the configuration (refused at create).
    use semradiff_runtime::semradiff::model::ModelConfig;
    use semradiff_tools::model_io::file::safetensors_bytes;
    let cfg = ModelConfig::preset("tiny").unwrap();
    let st_file = |tensors: &[(&str, f32)]| {
        let t: Vec<(String, Vec<usize>, Vec<f32>)> =
            tensors.iter().map(|(n, v)| (n.to_string(), vec![2], vec![0.5, *v])).collect();
        safetensors_bytes(&cfg, "tiny", &[], &t).unwrap()
    };
    fails(
        open_bytes(&st_file(&[("stage1.a", 1.0), ("extra.weight", 1.0)])),
        model,
        &["unknown tensor", "extra.weight"],
    );
    fails(open_bytes(&st_file(&[("stage1.a", f32::NAN)])), model, &["stage1.a", "NaN", "flat index 1"]);
    let bad_cfg = {
        let mut c = cfg.clone();
        c.classes = 1;
        let t = vec![("stage1.a".to_string(), vec![1], vec![0.0f32])];
        safetensors_bytes(&c, "tiny", &[], &t).unwrap()
    };
    fails(open_bytes(&bad_cfg), model, &["configuration", "classes"]);
    let shapes = st_file(&[("stage1.a", 1.0)]);
    let mut m = ptr::null_mut();
    // SAFETY: readable bytes, a writable out.
    ok(unsafe { semradiff_model_open_bytes(shapes.as_ptr(), shapes.len(), &mut m) });
    let limits = default_limits(m);
    let mut need = 0;
    // SAFETY: live model, readable limits, writable out.
    ok(unsafe { semradiff_pipeline_arena_bytes(m, &limits, &mut need) });
    let mut arena = Aligned::zeroed(need);
    let mut p = ptr::null_mut();
    // SAFETY: an aligned arena of `need` bytes.
    let st = unsafe { semradiff_pipeline_create(m, &limits, arena.ptr(), need, &mut p) };
    fails(st, model, &["semradiff_pipeline_create", "loading the model", "weights do not match", "missing"]);
    // SAFETY: opened above, closed once.
    unsafe { semradiff_model_close(m) };
}

#[test]
fn paths_that_cannot_be_read_are_io_errors() {
    let mut m = ptr::null_mut();
    let missing = CString::new(model_path("no-such-model.srb").to_str().unwrap()).unwrap();
    // SAFETY: a NUL-terminated path, a writable out.
    let st = unsafe { semradiff_model_open_path(missing.as_ptr(), &mut m) };
    fails(st, SEMRADIFF_ERR_IO, &["semradiff_model_open_path", "cannot read the model", "no-such-model.srb"]);
    let dir = CString::new(model_path("").to_str().unwrap()).unwrap();
    // SAFETY: as above.
    let st = unsafe { semradiff_model_open_path(dir.as_ptr(), &mut m) };
    fails(st, SEMRADIFF_ERR_IO, &["not a regular file"]);
    let not_utf8 = [b'm', 0xff, 0xfe, 0];
    // SAFETY: a NUL-terminated byte string.
    let st = unsafe { semradiff_model_open_path(not_utf8.as_ptr().cast(), &mut m) };
    fails(st, SEMRADIFF_ERR_ARGUMENT, &["`path` is not UTF-8"]);
    assert!(m.is_null());
}

#[test]
fn invalid_limits_are_refused() {
    let m = open("tiny-int8.srb");
    let base = default_limits(m);
    let mut need = 0;
    let try_limits = |l: semradiff_limits, need: &mut usize| {
        // SAFETY: live model, readable limits, writable out.
        unsafe { semradiff_pipeline_arena_bytes(m, &l, need) }
    };
    let limits = SEMRADIFF_ERR_LIMITS;
    fails(
        try_limits(semradiff_limits { threads: 0, ..base }, &mut need),
        limits,
        &["`limits.threads` is 0", "1..=256"],
    );
    fails(try_limits(semradiff_limits { threads: 257, ..base }, &mut need), limits, &["`limits.threads` is 257"]);
    fails(
        try_limits(semradiff_limits { max_edm_steps: 0, ..base }, &mut need),
        limits,
        &["`limits.max_edm_steps` is 0"],
    );
    fails(try_limits(semradiff_limits { max_edm_steps: 1001, ..base }, &mut need), limits, &["1..=1000"]);
    let msg = fails(
        try_limits(semradiff_limits { max_voxels: base.max_voxels - 1, ..base }, &mut need),
        limits,
        &["`limits.max_voxels`"],
    );
    assert!(msg.contains(&format!("below the model's M = {}", base.max_voxels)), "{msg}");
    fails(
        try_limits(semradiff_limits { max_voxels: u64::MAX, ..base }, &mut need),
        limits,
        &["`limits.max_voxels`", "above the model grid's 131072 voxels"],
    );
    ok(try_limits(semradiff_limits { max_voxels: 64 * 64 * 32, ..base }, &mut need));
    fails(
        try_limits(semradiff_limits { precision: 5, ..base }, &mut need),
        SEMRADIFF_ERR_ARGUMENT,
        &["`limits.precision` is 5"],
    );
    // 0 means M: the same plan as M itself.
    let (mut a, mut b) = (0, 0);
    ok(try_limits(semradiff_limits { max_voxels: 0, ..base }, &mut a));
    ok(try_limits(base, &mut b));
    assert_eq!(a, b);
    // SAFETY: opened above, closed once.
    unsafe { semradiff_model_close(m) };
}

#[test]
fn bad_frames_are_cube_or_pose_errors_and_leave_the_ring_unchanged() {
    let m = open("tiny-int8.srb");
    let mut pipe = Pipe::new(m, &default_limits(m));
    let len = tiny_cube_len(m);
    let mut cube = vec![0.0f32; len];
    let frames_in = |p: &Pipe| {
        let mut n = 0;
        // SAFETY: live pipeline, writable out.
        ok(unsafe { semradiff_pipeline_frames(p.p, &mut n) });
        n
    };
    let cube_err = SEMRADIFF_ERR_CUBE;
    let msg = fails(
        pipe.push(&cube[..1000], &pose_at(0.0)),
        cube_err,
        &["semradiff_pipeline_push_frame", "`cube` has 1000 elements"],
    );
    assert!(msg.contains(&format!("expected {len}")) && msg.contains("48 x 32 x 64"), "{msg}");
    cube[77] = f32::NAN;
    fails(pipe.push(&cube, &pose_at(0.0)), cube_err, &["NaN", "flat index 77"]);
    cube[77] = -1.0;
    fails(pipe.push(&cube, &pose_at(0.0)), cube_err, &["negative", "flat index 77"]);
    cube[77] = f32::INFINITY;
    fails(pipe.push(&cube, &pose_at(0.0)), cube_err, &["infinite", "flat index 77"]);
    cube[77] = 0.0;
    // A cube pointer that is not 4-byte aligned (never read).
    let bytes = vec![0u8; len * 4 + 4];
    let off = (0..4).find(|i| (bytes.as_ptr() as usize + i) % 4 == 1).unwrap();
    // SAFETY: the pointer is refused before it is read.
    let st = unsafe { semradiff_pipeline_push_frame(pipe.p, bytes.as_ptr().add(off).cast(), len, &pose_at(0.0)) };
    fails(st, SEMRADIFF_ERR_MISALIGNED, &["`cube`", "4-byte aligned"]);

    let pose = SEMRADIFF_ERR_POSE;
    let q2 = semradiff_pose { quaternion_xyzw: [0.0, 0.0, 0.0, 2.0], ..pose_at(0.0) };
    fails(pipe.push(&cube, &q2), pose, &["`pose`", "quaternion norm"]);
    let nan_t = semradiff_pose { translation_m: [0.0, f64::NAN, 0.0], ..pose_at(0.0) };
    fails(pipe.push(&cube, &nan_t), pose, &["non-finite translation or quaternion"]);
    fails(pipe.push(&cube, &pose_at(f64::NAN)), pose, &["`pose.timestamp_s` is NaN"]);
    assert_eq!(frames_in(&pipe), 0, "nothing entered the ring");
    ok(pipe.push(&cube, &pose_at(2.0)));
    ok(pipe.push(&cube, &pose_at(2.0)));
    fails(pipe.push(&cube, &pose_at(1.5)), pose, &["`pose.timestamp_s` = 1.5 s goes back", "2 s"]);
    assert_eq!(frames_in(&pipe), 2);
    // Reset forgets the frames and the last timestamp.
    // SAFETY: live pipeline.
    ok(unsafe { semradiff_pipeline_reset(pipe.p) });
    assert_eq!(frames_in(&pipe), 0);
    ok(pipe.push(&cube, &pose_at(1.5)));
    drop(pipe);
    // SAFETY: opened above, closed once.
    unsafe { semradiff_model_close(m) };
}

#[test]
fn bad_samplers_and_inference_without_frames_are_refused() {
    let m = open("tiny-int8.srb");
    let mut pipe = Pipe::new(m, &default_limits(m));
    let cube = vec![0.0f32; tiny_cube_len(m)];
    let (st, _) = pipe.infer(1, None);
    fails(st, SEMRADIFF_ERR_NO_FRAMES, &["semradiff_pipeline_infer", "no frame has been pushed"]);
    ok(pipe.push(&cube, &pose_at(0.0)));
    let arg = SEMRADIFF_ERR_ARGUMENT;
    fails(pipe.infer(1, Some("bogus")).0, arg, &["`sampler` \"bogus\"", "expected cd, cd:N"]);
    fails(pipe.infer(1, Some("cd:9")).0, arg, &["cd:N needs 1 <= N <= 8"]);
    fails(pipe.infer(1, Some("edm:5")).0, arg, &["edm:5 needs 5 EDM steps", "`limits.max_edm_steps` = 1"]);
    // The bundled model ships its EDM teacher: edm:1 runs on it.
    ok(pipe.infer(1, Some("edm:1")).0);
    let not_utf8 = [b'c', 0xc3, 0];
    // SAFETY: a NUL-terminated byte string, NULL stats.
    let st = unsafe { semradiff_pipeline_infer(pipe.p, 1, not_utf8.as_ptr().cast(), ptr::null_mut()) };
    fails(st, arg, &["`sampler` is not UTF-8"]);
    ok(pipe.infer(1, Some("cd:2")).0);
    // SAFETY: live pipeline.
    ok(unsafe { semradiff_pipeline_reset(pipe.p) });
    fails(pipe.infer(1, None).0, SEMRADIFF_ERR_NO_FRAMES, &["no frame"]);
    drop(pipe);
    // SAFETY: opened above, closed once.
    unsafe { semradiff_model_close(m) };
}

#[test]
fn a_panic_is_caught_at_the_boundary_as_internal() {
    let st = semradiff::guard::run("semradiff_test_call", || panic!("boom at the boundary"));
    fails(st, SEMRADIFF_ERR_INTERNAL, &["semradiff_test_call: internal error", "boom at the boundary"]);
    // SAFETY: a static NUL-terminated string.
    let name = unsafe { std::ffi::CStr::from_ptr(semradiff_status_name(st as u32)) };
    assert_eq!(name.to_str().unwrap(), "SEMRADIFF_ERR_INTERNAL");
}

#[test]
fn messages_are_per_thread() {
    let mut m = ptr::null_mut();
    // SAFETY: a NULL path is refused.
    let st = unsafe { semradiff_model_open_path(ptr::null(), &mut m) };
    fails(st, SEMRADIFF_ERR_NULL, &["`path` is NULL"]);
    let other = std::thread::spawn(last_error).join().unwrap();
    assert_eq!(other, "", "another thread has no message");
    assert!(last_error().contains("`path` is NULL"), "this thread's message stays");
}

#[test]
fn edm_on_a_model_without_a_teacher_is_refused_not_run_on_the_student() {
    // The issue 21 student alone (model format v1: no `teacher.*` tensors).
    let m = open("candidate/cd-int8.srb");
    let mut pipe = Pipe::new(m, &default_limits(m));
    let cube = vec![0.0f32; tiny_cube_len(m)];
    ok(pipe.push(&cube, &pose_at(0.0)));
    let arg = SEMRADIFF_ERR_ARGUMENT;
    fails(pipe.infer(1, Some("edm:1")).0, arg, &["`sampler` edm:1", "this model has none (no teacher.* tensors)"]);
    ok(pipe.infer(1, Some("cd")).0);
    drop(pipe);
    // SAFETY: opened above, closed once.
    unsafe { semradiff_model_close(m) };
}
