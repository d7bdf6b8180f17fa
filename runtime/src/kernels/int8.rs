//! int8 GEMM: `C [m x n] (=|+=) dequant(Q(A) W_q^T) + bias`, weights quantized
//! symmetrically per output channel, activations dynamically per row.
//!
//! # Scheme
//!
//! * Weights `W [n x k]` (PyTorch `[out, in]`): row `j` gets the scale
//!   `w_scale[j] = max_p |W[j][p]| / 127` and `w_q[j][p] = Q(W[j][p] * (127 / max))`
//!   in `[-127, 127]` ([`quantize_weights`]); already quantized weights (from a
//!   weight blob) are packed with [`pack_weights_i8`]. `-128` is never used.
//! * Activations: every row of `A [m x k]` is quantized the same way with its
//!   own scale `a_scale[i] = max_p |A[i][p]| / 127`, on the fly, per row block,
//!   into the caller's scratch ([`quantize_rows`] exposes the same function).
//! * `Q(x)` rounds to nearest, **ties to even**, after clamping to
//!   `[-127, 127]`: `q = rne(clamp(x * inv, -127, 127))` with `inv = 127 / max`
//!   computed once per row. The scalar code rounds with the `1.5 * 2^23` magic
//!   constant (exact for `|x| <= 2^22`), the SIMD code with `cvtps2dq` (x86,
//!   default MXCSR) and `fcvtns` (aarch64); all three are IEEE round to nearest
//!   even, so every path gives the same `q`.
//! * Rows (of `A` or `W`) whose largest magnitude is below `2^-100`
//!   (including all-zero rows) get scale 0 and all-zero `q`: such an `A` row
//!   outputs `bias` (or `C + bias`), such a `W` row a `bias` column. A row of
//!   `A` holding NaN or +-infinity quantizes to zeros with scale NaN, so its
//!   whole output row is NaN (non-finite weights are an error) (the f32 GEMM would give NaN / infinity there too); no
//!   path panics or reads uninitialised data on such input. (The row maximum is
//!   taken on the integer bit patterns of `|a|`, which orders NaN above
//!   infinity above every finite value, identically in every path.)
//! * The reduction is exact in i32 (`k <= K_MAX_I8 = 2^17`, so
//!   `|sum| <= 127 * 127 * 2^17 < 2^31`). The f32 epilogue is, in this order
//!   and without fused multiply-adds, in every path:
//!   `v = (acc as f32 * a_scale[i]) * w_scale[j]`; `v = v + bias[j]` (if a
//!   bias is given); `C[i][j] = C[i][j] + v` when accumulating, else `v`.
//!   Hence all paths (generic, AVX2, AVX-512 VNNI, AMX, NEON, NEON dotprod) are
//!   bit-exact with each other.
//!
//! # Packed weight layout
//!
//! Columns of the result (rows of `W`) are grouped in panels of [`NR_I8`] = 16,
//! the reduction in groups of 4 ([`KG_I8`]); `k4 = ceil(k / 4)`. Panel `jp`
//! occupies `panel_bytes(k) = 64 k4 + 64` bytes starting at `jp panel_bytes(k)`:
//!
//! ```text
//! [ k4 blocks of 64 bytes: block p4 byte 4 jj + r = w_q[16 jp + jj][4 p4 + r] ]
//! [ 16 x i32 (native endian): sum_p w_q[16 jp + jj][p]                       ]
//! ```
//!
//! Pad columns (`j >= n`) and pad reduction steps (`p >= k`) are zero. One
//! 64-byte block is one zmm (16 columns x 4 steps, `vpdpbusd`), two ymm
//! (`vpmaddubsw`) or four q registers (`sdot`, `smull`); the column sums
//! undo the `+128` offset of the VNNI path, whose unsigned operand is
//! `q + 128`. [`packed_i8_len`] gives the byte count, so callers can plan
//! arena bytes before packing. Weight scales are a separate `n`-float slice.
//!
//! Nothing here allocates; wrong lengths are [`Error`]s, never panics.

use super::{available_i8, isa_i8, IsaI8};
use crate::error::{BadValue, Error, Result};

/// Output columns per packed panel.
pub const NR_I8: usize = 16;
/// Reduction steps per packed group.
pub const KG_I8: usize = 4;
/// Largest supported reduction length: keeps every i32 sum exact.
pub const K_MAX_I8: usize = 1 << 17;
/// Largest row tile of any int8 kernel (sizes the scratch).
pub const MR_MAX_I8: usize = 32;

/// Bytes of one packed panel (16 columns) for reduction length `k`.
pub const fn panel_bytes(k: usize) -> usize {
    k.div_ceil(KG_I8) * KG_I8 * NR_I8 + NR_I8 * 4
}

/// Bytes (`i8` elements) a packed `n x k` int8 weight matrix occupies.
pub const fn packed_i8_len(n: usize, k: usize) -> usize {
    n.div_ceil(NR_I8) * panel_bytes(k)
}

/// Scratch bytes (`i8` elements) [`gemm_i8`] needs for reduction length `k`
/// (one block of quantized rows, each zero padded to a multiple of 16).
pub const fn gemm_i8_scratch_len(k: usize) -> usize {
    MR_MAX_I8 * k.div_ceil(16) * 16
}

/// `want` if this machine runs it, else the generic kernels.
pub(crate) fn usable(want: IsaI8) -> IsaI8 {
    if available_i8(want) {
        want
    } else {
        IsaI8::Generic
    }
}

/// The int8 attention core's path for `want` (`attn_i8.rs`): AMX has no
/// such kernel (VNNI instead), plain NEON none (generic instead).
pub(crate) fn usable_attn(want: IsaI8) -> IsaI8 {
    match usable(want) {
        IsaI8::Amx => IsaI8::Avx512Vnni,
        IsaI8::Neon => IsaI8::Generic,
        // Its AVX2 kernels use FMA: every set with AVX2 int8 has FMA.
        isa => isa,
    }
}

/// A packed int8 weight matrix (see the module docs for the layout).
#[derive(Clone, Copy, Debug)]
pub struct PackedI8<'a> {
    /// `packed_i8_len(n, k)` bytes.
    pub data: &'a [i8],
    /// Per output column (row of `W`) scale, `n` floats.
    pub scales: &'a [f32],
    /// Output columns (rows of `W`).
    pub n: usize,
    /// Reduction length (columns of `W`).
    pub k: usize,
}

/// What happens after the product: `C = dequant + bias [+ C_old]`.
#[derive(Clone, Copy, Debug, Default)]
pub struct EpilogueI8<'a> {
    /// Per-output-column bias (`n` floats).
    pub bias: Option<&'a [f32]>,
    /// Add the result to the existing `C` instead of overwriting it.
    pub accumulate: bool,
}

// ------------------------------------------------------------ quantization

/// Bits of `2^-100`: rows whose largest magnitude is below quantize to zero
/// (keeps `127 / max` finite and `max / 127` normal).
const TINY_BITS: u32 = 0x0d80_0000;
/// Bits of +infinity: maxima at or above it (infinity, NaN) are non-finite.
const INF_BITS: u32 = 0x7f80_0000;
/// `1.5 * 2^23`: adding and subtracting it rounds `|x| <= 2^22` to an
/// integer, ties to even (IEEE default rounding).
pub(crate) const MAGIC: f32 = 12_582_912.0;

/// How a row quantizes, from the bits of its largest magnitude.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum RowQ {
    /// All `q = 0`, scale 0.
    Zero,
    /// All `q = 0`, scale NaN (the row holds NaN or infinity).
    NonFinite,
    /// `q = rne(clamp(x inv))`; `scale = max / 127`, `inv = 127 / max`.
    Scaled { scale: f32, inv: f32 },
}

#[inline]
pub(crate) fn row_q(max_bits: u32) -> RowQ {
    if max_bits >= INF_BITS {
        RowQ::NonFinite
    } else if max_bits < TINY_BITS {
        RowQ::Zero
    } else {
        let max = f32::from_bits(max_bits);
        RowQ::Scaled { scale: max / 127.0, inv: 127.0 / max }
    }
}

/// Largest `bits(|x|)` of a row (integer maximum: exact, order-free).
pub(crate) fn max_abs_bits(row: &[f32]) -> u32 {
    row.iter().fold(0u32, |m, v| m.max(v.to_bits() & 0x7fff_ffff))
}

/// One quantized value: `rne(clamp(x inv, -127, 127))` (`x inv` finite).
#[inline(always)]
pub(crate) fn q1(x: f32, inv: f32) -> i8 {
    let v = (x * inv).clamp(-127.0, 127.0);
    ((v + MAGIC) - MAGIC) as i32 as i8
}

/// Quantizes `row` into `out` (same length) on `isa` (must be usable);
/// returns the row scale. With `offset`, stores `q ^ 0x80` (= `q + 128` as
/// u8, the VNNI kernel's unsigned operand).
pub(crate) fn quantize_row(isa: IsaI8, row: &[f32], out: &mut [i8], offset: bool) -> f32 {
    let off = if offset { i8::MIN } else { 0 };
    match isa {
        // SAFETY: `isa` is usable, so AVX2 (resp. AVX-512F) is available.
        #[cfg(target_arch = "x86_64")]
        IsaI8::Avx2 => return unsafe { super::int8_x86::quantize_row_avx2(row, out, off) },
        #[cfg(target_arch = "x86_64")]
        IsaI8::Avx512Vnni | IsaI8::Amx => return unsafe { super::int8_x86::quantize_row_avx512(row, out, off) },
        // SAFETY: `isa` is usable, so NEON is available (and `off` is 0:
        // the offset is for VNNI only).
        #[cfg(target_arch = "aarch64")]
        IsaI8::Neon | IsaI8::NeonDot if !offset => return unsafe { super::int8_neon::quantize_row_neon(row, out) },
        _ => {}
    }
    match row_q(max_abs_bits(row)) {
        RowQ::Zero => {
            out.fill(off);
            0.0
        }
        RowQ::NonFinite => {
            out.fill(off);
            f32::NAN
        }
        RowQ::Scaled { scale, inv } => {
            for (q, &x) in out.iter_mut().zip(row) {
                *q = q1(x, inv) ^ off;
            }
            scale
        }
    }
}

/// `rows * ld` style extent `(rows - 1) ld + width` without overflow.
pub(crate) fn extent(rows: usize, ld: usize, width: usize) -> Option<usize> {
    rows.checked_sub(1)?.checked_mul(ld)?.checked_add(width)
}

fn check(what: &'static str, got: usize, expected: Option<usize>, stride_ok: bool) -> Result<()> {
    match expected {
        Some(e) if got >= e && stride_ok => Ok(()),
        _ => Err(Error::ShapeMismatch { what, expected: expected.unwrap_or(usize::MAX), got }),
    }
}

fn check_k(k: usize) -> Result<()> {
    if k > K_MAX_I8 {
        return Err(Error::BadConfig { field: "int8.k", reason: "reduction length above K_MAX_I8 = 131072" });
    }
    Ok(())
}

/// Quantizes `m` rows of `A` (row `i` at `a[i lda..]`, `k` values) per row:
/// row `i` goes to `q[i ldq..i ldq + k]`, its scale to `scales[i]` (see the
/// module docs for the rule; non-finite rows give zeros and scale NaN).
#[allow(clippy::too_many_arguments)]
pub fn quantize_rows(
    m: usize,
    a: &[f32],
    lda: usize,
    k: usize,
    q: &mut [i8],
    ldq: usize,
    scales: &mut [f32],
) -> Result<()> {
    if m == 0 {
        return Ok(());
    }
    check("int8.scales", scales.len(), Some(m), true)?;
    if k == 0 {
        scales[..m].fill(0.0);
        return Ok(());
    }
    check("int8.a", a.len(), extent(m, lda, k), lda >= k)?;
    check("int8.q", q.len(), extent(m, ldq, k), ldq >= k)?;
    let isa = isa_i8();
    for (i, s) in scales[..m].iter_mut().enumerate() {
        *s = quantize_row(isa, &a[i * lda..i * lda + k], &mut q[i * ldq..i * ldq + k], false);
    }
    Ok(())
}

// ------------------------------------------------------------ weight packing

/// Writes row `j` (values `row(p)`, `p < k`) of a packed matrix and its sum.
fn pack_row(out: &mut [i8], j: usize, k: usize, row: impl Fn(usize) -> i8) {
    let pb = panel_bytes(k);
    let panel = &mut out[(j / NR_I8) * pb..(j / NR_I8 + 1) * pb];
    let jj = j % NR_I8;
    let mut sum = 0i32;
    for p in 0..k {
        let v = row(p);
        sum += v as i32;
        panel[(p / KG_I8) * KG_I8 * NR_I8 + jj * KG_I8 + p % KG_I8] = v;
    }
    let s0 = pb - NR_I8 * 4 + jj * 4;
    for (d, b) in panel[s0..s0 + 4].iter_mut().zip(sum.to_ne_bytes()) {
        *d = b as i8;
    }
}

/// Quantizes `W [n x k]` (row `j` at `w[j ldw..]`, f32) per output row and
/// packs it: `packed` holds [`packed_i8_len`]`(n, k)` bytes, `scales` `n`
/// floats. Pad entries become zero. NaN or infinity in `W` is an error.
pub fn quantize_weights(
    w: &[f32],
    n: usize,
    k: usize,
    ldw: usize,
    packed: &mut [i8],
    scales: &mut [f32],
) -> Result<()> {
    check_k(k)?;
    check("int8.packed", packed.len(), Some(packed_i8_len(n, k)), true)?;
    check("int8.w_scales", scales.len(), Some(n), true)?;
    if n == 0 {
        return Ok(());
    }
    if k > 0 {
        check("int8.w", w.len(), extent(n, ldw, k), ldw >= k)?;
    }
    packed[..packed_i8_len(n, k)].fill(0);
    for j in 0..n {
        let row = if k == 0 { &[][..] } else { &w[j * ldw..j * ldw + k] };
        let inv = match row_q(max_abs_bits(row)) {
            RowQ::NonFinite => {
                let p = row.iter().position(|v| !v.is_finite()).unwrap_or(0);
                let kind = if row[p].is_nan() { BadValue::NaN } else { BadValue::Infinite };
                return Err(Error::BadValue { what: "int8.w", index: j * ldw + p, kind });
            }
            RowQ::Zero => {
                scales[j] = 0.0;
                0.0
            }
            RowQ::Scaled { scale, inv } => {
                scales[j] = scale;
                inv
            }
        };
        pack_row(packed, j, k, |p| q1(row[p], inv));
    }
    Ok(())
}

/// Packs already quantized weights `w_q [n x k]` (row `j` at `w_q[j ldw..]`,
/// values in `[-127, 127]`; e.g. from a weight blob) into `packed`
/// ([`packed_i8_len`]`(n, k)` bytes). `-128` is an error (the kernels rely on
/// the symmetric range).
pub fn pack_weights_i8(w_q: &[i8], n: usize, k: usize, ldw: usize, packed: &mut [i8]) -> Result<()> {
    check_k(k)?;
    check("int8.packed", packed.len(), Some(packed_i8_len(n, k)), true)?;
    if n == 0 {
        return Ok(());
    }
    if k > 0 {
        check("int8.w_q", w_q.len(), extent(n, ldw, k), ldw >= k)?;
        if (0..n).any(|j| w_q[j * ldw..j * ldw + k].contains(&i8::MIN)) {
            return Err(Error::BadConfig { field: "int8.w_q", reason: "-128 is outside the symmetric range" });
        }
    }
    packed[..packed_i8_len(n, k)].fill(0);
    for j in 0..n {
        pack_row(packed, j, k, |p| w_q[j * ldw + p]);
    }
    Ok(())
}

// ------------------------------------------------------------ GEMM

/// Raw arguments of one tile call: rows `[0, mr)` of the quantized row block
/// times `NP` panels starting at `w`, writing `nc` columns of `C`.
pub(crate) struct TileI8 {
    /// Reduction groups of 4 (`ceil(k / 4)`).
    pub k4: usize,
    /// Quantized row block: row `i < MR` (the tile's own row count) at
    /// `a + i lda`, zero padded to a multiple of 16 steps; the AVX2 tile
    /// finds `|q|` at `a + i lda + lda / 2`.
    pub a: *const i8,
    /// Distance between rows of the block (a multiple of 16).
    pub lda: usize,
    /// First weight panel.
    pub w: *const i8,
    /// Distance between panels (`panel_bytes(k)`).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub wps: usize,
    /// C at the tile's top-left element.
    pub c: *mut f32,
    pub ldc: usize,
    /// Valid rows (`<= MR`).
    pub mr: usize,
    /// Valid columns (`<= NP 16`).
    pub nc: usize,
    /// Row scales of the tile's rows (`mr` floats).
    pub sa: *const f32,
    /// Weight scales at the tile's first column (`nc` floats).
    pub sw: *const f32,
    /// Bias at the tile's first column (`nc` floats), or null.
    pub bias: *const f32,
    pub accumulate: bool,
}

/// A tile kernel. Safety: every pointer in `TileI8` covers what it describes.
pub(crate) type TileFnI8 = unsafe fn(&TileI8);

impl TileI8 {
    /// The scalar epilogue of one element (the reference operation order).
    ///
    /// # Safety
    /// `i < mr`, `jj < nc`; the tile's C, scale and bias pointers are valid.
    #[inline(always)]
    pub(crate) unsafe fn store1(&self, i: usize, jj: usize, acc: i32) {
        // SAFETY: the caller's contract.
        unsafe {
            let mut v = (acc as f32 * *self.sa.add(i)) * *self.sw.add(jj);
            if !self.bias.is_null() {
                v += *self.bias.add(jj);
            }
            let dst = self.c.add(i * self.ldc + jj);
            *dst = if self.accumulate { *dst + v } else { v };
        }
    }
}

/// A tile family: row tile, panels per wide call, wide tile, one-panel tile;
/// `abs`: the block rows also hold `|q|` (AVX2).
#[derive(Clone, Copy)]
struct Tiles {
    mr: usize,
    abs: bool,
    np: usize,
    wide: TileFnI8,
    one: TileFnI8,
}

fn select(isa: IsaI8) -> Tiles {
    match isa {
        #[cfg(target_arch = "x86_64")]
        IsaI8::Avx512Vnni => {
            use super::int8_x86::tile_vnni as t;
            Tiles { mr: 12, abs: false, np: 2, wide: t::<12, 2>, one: t::<12, 1> }
        }
        #[cfg(target_arch = "x86_64")]
        IsaI8::Amx => {
            use super::int8_amx::tile_amx as t;
            Tiles { mr: super::int8_amx::MR_AMX, abs: false, np: 2, wide: t::<2>, one: t::<1> }
        }
        #[cfg(target_arch = "x86_64")]
        IsaI8::Avx2 => {
            use super::int8_x86::tile_avx2 as t;
            Tiles { mr: 4, abs: true, np: 1, wide: t::<4>, one: t::<4> }
        }
        #[cfg(target_arch = "aarch64")]
        IsaI8::NeonDot => {
            use super::int8_neon::tile_dot as t;
            Tiles { mr: 4, abs: false, np: 1, wide: t, one: t }
        }
        #[cfg(target_arch = "aarch64")]
        IsaI8::Neon => {
            use super::int8_neon::tile_neon as t;
            Tiles { mr: 2, abs: false, np: 1, wide: t, one: t }
        }
        _ => Tiles { mr: GENERIC_MR, abs: false, np: 1, wide: tile_generic, one: tile_generic },
    }
}

/// `C (=|+=) dequant(Q(A) W_q^T) + bias` for `m` rows on the best instruction
/// set: `a` row `i` at `a[i lda..]` (`k = w.k` floats), `c` row `i` at
/// `c[i ldc..]` (`w.n` floats). `scratch` holds [`gemm_i8_scratch_len`]`(k)`
/// bytes. Single-threaded; split rows across tasks with one scratch each.
/// Errors (never panics) when a slice is too short for the stated shapes.
#[allow(clippy::too_many_arguments)]
pub fn gemm_i8(
    m: usize,
    a: &[f32],
    lda: usize,
    w: &PackedI8<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: EpilogueI8<'_>,
    scratch: &mut [i8],
) -> Result<()> {
    gemm_i8_on(isa_i8(), m, a, lda, w, c, ldc, epi, scratch)
}

/// [`gemm_i8`] on a chosen instruction set (generic when `isa` is not
/// available, see [`available_i8`]). Every choice gives the same bits.
#[allow(clippy::too_many_arguments)]
pub fn gemm_i8_on(
    isa: IsaI8,
    m: usize,
    a: &[f32],
    lda: usize,
    w: &PackedI8<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: EpilogueI8<'_>,
    scratch: &mut [i8],
) -> Result<()> {
    gemm_rows(isa, m, RowsA::F32 { a, lda }, w, c, ldc, epi, scratch)
}

/// [`gemm_i8`] with `A` already quantized: row `i` is `q[i ldq..i ldq + k]`
/// (values in `[-127, 127]`, e.g. from [`quantize_rows`]) with scale
/// `scales[i]`. Same bits as [`gemm_i8`] on the rows those came from;
/// `-128` is an error.
#[allow(clippy::too_many_arguments)]
pub fn gemm_i8_quantized(
    m: usize,
    q: &[i8],
    ldq: usize,
    scales: &[f32],
    w: &PackedI8<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: EpilogueI8<'_>,
    scratch: &mut [i8],
) -> Result<()> {
    check_rows(m, RowsA::I8 { q, ldq, scales }, w)?;
    let k = w.k;
    if k > 0 && w.n > 0 && (0..m).any(|i| q[i * ldq..i * ldq + k].contains(&i8::MIN)) {
        return Err(Error::BadConfig { field: "int8.a_q", reason: "-128 is outside the symmetric range" });
    }
    gemm_rows(isa_i8(), m, RowsA::I8 { q, ldq, scales }, w, c, ldc, epi, scratch)
}

/// [`gemm_i8_quantized`] without the scan for `-128`, for rows that come
/// straight from this module's quantizers (which never produce it).
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_i8_quantized_in_range(
    m: usize,
    q: &[i8],
    ldq: usize,
    scales: &[f32],
    w: &PackedI8<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: EpilogueI8<'_>,
    scratch: &mut [i8],
) -> Result<()> {
    gemm_i8_quantized_on(isa_i8(), m, q, ldq, scales, w, c, ldc, epi, scratch)
}

/// [`gemm_i8_quantized_in_range`] on a chosen instruction set (generic when
/// unavailable); every choice gives the same bits.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_i8_quantized_on(
    isa: IsaI8,
    m: usize,
    q: &[i8],
    ldq: usize,
    scales: &[f32],
    w: &PackedI8<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: EpilogueI8<'_>,
    scratch: &mut [i8],
) -> Result<()> {
    gemm_rows(isa, m, RowsA::I8 { q, ldq, scales }, w, c, ldc, epi, scratch)
}

/// The reduction length and the length checks of `A` (`m` rows of `w.k`
/// values; quantized rows also `m` scales); nothing to check without output.
fn check_rows(m: usize, src: RowsA<'_>, w: &PackedI8<'_>) -> Result<()> {
    let k = w.k;
    check_k(k)?;
    if m == 0 || w.n == 0 {
        return Ok(());
    }
    match src {
        RowsA::F32 { a, lda } if k > 0 => check("int8.a", a.len(), extent(m, lda, k), lda >= k),
        RowsA::I8 { q, ldq, scales } => {
            check("int8.a_scales", scales.len(), Some(m), true)?;
            if k > 0 {
                check("int8.a_q", q.len(), extent(m, ldq, k), ldq >= k)?;
            }
            Ok(())
        }
        RowsA::F32 { .. } => Ok(()),
    }
}

/// Where the rows of `A` come from.
#[derive(Clone, Copy)]
enum RowsA<'a> {
    /// f32 rows, quantized per row block on the fly.
    F32 { a: &'a [f32], lda: usize },
    /// Quantized rows and their scales.
    I8 { q: &'a [i8], ldq: usize, scales: &'a [f32] },
}

/// The shared GEMM driver: row blocks of `A` (quantized or copied into the
/// scratch block in the tile family's form), times every panel.
#[allow(clippy::too_many_arguments)]
fn gemm_rows(
    isa: IsaI8,
    m: usize,
    src: RowsA<'_>,
    w: &PackedI8<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: EpilogueI8<'_>,
    scratch: &mut [i8],
) -> Result<()> {
    let (n, k) = (w.n, w.k);
    check_rows(m, src, w)?;
    if m == 0 || n == 0 {
        return Ok(());
    }
    check("int8.packed", w.data.len(), Some(packed_i8_len(n, k)), true)?;
    check("int8.w_scales", w.scales.len(), Some(n), true)?;
    check("int8.c", c.len(), extent(m, ldc, n), ldc >= n)?;
    check("int8.scratch", scratch.len(), Some(gemm_i8_scratch_len(k)), true)?;
    if let Some(b) = epi.bias {
        check("int8.bias", b.len(), Some(n), true)?;
    }
    let isa = match usable(isa) {
        // AMX tiles take whole 64-step reductions only, and below 128 steps
        // the VNNI tile is faster (kernels bench: the tile store and the f32
        // epilogue outweigh one tile product).
        IsaI8::Amx if !k.is_multiple_of(64) || k < 128 => IsaI8::Avx512Vnni,
        i => i,
    };
    let t = select(isa);
    let (k4, ks, wps) = (k.div_ceil(KG_I8), k.div_ceil(16) * 16, panel_bytes(k));
    let panels = n.div_ceil(NR_I8);
    // Block rows: `ks` quantized bytes (then `ks` bytes of |q| for AVX2).
    let row_bytes = if t.abs { 2 * ks } else { ks };
    let block = &mut scratch[..t.mr * row_bytes];
    // The VNNI kernel's unsigned operand is q + 128 (pad: 128 x zero weights).
    let offset = isa == IsaI8::Avx512Vnni;
    let mut sa = [0.0f32; MR_MAX_I8];
    // The AMX tiles are configured for this call and released after it.
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `isa` is usable, so for Amx the CPU has AMX and the OS allows it.
    let _tiles = (isa == IsaI8::Amx).then(|| unsafe { super::int8_amx::TileScope::new() });
    let mut r0 = 0;
    while r0 < m {
        let mr = t.mr.min(m - r0);
        for (i, s) in sa.iter_mut().enumerate().take(mr) {
            let row = &mut block[i * row_bytes..(i + 1) * row_bytes];
            let r = r0 + i;
            let (q, rest) = row.split_at_mut(k);
            *s = match src {
                RowsA::F32 { a, lda } => {
                    let src = if k == 0 { &[][..] } else { &a[r * lda..r * lda + k] };
                    quantize_row(isa, src, q, offset)
                }
                RowsA::I8 { q: aq, ldq, scales } => {
                    if k > 0 {
                        q.copy_from_slice(&aq[r * ldq..r * ldq + k]);
                    }
                    if offset {
                        for v in q.iter_mut() {
                            *v ^= i8::MIN;
                        }
                    }
                    // An empty row quantizes to scale 0 (as `quantize_row`).
                    if k == 0 {
                        0.0
                    } else {
                        scales[r]
                    }
                }
            };
            let (pad, abs) = rest.split_at_mut(ks - k);
            pad.fill(if offset { i8::MIN } else { 0 });
            if t.abs {
                // |q| <= 127: no overflow.
                for (u, &v) in abs.iter_mut().zip(q.iter().chain(pad.iter())) {
                    *u = v.abs();
                }
            }
        }
        let mut jp = 0;
        while jp < panels {
            let np = if jp + t.np <= panels { t.np } else { 1 };
            let f = if np == t.np { t.wide } else { t.one };
            let col = jp * NR_I8;
            let nc = (np * NR_I8).min(n - col);
            let tile = TileI8 {
                k4,
                a: block.as_ptr(),
                lda: row_bytes,
                w: w.data[jp * wps..].as_ptr(),
                wps,
                c: c[r0 * ldc + col..].as_mut_ptr(),
                ldc,
                mr,
                nc,
                sa: sa.as_ptr(),
                sw: w.scales[col..].as_ptr(),
                bias: epi.bias.map_or(core::ptr::null(), |b| b[col..].as_ptr()),
                accumulate: epi.accumulate,
            };
            // SAFETY: the checks above bound every access: the tile reads
            // `np <= panels - jp` panels (`k4` blocks plus the sums each) from
            // `w`, the `t.mr x row_bytes` row block (rows past `mr` hold stale
            // but initialised bytes whose results are dropped), `nc` scales / bias
            // values from column `col`, and writes rows `< mr`, columns `< nc`
            // of `c` (inside `(m - 1) ldc + n`).
            unsafe { f(&tile) };
            jp += np;
        }
        r0 += t.mr;
    }
    Ok(())
}

const GENERIC_MR: usize = 4;

/// Portable tile: [`GENERIC_MR`] rows x one panel.
///
/// # Safety
/// The pointers in `t` must cover `t.mr` block rows of `4 k4` bytes (`t.lda`
/// apart), one panel of `k4` 64-byte blocks, `t.mr` rows by `t.nc` columns
/// of C and `t.nc` scales (and bias values when non-null).
unsafe fn tile_generic(t: &TileI8) {
    const MR: usize = GENERIC_MR;
    let mut acc = [[0i32; NR_I8]; MR];
    // SAFETY: the caller's contract (panel extent).
    let w = unsafe { core::slice::from_raw_parts(t.w, t.k4 * KG_I8 * NR_I8) };
    for (i, row) in acc.iter_mut().enumerate().take(t.mr) {
        // SAFETY: the caller's contract (block row i < mr).
        let a = unsafe { core::slice::from_raw_parts(t.a.add(i * t.lda), t.k4 * KG_I8) };
        for (ar, wb) in a.chunks_exact(KG_I8).zip(w.chunks_exact(KG_I8 * NR_I8)) {
            for (s, wc) in row.iter_mut().zip(wb.chunks_exact(KG_I8)) {
                let mut d = 0i32;
                for (&x, &y) in ar.iter().zip(wc) {
                    d += x as i32 * y as i32;
                }
                *s += d;
            }
        }
    }
    for (i, row) in acc.iter().enumerate().take(t.mr) {
        for (jj, &s) in row.iter().enumerate().take(t.nc) {
            // SAFETY: i < mr, jj < nc.
            unsafe { t.store1(i, jj, s) };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{gemm, gemm_scratch_len, pack_nk, packed_len, Epilogue, PackedMatrix};
    use super::*;
    use proptest::prelude::*;
    use std::vec::Vec;

    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            self.0
        }
        /// Uniform in [-1, 1).
        fn unit(&mut self) -> f32 {
            ((self.next() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        }
    }

    fn rng(seed: u64) -> Rng {
        Rng(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1)
    }

    fn paths() -> Vec<IsaI8> {
        crate::kernels::runnable_i8("int8 kernels", &IsaI8::ALL)
    }

    fn same_bits(a: &[f32], b: &[f32]) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()))
    }

    /// A test problem: A [m x k], W [n x k] with per-row magnitudes varying
    /// over decades (random scales), bias, old C.
    struct Problem {
        m: usize,
        n: usize,
        k: usize,
        a: Vec<f32>,
        w: Vec<f32>,
        bias: Vec<f32>,
        c0: Vec<f32>,
    }

    fn problem(m: usize, n: usize, k: usize, seed: u64) -> Problem {
        let mut r = rng(seed);
        let rows = |rows: usize, r: &mut Rng| {
            let mut v = Vec::with_capacity(rows * k);
            for _ in 0..rows {
                let mag = 10f32.powf(r.unit() * 3.0);
                v.extend((0..k).map(|_| r.unit() * mag));
            }
            v
        };
        let a = rows(m, &mut r);
        let w = rows(n, &mut r);
        let bias = (0..n).map(|_| r.unit()).collect();
        let c0 = (0..m * n).map(|_| r.unit()).collect();
        Problem { m, n, k, a, w, bias, c0 }
    }

    fn pack(p: &Problem) -> (Vec<i8>, Vec<f32>) {
        let mut packed = vec![0i8; packed_i8_len(p.n, p.k)];
        let mut scales = vec![0.0f32; p.n];
        quantize_weights(&p.w, p.n, p.k, p.k, &mut packed, &mut scales).unwrap();
        (packed, scales)
    }

    fn run(isa: IsaI8, p: &Problem, packed: &[i8], scales: &[f32], bias: bool, acc: bool) -> Vec<f32> {
        let w = PackedI8 { data: packed, scales, n: p.n, k: p.k };
        let mut c = p.c0.clone();
        let mut s = vec![0x55i8; gemm_i8_scratch_len(p.k)];
        let epi = EpilogueI8 { bias: bias.then_some(&p.bias[..]), accumulate: acc };
        gemm_i8_on(isa, p.m, &p.a, p.k, &w, &mut c, p.n, epi, &mut s).unwrap();
        c
    }

    /// The independent oracle: quantize with the scalar reference, exact dot
    /// products in i64, the documented epilogue.
    fn oracle(p: &Problem, scales: &[f32], bias: bool, acc: bool) -> Vec<f32> {
        let (m, n, k) = (p.m, p.n, p.k);
        let mut qa = vec![0i8; m * k];
        let mut sa = vec![0.0f32; m];
        for i in 0..m {
            let row = &p.a[i * k..i * k + k];
            sa[i] = match row_q(max_abs_bits(row)) {
                RowQ::Zero => 0.0,
                RowQ::NonFinite => f32::NAN,
                RowQ::Scaled { scale, inv } => {
                    for (q, &x) in qa[i * k..i * k + k].iter_mut().zip(row) {
                        *q = q1(x, inv);
                    }
                    scale
                }
            };
        }
        let mut qw = vec![0i8; n * k];
        for j in 0..n {
            let row = &p.w[j * k..j * k + k];
            if let RowQ::Scaled { inv, .. } = row_q(max_abs_bits(row)) {
                for (q, &x) in qw[j * k..j * k + k].iter_mut().zip(row) {
                    *q = q1(x, inv);
                }
            }
        }
        let mut out = p.c0.clone();
        for i in 0..m {
            for j in 0..n {
                let d: i64 = (0..k).map(|t| qa[i * k + t] as i64 * qw[j * k + t] as i64).sum();
                let mut v = (d as i32 as f32 * sa[i]) * scales[j];
                if bias {
                    v += p.bias[j];
                }
                let o = &mut out[i * n + j];
                *o = if acc { *o + v } else { v };
            }
        }
        out
    }

    fn check_all_paths(p: &Problem, tag: &str) {
        let (packed, scales) = pack(p);
        for (bias, acc) in [(false, false), (true, false), (false, true), (true, true)] {
            let want = oracle(p, &scales, bias, acc);
            for isa in paths() {
                let got = run(isa, p, &packed, &scales, bias, acc);
                assert!(same_bits(&got, &want), "{tag}: {isa:?} {}x{}x{} bias {bias} acc {acc}", p.m, p.n, p.k);
            }
        }
    }

    #[test]
    fn detection_finds_the_cpu_paths() {
        // The tests below compare every path this machine runs; make sure the
        // probe does not silently fall back to the generic kernels.
        #[cfg(target_arch = "x86_64")]
        if super::super::isa() != super::super::Isa::Generic {
            let vnni = std::is_x86_feature_detected!("avx512f")
                && std::is_x86_feature_detected!("avx512bw")
                && std::is_x86_feature_detected!("avx512vnni");
            assert_eq!(available_i8(IsaI8::Avx2), std::is_x86_feature_detected!("avx2"));
            assert_eq!(available_i8(IsaI8::Avx512Vnni), vnni && std::is_x86_feature_detected!("avx2"));
        }
        #[cfg(target_arch = "aarch64")]
        if super::super::isa() != super::super::Isa::Generic {
            assert!(available_i8(IsaI8::Neon));
            assert_eq!(available_i8(IsaI8::NeonDot), std::arch::is_aarch64_feature_detected!("dotprod"));
        }
        assert!(available_i8(IsaI8::Generic));
        std::eprintln!("int8 paths: {:?}", paths());
    }

    #[test]
    fn layout_sums_and_scales() {
        let (n, k) = (19, 9);
        let w_q: Vec<i8> = (0..n * k).map(|i| ((i * 37) % 255) as i8).map(|v| v.max(-127)).collect();
        let mut packed = vec![7i8; packed_i8_len(n, k)];
        pack_weights_i8(&w_q, n, k, k, &mut packed).unwrap();
        let pb = panel_bytes(k);
        assert_eq!(pb, 3 * 64 + 64);
        assert_eq!(packed.len(), 2 * pb);
        for j in 0..32 {
            for p in 0..12 {
                let got = packed[(j / 16) * pb + (p / 4) * 64 + (j % 16) * 4 + p % 4];
                let want = if j < n && p < k { w_q[j * k + p] } else { 0 };
                assert_eq!(got, want, "j {j} p {p}");
            }
            let s0 = (j / 16) * pb + 3 * 64 + (j % 16) * 4;
            let sum = i32::from_ne_bytes([0, 1, 2, 3].map(|b| packed[s0 + b] as u8));
            let want: i32 = if j < n { w_q[j * k..j * k + k].iter().map(|&v| v as i32).sum() } else { 0 };
            assert_eq!(sum, want, "sum of column {j}");
        }
        // quantize_weights = scales + pack of the reference quantization.
        let w: Vec<f32> = (0..n * k).map(|i| ((i * 13 % 29) as f32 - 14.0) * 0.37).collect();
        let mut packed2 = vec![0i8; packed_i8_len(n, k)];
        let mut scales = vec![0.0; n];
        quantize_weights(&w, n, k, k, &mut packed2, &mut scales).unwrap();
        let mut q = vec![0i8; n * k];
        let mut s2 = vec![0.0; n];
        quantize_rows(n, &w, k, k, &mut q, k, &mut s2).unwrap();
        assert_eq!(scales, s2);
        let mut packed3 = vec![0i8; packed_i8_len(n, k)];
        pack_weights_i8(&q, n, k, k, &mut packed3).unwrap();
        assert_eq!(packed2, packed3);
        for j in 0..n {
            let max = w[j * k..j * k + k].iter().fold(0.0f32, |m, v| m.max(v.abs()));
            assert_eq!(scales[j], max / 127.0);
            for p in 0..k {
                let back = q[j * k + p] as f32 * scales[j];
                assert!((back - w[j * k + p]).abs() <= scales[j] * 0.5001, "j {j} p {p}");
            }
        }
    }

    #[test]
    fn rounding_is_half_even_in_every_path() {
        // max = 127 -> inv = 1 exactly: q is the rounded input itself.
        let base = [127.0f32, 0.5, 1.5, 2.5, -0.5, -1.5, -2.5, 126.5, -126.5, 3.5, 0.49999997, -0.0, 4.4, -4.6];
        let want = [127i8, 0, 2, 2, 0, -2, -2, 126, -126, 4, 0, 0, 4, -5];
        for len in [14usize, 31, 32, 33, 47, 64, 70] {
            let row: Vec<f32> = (0..len).map(|i| base[i % base.len()]).collect();
            for isa in paths() {
                for offset in [false, true] {
                    let mut q = vec![9i8; len];
                    let s = quantize_row(isa, &row, &mut q, offset);
                    assert_eq!(s, 1.0);
                    for (i, &v) in q.iter().enumerate() {
                        let want = want[i % want.len()];
                        let want = if offset { (want as i32 + 128) as u8 as i8 } else { want };
                        assert_eq!(v, want, "{isa:?} len {len} i {i} offset {offset}");
                    }
                }
            }
        }
        // Values a hair above 127 after scaling clamp to 127.
        let row = [1.0f32, -1.0, 0.999_999_94];
        let mut q = [0i8; 3];
        for isa in paths() {
            let s = quantize_row(isa, &row, &mut q, false);
            assert_eq!((s, q), (1.0 / 127.0, [127, -127, 127]), "{isa:?}");
        }
    }

    #[test]
    fn zero_tiny_and_non_finite_rows() {
        let (n, k) = (21, 37);
        let mut p = problem(7, n, k, 3);
        p.a[..k].fill(0.0); // row 0 all zero
        p.a[k..2 * k].iter_mut().enumerate().for_each(|(i, v)| *v = (i as f32 - 18.0) * 1e-33); // row 1 tiny
        p.a[2 * k + 5] = f32::NAN; // row 2 NaN
        p.a[3 * k + 36] = f32::INFINITY; // row 3 +inf
        p.a[4 * k] = f32::NEG_INFINITY; // row 4 -inf
        p.a[5 * k..6 * k].fill(-0.0); // row 5 negative zeros
        let mut q = vec![0i8; 7 * k];
        let mut s = vec![1.0f32; 7];
        quantize_rows(7, &p.a, k, k, &mut q, k, &mut s).unwrap();
        assert_eq!((s[0], s[1], s[5]), (0.0, 0.0, 0.0));
        assert!(s[2].is_nan() && s[3].is_nan() && s[4].is_nan());
        assert!(q[..6 * k].iter().all(|&v| v == 0));
        assert!(s[6] > 0.0);
        let (packed, scales) = pack(&p);
        for isa in paths() {
            let got = run(isa, &p, &packed, &scales, true, false);
            for r in [0, 1, 5] {
                assert!(same_bits(&got[r * n..r * n + n], &p.bias), "{isa:?} row {r}: bias only");
            }
            for r in 2..5 {
                assert!(got[r * n..r * n + n].iter().all(|v| v.is_nan()), "{isa:?} row {r}: NaN");
            }
            assert!(got[6 * n..].iter().all(|v| v.is_finite()));
        }
        check_all_paths(&p, "special rows");
        // Non-finite weights are an error; zero weight rows give bias only.
        let mut packed = vec![0i8; packed_i8_len(2, 3)];
        let mut sc = vec![0.0; 2];
        let err = quantize_weights(&[0.0, 1.0, 2.0, 3.0, f32::NAN, 1.0], 2, 3, 3, &mut packed, &mut sc);
        assert_eq!(err, Err(Error::BadValue { what: "int8.w", index: 4, kind: BadValue::NaN }));
        quantize_weights(&[0.0; 6], 2, 3, 3, &mut packed, &mut sc).unwrap();
        assert_eq!(sc, [0.0, 0.0]);
    }

    #[test]
    fn extreme_values_do_not_saturate() {
        // |q| = 127 everywhere: every maddubs pair is +-2 127^2 = +-32258 and
        // every i16 sum of two NEON products is +-32258 (< 32767); the VNNI
        // unsigned operand reaches 255. The sums are exact (checked against
        // the i64 value through the epilogue).
        for &k in &[1usize, 2, 3, 4, 7, 8, 16, 33, 64, 255, 1100, 4099] {
            for pattern in 0..4u32 {
                let (m, n) = (13, 35);
                let sign = |i: usize, j: usize| -> f32 {
                    let negative = match pattern {
                        0 => false,
                        1 => true,
                        2 => (i + j) % 2 == 1,
                        _ => (i * 7 + j * 3) % 5 < 2,
                    };
                    1.0 - 2.0 * negative as u8 as f32
                };
                let a: Vec<f32> = (0..m * k).map(|x| sign(x / k, x % k) * 3.0).collect();
                let w: Vec<f32> = (0..n * k).map(|x| -sign(x % k, x / k + 1) * 0.25).collect();
                let p = Problem { m, n, k, a, w, bias: vec![0.0; n], c0: vec![0.0; m * n] };
                let (packed, scales) = pack(&p);
                let want = oracle(&p, &scales, false, false);
                let sa = 3.0f32 / 127.0;
                for i in 0..m {
                    for j in 0..n {
                        let d: i64 = (0..k).map(|t| 127 * 127 * (sign(i, t) * -sign(t, j + 1)) as i64).sum();
                        assert_eq!(want[i * n + j], (d as f32 * sa) * scales[j]);
                    }
                }
                for isa in paths() {
                    let got = run(isa, &p, &packed, &scales, false, false);
                    assert!(same_bits(&got, &want), "{isa:?} k {k} pattern {pattern}");
                }
            }
        }
        // The largest supported k: exact i32 sums of 127 * 127 * 2^17.
        let k = K_MAX_I8;
        let p = Problem { m: 1, n: 1, k, a: vec![1.0; k], w: vec![-1.0; k], bias: vec![0.0], c0: vec![0.0] };
        let (packed, scales) = pack(&p);
        let want = ((-(127 * 127 * k as i64)) as f32 * (1.0f32 / 127.0)) * scales[0];
        for isa in paths() {
            assert_eq!(run(isa, &p, &packed, &scales, false, false), [want], "{isa:?}");
        }
    }

    #[test]
    fn every_path_is_bit_exact_on_many_shapes() {
        let mut seed = 1;
        for &m in &[1usize, 2, 3, 5, 12, 13, 25, 40] {
            for &(n, k) in &[(1usize, 1usize), (16, 4), (17, 5), (33, 3), (48, 63), (64, 64), (7, 129), (100, 255)] {
                check_all_paths(&problem(m, n, k, seed), "grid");
                seed += 1;
            }
        }
        // Whole 64-step reductions (the AMX tiles) with partial row and column blocks.
        for &(m, n, k) in &[(70usize, 48usize, 128usize), (33, 33, 256), (64, 96, 192), (17, 16, 128)] {
            check_all_paths(&problem(m, n, k, seed), "k % 64 == 0");
            seed += 1;
        }
        for &(m, n, k) in &[(3usize, 31usize, 1100usize), (14, 64, 1024), (1, 257, 513), (26, 40, 1031), (9, 1, 1099)] {
            check_all_paths(&problem(m, n, k, seed), "long k");
            seed += 1;
        }
        // k = 0: the product is zero, the output is the bias.
        check_all_paths(&problem(5, 20, 0, 99), "k = 0");
    }

    #[test]
    fn rows_do_not_depend_on_their_block() {
        let p = problem(29, 40, 45, 11);
        let (packed, scales) = pack(&p);
        let w = PackedI8 { data: &packed, scales: &scales, n: p.n, k: p.k };
        let mut s = vec![0i8; gemm_i8_scratch_len(p.k)];
        let mut all = vec![0.0; p.m * p.n];
        gemm_i8(p.m, &p.a, p.k, &w, &mut all, p.n, EpilogueI8::default(), &mut s).unwrap();
        for i in 0..p.m {
            let mut one = vec![0.0; p.n];
            gemm_i8(1, &p.a[i * p.k..], p.k, &w, &mut one, p.n, EpilogueI8::default(), &mut s).unwrap();
            assert_eq!(&all[i * p.n..(i + 1) * p.n], &one[..]);
        }
        // Strided A and C (lda > k, ldc > n) touch only their own elements.
        let (lda, ldc) = (p.k + 3, p.n + 5);
        let mut a2 = vec![0.0f32; p.m * lda];
        for i in 0..p.m {
            a2[i * lda..i * lda + p.k].copy_from_slice(&p.a[i * p.k..(i + 1) * p.k]);
        }
        for isa in paths() {
            let mut c2 = vec![-7.0f32; p.m * ldc];
            gemm_i8_on(isa, p.m, &a2, lda, &w, &mut c2, ldc, EpilogueI8::default(), &mut s).unwrap();
            for i in 0..p.m {
                assert_eq!(&c2[i * ldc..i * ldc + p.n], &all[i * p.n..(i + 1) * p.n], "{isa:?}");
                assert!(c2[i * ldc + p.n..(i + 1) * ldc].iter().all(|&v| v == -7.0));
            }
        }
    }

    #[test]
    fn approximates_the_f32_gemm() {
        // Per element, |C_q - C| <= sum_p |a_p| sw / 2 + |w_p| sa / 2 + sa sw / 4
        // (quantization error of each factor, at most half a step), plus
        // f32 rounding of both results.
        for &(m, n, k) in &[(17usize, 33usize, 64usize), (8, 64, 256), (5, 20, 1024)] {
            let p = problem(m, n, k, 7 + k as u64);
            let (packed, scales) = pack(&p);
            let got = run(isa_i8(), &p, &packed, &scales, true, false);
            let mut f32_packed = vec![0.0; packed_len(n, k)];
            pack_nk(&p.w, n, k, k, &mut f32_packed);
            let pm = PackedMatrix { data: &f32_packed, n, k };
            let mut cf = vec![0.0f32; m * n];
            let epi = Epilogue { bias: Some(&p.bias), ..Epilogue::default() };
            gemm(m, &p.a, k, &pm, &mut cf, n, epi, &mut vec![0.0; gemm_scratch_len(k)]).unwrap();
            let mut worst = 0.0f64;
            for i in 0..m {
                let row = &p.a[i * k..(i + 1) * k];
                let sa = row.iter().fold(0.0f32, |a, v| a.max(v.abs())) as f64 / 127.0;
                for j in 0..n {
                    let wr = &p.w[j * k..(j + 1) * k];
                    let sw = scales[j] as f64;
                    let exact: f64 =
                        row.iter().zip(wr).map(|(&x, &y)| x as f64 * y as f64).sum::<f64>() + p.bias[j] as f64;
                    let mag: f64 = row.iter().zip(wr).map(|(&x, &y)| (x as f64 * y as f64).abs()).sum::<f64>();
                    let bound: f64 = row
                        .iter()
                        .zip(wr)
                        .map(|(&x, &y)| (x as f64).abs() * sw / 2.0 + (y as f64).abs() * sa / 2.0 + sa * sw / 4.0)
                        .sum::<f64>();
                    let fl = 1e-6 * (mag + p.bias[j].abs() as f64) * (k as f64).sqrt() + 1e-30;
                    let e = (got[i * n + j] as f64 - exact).abs();
                    assert!(e <= bound * 1.0001 + fl, "{m}x{n}x{k} ({i}, {j}): {e} > {bound}");
                    assert!((cf[i * n + j] as f64 - exact).abs() <= fl * 10.0);
                    worst = worst.max(e / bound.max(1e-30));
                }
            }
            // The bound is not vacuous: typical errors are far below it.
            assert!(worst < 0.5, "{m}x{n}x{k}: worst error / bound {worst}");
        }
    }

    #[test]
    fn prequantized_rows_give_the_same_bits() {
        // Every tile family's shapes: partial row tiles, partial panels,
        // whole-64 reductions (AMX) and odd ones; zero and NaN rows.
        for (i, &(m, n, k)) in
            [(1usize, 1usize, 1usize), (5, 17, 7), (13, 33, 64), (37, 48, 128), (33, 20, 203)].iter().enumerate()
        {
            let mut p = problem(m, n, k, 40 + i as u64);
            p.a[..k].fill(0.0);
            if m > 2 {
                p.a[2 * k] = f32::NAN;
            }
            let (packed, scales) = pack(&p);
            let w = PackedI8 { data: &packed, scales: &scales, n, k };
            let (mut q, mut qs) = (vec![0i8; m * k], vec![0.0f32; m]);
            quantize_rows(m, &p.a, k, k, &mut q, k, &mut qs).unwrap();
            for acc in [false, true] {
                let epi = EpilogueI8 { bias: Some(&p.bias[..]), accumulate: acc };
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                let mut s = vec![0i8; gemm_i8_scratch_len(k)];
                let mut want = p.c0.clone();
                gemm_i8(m, &p.a, k, &w, &mut want, n, epi, &mut s).unwrap();
                let mut got = p.c0.clone();
                gemm_i8_quantized(m, &q, k, &qs, &w, &mut got, n, epi, &mut s).unwrap();
                assert_eq!(bits(&got), bits(&want), "m {m} n {n} k {k} acc {acc}");
                // Every instruction set's form of the rows (VNNI offset, AVX2 |q|, plain).
                for isa in paths() {
                    let mut got = p.c0.clone();
                    gemm_i8_quantized_on(isa, m, &q, k, &qs, &w, &mut got, n, epi, &mut s).unwrap();
                    assert_eq!(bits(&got), bits(&want), "{isa:?}: m {m} n {n} k {k} acc {acc}");
                }
            }
        }
        // k = 0: scale 0 whatever the caller passes, as gemm_i8 (bias only).
        let empty = PackedI8 { data: &[0i8; 128], scales: &[1.0; 3], n: 3, k: 0 };
        let (mut want, mut got) = (vec![7.0f32; 6], vec![7.0f32; 6]);
        let bias = [0.5f32, -1.0, 2.0];
        let epi = EpilogueI8 { bias: Some(&bias), accumulate: false };
        gemm_i8(2, &[], 0, &empty, &mut want, 3, epi, &mut []).unwrap();
        gemm_i8_quantized(2, &[], 0, &[f32::NAN, 1.0], &empty, &mut got, 3, epi, &mut []).unwrap();
        assert_eq!(got, want);
        let r = gemm_i8_quantized(2, &[], 0, &[], &empty, &mut got, 3, epi, &mut []);
        assert!(matches!(r, Err(Error::ShapeMismatch { what: "int8.a_scales", .. })), "{r:?}");
        let p = problem(2, 3, 5, 9);
        let (packed, scales) = pack(&p);
        let w = PackedI8 { data: &packed, scales: &scales, n: 3, k: 5 };
        let (mut c, mut s) = (vec![0.0; 6], vec![0i8; gemm_i8_scratch_len(5)]);
        let epi = EpilogueI8::default();
        let q = [1i8, 2, 3, 4, 5, 6, -128, 8, 9, 10];
        let r = gemm_i8_quantized(2, &q, 5, &[1.0, 1.0], &w, &mut c, 3, epi, &mut s);
        assert!(matches!(r, Err(Error::BadConfig { field: "int8.a_q", .. })), "{r:?}");
        let r = gemm_i8_quantized(2, &q[..9], 5, &[1.0, 1.0], &w, &mut c, 3, epi, &mut s);
        assert!(matches!(r, Err(Error::ShapeMismatch { what: "int8.a_q", .. })), "{r:?}");
        let r = gemm_i8_quantized(2, &[0; 10], 5, &[1.0], &w, &mut c, 3, epi, &mut s);
        assert!(matches!(r, Err(Error::ShapeMismatch { what: "int8.a_scales", .. })), "{r:?}");
    }

    #[test]
    fn short_slices_and_bad_shapes_are_errors() {
        let p = problem(3, 5, 7, 1);
        let (packed, scales) = pack(&p);
        let w = PackedI8 { data: &packed, scales: &scales, n: 5, k: 7 };
        let mut c = vec![0.0; 15];
        let mut s = vec![0i8; gemm_i8_scratch_len(7)];
        let epi = EpilogueI8::default();
        assert!(gemm_i8(3, &p.a[..20], 7, &w, &mut c, 5, epi, &mut s).is_err());
        assert!(gemm_i8(3, &p.a, 6, &w, &mut c, 5, epi, &mut s).is_err());
        assert!(gemm_i8(3, &p.a, 7, &w, &mut c[..14], 5, epi, &mut s).is_err());
        assert!(gemm_i8(3, &p.a, 7, &w, &mut c, 4, epi, &mut s).is_err());
        assert!(gemm_i8(3, &p.a, 7, &w, &mut c, 5, epi, &mut s[..gemm_i8_scratch_len(7) - 1]).is_err());
        let short = PackedI8 { data: &packed[..packed.len() - 1], ..w };
        assert!(gemm_i8(3, &p.a, 7, &short, &mut c, 5, epi, &mut s).is_err());
        let short = PackedI8 { scales: &scales[..4], ..w };
        assert!(gemm_i8(3, &p.a, 7, &short, &mut c, 5, epi, &mut s).is_err());
        let epi_b = EpilogueI8 { bias: Some(&p.bias[..4]), accumulate: false };
        assert!(gemm_i8(3, &p.a, 7, &w, &mut c, 5, epi_b, &mut s).is_err());
        let huge = PackedI8 { data: &[], scales: &[], n: 1, k: K_MAX_I8 + 1 };
        assert!(matches!(gemm_i8(1, &[], 0, &huge, &mut c, 1, epi, &mut s), Err(Error::BadConfig { .. })));
        // Overflowing extents are errors, not wrapped bounds checks.
        assert!(gemm_i8(usize::MAX, &p.a, 7, &w, &mut c, usize::MAX, epi, &mut s).is_err());
        assert!(gemm_i8(0, &[], 7, &w, &mut [], 5, epi, &mut []).is_ok());
        let mut pk = vec![0i8; packed_i8_len(2, 2)];
        assert!(pack_weights_i8(&[1, 2, -128, 4], 2, 2, 2, &mut pk).is_err());
        assert!(pack_weights_i8(&[1, 2, 3], 2, 2, 2, &mut pk).is_err());
        assert!(pack_weights_i8(&[1, 2, 3, 4], 2, 2, 2, &mut pk[..1]).is_err());
        let mut sc = [0.0f32; 1];
        assert!(quantize_weights(&[1.0; 4], 2, 2, 2, &mut pk, &mut sc).is_err());
        let mut q = [0i8; 3];
        assert!(quantize_rows(2, &[1.0; 4], 2, 2, &mut q, 2, &mut [0.0; 2]).is_err());
        assert!(quantize_rows(2, &[1.0; 4], 2, 2, &mut [0; 4], 2, &mut [0.0; 1]).is_err());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]
        #[test]
        fn simd_paths_match_the_oracle(m in 1usize..40, n in 1usize..70, k in 0usize..300, seed in 0u64..10_000, bias: bool, acc: bool) {
            let p = problem(m, n, k, seed);
            let (packed, scales) = pack(&p);
            let want = oracle(&p, &scales, bias, acc);
            for isa in paths() {
                let got = run(isa, &p, &packed, &scales, bias, acc);
                prop_assert!(same_bits(&got, &want), "{:?}", isa);
            }
        }
    }
}
