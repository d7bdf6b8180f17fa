//! FMCW imaging-radar model: scatterers from the scene, then the spherical
//! power cube by per-range-bin array synthesis and a windowed, zero-padded
//! 2-D angle FFT.
//!
//! # Signal model
//!
//! Every visible scatterer `s` (range `r`, elevation `el`, azimuth `az`,
//! radar cross-section `sigma` m^2) contributes, at cube range bin `i`
//! (centre `R_i`) and virtual element `(m, n)` (row = elevation, column =
//! azimuth, pitch `d` wavelengths),
//!
//! ```text
//! x_i[m][n] += A_s H((r - R_i) / dR) exp(+j 2 pi (u_el m + u_az n))
//! u_el = d sin(el),  u_az = d cos(el) sin(az)          (as runtime::radar::fft)
//! |A_s|^2 = P_ref * sigma * G(el, az) * T * (10 m / r)^4,  arg A_s = phase
//! ```
//!
//! * `H` is the range response of a Hann-windowed range FFT with unit
//!   coherent gain, `H(x) = sinc(x) / (1 - x^2)` (the large-N limit of the
//!   DTFT of a Hann window; peak 1, first sidelobe -31.5 dB), evaluated
//!   `range_kernel_bins` resolution cells each side; `dR = c / 2B` is the
//!   range resolution (by default the cube's range bin width, so the cube
//!   samples the range spectrum once per resolution cell, like an unpadded
//!   range FFT).
//! * `P_ref` is the cube power of a 1 m^2 target at 10 m on boresight, on an
//!   FFT bin: `snr_ref_db` above the mean noise power.
//! * `G = (cos el cos az)^element_exponent`: two-way element pattern.
//! * `T`: two-way foliage transmission along the path (occlusion => 0).
//! * The phase is `2 k r` (k = 2 pi / lambda) for coherent (specular) parts and
//!   additionally uniform random for diffuse (rough-surface) parts.
//!
//! Receiver noise: complex Gaussian per element and range bin, of variance
//! `noise_power / (sum w_el^2 sum w_az^2)` so the cube's mean noise power is
//! `noise_power` (the cube is exponential-distributed there). Across range,
//! the noise is the Hann-windowed spectrum of white noise,
//! `n_i = (W_i / 2 - W_{i-1} / 4 - W_{i+1} / 4) / sqrt(0.375)`, so neighbouring
//! range bins are correlated as after a real windowed range FFT.
//!
//! Angle processing is exactly `runtime::radar::fft`'s: unit-sum Hann
//! windows on rows and columns, zero padding to `angle_fft_el x angle_fft_az`,
//! forward FFTs (elevation first), power `|X|^2` at the nearest FFT bin of
//! every cube bin centre (ties upwards). So a point target on an FFT bin
//! gives exactly `|A_s|^2 H^2` at its cube bin.
//!
//! # Scatterers
//!
//! * Diffuse surfaces (terrain, crop rows, trunks, canopies, bushes, rocks):
//!   one scatterer per ray of a jittered grid (`ray_step_deg`) over the FOV
//!   plus `cast_margin_deg` (targets outside the FOV leak in through
//!   sidelobes), at its first hit; foliage is partly transparent (the ray goes
//!   on, attenuated by `foliage_two_way`). `sigma = gamma cos^(n-1)(theta_inc)
//!   r^2 dOmega` (a `gamma cos^n` clutter law over the ray's footprint).
//! * Thin cylinders (poles, cross-arms, conductors, guy wires) are too thin
//!   for the ray grid: they are cut into `segment_m` pieces, each with a
//!   physical-optics specular part (`sqrt(sigma) = l sqrt(2 pi a cos psi /
//!   lambda) sinc(k l sin psi)`, psi = angle off broadside; summed coherently
//!   over pieces this gives the cylinder's specular flash and its Fresnel-zone
//!   length) and a diffuse part (`gamma 2 a l cos psi`, random phase: surface
//!   roughness, conductor stranding). Each piece's visibility comes from a ray
//!   cast to it.
//! * A pole standing on the ground forms a dihedral with it: one coherent
//!   scatterer at the foot, `sigma = gamma_g^2 2 pi a (h_c cos delta)^2 / lambda`
//!   (delta = depression angle, h_c = coherent height).
//! * Optional ground-bounce ghost (`multipath_gamma > 0`): every thin-cylinder
//!   piece gets a mirror image below the local ground plane with amplitude
//!   `multipath_gamma^2` (the double bounce).

use super::cast::{Hit, View, ViewKind};
use super::geom::{self, dot, norm, normalize, spherical, sub, V3};
use super::rng::Rng;
use super::scene::{Material, Scene};
use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};
use semradiff_runtime::radar::{Pose, SensorGeometry};
use std::f64::consts::{PI, TAU};
use std::sync::Arc;

/// Speed of light, m/s.
pub const C: f64 = 299_792_458.0;

/// Backscatter law of one material: `sigma0 = gamma cos^n(theta_inc)`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Backscatter {
    /// gamma, linear.
    pub gamma: f64,
    /// n.
    pub exponent: f64,
}

/// Backscatter of every material.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Materials {
    /// Soil.
    pub soil: Backscatter,
    /// Crop rows.
    pub crop: Backscatter,
    /// Canopies and bushes.
    pub foliage: Backscatter,
    /// Trunks.
    pub bark: Backscatter,
    /// Rocks.
    pub rock: Backscatter,
    /// Diffuse gamma of pole surfaces (per projected area).
    pub pole_gamma: f64,
    /// Diffuse gamma of conductors (stranding), per projected area.
    pub wire_gamma: f64,
}

impl Default for Materials {
    fn default() -> Self {
        let b = |db: f64, exponent: f64| Backscatter { gamma: 10f64.powf(db / 10.0), exponent };
        Materials {
            soil: b(-12.0, 2.0),
            crop: b(-9.0, 1.0),
            foliage: b(-8.0, 1.0),
            bark: b(-6.0, 1.5),
            rock: b(-5.0, 1.5),
            pole_gamma: 10f64.powf(-5.0 / 10.0),
            wire_gamma: 10f64.powf(-8.0 / 10.0),
        }
    }
}

impl Materials {
    fn of(&self, m: Material) -> Backscatter {
        match m {
            Material::Soil => self.soil,
            Material::Crop => self.crop,
            Material::Foliage => self.foliage,
            Material::Bark => self.bark,
            Material::Rock => self.rock,
            Material::Pole => Backscatter { gamma: self.pole_gamma, exponent: 1.0 },
            Material::Wire => Backscatter { gamma: self.wire_gamma, exponent: 1.0 },
        }
    }
}

/// The radar: array, processing and scattering parameters.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RadarModel {
    /// Carrier frequency, Hz.
    pub carrier_hz: f64,
    /// Virtual-array rows (elevation).
    pub rows: usize,
    /// Virtual-array columns (azimuth).
    pub cols: usize,
    /// Element pitch, wavelengths (both axes).
    pub spacing_wavelengths: f64,
    /// Zero-padded elevation FFT length.
    pub angle_fft_el: usize,
    /// Zero-padded azimuth FFT length.
    pub angle_fft_az: usize,
    /// Range resolution c / 2B, metres.
    pub range_resolution_m: f64,
    /// Range response evaluated this many resolution cells each side.
    pub range_kernel_bins: usize,
    /// Cube SNR of a 1 m^2 target at 10 m on boresight, dB.
    pub snr_ref_db: f64,
    /// Mean noise power in the cube (linear).
    pub noise_power: f64,
    /// Receiver noise on/off.
    pub noise: bool,
    /// Two-way element pattern exponent: `(cos el cos az)^q`.
    pub element_exponent: f64,
    /// Angular step of the diffuse-scatterer ray grid, degrees.
    pub ray_step_deg: f64,
    /// Ray grid extends this far beyond the FOV, degrees.
    pub cast_margin_deg: f64,
    /// Two-way power transmission per foliage crossing.
    pub foliage_two_way: f64,
    /// Ground reflection amplitude of the mirror ghost (0 = off).
    pub multipath_gamma: f64,
    /// Ground reflection amplitude of the pole-ground dihedral.
    pub dihedral_gamma: f64,
    /// Coherent height of the pole-ground dihedral, metres.
    pub dihedral_height_m: f64,
    /// Piece length of thin cylinders, metres.
    pub segment_m: f64,
    /// Backscatter laws.
    pub materials: Materials,
}

impl RadarModel {
    /// The default model for `sensor`: 77 GHz, 16 x 24 virtual array
    /// (elevation x azimuth) at lambda/2, Hann windows, range resolution =
    /// cube range bin width, angle FFTs fine enough for the cube's angle bins.
    /// The aperture is calibrated so the CA-CFAR baseline lands near the
    /// paper's measured precision / recall at 0.5 m (docs/realism.md); the
    /// issue's smaller example aperture is `rows: 8, cols: 12`.
    pub fn for_sensor(sensor: &SensorGeometry) -> RadarModel {
        let pow2_at_least = |x: f64| (x.ceil() as usize).next_power_of_two().max(16);
        let step = |a: &semradiff_runtime::radar::AngleAxis| {
            let span = (a.max_deg - a.min_deg) as f64 / a.bins as f64;
            (span.to_radians() * 0.5 * (a.max_deg.abs().max(a.min_deg.abs()) as f64).to_radians().cos()).max(1e-4)
        };
        let bin_width = (sensor.range.max_m - sensor.range.min_m) as f64 / sensor.range.bins as f64;
        RadarModel {
            carrier_hz: 77e9,
            rows: 16,
            cols: 24,
            spacing_wavelengths: 0.5,
            // At least ~1.5 FFT bins per cube bin (in sine space at the FOV edge).
            angle_fft_el: pow2_at_least(1.5 / step(&sensor.elevation)).min(1024),
            angle_fft_az: pow2_at_least(1.5 / step(&sensor.azimuth)).min(2048),
            range_resolution_m: bin_width,
            range_kernel_bins: 8,
            snr_ref_db: 45.0,
            noise_power: 1.0,
            noise: true,
            element_exponent: 2.0,
            ray_step_deg: if sensor.bins() > 1_000_000 { 0.25 } else { 0.5 },
            cast_margin_deg: 10.0,
            foliage_two_way: 10f64.powf(-8.0 / 10.0),
            multipath_gamma: 0.3,
            dihedral_gamma: 0.3,
            dihedral_height_m: 0.3,
            segment_m: 0.05,
            materials: Materials::default(),
        }
    }

    /// Wavelength, metres.
    pub fn wavelength(&self) -> f64 {
        C / self.carrier_hz
    }

    /// Swept bandwidth c / (2 dR), Hz.
    pub fn bandwidth_hz(&self) -> f64 {
        C / (2.0 * self.range_resolution_m)
    }

    /// Cube power of a 1 m^2 target at 10 m on boresight (linear).
    pub fn p_ref(&self) -> f64 {
        10f64.powf(self.snr_ref_db / 10.0) * self.noise_power
    }

    /// Two-way element pattern at `(el, az)`.
    pub fn element_gain(&self, el: f64, az: f64) -> f64 {
        (el.cos() * az.cos()).max(0.0).powf(self.element_exponent)
    }

    /// Unit-sum Hann window (MATLAB `hanning`, as `runtime::radar::fft::Window::Hann`).
    pub fn window(len: usize) -> Vec<f64> {
        let w: Vec<f64> = (0..len).map(|n| 0.5 - 0.5 * (TAU * (n + 1) as f64 / (len + 1) as f64).cos()).collect();
        let s: f64 = w.iter().sum();
        w.into_iter().map(|v| v / s).collect()
    }

    /// The peak cube power of a scatterer of `sigma` m^2 at range `r`, angles
    /// `(el, az)`, on the FFT grid and on a range bin centre.
    pub fn peak_power(&self, sigma: f64, r: f64, el: f64, az: f64) -> f64 {
        self.p_ref() * sigma * self.element_gain(el, az) * (10.0 / r).powi(4)
    }
}

/// Hann range response with unit peak: `sinc(x) / (1 - x^2)`.
#[inline]
pub fn range_response(x: f64) -> f64 {
    let ax = x.abs();
    if ax < 1e-9 {
        return 1.0;
    }
    let d = 1.0 - x * x;
    if d.abs() < 1e-9 {
        return 0.5;
    }
    (PI * x).sin() / (PI * x) / d
}

#[inline]
fn sinc(x: f64) -> f64 {
    if x.abs() < 1e-12 {
        1.0
    } else {
        x.sin() / x
    }
}

/// One point scatterer in the radar frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scatterer {
    /// Range, metres.
    pub r: f64,
    /// Elevation, radians.
    pub el: f64,
    /// Azimuth, radians.
    pub az: f64,
    /// Complex amplitude (sqrt of cube power at the peak), phase included.
    pub amp: [f32; 2],
    /// Class of the surface it belongs to (0 for multipath ghosts).
    pub class: u8,
}

/// Builds a scatterer of power `power` (before range / angle responses).
fn scatterer(local: V3, power: f64, phase: f64, class: u8) -> Scatterer {
    let (r, el, az) = spherical(local);
    let a = power.max(0.0).sqrt();
    Scatterer { r, el, az, amp: [(a * phase.cos()) as f32, (a * phase.sin()) as f32], class }
}

/// Every scatterer the radar sees from `pose` (`world_from_radar`).
pub fn scatterers(
    scene: &Scene,
    pose: &Pose,
    sensor: &SensorGeometry,
    model: &RadarModel,
    frame_seed: u64,
    threads: usize,
) -> Vec<Scatterer> {
    let margin = model.cast_margin_deg.to_radians();
    let el_lo = (sensor.elevation.min_deg as f64).to_radians() - margin;
    let el_hi = (sensor.elevation.max_deg as f64).to_radians() + margin;
    let az_lo = (sensor.azimuth.min_deg as f64).to_radians() - margin;
    let az_hi = (sensor.azimuth.max_deg as f64).to_radians() + margin;
    let (el_lo, el_hi) = (el_lo.max(-1.5), el_hi.min(1.5));
    let gate_lo = sensor.range.min_m as f64 - model.range_kernel_bins as f64 * model.range_resolution_m;
    let gate_hi = sensor.range.max_m as f64 + model.range_kernel_bins as f64 * model.range_resolution_m;
    let view = View::new(
        scene,
        pose,
        gate_hi + 1.0,
        el_lo.abs().max(el_hi.abs()),
        az_lo.abs().max(az_hi.abs()),
        ViewKind { analytic: false, wires: false },
    );
    let k = TAU / model.wavelength();
    let step = model.ray_step_deg.to_radians();
    let n_el = ((el_hi - el_lo) / step).ceil() as usize;
    let n_az = ((az_hi - az_lo) / step).ceil() as usize;
    let p_ref = model.p_ref();

    // 1. Diffuse surfaces: one jittered ray per grid cell, rows split between threads.
    let threads = threads.max(1);
    let mut per_row: Vec<Vec<Scatterer>> = vec![Vec::new(); n_el];
    let rows_per = n_el.div_ceil(threads);
    std::thread::scope(|scope| {
        for (chunk, rows) in per_row.chunks_mut(rows_per.max(1)).enumerate() {
            let view = &view;
            scope.spawn(move || {
                let mut hits: Vec<Hit> = Vec::new();
                for (k_row, out) in rows.iter_mut().enumerate() {
                    let j = chunk * rows_per + k_row;
                    for i in 0..n_az {
                        let mut rng = Rng::stream(frame_seed, b"ray", (j * n_az + i) as u64);
                        let el = el_lo + (j as f64 + rng.uniform()) * step;
                        let az = az_lo + (i as f64 + rng.uniform()) * step;
                        if el > el_hi || az > az_hi {
                            continue;
                        }
                        hits.clear();
                        view.radar_hits(el, az, &mut hits);
                        let d_omega = step * step * el.cos();
                        let dir = geom::direction(el, az);
                        let d_world = view.world_dir(dir);
                        let gain = model.element_gain(el, az);
                        let mut trans = 1.0;
                        for h in &hits {
                            if h.t >= gate_lo && h.t <= gate_hi {
                                let law = model.materials.of(h.material);
                                let cos_i = (-dot(h.normal, d_world)).clamp(0.05, 1.0);
                                let sigma = law.gamma * cos_i.powf(law.exponent - 1.0) * h.t * h.t * d_omega;
                                let power = p_ref * sigma * gain * trans * (10.0 / h.t).powi(4);
                                let phase = rng.range(0.0, TAU) + (2.0 * k * h.t) % TAU;
                                out.push(scatterer(geom::scale(dir, h.t), power, phase, h.class));
                            }
                            if h.material.radar_transparent() {
                                trans *= model.foliage_two_way;
                            }
                        }
                    }
                }
            });
        }
    });
    let mut out: Vec<Scatterer> = per_row.into_iter().flatten().collect();

    // 2. Thin cylinders: poles (+ foot dihedral), cross-arms, conductors, guy wires.
    let mut rng = Rng::stream(frame_seed, b"thin", 0);
    let in_gate = |local: V3| {
        let (r, el, az) = spherical(local);
        r >= gate_lo && r <= gate_hi && el >= el_lo && el <= el_hi && az >= az_lo && az <= az_hi
    };
    let o = pose.translation;
    let lambda = model.wavelength();
    let thin = |a: V3, b: V3, radius: f64, gamma: f64, class: u8, out: &mut Vec<Scatterer>, rng: &mut Rng| {
        let len = norm(sub(b, a));
        if len < 1e-9 {
            return;
        }
        let axis = geom::scale(sub(b, a), 1.0 / len);
        let n = (len / model.segment_m).ceil().max(1.0) as usize;
        let l = len / n as f64;
        for s in 0..n {
            let c = geom::axpy(a, (s as f64 + 0.5) * l, axis);
            let los = sub(c, o);
            let dist = norm(los);
            if dist < 0.5 {
                continue;
            }
            let lhat = geom::scale(los, 1.0 / dist);
            let sin_psi = dot(lhat, axis).clamp(-1.0, 1.0);
            let cos_psi = (1.0 - sin_psi * sin_psi).sqrt();
            // Surface point facing the radar.
            let radial = normalize(geom::axpy(los, -dot(los, axis), axis));
            let p = geom::axpy(c, -radius, radial);
            let local = view.to_local(p);
            if !in_gate(local) {
                // Draw anyway so the random stream does not depend on visibility.
                rng.uniform();
                continue;
            }
            let random_phase = rng.range(0.0, TAU);
            let t = view.transmission(p, model.foliage_two_way, None);
            if t <= 0.0 {
                continue;
            }
            let (r, el, az) = spherical(local);
            let scale = p_ref * model.element_gain(el, az) * t * (10.0 / r).powi(4);
            let spec = l * (TAU * radius * cos_psi / lambda).sqrt() * sinc(k * l * sin_psi);
            let diffuse = (gamma * 2.0 * radius * l * cos_psi).sqrt();
            let ph = (2.0 * k * r) % TAU;
            let re = spec * ph.cos() + diffuse * (ph + random_phase).cos();
            let im = spec * ph.sin() + diffuse * (ph + random_phase).sin();
            let amp = (scale.sqrt() * re, scale.sqrt() * im);
            let power = amp.0 * amp.0 + amp.1 * amp.1;
            let phase = amp.1.atan2(amp.0);
            out.push(scatterer(local, power, phase, class));
            if model.multipath_gamma > 0.0 {
                let g = scene.terrain.height(p[0], p[1]);
                let mirror = [p[0], p[1], 2.0 * g - p[2]];
                let ml = view.to_local(mirror);
                if in_gate(ml) {
                    let (mr, mel, maz) = spherical(ml);
                    let m_scale = model.element_gain(mel, maz) / model.element_gain(el, az).max(1e-12)
                        * (r / mr).powi(4)
                        * model.multipath_gamma.powi(4);
                    let m_phase = phase + 2.0 * k * (mr - r);
                    out.push(scatterer(ml, power * m_scale, m_phase % TAU, 0));
                }
            }
        }
    };
    let reach = gate_hi + 12.0;
    for pole in &scene.poles {
        let horizontal = (pole.base[0] - o[0]).hypot(pole.base[1] - o[1]);
        if horizontal > reach {
            continue;
        }
        let top = [pole.base[0], pole.base[1], pole.base[2] + pole.height];
        thin(pole.base, top, pole.radius, model.materials.pole_gamma, super::scene::POLE, &mut out, &mut rng);
        let (a, b, ar) = pole.crossarm;
        thin(a, b, ar, model.materials.pole_gamma, super::scene::POLE, &mut out, &mut rng);
        // Pole-ground dihedral at the foot, on the radar side.
        let toward = normalize([o[0] - pole.base[0], o[1] - pole.base[1], 0.0]);
        let foot =
            [pole.base[0] + toward[0] * pole.radius, pole.base[1] + toward[1] * pole.radius, pole.base[2] + 0.05];
        let local = view.to_local(foot);
        if in_gate(local) {
            let t = view.transmission(foot, model.foliage_two_way, None);
            if t > 0.0 {
                let (r, el, az) = spherical(local);
                let depression = ((o[2] - foot[2]) / r).clamp(-1.0, 1.0).asin();
                let hc = model.dihedral_height_m * depression.cos();
                let sigma = model.dihedral_gamma.powi(2) * TAU * pole.radius * hc * hc / lambda;
                let power = p_ref * sigma * model.element_gain(el, az) * t * (10.0 / r).powi(4);
                out.push(scatterer(local, power, (2.0 * k * r) % TAU, super::scene::POLE));
            }
        }
    }
    for wire in &scene.wires {
        let near = wire.chunks.iter().any(|&(_, c, rad)| norm(sub(c, o)) - rad < reach);
        if !near {
            continue;
        }
        for w in wire.pts.windows(2) {
            let mid = geom::scale(geom::add(w[0], w[1]), 0.5);
            if norm(sub(mid, o)) > reach {
                continue;
            }
            thin(w[0], w[1], wire.radius, model.materials.wire_gamma, super::scene::WIRE, &mut out, &mut rng);
        }
    }
    out
}

/// Maps cube bins onto the zero-padded angle FFT (as `runtime::radar::fft`)
/// and synthesises cubes from scatterers.
pub struct CubeSynth {
    sensor: SensorGeometry,
    model: RadarModel,
    range_centres: Vec<f64>,
    bin_width: f64,
    w_rows: Vec<f32>,
    w_cols: Vec<f32>,
    el_slot: Vec<usize>,
    el_bins: Vec<usize>,
    az_index: Vec<usize>,
    el_plan: Arc<dyn Fft<f32>>,
    az_plan: Arc<dyn Fft<f32>>,
    noise_sigma: f64,
}

impl std::fmt::Debug for CubeSynth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CubeSynth").field("sensor", &self.sensor).field("model", &self.model).finish_non_exhaustive()
    }
}

/// Nearest integer, ties upwards (as the runtime front end).
fn nearest(x: f64) -> f64 {
    (x + 0.5).floor()
}

/// Raw FFT index of spatial frequency `u` cycles per element.
fn fft_index(u: f64, n: usize) -> anyhow::Result<usize> {
    if u.is_nan() || u.abs() > 0.5 {
        anyhow::bail!("a cube bin centre lies beyond the virtual array's unambiguous field of view");
    }
    let k = nearest(u * n as f64) as i64;
    Ok(k.rem_euclid(n as i64) as usize)
}

impl CubeSynth {
    /// Validates the geometry and the model and builds the bin maps and plans.
    pub fn new(sensor: &SensorGeometry, model: &RadarModel) -> anyhow::Result<Self> {
        sensor.validate().map_err(|e| anyhow::anyhow!("sensor: {e}"))?;
        anyhow::ensure!(model.rows >= 1 && model.cols >= 1, "the virtual array needs at least 1 x 1 elements");
        anyhow::ensure!(
            model.angle_fft_el >= model.rows && model.angle_fft_az >= model.cols,
            "angle FFTs must be at least as long as the array"
        );
        anyhow::ensure!(model.range_resolution_m > 0.0 && model.range_resolution_m.is_finite(), "bad range resolution");
        let d = model.spacing_wavelengths;
        let [nr, ne, na] = sensor.shape();
        let mut el_slot = Vec::with_capacity(ne);
        let mut el_bins: Vec<usize> = Vec::new();
        let mut az_index = Vec::with_capacity(ne * na);
        for e in 0..ne {
            let el = sensor.elevation.centre_rad(e);
            let k = fft_index(d * el.sin(), model.angle_fft_el)?;
            let slot = el_bins.iter().position(|&b| b == k).unwrap_or_else(|| {
                el_bins.push(k);
                el_bins.len() - 1
            });
            el_slot.push(slot);
            for a in 0..na {
                let az = sensor.azimuth.centre_rad(a);
                az_index.push(fft_index(d * el.cos() * az.sin(), model.angle_fft_az)?);
            }
        }
        let mut planner = FftPlanner::<f32>::new();
        let w_rows = RadarModel::window(model.rows);
        let w_cols = RadarModel::window(model.cols);
        let gain = w_rows.iter().map(|v| v * v).sum::<f64>() * w_cols.iter().map(|v| v * v).sum::<f64>();
        Ok(CubeSynth {
            sensor: *sensor,
            model: model.clone(),
            range_centres: (0..nr).map(|i| sensor.range.centre(i)).collect(),
            bin_width: (sensor.range.max_m - sensor.range.min_m) as f64 / nr as f64,
            w_rows: w_rows.iter().map(|&v| v as f32).collect(),
            w_cols: w_cols.iter().map(|&v| v as f32).collect(),
            el_slot,
            el_bins,
            az_index,
            el_plan: planner.plan_fft_forward(model.angle_fft_el),
            az_plan: planner.plan_fft_forward(model.angle_fft_az),
            noise_sigma: (model.noise_power / gain).sqrt(),
        })
    }

    /// The shifted angle FFT bins `(k_el, k_az)` (in `-N/2..N/2`) of cube bin `(e, a)`.
    pub fn angle_bins(&self, e: usize, a: usize) -> (isize, isize) {
        let shift = |raw: usize, n: usize| if raw >= n - n / 2 { raw as isize - n as isize } else { raw as isize };
        let na = self.sensor.azimuth.bins;
        (
            shift(self.el_bins[self.el_slot[e]], self.model.angle_fft_el),
            shift(self.az_index[e * na + a], self.model.angle_fft_az),
        )
    }

    /// Elevation and azimuth (radians) of a point target exactly on the FFT
    /// bin of cube bin `(e, a)`.
    pub fn on_grid_angles(&self, e: usize, a: usize) -> (f64, f64) {
        let (ke, ka) = self.angle_bins(e, a);
        let d = self.model.spacing_wavelengths;
        let el = (ke as f64 / self.model.angle_fft_el as f64 / d).asin();
        let az = (ka as f64 / self.model.angle_fft_az as f64 / d / el.cos()).asin();
        (el, az)
    }

    /// The model.
    pub fn model(&self) -> &RadarModel {
        &self.model
    }

    /// Writes the power cube (`[range][elevation][azimuth]`, `sensor.bins()`
    /// values) of `scatterers` plus receiver noise drawn from `noise_seed`
    /// (when the model has noise on). Bit-identical for any `threads`.
    pub fn synthesize(&self, scatterers: &[Scatterer], noise_seed: u64, threads: usize, cube: &mut [f32]) {
        let [nr, ne, na] = self.sensor.shape();
        assert_eq!(cube.len(), nr * ne * na, "cube length");
        let (rows, cols) = (self.model.rows, self.model.cols);
        let d = self.model.spacing_wavelengths;
        let kbins = self.model.range_kernel_bins as f64;
        let dr = self.model.range_resolution_m;
        let reach = (kbins * dr / self.bin_width).ceil() as isize + 1;
        let min_m = self.sensor.range.min_m as f64;

        // Bucket scatterers by nearest range bin (buckets -reach..nr+reach).
        let nb = nr + 2 * reach as usize;
        let bucket_of = |r: f64| ((r - min_m) / self.bin_width).floor() as isize + reach;
        let mut order: Vec<(usize, usize)> = scatterers
            .iter()
            .enumerate()
            .filter_map(|(i, s)| {
                let b = bucket_of(s.r);
                (b >= 0 && (b as usize) < nb && s.amp.iter().all(|v| v.is_finite())).then_some((b as usize, i))
            })
            .collect();
        order.sort_unstable();
        let mut starts = vec![0usize; nb + 1];
        for &(b, _) in &order {
            starts[b + 1] += 1;
        }
        for b in 0..nb {
            starts[b + 1] += starts[b];
        }
        // Steering phasors per scatterer (in bucket order): rows then cols.
        let stride = rows + cols;
        let mut phasors = vec![Complex32::new(0.0, 0.0); order.len() * stride];
        let prepared: Vec<(f64, Complex32)> = order
            .iter()
            .map(|&(_, i)| (scatterers[i].r, Complex32::new(scatterers[i].amp[0], scatterers[i].amp[1])))
            .collect();
        for (slot, &(_, i)) in phasors.chunks_exact_mut(stride).zip(&order) {
            let s = &scatterers[i];
            let u_el = d * s.el.sin();
            let u_az = d * s.el.cos() * s.az.sin();
            let (pe, pa) = slot.split_at_mut(rows);
            for (m, z) in pe.iter_mut().enumerate() {
                let c = TAU * ((u_el * m as f64).rem_euclid(1.0));
                *z = Complex32::new(c.cos() as f32, c.sin() as f32);
            }
            for (n, z) in pa.iter_mut().enumerate() {
                let c = TAU * ((u_az * n as f64).rem_euclid(1.0));
                *z = Complex32::new(c.cos() as f32, c.sin() as f32);
            }
        }

        let plane = ne * na;
        let threads = threads.clamp(1, nr.max(1));
        let mut groups: Vec<Vec<(usize, &mut [f32])>> = (0..threads).map(|_| Vec::new()).collect();
        for (i, p) in cube.chunks_exact_mut(plane).enumerate() {
            groups[i % threads].push((i, p));
        }
        let (phasors, prepared, starts) = (&phasors, &prepared, &starts);
        std::thread::scope(|scope| {
            for group in groups {
                scope.spawn(move || {
                    let mut work = Work::new(self);
                    for (i, out) in group {
                        // Buckets of range bins i - reach ..= i + reach.
                        let (lo, hi) = (i, (i + 2 * reach as usize).min(nb - 1));
                        work.snapshot.fill(Complex32::new(0.0, 0.0));
                        let centre = self.range_centres[i];
                        for j in starts[lo]..starts[hi + 1] {
                            let (r, amp) = prepared[j];
                            let x = (r - centre) / dr;
                            if x.abs() > kbins {
                                continue;
                            }
                            let c = amp * range_response(x) as f32;
                            let ph = &phasors[j * stride..(j + 1) * stride];
                            let (pe, pa) = ph.split_at(rows);
                            for (m, &e) in pe.iter().enumerate() {
                                let cm = c * e;
                                let row = &mut work.snapshot[m * cols..(m + 1) * cols];
                                for (z, &a) in row.iter_mut().zip(pa) {
                                    *z += cm * a;
                                }
                            }
                        }
                        if self.model.noise {
                            self.add_noise(noise_seed, i, &mut work.snapshot, &mut work.noise);
                        }
                        self.angle_fft(&mut work, out);
                    }
                });
            }
        });
    }

    /// Adds range-correlated receiver noise of range bin `i`.
    fn add_noise(&self, seed: u64, i: usize, snapshot: &mut [Complex32], tmp: &mut [[Complex32; 3]]) {
        let s = self.noise_sigma / 0.375f64.sqrt();
        for (k, off) in [-1isize, 0, 1].into_iter().enumerate() {
            let mut rng = Rng::stream(seed, b"noise", (i as isize + 1 + off) as u64);
            for v in tmp.iter_mut() {
                let (a, b) = rng.normal_pair();
                v[k] = Complex32::new(
                    (a * std::f64::consts::FRAC_1_SQRT_2) as f32,
                    (b * std::f64::consts::FRAC_1_SQRT_2) as f32,
                );
            }
        }
        for (z, w) in snapshot.iter_mut().zip(tmp.iter()) {
            *z += (w[1] * 0.5 - (w[0] + w[2]) * 0.25) * s as f32;
        }
    }

    fn angle_fft(&self, work: &mut Work, out: &mut [f32]) {
        let (rows, cols) = (self.model.rows, self.model.cols);
        let (n_el, n_az) = (self.model.angle_fft_el, self.model.angle_fft_az);
        let zero = Complex32::new(0.0, 0.0);
        for (n, column) in work.el_buf.chunks_exact_mut(n_el).enumerate() {
            let wc = self.w_cols[n];
            for (m, z) in column.iter_mut().enumerate() {
                *z = if m < rows { work.snapshot[m * cols + n] * (self.w_rows[m] * wc) } else { zero };
            }
        }
        self.el_plan.process_with_scratch(&mut work.el_buf, &mut work.scratch);
        for (row, &k) in work.az_buf.chunks_exact_mut(n_az).zip(&self.el_bins) {
            for (n, z) in row.iter_mut().enumerate() {
                *z = if n < cols { work.el_buf[n * n_el + k] } else { zero };
            }
        }
        self.az_plan.process_with_scratch(&mut work.az_buf, &mut work.scratch);
        let na = self.sensor.azimuth.bins;
        for (e, line) in out.chunks_exact_mut(na).enumerate() {
            let start = self.el_slot[e] * n_az;
            let spectrum = &work.az_buf[start..start + n_az];
            let idx = &self.az_index[e * na..(e + 1) * na];
            for (o, &k) in line.iter_mut().zip(idx) {
                *o = spectrum[k].norm_sqr();
            }
        }
    }
}

/// Per-thread buffers.
struct Work {
    snapshot: Vec<Complex32>,
    noise: Vec<[Complex32; 3]>,
    el_buf: Vec<Complex32>,
    az_buf: Vec<Complex32>,
    scratch: Vec<Complex32>,
}

impl Work {
    fn new(s: &CubeSynth) -> Work {
        let zero = Complex32::new(0.0, 0.0);
        let m = &s.model;
        let scratch = s.el_plan.get_inplace_scratch_len().max(s.az_plan.get_inplace_scratch_len());
        Work {
            snapshot: vec![zero; m.rows * m.cols],
            noise: vec![[zero; 3]; m.rows * m.cols],
            el_buf: vec![zero; m.cols * m.angle_fft_el],
            az_buf: vec![zero; s.el_bins.len() * m.angle_fft_az],
            scratch: vec![zero; scratch],
        }
    }
}
