//! One radar frame in, semantic points out: the model file, its pipeline on
//! one arena and the executor, set up once. `semradiff run` and the ROS 2
//! node (`targets/ros2`) both drive [`Session::infer`], so the node's clouds
//! are `run`'s points bit for bit on the same cubes, poses and settings.

use crate::model_io::file::explain_load_error;
use crate::model_io::ModelFile;
use anyhow::{Context, Result};
use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::radar::Pose;
use semradiff_runtime::semradiff::model::{InferOptions, ModelConfig, ModelLimits, SemanticPoint, Stage2Network};
use semradiff_runtime::semradiff::pipeline::{Pipeline, PipelineStats};
use semradiff_runtime::semradiff::sampler::SamplerKind;
use semradiff_runtime::Arena;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Instant;

/// What a run is configured with (the `run` flags of the same names).
#[derive(Clone, Debug)]
pub struct InferSettings {
    /// Model: f32 safetensors or blob (detected from the bytes).
    pub model: PathBuf,
    /// Sampler text (`cd`, `cd:N`, `edm:N`); `None` for the model's default.
    pub sampler: Option<String>,
    /// Noise seed.
    pub seed: u64,
    /// Worker threads, `1..=MAX_THREADS` (results are identical for any).
    pub threads: usize,
    /// With an int8 blob: the int8 attention core too.
    pub int8_attention: bool,
    /// `edm:N` on the distilled student with EDM preconditioning (a model
    /// without an EDM teacher needs it for `edm:N`; said on stderr).
    pub edm_on_student: bool,
}

/// A model opened and checked, with everything its pipeline is planned from.
pub struct LoadedModel {
    /// The file.
    pub file: ModelFile,
    /// Its configuration.
    pub cfg: ModelConfig,
    /// The sampler that runs.
    pub sampler: SamplerKind,
    /// The Stage II network the sampler runs (student or EDM teacher).
    pub network: Stage2Network,
    /// The precision it runs in (the file's own; `int8-attn` on request).
    pub precision: Precision,
    /// The pipeline's limits (voxels, threads, EDM steps, precision).
    pub limits: ModelLimits,
    /// Arena bytes of the pipeline.
    pub arena_bytes: usize,
    /// The settings it was opened with.
    pub settings: InferSettings,
}

impl LoadedModel {
    /// Opens the model, parses the sampler and plans the arena.
    pub fn open(s: &InferSettings) -> Result<LoadedModel> {
        let file = ModelFile::open(&s.model)?;
        let cfg = file.config().clone();
        let sampler = match &s.sampler {
            Some(t) => SamplerKind::parse(t, &cfg.sigma).with_context(|| format!("--sampler {t}"))?,
            None => cfg.sampler.clone(),
        };
        let network = crate::cmd::stage2_network(&cfg, &sampler, s.edm_on_student, &format!("{}", s.model.display()))?;
        let edm_steps = match sampler {
            SamplerKind::EdmHeun { steps } => steps,
            _ => 1,
        };
        let precision =
            file.precision_with(s.int8_attention).with_context(|| format!("--model {}", s.model.display()))?;
        let limits =
            ModelLimits { max_voxels: cfg.max_voxels(), threads: s.threads, max_edm_steps: edm_steps, precision };
        let arena_bytes = Pipeline::plan(&cfg, &limits)?.bytes();
        Ok(LoadedModel { file, cfg, sampler, network, precision, limits, arena_bytes, settings: s.clone() })
    }

    /// Builds the pipeline on a fresh arena and the executor, and runs
    /// `body` with them (the only allocation is here, before the first
    /// frame).
    pub fn with_session<R>(&self, body: impl FnOnce(&mut Session<'_, '_>) -> Result<R>) -> Result<R> {
        let plan = Pipeline::plan(&self.cfg, &self.limits)?;
        let mut buf = crate::io::arena_buffer(plan.bytes_unaligned())?;
        let mut arena = Arena::new(&mut buf);
        let model: &Path = &self.settings.model;
        let mut pipe = Pipeline::new(&self.cfg, &self.limits, &self.file, &mut arena)
            .map_err(|e| explain_load_error(e, &self.cfg, &self.file))
            .with_context(|| format!("loading the model {}", model.display()))?;
        let pool;
        let exec: &dyn Executor = if self.settings.threads > 1 {
            pool = ThreadPool::new(self.settings.threads)?;
            &pool
        } else {
            &Serial
        };
        let opts = InferOptions {
            seed: self.settings.seed,
            sampler: Some(&self.sampler),
            clock: Some(now_ns),
            edm_on_student: self.settings.edm_on_student,
        };
        body(&mut Session { pipe: &mut pipe, exec, opts, classes: self.cfg.classes })
    }
}

/// Nanoseconds since the first call (the runtime's tick clock).
pub fn now_ns() -> u64 {
    static T0: OnceLock<Instant> = OnceLock::new();
    T0.get_or_init(Instant::now).elapsed().as_nanos() as u64
}

/// A ready pipeline: frames go in one after the other.
pub struct Session<'p, 'a> {
    pipe: &'p mut Pipeline<'a>,
    exec: &'p dyn Executor,
    opts: InferOptions<'p>,
    classes: usize,
}

impl Session<'_, '_> {
    /// Pushes one cube (R x E x A linear power, the sensor's shape) with its
    /// pose (`world_from_radar`) into the pre-processing ring and infers;
    /// returns the frame's record (counts, per-stage ms; `frame` = `index`)
    /// and the points (radar frame, metres). A bad cube or pose is an error
    /// and leaves the ring as it was.
    pub fn infer(&mut self, index: usize, cube: &[f32], pose: &Pose) -> Result<(FrameRecord, &[SemanticPoint])> {
        let t0 = now_ns();
        self.pipe.push_frame(cube, pose)?;
        let t1 = now_ns();
        let stats = self.pipe.infer(&self.opts, self.exec)?;
        let rec = FrameRecord::new(index, &stats, self.pipe.points(), self.classes, t1 - t0);
        Ok((rec, self.pipe.points()))
    }
}

impl Session<'_, '_> {
    /// The points of the last inference (radar frame, metres).
    pub fn points(&self) -> &[SemanticPoint] {
        self.pipe.points()
    }

    /// The CFAR detections of the frame just pushed: bin centres in its
    /// radar frame, metres (at most `cfar.max_detections`).
    pub fn detections(&self) -> Vec<[f32; 3]> {
        let [x, y, z] = self.pipe.latest_detections();
        x.iter().zip(y).zip(z).map(|((&x, &y), &z)| [x, y, z]).collect()
    }
}

/// One frame's counts and timings (a record of `run.json`).
#[derive(Clone, Debug, Serialize)]
pub struct FrameRecord {
    /// Frame index.
    pub frame: usize,
    /// Frames accumulated.
    pub frames_in_ring: usize,
    /// Stage I voxels.
    pub m: usize,
    /// Voxels kept by Stage I.
    pub l: usize,
    /// Output points.
    pub n: usize,
    /// Points per class 0..S (class 0 is always 0).
    pub per_class: Vec<usize>,
    /// Stage II network evaluations.
    pub evaluations: usize,
    /// Milliseconds: push (filter + CFAR), accumulation, Stage I, Stage II, output.
    pub ms: [f64; 5],
}

/// Names of [`FrameRecord::ms`]'s entries.
pub const STAGE_NAMES: [&str; 5] = ["push", "accumulate", "stage1", "stage2", "output"];

impl FrameRecord {
    fn new(i: usize, s: &PipelineStats, points: &[SemanticPoint], classes: usize, push_ns: u64) -> FrameRecord {
        let mut per_class = vec![0; classes];
        for p in points {
            if let Some(c) = per_class.get_mut(p.label as usize) {
                *c += 1;
            }
        }
        let ms = |t: u64| t as f64 / 1e6;
        FrameRecord {
            frame: i,
            frames_in_ring: s.preprocess.frames,
            m: s.model.m,
            l: s.model.l,
            n: s.model.n,
            per_class,
            evaluations: s.model.evaluations,
            ms: [
                ms(push_ns),
                ms(s.preprocess_ticks),
                ms(s.model.stage1_ticks),
                ms(s.model.stage2_ticks),
                ms(s.model.output_ticks),
            ],
        }
    }

    /// The line `run` prints for the frame.
    pub fn line(&self) -> String {
        format!(
            "frame {}: M {} L {} N {} [{}] | push {:.1} ms, accumulate {:.1}, stage I {:.1}, stage II {:.1} ({} eval), output {:.2}",
            self.frame,
            self.m,
            self.l,
            self.n,
            self.per_class[1..].iter().map(|c| c.to_string()).collect::<Vec<_>>().join(" "),
            self.ms[0],
            self.ms[1],
            self.ms[2],
            self.ms[3],
            self.evaluations,
            self.ms[4]
        )
    }
}
