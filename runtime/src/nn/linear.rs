//! Linear layers `y = x W^T + b` (W `[out, in]`, PyTorch layout) over many
//! rows, split into fixed row chunks (one task each) on an executor.

use crate::error::{Error, Result};
use crate::kernels::{gemm, gemm_scratch_len, Epilogue, Executor, PackedMatrix, PerWorker, SharedMut};

/// Rows per task of the row-parallel helpers.
pub const ROWS: usize = 96;

/// A packed linear layer.
#[derive(Clone, Copy, Debug)]
pub struct Linear<'a> {
    /// Packed `W [out x in]`.
    pub w: PackedMatrix<'a>,
    /// `out` floats, or none.
    pub bias: Option<&'a [f32]>,
}

impl Linear<'_> {
    /// Input features.
    pub fn inputs(&self) -> usize {
        self.w.k
    }
    /// Output features.
    pub fn outputs(&self) -> usize {
        self.w.n
    }
}

/// Runs `f(r0, m, worker)` for every chunk `r0 .. r0 + m` of `chunk` rows out
/// of `rows`, one task per chunk; returns an error if any task failed.
pub fn par_rows(
    exec: &dyn Executor,
    rows: usize,
    chunk: usize,
    f: &(dyn Fn(usize, usize, usize) -> Result<()> + Sync),
) -> Result<()> {
    let chunk = chunk.max(1);
    let failed = core::sync::atomic::AtomicBool::new(false);
    exec.run(rows.div_ceil(chunk), &|t, worker| {
        let r0 = t * chunk;
        if f(r0, chunk.min(rows - r0), worker).is_err() {
            failed.store(true, core::sync::atomic::Ordering::Relaxed);
        }
    });
    if failed.into_inner() {
        return Err(Error::ShapeMismatch { what: "row task", expected: rows, got: 0 });
    }
    Ok(())
}

/// Per-worker scratch floats of [`linear_rows`] for `inputs` features.
pub const fn scratch_len(inputs: usize) -> usize {
    gemm_scratch_len(inputs)
}

/// `y[rows x out] (=|+=) x[rows x in] W^T + b` over all `rows`, in parallel.
pub fn linear_rows(
    exec: &dyn Executor,
    x: &[f32],
    rows: usize,
    layer: &Linear<'_>,
    y: &mut [f32],
    accumulate: bool,
    scratch: &PerWorker<'_, f32>,
) -> Result<()> {
    let (k, n) = (layer.inputs(), layer.outputs());
    if x.len() < rows * k || y.len() < rows * n || scratch.stride() < scratch_len(k) {
        return Err(Error::ShapeMismatch { what: "linear", expected: rows * k, got: x.len() });
    }
    let out = SharedMut::new(&mut y[..rows * n]);
    par_rows(exec, rows, ROWS, &|r0, m, worker| {
        // SAFETY: this task alone writes rows r0..r0+m; the worker's scratch
        // slot is used by this task only.
        let (c, s) = unsafe { (out.part(r0 * n, m * n), scratch.slot(worker)) };
        let epi = Epilogue { bias: layer.bias, accumulate, c_rows: None, row_scale: None };
        gemm(m, &x[r0 * k..(r0 + m) * k], k, &layer.w, c, n, epi, s)
    })
}
