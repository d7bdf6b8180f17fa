//! Tests of the FFT front end: point targets land on the expected bins with
//! the documented power, and bad configurations are typed errors.
// Test-only file: its parent declares it under `#[cfg(test)]`; this says so here too.
#![cfg(test)]

use super::*;
use crate::error::BadValue;
use crate::radar::sensor::{AngleAxis, BinSpacing, RangeAxis};

fn deg(x: f64) -> f32 {
    (x * 180.0 / core::f64::consts::PI) as f32
}

/// A cube whose bin centres lie on FFT bins: range every 4th range FFT bin,
/// elevation (at az = 0) and azimuth (at el = 0) every angle FFT bin.
fn aligned(window: Window) -> (FrontEndConfig, SensorGeometry) {
    let cfg = FrontEndConfig {
        samples: 64,
        rows: 8,
        cols: 16,
        range_fft: 256,
        angle_fft_el: 32,
        angle_fft_az: 64,
        range_bin_m: 0.25,
        spacing_el_wavelengths: 0.5,
        spacing_az_wavelengths: 0.5,
        window,
    };
    let el = deg(math::f64::asin(9.0 / 32.0));
    let az = deg(math::f64::asin(17.0 / 64.0));
    let sensor = SensorGeometry {
        range: RangeAxis { bins: 36, min_m: 4.0, max_m: 40.0 },
        elevation: AngleAxis { bins: 9, min_deg: -el, max_deg: el, spacing: BinSpacing::UniformSine },
        azimuth: AngleAxis { bins: 17, min_deg: -az, max_deg: az, spacing: BinSpacing::UniformSine },
    };
    (cfg, sensor)
}

fn argmax(v: &[f32]) -> usize {
    let mut best = 0;
    for (i, x) in v.iter().enumerate() {
        if *x > v[best] {
            best = i;
        }
    }
    best
}

fn run(cfg: &FrontEndConfig, sensor: &SensorGeometry, target: (f64, f64, f64, f64)) -> Vec<f32> {
    let mut fe = FftFrontEnd::new(*cfg, sensor).unwrap();
    let mut adc = vec![0.0; cfg.adc_len()];
    simulate_point_target(cfg, target.0, target.1, target.2, target.3, &mut adc).unwrap();
    let mut cube = vec![0.0; sensor.bins()];
    fe.process(&adc, &mut cube).unwrap();
    cube
}

#[test]
fn adc_layout_matches_doc() {
    let (cfg, _) = aligned(Window::Hann);
    let mut adc = vec![0.0; cfg.adc_len()];
    let (range, el, az) = (7.3, 0.2, -0.3);
    simulate_point_target(&cfg, range, el, az, 2.0, &mut adc).unwrap();
    let f = range / (0.25 * 256.0);
    let (u_el, u_az) = (0.5 * libm::sin(el), 0.5 * libm::cos(el) * libm::sin(az));
    for (s, m, n) in [(0, 0, 0), (5, 3, 11), (63, 7, 15)] {
        let phase = 2.0 * core::f64::consts::PI * (f * s as f64 + u_el * m as f64 + u_az * n as f64);
        let i = 2 * ((s * cfg.rows + m) * cfg.cols + n);
        assert!((adc[i] as f64 - 2.0 * libm::cos(phase)).abs() < 1e-5);
        assert!((adc[i + 1] as f64 - 2.0 * libm::sin(phase)).abs() < 1e-5);
    }
}

#[test]
fn target_on_bin_centre_peaks_with_unit_power() {
    for window in [Window::Hann, Window::Rect] {
        let (cfg, sensor) = aligned(window);
        let fe = FftFrontEnd::new(cfg, &sensor).unwrap();
        // el = 0 row: every azimuth bin is on the FFT grid; az = 0 column:
        // every elevation bin is.
        let cases = [(0, 4, 0), (10, 4, 3), (35, 4, 16), (20, 0, 8), (7, 8, 8), (29, 6, 8)];
        for (r, e, a) in cases {
            let (el, az) = (sensor.elevation.centre_rad(e), sensor.azimuth.centre_rad(a));
            let (fr, fk, fa) = fe.fft_bin(r, e, a).unwrap();
            assert_eq!(fr, 18 + 4 * r);
            assert_eq!((fk, fa), (e as isize - 4, a as isize - 8));
            let amp = 1.5;
            let cube = run(&cfg, &sensor, (sensor.range.centre(r), el, az, amp));
            let flat = (r * 9 + e) * 17 + a;
            assert_eq!(argmax(&cube), flat, "{window:?} {:?}", sensor.unflatten(argmax(&cube)));
            let p = cube[flat] as f64 / (amp * amp);
            assert!((p - 1.0).abs() < 1e-3, "{window:?} ({r},{e},{a}): normalised peak {p}");
        }
    }
}

#[test]
fn target_between_bins_peaks_at_nearest() {
    let (cfg, sensor) = aligned(Window::Hann);
    // 0.3 of a bin step past the centre of (10, 6, 11) on every axis.
    let range = sensor.range.centre(10) + 0.3;
    let el = math::f64::asin(math::f64::sin(sensor.elevation.centre_rad(6)) + 0.3 / 16.0);
    let az = math::f64::asin(math::f64::sin(sensor.azimuth.centre_rad(11)) + 0.3 / 32.0);
    let cube = run(&cfg, &sensor, (range, el, az, 1.0));
    assert_eq!(sensor.unflatten(argmax(&cube)), (10, 6, 11));
    // Below the on-grid peak (scalloping), above the Hann worst case.
    let p = cube[argmax(&cube)];
    assert!(p < 1.0 && p > 0.5, "{p}");
}

#[test]
fn tiny_preset_targets_peak_at_their_bins() {
    // Angle FFTs fine enough that no two cube bins share an FFT bin
    // (fine azimuth step 0.45 deg < cube step 0.78 deg).
    let sensor = SensorGeometry::tiny();
    let cfg = FrontEndConfig {
        samples: 64,
        rows: 8,
        cols: 16,
        range_fft: 256,
        angle_fft_el: 64,
        angle_fft_az: 256,
        range_bin_m: 0.2,
        spacing_el_wavelengths: 0.5,
        spacing_az_wavelengths: 0.5,
        window: Window::Hann,
    };
    let mut fe = FftFrontEnd::new(cfg, &sensor).unwrap();
    let mut adc = vec![0.0; cfg.adc_len()];
    let mut cube = vec![0.0; sensor.bins()];
    for (r, e, a) in [(0, 16, 32), (47, 0, 0), (20, 31, 63), (5, 3, 50), (33, 25, 9), (12, 15, 31)] {
        let (el, az) = (sensor.elevation.centre_rad(e), sensor.azimuth.centre_rad(a));
        simulate_point_target(&cfg, sensor.range.centre(r), el, az, 1.0, &mut adc).unwrap();
        fe.process(&adc, &mut cube).unwrap();
        let flat = (r * 32 + e) * 64 + a;
        assert_eq!(sensor.unflatten(argmax(&cube)), (r, e, a));
        // Off the FFT grid by at most half a padded bin: small scalloping loss.
        assert!(cube[flat] > 0.8 && cube[flat] < 1.001, "({r},{e},{a}) {}", cube[flat]);
    }
}

#[test]
fn hann_first_sidelobe() {
    // 16 columns, 64x zero padding; one cube azimuth bin per azimuth FFT bin.
    let cfg = FrontEndConfig {
        samples: 16,
        rows: 2,
        cols: 16,
        range_fft: 64,
        angle_fft_el: 2,
        angle_fft_az: 1024,
        range_bin_m: 0.25,
        spacing_el_wavelengths: 0.5,
        spacing_az_wavelengths: 0.5,
        window: Window::Hann,
    };
    let az = deg(math::f64::asin(513.0 / 1024.0));
    let sensor = SensorGeometry {
        range: RangeAxis { bins: 1, min_m: 4.0, max_m: 5.0 },
        elevation: AngleAxis { bins: 1, min_deg: -1.0, max_deg: 1.0, spacing: BinSpacing::UniformAngle },
        azimuth: AngleAxis { bins: 513, min_deg: -az, max_deg: az, spacing: BinSpacing::UniformSine },
    };
    let cube = run(&cfg, &sensor, (4.5, 0.0, 0.0, 1.0));
    let peak = argmax(&cube);
    assert_eq!(peak, 256);
    assert!((cube[peak] - 1.0).abs() < 1e-3);
    let sidelobe_db = |dir: isize| {
        let at = |i: isize| cube[(peak as isize + dir * i) as usize];
        let mut i = 1;
        while at(i + 1) < at(i) {
            i += 1; // down the main lobe to the first null
        }
        while at(i + 1) > at(i) {
            i += 1; // up to the first sidelobe
        }
        10.0 * libm::log10(at(i) as f64 / cube[peak] as f64)
    };
    let (right, left) = (sidelobe_db(1), sidelobe_db(-1));
    println!("Hann first sidelobe: {right:.2} dB (right), {left:.2} dB (left)");
    for db in [right, left] {
        assert!((-33.0..=-30.0).contains(&db), "first sidelobe {db} dB");
    }
}

#[test]
fn white_noise_matches_noise_gain() {
    let (cfg, sensor) = aligned(Window::Hann);
    let mut fe = FftFrontEnd::new(cfg, &sensor).unwrap();
    // Uniform noise on [-1, 1) per component: E|x|^2 = 2/3.
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let adc: Vec<f32> = (0..cfg.adc_len())
        .map(|_| {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect();
    let mut cube = vec![0.0; sensor.bins()];
    fe.process(&adc, &mut cube).unwrap();
    let mean = cube.iter().map(|v| *v as f64).sum::<f64>() / cube.len() as f64;
    let expect = 2.0 / 3.0 * fe.noise_power_gain();
    assert!((mean / expect - 1.0).abs() < 0.15, "{mean} vs {expect}");
}

#[test]
fn errors_are_typed() {
    let (cfg, sensor) = aligned(Window::Hann);
    let mut fe = FftFrontEnd::new(cfg, &sensor).unwrap();
    let n = cfg.adc_len();
    let mut adc = vec![0.0; n];
    let mut cube = vec![0.0; sensor.bins()];
    assert_eq!(fe.process(&adc[1..], &mut cube), Err(Error::ShapeMismatch { what: "adc", expected: n, got: n - 1 }));
    assert_eq!(
        fe.process(&adc, &mut cube[1..]),
        Err(Error::ShapeMismatch { what: "cube", expected: sensor.bins(), got: sensor.bins() - 1 })
    );
    adc[5] = f32::NAN;
    assert_eq!(fe.process(&adc, &mut cube), Err(Error::BadValue { what: "adc", index: 5, kind: BadValue::NaN }));
    adc[5] = 0.0;
    adc[n - 1] = f32::NEG_INFINITY;
    assert_eq!(
        fe.process(&adc, &mut cube),
        Err(Error::BadValue { what: "adc", index: n - 1, kind: BadValue::Infinite })
    );
    assert!(matches!(
        simulate_point_target(&cfg, 5.0, 0.0, 0.0, 1.0, &mut adc[2..]),
        Err(Error::ShapeMismatch { what: "adc", .. })
    ));
    assert!(matches!(
        simulate_point_target(&cfg, f64::NAN, 0.0, 0.0, 1.0, &mut adc),
        Err(Error::BadConfig { field: "range_m", .. })
    ));

    let field = |cfg: FrontEndConfig, sensor: &SensorGeometry| match FftFrontEnd::new(cfg, sensor) {
        Err(Error::BadConfig { field, .. }) => field,
        other => panic!("expected BadConfig, got {other:?}"),
    };
    assert_eq!(field(FrontEndConfig { range_fft: 63, ..cfg }, &sensor), "range_fft");
    assert_eq!(field(FrontEndConfig { angle_fft_el: 7, ..cfg }, &sensor), "angle_fft_el");
    assert_eq!(field(FrontEndConfig { angle_fft_az: 15, ..cfg }, &sensor), "angle_fft_az");
    assert_eq!(field(FrontEndConfig { rows: 0, ..cfg }, &sensor), "rows");
    assert_eq!(field(FrontEndConfig { range_bin_m: 0.0, ..cfg }, &sensor), "range_bin_m");
    assert_eq!(field(FrontEndConfig { spacing_az_wavelengths: -0.5, ..cfg }, &sensor), "spacing_az_wavelengths");
    assert_eq!(field(FrontEndConfig { spacing_el_wavelengths: f64::NAN, ..cfg }, &sensor), "spacing_el_wavelengths");
    // 40 m cube, 0.15 m x 256 = 38.4 m unambiguous.
    assert_eq!(field(FrontEndConfig { range_bin_m: 0.15, ..cfg }, &sensor), "sensor.range.max_m");
    // Spacings above half a wavelength alias within the tiny preset's FOV
    // (+-45 deg el: 1.0 sin 44 deg > 1/2; +-25 deg az: 1.5 sin 24 deg > 1/2).
    let wide = SensorGeometry::tiny();
    let cfg2 = FrontEndConfig { range_bin_m: 0.2, spacing_el_wavelengths: 1.0, ..cfg };
    assert_eq!(field(cfg2, &wide), "sensor.elevation");
    let cfg3 = FrontEndConfig { range_bin_m: 0.2, spacing_az_wavelengths: 1.5, ..cfg };
    assert_eq!(field(cfg3, &wide), "sensor.azimuth");
}

#[test]
fn process_is_deterministic() {
    let (cfg, sensor) = aligned(Window::Hann);
    let mut adc = vec![0.0; cfg.adc_len()];
    simulate_point_target(&cfg, 12.3, 0.1, -0.2, 1.0, &mut adc).unwrap();
    add_point_target(&cfg, 30.1, -0.15, 0.12, 0.3, &mut adc).unwrap();
    let mut a = vec![0.0; sensor.bins()];
    let mut b = vec![1.0; sensor.bins()];
    let mut fe = FftFrontEnd::new(cfg, &sensor).unwrap();
    fe.process(&adc, &mut a).unwrap();
    fe.process(&adc, &mut b).unwrap();
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a), bits(&b));
    let mut c = vec![0.0; sensor.bins()];
    FftFrontEnd::new(cfg, &sensor).unwrap().process(&adc, &mut c).unwrap();
    assert_eq!(bits(&a), bits(&c));
    assert!(a.iter().all(|v| v.is_finite() && *v >= 0.0));
}
