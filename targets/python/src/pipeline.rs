//! `semradiff.Pipeline`: the runtime's pipeline on its own arena, frames
//! in as numpy cubes, labelled points out as a structured array.
//!
//! The arena is allocated once (exactly `Pipeline::arena_bytes`, or
//! `arena_limit` bytes when given) and the runtime allocates nothing after
//! that; `infer` returns new numpy arrays (the only allocations per call).
//! Push and infer run with the GIL released.

use crate::arrays::{c_order, check_shape, typed};
use crate::errors::{input, raise, runtime, Kind};
use crate::model::{json_to_py, Model};
use numpy::{PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::radar::Pose;
use semradiff_runtime::semradiff::model::{InferOptions, ModelLimits};
use semradiff_runtime::semradiff::pipeline::Pipeline as RtPipeline;
use semradiff_runtime::semradiff::sampler::{SamplerKind, MAX_EDM_STEPS};
use semradiff_runtime::Arena;
use semradiff_tools::cmd::mem;
use semradiff_tools::model_io::file::explain_load_error;
use std::mem::ManuallyDrop;
use std::sync::{Mutex, OnceLock};
use std::time::Instant;

/// The numpy dtype of an output point: x, y, z (float32, metres, radar
/// frame) and label (uint8: 1 ground, 2 tree, 3 pole, 4 wire), packed.
pub const POINT_FIELDS: [(&str, &str); 4] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")];

/// An arena buffer owned through a raw pointer, so the pipeline can hold
/// `&'static mut` slices into it while both live in one object.
struct OwnedArena(*mut [u8]);

// SAFETY: the buffer is plain bytes owned by this value alone; the only
// other access is the pipeline's carved slices, which live in the same
// `Running` and move between threads together with it.
unsafe impl Send for OwnedArena {}

/// A pipeline and everything it borrows, dropped pipeline first.
struct Running {
    pipe: ManuallyDrop<RtPipeline<'static>>,
    /// The worker pool (`threads > 1`).
    pool: Option<ThreadPool>,
    /// Nanoseconds of the last push (reported by the next infer).
    push_ns: u64,
    arena: OwnedArena,
}

impl Drop for Running {
    fn drop(&mut self) {
        // SAFETY: dropped once, here, before the arena it borrows.
        unsafe { ManuallyDrop::drop(&mut self.pipe) };
        // SAFETY: `arena.0` came from `Box::into_raw` in `Pipeline::new` and
        // nothing refers to it any more (the pipeline is gone).
        drop(unsafe { Box::from_raw(self.arena.0) });
    }
}

/// Nanoseconds since the first call (the runtime's tick clock).
fn now_ns() -> u64 {
    static T0: OnceLock<Instant> = OnceLock::new();
    T0.get_or_init(Instant::now).elapsed().as_nanos() as u64
}

/// A precision argument: `None` = the model's own.
pub(crate) fn precision_arg(name: Option<&str>, model_default: Precision) -> PyResult<Precision> {
    Ok(match name {
        None => model_default,
        Some("f32") => Precision::F32,
        Some("f16") => Precision::F16,
        Some("int8") => Precision::Int8,
        Some("int8-attn") => Precision::Int8Attention,
        Some(other) => {
            return Err(input(format!("precision \"{other}\": expected \"f32\", \"f16\", \"int8\" or \"int8-attn\"")))
        }
    })
}

/// A pose argument: 7 values (tx, ty, tz, qx, qy, qz, qw: metres and a
/// unit quaternion, TUM order without the timestamp) or a 4 x 4
/// world_from_radar matrix (rotation orthonormal, last row 0 0 0 1).
fn pose_arg(obj: &Bound<'_, PyAny>) -> PyResult<Pose> {
    let np = obj.py().import("numpy")?;
    let a = np.call_method1("asarray", (obj, "float64")).map_err(|e| input(format!("`pose` is not numeric: {e}")))?;
    let a = a.cast::<PyArrayDyn<f64>>()?.readonly();
    let v = c_order(&a);
    let pose = match a.shape() {
        [7] => Pose::from_translation_quaternion([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]]),
        [4, 4] => {
            if v[12..] != [0.0, 0.0, 0.0, 1.0] {
                return Err(input(format!("`pose` 4x4 matrix: last row is {:?}, expected [0, 0, 0, 1]", &v[12..])));
            }
            let p = Pose {
                rotation: [[v[0], v[1], v[2]], [v[4], v[5], v[6]], [v[8], v[9], v[10]]],
                translation: [v[3], v[7], v[11]],
            };
            p.validate().map(|_| p)
        }
        s => {
            return Err(input(format!(
                "`pose` has shape {s:?}: expected 7 values (tx ty tz qx qy qz qw) or a 4x4 matrix"
            )))
        }
    };
    pose.map_err(|e| runtime("`pose`", e))
}

/// The Sem-RaDiff pipeline: pre-processing ring, Stage I, Stage II.
///
/// ``Pipeline(model, threads=1, precision=None, max_voxels=None,
/// max_edm_steps=1, arena_limit=None)``
///
/// - ``threads``: workers (1..=16); the bits do not depend on it.
/// - ``precision``: ``"f32"``, ``"f16"``, ``"int8"`` or ``"int8-attn"``
///   (``None``: the model's own, as ``semradiff run``; an f32 model in
///   ``"int8"`` is quantized at load).
/// - ``max_voxels``: Stage I voxel capacity (``None``: the model's M).
/// - ``max_edm_steps``: the longest ``edm:N`` sampler ``infer`` may use.
/// - ``arena_limit``: bytes the arena may have (a board's budget, from a
///   64-byte aligned start); below ``arena_bytes`` the constructor raises
///   ArenaTooSmall naming the buffer that did not fit.
///
/// ``push_frame(cube, pose)`` then ``infer(seed=0, sampler=None)`` per
/// frame; ``infer`` returns ``(points, stats)``. Push and infer release the
/// GIL. One pipeline is used by one thread at a time (calls from several
/// threads are serialised).
#[pyclass(module = "semradiff")]
pub struct Pipeline {
    running: Mutex<Running>,
    cube_shape: [usize; 3],
    limits: ModelLimits,
    arena_bytes: usize,
    plan: serde_json::Value,
    sigma: semradiff_runtime::semradiff::precond::SigmaConfig,
    default_sampler: SamplerKind,
}

impl Pipeline {
    fn lock(&self) -> std::sync::MutexGuard<'_, Running> {
        // A panic cannot leave the pipeline half-updated in a way later
        // calls could observe unsafely; a poisoned lock is still usable.
        self.running.lock().unwrap_or_else(|p| p.into_inner())
    }
}

#[pymethods]
impl Pipeline {
    #[new]
    #[pyo3(signature = (model, threads=1, precision=None, max_voxels=None, max_edm_steps=1, arena_limit=None))]
    fn new(
        py: Python<'_>,
        model: &Model,
        threads: usize,
        precision: Option<&str>,
        max_voxels: Option<usize>,
        max_edm_steps: usize,
        arena_limit: Option<usize>,
    ) -> PyResult<Pipeline> {
        let file = model.file.clone();
        let cfg = file.config();
        if !(1..=semradiff_tools::cmd::MAX_THREADS).contains(&threads) {
            return Err(input(format!("threads is {threads}, must be 1..={}", semradiff_tools::cmd::MAX_THREADS)));
        }
        if !(1..=MAX_EDM_STEPS).contains(&max_edm_steps) {
            return Err(input(format!("max_edm_steps is {max_edm_steps}, must be 1..={MAX_EDM_STEPS}")));
        }
        let precision = precision_arg(precision, file.precision())?;
        let m = cfg.max_voxels();
        let cells: usize = cfg.preprocess.grid.dims.iter().product();
        let max_voxels = max_voxels.unwrap_or(m);
        if max_voxels < m || max_voxels > cells {
            return Err(input(format!(
                "max_voxels is {max_voxels}, must be between the model's M = {m} and the grid's {cells} voxels"
            )));
        }
        let limits = ModelLimits { max_voxels, threads, max_edm_steps, precision };
        let plan = RtPipeline::plan(cfg, &limits).map_err(|e| runtime("planning the arena", e))?;
        let breakdown = RtPipeline::plan_breakdown(cfg, &limits).map_err(|e| runtime("planning the arena", e))?;
        // `arena_limit` counts from a 64-byte aligned start, as
        // `arena_bytes` does; the buffer adds the slack for aligning it.
        let slack = plan.bytes_unaligned() - plan.bytes();
        let bytes = arena_limit.map_or(plan.bytes_unaligned(), |l| l.saturating_add(slack));
        let buf = semradiff_tools::io::arena_buffer(bytes).map_err(|e| raise(Kind::Input, e))?;
        let raw: *mut [u8] = Box::into_raw(buf.into_boxed_slice());
        // SAFETY: `raw` is a fresh, uniquely owned allocation; `Running`
        // frees it only after dropping the pipeline that borrows it, and
        // an error below frees it after the pipeline's construction failed.
        let slice: &'static mut [u8] = unsafe { &mut *raw };
        let built = py.detach(|| {
            let mut arena = Arena::new(slice);
            RtPipeline::new(cfg, &limits, file.as_ref(), &mut arena)
        });
        let pipe = match built {
            Ok(p) => p,
            Err(e) => {
                // SAFETY: the failed constructor holds no borrow of it any more.
                drop(unsafe { Box::from_raw(raw) });
                return Err(match e {
                    semradiff_runtime::Error::ArenaTooSmall { .. } => runtime("the arena", e),
                    _ => raise(Kind::Model, explain_load_error(e, cfg, file.as_ref()).context("loading the model")),
                });
            }
        };
        let pool = if threads > 1 {
            match ThreadPool::new(threads) {
                Ok(p) => Some(p),
                Err(e) => {
                    drop(pipe);
                    // SAFETY: the pipeline borrowing it was dropped just now.
                    drop(unsafe { Box::from_raw(raw) });
                    return Err(crate::errors::Error::new_err(format!("starting {threads} worker threads: {e}")));
                }
            }
        } else {
            None
        };
        let s = &cfg.preprocess.sensor;
        Ok(Pipeline {
            running: Mutex::new(Running { pipe: ManuallyDrop::new(pipe), pool, push_ns: 0, arena: OwnedArena(raw) }),
            cube_shape: [s.range.bins, s.elevation.bins, s.azimuth.bins],
            limits,
            arena_bytes: plan.bytes(),
            plan: mem::to_json(&breakdown, None),
            sigma: cfg.sigma,
            default_sampler: cfg.sampler.clone(),
        })
    }

    /// push_frame(cube, pose) -> None
    ///
    /// Pushes one frame into the pre-processing ring (the oldest of K
    /// frames drops out). ``cube``: float32 ndarray ``[R, E, A]`` of linear
    /// power (finite, >= 0; ``Model.cube_shape``); another dtype is an
    /// InputError (no silent rounding), a non-contiguous array (a slice, a
    /// transpose, Fortran order) is copied to C order first. ``pose``:
    /// world_from_radar as 7 values (tx, ty, tz, qx, qy, qz, qw) or a 4x4
    /// matrix. Invalidates nothing returned earlier (those are copies).
    fn push_frame(&self, py: Python<'_>, cube: &Bound<'_, PyAny>, pose: &Bound<'_, PyAny>) -> PyResult<()> {
        let arr = typed::<f32>(cube, "cube", "float32")?;
        let [r, e, a] = self.cube_shape;
        check_shape("cube", arr.shape(), &[Some(r), Some(e), Some(a)])?;
        let pose = pose_arg(pose)?;
        let values = c_order(&arr);
        let values: &[f32] = &values;
        py.detach(|| {
            let mut run = self.lock();
            let t0 = now_ns();
            let Running { pipe, pool, push_ns, .. } = &mut *run;
            let pushed = match pool {
                Some(p) => pipe.push_frame_on(values, &pose, p),
                None => pipe.push_frame(values, &pose),
            };
            *push_ns = now_ns() - t0;
            pushed.map(|_| ())
        })
        .map_err(|e| runtime("the frame", e))
    }

    /// infer(seed=0, sampler=None, edm_on_student=False) -> (points, stats)
    ///
    /// Accumulates the ring and runs both stages. ``sampler``: ``"cd"``,
    /// ``"cd:N"``, ``"cd:S1,S2,..."`` or ``"edm:N"`` (N <= max_edm_steps);
    /// ``None`` is the model's default. ``edm:N`` runs the model's EDM
    /// teacher; a model without one raises ``InputError`` unless
    /// ``edm_on_student`` (the distilled student with EDM preconditioning,
    /// not the paper's EDM baseline). ``points``: structured ndarray [N]
    /// of ``POINT_DTYPE`` (x, y, z float32 metres in the radar frame, label
    /// uint8). ``stats``: dict with ``M``, ``L``, ``N``, ``frames`` (in the
    /// ring), ``evaluations`` and ``ms`` (``push``, ``accumulate``,
    /// ``stage1``, ``stage2``, ``output``). Same bits as ``semradiff run``
    /// for the same model, frames, seed and sampler.
    #[pyo3(signature = (seed=0, sampler=None, edm_on_student=false))]
    fn infer<'py>(
        &self,
        py: Python<'py>,
        seed: u64,
        sampler: Option<&str>,
        edm_on_student: bool,
    ) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyDict>)> {
        let kind = match sampler {
            None => self.default_sampler.clone(),
            Some(s) => SamplerKind::parse(s, &self.sigma).map_err(|e| input(format!("sampler \"{s}\": {e}")))?,
        };
        if let SamplerKind::EdmHeun { steps } = kind {
            if steps > self.limits.max_edm_steps {
                return Err(input(format!(
                    "sampler edm:{steps} needs {steps} EDM steps; the pipeline was made with max_edm_steps = {}",
                    self.limits.max_edm_steps
                )));
            }
        }
        let (packed, stats, frames, push_ns) = py
            .detach(|| {
                let mut run = self.lock();
                let opts = InferOptions { seed, sampler: Some(&kind), clock: Some(now_ns), edm_on_student };
                let Running { pipe, pool, .. } = &mut *run;
                let exec: &dyn Executor = match pool {
                    Some(p) => p,
                    None => &Serial,
                };
                let stats = pipe.infer(&opts, exec)?;
                let points = pipe.points();
                let mut packed = Vec::with_capacity(points.len() * 13);
                for p in points {
                    for c in p.position {
                        packed.extend_from_slice(&c.to_le_bytes());
                    }
                    packed.push(p.label as u8);
                }
                Ok((packed, stats, pipe.frames(), run.push_ns))
            })
            .map_err(|e| runtime("inference", e))?;
        let np = py.import("numpy")?;
        let dtype = np.call_method1("dtype", (POINT_FIELDS.to_vec(),))?;
        let bytes = pyo3::types::PyBytes::new(py, &packed);
        let points = np.call_method1("frombuffer", (bytes, dtype))?.call_method0("copy")?;
        let d = PyDict::new(py);
        d.set_item("M", stats.model.m)?;
        d.set_item("L", stats.model.l)?;
        d.set_item("N", stats.model.n)?;
        d.set_item("frames", frames)?;
        d.set_item("evaluations", stats.model.evaluations)?;
        let ms = PyDict::new(py);
        let f = |t: u64| t as f64 / 1e6;
        ms.set_item("push", f(push_ns))?;
        ms.set_item("accumulate", f(stats.preprocess_ticks))?;
        ms.set_item("stage1", f(stats.model.stage1_ticks))?;
        ms.set_item("stage2", f(stats.model.stage2_ticks))?;
        ms.set_item("output", f(stats.model.output_ticks))?;
        d.set_item("ms", ms)?;
        Ok((points, d))
    }

    /// reset() -> None: forgets every frame (e.g. after a gap in the stream).
    fn reset(&self) {
        self.lock().pipe.reset();
    }

    /// Frames in the ring (at most K, the model's ``frames``).
    #[getter]
    fn frames(&self) -> usize {
        self.lock().pipe.frames()
    }

    /// Exact arena bytes of this pipeline's plan (what a board must provide).
    #[getter]
    fn arena_bytes(&self) -> usize {
        self.arena_bytes
    }

    /// The arena plan by phase in bytes, as ``semradiff mem --json``:
    /// ``preprocess``, ``stage1`` / ``stage2`` (``total``, ``weights``,
    /// ``structure``, ``features``, ``scratch``), ``stage_buffers``,
    /// ``sampler``, ``output``, ``weights``, ``total``, kernels.
    #[getter]
    fn plan<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_to_py(py, &self.plan.to_string())
    }

    /// The precision it runs in (``"f32"``, ``"f16"``, ``"int8"``, ``"int8-attn"``).
    #[getter]
    fn precision(&self) -> &'static str {
        self.limits.precision.name()
    }

    /// Worker threads.
    #[getter]
    fn threads(&self) -> usize {
        self.limits.threads
    }

    /// ``(R, E, A)``: the cube shape ``push_frame`` takes.
    #[getter]
    fn cube_shape(&self) -> (usize, usize, usize) {
        (self.cube_shape[0], self.cube_shape[1], self.cube_shape[2])
    }

    fn __repr__(&self) -> String {
        format!(
            "Pipeline({}, {} thread(s), {} frame(s) in the ring, arena {} bytes)",
            self.limits.precision.name(),
            self.limits.threads,
            self.frames(),
            self.arena_bytes
        )
    }
}
