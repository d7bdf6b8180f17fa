//! Views of the packed weights: a layer descriptor of the layer table
//! ([`super::layout`]) plus the two weight regions (f32 `w`, byte region
//! `wi` of int8 codes or f16 halves) give the kernels' weight types.

use super::layout::{self, LowSpan};
use crate::kernels::{PackedI8, PackedMatrix};
use crate::nn::linear::{Linear, Weights};
use crate::nn::pooling::Bn;
use crate::sparse::subm_conv::{ConvData, ConvWeights};

/// The folded BatchNorm `n` (scale, shift: C floats each of `w`).
pub(crate) fn bn<'w>(w: &'w [f32], n: &layout::NormW) -> Bn<'w> {
    Bn { scale: n.a.of(w), shift: n.b.of(w) }
}

/// An f16 span of the byte region as halves (spans start 64-byte aligned
/// and hold whole halves; anything else gives an empty slice, which the
/// kernels' length checks then report).
pub(crate) fn halves<'w>(wi: &'w [i8], h: &layout::Span) -> &'w [half::f16] {
    bytemuck::try_cast_slice(h.of(wi)).unwrap_or(&[])
}

/// The weights of layer `l` (f32 region `w`, byte region `wi`: int8 or f16).
pub(crate) fn linear<'w>(w: &'w [f32], wi: &'w [i8], l: &layout::LinW) -> Linear<'w> {
    let m = match l.q {
        Some(LowSpan::I8(q)) => Weights::I8(PackedI8 { data: q.of(wi), scales: l.w.of(w), n: l.out, k: l.inp }),
        Some(LowSpan::F16(h)) => Weights::F16(PackedMatrix { data: halves(wi, &h), n: l.out, k: l.inp }),
        None => Weights::F32(PackedMatrix { data: l.w.of(w), n: l.out, k: l.inp }),
    };
    Linear { w: m, bias: l.b.map(|b| b.of(w)) }
}

/// The weights of conv `c`.
pub(crate) fn conv_weights<'w>(w: &'w [f32], wi: &'w [i8], c: &layout::ConvW) -> ConvWeights<'w> {
    let packed = match c.q {
        Some(LowSpan::I8(q)) => ConvData::I8 { q: q.of(wi), scales: c.w.of(w) },
        Some(LowSpan::F16(h)) => ConvData::F16(halves(wi, &h)),
        None => ConvData::F32(c.w.of(w)),
    };
    ConvWeights { packed, bias: c.b.map(|b| b.of(w)), k: c.k, cin: c.cin, cout: c.cout }
}
