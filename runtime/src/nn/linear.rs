//! Linear layers `y = x W^T + b` (W `[out, in]`, PyTorch layout) over many
//! rows, split into fixed row chunks (one task each) on an executor.
//!
//! A layer's weights are packed f32, packed f16 (widened by the f32 GEMM
//! tiles) or packed int8 with per-output-channel
//! scales ([`Weights`]); [`gemm_any`] runs the matching GEMM. The int8 GEMM
//! quantizes every row of `A` on the fly (per row, into the caller's i8
//! scratch), sums in i32 and dequantizes in an f32 epilogue
//! (`kernels::int8`); its rows depend only on themselves, so chunking and
//! thread count never change the bits in either precision.

use crate::error::{Error, Result};
use crate::kernels::{
    gemm, gemm_i8, gemm_i8_scratch_len, gemm_scratch_len, Epilogue, EpilogueI8, Executor, PackedI8, PackedMatrix,
    PerWorker, RowsF32, SharedMut,
};

/// Rows per task of the row-parallel helpers.
pub const ROWS: usize = 96;

/// A packed weight matrix `W [n x k]` in any weight precision.
#[derive(Clone, Copy, Debug)]
pub enum Weights<'a> {
    /// Packed f32 (`kernels::pack_nk`).
    F32(PackedMatrix<'a>),
    /// Packed IEEE half (`kernels::pack_nk`), widened by the f32 GEMM's tiles.
    F16(PackedMatrix<'a, half::f16>),
    /// Packed int8 with one f32 scale per output column (`kernels::pack_weights_i8`).
    I8(PackedI8<'a>),
}

impl Weights<'_> {
    /// Output columns (rows of `W`).
    pub fn n(&self) -> usize {
        match self {
            Weights::F32(w) => w.n,
            Weights::F16(w) => w.n,
            Weights::I8(w) => w.n,
        }
    }
    /// Reduction length (columns of `W`).
    pub fn k(&self) -> usize {
        match self {
            Weights::F32(w) => w.k,
            Weights::F16(w) => w.k,
            Weights::I8(w) => w.k,
        }
    }
    /// Whether this is the int8 form.
    pub fn is_i8(&self) -> bool {
        matches!(self, Weights::I8(_))
    }
}

/// One task's scratch for [`gemm_any`]: f32 and f16 weights use `f32s`
/// ([`gemm_scratch_len`]`(k)` floats), int8 weights `i8s`
/// ([`gemm_i8_scratch_len`]`(k)` bytes); the other may be empty.
#[derive(Debug)]
pub struct GemmScratch<'s> {
    /// f32 scratch (the f32 / f16 GEMM's packed rows of `A`).
    pub f32s: &'s mut [f32],
    /// i8 scratch (the int8 GEMM's quantized rows of `A`).
    pub i8s: &'s mut [i8],
}

/// `C [m x n] (=|+=) A [m x k] W^T + bias` of `layer` (`W [n x k]`, bias
/// `n` floats) on the GEMM of its weights' precision: `a` holds the `m`
/// rows (row `i` at `i a.lda`), `c` row `i` at `i ldc`; `accumulate` adds
/// to `C` instead of overwriting it.
pub fn gemm_any(
    a: RowsF32<'_>,
    layer: &Linear<'_>,
    c: &mut [f32],
    ldc: usize,
    accumulate: bool,
    scratch: &mut GemmScratch<'_>,
) -> Result<()> {
    let bias = layer.bias;
    let (fs, is) = (&mut *scratch.f32s, &mut *scratch.i8s);
    match &layer.w {
        Weights::F32(p) => gemm(a, p, c, ldc, Epilogue { bias, accumulate, c_rows: None, row_scale: None }, fs),
        Weights::F16(p) => gemm(a, p, c, ldc, Epilogue { bias, accumulate, c_rows: None, row_scale: None }, fs),
        Weights::I8(p) => gemm_i8(a, p, c, ldc, EpilogueI8 { bias, accumulate }, is),
    }
}

/// A packed linear layer.
#[derive(Clone, Copy, Debug)]
pub struct Linear<'a> {
    /// Packed `W [out x in]`.
    pub w: Weights<'a>,
    /// `out` floats, or none.
    pub bias: Option<&'a [f32]>,
}

impl Linear<'_> {
    /// Input features.
    pub fn inputs(&self) -> usize {
        self.w.k()
    }
    /// Output features.
    pub fn outputs(&self) -> usize {
        self.w.n()
    }
}

/// Per-worker scratch of a row-parallel layer: f32 scratch for f32 / f16
/// weights and i8 scratch for int8 weights, each `stride()` elements per
/// worker (the sizes each layer's `*_scratch_len` / `*_scratch_i8_len`
/// give; the unused one may be empty).
#[derive(Clone, Copy)]
pub struct Scratch<'s, 'a> {
    /// f32 scratch per worker.
    pub f32s: &'s PerWorker<'a, f32>,
    /// i8 scratch per worker.
    pub i8s: &'s PerWorker<'a, i8>,
}

/// Runs `f(r0, m, worker)` for every chunk `r0 .. r0 + m` of `chunk` rows out
/// of `rows`, one task per chunk; returns the error of the first failing
/// chunk (the same for any thread count).
pub fn par_rows(
    exec: &dyn Executor,
    rows: usize,
    chunk: usize,
    f: &(dyn Fn(usize, usize, usize) -> Result<()> + Sync),
) -> Result<()> {
    let chunk = chunk.max(1);
    let errors = crate::kernels::TaskErrors::new();
    exec.run(rows.div_ceil(chunk), &|t, worker| {
        let r0 = t * chunk;
        if let Err(e) = f(r0, chunk.min(rows - r0), worker) {
            errors.report(t, e);
        }
    });
    errors.into_result()
}

/// Per-worker scratch floats of [`linear_rows`] for `inputs` features.
pub const fn scratch_len(inputs: usize) -> usize {
    gemm_scratch_len(inputs)
}

/// Per-worker scratch bytes of [`linear_rows`] with int8 weights.
pub const fn scratch_i8_len(inputs: usize) -> usize {
    gemm_i8_scratch_len(inputs)
}

/// `y[rows x out] (=|+=) x[rows x in] W^T + b` over all `rows`, in parallel.
/// `scratch.i8s` is used (and checked) only for int8 weights.
pub fn linear_rows(
    exec: &dyn Executor,
    x: &[f32],
    rows: usize,
    layer: &Linear<'_>,
    y: &mut [f32],
    accumulate: bool,
    scratch: Scratch<'_, '_>,
) -> Result<()> {
    let Scratch { f32s: scratch, i8s: iscratch } = scratch;
    let (k, n) = (layer.inputs(), layer.outputs());
    let i8_short = layer.w.is_i8() && iscratch.stride() < scratch_i8_len(k);
    if x.len() < rows * k || y.len() < rows * n || scratch.stride() < scratch_len(k) || i8_short {
        return Err(Error::ShapeMismatch { what: "linear", expected: rows * k, got: x.len() });
    }
    let out = SharedMut::new(&mut y[..rows * n]);
    let (scratch, iscratch) = (scratch.slots(), iscratch.slots());
    par_rows(exec, rows, ROWS, &|r0, m, worker| {
        // SAFETY: this task alone writes rows r0..r0+m; the worker's scratch
        // slots are used by this task only.
        let (c, s, is) = unsafe { (out.part(r0 * n, m * n), scratch.slot(worker), iscratch.slot(worker)) };
        gemm_any(
            RowsF32 { m, a: &x[r0 * k..(r0 + m) * k], lda: k },
            layer,
            c,
            n,
            accumulate,
            &mut GemmScratch { f32s: s, i8s: is },
        )
    })
}
