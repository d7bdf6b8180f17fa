//! `semradiff render DIR`: PNG views of dataset frames (see
//! [`crate::render::render_frame`]): ground truth, radar cube max projection
//! and CFAR detections, bird's-eye and side, in the paper's class colours.
//!
//! ```text
//! semradiff render DIR [--frame N]... [--all] [--out OUTDIR]
//! ```
//! Writes `OUTDIR/NNNNNN.png` (default `OUTDIR` = `DIR/render`).

use crate::dataset::nn::Counts;
use crate::dataset::{check::detection_points, Sequence};
use crate::render::{render_frame, RenderInfo};
use anyhow::{Context, Result};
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

/// Runs `semradiff render`.
pub fn run(args: &RenderArgs) -> Result<()> {
    let seq = Sequence::open_checked(&args.dir)?;
    let out = args.out.clone().unwrap_or_else(|| args.dir.join("render"));
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let frames: Vec<usize> = if args.all {
        (0..seq.len()).collect()
    } else if args.frames.is_empty() {
        vec![0]
    } else {
        args.frames.clone()
    };
    let sensor = seq.meta.preprocess().sensor;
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
        let path = out.join(format!("{i:06}.png"));
        img.save(&path)?;
        println!("wrote {} ({} x {})", path.display(), img.w, img.h);
    }
    Ok(())
}
