//! Simulated sequences end to end (issue 3): ground truth on the right
//! surfaces, determinism, the dataset format, `dataset check`, `render` and
//! the command line.

mod common;
use common::{dir_files, p, semradiff};
use semradiff_runtime::radar::pose::Transform;
use semradiff_tools::cmd::simulate::write_sequence;
use semradiff_tools::dataset::{self, check, CubeDtype, FrameData, Sequence};
use semradiff_tools::sim::{lidar, scene, SimConfig, Simulator};

fn tiny(seed: u64, frames: usize) -> Simulator {
    Simulator::new(SimConfig::preset("tiny", seed, frames).unwrap()).unwrap()
}

#[test]
fn gt_points_lie_in_the_fov_and_on_their_class_surfaces() {
    let mut cfg = SimConfig::preset("tiny", 1, 40).unwrap();
    cfg.lidar.range_noise_m = 0.0;
    let sim = Simulator::new(cfg).unwrap();
    let sensor = sim.cfg.preprocess.sensor;
    let fov = sensor.fov();
    let mut per_class = [0usize; 5];
    for i in (0..40).step_by(3) {
        let pose = sim.poses_true[i];
        let gt = lidar::scan(&sim.scene, &pose, &sensor, &sim.cfg.lidar, 7);
        assert!(!gt.xyz.is_empty());
        let to_world = Transform::from_pose(&pose);
        for (p, &l) in gt.xyz.iter().zip(&gt.label) {
            assert!(fov.contains(*p), "frame {i}: {p:?} outside the FOV");
            let r = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
            assert!((4.0..=40.0).contains(&r));
            assert!((1..=4).contains(&l));
            let w = to_world.apply(*p);
            let d = sim.scene.class_distance([w[0] as f64, w[1] as f64, w[2] as f64], l);
            // Wires: the beam footprint (3 mrad at <= 40 m) counts as a hit.
            let tol = if l == scene::WIRE { 0.08 } else { 0.03 };
            assert!(d < tol, "frame {i}: class {l} point {w:?} is {d:.3} m from its class surface");
            per_class[l as usize] += 1;
        }
    }
    println!("GT points per class over the sampled frames: {per_class:?}");
    for c in 1..=4 {
        assert!(per_class[c] > 0, "class {c} never seen: {per_class:?}");
    }
}

#[test]
fn same_seed_gives_identical_bytes_for_any_thread_count() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b, c) = (tmp.path().join("a"), tmp.path().join("b"), tmp.path().join("c"));
    for d in [&a, &b, &c] {
        std::fs::create_dir(d).unwrap();
    }
    write_sequence(&tiny(5, 3), &a, CubeDtype::F32, 1, false).unwrap();
    write_sequence(&tiny(5, 3), &b, CubeDtype::F32, 2, false).unwrap();
    write_sequence(&tiny(6, 3), &c, CubeDtype::F32, 2, false).unwrap();
    let (fa, fb, fc) = (dir_files(&a), dir_files(&b), dir_files(&c));
    assert_eq!(fa.len(), 5, "{:?}", fa.iter().map(|f| &f.0).collect::<Vec<_>>());
    assert!(fa == fb, "same seed, different bytes");
    let cube = |f: &[(String, Vec<u8>)]| f.iter().find(|x| x.0 == "000001.safetensors").unwrap().1.clone();
    assert_ne!(cube(&fa), cube(&fc), "different seeds gave the same frame");
}

#[test]
fn frames_round_trip_in_f32_and_f16() {
    let frame = FrameData {
        shape: [2, 3, 4],
        cube: (0..24).map(|i| i as f32 * 1.5 + 0.25).chain([]).collect(),
        lidar_xyz: vec![[5.0, 0.5, -1.0], [10.0, -2.0, 3.0]],
        lidar_label: vec![1, 4],
        cfar_flat: vec![3, 17],
        cfar_power: vec![4.75, 25.75],
        timestamp: 0.4,
    };
    let (bytes, clipped) = dataset::encode_frame(&frame, 2, CubeDtype::F32).unwrap();
    assert_eq!(clipped, 0);
    assert_eq!(dataset::decode_frame(&bytes).unwrap(), frame);
    let mut big = frame.clone();
    big.cube[5] = 1e6;
    let (bytes, clipped) = dataset::encode_frame(&big, 2, CubeDtype::F16).unwrap();
    assert_eq!(clipped, 1);
    let back = dataset::decode_frame(&bytes).unwrap();
    assert_eq!(back.cube[5], dataset::F16_MAX);
    assert_eq!(back.cube[3], frame.cube[3]);
    // Empty point sets are valid.
    let empty = FrameData { lidar_xyz: vec![], lidar_label: vec![], cfar_flat: vec![], cfar_power: vec![], ..frame };
    let (bytes, _) = dataset::encode_frame(&empty, 0, CubeDtype::F32).unwrap();
    assert_eq!(dataset::decode_frame(&bytes).unwrap(), empty);
}

#[test]
fn simulate_check_render_from_the_command_line() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("seq");
    let d = dir.to_str().unwrap();
    let out = semradiff(&["simulate", "--preset", "tiny", "--frames", "20", "--seed", "1", "--out", d]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let out = semradiff(&["dataset", "check", d]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(text.contains("20 frames (20 ok)") && text.contains("OK"), "{text}");
    // Refuses to overwrite without --force.
    let again = semradiff(&["simulate", "--preset", "tiny", "--frames", "2", "--out", d]);
    assert!(!again.status.success());
    // A reference SNR that is not a finite, physical level is a usage error
    // (NaN used to be written as `null`, which no reader accepts).
    let other = tmp.path().join("other");
    for db in ["nan", "inf", "1e30", "-200"] {
        let o = semradiff(&["simulate", "--preset", "tiny", "--frames", "1", "--snr-ref-db", db, "--out", p(&other)]);
        assert!(!o.status.success() && !other.exists(), "{db}: {}", String::from_utf8_lossy(&o.stderr));
    }
    let out = semradiff(&["render", d, "--frame", "3"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let png_path = dir.join("render").join("000003.png");
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png_path).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert!(info.width > 800 && info.height > 1200, "{} x {}", info.width, info.height);
    // The class colours appear (ground blue, CFAR yellow).
    let px: Vec<&[u8]> = buf[..info.buffer_size()].chunks_exact(3).collect();
    assert!(px.iter().any(|p| *p == [0, 0, 255]));
    assert!(px.iter().any(|p| *p == [255, 255, 0]));
}

#[test]
fn check_reports_broken_directories() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("seq");
    std::fs::create_dir(&dir).unwrap();
    write_sequence(&tiny(2, 2), &dir, CubeDtype::F16, 2, false).unwrap();
    let rep = check::check(&dir, true).unwrap();
    assert!(rep.errors.is_empty(), "{:?}", rep.errors);
    assert_eq!(rep.frames_ok, 2);
    assert!(rep.points_per_class[1] > 0);
    // A label out of range and a missing frame.
    let seq = Sequence::open(&dir).unwrap();
    let mut f = seq.frame(0).unwrap();
    f.lidar_label[0] = 9;
    // In the sequence's own cube dtype (another is a problem of its own).
    dataset::write_frame(&dir, 0, &f, CubeDtype::F16).unwrap();
    std::fs::remove_file(dir.join("000001.safetensors")).unwrap();
    let rep = check::check(&dir, false).unwrap();
    assert_eq!(rep.frames_ok, 0);
    assert!(rep.errors.iter().any(|e| e.contains("lidar_label[0] = 9")), "{:?}", rep.errors);
    assert!(rep.errors.iter().any(|e| e.contains("frame 1")), "{:?}", rep.errors);
}

#[test]
fn frames_are_checked_against_the_sequence_before_use() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("seq");
    std::fs::create_dir(&dir).unwrap();
    write_sequence(&tiny(3, 3), &dir, CubeDtype::F32, 2, false).unwrap();
    let seq = Sequence::open(&dir).unwrap();
    for i in 0..3 {
        seq.frame_checked(i, true).unwrap();
    }
    let err = |seq: &Sequence, i: usize, truth: bool| format!("{:#}", seq.frame_checked(i, truth).unwrap_err());
    // Ground-truth problems stop what scores against it, not a plain run.
    let mut f = seq.frame(1).unwrap();
    f.lidar_label[0] = 200;
    *f.cfar_flat.last_mut().unwrap() = u32::MAX;
    dataset::write_frame(&dir, 1, &f, CubeDtype::F32).unwrap();
    let e = err(&seq, 1, true);
    assert!(e.contains("frame 1 (000001.safetensors)") && e.contains("lidar_label[0] = 200"), "{e}");
    assert!(e.contains("beyond the cube"), "{e}");
    seq.frame_checked(1, false).unwrap();
    // A cube of another shape than the sensor's stops everything.
    let mut g = seq.frame(2).unwrap();
    g.shape = [g.shape[2], g.shape[1], g.shape[0]];
    dataset::write_frame(&dir, 2, &g, CubeDtype::F32).unwrap();
    assert!(err(&seq, 2, false).contains("cube shape"), "{}", err(&seq, 2, false));
    // A duplicated pose line shifts the later poses: caught by the timestamps.
    let poses = std::fs::read_to_string(dir.join("poses.tum")).unwrap();
    let lines: Vec<&str> = poses.lines().filter(|l| !l.starts_with('#') && !l.trim().is_empty()).collect();
    let shifted = [lines[0], lines[0], lines[1]].join("\n") + "\n";
    std::fs::write(dir.join("poses.tum"), shifted).unwrap();
    let seq = Sequence::open(&dir).unwrap();
    seq.frame_checked(0, false).unwrap();
    assert!(err(&seq, 1, false).contains("differs from its pose's"), "{}", err(&seq, 1, false));
}

#[test]
fn check_catches_bad_cfar_powers_noise_and_frame_numbers() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("seq");
    std::fs::create_dir(&dir).unwrap();
    write_sequence(&tiny(4, 3), &dir, CubeDtype::F32, 2, false).unwrap();
    assert!(check::check(&dir, false).unwrap().errors.is_empty());
    let seq = Sequence::open(&dir).unwrap();
    // A NaN detection power.
    let mut f = seq.frame(0).unwrap();
    assert!(!f.cfar_power.is_empty());
    f.cfar_power[0] = f32::NAN;
    dataset::write_frame(&dir, 0, &f, CubeDtype::F32).unwrap();
    // Frame 1's file holding frame 2 (its metadata says 2).
    std::fs::copy(dir.join("000002.safetensors"), dir.join("000001.safetensors")).unwrap();
    // A noise power that makes every SNR infinite.
    let meta_path = dir.join("sequence.json");
    let mut meta: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&meta_path).unwrap()).unwrap();
    meta["cube"]["noise_power"] = 0.0.into();
    std::fs::write(&meta_path, meta.to_string()).unwrap();
    let errors = check::check(&dir, false).unwrap().errors.join("\n");
    for want in ["cfar_power[0] = NaN", "its metadata says frame 2, but it is listed as frame 1", "noise_power 0"] {
        assert!(errors.contains(want), "{want}: {errors}");
    }
    // A frame without its detection tensors is not "no detections".
    let bytes = std::fs::read(dir.join("000002.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let kept: Vec<(String, safetensors::tensor::TensorView<'_>)> =
        st.tensors().into_iter().filter(|(n, _)| n != "cfar_power").collect();
    let no_power = safetensors::serialize(kept, None).unwrap();
    let e = format!("{:#}", dataset::decode_frame(&no_power).unwrap_err());
    assert!(e.contains("cfar_power"), "{e}");
}

#[test]
fn commands_refuse_an_inconsistent_sequence_and_reports_over_inputs() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("seq");
    std::fs::create_dir(&dir).unwrap();
    write_sequence(&tiny(5, 3), &dir, CubeDtype::F32, 2, false).unwrap();
    Sequence::open_checked(&dir).unwrap();
    let meta_path = dir.join("sequence.json");
    let good: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&meta_path).unwrap()).unwrap();
    for (edit, want) in [
        (("frames", serde_json::json!(4)), "3 frame files listed for 4 frames"),
        (("frames", serde_json::json!(u64::MAX)), "frame files listed for"),
    ] {
        let mut m = good.clone();
        m[edit.0] = edit.1;
        std::fs::write(&meta_path, m.to_string()).unwrap();
        let e = format!("{:#}", Sequence::open_checked(&dir).unwrap_err());
        assert!(e.contains(want), "{want}: {e}");
    }
    let mut m = good.clone();
    m["cube"]["shape"] = serde_json::json!([1, 2, 3]);
    std::fs::write(&meta_path, m.to_string()).unwrap();
    let e = format!("{:#}", Sequence::open_checked(&dir).unwrap_err());
    assert!(e.contains("differs from the sensor's"), "{e}");
    std::fs::write(&meta_path, good.to_string()).unwrap();
    // `dataset check --json` onto one of the sequence's files.
    let frame = dir.join("000001.safetensors");
    let before = std::fs::read(&frame).unwrap();
    let o = semradiff(&["dataset", "check", p(&dir), "--json", p(&frame)]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("would overwrite the input"));
    assert_eq!(std::fs::read(&frame).unwrap(), before);
}

/// The entries of `dir`, sorted by name.
fn names(dir: &std::path::Path) -> Vec<String> {
    let mut v: Vec<String> =
        std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    v.sort();
    v
}

#[test]
fn simulate_refuses_a_file_or_a_link_up_front_and_cleans_up_after_killed_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let t = |n: &str| tmp.path().join(n);
    // --out FILE --force: refused before simulating, nothing left behind.
    std::fs::write(t("notes.txt"), "mine").unwrap();
    let o = semradiff(&["simulate", "--preset", "tiny", "--frames", "2", "--force", "--out", p(&t("notes.txt"))]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.contains("exists and is not a directory") && !String::from_utf8_lossy(&o.stdout).contains("scene:"),
        "{e}"
    );
    assert_eq!(std::fs::read_to_string(t("notes.txt")).unwrap(), "mine");
    assert_eq!(names(tmp.path()), ["notes.txt"]);
    // A symbolic link is refused (it used to be replaced by a directory).
    std::fs::create_dir(t("real")).unwrap();
    std::os::unix::fs::symlink(t("real"), t("link")).unwrap();
    let o = semradiff(&["simulate", "--preset", "tiny", "--frames", "2", "--force", "--out", p(&t("link"))]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("is a symbolic link"), "{e}");
    assert!(std::fs::symlink_metadata(t("link")).unwrap().file_type().is_symlink());
    // Staging directories of killed runs: a dead process's are removed by
    // the next run, a live one's (this test's parent) are kept.
    let dead = format!(".seq.partial-{}-0", i32::MAX);
    let old_style = format!(".seq.partial-{}", i32::MAX);
    let live = format!(".seq.partial-{}-0", std::os::unix::process::parent_id());
    for n in [&dead, &old_style, &live] {
        std::fs::create_dir(t(n)).unwrap();
        std::fs::write(t(n).join("000000.safetensors"), "half").unwrap();
    }
    // Missing parents are created, and `1 thread` is singular.
    let o = semradiff(&["simulate", "--preset", "tiny", "--frames", "1", "--threads", "1", "--out", p(&t("seq"))]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.contains(", 1 thread)"), "{out}");
    assert_eq!(names(tmp.path()), [live.as_str(), "link", "notes.txt", "real", "seq"]);
    let o = semradiff(&["simulate", "--preset", "tiny", "--frames", "1", "--out", p(&t("a/b/seq"))]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(t("a/b/seq/sequence.json").is_file());
}

#[test]
fn render_checks_every_frame_first_and_publishes_only_complete_sets() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("seq");
    std::fs::create_dir(&dir).unwrap();
    write_sequence(&tiny(4, 3), &dir, CubeDtype::F32, 2, false).unwrap();
    let before = names(&dir);
    // A frame that does not exist: refused before anything is written.
    let o = semradiff(&["render", p(&dir), "--frame", "0", "--frame", "7"]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("--frame 7") && e.contains("0..3"), "{e}");
    assert_eq!(names(&dir), before, "no render/ folder, no PNG");
    // A frame that fails while rendering (a corrupt file): no PNG of the
    // frames before it reaches the final folder, no staging is left.
    let f2 = dir.join("000002.safetensors");
    let good = std::fs::read(&f2).unwrap();
    std::fs::write(&f2, &good[..good.len() / 2]).unwrap();
    let o = semradiff(&["render", p(&dir), "--all"]);
    assert!(!o.status.success());
    assert_eq!(names(&dir), before);
    assert_eq!(names(tmp.path()), ["seq"]);
    std::fs::write(&f2, &good).unwrap();
    // Rendering adds to the folder: other frames' PNGs are kept.
    let o = semradiff(&["render", p(&dir), "--frame", "2"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = semradiff(&["render", p(&dir), "--frame", "0", "--frame", "1"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(names(&dir.join("render")), ["000000.png", "000001.png", "000002.png"]);
    assert_eq!(names(tmp.path()), ["seq"]);
}

#[test]
fn dataset_check_problems_exit_with_the_gate_code() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("seq");
    std::fs::create_dir(&dir).unwrap();
    write_sequence(&tiny(2, 2), &dir, CubeDtype::F32, 2, false).unwrap();
    let o = semradiff(&["dataset", "check", "--quick", p(&dir)]);
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    let seq = Sequence::open(&dir).unwrap();
    let mut f = seq.frame(0).unwrap();
    f.lidar_label[0] = 9;
    dataset::write_frame(&dir, 0, &f, CubeDtype::F32).unwrap();
    let o = semradiff(&["dataset", "check", "--quick", p(&dir)]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(3), "problems found: {e}");
    assert!(e.contains("1 problem(s)"), "{e}");
    // A directory that is not a sequence at all is an error (1).
    let o = semradiff(&["dataset", "check", p(&tmp.path().join("missing"))]);
    assert_eq!(o.status.code(), Some(1), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn the_readme_example_folders_are_ignored_by_git() {
    let gitignore =
        std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../.gitignore")).unwrap();
    let lines: Vec<&str> = gitignore.lines().map(str::trim).collect();
    for folder in ["/data/", "/semradiff-demo/"] {
        assert!(lines.contains(&folder), "{folder} missing from .gitignore");
    }
}
