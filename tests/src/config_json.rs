//! Pointcept constructor kwargs (the goldens' `config` metadata) -> `Ptv3Config`.
//! A test helper; the user-facing parser with its error messages lives in tools.

use semradiff_runtime::ptv3::Ptv3Config;
use semradiff_runtime::sparse::Order;
use serde_json::Value;

fn usizes(v: &Value, key: &str) -> Result<Vec<usize>, String> {
    v[key]
        .as_array()
        .ok_or_else(|| format!("`{key}` is not a list"))?
        .iter()
        .map(|x| x.as_u64().map(|x| x as usize).ok_or_else(|| format!("`{key}` holds a non-integer")))
        .collect()
}

fn fill<const N: usize>(dst: &mut heapless::Vec<usize, N>, src: &[usize], key: &str) -> Result<(), String> {
    dst.clear();
    for &x in src {
        dst.push(x).map_err(|_| format!("`{key}` is too long"))?;
    }
    Ok(())
}

/// Parses the kwargs JSON text.
pub fn parse(text: &str) -> Result<Ptv3Config, String> {
    let v: Value = serde_json::from_str(text).map_err(|e| e.to_string())?;
    let mut c = Ptv3Config::tiny();
    c.in_channels = v["in_channels"].as_u64().ok_or("`in_channels` missing")? as usize;
    c.order.clear();
    for o in v["order"].as_array().ok_or("`order` is not a list")? {
        let o = o.as_str().and_then(Order::from_name).ok_or_else(|| format!("unknown order {o}"))?;
        c.order.push(o).map_err(|_| "`order` is too long")?;
    }
    c.stride.clear();
    for t in usizes(&v, "stride")? {
        c.stride.push(t as u32).map_err(|_| "`stride` is too long")?;
    }
    for (key, dst) in [
        ("enc_depths", &mut c.enc_depths),
        ("enc_channels", &mut c.enc_channels),
        ("enc_num_head", &mut c.enc_num_head),
        ("enc_patch_size", &mut c.enc_patch_size),
        ("dec_depths", &mut c.dec_depths),
        ("dec_channels", &mut c.dec_channels),
        ("dec_num_head", &mut c.dec_num_head),
        ("dec_patch_size", &mut c.dec_patch_size),
    ] {
        fill(dst, &usizes(&v, key)?, key)?;
    }
    c.mlp_ratio = v["mlp_ratio"].as_f64().ok_or("`mlp_ratio` missing")?;
    c.qkv_bias = v["qkv_bias"].as_bool().ok_or("`qkv_bias` missing")?;
    c.qk_scale = v["qk_scale"].as_f64();
    c.pre_norm = v["pre_norm"].as_bool().unwrap_or(true);
    c.validate().map_err(|e| e.to_string())?;
    Ok(c)
}
