//! The machine's GEMM peak as this runtime reaches it: the dispatched f32
//! and int8 GEMM kernels (`kernels::kernels()`, the table the backbone
//! runs on) on a compute-bound problem, `C (4096 x 1024) = A (4096 x 256)
//! W^T`, split into 16 row blocks of 256 over the executor's workers.
//! This is the denominator of every "fraction of peak" that `semradiff
//! profile` and the `backbone` bench print: the best throughput the
//! runtime's own tiles reach on this CPU, not a datasheet figure.
//!
//! The int8 problem is the backbone's int8 linear layer as it runs:
//! activations quantized per row at each call (included in the time),
//! int8 weights per output channel, f32 out.

use anyhow::Result;
use semradiff_runtime::kernels::{
    gemm, gemm_i8, gemm_i8_scratch_len, gemm_scratch_len, pack_nk, packed_i8_len, packed_len, quantize_weights,
    Epilogue, EpilogueI8, Executor, PackedI8, PackedMatrix, RowsF32,
};
use std::sync::Mutex;
use std::time::Instant;

/// Rows of `A` / `C` (M).
pub const PEAK_M: usize = 4096;
/// Output columns (N).
pub const PEAK_N: usize = 1024;
/// Inner dimension (K).
pub const PEAK_K: usize = 256;
/// Rows per task.
const ROWS: usize = 256;

/// Which GEMM kernels a peak is measured on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PeakKind {
    /// f32 activations, packed f32 weights.
    F32,
    /// f32 activations, packed f16 weights (widened in the tile).
    F16Weights,
    /// Activations quantized to int8 per row, int8 weights.
    Int8,
}

/// The operands of the peak problem, packed once.
pub struct PeakProblem {
    a: Vec<f32>,
    packed: Vec<f32>,
    packed_h: Vec<half::f16>,
    packed_i8: Vec<i8>,
    scales: Vec<f32>,
    /// One output block per task (`ROWS x PEAK_N`), locked by its task only.
    c: Vec<Mutex<Vec<f32>>>,
}

impl Default for PeakProblem {
    fn default() -> Self {
        Self::new()
    }
}

impl PeakProblem {
    /// Deterministic operands (values in [-0.5, 0.5)).
    pub fn new() -> Self {
        let (m, n, k) = (PEAK_M, PEAK_N, PEAK_K);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7) % 113) as f32 / 113.0 - 0.5).collect();
        let w: Vec<f32> = (0..n * k).map(|i| ((i * 11) % 97) as f32 / 97.0 - 0.5).collect();
        let mut packed = vec![0.0; packed_len(n, k)];
        pack_nk(&w, n, k, k, &mut packed);
        let mut packed_h = vec![half::f16::ZERO; packed_len(n, k)];
        pack_nk(&w, n, k, k, &mut packed_h);
        let mut packed_i8 = vec![0i8; packed_i8_len(n, k)];
        let mut scales = vec![0.0f32; n];
        // The values are finite and the sizes consistent: this cannot fail,
        // but a failure would only make the int8 peak read as 0.
        let _ = quantize_weights(&w, n, k, k, &mut packed_i8, &mut scales);
        let c = (0..m / ROWS).map(|_| Mutex::new(vec![0.0f32; ROWS * n])).collect();
        PeakProblem { a, packed, packed_h, packed_i8, scales, c }
    }

    /// FLOPs of one run (2 M N K).
    pub fn flops(&self) -> f64 {
        2.0 * (PEAK_M * PEAK_N * PEAK_K) as f64
    }

    /// One run of the whole problem on `exec` with `kind`'s kernels.
    pub fn run(&self, kind: PeakKind, exec: &dyn Executor) -> Result<()> {
        let (n, k) = (PEAK_N, PEAK_K);
        let pm = PackedMatrix { data: &self.packed, n, k };
        let ph = PackedMatrix { data: &self.packed_h, n, k };
        let pq = PackedI8 { data: &self.packed_i8, scales: &self.scales, n, k };
        let scratch: Vec<Mutex<(Vec<f32>, Vec<i8>)>> = (0..exec.workers())
            .map(|_| Mutex::new((vec![0.0f32; gemm_scratch_len(k)], vec![0i8; gemm_i8_scratch_len(k)])))
            .collect();
        let failed = Mutex::new(None);
        exec.run(self.c.len(), &|t, worker| {
            let (Ok(mut c), Some(Ok(mut s))) = (self.c[t].lock(), scratch.get(worker).map(|s| s.lock())) else {
                return;
            };
            let a = RowsF32 { m: ROWS, a: &self.a[t * ROWS * k..(t + 1) * ROWS * k], lda: k };
            let (sf, si) = &mut *s;
            let r = match kind {
                PeakKind::F32 => gemm(a, &pm, &mut c, n, Epilogue::default(), sf),
                PeakKind::F16Weights => gemm(a, &ph, &mut c, n, Epilogue::default(), sf),
                PeakKind::Int8 => gemm_i8(a, &pq, &mut c, n, EpilogueI8::default(), si),
            };
            if let (Err(e), Ok(mut f)) = (r, failed.lock()) {
                f.get_or_insert(e);
            }
        });
        match failed.into_inner().ok().flatten() {
            Some(e) => Err(anyhow::anyhow!("GEMM peak ({kind:?}): {e}")),
            None => Ok(()),
        }
    }

    /// The best throughput of `rounds` timed runs (after one warm-up), in
    /// GFLOP/s.
    pub fn peak_gflops(&self, kind: PeakKind, exec: &dyn Executor, rounds: usize) -> Result<f64> {
        self.run(kind, exec)?;
        let mut best = f64::INFINITY;
        for _ in 0..rounds.max(1) {
            let t = Instant::now();
            self.run(kind, exec)?;
            best = best.min(t.elapsed().as_secs_f64());
        }
        Ok(self.flops() / best / 1e9)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use semradiff_runtime::kernels::{Serial, ThreadPool};

    #[test]
    fn the_peak_problem_computes_the_product_on_every_executor() {
        let p = PeakProblem::new();
        // Row 300 (task 1, row 44), column 5, against a plain dot product.
        let w = |j: usize, kk: usize| ((j * PEAK_K + kk) * 11 % 97) as f32 / 97.0 - 0.5;
        let want: f32 = (0..PEAK_K).map(|kk| p.a[300 * PEAK_K + kk] * w(5, kk)).sum();
        let pool = ThreadPool::new(3).unwrap();
        for kind in [PeakKind::F32, PeakKind::F16Weights, PeakKind::Int8] {
            for exec in [&Serial as &dyn Executor, &pool] {
                p.c[1].lock().unwrap().fill(f32::NAN);
                p.run(kind, exec).unwrap();
                let got = p.c[1].lock().unwrap()[44 * PEAK_N + 5];
                let tol = if kind == PeakKind::F32 { 1e-4 } else { 0.05 };
                assert!((got - want).abs() <= tol * want.abs().max(1.0), "{kind:?}: {got} vs {want}");
            }
            assert!(p.peak_gflops(kind, &Serial, 1).unwrap() > 0.0);
        }
    }
}
