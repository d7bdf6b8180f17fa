//! `semradiff profile`: its JSON schema and the consistency of its numbers
//! (arena = `mem`, GFLOP/s = FLOPs / time, fractions = GFLOP/s / the GEMM
//! peak it measured, the same FLOPs for every precision and thread count).

mod common;
use common::{err, ok, p, semradiff};
use serde_json::Value;

const STAGES: [&str; 5] = ["pfa", "cfar", "stage1", "stage2", "output"];

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1e-12)
}

#[test]
fn profile_json_is_complete_and_consistent() {
    let out = ok(&semradiff(&[
        "profile",
        "--preset",
        "tiny",
        "--frames",
        "3",
        "--precision",
        "f32,int8",
        "--threads",
        "1,2",
        "--peak-rounds",
        "1",
        "--json",
    ]));
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["tool"], "semradiff profile");
    assert_eq!(v["frames_profiled"], 3);
    assert_eq!(v["sensor"]["cube"], serde_json::json!([48, 32, 64]));
    assert!(v["kernels_line"].as_str().unwrap().starts_with("kernels: "));
    // The build's kind is stated, with a warning exactly when its timings
    // are not representative (the test binary is built like the tool).
    assert_eq!(v["build"]["debug_assertions"], cfg!(debug_assertions), "{}", v["build"]);
    assert_eq!(v["build"]["warning"].is_string(), cfg!(debug_assertions), "{}", v["build"]);
    let peaks = v["gemm_peak"].as_array().unwrap();
    assert_eq!(peaks.len(), 2);
    let peak = |t: u64, k: &str| {
        let p = peaks.iter().find(|p| p["threads"] == t).unwrap();
        assert_eq!(p["shape_mnk"], serde_json::json!([4096, 1024, 256]));
        p[k].as_f64().unwrap()
    };
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 4, "f32 and int8 x 1 and 2 threads");
    let mut flops_seen: Vec<(f64, f64)> = Vec::new();
    for r in runs {
        let (prec, threads) = (r["precision"].as_str().unwrap(), r["threads"].as_u64().unwrap());
        let ctx = format!("{prec}, {threads} threads");
        assert_eq!(r["frames"], 3, "{ctx}");
        // The arena is `mem`'s plan for the same precision and threads.
        let mem = ok(&semradiff(&[
            "mem",
            "--preset",
            "tiny",
            "--threads",
            &threads.to_string(),
            "--precision",
            prec,
            "--max-edm-steps",
            "1",
            "--json",
        ]));
        let m: Value = serde_json::from_str(&mem).unwrap();
        for key in ["preprocess", "stage1", "stage2", "stage_buffers", "sampler", "output", "weights", "total"] {
            assert_eq!(r["arena"][key], m[key], "{ctx}: arena.{key}");
        }
        assert_eq!(r["arena_bytes"], m["total"], "{ctx}");
        assert_eq!(r["weight_bytes"], m["weights"], "{ctx}");
        assert!(r["peak_rss_bytes"].as_u64().unwrap() > r["arena_bytes"].as_u64().unwrap(), "{ctx}");
        let stages = r["stages"].as_array().unwrap();
        let names: Vec<&str> = stages.iter().map(|s| s["stage"].as_str().unwrap()).collect();
        assert_eq!(names, STAGES, "{ctx}");
        let mut sum_mean = 0.0;
        for s in stages {
            let name = s["stage"].as_str().unwrap();
            let (p50, p95, mean) =
                (s["p50_ms"].as_f64().unwrap(), s["p95_ms"].as_f64().unwrap(), s["mean_ms"].as_f64().unwrap());
            assert!(p50 >= 0.0 && p50 <= p95, "{ctx} {name}: p50 {p50} p95 {p95}");
            sum_mean += mean;
            if name == "stage1" || name == "stage2" {
                let gflop = s["gflop_per_frame"].as_f64().unwrap();
                let gflops = s["gflops"].as_f64().unwrap();
                assert!(gflop > 0.01, "{ctx} {name}: {gflop} GFLOP");
                assert!(close(gflops, gflop * 1e3 / mean), "{ctx} {name}: {gflops} vs {gflop} GFLOP in {mean} ms");
                let f = s["fraction_of_f32_peak"].as_f64().unwrap();
                assert!(close(f, gflops / peak(threads, "f32_gflops")), "{ctx} {name}");
                match prec {
                    "int8" => {
                        let f8 = s["fraction_of_int8_peak"].as_f64().unwrap();
                        assert!(close(f8, gflops / peak(threads, "int8_gflops")), "{ctx} {name}");
                    }
                    _ => assert!(s["fraction_of_int8_peak"].is_null(), "{ctx} {name}"),
                }
            } else {
                assert!(s["gflop_per_frame"].is_null() && s["gflops"].is_null(), "{ctx} {name}");
            }
        }
        let frame_mean = r["frame_ms"]["mean"].as_f64().unwrap();
        assert!((frame_mean - sum_mean).abs() <= 1e-6 * frame_mean, "{ctx}: {frame_mean} vs {sum_mean}");
        let g = |name: &str| stages.iter().find(|s| s["stage"] == name).unwrap()["gflop_per_frame"].as_f64().unwrap();
        flops_seen.push((g("stage1"), g("stage2")));
    }
    // The FLOP count depends on the voxels only: every precision and thread
    // count counts the same Stage I operations (Stage II: nearly, int8 may
    // keep a few other voxels).
    for &(s1, s2) in &flops_seen[1..] {
        assert_eq!(s1, flops_seen[0].0);
        assert!((s2 - flops_seen[0].1).abs() <= 0.02 * flops_seen[0].1, "{s2} vs {}", flops_seen[0].1);
    }
    assert_eq!(flops_seen[0].1, flops_seen[1].1, "f32 on 1 and 2 threads: the same voxels");

    // The text report names every stage and the peaks.
    let text =
        ok(&semradiff(&["profile", "--preset", "tiny", "--frames", "1", "--threads", "1", "--peak-rounds", "1"]));
    assert!(text.contains("GEMM peak") && text.contains("% f32 peak"), "{text}");
    for s in STAGES {
        assert!(text.contains(&format!("  {s} ")), "{s}: {text}");
    }
}

#[test]
fn profile_runs_on_a_sequence_and_refuses_what_it_cannot_run() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("seq");
    ok(&semradiff(&["simulate", "--preset", "tiny", "--frames", "6", "--seed", "9", "--out", p(&seq)]));
    let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let (f32_model, int8_blob) = (models.join("tiny.safetensors"), models.join("tiny-int8.srb"));
    let out = ok(&semradiff(&[
        "profile",
        "--model",
        p(&f32_model),
        "--data",
        p(&seq),
        "--threads",
        "1",
        "--peak-rounds",
        "1",
        "--json",
    ]));
    let v: Value = serde_json::from_str(&out).unwrap();
    // K = 5: frames 4 and 5 have a full ring.
    assert_eq!(v["frames_profiled"], 2);
    assert_eq!(v["data"]["kind"], "sequence");
    assert_eq!(v["runs"][0]["precision"], "f32");

    // An int8 blob runs in int8 only; no frames; a sequence of another sensor.
    let e = err(&semradiff(&["profile", "--model", p(&int8_blob), "--precision", "f32", "--frames", "1"]));
    assert!(e.contains("runs only in int8"), "{e}");
    let e = err(&semradiff(&["profile", "--preset", "tiny", "--frames", "0"]));
    assert!(e.contains("--frames 0"), "{e}");
    let e = err(&semradiff(&["profile", "--preset", "ours-m", "--data", p(&seq), "--threads", "1"]));
    assert!(e.contains("another sensor"), "{e}");
}
