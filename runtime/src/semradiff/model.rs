//! The two Sem-RaDiff stages on one arena (spec "Stage I", "Stage II";
//! tensor names and decisions in docs/model-format.md):
//!
//! ```text
//! V_c, [I_c, I_p] (M) -> Stage I backbone -> struct_head / sem_head
//!   -> y_st = sigmoid, label = argmax, keep label != free  (L voxels)
//!   -> C = [y_st, label / (S - 1)]
//!   -> sampler (one-step consistency by default) over a Stage II network
//!      F(x_in; sigma, C) = out_head(backbone2([x_in, C]; emb(sigma))):
//!      the distilled student (`stage2.*`; `cd`, `cd:N`) or the EDM teacher
//!      (`teacher.*`, optional; `edm:N`), each with its preconditioning
//!   -> argmax, drop free -> N semantic points (voxel centres + label)
//! ```
//!
//! [`Model::plan`] is the exact arena size for `(config, limits)`;
//! [`Model::new`] carves everything and loads both stages' weights;
//! [`Model::infer`] allocates nothing.

use super::precond::{Preconditioning, SigmaConfig};
use super::sampler::{Denoiser, Sampler, SamplerKind, Sampling};
use crate::arena::{Arena, Carver, Plan};
use crate::error::{check_finite, Error, Result};
use crate::kernels::Executor;
use crate::nn::activation::sigmoid;
use crate::ptv3::backbone::{PairLoad, PlanBreakdown, Tap};
use crate::ptv3::weights::{LoadOptions, WeightSource};
use crate::ptv3::{Backbone, DecoderCpe, HeadKind, Limits, Precision, Ptv3Config};
use crate::radar::{CartesianGrid, PreprocessConfig};

/// Tensor-name prefix of Stage I.
pub const STAGE1_PREFIX: &str = "stage1.";
/// Tensor-name prefix of Stage II (the distilled student).
pub const STAGE2_PREFIX: &str = "stage2.";
/// Tensor-name prefix of the optional EDM teacher: Stage II's key set with
/// `stage2.` replaced by `teacher.`, same shapes and configuration.
pub const TEACHER_PREFIX: &str = "teacher.";

/// Where a Stage II block adds the sigma embedding when its cpe convolves
/// the skip branch (`decoder_cpe = "skip"`, a decoder's first block); in
/// every other block both readings are the same computation
/// (docs/model-format.md, Stage II step 4).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum SigmaEmbedEntry {
    /// `cpe-input`: added to the block input and to the cpe's input (the
    /// skip features), so every cpe sees `features + emb_proj(...)`. What
    /// this runtime computes.
    CpeInput,
    /// `block-input`: added to the block input after the skip cpe (the cpe
    /// sees the skip features without the embedding). Read and refused
    /// where it differs from `cpe-input`.
    BlockInput,
}

impl SigmaEmbedEntry {
    /// The model file's name: `cpe-input` or `block-input`.
    pub const fn name(self) -> &'static str {
        match self {
            SigmaEmbedEntry::CpeInput => "cpe-input",
            SigmaEmbedEntry::BlockInput => "block-input",
        }
    }

    /// The value named `name` ([`SigmaEmbedEntry::name`]), if any.
    pub fn from_name(name: &str) -> Option<Self> {
        [SigmaEmbedEntry::CpeInput, SigmaEmbedEntry::BlockInput].into_iter().find(|e| e.name() == name)
    }
}

/// The Stage II networks of a model and the preconditioning each was
/// trained with (the configuration's `stage2_networks`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Stage2Networks {
    /// The distilled student (`stage2.*`), run by `cd` / `cd:N`.
    pub student: Preconditioning,
    /// The EDM teacher (`teacher.*`), run by `edm:N`; `None`: not shipped.
    pub teacher: Option<Preconditioning>,
}

impl Default for Stage2Networks {
    /// A consistency student, no teacher (what a version-1 file means).
    fn default() -> Self {
        Stage2Networks { student: Preconditioning::Consistency, teacher: None }
    }
}

/// One of the Stage II networks of a [`Model`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stage2Network {
    /// The distilled student (`stage2.*`).
    Student,
    /// The EDM teacher (`teacher.*`).
    Teacher,
}

impl Stage2Network {
    /// `student` or `teacher`.
    pub const fn name(self) -> &'static str {
        match self {
            Stage2Network::Student => "student",
            Stage2Network::Teacher => "teacher",
        }
    }
}

/// Everything a model file's configuration holds (docs/model-format.md).
#[derive(Clone, Debug, PartialEq)]
pub struct ModelConfig {
    /// S: classes including `free` (index 0).
    pub classes: usize,
    /// Stage I module (`Ptv3Config::stage1`).
    pub stage1: Ptv3Config,
    /// Stage II module (`Ptv3Config::stage2`), of the student and of the
    /// teacher alike.
    pub stage2: Ptv3Config,
    /// Which Stage II networks the model holds, with their preconditioning.
    pub networks: Stage2Networks,
    /// Where the sigma embedding enters a block whose cpe reads the skip branch.
    pub sigma_embed_entry: SigmaEmbedEntry,
    /// Noise levels and preconditioning constants.
    pub sigma: SigmaConfig,
    /// The default sampler.
    pub sampler: SamplerKind,
    /// Sensor, grid, K, q and CFAR the model was trained for.
    pub preprocess: PreprocessConfig,
}

/// Sigma-embedding widths (E, T) of the presets.
pub const fn preset_sigma_embed(backbone: &str) -> (usize, usize) {
    if matches!(backbone.as_bytes(), b"tiny") {
        (16, 32)
    } else {
        (64, 128)
    }
}

impl ModelConfig {
    /// A preset: `tiny` (tiny sensor), `ours-m`, `ours-l` (paper sensor),
    /// 5 classes, spec sigmas, one-step consistency sampling.
    pub fn preset(name: &str) -> Option<Self> {
        let backbone = Ptv3Config::by_name(name)?;
        let preprocess = if name == "tiny" { PreprocessConfig::tiny() } else { PreprocessConfig::paper() };
        Some(Self::new(backbone, 5, preset_sigma_embed(name), preprocess))
    }

    /// Both stages on one backbone shape with `classes` and sigma embedding
    /// widths `(E, T)`.
    pub fn new(
        backbone: Ptv3Config,
        classes: usize,
        sigma_embed: (usize, usize),
        preprocess: PreprocessConfig,
    ) -> Self {
        let sigma = SigmaConfig::default();
        ModelConfig {
            classes,
            stage1: backbone.clone().stage1(classes),
            stage2: backbone.stage2(classes, sigma_embed.0, sigma_embed.1),
            networks: Stage2Networks::default(),
            sigma_embed_entry: SigmaEmbedEntry::CpeInput,
            sampler: SamplerKind::one_step(&sigma),
            sigma,
            preprocess,
        }
    }

    /// This configuration with an EDM teacher (`teacher.*` tensors).
    pub fn with_teacher(mut self) -> Self {
        self.networks.teacher = Some(Preconditioning::Edm);
        self
    }

    /// The Stage II network `kind` runs and the preconditioning it is
    /// evaluated with: `cd` / `cd:N` the student with its own; `edm:N` the
    /// teacher with its own, or with `edm_on_student` the student with EDM's
    /// (an explicit request: without a teacher, `edm:N` is refused).
    pub fn stage2_network_for(
        &self,
        kind: &SamplerKind,
        edm_on_student: bool,
    ) -> Result<(Stage2Network, Preconditioning)> {
        match (kind, self.networks.teacher) {
            (SamplerKind::Consistency(_), _) => Ok((Stage2Network::Student, self.networks.student)),
            (SamplerKind::EdmHeun { .. }, _) if edm_on_student => Ok((Stage2Network::Student, Preconditioning::Edm)),
            (SamplerKind::EdmHeun { .. }, Some(p)) => Ok((Stage2Network::Teacher, p)),
            (SamplerKind::EdmHeun { .. }, None) => Err(Error::BadConfig {
                field: "sampler",
                reason: "edm:N runs the EDM teacher and this model has none (no teacher.* tensors); \
                         ask for the student with EDM preconditioning explicitly (edm_on_student, --edm-on-student)",
            }),
        }
    }

    /// Checks every part and that the stages fit together.
    pub fn validate(&self) -> Result<()> {
        let bad = |field, reason| Err(Error::BadConfig { field, reason });
        if self.classes < 2 || self.classes > 255 {
            return bad("classes", "must be between 2 and 255 (free + at least one class)");
        }
        self.stage1.validate()?;
        self.stage2.validate()?;
        self.sigma.validate()?;
        self.preprocess.validate()?;
        let s = self.classes;
        if self.stage1.in_channels != 2 {
            return bad("stage1.in_channels", "must be 2 ([I_c, I_p])");
        }
        if self.stage1.head(HeadKind::Struct).map(|h| h.1) != Some(1) {
            return bad("stage1.heads", "needs struct_head with 1 channel");
        }
        if self.stage1.head(HeadKind::Sem).map(|h| h.1) != Some(s) {
            return bad("stage1.heads", "needs sem_head with `classes` channels");
        }
        if self.stage1.emb_channels != 0 {
            return bad("stage1.sigma_embed", "Stage I has no sigma embedding");
        }
        if self.stage2.in_channels != s + 2 {
            return bad("stage2.in_channels", "must be classes + 2 ([x, C])");
        }
        if self.stage2.head(HeadKind::Out).map(|h| h.1) != Some(s) {
            return bad("stage2.heads", "needs out_head with `classes` channels");
        }
        if self.stage2.emb_channels == 0 {
            return bad("stage2.sigma_embed", "Stage II needs a sigma embedding");
        }
        if self.sigma_embed_entry == SigmaEmbedEntry::BlockInput && self.stage2.decoder_cpe == DecoderCpe::SkipBranch {
            return bad(
                "sigma_embed.entry",
                "\"block-input\" is not supported with decoder_cpe \"skip\": this runtime adds the sigma \
                 embedding to the cpe's input as well (\"cpe-input\")",
            );
        }
        // The pair shares one level structure and its buffers
        // (`Backbone::new_pair`): the same pooling, number of orders and
        // encoder widths, checked here so that every reader of a model file
        // names the field (the pair planner's own check cannot).
        if self.stage1.stride != self.stage2.stride {
            return bad("stage2.stride", "must equal stage1.stride (both stages run on the same levels)");
        }
        if self.stage1.order.len() != self.stage2.order.len() {
            return bad("stage2.order", "must have as many orders as stage1.order (both stages share the levels)");
        }
        if self.stage1.enc_channels != self.stage2.enc_channels {
            return bad("stage2.enc_channels", "must equal stage1.enc_channels (both stages share the level buffers)");
        }
        Ok(())
    }

    /// M: the most voxels pre-processing hands to Stage I.
    pub fn max_voxels(&self) -> usize {
        self.preprocess.voxels_kept()
    }
}

/// What the arena is planned for besides the configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ModelLimits {
    /// Most Stage I voxels (M); [`ModelConfig::max_voxels`] for a pipeline.
    pub max_voxels: usize,
    /// Workers of the executor passed to [`Model::infer`].
    pub threads: usize,
    /// Longest EDM schedule (`edm:N`) a run may ask for.
    pub max_edm_steps: usize,
    /// Weight precision of both backbones ([`Precision::Int8`]: int8 block
    /// layers; heads, stems and the sigma embedding stay f32).
    pub precision: Precision,
}

impl ModelLimits {
    /// The limits of a pipeline on `cfg`: M voxels, `threads` workers, EDM up to 40 steps, f32.
    pub fn for_config(cfg: &ModelConfig, threads: usize) -> Self {
        ModelLimits { max_voxels: cfg.max_voxels(), threads, max_edm_steps: 40, precision: Precision::F32 }
    }

    /// The backbone limits of both networks on `grid` (the model's voxel grid).
    pub fn backbone(&self, grid: &CartesianGrid) -> Limits {
        let g = grid.dims;
        Limits {
            max_points: self.max_voxels,
            grid: Some([g[0] as u32, g[1] as u32, g[2] as u32]),
            threads: self.threads,
            precision: self.precision,
        }
    }
}

/// Arena bytes of a [`Model`] by part (they add up to [`Model::plan`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct ModelPlan {
    /// Stage I backbone and heads, with the working buffers (structure,
    /// features, scratch) both networks share, sized for either.
    pub stage1: PlanBreakdown,
    /// Stage II backbone, sigma embedding and head: weights only (it runs
    /// on Stage I's working buffers).
    pub stage2: PlanBreakdown,
    /// The EDM teacher: a second set of Stage II weights (on the same
    /// working buffers); all zero without a teacher.
    pub teacher: PlanBreakdown,
    /// Stage I outputs, the condition and Stage II's input rows.
    pub stage_buffers: usize,
    /// Sampler state (x, scratch, schedule).
    pub sampler: usize,
    /// The semantic point output (M points).
    pub output: usize,
}

impl ModelPlan {
    /// Sum of the parts.
    pub fn total(&self) -> usize {
        self.stage1.total()
            + self.stage2.total()
            + self.teacher.total()
            + self.stage_buffers
            + self.sampler
            + self.output
    }

    /// Weight bytes of both stages and the teacher.
    pub fn weights(&self) -> usize {
        self.stage1.weights + self.stage2.weights + self.teacher.weights
    }
}

/// One output point: the centre of a voxel and its class.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct SemanticPoint {
    /// Voxel centre in the current radar frame, metres (x forward, y left, z up).
    pub position: [f32; 3],
    /// Class index (1 ground, 2 tree, 3 pole, 4 wire; never 0 = free).
    pub label: u32,
    /// Grid coordinate of the voxel.
    pub voxel: [u32; 3],
}

/// Counts and timings of one [`Model::infer`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct InferStats {
    /// Stage I voxels.
    pub m: usize,
    /// Voxels Stage I kept (not free).
    pub l: usize,
    /// Output points (Stage II labels not free).
    pub n: usize,
    /// Stage II network evaluations.
    pub evaluations: usize,
    /// Clock ticks of Stage I (0 without a clock).
    pub stage1_ticks: u64,
    /// Clock ticks of Stage II (sampling).
    pub stage2_ticks: u64,
    /// Clock ticks of the output step.
    pub output_ticks: u64,
}

/// Options of one inference (default: seed 0, the model's sampler, no clock).
#[derive(Clone, Copy, Debug, Default)]
pub struct InferOptions<'s> {
    /// Noise seed.
    pub seed: u64,
    /// Sampler; `None` uses the model's default.
    pub sampler: Option<&'s SamplerKind>,
    /// Monotonic tick counter for the stage timings.
    pub clock: Option<fn() -> u64>,
    /// Runs `edm:N` on the student with EDM preconditioning instead of on
    /// the teacher (which a model without one requires); `cd` ignores it.
    pub edm_on_student: bool,
}

/// Which network a [`ModelTap`] comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Network {
    /// The Stage I backbone.
    Stage1,
    /// The Stage II backbone that the sampler runs (student or teacher), at
    /// network evaluation `n` (0-based).
    Stage2(usize),
}

/// A backbone stage output seen during [`Model::infer_with_taps`].
#[derive(Clone, Copy, Debug)]
pub struct ModelTap<'t> {
    /// Which network.
    pub network: Network,
    /// The backbone tap (stage, coordinates, features).
    pub tap: Tap<'t>,
}

/// Stage I results of the last inference (input order, M rows).
#[derive(Clone, Copy, Debug)]
pub struct Stage1View<'m> {
    /// Structural mask `y_st` (M).
    pub struct_mask: &'m [f32],
    /// Semantic logits (M x S).
    pub sem_logits: &'m [f32],
    /// Argmax labels (M).
    pub labels: &'m [u8],
    /// Indices (into M) of the kept voxels (L).
    pub keep: &'m [u32],
    /// Their grid coordinates (L).
    pub coords: &'m [[u32; 3]],
    /// Condition C (L x 2).
    pub condition: &'m [f32],
}

/// Both stages with all their buffers.
pub struct Model<'a> {
    cfg: ModelConfig,
    limits: ModelLimits,
    stage1: Backbone<'a>,
    stage2: Backbone<'a>,
    teacher: Option<Backbone<'a>>,
    sampler: Sampler<'a>,
    bufs: StageBuffers<'a>,
    points: &'a mut [SemanticPoint],
    m: usize,
    l: usize,
    n: usize,
}

impl core::fmt::Debug for Model<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "Model({} classes, M <= {})", self.cfg.classes, self.limits.max_voxels)
    }
}

/// The buffers between and around the two stages, listed once
/// ([`StageBuffers::carve`]); M = `max_voxels`, S = classes, C0 the wider
/// backbone output.
struct StageBuffers<'a> {
    /// Stage I input features `[I_c, I_p]` (M x 2).
    feat1: &'a mut [f32],
    /// A backbone's output features (M x C0).
    hidden: &'a mut [f32],
    /// Structural mask (M).
    struct_mask: &'a mut [f32],
    /// Semantic logits (M x S).
    logits: &'a mut [f32],
    /// Argmax labels (M).
    labels: &'a mut [u8],
    /// Kept voxel indices (M).
    keep: &'a mut [u32],
    /// Kept voxel coordinates (M).
    coords: &'a mut [[u32; 3]],
    /// Condition C (M x 2).
    condition: &'a mut [f32],
    /// Stage II input features `[x, C]` (M x (S + 2)).
    feat2: &'a mut [f32],
    /// Stage II output (M x S).
    x0: &'a mut [f32],
}

impl<'a> StageBuffers<'a> {
    /// Carves (or, on a planning [`Carver`], counts) the stage buffers.
    fn carve(cfg: &ModelConfig, lim: &ModelLimits, c: &mut Carver<'_, 'a>) -> Result<Self> {
        let (m, s) = (lim.max_voxels, cfg.classes);
        let c0 = cfg.stage1.out_channels().max(cfg.stage2.out_channels());
        Ok(StageBuffers {
            feat1: c.alloc::<f32>("model.feat1", 2 * m)?,
            hidden: c.alloc::<f32>("model.hidden", m * c0)?,
            struct_mask: c.alloc::<f32>("model.struct_mask", m)?,
            logits: c.alloc::<f32>("model.sem_logits", m * s)?,
            labels: c.alloc::<u8>("model.labels", m)?,
            keep: c.alloc::<u32>("model.keep", m)?,
            coords: c.alloc::<[u32; 3]>("model.coords", m)?,
            condition: c.alloc::<f32>("model.condition", 2 * m)?,
            feat2: c.alloc::<f32>("model.feat2", m * (s + 2))?,
            x0: c.alloc::<f32>("model.x0", m * s)?,
        })
    }
}

impl<'a> Model<'a> {
    /// Exact arena bytes by part.
    pub fn plan_breakdown(cfg: &ModelConfig, limits: &ModelLimits) -> Result<ModelPlan> {
        cfg.validate()?;
        check_limits(cfg, limits)?;
        let bl = limits.backbone(&cfg.preprocess.grid);
        let mut b = Carver::plan();
        StageBuffers::carve(cfg, limits, &mut b)?;
        let mut out = Plan::new();
        out.add::<SemanticPoint>(limits.max_voxels);
        let twin = cfg.networks.teacher.is_some();
        let [stage1, stage2, teacher] = Backbone::plan_pair_with_twin(&cfg.stage1, &cfg.stage2, &bl, twin)?;
        Ok(ModelPlan {
            stage1,
            stage2,
            teacher,
            stage_buffers: b.planned().bytes(),
            sampler: Sampler::plan(limits.max_voxels, cfg.classes, limits.max_edm_steps).bytes(),
            output: out.bytes(),
        })
    }

    /// The exact arena plan (from a 64-byte aligned start).
    pub fn plan(cfg: &ModelConfig, limits: &ModelLimits) -> Result<Plan> {
        let b = Self::plan_breakdown(cfg, limits)?;
        let mut p = Plan::new();
        p.add::<u8>(b.total());
        Ok(p)
    }

    /// Checks both stages' tensors in `src` (names `stage1.*`, `stage2.*`,
    /// and `teacher.*` exactly when `cfg` records a teacher), carves every
    /// buffer and loads the weights.
    pub fn new(cfg: &ModelConfig, limits: &ModelLimits, src: &dyn WeightSource, arena: &mut Arena<'a>) -> Result<Self> {
        cfg.validate()?;
        check_limits(cfg, limits)?;
        check_teacher_presence(cfg, src)?;
        let bl = limits.backbone(&cfg.preprocess.grid);
        let opts = |prefix| LoadOptions { prefix, conv_layout: None };
        let teacher = cfg.networks.teacher.map(|_| opts(TEACHER_PREFIX));
        // One set of working buffers for all networks (they run one after
        // the other): Stage I holds it, Stage II borrows it while sampling.
        let load = PairLoad { first: opts(STAGE1_PREFIX), second: opts(STAGE2_PREFIX), twin: teacher };
        let (stage1, stage2, teacher) = Backbone::new_pair_with_twin(&cfg.stage1, &cfg.stage2, &bl, src, load, arena)?;
        let bufs = StageBuffers::carve(cfg, limits, &mut Carver::arena(arena))?;
        let m = limits.max_voxels;
        let sampler = Sampler::new(m, cfg.classes, limits.max_edm_steps, arena)?;
        let points = arena.alloc::<SemanticPoint>("model.points", m)?;
        Ok(Model {
            cfg: cfg.clone(),
            limits: *limits,
            stage1,
            stage2,
            teacher,
            sampler,
            bufs,
            points,
            m: 0,
            l: 0,
            n: 0,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The limits the arena was planned for.
    pub fn limits(&self) -> &ModelLimits {
        &self.limits
    }

    /// Runs both stages on a Stage I input: `voxel_index` (M unique grid
    /// coordinates inside the model's grid), `intensity` I_c (M) and `rpc`
    /// I_p (M). Returns the counts; the points are [`Model::points`].
    pub fn infer(
        &mut self,
        voxel_index: &[[u32; 3]],
        intensity: &[f32],
        rpc: &[f32],
        opts: &InferOptions<'_>,
        exec: &dyn Executor,
    ) -> Result<InferStats> {
        self.infer_with_taps(voxel_index, intensity, rpc, opts, exec, &mut |_| {})
    }

    /// [`Model::infer`] calling `tap` after every backbone stage of both
    /// networks (for accuracy checks of quantized models).
    pub fn infer_with_taps(
        &mut self,
        voxel_index: &[[u32; 3]],
        intensity: &[f32],
        rpc: &[f32],
        opts: &InferOptions<'_>,
        exec: &dyn Executor,
        tap: &mut dyn FnMut(&ModelTap<'_>),
    ) -> Result<InferStats> {
        let m = voxel_index.len();
        self.m = 0;
        self.l = 0;
        self.n = 0;
        if m > self.limits.max_voxels {
            return Err(Error::CapacityExceeded { what: "voxel_index", capacity: self.limits.max_voxels });
        }
        if intensity.len() != m {
            return Err(Error::ShapeMismatch { what: "intensity", expected: m, got: intensity.len() });
        }
        if rpc.len() != m {
            return Err(Error::ShapeMismatch { what: "rpc", expected: m, got: rpc.len() });
        }
        check_finite("intensity", intensity)?;
        check_finite("rpc", rpc)?;
        let tick = || opts.clock.map_or(0, |c| c());
        let mut stats = InferStats { m, ..InferStats::default() };
        if m == 0 {
            // An empty scene (nothing above the thresholds) has no points.
            return Ok(stats);
        }
        let t0 = tick();
        self.stage1_forward(voxel_index, intensity, rpc, exec, tap)?;
        stats.l = self.l;
        let t1 = tick();
        stats.stage1_ticks = t1.wrapping_sub(t0);
        if self.l > 0 {
            let kind = opts.sampler.unwrap_or(&self.cfg.sampler).clone();
            stats.evaluations = self.run_sampler(&kind, opts.edm_on_student, opts.seed, None, exec, tap)?;
        }
        let t2 = tick();
        stats.stage2_ticks = t2.wrapping_sub(t1);
        self.output()?;
        stats.n = self.n;
        stats.output_ticks = tick().wrapping_sub(t2);
        Ok(stats)
    }

    /// Stage II alone with a given initial noise `z` (L x S, the kept
    /// voxels of the last [`Model::infer`]): the sampler starts from
    /// `sigma_0 z` (`edm_on_student` as in [`InferOptions`]). For tests
    /// against reference data; returns evaluations.
    pub fn resample_with_noise(
        &mut self,
        kind: &SamplerKind,
        edm_on_student: bool,
        z: &[f32],
        exec: &dyn Executor,
    ) -> Result<usize> {
        let n = self.l * self.cfg.classes;
        if z.len() != n {
            return Err(Error::ShapeMismatch { what: "noise", expected: n, got: z.len() });
        }
        check_finite("noise", z)?;
        let evals = self.run_sampler(kind, edm_on_student, 0, Some(z), exec, &mut |_| {})?;
        self.output()?;
        Ok(evals)
    }

    /// The semantic points of the last inference (N).
    pub fn points(&self) -> &[SemanticPoint] {
        &self.points[..self.n]
    }

    /// Stage II's final `x` of the last inference (L x S).
    pub fn stage2_output(&self) -> &[f32] {
        &self.bufs.x0[..self.l * self.cfg.classes]
    }

    /// Stage I results of the last inference.
    pub fn stage1(&self) -> Stage1View<'_> {
        let (m, l, s) = (self.m, self.l, self.cfg.classes);
        Stage1View {
            struct_mask: &self.bufs.struct_mask[..m],
            sem_logits: &self.bufs.logits[..m * s],
            labels: &self.bufs.labels[..m],
            keep: &self.bufs.keep[..l],
            coords: &self.bufs.coords[..l],
            condition: &self.bufs.condition[..2 * l],
        }
    }

    /// Evaluates the Stage II network `F(x_in; c_noise, C)` once on the kept
    /// voxels of the last inference (`x_in`, `out`: L x S).
    pub fn stage2_network(&mut self, x_in: &[f32], c_noise: f32, out: &mut [f32], exec: &dyn Executor) -> Result<()> {
        self.stage1.swap_work(&mut self.stage2);
        let r = self.stage2_network_lent(x_in, c_noise, out, exec);
        self.stage1.swap_work(&mut self.stage2);
        r
    }

    fn stage2_network_lent(&mut self, x_in: &[f32], c_noise: f32, out: &mut [f32], exec: &dyn Executor) -> Result<()> {
        let l = self.l;
        let mut net = Stage2Net {
            backbone: &mut self.stage2,
            coords: &self.bufs.coords[..l],
            condition: &self.bufs.condition[..2 * l],
            feat: &mut self.bufs.feat2[..],
            hidden: &mut self.bufs.hidden[..],
            classes: self.cfg.classes,
            exec,
            tap: &mut |_| {},
            evaluation: 0,
        };
        net.network(x_in, c_noise, out)
    }

    fn stage1_forward(
        &mut self,
        voxel_index: &[[u32; 3]],
        intensity: &[f32],
        rpc: &[f32],
        exec: &dyn Executor,
        tap: &mut dyn FnMut(&ModelTap<'_>),
    ) -> Result<()> {
        let m = voxel_index.len();
        let s = self.cfg.classes;
        let c0 = self.cfg.stage1.out_channels();
        let feat = &mut self.bufs.feat1[..2 * m];
        for ((f, &i), &p) in feat.chunks_exact_mut(2).zip(intensity).zip(rpc) {
            f[0] = i;
            f[1] = p;
        }
        let hidden = &mut self.bufs.hidden[..m * c0];
        self.stage1.forward_with_taps(voxel_index, feat, hidden, exec, &mut |t| {
            tap(&ModelTap { network: Network::Stage1, tap: *t })
        })?;
        self.stage1.head(HeadKind::Struct, hidden, &mut self.bufs.struct_mask[..m], exec)?;
        self.stage1.head(HeadKind::Sem, hidden, &mut self.bufs.logits[..m * s], exec)?;
        // Finite inputs and weights can still overflow to NaN / infinity
        // (e.g. a weight of 3e38); argmax would then silently call every
        // voxel free.
        self.m = 0;
        check_finite("stage1.struct_head output", &self.bufs.struct_mask[..m])?;
        check_finite("stage1.sem_head output", &self.bufs.logits[..m * s])?;
        self.m = m;
        let mut l = 0;
        let denom = (s - 1) as f32;
        for (i, &coord) in voxel_index.iter().enumerate() {
            let y = sigmoid(self.bufs.struct_mask[i]);
            self.bufs.struct_mask[i] = y;
            let label = argmax(&self.bufs.logits[i * s..(i + 1) * s]);
            self.bufs.labels[i] = label as u8;
            if label != 0 {
                self.bufs.keep[l] = i as u32;
                self.bufs.coords[l] = coord;
                self.bufs.condition[2 * l] = y;
                self.bufs.condition[2 * l + 1] = label as f32 / denom;
                l += 1;
            }
        }
        self.l = l;
        Ok(())
    }

    /// Stage II sampling on the network `kind` runs
    /// ([`ModelConfig::stage2_network_for`]), with the shared working
    /// buffers lent to it (and returned, also on error).
    fn run_sampler(
        &mut self,
        kind: &SamplerKind,
        edm_on_student: bool,
        seed: u64,
        z: Option<&[f32]>,
        exec: &dyn Executor,
        tap: &mut dyn FnMut(&ModelTap<'_>),
    ) -> Result<usize> {
        if let SamplerKind::EdmHeun { steps } = kind {
            if *steps > self.limits.max_edm_steps {
                return Err(Error::CapacityExceeded { what: "EDM steps", capacity: self.limits.max_edm_steps });
            }
        }
        let (network, precond) = self.cfg.stage2_network_for(kind, edm_on_student)?;
        self.lend_work(network);
        let sigma = self.cfg.sigma;
        let how = Sampling { kind, precond, sigma: &sigma };
        let r = self.run_sampler_lent(network, &how, seed, z, exec, tap);
        self.lend_work(network);
        r
    }

    /// Swaps Stage I's working buffers with `network`'s (lends them, or
    /// takes them back). A teacher is loaded exactly when the configuration
    /// records one, which is when [`ModelConfig::stage2_network_for`] picks it.
    fn lend_work(&mut self, network: Stage2Network) {
        let Model { stage1, stage2, teacher, .. } = self;
        match (network, teacher.as_mut()) {
            (Stage2Network::Teacher, Some(t)) => stage1.swap_work(t),
            _ => stage1.swap_work(stage2),
        }
    }

    fn run_sampler_lent(
        &mut self,
        network: Stage2Network,
        how: &Sampling<'_>,
        seed: u64,
        z: Option<&[f32]>,
        exec: &dyn Executor,
        tap: &mut dyn FnMut(&ModelTap<'_>),
    ) -> Result<usize> {
        let (l, s) = (self.l, self.cfg.classes);
        // Split borrows: the sampler and the network use disjoint fields.
        let Model { stage2, teacher, sampler, bufs, .. } = self;
        let backbone = match (network, teacher.as_mut()) {
            (Stage2Network::Teacher, Some(t)) => t,
            _ => stage2,
        };
        let StageBuffers { coords, condition, feat2, hidden, x0, .. } = bufs;
        let mut net = Stage2Net {
            backbone,
            coords: &coords[..l],
            condition: &condition[..2 * l],
            feat: &mut feat2[..],
            hidden: &mut hidden[..],
            classes: s,
            exec,
            tap,
            evaluation: 0,
        };
        let out = &mut x0[..l * s];
        match z {
            None => sampler.run(&mut net, how, seed, &coords[..l], out),
            Some(z) => sampler.run_from_noise(&mut net, how, z, &coords[..l], out),
        }
    }

    fn output(&mut self) -> Result<()> {
        let s = self.cfg.classes;
        self.n = 0;
        check_finite("stage2.out_head output", &self.bufs.x0[..self.l * s])?;
        let grid = self.cfg.preprocess.grid;
        let mut n = 0;
        for (row, &c) in self.bufs.x0[..self.l * s].chunks_exact(s).zip(self.bufs.coords[..self.l].iter()) {
            let label = argmax(row);
            if label != 0 {
                self.points[n] = SemanticPoint { position: grid.voxel_centre(c), label: label as u32, voxel: c };
                n += 1;
            }
        }
        self.n = n;
        Ok(())
    }
}

/// Checks `l` against `cfg`. `max_voxels` is at most the grid's voxel count
/// (Stage I voxels are distinct cells of the grid), which also keeps every
/// buffer length below (M x channels) from overflowing `usize`.
fn check_limits(cfg: &ModelConfig, l: &ModelLimits) -> Result<()> {
    if l.max_voxels == 0 {
        return Err(Error::BadConfig { field: "max_voxels", reason: "must be at least 1" });
    }
    let cells = cfg.preprocess.grid.dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    if cells.is_none_or(|cells| l.max_voxels > cells) {
        return Err(Error::BadConfig {
            field: "max_voxels",
            reason: "more than the grid's voxel count (Stage I voxels are distinct grid cells)",
        });
    }
    let widest = cfg.stage1.out_channels().max(cfg.stage2.out_channels()).max(cfg.classes + 2);
    if l.max_voxels.checked_mul(widest).and_then(|n| n.checked_mul(8)).is_none() {
        return Err(Error::BadConfig { field: "max_voxels", reason: "buffer sizes overflow this target's usize" });
    }
    if l.threads == 0 || l.threads > crate::ptv3::config::MAX_THREADS {
        return Err(Error::BadConfig { field: "threads", reason: "must be 1..=MAX_THREADS (1024)" });
    }
    if l.max_edm_steps > super::sampler::MAX_EDM_STEPS {
        return Err(Error::BadConfig { field: "max_edm_steps", reason: "at most MAX_EDM_STEPS (1000)" });
    }
    Ok(())
}

/// The teacher tensors are there exactly when `cfg` records a teacher: a
/// set without the configuration entry is refused here; an entry with a
/// missing tensor is refused by the teacher's weight check.
fn check_teacher_presence(cfg: &ModelConfig, src: &dyn WeightSource) -> Result<()> {
    let mut any = false;
    src.visit_names(&mut |n| any |= n.starts_with(TEACHER_PREFIX));
    if any && cfg.networks.teacher.is_none() {
        return Err(Error::BadConfig {
            field: "stage2_networks.teacher",
            reason: "the weights hold teacher.* tensors but the configuration records no teacher",
        });
    }
    Ok(())
}

/// Index of the largest value (ties: the lower index; NaN never wins).
pub fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in row.iter().enumerate().skip(1) {
        if v > row[best] {
            best = i;
        }
    }
    best
}

/// The Stage II network over the kept voxels, for the samplers.
struct Stage2Net<'s, 'a> {
    backbone: &'s mut Backbone<'a>,
    coords: &'s [[u32; 3]],
    condition: &'s [f32],
    feat: &'s mut [f32],
    hidden: &'s mut [f32],
    classes: usize,
    exec: &'s dyn Executor,
    tap: &'s mut dyn FnMut(&ModelTap<'_>),
    evaluation: usize,
}

impl Denoiser for Stage2Net<'_, '_> {
    fn network(&mut self, x_in: &[f32], c_noise: f32, out: &mut [f32]) -> Result<()> {
        let (l, s) = (self.coords.len(), self.classes);
        let w = s + 2;
        if x_in.len() != l * s {
            return Err(Error::ShapeMismatch { what: "stage II input", expected: l * s, got: x_in.len() });
        }
        let feat = &mut self.feat[..l * w];
        for ((f, x), c) in feat.chunks_exact_mut(w).zip(x_in.chunks_exact(s)).zip(self.condition.chunks_exact(2)) {
            f[..s].copy_from_slice(x);
            f[s..].copy_from_slice(c);
        }
        let c0 = self.backbone.config().out_channels();
        let hidden = &mut self.hidden[..l * c0];
        let (tap, evaluation) = (&mut *self.tap, self.evaluation);
        self.backbone.forward_noise_with_taps(self.coords, feat, Some(c_noise), hidden, self.exec, &mut |t| {
            tap(&ModelTap { network: Network::Stage2(evaluation), tap: *t })
        })?;
        self.evaluation += 1;
        self.backbone.head(HeadKind::Out, hidden, out, self.exec)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each stage valid on its own, the pair not: refused by `validate`
    /// with the differing field (the pair planner only said "backbone pair").
    #[test]
    fn a_stage_pair_that_differs_in_levels_names_the_field() {
        for preset in ["tiny", "ours-m"] {
            let good = ModelConfig::preset(preset).unwrap();
            good.validate().unwrap();
            let field = |f: &dyn Fn(&mut ModelConfig)| {
                let mut c = good.clone();
                f(&mut c);
                c.stage1.validate().unwrap();
                match c.validate() {
                    Err(Error::BadConfig { field, .. }) => field,
                    other => panic!("{preset}: {other:?}"),
                }
            };
            assert_eq!(field(&|c| c.stage1.stride[0] *= 2), "stage2.stride");
            assert_eq!(field(&|c| c.stage2.stride[0] *= 2), "stage2.stride");
            assert_eq!(field(&|c| c.stage1.enc_channels[1] *= 2), "stage2.enc_channels");
            if good.stage1.order.len() > 1 {
                assert_eq!(field(&|c| _ = c.stage1.order.pop()), "stage2.order");
            }
        }
    }

    /// A `max_voxels` beyond the grid (up to `usize::MAX`) is a typed error
    /// of the planner, not an overflow panic in the buffer sizes.
    #[test]
    fn max_voxels_beyond_the_grid_is_refused_by_the_planner() {
        let cfg = ModelConfig::preset("tiny").unwrap();
        let cells: usize = cfg.preprocess.grid.dims.iter().product();
        let mut lim = ModelLimits::for_config(&cfg, 1);
        lim.max_voxels = cells;
        Model::plan(&cfg, &lim).unwrap();
        for m in [cells + 1, usize::MAX / 2, usize::MAX] {
            lim.max_voxels = m;
            match Model::plan(&cfg, &lim) {
                Err(Error::BadConfig { field: "max_voxels", .. }) => {}
                other => panic!("max_voxels {m}: {other:?}"),
            }
        }
    }
}
