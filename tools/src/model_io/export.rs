//! The exporter's work: read both stages' state dicts, fold eval-mode
//! BatchNorm into the preceding layer where that is exact, convert to the
//! target dtype and write a blob (docs/blob-format.md, docs/model-format.md).
//!
//! BatchNorm folding (`y = s x + t` per channel, `s = w / sqrt(var + eps)`,
//! `t = b - mean s`):
//! * `embedding.stem` (conv, no bias) -> BN: `W' = s W`, the BN keeps only
//!   the shift (`folded_scale = 1`, `folded_shift = t`).
//! * `dec.dec{s}.up.proj.0` / `proj_skip.0` (linear) -> BN: `W' = s W`,
//!   `b' = s b + t`, the BN becomes the identity.
//! * `enc.enc{s}.down.proj` (linear) -> segment max -> BN: `max(s z) = s
//!   max(z)` only for `s > 0`, so those channels fold (`W' = s W`, `b' = s b`,
//!   scale 1, shift t) and channels with `s <= 0` keep their BN.
//!
//! Every BN of the blob is then stored as `folded_scale` / `folded_shift`
//! (f32), which the runtime loads as is. Without folding, BN tensors are
//! still written in that form (the runtime's own fold), so the f32 blob of an
//! unfolded export computes exactly what the safetensors file computes.

use super::config::{self};
use crate::ptv3_io::safetensors_source::SafetensorsSource;
use anyhow::{anyhow, bail, Result};
use semradiff_quant::blob::BlobWriter;
use semradiff_quant::quantize_row_symmetric;
use semradiff_runtime::ptv3::weights::{check_weights, visit_expected, WeightSource};
use semradiff_runtime::ptv3::{layout, LoadOptions, Ptv3Config};
use semradiff_runtime::semradiff::model::{ModelConfig, STAGE1_PREFIX, STAGE2_PREFIX, TEACHER_PREFIX};
use std::collections::BTreeMap;

/// Storage type of the weight matrices (norms, biases and BN stay f32).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExportDtype {
    /// As trained.
    F32,
    /// IEEE binary16 weights (computed in f32 after widening).
    F16,
    /// Symmetric int8, one scale per output channel.
    Int8,
}

impl ExportDtype {
    /// `f32`, `f16`, `int8`.
    pub fn name(self) -> &'static str {
        match self {
            ExportDtype::F32 => "f32",
            ExportDtype::F16 => "f16",
            ExportDtype::Int8 => "int8",
        }
    }
}

/// One tensor as exported, for the report.
#[derive(Clone, Debug)]
pub struct ExportedTensor {
    /// Full name.
    pub name: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// `f32`, `f16` or `int8`.
    pub dtype: &'static str,
    /// Payload bytes (int8: data + scales).
    pub bytes: usize,
    /// Largest |stored - f32| over the elements.
    pub max_abs_error: f32,
}

/// What [`export`] did.
#[derive(Clone, Debug, Default)]
pub struct ExportReport {
    /// Every tensor, in name order.
    pub tensors: Vec<ExportedTensor>,
    /// BatchNorm modules folded completely / partly (positive channels only).
    pub folded: [usize; 2],
    /// Channels left unfolded (non-positive scale behind a max).
    pub unfolded_channels: usize,
    /// The blob.
    pub blob: Vec<u8>,
}

/// How to export.
#[derive(Clone, Debug)]
pub struct ExportOptions {
    /// Target dtype.
    pub dtype: ExportDtype,
    /// Fold BatchNorm into the preceding layer where exact.
    pub fold_batch_norm: bool,
    /// Prefix of Stage I's state dict in the source (`stage1.`).
    pub stage1_prefix: String,
    /// Prefix of Stage II's state dict (`stage2.`).
    pub stage2_prefix: String,
    /// Prefix of the EDM teacher's state dict (`teacher.`): read when the
    /// configuration records a teacher, and must hold nothing otherwise.
    pub teacher_prefix: String,
    /// Informative preset name for the blob's configuration.
    pub preset: String,
}

type Tensors = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

/// Reads every tensor of `stage` (names without prefix) from `src` under
/// `prefix`, after the runtime's full check (every problem listed).
fn read_stage(src: &SafetensorsSource, stage: &Ptv3Config, prefix: &str, label: &str) -> Result<Tensors> {
    let mut issues = Vec::new();
    let counts = check_weights(stage, src, LoadOptions { prefix, conv_layout: None }, None, &mut |i| {
        let show = |d: Option<semradiff_runtime::ptv3::weights::Dims>| d.map_or("-".to_string(), |d| d.to_string());
        issues.push(format!("  {:?} {} (expected {}, found {})", i.kind, i.name, show(i.expected), show(i.found)));
    })?;
    if !counts.is_clean() {
        bail!("{label} (prefix `{prefix}`) does not match the configuration:\n{}", issues.join("\n"));
    }
    let mut names = Vec::new();
    visit_expected(stage, &mut |n, d| names.push((n.to_string(), d.as_slice().to_vec())))?;
    let mut out = Tensors::new();
    for (n, shape) in names {
        let full = format!("{prefix}{n}");
        let found = src.dims(&full).ok_or_else(|| anyhow!("{full} vanished"))?;
        let mut v = vec![0.0f32; shape.iter().product()];
        src.read(&full, &mut v)?;
        if let Some((i, x)) = v.iter().enumerate().find(|(_, x)| !x.is_finite()) {
            bail!("{full}[{i}] = {x}: weights must be finite");
        }
        // Convs are written in the spconv 2 layout [out, k, k, k, in].
        if found.as_slice() != shape.as_slice() && shape.len() == 5 {
            v = spconv1_to_2(&v, &shape);
        }
        out.insert(n, (shape, v));
    }
    Ok(out)
}

/// `[k, k, k, in, out]` -> `[out, k, k, k, in]` for the target `shape`.
fn spconv1_to_2(v: &[f32], shape: &[usize]) -> Vec<f32> {
    let (cout, k3, cin) = (shape[0], shape[1] * shape[2] * shape[3], shape[4]);
    let mut o = vec![0.0; v.len()];
    for t in 0..k3 {
        for i in 0..cin {
            for c in 0..cout {
                o[(c * k3 + t) * cin + i] = v[(t * cin + i) * cout + c];
            }
        }
    }
    o
}

/// `(scale, shift)` of BN `module` (PyTorch tensors), removing them from `t`.
fn take_bn(t: &mut Tensors, module: &str) -> Result<(Vec<f32>, Vec<f32>)> {
    let mut get = |leaf: &str| {
        t.remove(&format!("{module}.{leaf}")).map(|x| x.1).ok_or_else(|| anyhow!("{module}.{leaf} missing"))
    };
    let (w, b, m, v) = (get("weight")?, get("bias")?, get("running_mean")?, get("running_var")?);
    let mut scale = w;
    let mut shift = b;
    semradiff_runtime::nn::norm::fold_batch_norm(&mut scale, &mut shift, &m, &v)
        .map_err(|e| anyhow!("{module}: {e}"))?;
    Ok((scale, shift))
}

/// Folds BN `bn` into the layer `layer` (weight `[out, ...]`, optional bias)
/// (on the channels with a positive scale when `behind_max`); stores the
/// remaining affine as `folded_scale` / `folded_shift`. Without a max in
/// between, the shift moves into the layer's bias when it has one. Returns
/// the channels left unfolded.
fn fold(t: &mut Tensors, layer: &str, bn: &str, behind_max: bool) -> Result<usize> {
    let (mut scale, mut shift) = take_bn(t, bn)?;
    let has_bias = t.contains_key(&format!("{layer}.bias"));
    let (shape, w) = t.get_mut(&format!("{layer}.weight")).ok_or_else(|| anyhow!("{layer}.weight missing"))?;
    if shape[0] != scale.len() {
        bail!("{layer}.weight has {} output channels, {bn} has {}", shape[0], scale.len());
    }
    let per = w.len() / shape[0];
    let mut unfolded = 0;
    let mut bias_scale = vec![1.0f32; scale.len()];
    let mut bias_shift = vec![0.0f32; scale.len()];
    for c in 0..scale.len() {
        let s = scale[c];
        if behind_max && s <= 0.0 {
            unfolded += 1;
            continue;
        }
        for x in &mut w[c * per..(c + 1) * per] {
            *x *= s;
        }
        bias_scale[c] = s;
        scale[c] = 1.0;
        if !behind_max && has_bias {
            bias_shift[c] = shift[c];
            shift[c] = 0.0;
        }
    }
    if let Some((_, b)) = t.get_mut(&format!("{layer}.bias")) {
        for c in 0..b.len() {
            b[c] = b[c] * bias_scale[c] + bias_shift[c];
        }
    }
    let c = scale.len();
    t.insert(format!("{bn}.folded_scale"), (vec![c], scale));
    t.insert(format!("{bn}.folded_shift"), (vec![c], shift));
    Ok(unfolded)
}

/// Stores every remaining PyTorch BN as `folded_scale` / `folded_shift`.
fn bn_to_affine(t: &mut Tensors) -> Result<()> {
    let modules: Vec<String> = t.keys().filter_map(|k| k.strip_suffix(".running_var").map(|m| m.to_string())).collect();
    for m in modules {
        let (s, h) = take_bn(t, &m)?;
        let c = s.len();
        t.insert(format!("{m}.folded_scale"), (vec![c], s));
        t.insert(format!("{m}.folded_shift"), (vec![c], h));
    }
    Ok(())
}

fn fold_stage(t: &mut Tensors, cfg: &Ptv3Config, report: &mut ExportReport) -> Result<()> {
    let bb = if cfg.is_stage_module() { "backbone." } else { "" };
    fold(t, &format!("{bb}embedding.stem.conv"), &format!("{bb}embedding.stem.norm"), false)?;
    report.folded[0] += 1;
    for s in 1..cfg.stages() {
        let u = fold(t, &format!("{bb}enc.enc{s}.down.proj"), &format!("{bb}enc.enc{s}.down.norm.0"), true)?;
        report.folded[usize::from(u > 0)] += 1;
        report.unfolded_channels += u;
    }
    for s in 0..cfg.stages() - 1 {
        fold(t, &format!("{bb}dec.dec{s}.up.proj.0"), &format!("{bb}dec.dec{s}.up.proj.1"), false)?;
        fold(t, &format!("{bb}dec.dec{s}.up.proj_skip.0"), &format!("{bb}dec.dec{s}.up.proj_skip.1"), false)?;
        report.folded[0] += 2;
    }
    Ok(())
}

/// Whether a tensor is a weight matrix the dtype applies to (Linear 2-D,
/// SubMConv3d 5-D); norms, biases and BN affines stay f32.
fn is_matrix(name: &str, shape: &[usize]) -> bool {
    name.ends_with(".weight") && (shape.len() == 2 || shape.len() == 5)
}

/// Whether the weight matrix `name` stays f32 in an int8 export: the
/// runtime's rule for `Precision::Int8` ([`layout::keeps_f32`] of the
/// tensor's module: the stem conv, the heads, the sigma-embedding MLP), so
/// an int8 blob and an f32 model run in int8 hold the same layers in int8.
fn keeps_f32(name: &str) -> bool {
    layout::keeps_f32(name.strip_suffix(".weight").unwrap_or(name))
}

/// Exports `src` (configuration `cfg`) to a blob.
pub fn export(src: &SafetensorsSource, cfg: &ModelConfig, opts: &ExportOptions) -> Result<ExportReport> {
    cfg.validate()?;
    let mut report = ExportReport::default();
    let mut all = Tensors::new();
    let mut stray_teacher = None;
    src.visit_names(&mut |n| {
        if stray_teacher.is_none() && n.starts_with(opts.teacher_prefix.as_str()) {
            stray_teacher = Some(n.to_string());
        }
    });
    if let (None, Some(first)) = (cfg.networks.teacher, stray_teacher) {
        bail!(
            "`{first}` is a teacher tensor (prefix `{}`) but the configuration records no teacher \
             (`stage2_networks.teacher`); write a version-2 configuration with one, or leave the teacher out",
            opts.teacher_prefix
        );
    }
    // The teacher is a second set of Stage II weights: same configuration,
    // same folding and quantization.
    let teacher = cfg.networks.teacher.map(|_| (&cfg.stage2, &opts.teacher_prefix, TEACHER_PREFIX, "EDM teacher"));
    for (stage, prefix, canonical, label) in [
        (&cfg.stage1, &opts.stage1_prefix, STAGE1_PREFIX, "Stage I"),
        (&cfg.stage2, &opts.stage2_prefix, STAGE2_PREFIX, "Stage II"),
    ]
    .into_iter()
    .chain(teacher)
    {
        let mut t = read_stage(src, stage, prefix, label)?;
        if opts.fold_batch_norm {
            fold_stage(&mut t, stage, &mut report)?;
        }
        bn_to_affine(&mut t)?;
        for (n, v) in t {
            all.insert(format!("{canonical}{n}"), v);
        }
    }
    let mut cfg_json = config::to_value(cfg, &opts.preset);
    cfg_json["export"] = serde_json::json!({
        "dtype": opts.dtype.name(),
        "folded_batch_norm": opts.fold_batch_norm,
        "tool": concat!("semradiff export ", env!("CARGO_PKG_VERSION")),
    });
    let mut w = BlobWriter::new(&cfg_json.to_string());
    for (name, (shape, v)) in &all {
        let (dtype, bytes, err) = match opts.dtype {
            ExportDtype::F16 if is_matrix(name, shape) => {
                let bits: Vec<u16> = v.iter().map(|&x| half::f16::from_f32(x).to_bits()).collect();
                let err = v
                    .iter()
                    .zip(&bits)
                    .map(|(&x, &b)| (half::f16::from_bits(b).to_f32() - x).abs())
                    .fold(0.0, f32::max);
                w.add_f16_bits(name, shape, &bits).map_err(|e| anyhow!("{name}: {e}"))?;
                ("f16", 2 * v.len(), err)
            }
            ExportDtype::Int8 if is_matrix(name, shape) && !keeps_f32(name) => {
                let rows = shape[0];
                let per = v.len() / rows;
                let mut q = vec![0i8; v.len()];
                let mut scales = vec![0.0f32; rows];
                let mut err = 0.0f32;
                for r in 0..rows {
                    let (row, qr) = (&v[r * per..(r + 1) * per], &mut q[r * per..(r + 1) * per]);
                    scales[r] = quantize_row_symmetric(row, qr);
                    for (&o, &x) in qr.iter().zip(row) {
                        err = err.max((o as f32 * scales[r] - x).abs());
                    }
                }
                w.add_i8(name, shape, &q, &scales).map_err(|e| anyhow!("{name}: {e}"))?;
                ("int8", v.len() + 4 * rows, err)
            }
            _ => {
                w.add_f32(name, shape, v).map_err(|e| anyhow!("{name}: {e}"))?;
                ("f32", 4 * v.len(), 0.0)
            }
        };
        report.tensors.push(ExportedTensor {
            name: name.clone(),
            shape: shape.clone(),
            dtype,
            bytes,
            max_abs_error: err,
        });
    }
    report.blob = w.finish();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;
    use semradiff_runtime::nn::norm::BN_EPS;

    /// The exporter keeps exactly the modules the runtime keeps f32 in
    /// `Precision::Int8`: the stem conv, the heads and the sigma MLP.
    #[test]
    fn int8_export_keeps_the_runtimes_f32_modules() {
        for name in [
            "stage1.backbone.embedding.stem.conv.weight",
            "stage1.sem_head.weight",
            "stage2.out_head.weight",
            "stage2.sigma_embed.mlp.0.weight",
            "stage2.sigma_embed.mlp.2.weight",
        ] {
            assert!(keeps_f32(name), "{name} stays f32");
        }
        for name in [
            "stage2.backbone.enc.enc0.block0.attn.qkv.weight",
            "stage2.backbone.enc.enc0.block0.emb_proj.weight",
            "stage1.backbone.enc.enc1.down.proj.weight",
        ] {
            assert!(!keeps_f32(name), "{name} is int8");
        }
    }

    #[test]
    fn spconv1_layout_is_transposed() {
        // [k=1,1,1, in=2, out=3] -> [3, 1, 1, 1, 2]
        let v: Vec<f32> = (0..6).map(|x| x as f32).collect();
        let o = spconv1_to_2(&v, &[3, 1, 1, 1, 2]);
        // v[(i) * 3 + c] -> o[c * 2 + i]
        assert_eq!(o, vec![0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);
    }

    #[test]
    fn folding_behind_a_max_keeps_negative_channels() {
        let mut t = Tensors::new();
        t.insert("l.weight".into(), (vec![2, 1], vec![1.0, 1.0]));
        t.insert("l.bias".into(), (vec![2], vec![0.5, 0.5]));
        t.insert("n.weight".into(), (vec![2], vec![2.0, -2.0]));
        t.insert("n.bias".into(), (vec![2], vec![1.0, 1.0]));
        t.insert("n.running_mean".into(), (vec![2], vec![0.0, 0.0]));
        t.insert("n.running_var".into(), (vec![2], vec![1.0 - BN_EPS, 1.0 - BN_EPS]));
        let unfolded = fold(&mut t, "l", "n", true).unwrap();
        assert_eq!(unfolded, 1);
        let s = &t["n.folded_scale"].1;
        assert_eq!(s[0], 1.0);
        assert!((s[1] + 2.0).abs() < 1e-5);
        assert!((t["l.weight"].1[0] - 2.0).abs() < 1e-5 && t["l.weight"].1[1] == 1.0);
        // max over two inputs of the layer output, then BN: both forms agree.
        let y = |w: f32, b: f32, x: f32| w * x + b;
        for (c, (w0, b0)) in [(1.0f32, 0.5f32), (1.0, 0.5)].into_iter().enumerate() {
            let xs = [0.3f32, -1.2];
            let sc = if c == 0 { 2.0 } else { -2.0 } / (1.0f32).sqrt();
            let want = xs.iter().map(|&x| y(w0, b0, x)).fold(f32::MIN, f32::max) * sc + 1.0;
            let (w1, b1) = (t["l.weight"].1[c], t["l.bias"].1[c]);
            let got = xs.iter().map(|&x| y(w1, b1, x)).fold(f32::MIN, f32::max) * t["n.folded_scale"].1[c]
                + t["n.folded_shift"].1[c];
            assert!((got - want).abs() < 1e-4, "channel {c}: {got} vs {want}");
        }
    }
}
