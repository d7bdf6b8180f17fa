//! The PTv3 backbone: exact arena plan, checkpoint loading, forward pass.
//!
//! Every buffer is listed once (`work::carve`: the weight regions and layer
//! table, then the working buffers): [`Backbone::new`] runs the list on the
//! caller's arena and [`Backbone::plan`] on a counting [`Carver`], so
//! `plan(cfg, limits).bytes()` equals the arena's high-water mark exactly; [`Backbone::forward`] never carves
//! and never allocates. Per level `s` the plan holds `caps[s]` points
//! ([`Limits::level_capacities`]).
//!
//! Forward (ptv3.md, "Network"): serialization of the input voxels ->
//! embedding (SubMConv k5 -> BN -> GELU) -> encoder stages (pooling, blocks)
//! -> decoder stages (unpooling, blocks) -> `N x out_channels` in input
//! order. A tap callback sees every stage's features and coordinates. The
//! steps, one function each in the order they run, are in `forward.rs`.
//!
//! [`Limits::precision`] selects the weight storage: f32 everywhere, or
//! [`Precision::Int8`] (packed int8 block layers with per-channel scales in
//! a second weight region, run on the int8 GEMM with per-worker i8 scratch;
//! see `layout::keeps_f32` for what stays f32). The plan counts both regions
//! and the i8 scratch exactly; f32 results do not depend on the int8 code.

use super::config::{HeadKind, Limits, Ptv3Config};
use super::forward::{self, Io, Network};
pub use super::forward::{Stage, Tap};
use super::layout::{self, Layout, ModelW};
use super::timing::{OpTimes, Timer};
use super::views::{conv_weights, linear};
use super::weights::{check_weights, LoadOptions, LoadSink, WeightSource};
use super::work::{self, sizes, union_sizes, WeightRegions, Work};
use crate::arena::{Arena, Carver, Part, Plan};
use crate::error::{check_finite, BadValue, Error, Result};
use crate::kernels::{Executor, PerWorker, RowsF32};
use crate::nn::linear::{gemm_any, GemmScratch};
use crate::sparse::subm_conv;

/// A voxel coordinate the backbone accepts (`[u32; 3]`, or `[i32; 3]` with
/// negative values rejected).
pub trait GridCoord: Copy + Sync {
    /// The coordinate, or the axis of a negative component.
    fn get(self) -> core::result::Result<[u32; 3], usize>;
}

impl GridCoord for [u32; 3] {
    #[inline]
    fn get(self) -> core::result::Result<[u32; 3], usize> {
        Ok(self)
    }
}

impl GridCoord for [i32; 3] {
    #[inline]
    fn get(self) -> core::result::Result<[u32; 3], usize> {
        match self.iter().position(|&v| v < 0) {
            Some(a) => Err(a),
            None => Ok([self[0] as u32, self[1] as u32, self[2] as u32]),
        }
    }
}

/// A forward's input: `grid_coord` (N distinct voxels), `feat` (N x
/// in_channels) and Stage II's `c_noise` (`Some` exactly with a sigma
/// embedding).
struct Input<'i, C> {
    grid_coord: &'i [C],
    feat: &'i [f32],
    c_noise: Option<f32>,
}

/// The error of a backbone whose working buffers are lent to its pair.
const LENT: Error =
    Error::BadConfig { field: "backbone", reason: "its working buffers are lent to the other backbone of its pair" };

/// An arena carver that handed out no layer table (it always places one;
/// only a planning carver returns none).
const UNPLACED: Error = Error::BadConfig { field: "ptv3.layers", reason: "the layer table was planned, not placed" };

/// How [`Backbone::new_pair_with_twin`] loads its networks' weights from
/// one source.
#[derive(Clone, Copy, Debug)]
pub struct PairLoad<'p> {
    /// The first network's (it holds the working buffers).
    pub first: LoadOptions<'p>,
    /// The second network's.
    pub second: LoadOptions<'p>,
    /// The twin's (a second set of weights for the second configuration);
    /// `None`: no twin.
    pub twin: Option<LoadOptions<'p>>,
}

/// The PTv3 backbone with its weights and buffers in a caller arena.
pub struct Backbone<'a> {
    cfg: Ptv3Config,
    limits: Limits,
    /// The layer table (spans, shapes), kept in the arena: it is tens of KB
    /// (`MAX_BLOCKS` blocks), too much to move through a small stack.
    model: &'a ModelW,
    weights: &'a [f32],
    weights_i8: &'a [i8],
    work: Work<'a>,
    /// Points of the last successful forward (0: none; heads need one).
    ready: usize,
}

/// Where one backbone's weights go while loading: its f32 region, its
/// byte region (int8 codes or f16 halves) and the staging area of raw
/// tensors (the working buffer `y`, sized for it).
struct LoadTarget<'t> {
    weights: &'t mut [f32],
    weights_i8: &'t mut [i8],
    staging: &'t mut [f32],
}

/// Checks nothing (the caller ran `check_weights`); packs every tensor of
/// `cfg` from `src` into `to`; writes the layer table into `out`.
fn load(
    cfg: &Ptv3Config,
    limits: &Limits,
    src: &dyn WeightSource,
    opts: LoadOptions<'_>,
    to: LoadTarget<'_>,
    out: &mut ModelW,
) -> Result<()> {
    let LoadTarget { weights, weights_i8, staging } = to;
    let mut sink = LoadSink { src, opts, weights, weights_i8, staging, layout: Layout::new(limits.precision) };
    layout::walk_into(cfg, &mut sink, Some(out))
}

impl core::fmt::Debug for Backbone<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "Backbone({} stages, {} weight floats, {} int8 / f16 weight bytes)",
            self.cfg.stages(),
            self.weights.len(),
            self.weights_i8.len()
        )
    }
}

/// Arena bytes by purpose (the parts add up to [`Backbone::plan`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct PlanBreakdown {
    /// Packed weights (f32 region, plus the byte region of int8 or f16
    /// matrices in [`Precision::Int8`] / [`Precision::F16`]) and the layer
    /// table (`size_of::<ModelW>()`, kept in the arena).
    pub weights: usize,
    /// Level structure: coordinates, orders, kernel maps, clusters, codes, table.
    pub structure: usize,
    /// Feature buffers (the feature slab, sigma embedding, int8 conv input).
    pub features: usize,
    /// Per-worker scratch.
    pub scratch: usize,
}

impl PlanBreakdown {
    /// The bytes a planning carver counted, by part.
    fn of(c: &Carver<'_, '_>) -> Self {
        PlanBreakdown {
            weights: c.bytes(Part::Weights),
            structure: c.bytes(Part::Structure),
            features: c.bytes(Part::Features),
            scratch: c.bytes(Part::Scratch),
        }
    }

    /// Sum of the parts.
    pub fn total(&self) -> usize {
        self.weights + self.structure + self.features + self.scratch
    }
}

impl<'a> Backbone<'a> {
    /// Arena bytes of a backbone for `cfg` and `limits`, by purpose.
    pub fn plan_breakdown(cfg: &Ptv3Config, limits: &Limits) -> Result<PlanBreakdown> {
        let z = sizes(cfg, limits)?;
        let mut c = Carver::plan();
        work::carve(cfg, &z, &mut c)?;
        Ok(PlanBreakdown::of(&c))
    }

    /// [`Backbone::new_pair`]'s arena bytes: the first backbone's weights
    /// and the shared working buffers, then the second's weights (its other
    /// parts are 0).
    pub fn plan_pair(a: &Ptv3Config, b: &Ptv3Config, limits: &Limits) -> Result<[PlanBreakdown; 2]> {
        let [first, second, _] = Self::plan_pair_with_twin(a, b, limits, false)?;
        Ok([first, second])
    }

    /// [`Backbone::new_pair_with_twin`]'s arena bytes: [`Backbone::plan_pair`]
    /// and, with `twin`, a second copy of `b`'s weights (no working
    /// buffers: the twin borrows the pair's); all zero without.
    pub fn plan_pair_with_twin(
        a: &Ptv3Config,
        b: &Ptv3Config,
        limits: &Limits,
        twin: bool,
    ) -> Result<[PlanBreakdown; 3]> {
        let (za, zb) = (sizes(a, limits)?, sizes(b, limits)?);
        let u = union_sizes(za, &zb, a, b)?;
        let (mut first, mut second, mut third) = (Carver::plan(), Carver::plan(), Carver::plan());
        work::carve(a, &u, &mut first)?;
        WeightRegions::carve(&zb, &mut second)?;
        if twin {
            WeightRegions::carve(&zb, &mut third)?;
        }
        Ok([PlanBreakdown::of(&first), PlanBreakdown::of(&second), PlanBreakdown::of(&third)])
    }

    /// The exact arena plan (from a 64-byte aligned start).
    pub fn plan(cfg: &Ptv3Config, limits: &Limits) -> Result<Plan> {
        let b = Self::plan_breakdown(cfg, limits)?;
        let mut p = Plan::new();
        // Each part is a sum of 64-byte rounded carves, so the sum is exact.
        p.add::<u8>(b.total());
        Ok(p)
    }

    /// `plan(cfg, limits).bytes()`.
    pub fn arena_bytes(cfg: &Ptv3Config, limits: &Limits) -> Result<usize> {
        Ok(Self::plan(cfg, limits)?.bytes())
    }

    /// Checks `src` against `cfg` (every problem counted; see
    /// [`super::weights::WeightReport`] for the names), then carves all
    /// buffers and loads the packed weights.
    pub fn new(
        cfg: &Ptv3Config,
        limits: &Limits,
        src: &dyn WeightSource,
        opts: LoadOptions<'_>,
        arena: &mut Arena<'a>,
    ) -> Result<Self> {
        let z = sizes(cfg, limits)?;
        let counts = check_weights(cfg, src, opts, None, &mut |_| {})?;
        if !counts.is_clean() {
            return Err(counts.error());
        }
        let (WeightRegions { weights, weights_i8, model }, work) = work::carve(cfg, &z, &mut Carver::arena(arena))?;
        let model = model.ok_or(UNPLACED)?;
        // The feature slab doubles as the staging area of raw tensors.
        let to = LoadTarget { weights: &mut *weights, weights_i8: &mut *weights_i8, staging: &mut *work.bufs.feat };
        load(cfg, limits, src, opts, to, model)?;
        let model: &'a ModelW = model;
        let weights: &'a [f32] = weights;
        let weights_i8: &'a [i8] = weights_i8;
        Ok(Backbone { cfg: cfg.clone(), limits: *limits, model, weights, weights_i8, work, ready: 0 })
    }

    /// Two backbones with one set of working buffers (sized for both): the
    /// first holds it, the second has none until [`Backbone::swap_work`]
    /// hands it over (Stage I and Stage II run one after the other). Arena
    /// bytes: [`Backbone::plan_pair`]. Loads `a` from `src` under `opts_a`,
    /// `b` under `opts_b`.
    pub fn new_pair(
        a: &Ptv3Config,
        b: &Ptv3Config,
        limits: &Limits,
        src: &dyn WeightSource,
        opts_a: LoadOptions<'_>,
        opts_b: LoadOptions<'_>,
        arena: &mut Arena<'a>,
    ) -> Result<(Self, Self)> {
        let opts = PairLoad { first: opts_a, second: opts_b, twin: None };
        let (first, second, _) = Self::new_pair_with_twin(a, b, limits, src, opts, arena)?;
        Ok((first, second))
    }

    /// [`Backbone::new_pair`] plus, with `opts.twin`, a *twin* of `b`: a
    /// second set of weights for `b`'s configuration, loaded under
    /// `opts.twin` (Sem-RaDiff's EDM teacher beside the Stage II student).
    /// The twin has no working buffers either ([`Backbone::swap_work`]
    /// lends it the pair's). Arena bytes: [`Backbone::plan_pair_with_twin`].
    pub fn new_pair_with_twin(
        a: &Ptv3Config,
        b: &Ptv3Config,
        limits: &Limits,
        src: &dyn WeightSource,
        opts: PairLoad<'_>,
        arena: &mut Arena<'a>,
    ) -> Result<(Self, Self, Option<Self>)> {
        let PairLoad { first: opts_a, second: opts_b, twin: opts_twin } = opts;
        let (za, zb) = (sizes(a, limits)?, sizes(b, limits)?);
        for (cfg, opts) in [(a, Some(opts_a)), (b, Some(opts_b)), (b, opts_twin)] {
            let Some(opts) = opts else { continue };
            let counts = check_weights(cfg, src, opts, None, &mut |_| {})?;
            if !counts.is_clean() {
                return Err(counts.error());
            }
        }
        let u = union_sizes(za, &zb, a, b)?;
        let mut c = Carver::arena(arena);
        let (WeightRegions { weights: wa, weights_i8: wa_i8, model: model_a }, work) = work::carve(a, &u, &mut c)?;
        let WeightRegions { weights: wb, weights_i8: wb_i8, model: model_b } = WeightRegions::carve(&zb, &mut c)?;
        let (model_a, model_b) = (model_a.ok_or(UNPLACED)?, model_b.ok_or(UNPLACED)?);
        // Every load stages raw tensors in the shared `y` (sized for both configurations).
        let to = LoadTarget { weights: &mut *wa, weights_i8: &mut *wa_i8, staging: &mut *work.bufs.feat };
        load(a, limits, src, opts_a, to, model_a)?;
        let to = LoadTarget { weights: &mut *wb, weights_i8: &mut *wb_i8, staging: &mut *work.bufs.feat };
        load(b, limits, src, opts_b, to, model_b)?;
        let twin = match opts_twin {
            None => None,
            Some(opts) => {
                let WeightRegions { weights, weights_i8, model } = WeightRegions::carve(&zb, &mut c)?;
                let model = model.ok_or(UNPLACED)?;
                let to =
                    LoadTarget { weights: &mut *weights, weights_i8: &mut *weights_i8, staging: &mut *work.bufs.feat };
                load(b, limits, src, opts, to, model)?;
                let model: &'a ModelW = model;
                let (weights, weights_i8): (&'a [f32], &'a [i8]) = (weights, weights_i8);
                Some(Backbone {
                    cfg: b.clone(),
                    limits: *limits,
                    model,
                    weights,
                    weights_i8,
                    work: Work::default(),
                    ready: 0,
                })
            }
        };
        let (model_a, model_b): (&'a ModelW, &'a ModelW) = (model_a, model_b);
        let first = Backbone {
            cfg: a.clone(),
            limits: *limits,
            model: model_a,
            weights: wa,
            weights_i8: wa_i8,
            work,
            ready: 0,
        };
        let second = Backbone {
            cfg: b.clone(),
            limits: *limits,
            model: model_b,
            weights: wb,
            weights_i8: wb_i8,
            work: Work::default(),
            ready: 0,
        };
        Ok((first, second, twin))
    }

    /// Exchanges the working buffers of two backbones (of one
    /// [`Backbone::new_pair`]); neither keeps the results of its last
    /// forward, so heads need a new forward.
    pub fn swap_work(&mut self, other: &mut Backbone<'a>) {
        core::mem::swap(&mut self.work, &mut other.work);
        self.ready = 0;
        other.ready = 0;
    }

    /// The configuration.
    pub fn config(&self) -> &Ptv3Config {
        &self.cfg
    }

    /// The limits the arena was planned for.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Runs the backbone: `grid_coord` (`N` distinct voxels), `feat`
    /// (`N x in_channels`) -> `out` (`N x out_channels`, input order).
    pub fn forward<C: GridCoord>(
        &mut self,
        grid_coord: &[C],
        feat: &[f32],
        out: &mut [f32],
        exec: &dyn Executor,
    ) -> Result<()> {
        self.forward_with_taps(grid_coord, feat, out, exec, &mut |_| {})
    }

    /// [`Backbone::forward`], calling `tap` after the embedding and after
    /// every encoder and decoder stage.
    pub fn forward_with_taps<C: GridCoord>(
        &mut self,
        grid_coord: &[C],
        feat: &[f32],
        out: &mut [f32],
        exec: &dyn Executor,
        tap: &mut dyn FnMut(&Tap<'_>),
    ) -> Result<()> {
        self.forward_full(Input { grid_coord, feat, c_noise: None }, out, exec, tap, None).map(|_| ())
    }

    /// [`Backbone::forward`] of a Stage II module: every block adds the
    /// embedding of `c_noise = ln(sigma) / 4` (docs/model-format.md).
    /// `c_noise` must be `Some` exactly when the configuration has a sigma
    /// embedding.
    pub fn forward_noise<C: GridCoord>(
        &mut self,
        grid_coord: &[C],
        feat: &[f32],
        c_noise: Option<f32>,
        out: &mut [f32],
        exec: &dyn Executor,
    ) -> Result<()> {
        self.forward_full(Input { grid_coord, feat, c_noise }, out, exec, &mut |_| {}, None).map(|_| ())
    }

    /// [`Backbone::forward_noise`] calling `tap` after every stage.
    pub fn forward_noise_with_taps<C: GridCoord>(
        &mut self,
        grid_coord: &[C],
        feat: &[f32],
        c_noise: Option<f32>,
        out: &mut [f32],
        exec: &dyn Executor,
        tap: &mut dyn FnMut(&Tap<'_>),
    ) -> Result<()> {
        self.forward_full(Input { grid_coord, feat, c_noise }, out, exec, tap, None).map(|_| ())
    }

    /// Applies head `kind` (a SubMConv3d k3 on the voxels of the last
    /// forward) to `feat` (`n x out_channels`, that forward's output, input
    /// order) -> `out` (`n x channels`).
    pub fn head(&mut self, kind: HeadKind, feat: &[f32], out: &mut [f32], exec: &dyn Executor) -> Result<()> {
        let (i, cout) =
            self.cfg.head(kind).ok_or(Error::BadConfig { field: "heads", reason: "the model has no such head" })?;
        let n = self.ready;
        if n == 0 {
            return Err(Error::BadConfig { field: "heads", reason: "run forward before a head" });
        }
        let c0 = self.cfg.out_channels();
        if feat.len() != n * c0 {
            return Err(Error::ShapeMismatch { what: "head input", expected: n * c0, got: feat.len() });
        }
        if out.len() != n * cout {
            return Err(Error::ShapeMismatch { what: "head output", expected: n * cout, got: out.len() });
        }
        if exec.workers() > self.limits.threads {
            return Err(Error::BadConfig {
                field: "threads",
                reason: "the executor has more workers than Limits::threads",
            });
        }
        let conv = conv_weights(self.weights, self.weights_i8, &self.model.heads[i]);
        let wk = &mut self.work;
        let fs = PerWorker::new(&mut wk.fscratch[..], self.limits.threads);
        let is = PerWorker::new(&mut wk.iscratch[..], self.limits.threads);
        let us = PerWorker::new(&mut wk.uscratch[..], self.limits.threads);
        // A backbone whose working buffers are lent out has no levels.
        wk.bufs.levels.first().ok_or(LENT)?;
        let scratch = subm_conv::Scratch { f32s: &fs, i8s: &is, u32s: &us };
        subm_conv::subm_conv(feat, &wk.bufs.kmap, &conv, out, exec, scratch)
    }

    /// [`Backbone::forward`] with per-operation timing read from `clock`
    /// (any monotonic tick counter); returns the ticks per [`Op`].
    pub fn forward_timed<C: GridCoord>(
        &mut self,
        grid_coord: &[C],
        feat: &[f32],
        out: &mut [f32],
        exec: &dyn Executor,
        clock: fn() -> u64,
    ) -> Result<OpTimes> {
        self.forward_full(Input { grid_coord, feat, c_noise: None }, out, exec, &mut |_| {}, Some(clock))
    }

    /// Every public forward: checks `input`, stores the level-0
    /// coordinates, computes the sigma embedding and runs the network.
    fn forward_full<C: GridCoord>(
        &mut self,
        input: Input<'_, C>,
        out: &mut [f32],
        exec: &dyn Executor,
        tap: &mut dyn FnMut(&Tap<'_>),
        clock: Option<fn() -> u64>,
    ) -> Result<OpTimes> {
        let Input { grid_coord, feat, c_noise } = input;
        let n = grid_coord.len();
        let cfg = &self.cfg;
        let (cin, cout) = (cfg.in_channels, cfg.out_channels());
        if n == 0 {
            return Err(Error::EmptyInput { what: "grid_coord" });
        }
        if n > self.limits.max_points {
            return Err(Error::CapacityExceeded { what: "grid_coord", capacity: self.limits.max_points });
        }
        if feat.len() != n * cin {
            return Err(Error::ShapeMismatch { what: "feat", expected: n * cin, got: feat.len() });
        }
        if out.len() != n * cout {
            return Err(Error::ShapeMismatch { what: "out", expected: n * cout, got: out.len() });
        }
        if exec.workers() > self.limits.threads {
            return Err(Error::BadConfig {
                field: "threads",
                reason: "the executor has more workers than Limits::threads",
            });
        }
        check_finite("feat", feat)?;
        match (cfg.emb_channels > 0, c_noise) {
            (true, None) => {
                return Err(Error::BadConfig { field: "c_noise", reason: "this stage needs a noise level" })
            }
            (false, Some(_)) => {
                return Err(Error::BadConfig { field: "c_noise", reason: "this stage has no sigma embedding" })
            }
            (_, Some(c)) => check_finite("c_noise", &[c])?,
            _ => {}
        }
        self.ready = 0;
        let l0 = self.work.bufs.levels.first_mut().ok_or(LENT)?;
        for (i, (dst, c)) in l0.coords.iter_mut().zip(grid_coord).enumerate() {
            *dst = c.get().map_err(|a| Error::BadValue {
                what: "grid_coord",
                index: 3 * i + a,
                kind: BadValue::Negative,
            })?;
            if let Some(g) = self.limits.grid {
                for a in 0..3 {
                    if dst[a] >= g[a] {
                        return Err(Error::OutOfRange {
                            what: "grid_coord",
                            index: 3 * i + a,
                            value: dst[a] as usize,
                            limit: g[a] as usize,
                        });
                    }
                }
            }
        }
        l0.n = n;
        let mut timer = Timer::new(clock);
        if let Some(c) = c_noise {
            sigma_embedding(self, c)?;
        }
        let Backbone { cfg, limits, model, weights, weights_i8, work, .. } = self;
        let net = Network { cfg, limits, model, w: weights, wi: weights_i8 };
        forward::run(&net, work, Io { feat, out, exec, tap, timer: &mut timer })?;
        self.ready = n;
        Ok(timer.times)
    }
}

/// Fills `bb.emb[E + 2T .. E + 3T]` with `SiLU(mlp.2(SiLU(mlp.0(sinusoid(c_noise)))))`.
fn sigma_embedding(bb: &mut Backbone<'_>, c_noise: f32) -> Result<()> {
    let (e, t) = (bb.cfg.sigma_embed_dim, bb.cfg.emb_channels);
    let (l0, l2) = bb.model.sigma_mlp.ok_or(Error::BadConfig { field: "sigma_embed", reason: "missing" })?;
    let (w, wi): (&[f32], &[i8]) = (bb.weights, bb.weights_i8);
    let mut scratch = GemmScratch { f32s: &mut bb.work.fscratch[..], i8s: &mut bb.work.iscratch[..] };
    let (sin, rest) = bb.work.bufs.emb.split_at_mut(e);
    let (hidden, rest) = rest.split_at_mut(t);
    let (emb, rest) = rest.split_at_mut(t);
    super::sigma_embed::sinusoidal(c_noise, sin)?;
    let m0 = linear(w, wi, &l0);
    gemm_any(RowsF32 { m: 1, a: sin, lda: e }, &m0, hidden, t, false, &mut scratch)?;
    crate::nn::activation::silu_inplace(hidden);
    let m2 = linear(w, wi, &l2);
    gemm_any(RowsF32 { m: 1, a: hidden, lda: t }, &m2, emb, t, false, &mut scratch)?;
    let silu = &mut rest[..t];
    silu.copy_from_slice(emb);
    crate::nn::activation::silu_inplace(silu);
    Ok(())
}
