//! `semradiff dataset build SEQDIR --out DIR`: training samples for the
//! PyTorch trainer (`tools/reference/train.py`), one safetensors file per
//! frame (docs/dataset.md, "Training samples").
//!
//! Every frame of the sequence is pushed through the runtime's
//! pre-processing ([`Pfa`], with the sequence's configuration) exactly as
//! `semradiff run` does it: every frame pushed, the Stage I input
//! accumulated after each push (the first K - 1 frames hold fewer frames).
//! The spec's training targets ("Training targets") are then read at the M
//! Stage I voxels:
//!
//! * the LiDAR points of the frame (radar frame = the grid's frame) are
//!   voxelised into the same grid; a voxel's *fine label* is the largest
//!   class of the points inside it (0 = free when none);
//! * structural target: a Gaussian blur (kernel `k x k x k`, standard
//!   deviation `sigma` voxels) of the binary occupancy volume whose centre
//!   weight is 1 (an isolated occupied voxel gives 1.0), clipped to [0, 1];
//! * semantic target: the grey-scale dilation (max filter) of the fine label
//!   volume with the same kernel, so thin classes (pole 3, wire 4) win over
//!   ground (1) and tree (2).
//!
//! The volumes are never materialised: the occupied voxels of one frame
//! (a few thousand) are a hash map, and each of the M voxels looks up its
//! `k^3` neighbours in a fixed order, so the output is deterministic.

use crate::dataset::Sequence;
use crate::io::out_dir::{OutDir, Staging};
use crate::io::sensor_json::PreprocessConfigJson;
use anyhow::{bail, ensure, Context, Result};
use safetensors::tensor::{Dtype, TensorView};
use semradiff_runtime::kernels::ThreadPool;
use semradiff_runtime::radar::pfa::Pfa;
use semradiff_runtime::radar::sensor::CartesianGrid;
use semradiff_runtime::radar::PreprocessConfig;
use semradiff_runtime::{math, Arena};
use serde::Serialize;
use std::collections::HashMap;
use std::path::Path;

/// `format` value of `build.json` and of each sample's metadata.
pub const FORMAT: &str = "semradiff-training-samples";
/// Current format version.
pub const VERSION: u32 = 1;
/// Number of classes (0 free, 1 ground, 2 tree, 3 pole, 4 wire).
pub const CLASSES: usize = 5;

/// Target parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct TargetParams {
    /// Kernel edge `k` (odd, 1..=7) of both the blur and the dilation.
    pub kernel: usize,
    /// Gaussian standard deviation, voxels.
    pub sigma: f32,
}

impl Default for TargetParams {
    fn default() -> Self {
        TargetParams { kernel: 3, sigma: 1.0 }
    }
}

impl TargetParams {
    /// Checks the kernel (odd, 1..=7) and sigma (finite, > 0).
    pub fn validate(&self) -> Result<()> {
        ensure!(self.kernel % 2 == 1 && (1..=7).contains(&self.kernel), "kernel must be odd and in 1..=7");
        ensure!(self.sigma.is_finite() && self.sigma > 0.0, "sigma must be finite and positive");
        Ok(())
    }

    /// Blur weights `exp(-(dx^2 + dy^2 + dz^2) / (2 sigma^2))` over the
    /// kernel offsets in row-major order (dx slowest), centre weight 1.
    /// `runtime::math::exp`, so the same bits on every target.
    pub fn weights(&self) -> Vec<f32> {
        let c = (self.kernel / 2) as i32;
        let mut w = Vec::with_capacity(self.kernel.pow(3));
        for dx in -c..=c {
            for dy in -c..=c {
                for dz in -c..=c {
                    let d2 = (dx * dx + dy * dy + dz * dz) as f32;
                    w.push(math::exp(-d2 / (2.0 * self.sigma * self.sigma)));
                }
            }
        }
        w
    }
}

/// The fine label volume of one frame: flat voxel key -> largest label of
/// the points inside. Points outside the grid (or labelled 0) are ignored.
/// Returns the map and the number of points that fell inside the grid.
pub fn label_volume(grid: &CartesianGrid, xyz: &[[f32; 3]], label: &[u8]) -> (HashMap<u32, u8>, usize) {
    let mut vol = HashMap::with_capacity(xyz.len());
    let mut inside = 0;
    for (p, &l) in xyz.iter().zip(label) {
        let key = grid.key_or(*p, u32::MAX);
        if key == u32::MAX || l == 0 {
            continue;
        }
        inside += 1;
        let e = vol.entry(key).or_insert(0u8);
        *e = (*e).max(l);
    }
    (vol, inside)
}

/// Targets at a set of voxels.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Targets {
    /// Structural target in [0, 1].
    pub structural: Vec<f32>,
    /// Semantic target (dilated label), 0..=4.
    pub semantic: Vec<u8>,
    /// Fine label (0 = no LiDAR point in the voxel).
    pub fine: Vec<u8>,
}

/// Reads the targets of `vol` (see [`label_volume`]) at `voxels`. The blur
/// sum runs over the kernel offsets in row-major order, in f32.
pub fn targets(grid: &CartesianGrid, voxels: &[[u32; 3]], vol: &HashMap<u32, u8>, params: &TargetParams) -> Targets {
    let w = params.weights();
    let c = (params.kernel / 2) as i64;
    let dims = grid.dims.map(|d| d as i64);
    let mut t = Targets {
        structural: Vec::with_capacity(voxels.len()),
        semantic: Vec::with_capacity(voxels.len()),
        fine: Vec::with_capacity(voxels.len()),
    };
    for v in voxels {
        let (mut blur, mut dil) = (0.0f32, 0u8);
        let mut o = 0;
        for dx in -c..=c {
            for dy in -c..=c {
                for dz in -c..=c {
                    let q = [v[0] as i64 + dx, v[1] as i64 + dy, v[2] as i64 + dz];
                    let inside = (0..3).all(|i| q[i] >= 0 && q[i] < dims[i]);
                    if inside {
                        let key = grid.flat([q[0] as u32, q[1] as u32, q[2] as u32]);
                        if let Some(&l) = vol.get(&key) {
                            blur += w[o];
                            dil = dil.max(l);
                        }
                    }
                    o += 1;
                }
            }
        }
        t.structural.push(blur.clamp(0.0, 1.0));
        t.semantic.push(dil);
        t.fine.push(vol.get(&grid.flat(*v)).copied().unwrap_or(0));
    }
    t
}

/// One sample (frame) as written.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Sample {
    /// `[M, 3]` grid coordinates of the Stage I voxels (runtime order).
    pub voxel_index: Vec<[u32; 3]>,
    /// `[M, 2]`: `[I_c, I_p]`.
    pub features: Vec<[f32; 2]>,
    /// The targets at the M voxels.
    pub targets: Targets,
    /// LiDAR points (radar frame, metres) and labels, when kept.
    pub lidar_xyz: Vec<[f32; 3]>,
    /// Labels of `lidar_xyz`.
    pub lidar_label: Vec<u8>,
}

/// Per-frame record of `build.json`.
#[derive(Clone, Debug, Serialize)]
pub struct FrameRecord {
    /// Frame index.
    pub frame: usize,
    /// Frames accumulated.
    pub frames_in_ring: usize,
    /// M.
    pub m: usize,
    /// LiDAR points of the frame / inside the grid.
    pub lidar_points: usize,
    /// LiDAR points inside the grid.
    pub lidar_in_grid: usize,
    /// Occupied voxels of the LiDAR volume.
    pub lidar_voxels: usize,
    /// Of the M voxels: how many hold a LiDAR point (fine label != 0).
    pub m_occupied: usize,
    /// Of the M voxels: semantic target per class 0..=4.
    pub semantic_per_class: [usize; CLASSES],
    /// Of the M voxels: fine label per class 0..=4.
    pub fine_per_class: [usize; CLASSES],
    /// Mean structural target over the M voxels.
    pub structural_mean: f64,
}

/// `build.json`.
#[derive(Debug, Serialize)]
pub struct Summary {
    /// [`FORMAT`].
    pub format: &'static str,
    /// [`VERSION`].
    pub version: u32,
    /// Tool and version.
    pub generator: String,
    /// The source sequence directory as given on the command line.
    pub sequence: String,
    /// The source sequence's preset and seed.
    pub preset: String,
    /// Scene seed of the source sequence.
    pub seed: u64,
    /// The pre-processing configuration used (the sequence's).
    pub config: PreprocessConfigJson,
    /// Target parameters.
    pub targets: TargetParams,
    /// Fine label rule.
    pub fine_label: &'static str,
    /// LiDAR points stored in the samples.
    pub lidar: bool,
    /// Sample files in frame order.
    pub files: Vec<String>,
    /// Per frame.
    pub frames: Vec<FrameRecord>,
    /// Sums over the frames of `semantic_per_class`.
    pub semantic_per_class: [usize; CLASSES],
    /// Sums over the frames of `fine_per_class`.
    pub fine_per_class: [usize; CLASSES],
}

/// Sample file name of frame `i`.
pub fn sample_file(i: usize) -> String {
    format!("{i:06}.safetensors")
}

/// Encodes a sample as safetensors bytes (sorted tensor names, one metadata key).
pub fn encode_sample(s: &Sample, meta: &serde_json::Value) -> Result<Vec<u8>> {
    let m = s.voxel_index.len();
    ensure!(s.features.len() == m, "features: {} rows, voxel_index {m}", s.features.len());
    let t = &s.targets;
    ensure!(t.structural.len() == m && t.semantic.len() == m && t.fine.len() == m, "targets: wrong length");
    ensure!(s.lidar_xyz.len() == s.lidar_label.len(), "lidar_xyz and lidar_label lengths differ");
    let idx: Vec<u8> = s.voxel_index.iter().flatten().flat_map(|&v| (v as i32).to_le_bytes()).collect();
    let feat: Vec<u8> = s.features.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    let st: Vec<u8> = t.structural.iter().flat_map(|v| v.to_le_bytes()).collect();
    let xyz: Vec<u8> = s.lidar_xyz.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    let n = s.lidar_label.len();
    fn view(dt: Dtype, shape: Vec<usize>, bytes: &[u8]) -> Result<TensorView<'_>> {
        TensorView::new(dt, shape, bytes).map_err(anyhow::Error::from)
    }
    let tensors = vec![
        ("features", view(Dtype::F32, vec![m, 2], &feat)?),
        ("fine_label", view(Dtype::U8, vec![m], &t.fine)?),
        ("lidar_label", view(Dtype::U8, vec![n], &s.lidar_label)?),
        ("lidar_xyz", view(Dtype::F32, vec![n, 3], &xyz)?),
        ("sem_target", view(Dtype::U8, vec![m], &t.semantic)?),
        ("struct_target", view(Dtype::F32, vec![m], &st)?),
        ("voxel_index", view(Dtype::I32, vec![m, 3], &idx)?),
    ];
    let info = std::collections::HashMap::from([("semradiff".to_string(), meta.to_string())]);
    Ok(safetensors::serialize(tensors, Some(info))?)
}

/// How [`build_into`] and [`build`] build the samples.
#[derive(Clone, Copy)]
pub struct BuildOptions<'a> {
    /// Replaces the sequence's pre-processing configuration (as a model's
    /// `preprocess` section does in `semradiff run`); its sensor and grid
    /// must be the sequence's.
    pub config: Option<&'a PreprocessConfig>,
    /// The training targets' parameters.
    pub params: &'a TargetParams,
    /// Keep each frame's LiDAR points (`lidar_xyz`, `lidar_label`) in its sample.
    pub lidar: bool,
    /// Worker threads (only changes the speed).
    pub threads: usize,
    /// Print one line per frame.
    pub verbose: bool,
}

/// Builds the samples of `seq` into `dir` (which must exist) as `opts`
/// says, returning the summary (not written).
pub fn build_into(seq: &Sequence, source: &str, dir: &Path, opts: &BuildOptions<'_>) -> Result<Summary> {
    let BuildOptions { config, params, lidar, threads, verbose } = *opts;
    params.validate()?;
    let seq_cfg = seq.meta.preprocess();
    let cfg = match config {
        Some(c) => {
            ensure!(
                c.sensor == seq_cfg.sensor && c.grid == seq_cfg.grid,
                "the configuration's sensor or grid differs from the sequence's ({source})"
            );
            *c
        }
        None => seq_cfg,
    };
    let grid = cfg.grid;
    let plan = Pfa::plan(&cfg).context("planning the pre-processing memory")?;
    let mut buffer = crate::io::arena_buffer(plan.bytes_unaligned())?;
    let mut arena = Arena::new(&mut buffer);
    let mut pfa = Pfa::new(&cfg, &mut arena).context("setting up the pre-processing")?;
    let pool = ThreadPool::new(threads.max(1)).context("starting the worker threads")?;
    let mut summary = Summary {
        format: FORMAT,
        version: VERSION,
        generator: format!("semradiff dataset build {}", env!("CARGO_PKG_VERSION")),
        sequence: source.to_string(),
        preset: seq.meta.preset.clone(),
        seed: seq.meta.seed,
        config: PreprocessConfigJson::from(&cfg),
        targets: *params,
        fine_label: "largest class of the LiDAR points in the voxel (0 = no point)",
        lidar,
        files: Vec::new(),
        frames: Vec::new(),
        semantic_per_class: [0; CLASSES],
        fine_per_class: [0; CLASSES],
    };
    for i in 0..seq.len() {
        let frame = seq.frame_checked(i, true)?;
        let pose = seq.pose(i).with_context(|| format!("frame {i}: no pose"))?;
        pfa.push_frame_on(&frame.cube, pose, &pool).with_context(|| format!("frame {i}"))?;
        let input = pfa.accumulate_on(&pool).with_context(|| format!("frame {i}"))?;
        let (vol, in_grid) = label_volume(&grid, &frame.lidar_xyz, &frame.lidar_label);
        let t = targets(&grid, input.voxel_index, &vol, params);
        let sample = Sample {
            voxel_index: input.voxel_index.to_vec(),
            features: input.intensity.iter().zip(input.rpc).map(|(&a, &b)| [a, b]).collect(),
            targets: t,
            lidar_xyz: if lidar { frame.lidar_xyz.clone() } else { Vec::new() },
            lidar_label: if lidar { frame.lidar_label.clone() } else { Vec::new() },
        };
        let mut rec = FrameRecord {
            frame: i,
            frames_in_ring: input.stats.frames,
            m: sample.voxel_index.len(),
            lidar_points: frame.lidar_xyz.len(),
            lidar_in_grid: in_grid,
            lidar_voxels: vol.len(),
            m_occupied: 0,
            semantic_per_class: [0; CLASSES],
            fine_per_class: [0; CLASSES],
            structural_mean: 0.0,
        };
        for (&s, &f) in sample.targets.semantic.iter().zip(&sample.targets.fine) {
            rec.semantic_per_class[(s as usize).min(CLASSES - 1)] += 1;
            rec.fine_per_class[(f as usize).min(CLASSES - 1)] += 1;
        }
        rec.m_occupied = rec.m - rec.fine_per_class[0];
        rec.structural_mean = sample.targets.structural.iter().map(|&v| v as f64).sum::<f64>() / rec.m.max(1) as f64;
        for c in 0..CLASSES {
            summary.semantic_per_class[c] += rec.semantic_per_class[c];
            summary.fine_per_class[c] += rec.fine_per_class[c];
        }
        let meta = serde_json::json!({
            "format": FORMAT,
            "version": VERSION,
            "frame": i,
            "timestamp": frame.timestamp,
            "frames_in_ring": rec.frames_in_ring,
            "seed": seq.meta.seed,
            "kernel": params.kernel,
            "sigma": params.sigma,
        });
        let bytes = encode_sample(&sample, &meta)?;
        let name = sample_file(i);
        std::fs::write(dir.join(&name), bytes).with_context(|| format!("writing {name}"))?;
        if verbose {
            println!(
                "frame {i}: M {} ({} with LiDAR), LiDAR {} points / {} voxels, semantic [{}], structural mean {:.3}",
                rec.m,
                rec.m_occupied,
                rec.lidar_in_grid,
                rec.lidar_voxels,
                rec.semantic_per_class.iter().map(|c| c.to_string()).collect::<Vec<_>>().join(" "),
                rec.structural_mean
            );
        }
        summary.files.push(name);
        summary.frames.push(rec);
    }
    Ok(summary)
}

/// `semradiff dataset build`: opens `seq_dir`, writes the samples (as
/// `opts` says) and `build.json` to `out` (staged; replaced only with
/// `force`).
pub fn build(seq_dir: &Path, out: &Path, force: bool, opts: &BuildOptions<'_>) -> Result<Summary> {
    opts.params.validate()?;
    let seq = Sequence::open_checked(seq_dir)?;
    if seq.is_empty() {
        bail!("{}: no frames", seq_dir.display());
    }
    let out_dir = OutDir::check(out, force, &[seq_dir])?;
    let staging = Staging::create(&out_dir)?;
    let source = seq_dir.display().to_string();
    let summary = build_into(&seq, &source, &staging.path, opts)?;
    let text = serde_json::to_string_pretty(&summary)?;
    std::fs::write(staging.path.join("build.json"), text + "\n").context("writing build.json")?;
    staging.commit(&out_dir)?;
    Ok(summary)
}
