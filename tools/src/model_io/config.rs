//! The model configuration JSON (`__metadata__["semradiff.model"]` of a
//! model safetensors file, and the blob header's config): see
//! docs/model-format.md "Configuration JSON".

use crate::io::sensor_json;
use crate::ptv3_io::config_json;
use semradiff_runtime::semradiff::model::{ModelConfig, SigmaEmbedEntry, Stage2Networks};
use semradiff_runtime::semradiff::precond::{Preconditioning, SigmaConfig};
use semradiff_runtime::semradiff::sampler::SamplerKind;
use serde_json::{json, Map, Value};

/// The metadata key holding the configuration.
pub const METADATA_KEY: &str = "semradiff.model";
/// `format` of a model configuration.
pub const FORMAT: &str = "semradiff-model";
/// The configuration version this build writes.
pub const VERSION: u64 = 2;
/// The oldest version this build reads: version 1 has no `stage2_networks`
/// and no `sigma_embed.entry`, and means a consistency student without a
/// teacher whose embedding enters at the cpe input (all this project wrote).
pub const VERSION_1: u64 = 1;

const KEYS: [&str; 12] = [
    "format",
    "version",
    "preset",
    "classes",
    "stage1",
    "stage2",
    "sigma_embed",
    "stage2_networks",
    "sigma",
    "sampler",
    "preprocess",
    "export",
];

/// The JSON of `cfg` (with a `preset` name, informative).
pub fn to_value(cfg: &ModelConfig, preset: &str) -> Value {
    let s = &cfg.sigma;
    json!({
        "format": FORMAT,
        "version": VERSION,
        "preset": preset,
        "classes": cfg.classes,
        "stage1": config_json::to_value(&cfg.stage1),
        "stage2": config_json::to_value(&cfg.stage2),
        "sigma_embed": {
            "dim": cfg.stage2.sigma_embed_dim,
            "hidden": cfg.stage2.emb_channels,
            "entry": cfg.sigma_embed_entry.name(),
        },
        "stage2_networks": networks_value(&cfg.networks),
        "sigma": {"sigma_data": s.sigma_data, "sigma_min": s.sigma_min, "sigma_max": s.sigma_max, "rho": s.rho},
        "sampler": cfg.sampler.to_string(),
        "preprocess": sensor_json::to_value(&cfg.preprocess),
    })
}

/// `stage2_networks`: `{"student": {"preconditioning": ...}}`, and
/// `"teacher"` exactly when the model has one.
fn networks_value(n: &Stage2Networks) -> Value {
    let mut m = Map::new();
    m.insert("student".into(), json!({"preconditioning": n.student.name()}));
    if let Some(t) = n.teacher {
        m.insert("teacher".into(), json!({"preconditioning": t.name()}));
    }
    Value::Object(m)
}

/// Parses `stage2_networks` (required in version 2).
fn networks_from(m: &Map<String, Value>) -> Result<Stage2Networks, String> {
    let n = obj(m, "stage2_networks")?;
    only(n, "stage2_networks", &["student", "teacher"])?;
    let network = |key: &str| -> Result<Option<Preconditioning>, String> {
        let Some(v) = n.get(key) else { return Ok(None) };
        let section = format!("stage2_networks.{key}");
        let o = v.as_object().ok_or_else(|| format!("`{section}` must be an object"))?;
        only(o, &section, &["preconditioning"])?;
        let name = o
            .get("preconditioning")
            .and_then(Value::as_str)
            .ok_or_else(|| format!("`{section}.preconditioning` must be a string"))?;
        Preconditioning::from_name(name)
            .map(Some)
            .ok_or_else(|| format!("`{section}.preconditioning` is \"{name}\"; known: \"consistency\", \"edm\""))
    };
    let student = network("student")?.ok_or("`stage2_networks.student` is missing")?;
    Ok(Stage2Networks { student, teacher: network("teacher")? })
}

/// Pretty JSON text of `cfg`.
pub fn to_json(cfg: &ModelConfig, preset: &str) -> String {
    serde_json::to_string_pretty(&to_value(cfg, preset)).unwrap_or_default()
}

/// A parsed configuration and its informative preset name.
#[derive(Clone, Debug, PartialEq)]
pub struct ParsedConfig {
    /// The configuration (validated).
    pub config: ModelConfig,
    /// `preset` of the JSON.
    pub preset: String,
}

fn obj<'v>(m: &'v Map<String, Value>, key: &str) -> Result<&'v Map<String, Value>, String> {
    m.get(key).and_then(Value::as_object).ok_or_else(|| format!("`{key}` must be an object"))
}

fn num(m: &Map<String, Value>, section: &str, key: &str) -> Result<f64, String> {
    m.get(key).and_then(Value::as_f64).ok_or_else(|| format!("`{section}.{key}` must be a number"))
}

fn uint(m: &Map<String, Value>, section: &str, key: &str) -> Result<usize, String> {
    m.get(key)
        .and_then(Value::as_u64)
        .map(|v| v as usize)
        .ok_or_else(|| format!("`{section}.{key}` must be a non-negative integer"))
}

fn only(m: &Map<String, Value>, section: &str, keys: &[&str]) -> Result<(), String> {
    match m.keys().find(|k| !keys.contains(&k.as_str())) {
        Some(k) => Err(format!("unknown key `{section}.{k}`")),
        None => Ok(()),
    }
}

/// Parses and validates the configuration JSON text.
pub fn parse(text: &str) -> Result<ParsedConfig, String> {
    let v: Value = serde_json::from_str(text).map_err(|e| format!("not valid JSON: {e}"))?;
    from_value(&v)
}

/// Parses and validates a configuration JSON value.
pub fn from_value(v: &Value) -> Result<ParsedConfig, String> {
    let m = v.as_object().ok_or("the model configuration must be a JSON object")?;
    only(m, "", &KEYS).map_err(|e| e.replace("`.", "`"))?;
    match m.get("format").and_then(Value::as_str) {
        Some(FORMAT) => {}
        other => return Err(format!("`format` must be \"{FORMAT}\", got {other:?}")),
    }
    let version = match m.get("version").and_then(Value::as_u64) {
        Some(v @ (VERSION_1 | VERSION)) => v,
        Some(v) => {
            return Err(format!(
                "configuration version {v} is not supported (this build reads {VERSION_1} and {VERSION})"
            ))
        }
        None => return Err("`version` must be an integer".into()),
    };
    let preset = m.get("preset").and_then(Value::as_str).unwrap_or("custom").to_string();
    // `export` (written by `semradiff export`) is informative.
    if m.get("export").is_some_and(|e| !e.is_object()) {
        return Err("`export` must be an object".into());
    }
    let classes = uint(m, "", "classes").map_err(|e| e.replace("`.", "`"))?;
    let stage = |key: &str| -> Result<_, String> {
        let v = m.get(key).ok_or_else(|| format!("`{key}` is missing"))?;
        config_json::parse(&v.to_string()).map_err(|e| format!("`{key}`: {e}"))
    };
    let (s1, s2) = (stage("stage1")?, stage("stage2")?);
    let se = obj(m, "sigma_embed")?;
    let (networks, sigma_embed_entry) = if version == VERSION_1 {
        // Version 1: what this project always wrote (docs/model-format.md).
        if m.contains_key("stage2_networks") {
            return Err("`stage2_networks` needs version 2".into());
        }
        only(se, "sigma_embed", &["dim", "hidden"])?;
        (Stage2Networks::default(), SigmaEmbedEntry::CpeInput)
    } else {
        only(se, "sigma_embed", &["dim", "hidden", "entry"])?;
        let entry = se.get("entry").and_then(Value::as_str).ok_or("`sigma_embed.entry` must be a string")?;
        let entry = SigmaEmbedEntry::from_name(entry).ok_or_else(|| {
            format!("`sigma_embed.entry` is \"{entry}\"; known: \"cpe-input\" (the runtime's), \"block-input\"")
        })?;
        (networks_from(m)?, entry)
    };
    let (dim, hidden) = (uint(se, "sigma_embed", "dim")?, uint(se, "sigma_embed", "hidden")?);
    let sg = obj(m, "sigma")?;
    only(sg, "sigma", &["sigma_data", "sigma_min", "sigma_max", "rho"])?;
    let sigma = SigmaConfig {
        sigma_data: num(sg, "sigma", "sigma_data")? as f32,
        sigma_min: num(sg, "sigma", "sigma_min")? as f32,
        sigma_max: num(sg, "sigma", "sigma_max")? as f32,
        rho: num(sg, "sigma", "rho")? as f32,
    };
    sigma.validate().map_err(|e| format!("`sigma`: {e}"))?;
    let sampler_text = m.get("sampler").and_then(Value::as_str).unwrap_or("cd");
    let sampler = SamplerKind::parse(sampler_text, &sigma).map_err(|e| format!("`sampler`: {e}"))?;
    let pre = m.get("preprocess").ok_or("`preprocess` is missing")?;
    let preprocess = sensor_json::from_json_str(&pre.to_string()).map_err(|e| format!("`preprocess`: {e}"))?;
    if s1.in_channels != 2 {
        return Err(format!("`stage1.in_channels` must be 2, got {}", s1.in_channels));
    }
    if s2.in_channels != classes + 2 {
        return Err(format!("`stage2.in_channels` must be classes + 2 = {}, got {}", classes + 2, s2.in_channels));
    }
    let config = ModelConfig {
        classes,
        stage1: s1.stage1(classes),
        stage2: s2.stage2(classes, dim, hidden),
        networks,
        sigma_embed_entry,
        sigma,
        sampler,
        preprocess,
    };
    config.validate().map_err(|e| e.to_string())?;
    Ok(ParsedConfig { config, preset })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_round_trip() {
        for p in ["tiny", "ours-m", "ours-l"] {
            let cfg = ModelConfig::preset(p).unwrap();
            let back = parse(&to_json(&cfg, p)).unwrap();
            assert_eq!(back.config, cfg);
            assert_eq!(back.preset, p);
        }
    }

    #[test]
    fn errors_name_the_field() {
        let cfg = ModelConfig::preset("tiny").unwrap();
        let mut v = to_value(&cfg, "tiny");
        v["version"] = json!(3);
        assert!(from_value(&v).unwrap_err().contains("version 3"));
        let mut v = to_value(&cfg, "tiny");
        v["surprise"] = json!(1);
        assert!(from_value(&v).unwrap_err().contains("unknown key `surprise`"));
        let mut v = to_value(&cfg, "tiny");
        v["stage2"]["in_channels"] = json!(6);
        assert!(from_value(&v).unwrap_err().contains("stage2.in_channels"));
        let mut v = to_value(&cfg, "tiny");
        v["sigma_embed"]["dim"] = json!(5);
        assert!(from_value(&v).unwrap_err().contains("sigma_embed.dim"));
        let mut v = to_value(&cfg, "tiny");
        v["sampler"] = json!("ddim");
        assert!(from_value(&v).unwrap_err().contains("sampler"));
        let mut v = to_value(&cfg, "tiny");
        v["sigma"]["rho"] = json!("seven");
        assert!(from_value(&v).unwrap_err().contains("sigma.rho"));
    }

    #[test]
    fn a_teacher_and_its_preconditioning_round_trip() {
        let cfg = ModelConfig::preset("tiny").unwrap().with_teacher();
        let v = to_value(&cfg, "tiny");
        assert_eq!(v["version"], json!(2));
        assert_eq!(v["stage2_networks"]["teacher"]["preconditioning"], json!("edm"));
        assert_eq!(v["stage2_networks"]["student"]["preconditioning"], json!("consistency"));
        assert_eq!(v["sigma_embed"]["entry"], json!("cpe-input"));
        assert_eq!(from_value(&v).unwrap().config, cfg);
        let plain = to_value(&ModelConfig::preset("tiny").unwrap(), "tiny");
        assert!(plain["stage2_networks"].get("teacher").is_none(), "no teacher entry without a teacher");
    }

    /// Version 1 (no `stage2_networks`, no `sigma_embed.entry`) reads as a
    /// consistency student, no teacher, cpe-input; v2 keys in v1 are refused.
    #[test]
    fn version_1_means_student_only_consistency_cpe_input() {
        let cfg = ModelConfig::preset("tiny").unwrap().with_teacher();
        let mut v = to_value(&cfg, "tiny");
        v["version"] = json!(1);
        v.as_object_mut().unwrap().remove("stage2_networks");
        v["sigma_embed"].as_object_mut().unwrap().remove("entry");
        let back = from_value(&v).unwrap().config;
        assert_eq!(back.networks, Stage2Networks { student: Preconditioning::Consistency, teacher: None });
        assert_eq!(back.sigma_embed_entry, SigmaEmbedEntry::CpeInput);
        let mut with = v.clone();
        with["stage2_networks"] = json!({"student": {"preconditioning": "consistency"}});
        assert!(from_value(&with).unwrap_err().contains("`stage2_networks` needs version 2"));
        let mut with = v.clone();
        with["sigma_embed"]["entry"] = json!("cpe-input");
        assert!(from_value(&with).unwrap_err().contains("unknown key `sigma_embed.entry`"));
    }

    #[test]
    fn version_2_fields_are_required_and_checked() {
        let good = to_value(&ModelConfig::preset("tiny").unwrap().with_teacher(), "tiny");
        let err = |f: &dyn Fn(&mut Value)| {
            let mut v = good.clone();
            f(&mut v);
            from_value(&v).unwrap_err()
        };
        assert!(err(&|v| _ = v.as_object_mut().unwrap().remove("stage2_networks")).contains("`stage2_networks`"));
        assert!(err(&|v| _ = v["sigma_embed"].as_object_mut().unwrap().remove("entry")).contains("sigma_embed.entry"));
        let e = err(&|v| _ = v["stage2_networks"].as_object_mut().unwrap().remove("student"));
        assert!(e.contains("`stage2_networks.student` is missing"), "{e}");
        let e = err(&|v| v["stage2_networks"]["teacher"]["preconditioning"] = json!("ddpm"));
        assert!(e.contains("`stage2_networks.teacher.preconditioning` is \"ddpm\""), "{e}");
        let e = err(&|v| v["stage2_networks"]["student"] = json!({}));
        assert!(e.contains("`stage2_networks.student.preconditioning` must be a string"), "{e}");
        let e = err(&|v| v["stage2_networks"]["critic"] = json!({"preconditioning": "edm"}));
        assert!(e.contains("unknown key `stage2_networks.critic`"), "{e}");
        let e = err(&|v| v["sigma_embed"]["entry"] = json!("mlp-output"));
        assert!(e.contains("`sigma_embed.entry` is \"mlp-output\""), "{e}");
        // The other reading of "before the cpe step" is known and refused
        // where it differs (decoder_cpe "skip", the presets' default).
        let e = err(&|v| v["sigma_embed"]["entry"] = json!("block-input"));
        assert!(e.contains("sigma_embed.entry") && e.contains("\"cpe-input\""), "{e}");
    }

    #[test]
    fn samplers_round_trip() {
        let cfg = ModelConfig::preset("tiny").unwrap();
        for s in ["cd", "cd:2", "cd:80.0,0.661", "edm:40"] {
            let k = SamplerKind::parse(s, &cfg.sigma).unwrap();
            assert_eq!(SamplerKind::parse(&k.to_string(), &cfg.sigma).unwrap(), k, "{s}");
        }
        assert_eq!(SamplerKind::parse("cd:2", &cfg.sigma).unwrap().evaluations(), 2);
        assert_eq!(SamplerKind::parse("edm:40", &cfg.sigma).unwrap().evaluations(), 79);
        assert!(SamplerKind::parse("edm:1000", &cfg.sigma).is_ok());
        for bad in ["edm:0", "edm:1001", "edm:18446744073709551615", "edm:99999999999999999999"] {
            assert!(SamplerKind::parse(bad, &cfg.sigma).is_err(), "{bad}");
        }
    }
}
