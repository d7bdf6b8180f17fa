//! `semradiff run`: a model on a simulated (or recorded) sequence directory
//! -> per-frame semantic point clouds (PLY with class colours, PCD), a line
//! per frame and a summary (frames/s, per-stage ms, M / L / N).
//!
//! Every frame is pushed into the pre-processing ring and inferred (the
//! first K - 1 frames accumulate fewer than K frames, as on a drone that
//! just took off). Outputs go to a staging directory renamed to `--out` on
//! success only.
//!
//! `--data` is a sequence directory or a ROS 2 bag (MCAP, `io::bag`); with
//! `--mcap` the run also writes a bag of its inputs and outputs.

use crate::dataset::{FrameData, Sequence};
use crate::infer::{FrameRecord, InferSettings, LoadedModel, Session};
use crate::io::bag::{self, BagFrame, BagInput, BagTopics, BagWriter, PoseSource};
use crate::io::out_dir::{OutDir, Staging};
use crate::io::ply::{Column, PlyFormat, PlyWriter};
use crate::io::ros::convert::{class_colour, cloud, cube_problem, semantic_cloud, transform_of_row};
use crate::io::ros::msg::{Header, RadarCube, TfMessage, Time, Transform, TransformStamped};
use crate::io::{sensor_json, tum};
use anyhow::{bail, Context, Result};
use clap::Args;
use semradiff_runtime::radar::Pose;
use semradiff_runtime::semradiff::model::{ModelConfig, SemanticPoint};
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `semradiff run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// Model: f32 safetensors (init-model, trainer) or blob (export); detected from the bytes.
    #[arg(long, value_name = "MODEL")]
    pub model: PathBuf,
    /// Sequence directory (`semradiff simulate` format, docs/dataset.md) or a ROS 2 bag
    /// (MCAP file: RadarCube messages and poses on /tf or a PoseStamped topic).
    #[arg(long, value_name = "SEQDIR|BAG.mcap")]
    pub data: PathBuf,
    /// Where a bag's cubes and poses are.
    #[command(flatten)]
    pub bag: BagArgs,
    /// Also write `OUT/run.mcap` (a ROS 2 bag for Foxglove / Rerun): the cubes, the poses
    /// as /tf, CFAR detections and LiDAR ground truth (sequence input), predicted clouds.
    #[arg(long)]
    pub mcap: bool,
    /// Sampler: cd (one step, default of the model), cd:N, cd:S1,S2,... (the
    /// student), edm:N (the model's EDM teacher).
    #[arg(long)]
    pub sampler: Option<String>,
    /// Run edm:N on the distilled student with EDM preconditioning (a model
    /// without a teacher needs it for edm:N; said on stderr and in run.json).
    #[arg(long)]
    pub edm_on_student: bool,
    /// Noise seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory (must not exist or be empty unless --force).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Worker threads: the available cores, at most 16 (results are identical for any value).
    #[arg(long, default_value_t = super::default_threads(), value_parser = super::threads_arg)]
    pub threads: usize,
    /// Only the first N frames.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Replace a non-empty --out.
    #[arg(long)]
    pub force: bool,
    /// Do not draw a progress bar.
    #[arg(long)]
    pub quiet: bool,
    /// With an int8 blob: run the attention core in int8 too (faster, less
    /// accurate; check it with `quant-check --int8-attention` first).
    #[arg(long)]
    pub int8_attention: bool,
    /// The path to print for `--out` (a caller staging it, like `demo`,
    /// names the final path rather than its hidden staging directory).
    #[arg(skip)]
    pub shown_as: Option<PathBuf>,
}

/// `run.json`.
#[derive(Debug, Serialize)]
struct Summary {
    tool: &'static str,
    version: &'static str,
    model: String,
    model_kind: String,
    preset: String,
    data: String,
    sampler: String,
    /// The Stage II network the sampler ran: `student` or `teacher`.
    stage2_network: &'static str,
    seed: u64,
    threads: usize,
    /// Weight precision the model ran in (`f32`, `f16`, `int8`: the file's own).
    precision: &'static str,
    arena_bytes: usize,
    /// Bag input: cubes dropped for want of a pose within the tolerance.
    dropped_without_pose: usize,
    frames: Vec<FrameRecord>,
    mean_ms: [f64; 5],
    frames_per_second: f64,
}

/// Where the frames come from.
enum Input {
    /// A sequence directory and its poses as written (TUM rows).
    Dir(Box<Sequence>, Vec<tum::Row>),
    /// A ROS 2 bag.
    Bag(BagInput),
}

/// One frame to infer.
struct InputFrame {
    /// Cube index in the input.
    index: usize,
    /// The cube (its stamp and frame in the header).
    cube: RadarCube,
    /// `world_from_radar` as the input held it.
    transform: Transform,
    /// The same, checked.
    pose: Pose,
    /// A sequence frame's ground truth and CFAR detections (its cube moved
    /// into `cube`).
    truth: Option<FrameData>,
}

impl Input {
    fn open(a: &RunArgs) -> Result<Input> {
        if a.data.is_file() {
            return Ok(Input::Bag(BagInput::open(&a.data, &a.bag.topics()?)?));
        }
        let seq = Sequence::open_checked(&a.data)?;
        let path = seq.dir.join(&seq.meta.poses);
        let rows = tum::read_rows_bounded(&path, tum::max_bytes_for(seq.meta.frames))?;
        Ok(Input::Dir(Box::new(seq), rows))
    }

    fn len(&self) -> usize {
        match self {
            Input::Dir(seq, _) => seq.len(),
            Input::Bag(bag) => bag.cubes,
        }
    }

    /// Refuses a model configured for another sensor or grid than the
    /// sequence (a bag's cubes are checked one by one against its shape).
    fn check_model(&self, a: &RunArgs, cfg: &ModelConfig) -> Result<()> {
        let Input::Dir(seq, _) = self else { return Ok(()) };
        let seq_cfg = seq.meta.preprocess();
        if seq_cfg.sensor != cfg.preprocess.sensor || seq_cfg.grid != cfg.preprocess.grid {
            bail!(
                "the model was configured for another sensor or grid than {}:\n  model:    {}\n  sequence: {}",
                a.data.display(),
                sensor_json::to_value(&cfg.preprocess),
                sensor_json::to_value(&seq_cfg)
            );
        }
        Ok(())
    }

    /// Calls `f` with each of the first `frames` frames in order; returns
    /// the cubes dropped for want of a pose.
    fn each(&self, frames: usize, cfg: &ModelConfig, mut f: impl FnMut(InputFrame) -> Result<()>) -> Result<usize> {
        match self {
            Input::Dir(seq, rows) => {
                for i in 0..frames {
                    let mut frame = seq.frame_checked(i, false)?;
                    let row = rows.get(i).with_context(|| format!("frame {i}: no pose"))?;
                    let pose = *seq.pose(i).with_context(|| format!("frame {i}: no pose"))?;
                    let stamp = Time::from_seconds(frame.timestamp)
                        .with_context(|| format!("frame {i}: timestamp {} out of range", frame.timestamp))?;
                    let cube = RadarCube {
                        header: Header { stamp, frame_id: bag::RADAR_FRAME.into() },
                        sensor: seq.meta.preset.clone(),
                        shape: frame.shape.map(|n| n as u32),
                        power: std::mem::take(&mut frame.cube),
                    };
                    f(InputFrame { index: i, cube, transform: transform_of_row(row), pose, truth: Some(frame) })?;
                }
                Ok(0)
            }
            Input::Bag(bag) => {
                let shape = cfg.preprocess.sensor.shape();
                let mut dropped = 0;
                for frame in bag.frames()? {
                    match frame? {
                        Ok(fr) if fr.index >= frames => break,
                        Ok(fr) => {
                            if let Some(p) = cube_problem(&fr.cube, shape) {
                                bail!(
                                    "{}: cube {} (stamp {}): {p}",
                                    bag.path.display(),
                                    fr.index,
                                    fr.cube.header.stamp
                                );
                            }
                            let BagFrame { index, cube, transform, pose } = fr;
                            f(InputFrame { index, cube, transform, pose, truth: None })?;
                        }
                        Err((index, _)) if index >= frames => break,
                        Err(_) => dropped += 1,
                    }
                }
                Ok(dropped)
            }
        }
    }
}

/// Where a bag given as `--data` holds its cubes and poses.
#[derive(Clone, Debug, Args)]
pub struct BagArgs {
    /// Bag input: topic of the semradiff_msgs/msg/RadarCube messages.
    #[arg(long, default_value = bag::CUBE_TOPIC, value_name = "TOPIC")]
    pub cube_topic: String,
    /// Bag input: tf topic with the poses (world frame -> radar frame).
    #[arg(long, default_value = bag::TF_TOPIC, value_name = "TOPIC")]
    pub tf_topic: String,
    /// Bag input: take the poses from this geometry_msgs/msg/PoseStamped topic instead of tf.
    #[arg(long, value_name = "TOPIC")]
    pub pose_topic: Option<String>,
    /// Bag input: the world frame of the poses.
    #[arg(long, default_value = bag::WORLD_FRAME, value_name = "FRAME")]
    pub world_frame: String,
    /// Bag input: the radar frame (child frame of the tf poses).
    #[arg(long, default_value = bag::RADAR_FRAME, value_name = "FRAME")]
    pub radar_frame: String,
    /// Bag input: largest gap between a cube's stamp and its pose's, milliseconds
    /// (a cube without a pose is dropped and counted).
    #[arg(long, default_value_t = 1.0, value_name = "MS")]
    pub pose_tolerance_ms: f64,
}

impl Default for BagArgs {
    fn default() -> Self {
        BagArgs {
            cube_topic: bag::CUBE_TOPIC.into(),
            tf_topic: bag::TF_TOPIC.into(),
            pose_topic: None,
            world_frame: bag::WORLD_FRAME.into(),
            radar_frame: bag::RADAR_FRAME.into(),
            pose_tolerance_ms: 1.0,
        }
    }
}

impl BagArgs {
    /// The bag reader's settings.
    pub fn topics(&self) -> Result<BagTopics> {
        let ms = self.pose_tolerance_ms;
        if !(ms.is_finite() && (0.0..=1e6).contains(&ms)) {
            bail!("--pose-tolerance-ms {ms}: expected 0 to 1e6 milliseconds");
        }
        Ok(BagTopics {
            cube: self.cube_topic.clone(),
            pose: match &self.pose_topic {
                Some(t) => PoseSource::PoseStamped(t.clone()),
                None => PoseSource::Tf(self.tf_topic.clone()),
            },
            world_frame: self.world_frame.clone(),
            radar_frame: self.radar_frame.clone(),
            tolerance_ns: (ms * 1e6).round() as i64,
        })
    }
}

/// Runs the command.
pub fn run(a: &RunArgs) -> Result<()> {
    let loaded = LoadedModel::open(&InferSettings {
        model: a.model.clone(),
        sampler: a.sampler.clone(),
        seed: a.seed,
        threads: a.threads,
        int8_attention: a.int8_attention,
        edm_on_student: a.edm_on_student,
    })?;
    let cfg = &loaded.cfg;
    let input = Input::open(a)?;
    input.check_model(a, cfg)?;
    let frames = a.frames.unwrap_or(input.len()).min(input.len());
    if frames == 0 {
        bail!("{}: no frames to run", a.data.display());
    }
    let out = OutDir::check(&a.out, a.force, &[&a.data, &a.model])?;
    let staging = Staging::create(&out)?;
    let mut bag_out = if a.mcap { Some(BagWriter::create(&staging.path.join(RUN_BAG))?) } else { None };

    let bar = if a.quiet { indicatif::ProgressBar::hidden() } else { indicatif::ProgressBar::new(frames as u64) };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} frames, {per_sec}, eta {eta}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let mut records = Vec::with_capacity(frames);
    let started = Instant::now();
    let dropped = loaded.with_session(|session| {
        input.each(frames, cfg, |fr| {
            let (rec, points) = session
                .infer(fr.index, &fr.cube.power, &fr.pose)
                .with_context(|| format!("frame {} (stamp {})", fr.index, fr.cube.header.stamp))?;
            write_points(&staging.path, fr.index, points)?;
            let line = rec.line();
            records.push(rec);
            if let Some(w) = bag_out.as_mut() {
                write_bag_frame(w, &fr, session)?;
            }
            // A hidden bar (no terminal, --quiet) swallows println.
            if bar.is_hidden() {
                println!("{line}");
            } else {
                bar.println(line);
            }
            bar.inc(1);
            Ok(())
        })
    })?;
    bar.finish_and_clear();
    if records.is_empty() {
        bail!("{}: every cube was dropped for want of a pose ({dropped} cubes)", a.data.display());
    }
    if let Some(w) = bag_out {
        w.finish()?;
    }
    let wall = started.elapsed().as_secs_f64();
    let mut mean = [0.0; 5];
    for r in &records {
        for (m, v) in mean.iter_mut().zip(r.ms) {
            *m += v / records.len() as f64;
        }
    }
    let done = records.len();
    let summary = Summary {
        tool: "semradiff run",
        version: env!("CARGO_PKG_VERSION"),
        model: a.model.display().to_string(),
        model_kind: format!("{:?}", loaded.file.kind),
        preset: loaded.file.parsed.preset.clone(),
        data: a.data.display().to_string(),
        sampler: loaded.sampler.to_string(),
        stage2_network: loaded.network.name(),
        seed: a.seed,
        threads: a.threads,
        precision: loaded.precision.name(),
        arena_bytes: loaded.arena_bytes,
        dropped_without_pose: dropped,
        frames: records.clone(),
        mean_ms: mean,
        frames_per_second: done as f64 / wall,
    };
    let text = serde_json::to_string_pretty(&summary)?;
    crate::io::out_dir::write_file_atomic(&staging.path.join("run.json"), (text + "\n").as_bytes())
        .context("writing run.json")?;
    staging.commit(&out)?;
    let mean_of = |f: fn(&FrameRecord) -> usize| records.iter().map(f).sum::<usize>() as f64 / records.len() as f64;
    if dropped > 0 {
        println!("dropped {dropped} cube(s) without a pose within {} ms", a.bag.pose_tolerance_ms);
    }
    println!(
        "{done} frames in {wall:.2} s ({:.2} frames/s), sampler {} ({}), {}, {} weights, arena {:.1} MiB",
        done as f64 / wall,
        loaded.sampler,
        loaded.network.name(),
        super::threads_label(a.threads),
        loaded.precision.name(),
        loaded.arena_bytes as f64 / 1048576.0
    );
    println!(
        "mean per frame: push {:.1} ms, accumulate {:.1} ms, stage I {:.1} ms, stage II {:.1} ms, output {:.2} ms; M {:.0}, L {:.0}, N {:.0}",
        mean[0],
        mean[1],
        mean[2],
        mean[3],
        mean[4],
        mean_of(|r| r.m),
        mean_of(|r| r.l),
        mean_of(|r| r.n)
    );
    let bag_note = if a.mcap { format!(", {RUN_BAG}") } else { String::new() };
    println!("wrote {} (NNNNNN.ply, NNNNNN.pcd, run.json{bag_note})", a.shown_as.as_ref().unwrap_or(&a.out).display());
    Ok(())
}

/// The bag `--mcap` writes in `--out`.
pub const RUN_BAG: &str = "run.mcap";

/// One frame's messages, all with the cube's stamp: the cube, its pose on
/// `/tf`, the pipeline's CFAR detections of the cube, the LiDAR ground truth
/// of a sequence frame (when it has one) and the predicted cloud, every
/// cloud in the radar frame.
fn write_bag_frame(w: &mut BagWriter, fr: &InputFrame, session: &Session<'_, '_>) -> Result<()> {
    let header = fr.cube.header.clone();
    let stamp = header.stamp;
    w.write(bag::CUBE_TOPIC, stamp, &fr.cube)?;
    let tf = TransformStamped {
        header: Header { stamp, frame_id: bag::WORLD_FRAME.into() },
        child_frame_id: header.frame_id.clone(),
        transform: fr.transform,
    };
    w.write(bag::TF_TOPIC, stamp, &TfMessage { transforms: vec![tf] })?;
    w.write(bag::DETECTIONS_TOPIC, stamp, &cloud(header.clone(), &session.detections(), None))?;
    if let Some(t) = fr.truth.as_ref().filter(|t| !t.lidar_xyz.is_empty()) {
        let labels: Vec<u32> = t.lidar_label.iter().map(|&l| l as u32).collect();
        w.write(bag::LIDAR_TOPIC, stamp, &cloud(header.clone(), &t.lidar_xyz, Some(&labels)))?;
    }
    w.write(bag::POINTS_TOPIC, stamp, &semantic_cloud(header, session.points()))?;
    Ok(())
}

/// `NNNNNN.ply` (binary: x, y, z, label, red, green, blue) and `NNNNNN.pcd`
/// (ASCII PCD v0.7: x y z label rgb).
fn write_points(dir: &Path, i: usize, points: &[SemanticPoint]) -> Result<()> {
    let xyz: Vec<[f32; 3]> = points.iter().map(|p| p.position).collect();
    let mut ply = PlyWriter::from_points(&xyz);
    ply.comment("semradiff run: semantic voxel centres, radar frame (x forward, y left, z up), metres");
    ply.comment("labels: 1 ground, 2 tree, 3 pole, 4 wire");
    ply.add("label", Column::U8(points.iter().map(|p| p.label as u8).collect()))?;
    ply.add_rgb(&points.iter().map(|p| class_colour(p.label)).collect::<Vec<_>>())?;
    ply.write_file(&dir.join(format!("{i:06}.ply")), PlyFormat::BinaryLittleEndian)?;
    let path = dir.join(format!("{i:06}.pcd"));
    let mut f = std::io::BufWriter::new(std::fs::File::create(&path).with_context(|| format!("{}", path.display()))?);
    writeln!(f, "# .PCD v0.7 - semradiff run (labels: 1 ground, 2 tree, 3 pole, 4 wire)")?;
    writeln!(f, "VERSION 0.7\nFIELDS x y z label rgb\nSIZE 4 4 4 4 4\nTYPE F F F U U\nCOUNT 1 1 1 1 1")?;
    writeln!(f, "WIDTH {}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {}\nDATA ascii", points.len(), points.len())?;
    for p in points {
        let [r, g, b] = class_colour(p.label);
        let rgb = (r as u32) << 16 | (g as u32) << 8 | b as u32;
        writeln!(f, "{} {} {} {} {rgb}", p.position[0], p.position[1], p.position[2], p.label)?;
    }
    f.flush().with_context(|| format!("{}", path.display()))?;
    Ok(())
}
