//! PTv3 error paths and the arena contract: bad inputs are typed errors,
//! weight problems are listed by name and shape, the plan is exact and a
//! smaller arena fails cleanly.

use semradiff_runtime::arena::AlignedBuffer;
use semradiff_runtime::error::BadValue;
use semradiff_runtime::kernels::{Serial, ThreadPool};
use semradiff_runtime::ptv3::weights::{Dims, IssueKind, WeightReport, WeightSource};
use semradiff_runtime::ptv3::{Backbone, Limits, LoadOptions, Precision, Ptv3Config};
use semradiff_runtime::{Arena, Error};
use semradiff_tests::generated::GeneratedWeights;
use semradiff_tests::golden_path;
use semradiff_tests::safetensors_source::SafetensorsSource;

fn tiny_weights() -> SafetensorsSource {
    SafetensorsSource::open(&golden_path("ptv3_tiny_weights.safetensors")).unwrap()
}

const OPTS: LoadOptions<'static> = LoadOptions { prefix: "backbone.", conv_layout: None };

fn scene(n: usize) -> (Vec<[u32; 3]>, Vec<f32>) {
    let coords: Vec<[u32; 3]> = (0..n as u32).map(|i| [i % 17 * 3, (i / 17) % 13 * 2, i / 221]).collect();
    let feat = (0..2 * n).map(|i| (i % 7) as f32 / 7.0).collect();
    (coords, feat)
}

fn with_backbone(limits: Limits, f: impl FnOnce(&mut Backbone<'_>)) {
    let cfg = Ptv3Config::tiny();
    let w = tiny_weights();
    let mut buf = vec![0u8; Backbone::plan(&cfg, &limits).unwrap().bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut bb = Backbone::new(&cfg, &limits, &w, OPTS, &mut arena).unwrap();
    f(&mut bb);
}

#[test]
fn bad_inputs_are_typed_errors() {
    let limits = Limits { max_points: 300, grid: Some([64, 64, 64]), threads: 1, precision: Precision::F32 };
    with_backbone(limits, |bb| {
        let (mut coords, mut feat) = scene(200);
        let mut out = vec![0.0; 200 * 16];
        bb.forward(&coords, &feat, &mut out, &Serial).unwrap();
        coords[150] = coords[42];
        assert_eq!(
            bb.forward(&coords, &feat, &mut out, &Serial),
            Err(Error::Duplicate { what: "grid_coord", index: 150 })
        );
        coords[150] = [63, 63, 63];
        assert_eq!(
            bb.forward(&coords, &feat[..399], &mut out, &Serial),
            Err(Error::ShapeMismatch { what: "feat", expected: 400, got: 399 })
        );
        assert_eq!(
            bb.forward(&coords, &feat, &mut out[..100], &Serial),
            Err(Error::ShapeMismatch { what: "out", expected: 3200, got: 100 })
        );
        feat[33] = f32::NAN;
        assert_eq!(
            bb.forward(&coords, &feat, &mut out, &Serial),
            Err(Error::BadValue { what: "feat", index: 33, kind: BadValue::NaN })
        );
        feat[33] = 0.5;
        coords[7][1] = 64;
        assert_eq!(
            bb.forward(&coords, &feat, &mut out, &Serial),
            Err(Error::OutOfRange { what: "grid_coord", index: 22, value: 64, limit: 64 })
        );
        coords[7][1] = 0;
        let mut signed: Vec<[i32; 3]> = coords.iter().map(|c| [c[0] as i32, c[1] as i32, c[2] as i32]).collect();
        signed[9][2] = -1;
        assert_eq!(
            bb.forward(&signed, &feat, &mut out, &Serial),
            Err(Error::BadValue { what: "grid_coord", index: 29, kind: BadValue::Negative })
        );
        let empty: [[u32; 3]; 0] = [];
        assert_eq!(bb.forward(&empty, &[], &mut [], &Serial), Err(Error::EmptyInput { what: "grid_coord" }));
        let (big, bigf) = scene(301);
        assert_eq!(
            bb.forward(&big, &bigf, &mut vec![0.0; 301 * 16], &Serial),
            Err(Error::CapacityExceeded { what: "grid_coord", capacity: 300 })
        );
        let pool = ThreadPool::new(2).unwrap();
        assert!(matches!(bb.forward(&coords, &feat, &mut out, &pool), Err(Error::BadConfig { field: "threads", .. })));
        // After all those errors the backbone still works.
        bb.forward(&coords, &feat, &mut out, &Serial).unwrap();
    });
}

#[test]
fn depth_above_16_is_rejected() {
    with_backbone(Limits::points(10), |bb| {
        let coords = [[0u32, 0, 0], [70_000, 1, 1]];
        let mut out = vec![0.0; 32];
        assert_eq!(
            bb.forward(&coords, &[0.0; 4], &mut out, &Serial),
            Err(Error::OutOfRange { what: "grid_coord", index: 1, value: 70_000, limit: 65_536 })
        );
    });
}

/// The tiny checkpoint with edits: tensors dropped, added, reshaped or moved
/// to spconv 1.x layout.
struct Edited {
    inner: SafetensorsSource,
    drop: Vec<&'static str>,
    extra: Vec<(&'static str, Vec<usize>)>,
    reshape: Vec<(&'static str, Vec<usize>)>,
    /// (tensor, flat index, value) written over what the checkpoint holds.
    poison: Vec<(&'static str, usize, f32)>,
    spconv1: bool,
}

impl Edited {
    fn new() -> Self {
        Edited { inner: tiny_weights(), drop: vec![], extra: vec![], reshape: vec![], poison: vec![], spconv1: false }
    }
    fn is_conv(&self, name: &str) -> bool {
        self.inner.entry(name).is_some_and(|e| e.shape.len() == 5)
    }
}

impl WeightSource for Edited {
    fn dims(&self, name: &str) -> Option<Dims> {
        if self.drop.contains(&name) {
            return None;
        }
        if let Some((_, s)) = self.extra.iter().chain(&self.reshape).find(|(n, _)| *n == name) {
            return Some(Dims::new(s));
        }
        let d = self.inner.dims(name)?;
        if self.spconv1 && self.is_conv(name) {
            let s = d.as_slice();
            return Some(Dims::new(&[s[1], s[2], s[3], s[4], s[0]]));
        }
        Some(d)
    }
    fn read(&self, name: &str, out: &mut [f32]) -> Result<(), Error> {
        if !(self.spconv1 && self.is_conv(name)) {
            self.inner.read(name, out)?;
            for &(_, i, v) in self.poison.iter().filter(|p| p.0 == name) {
                out[i] = v;
            }
            return Ok(());
        }
        let s = self.inner.entry(name).unwrap().shape.clone();
        let (cout, k3, cin) = (s[0], s[1] * s[2] * s[3], s[4]);
        let mut w2 = vec![0.0; out.len()];
        self.inner.read(name, &mut w2)?;
        for co in 0..cout {
            for o in 0..k3 {
                for ci in 0..cin {
                    out[(o * cin + ci) * cout + co] = w2[(co * k3 + o) * cin + ci];
                }
            }
        }
        Ok(())
    }
    fn visit_names(&self, f: &mut dyn FnMut(&str)) {
        self.inner.visit_names(&mut |n| {
            if !self.drop.contains(&n) {
                f(n)
            }
        });
        for (n, _) in &self.extra {
            f(n);
        }
    }
}

#[test]
fn weight_problems_are_listed_by_name_and_shape() {
    let cfg = Ptv3Config::tiny();
    let mut src = Edited::new();
    src.drop = vec!["backbone.enc.enc1.block0.attn.proj.bias", "backbone.dec.dec0.up.proj_skip.1.running_var"];
    src.extra =
        vec![("backbone.enc.enc0.block0.attn.rpe_table", vec![3, 1]), ("struct_head.weight", vec![1, 3, 3, 3, 16])];
    src.reshape = vec![
        ("backbone.enc.enc2.block0.mlp.0.fc1.weight", vec![255, 64]),
        ("backbone.embedding.stem.conv.weight", vec![16, 3, 3, 3, 2]),
    ];
    let report = WeightReport::check(&cfg, &src, OPTS).unwrap();
    let listed: Vec<(IssueKind, &str, Option<String>)> =
        report.entries.iter().map(|e| (e.kind, e.name.as_str(), e.found.map(|d| d.to_string()))).collect();
    assert_eq!(
        listed,
        vec![
            (IssueKind::Misshaped, "backbone.embedding.stem.conv.weight", Some("[16, 3, 3, 3, 2]".into())),
            (IssueKind::Missing, "backbone.enc.enc1.block0.attn.proj.bias", None),
            (IssueKind::Misshaped, "backbone.enc.enc2.block0.mlp.0.fc1.weight", Some("[255, 64]".into())),
            (IssueKind::Missing, "backbone.dec.dec0.up.proj_skip.1.running_var", None),
            (IssueKind::Extra, "backbone.enc.enc0.block0.attn.rpe_table", Some("[3, 1]".into())),
        ]
    );
    assert_eq!(report.entries[0].expected.unwrap().to_string(), "[16, 5, 5, 5, 2]");
    let text = report.to_string();
    assert!(text.contains("5 weight problem(s): 2 missing, 1 unexpected, 2 mis-shaped"), "{text}");
    assert!(text.contains("missing: backbone.dec.dec0.up.proj_skip.1.running_var (expected [16])"), "{text}");
    // Names outside the prefix (other heads) are not ours; num_batches_tracked is fine.
    let limits = Limits::points(100);
    let mut buf = vec![0u8; Backbone::plan(&cfg, &limits).unwrap().bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let e = Backbone::new(&cfg, &limits, &src, OPTS, &mut arena).unwrap_err();
    assert_eq!(e, Error::WeightMismatch { missing: 2, extra: 1, misshaped: 2, ambiguous: 0, non_finite: 0 });
    // The wrong prefix: everything missing, nothing "extra" under the prefix.
    let r = WeightReport::check(&cfg, &tiny_weights(), LoadOptions { prefix: "module.backbone.", conv_layout: None })
        .unwrap();
    assert_eq!((r.counts.missing, r.counts.extra, r.unlisted()), (131, 0, 131 - 32));
}

#[test]
fn a_negative_batch_norm_variance_is_refused_at_load() {
    // It would fold to a NaN scale, and every output would silently be NaN.
    let cfg = Ptv3Config::tiny();
    let limits = Limits::points(100);
    let mut buf = vec![0u8; Backbone::plan(&cfg, &limits).unwrap().bytes_unaligned()];
    for (value, what) in [(-0.5f32, "batch_norm.running_var"), (f32::NAN, "weights")] {
        let mut src = Edited::new();
        src.poison = vec![("backbone.dec.dec0.up.proj_skip.1.running_var", 3, value)];
        let mut arena = Arena::new(&mut buf);
        let e = Backbone::new(&cfg, &limits, &src, OPTS, &mut arena).unwrap_err();
        assert!(matches!(e, Error::BadValue { what: w, index: 3, .. } if w == what), "{e:?}");
    }
}

#[test]
fn spconv1_layout_gives_the_same_bits() {
    let cfg = Ptv3Config::tiny();
    let limits = Limits::points(300);
    let (coords, feat) = scene(250);
    let run = |src: &dyn WeightSource, layout| {
        let mut buf = vec![0u8; Backbone::plan(&cfg, &limits).unwrap().bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut bb =
            Backbone::new(&cfg, &limits, src, LoadOptions { prefix: "backbone.", conv_layout: layout }, &mut arena)
                .unwrap();
        let mut out = vec![0.0; 250 * 16];
        bb.forward(&coords, &feat, &mut out, &Serial).unwrap();
        out
    };
    let mut v1 = Edited::new();
    v1.spconv1 = true;
    let a = run(&tiny_weights(), None);
    assert_eq!(a, run(&v1, None));
    assert_eq!(a, run(&v1, Some(semradiff_runtime::sparse::subm_conv::ConvLayout::Spconv1)));
    // spconv 2 weights read as spconv 1: the report expects the spconv 1
    // shape (it used to print the found shape as the expected one).
    let opts = LoadOptions {
        prefix: "backbone.",
        conv_layout: Some(semradiff_runtime::sparse::subm_conv::ConvLayout::Spconv1),
    };
    let r = WeightReport::check(&cfg, &tiny_weights(), opts).unwrap();
    let stem = r.entries.iter().find(|e| e.name == "backbone.embedding.stem.conv.weight").unwrap();
    assert_eq!(
        (stem.kind, stem.expected.unwrap().to_string(), stem.found.unwrap().to_string()),
        (IssueKind::Misshaped, "[5, 5, 5, 2, 16]".to_string(), "[16, 5, 5, 5, 2]".to_string())
    );
}

#[test]
fn plan_is_exact_and_a_smaller_arena_fails_cleanly() {
    let cfg = Ptv3Config::ours_m();
    let limits = Limits { max_points: 20_000, grid: Some([150, 150, 100]), threads: 2, precision: Precision::F32 };
    let gen = GeneratedWeights::new(&cfg, 7).unwrap();
    let plan = Backbone::plan(&cfg, &limits).unwrap();
    let parts = Backbone::plan_breakdown(&cfg, &limits).unwrap();
    assert_eq!(parts.total(), plan.bytes());
    assert_eq!(Backbone::arena_bytes(&cfg, &limits).unwrap(), plan.bytes());
    let mut buf = AlignedVec::new(plan.bytes());
    {
        let mut arena = Arena::new(buf.as_mut());
        Backbone::new(&cfg, &limits, &gen, LoadOptions::default(), &mut arena).unwrap();
        assert_eq!(arena.high_water(), plan.bytes());
    }
    let mut arena = Arena::new(&mut buf.as_mut()[..plan.bytes() - 64]);
    let e = Backbone::new(&cfg, &limits, &gen, LoadOptions::default(), &mut arena).unwrap_err();
    assert!(
        matches!(e, Error::ArenaTooSmall { needed, got, .. } if needed == plan.bytes() && got == plan.bytes() - 64),
        "{e:?}"
    );
    // Other presets plan too.
    for (c, l) in [(Ptv3Config::ours_l(), Limits::points(45_000)), (Ptv3Config::tiny(), Limits::points(1))] {
        assert!(Backbone::arena_bytes(&c, &l).unwrap() > 0);
    }
    let mut tiny_buf = AlignedBuffer::<64>::new();
    let mut arena = Arena::new(&mut tiny_buf.0);
    assert!(matches!(
        Backbone::new(&Ptv3Config::tiny(), &Limits::points(10), &tiny_weights(), OPTS, &mut arena),
        Err(Error::ArenaTooSmall { .. })
    ));
}

/// A heap buffer starting on a 64-byte boundary (so `plan.bytes()` suffices).
struct AlignedVec {
    raw: Vec<u8>,
    off: usize,
    len: usize,
}

impl AlignedVec {
    fn new(len: usize) -> Self {
        let raw = vec![0u8; len + 64];
        let off = raw.as_ptr().align_offset(64);
        AlignedVec { raw, off, len }
    }
    fn as_mut(&mut self) -> &mut [u8] {
        &mut self.raw[self.off..self.off + self.len]
    }
}

/// The tiny checkpoint with every decoder's coarse unpooling branch zeroed
/// (`up.proj.0` and the BN shift), so `GELU(BN(Linear(x))) = 0`.
struct ZeroCoarse(SafetensorsSource);

impl WeightSource for ZeroCoarse {
    fn dims(&self, name: &str) -> Option<Dims> {
        self.0.dims(name)
    }
    fn read(&self, name: &str, out: &mut [f32]) -> Result<(), Error> {
        self.0.read(name, out)?;
        let zero = name.contains(".up.proj.0.")
            || (name.contains(".up.proj.1.") && (name.ends_with(".bias") || name.ends_with(".running_mean")));
        if zero {
            out.fill(0.0);
        }
        Ok(())
    }
    fn visit_names(&self, f: &mut dyn FnMut(&str)) {
        self.0.visit_names(f)
    }
}

#[test]
fn decoder_cpe_modes_differ_only_through_the_coarse_branch() {
    let limits = Limits::points(300);
    let (coords, feat) = scene(250);
    let run = |src: &dyn WeightSource, mode| {
        let mut cfg = Ptv3Config::tiny();
        cfg.decoder_cpe = mode;
        let mut buf = vec![0u8; Backbone::plan(&cfg, &limits).unwrap().bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut bb = Backbone::new(&cfg, &limits, src, OPTS, &mut arena).unwrap();
        let mut out = vec![0.0; 250 * 16];
        bb.forward(&coords, &feat, &mut out, &Serial).unwrap();
        out
    };
    use semradiff_runtime::ptv3::DecoderCpe::{SkipBranch, Sum};
    let zero = ZeroCoarse(tiny_weights());
    assert_eq!(run(&zero, Sum), run(&zero, SkipBranch));
    let w = tiny_weights();
    let (a, b) = (run(&w, Sum), run(&w, SkipBranch));
    assert!(a.iter().zip(&b).any(|(x, y)| (x - y).abs() > 1e-3));
}
