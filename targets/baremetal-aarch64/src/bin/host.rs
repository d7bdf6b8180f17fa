//! `semradiff-bm-host`: the firmware's host twin (std, e.g. x86_64).
//!
//! ```text
//! semradiff-bm-host assets --seq SEQDIR [--frames 5] [--out assets]
//!     SEQDIR/NNNNNN.safetensors `cube` tensors and SEQDIR/poses.tum ->
//!     cubes.f32le (K x R x E x A f32) and poses.f64le (K x 7 f64:
//!     tx ty tz qx qy qz qw), raw little-endian, for `include_bytes!`
//! semradiff-bm-host digest [--assets assets] [--model model.srb] [--generic]
//!     runs `semradiff_baremetal_aarch64::run` on the same files the firmware
//!     embeds and prints the same report (the `digest` line first)
//! ```
//!
//! `--generic` forces the portable kernels (`kernels::force_generic`), which
//! is what the firmware's `generic-kernels` feature does on the device.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::OnceLock;
use std::time::Instant;

use semradiff_baremetal_aarch64::{arena_bytes, blob_precision, config, run, Assets, Clock, POSE_VALUES};

fn usage() -> ! {
    eprintln!(
        "usage: semradiff-bm-host assets --seq SEQDIR [--frames N] [--out DIR]\n       \
         semradiff-bm-host digest [--assets DIR] [--model FILE] [--generic]"
    );
    std::process::exit(2)
}

/// `n` zeroed bytes starting at a 64-byte aligned address (`Blob::parse`
/// and the arena plan want that), kept alive by the returned `Vec`.
struct AlignedVec {
    buf: Vec<u8>,
    off: usize,
    len: usize,
}

impl AlignedVec {
    fn zeroed(len: usize) -> Self {
        let buf = vec![0u8; len + 64];
        let off = buf.as_ptr().align_offset(64);
        AlignedVec { buf, off, len }
    }

    fn from_bytes(b: &[u8]) -> Self {
        let mut v = Self::zeroed(b.len());
        v.as_mut().copy_from_slice(b);
        v
    }

    fn as_ref(&self) -> &[u8] {
        &self.buf[self.off..self.off + self.len]
    }

    fn as_mut(&mut self) -> &mut [u8] {
        &mut self.buf[self.off..self.off + self.len]
    }
}

fn read(path: &Path) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))
}

/// The first `frames` poses of a TUM file: `t tx ty tz qx qy qz qw` per line.
fn read_tum(path: &Path, frames: usize) -> Result<Vec<[f64; POSE_VALUES]>, String> {
    let text = String::from_utf8(read(path)?).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|s| s.parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|e| format!("{}:{}: {e}", path.display(), i + 1))?;
        if v.len() != 8 {
            return Err(format!("{}:{}: expected 8 values, found {}", path.display(), i + 1, v.len()));
        }
        let mut p = [0.0; POSE_VALUES];
        p.copy_from_slice(&v[1..]);
        poses.push(p);
        if poses.len() == frames {
            break;
        }
    }
    if poses.len() < frames {
        return Err(format!("{}: {} poses, {frames} needed", path.display(), poses.len()));
    }
    Ok(poses)
}

fn assets(seq: &Path, frames: usize, out: &Path) -> Result<(), String> {
    let (cfg, _) = config(semradiff_runtime::ptv3::Precision::F32);
    let s = &cfg.preprocess.sensor;
    let dims = [s.range.bins, s.elevation.bins, s.azimuth.bins];
    let mut cubes = Vec::new();
    for i in 0..frames {
        let path = seq.join(format!("{i:06}.safetensors"));
        let bytes = read(&path)?;
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| format!("{}: {e}", path.display()))?;
        let t = st.tensor("cube").map_err(|e| format!("{}: `cube`: {e}", path.display()))?;
        if t.dtype() != safetensors::Dtype::F32 || t.shape() != dims {
            return Err(format!(
                "{}: `cube` is {:?} {:?}, the tiny preset needs F32 {dims:?}",
                path.display(),
                t.dtype(),
                t.shape()
            ));
        }
        cubes.extend_from_slice(t.data()); // safetensors data are little-endian
    }
    let poses: Vec<u8> =
        read_tum(&seq.join("poses.tum"), frames)?.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    for (name, bytes) in [("cubes.f32le", &cubes), ("poses.f64le", &poses)] {
        let p = out.join(name);
        std::fs::write(&p, bytes).map_err(|e| format!("{}: {e}", p.display()))?;
    }
    println!("wrote {frames} cubes ({} bytes) and {frames} poses to {}", cubes.len(), out.display());
    Ok(())
}

fn now_ns() -> u64 {
    static START: OnceLock<Instant> = OnceLock::new();
    START.get_or_init(Instant::now).elapsed().as_nanos() as u64
}

fn digest(dir: &Path, model: Option<PathBuf>, generic: bool) -> Result<(), String> {
    if generic {
        semradiff_runtime::kernels::force_generic(true);
    }
    let model = model.unwrap_or_else(|| dir.join("model.srb"));
    let blob = AlignedVec::from_bytes(&read(&model)?);
    let cubes = AlignedVec::from_bytes(&read(&dir.join("cubes.f32le"))?);
    let poses = read(&dir.join("poses.f64le"))?;
    let precision = blob_precision(blob.as_ref()).map_err(|e| e.to_string())?;
    let mut arena = AlignedVec::zeroed(arena_bytes(precision).map_err(|e| e.to_string())?);
    let assets = Assets { blob: blob.as_ref(), cubes: cubes.as_ref(), poses: &poses };
    now_ns();
    let report = run(&assets, arena.as_mut(), Some(Clock { now: now_ns, ticks_per_s: 1_000_000_000 }), None)
        .map_err(|e| e.to_string())?;
    let mut text = String::new();
    report.write(&mut text).map_err(|e| e.to_string())?;
    print!("{text}");
    Ok(())
}

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(cmd) = args.first() else { usage() };
    let mut seq = None;
    let mut frames = 5usize;
    let mut out = PathBuf::from("assets");
    let mut model = None;
    let mut generic = false;
    let mut it = args[1..].iter();
    while let Some(a) = it.next() {
        let mut value = || it.next().cloned().unwrap_or_else(|| usage());
        match a.as_str() {
            "--seq" => seq = Some(PathBuf::from(value())),
            "--frames" => frames = value().parse().unwrap_or_else(|_| usage()),
            "--out" | "--assets" => out = PathBuf::from(value()),
            "--model" => model = Some(PathBuf::from(value())),
            "--generic" => generic = true,
            _ => usage(),
        }
    }
    let r = match cmd.as_str() {
        "assets" => assets(&seq.unwrap_or_else(|| usage()), frames, &out),
        "digest" => digest(&out, model, generic),
        _ => usage(),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
