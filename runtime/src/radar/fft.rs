//! FFT front end (feature `fft`, std only): raw FMCW ADC samples of one frame
//! -> power spherical cube on the bins of a [`SensorGeometry`].
//!
//! # ADC layout
//!
//! One frame is one chirp seen by every virtual channel: complex samples stored
//! as interleaved `f32` pairs `(re, im)`, shape `[samples][rows][cols]`
//! row-major (fast time outermost). The real part of fast-time sample `s` of the
//! element in virtual-array row `m`, column `n` is
//! `adc[2 * ((s * rows + m) * cols + n)]`, its imaginary part the next value;
//! `adc.len() == 2 * samples * rows * cols` ([`FrontEndConfig::adc_len`]).
//!
//! # Array geometry and sign conventions
//!
//! Radar frame: x forward, y left, z up (as in [`crate::radar::sensor`]). The
//! virtual array is a planar grid in the y-z plane: element `(m, n)` sits at
//! `y = n * spacing_az_wavelengths * lambda`, `z = m * spacing_el_wavelengths * lambda`,
//! so column index `n` grows towards +y (left) and row index `m` grows towards
//! +z (up). A point target at range `R`, elevation `el`, azimuth `az`
//! (positive azimuth = +y = left, positive elevation = +z = up) with complex
//! amplitude `a` produces exactly
//!
//! ```text
//! x[s][m][n] = a * exp(+j 2 pi (f s + u_el m + u_az n))
//! f    = R / (range_bin_m * range_fft)       cycles per fast-time sample
//! u_el = spacing_el_wavelengths * sin(el)           cycles per row
//! u_az = spacing_az_wavelengths * cos(el) sin(az)   cycles per column
//! ```
//!
//! ([`simulate_point_target`] synthesises this). So the beat tone has a
//! *positive* frequency that grows with range, and an element closer to the
//! target leads in phase. If your radar's data follow the opposite conventions:
//! conjugating every sample (negating `im`) flips all three signs at once;
//! reversing the column (row) order flips only the azimuth (elevation) sign.
//! Real-only ADCs may be fed with `im = 0`: the tone splits into `+f` and `-f`
//! halves (-6 dB) and the mirror image lands at range FFT bins above
//! `range_fft / 2`, so keep the cube's maximum range below half of
//! [`FrontEndConfig::unambiguous_range_m`].
//!
//! # Processing
//!
//! 1. Range: each of the `rows * cols` channels is multiplied by the fast-time
//!    window, zero padded to `range_fft` and transformed (forward DFT,
//!    `X[k] = sum_s x[s] exp(-j 2 pi k s / N)`), so a target at range `R` peaks at
//!    range FFT bin `R / range_bin_m`.
//! 2. Angle, for every range FFT bin the cube uses: the `rows x cols`
//!    snapshot is multiplied by the separable spatial window, zero padded to
//!    `angle_fft_el x angle_fft_az` and transformed in 2-D (elevation first,
//!    then azimuth, only for the elevation bins the cube uses).
//! 3. Power `|X|^2` at the mapped bins is written to the cube
//!    (`[range][elevation][azimuth]` row-major, see [`SensorGeometry`]).
//!
//! # Normalisation
//!
//! Every window is scaled to unit sum along its axis, so the cube holds
//! `|X|^2` with coherent gain 1: a point target of amplitude `a` exactly on an
//! FFT bin gives power `|a|^2` (a unit-amplitude target gives 1.0). Off the FFT
//! grid the value drops by the window's scalloping loss (Hann: 1.42 dB half a
//! resolution cell away, less with zero padding because the cube samples the
//! padded grid). Complex white noise of variance `sigma^2` per sample gives a
//! mean power of `sigma^2 * FftFrontEnd::noise_power_gain()`.
//!
//! # Mapping onto the cube's bins
//!
//! Nearest FFT bin, ties rounding upwards, tables built once in
//! [`FftFrontEnd::new`]:
//! - range bin `i` (centre `R_i = sensor.range.centre(i)`) takes range FFT bin
//!   `round(R_i / range_bin_m)`; a cube reaching beyond the unambiguous range
//!   `range_fft * range_bin_m` is [`Error::BadConfig`];
//! - elevation bin `e` (`el = sensor.elevation.centre_rad(e)`) takes the
//!   fftshifted bin `k_el = round(u_el * angle_fft_el)`, `k_el` in
//!   `-N/2..N/2` at spatial frequency `k / N` cycles per element;
//! - azimuth bin `a` of elevation row `e` takes `k_az = round(u_az * angle_fft_az)`
//!   with `u_az` from that row's elevation (the `cos(el)` above).
//!
//! Bin centres with `|u| > 1/2` (possible only for spacings above half a
//! wavelength) alias onto grating lobes and are [`Error::BadConfig`].
//!
//! # Determinism
//!
//! [`FftFrontEnd::process`] gives identical bits for identical input on one
//! machine. Across CPUs the bits may differ: rustfft selects SIMD kernels at
//! run time and builds its twiddle factors with the platform's `cos`/`sin`.

use std::fmt;
use std::sync::Arc;

use rustfft::num_complex::Complex32;
use rustfft::{Fft, FftPlanner};

use crate::error::{check_finite, Error, Result};
use crate::math;
use crate::radar::sensor::SensorGeometry;

/// Speed of light in vacuum, m/s.
pub const SPEED_OF_LIGHT_M_S: f64 = 299_792_458.0;

const ZERO: Complex32 = Complex32::new(0.0, 0.0);

/// Taper applied along each axis (fast time, rows, columns) before its FFT.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Window {
    /// Hann without zero end points (MATLAB `hanning`):
    /// `w[n] = 0.5 - 0.5 cos(2 pi (n + 1) / (N + 1))`, `n = 0..N`.
    /// First sidelobe about -31.5 dB.
    Hann,
    /// Rectangular (no taper); first sidelobe about -13.3 dB.
    Rect,
}

impl Window {
    /// Weight `n` of a `len`-point window before the unit-sum scaling.
    pub fn weight(self, n: usize, len: usize) -> f64 {
        match self {
            Window::Rect => 1.0,
            Window::Hann => {
                let t = (n + 1) as f64 / (len + 1) as f64;
                0.5 - 0.5 * math::f64::cos(2.0 * core::f64::consts::PI * t)
            }
        }
    }

    /// The `len` weights scaled to sum 1 (coherent gain 1).
    fn normalised(self, len: usize) -> Vec<f32> {
        let w: Vec<f64> = (0..len).map(|n| self.weight(n, len)).collect();
        let sum: f64 = w.iter().sum();
        w.iter().map(|v| (v / sum) as f32).collect()
    }
}

/// Shape of one ADC frame and the FFT sizes; see the module doc for the layout.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct FrontEndConfig {
    /// Fast-time ADC samples per chirp (>= 1).
    pub samples: usize,
    /// Virtual-array rows, elevation direction (>= 1).
    pub rows: usize,
    /// Virtual-array columns, azimuth direction (>= 1).
    pub cols: usize,
    /// Range FFT length (>= `samples`; zero padded; any length works).
    pub range_fft: usize,
    /// Elevation FFT length (>= `rows`; zero padded).
    pub angle_fft_el: usize,
    /// Azimuth FFT length (>= `cols`; zero padded).
    pub angle_fft_az: usize,
    /// Metres per range FFT bin: `c / (2 B) * samples / range_fft`, with `B` the
    /// bandwidth swept while sampling (see [`FrontEndConfig::range_bin_from_bandwidth`]).
    pub range_bin_m: f64,
    /// Row pitch of the virtual array, wavelengths (> 0; 0.5 typical).
    pub spacing_el_wavelengths: f64,
    /// Column pitch of the virtual array, wavelengths (> 0; 0.5 typical).
    pub spacing_az_wavelengths: f64,
    /// Taper used on all three axes.
    pub window: Window,
}

impl FrontEndConfig {
    /// Metres per range FFT bin, `c / (2 B) * samples / range_fft`, for a sampled
    /// sweep of `bandwidth_hz` hertz.
    pub fn range_bin_from_bandwidth(bandwidth_hz: f64, samples: usize, range_fft: usize) -> f64 {
        SPEED_OF_LIGHT_M_S / (2.0 * bandwidth_hz) * samples as f64 / range_fft as f64
    }

    /// Virtual channels `rows * cols`.
    pub fn channels(&self) -> usize {
        self.rows.saturating_mul(self.cols)
    }

    /// `f32` values in one ADC frame: `2 * samples * rows * cols`.
    pub fn adc_len(&self) -> usize {
        self.channels().saturating_mul(self.samples).saturating_mul(2)
    }

    /// Largest range the range FFT resolves without wrapping, metres:
    /// `range_fft * range_bin_m`.
    pub fn unambiguous_range_m(&self) -> f64 {
        self.range_fft as f64 * self.range_bin_m
    }

    /// Checks sizes (>= 1, FFT lengths >= inputs, buffers addressable) and that
    /// `range_bin_m` and the spacings are finite and positive.
    pub fn validate(&self) -> Result<()> {
        let dims = [(self.samples, "samples"), (self.rows, "rows"), (self.cols, "cols")];
        for (v, field) in dims {
            if v == 0 {
                return Err(bad(field, "must be at least 1"));
            }
        }
        if self.range_fft < self.samples {
            return Err(bad("range_fft", "must be >= samples"));
        }
        if self.angle_fft_el < self.rows {
            return Err(bad("angle_fft_el", "must be >= rows"));
        }
        if self.angle_fft_az < self.cols {
            return Err(bad("angle_fft_az", "must be >= cols"));
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.range_bin_m) {
            return Err(bad("range_bin_m", "must be finite and > 0"));
        }
        if !positive(self.spacing_el_wavelengths) {
            return Err(bad("spacing_el_wavelengths", "must be finite and > 0"));
        }
        if !positive(self.spacing_az_wavelengths) {
            return Err(bad("spacing_az_wavelengths", "must be finite and > 0"));
        }
        let sizes = [
            self.rows.checked_mul(self.cols).and_then(|c| c.checked_mul(self.samples)).and_then(|c| c.checked_mul(2)),
            self.rows.checked_mul(self.cols).and_then(|c| c.checked_mul(self.range_fft)),
            self.cols.checked_mul(self.angle_fft_el),
            self.angle_fft_el.checked_mul(self.angle_fft_az),
        ];
        if sizes.iter().any(|s| s.is_none_or(|n| n > isize::MAX as usize / 8)) {
            return Err(bad("FrontEndConfig", "buffer sizes overflow"));
        }
        Ok(())
    }
}

/// The FFT front end: plans, window tables, bin maps and work buffers, all made
/// once by [`FftFrontEnd::new`]; [`FftFrontEnd::process`] then never allocates.
pub struct FftFrontEnd {
    cfg: FrontEndConfig,
    /// Cube shape `[R, E, A]`.
    shape: [usize; 3],
    range_plan: Arc<dyn Fft<f32>>,
    el_plan: Arc<dyn Fft<f32>>,
    az_plan: Arc<dyn Fft<f32>>,
    /// Unit-sum windows: fast time (`samples`), rows, cols.
    w_fast: Vec<f32>,
    w_rows: Vec<f32>,
    w_cols: Vec<f32>,
    /// Cube range bin -> slot (index into `range_bins`), non-decreasing.
    range_slot: Vec<usize>,
    /// Range FFT bin of each slot.
    range_bins: Vec<usize>,
    /// Cube elevation bin -> slot (index into `el_bins`).
    el_slot: Vec<usize>,
    /// Raw (unshifted) elevation FFT index of each slot.
    el_bins: Vec<usize>,
    /// `[E][A]`: raw azimuth FFT index of each cube (elevation, azimuth) bin.
    az_index: Vec<usize>,
    /// `[channel][range_fft]` range spectra of all channels.
    fast: Vec<Complex32>,
    /// `[col][angle_fft_el]` elevation spectra of the current range bin.
    el_buf: Vec<Complex32>,
    /// `[elevation slot][angle_fft_az]` 2-D spectrum rows of the current range bin.
    az_buf: Vec<Complex32>,
    scratch: Vec<Complex32>,
}

impl fmt::Debug for FftFrontEnd {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("FftFrontEnd")
            .field("cfg", &self.cfg)
            .field("shape", &self.shape)
            .field("range_bins", &self.range_bins.len())
            .field("el_bins", &self.el_bins.len())
            .finish_non_exhaustive()
    }
}

impl FftFrontEnd {
    /// Validates `cfg` and `sensor`, plans the three FFTs, builds the bin maps
    /// (module doc, "Mapping") and allocates every work buffer
    /// (about `8 * rows * cols * range_fft` bytes for the range spectra).
    pub fn new(cfg: FrontEndConfig, sensor: &SensorGeometry) -> Result<Self> {
        cfg.validate()?;
        sensor.validate()?;
        if sensor.range.max_m as f64 > cfg.unambiguous_range_m() {
            return Err(bad(
                "sensor.range.max_m",
                "beyond the unambiguous range range_fft * range_bin_m of the range FFT",
            ));
        }
        let shape = sensor.shape();
        let [nr, ne, na] = shape;

        let mut range_slot = Vec::with_capacity(nr);
        let mut range_bins: Vec<usize> = Vec::new();
        for r in 0..nr {
            let k = nearest(sensor.range.centre(r) / cfg.range_bin_m);
            if !(k >= 0.0 && k < cfg.range_fft as f64) {
                return Err(bad(
                    "sensor.range.max_m",
                    "a range bin centre rounds to a bin beyond the range FFT's unambiguous range",
                ));
            }
            push_slot(&mut range_slot, &mut range_bins, k as usize);
        }

        let mut el_slot = Vec::with_capacity(ne);
        let mut el_bins: Vec<usize> = Vec::new();
        let mut az_index = Vec::with_capacity(ne * na);
        for e in 0..ne {
            let el = sensor.elevation.centre_rad(e);
            let (u_el, cos_el) = (cfg.spacing_el_wavelengths * math::f64::sin(el), math::f64::cos(el));
            let k = fft_index(u_el, cfg.angle_fft_el, "sensor.elevation")?;
            push_slot(&mut el_slot, &mut el_bins, k);
            for a in 0..na {
                let az = sensor.azimuth.centre_rad(a);
                let u_az = cfg.spacing_az_wavelengths * cos_el * math::f64::sin(az);
                az_index.push(fft_index(u_az, cfg.angle_fft_az, "sensor.azimuth")?);
            }
        }

        let mut planner = FftPlanner::<f32>::new();
        let range_plan = planner.plan_fft_forward(cfg.range_fft);
        let el_plan = planner.plan_fft_forward(cfg.angle_fft_el);
        let az_plan = planner.plan_fft_forward(cfg.angle_fft_az);
        let scratch_len = range_plan
            .get_inplace_scratch_len()
            .max(el_plan.get_inplace_scratch_len())
            .max(az_plan.get_inplace_scratch_len());

        Ok(FftFrontEnd {
            shape,
            w_fast: cfg.window.normalised(cfg.samples),
            w_rows: cfg.window.normalised(cfg.rows),
            w_cols: cfg.window.normalised(cfg.cols),
            fast: vec![ZERO; cfg.channels() * cfg.range_fft],
            el_buf: vec![ZERO; cfg.cols * cfg.angle_fft_el],
            az_buf: vec![ZERO; el_bins.len() * cfg.angle_fft_az],
            scratch: vec![ZERO; scratch_len],
            range_plan,
            el_plan,
            az_plan,
            range_slot,
            range_bins,
            el_slot,
            el_bins,
            az_index,
            cfg,
        })
    }

    /// The configuration this front end was built with.
    pub fn config(&self) -> &FrontEndConfig {
        &self.cfg
    }

    /// Cube shape `[R, E, A]` the front end writes.
    pub fn shape(&self) -> [usize; 3] {
        self.shape
    }

    /// The FFT bins feeding cube bin `(r, e, a)`: range FFT bin
    /// (`0..range_fft`), then the fftshifted elevation and azimuth bins
    /// (`-N/2..N/2`, spatial frequency `k / N` cycles per element).
    /// `None` when the index is outside the cube.
    pub fn fft_bin(&self, r: usize, e: usize, a: usize) -> Option<(usize, isize, isize)> {
        let [nr, ne, na] = self.shape;
        if r >= nr || e >= ne || a >= na {
            return None;
        }
        let range = self.range_bins[self.range_slot[r]];
        let el = shifted(self.el_bins[self.el_slot[e]], self.cfg.angle_fft_el);
        let az = shifted(self.az_index[e * na + a], self.cfg.angle_fft_az);
        Some((range, el, az))
    }

    /// Mean cube power per unit noise variance: complex white noise with
    /// `E|x|^2 = sigma^2` per sample gives mean power
    /// `sigma^2 * sum(w_fast^2) * sum(w_rows^2) * sum(w_cols^2)` (unit-sum windows).
    pub fn noise_power_gain(&self) -> f64 {
        let g = |w: &[f32]| w.iter().map(|v| *v as f64 * *v as f64).sum::<f64>();
        g(&self.w_fast) * g(&self.w_rows) * g(&self.w_cols)
    }

    /// Turns one ADC frame into a power cube.
    ///
    /// `adc`: `2 * samples * rows * cols` interleaved `(re, im)` values in the
    /// module doc's layout; `cube`: `sensor.bins()` linear powers written in
    /// `[range][elevation][azimuth]` order (normalised as in the module doc).
    /// Errors: [`Error::ShapeMismatch`] for wrong lengths, [`Error::BadValue`]
    /// for a non-finite ADC value (flat `f32` index) or, for absurdly large
    /// inputs (|x| > ~1e19), an overflowing power; the cube is then unspecified.
    /// Does not allocate.
    pub fn process(&mut self, adc: &[f32], cube: &mut [f32]) -> Result<()> {
        let expected = self.cfg.adc_len();
        if adc.len() != expected {
            return Err(Error::ShapeMismatch { what: "adc", expected, got: adc.len() });
        }
        let [nr, ne, na] = self.shape;
        if cube.len() != nr * ne * na {
            return Err(Error::ShapeMismatch { what: "cube", expected: nr * ne * na, got: cube.len() });
        }
        check_finite("adc", adc)?;

        self.range_stage(adc);
        let naz = self.cfg.angle_fft_az;
        let mut current = usize::MAX;
        for (r, plane) in cube.chunks_exact_mut(ne * na).enumerate() {
            let slot = self.range_slot[r];
            if slot != current {
                self.angle_stage(self.range_bins[slot]);
                current = slot;
            }
            let rows = plane.chunks_exact_mut(na).zip(self.az_index.chunks_exact(na));
            for (e, (out, idx)) in rows.enumerate() {
                let start = self.el_slot[e] * naz;
                let spectrum = &self.az_buf[start..start + naz];
                for (o, &k) in out.iter_mut().zip(idx) {
                    *o = spectrum[k].norm_sqr();
                }
            }
        }
        check_finite("cube", cube)
    }

    /// Windows, zero pads and range-transforms every channel into `fast`.
    fn range_stage(&mut self, adc: &[f32]) {
        let channels = self.cfg.channels();
        for (c, spectrum) in self.fast.chunks_exact_mut(self.cfg.range_fft).enumerate() {
            let (head, tail) = spectrum.split_at_mut(self.cfg.samples);
            for (s, (z, &w)) in head.iter_mut().zip(&self.w_fast).enumerate() {
                let i = 2 * (s * channels + c);
                *z = Complex32::new(adc[i] * w, adc[i + 1] * w);
            }
            tail.fill(ZERO);
        }
        self.range_plan.process_with_scratch(&mut self.fast, &mut self.scratch);
    }

    /// 2-D angle spectrum of range FFT bin `bin` into `az_buf` (used elevation rows only).
    fn angle_stage(&mut self, bin: usize) {
        let (rows, cols, n_fast) = (self.cfg.rows, self.cfg.cols, self.cfg.range_fft);
        let (n_el, n_az) = (self.cfg.angle_fft_el, self.cfg.angle_fft_az);
        for (n, column) in self.el_buf.chunks_exact_mut(n_el).enumerate() {
            let wc = self.w_cols[n];
            let (head, tail) = column.split_at_mut(rows);
            for (m, (z, &wr)) in head.iter_mut().zip(&self.w_rows).enumerate() {
                *z = self.fast[(m * cols + n) * n_fast + bin] * (wr * wc);
            }
            tail.fill(ZERO);
        }
        self.el_plan.process_with_scratch(&mut self.el_buf, &mut self.scratch);
        for (row, &k) in self.az_buf.chunks_exact_mut(n_az).zip(&self.el_bins) {
            let (head, tail) = row.split_at_mut(cols);
            for (n, z) in head.iter_mut().enumerate() {
                *z = self.el_buf[n * n_el + k];
            }
            tail.fill(ZERO);
        }
        self.az_plan.process_with_scratch(&mut self.az_buf, &mut self.scratch);
    }
}

/// Writes the ideal ADC frame of one point target (module doc, "Array
/// geometry"): `adc` (length [`FrontEndConfig::adc_len`]) is overwritten with
/// `amplitude * exp(+j 2 pi (f s + u_el m + u_az n))`, `f = range_m / (range_bin_m * range_fft)`,
/// `u_el = d_el sin(el_rad)`, `u_az = d_az cos(el_rad) sin(az_rad)`.
/// Range in metres, angles in radians, amplitude linear (power `amplitude^2`).
/// Errors: invalid `cfg` or non-finite arguments ([`Error::BadConfig`]),
/// wrong `adc` length ([`Error::ShapeMismatch`]).
pub fn simulate_point_target(
    cfg: &FrontEndConfig,
    range_m: f64,
    el_rad: f64,
    az_rad: f64,
    amplitude: f64,
    adc: &mut [f32],
) -> Result<()> {
    check_target(cfg, range_m, el_rad, az_rad, amplitude, adc)?;
    adc.fill(0.0);
    add_point_target(cfg, range_m, el_rad, az_rad, amplitude, adc)
}

/// Like [`simulate_point_target`] but adds the target to the samples already in
/// `adc` (superposition of several targets, noise, clutter).
pub fn add_point_target(
    cfg: &FrontEndConfig,
    range_m: f64,
    el_rad: f64,
    az_rad: f64,
    amplitude: f64,
    adc: &mut [f32],
) -> Result<()> {
    check_target(cfg, range_m, el_rad, az_rad, amplitude, adc)?;
    let f = range_m / (cfg.range_bin_m * cfg.range_fft as f64);
    let u_el = cfg.spacing_el_wavelengths * math::f64::sin(el_rad);
    let u_az = cfg.spacing_az_wavelengths * math::f64::cos(el_rad) * math::f64::sin(az_rad);
    let (rows, cols) = (cfg.rows, cfg.cols);
    for (i, z) in adc.chunks_exact_mut(2).enumerate() {
        let (n, m, s) = (i % cols, (i / cols) % rows, i / (cols * rows));
        // Cycles reduced to [0, 1) before scaling by 2 pi keeps the phase exact
        // for long chirps.
        let cycles = f * s as f64 + u_el * m as f64 + u_az * n as f64;
        let phase = 2.0 * core::f64::consts::PI * (cycles - math::f64::floor_div(cycles, 1.0));
        z[0] += (amplitude * math::f64::cos(phase)) as f32;
        z[1] += (amplitude * math::f64::sin(phase)) as f32;
    }
    Ok(())
}

fn check_target(cfg: &FrontEndConfig, range_m: f64, el: f64, az: f64, amplitude: f64, adc: &[f32]) -> Result<()> {
    cfg.validate()?;
    let args = [(range_m, "range_m"), (el, "el_rad"), (az, "az_rad"), (amplitude, "amplitude")];
    for (v, field) in args {
        if !v.is_finite() {
            return Err(bad(field, "must be finite"));
        }
    }
    if adc.len() != cfg.adc_len() {
        return Err(Error::ShapeMismatch { what: "adc", expected: cfg.adc_len(), got: adc.len() });
    }
    Ok(())
}

/// Nearest integer, ties upwards (`floor(x + 0.5)`).
fn nearest(x: f64) -> f64 {
    math::f64::floor_div(x + 0.5, 1.0)
}

/// Raw FFT index (`0..n`) of spatial frequency `u` cycles per element.
fn fft_index(u: f64, n: usize, field: &'static str) -> Result<usize> {
    if u.is_nan() || u.abs() > 0.5 {
        return Err(bad(
            field,
            "bin centre beyond the virtual array's unambiguous field of view (|spacing * sin| > 1/2)",
        ));
    }
    // |u n| <= n / 2, so the cast is exact.
    let k = nearest(u * n as f64) as i64;
    Ok(k.rem_euclid(n as i64) as usize)
}

/// fftshifted bin (`-n/2..n/2`) of raw FFT index `raw`.
fn shifted(raw: usize, n: usize) -> isize {
    if raw >= n - n / 2 {
        raw as isize - n as isize
    } else {
        raw as isize
    }
}

/// Appends `bin`'s slot to `slots`, reusing the slot of an equal bin.
fn push_slot(slots: &mut Vec<usize>, bins: &mut Vec<usize>, bin: usize) {
    let slot = match bins.iter().position(|&b| b == bin) {
        Some(slot) => slot,
        None => {
            bins.push(bin);
            bins.len() - 1
        }
    };
    slots.push(slot);
}

fn bad(field: &'static str, reason: &'static str) -> Error {
    Error::BadConfig { field, reason }
}

#[cfg(test)]
#[path = "fft_tests.rs"]
mod tests;
