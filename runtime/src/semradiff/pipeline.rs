//! The whole Sem-RaDiff inference on one arena: pre-processing ring
//! (PFA + CFAR), Stage I, Stage II, output.
//!
//! ```text
//! let bytes = Pipeline::arena_bytes(&cfg, &limits)?;      // before take-off
//! let mut pipe = Pipeline::new(&cfg, &limits, &weights, &mut arena)?;
//! loop {
//!     pipe.push_frame(&cube, &pose)?;                      // borrows the cube
//!     let stats = pipe.infer(&opts, &exec)?;               // allocates nothing
//!     for p in pipe.points() { ... }                       // N x (xyz, label)
//! }
//! ```

use super::model::{InferOptions, InferStats, Model, ModelConfig, ModelLimits, ModelPlan, ModelTap, SemanticPoint};
use crate::arena::{Arena, Plan};
use crate::error::Result;
use crate::kernels::Executor;
use crate::ptv3::weights::WeightSource;
use crate::radar::pfa::{FrameStats, Pfa, PfaStats, PushTicks, StageInput};
use crate::radar::Pose;

/// Arena bytes of a [`Pipeline`] by phase (they add up to [`Pipeline::plan`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PipelinePlan {
    /// Pre-processing: the ring of K filtered frames, CFAR, accumulation.
    pub preprocess: usize,
    /// Both stages, sampler and output.
    pub model: ModelPlan,
}

impl PipelinePlan {
    /// Total arena bytes.
    pub fn total(&self) -> usize {
        self.preprocess + self.model.total()
    }
}

/// Counts and timings of one [`Pipeline::infer`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PipelineStats {
    /// Pre-processing counts (frames, points, voxels, detections).
    pub preprocess: PfaStats,
    /// Clock ticks of the accumulation (0 without a clock).
    pub preprocess_ticks: u64,
    /// Stage counts and timings.
    pub model: InferStats,
}

/// Pre-processing and both stages.
pub struct Pipeline<'a> {
    pfa: Pfa<'a>,
    model: Model<'a>,
}

impl core::fmt::Debug for Pipeline<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "Pipeline({:?}, {} frames in the ring)", self.model, self.pfa.frames())
    }
}

impl<'a> Pipeline<'a> {
    /// Exact arena bytes by phase for `cfg` and `limits`.
    pub fn plan_breakdown(cfg: &ModelConfig, limits: &ModelLimits) -> Result<PipelinePlan> {
        Ok(PipelinePlan { preprocess: Pfa::plan(&cfg.preprocess)?.bytes(), model: Model::plan_breakdown(cfg, limits)? })
    }

    /// The exact arena plan (from a 64-byte aligned start).
    pub fn plan(cfg: &ModelConfig, limits: &ModelLimits) -> Result<Plan> {
        let mut p = Plan::new();
        p.add::<u8>(Self::plan_breakdown(cfg, limits)?.total());
        Ok(p)
    }

    /// `plan(cfg, limits).bytes()`: what a `static` arena must hold.
    pub fn arena_bytes(cfg: &ModelConfig, limits: &ModelLimits) -> Result<usize> {
        Ok(Self::plan(cfg, limits)?.bytes())
    }

    /// Carves everything from `arena` and loads the weights of `src`.
    /// `limits.max_voxels` must be at least the configuration's M.
    pub fn new(cfg: &ModelConfig, limits: &ModelLimits, src: &dyn WeightSource, arena: &mut Arena<'a>) -> Result<Self> {
        cfg.validate()?;
        if limits.max_voxels < cfg.max_voxels() {
            return Err(crate::Error::BadConfig {
                field: "max_voxels",
                reason: "a pipeline needs room for M = voxels_kept() voxels",
            });
        }
        let pfa = Pfa::new(&cfg.preprocess, arena)?;
        let model = Model::new(cfg, limits, src, arena)?;
        Ok(Pipeline { pfa, model })
    }

    /// Filters a new radar cube (`R x E x A` linear powers) taken at `pose`
    /// (world_from_radar) into the ring and runs CFAR on it. The cube is only
    /// borrowed; on error the ring is unchanged. Runs on the calling thread.
    pub fn push_frame(&mut self, cube: &[f32], pose: &Pose) -> Result<FrameStats> {
        self.pfa.push_frame(cube, pose)
    }

    /// [`Pipeline::push_frame`] with the top-q pass and the CFAR split into
    /// tasks of `exec` (the same results; no other thread is used).
    pub fn push_frame_on(&mut self, cube: &[f32], pose: &Pose, exec: &dyn Executor) -> Result<FrameStats> {
        self.pfa.push_frame_on(cube, pose, exec)
    }

    /// [`Pipeline::push_frame_on`] that reads `clock` around the filter and
    /// the CFAR ([`Pfa::push_frame_timed`]; same results).
    pub fn push_frame_timed(
        &mut self,
        cube: &[f32],
        pose: &Pose,
        exec: &dyn Executor,
        clock: fn() -> u64,
    ) -> Result<(FrameStats, PushTicks)> {
        self.pfa.push_frame_timed(cube, pose, exec, clock)
    }

    /// Forgets every frame (e.g. after a gap in the stream).
    pub fn reset(&mut self) {
        self.pfa.reset();
    }

    /// Frames in the ring (at most K).
    pub fn frames(&self) -> usize {
        self.pfa.frames()
    }

    /// Accumulates the ring and runs both stages; the result is
    /// [`Pipeline::points`]. Needs at least one pushed frame.
    pub fn infer(&mut self, opts: &InferOptions<'_>, exec: &dyn Executor) -> Result<PipelineStats> {
        self.infer_with_taps(opts, exec, &mut |_| {})
    }

    /// [`Pipeline::infer`] calling `tap` after every backbone stage of both
    /// networks ([`Model::infer_with_taps`]; e.g. to count the voxels per
    /// level for a FLOP count). The same results as `infer`.
    pub fn infer_with_taps(
        &mut self,
        opts: &InferOptions<'_>,
        exec: &dyn Executor,
        tap: &mut dyn FnMut(&ModelTap<'_>),
    ) -> Result<PipelineStats> {
        let tick = || opts.clock.map_or(0, |c| c());
        let t0 = tick();
        let input = self.pfa.accumulate_on(exec)?;
        let preprocess_ticks = tick().wrapping_sub(t0);
        let preprocess = input.stats.clone();
        let model = self.model.infer_with_taps(input.voxel_index, input.intensity, input.rpc, opts, exec, tap)?;
        Ok(PipelineStats { preprocess, preprocess_ticks, model })
    }

    /// The Stage I input of the ring as it stands (what [`Pipeline::infer`]
    /// runs on), e.g. to drive [`Model::infer`] directly.
    pub fn accumulate(&mut self) -> Result<StageInput<'_>> {
        self.pfa.accumulate()
    }

    /// The CFAR detections of the newest pushed frame, in its radar frame,
    /// metres: `[x, y, z]` slices of one length ([`Pfa::latest_detections`]).
    pub fn latest_detections(&self) -> [&[f32]; 3] {
        self.pfa.latest_detections()
    }

    /// The semantic points of the last inference (N, Stage II row order).
    pub fn points(&self) -> &[SemanticPoint] {
        self.model.points()
    }

    /// The stages (Stage I view, Stage II output, direct runs).
    pub fn model(&mut self) -> &mut Model<'a> {
        &mut self.model
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        self.model.config()
    }
}
