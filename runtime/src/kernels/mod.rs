//! Compute kernels: one f32 GEMM entry ([`gemm()`] / [`gemm_ex`]), the int8
//! GEMM ([`int8`]) and attention core ([`attn_i8`]), the softmax
//! exponentials ([`softmax`]), exact-erf GELU ([`activation`]), the
//! normalisation passes ([`norm`]) and the executor ([`parallel`]).
//!
//! Every op dispatches through the kernel table ([`table`], tract style):
//! each op family's portable kernels are always there and are the oracle;
//! the per-architecture kernels (AVX2+FMA, AVX-512F, AVX-512 VNNI, AMX on
//! x86_64; NEON, NEON dotprod on aarch64) overwrite their entries in the
//! tables of the sets that have them, and [`kernels()`] hands out the table
//! of the CPU's best set ([`cpu`] is the one probe). [`limit_isa`] caps the
//! choice for the whole process (e.g. AVX2 on an AVX-512 machine;
//! [`force_generic`] is the portable cap), to compare paths; the tools read
//! it from `SEMRADIFF_ISA`. Each op's `_on` form takes a table (tests and
//! benches pick one from [`runnable_tables`] or [`KernelSet::table`]). Every
//! tile computes each output element as one sequential
//! sum over `k` (plus bias, plus the old value when accumulating), so results
//! do not depend on where a row sits in a tile, on the tiling of the caller or
//! on the thread count.
//!
//! Weight layout: a matrix `W [n x k]` (PyTorch `[out, in]`) is packed once
//! into column panels of [`NR`] = 16 rows of `W`: `packed[(jp k + p) 16 + jj] =
//! W[jp 16 + jj][p]`, zero padded to a multiple of 16 rows ([`pack_nk`]).
//! The panels hold f32 or IEEE half ([`PanelElem`]): f16 panels take half
//! the bytes and every tile widens them exactly to f32 as it loads them, so
//! an f16 weight gives the bits of the same f32 weight (`vcvtph2ps` on
//! x86_64, `fcvtl` on aarch64, `half` on the generic tile).

pub mod activation;
pub mod attn_i8;
mod attn_i8_pack;
mod attn_i8_weight;
pub mod cpu;
pub mod gemm;
pub mod generic;
pub mod int8;
mod int8_quant;
mod int8_tile;
pub mod norm;
pub mod parallel;
pub mod prep;
pub mod softmax;
pub mod table;
mod tile;

#[cfg(target_arch = "aarch64")]
mod aarch64;
#[cfg(target_arch = "x86_64")]
mod int8_amx;
// `macro_use`: the int8 attention kernels issue `sdot` the same way.
#[cfg(target_arch = "aarch64")]
#[macro_use]
mod int8_neon;
#[cfg(target_arch = "aarch64")]
mod attn_i8_neon;
#[cfg(target_arch = "x86_64")]
mod attn_i8_x86;
#[cfg(target_arch = "x86_64")]
mod int8_x86;
#[cfg(target_arch = "x86_64")]
mod x86_64;

pub use gemm::{
    gemm, gemm_ex, gemm_ex_raw, gemm_on, gemm_scratch_len, Epilogue, MatA, Panels, Product, RowsF32, Shape,
};
pub use int8::{
    gemm_i8, gemm_i8_on, gemm_i8_quantized, gemm_i8_scratch_len, pack_weights_i8, packed_i8_len, quantize_rows,
    quantize_weights, EpilogueI8, PackedI8, RowsI8,
};
#[cfg(feature = "std")]
pub use parallel::ThreadPool;
pub use parallel::{Executor, PerWorker, Serial, SharedMut, Slots, TaskErrors};
pub use table::{
    available, available_i8, best_set, force_generic, isa, isa_i8, kernel_set, kernels, limit_isa, Isa, IsaI8,
    KernelSet, Kernels,
};
#[cfg(feature = "std")]
pub use table::{report_not_run, runnable_i8, runnable_isas, runnable_tables};

/// Panel width of packed matrices (rows of `W` per panel).
pub const NR: usize = 16;

/// Storage type of packed float weights: `f32`, or `half::f16` (IEEE
/// binary16, widened exactly to f32 where a tile loads it).
pub trait PanelElem: bytemuck::Pod + Default + Send + Sync + sealed::Sealed {
    /// Stored as IEEE half (the tiles convert on load).
    const HALF: bool;
    /// The stored value of `v` (round to nearest even for half).
    fn from_f32(v: f32) -> Self;
    /// The value as f32 (exact).
    fn to_f32(self) -> f32;
}

mod sealed {
    use super::gemm::GemmKernels;
    use super::tile::TileChooser;

    pub trait Sealed: Sized {
        /// The table's tile chooser for panels of this element type.
        #[allow(private_interfaces)]
        fn tiles(k: &GemmKernels) -> TileChooser<Self>;
    }
    impl Sealed for f32 {
        #[allow(private_interfaces)]
        fn tiles(k: &GemmKernels) -> TileChooser<f32> {
            k.f32
        }
    }
    impl Sealed for half::f16 {
        #[allow(private_interfaces)]
        fn tiles(k: &GemmKernels) -> TileChooser<half::f16> {
            k.f16
        }
    }
}

impl PanelElem for f32 {
    const HALF: bool = false;
    #[inline(always)]
    fn from_f32(v: f32) -> Self {
        v
    }
    #[inline(always)]
    fn to_f32(self) -> f32 {
        self
    }
}

impl PanelElem for half::f16 {
    const HALF: bool = true;
    #[inline(always)]
    fn from_f32(v: f32) -> Self {
        half::f16::from_f32(v)
    }
    #[inline(always)]
    fn to_f32(self) -> f32 {
        half::f16::to_f32(self)
    }
}

/// A matrix `W [n x k]` packed into [`NR`]-row panels (see the module docs)
/// of f32 or f16 elements.
#[derive(Clone, Copy, Debug)]
pub struct PackedMatrix<'a, E: PanelElem = f32> {
    /// `packed_len(n, k)` elements.
    pub data: &'a [E],
    /// Rows of `W` (output features).
    pub n: usize,
    /// Columns of `W` (input features, the reduction length).
    pub k: usize,
}

/// Elements a packed `n x k` matrix occupies.
pub const fn packed_len(n: usize, k: usize) -> usize {
    n.div_ceil(NR) * NR * k
}

/// Packs `W [n x k]` (row `j` at `w[j ldw..]`) into panels; `out` must hold
/// `packed_len(n, k)` elements (f32, or f16 rounded to nearest even). Pad
/// rows are zero.
pub fn pack_nk<E: PanelElem>(w: &[f32], n: usize, k: usize, ldw: usize, out: &mut [E]) {
    if k == 0 {
        return;
    }
    for (jp, panel) in out.chunks_exact_mut(NR * k).take(n.div_ceil(NR)).enumerate() {
        for jj in 0..NR {
            let j = jp * NR + jj;
            if j < n {
                let row = &w[j * ldw..j * ldw + k];
                for (p, &v) in row.iter().enumerate() {
                    panel[p * NR + jj] = E::from_f32(v);
                }
            } else {
                for p in 0..k {
                    panel[p * NR + jj] = E::default();
                }
            }
        }
    }
}

/// Packs the transpose of `B [k x n]` (row `p` at `b[p ldb..]`), i.e. the
/// `W = B^T` of `C = A B`, into panels; `out` holds `packed_len(n, k)`
/// elements (f32, or f16 rounded to nearest even).
pub fn pack_kn<E: PanelElem>(b: &[f32], k: usize, n: usize, ldb: usize, out: &mut [E]) {
    if k == 0 {
        return;
    }
    for (jp, panel) in out.chunks_exact_mut(NR * k).take(n.div_ceil(NR)).enumerate() {
        let j0 = jp * NR;
        let w = NR.min(n - j0);
        for p in 0..k {
            let dst = &mut panel[p * NR..p * NR + NR];
            for (d, &v) in dst[..w].iter_mut().zip(&b[p * ldb + j0..p * ldb + j0 + w]) {
                *d = E::from_f32(v);
            }
            dst[w..].fill(E::default());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn packing_layouts_agree() {
        let (n, k) = (37, 5);
        let w: std::vec::Vec<f32> = (0..n * k).map(|i| i as f32).collect();
        let mut a = vec![1.0; packed_len(n, k)];
        pack_nk(&w, n, k, k, &mut a);
        // The transpose, packed with pack_kn, gives the same panels.
        let mut t = vec![0.0; n * k];
        for j in 0..n {
            for p in 0..k {
                t[p * n + j] = w[j * k + p];
            }
        }
        let mut b = vec![1.0; packed_len(n, k)];
        pack_kn(&t, k, n, n, &mut b);
        assert_eq!(a, b);
        assert_eq!(a[(2 * k + 3) * NR + 4], w[(2 * NR + 4) * k + 3]);
        assert_eq!(a[(2 * k + 3) * NR + 15], 0.0);
    }
}
