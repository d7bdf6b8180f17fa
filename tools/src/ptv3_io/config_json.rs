//! Pointcept `PointTransformerV3(**kwargs)` keyword dictionary -> `Ptv3Config`.
//!
//! Honoured: `in_channels, order, stride, enc_depths, enc_channels,
//! enc_num_head, enc_patch_size, dec_depths, dec_channels, dec_num_head,
//! dec_patch_size, mlp_ratio, qkv_bias, qk_scale, pre_norm`, and our own
//! extension `decoder_cpe` (`"skip"`, Pointcept's behaviour and the default,
//! or `"sum"`; docs/decisions.md item 9). Accepted and ignored (training or
//! speed only; the runtime never shuffles): `drop_path, attn_drop, proj_drop,
//! enable_flash, upcast_attention, upcast_softmax, shuffle_orders`. Refused
//! when true (they change the math and are not supported): `enable_rpe,
//! cls_mode, pdnorm_bn, pdnorm_ln`. Known, meaningful only with a pdnorm
//! switch on: `pdnorm_decouple, pdnorm_adaptive, pdnorm_affine,
//! pdnorm_conditions`. Any other key is an error.

use semradiff_runtime::ptv3::{DecoderCpe, Ptv3Config};
use semradiff_runtime::sparse::Order;
use serde_json::{Map, Value};

const IGNORED: [&str; 7] =
    ["drop_path", "attn_drop", "proj_drop", "enable_flash", "upcast_attention", "upcast_softmax", "shuffle_orders"];
const REFUSED_IF_TRUE: [&str; 4] = ["enable_rpe", "cls_mode", "pdnorm_bn", "pdnorm_ln"];
const PDNORM_DETAILS: [&str; 4] = ["pdnorm_decouple", "pdnorm_adaptive", "pdnorm_affine", "pdnorm_conditions"];
const LISTS: [&str; 8] = [
    "enc_depths",
    "enc_channels",
    "enc_num_head",
    "enc_patch_size",
    "dec_depths",
    "dec_channels",
    "dec_num_head",
    "dec_patch_size",
];

fn usizes(m: &Map<String, Value>, key: &str) -> Result<Vec<usize>, String> {
    let v = m.get(key).ok_or_else(|| format!("`{key}` is missing"))?;
    let list = v.as_array().ok_or_else(|| format!("`{key}` must be a list, got {v}"))?;
    list.iter()
        .map(|x| x.as_u64().map(|x| x as usize).ok_or_else(|| format!("`{key}` holds {x}, not a non-negative integer")))
        .collect()
}

fn fill<const N: usize>(dst: &mut heapless::Vec<usize, N>, src: &[usize], key: &str) -> Result<(), String> {
    dst.clear();
    for &x in src {
        dst.push(x).map_err(|_| format!("`{key}` has more than {N} entries"))?;
    }
    Ok(())
}

/// Parses and validates the kwargs JSON text (a JSON object).
pub fn parse(text: &str) -> Result<Ptv3Config, String> {
    let v: Value = serde_json::from_str(text).map_err(|e| format!("not valid JSON: {e}"))?;
    let m = v.as_object().ok_or("the configuration must be a JSON object")?;
    for (key, value) in m {
        let known = IGNORED.contains(&key.as_str())
            || REFUSED_IF_TRUE.contains(&key.as_str())
            || PDNORM_DETAILS.contains(&key.as_str())
            || LISTS.contains(&key.as_str())
            || matches!(
                key.as_str(),
                "in_channels" | "order" | "stride" | "mlp_ratio" | "qkv_bias" | "qk_scale" | "pre_norm" | "decoder_cpe"
            );
        if !known {
            return Err(format!("unknown key `{key}`"));
        }
        if REFUSED_IF_TRUE.contains(&key.as_str()) && value.as_bool() == Some(true) {
            return Err(format!("`{key}: true` changes the model and is not supported by the runtime"));
        }
    }
    let mut c = Ptv3Config::tiny();
    let in_ch = m.get("in_channels").and_then(Value::as_u64).ok_or("`in_channels` must be a positive integer")?;
    c.in_channels = in_ch as usize;
    c.order.clear();
    let orders = m.get("order").ok_or("`order` is missing")?;
    // Pointcept accepts a single string as well as a list.
    let orders: Vec<Value> = match orders {
        Value::String(_) => vec![orders.clone()],
        Value::Array(a) => a.clone(),
        other => return Err(format!("`order` must be a list of names, got {other}")),
    };
    for o in &orders {
        let o = o.as_str().and_then(Order::from_name).ok_or_else(|| format!("unknown order {o}"))?;
        c.order.push(o).map_err(|_| "`order` has too many entries")?;
    }
    c.stride.clear();
    for t in usizes(m, "stride")? {
        c.stride.push(t as u32).map_err(|_| "`stride` has too many entries")?;
    }
    for key in LISTS {
        let values = usizes(m, key)?;
        let dst = match key {
            "enc_depths" => &mut c.enc_depths,
            "enc_channels" => &mut c.enc_channels,
            "enc_num_head" => &mut c.enc_num_head,
            "enc_patch_size" => &mut c.enc_patch_size,
            "dec_depths" => &mut c.dec_depths,
            "dec_channels" => &mut c.dec_channels,
            "dec_num_head" => &mut c.dec_num_head,
            _ => &mut c.dec_patch_size,
        };
        fill(dst, &values, key)?;
    }
    c.mlp_ratio = m.get("mlp_ratio").map_or(Some(4.0), Value::as_f64).ok_or("`mlp_ratio` must be a number")?;
    c.qkv_bias = m.get("qkv_bias").map_or(Some(true), Value::as_bool).ok_or("`qkv_bias` must be true or false")?;
    c.qk_scale = match m.get("qk_scale") {
        None | Some(Value::Null) => None,
        Some(x) => Some(x.as_f64().ok_or("`qk_scale` must be a number or null")?),
    };
    c.pre_norm = m.get("pre_norm").map_or(Some(true), Value::as_bool).ok_or("`pre_norm` must be true or false")?;
    c.decoder_cpe = match m.get("decoder_cpe").map(|v| v.as_str()) {
        None | Some(Some("skip")) => DecoderCpe::SkipBranch,
        Some(Some("sum")) => DecoderCpe::Sum,
        Some(_) => return Err("`decoder_cpe` must be \"skip\" or \"sum\"".into()),
    };
    c.validate().map_err(|e| e.to_string())?;
    Ok(c)
}

/// The kwargs JSON object of a configuration (what [`parse`] reads back;
/// stage-module fields such as heads are not Pointcept keywords and are
/// left out).
pub fn to_value(c: &Ptv3Config) -> Value {
    let list = |v: &[usize]| Value::from(v.to_vec());
    serde_json::json!({
        "in_channels": c.in_channels,
        "order": c.order.iter().map(|o| o.name()).collect::<Vec<_>>(),
        "stride": c.stride.iter().copied().collect::<Vec<u32>>(),
        "enc_depths": list(&c.enc_depths),
        "enc_channels": list(&c.enc_channels),
        "enc_num_head": list(&c.enc_num_head),
        "enc_patch_size": list(&c.enc_patch_size),
        "dec_depths": list(&c.dec_depths),
        "dec_channels": list(&c.dec_channels),
        "dec_num_head": list(&c.dec_num_head),
        "dec_patch_size": list(&c.dec_patch_size),
        "mlp_ratio": c.mlp_ratio,
        "qkv_bias": c.qkv_bias,
        "qk_scale": c.qk_scale,
        "pre_norm": c.pre_norm,
        "decoder_cpe": match c.decoder_cpe { DecoderCpe::SkipBranch => "skip", DecoderCpe::Sum => "sum" },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const TINY: &str = r#"{"in_channels": 2, "order": ["z", "z-trans", "hilbert", "hilbert-trans"],
        "stride": [2, 2], "enc_depths": [1, 1, 1], "enc_channels": [16, 32, 64], "enc_num_head": [1, 2, 4],
        "enc_patch_size": [128, 128, 128], "dec_depths": [1, 1], "dec_channels": [16, 32],
        "dec_num_head": [1, 2], "dec_patch_size": [128, 128], "mlp_ratio": 4, "qkv_bias": true,
        "qk_scale": null, "pre_norm": true"#;

    #[test]
    fn to_value_round_trips() {
        for c in [Ptv3Config::tiny(), Ptv3Config::ours_m(), Ptv3Config::ours_l().with_in_channels(7)] {
            assert_eq!(parse(&to_value(&c).to_string()).unwrap(), c);
        }
    }

    fn with(extra: &str) -> String {
        format!("{TINY}{extra}}}")
    }

    #[test]
    fn tiny_kwargs_give_the_tiny_preset() {
        assert_eq!(parse(&with("")).unwrap(), Ptv3Config::tiny());
        let c = parse(&with(r#", "drop_path": 0.3, "enable_flash": true, "shuffle_orders": true"#)).unwrap();
        assert_eq!(c, Ptv3Config::tiny());
        let c = parse(&with(r#", "enable_rpe": false, "pdnorm_bn": false, "pdnorm_conditions": ["a"]"#)).unwrap();
        assert_eq!(c, Ptv3Config::tiny());
        assert_eq!(parse(&with(r#", "decoder_cpe": "sum""#)).unwrap().decoder_cpe, DecoderCpe::Sum);
    }

    #[test]
    fn unsupported_and_unknown_keys_are_refused() {
        for key in ["enable_rpe", "cls_mode", "pdnorm_bn", "pdnorm_ln"] {
            let e = parse(&with(&format!(r#", "{key}": true"#))).unwrap_err();
            assert!(e.contains(key) && e.contains("not supported"), "{e}");
        }
        let e = parse(&with(r#", "mystery": 1"#)).unwrap_err();
        assert!(e.contains("unknown key `mystery`"), "{e}");
        assert!(parse(&with(r#", "decoder_cpe": "both""#)).is_err());
        assert!(parse("[1, 2]").is_err());
        assert!(parse("{").is_err());
        assert!(parse(&TINY.replace(r#""enc_depths": [1, 1, 1]"#, r#""enc_depths": [1, "x", 1]"#).to_string()).is_err());
        // Inconsistent lengths are caught by the runtime's validation.
        assert!(parse(&with("").replace(r#""stride": [2, 2]"#, r#""stride": [2]"#)).is_err());
    }
}
