//! The EDM teacher through the command line: `init-model --with-teacher`,
//! `run --sampler edm:N` on it (and `--edm-on-student`), `export` carrying
//! and quantizing it, `mem` counting it, `eval`'s EDM row, and the typed
//! refusals of partial or unexpected teacher tensors.

mod common;
use common::{err, ok, p, semradiff};
use semradiff_quant::blob::{preset_config_of, preset_of, OwnedBlob};
use semradiff_runtime::ptv3::weights::WeightSource;
use semradiff_runtime::semradiff::model::ModelConfig;
use semradiff_runtime::semradiff::precond::Preconditioning;
use semradiff_tools::model_io::config;
use semradiff_tools::model_io::file::write_safetensors;
use semradiff_tools::model_io::generated::GeneratedWeights;
use semradiff_tools::model_io::ModelFile;
use std::collections::BTreeMap;
use std::path::Path;

type Tensors = Vec<(String, Vec<usize>, Vec<f32>)>;

fn generated(cfg: &ModelConfig, seed: u64) -> Tensors {
    let g = GeneratedWeights::for_model(cfg, seed).unwrap();
    g.shapes().map(|(n, s)| (n.to_string(), s.to_vec(), g.values(n).unwrap())).collect()
}

fn run_json(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("run.json")).unwrap()).unwrap()
}

/// `export`'s per-tensor table: name -> dtype.
fn exported_dtypes(table: &str) -> BTreeMap<String, String> {
    table
        .lines()
        .filter_map(|l| {
            let cols: Vec<&str> = l.split_whitespace().collect();
            (cols.len() >= 5 && (cols[0].starts_with("stage") || cols[0].starts_with("teacher.")))
                .then(|| (cols[0].to_string(), cols[cols.len() - 3].to_string()))
        })
        .collect()
}

#[test]
fn a_teacher_model_runs_edm_on_the_teacher_exports_and_counts() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n);
    let text = ok(&semradiff(&["init-model", "--preset", "tiny", "--with-teacher", "--out", p(&d("t.safetensors"))]));
    assert!(text.contains("Stage II 0.30 M, EDM teacher 0.30 M"), "{text}");
    let file = ModelFile::open(&d("t.safetensors")).unwrap();
    assert_eq!(file.config().networks.teacher, Some(Preconditioning::Edm));
    assert_eq!(file.config(), &ModelConfig::preset("tiny").unwrap().with_teacher());
    ok(&semradiff(&["init-model", "--preset", "tiny", "--out", p(&d("s.safetensors"))]));
    ok(&semradiff(&["simulate", "--preset", "tiny", "--frames", "3", "--seed", "4", "--out", p(&d("seq"))]));

    // edm:N runs the teacher; --edm-on-student the student, said on stderr and in run.json.
    let run = |model: &str, out: &str, extra: &[&str]| {
        let seq = d("seq");
        let args = [&["run", "--model", model, "--data", p(&seq), "--out", out, "--sampler", "edm:2"], extra].concat();
        semradiff(&args)
    };
    let (t_sf, teacher_run) = (d("t.safetensors"), d("teacher"));
    let text = ok(&run(p(&t_sf), p(&teacher_run), &[]));
    assert!(text.contains("sampler edm:2 (teacher)"), "{text}");
    assert_eq!(run_json(&teacher_run)["stage2_network"], "teacher");
    let o = run(p(&t_sf), p(&d("student")), &["--edm-on-student"]);
    let text = ok(&o);
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(text.contains("sampler edm:2 (student)"), "{text}");
    assert!(stderr.contains("runs the distilled student") && stderr.contains("--edm-on-student"), "{stderr}");
    assert_eq!(run_json(&d("student"))["stage2_network"], "student");
    // A model without a teacher refuses edm:N and names the flag; cd runs.
    let e = err(&run(p(&d("s.safetensors")), p(&d("refused")), &[]));
    assert!(e.contains("has none") && e.contains("--edm-on-student"), "{e}");
    assert!(!d("refused").exists());

    // export carries the teacher: an unfolded f32 blob computes the same bits.
    ok(&semradiff(&[
        "export",
        "--weights",
        p(&t_sf),
        "--dtype",
        "f32",
        "--no-fold-bn",
        "--out",
        p(&d("t.srb")),
        "--quiet",
    ]));
    ok(&run(p(&d("t.srb")), p(&d("teacher-blob")), &[]));
    for i in 0..3 {
        let f = format!("{i:06}.ply");
        assert_eq!(std::fs::read(teacher_run.join(&f)).unwrap(), std::fs::read(d("teacher-blob").join(&f)).unwrap());
    }
    // int8: the teacher quantized like Stage II, tensor for tensor.
    let table = ok(&semradiff(&["export", "--weights", p(&t_sf), "--dtype", "int8", "--out", p(&d("t8.srb"))]));
    let dtypes = exported_dtypes(&table);
    let student: BTreeMap<_, _> =
        dtypes.iter().filter_map(|(n, t)| Some((n.strip_prefix("stage2.")?.to_string(), t.clone()))).collect();
    let teacher: BTreeMap<_, _> =
        dtypes.iter().filter_map(|(n, t)| Some((n.strip_prefix("teacher.")?.to_string(), t.clone()))).collect();
    assert!(student.values().any(|t| t == "int8"), "{table}");
    assert_eq!(student, teacher);
    let blob8 = ModelFile::open(&d("t8.srb")).unwrap();
    assert_eq!(blob8.config(), file.config());
    let mut names = 0;
    blob8.visit_names(&mut |n| names += usize::from(n.starts_with("teacher.")));
    assert_eq!(names, teacher.len());
    // The no_std rule reads the exported v2 header and adds the teacher.
    let bytes = std::fs::read(d("t8.srb")).unwrap();
    let owned = OwnedBlob::new(&bytes).unwrap();
    assert_eq!(preset_of(&owned.blob()), Some("tiny"));
    assert_eq!(preset_config_of(&owned.blob()), Some(ModelConfig::preset("tiny").unwrap().with_teacher()));

    // mem: the teacher's weights on their own line, = Stage II's, and
    // measured = planned.
    let mem = |model: &Path, extra: &[&str]| {
        let args = [&["mem", "--model", p(model), "--json"], extra].concat();
        let v: serde_json::Value = serde_json::from_str(&ok(&semradiff(&args))).unwrap();
        v
    };
    for (model, plain) in [(t_sf.clone(), d("s.safetensors")), (d("t8.srb"), d("t8.srb"))] {
        let v = mem(&model, &["--measure"]);
        assert_eq!(v["total"], v["measured_high_water"], "{v}");
        assert_eq!(v["teacher"]["weights"], v["stage2"]["weights"], "{v}");
        assert_eq!(v["teacher"]["total"], v["teacher"]["weights"], "{v}");
        if model != plain {
            let w = mem(&plain, &[]);
            assert!(w["teacher"].is_null());
            let extra = v["stage2"]["weights"].as_u64().unwrap();
            assert_eq!(v["total"].as_u64().unwrap(), w["total"].as_u64().unwrap() + extra);
        }
    }
    let text = ok(&semradiff(&["mem", "--model", p(&d("t8.srb"))]));
    assert!(text.contains("EDM teacher (weights; uses Stage I's buffers)"), "{text}");
    let text = ok(&semradiff(&["mem", "--model", p(&d("s.safetensors"))]));
    assert!(!text.contains("EDM teacher"), "{text}");
}

#[test]
fn eval_runs_its_edm_row_on_the_teacher() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    ok(&semradiff(&["init-model", "--preset", "tiny", "--with-teacher", "--out", &d("t.safetensors")]));
    ok(&semradiff(&["init-model", "--preset", "tiny", "--out", &d("s.safetensors")]));
    ok(&semradiff(&["simulate", "--preset", "tiny", "--frames", "5", "--seed", "9", "--out", &d("seq")]));
    let eval =
        |model: &str, extra: &[&str]| semradiff(&[&["eval", "--model", model, "--data", &d("seq")], extra].concat());
    let out = ok(&eval(&d("t.safetensors"), &["--edm-steps", "2"]));
    assert!(out.contains("| Sem-RaDiff EDM-2 (f32, teacher) |"), "{out}");
    let out = ok(&eval(&d("t.safetensors"), &["--edm-steps", "2", "--edm-on-student"]));
    assert!(out.contains("EDM-2 (f32, student with EDM preconditioning)"), "{out}");
    // Without a teacher: asked for, refused; by default, no EDM row (said on stderr).
    let e = err(&eval(&d("s.safetensors"), &["--edm-steps", "2"]));
    assert!(e.contains("--edm-on-student"), "{e}");
    let o = eval(&d("s.safetensors"), &[]);
    let out = ok(&o);
    assert!(!out.contains("EDM"), "{out}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("no EDM row"));

    // quant-check edm:N compares the teachers (f32 vs the int8 blob's).
    ok(&semradiff(&["export", "--weights", &d("t.safetensors"), "--dtype", "int8", "--out", &d("t8.srb"), "--quiet"]));
    let gates = ["--max-miou-drop", "100", "--min-label-agreement", "0"];
    let q = |model: &str, blob: &str, json: &str| {
        let base = ["quant-check", "--weights", model, "--blob", blob, "--data", &d("seq"), "--sampler", "edm:2"];
        semradiff(&[&base[..], &gates[..], &["--json", json]].concat())
    };
    ok(&q(&d("t.safetensors"), &d("t8.srb"), &d("q.json")));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("q.json")).unwrap()).unwrap();
    let names: Vec<&str> = v["layers"].as_array().unwrap().iter().map(|l| l["name"].as_str().unwrap()).collect();
    assert!(names.contains(&"teacher.dec0") && !names.iter().any(|n| n.starts_with("stage2.")), "{names:?}");
    let e = err(&q(&d("s.safetensors"), &d("t8.srb"), &d("q2.json")));
    assert!(e.contains("--edm-on-student"), "{e}");
    // With the flag both runs are the students: Stage II taps are `stage2.*`.
    let base = ["quant-check", "--weights", &d("t.safetensors"), "--blob", &d("t8.srb"), "--data", &d("seq")];
    let flag = ["--sampler", "edm:2", "--edm-on-student", "--json", &d("q3.json")];
    ok(&semradiff(&[&base[..], &gates[..], &flag[..]].concat()));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("q3.json")).unwrap()).unwrap();
    assert!(v["layers"].as_array().unwrap().iter().any(|l| l["name"] == "stage2.dec0"), "{v}");
}

#[test]
fn partial_or_unexpected_teacher_tensors_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let plain = ModelConfig::preset("tiny").unwrap();
    let with_teacher = plain.clone().with_teacher();
    let open_err = |cfg: &ModelConfig, meta: &[(&str, String)], tensors: &Tensors| {
        write_safetensors(&path, cfg, "tiny", meta, tensors).unwrap();
        format!("{:#}", ModelFile::open(&path).unwrap_err())
    };
    let all = generated(&with_teacher, 2);
    // One teacher tensor missing: named.
    for missing in ["teacher.out_head.bias", "teacher.backbone.dec.dec0.block0.emb_proj.weight"] {
        let partial: Tensors = all.iter().filter(|t| t.0 != missing).cloned().collect();
        assert_eq!(partial.len() + 1, all.len());
        let e = open_err(&with_teacher, &[], &partial);
        assert!(e.contains("partial") && e.contains(&format!("`{missing}` is missing")), "{e}");
    }
    // A configured teacher with no teacher tensor at all.
    let e = open_err(&with_teacher, &[], &generated(&plain, 2));
    assert!(e.contains("partial") && e.contains("0 `teacher.` tensor(s) present"), "{e}");
    // Teacher tensors under a configuration without a teacher (v2, and v1).
    let e = open_err(&plain, &[], &all);
    assert!(e.contains("records no teacher"), "{e}");
    let mut v1 = config::to_value(&plain, "tiny");
    v1["version"] = serde_json::json!(1);
    v1.as_object_mut().unwrap().remove("stage2_networks");
    v1["sigma_embed"].as_object_mut().unwrap().remove("entry");
    let v1_meta = [(config::METADATA_KEY, v1.to_string())];
    let e = open_err(&plain, &v1_meta, &all);
    assert!(e.contains("records no teacher") && e.contains("version-1"), "{e}");
    // A v1 file without them opens as a student-only model.
    write_safetensors(&path, &plain, "tiny", &v1_meta, &generated(&plain, 2)).unwrap();
    assert_eq!(ModelFile::open(&path).unwrap().config(), &plain);
    // export refuses teacher tensors that its configuration does not record.
    write_safetensors(&path, &with_teacher, "tiny", &[], &all).unwrap();
    let json = dir.path().join("plain.json");
    std::fs::write(&json, config::to_json(&plain, "tiny")).unwrap();
    let out = dir.path().join("m.srb");
    let e =
        err(&semradiff(&["export", "--weights", p(&path), "--config", p(&json), "--dtype", "f32", "--out", p(&out)]));
    assert!(e.contains("records no teacher"), "{e}");
    assert!(!out.exists());
}

/// A version-1 file (the issue 21 student, models/candidate) opens as
/// student-only, consistency; the bundled model is version 2 with its EDM
/// teacher.
#[test]
fn v1_files_open_as_student_only_and_the_bundled_model_has_its_teacher() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    for name in ["models/candidate/cd.safetensors", "models/candidate/cd-int8.srb"] {
        let f = ModelFile::open(&root.join(name)).unwrap();
        assert_eq!(f.config().networks.teacher, None, "{name}");
        assert_eq!(f.config().networks.student, Preconditioning::Consistency, "{name}");
    }
    for name in ["models/tiny.safetensors", "models/tiny-int8.srb"] {
        let f = ModelFile::open(&root.join(name)).unwrap();
        assert_eq!(f.config().networks.teacher, Some(Preconditioning::Edm), "{name}");
        assert_eq!(f.config().networks.student, Preconditioning::Consistency, "{name}");
    }
}
