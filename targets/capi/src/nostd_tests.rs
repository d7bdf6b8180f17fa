//! The no_std build's paths, on the host: `cargo test -p semradiff-capi
//! --no-default-features --lib`. One test, since the no_std message is one
//! static for the program.

use crate::semradiff_status::*;
use crate::*;
use core::ptr;
use std::vec;
use std::vec::Vec;

fn message() -> std::string::String {
    // SAFETY: the library's NUL-terminated message.
    unsafe { std::ffi::CStr::from_ptr(semradiff_last_error()) }.to_str().unwrap().into()
}

#[track_caller]
fn fails(st: semradiff_status, want: semradiff_status, needle: &str) {
    let msg = message();
    assert_eq!(st, want, "{msg}");
    assert!(msg.contains(needle), "`{needle}` not in: {msg}");
}

/// `bytes` at a 64-byte aligned address inside `buf`.
fn aligned(buf: &mut Vec<u8>, bytes: &[u8]) -> usize {
    buf.resize(bytes.len() + 64, 0);
    let off = buf.as_ptr().align_offset(64);
    buf[off..off + bytes.len()].copy_from_slice(bytes);
    off
}

#[test]
fn the_no_std_build_reads_preset_blobs_in_place_and_refuses_the_rest() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    let bytes = std::fs::read(root.join("tiny-int8.srb")).unwrap();
    let (mut blob_buf, mut store_buf) = (Vec::new(), Vec::new());
    let off = aligned(&mut blob_buf, &bytes);
    let s_off = aligned(&mut store_buf, &vec![0u8; semradiff_model_storage_bytes()]);
    let storage = store_buf[s_off..].as_mut_ptr().cast();
    let mut m = ptr::null_mut();
    // SAFETY: aligned storage and blob that outlive the model.
    unsafe {
        let b = blob_buf[off..].as_ptr();
        fails(semradiff_model_open_bytes(b, bytes.len(), &mut m), SEMRADIFF_ERR_UNSUPPORTED, "needs the std build");
        let path = c"models/tiny-int8.srb";
        fails(semradiff_model_open_path(path.as_ptr(), &mut m), SEMRADIFF_ERR_UNSUPPORTED, "needs the std build");
        let st = std::fs::read(root.join("tiny.safetensors")).unwrap();
        let mut st_buf = Vec::new();
        let st_off = aligned(&mut st_buf, &st);
        let r =
            semradiff_model_init(storage, semradiff_model_storage_bytes(), st_buf[st_off..].as_ptr(), st.len(), &mut m);
        fails(r, SEMRADIFF_ERR_UNSUPPORTED, "safetensors models need the std build");
        // A header naming no runtime preset (CRC fixed so that it parses).
        let mut custom = bytes.clone();
        let at = custom.windows(15).position(|w| w == b"\"preset\":\"tiny\"").unwrap();
        custom[at + 13] = b'x';
        custom[48..52].fill(0);
        let crc = semradiff_quant::crc32::crc32(&custom);
        custom[48..52].copy_from_slice(&crc.to_le_bytes());
        let mut c_buf = Vec::new();
        let c_off = aligned(&mut c_buf, &custom);
        let r = semradiff_model_init(
            storage,
            semradiff_model_storage_bytes(),
            c_buf[c_off..].as_ptr(),
            custom.len(),
            &mut m,
        );
        fails(r, SEMRADIFF_ERR_UNSUPPORTED, "names no runtime preset");
        assert!(m.is_null());

        assert_eq!(
            semradiff_model_init(storage, semradiff_model_storage_bytes(), b, bytes.len(), &mut m),
            SEMRADIFF_OK,
            "{}",
            message()
        );
    }
    let mut limits = semradiff_limits { max_voxels: 0, threads: 0, max_edm_steps: 0, precision: 0 };
    let mut need = 0;
    // SAFETY: a live model and writable outs.
    unsafe {
        assert_eq!(semradiff_model_default_limits(m, &mut limits), SEMRADIFF_OK);
        let two = semradiff_limits { threads: 2, ..limits };
        fails(
            semradiff_pipeline_arena_bytes(m, &two, &mut need),
            SEMRADIFF_ERR_UNSUPPORTED,
            "worker threads need the std build",
        );
        assert_eq!(semradiff_pipeline_arena_bytes(m, &limits, &mut need), SEMRADIFF_OK, "{}", message());
    }
    let mut arena_buf = Vec::new();
    let a_off = aligned(&mut arena_buf, &vec![0u8; need]);
    let mut p = ptr::null_mut();
    let mut shape = semradiff_cube_shape::default();
    // SAFETY: an aligned arena of `need` bytes that outlives the pipeline.
    unsafe {
        let r = semradiff_pipeline_create(m, &limits, arena_buf[a_off..].as_mut_ptr().cast(), need, &mut p);
        assert_eq!(r, SEMRADIFF_OK, "{}", message());
        semradiff_model_close(m);
        assert_eq!(semradiff_model_cube_shape(ptr::null(), &mut shape), SEMRADIFF_ERR_NULL);
        let mut used = 0;
        assert_eq!(semradiff_pipeline_arena_used(p, &mut used), SEMRADIFF_OK);
        assert_eq!(used, need);
        let cube = vec![0.0f32; 48 * 32 * 64];
        let pose = semradiff_pose { timestamp_s: 0.0, translation_m: [0.0; 3], quaternion_xyzw: [0.0, 0.0, 0.0, 1.0] };
        assert_eq!(semradiff_pipeline_push_frame(p, cube.as_ptr(), cube.len(), &pose), SEMRADIFF_OK, "{}", message());
        let mut stats = semradiff_stats::default();
        assert_eq!(semradiff_pipeline_infer(p, 1, ptr::null(), &mut stats), SEMRADIFF_OK, "{}", message());
        assert_eq!((stats.frames, stats.stage1_ns), (1, 0), "one frame, no clock");
        fails(
            semradiff_pipeline_push_frame(p, cube.as_ptr(), 3, &pose),
            SEMRADIFF_ERR_CUBE,
            "semradiff_pipeline_push_frame: `cube` has 3 elements",
        );
        semradiff_pipeline_destroy(p);
    }
}
