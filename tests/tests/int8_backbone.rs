//! The PTv3 backbone in `Precision::Int8` against the same backbone in f32
//! (issue 6): `tiny` and `ours-m` with generated weights on the golden
//! inputs, every stage within cosine >= 0.99 and SQNR >= 20 dB of f32; the
//! plan equals the high-water mark; the weight region shrinks about 4x;
//! 1 and 2 threads give the same bits; int8 weights held by the source are
//! used as stored. `Precision::Int8Attention` (the opt-in int8 attention
//! core) within cosine >= 0.99 and SQNR >= 25 dB at every stage.

use semradiff_runtime::kernels::{Serial, ThreadPool};
use semradiff_runtime::ptv3::weights::{Dims, WeightSource};
use semradiff_runtime::ptv3::{Backbone, Precision, Ptv3Config};
use semradiff_runtime::Error;
use semradiff_tests::backbone_run::{input, limits, run, Run};
use semradiff_tests::generated::GeneratedWeights;

/// (cosine, SQNR dB) of `q` against the reference `x`.
fn agreement(x: &[f32], q: &[f32]) -> (f64, f64) {
    assert_eq!(x.len(), q.len());
    let (mut dot, mut xx, mut qq, mut ee) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
    for (&a, &b) in x.iter().zip(q) {
        let (a, b) = (a as f64, b as f64);
        dot += a * b;
        xx += a * a;
        qq += b * b;
        ee += (a - b) * (a - b);
    }
    (dot / (xx.sqrt() * qq.sqrt()).max(1e-300), 10.0 * (xx / ee.max(1e-300)).log10())
}

/// Every stage and the output of the int8 run within the bounds.
fn check_stages(label: &str, f: &Run, q: &Run) {
    check_stages_within(label, f, q, 0.99, 20.0)
}

/// Every stage and the output of `q` within cosine `min_cos` and SQNR
/// `min_sqnr` dB of `f`.
fn check_stages_within(label: &str, f: &Run, q: &Run, min_cos: f64, min_sqnr: f64) {
    let mut keys: Vec<&String> = f.taps.0.keys().collect();
    keys.sort();
    assert!(keys.len() >= 3, "{label}: taps");
    for key in keys {
        let (a, b) = (&f.taps.0[key], &q.taps.0[key]);
        assert_eq!(a.coords, b.coords, "{label} {key}: the structure does not depend on the precision");
        let (cos, sqnr) = agreement(&a.feat, &b.feat);
        println!("{label} {key:16} rows {:6}  cosine {cos:.5}  SQNR {sqnr:5.1} dB", a.coords.len());
        assert!(cos >= min_cos && sqnr >= min_sqnr, "{label} {key}: cosine {cos}, SQNR {sqnr} dB");
    }
    let (cos, sqnr) = agreement(&f.out, &q.out);
    println!("{label} {:16} cosine {cos:.5}  SQNR {sqnr:5.1} dB", "out");
    assert!(cos >= min_cos && sqnr >= min_sqnr, "{label} out: cosine {cos}, SQNR {sqnr} dB");
    assert_ne!(f.out, q.out, "{label}: the int8 path really ran");
}

#[test]
fn tiny_int8_tracks_f32_at_every_stage() {
    let (coords, feat) = input("ptv3_tiny_io.safetensors");
    let cfg = Ptv3Config::tiny();
    let w = GeneratedWeights::new(&cfg, 42).unwrap();
    let f = run(&cfg, &w, &coords, &feat, &Serial, Precision::F32);
    let q = run(&cfg, &w, &coords, &feat, &Serial, Precision::Int8);
    check_stages("tiny", &f, &q);
}

#[test]
fn ours_m_int8_tracks_f32_at_every_stage() {
    let (coords, feat) = input("ptv3_oursm_io.safetensors");
    let cfg = Ptv3Config::ours_m();
    let w = GeneratedWeights::new(&cfg, 7).unwrap();
    let pool = ThreadPool::new(2).unwrap();
    let f = run(&cfg, &w, &coords, &feat, &pool, Precision::F32);
    let q = run(&cfg, &w, &coords, &feat, &pool, Precision::Int8);
    check_stages("ours-m", &f, &q);
}

/// The opt-in int8 attention core (`Precision::Int8Attention`, decisions
/// item 24): looser bounds than issue 6's int8 (its scores are int8 too),
/// and it must differ from plain int8 (the core really ran).
#[test]
fn int8_attention_tracks_f32_at_every_stage() {
    let pool = ThreadPool::new(2).unwrap();
    for (name, cfg, seed) in
        [("ptv3_tiny_io.safetensors", Ptv3Config::tiny(), 42), ("ptv3_oursm_io.safetensors", Ptv3Config::ours_m(), 7)]
    {
        let (coords, feat) = input(name);
        let w = GeneratedWeights::new(&cfg, seed).unwrap();
        let f = run(&cfg, &w, &coords, &feat, &pool, Precision::F32);
        let q = run(&cfg, &w, &coords, &feat, &pool, Precision::Int8);
        let a = run(&cfg, &w, &coords, &feat, &pool, Precision::Int8Attention);
        check_stages_within(&format!("{name} int8-attn"), &f, &a, 0.99, 25.0);
        assert_ne!(a.out, q.out, "{name}: the int8 core ran");
        let one = run(&cfg, &w, &coords, &feat, &Serial, Precision::Int8Attention);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&one.out), bits(&a.out), "{name}: 1 and 2 threads");
    }
}

#[test]
fn int8_bits_do_not_depend_on_the_thread_count() {
    let pool = ThreadPool::new(2).unwrap();
    for (name, cfg, seed) in
        [("ptv3_tiny_io.safetensors", Ptv3Config::tiny(), 42), ("ptv3_oursm_io.safetensors", Ptv3Config::ours_m(), 7)]
    {
        let (coords, feat) = input(name);
        let w = GeneratedWeights::new(&cfg, seed).unwrap();
        let one = run(&cfg, &w, &coords, &feat, &Serial, Precision::Int8);
        let two = run(&cfg, &w, &coords, &feat, &pool, Precision::Int8);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&one.out), bits(&two.out), "{name}: output");
        for (k, a) in &one.taps.0 {
            assert_eq!(bits(&a.feat), bits(&two.taps.0[k].feat), "{name}: {k}");
        }
        if cfg == Ptv3Config::tiny() {
            // 12 workers, a Jetson Orin's cores (tiny only: CI time).
            let twelve = run(&cfg, &w, &coords, &feat, &ThreadPool::new(12).unwrap(), Precision::Int8);
            assert_eq!(bits(&one.out), bits(&twelve.out), "{name}: output on 12 workers");
        }
    }
}

#[test]
fn int8_plan_is_exact_and_the_weights_shrink_about_4x() {
    for (cfg, name) in
        [(Ptv3Config::ours_m(), "ours-m"), (Ptv3Config::ours_l(), "ours-l"), (Ptv3Config::tiny(), "tiny")]
    {
        let f = Backbone::plan_breakdown(&cfg, &limits(45_000, 2, Precision::F32)).unwrap();
        let q = Backbone::plan_breakdown(&cfg, &limits(45_000, 2, Precision::Int8)).unwrap();
        let ratio = f.weights as f64 / q.weights as f64;
        println!(
            "{name}: weights f32 {} bytes, int8 {} bytes ({ratio:.2}x); total f32 {}, int8 {}",
            f.weights,
            q.weights,
            f.total(),
            q.total()
        );
        // f32 stays: the stem, heads, norms, biases, scales and padding.
        let floor = if name == "tiny" { 2.5 } else { 3.6 };
        assert!(ratio > floor && ratio < 4.0, "{name}: int8 weights {ratio:.2}x smaller");
        assert_eq!(f.structure, q.structure);
        assert_eq!(f.total(), f.weights + f.structure + f.features + f.scratch);
        assert_eq!(q.total(), q.weights + q.structure + q.features + q.scratch);
        assert_eq!(Backbone::plan(&cfg, &limits(45_000, 2, Precision::Int8)).unwrap().bytes(), q.total());
    }
}

/// A source that holds every matrix as int8 (a blob's view): `read_i8`
/// serves stored values, `read` their dequantized f32 values.
struct StoredInt8 {
    inner: GeneratedWeights,
    /// Tensors handed out by `read_i8` (rounded half away from zero, as the
    /// exporter does).
    served: std::cell::Cell<usize>,
}

impl StoredInt8 {
    fn quantized(&self, name: &str) -> Option<(Vec<i8>, Vec<f32>)> {
        let d = self.inner.dims(name)?;
        let shape = d.as_slice();
        if !(name.ends_with(".weight") && (shape.len() == 2 || shape.len() == 5)) {
            return None;
        }
        let v = self.inner.values(name)?;
        let per = v.len() / shape[0];
        let mut q = vec![0i8; v.len()];
        let mut s = vec![0.0f32; shape[0]];
        for r in 0..shape[0] {
            let row = &v[r * per..(r + 1) * per];
            s[r] = semradiff_quant::symmetric_scale(row.iter().fold(0.0f32, |m, x| m.max(x.abs())));
            for (o, &x) in q[r * per..(r + 1) * per].iter_mut().zip(row) {
                *o = semradiff_quant::quantize(x, s[r]);
            }
        }
        Some((q, s))
    }
}

impl WeightSource for StoredInt8 {
    fn dims(&self, name: &str) -> Option<Dims> {
        self.inner.dims(name)
    }
    fn read(&self, name: &str, out: &mut [f32]) -> Result<(), Error> {
        match self.quantized(name) {
            Some((q, s)) => {
                let per = q.len() / s.len();
                for (i, o) in out.iter_mut().enumerate() {
                    *o = q[i] as f32 * s[i / per];
                }
                Ok(())
            }
            None => self.inner.read(name, out),
        }
    }
    fn visit_names(&self, f: &mut dyn FnMut(&str)) {
        self.inner.visit_names(f)
    }
    fn read_i8(&self, name: &str, q: &mut [i8], scales: &mut [f32]) -> Result<bool, Error> {
        let Some((qq, s)) = self.quantized(name) else { return Ok(false) };
        q.copy_from_slice(&qq);
        scales.copy_from_slice(&s);
        self.served.set(self.served.get() + 1);
        Ok(true)
    }
}

#[test]
fn stored_int8_weights_are_used_as_they_are() {
    let (coords, feat) = input("ptv3_tiny_io.safetensors");
    let cfg = Ptv3Config::tiny();
    let stored = StoredInt8 { inner: GeneratedWeights::new(&cfg, 42).unwrap(), served: Default::default() };
    let q = run(&cfg, &stored, &coords, &feat, &Serial, Precision::Int8);
    // Every block layer, pooling and unpooling projection; the stem stays f32.
    let blocks = cfg.blocks();
    let want = blocks * 6 + (cfg.stages() - 1) + 2 * (cfg.stages() - 1);
    assert_eq!(stored.served.get(), want, "int8 tensors served by read_i8");
    // The same values given as f32 and quantized at load: the exporter rounds
    // half away from zero and the kernels half to even, so only ties can
    // differ; the outputs agree closely (and exactly where no tie occurs).
    struct AsF32<'a>(&'a StoredInt8);
    impl WeightSource for AsF32<'_> {
        fn dims(&self, n: &str) -> Option<Dims> {
            self.0.dims(n)
        }
        fn read(&self, n: &str, out: &mut [f32]) -> Result<(), Error> {
            self.0.read(n, out)
        }
        fn visit_names(&self, f: &mut dyn FnMut(&str)) {
            self.0.visit_names(f)
        }
    }
    let r = run(&cfg, &AsF32(&stored), &coords, &feat, &Serial, Precision::Int8);
    let (cos, sqnr) = agreement(&q.out, &r.out);
    println!("stored int8 vs re-quantized dequantized values: cosine {cos:.6}, SQNR {sqnr:.1} dB");
    assert!(cos > 0.9999 && sqnr > 40.0, "cosine {cos}, SQNR {sqnr}");
    // And the f32 run of the dequantized values is close to both.
    let f = run(&cfg, &AsF32(&stored), &coords, &feat, &Serial, Precision::F32);
    check_stages("tiny stored", &f, &q);
}
