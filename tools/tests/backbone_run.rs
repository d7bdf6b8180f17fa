//! `semradiff backbone-run` end to end on the tiny golden (tests/golden).

mod common;
use common::semradiff;
use semradiff_runtime::kernels::{runnable_isas, Isa};
use semradiff_tools::ptv3_io::safetensors_source::SafetensorsSource;
use std::path::{Path, PathBuf};

fn golden(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/golden").join(name)
}

/// `backbone-run` on the tiny golden with `cfg`, writing `out`, plus `extra` arguments.
fn backbone_run(cfg: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let w = golden("ptv3_tiny_weights.safetensors");
    let input = golden("ptv3_tiny_io.safetensors");
    let mut args = vec![
        "backbone-run",
        "--config",
        cfg.to_str().unwrap(),
        "--weights",
        w.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    semradiff(&args)
}

fn config_file(dir: &Path, extra: &str) -> PathBuf {
    let io = SafetensorsSource::open(&golden("ptv3_tiny_io.safetensors")).unwrap();
    let cfg = io.meta("config").unwrap().trim_end_matches('}').to_string() + extra + "}";
    let p = dir.join("PTV3.json");
    std::fs::write(&p, cfg).unwrap();
    p
}

#[test]
fn reproduces_the_reference_stage_by_stage() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config_file(dir.path(), r#", "drop_path": 0.3, "enable_flash": true"#);
    let out = dir.path().join("out.safetensors");
    let input = golden("ptv3_tiny_io.safetensors");
    let r = backbone_run(&cfg, &out, &["--prefix", "backbone.", "--threads", "2"]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let got = SafetensorsSource::open(&out).unwrap();
    let want = SafetensorsSource::open(&input).unwrap();
    let (a, shape) = got.f32s("feat").unwrap();
    let (b, _) = want.f32s("out.feat").unwrap();
    assert_eq!(shape, vec![b.len() / 16, 16]);
    let err = a.iter().zip(&b).map(|(x, y)| (x - y).abs() / y.abs().max(1.0)).fold(0.0f32, f32::max);
    assert!(err <= 1e-4, "final output error {err}");
    for key in ["embedding.feat", "enc0.feat", "enc1.feat", "enc2.feat", "dec0.feat", "dec1.feat"] {
        assert!(got.entry(key).is_some(), "{key} missing from the output");
    }
    // Level 0 keeps input row order: the encoder's level-0 grid_coord is the input.
    assert_eq!(got.i32_rows3("enc0.grid_coord").unwrap(), want.i32_rows3("grid_coord").unwrap());
    let (e2, _) = got.f32s("enc2.feat").unwrap();
    let (r2, _) = want.f32s("out.enc2.feat").unwrap();
    assert_eq!(e2.len(), r2.len());
}

#[test]
fn wrong_prefix_lists_every_offending_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config_file(dir.path(), "");
    let out = dir.path().join("out.safetensors");
    let r = backbone_run(&cfg, &out, &[]);
    assert!(!r.status.success());
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("Missing embedding.stem.conv.weight"), "{err}");
    assert!(err.contains("Extra backbone.embedding.stem.conv.weight"), "{err}");
    assert!(!out.exists());
}

#[test]
fn unsupported_keys_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config_file(dir.path(), r#", "enable_rpe": true"#);
    let out = dir.path().join("o.safetensors");
    let r = backbone_run(&cfg, &out, &[]);
    assert!(!r.status.success());
    assert!(String::from_utf8_lossy(&r.stderr).contains("enable_rpe"));
}

/// `backbone-run` of the tiny golden with `cfg`, the kernels capped at `isa`
/// (`SEMRADIFF_ISA`).
fn backbone_run_on(isa: &str, cfg: &Path, out: &Path) -> std::process::Output {
    let w = golden("ptv3_tiny_weights.safetensors");
    let input = golden("ptv3_tiny_io.safetensors");
    std::process::Command::new(env!("CARGO_BIN_EXE_semradiff"))
        .env("SEMRADIFF_ISA", isa)
        .args(["backbone-run", "--prefix", "backbone."])
        .arg("--config")
        .arg(cfg)
        .arg("--weights")
        .arg(w)
        .arg("--input")
        .arg(input)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

#[test]
fn extreme_finite_scores_give_the_reference_answer_on_every_isa() {
    // qk_scale 1e30: attention scores near 1e31, finite in f32, so softmax is
    // one-hot. Pointcept's PyTorch PTv3 gives finite features (max |x| 4.63)
    // on this golden, and so must every kernel set: the AVX-512 exponential
    // once turned the finite 2e31 score spreads into NaN (issue 16).
    let dir = tempfile::tempdir().unwrap();
    let cfg = config_file(dir.path(), r#", "qk_scale": 1e30"#);
    let mut outs: Vec<(Isa, Vec<f32>)> = Vec::new();
    for isa in runnable_isas("backbone-run qk_scale 1e30") {
        let out = dir.path().join(format!("o-{}.safetensors", isa.name()));
        let r = backbone_run_on(isa.name(), &cfg, &out);
        assert!(r.status.success(), "{isa:?}: {}", String::from_utf8_lossy(&r.stderr));
        let (feat, _) = SafetensorsSource::open(&out).unwrap().f32s("feat").unwrap();
        assert!(feat.iter().all(|x| x.is_finite()), "{isa:?}: non-finite output");
        let peak = feat.iter().fold(0.0f32, |m, x| m.max(x.abs()));
        assert!(peak > 1.0 && peak < 10.0, "{isa:?}: max |x| {peak} (PyTorch: 4.63)");
        outs.push((isa, feat));
    }
    // The PyTorch reference on the same weights and input
    // (tools/reference/make_goldens.py --only qk1e30).
    let want = SafetensorsSource::open(&golden("ptv3_tiny_qk1e30_out.safetensors")).unwrap();
    let (want, _) = want.f32s("out.feat").unwrap();
    for (isa, feat) in &outs {
        assert_eq!(feat.len(), want.len(), "{isa:?}");
        let err = feat.iter().zip(&want).map(|(x, y)| (x - y).abs() / y.abs().max(1.0)).fold(0.0f32, f32::max);
        assert!(err <= 1e-4, "{isa:?} vs PyTorch: {err}");
    }
    // Scores that do overflow f32 (qk_scale 1e38: infinite scores) end in
    // the documented error on every kernel set, and write nothing.
    let cfg = config_file(dir.path(), r#", "qk_scale": 1e38"#);
    for isa in runnable_isas("backbone-run qk_scale 1e38") {
        let out = dir.path().join("inf.safetensors");
        let r = backbone_run_on(isa.name(), &cfg, &out);
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(!r.status.success() && err.contains("NaN or infinity") && !out.exists(), "{isa:?}: {err}");
    }
}

#[test]
fn an_unknown_or_unavailable_kernel_set_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config_file(dir.path(), "");
    let out = dir.path().join("o.safetensors");
    let run = |isa: &str| backbone_run_on(isa, &cfg, &out);
    let err = String::from_utf8_lossy(&run("sse9").stderr).into_owned();
    assert!(err.contains("SEMRADIFF_ISA=sse9: unknown kernel set"), "{err}");
    // The other architecture's kernels are never available.
    let foreign = if cfg!(target_arch = "aarch64") { "avx2" } else { "neon" };
    let err = String::from_utf8_lossy(&run(foreign).stderr).into_owned();
    assert!(err.contains("this CPU does not run the"), "{err}");
    assert!(!out.exists());
}

#[test]
fn an_output_over_an_input_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    // --out onto the configuration file.
    let cfg = config_file(dir.path(), "");
    let before = std::fs::read(&cfg).unwrap();
    let r = backbone_run(&cfg, &cfg, &["--prefix", "backbone."]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success() && err.contains("would overwrite the input"), "{err}");
    assert_eq!(std::fs::read(&cfg).unwrap(), before);
}

#[test]
fn the_output_is_staged_under_a_hidden_name_never_over_a_users_file() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = config_file(dir.path(), "");
    // `out.partial` is what the output used to be staged to (and then renamed away).
    let mine = dir.path().join("out.partial");
    std::fs::write(&mine, b"my notes").unwrap();
    // Missing parents are created, as by every command.
    let out = dir.path().join("new/sub/out.safetensors");
    let r = backbone_run(&cfg, &out, &["--prefix", "backbone."]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(SafetensorsSource::open(&out).unwrap().entry("feat").is_some());
    let out2 = dir.path().join("out.safetensors");
    let r = backbone_run(&cfg, &out2, &["--prefix", "backbone."]);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    assert_eq!(std::fs::read(&mine).unwrap(), b"my notes");
    let mut names: Vec<String> =
        std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert_eq!(names, ["PTV3.json", "new", "out.partial", "out.safetensors"]);
    // A symbolic link as --out is refused, as by every command.
    let link = dir.path().join("link.safetensors");
    std::os::unix::fs::symlink(&mine, &link).unwrap();
    let r = backbone_run(&cfg, &link, &["--prefix", "backbone."]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert_eq!(r.status.code(), Some(1), "{err}");
    assert!(err.contains("is a symbolic link"), "{err}");
    assert_eq!(std::fs::read(&mine).unwrap(), b"my notes");
}
