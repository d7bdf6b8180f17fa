//! The int8 GEMM: `C [m x n] (=|+=) dequant(Q(A) W_q^T) + bias`, weights quantized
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
//! The tiles and the row quantizer come from the kernel table
//! ([`Int8Kernels`]); the quantizers and the packing are in `int8_quant.rs`,
//! the tile ABI in `int8_tile.rs`. Nothing here allocates; wrong lengths
//! are [`Error`]s, never panics.

use super::gemm::RowsF32;
use super::int8_quant::{check, check_k, extent, quantize_row_generic};
pub use super::int8_quant::{pack_weights_i8, packed_i8_len, panel_bytes, quantize_weights, KG_I8, K_MAX_I8, NR_I8};
use super::int8_tile::{tiles_generic, TileI8, TilesI8Chooser};
use super::{kernels, Kernels};
use crate::error::{Error, Result};

/// Quantizes `m` rows of `A` (row `i` at `a[i lda..]`, `k` values) per row:
/// row `i` goes to `q[i ldq..i ldq + k]`, its scale to `scales[i]` (see the
/// rule on [`super::int8`]; non-finite rows give zeros and scale NaN).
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
    let quantize = kernels().int8.quantize;
    for (i, s) in scales[..m].iter_mut().enumerate() {
        *s = quantize(&a[i * lda..i * lda + k], &mut q[i * ldq..i * ldq + k], false);
    }
    Ok(())
}

/// Quantizes one row into `out` (`row.len()` values written); returns its
/// scale; `offset`: store `q + 128` (VNNI's unsigned operand, see the module docs).
pub(crate) type QuantizeFn = fn(row: &[f32], out: &mut [i8], offset: bool) -> f32;

/// The int8 GEMM entries of the kernel table.
#[derive(Clone, Copy, Debug)]
pub struct Int8Kernels {
    /// The tile family for a reduction length.
    pub(crate) gemm: TilesI8Chooser,
    /// The activation row quantizer (same bits in every table).
    pub(crate) quantize: QuantizeFn,
}

/// The portable entries.
pub(crate) const PORTABLE: Int8Kernels = Int8Kernels { gemm: tiles_generic, quantize: quantize_row_generic };

/// Installs the AVX2 tiles (`vpmaddubsw` with the sign trick) and quantizer.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx2(k: &mut Int8Kernels) {
    k.gemm = super::int8_x86::tiles_avx2;
    k.quantize = quantize_avx2;
}

/// Installs the AVX-512 VNNI tiles (`vpdpbusd`) and the AVX-512 quantizer.
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_avx512_vnni(k: &mut Int8Kernels) {
    k.gemm = super::int8_x86::tiles_vnni;
    k.quantize = quantize_avx512;
}

/// Installs the AMX tiles (whole 64-step reductions of at least 128 steps;
/// VNNI below).
#[cfg(target_arch = "x86_64")]
pub(crate) const fn fill_amx(k: &mut Int8Kernels) {
    k.gemm = super::int8_amx::tiles_amx;
}

/// Installs the NEON tiles (`smull` / `smlal` / `sadalp`) and quantizer.
#[cfg(target_arch = "aarch64")]
pub(crate) const fn fill_neon(k: &mut Int8Kernels) {
    k.gemm = super::int8_neon::tiles_neon;
    k.quantize = quantize_neon;
}

/// Installs the dot-product tiles (`sdot`).
#[cfg(target_arch = "aarch64")]
pub(crate) const fn fill_neon_dot(k: &mut Int8Kernels) {
    k.gemm = super::int8_neon::tiles_dot;
}

/// The AVX2 quantizer entry.
#[cfg(target_arch = "x86_64")]
pub(crate) fn quantize_avx2(row: &[f32], out: &mut [i8], offset: bool) -> f32 {
    let n = row.len().min(out.len());
    // SAFETY: installed only in tables of sets that require AVX2, handed
    // out only where the CPU runs the set.
    unsafe { super::int8_x86::quantize_row_avx2(&row[..n], &mut out[..n], if offset { i8::MIN } else { 0 }) }
}

/// The AVX-512 quantizer entry.
#[cfg(target_arch = "x86_64")]
pub(crate) fn quantize_avx512(row: &[f32], out: &mut [i8], offset: bool) -> f32 {
    let n = row.len().min(out.len());
    // SAFETY: installed only in tables of sets that require AVX-512F,
    // handed out only where the CPU runs the set.
    unsafe { super::int8_x86::quantize_row_avx512(&row[..n], &mut out[..n], if offset { i8::MIN } else { 0 }) }
}

/// The NEON quantizer entry (the VNNI offset is never asked for on
/// aarch64; the portable code serves it).
#[cfg(target_arch = "aarch64")]
pub(crate) fn quantize_neon(row: &[f32], out: &mut [i8], offset: bool) -> f32 {
    if offset {
        return quantize_row_generic(row, out, true);
    }
    let n = row.len().min(out.len());
    // SAFETY: installed only in tables of sets that require NEON, handed
    // out only where the CPU runs the set.
    unsafe { super::int8_neon::quantize_row_neon(&row[..n], &mut out[..n]) }
}

/// Largest row tile of any int8 kernel (sizes the scratch).
pub const MR_MAX_I8: usize = 32;

/// Scratch bytes (`i8` elements) [`gemm_i8`] needs for reduction length `k`
/// (one block of quantized rows, each zero padded to a multiple of 16).
pub const fn gemm_i8_scratch_len(k: usize) -> usize {
    MR_MAX_I8 * k.div_ceil(16) * 16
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

// ------------------------------------------------------------ GEMM

/// `C (=|+=) dequant(Q(A) W_q^T) + bias` for the `a.m` rows of `a` with
/// the table's tiles ([`kernels()`]): `a` row `i` at `a.a[i a.lda..]` (`k =
/// w.k` floats), `c` row `i` at `c[i ldc..]` (`w.n` floats). `scratch` holds [`gemm_i8_scratch_len`]`(k)`
/// bytes. Single-threaded; split rows across tasks with one scratch each.
/// Errors (never panics) when a slice is too short for the stated shapes.
pub fn gemm_i8(
    a: RowsF32<'_>,
    w: &PackedI8<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: EpilogueI8<'_>,
    scratch: &mut [i8],
) -> Result<()> {
    gemm_i8_on(kernels(), a, w, c, ldc, epi, scratch)
}

/// Already quantized rows of `A` (values in `[-127, 127]`, e.g. from
/// [`quantize_rows`]): `m` rows of `k` codes, row `i` at
/// `q[i ldq .. i ldq + k]` with scale `scales[i]` (`m` scales).
#[derive(Clone, Copy, Debug)]
pub struct RowsI8<'a> {
    /// Rows.
    pub m: usize,
    /// The codes (at least `(m - 1) ldq + k`).
    pub q: &'a [i8],
    /// Codes from one row's start to the next (`>= k`).
    pub ldq: usize,
    /// One scale per row.
    pub scales: &'a [f32],
}

/// [`gemm_i8`] with the tiles of table `kern` (e.g. one of
/// [`super::runnable_tables`]). Every table gives the same bits.
pub fn gemm_i8_on(
    kern: &Kernels,
    a: RowsF32<'_>,
    w: &PackedI8<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: EpilogueI8<'_>,
    scratch: &mut [i8],
) -> Result<()> {
    let RowsF32 { m, a, lda } = a;
    gemm_rows(kern, RowProduct { m, src: RowsA::F32 { a, lda }, w: *w, epi }, c, ldc, scratch)
}

/// [`gemm_i8`] with `A` already quantized ([`RowsI8`], `k = w.k` codes a
/// row). Same bits as [`gemm_i8`] on the rows those came from; `-128` is
/// an error.
pub fn gemm_i8_quantized(
    a: RowsI8<'_>,
    w: &PackedI8<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: EpilogueI8<'_>,
    scratch: &mut [i8],
) -> Result<()> {
    let RowsI8 { m, q, ldq, scales } = a;
    check_rows(m, RowsA::I8 { q, ldq, scales }, w)?;
    let k = w.k;
    if k > 0 && w.n > 0 && (0..m).any(|i| q[i * ldq..i * ldq + k].contains(&i8::MIN)) {
        return Err(Error::BadConfig { field: "int8.a_q", reason: "-128 is outside the symmetric range" });
    }
    gemm_i8_quantized_on(kernels(), a, w, c, ldc, epi, scratch)
}

/// [`gemm_i8_quantized`] without the scan for `-128`, for rows that come
/// straight from this module's quantizers (which never produce it).
pub(crate) fn gemm_i8_quantized_in_range(
    a: RowsI8<'_>,
    w: &PackedI8<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: EpilogueI8<'_>,
    scratch: &mut [i8],
) -> Result<()> {
    gemm_i8_quantized_on(kernels(), a, w, c, ldc, epi, scratch)
}

/// [`gemm_i8_quantized_in_range`] with the tiles of table `kern`; every
/// table gives the same bits.
pub(crate) fn gemm_i8_quantized_on(
    kern: &Kernels,
    a: RowsI8<'_>,
    w: &PackedI8<'_>,
    c: &mut [f32],
    ldc: usize,
    epi: EpilogueI8<'_>,
    scratch: &mut [i8],
) -> Result<()> {
    let RowsI8 { m, q, ldq, scales } = a;
    gemm_rows(kern, RowProduct { m, src: RowsA::I8 { q, ldq, scales }, w: *w, epi }, c, ldc, scratch)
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

/// One int8 product of `m` rows: everything of a [`gemm_rows`] call but
/// the table, the output and the scratch.
#[derive(Clone, Copy)]
struct RowProduct<'a> {
    m: usize,
    src: RowsA<'a>,
    w: PackedI8<'a>,
    epi: EpilogueI8<'a>,
}

/// The shared GEMM driver: row blocks of `A` (quantized or copied into the
/// scratch block in the tile family's form), times every panel; `c` row
/// `i` at `c[i ldc..]` (`w.n` floats).
fn gemm_rows(kern: &Kernels, p: RowProduct<'_>, c: &mut [f32], ldc: usize, scratch: &mut [i8]) -> Result<()> {
    let RowProduct { m, src, w, epi } = p;
    let w = &w;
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
    let t = (kern.int8.gemm)(k);
    let (k4, ks, wps) = (k.div_ceil(KG_I8), k.div_ceil(16) * 16, panel_bytes(k));
    let panels = n.div_ceil(NR_I8);
    // Block rows: `ks` quantized bytes (then `ks` bytes of |q| for AVX2).
    let row_bytes = if t.abs { 2 * ks } else { ks };
    let block = &mut scratch[..t.mr * row_bytes];
    // The VNNI kernel's unsigned operand is q + 128 (pad: 128 x zero weights).
    let offset = t.offset;
    let mut sa = [0.0f32; MR_MAX_I8];
    // The AMX tiles are configured for this call and released after it.
    #[cfg(target_arch = "x86_64")]
    // SAFETY: AMX tiles come only from the AMX table, handed out only where
    // the CPU has AMX and the OS allows it.
    let _tiles = t.amx.then(|| unsafe { super::int8_amx::TileScope::new() });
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
                    (kern.int8.quantize)(src, q, offset)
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

#[cfg(test)]
#[path = "int8_tests.rs"]
mod tests;
