//! The deterministic weights of tools/reference/GENERATED_WEIGHTS.md, as a
//! `WeightSource` (values computed on demand from `(seed, name, index)`).

use semradiff_runtime::ptv3::weights::{visit_expected, Dims, WeightSource};
use semradiff_runtime::ptv3::Ptv3Config;
use semradiff_runtime::semradiff::model::{ModelConfig, STAGE1_PREFIX, STAGE2_PREFIX, TEACHER_PREFIX};
use semradiff_runtime::Error;
use std::collections::BTreeMap;

/// splitmix64 finaliser (wrapping).
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// FNV-1a 64 over the UTF-8 bytes of `name`.
pub fn fnv1a64(name: &str) -> u64 {
    let mut h = 0xCBF2_9CE4_8422_2325u64;
    for &b in name.as_bytes() {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01B3);
    }
    h
}

/// Generation rule of a tensor.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Rule {
    RunningVar,
    RunningMean,
    NormWeight,
    NormBias,
    Bias,
    FanIn(f32),
}

/// Element values of tensor `name` (shape `shape`); `sibling_weight_rank`
/// is the rank of `name` with `.bias` replaced by `.weight`, if present.
pub fn generate(
    name: &str,
    shape: &[usize],
    seed: u64,
    sibling_weight_rank: Option<usize>,
    out: &mut [f32],
) -> Result<(), String> {
    let rule = if name.ends_with(".running_var") {
        Rule::RunningVar
    } else if name.ends_with(".running_mean") {
        Rule::RunningMean
    } else if name.ends_with(".weight") && shape.len() == 1 {
        Rule::NormWeight
    } else if name.ends_with(".bias") {
        if sibling_weight_rank == Some(1) {
            Rule::NormBias
        } else {
            Rule::Bias
        }
    } else if name.ends_with(".weight") && (shape.len() == 2 || shape.len() == 5) {
        let numel: usize = shape.iter().product();
        let fan_in = numel / shape[0];
        Rule::FanIn((1.0 / (fan_in as f64).sqrt()) as f32)
    } else {
        return Err(format!("no generation rule for {name} {shape:?}"));
    };
    let key = fnv1a64(name) ^ splitmix64(seed);
    for (i, o) in out.iter_mut().enumerate() {
        let k = splitmix64(key.wrapping_add(i as u64)) >> 40;
        let u = k as f32 / 16_777_216.0;
        let v = (k as i64 - (1 << 23)) as f32 / 8_388_608.0;
        *o = match rule {
            Rule::RunningVar => 0.5f32 + u,
            Rule::RunningMean => 0.2f32 * v,
            Rule::NormWeight => 1.0f32 + 0.1f32 * v,
            Rule::NormBias => 0.1f32 * v,
            Rule::Bias => 0.05f32 * v,
            Rule::FanIn(s) => s * v,
        };
    }
    Ok(())
}

/// Every tensor of a configuration, generated from `seed` (names without prefix).
#[derive(Clone, Debug)]
pub struct GeneratedWeights {
    seed: u64,
    shapes: BTreeMap<String, Vec<usize>>,
}

impl GeneratedWeights {
    /// The tensors `cfg` expects, generated from `seed`.
    pub fn new(cfg: &Ptv3Config, seed: u64) -> Result<Self, Error> {
        let mut shapes = BTreeMap::new();
        visit_expected(cfg, &mut |n, d| {
            shapes.insert(n.to_string(), d.as_slice().to_vec());
        })?;
        Ok(GeneratedWeights { seed, shapes })
    }

    /// Every tensor of both stages of a model (full names, `stage1.` /
    /// `stage2.` prefixes, and `teacher.` when `cfg` records a teacher;
    /// docs/model-format.md "Generated models"). The name is part of each
    /// value's key, so the teacher's weights differ from the student's.
    pub fn for_model(cfg: &ModelConfig, seed: u64) -> Result<Self, Error> {
        let mut shapes = BTreeMap::new();
        let teacher = cfg.networks.teacher.map(|_| (TEACHER_PREFIX, &cfg.stage2));
        for (prefix, stage) in [(STAGE1_PREFIX, &cfg.stage1), (STAGE2_PREFIX, &cfg.stage2)].into_iter().chain(teacher) {
            visit_expected(stage, &mut |n, d| {
                shapes.insert(format!("{prefix}{n}"), d.as_slice().to_vec());
            })?;
        }
        Ok(GeneratedWeights { seed, shapes })
    }

    /// Tensor names and shapes, sorted by name.
    pub fn shapes(&self) -> impl Iterator<Item = (&str, &[usize])> {
        self.shapes.iter().map(|(n, s)| (n.as_str(), s.as_slice()))
    }

    /// Values of one tensor.
    pub fn values(&self, name: &str) -> Option<Vec<f32>> {
        let shape = self.shapes.get(name)?;
        let mut out = vec![0.0; shape.iter().product()];
        self.read(name, &mut out).ok()?;
        Some(out)
    }
}

impl WeightSource for GeneratedWeights {
    fn dims(&self, name: &str) -> Option<Dims> {
        self.shapes.get(name).map(|s| Dims::new(s))
    }

    fn read(&self, name: &str, out: &mut [f32]) -> Result<(), Error> {
        let shape = self.shapes.get(name).ok_or(Error::WeightRead { reason: "no such tensor" })?;
        let sibling = name.strip_suffix(".bias").and_then(|m| self.shapes.get(&format!("{m}.weight"))).map(|s| s.len());
        generate(name, shape, self.seed, sibling, out).map_err(|_| Error::WeightRead { reason: "no generation rule" })
    }

    fn visit_names(&self, f: &mut dyn FnMut(&str)) {
        for n in self.shapes.keys() {
            f(n);
        }
    }
}
