//! The loader: packs every tensor of a checked checkpoint into the weight
//! regions, in the layout's order ([`LoadSink`], one [`Sink`] of
//! `layout::walk_into`).

use super::check::conv_layout_of;
use super::source::{full_name, has_folded, LoadOptions, WeightSource, FOLDED_BN};
use crate::error::{check_finite, Error, Result};
use crate::ptv3::layout::{self, ConvW, Layout, LinW, LowSpan, NormW, QkvW, Sink, Span};
use crate::sparse::subm_conv::{self, ConvLayout};

/// Reads and packs every tensor into the weight regions (after a clean
/// check). Int8 layers (the layout's `q` spans) take a source's stored int8
/// values as they are ([`WeightSource::read_i8`]) or quantize its f32 values
/// per output channel (`kernels::quantize_weights`' rule: the same bytes for
/// every layer shape and conv layout). F16 layers (`h` spans) round the
/// source's values to nearest even (exact for an f16 source).
pub(crate) struct LoadSink<'a> {
    pub src: &'a dyn WeightSource,
    pub opts: LoadOptions<'a>,
    pub weights: &'a mut [f32],
    pub weights_i8: &'a mut [i8],
    pub staging: &'a mut [f32],
    pub layout: Layout,
}

/// The first `len` floats of `staging`, or the capacity error.
fn stage_part(staging: &mut [f32], len: usize) -> Result<&mut [f32]> {
    let capacity = staging.len();
    staging.get_mut(..len).ok_or(Error::CapacityExceeded { what: "weight staging", capacity })
}

/// `x` viewed as bytes.
fn as_bytes(x: &mut [f32]) -> Result<&mut [i8]> {
    bytemuck::try_cast_slice_mut(x).map_err(|_| Error::WeightRead { reason: "staging cast" })
}

/// The f16 span `x` of the byte region as halves to pack `values` into,
/// after checking that every value fits the f16 range (an f32 source loaded
/// in `Precision::F16`; larger magnitudes would round to infinity). Spans
/// start 64-byte aligned with even lengths: the cast only fails on a
/// corrupted layout.
fn f16_target<'x>(values: &[f32], x: &'x mut [i8]) -> Result<&'x mut [half::f16]> {
    let max = half::f16::MAX.to_f32();
    if let Some(index) = values.iter().position(|v| v.abs() > max) {
        let kind = crate::error::BadValue::Infinite;
        return Err(Error::BadValue { what: "weights (beyond the f16 range)", index, kind });
    }
    bytemuck::try_cast_slice_mut(x).map_err(|_| Error::WeightRead { reason: "f16 span cast" })
}

/// Checks stored int8 scales (finite, not negative).
fn check_scales(s: &[f32]) -> Result<()> {
    check_finite("weight scales", s)?;
    match s.iter().position(|&v| v < 0.0) {
        Some(i) => Err(Error::BadValue { what: "weight scales", index: i, kind: crate::error::BadValue::Negative }),
        None => Ok(()),
    }
}

impl LoadSink<'_> {
    /// An int8 linear layer's weight into `q` (packed) and `l.w` (scales).
    fn linear_i8(&mut self, module: &str, l: &LinW, q: Span) -> Result<()> {
        let (out, inp) = (l.out, l.inp);
        let len = out * inp;
        let n = full_name(self.opts.prefix, module, "weight")?;
        let vals = stage_part(self.staging, len)?;
        let scales = l.w.of_mut(self.weights);
        let dst = q.of_mut(self.weights_i8);
        let bytes = &mut as_bytes(vals)?[..len];
        if self.src.read_i8(&n, bytes, scales)? {
            check_scales(scales)?;
            return crate::kernels::pack_weights_i8(bytes, out, inp, inp, dst);
        }
        self.src.read(&n, vals)?;
        check_finite("weights", vals)?;
        crate::kernels::quantize_weights(vals, out, inp, inp, dst, scales)
    }

    /// An int8 qkv weight (staging: `layout::staging_qkv_i8`).
    fn qkv_i8(&mut self, module: &str, c: usize, heads: usize, w: &QkvW, q: Span) -> Result<()> {
        let d = c / heads;
        let len = 3 * c * c;
        let tq = 3 * d * c;
        let n = full_name(self.opts.prefix, module, "weight")?;
        let all = stage_part(self.staging, layout::staging_qkv_i8(c, heads))?;
        let (vals, rest) = all.split_at_mut(len);
        let (tmp, sc) = rest.split_at_mut(tq.div_ceil(4));
        let tmp = &mut as_bytes(tmp)?[..tq];
        let sc = &mut sc[..3 * c];
        let scales = w.w.of_mut(self.weights);
        let dst = q.of_mut(self.weights_i8);
        if self.src.read_i8(&n, &mut as_bytes(vals)?[..len], sc)? {
            check_scales(sc)?;
            return crate::nn::attention::pack_qkv_i8(&as_bytes(vals)?[..len], sc, c, heads, dst, scales, tmp);
        }
        self.src.read(&n, vals)?;
        check_finite("weights", vals)?;
        // Head h's rows (q_h, k_h, v_h) quantized into one block, then packed.
        let per = crate::kernels::packed_i8_len(3 * d, c);
        for (h, dst) in dst.chunks_exact_mut(per).take(heads).enumerate() {
            for t in 0..3 {
                let r0 = t * c + h * d;
                let s0 = h * 3 * d + t * d;
                let block = &mut tmp[t * d * c..(t + 1) * d * c];
                crate::kernels::quantize_rows(d, &vals[r0 * c..], c, c, block, c, &mut scales[s0..s0 + d])?;
            }
            crate::kernels::pack_weights_i8(tmp, 3 * d, c, c, dst)?;
        }
        Ok(())
    }

    /// An int8 conv weight (staging: `layout::staging_conv_i8`).
    fn conv_i8(&mut self, module: &str, c: &ConvW, q: Span, lay: ConvLayout) -> Result<()> {
        let (k, cin, cout) = (c.k, c.cin, c.cout);
        let k3 = k * k * k;
        let (len, width) = (k3 * cin * cout, k3 * cin);
        let seg = cin;
        let n = full_name(self.opts.prefix, module, "weight")?;
        let all = stage_part(self.staging, layout::staging_conv_i8(k, cin, cout))?;
        let (vals, rest) = all.split_at_mut(len);
        let (row, rest) = rest.split_at_mut(seg + 1);
        let (qrow, rest) = rest.split_at_mut((seg + 1).div_ceil(4));
        let (block, maxes) = rest.split_at_mut((cout * seg).div_ceil(4));
        let (qrow, block, maxes) =
            (&mut as_bytes(qrow)?[..seg + 1], &mut as_bytes(block)?[..cout * seg], &mut maxes[..cout]);
        let scales = c.w.of_mut(self.weights);
        let dst = q.of_mut(self.weights_i8);
        // Stored int8 is in the spconv 2 layout of its shape (the blob's).
        if lay == ConvLayout::Spconv2 && self.src.read_i8(&n, &mut as_bytes(vals)?[..len], scales)? {
            check_scales(scales)?;
            return subm_conv::pack_i8(&as_bytes(vals)?[..len], k, cin, cout, dst);
        }
        self.src.read(&n, vals)?;
        check_finite("weights", vals)?;
        // Element (co, col) of the `[cout x k^3 cin]` matrix, col = o cin + ci.
        let at = |co: usize, col: usize| match lay {
            ConvLayout::Spconv2 => vals[co * width + col],
            ConvLayout::Spconv1 => vals[col * cout + co],
        };
        // Channel maxima (integer maximum of |x|'s bits, as the kernels take it).
        for (co, m) in maxes.iter_mut().enumerate() {
            let bits = (0..width).fold(0u32, |b, col| b.max(at(co, col).to_bits() & 0x7fff_ffff));
            *m = f32::from_bits(bits);
        }
        // Each offset's values of a channel are quantized with the channel
        // maximum appended, which gives the whole channel's scale and exactly
        // the bytes `quantize_weights` gives for the full row.
        let per = crate::kernels::packed_i8_len(cout, cin);
        for (sg, dst) in dst.chunks_exact_mut(per).take(k3).enumerate() {
            for co in 0..cout {
                for (i, r) in row[..seg].iter_mut().enumerate() {
                    *r = at(co, sg * seg + i);
                }
                row[seg] = maxes[co];
                crate::kernels::quantize_rows(1, row, seg + 1, seg + 1, qrow, seg + 1, &mut scales[co..co + 1])?;
                block[co * seg..(co + 1) * seg].copy_from_slice(&qrow[..seg]);
            }
            crate::kernels::pack_weights_i8(block, cout, seg, seg, dst)?;
        }
        Ok(())
    }

    fn read(&mut self, module: &str, leaf: &str, len: usize, to_staging_at: Option<usize>) -> Result<()> {
        let n = full_name(self.opts.prefix, module, leaf)?;
        let capacity = self.staging.len();
        let at = to_staging_at.unwrap_or(0);
        let dst =
            self.staging.get_mut(at..at + len).ok_or(Error::CapacityExceeded { what: "weight staging", capacity })?;
        self.src.read(&n, dst)?;
        check_finite("weights", dst)
    }

    fn read_into(&mut self, module: &str, leaf: &str, span: layout::Span) -> Result<()> {
        let n = full_name(self.opts.prefix, module, leaf)?;
        let dst = span.of_mut(self.weights);
        self.src.read(&n, dst)?;
        check_finite("weights", dst)
    }
}

impl Sink for LoadSink<'_> {
    fn linear(&mut self, module: &str, out: usize, inp: usize, bias: bool) -> Result<LinW> {
        let l = self.layout.linear(module, out, inp, bias);
        if let Some(LowSpan::I8(q)) = l.q {
            self.linear_i8(module, &l, q)?;
        } else {
            self.read(module, "weight", out * inp, Some(0))?;
            let src = &self.staging[..out * inp];
            match l.q {
                Some(LowSpan::F16(h)) => {
                    crate::kernels::pack_nk(src, out, inp, inp, f16_target(src, h.of_mut(self.weights_i8))?)
                }
                _ => crate::kernels::pack_nk(src, out, inp, inp, l.w.of_mut(self.weights)),
            }
        }
        if let Some(b) = l.b {
            self.read_into(module, "bias", b)?;
        }
        Ok(l)
    }
    fn conv(&mut self, module: &str, k: usize, cin: usize, cout: usize, bias: bool) -> Result<ConvW> {
        let c = self.layout.conv(module, k, cin, cout, bias);
        let n = full_name(self.opts.prefix, module, "weight")?;
        let found = self.src.dims(&n).ok_or(Error::WeightRead { reason: "tensor vanished after the check" })?;
        let lay = conv_layout_of(found, k, cin, cout, self.opts.conv_layout)
            .map_err(|_| Error::WeightRead { reason: "conv layout changed after the check" })?;
        if let Some(LowSpan::I8(q)) = c.q {
            self.conv_i8(module, &c, q, lay)?;
        } else {
            let len = k * k * k * cin * cout;
            self.read(module, "weight", len, Some(0))?;
            let src = &self.staging[..len];
            match c.q {
                Some(LowSpan::F16(h)) => {
                    subm_conv::pack(src, lay, k, cin, cout, f16_target(src, h.of_mut(self.weights_i8))?)
                }
                _ => subm_conv::pack(src, lay, k, cin, cout, c.w.of_mut(self.weights)),
            }
        }
        if let Some(b) = c.b {
            self.read_into(module, "bias", b)?;
        }
        Ok(c)
    }
    fn layer_norm(&mut self, module: &str, c: usize) -> Result<NormW> {
        let w = self.layout.norm(c);
        self.read_into(module, "weight", w.a)?;
        self.read_into(module, "bias", w.b)?;
        Ok(w)
    }
    fn batch_norm(&mut self, module: &str, c: usize) -> Result<NormW> {
        let w = self.layout.norm(c);
        if has_folded(self.src, self.opts.prefix, module)? {
            self.read_into(module, FOLDED_BN[0], w.a)?;
            self.read_into(module, FOLDED_BN[1], w.b)?;
            return Ok(w);
        }
        self.read_into(module, "weight", w.a)?;
        self.read_into(module, "bias", w.b)?;
        self.read(module, "running_mean", c, Some(0))?;
        self.read(module, "running_var", c, Some(c))?;
        let (a0, b0) = (w.a.off as usize, w.b.off as usize);
        let (head, tail) = self.weights.split_at_mut(b0.max(a0));
        let (sa, sb) =
            if a0 < b0 { (&mut head[a0..a0 + c], &mut tail[..c]) } else { (&mut tail[..c], &mut head[b0..b0 + c]) };
        crate::nn::norm::fold_batch_norm(sa, sb, &self.staging[..c], &self.staging[c..2 * c])?;
        Ok(w)
    }
    fn qkv(&mut self, module: &str, c: usize, heads: usize, bias: bool) -> Result<QkvW> {
        let q = self.layout.qkv(module, c, heads, bias);
        if let Some(LowSpan::I8(qs)) = q.q {
            self.qkv_i8(module, c, heads, &q, qs)?;
        } else {
            self.read(module, "weight", 3 * c * c, Some(0))?;
            let src = &self.staging[..3 * c * c];
            match q.q {
                Some(LowSpan::F16(h)) => {
                    let dst = f16_target(src, h.of_mut(self.weights_i8))?;
                    crate::nn::attention::pack_qkv(src, None, c, heads, dst, None)
                }
                _ => crate::nn::attention::pack_qkv(src, None, c, heads, q.w.of_mut(self.weights), None),
            }
        }
        if let Some(b) = q.b {
            self.read(module, "bias", 3 * c, Some(0))?;
            let d = c / heads;
            let dst = b.of_mut(self.weights);
            for h in 0..heads {
                for t in 0..3 {
                    for j in 0..d {
                        dst[h * 3 * d + t * d + j] = self.staging[t * c + h * d + j];
                    }
                }
            }
        }
        Ok(q)
    }
}
