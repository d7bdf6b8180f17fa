//! `semradiff export` and `semradiff quant-check` end to end on the `tiny`
//! preset: f32 round trip, f16 / int8 agreement bounds, corrupt blobs,
//! release gating.

mod common;
use common::{err, ok, p, semradiff};
use std::path::Path;

fn report(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn exports_round_trip_and_stay_within_their_bounds() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    let model = d("tiny.safetensors");
    ok(&semradiff(&["init-model", "--preset", "tiny", "--seed", "7", "--out", p(&model)]));
    let seq = d("seq");
    ok(&semradiff(&["simulate", "--preset", "tiny", "--frames", "6", "--seed", "3", "--out", p(&seq)]));
    let run = |m: &Path, out: &str| {
        ok(&semradiff(&["run", "--model", p(m), "--data", p(&seq), "--out", p(&d(out)), "--seed", "4", "--quiet"]));
    };
    run(&model, "r_st");

    // f32 without folding: the same output bytes as the safetensors file.
    let f32_blob = d("tiny_f32.srb");
    let table =
        ok(&semradiff(&["export", "--weights", p(&model), "--dtype", "f32", "--no-fold-bn", "--out", p(&f32_blob)]));
    assert!(table.contains("stage2.backbone.enc.enc0.block0.emb_proj.weight"), "{table}");
    assert!(table.contains("254 tensors"), "{table}");
    run(&f32_blob, "r_f32");
    for i in 0..6 {
        let f = format!("{i:06}.ply");
        assert_eq!(std::fs::read(d("r_st").join(&f)).unwrap(), std::fs::read(d("r_f32").join(&f)).unwrap(), "{f}");
    }

    // Folded f32, f16, int8: agreement with f32 measured by quant-check.
    // int8 on this random-init model: 96.86 % of 4 173 voxels (97.00 % when
    // the export also quantized the sigma-embedding MLP; the stage SQNRs
    // differ by <= 0.02 dB: six near-tie argmax flips), so the bound is 96.5.
    let mut agreement = Vec::new();
    for (dtype, min_agree, min_sqnr) in [("f32", 99.9, 60.0), ("f16", 99.0, 35.0), ("int8", 96.5, 20.0)] {
        let blob = d(&format!("tiny_{dtype}_fold.srb"));
        let out = ok(&semradiff(&["export", "--weights", p(&model), "--dtype", dtype, "--out", p(&blob), "--quiet"]));
        assert!(out.contains("BatchNorm folded: 14 fully"), "{out}");
        let json = d(&format!("qc_{dtype}.json"));
        ok(&semradiff(&[
            "quant-check",
            "--weights",
            p(&model),
            "--blob",
            p(&blob),
            "--data",
            p(&seq),
            "--json",
            p(&json),
            "--min-label-agreement",
            &min_agree.to_string(),
            "--max-miou-drop",
            "0.5",
        ]));
        let r = report(&json);
        let a = r["final_label_agreement"].as_f64().unwrap();
        assert!(a >= min_agree, "{dtype}: {a}");
        assert!(r["stage1_label_agreement"].as_f64().unwrap() >= min_agree, "{dtype}: {r}");
        let mut checked = 0;
        for l in r["layers"].as_array().unwrap() {
            let sq = l["sqnr_db"].as_f64().unwrap_or(f64::INFINITY);
            let matched = l["unmatched_rows"].as_u64() == Some(0);
            assert!(matched || l["name"].as_str().unwrap().starts_with("stage2"), "{dtype}: {l}");
            // A Stage I decision that flips under quantization gives Stage II
            // another point set in that frame (other neighbourhoods for every
            // row), so the per-layer SQNR of such a layer is no quantization
            // measure; the label agreements above bound those layers' effect.
            if matched {
                assert!(sq >= min_sqnr, "{dtype}: {l}");
                checked += 1;
            }
        }
        assert!(checked >= 6, "{dtype}: every Stage I layer is SQNR-checked ({checked})");
        // Folded f32 flips nothing: all 12 layers, Stage II included, are checked.
        assert!(dtype != "f32" || checked == 12, "f32: only {checked} of 12 layers matched");
        assert_eq!(r["layers"].as_array().unwrap().len(), 12, "6 stages per network");
        agreement.push(a);
        let size = std::fs::metadata(&blob).unwrap().len();
        match dtype {
            "f16" => assert!(size < 1_300_000, "{size}"),
            "int8" => assert!(size < 800_000, "{size}"),
            _ => {}
        }
    }
    assert!(agreement[1] >= agreement[2]);

    // An f16 blob runs in f16 (packed halves in the arena): its planned
    // weights are about half those of the same blob planned in f32, and the
    // planner's figure is what loading it uses (`--measure`).
    let f16_blob = d("tiny_f16_fold.srb");
    let text = ok(&semradiff(&["mem", "--model", p(&f16_blob), "--measure"]));
    assert!(text.contains(", 1 thread, f16") && text.contains("weights (packed f16 + f32)"), "{text}");
    let plan = |extra: &[&str]| {
        let mut args = vec!["mem", "--model", p(&f16_blob), "--json", "--measure"];
        args.extend_from_slice(extra);
        let v: serde_json::Value = serde_json::from_str(&ok(&semradiff(&args))).unwrap();
        assert_eq!(v["measured_high_water"], v["total"], "{v}");
        v["weights"].as_f64().unwrap()
    };
    let (w16, w32) = (plan(&[]), plan(&["--precision", "f32"]));
    assert!(w32 / w16 > 1.8 && w32 / w16 < 2.0, "weights f32 {w32} vs f16 {w16}");
    for (blob, want) in [("tiny_f16_fold.srb", "f16"), ("tiny_int8_fold.srb", "int8"), ("tiny_f32.srb", "f32")] {
        let out = format!("r_precision_{want}");
        run(&d(blob), &out);
        let summary: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d(&out).join("run.json")).unwrap()).unwrap();
        assert_eq!(summary["precision"], want, "{blob}");
    }

    // The opt-in int8 attention core: `run --int8-attention` on an int8
    // blob runs `int8-attn`, `quant-check --int8-attention` measures it
    // (looser than int8: its scores are int8 as well), `mem` plans it with
    // the planner's figure measured, and any other model is refused.
    let int8_blob = d("tiny_int8_fold.srb");
    let args = ["run", "--model", p(&int8_blob), "--data", p(&seq), "--seed", "4", "--quiet", "--int8-attention"];
    ok(&semradiff(&[&args[..], &["--out", p(&d("r_attn"))]].concat()));
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("r_attn").join("run.json")).unwrap()).unwrap();
    assert_eq!(summary["precision"], "int8-attn");
    let json = d("qc_int8_attn.json");
    let qc = ok(&semradiff(&[
        "quant-check",
        "--weights",
        p(&model),
        "--blob",
        p(&int8_blob),
        "--data",
        p(&seq),
        "--int8-attention",
        "--json",
        p(&json),
        "--min-label-agreement",
        "95",
    ]));
    assert!(qc.contains("(int8-attn)"), "{qc}");
    let r = report(&json);
    assert_eq!(r["blob_precision"], "int8-attn");
    assert!(r["final_label_agreement"].as_f64().unwrap() >= 95.0, "{r}");
    for l in r["layers"].as_array().unwrap() {
        assert!(l["sqnr_db"].as_f64().unwrap_or(f64::INFINITY) >= 15.0, "int8-attn: {l}");
    }
    let text = ok(&semradiff(&["mem", "--model", p(&int8_blob), "--precision", "int8-attn", "--measure"]));
    assert!(text.contains(", 1 thread, int8-attn") && text.contains("= plan"), "{text}");
    let e = err(&semradiff(&[
        "run",
        "--model",
        p(&model),
        "--data",
        p(&seq),
        "--int8-attention",
        "--out",
        p(&d("r_attn_f32")),
    ]));
    assert!(e.contains("--int8-attention needs an int8 blob") && e.contains("f32"), "{e}");

    // The gate fails loudly.
    let blob = d("tiny_int8_fold.srb");
    let e = err(&semradiff(&[
        "quant-check",
        "--weights",
        p(&model),
        "--blob",
        p(&blob),
        "--data",
        p(&seq),
        "--min-label-agreement",
        "100.5",
    ]));
    assert!(e.contains("quant-check failed") && e.contains("below 100.5"), "{e}");
    // A gate over nothing fails too: the same sequence with every cube zero
    // (no voxel kept by either run) used to pass any threshold.
    let zseq = d("zseq");
    ok(&semradiff(&["simulate", "--preset", "tiny", "--frames", "6", "--seed", "3", "--out", p(&zseq)]));
    let zs = semradiff_tools::dataset::Sequence::open(&zseq).unwrap();
    for i in 0..zs.len() {
        let mut f = zs.frame(i).unwrap();
        f.cube.iter_mut().for_each(|v| *v = 0.0);
        (f.cfar_flat, f.cfar_power) = (Vec::new(), Vec::new());
        semradiff_tools::dataset::write_frame(&zseq, i, &f, semradiff_tools::dataset::CubeDtype::F32).unwrap();
    }
    let args = ["quant-check", "--weights", p(&model), "--blob", p(&blob), "--data", p(&zseq)];
    let e = err(&semradiff(&[&args[..], &["--min-label-agreement", "99"]].concat()));
    assert!(e.contains("nothing to compare"), "{e}");
    ok(&semradiff(&args));

    // Corrupt and truncated blobs are refused with the reason.
    let mut bytes = std::fs::read(&blob).unwrap();
    let n = bytes.len();
    bytes[n - 100] ^= 0x40;
    std::fs::write(d("corrupt.srb"), &bytes).unwrap();
    let e = err(&semradiff(&["run", "--model", p(&d("corrupt.srb")), "--data", p(&seq), "--out", p(&d("x"))]));
    assert!(e.contains("corrupt") || e.contains("CRC"), "{e}");
    std::fs::write(d("short.srb"), &bytes[..n / 3]).unwrap();
    let e = err(&semradiff(&["run", "--model", p(&d("short.srb")), "--data", p(&seq), "--out", p(&d("x"))]));
    assert!(e.contains("invalid blob"), "{e}");
    assert!(!d("x").exists());
}

#[test]
fn export_reports_every_bad_tensor_and_honours_prefixes() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = semradiff_runtime::semradiff::model::ModelConfig::preset("tiny").unwrap();
    let gen = semradiff_tools::model_io::generated::GeneratedWeights::for_model(&cfg, 1).unwrap();
    // A checkpoint whose stages live under `model.s1.` / `model.s2.`, with one tensor missing.
    let tensors: Vec<_> = gen
        .shapes()
        .filter(|(n, _)| *n != "stage1.sem_head.bias")
        .map(|(n, s)| {
            let renamed = n.replacen("stage1.", "model.s1.", 1).replacen("stage2.", "model.s2.", 1);
            (renamed, s.to_vec(), gen.values(n).unwrap())
        })
        .collect();
    let w = dir.path().join("w.safetensors");
    semradiff_tools::model_io::file::write_safetensors(&w, &cfg, "tiny", &[], &tensors).unwrap();
    let out = dir.path().join("m.srb");
    let e = err(&semradiff(&[
        "export",
        "--weights",
        p(&w),
        "--dtype",
        "int8",
        "--stage1-prefix",
        "model.s1.",
        "--stage2-prefix",
        "model.s2.",
        "--out",
        p(&out),
    ]));
    assert!(e.contains("Missing model.s1.sem_head.bias"), "{e}");
    assert!(!out.exists());
    // With the default prefixes nothing matches: every tensor is listed as missing.
    let e = err(&semradiff(&["export", "--weights", p(&w), "--dtype", "f32", "--out", p(&out)]));
    assert!(e.contains("Missing stage1.backbone.embedding.stem.conv.weight"), "{e}");
}

#[test]
fn outputs_never_replace_an_input_or_leave_a_partial_file() {
    let dir = tempfile::tempdir().unwrap();
    let m = dir.path().join("m.safetensors");
    ok(&semradiff(&["init-model", "--preset", "tiny", "--out", p(&m)]));
    let before = std::fs::read(&m).unwrap();
    let e = err(&semradiff(&["export", "--weights", p(&m), "--dtype", "f32", "--out", p(&m), "--force"]));
    assert!(e.contains("is one of the inputs"), "{e}");
    assert_eq!(std::fs::read(&m).unwrap(), before);
    // A blob where a safetensors checkpoint is expected is named as such.
    let blob = dir.path().join("m.srb");
    ok(&semradiff(&["export", "--weights", p(&m), "--dtype", "int8", "--out", p(&blob), "--quiet"]));
    let e =
        err(&semradiff(&["export", "--weights", p(&blob), "--dtype", "f32", "--out", p(&dir.path().join("x.srb"))]));
    assert!(e.contains("m.srb: a semradiff weight blob (`export` output), not a safetensors file"), "{e}");
    // A directory where the output file should go: refused, nothing left over.
    let d = dir.path().join("d");
    std::fs::create_dir(&d).unwrap();
    for args in [
        vec!["init-model", "--preset", "tiny", "--force", "--out", p(&d)],
        vec!["export", "--weights", p(&m), "--dtype", "int8", "--force", "--out", p(&d)],
    ] {
        let e = err(&semradiff(&args));
        assert!(e.contains("is a directory"), "{args:?}: {e}");
    }
    let names: Vec<String> =
        std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    assert!(names.iter().all(|n| !n.contains("partial")), "{names:?}");
}

#[test]
fn file_outputs_never_destroy_a_users_file_of_the_old_staging_name() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    // A model named `model.partial`: `export --out model.srb` used to stage
    // its blob into `model.partial` (the input) and rename it away.
    ok(&semradiff(&["init-model", "--preset", "tiny", "--out", p(&d("model.partial"))]));
    let weights = std::fs::read(d("model.partial")).unwrap();
    ok(&semradiff(&[
        "export",
        "--weights",
        p(&d("model.partial")),
        "--dtype",
        "int8",
        "--quiet",
        "--out",
        p(&d("model.srb")),
    ]));
    assert_eq!(std::fs::read(d("model.partial")).unwrap(), weights, "the input survives");
    assert!(semradiff_tools::model_io::ModelFile::open(&d("model.srb")).is_ok());
    // `init-model --out notes.safetensors` used to overwrite and delete `notes.partial`.
    std::fs::write(d("notes.partial"), "my notes").unwrap();
    ok(&semradiff(&["init-model", "--preset", "tiny", "--out", p(&d("notes.safetensors"))]));
    ok(&semradiff(&["init-model", "--preset", "tiny", "--force", "--out", p(&d("notes.safetensors"))]));
    assert_eq!(std::fs::read_to_string(d("notes.partial")).unwrap(), "my notes");
    // Missing parents are created (the rule of every command).
    ok(&semradiff(&[
        "export",
        "--weights",
        p(&d("notes.safetensors")),
        "--dtype",
        "f16",
        "--quiet",
        "--out",
        p(&d("blobs/f16/m.srb")),
    ]));
    assert!(d("blobs/f16/m.srb").is_file());
    let mut names: Vec<String> =
        std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert_eq!(names, ["blobs", "model.partial", "model.srb", "notes.partial", "notes.safetensors"]);
}

#[test]
fn a_failed_gate_has_its_own_exit_code() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    ok(&semradiff(&["init-model", "--preset", "tiny", "--out", p(&d("m.safetensors"))]));
    ok(&semradiff(&[
        "export",
        "--weights",
        p(&d("m.safetensors")),
        "--dtype",
        "int8",
        "--quiet",
        "--out",
        p(&d("m.srb")),
    ]));
    ok(&semradiff(&["simulate", "--preset", "tiny", "--frames", "6", "--seed", "3", "--out", p(&d("seq"))]));
    let (model, seq) = (d("m.safetensors"), d("seq"));
    let qc = |blob: &Path, extra: &[&str]| {
        let args = ["quant-check", "--weights", p(&model), "--blob", p(blob), "--data", p(&seq)];
        semradiff(&[&args[..], extra].concat())
    };
    let o = qc(&d("m.srb"), &["--min-label-agreement", "100.5", "--json", p(&d("r.json"))]);
    let e = err(&o);
    assert_eq!(o.status.code(), Some(3), "a gate failure: {e}");
    assert!(e.contains("quant-check failed") && d("r.json").is_file(), "{e}");
    // An error (a missing file) is 1, a usage error 2, a passing gate 0.
    let o = qc(&d("missing.srb"), &["--min-label-agreement", "0"]);
    assert_eq!(o.status.code(), Some(1), "{}", err(&o));
    let o = qc(&d("m.srb"), &["--min-label-agreement", "nan"]);
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    let o = qc(&d("m.srb"), &["--min-label-agreement", "0"]);
    ok(&o);
    assert_eq!(o.status.code(), Some(0));
}

/// Stage I with another pooling stride than Stage II (each stage valid on
/// its own, weight shapes unchanged): the stages disagree in levels. Every
/// command refuses the file, naming it and the field, and `export` writes
/// nothing (it used to write a blob every consumer then refused).
#[test]
fn a_stage_pair_that_differs_in_levels_is_refused_naming_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let good = semradiff_runtime::semradiff::model::ModelConfig::preset("tiny").unwrap();
    let gen = semradiff_tools::model_io::generated::GeneratedWeights::for_model(&good, 3).unwrap();
    let tensors: Vec<_> = gen.shapes().map(|(n, s)| (n.to_string(), s.to_vec(), gen.values(n).unwrap())).collect();
    let mut bad = good.clone();
    bad.stage1.stride[0] *= 2;
    assert!(bad.stage1.validate().is_ok() && bad.stage2.validate().is_ok(), "each stage is valid alone");
    let st = dir.path().join("mismatch.safetensors");
    semradiff_tools::model_io::file::write_safetensors(&st, &bad, "tiny", &[], &tensors).unwrap();
    // The same configuration in a blob (written directly: export refuses it).
    let json = semradiff_tools::model_io::config::to_json(&bad, "tiny");
    let mut w = semradiff_quant::blob::BlobWriter::new(&json);
    for (n, s, v) in &tensors {
        w.add_f32(n, s, v).unwrap();
    }
    let srb = dir.path().join("mismatch.srb");
    std::fs::write(&srb, w.finish()).unwrap();
    let config = dir.path().join("mismatch.json");
    std::fs::write(&config, &json).unwrap();
    // And a good file with the bad configuration given by --config.
    let fine = dir.path().join("fine.safetensors");
    semradiff_tools::model_io::file::write_safetensors(&fine, &good, "tiny", &[], &tensors).unwrap();

    let names_both = |e: &str, file: &Path| {
        assert!(e.contains(p(file)), "the file is named: {e}");
        assert!(e.contains("stage2.stride") && e.contains("stage1.stride"), "the field is named: {e}");
    };
    let out = dir.path().join("out.srb");
    let e = err(&semradiff(&["export", "--weights", p(&st), "--dtype", "f32", "--out", p(&out)]));
    names_both(&e, &st);
    let e = err(&semradiff(&[
        "export",
        "--weights",
        p(&fine),
        "--config",
        p(&config),
        "--dtype",
        "int8",
        "--out",
        p(&out),
    ]));
    names_both(&e, &config);
    assert!(!out.exists(), "no blob is written");
    for model in [&st, &srb] {
        names_both(&err(&semradiff(&["mem", "--model", p(model)])), model);
        let data = dir.path().join("no-sequence-needed");
        let run_out = dir.path().join("run");
        names_both(&err(&semradiff(&["run", "--model", p(model), "--data", p(&data), "--out", p(&run_out)])), model);
    }
    // The good pair passes the same commands' model check.
    ok(&semradiff(&["export", "--weights", p(&fine), "--dtype", "f32", "--out", p(&out)]));
}
