//! End-to-end tests of `semradiff preprocess`: the built binary on tiny-preset
//! cubes generated here (exponential noise plus strong point targets).

use semradiff_runtime::radar::PreprocessConfig;
use semradiff_tools::io::ply::{self, Column};
use semradiff_tools::io::{npy, raw, sensor_json};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const R: usize = 48;
const E: usize = 32;
const A: usize = 64;

/// Exponentially distributed noise (mean 1) with a few strong targets.
fn cube(seed: u64) -> Vec<f32> {
    let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        ((x >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let mut c: Vec<f32> = (0..R * E * A).map(|_| -next().ln() as f32).collect();
    for (r, e, a, p) in [(20, 16, 32, 1e4), (10, 14, 20, 3e3), (35, 18, 40, 5e3)] {
        c[(r * E + e) * A + a] = p;
    }
    c
}

/// A temporary working directory with `cubes/`, `poses.tum`; outputs go to `out/`.
struct Fixture {
    dir: tempfile::TempDir,
}

impl Fixture {
    /// `frames` cubes (every third one raw, the others .npy) and `poses` poses.
    fn new(frames: usize, poses: usize) -> Fixture {
        let fx = Fixture { dir: tempfile::tempdir().unwrap() };
        std::fs::create_dir(fx.path("cubes")).unwrap();
        for i in 0..frames {
            if i % 3 == 2 {
                raw::write_f32(&fx.cube_path(i, "bin"), &[R, E, A], &cube(i as u64)).unwrap();
            } else {
                npy::write(&fx.cube_path(i, "npy"), &[R, E, A], &cube(i as u64)).unwrap();
            }
        }
        let mut tum = String::from("# timestamp tx ty tz qx qy qz qw\n\n");
        for i in 0..poses {
            let yaw = (i as f64 * 0.5).to_radians() / 2.0;
            tum.push_str(&format!("{} {} 0.05 0 0 0 {} {}\n", 0.2 * i as f64, 0.3 * i as f64, yaw.sin(), yaw.cos()));
        }
        std::fs::write(fx.path("poses.tum"), tum).unwrap();
        fx
    }

    fn path(&self, rel: &str) -> PathBuf {
        self.dir.path().join(rel)
    }

    fn cube_path(&self, i: usize, ext: &str) -> PathBuf {
        self.path(&format!("cubes/{i:06}.{ext}"))
    }

    /// Runs the binary in the fixture directory with relative paths.
    fn run(&self, extra: &[&str]) -> Output {
        let mut args =
            vec!["preprocess", "--sensor", "tiny", "--cubes", "cubes", "--poses", "poses.tum", "--out", "out"];
        args.extend_from_slice(extra);
        self.run_raw(&args)
    }

    fn run_raw(&self, args: &[&str]) -> Output {
        Command::new(env!("CARGO_BIN_EXE_semradiff")).args(args).current_dir(self.dir.path()).output().unwrap()
    }

    /// Hidden staging or set-aside directories left in the fixture directory.
    fn leftovers(&self) -> Vec<String> {
        std::fs::read_dir(self.dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with('.'))
            .collect()
    }

    /// Asserts a failure that names `needles`, with no output left behind.
    fn expect_failure(&self, extra: &[&str], needles: &[&str]) -> String {
        let out = self.run(extra);
        let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(!out.status.success(), "expected failure, stderr: {stderr}");
        assert_eq!(out.status.code(), Some(1), "{stderr}");
        for n in needles {
            assert!(stderr.contains(n), "stderr lacks {n:?}: {stderr}");
        }
        assert!(stderr.starts_with("error: "), "{stderr}");
        assert!(!self.path("out").exists(), "out/ exists after a failure");
        assert!(self.leftovers().is_empty(), "left behind: {:?}", self.leftovers());
        stderr
    }
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn tiny_mixed_npy_and_raw_cubes_produce_stage_one_inputs() {
    let fx = Fixture::new(6, 7);
    let o = fx.run(&["--threads", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).contains("warning: poses.tum holds 7 poses for 6 cube files"), "{}", stderr(&o));
    let lines: Vec<String> = stdout(&o).lines().map(str::to_string).collect();
    assert_eq!(lines.len(), 7, "{lines:?}");
    assert!(lines[2].starts_with("frame 2 000002.bin: points "), "{lines:?}");
    assert_eq!(lines[6], "wrote 6 frames to out");
    assert!(fx.leftovers().is_empty());

    let cfg = PreprocessConfig::tiny();
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fx.path("out/preprocess.json")).unwrap()).unwrap();
    assert_eq!(sensor_json::from_json_str(&summary["config"].to_string()).unwrap(), cfg);
    assert_eq!(summary["sensor"], "tiny");
    let frames = summary["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 6);
    let mut names: Vec<String> =
        std::fs::read_dir(fx.path("out")).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    names.sort();
    assert_eq!(names.len(), 6 * 3 + 1, "{names:?}");

    let dims = cfg.grid.dims;
    for (i, rec) in frames.iter().enumerate() {
        assert_eq!(rec["frame"], i);
        assert_eq!(rec["accumulated_frames"], (i + 1).min(cfg.frames));
        assert_eq!(rec["points"], cfg.points_per_frame());
        assert_eq!(rec["timestamp"], 0.2 * i as f64);
        assert!(lines[i].starts_with(&format!("frame {i} {}: points 1966, voxels ", rec["cube"].as_str().unwrap())));

        let index = npy::read::<i32>(&fx.path(&format!("out/{i:06}_voxel_index.npy"))).unwrap();
        let features = npy::read::<f32>(&fx.path(&format!("out/{i:06}_features.npy"))).unwrap();
        let m = index.shape[0];
        assert_eq!(index.shape, vec![m, 3]);
        assert_eq!(features.shape, vec![m, 2]);
        assert_eq!(rec["voxels"], m);
        assert!(m > 0 && m <= cfg.voxels_kept(), "M = {m}");
        for v in index.data.chunks(3) {
            assert!((0..3).all(|k| v[k] >= 0 && (v[k] as usize) < dims[k]), "{v:?}");
        }
        let (ic, ip): (Vec<f32>, Vec<f32>) = features.data.chunks(2).map(|f| (f[0], f[1])).unzip();
        assert!(ic.iter().all(|v| (0.0..=1.0).contains(v)));
        assert_eq!(ic.iter().cloned().fold(0.0, f32::max), 1.0);
        assert!(ip.iter().all(|&v| v == 0.0 || v == 1.0));
        // The strong targets are detected by the CFAR and kept among the M voxels.
        assert!(ip.iter().filter(|&&v| v == 1.0).count() >= 3, "I_p = 1 on too few voxels");

        let (_, cloud) = ply::read(&fx.path(&format!("out/{i:06}_voxels.ply"))).unwrap();
        let cols: Vec<&str> = cloud.columns().iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(cols, ["x", "y", "z", "intensity", "rpc"]);
        assert_eq!(cloud.len(), m);
        let col = |k: usize| &cloud.columns()[k].1;
        assert_eq!(col(3), &Column::F32(ic.clone()));
        assert_eq!(col(4), &Column::F32(ip.clone()));
        for (j, v) in index.data.chunks(3).enumerate() {
            let centre = cfg.grid.voxel_centre([v[0] as u32, v[1] as u32, v[2] as u32]);
            for (k, c) in centre.iter().enumerate() {
                assert_eq!(col(k).get_f64(j), Some(*c as f64));
            }
        }
    }
}

#[test]
fn results_do_not_depend_on_threads_and_ply_can_be_ascii() {
    let fx = Fixture::new(3, 3);
    assert!(fx.run(&["--threads", "1"]).status.success());
    std::fs::rename(fx.path("out"), fx.path("one")).unwrap();
    let o = fx.run(&["--threads", "4"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stderr(&o).is_empty(), "{}", stderr(&o));
    for entry in std::fs::read_dir(fx.path("one")).unwrap() {
        let name = entry.unwrap().file_name();
        let a = std::fs::read(fx.path("one").join(&name)).unwrap();
        let b = std::fs::read(fx.path("out").join(&name)).unwrap();
        assert!(a == b, "{name:?} differs between 1 and 4 threads");
    }
    let o = fx.run(&["--ply", "ascii", "--force"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let (format, ascii) = ply::read(&fx.path("out/000002_voxels.ply")).unwrap();
    let (_, binary) = ply::read(&fx.path("one/000002_voxels.ply")).unwrap();
    assert_eq!(format, ply::PlyFormat::Ascii);
    assert_eq!(ascii.columns(), binary.columns());
}

#[test]
fn sensor_json_file_is_used() {
    let fx = Fixture::new(2, 2);
    let mut cfg = PreprocessConfig::tiny();
    cfg.q_percent = 1.0;
    cfg.frames = 2;
    std::fs::write(fx.path("sensor.json"), sensor_json::to_json(&cfg)).unwrap();
    let o = fx.run_raw(&[
        "preprocess",
        "--sensor",
        "sensor.json",
        "--cubes",
        "cubes",
        "--poses",
        "poses.tum",
        "--out",
        "out",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fx.path("out/preprocess.json")).unwrap()).unwrap();
    assert_eq!(sensor_json::from_json_str(&summary["config"].to_string()).unwrap(), cfg);
    assert_eq!(summary["frames"][1]["points"], cfg.points_per_frame());
    let m = npy::read::<i32>(&fx.path("out/000001_voxel_index.npy")).unwrap().shape[0];
    assert!(m <= cfg.voxels_kept());

    // A sensor file with an unknown field, or a shape other than the cubes'.
    let mut text = sensor_json::to_json(&cfg);
    text = text.replacen("\"frames\"", "\"frame_count\": 2, \"frames\"", 1);
    std::fs::write(fx.path("bad.json"), text).unwrap();
    let o =
        fx.run_raw(&["preprocess", "--sensor", "bad.json", "--cubes", "cubes", "--poses", "poses.tum", "--out", "o2"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("bad.json") && stderr(&o).contains("unknown field"), "{}", stderr(&o));
    assert!(!fx.path("o2").exists());
    let o = fx.run_raw(&["preprocess", "--sensor", "paper", "--cubes", "cubes", "--poses", "poses.tum", "--out", "o3"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("frame 0 (cubes/000000.npy)") && stderr(&o).contains("[166, 94, 177]"),
        "{}",
        stderr(&o)
    );
    assert!(!fx.path("o3").exists());
}

#[test]
fn wrong_cube_shape_is_rejected_before_any_work() {
    let fx = Fixture::new(4, 4);
    npy::write(&fx.cube_path(3, "npy"), &[R, E, A - 1], &vec![1.0f32; R * E * (A - 1)]).unwrap();
    fx.expect_failure(&[], &["frame 3 (cubes/000003.npy)", "[48, 32, 63]", "[48, 32, 64]"]);
}

#[test]
fn nan_power_names_frame_file_and_index() {
    let fx = Fixture::new(4, 4);
    let mut c = cube(3);
    c[17] = f32::NAN;
    npy::write(&fx.cube_path(3, "npy"), &[R, E, A], &c).unwrap();
    // Frames 0..2 are processed and staged first; nothing of them may remain.
    let err = fx.expect_failure(&[], &["frame 3 (cubes/000003.npy)", "`cube` holds NaN at flat index 17"]);
    assert!(err.contains("range 0, elevation 0, azimuth 17"), "{err}");
}

#[test]
fn infinite_power_is_rejected() {
    let fx = Fixture::new(3, 3);
    let mut c = cube(1);
    c[5000] = f32::INFINITY;
    npy::write(&fx.cube_path(1, "npy"), &[R, E, A], &c).unwrap();
    fx.expect_failure(&[], &["frame 1 (cubes/000001.npy)", "an infinite value at flat index 5000"]);
}

#[test]
fn negative_power_in_a_raw_cube_is_rejected() {
    let fx = Fixture::new(3, 3);
    let mut c = cube(2);
    c[R * E * A - 1] = -1.0;
    raw::write_f32(&fx.cube_path(2, "bin"), &[R, E, A], &c).unwrap();
    fx.expect_failure(&[], &["frame 2 (cubes/000002.bin)", "a negative value at flat index 98303"]);
}

#[test]
fn non_unit_quaternion_names_the_pose_line() {
    let fx = Fixture::new(3, 3);
    let text = "# t tx ty tz qx qy qz qw\n0 0 0 0 0 0 0 1\n\n0.2 0.3 0 0 0 0 0 1.01\n0.4 0.6 0 0 0 0 0 1\n";
    std::fs::write(fx.path("poses.tum"), text).unwrap();
    fx.expect_failure(&[], &["poses.tum:4", "quaternion norm differs from 1"]);
}

#[test]
fn malformed_pose_line_is_rejected() {
    let fx = Fixture::new(2, 2);
    std::fs::write(fx.path("poses.tum"), "0 0 0 0 0 0 0 1\n0.2 0.3 0 0 0 0 1\n").unwrap();
    fx.expect_failure(&[], &["poses.tum:2", "expected 8 fields", "found 7"]);
}

#[test]
fn fewer_poses_than_cubes_names_both_counts() {
    let fx = Fixture::new(4, 3);
    fx.expect_failure(&[], &["poses.tum holds 3 poses", "cubes holds 4 cube files"]);
}

#[test]
fn empty_cube_file_is_rejected() {
    let fx = Fixture::new(3, 3);
    std::fs::write(fx.cube_path(1, "npy"), b"").unwrap();
    fx.expect_failure(&[], &["frame 1", "cubes/000001.npy", "file is empty"]);
}

#[test]
fn zero_length_array_is_rejected() {
    let fx = Fixture::new(3, 3);
    npy::write::<f32>(&fx.cube_path(1, "npy"), &[0], &[]).unwrap();
    fx.expect_failure(&[], &["frame 1 (cubes/000001.npy)", "holds no values"]);
    npy::write::<f32>(&fx.cube_path(1, "npy"), &[0, E, A], &[]).unwrap();
    fx.expect_failure(&[], &["frame 1 (cubes/000001.npy)", "holds no values", "[0, 32, 64]"]);
}

#[test]
fn truncated_and_malformed_npy_cubes_are_rejected() {
    let fx = Fixture::new(3, 3);
    let path = fx.cube_path(1, "npy");
    let good = std::fs::read(&path).unwrap();
    std::fs::write(&path, &good[..good.len() - 10]).unwrap();
    fx.expect_failure(&[], &["frame 1", "cubes/000001.npy", "needs 393216 data bytes, the file holds 393206"]);
    let mut bytes = good.clone();
    let at = bytes.windows(5).position(|w| w == b"False").unwrap();
    bytes[at..at + 5].copy_from_slice(b"True ");
    std::fs::write(&path, &bytes).unwrap();
    fx.expect_failure(&[], &["frame 1", "cubes/000001.npy", "Fortran"]);
    npy::write(&path, &[R, E, A], &vec![1i32; R * E * A]).unwrap();
    fx.expect_failure(&[], &["frame 1", "cubes/000001.npy", "dtype is '<i4', expected '<f4'"]);
    std::fs::write(&path, b"\x93NUMPX garbage").unwrap();
    fx.expect_failure(&[], &["frame 1", "cubes/000001.npy", "bad magic"]);
}

#[test]
fn raw_cube_sidecar_problems_are_rejected() {
    let fx = Fixture::new(3, 3);
    std::fs::remove_file(fx.path("cubes/000002.json")).unwrap();
    fx.expect_failure(&[], &["frame 2", "cubes/000002.bin", "missing JSON sidecar cubes/000002.json"]);
    std::fs::write(fx.path("cubes/000002.json"), r#"{"shape":[48,32,64],"dtype":"f32","order":"C"}"#).unwrap();
    std::fs::write(fx.cube_path(2, "bin"), [0u8; 100]).unwrap();
    fx.expect_failure(&[], &["frame 2", "cubes/000002.bin", "needs 393216 bytes, the file holds 100"]);
}

#[cfg(unix)]
#[test]
fn unreadable_cube_file_is_rejected() {
    let fx = Fixture::new(3, 3);
    std::fs::remove_file(fx.cube_path(1, "npy")).unwrap();
    std::os::unix::fs::symlink("nowhere.npy", fx.cube_path(1, "npy")).unwrap();
    fx.expect_failure(&[], &["frame 1", "cubes/000001.npy", "No such file"]);
}

#[test]
fn missing_inputs_are_rejected() {
    let fx = Fixture::new(2, 2);
    for f in ["cubes/000000.npy", "cubes/000001.npy"] {
        std::fs::remove_file(fx.path(f)).unwrap();
    }
    std::fs::write(fx.path("cubes/readme.txt"), "no cubes here").unwrap();
    fx.expect_failure(&[], &["cubes", "no cube files"]);
    std::fs::remove_dir_all(fx.path("cubes")).unwrap();
    fx.expect_failure(&[], &["cubes", "cannot list the cube directory"]);
    let fx = Fixture::new(2, 2);
    std::fs::remove_file(fx.path("poses.tum")).unwrap();
    fx.expect_failure(&[], &["poses.tum"]);
    let fx = Fixture::new(2, 2);
    let o = fx.run_raw(&[
        "preprocess",
        "--sensor",
        "tiny",
        "--cubes",
        "cubes",
        "--poses",
        "poses.tum",
        "--out",
        "no/such/out",
    ]);
    // Missing parents are created, as by every command (README, "Output paths").
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(fx.path("no/such/out/preprocess.json").is_file());
    let o = fx.run_raw(&["preprocess", "--sensor", "huge", "--cubes", "cubes", "--poses", "poses.tum", "--out", "out"]);
    assert!(!o.status.success() && stderr(&o).contains("--sensor: huge"), "{}", stderr(&o));
    assert!(!fx.path("out").exists());
}

#[test]
fn existing_output_is_kept_unless_forced_and_successful() {
    let fx = Fixture::new(2, 2);
    std::fs::create_dir(fx.path("out")).unwrap();
    std::fs::write(fx.path("out/keep.txt"), "precious").unwrap();
    let o = fx.run(&[]);
    assert!(!o.status.success() && stderr(&o).contains("not empty (use --force"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(fx.path("out/keep.txt")).unwrap(), "precious");

    // --force, but the run fails: the old OUT stays as it was.
    let mut c = cube(1);
    c[3] = -2.0;
    npy::write(&fx.cube_path(1, "npy"), &[R, E, A], &c).unwrap();
    let o = fx.run(&["--force"]);
    assert!(!o.status.success() && stderr(&o).contains("frame 1"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(fx.path("out/keep.txt")).unwrap(), "precious");
    assert!(fx.leftovers().is_empty(), "{:?}", fx.leftovers());

    // --force and success: replaced.
    npy::write(&fx.cube_path(1, "npy"), &[R, E, A], &cube(1)).unwrap();
    let o = fx.run(&["--force"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!fx.path("out/keep.txt").exists() && fx.path("out/000001_features.npy").exists());
    assert!(fx.leftovers().is_empty(), "{:?}", fx.leftovers());

    // An empty OUT directory is fine without --force.
    std::fs::remove_dir_all(fx.path("out")).unwrap();
    std::fs::create_dir(fx.path("out")).unwrap();
    assert!(fx.run(&[]).status.success());

    // OUT may not be a file, and --force never replaces a directory holding the inputs.
    let o = fx.run_raw(&[
        "preprocess",
        "--sensor",
        "tiny",
        "--cubes",
        "cubes",
        "--poses",
        "poses.tum",
        "--out",
        "poses.tum",
        "--force",
    ]);
    assert!(!o.status.success() && stderr(&o).contains("not a directory"), "{}", stderr(&o));
    let o = fx.run_raw(&[
        "preprocess",
        "--sensor",
        "tiny",
        "--cubes",
        "cubes",
        "--poses",
        "poses.tum",
        "--out",
        "cubes",
        "--force",
    ]);
    assert!(!o.status.success() && stderr(&o).contains("holds the input"), "{}", stderr(&o));
    assert!(fx.cube_path(0, "npy").exists());
}

#[test]
fn same_frame_in_two_formats_is_rejected() {
    let fx = Fixture::new(2, 2);
    raw::write_f32(&fx.cube_path(1, "bin"), &[R, E, A], &cube(1)).unwrap();
    fx.expect_failure(&[], &["cubes/000001.bin and cubes/000001.npy"]);
}

#[test]
fn bad_thread_count_is_a_usage_error() {
    let fx = Fixture::new(1, 1);
    let o = fx.run(&["--threads", "0"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(!Path::new(&fx.path("out")).exists());
}
