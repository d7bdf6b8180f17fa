//! The operands of the int8 attention core's packing step (`attn_i8.rs`'s
//! `pack_kv`), shared by its portable packing and the architecture kernels
//! (`attn_i8_x86.rs`): the per-channel reciprocals the keys and values are
//! quantized with, and the two packed layouts they are scattered into.

/// Per-channel reciprocals `inv = 127 / max |x|` (0 for a zero or
/// non-finite channel): `d` floats each (16 for the head-width-16 kernels).
#[derive(Clone, Copy, Debug)]
pub(crate) struct ChannelInv<'a> {
    /// The keys' reciprocals.
    pub(crate) k: &'a [f32],
    /// The values' reciprocals.
    pub(crate) v: &'a [f32],
}

/// The packed keys and values, zeroed by the caller: `kp` in blocks of 16
/// keys x `dp / 4` groups of 4 channels (`lp dp` bytes), `vp` in groups of
/// 4 keys x `dv` channels (`lp dv` bytes); `lp`, `dp`, `dv` are the padded
/// key count and head widths of `attn_i8.rs`.
#[derive(Debug)]
pub(crate) struct PackedKv<'a> {
    /// Packed key codes.
    pub(crate) kp: &'a mut [i8],
    /// Packed value codes.
    pub(crate) vp: &'a mut [i8],
}
