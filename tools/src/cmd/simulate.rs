//! `semradiff simulate`: a synthetic agricultural radar sequence (scene,
//! flight, radar cubes, CFAR, LiDAR-like ground truth) in the dataset format
//! of `docs/dataset.md`.
//!
//! ```text
//! semradiff simulate --preset tiny|paper --frames N --seed S --out DIR
//!                    [--dtype f32|f16] [--pose-noise] [--threads N] [--force]
//!                    [--snr-ref-db DB] [--no-noise] [--no-multipath]
//! ```
//!
//! The output is a pure function of the arguments except `--threads` and
//! `--force`: the same seed gives identical bytes. Files are written into a
//! hidden staging directory next to `DIR` and renamed to `DIR` at the end
//! ([`crate::io::out_dir`]: `DIR` that is a file or a symbolic link is
//! refused before anything runs, missing parents are created).

use crate::dataset::{self, CubeDtype, FrameData, SequenceMeta};
use crate::io::out_dir::{OutDir, Staging};
use crate::io::sensor_json::PreprocessConfigJson;
use crate::io::tum;
use crate::sim::{scene::CLASS_NAMES, trajectory::RTK_NOISE, SimConfig, Simulator};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Arguments of `semradiff simulate`.
#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// Preset: `tiny` (48 x 32 x 64 cube, for tests and CI) or `paper` (166 x 94 x 177).
    #[arg(long, default_value = "tiny", value_parser = ["tiny", "paper"])]
    pub preset: String,
    /// Frames (5 Hz).
    #[arg(long, default_value_t = 20)]
    pub frames: usize,
    /// Scene seed (scene, flight, noise: everything).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Output directory (must not exist or be empty unless --force).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Cube storage type (f16 saturates at 65504, i.e. 48 dB above a unit noise floor).
    #[arg(long, value_enum, default_value_t = CubeDtype::F32)]
    pub dtype: CubeDtype,
    /// Add RTK-like noise (2 cm horizontal, 3 cm vertical, 0.1 deg) to the recorded poses;
    /// the exact ones go to poses_true.tum.
    #[arg(long)]
    pub pose_noise: bool,
    /// Worker threads, 1..=16 (output identical for any value) [default: available cores, at most 16].
    #[arg(long, value_parser = super::few_threads_arg)]
    pub threads: Option<usize>,
    /// Replace DIR if it exists.
    #[arg(long)]
    pub force: bool,
    /// SNR of a 1 m^2 target at 10 m on boresight [default: 45 dB].
    #[arg(long, value_name = "DB", allow_hyphen_values = true, value_parser = super::finite_arg)]
    pub snr_ref_db: Option<f64>,
    /// No receiver noise (for calibration).
    #[arg(long)]
    pub no_noise: bool,
    /// No ground-bounce ghosts.
    #[arg(long)]
    pub no_multipath: bool,
    /// Virtual array ROWSxCOLS (elevation x azimuth elements, lambda/2) [default: 16x24].
    #[arg(long, value_name = "ROWSxCOLS")]
    pub array: Option<String>,
    /// The path to print for `--out` (a caller staging it, like `demo`,
    /// names the final path rather than its hidden staging directory).
    #[arg(skip)]
    pub shown_as: Option<PathBuf>,
}

impl SimulateArgs {
    /// The simulator configuration these arguments describe.
    pub fn config(&self) -> Result<SimConfig> {
        if self.frames == 0 {
            bail!("--frames must be at least 1");
        }
        let mut cfg = SimConfig::preset(&self.preset, self.seed, self.frames)?;
        if let Some(db) = self.snr_ref_db {
            // Beyond about +-150 dB the cube is pure noise or overflows f32.
            if !(-150.0..=150.0).contains(&db) {
                bail!("--snr-ref-db {db}: expected -150..=150 dB");
            }
            cfg.radar.snr_ref_db = db;
        }
        cfg.radar.noise = !self.no_noise;
        if self.no_multipath {
            cfg.radar.multipath_gamma = 0.0;
        }
        if let Some(a) = &self.array {
            let parsed =
                a.split_once(['x', 'X']).and_then(|(r, c)| Some((r.parse::<usize>().ok()?, c.parse::<usize>().ok()?)));
            match parsed {
                Some((r, c)) if (1..=64).contains(&r) && (1..=64).contains(&c) => {
                    cfg.radar.rows = r;
                    cfg.radar.cols = c;
                    cfg.radar.angle_fft_el = cfg.radar.angle_fft_el.max(r.next_power_of_two());
                    cfg.radar.angle_fft_az = cfg.radar.angle_fft_az.max(c.next_power_of_two());
                }
                _ => bail!("--array {a}: expected ROWSxCOLS with 1..=64 each, e.g. 8x12"),
            }
        }
        if self.pose_noise {
            cfg.trajectory.pose_noise = Some(RTK_NOISE);
        }
        Ok(cfg)
    }
}

/// The `sequence.json` of a simulated sequence.
pub fn meta(sim: &Simulator, dtype: CubeDtype) -> SequenceMeta {
    let cfg = &sim.cfg;
    SequenceMeta {
        format: dataset::FORMAT.into(),
        version: dataset::VERSION,
        generator: format!("semradiff simulate {}", env!("CARGO_PKG_VERSION")),
        preset: cfg.preset.clone(),
        seed: cfg.seed,
        frames: cfg.frames,
        rate_hz: cfg.trajectory.rate_hz,
        config: PreprocessConfigJson::from(&cfg.preprocess),
        cube: dataset::CubeMeta {
            dtype,
            shape: cfg.preprocess.sensor.shape(),
            order: "range,elevation,azimuth".into(),
            noise_power: cfg.radar.noise_power,
            units: "linear power; receiver noise has mean noise_power (cube / noise_power = SNR)".into(),
        },
        classes: CLASS_NAMES.iter().map(|s| s.to_string()).collect(),
        class_colours: dataset::CLASS_COLOURS.to_vec(),
        radar: cfg.radar.clone(),
        lidar: cfg.lidar.clone(),
        trajectory: cfg.trajectory.clone(),
        scene: cfg.scene.clone(),
        poses: "poses.tum".into(),
        poses_true: cfg.trajectory.pose_noise.map(|_| "poses_true.tum".into()),
        frame_files: (0..cfg.frames).map(dataset::frame_file).collect(),
    }
}

/// Simulates the whole sequence into `dir` (which must exist and be empty).
/// Returns the wall time per frame, seconds.
pub fn write_sequence(
    sim: &Simulator,
    dir: &Path,
    dtype: CubeDtype,
    threads: usize,
    verbose: bool,
) -> Result<Vec<f64>> {
    let stamped = |poses: &[semradiff_runtime::radar::Pose]| -> Vec<tum::Stamped> {
        poses.iter().enumerate().map(|(i, p)| (sim.timestamp(i), *p)).collect()
    };
    tum::write(&dir.join("poses.tum"), &stamped(&sim.poses))?;
    if sim.cfg.trajectory.pose_noise.is_some() {
        tum::write(&dir.join("poses_true.tum"), &stamped(&sim.poses_true))?;
    }
    let mut times = Vec::with_capacity(sim.cfg.frames);
    let mut clipped_total = 0;
    for i in 0..sim.cfg.frames {
        let t0 = Instant::now();
        let f = sim.frame(i, threads).with_context(|| format!("frame {i}"))?;
        let data = FrameData {
            shape: sim.cfg.preprocess.sensor.shape(),
            cube: f.cube,
            lidar_xyz: f.lidar.xyz,
            lidar_label: f.lidar.label,
            cfar_flat: f.cfar.iter().map(|b| b.flat).collect(),
            cfar_power: f.cfar.iter().map(|b| b.power).collect(),
            timestamp: sim.timestamp(i),
        };
        clipped_total += dataset::write_frame(dir, i, &data, dtype)?;
        let dt = t0.elapsed().as_secs_f64();
        times.push(dt);
        if verbose {
            let [ts, tc, tf, tl] = f.stage_seconds;
            println!(
                "frame {i}: {} scatterers, {} lidar points, {} CFAR detections ({} found), {dt:.2} s \
                 (scatterers {ts:.2}, cube {tc:.2}, CFAR {tf:.2}, lidar {tl:.2})",
                f.scatterers,
                data.lidar_label.len(),
                data.cfar_flat.len(),
                f.cfar_found,
            );
        }
    }
    if clipped_total > 0 {
        eprintln!("warning: {clipped_total} cube values saturated at the f16 maximum 65504");
    }
    dataset::write_meta(dir, &meta(sim, dtype))?;
    Ok(times)
}

/// Runs `semradiff simulate`.
pub fn run(args: &SimulateArgs) -> Result<()> {
    let cfg = args.config()?;
    let threads = args.threads.unwrap_or_else(super::default_threads).clamp(1, 16);
    // Refused up front, like every command writing a directory: a symbolic
    // link, a file, a non-empty directory without --force.
    let out = OutDir::check(&args.out, args.force, &[])?;
    let staging = Staging::create(&out)?;
    let t0 = Instant::now();
    let sim = Simulator::new(cfg)?;
    println!(
        "scene: {} objects, {} poles, {} wires; extent {:.0} x {:.0} m ({:.1} s)",
        sim.scene.objects.len(),
        sim.scene.poles.len(),
        sim.scene.wires.len(),
        sim.scene.extent[1] - sim.scene.extent[0],
        sim.scene.extent[3] - sim.scene.extent[2],
        t0.elapsed().as_secs_f64()
    );
    let times = write_sequence(&sim, &staging.path, args.dtype, threads, true)?;
    staging.commit(&out)?;
    let total = t0.elapsed().as_secs_f64();
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    println!(
        "wrote {} frames to {} in {total:.1} s ({mean:.2} s per frame, {})",
        times.len(),
        args.shown_as.as_ref().unwrap_or(&args.out).display(),
        super::threads_label(threads)
    );
    Ok(())
}
