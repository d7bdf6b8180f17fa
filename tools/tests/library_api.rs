//! The library functions behind `backbone-run` and `mem` (which the Python
//! package calls) give what the commands print and write.

mod common;
use common::{ok, p, semradiff};
use semradiff_runtime::ptv3::{LoadOptions, Precision};
use semradiff_tools::cmd::backbone_run::{check_backbone_weights, forward};
use semradiff_tools::cmd::mem::{plan_memory, to_json, MemArgs};
use semradiff_tools::ptv3_io::config_json;
use semradiff_tools::ptv3_io::safetensors_source::SafetensorsSource;
use std::path::{Path, PathBuf};

fn golden(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/golden").join(name)
}

#[test]
fn forward_returns_the_tensors_backbone_run_writes() {
    let dir = tempfile::tempdir().unwrap();
    let io = SafetensorsSource::open(&golden("ptv3_tiny_io.safetensors")).unwrap();
    let cfg_text = io.meta("config").unwrap();
    let cfg_path = dir.path().join("PTV3.json");
    std::fs::write(&cfg_path, cfg_text).unwrap();
    let out = dir.path().join("out.safetensors");
    let w = golden("ptv3_tiny_weights.safetensors");
    ok(&semradiff(&[
        "backbone-run",
        "--config",
        p(&cfg_path),
        "--weights",
        p(&w),
        "--input",
        p(&golden("ptv3_tiny_io.safetensors")),
        "--out",
        p(&out),
        "--prefix",
        "backbone.",
        "--threads",
        "1",
    ]));
    let written = SafetensorsSource::open(&out).unwrap();
    let cfg = config_json::parse(cfg_text).unwrap();
    let weights = SafetensorsSource::open(&w).unwrap();
    let opts = LoadOptions { prefix: "backbone.", conv_layout: None };
    let coords = io.i32_rows3("grid_coord").unwrap();
    let (feat, shape) = io.f32s("feat").unwrap();
    let r = forward(&cfg, &weights, opts, &coords, &feat, &shape, 2, Precision::F32).unwrap();
    assert_eq!(r.feat, written.f32s("feat").unwrap().0);
    assert_eq!(r.stages.len(), 6);
    for (key, s) in &r.stages {
        let (f, fshape) = written.f32s(&format!("{key}.feat")).unwrap();
        assert_eq!((f, fshape), (s.feat.clone(), vec![s.rows, s.channels]), "{key}");
        if key != "embedding" {
            assert_eq!(written.i32_rows3(&format!("{key}.grid_coord")).unwrap(), s.grid_coord, "{key}");
        }
    }
    // Input errors name the tensor; weight errors list every tensor.
    let e = forward(&cfg, &weights, opts, &coords, &feat, &[shape[0], 3], 1, Precision::F32).unwrap_err();
    assert!(e.to_string().contains("`feat` has shape [1511, 3], expected [1511, 2]"), "{e}");
    let e = forward(&cfg, &weights, opts, &[], &[], &[0, 2], 1, Precision::F32).unwrap_err();
    assert!(e.to_string().contains("`grid_coord` is empty"), "{e}");
    let e = check_backbone_weights(&cfg, &weights, LoadOptions { prefix: "", conv_layout: None }).unwrap_err();
    assert!(e.to_string().contains("Missing embedding.stem.conv.weight"), "{e}");
}

#[test]
fn plan_memory_is_what_mem_json_prints() {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/tiny-int8.srb");
    let printed = ok(&semradiff(&["mem", "--model", p(&model), "--threads", "2", "--json"]));
    let args = MemArgs {
        model: Some(model),
        preset: None,
        sensor: None,
        threads: 2,
        precision: None,
        max_edm_steps: 40,
        measure: false,
        json: true,
    };
    let r = plan_memory(&args).unwrap();
    assert_eq!(r.precision, Precision::Int8);
    assert_eq!(to_json(&r.plan, r.measured), serde_json::from_str::<serde_json::Value>(&printed).unwrap());
}
