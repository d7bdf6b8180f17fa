//! Hardening of the input readers (issue 16, items 2-4): only regular files
//! are read and every read is bounded; dataset checks cannot pass vacuously
//! (frames without metadata, duplicated pose lines, `rate_hz`, `cube.dtype`);
//! data errors name the file, the tensor (or frame) and the index.

mod common;
use common::{err, ok, p};
use safetensors::tensor::TensorView;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// Runs the binary with `args`, failing the test if it takes more than
/// 60 s (a FIFO opened for reading blocks forever without a writer).
fn semradiff_bounded(args: &[&str]) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_semradiff"))
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if start.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("semradiff {args:?} still runs after 60 s (blocked on a FIFO?)");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}

#[cfg(unix)]
fn mkfifo(path: &Path) {
    let st = Command::new("mkfifo").arg(path).status().expect("mkfifo");
    assert!(st.success(), "mkfifo {}", path.display());
}

/// A tiny simulated sequence of `frames` frames in `DIR/seq`.
fn sequence(dir: &Path, frames: usize) -> PathBuf {
    let seq = dir.join("seq");
    let n = frames.to_string();
    ok(&common::semradiff(&["simulate", "--preset", "tiny", "--frames", &n, "--seed", "7", "--out", p(&seq)]));
    seq
}

/// A tiny model in `DIR/model.safetensors`.
fn model(dir: &Path) -> PathBuf {
    let m = dir.join("model.safetensors");
    ok(&common::semradiff(&["init-model", "--preset", "tiny", "--seed", "1", "--out", p(&m)]));
    m
}

/// Rewrites the safetensors file `path`: `edit` may change tensors (name,
/// dtype, shape, bytes); `meta` replaces the metadata.
fn rewrite_safetensors(
    path: &Path,
    meta: Option<std::collections::HashMap<String, String>>,
    edit: &dyn Fn(&str, &mut Vec<u8>),
) {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let owned: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| {
            let mut data = v.data().to_vec();
            edit(&n, &mut data);
            (n, v.dtype(), v.shape().to_vec(), data)
        })
        .collect();
    let views: Vec<(String, TensorView<'_>)> =
        owned.iter().map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    std::fs::write(path, safetensors::serialize(views, meta).unwrap()).unwrap();
}

fn metadata_of(path: &Path) -> Option<std::collections::HashMap<String, String>> {
    let bytes = std::fs::read(path).unwrap();
    let (_, m) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    m.metadata().clone()
}

fn set_f32(data: &mut [u8], index: usize, v: f32) {
    data[4 * index..4 * index + 4].copy_from_slice(&v.to_le_bytes());
}

fn edit_json(path: &Path, edit: &dyn Fn(&mut serde_json::Value)) {
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(path, v.to_string()).unwrap();
}

#[cfg(unix)]
#[test]
fn a_fifo_among_the_cubes_or_as_the_model_is_refused_without_blocking() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::create_dir(d.join("cubes")).unwrap();
    let cfg = semradiff_runtime::radar::PreprocessConfig::tiny();
    let [r, e, a] = cfg.sensor.shape();
    semradiff_tools::io::npy::write(&d.join("cubes/000000.npy"), &[r, e, a], &vec![1.0f32; r * e * a]).unwrap();
    mkfifo(&d.join("cubes/000001.npy"));
    std::fs::write(d.join("poses.tum"), "0 0 0 0 0 0 0 1\n0.2 0 0 0 0 0 0 1\n").unwrap();
    let (cubes, out) = (d.join("cubes"), d.join("out"));
    let preprocess = |poses: &Path| {
        semradiff_bounded(&[
            "preprocess",
            "--sensor",
            "tiny",
            "--cubes",
            p(&cubes),
            "--poses",
            p(poses),
            "--out",
            p(&out),
        ])
    };
    let o = preprocess(&d.join("poses.tum"));
    let e = err(&o);
    assert!(e.contains("000001.npy") && e.contains("FIFO") && e.contains("not a regular file"), "{e}");
    assert!(!d.join("out").exists());
    // A FIFO as the poses, the sensor file and the model.
    mkfifo(&d.join("poses.fifo"));
    let o = preprocess(&d.join("poses.fifo"));
    let e = err(&o);
    assert!(e.contains("poses.fifo") && e.contains("FIFO"), "{e}");
    mkfifo(&d.join("sensor.json"));
    let e = err(&semradiff_bounded(&["mem", "--preset", "tiny", "--sensor", p(&d.join("sensor.json"))]));
    assert!(e.contains("sensor.json") && e.contains("FIFO"), "{e}");
    let fifo_model = d.join("model.fifo");
    mkfifo(&fifo_model);
    let e = err(&semradiff_bounded(&["mem", "--model", p(&fifo_model)]));
    assert!(e.contains("model.fifo") && e.contains("FIFO"), "{e}");
    let seq = sequence(d, 1);
    let e = err(&semradiff_bounded(&["run", "--model", p(&fifo_model), "--data", p(&seq), "--out", p(&d.join("o"))]));
    assert!(e.contains("model.fifo") && e.contains("FIFO"), "{e}");
    // An endless stream (a device) is refused the same way.
    let e = err(&semradiff_bounded(&["run", "--model", "/dev/zero", "--data", p(&seq), "--out", p(&d.join("o"))]));
    assert!(e.contains("/dev/zero") && e.contains("character device"), "{e}");
    // A FIFO in place of a dataset frame.
    std::fs::remove_file(seq.join("000000.safetensors")).unwrap();
    mkfifo(&seq.join("000000.safetensors"));
    let o = semradiff_bounded(&["dataset", "check", p(&seq)]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("FIFO"), "{}", String::from_utf8_lossy(&o.stdout));
    err(&o);
}

#[test]
fn oversized_inputs_are_refused_unread_naming_the_file_and_the_limit() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = sequence(d, 1);
    // Sparse files: no disk space, and nothing is read (a read would take
    // seconds and gigabytes).
    let huge = d.join("huge.safetensors");
    std::fs::File::create(&huge).unwrap().set_len((2 << 30) + 1).unwrap();
    let start = Instant::now();
    let e = err(&semradiff_bounded(&["run", "--model", p(&huge), "--data", p(&seq), "--out", p(&d.join("o"))]));
    assert!(e.contains("huge.safetensors") && e.contains("over the limit of 2147483648 bytes"), "{e}");
    let e = err(&semradiff_bounded(&["mem", "--model", p(&huge)]));
    assert!(e.contains("huge.safetensors") && e.contains("limit"), "{e}");
    assert!(start.elapsed() < Duration::from_secs(30), "the huge file was read");
    // A frame file larger than the sequence's configuration implies.
    let frame = seq.join("000000.safetensors");
    let f = std::fs::OpenOptions::new().write(true).open(&frame).unwrap();
    f.set_len(1 << 30).unwrap();
    let o = semradiff_bounded(&["dataset", "check", p(&seq)]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("000000.safetensors") && out.contains("over the limit of"), "{out}");
    err(&o);
    // A poses file longer than its frame count allows.
    let poses = seq.join("poses.tum");
    std::fs::OpenOptions::new().write(true).open(&poses).unwrap().set_len(100 << 20).unwrap();
    let e = err(&semradiff_bounded(&["dataset", "check", p(&seq)]));
    assert!(e.contains("poses.tum") && e.contains("over the limit of"), "{e}");
}

#[test]
fn frames_without_metadata_and_duplicated_pose_lines_fail_check_and_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = sequence(d, 3);
    let m = model(d);
    ok(&common::semradiff(&["dataset", "check", "--quick", p(&seq)]));
    // Frames without the `semradiff` metadata plus a duplicated pose line:
    // every frame's timestamp used to be NaN, and `|t - NaN| > 1e-6` is false.
    for i in 0..3 {
        rewrite_safetensors(&seq.join(format!("{i:06}.safetensors")), None, &|_, _| {});
    }
    let poses = std::fs::read_to_string(seq.join("poses.tum")).unwrap();
    let lines: Vec<&str> = poses.lines().filter(|l| !l.starts_with('#')).collect();
    std::fs::write(seq.join("poses.tum"), [lines[0], lines[0], lines[1]].join("\n") + "\n").unwrap();
    let o = common::semradiff(&["dataset", "check", "--quick", p(&seq)]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("no `semradiff` metadata"), "{out}");
    err(&o);
    let e = err(&common::semradiff(&["run", "--model", p(&m), "--data", p(&seq), "--out", p(&d.join("o"))]));
    assert!(e.contains("000000.safetensors") && e.contains("no `semradiff` metadata"), "{e}");
    assert!(!d.join("o").exists());

    // Malformed metadata: not JSON, a null timestamp.
    let seq2 = d.join("seq2");
    std::fs::rename(&seq, &seq2).unwrap();
    let seq = sequence(d, 3);
    let meta = |text: &str| Some(std::collections::HashMap::from([("semradiff".to_string(), text.to_string())]));
    rewrite_safetensors(&seq.join("000001.safetensors"), meta("{\"frame\": 1, \"timestamp\": null}"), &|_, _| {});
    rewrite_safetensors(&seq.join("000002.safetensors"), meta("frame 2"), &|_, _| {});
    let o = common::semradiff(&["dataset", "check", "--quick", p(&seq)]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("frame 1") && out.contains("`timestamp` is null"), "{out}");
    assert!(out.contains("frame 2") && out.contains("metadata is not JSON"), "{out}");
    err(&o);

    // Metadata intact, one pose line duplicated: caught by pose and rate.
    let seq3 = d.join("seq3");
    std::fs::rename(&seq, &seq3).unwrap();
    let seq = sequence(d, 3);
    std::fs::write(seq.join("poses.tum"), [lines[0], lines[0], lines[1]].join("\n") + "\n").unwrap();
    let o = common::semradiff(&["dataset", "check", "--quick", p(&seq)]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("frame 1 (000001.safetensors): timestamp 0.2 differs from its pose's 0"), "{out}");
    err(&o);
    let e = err(&common::semradiff(&["run", "--model", p(&m), "--data", p(&seq), "--out", p(&d.join("o"))]));
    assert!(e.contains("frame 1 (000001.safetensors)") && e.contains("differs from its pose's"), "{e}");
    // Frame timestamps that disagree with frame index / rate_hz, even when the
    // poses agree with them.
    edit_json(&seq.join("sequence.json"), &|v| v["rate_hz"] = 10.0.into());
    let lines: Vec<String> = (0..3).map(|i| lines[i].to_string()).collect();
    std::fs::write(seq.join("poses.tum"), lines.join("\n") + "\n").unwrap();
    let o = common::semradiff(&["dataset", "check", "--quick", p(&seq)]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("timestamp 0.2 is not frame 1 / rate_hz 10 = 0.1 s"), "{out}");
    err(&o);
}

#[test]
fn a_non_positive_rate_and_a_dtype_mismatch_fail_check() {
    let dir = tempfile::tempdir().unwrap();
    let seq = sequence(dir.path(), 2);
    let meta = seq.join("sequence.json");
    let good = std::fs::read_to_string(&meta).unwrap();
    for rate in [0.0, -5.0] {
        edit_json(&meta, &|v| v["rate_hz"] = rate.into());
        let o = common::semradiff(&["dataset", "check", "--quick", p(&seq)]);
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(out.contains(&format!("rate_hz {rate} is not a positive finite frame rate")), "{out}");
        err(&o);
        // The commands that consume a sequence refuse it too.
        let e = format!("{:#}", semradiff_tools::dataset::Sequence::open_checked(&seq).unwrap_err());
        assert!(e.contains("rate_hz"), "{e}");
    }
    std::fs::write(&meta, &good).unwrap();
    ok(&common::semradiff(&["dataset", "check", "--quick", p(&seq)]));
    // The frames hold f32 cubes; sequence.json says f16.
    edit_json(&meta, &|v| v["cube"]["dtype"] = "f16".into());
    let o = common::semradiff(&["dataset", "check", "--quick", p(&seq)]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("000000.safetensors") && out.contains("stored as F32") && out.contains("cube.dtype is F16"),
        "{out}"
    );
    err(&o);
}

#[test]
fn nan_errors_name_the_file_the_tensor_and_the_index() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let seq = sequence(d, 3);
    let m = model(d);
    // A NaN weight: the model file, the tensor and the index.
    let bad_model = d.join("nan-model.safetensors");
    std::fs::copy(&m, &bad_model).unwrap();
    let first = {
        let bytes = std::fs::read(&m).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let mut names: Vec<String> = st.names().into_iter().map(String::from).collect();
        names.sort();
        names.into_iter().find(|n| n.ends_with(".weight")).unwrap()
    };
    let target = first.clone();
    rewrite_safetensors(&bad_model, metadata_of(&m), &move |n, data| {
        if n == target {
            set_f32(data, 3, f32::NAN);
        }
    });
    // A weight beyond the f16 range, loaded in f16: the runtime's error gets the tensor.
    let big_model = d.join("big-model.safetensors");
    std::fs::copy(&m, &big_model).unwrap();
    let target = first.clone();
    rewrite_safetensors(&big_model, metadata_of(&m), &move |n, data| {
        if n == target {
            set_f32(data, 2, 1e6);
        }
    });
    let e = err(&common::semradiff(&["mem", "--model", p(&big_model), "--precision", "f16", "--measure"]));
    assert!(e.contains("f16 range") && e.contains(&format!("tensor `{first}` holds 1000000 at flat index 2")), "{e}");
    assert!(e.contains(&format!("loading the model {}", big_model.display())), "the file is named: {e}");
    let e = err(&common::semradiff(&["run", "--model", p(&bad_model), "--data", p(&seq), "--out", p(&d.join("o"))]));
    assert!(
        e.contains("nan-model.safetensors") && e.contains(&format!("tensor `{first}` holds NaN at flat index 3")),
        "{e}"
    );
    // A NaN cube value in frame 2: the frame, its file, the tensor and the index.
    let frame = seq.join("000002.safetensors");
    rewrite_safetensors(&frame, metadata_of(&frame), &|n, data| {
        if n == "cube" {
            set_f32(data, 6405, f32::NAN);
        }
    });
    let e = err(&common::semradiff(&["run", "--model", p(&m), "--data", p(&seq), "--out", p(&d.join("o"))]));
    assert!(
        e.contains("frame 2 (000002.safetensors)") && e.contains("tensor `cube` holds NaN at flat index 6405"),
        "{e}"
    );
    let o = common::semradiff(&["dataset", "check", "--quick", p(&seq)]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("frame 2 (000002.safetensors)") && out.contains("tensor `cube` holds NaN at flat index 6405"),
        "{out}"
    );
    err(&o);
}

#[test]
fn backbone_run_input_errors_name_the_file_and_the_tensor() {
    let golden = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/golden");
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let io = golden.join("ptv3_tiny_io.safetensors");
    let src = semradiff_tools::ptv3_io::safetensors_source::SafetensorsSource::open(&io).unwrap();
    let cfg = d.join("PTV3.json");
    std::fs::write(&cfg, src.meta("config").unwrap()).unwrap();
    let input = d.join("in.safetensors");
    std::fs::copy(&io, &input).unwrap();
    rewrite_safetensors(&input, None, &|n, data| {
        if n == "feat" {
            set_f32(data, 5, f32::NAN);
        }
    });
    let weights = golden.join("ptv3_tiny_weights.safetensors");
    let run = |w: &Path, i: &Path| {
        common::semradiff(&[
            "backbone-run",
            "--config",
            p(&cfg),
            "--weights",
            p(w),
            "--input",
            p(i),
            "--out",
            p(&d.join("out.safetensors")),
            "--prefix",
            "backbone.",
        ])
    };
    let e = err(&run(&weights, &input));
    assert!(e.contains("in.safetensors") && e.contains("tensor `feat` holds NaN at flat index 5"), "{e}");
    // A missing tensor names the file as well.
    let no_feat = d.join("no-feat.safetensors");
    std::fs::copy(&io, &no_feat).unwrap();
    let bytes = std::fs::read(&no_feat).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let kept: Vec<(String, TensorView<'_>)> = st.tensors().into_iter().filter(|(n, _)| n != "feat").collect();
    std::fs::write(&no_feat, safetensors::serialize(kept, None).unwrap()).unwrap();
    let e = err(&run(&weights, &no_feat));
    assert!(e.contains("no-feat.safetensors") && e.contains("feat"), "{e}");
    // A NaN weight: the weights file, the tensor and the index.
    let bad_w = d.join("w.safetensors");
    std::fs::copy(&weights, &bad_w).unwrap();
    let name = {
        let b = std::fs::read(&weights).unwrap();
        let st = safetensors::SafeTensors::deserialize(&b).unwrap();
        let mut names: Vec<String> = st
            .tensors()
            .into_iter()
            .filter(|(n, v)| n.ends_with(".weight") && v.dtype() == safetensors::Dtype::F32)
            .map(|(n, _)| n)
            .collect();
        names.sort();
        names[0].clone()
    };
    let target = name.clone();
    rewrite_safetensors(&bad_w, metadata_of(&weights), &move |n, data| {
        if n == target {
            set_f32(data, 0, f32::INFINITY);
        }
    });
    let e = err(&run(&bad_w, &io));
    assert!(e.contains("w.safetensors") && e.contains(&format!("tensor `{name}` holds inf at flat index 0")), "{e}");
}
