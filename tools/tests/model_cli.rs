//! `semradiff init-model`, `mem` and `run` end to end on the `tiny` preset.

mod common;
use common::{err, ok, p, semradiff};
use semradiff_tools::model_io::ModelFile;

#[test]
fn init_model_mem_and_run_work_together() {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("tiny.safetensors");
    let out = ok(&semradiff(&["init-model", "--preset", "tiny", "--seed", "3", "--out", p(&model)]));
    assert!(out.contains("0.58 M parameters"), "{out}");
    // Refuses to overwrite.
    assert!(err(&semradiff(&["init-model", "--preset", "tiny", "--out", p(&model)])).contains("--force"));
    let file = ModelFile::open(&model).unwrap();
    assert_eq!(file.parsed.preset, "tiny");
    assert_eq!(file.config(), &semradiff_runtime::semradiff::model::ModelConfig::preset("tiny").unwrap());

    // mem from the configuration alone, and measured: planned == used.
    let mem = ok(&semradiff(&["mem", "--model", p(&model), "--measure", "--json"]));
    let v: serde_json::Value = serde_json::from_str(&mem).unwrap();
    assert_eq!(v["total"], v["measured_high_water"], "{mem}");
    let preset = ok(&semradiff(&["mem", "--preset", "tiny", "--json"]));
    let w: serde_json::Value = serde_json::from_str(&preset).unwrap();
    assert_eq!(v["total"], w["total"]);
    let text = ok(&semradiff(&["mem", "--preset", "ours-m", "--threads", "2"]));
    assert!(text.contains("M = 45000 voxels") && text.contains("Stage II"), "{text}");
    // int8: planned == used as well, weights about a third (tiny keeps f32 stems / heads).
    let mem8 = ok(&semradiff(&["mem", "--model", p(&model), "--precision", "int8", "--measure", "--json"]));
    let v8: serde_json::Value = serde_json::from_str(&mem8).unwrap();
    assert_eq!(v8["total"], v8["measured_high_water"], "{mem8}");
    assert!(v8["weights"].as_u64().unwrap() * 2 < v["weights"].as_u64().unwrap(), "{mem8}");
    let text = ok(&semradiff(&["mem", "--preset", "ours-m", "--precision", "int8"]));
    assert!(text.contains(", int8") && text.contains("weights (packed int8 + f32)"), "{text}");

    // run on a simulated sequence.
    let seq = dir.path().join("seq");
    ok(&semradiff(&["simulate", "--preset", "tiny", "--frames", "6", "--seed", "5", "--out", p(&seq)]));
    let run1 = dir.path().join("run1");
    let text = ok(&semradiff(&["run", "--model", p(&model), "--data", p(&seq), "--out", p(&run1), "--seed", "2"]));
    assert!(text.contains("frame 5: M "), "{text}");
    assert!(text.contains("frames/s"), "{text}");
    for i in 0..6 {
        assert!(run1.join(format!("{i:06}.ply")).is_file());
        assert!(run1.join(format!("{i:06}.pcd")).is_file());
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run1.join("run.json")).unwrap()).unwrap();
    assert_eq!(summary["frames"].as_array().unwrap().len(), 6);
    assert_eq!(summary["precision"], "f32");
    assert!(text.contains("f32 weights"), "{text}");
    let n5 = summary["frames"][5]["n"].as_u64().unwrap();
    assert!(n5 > 0);
    // PCD header and point count agree with the summary.
    let pcd = std::fs::read_to_string(run1.join("000005.pcd")).unwrap();
    assert!(pcd.contains(&format!("POINTS {n5}\n")));
    assert_eq!(pcd.lines().count(), 11 + n5 as usize);
    // Two threads: the same files, byte for byte.
    let run2 = dir.path().join("run2");
    ok(&semradiff(&[
        "run",
        "--model",
        p(&model),
        "--data",
        p(&seq),
        "--out",
        p(&run2),
        "--seed",
        "2",
        "--threads",
        "2",
    ]));
    for i in 0..6 {
        let f = format!("{i:06}.ply");
        assert_eq!(std::fs::read(run1.join(&f)).unwrap(), std::fs::read(run2.join(&f)).unwrap(), "{f}");
    }
    // EDM sampler on the student (the model has no teacher), a subset of frames.
    let run3 = dir.path().join("run3");
    let text = ok(&semradiff(&[
        "run",
        "--model",
        p(&model),
        "--data",
        p(&seq),
        "--out",
        p(&run3),
        "--sampler",
        "edm:2",
        "--edm-on-student",
        "--frames",
        "2",
    ]));
    assert!(text.contains("(3 eval)") && text.contains("sampler edm:2 (student)"), "{text}");

    // Errors: unknown sampler; a model for another sensor; a corrupt model; nothing half-written.
    let bad = dir.path().join("bad");
    assert!(err(&semradiff(&["run", "--model", p(&model), "--data", p(&seq), "--out", p(&bad), "--sampler", "ddim"]))
        .contains("sampler"));
    assert!(!bad.exists());
    let oursm_cfg = dir.path().join("oursm.json");
    let cfg = semradiff_runtime::semradiff::model::ModelConfig::preset("tiny").unwrap();
    let mut paper_sensor = cfg.clone();
    paper_sensor.preprocess = semradiff_runtime::radar::PreprocessConfig::paper();
    let json = semradiff_tools::model_io::config::to_json(&paper_sensor, "tiny-on-paper");
    std::fs::write(&oursm_cfg, &json).unwrap();
    let other = dir.path().join("other.safetensors");
    let gen = semradiff_tools::model_io::generated::GeneratedWeights::for_model(&paper_sensor, 1).unwrap();
    let tensors: Vec<_> = gen.shapes().map(|(n, s)| (n.to_string(), s.to_vec(), gen.values(n).unwrap())).collect();
    semradiff_tools::model_io::file::write_safetensors(&other, &paper_sensor, "tiny-on-paper", &[], &tensors).unwrap();
    let e = err(&semradiff(&["run", "--model", p(&other), "--data", p(&seq), "--out", p(&bad)]));
    assert!(e.contains("another sensor or grid"), "{e}");
    let corrupt = dir.path().join("corrupt.safetensors");
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(&corrupt, &bytes[..bytes.len() / 2]).unwrap();
    let e = err(&semradiff(&["run", "--model", p(&corrupt), "--data", p(&seq), "--out", p(&bad)]));
    assert!(e.contains("corrupt.safetensors"), "{e}");
    assert!(!bad.exists());
}

#[test]
fn model_files_reject_unknown_tensors_and_configs() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = semradiff_runtime::semradiff::model::ModelConfig::preset("tiny").unwrap();
    let gen = semradiff_tools::model_io::generated::GeneratedWeights::for_model(&cfg, 1).unwrap();
    let mut tensors: Vec<_> = gen.shapes().map(|(n, s)| (n.to_string(), s.to_vec(), gen.values(n).unwrap())).collect();
    tensors.push(("optimizer.step".into(), vec![1], vec![0.0]));
    let path = dir.path().join("m.safetensors");
    semradiff_tools::model_io::file::write_safetensors(&path, &cfg, "tiny", &[], &tensors).unwrap();
    let e = format!("{:#}", ModelFile::open(&path).unwrap_err());
    assert!(e.contains("unknown tensor(s)") && e.contains("optimizer.step"), "{e}");
    // A stray tensor inside a stage is caught by the runtime's weight check.
    tensors.pop();
    tensors.push(("stage2.backbone.enc.enc0.block0.extra.weight".into(), vec![2], vec![0.0, 0.0]));
    semradiff_tools::model_io::file::write_safetensors(&path, &cfg, "tiny", &[], &tensors).unwrap();
    let f = ModelFile::open(&path).unwrap();
    let limits = semradiff_runtime::semradiff::model::ModelLimits::for_config(&cfg, 1);
    let mut buf = vec![0u8; semradiff_runtime::semradiff::pipeline::Pipeline::arena_bytes(&cfg, &limits).unwrap() + 64];
    let r = semradiff_runtime::semradiff::pipeline::Pipeline::new(
        &cfg,
        &limits,
        &f,
        &mut semradiff_runtime::Arena::new(&mut buf),
    );
    assert!(matches!(r, Err(semradiff_runtime::Error::WeightMismatch { extra: 1, missing: 0, .. })), "{r:?}");
    // The command line names the tensor (the runtime's error only counts it).
    let e = semradiff_tools::model_io::file::explain_load_error(r.err().unwrap(), &cfg, &f).to_string();
    assert!(e.contains("unexpected: stage2.backbone.enc.enc0.block0.extra.weight [2]"), "{e}");
    assert!(!e.contains("stage1.*"), "stage I has no problem: {e}");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_semradiff"))
        .args(["mem", "--model", path.to_str().unwrap(), "--measure"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("block0.extra.weight"), "{err}");
}

#[test]
fn a_closed_stdout_pipe_ends_the_process_without_a_panic() {
    use std::process::{Command, Stdio};
    let mut child = Command::new(env!("CARGO_BIN_EXE_semradiff"))
        .args(["mem", "--preset", "tiny"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take()); // the reader goes away before the first line
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_ne!(out.status.code(), Some(101), "a panic exit: {stderr}");
}

#[test]
fn run_creates_missing_parents_and_defaults_to_the_available_cores() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    ok(&semradiff(&["init-model", "--preset", "tiny", "--out", p(&d("m.safetensors"))]));
    ok(&semradiff(&["simulate", "--preset", "tiny", "--frames", "2", "--seed", "1", "--out", p(&d("data/seq01"))]));
    // The README's `--out out/run01` with no `out/` yet.
    let (model, data) = (d("m.safetensors"), d("data/seq01"));
    let run = |out: &str, extra: &[&str]| {
        let args = ["run", "--model", p(&model), "--data", p(&data), "--quiet", "--out", out];
        ok(&semradiff(&[&args[..], extra].concat()))
    };
    let text = run(p(&d("out/run01")), &[]);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("out/run01/run.json")).unwrap()).unwrap();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get()).clamp(1, 16);
    assert_eq!(report["threads"], cores, "the default of every command that runs work");
    let want = if cores == 1 { "1 thread," } else { " threads," };
    assert!(text.contains(want), "{text}");
    let text = run(p(&d("out/run02")), &["--threads", "1"]);
    assert!(text.contains(", 1 thread,"), "{text}");
    assert!(ok(&semradiff(&["mem", "--preset", "tiny"])).contains(", 1 thread,"));
}

/// `--version` and `mem` name the kernel set the table chose and the CPU
/// features it saw; `SEMRADIFF_ISA=generic` moves both to the portable set.
#[test]
fn version_and_mem_print_the_kernel_set() {
    use semradiff_runtime::kernels::{self, cpu};
    let best = kernels::kernel_set().name();
    let v = ok(&semradiff(&["--version"]));
    assert!(v.starts_with(&format!("semradiff {}\n", env!("CARGO_PKG_VERSION"))), "{v}");
    assert!(v.contains(&format!("kernels: {best} (cpu: ")), "{v}");
    let found = cpu::features();
    for (f, name) in cpu::Features::NAMED {
        assert_eq!(v.contains(&format!(" {name}")), found.has(f), "feature {name} in {v}");
    }
    let generic = |args: &[&str]| {
        let o = std::process::Command::new(env!("CARGO_BIN_EXE_semradiff"))
            .args(args)
            .env("SEMRADIFF_ISA", "generic")
            .output()
            .unwrap();
        ok(&o)
    };
    assert!(generic(&["--version"]).contains("kernels: generic (cpu: "), "generic cap not shown");
    let mem = ok(&semradiff(&["mem", "--preset", "tiny"]));
    assert!(mem.contains(&format!("kernels: {best} (cpu: ")), "{mem}");
    let json: serde_json::Value = serde_json::from_str(&generic(&["mem", "--preset", "tiny", "--json"])).unwrap();
    assert_eq!(json["kernels"], "generic", "{json}");
}
