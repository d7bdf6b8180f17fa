//! JSON mirror of the runtime's [`PreprocessConfig`] (sensor geometry,
//! Cartesian grid, K, q and CFAR), e.g. the `tiny` preset:
//!
//! ```json
//! {
//!   "sensor": {
//!     "range":     {"bins": 48, "min_m": 4.0, "max_m": 40.0},
//!     "elevation": {"bins": 32, "min_deg": -45.0, "max_deg": 45.0, "spacing": "uniform_angle"},
//!     "azimuth":   {"bins": 64, "min_deg": -25.0, "max_deg": 25.0, "spacing": "uniform_angle"}
//!   },
//!   "grid": {"dims": [64, 64, 32], "min": [4.0, -20.0, -20.0], "max": [40.0, 20.0, 10.0]},
//!   "frames": 5,
//!   "q_percent": 2.0,
//!   "cfar": {"guard": 1, "train": 4, "pfa": 0.001, "cross_range": null, "max_detections": 1024}
//! }
//! ```
//!
//! `spacing` is `"uniform_angle"` or `"uniform_sine"`; `cross_range` is
//! `{"guard": g, "train": t}`, `null` or absent. Every other field is
//! required, unknown fields are rejected, and the result must pass
//! [`PreprocessConfig::validate`].

use semradiff_runtime::radar::config::{CfarConfig, CrossRangeCfar};
use semradiff_runtime::radar::{AngleAxis, BinSpacing, CartesianGrid, PreprocessConfig, RangeAxis, SensorGeometry};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The JSON form of [`PreprocessConfig`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreprocessConfigJson {
    /// Spherical cube geometry.
    pub sensor: SensorJson,
    /// Cartesian voxel grid.
    pub grid: GridJson,
    /// K: frames accumulated.
    pub frames: usize,
    /// q_th in percent.
    pub q_percent: f32,
    /// CFAR parameters.
    pub cfar: CfarJson,
}

/// The JSON form of [`SensorGeometry`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SensorJson {
    /// Range axis.
    pub range: RangeJson,
    /// Elevation axis.
    pub elevation: AngleJson,
    /// Azimuth axis.
    pub azimuth: AngleJson,
}

/// The JSON form of [`RangeAxis`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RangeJson {
    /// R.
    pub bins: usize,
    /// Metres.
    pub min_m: f32,
    /// Metres.
    pub max_m: f32,
}

/// The JSON form of [`AngleAxis`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AngleJson {
    /// E or A.
    pub bins: usize,
    /// Degrees.
    pub min_deg: f32,
    /// Degrees.
    pub max_deg: f32,
    /// Bin-centre rule.
    pub spacing: SpacingJson,
}

/// The JSON form of [`BinSpacing`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpacingJson {
    /// `"uniform_angle"`.
    UniformAngle,
    /// `"uniform_sine"`.
    UniformSine,
}

/// The JSON form of [`CartesianGrid`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridJson {
    /// `[X, Y, Z]`.
    pub dims: [usize; 3],
    /// Lower corner, metres.
    pub min: [f32; 3],
    /// Upper corner, metres.
    pub max: [f32; 3],
}

/// The JSON form of [`CfarConfig`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CfarJson {
    /// Guard cells each side (range).
    pub guard: usize,
    /// Training cells each side (range).
    pub train: usize,
    /// False-alarm probability.
    pub pfa: f64,
    /// Optional cross-range pass.
    #[serde(default)]
    pub cross_range: Option<CrossRangeJson>,
    /// Detections kept per frame.
    pub max_detections: usize,
}

/// The JSON form of [`CrossRangeCfar`].
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CrossRangeJson {
    /// Guard cells each side (azimuth).
    pub guard: usize,
    /// Training cells each side (azimuth).
    pub train: usize,
}

impl From<&PreprocessConfig> for PreprocessConfigJson {
    fn from(c: &PreprocessConfig) -> Self {
        let angle = |a: &AngleAxis| AngleJson {
            bins: a.bins,
            min_deg: a.min_deg,
            max_deg: a.max_deg,
            spacing: match a.spacing {
                BinSpacing::UniformAngle => SpacingJson::UniformAngle,
                BinSpacing::UniformSine => SpacingJson::UniformSine,
            },
        };
        let s = &c.sensor;
        PreprocessConfigJson {
            sensor: SensorJson {
                range: RangeJson { bins: s.range.bins, min_m: s.range.min_m, max_m: s.range.max_m },
                elevation: angle(&s.elevation),
                azimuth: angle(&s.azimuth),
            },
            grid: GridJson { dims: c.grid.dims, min: c.grid.min, max: c.grid.max },
            frames: c.frames,
            q_percent: c.q_percent,
            cfar: CfarJson {
                guard: c.cfar.guard,
                train: c.cfar.train,
                pfa: c.cfar.pfa,
                cross_range: c.cfar.cross_range.map(|x| CrossRangeJson { guard: x.guard, train: x.train }),
                max_detections: c.cfar.max_detections,
            },
        }
    }
}

impl From<&PreprocessConfigJson> for PreprocessConfig {
    fn from(j: &PreprocessConfigJson) -> Self {
        let angle = |a: &AngleJson| AngleAxis {
            bins: a.bins,
            min_deg: a.min_deg,
            max_deg: a.max_deg,
            spacing: match a.spacing {
                SpacingJson::UniformAngle => BinSpacing::UniformAngle,
                SpacingJson::UniformSine => BinSpacing::UniformSine,
            },
        };
        let s = &j.sensor;
        PreprocessConfig {
            sensor: SensorGeometry {
                range: RangeAxis { bins: s.range.bins, min_m: s.range.min_m, max_m: s.range.max_m },
                elevation: angle(&s.elevation),
                azimuth: angle(&s.azimuth),
            },
            grid: CartesianGrid { dims: j.grid.dims, min: j.grid.min, max: j.grid.max },
            frames: j.frames,
            q_percent: j.q_percent,
            cfar: CfarConfig {
                guard: j.cfar.guard,
                train: j.cfar.train,
                pfa: j.cfar.pfa,
                cross_range: j.cfar.cross_range.as_ref().map(|x| CrossRangeCfar { guard: x.guard, train: x.train }),
                max_detections: j.cfar.max_detections,
            },
        }
    }
}

/// What is wrong with a configuration file.
#[derive(Debug, thiserror::Error)]
pub enum ConfigErrorKind {
    /// The file could not be read.
    #[error("not a preset (`paper`, `tiny`) nor a readable JSON file: {0}")]
    Io(std::io::Error),
    /// Not JSON of the expected form (the message has line and column).
    #[error("{0}")]
    Json(serde_json::Error),
    /// Parsed, but [`PreprocessConfig::validate`] rejects it.
    #[error("{0}")]
    Invalid(semradiff_runtime::Error),
}

/// A configuration error naming its source (a preset name or a file).
#[derive(Debug, thiserror::Error)]
#[error("{}: {kind}", source_name.display())]
pub struct ConfigError {
    /// The preset name or file.
    pub source_name: PathBuf,
    /// What is wrong.
    pub kind: ConfigErrorKind,
}

/// The named presets: `paper` and `tiny`.
pub fn preset(name: &str) -> Option<PreprocessConfig> {
    match name {
        "paper" => Some(PreprocessConfig::paper()),
        "tiny" => Some(PreprocessConfig::tiny()),
        _ => None,
    }
}

/// Parses and validates JSON text.
pub fn from_json_str(text: &str) -> Result<PreprocessConfig, ConfigErrorKind> {
    let j: PreprocessConfigJson = serde_json::from_str(text).map_err(ConfigErrorKind::Json)?;
    let cfg = PreprocessConfig::from(&j);
    cfg.validate().map_err(ConfigErrorKind::Invalid)?;
    Ok(cfg)
}

/// `"paper"` or `"tiny"`: that preset; anything else: a JSON file path (write
/// `./paper` for a file named `paper`). The result is validated.
pub fn load_preprocess_config(arg: &str) -> Result<PreprocessConfig, ConfigError> {
    let err = |kind| ConfigError { source_name: PathBuf::from(arg), kind };
    if let Some(cfg) = preset(arg) {
        cfg.validate().map_err(|e| err(ConfigErrorKind::Invalid(e)))?;
        return Ok(cfg);
    }
    let text = super::read_bounded::read_to_string_bounded(
        Path::new(arg),
        "a sensor / pre-processing JSON file",
        super::read_bounded::MAX_JSON_BYTES,
    )
    .map_err(|e| err(ConfigErrorKind::Io(e.into_io())))?;
    from_json_str(&text).map_err(err)
}

/// The JSON value of a configuration.
pub fn to_value(cfg: &PreprocessConfig) -> serde_json::Value {
    // Plain structs of numbers, strings and arrays always serialise.
    serde_json::to_value(PreprocessConfigJson::from(cfg)).unwrap_or(serde_json::Value::Null)
}

/// Pretty JSON text of a configuration (what [`load_preprocess_config`] reads).
pub fn to_json(cfg: &PreprocessConfig) -> String {
    serde_json::to_string_pretty(&PreprocessConfigJson::from(cfg)).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_round_trip() {
        for name in ["paper", "tiny"] {
            let cfg = load_preprocess_config(name).unwrap();
            assert_eq!(from_json_str(&to_json(&cfg)).unwrap(), cfg);
        }
        let mut cfg = PreprocessConfig::tiny();
        cfg.sensor.azimuth.spacing = BinSpacing::UniformSine;
        cfg.cfar.cross_range = Some(CrossRangeCfar { guard: 1, train: 3 });
        cfg.q_percent = 0.1;
        cfg.cfar.pfa = 1.0 / 3.0;
        let text = to_json(&cfg);
        assert!(text.contains("\"uniform_sine\"") && text.contains("\"cross_range\": {"), "{text}");
        assert_eq!(from_json_str(&text).unwrap(), cfg);
    }

    #[test]
    fn documented_example_parses() {
        let text = r#"{
          "sensor": {
            "range":     {"bins": 48, "min_m": 4.0, "max_m": 40.0},
            "elevation": {"bins": 32, "min_deg": -45.0, "max_deg": 45.0, "spacing": "uniform_angle"},
            "azimuth":   {"bins": 64, "min_deg": -25.0, "max_deg": 25.0, "spacing": "uniform_angle"}
          },
          "grid": {"dims": [64, 64, 32], "min": [4.0, -20.0, -20.0], "max": [40.0, 20.0, 10.0]},
          "frames": 5,
          "q_percent": 2.0,
          "cfar": {"guard": 1, "train": 4, "pfa": 0.001, "cross_range": null, "max_detections": 1024}
        }"#;
        assert_eq!(from_json_str(text).unwrap(), PreprocessConfig::tiny());
        // cross_range may be left out.
        let without = text.replace(r#""cross_range": null, "#, "");
        assert_eq!(from_json_str(&without).unwrap(), PreprocessConfig::tiny());
    }

    #[test]
    fn bad_files_are_errors() {
        let base = to_value(&PreprocessConfig::tiny());
        let case = |edit: &dyn Fn(&mut serde_json::Value)| {
            let mut v = base.clone();
            edit(&mut v);
            from_json_str(&v.to_string()).unwrap_err()
        };
        assert!(matches!(case(&|v| v["extra"] = 1.into()), ConfigErrorKind::Json(_)));
        assert!(matches!(case(&|v| v["sensor"]["range"]["typo"] = 1.into()), ConfigErrorKind::Json(_)));
        assert!(matches!(case(&|v| v["sensor"]["azimuth"]["spacing"] = "fft".into()), ConfigErrorKind::Json(_)));
        assert!(matches!(
            case(&|v| {
                v.as_object_mut().unwrap().remove("frames");
            }),
            ConfigErrorKind::Json(_)
        ));
        assert!(matches!(case(&|v| v["grid"]["dims"] = serde_json::json!([1, 2])), ConfigErrorKind::Json(_)));
        assert!(matches!(
            case(&|v| v["cfar"]["cross_range"] = serde_json::json!({"guard": 1})),
            ConfigErrorKind::Json(_)
        ));
        let e = case(&|v| v["frames"] = 0.into());
        assert!(matches!(e, ConfigErrorKind::Invalid(semradiff_runtime::Error::BadConfig { field: "frames", .. })));
        assert!(matches!(case(&|v| v["sensor"]["range"]["min_m"] = 50.0.into()), ConfigErrorKind::Invalid(_)));

        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sensor.json");
        std::fs::write(&path, "{\"sensor\": 1}").unwrap();
        let e = load_preprocess_config(path.to_str().unwrap()).unwrap_err();
        assert!(e.to_string().contains("sensor.json") && matches!(e.kind, ConfigErrorKind::Json(_)), "{e}");
        let e = load_preprocess_config("no-such-preset").unwrap_err();
        assert!(matches!(e.kind, ConfigErrorKind::Io(_)) && e.to_string().starts_with("no-such-preset: "), "{e}");
        // A sensor file is small: a huge (sparse) one is refused unread, naming it and the limit.
        std::fs::File::create(&path).unwrap().set_len(crate::io::read_bounded::MAX_JSON_BYTES + 1).unwrap();
        let e = load_preprocess_config(path.to_str().unwrap()).unwrap_err().to_string();
        assert!(e.contains("sensor.json") && e.contains("over the limit of 1048576 bytes"), "{e}");
    }
}
