//! `semradiff dataset check`: validation of a sequence directory and its
//! statistics (points per class, SNR at the ground-truth points, CFAR
//! precision / recall against the ground truth).

use super::nn::Counts;
use super::{FrameData, Sequence};
use crate::sim::scene::CLASS_NAMES;
use anyhow::Result;
use semradiff_runtime::radar::{BinSpacing, SensorGeometry};
use serde::Serialize;
use std::path::Path;

/// Cube bin `(r, e, a)` holding radar-frame point `p`, or `None` outside the cube.
pub fn bin_of(sensor: &SensorGeometry, p: [f32; 3]) -> Option<(usize, usize, usize)> {
    let [x, y, z] = p.map(|v| v as f64);
    let rho = x.hypot(y);
    let r = rho.hypot(z);
    let ri =
        (r - sensor.range.min_m as f64) / (sensor.range.max_m - sensor.range.min_m) as f64 * sensor.range.bins as f64;
    let angle = |axis: &semradiff_runtime::radar::AngleAxis, th: f64| {
        let (lo, hi) = ((axis.min_deg as f64).to_radians(), (axis.max_deg as f64).to_radians());
        let t = match axis.spacing {
            BinSpacing::UniformAngle => (th - lo) / (hi - lo),
            BinSpacing::UniformSine => (th.sin() - lo.sin()) / (hi.sin() - lo.sin()),
        };
        t * axis.bins as f64
    };
    let ei = angle(&sensor.elevation, z.atan2(rho));
    let ai = angle(&sensor.azimuth, y.atan2(x));
    let ok = |v: f64, n: usize| v >= 0.0 && v < n as f64;
    (ok(ri, sensor.range.bins) && ok(ei, sensor.elevation.bins) && ok(ai, sensor.azimuth.bins) && x > 0.0).then_some((
        ri as usize,
        ei as usize,
        ai as usize,
    ))
}

/// Radar-frame centres of CFAR detections.
pub fn detection_points(sensor: &SensorGeometry, flat: &[u32]) -> Vec<[f32; 3]> {
    flat.iter()
        .map(|&f| {
            let (r, e, a) = sensor.unflatten(f as usize);
            sensor.bin_centre_xyz(r, e, a)
        })
        .collect()
}

/// Largest cube value in the 3 x 3 x 3 neighbourhood of bin `(r, e, a)`.
pub fn local_peak(sensor: &SensorGeometry, cube: &[f32], (r, e, a): (usize, usize, usize)) -> f32 {
    let [nr, ne, na] = sensor.shape();
    let mut best = 0f32;
    for ri in r.saturating_sub(1)..=(r + 1).min(nr - 1) {
        for ei in e.saturating_sub(1)..=(e + 1).min(ne - 1) {
            for ai in a.saturating_sub(1)..=(a + 1).min(na - 1) {
                best = best.max(cube[(ri * ne + ei) * na + ai]);
            }
        }
    }
    best
}

/// Percentiles of a sample (dB values).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Quantiles {
    /// Sample size.
    pub n: usize,
    /// 10th percentile.
    pub p10: f64,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// Mean.
    pub mean: f64,
}

impl Quantiles {
    /// Of `v` (sorted in place).
    pub fn of(v: &mut [f64]) -> Quantiles {
        if v.is_empty() {
            return Quantiles::default();
        }
        v.sort_by(f64::total_cmp);
        let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize];
        Quantiles { n: v.len(), p10: q(0.1), p50: q(0.5), p90: q(0.9), mean: v.iter().sum::<f64>() / v.len() as f64 }
    }
}

/// CFAR against the ground truth at one threshold.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct CfarScore {
    /// Threshold, metres.
    pub tau_m: f32,
    /// Pooled counts over all frames.
    pub counts: Counts,
    /// TP / (TP + FP).
    pub precision: f64,
    /// Paper's TP / (TP + FN).
    pub recall_paper: f64,
    /// GT points within tau of a detection / GT points.
    pub recall: f64,
}

/// What `dataset check` found.
#[derive(Clone, Debug, Default, Serialize)]
pub struct Report {
    /// Frames in `sequence.json`.
    pub frames: usize,
    /// Frames that passed every check.
    pub frames_ok: usize,
    /// Problems (empty when the directory is valid).
    pub errors: Vec<String>,
    /// Cube shape.
    pub shape: [usize; 3],
    /// LiDAR points per class (index order, 0 = free).
    pub points_per_class: [usize; 5],
    /// Mean LiDAR points per frame.
    pub points_per_frame: f64,
    /// Declared mean noise power.
    pub noise_power: f64,
    /// Noise floor estimated per frame as median(cube) / ln 2, dB re declared (mean over frames).
    pub noise_floor_estimate_db: f64,
    /// Cube bins above 10 / 20 / 30 dB SNR (fraction).
    pub bins_above_db: [f64; 3],
    /// SNR (dB) at GT points per class (peak of the 3 x 3 x 3 bins around the point).
    pub snr_db: Vec<(String, Quantiles)>,
    /// SNR (dB) at GT points per class and range band (4-15, 15-25, 25-40 m).
    pub snr_db_by_range: Vec<(String, String, Quantiles)>,
    /// Of the cube bins more than 20 dB above the noise, the fraction whose
    /// centre is more than 1 m from every GT point (beam spread, sidelobes,
    /// ghosts, returns from behind foliage).
    pub strong_bins_off_gt: f64,
    /// Mean CFAR detections per frame.
    pub cfar_per_frame: f64,
    /// CFAR scores at 0.25 m and 0.5 m.
    pub cfar: Vec<CfarScore>,
}

/// Checks `dir`; with `stats` also gathers the SNR and CFAR statistics.
pub fn check(dir: &Path, stats: bool) -> Result<Report> {
    let seq = Sequence::open(dir)?;
    let meta = &seq.meta;
    let cfg = meta.preprocess();
    let mut rep = Report {
        frames: meta.frames,
        shape: cfg.sensor.shape(),
        noise_power: meta.cube.noise_power,
        ..Default::default()
    };
    match seq.problems() {
        Err(e) => {
            rep.errors.push(e);
            return Ok(rep);
        }
        Ok(p) => rep.errors.extend(p),
    }
    let sensor = cfg.sensor;
    if let Some(t) = &meta.poses_true {
        let path = dir.join(t);
        match crate::io::tum::read_bounded(&path, crate::io::tum::max_bytes_for(meta.frames)) {
            Ok(p) if p.len() == meta.frames => {
                // Line for line the recorded poses' times (NaN never passes).
                if let Some(i) =
                    (0..p.len()).find(|&i| seq.poses.get(i).is_some_and(|r| !super::same_time(r.0, p[i].0)))
                {
                    rep.errors.push(format!(
                        "{t} line {}: timestamp {} differs from {}'s {}",
                        i + 1,
                        p[i].0,
                        meta.poses,
                        seq.poses[i].0
                    ));
                }
            }
            Ok(p) => rep.errors.push(format!("{t}: {} poses for {} frames", p.len(), meta.frames)),
            Err(e) => rep.errors.push(format!("{e}")),
        }
    }
    if meta.classes.iter().map(String::as_str).ne(CLASS_NAMES) {
        rep.errors.push(format!("classes {:?}, expected {CLASS_NAMES:?}", meta.classes));
    }
    let fov = sensor.fov();
    let mut snr: Vec<Vec<f64>> = vec![Vec::new(); 5];
    const BANDS: [(f32, f32); 3] = [(0.0, 15.0), (15.0, 25.0), (25.0, 1e9)];
    let mut snr_band: Vec<Vec<f64>> = vec![Vec::new(); 5 * BANDS.len()];
    let (mut strong, mut strong_off) = (0usize, 0usize);
    let mut scores: Vec<CfarScore> = [0.25f32, 0.5].map(|tau_m| CfarScore { tau_m, ..Default::default() }).to_vec();
    let (mut floor_db, mut above, mut bins, mut dets, mut points) = (0.0, [0usize; 3], 0usize, 0usize, 0usize);
    for i in 0..seq.len() {
        let frame = match seq.frame(i) {
            Ok(f) => f,
            Err(e) => {
                rep.errors.push(format!("frame {i}: {e:#}"));
                continue;
            }
        };
        let errs = frame_errors(&frame, &sensor, &fov);
        let ok = errs.is_empty();
        rep.errors.extend(errs.into_iter().map(|e| format!("frame {i} ({}): {e}", meta.frame_files[i])));
        if !ok {
            continue;
        }
        let bad_times = seq.timestamp_problems(i, frame.timestamp);
        if !bad_times.is_empty() {
            rep.errors.extend(bad_times.into_iter().map(|e| format!("frame {i} ({}): {e}", meta.frame_files[i])));
            continue;
        }
        rep.frames_ok += 1;
        for &l in &frame.lidar_label {
            rep.points_per_class[l as usize] += 1;
        }
        points += frame.lidar_label.len();
        dets += frame.cfar_flat.len();
        if !stats {
            continue;
        }
        let mut sorted = frame.cube.clone();
        let mid = sorted.len() / 2;
        let (_, median, _) = sorted.select_nth_unstable_by(mid, f32::total_cmp);
        floor_db += 10.0 * ((*median as f64 / std::f64::consts::LN_2) / meta.cube.noise_power).log10();
        let noise = meta.cube.noise_power as f32;
        for &v in &frame.cube {
            for (k, th) in [10.0f32, 100.0, 1000.0].iter().enumerate() {
                if v > th * noise {
                    above[k] += 1;
                }
            }
        }
        bins += frame.cube.len();
        for (p, &l) in frame.lidar_xyz.iter().zip(&frame.lidar_label) {
            if let Some(b) = bin_of(&sensor, *p) {
                let peak = local_peak(&sensor, &frame.cube, b) as f64 / meta.cube.noise_power;
                let db = 10.0 * peak.max(1e-12).log10();
                snr[l as usize].push(db);
                let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
                if let Some(k) = BANDS.iter().position(|&(lo, hi)| r >= lo && r < hi) {
                    snr_band[l as usize * BANDS.len() + k].push(db);
                }
            }
        }
        let gt_grid = super::nn::PointGrid::new(&frame.lidar_xyz, 1.0);
        for (flat, &v) in frame.cube.iter().enumerate() {
            if v > 100.0 * noise {
                let (r, e, a) = sensor.unflatten(flat);
                strong += 1;
                if !gt_grid.any_within(sensor.bin_centre_xyz(r, e, a)) {
                    strong_off += 1;
                }
            }
        }
        let det = detection_points(&sensor, &frame.cfar_flat);
        for s in scores.iter_mut() {
            s.counts.add(&Counts::of(&det, &frame.lidar_xyz, s.tau_m));
        }
    }
    let n = rep.frames_ok.max(1) as f64;
    rep.points_per_frame = points as f64 / n;
    rep.cfar_per_frame = dets as f64 / n;
    if stats {
        rep.noise_floor_estimate_db = floor_db / n;
        rep.bins_above_db = above.map(|a| a as f64 / bins.max(1) as f64);
        rep.snr_db = (1..5).map(|c| (CLASS_NAMES[c].to_string(), Quantiles::of(&mut snr[c]))).collect();
        let names = ["4-15 m", "15-25 m", "25-40 m"];
        for c in 1..5 {
            for (k, name) in names.iter().enumerate() {
                let q = Quantiles::of(&mut snr_band[c * BANDS.len() + k]);
                rep.snr_db_by_range.push((CLASS_NAMES[c].to_string(), name.to_string(), q));
            }
        }
        rep.strong_bins_off_gt = strong_off as f64 / strong.max(1) as f64;
        for s in scores.iter_mut() {
            s.precision = s.counts.precision();
            s.recall_paper = s.counts.recall_paper();
            s.recall = s.counts.recall();
        }
        rep.cfar = scores;
    }
    Ok(rep)
}

/// The first cube value that is not a finite non-negative power, naming
/// the tensor and its flat index.
pub(crate) fn cube_value_error(f: &FrameData) -> Option<String> {
    let i = f.cube.iter().position(|v| !(v.is_finite() && *v >= 0.0))?;
    Some(format!("tensor `cube` holds {} at flat index {i}, not a finite non-negative power", f.cube[i]))
}

/// The cube's shape when it is not the sensor's.
pub(crate) fn shape_error(f: &FrameData, sensor: &SensorGeometry) -> Option<String> {
    (f.shape != sensor.shape()).then(|| format!("cube shape {:?}, expected {:?}", f.shape, sensor.shape()))
}

/// Per-frame structural checks.
pub(crate) fn frame_errors(
    f: &FrameData,
    sensor: &SensorGeometry,
    fov: &semradiff_runtime::radar::sensor::Fov,
) -> Vec<String> {
    let mut e = Vec::new();
    if let Some(bad) = shape_error(f, sensor) {
        e.push(bad);
        return e;
    }
    e.extend(cube_value_error(f));
    if let Some(i) = f.lidar_label.iter().position(|&l| !(1..=4).contains(&l)) {
        e.push(format!("lidar_label[{i}] = {} is not a class 1..=4", f.lidar_label[i]));
    }
    let outside = f.lidar_xyz.iter().filter(|p| !fov.contains(**p)).count();
    if outside > 0 {
        e.push(format!("{outside} LiDAR points outside the sensor FOV"));
    }
    if f.lidar_xyz.iter().flatten().any(|v| !v.is_finite()) {
        e.push("non-finite LiDAR coordinate".into());
    }
    if let Some(i) = f.cfar_flat.iter().position(|&x| x as usize >= sensor.bins()) {
        e.push(format!("cfar_flat[{i}] = {} beyond the cube", f.cfar_flat[i]));
    }
    if f.cfar_flat.windows(2).any(|w| w[0] >= w[1]) {
        e.push("cfar_flat is not strictly ascending".into());
    }
    if let Some(i) = f.cfar_power.iter().position(|v| !(v.is_finite() && *v >= 0.0)) {
        e.push(format!("cfar_power[{i}] = {} is not a finite non-negative power", f.cfar_power[i]));
    }
    e
}

/// Human-readable summary.
pub fn format_report(rep: &Report, dir: &Path) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{}: {} frames ({} ok), cube {}x{}x{}",
        dir.display(),
        rep.frames,
        rep.frames_ok,
        rep.shape[0],
        rep.shape[1],
        rep.shape[2]
    );
    let total: usize = rep.points_per_class.iter().sum();
    let _ = write!(s, "lidar points: {total} ({:.0} per frame);", rep.points_per_frame);
    for (c, name) in CLASS_NAMES.iter().enumerate().skip(1) {
        let pct = 100.0 * rep.points_per_class[c] as f64 / total.max(1) as f64;
        let _ = write!(s, " {name} {} ({pct:.1}%)", rep.points_per_class[c]);
    }
    let _ = writeln!(s);
    if !rep.snr_db.is_empty() {
        let _ = writeln!(
            s,
            "cube: noise floor (median / ln 2) {:+.2} dB re declared {}; bins above 10/20/30 dB SNR: {:.2}% / {:.3}% / {:.4}%",
            rep.noise_floor_estimate_db,
            rep.noise_power,
            100.0 * rep.bins_above_db[0],
            100.0 * rep.bins_above_db[1],
            100.0 * rep.bins_above_db[2]
        );
        let _ = writeln!(s, "SNR at GT points (dB, peak of the 3x3x3 bins around each point): p10 / median / p90 (n)");
        for (name, q) in &rep.snr_db {
            let _ = writeln!(s, "  {name:<6} {:6.1} / {:6.1} / {:6.1}  ({})", q.p10, q.p50, q.p90, q.n);
        }
        let _ = write!(s, "SNR median by range 4-15 / 15-25 / 25-40 m:");
        for chunk in rep.snr_db_by_range.chunks(3) {
            let m: Vec<String> =
                chunk.iter().map(|(_, _, q)| if q.n > 0 { format!("{:.1}", q.p50) } else { "-".into() }).collect();
            let _ = write!(s, "  {} {}", chunk[0].0, m.join(" / "));
        }
        let _ = writeln!(s);
        let _ =
            writeln!(s, "bins > 20 dB SNR farther than 1 m from any GT point: {:.1}%", 100.0 * rep.strong_bins_off_gt);
        let _ = writeln!(s, "CFAR: {:.0} detections per frame", rep.cfar_per_frame);
        for c in &rep.cfar {
            let _ = writeln!(
                s,
                "  tau {:.2} m: precision {:.2}%, recall (paper, TP/(TP+FN)) {:.2}%, recall (GT covered) {:.2}%  [TP {} FP {} FN {}]",
                c.tau_m,
                100.0 * c.precision,
                100.0 * c.recall_paper,
                100.0 * c.recall,
                c.counts.tp,
                c.counts.fp,
                c.counts.fn_
            );
        }
    }
    if rep.errors.is_empty() {
        let _ = writeln!(s, "OK");
    } else {
        let _ = writeln!(s, "{} problem(s):", rep.errors.len());
        for e in rep.errors.iter().take(50) {
            let _ = writeln!(s, "  {e}");
        }
    }
    s
}
