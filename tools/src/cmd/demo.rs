//! `semradiff demo`: the quick start. With no arguments it simulates a short
//! held-out `tiny` sequence (a seed no training run used), runs the bundled
//! int8 model (`models/tiny-int8.srb`) and, when present, its f32 original
//! (`models/tiny.safetensors`), prints the paper's metric table (CFAR vs
//! Sem-RaDiff), and writes the sequence, per-frame PLY / PCD point clouds,
//! PNG renders (LiDAR GT / CFAR / Sem-RaDiff side by side), a ROS 2 bag
//! of the whole run (`points/run.mcap`) and the tables to `--out`.

use super::eval::{evaluate_rows, EvalArgs};
use super::run::RunArgs;
use super::simulate::SimulateArgs;
use crate::dataset::Sequence;
use crate::eval::table::{compact, markdown};
use crate::io::out_dir::{write_file_atomic, OutDir, Staging};
use crate::model_io::ModelFile;
use crate::render::render_comparison;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

/// The bundled models, relative to the repository root.
pub const BUNDLED_INT8: &str = "models/tiny-int8.srb";
/// The f32 model the int8 blob was exported from.
pub const BUNDLED_F32: &str = "models/tiny.safetensors";
/// The demo's held-out scene seed (never used for training or model
/// selection; models/README.md). Chosen so that every class (ground, tree,
/// pole, wire) has LiDAR points in every scored frame of the default
/// [`DEFAULT_FRAMES`]-frame sequence (the flight depends on the frame count,
/// so another `--frames` gives another sequence).
pub const HELD_OUT_SEED: u64 = 317;
/// Frames of the demo's default sequence.
pub const DEFAULT_FRAMES: usize = 12;

/// Arguments of `semradiff demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder (created with its parents; replaced, once the new demo succeeded, if it
    /// was written by a previous demo).
    #[arg(long, default_value = "semradiff-demo")]
    pub out: PathBuf,
    /// Model to run (default: the bundled int8 model).
    #[arg(long, value_name = "MODEL")]
    pub model: Option<PathBuf>,
    /// f32 reference model for the comparison rows (default: the bundled one, if present).
    #[arg(long, value_name = "MODEL.safetensors")]
    pub reference: Option<PathBuf>,
    /// Frames of the simulated sequence.
    #[arg(long, default_value_t = DEFAULT_FRAMES)]
    pub frames: usize,
    /// Scene seed of the simulated sequence.
    #[arg(long, default_value_t = HELD_OUT_SEED)]
    pub seed: u64,
    /// EDM steps of the EDM row (0: none), run on the model's EDM teacher.
    #[arg(long, default_value_t = 0)]
    pub edm_steps: usize,
    /// Run the EDM row on the student with EDM preconditioning (a model
    /// without a teacher; the row's label says so).
    #[arg(long)]
    pub edm_on_student: bool,
    /// Worker threads: the available cores, at most 16 (results are identical for any value).
    #[arg(long, default_value_t = super::default_threads(), value_parser = super::threads_arg)]
    pub threads: usize,
}

/// The repository's `models/` files, looked up next to this crate (the
/// repository root, without a `tools/..` detour in printed paths).
fn bundled(rel: &str) -> PathBuf {
    let tools = Path::new(env!("CARGO_MANIFEST_DIR"));
    tools.parent().unwrap_or(Path::new("..")).join(rel)
}

/// Runs the command. Every argument is checked before anything is written;
/// the outputs are staged in a hidden directory next to `--out` that replaces
/// it only when the whole demo succeeded, so a failed run leaves the
/// previous output as it was.
pub fn run(a: &DemoArgs) -> Result<()> {
    let model = a.model.clone().unwrap_or_else(|| bundled(BUNDLED_INT8));
    if !model.is_file() {
        bail!(
            "no model at {} (the bundled model lives in models/; train one with tools/reference/train.py, \
             or try `semradiff init-model --preset tiny --out m.safetensors` and `--model m.safetensors`)",
            model.display()
        );
    }
    let reference = match &a.reference {
        Some(p) => Some(p.clone()),
        None if a.model.is_none() => Some(bundled(BUNDLED_F32)).filter(|p| p.is_file()),
        None => None,
    };
    let m = ModelFile::open(&model)?;
    let preset = m.parsed.preset.clone();
    // The demo simulates the `tiny` sensor and grid; K, q and CFAR are the
    // model's own (the bundled model pre-processes with q = 10 %).
    let tiny = semradiff_runtime::radar::PreprocessConfig::tiny();
    if m.config().preprocess.sensor != tiny.sensor || m.config().preprocess.grid != tiny.grid {
        bail!("the demo simulates the `tiny` sensor and grid; {} is configured for another one", model.display());
    }
    if let Some(r) = &reference {
        let rm = ModelFile::open(r).with_context(|| format!("--reference {}", r.display()))?;
        let (c, cr) = (m.config(), rm.config());
        if c.stage1 != cr.stage1 || c.stage2 != cr.stage2 || c.preprocess != cr.preprocess {
            bail!("--reference {}: holds another model configuration than {}", r.display(), model.display());
        }
    }
    let k = m.config().preprocess.frames;
    if a.frames < k {
        bail!("--frames {}: the model accumulates K = {k} frames, so the demo needs at least {k}", a.frames);
    }
    let foreign = a.out.is_dir()
        && !a.out.join("demo.json").is_file()
        && std::fs::read_dir(&a.out).with_context(|| format!("--out {}", a.out.display()))?.next().is_some();
    if foreign {
        bail!("{} exists and was not written by `semradiff demo`; choose another --out", a.out.display());
    }
    let mut inputs = vec![model.as_path()];
    inputs.extend(reference.as_deref());
    let out = OutDir::check(&a.out, true, &inputs)?;
    let staging = Staging::create(&out)?;
    let dir = staging.path.as_path();

    let seq_dir = dir.join("sequence");
    println!(
        "1/4 simulating a held-out tiny sequence: {} frames, seed {} -> {}",
        a.frames,
        a.seed,
        a.out.join("sequence").display()
    );
    let sim = SimulateArgs {
        preset: "tiny".into(),
        frames: a.frames,
        seed: a.seed,
        out: seq_dir.clone(),
        dtype: crate::dataset::CubeDtype::F32,
        pose_noise: false,
        threads: Some(a.threads.min(16)),
        force: false,
        snr_ref_db: None,
        no_noise: false,
        no_multipath: false,
        array: None,
        shown_as: Some(a.out.join("sequence")),
    };
    super::simulate::run(&sim).context("simulating")?;

    println!("2/4 scoring CFAR and Sem-RaDiff ({preset}) against the LiDAR ground truth");
    let (eval_model, int8) = match &reference {
        Some(r) => (r.clone(), Some(model.clone())),
        None => (model.clone(), None),
    };
    let rows = evaluate_rows(&EvalArgs {
        model: eval_model,
        int8,
        int8_attention: false,
        data: vec![seq_dir.clone()],
        edm_steps: Some(a.edm_steps),
        edm_on_student: a.edm_on_student,
        frames: None,
        score_warmup: false,
        seed: 0,
        threads: a.threads,
        json: None,
        markdown: None,
    })?;
    let md = markdown(&rows);
    write_file_atomic(&dir.join("metrics.md"), md.as_bytes())?;
    write_file_atomic(&dir.join("metrics.json"), (serde_json::to_string_pretty(&rows)? + "\n").as_bytes())?;

    println!("3/4 running {} on every frame -> {}", model.display(), a.out.join("points").display());
    super::run::run(&RunArgs {
        model: model.clone(),
        data: seq_dir.clone(),
        bag: Default::default(),
        mcap: true,
        sampler: None,
        seed: 0,
        out: dir.join("points"),
        threads: a.threads,
        frames: None,
        force: false,
        quiet: true,
        edm_on_student: false,
        int8_attention: false,
        shown_as: Some(a.out.join("points")),
    })?;

    let seq = Sequence::open_checked(&seq_dir)?;
    let first = seq.len().saturating_sub(3).max(k.min(seq.len()).saturating_sub(1));
    let last = seq.len().saturating_sub(1);
    println!("4/4 rendering GT / CFAR / Sem-RaDiff -> {}", a.out.join("render").display());
    std::fs::create_dir(dir.join("render")).context("creating render/")?;
    for i in first..seq.len() {
        let frame = seq.frame_checked(i, true)?;
        let (_, ply) = crate::io::ply::read(&dir.join("points").join(format!("{i:06}.ply")))
            .with_context(|| format!("reading the points of frame {i}"))?;
        let (xyz, labels) = ply_points(&ply)?;
        let title = format!("SEM-RADIFF DEMO, FRAME {i}, SEED {}", a.seed);
        let img = render_comparison(&frame, (&xyz, &labels), &m.config().preprocess.sensor, &title, "sem-radiff");
        img.save(&dir.join("render").join(format!("{i:06}.png")))?;
    }
    let summary = serde_json::json!({
        "tool": "semradiff demo",
        "model": model.display().to_string(),
        "reference": reference.as_ref().map(|p| p.display().to_string()),
        "seed": a.seed,
        "frames": a.frames,
        "rendered_frames": (first..seq.len()).collect::<Vec<_>>(),
        "rows": rows,
    });
    write_file_atomic(&dir.join("demo.json"), (serde_json::to_string_pretty(&summary)? + "\n").as_bytes())?;
    staging.commit(&out)?;

    let scored = rows[0].at[1].frames;
    println!("\n{}", compact(&rows));
    let (cfar, ours) = (&rows[0].at[1], &rows[if reference.is_some() { 3 } else { 2 }].at[1]);
    let show = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.1} %"));
    println!(
        "at 0.5 m: CFAR IoU {} / precision {}, Sem-RaDiff ({}) IoU {} / precision {}",
        show(cfar.iou),
        show(cfar.precision),
        if reference.is_some() { "int8" } else { "model" },
        show(ours.iou),
        show(ours.precision)
    );
    println!(
        "means over {scored} scored frame(s) (the first K - 1 = {} only warm the ring up); \
         the full table at 0.25 m and 0.5 m: {}",
        k - 1,
        a.out.join("metrics.md").display()
    );
    println!("what the numbers mean and what to expect of them: models/README.md (the model card)");
    let frames = if first == last { format!("frame {first}") } else { format!("frames {first} to {last}") };
    println!("rendered {frames} (the last ones): {}", a.out.join("render").join("NNNNNN.png").display());
    println!(
        "wrote {}: metrics.md, metrics.json, demo.json, sequence/, points/ (PLY, PCD), render/ (PNG)",
        a.out.display()
    );
    println!(
        "the whole flight as a ROS 2 bag (cubes, /tf, CFAR, LiDAR GT, predictions): {} \
         (open it in Foxglove or Rerun; targets/ros2/README.md)",
        a.out.join("points").join(super::run::RUN_BAG).display()
    );
    Ok(())
}

fn ply_points(ply: &crate::io::ply::PlyWriter) -> Result<(Vec<[f32; 3]>, Vec<u8>)> {
    use crate::io::ply::Column;
    let col = |name: &str| ply.columns().iter().find(|(n, _)| n == name).map(|(_, c)| c);
    let (Some(Column::F32(x)), Some(Column::F32(y)), Some(Column::F32(z)), Some(Column::U8(l))) =
        (col("x"), col("y"), col("z"), col("label"))
    else {
        bail!("unexpected PLY columns");
    };
    Ok((x.iter().zip(y).zip(z).map(|((&x, &y), &z)| [x, y, z]).collect(), l.clone()))
}

#[cfg(test)]
mod tests {
    use super::super::simulate::SimulateArgs;
    use crate::dataset::Sequence;

    #[test]
    fn the_default_sequence_shows_every_class_in_every_scored_frame() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("seq");
        let sim = SimulateArgs {
            preset: "tiny".into(),
            frames: super::DEFAULT_FRAMES,
            seed: super::HELD_OUT_SEED,
            out: out.clone(),
            dtype: crate::dataset::CubeDtype::F32,
            pose_noise: false,
            threads: Some(2),
            force: false,
            snr_ref_db: None,
            no_noise: false,
            no_multipath: false,
            array: None,
            shown_as: None,
        };
        super::super::simulate::run(&sim).unwrap();
        let seq = Sequence::open_checked(&out).unwrap();
        // The bundled model accumulates K = 5 frames: frames 4.. are scored.
        let k = semradiff_runtime::radar::PreprocessConfig::tiny().frames;
        for i in k - 1..seq.len() {
            let f = seq.frame_checked(i, true).unwrap();
            for class in 1..=4u8 {
                let n = f.lidar_label.iter().filter(|&&l| l == class).count();
                assert!(n > 0, "frame {i}: no LiDAR point of class {class}");
            }
        }
    }

    #[test]
    fn bundled_paths_have_no_parent_detour() {
        let p = super::bundled(super::BUNDLED_INT8);
        assert!(!p.components().any(|c| c == std::path::Component::ParentDir), "{}", p.display());
        let root = p.parent().and_then(|m| m.parent()).unwrap();
        assert!(p.ends_with("models/tiny-int8.srb") && root.join("tools/src").is_dir(), "{}", p.display());
    }
}
