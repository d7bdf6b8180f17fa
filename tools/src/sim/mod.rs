//! Physically grounded simulator of agricultural radar scenes (issue 3).
//!
//! A sequence is a pure function of a [`SimConfig`] (preset, seed, frame
//! count and models):
//!
//! 1. [`trajectory::Plan`] plans a drone flight at 5 Hz (lawn-mower passes,
//!    U-turns, altitude and speed changes, roll / pitch / yaw wobble);
//! 2. [`scene::Scene::generate`] lays out a field around it (terrain with
//!    slopes, furrows and crop rows, orchard trees, utility poles with
//!    sagging conductors and guy wires, bushes, rocks);
//! 3. per frame, [`radar::scatterers`] finds the visible scatterers and
//!    [`radar::CubeSynth`] synthesises the spherical power cube by per-range-bin
//!    array snapshots and a windowed, zero-padded 2-D angle FFT; the runtime's
//!    CA-CFAR runs on the cube; [`lidar::scan`] produces the labelled LiDAR-like
//!    ground truth.
//!
//! Randomness is counter-based ([`rng`]): every frame, ray, range bin and
//! LiDAR line has its own stream, so the output bytes do not depend on the
//! number of threads.

pub mod cast;
pub mod geom;
pub mod lidar;
pub mod radar;
pub mod rng;
pub mod scene;
pub mod trajectory;

use anyhow::{bail, Context, Result};
use semradiff_runtime::kernels::ThreadPool;
use semradiff_runtime::radar::cfar::Cfar;
use semradiff_runtime::radar::select::Bin;
use semradiff_runtime::radar::{Pose, PreprocessConfig};
use semradiff_runtime::Arena;

/// Everything that defines a simulated sequence.
#[derive(Clone, Debug, PartialEq)]
pub struct SimConfig {
    /// Preset name (`tiny` or `paper`).
    pub preset: String,
    /// Sensor geometry, Cartesian grid and CFAR (the runtime's preset).
    pub preprocess: PreprocessConfig,
    /// Radar model.
    pub radar: radar::RadarModel,
    /// Ground-truth scanner.
    pub lidar: lidar::LidarModel,
    /// Flight.
    pub trajectory: trajectory::TrajectoryParams,
    /// Scene content.
    pub scene: scene::SceneParams,
    /// Scene seed.
    pub seed: u64,
    /// Frames.
    pub frames: usize,
}

impl SimConfig {
    /// The named preset: `tiny` (48 x 32 x 64 cube) or `paper` (166 x 94 x 177).
    pub fn preset(name: &str, seed: u64, frames: usize) -> Result<SimConfig> {
        let preprocess = match name {
            "tiny" => PreprocessConfig::tiny(),
            "paper" => PreprocessConfig::paper(),
            other => bail!("unknown preset `{other}` (expected `tiny` or `paper`)"),
        };
        Ok(SimConfig {
            preset: name.to_string(),
            radar: radar::RadarModel::for_sensor(&preprocess.sensor),
            preprocess,
            lidar: lidar::LidarModel::default(),
            trajectory: trajectory::TrajectoryParams::default(),
            scene: scene::SceneParams::default(),
            seed,
            frames,
        })
    }
}

/// One simulated frame.
#[derive(Clone, Debug, PartialEq)]
pub struct SimFrame {
    /// Power cube, `[range][elevation][azimuth]`.
    pub cube: Vec<f32>,
    /// Ground truth.
    pub lidar: lidar::LidarFrame,
    /// CA-CFAR detections (ascending flat index).
    pub cfar: Vec<Bin>,
    /// CFAR cells that passed before the `max_detections` cap.
    pub cfar_found: usize,
    /// Scatterers that went into the cube.
    pub scatterers: usize,
    /// Wall time of the stages, seconds: scatterers, cube synthesis, CFAR, LiDAR.
    pub stage_seconds: [f64; 4],
}

/// A prepared sequence: scene, flight and radar synthesiser.
#[derive(Debug)]
pub struct Simulator {
    /// The configuration.
    pub cfg: SimConfig,
    /// The field.
    pub scene: scene::Scene,
    /// True poses (`world_from_radar`), one per frame.
    pub poses_true: Vec<Pose>,
    /// Recorded poses (true poses plus pose noise, if configured).
    pub poses: Vec<Pose>,
    synth: radar::CubeSynth,
}

impl Simulator {
    /// Plans the flight and generates the scene.
    pub fn new(cfg: SimConfig) -> Result<Simulator> {
        cfg.preprocess.validate().map_err(|e| anyhow::anyhow!("configuration: {e}"))?;
        let plan = trajectory::Plan::new(cfg.seed, cfg.frames, &cfg.trajectory);
        let extent = plan.extent(cfg.preprocess.sensor.range.max_m as f64 + 15.0);
        let hint = scene::LayoutHint { start: plan.start, heading: plan.heading };
        let scene = scene::Scene::generate(cfg.seed, extent, hint, &cfg.scene);
        let poses_true = plan.poses(&scene);
        let poses = match cfg.trajectory.pose_noise {
            Some(noise) => trajectory::add_pose_noise(cfg.seed, &poses_true, noise),
            None => poses_true.clone(),
        };
        let synth = radar::CubeSynth::new(&cfg.preprocess.sensor, &cfg.radar).context("radar model")?;
        Ok(Simulator { cfg, scene, poses_true, poses, synth })
    }

    /// Timestamp of frame `i`, seconds.
    pub fn timestamp(&self, i: usize) -> f64 {
        i as f64 / self.cfg.trajectory.rate_hz
    }

    /// The cube synthesiser.
    pub fn synth(&self) -> &radar::CubeSynth {
        &self.synth
    }

    /// Simulates frame `i` with `threads` worker threads (identical bytes for any count).
    pub fn frame(&self, i: usize, threads: usize) -> Result<SimFrame> {
        let pose = self.poses_true.get(i).with_context(|| format!("frame {i} beyond the sequence"))?;
        let sensor = &self.cfg.preprocess.sensor;
        let frame_seed = rng::derive(self.cfg.seed, b"frame", i as u64);
        let t0 = std::time::Instant::now();
        let scat = radar::scatterers(&self.scene, pose, sensor, &self.cfg.radar, frame_seed, threads);
        let t1 = std::time::Instant::now();
        let mut cube = vec![0f32; sensor.bins()];
        self.synth.synthesize(&scat, rng::derive(frame_seed, b"receiver", 0), threads, &mut cube);
        let t2 = std::time::Instant::now();
        let (cfar, cfar_found) = run_cfar(&self.cfg.preprocess, &cube, threads)?;
        let t3 = std::time::Instant::now();
        let lidar = lidar::scan(&self.scene, pose, sensor, &self.cfg.lidar, rng::derive(frame_seed, b"lidar", 0));
        let t4 = std::time::Instant::now();
        let stage_seconds = [t1 - t0, t2 - t1, t3 - t2, t4 - t3].map(|d| d.as_secs_f64());
        Ok(SimFrame { cube, lidar, cfar, cfar_found, scatterers: scat.len(), stage_seconds })
    }
}

/// The runtime's CA-CFAR on one cube: kept detections and the count before the cap.
pub fn run_cfar(cfg: &PreprocessConfig, cube: &[f32], threads: usize) -> Result<(Vec<Bin>, usize)> {
    let plan = Cfar::plan(cfg);
    let mut buffer = crate::io::arena_buffer(plan.bytes_unaligned())?;
    let mut arena = Arena::new(&mut buffer);
    let mut cfar = Cfar::new(cfg, &mut arena).map_err(|e| anyhow::anyhow!("CFAR setup: {e}"))?;
    let mut out = vec![Bin::default(); cfg.cfar.max_detections];
    let pool = ThreadPool::new(threads.max(1)).context("starting the CFAR threads")?;
    let stats = cfar.detect(cube, &mut out, &pool).map_err(|e| anyhow::anyhow!("CFAR: {e}"))?;
    out.truncate(stats.kept);
    Ok((out, stats.detections))
}
