//! `semradiff render DIR`: PNG views of dataset frames (see
//! [`crate::render::render_frame`]): ground truth, radar cube max projection
//! and CFAR detections, bird's-eye and side, in the paper's class colours.
//!
//! ```text
//! semradiff render DIR [--frame N]... [--all] [--out OUTDIR]
//! ```
//! Writes `OUTDIR/NNNNNN.png` (default `OUTDIR` = `DIR/render`). Every
//! `--frame` is checked first; the PNGs are staged in a hidden directory
//! next to `OUTDIR` and moved in only when all of them were rendered.

use crate::dataset::nn::Counts;
use crate::dataset::{check::detection_points, Sequence};
use crate::io::out_dir::{OutDir, Staging};
use crate::render::{render_frame, RenderInfo};
use anyhow::{bail, Context, Result};
use std::path::PathBuf;

/// Arguments of `semradiff render`.
#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    /// Sequence directory.
    pub dir: PathBuf,
    /// Frame index (repeatable) [default: 0].
    #[arg(long = "frame", value_name = "N")]
    pub frames: Vec<usize>,
    /// Render every frame.
    #[arg(long)]
    pub all: bool,
    /// Output directory [default: DIR/render].
    #[arg(long, value_name = "OUTDIR")]
    pub out: Option<PathBuf>,
}

/// Runs `semradiff render`: every `--frame` is checked before anything is
/// written; the PNGs are rendered into a hidden staging directory and moved
/// into `OUTDIR` only once all of them exist (PNGs of other frames already
/// in `OUTDIR` are kept, those of the same frames replaced).
pub fn run(args: &RenderArgs) -> Result<()> {
    let seq = Sequence::open_checked(&args.dir)?;
    let out_path = args.out.clone().unwrap_or_else(|| args.dir.join("render"));
    let frames: Vec<usize> = if args.all {
        (0..seq.len()).collect()
    } else if args.frames.is_empty() {
        vec![0]
    } else {
        args.frames.clone()
    };
    if let Some(&i) = frames.iter().find(|&&i| i >= seq.len()) {
        bail!("--frame {i}: {} holds frames 0..{} only", args.dir.display(), seq.len());
    }
    if frames.is_empty() {
        bail!("{}: no frames to render", args.dir.display());
    }
    let out = OutDir::check_merge(&out_path, &[&args.dir])?;
    let staging = Staging::create(&out)?;
    let sensor = seq.meta.preprocess().sensor;
    let mut wrote = Vec::with_capacity(frames.len());
    for i in frames {
        let frame = seq.frame_checked(i, true)?;
        let det = detection_points(&sensor, &frame.cfar_flat);
        let c = Counts::of(&det, &frame.lidar_xyz, 0.5);
        let info = RenderInfo {
            title: format!(
                "{} FRAME {i} T={:.1} S ({} PRESET, SEED {})",
                seq.meta.preset, frame.timestamp, seq.meta.preset, seq.meta.seed
            )
            .to_uppercase(),
            sensor,
            noise_power: seq.meta.cube.noise_power,
            cfar_note: format!(
                "CFAR AT 0.5 M: PRECISION {:.1}% RECALL {:.1}% (GT COVERED)",
                100.0 * c.precision(),
                100.0 * c.recall()
            ),
        };
        let img = render_frame(&frame, &info);
        let name = format!("{i:06}.png");
        img.save(&staging.path.join(&name)).with_context(|| format!("frame {i}"))?;
        wrote.push(format!("wrote {} ({} x {})", out_path.join(&name).display(), img.w, img.h));
    }
    staging.commit(&out)?;
    for line in wrote {
        println!("{line}");
    }
    Ok(())
}
