//! The no_std model-configuration rule: which runtime preset a blob's JSON
//! header names ([`preset_of`]).
//!
//! **Decision** (first made for the bare-metal firmware): without a JSON
//! parser, a build without `std` does not read the configuration; it runs
//! [`ModelConfig::preset`] of the name the header gives, and only accepts a
//! header that says `"format": "semradiff-model"`, `"version": 1` or `2`
//! and `"preset": "<a runtime preset>"`. A version-2 header must also
//! record what the runtime computes: `"entry": "cpe-input"`, a
//! `"consistency"` student and, if it has a `"teacher"`, an `"edm"` one
//! ([`preset_config_of`] then adds the teacher). The tensor check of `Pipeline::new`
//! then refuses a blob whose shapes differ from the preset's; everything
//! else (sigma schedule, sampler, sensor) is the preset's, so a blob
//! exported from a modified configuration must run on a `std` build, which
//! parses the header.
//!
//! The scan is textual: the first occurrence of each key, at any depth,
//! with optional whitespace around the `:` (the exporter writes compact
//! JSON, `init-model` pretty JSON; both are read).

use super::Blob;
use semradiff_runtime::semradiff::model::ModelConfig;

/// Every preset of the runtime ([`ModelConfig::preset`] knows each).
pub const PRESETS: [&str; 3] = ["tiny", "ours-m", "ours-l"];

/// The runtime preset `blob`'s configuration header names, if the header
/// is a version-1 or version-2 `semradiff-model` configuration of one of
/// [`PRESETS`] (version 2: with the runtime's sigma-embedding entry and
/// preconditioning); `None` otherwise (another format or version, no
/// `preset` key, a name the runtime does not have, e.g. `custom`, or other
/// recorded semantics).
pub fn preset_of(blob: &Blob<'_>) -> Option<&'static str> {
    preset_of_config(blob.config())
}

/// [`preset_of`] on the configuration text itself.
pub fn preset_of_config(config: &str) -> Option<&'static str> {
    preset_and_teacher(config).map(|(p, _)| p)
}

/// The configuration a build without `std` runs `blob` with: the
/// [`preset_of`] preset, with an EDM teacher when the (version-2) header
/// records one.
pub fn preset_config_of(blob: &Blob<'_>) -> Option<ModelConfig> {
    let (name, teacher) = preset_and_teacher(blob.config())?;
    let cfg = ModelConfig::preset(name)?;
    Some(if teacher { cfg.with_teacher() } else { cfg })
}

/// The preset and whether the header records a teacher.
fn preset_and_teacher(config: &str) -> Option<(&'static str, bool)> {
    if string_value(config, "format")? != "semradiff-model" {
        return None;
    }
    let teacher = match number_value(config, "version")? {
        "1" => false,
        "2" => {
            // What this runtime computes, or the std build must read it.
            let precond = |network| string_value(value_after(config, network)?, "preconditioning");
            if string_value(config, "entry")? != "cpe-input" || precond("student")? != "consistency" {
                return None;
            }
            match value_after(config, "teacher") {
                None => false,
                Some(_) if precond("teacher")? == "edm" => true,
                Some(_) => return None,
            }
        }
        _ => return None,
    };
    let name = string_value(config, "preset")?;
    PRESETS.iter().copied().find(|p| *p == name && ModelConfig::preset(p).is_some()).map(|p| (p, teacher))
}

/// The text after the first `"key"` followed by `:` (whitespace skipped).
fn value_after<'a>(json: &'a str, key: &str) -> Option<&'a str> {
    let bytes = json.as_bytes();
    let mut from = 0;
    while let Some(at) = find(&bytes[from..], key.as_bytes()).map(|i| i + from) {
        from = at + 1;
        // The key must be quoted: `"key"`.
        let starts_quoted = at > 0 && bytes[at - 1] == b'"';
        let end = at + key.len();
        if !starts_quoted || bytes.get(end) != Some(&b'"') {
            continue;
        }
        let rest = json.get(end + 1..)?.trim_start();
        if let Some(value) = rest.strip_prefix(':') {
            return Some(value.trim_start());
        }
    }
    None
}

/// The string value of `key` (no escapes expected in these values).
fn string_value<'a>(json: &'a str, key: &str) -> Option<&'a str> {
    let rest = value_after(json, key)?.strip_prefix('"')?;
    rest.split_once('"').map(|(v, _)| v)
}

/// The number token of `key` (digits only).
fn number_value<'a>(json: &'a str, key: &str) -> Option<&'a str> {
    let rest = value_after(json, key)?;
    let end = rest.bytes().position(|b| !b.is_ascii_digit()).unwrap_or(rest.len());
    rest.get(..end).filter(|v| !v.is_empty())
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    if needle.is_empty() || needle.len() > hay.len() {
        return None;
    }
    hay.windows(needle.len()).position(|w| w == needle)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compact_and_pretty_headers_name_their_preset() {
        let compact = r#"{"classes":5,"format":"semradiff-model","preset":"tiny","version":1}"#;
        assert_eq!(preset_of_config(compact), Some("tiny"));
        let pretty = "{\n  \"format\": \"semradiff-model\",\n  \"preset\": \"ours-m\",\n  \"version\": 1\n}";
        assert_eq!(preset_of_config(pretty), Some("ours-m"));
        assert_eq!(preset_of_config(r#"{"format":"semradiff-model","version":1,"preset":"ours-l"}"#), Some("ours-l"));
    }

    #[test]
    fn other_formats_versions_and_names_are_refused() {
        let with = |format: &str, version: &str, preset: &str| {
            preset_of_config(&std::format!(r#"{{"format":"{format}","preset":"{preset}","version":{version}}}"#))
        };
        assert_eq!(with("semradiff-model", "1", "tiny"), Some("tiny"));
        assert_eq!(with("semradiff-model", "2", "tiny"), None, "version 2 without its fields");
        assert_eq!(with("semradiff-model", "3", "tiny"), None, "version 3");
        assert_eq!(with("semradiff-model", "10", "tiny"), None, "version 10 is not 1");
        assert_eq!(with("other", "1", "tiny"), None, "format");
        assert_eq!(with("semradiff-model", "1", "custom"), None, "not a runtime preset");
        assert_eq!(with("semradiff-model", "1", "tin"), None, "a prefix of a preset");
        assert_eq!(preset_of_config(r#"{"format":"semradiff-model","version":1}"#), None, "no preset key");
        assert_eq!(preset_of_config(r#"{"format":"semradiff-model","preset":"tiny"}"#), None, "no version");
        assert_eq!(preset_of_config(r#"{"xformat":"semradiff-model","preset":"tiny","version":1}"#), None);
        assert_eq!(preset_of_config(""), None);
    }

    /// Version 2 headers name the teacher and must record the runtime's semantics.
    #[test]
    fn version_2_headers_give_the_teacher_and_refuse_other_semantics() {
        let v2 = |entry: &str, student: &str, teacher: &str| {
            std::format!(
                r#"{{"format":"semradiff-model","preset":"tiny","sigma_embed":{{"dim":16,"entry":"{entry}","hidden":32}},"stage2_networks":{{"student":{{"preconditioning":"{student}"}}{teacher}}},"version":2}}"#
            )
        };
        let edm_teacher = r#","teacher":{"preconditioning":"edm"}"#;
        assert_eq!(preset_and_teacher(&v2("cpe-input", "consistency", "")), Some(("tiny", false)));
        assert_eq!(preset_and_teacher(&v2("cpe-input", "consistency", edm_teacher)), Some(("tiny", true)));
        let pretty = "{\n  \"format\": \"semradiff-model\",\n  \"preset\": \"tiny\",\n  \"sigma_embed\": {\"entry\": \"cpe-input\"},\n  \"stage2_networks\": {\n    \"student\": {\"preconditioning\": \"consistency\"},\n    \"teacher\": {\"preconditioning\": \"edm\"}\n  },\n  \"version\": 2\n}";
        assert_eq!(preset_and_teacher(pretty), Some(("tiny", true)));
        assert_eq!(preset_of_config(&v2("block-input", "consistency", "")), None, "other entry");
        assert_eq!(preset_of_config(&v2("cpe-input", "edm", "")), None, "an EDM student");
        let consistency_teacher = r#","teacher":{"preconditioning":"consistency"}"#;
        assert_eq!(preset_of_config(&v2("cpe-input", "consistency", consistency_teacher)), None);
    }

    #[test]
    fn every_listed_preset_is_a_runtime_preset() {
        for p in PRESETS {
            assert!(ModelConfig::preset(p).is_some(), "{p}");
        }
    }
}
