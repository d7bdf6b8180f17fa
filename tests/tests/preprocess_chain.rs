//! End to end through the public pre-processing API: raw ADC -> FFT front end
//! -> cube -> CFAR + PFA -> Stage I input, on the `tiny` and `paper` presets.

use semradiff_runtime::kernels::ThreadPool;
use semradiff_runtime::radar::fft::{add_point_target, FftFrontEnd, FrontEndConfig, Window};
use semradiff_runtime::radar::pfa::Pfa;
use semradiff_runtime::radar::{Pose, PreprocessConfig};
use semradiff_runtime::{Arena, Error};

/// A 12 x 8 virtual array at lambda/2, 0.25 m range bins (64 m unambiguous).
fn front_end(cfg: &PreprocessConfig) -> FrontEndConfig {
    let fe = FrontEndConfig {
        samples: 128,
        rows: 8,
        cols: 12,
        range_fft: 256,
        angle_fft_el: 64,
        angle_fft_az: 128,
        range_bin_m: 0.25,
        spacing_el_wavelengths: 0.5,
        spacing_az_wavelengths: 0.5,
        window: Window::Hann,
    };
    assert!(fe.unambiguous_range_m() > cfg.sensor.range.max_m as f64);
    fe
}

/// Deterministic complex Gaussian noise (Box-Muller on a xorshift stream).
fn add_noise(adc: &mut [f32], sigma: f64, seed: u64) {
    let mut x = seed | 1;
    let mut u = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        ((x >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    for v in adc.iter_mut() {
        let (a, b) = (u(), u());
        *v += (sigma * (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()) as f32;
    }
}

#[test]
fn a_point_target_survives_the_whole_chain_at_its_voxel() {
    let cfg = PreprocessConfig::tiny();
    let fe_cfg = front_end(&cfg);
    let mut fe = FftFrontEnd::new(fe_cfg, &cfg.sensor).unwrap();
    let plan = Pfa::plan(&cfg).unwrap();
    let mut buf = vec![0u8; plan.bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut pfa = Pfa::new(&cfg, &mut arena).unwrap();
    assert_eq!(arena.high_water(), plan.bytes());

    // A pole-like target 20 m ahead, 2 m left, level with the radar; the drone
    // flies 0.5 m forward per frame, so the target comes closer each frame.
    let world = [20.0f64, 2.0, 0.0];
    let mut adc = vec![0.0f32; fe_cfg.adc_len()];
    let mut cube = vec![0.0f32; cfg.sensor.bins()];
    for i in 0..cfg.frames {
        let pose = Pose::from_translation([0.5 * i as f64, 0.0, 0.0]);
        let rel = [world[0] - pose.translation[0], world[1], world[2]];
        let range = (rel[0] * rel[0] + rel[1] * rel[1]).sqrt();
        adc.fill(0.0);
        add_point_target(&fe_cfg, range, 0.0, (rel[1] / rel[0]).atan(), 1.0, &mut adc).unwrap();
        add_noise(&mut adc, 0.05, 7 + i as u64);
        fe.process(&adc, &mut cube).unwrap();
        let s = pfa.push_frame(&cube, &pose).unwrap();
        assert!(s.detections_kept >= 1, "frame {i}: the target must pass CFAR");
    }
    let out = pfa.accumulate().unwrap();
    // The strongest voxel (I_c = 1) holds the target, in the current frame: x = 18 m, y = 2 m.
    let best = out.intensity.iter().position(|&v| v == 1.0).unwrap();
    let centre = cfg.grid.voxel_centre(out.voxel_index[best]);
    let size = cfg.grid.voxel_size();
    let current = [world[0] - 0.5 * (cfg.frames - 1) as f64, world[1], world[2]];
    for axis in 0..3 {
        let err = (centre[axis] as f64 - current[axis]).abs();
        assert!(err <= 1.5 * size[axis] as f64 + 0.4, "axis {axis}: centre {centre:?} vs {current:?}");
    }
    assert_eq!(out.rpc[best], 1.0, "CFAR detections mark the target voxel");
    assert_eq!(out.voxel_index.len(), cfg.voxels_kept().min(out.stats.nonempty_voxels));
}

/// Three paper-preset frames of exponential noise, with their poses.
fn paper_frames(cfg: &PreprocessConfig) -> (Vec<Vec<f32>>, Vec<Pose>) {
    let n = cfg.sensor.bins();
    let mut x = 99u64;
    let mut u = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        ((x >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let cubes: Vec<Vec<f32>> = (0..3).map(|_| (0..n).map(|_| (-u().ln()) as f32).collect()).collect();
    let poses: Vec<Pose> = (0..3).map(|i| Pose::from_translation([i as f64 * 0.7, 0.1, 0.0])).collect();
    (cubes, poses)
}

/// `limit_isa(Some(Isa::Generic))` reaches the pre-processing: the table the
/// process dispatches through then holds the portable kernels, and the
/// Stage I input keeps its bits. (The other tests of this binary compare
/// runs within themselves only, so a concurrent cap cannot fail them.)
#[test]
fn the_generic_cap_reaches_the_preprocessing_and_keeps_its_bits() {
    use semradiff_runtime::kernels::{self, prep::portable, Isa, KernelSet};
    let cfg = PreprocessConfig::paper();
    let (cubes, poses) = paper_frames(&cfg);
    let plan = Pfa::plan(&cfg).unwrap();
    let run = || {
        let mut buf = vec![0u8; plan.bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut pfa = Pfa::new(&cfg, &mut arena).unwrap();
        for (c, p) in cubes.iter().zip(&poses) {
            pfa.push_frame(c, p).unwrap();
        }
        let out = pfa.accumulate().unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        (out.voxel_index.to_vec(), bits(out.power), bits(out.intensity), bits(out.rpc), out.stats)
    };
    let best = run();
    let set = kernels::kernel_set();
    kernels::limit_isa(Some(Isa::Generic));
    let prep = kernels::kernels().prep;
    let capped = (kernels::kernel_set(), prep.align_points as *const () as usize);
    let generic = run();
    kernels::limit_isa(None);
    assert_eq!(capped, (KernelSet::Generic, portable::align_points as *const () as usize));
    assert_eq!(prep.collect_candidates as *const () as usize, portable::collect_candidates as *const () as usize);
    assert_eq!(prep.intensity as *const () as usize, portable::intensity as *const () as usize);
    if set == KernelSet::Generic {
        kernels::report_not_run("the_generic_cap_reaches_the_preprocessing", "SIMD (the CPU's best set is generic)");
    }
    assert_eq!(generic, best, "generic vs {set:?}");
}

#[test]
fn paper_preset_is_bit_identical_on_one_and_two_threads() {
    let cfg = PreprocessConfig::paper();
    let (cubes, poses) = paper_frames(&cfg);
    let plan = Pfa::plan(&cfg).unwrap();
    let run = |threads: usize| {
        let mut buf = vec![0u8; plan.bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut pfa = Pfa::new(&cfg, &mut arena).unwrap();
        let pool = ThreadPool::new(threads).unwrap();
        for (c, p) in cubes.iter().zip(&poses) {
            pfa.push_frame_on(c, p, &pool).unwrap();
        }
        let out = pfa.accumulate_on(&pool).unwrap();
        assert_eq!(out.voxel_index.len(), cfg.voxels_kept());
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        (out.voxel_index.to_vec(), bits(out.power), bits(out.intensity), bits(out.rpc))
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn a_too_small_arena_names_the_buffer() {
    let cfg = PreprocessConfig::paper();
    let plan = Pfa::plan(&cfg).unwrap();
    let mut buf = vec![0u8; plan.bytes() / 2];
    let mut arena = Arena::new(&mut buf);
    match Pfa::new(&cfg, &mut arena) {
        Err(Error::ArenaTooSmall { what, needed, got }) => {
            assert!(what.starts_with("pfa.") || what.starts_with("cfar."), "{what}");
            assert!(needed > got && got <= plan.bytes() / 2);
        }
        Err(e) => panic!("unexpected error {e}"),
        Ok(_) => panic!("a half-size arena must not be enough"),
    }
}
