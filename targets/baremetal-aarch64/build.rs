//! Sizes the firmware's static arena and links it with `link.x`.
//!
//! `ARENA_BYTES` (in `$OUT_DIR/plan.rs`) is `Pipeline::arena_bytes` of the
//! firmware's configuration in the embedded blob's precision (int8, f16 or
//! f32 weights), computed here by the runtime's own planner in its `no_std`
//! build (the plan depends on the `std` feature: with `std` the
//! pre-processing plans scratch for 8 accumulation threads). The firmware
//! checks it again at start-up.
//!
//! `SEMRADIFF_BM_MODEL` (default `model.srb`) names the blob under
//! `assets/` that the firmware embeds, e.g. `model-int8.srb`.

use semradiff_quant::blob::{AlignedBytes, Blob, BlobWeights};
use semradiff_runtime::ptv3::Precision;
use semradiff_runtime::semradiff::model::{ModelConfig, ModelLimits};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use std::path::Path;

/// The precision of the blob at `path` (`semradiff_quant::blob::precision_of`,
/// the rule the firmware and `semradiff run` use); f32 when the file is
/// absent (a host build without assets: the arena is then not used).
fn blob_precision(path: &Path) -> Precision {
    let Ok(bytes) = std::fs::read(path) else { return Precision::F32 };
    let aligned = AlignedBytes::new(&bytes);
    let blob = Blob::parse(aligned.as_bytes()).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    BlobWeights::new(blob).precision()
}

fn main() {
    let dir = std::env::var("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR");
    let out = std::env::var("OUT_DIR").expect("cargo sets OUT_DIR");
    println!("cargo:rerun-if-changed=link.x");
    println!("cargo:rerun-if-changed=build.rs");

    println!("cargo:rerun-if-env-changed=SEMRADIFF_BM_MODEL");
    let model = std::env::var("SEMRADIFF_BM_MODEL").unwrap_or_else(|_| "model.srb".into());
    if model.is_empty() || model.contains(['/', '\\']) {
        panic!("SEMRADIFF_BM_MODEL must be a file name under assets/, got {model:?}");
    }
    println!("cargo:rustc-env=SEMRADIFF_BM_MODEL_FILE={model}");
    let blob_path = Path::new(&dir).join("assets").join(&model);
    println!("cargo:rerun-if-changed={}", blob_path.display());

    // Must match `semradiff_baremetal_aarch64::config()` (src/lib.rs).
    let cfg = ModelConfig::preset("tiny").expect("the runtime has the tiny preset");
    let mut limits = ModelLimits::for_config(&cfg, 1);
    limits.max_edm_steps = 1;
    limits.precision = blob_precision(&blob_path);
    let need = Pipeline::arena_bytes(&cfg, &limits).expect("the tiny preset plans");
    let s = &cfg.preprocess.sensor;
    let plan = format!(
        "/// `Pipeline::arena_bytes` of the firmware's configuration (tiny, 1 worker,\n\
         /// one step, the blob's precision), from the no_std planner at build time.\n\
         pub const ARENA_BYTES: usize = {need};\n\
         /// Cube shape R x E x A of the preset.\n\
         pub const CUBE_DIMS: [usize; 3] = [{}, {}, {}];\n",
        s.range.bins, s.elevation.bins, s.azimuth.bins
    );
    std::fs::write(Path::new(&out).join("plan.rs"), plan).expect("writing plan.rs");

    if std::env::var("CARGO_CFG_TARGET_OS").as_deref() == Ok("none") {
        println!("cargo:rustc-link-arg-bin=semradiff-bm-fw=-T{dir}/link.x");
        for f in ["cubes.f32le", "poses.f64le", model.as_str()] {
            let p = Path::new(&dir).join("assets").join(f);
            println!("cargo:rerun-if-changed={}", p.display());
            if !p.exists() {
                panic!("assets/{f} is missing: run ./make-assets.sh first (see ../README.md)");
            }
        }
    }
}
