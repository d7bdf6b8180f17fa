//! Helpers of the tests: they drive the library only through its
//! `extern "C"` functions, as a C program would.
#![allow(dead_code)]

use semradiff::*;
use std::ffi::{CStr, CString};
use std::path::PathBuf;
use std::ptr;

/// `models/<name>` of the repository.
pub fn model_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../models").join(name)
}

/// The calling thread's last error message.
pub fn last_error() -> String {
    // SAFETY: the library returns a NUL-terminated string valid until this
    // thread's next call.
    unsafe { CStr::from_ptr(semradiff_last_error()) }.to_str().unwrap().to_string()
}

/// Asserts `status` is OK, printing the message otherwise.
#[track_caller]
pub fn ok(status: semradiff_status) {
    assert_eq!(status, semradiff_status::SEMRADIFF_OK, "{}", last_error());
}

/// Asserts `status` is `want` and the message contains every `needle`;
/// returns the message.
#[track_caller]
pub fn fails(status: semradiff_status, want: semradiff_status, needles: &[&str]) -> String {
    let msg = last_error();
    assert_eq!(status, want, "message: {msg}");
    for n in needles {
        assert!(msg.contains(n), "`{n}` not in: {msg}");
    }
    msg
}

/// A zeroed buffer whose `ptr()` is 64-byte aligned.
pub struct Aligned {
    buf: Vec<u8>,
    offset: usize,
    len: usize,
}

impl Aligned {
    /// `len` zero bytes.
    pub fn zeroed(len: usize) -> Self {
        let buf = vec![0u8; len + 64];
        let offset = buf.as_ptr().align_offset(64);
        Aligned { buf, offset, len }
    }

    /// A copy of `bytes`.
    pub fn copy(bytes: &[u8]) -> Self {
        let mut a = Self::zeroed(bytes.len());
        a.bytes_mut().copy_from_slice(bytes);
        a
    }

    pub fn bytes(&self) -> &[u8] {
        &self.buf[self.offset..self.offset + self.len]
    }

    pub fn bytes_mut(&mut self) -> &mut [u8] {
        &mut self.buf[self.offset..self.offset + self.len]
    }

    pub fn ptr(&mut self) -> *mut std::ffi::c_void {
        self.bytes_mut().as_mut_ptr().cast()
    }

    pub fn len(&self) -> usize {
        self.len
    }
}

/// Opens `models/<name>` by path.
pub fn open(name: &str) -> *mut semradiff_model {
    let path = CString::new(model_path(name).to_str().unwrap()).unwrap();
    let mut m = ptr::null_mut();
    // SAFETY: a NUL-terminated path and a writable out pointer.
    ok(unsafe { semradiff_model_open_path(path.as_ptr(), &mut m) });
    m
}

/// The model's default limits.
pub fn default_limits(m: *const semradiff_model) -> semradiff_limits {
    let mut l = semradiff_limits { max_voxels: 0, threads: 0, max_edm_steps: 0, precision: 0 };
    // SAFETY: a live model and a writable out pointer.
    ok(unsafe { semradiff_model_default_limits(m, &mut l) });
    l
}

/// A pipeline on its own arena.
pub struct Pipe {
    pub arena: Aligned,
    pub p: *mut semradiff_pipeline,
}

impl Pipe {
    pub fn new(m: *const semradiff_model, limits: &semradiff_limits) -> Pipe {
        let mut bytes = 0;
        // SAFETY: live model, readable limits, writable out.
        ok(unsafe { semradiff_pipeline_arena_bytes(m, limits, &mut bytes) });
        let mut arena = Aligned::zeroed(bytes);
        let mut p = ptr::null_mut();
        // SAFETY: the arena is 64-byte aligned, `bytes` long and outlives the pipeline.
        ok(unsafe { semradiff_pipeline_create(m, limits, arena.ptr(), bytes, &mut p) });
        Pipe { arena, p }
    }

    pub fn push(&mut self, cube: &[f32], pose: &semradiff_pose) -> semradiff_status {
        // SAFETY: a live pipeline, `cube.len()` readable floats, a readable pose.
        unsafe { semradiff_pipeline_push_frame(self.p, cube.as_ptr(), cube.len(), pose) }
    }

    pub fn infer(&mut self, seed: u64, sampler: Option<&str>) -> (semradiff_status, semradiff_stats) {
        let text = sampler.map(|s| CString::new(s).unwrap());
        let mut stats = semradiff_stats::default();
        let s = text.as_ref().map_or(ptr::null(), |t| t.as_ptr());
        // SAFETY: a live pipeline, a NUL-terminated sampler or NULL, writable stats.
        let st = unsafe { semradiff_pipeline_infer(self.p, seed, s, &mut stats) };
        (st, stats)
    }

    pub fn points(&self) -> Vec<semradiff_point> {
        let (mut pts, mut n) = (ptr::null(), 0usize);
        // SAFETY: a live pipeline and writable out pointers.
        ok(unsafe { semradiff_pipeline_points(self.p, &mut pts, &mut n) });
        if n == 0 {
            return Vec::new();
        }
        // SAFETY: the library hands out `n` points valid until the next push.
        unsafe { std::slice::from_raw_parts(pts, n) }.to_vec()
    }
}

impl Drop for Pipe {
    fn drop(&mut self) {
        // SAFETY: created by `Pipe::new`, destroyed once, before the arena.
        unsafe { semradiff_pipeline_destroy(self.p) };
    }
}

/// Simulated tiny-preset frames: cubes (R x E x A) and their C poses.
pub struct Frames {
    pub cubes: Vec<Vec<f32>>,
    pub poses: Vec<semradiff_pose>,
}

/// `n` frames of the tiny simulator with `seed`.
pub fn frames(seed: u64, n: usize) -> Frames {
    use semradiff_tools::sim::{SimConfig, Simulator};
    let sim = Simulator::new(SimConfig::preset("tiny", seed, n).unwrap()).unwrap();
    let cubes = (0..n).map(|i| sim.frame(i, 1).unwrap().cube).collect();
    let poses = (0..n)
        .map(|i| semradiff_pose {
            timestamp_s: sim.timestamp(i),
            translation_m: sim.poses[i].translation,
            quaternion_xyzw: semradiff_tools::io::tum::quaternion(&sim.poses[i]),
        })
        .collect();
    Frames { cubes, poses }
}

/// A unit pose at `t` seconds.
pub fn pose_at(t: f64) -> semradiff_pose {
    semradiff_pose { timestamp_s: t, translation_m: [0.0; 3], quaternion_xyzw: [0.0, 0.0, 0.0, 1.0] }
}

/// A cube of zeros of the tiny shape (valid: no power anywhere).
pub fn tiny_cube_len(m: *const semradiff_model) -> usize {
    let mut s = semradiff_cube_shape::default();
    // SAFETY: a live model, writable out.
    ok(unsafe { semradiff_model_cube_shape(m, &mut s) });
    (s.range_bins * s.elevation_bins * s.azimuth_bins) as usize
}
