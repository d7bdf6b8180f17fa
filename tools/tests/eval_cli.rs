//! `semradiff eval` end to end: the paper's table rows on a simulated
//! sequence with a generated model.

use std::process::Command;

#[test]
fn eval_prints_the_paper_table_and_writes_json() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let run = |args: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_semradiff")).args(args).output().unwrap();
        assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    run(&["init-model", "--preset", "tiny", "--out", &p("m.safetensors")]);
    run(&["export", "--weights", &p("m.safetensors"), "--dtype", "int8", "--out", &p("m.srb"), "--quiet"]);
    run(&["simulate", "--preset", "tiny", "--frames", "7", "--seed", "9", "--out", &p("seq")]);
    let out = run(&[
        "eval",
        "--model",
        &p("m.safetensors"),
        "--int8",
        &p("m.srb"),
        "--data",
        &p("seq"),
        "--edm-steps",
        "3",
        "--edm-on-student",
        "--json",
        &p("e.json"),
        "--markdown",
        &p("e.md"),
    ]);
    assert!(out.contains("3 scored frame(s)"), "{out}");
    let edm_row = "EDM-3 (f32, student with EDM preconditioning)";
    for row in ["| CFAR |", "| Stage I only", "one-step (f32)", "one-step (int8 blob)", edm_row] {
        assert!(out.contains(row), "{row}: {out}");
    }
    let rows: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p("e.json")).unwrap()).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 5);
    // CFAR has no labels: no mIoU; the geometric columns are defined.
    assert!(rows[0]["at"][1]["miou"].is_null());
    assert!(rows[0]["at"][1]["precision"].as_f64().unwrap() > 0.0);
    assert_eq!(rows[0]["at"][0]["tau"].as_f64().unwrap(), 0.25);
    for r in rows {
        assert_eq!(r["at"][1]["frames"], 3);
    }
    let md = std::fs::read_to_string(p("e.md")).unwrap();
    for part in [
        "Means over 3 scored frame(s)",
        "Pooled: TP / FP / FN summed",
        "Confusion at 0.5 m, Sem-RaDiff EDM-3 (f32, student with EDM preconditioning)",
    ] {
        assert!(md.contains(part), "{part}: {md}");
    }
    // One confusion matrix per labelled row (not CFAR), 4 predicted classes each.
    assert_eq!(md.matches("Confusion at 0.5 m").count(), 4, "{md}");
    // Pooled counts and confusion agree: a confusion row holds every predicted
    // point of its class (TP + FP of that class), its diagonal at most the TP.
    for r in &rows[1..] {
        for t in 0..2 {
            let at = &r["at"][t];
            for c in 0..4 {
                let counts = &at["pooled"]["per_class"][c];
                let row: Vec<u64> =
                    at["confusion"]["counts"][c].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
                let (tp, fp) = (counts["tp"].as_u64().unwrap(), counts["fp"].as_u64().unwrap());
                assert_eq!(row.iter().sum::<u64>(), tp + fp, "{}", r["method"]);
                assert!(row[c + 1] <= tp, "{}", r["method"]);
            }
        }
    }
    assert!(rows[0]["at"][1]["confusion"].is_null() && rows[0]["at"][1]["pooled"]["miou"].is_null());
    // Several sequences in one call: the frames of all of them, pooled counts summed.
    run(&["simulate", "--preset", "tiny", "--frames", "6", "--seed", "10", "--out", &p("seq2")]);
    let one = |data: &[&str], json: &str| -> serde_json::Value {
        let (model, report) = (p("m.safetensors"), p(json));
        let args = [&["eval", "--model", &model, "--edm-steps", "0", "--json", &report, "--data"], data].concat();
        let out = run(&args);
        assert!(out.contains("scored frame(s) of"), "{out}");
        serde_json::from_str(&std::fs::read_to_string(p(json)).unwrap()).unwrap()
    };
    let (a, b, both) =
        (one(&[&p("seq")], "a.json"), one(&[&p("seq2")], "b.json"), one(&[&p("seq"), &p("seq2")], "ab.json"));
    assert_eq!(both[2]["at"][1]["frames"], 5);
    for k in ["tp", "fp", "fn_"] {
        let n = |v: &serde_json::Value| v[2]["at"][1]["pooled"]["all"][k].as_u64().unwrap();
        assert_eq!(n(&both), n(&a) + n(&b), "{k}");
    }
    // Refused up front: a report over an input, bad thread counts.
    let fails = |args: &[&str], want: &str| {
        let o = Command::new(env!("CARGO_BIN_EXE_semradiff")).args(args).output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains(want), "{args:?}: {err}");
    };
    let before = std::fs::read(p("m.srb")).unwrap();
    let base = ["eval", "--model", &p("m.safetensors"), "--data", &p("seq"), "--edm-steps", "0"];
    fails(&[&base[..], &["--int8", &p("m.srb"), "--json", &p("m.srb")]].concat(), "would overwrite the input");
    assert_eq!(std::fs::read(p("m.srb")).unwrap(), before, "the blob is untouched");
    fails(&[&base[..], &["--threads", "100000"]].concat(), "thread count in 1..=1024");
    fails(&[&base[..], &["--int8", &p("m.safetensors")]].concat(), "not an int8 blob");
    // The int8 row with the int8 attention core, and the flag alone refused.
    let out = run(&[&base[..], &["--int8", &p("m.srb"), "--int8-attention"]].concat());
    assert!(out.contains("one-step (int8 blob, int8 attention)"), "{out}");
    fails(&[&base[..], &["--int8-attention"]].concat(), "--int8");
    // An int8 blob of another configuration (K = 4 instead of 5).
    let src = semradiff_tools::ptv3_io::safetensors_source::SafetensorsSource::open(std::path::Path::new(&p(
        "m.safetensors",
    )))
    .unwrap();
    let mut c: serde_json::Value = serde_json::from_str(src.meta("semradiff.model").unwrap()).unwrap();
    c["preprocess"]["frames"] = 4.into();
    std::fs::write(p("k4.json"), c.to_string()).unwrap();
    run(&[
        "export",
        "--weights",
        &p("m.safetensors"),
        "--config",
        &p("k4.json"),
        "--dtype",
        "int8",
        "--out",
        &p("k4.srb"),
        "--quiet",
    ]);
    fails(&[&base[..], &["--int8", &p("k4.srb")]].concat(), "another model configuration");
    let huge = ["eval", "--model", &p("m.safetensors"), "--data", &p("seq"), "--edm-steps", "18446744073709551615"];
    fails(&huge, "has none (no `teacher.*` tensors");
    fails(&[&huge[..], &["--edm-on-student"]].concat(), "max_edm_steps");
}
