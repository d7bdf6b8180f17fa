//! LiDAR-like ground truth: a 32-line vertically mounted scanner co-located
//! with the radar. Its lines are vertical fans at fixed azimuths across the
//! radar's azimuth FOV, each sampled every `el_step_deg` in elevation; every
//! beam returns its first hit (wires count when the beam footprint touches
//! them), with Gaussian range noise. Points outside the radar FOV are dropped.

use super::cast::{View, ViewKind};
use super::geom;
use super::rng::Rng;
use super::scene::Scene;
use semradiff_runtime::radar::{Pose, SensorGeometry};

/// Scanner parameters.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LidarModel {
    /// Vertical scan lines, spread uniformly over the FOV's azimuth span.
    pub lines: usize,
    /// Elevation step along a line, degrees.
    pub el_step_deg: f64,
    /// Full beam divergence, radians.
    pub divergence_rad: f64,
    /// Range noise, metres (1 sigma).
    pub range_noise_m: f64,
}

impl Default for LidarModel {
    fn default() -> Self {
        LidarModel { lines: 32, el_step_deg: 0.2, divergence_rad: 0.003, range_noise_m: 0.02 }
    }
}

/// One frame of ground truth: radar-frame points and their classes.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LidarFrame {
    /// Points, metres, radar frame.
    pub xyz: Vec<[f32; 3]>,
    /// Class per point (1..=4).
    pub label: Vec<u8>,
}

/// Scans `scene` from `pose` (`world_from_radar`).
pub fn scan(scene: &Scene, pose: &Pose, sensor: &SensorGeometry, model: &LidarModel, seed: u64) -> LidarFrame {
    let (az0, az1) = (sensor.azimuth.min_deg as f64, sensor.azimuth.max_deg as f64);
    let (el0, el1) = (sensor.elevation.min_deg as f64, sensor.elevation.max_deg as f64);
    let (r0, r1) = (sensor.range.min_m as f64, sensor.range.max_m as f64);
    let view = View::new(
        scene,
        pose,
        r1 + 1.0,
        el0.abs().max(el1.abs()).to_radians(),
        az0.abs().max(az1.abs()).to_radians(),
        ViewKind { analytic: true, wires: true },
    );
    let fov = sensor.fov();
    let n_el = ((el1 - el0) / model.el_step_deg).floor() as usize;
    let mut out = LidarFrame::default();
    for j in 0..model.lines {
        let az = (az0 + (j as f64 + 0.5) * (az1 - az0) / model.lines as f64).to_radians();
        let mut rng = Rng::stream(seed, b"lidar", j as u64);
        for k in 0..n_el {
            let el = (el0 + (k as f64 + 0.5) * model.el_step_deg).to_radians();
            let noise = model.range_noise_m * rng.normal();
            let Some(hit) = view.lidar_hit(el, az, model.divergence_rad) else { continue };
            let t = hit.t + noise;
            if !(r0..=r1).contains(&t) {
                continue;
            }
            let p = geom::scale(geom::direction(el, az), t);
            let p = [p[0] as f32, p[1] as f32, p[2] as f32];
            if fov.contains(p) {
                out.xyz.push(p);
                out.label.push(hit.class);
            }
        }
    }
    out
}
