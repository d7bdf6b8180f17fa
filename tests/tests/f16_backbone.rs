//! The PTv3 backbone in `Precision::F16` (packed half weights, widened in
//! the f32 GEMM's tiles): the bits of the f32 backbone run on the same
//! f16-rounded weights at every stage, on 1 and 2 threads; the plan equals
//! the high-water mark; the weight region is about half the f32 one;
//! weights beyond the f16 range are a typed error.

use semradiff_runtime::error::BadValue;
use semradiff_runtime::kernels::{Serial, ThreadPool};
use semradiff_runtime::ptv3::weights::{Dims, WeightSource};
use semradiff_runtime::ptv3::{Backbone, LoadOptions, Precision, Ptv3Config};
use semradiff_runtime::{Arena, Error};
use semradiff_tests::backbone_run::{input, limits, run, Run};
use semradiff_tests::generated::GeneratedWeights;

/// Whether `name` is a matrix the runtime packs (linear, conv, qkv weight).
fn is_matrix(src: &dyn WeightSource, name: &str) -> bool {
    name.ends_with(".weight") && src.dims(name).is_some_and(|d| d.as_slice().len() >= 2)
}

/// `inner` with every matrix rounded to f16 (what an `--dtype f16` export
/// stores), read as f32; other tensors unchanged.
struct RoundedF16<'a>(&'a dyn WeightSource);

impl WeightSource for RoundedF16<'_> {
    fn dims(&self, name: &str) -> Option<Dims> {
        self.0.dims(name)
    }
    fn read(&self, name: &str, out: &mut [f32]) -> Result<(), Error> {
        self.0.read(name, out)?;
        if is_matrix(self.0, name) {
            for v in out.iter_mut() {
                *v = half::f16::from_f32(*v).to_f32();
            }
        }
        Ok(())
    }
    fn visit_names(&self, f: &mut dyn FnMut(&str)) {
        self.0.visit_names(f)
    }
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn assert_same_bits(label: &str, a: &Run, b: &Run) {
    assert_eq!(a.taps.0.len(), b.taps.0.len(), "{label}: taps");
    assert!(a.taps.0.len() >= 3, "{label}: taps");
    for (k, t) in &a.taps.0 {
        assert_eq!(bits(&t.feat), bits(&b.taps.0[k].feat), "{label}: {k}");
    }
    assert_eq!(bits(&a.out), bits(&b.out), "{label}: output");
}

#[test]
fn f16_weights_give_the_bits_of_f32_on_rounded_weights() {
    let pool = ThreadPool::new(2).unwrap();
    for (name, cfg, seed) in
        [("ptv3_tiny_io.safetensors", Ptv3Config::tiny(), 42), ("ptv3_oursm_io.safetensors", Ptv3Config::ours_m(), 7)]
    {
        let (coords, feat) = input(name);
        let w = GeneratedWeights::new(&cfg, seed).unwrap();
        let rounded = RoundedF16(&w);
        let f32_run = run(&cfg, &rounded, &coords, &feat, &pool, Precision::F32);
        let h2 = run(&cfg, &w, &coords, &feat, &pool, Precision::F16);
        assert_same_bits(name, &f32_run, &h2);
        // An f16 source (values already halves) loads to the same bits, and
        // one worker gives the bits of two.
        let h1 = run(&cfg, &rounded, &coords, &feat, &Serial, Precision::F16);
        assert_same_bits(name, &h1, &h2);
        // The rounding is real: f32 on the unrounded weights differs.
        let plain = run(&cfg, &w, &coords, &feat, &pool, Precision::F32);
        assert_ne!(bits(&plain.out), bits(&h2.out), "{name}: the f16 weights really ran");
    }
}

#[test]
fn f16_plan_is_exact_and_the_weights_halve() {
    for (cfg, name) in
        [(Ptv3Config::ours_m(), "ours-m"), (Ptv3Config::ours_l(), "ours-l"), (Ptv3Config::tiny(), "tiny")]
    {
        let f = Backbone::plan_breakdown(&cfg, &limits(45_000, 2, Precision::F32)).unwrap();
        let h = Backbone::plan_breakdown(&cfg, &limits(45_000, 2, Precision::F16)).unwrap();
        let ratio = f.weights as f64 / h.weights as f64;
        println!("{name}: weights f32 {} bytes, f16 {} bytes ({ratio:.3}x)", f.weights, h.weights);
        // Only norms and biases stay f32.
        assert!(ratio > 1.9 && ratio < 2.0, "{name}: f16 weights {ratio:.3}x smaller");
        assert_eq!((f.structure, f.features, f.scratch), (h.structure, h.features, h.scratch), "{name}");
        assert_eq!(Backbone::plan(&cfg, &limits(45_000, 2, Precision::F16)).unwrap().bytes(), h.total());
    }
}

#[test]
fn weights_beyond_the_f16_range_are_a_typed_error() {
    struct Scaled<'a>(&'a dyn WeightSource, &'a str);
    impl WeightSource for Scaled<'_> {
        fn dims(&self, name: &str) -> Option<Dims> {
            self.0.dims(name)
        }
        fn read(&self, name: &str, out: &mut [f32]) -> Result<(), Error> {
            self.0.read(name, out)?;
            if name == self.1 {
                out[3] = 70_000.0;
            }
            Ok(())
        }
        fn visit_names(&self, f: &mut dyn FnMut(&str)) {
            self.0.visit_names(f)
        }
    }
    let cfg = Ptv3Config::tiny();
    let w = GeneratedWeights::new(&cfg, 42).unwrap();
    let mut names = Vec::new();
    w.visit_names(&mut |n| names.push(n.to_string()));
    // One linear, one conv, one qkv matrix.
    for pick in ["mlp.0.fc1.weight", "cpe.0.weight", "attn.qkv.weight"] {
        let name = names.iter().find(|n| n.ends_with(pick)).unwrap();
        let src = Scaled(&w, name);
        for precision in [Precision::F16, Precision::F32] {
            let limits = limits(1000, 1, precision);
            let mut buf = vec![0u8; Backbone::plan(&cfg, &limits).unwrap().bytes_unaligned()];
            let mut arena = Arena::new(&mut buf);
            let r = Backbone::new(&cfg, &limits, &src, LoadOptions::default(), &mut arena);
            match precision {
                Precision::F16 => assert!(
                    matches!(r, Err(Error::BadValue { index: 3, kind: BadValue::Infinite, .. })),
                    "{name}: {:?}",
                    r.err()
                ),
                _ => assert!(r.is_ok(), "{name}: f32 holds 70 000"),
            }
        }
    }
}
