//! One PTv3 backbone forward in a chosen precision on the golden inputs,
//! shared by the precision tests (`int8_backbone`, `f16_backbone`).

use crate::golden::Taps;
use crate::golden_path;
use crate::safetensors_source::SafetensorsSource;
use semradiff_runtime::kernels::Executor;
use semradiff_runtime::ptv3::weights::WeightSource;
use semradiff_runtime::ptv3::{Backbone, Limits, LoadOptions, Precision, Ptv3Config};
use semradiff_runtime::Arena;

/// The output (`points x out_channels`) and the stage taps of one forward.
pub struct Run {
    /// Backbone output.
    pub out: Vec<f32>,
    /// Every stage's features.
    pub taps: Taps,
}

/// Limits for `n` points in the bench grid (150 x 150 x 100).
pub fn limits(n: usize, threads: usize, precision: Precision) -> Limits {
    Limits { max_points: n, grid: Some([150, 150, 100]), threads, precision }
}

/// Builds the backbone from `src` in `precision` and runs it once on
/// `exec`; asserts that the arena's high-water mark is the planner's figure.
pub fn run(
    cfg: &Ptv3Config,
    src: &dyn WeightSource,
    coords: &[[i32; 3]],
    feat: &[f32],
    exec: &dyn Executor,
    precision: Precision,
) -> Run {
    let limits = limits(coords.len(), exec.workers(), precision);
    let plan = Backbone::plan(cfg, &limits).unwrap();
    let mut buf = vec![0u8; plan.bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut bb = Backbone::new(cfg, &limits, src, LoadOptions::default(), &mut arena).unwrap();
    assert_eq!(arena.high_water(), plan.bytes(), "{precision:?}: planner == high-water mark");
    let mut out = vec![0.0; coords.len() * cfg.out_channels()];
    let mut taps = Taps::default();
    bb.forward_with_taps(coords, feat, &mut out, exec, &mut |t| taps.record(t)).unwrap();
    Run { out, taps }
}

/// Coordinates and features of the golden input file `name`.
pub fn input(name: &str) -> (Vec<[i32; 3]>, Vec<f32>) {
    let io = SafetensorsSource::open(&golden_path(name)).unwrap();
    (io.i32_rows3("grid_coord").unwrap(), io.f32s("feat").unwrap().0)
}
