//! Pipelines: everything in one caller-provided arena.
//!
//! Arena layout (every part 64-byte aligned, from the arena's start):
//!
//! ```text
//! 0      the handle (semradiff_pipeline)           HANDLE_BYTES
//! H      the output points, max_voxels x 16 bytes  (semradiff_point)
//! ..     the runtime's Pipeline plan               (Pipeline::arena_bytes)
//! ```
//!
//! `semradiff_pipeline_arena_bytes` is exactly what `semradiff_pipeline_create`
//! uses (`semradiff_pipeline_arena_used` reports the high-water mark, which
//! equals it). The weights are copied into the arena, so the model may be
//! closed right after create. After create the library allocates nothing
//! (with `std` and `threads > 1` the worker pool is started at create).

use crate::guard;
use crate::model::{arg, arg_mut, c_str, semradiff_model};
use crate::status::{fail, semradiff_status, status_of, Failed, Outcome};
use crate::types::{semradiff_limits, semradiff_point, semradiff_pose, semradiff_precision, semradiff_stats};
use core::ffi::c_char;
use semradiff_runtime::arena::ALIGN;
use semradiff_runtime::kernels::{Executor, Serial};
use semradiff_runtime::radar::Pose;
use semradiff_runtime::semradiff::model::{InferOptions, ModelLimits};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use semradiff_runtime::semradiff::sampler::{SamplerKind, MAX_EDM_STEPS};
use semradiff_runtime::{Arena, Error, Plan};

/// Most worker threads a pipeline may ask for (`semradiff_limits.threads`).
pub const SEMRADIFF_MAX_THREADS: u32 = 256;

/// A pipeline (opaque in C), placed at the start of its arena.
pub struct semradiff_pipeline {
    pipe: Pipeline<'static>,
    /// The output buffer (max_voxels points) in the arena.
    points: &'static mut [semradiff_point],
    /// Valid points of the last infer (0 after a push or reset).
    count: usize,
    max_edm_steps: usize,
    /// Timestamp of the last accepted push (`None` after create or reset).
    last_timestamp_s: Option<f64>,
    /// Arena bytes used (handle + points + the runtime's high-water mark).
    arena_used: usize,
    /// The worker pool (`threads > 1`).
    #[cfg(feature = "std")]
    pool: Option<semradiff_runtime::kernels::ThreadPool>,
}

/// Bytes of the handle at the arena's start (rounded up to 64).
const HANDLE_BYTES: usize = core::mem::size_of::<semradiff_pipeline>().div_ceil(ALIGN) * ALIGN;

/// Checked limits and the arena bytes they need.
struct Planned {
    limits: ModelLimits,
    max_points: usize,
    arena_bytes: usize,
}

/// The runtime limits of `l` on `m`, checked, and the exact arena bytes.
fn plan(m: &semradiff_model, l: &semradiff_limits) -> Outcome<Planned> {
    let cfg = m.config();
    if l.threads == 0 || l.threads > SEMRADIFF_MAX_THREADS {
        return Err(fail!(
            SEMRADIFF_ERR_LIMITS,
            "`limits.threads` is {}, must be 1..={SEMRADIFF_MAX_THREADS}",
            l.threads
        ));
    }
    if l.threads > 1 && !cfg!(feature = "std") {
        return Err(fail!(
            SEMRADIFF_ERR_UNSUPPORTED,
            "`limits.threads` is {}: worker threads need the std build (use 1)",
            l.threads
        ));
    }
    if l.max_edm_steps == 0 || l.max_edm_steps as usize > MAX_EDM_STEPS {
        return Err(fail!(
            SEMRADIFF_ERR_LIMITS,
            "`limits.max_edm_steps` is {}, must be 1..={MAX_EDM_STEPS}",
            l.max_edm_steps
        ));
    }
    let Some(precision) = semradiff_precision::from_raw(l.precision) else {
        return Err(fail!(
            SEMRADIFF_ERR_ARGUMENT,
            "`limits.precision` is {}, not a semradiff_precision (0..=4)",
            l.precision
        ));
    };
    let m_voxels = cfg.max_voxels();
    let max_voxels = match l.max_voxels {
        0 => m_voxels,
        v => usize::try_from(v).unwrap_or(usize::MAX),
    };
    if max_voxels < m_voxels {
        return Err(fail!(
            SEMRADIFF_ERR_LIMITS,
            "`limits.max_voxels` is {max_voxels}, below the model's M = {m_voxels} (0 means M)"
        ));
    }
    // More voxels than the grid has cannot occur; the bound also keeps the
    // runtime's planner far from overflowing.
    let cells = cfg.preprocess.grid.dims.iter().product::<usize>();
    if max_voxels > cells {
        return Err(fail!(
            SEMRADIFF_ERR_LIMITS,
            "`limits.max_voxels` is {max_voxels}, above the model grid's {cells} voxels"
        ));
    }
    let limits = ModelLimits {
        max_voxels,
        threads: l.threads as usize,
        max_edm_steps: l.max_edm_steps as usize,
        precision: precision.resolve(m.precision()),
    };
    let runtime = Pipeline::arena_bytes(cfg, &limits).map_err(|e| runtime_failure(&e, "planning the arena"))?;
    let mut p = Plan::new();
    p.add::<u8>(HANDLE_BYTES).add::<semradiff_point>(max_voxels).add::<u8>(runtime);
    let arena_bytes = p.bytes();
    if runtime == usize::MAX || arena_bytes == usize::MAX {
        return Err(fail!(SEMRADIFF_ERR_LIMITS, "these limits need more arena bytes than exist"));
    }
    Ok(Planned { limits, max_points: max_voxels, arena_bytes })
}

/// A runtime error as a failure, `context` saying what the call was doing.
fn runtime_failure(e: &Error, context: &str) -> Failed {
    crate::status::fail_with(status_of(e), format_args!("{context}: {e}"))
}

/// Writes the exact arena bytes `semradiff_pipeline_create` needs for
/// `model` and `*limits` to `*out_bytes`. Errors: NULL, LIMITS, ARGUMENT
/// (precision), UNSUPPORTED (threads > 1 without std).
///
/// # Safety
/// `model` must be a live handle; `limits` readable; `out_bytes` writable
/// (each NULL is refused).
#[no_mangle]
pub unsafe extern "C" fn semradiff_pipeline_arena_bytes(
    model: *const semradiff_model,
    limits: *const semradiff_limits,
    out_bytes: *mut usize,
) -> semradiff_status {
    guard::run("semradiff_pipeline_arena_bytes", || {
        // SAFETY: the caller's live, readable / writable pointers; NULL refused.
        let (m, l, out) = unsafe { (arg(model, "model")?, arg(limits, "limits")?, arg_mut(out_bytes, "out_bytes")?) };
        *out = plan(m, l)?.arena_bytes;
        Ok(())
    })
}

/// Creates a pipeline for `model` and `*limits` in the caller's `arena`
/// (64-byte aligned, at least `semradiff_pipeline_arena_bytes` long; the
/// handle itself lives at its start) and writes the handle to `*out`. The
/// weights are copied into the arena in the limits' precision, so `model`
/// may be closed right after. std with `threads > 1`: starts the worker
/// pool (`threads - 1` threads). Errors: NULL, MISALIGNED, TOO_SMALL,
/// LIMITS, ARGUMENT, MODEL (weights vs configuration), IO (threads),
/// UNSUPPORTED; on any error after the NULL checks `*out` is NULL.
///
/// # Safety
/// `model` must be a live handle; `limits` readable; `arena` writable for
/// `arena_len` bytes and given to the pipeline until
/// `semradiff_pipeline_destroy`; `out` writable.
#[no_mangle]
pub unsafe extern "C" fn semradiff_pipeline_create(
    model: *const semradiff_model,
    limits: *const semradiff_limits,
    arena: *mut core::ffi::c_void,
    arena_len: usize,
    out: *mut *mut semradiff_pipeline,
) -> semradiff_status {
    guard::run("semradiff_pipeline_create", || {
        // SAFETY: the caller's live, readable / writable pointers; NULL refused.
        let (m, l, out) = unsafe { (arg(model, "model")?, arg(limits, "limits")?, arg_mut(out, "out")?) };
        *out = core::ptr::null_mut();
        if arena.is_null() {
            return Err(fail!(SEMRADIFF_ERR_NULL, "`arena` is NULL"));
        }
        let planned = plan(m, l)?;
        if !(arena as usize).is_multiple_of(ALIGN) {
            return Err(fail!(SEMRADIFF_ERR_MISALIGNED, "`arena` at {arena:p} is not 64-byte aligned"));
        }
        if arena_len < planned.arena_bytes {
            return Err(fail!(
                SEMRADIFF_ERR_TOO_SMALL,
                "`arena` has {arena_len} bytes, semradiff_pipeline_arena_bytes = {} needed",
                planned.arena_bytes
            ));
        }
        // SAFETY: `arena` is non-null, writable for `arena_len >=
        // HANDLE_BYTES` bytes and the caller's until destroy; the runtime's
        // part starts after the handle's bytes, so the two never overlap.
        let rest: &'static mut [u8] =
            unsafe { core::slice::from_raw_parts_mut(arena.cast::<u8>().add(HANDLE_BYTES), arena_len - HANDLE_BYTES) };
        let mut carve = Arena::new(rest);
        let points = carve
            .alloc::<semradiff_point>("output points", planned.max_points)
            .map_err(|e| runtime_failure(&e, "carving the output points"))?;
        let pipe =
            Pipeline::new(m.config(), &planned.limits, m.weights(), &mut carve).map_err(|e| load_failure(m, e))?;
        let handle = semradiff_pipeline {
            pipe,
            points,
            count: 0,
            max_edm_steps: planned.limits.max_edm_steps,
            last_timestamp_s: None,
            arena_used: HANDLE_BYTES + carve.high_water(),
            #[cfg(feature = "std")]
            pool: start_pool(planned.limits.threads)?,
        };
        let slot = arena.cast::<semradiff_pipeline>();
        // SAFETY: `slot` is 64-byte aligned (checked; the handle's alignment
        // divides 64) with HANDLE_BYTES of room that nothing else uses;
        // destroy drops the handle in place once.
        unsafe { slot.write(handle) };
        *out = slot;
        Ok(())
    })
}

/// A load error as a failure: weights that do not fit the configuration
/// (shapes, values) are MODEL; std names the tensors as `semradiff run` does.
fn load_failure(m: &semradiff_model, e: Error) -> Failed {
    let status = match e {
        Error::BadValue { .. } | Error::ShapeMismatch { .. } => semradiff_status::SEMRADIFF_ERR_MODEL,
        _ => status_of(&e),
    };
    #[cfg(feature = "std")]
    {
        let text = semradiff_tools::model_io::file::explain_load_error(e, m.config(), m.weights());
        crate::status::fail_with(status, format_args!("loading the model: {text:#}"))
    }
    #[cfg(not(feature = "std"))]
    {
        let _ = m;
        crate::status::fail_with(status, format_args!("loading the model: {e}"))
    }
}

#[cfg(feature = "std")]
fn start_pool(threads: usize) -> Outcome<Option<semradiff_runtime::kernels::ThreadPool>> {
    if threads <= 1 {
        return Ok(None);
    }
    semradiff_runtime::kernels::ThreadPool::new(threads)
        .map(Some)
        .map_err(|e| fail!(SEMRADIFF_ERR_IO, "starting {threads} worker threads: {e}"))
}

/// Nanoseconds since the first call (the runtime's tick clock; std only).
#[cfg(feature = "std")]
fn now_ns() -> u64 {
    static T0: std::sync::OnceLock<std::time::Instant> = std::sync::OnceLock::new();
    T0.get_or_init(std::time::Instant::now).elapsed().as_nanos() as u64
}

impl semradiff_pipeline {
    fn push(&mut self, cube: &[f32], pose: &Pose) -> semradiff_runtime::Result<()> {
        #[cfg(feature = "std")]
        if let Some(pool) = &self.pool {
            return self.pipe.push_frame_on(cube, pose, pool).map(|_| ());
        }
        self.pipe.push_frame(cube, pose).map(|_| ())
    }

    fn infer(
        &mut self,
        opts: &InferOptions<'_>,
    ) -> semradiff_runtime::Result<semradiff_runtime::semradiff::pipeline::PipelineStats> {
        #[cfg(feature = "std")]
        let exec: &dyn Executor = match &self.pool {
            Some(pool) => pool,
            None => &Serial,
        };
        #[cfg(not(feature = "std"))]
        let exec: &dyn Executor = &Serial;
        self.pipe.infer(opts, exec)
    }
}

/// Pushes one frame: `cube_len` = R x E x A float32 linear powers (finite
/// and not negative) at `cube` (4-byte aligned), index `(r * E + e) * A + a`
/// (docs/preprocessing.md; `semradiff_model_cube_shape` gives R, E, A), and
/// its `*pose`. The cube is only read during the call. On error the ring is
/// unchanged. Any push invalidates the points of the last infer (count 0).
/// Errors: NULL, MISALIGNED, CUBE (length, NaN / infinite / negative power:
/// the message gives the flat index), POSE.
///
/// # Safety
/// `pipeline` must be a live handle not used by another thread meanwhile;
/// `cube` readable for `cube_len` floats; `pose` readable.
#[no_mangle]
pub unsafe extern "C" fn semradiff_pipeline_push_frame(
    pipeline: *mut semradiff_pipeline,
    cube: *const f32,
    cube_len: usize,
    pose: *const semradiff_pose,
) -> semradiff_status {
    guard::run("semradiff_pipeline_push_frame", || {
        // SAFETY: a live handle used by this thread only, a readable pose; NULL refused.
        let (p, pose) = unsafe { (arg_mut(pipeline, "pipeline")?, arg(pose, "pose")?) };
        p.count = 0;
        if cube.is_null() {
            return Err(fail!(SEMRADIFF_ERR_NULL, "`cube` is NULL"));
        }
        if !(cube as usize).is_multiple_of(core::mem::align_of::<f32>()) {
            return Err(fail!(SEMRADIFF_ERR_MISALIGNED, "`cube` at {cube:p} is not 4-byte aligned"));
        }
        let s = &p.pipe.config().preprocess.sensor;
        let (r, e, a) = (s.range.bins, s.elevation.bins, s.azimuth.bins);
        let expected = r * e * a;
        if cube_len != expected {
            return Err(fail!(
                SEMRADIFF_ERR_CUBE,
                "`cube` has {cube_len} elements, expected {expected} (R x E x A = {r} x {e} x {a})"
            ));
        }
        // SAFETY: non-null, 4-byte aligned, and the caller gives `cube_len`
        // readable floats for the call.
        let cube = unsafe { core::slice::from_raw_parts(cube, cube_len) };
        let t = pose.timestamp_s;
        if !t.is_finite() {
            return Err(fail!(SEMRADIFF_ERR_POSE, "`pose.timestamp_s` is {t}, must be finite"));
        }
        if let Some(last) = p.last_timestamp_s.filter(|&last| t < last) {
            return Err(fail!(
                SEMRADIFF_ERR_POSE,
                "`pose.timestamp_s` = {t} s goes back from the previous frame's {last} s (reset first)"
            ));
        }
        let pose_rt = Pose::from_translation_quaternion(pose.translation_m, pose.quaternion_xyzw)
            .map_err(|e| runtime_failure(&e, "`pose`"))?;
        p.push(cube, &pose_rt).map_err(|e| runtime_failure(&e, "the frame"))?;
        p.last_timestamp_s = Some(t);
        Ok(())
    })
}

/// Accumulates the ring and runs both stages with noise `seed` and
/// `sampler` (NUL-terminated: `"cd"`, `"cd:N"` (N <= 8), `"cd:S1,S2,..."`,
/// `"edm:N"` (N <= the limits' `max_edm_steps`; runs the model's EDM
/// teacher, ARGUMENT for a model without one); NULL = the model's
/// default). The points are then `semradiff_pipeline_points`; `*stats`
/// (may be NULL) gets the counts and times. Allocates nothing. Errors:
/// NULL, ARGUMENT (sampler), NO_FRAMES.
///
/// # Safety
/// `pipeline` must be a live handle not used by another thread meanwhile;
/// `sampler` NULL or NUL-terminated; `stats` NULL or writable.
#[no_mangle]
pub unsafe extern "C" fn semradiff_pipeline_infer(
    pipeline: *mut semradiff_pipeline,
    seed: u64,
    sampler: *const c_char,
    stats: *mut semradiff_stats,
) -> semradiff_status {
    guard::run("semradiff_pipeline_infer", || {
        // SAFETY: a live handle used by this thread only; NULL refused.
        let p = unsafe { arg_mut(pipeline, "pipeline") }?;
        p.count = 0;
        let kind = if sampler.is_null() {
            p.pipe.config().sampler.clone()
        } else {
            // SAFETY: non-null and NUL-terminated (the caller's contract).
            let text = unsafe { c_str(sampler, "sampler") }?;
            SamplerKind::parse(text, &p.pipe.config().sigma)
                .map_err(|e| fail!(SEMRADIFF_ERR_ARGUMENT, "`sampler` \"{text}\": {e}"))?
        };
        if let SamplerKind::EdmHeun { steps } = kind {
            if steps > p.max_edm_steps {
                return Err(fail!(
                    SEMRADIFF_ERR_ARGUMENT,
                    "`sampler` edm:{steps} needs {steps} EDM steps, the pipeline was created with \
                     `limits.max_edm_steps` = {}",
                    p.max_edm_steps
                ));
            }
        }
        if let Err(e) = p.pipe.config().stage2_network_for(&kind, false) {
            return Err(fail!(SEMRADIFF_ERR_ARGUMENT, "`sampler` {kind}: {e}"));
        }
        if p.pipe.frames() == 0 {
            return Err(fail!(SEMRADIFF_ERR_NO_FRAMES, "no frame has been pushed (since create or reset)"));
        }
        #[cfg(feature = "std")]
        let clock: Option<fn() -> u64> = Some(now_ns);
        #[cfg(not(feature = "std"))]
        let clock: Option<fn() -> u64> = None;
        let opts = InferOptions { seed, sampler: Some(&kind), clock, edm_on_student: false };
        let run = p.infer(&opts).map_err(|e| runtime_failure(&e, "inference"))?;
        let points = p.pipe.points();
        if points.len() > p.points.len() {
            return Err(fail!(
                SEMRADIFF_ERR_INTERNAL,
                "{} points exceed the output buffer of {} (a bug)",
                points.len(),
                p.points.len()
            ));
        }
        for (o, s) in p.points.iter_mut().zip(points) {
            let [x, y, z] = s.position;
            *o = semradiff_point { x, y, z, label: s.label };
        }
        p.count = points.len();
        if !stats.is_null() {
            // SAFETY: non-null and writable (the caller's contract).
            unsafe { stats.write(semradiff_stats::of(&run)) };
        }
        Ok(())
    })
}

/// Writes the last infer's points (`*count` = N of them, 16 bytes each, in
/// the arena) to `*points` / `*count`; they stay valid until the next push,
/// infer, reset or destroy. Count 0 before any infer and after a push.
/// Errors: NULL.
///
/// # Safety
/// `pipeline` must be a live handle; `points` and `count` writable.
#[no_mangle]
pub unsafe extern "C" fn semradiff_pipeline_points(
    pipeline: *const semradiff_pipeline,
    points: *mut *const semradiff_point,
    count: *mut usize,
) -> semradiff_status {
    guard::run("semradiff_pipeline_points", || {
        // SAFETY: the caller's live / writable pointers; NULL refused.
        let (p, points, count) =
            unsafe { (arg(pipeline, "pipeline")?, arg_mut(points, "points")?, arg_mut(count, "count")?) };
        *points = p.points.as_ptr();
        *count = p.count;
        Ok(())
    })
}

/// Forgets every frame and the last timestamp (e.g. after a gap in the
/// stream); the points become invalid. Errors: NULL.
///
/// # Safety
/// `pipeline` must be a live handle not used by another thread meanwhile.
#[no_mangle]
pub unsafe extern "C" fn semradiff_pipeline_reset(pipeline: *mut semradiff_pipeline) -> semradiff_status {
    guard::run("semradiff_pipeline_reset", || {
        // SAFETY: a live handle used by this thread only; NULL refused.
        let p = unsafe { arg_mut(pipeline, "pipeline") }?;
        p.pipe.reset();
        p.last_timestamp_s = None;
        p.count = 0;
        Ok(())
    })
}

/// Writes the number of frames in the ring (at most K, the model's
/// `frames`) to `*out`. Errors: NULL.
///
/// # Safety
/// `pipeline` must be a live handle; `out` writable.
#[no_mangle]
pub unsafe extern "C" fn semradiff_pipeline_frames(
    pipeline: *const semradiff_pipeline,
    out: *mut usize,
) -> semradiff_status {
    guard::run("semradiff_pipeline_frames", || {
        // SAFETY: the caller's live / writable pointers; NULL refused.
        let (p, out) = unsafe { (arg(pipeline, "pipeline")?, arg_mut(out, "out")?) };
        *out = p.pipe.frames();
        Ok(())
    })
}

/// Writes the arena bytes the pipeline used (handle, points and the
/// runtime's high-water mark) to `*out`; equals
/// `semradiff_pipeline_arena_bytes` for its model and limits. Errors: NULL.
///
/// # Safety
/// `pipeline` must be a live handle; `out` writable.
#[no_mangle]
pub unsafe extern "C" fn semradiff_pipeline_arena_used(
    pipeline: *const semradiff_pipeline,
    out: *mut usize,
) -> semradiff_status {
    guard::run("semradiff_pipeline_arena_used", || {
        // SAFETY: the caller's live / writable pointers; NULL refused.
        let (p, out) = unsafe { (arg(pipeline, "pipeline")?, arg_mut(out, "out")?) };
        *out = p.arena_used;
        Ok(())
    })
}

/// Destroys a pipeline: joins its worker pool (std) and drops the handle.
/// The arena is the caller's to free or reuse afterwards. NULL is a no-op.
///
/// # Safety
/// `pipeline` must be NULL or a live handle, destroyed once, not in use by
/// another thread.
#[no_mangle]
pub unsafe extern "C" fn semradiff_pipeline_destroy(pipeline: *mut semradiff_pipeline) {
    let _ = guard::run("semradiff_pipeline_destroy", || {
        if !pipeline.is_null() {
            // SAFETY: placed by create with `write` at the arena's start;
            // dropped once here (the caller's contract).
            unsafe { core::ptr::drop_in_place(pipeline) };
        }
        Ok(())
    });
}
