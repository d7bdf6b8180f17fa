//! Radar model checks (issue 3): point response, resolution, noise floor,
//! sidelobes, wire vs pole SNR, determinism and the angle-bin map shared
//! with the runtime's FFT front end.

use semradiff_runtime::radar::fft::{FftFrontEnd, FrontEndConfig, Window};
use semradiff_runtime::radar::{AngleAxis, BinSpacing, RangeAxis, SensorGeometry};
use semradiff_tools::sim::radar::{scatterers, CubeSynth, RadarModel, Scatterer};
use semradiff_tools::sim::scene::{catenary, Scene};
use semradiff_tools::sim::trajectory::attitude_pose;

fn quiet(sensor: &SensorGeometry) -> RadarModel {
    RadarModel { noise: false, ..RadarModel::for_sensor(sensor) }
}

fn point(r: f64, el: f64, az: f64, power: f64, phase: f64) -> Scatterer {
    let a = power.sqrt();
    Scatterer { r, el, az, amp: [(a * phase.cos()) as f32, (a * phase.sin()) as f32], class: 3 }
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

fn cube_of(sensor: &SensorGeometry, model: &RadarModel, s: &[Scatterer], seed: u64) -> Vec<f32> {
    let synth = CubeSynth::new(sensor, model).unwrap();
    let mut cube = vec![0f32; sensor.bins()];
    synth.synthesize(s, seed, 2, &mut cube);
    cube
}

#[test]
fn point_scatterer_peaks_at_its_bin_with_the_expected_level() {
    for sensor in [SensorGeometry::tiny(), SensorGeometry::paper()] {
        let model = quiet(&sensor);
        let synth = CubeSynth::new(&sensor, &model).unwrap();
        let [nr, ne, na] = sensor.shape();
        for (r, e, a) in [(nr / 2, ne / 2, na / 2), (3, ne / 4, na / 5), (nr - 5, 3 * ne / 4, na - 7), (nr / 3, 2, 1)] {
            let (el, az) = synth.on_grid_angles(e, a);
            let range = sensor.range.centre(r);
            // A 1 m^2 scatterer: expected peak = P_ref * G(el, az) * (10 / r)^4.
            let want = model.peak_power(1.0, range, el, az);
            let cube = cube_of(&sensor, &model, &[point(range, el, az, want, 0.7)], 0);
            let peak = argmax(&cube);
            let got = sensor.unflatten(peak);
            // Several cube bins may share the FFT bin only if the FFT were coarser; it is not.
            assert_eq!(got, (r, e, a), "{:?}: peak at {got:?}", sensor.shape());
            let rel = cube[peak] as f64 / want;
            assert!(
                (rel - 1.0).abs() < 2e-3,
                "{:?} ({r},{e},{a}): peak {} vs {want} ({rel})",
                sensor.shape(),
                cube[peak]
            );
        }
    }
}

#[test]
fn off_grid_scatterer_lands_in_its_bin_with_bounded_scalloping() {
    let sensor = SensorGeometry::tiny();
    let model = quiet(&sensor);
    let (r, e, a) = (20, 13, 40);
    let step_r = (sensor.range.max_m - sensor.range.min_m) as f64 / 48.0;
    let el = sensor.elevation.centre_rad(e) + 0.3 * (90f64 / 32.0).to_radians();
    let az = sensor.azimuth.centre_rad(a) - 0.3 * (50f64 / 64.0).to_radians();
    let range = sensor.range.centre(r) + 0.3 * step_r;
    let want = model.peak_power(2.0, range, el, az);
    let cube = cube_of(&sensor, &model, &[point(range, el, az, want, 0.0)], 0);
    let peak = argmax(&cube);
    assert_eq!(sensor.unflatten(peak), (r, e, a));
    let rel = cube[peak] as f64 / want;
    // Range: Hann response at 0.3 cells = 0.856 in power; angle: nearest FFT bin, small loss.
    assert!(rel > 0.6 && rel < 0.9, "scalloping {rel}");
}

/// Local maxima of the azimuth cut through (r, e).
fn az_peaks(cube: &[f32], sensor: &SensorGeometry, r: usize, e: usize) -> Vec<usize> {
    let [_, ne, na] = sensor.shape();
    let row = &cube[(r * ne + e) * na..(r * ne + e + 1) * na];
    let max = row.iter().fold(0f32, |m, &v| m.max(v));
    (1..na - 1).filter(|&a| row[a] > row[a - 1] && row[a] >= row[a + 1] && row[a] > 0.1 * max).collect()
}

#[test]
fn scatterers_closer_than_the_angular_resolution_merge() {
    // A wide azimuth axis so both resolved targets and their lobes fit.
    let sensor = SensorGeometry {
        range: RangeAxis { bins: 48, min_m: 4.0, max_m: 40.0 },
        elevation: AngleAxis { bins: 32, min_deg: -45.0, max_deg: 45.0, spacing: BinSpacing::UniformAngle },
        azimuth: AngleAxis { bins: 181, min_deg: -60.0, max_deg: 60.0, spacing: BinSpacing::UniformAngle },
    };
    let model = RadarModel { angle_fft_az: 512, ..quiet(&sensor) };
    let (r, e) = (20, 16);
    let range = sensor.range.centre(r);
    let el = sensor.elevation.centre_rad(e);
    // N columns at lambda/2 with Hann: main-lobe half-width 2/N in d sin(az)
    // (30 degrees for N = 8, 19.5 for N = 12, 9.6 for N = 24).
    for n in [model.cols, 8, 12] {
        let model = RadarModel { cols: n, ..model.clone() };
        let half_width = (2.0 / n as f64 / model.spacing_wavelengths).asin().to_degrees();
        let pair = |sep_deg: f64| {
            let h = (sep_deg / 2.0).to_radians();
            let p = model.peak_power(1.0, range, el, 0.0);
            cube_of(&sensor, &model, &[point(range, el, -h, p, 0.0), point(range, el, h, p, 0.0)], 0)
        };
        let close = pair(0.3 * half_width);
        assert_eq!(az_peaks(&close, &sensor, r, e).len(), 1, "{n} columns: 0.3 main-lobe half-widths apart must merge");
        let far = pair(2.5 * half_width);
        assert_eq!(az_peaks(&far, &sensor, r, e).len(), 2, "{n} columns: 2.5 half-widths apart must be resolved");
    }
}

#[test]
fn noise_floor_matches_the_configured_power() {
    let sensor = SensorGeometry::tiny();
    for noise_power in [1.0, 2.5] {
        let model = RadarModel { noise_power, ..RadarModel::for_sensor(&sensor) };
        let cube = cube_of(&sensor, &model, &[], 17);
        let n = cube.len() as f64;
        let mean = cube.iter().map(|&v| v as f64).sum::<f64>() / n;
        let second = cube.iter().map(|&v| (v as f64 / noise_power).powi(2)).sum::<f64>() / n;
        let tail = cube.iter().filter(|&&v| v as f64 > 4.605 * noise_power).count() as f64 / n;
        // Exponential power: mean = noise_power, E[(x/P)^2] = 2, P(x > 4.6 P) = 1 %.
        assert!((mean / noise_power - 1.0).abs() < 0.05, "mean {mean} for {noise_power}");
        assert!((second - 2.0).abs() < 0.25, "second moment {second}");
        assert!((tail - 0.01).abs() < 0.004, "tail {tail}");
    }
}

/// First sidelobe level (dB re the peak) on each side of the peak of a cut.
fn sidelobe_db(row: &[f32]) -> (f64, f64) {
    let peak = argmax(row);
    let side = |dir: isize| {
        let at = |i: isize| row[(peak as isize + dir * i) as usize];
        let mut i = 1;
        while at(i + 1) < at(i) {
            i += 1;
        }
        while at(i + 1) > at(i) {
            i += 1;
        }
        10.0 * (at(i) as f64 / row[peak] as f64).log10()
    };
    (side(-1), side(1))
}

#[test]
fn hann_sidelobes_in_angle_and_range() {
    let sensor = SensorGeometry {
        range: RangeAxis { bins: 64, min_m: 4.0, max_m: 40.0 },
        elevation: AngleAxis { bins: 1, min_deg: -0.5, max_deg: 0.5, spacing: BinSpacing::UniformAngle },
        azimuth: AngleAxis { bins: 721, min_deg: -80.0, max_deg: 80.0, spacing: BinSpacing::UniformSine },
    };
    let model = RadarModel { angle_fft_az: 4096, angle_fft_el: 16, ..quiet(&sensor) };
    let r = 30;
    let step = 36.0 / 64.0;
    // Half a bin off the range centre so the range sidelobes are sampled.
    let range = sensor.range.centre(r) + 0.5 * step;
    let cube = cube_of(&sensor, &model, &[point(range, 0.0, 0.0, 1.0, 0.0)], 0);
    let na = 721;
    let row: Vec<f32> = (0..na).map(|a| cube[r * na + a].max(cube[(r + 1) * na + a])).collect();
    let peak = argmax(&row);
    let (left, right) = sidelobe_db(&row);
    println!("azimuth first sidelobe: {left:.2} / {right:.2} dB ({} columns)", model.cols);
    for db in [left, right] {
        assert!((-33.0..=-30.0).contains(&db), "azimuth sidelobe {db}");
    }
    // Elevation: the same measurement along a wide elevation axis.
    let el_sensor = SensorGeometry {
        range: sensor.range,
        elevation: AngleAxis { bins: 561, min_deg: -70.0, max_deg: 70.0, spacing: BinSpacing::UniformSine },
        azimuth: AngleAxis { bins: 1, min_deg: -0.5, max_deg: 0.5, spacing: BinSpacing::UniformAngle },
    };
    let el_model = RadarModel { angle_fft_el: 4096, angle_fft_az: 32, ..quiet(&el_sensor) };
    let el_cube = cube_of(&el_sensor, &el_model, &[point(range, 0.0, 0.0, 1.0, 0.0)], 0);
    let ne = 561;
    let el_row: Vec<f32> = (0..ne).map(|e| el_cube[r * ne + e].max(el_cube[(r + 1) * ne + e])).collect();
    let el_db = sidelobe_db(&el_row);
    println!("elevation first sidelobe: {:.2} / {:.2} dB ({} rows)", el_db.0, el_db.1, el_model.rows);
    for db in [el_db.0, el_db.1] {
        assert!((-33.0..=-30.0).contains(&db), "elevation sidelobe {db}");
    }
    // Range cut at the azimuth peak: bins r and r+1 straddle the target.
    let col: Vec<f64> = (0..64).map(|i| cube[i * na + peak] as f64).collect();
    let main = col[r].max(col[r + 1]);
    let side = col[r + 3].max(col[r - 2]);
    let db = 10.0 * (side / main).log10();
    println!("range sidelobe (2.5 cells): {db:.2} dB");
    assert!((-37.0..=-28.0).contains(&db), "range sidelobe {db}");
}

fn pole_and_wire_scene(range: f64) -> (Scene, Scene) {
    let extent = [-60.0, 120.0, -60.0, 60.0];
    let mut pole = Scene::flat(extent, 0.0);
    pole.add_pole(range, 0.0, 9.0, 0.13, [0.0, 1.0]);
    let mut wire = Scene::flat(extent, 0.0);
    let (a, b) = ([range, -30.0, 8.5], [range, 30.0, 8.5]);
    wire.add_wire(catenary(a, b, 1.0, 0.5), 0.01, false);
    (pole, wire)
}

#[test]
fn wires_have_lower_snr_than_poles_at_equal_range() {
    let sensor = SensorGeometry::tiny();
    let model = RadarModel { multipath_gamma: 0.0, ..RadarModel::for_sensor(&sensor) };
    for (range, agl, tilt) in [(15.0, 6.0, 5f64), (25.0, 8.0, 8.0), (35.0, 4.0, 3.0)] {
        let pose = attitude_pose([0.0, 0.0, agl], 0.0, tilt.to_radians(), 0.0);
        let (pole, wire) = pole_and_wire_scene(range);
        let peak = |scene: &Scene| {
            let s: Vec<Scatterer> =
                scatterers(scene, &pose, &sensor, &model, 5, 2).into_iter().filter(|s| s.class >= 3).collect();
            assert!(!s.is_empty());
            let cube = cube_of(&sensor, &model, &s, 9);
            10.0 * (cube[argmax(&cube)] as f64 / model.noise_power).log10()
        };
        let (p, w) = (peak(&pole), peak(&wire));
        println!("range {range} m: pole {p:.1} dB, wire {w:.1} dB SNR");
        assert!(p > w + 3.0, "range {range}: pole {p:.1} dB vs wire {w:.1} dB");
        assert!(w > 3.0, "the wire should still be visible: {w:.1} dB");
    }
}

#[test]
fn synthesis_is_bit_identical_for_any_thread_count() {
    let sensor = SensorGeometry::tiny();
    let model = RadarModel::for_sensor(&sensor);
    let synth = CubeSynth::new(&sensor, &model).unwrap();
    let s: Vec<Scatterer> = (0..500)
        .map(|i| {
            let f = i as f64;
            point(4.0 + (f * 0.0731) % 36.0, ((f * 0.37) % 1.4) - 0.7, ((f * 0.19) % 0.8) - 0.4, 10.0 + f, f)
        })
        .collect();
    let run = |threads| {
        let mut cube = vec![0f32; sensor.bins()];
        synth.synthesize(&s, 42, threads, &mut cube);
        cube.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
}

#[test]
fn angle_bins_match_the_runtime_front_end() {
    let sensor = SensorGeometry::tiny();
    let model = RadarModel::for_sensor(&sensor);
    let synth = CubeSynth::new(&sensor, &model).unwrap();
    let cfg = FrontEndConfig {
        samples: 64,
        rows: model.rows,
        cols: model.cols,
        range_fft: 256,
        angle_fft_el: model.angle_fft_el,
        angle_fft_az: model.angle_fft_az,
        range_bin_m: 0.2,
        spacing_el_wavelengths: model.spacing_wavelengths,
        spacing_az_wavelengths: model.spacing_wavelengths,
        window: Window::Hann,
    };
    let fe = FftFrontEnd::new(cfg, &sensor).unwrap();
    for e in 0..sensor.elevation.bins {
        for a in 0..sensor.azimuth.bins {
            let (_, ke, ka) = fe.fft_bin(0, e, a).unwrap();
            assert_eq!(synth.angle_bins(e, a), (ke, ka), "bin ({e}, {a})");
        }
    }
}

#[test]
fn cfar_false_alarm_rate_on_noise() {
    // The runtime's CA-CFAR (paper parameters) on a noise-only cube: the Hann
    // range window correlates neighbouring range cells, which raises the
    // false-alarm rate above the nominal Pfa (as on real windowed data).
    let sensor = SensorGeometry::tiny();
    let model = RadarModel::for_sensor(&sensor);
    let mut cfg = semradiff_runtime::radar::PreprocessConfig::tiny();
    cfg.cfar = semradiff_runtime::radar::PreprocessConfig::paper().cfar;
    cfg.cfar.max_detections = sensor.bins();
    let (mut found, mut cells) = (0usize, 0usize);
    for seed in 0..4 {
        let cube = cube_of(&sensor, &model, &[], seed);
        let (_, n) = semradiff_tools::sim::run_cfar(&cfg, &cube, 2).unwrap();
        found += n;
        cells += cube.len();
    }
    let rate = found as f64 / cells as f64;
    println!("CA-CFAR false-alarm rate on noise: {rate:.2e} (nominal {:.0e})", cfg.cfar.pfa);
    assert!(rate > 0.5 * cfg.cfar.pfa && rate < 4.0 * cfg.cfar.pfa, "{rate}");
}
