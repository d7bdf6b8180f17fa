//! Golden PTv3 runs: load an io file, run the runtime with stage taps, and
//! compare every stage (rows matched by grid_coord) with the tolerance of
//! tests/golden/README.md: `|rust - ref| <= 1e-4 * max(1, |ref|)`.

use crate::safetensors_source::SafetensorsSource;
use semradiff_runtime::ptv3::{Stage, Tap};
use semradiff_runtime::semradiff::model::ModelConfig;
use semradiff_tools::model_io::config;
use std::collections::HashMap;

/// A captured stage output.
#[derive(Clone, Debug, Default)]
pub struct Captured {
    /// Voxel coordinates per row.
    pub coords: Vec<[u32; 3]>,
    /// Row-major features.
    pub feat: Vec<f32>,
    /// Feature width.
    pub channels: usize,
}

/// The golden key prefix of a stage (`out.embedding`, `out.enc2`, ...).
pub fn stage_key(s: Stage) -> String {
    match s {
        Stage::Embedding => "out.embedding".into(),
        Stage::Encoder(i) => format!("out.enc{i}"),
        Stage::Decoder(i) => format!("out.dec{i}"),
    }
}

/// A tap callback's state: every stage by golden key.
#[derive(Default, Debug)]
pub struct Taps(pub HashMap<String, Captured>);

impl Taps {
    /// Records one tap.
    pub fn record(&mut self, t: &Tap<'_>) {
        let c = Captured { coords: t.grid_coord.to_vec(), feat: t.feat.to_vec(), channels: t.channels };
        self.0.insert(stage_key(t.stage), c);
    }
}

/// Worst relative error of one stage.
#[derive(Clone, Debug)]
pub struct StageError {
    /// Golden key.
    pub key: String,
    /// max |a - b| / max(1, |b|).
    pub max_rel: f32,
    /// Rows compared.
    pub rows: usize,
}

/// Compares `got` with the golden `key.feat` (rows matched through
/// `key.grid_coord`, or in input order when `coords_in_input_order` and the
/// golden has no grid_coord for this key).
pub fn compare(
    io: &SafetensorsSource,
    key: &str,
    got: &Captured,
    input_coords: &[[u32; 3]],
) -> Result<StageError, String> {
    let (want, shape) = io.f32s(&format!("{key}.feat"))?;
    let c = shape[1];
    if c != got.channels {
        return Err(format!("{key}: channels {} vs golden {c}", got.channels));
    }
    let ref_coords: Vec<[u32; 3]> = match io.i32_rows3(&format!("{key}.grid_coord")) {
        Ok(rows) => rows.iter().map(|r| [r[0] as u32, r[1] as u32, r[2] as u32]).collect(),
        Err(_) => input_coords.to_vec(),
    };
    if ref_coords.len() != got.coords.len() {
        return Err(format!("{key}: {} rows vs golden {}", got.coords.len(), ref_coords.len()));
    }
    let index: HashMap<[u32; 3], usize> = got.coords.iter().enumerate().map(|(i, &c)| (c, i)).collect();
    let mut max_rel = 0.0f32;
    for (r, rc) in ref_coords.iter().enumerate() {
        let &g = index.get(rc).ok_or_else(|| format!("{key}: golden voxel {rc:?} not produced"))?;
        for j in 0..c {
            let (a, b) = (got.feat[g * c + j], want[r * c + j]);
            let e = (a - b).abs() / b.abs().max(1.0);
            if e.is_nan() || a.is_nan() {
                return Err(format!("{key}: NaN at row {r} channel {j}"));
            }
            max_rel = max_rel.max(e);
        }
    }
    Ok(StageError { key: key.to_string(), max_rel, rows: ref_coords.len() })
}

/// The Stage I input of tests/golden/semradiff_tiny_io.safetensors.
pub struct ModelGolden {
    /// The io file (reference tensors and metadata).
    pub io: SafetensorsSource,
    /// The model configuration stored in it (the `tiny` preset).
    pub cfg: ModelConfig,
    /// Seed of the generated weights (`seed`).
    pub weight_seed: u64,
    /// Noise seed of the pipeline run (`pipeline.seed`).
    pub pipeline_seed: u64,
    /// Voxel index, M rows.
    pub coords: Vec<[u32; 3]>,
    /// Normalised intensity I_c, M values.
    pub intensity: Vec<f32>,
    /// CFAR occupancy I_p, M values.
    pub rpc: Vec<f32>,
}

/// Loads [`ModelGolden`] (panics on a malformed golden: test helper).
pub fn model_golden() -> ModelGolden {
    let io = SafetensorsSource::open(&crate::golden_path("semradiff_tiny_io.safetensors")).unwrap();
    let cfg = config::parse(io.meta("config").unwrap()).unwrap().config;
    let seed = |key: &str| io.meta(key).unwrap().parse::<u64>().unwrap();
    let (weight_seed, pipeline_seed) = (seed("seed"), seed("pipeline.seed"));
    let coords: Vec<[u32; 3]> =
        io.i32_rows3("input.grid_coord").unwrap().iter().map(|c| [c[0] as u32, c[1] as u32, c[2] as u32]).collect();
    let (feat, shape) = io.f32s("input.feat").unwrap();
    assert_eq!(shape, [coords.len(), 2]);
    let intensity = feat.iter().step_by(2).copied().collect();
    let rpc = feat.iter().skip(1).step_by(2).copied().collect();
    ModelGolden { io, cfg, weight_seed, pipeline_seed, coords, intensity, rpc }
}
