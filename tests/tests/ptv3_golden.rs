//! The PTv3 backbone against the PyTorch reference goldens (tests/golden):
//! every stage of `tiny` (stored weights under `backbone.`), `ours-m` and the
//! order-coverage config (generated weights), rows matched by grid_coord,
//! `|rust - ref| <= 1e-4 * max(1, |ref|)`; identical bits for 1 and 2 threads.

use semradiff_runtime::kernels::{Executor, Serial, ThreadPool};
use semradiff_runtime::ptv3::{Backbone, DecoderCpe, Limits, LoadOptions, Precision, Ptv3Config, WeightSource};
use semradiff_runtime::Arena;
use semradiff_tests::generated::GeneratedWeights;
use semradiff_tests::golden::{compare, Taps};
use semradiff_tests::safetensors_source::SafetensorsSource;
use semradiff_tests::{config_json, golden_path};

const TOL: f32 = 1e-4;

struct Run {
    out: Vec<f32>,
    taps: Taps,
}

fn run(
    cfg: &Ptv3Config,
    src: &dyn WeightSource,
    prefix: &str,
    coords: &[[i32; 3]],
    feat: &[f32],
    exec: &dyn Executor,
) -> Run {
    let limits = Limits {
        max_points: coords.len(),
        grid: Some([150, 150, 100]),
        threads: exec.workers(),
        precision: Precision::F32,
    };
    let plan = Backbone::plan(cfg, &limits).unwrap();
    let mut buf = vec![0u8; plan.bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let opts = LoadOptions { prefix, conv_layout: None };
    let mut bb = Backbone::new(cfg, &limits, src, opts, &mut arena).unwrap();
    assert_eq!(arena.high_water(), plan.bytes(), "planner == high-water mark");
    let mut out = vec![0.0; coords.len() * cfg.out_channels()];
    let mut taps = Taps::default();
    bb.forward_with_taps(coords, feat, &mut out, exec, &mut |t| taps.record(t)).unwrap();
    Run { out, taps }
}

/// Compares every stage of `io` and the final output; returns the worst error.
fn check_all(io: &SafetensorsSource, cfg: &Ptv3Config, r: &Run, coords: &[[i32; 3]]) -> f32 {
    let input: Vec<[u32; 3]> = coords.iter().map(|c| [c[0] as u32, c[1] as u32, c[2] as u32]).collect();
    let mut keys: Vec<String> = vec!["out.embedding".into()];
    keys.extend((0..cfg.stages()).map(|s| format!("out.enc{s}")));
    keys.extend((0..cfg.stages() - 1).map(|s| format!("out.dec{s}")));
    let mut worst = 0.0f32;
    for key in &keys {
        let got = r.taps.0.get(key).unwrap_or_else(|| panic!("no tap {key}"));
        let e = compare(io, key, got, &input).unwrap_or_else(|e| panic!("{e}"));
        println!("{:16} rows {:5}  max rel err {:.3e}", e.key, e.rows, e.max_rel);
        assert!(e.max_rel <= TOL, "{key}: max error {} > {TOL}", e.max_rel);
        worst = worst.max(e.max_rel);
    }
    let (want, _) = io.f32s("out.feat").unwrap();
    let e = r.out.iter().zip(&want).map(|(a, b)| (a - b).abs() / b.abs().max(1.0)).fold(0.0f32, f32::max);
    println!("{:16} rows {:5}  max rel err {e:.3e}", "out.feat", coords.len());
    assert!(e <= TOL, "out.feat: max error {e}");
    worst.max(e)
}

fn load_io(name: &str) -> (SafetensorsSource, Ptv3Config, Vec<[i32; 3]>, Vec<f32>) {
    let io = SafetensorsSource::open(&golden_path(name)).unwrap();
    let mut cfg = config_json::parse(io.meta("config").unwrap()).unwrap();
    // The goldens record which decoder cpe input the reference used.
    cfg.decoder_cpe = match io.meta("cpe_after_unpool").unwrap() {
        "skip" => DecoderCpe::SkipBranch,
        "sum" => DecoderCpe::Sum,
        other => panic!("unknown cpe_after_unpool {other}"),
    };
    let coords = io.i32_rows3("grid_coord").unwrap();
    let (feat, _) = io.f32s("feat").unwrap();
    (io, cfg, coords, feat)
}

#[test]
fn tiny_matches_golden_with_stored_weights() {
    let (io, cfg, coords, feat) = load_io("ptv3_tiny_io.safetensors");
    assert_eq!(cfg, Ptv3Config::tiny());
    let weights = SafetensorsSource::open(&golden_path("ptv3_tiny_weights.safetensors")).unwrap();
    let r = run(&cfg, &weights, "backbone.", &coords, &feat, &Serial);
    check_all(&io, &cfg, &r, &coords);
    let pool = ThreadPool::new(2).unwrap();
    let r2 = run(&cfg, &weights, "backbone.", &coords, &feat, &pool);
    assert!(r.out.iter().zip(&r2.out).all(|(a, b)| a.to_bits() == b.to_bits()), "1 vs 2 threads differ");
}

/// The spec-literal variant (`decoder_cpe = Sum`) against a golden made with
/// `make_goldens.py --cpe-after-unpool sum`; the default follows Pointcept.
#[test]
fn tiny_sum_variant_matches_its_golden() {
    let (io, cfg, coords, feat) = load_io("ptv3_tiny_sum_io.safetensors");
    assert_eq!(cfg.decoder_cpe, DecoderCpe::Sum);
    assert_eq!(Ptv3Config::tiny().decoder_cpe, DecoderCpe::SkipBranch);
    let weights = SafetensorsSource::open(&golden_path("ptv3_tiny_weights.safetensors")).unwrap();
    let r = run(&cfg, &weights, "backbone.", &coords, &feat, &Serial);
    check_all(&io, &cfg, &r, &coords);
}

#[test]
fn tiny_generated_weights_equal_stored_ones() {
    let weights = SafetensorsSource::open(&golden_path("ptv3_tiny_weights.safetensors")).unwrap();
    let seed: u64 = weights.meta("seed").unwrap().parse().unwrap();
    let gen = GeneratedWeights::new(&Ptv3Config::tiny(), seed).unwrap();
    let mut n = 0;
    for name in weights.names() {
        let (stored, _) = weights.f32s(name).unwrap();
        let made = gen.values(name.strip_prefix("backbone.").unwrap()).unwrap();
        assert!(stored.iter().zip(&made).all(|(a, b)| a.to_bits() == b.to_bits()), "{name}");
        n += 1;
    }
    assert_eq!(n, 131);
}

#[test]
fn ours_m_matches_golden_with_generated_weights() {
    let (io, cfg, coords, feat) = load_io("ptv3_oursm_io.safetensors");
    assert_eq!(cfg, Ptv3Config::ours_m());
    let seed: u64 = io.meta("seed").unwrap().parse().unwrap();
    let gen = GeneratedWeights::new(&cfg, seed).unwrap();
    let pool = ThreadPool::new(2).unwrap();
    let r = run(&cfg, &gen, "", &coords, &feat, &pool);
    check_all(&io, &cfg, &r, &coords);
}

#[test]
fn order_coverage_config_matches_golden() {
    let (io, cfg, coords, feat) = load_io("ptv3_orders_io.safetensors");
    let seed: u64 = io.meta("seed").unwrap().parse().unwrap();
    let gen = GeneratedWeights::new(&cfg, seed).unwrap();
    let r = run(&cfg, &gen, "", &coords, &feat, &Serial);
    check_all(&io, &cfg, &r, &coords);
}

#[test]
fn reused_backbone_gives_the_same_bits() {
    let (_, cfg, coords, feat) = load_io("ptv3_tiny_io.safetensors");
    let weights = SafetensorsSource::open(&golden_path("ptv3_tiny_weights.safetensors")).unwrap();
    let fresh = run(&cfg, &weights, "backbone.", &coords, &feat, &Serial).out;
    let limits = Limits { max_points: coords.len(), grid: None, threads: 2, precision: Precision::F32 };
    let mut buf = vec![0u8; Backbone::plan(&cfg, &limits).unwrap().bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let opts = LoadOptions { prefix: "backbone.", conv_layout: None };
    let mut bb = Backbone::new(&cfg, &limits, &weights, opts, &mut arena).unwrap();
    let pool = ThreadPool::new(2).unwrap();
    let mut out = vec![0.0; coords.len() * 16];
    // A different, smaller cloud first (leaves stale data in every buffer).
    let other: Vec<[i32; 3]> = coords.iter().step_by(3).map(|c| [c[1], c[0], c[2] / 2 + 7]).collect();
    let mut uniq = std::collections::HashSet::new();
    let other: Vec<[i32; 3]> = other.into_iter().filter(|c| uniq.insert(*c)).collect();
    let of: Vec<f32> = (0..other.len() * 2).map(|i| (i % 5) as f32 * 0.2).collect();
    bb.forward(&other, &of, &mut vec![0.0; other.len() * 16], &pool).unwrap();
    bb.forward(&coords, &feat, &mut out, &pool).unwrap();
    assert!(out.iter().zip(&fresh).all(|(a, b)| a.to_bits() == b.to_bits()));
}
