//! The f32 GEMM tile ABI: what the driver ([`super::gemm`]) hands a tile
//! kernel ([`Tile`]), a family of tiles for one shape ([`Tiles`]) and the
//! shape class a caller asks for ([`Shape`]).
//!
//! A leaf module: the driver and every architecture's tile file
//! (`generic.rs`, `x86_64.rs`, `aarch64.rs`) depend on it, not on each other.

/// Tile family: `Tall` for the usual many-rows products, `Short` for
/// products with few rows (`m <= 16`) and many columns (attention's `V^T S^T`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shape {
    /// Default tiles.
    Tall,
    /// Few rows, wide output.
    Short,
}

/// Raw arguments of one tile call: rows `[0, mr)` of the packed `A` block
/// times `NP` panels (elements `E`) starting at `bp`, writing `nc` columns of `C`.
pub(crate) struct Tile<E = f32> {
    pub k: usize,
    /// A at the tile's first row; element `(i, p)` at `ap + i a_rs + p a_cs`
    /// (a packed `[k][MR]` block has `a_rs = 1`, `a_cs = MR`).
    pub ap: *const f32,
    /// Distance between rows of A (read by the in-place tiles only).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub a_rs: usize,
    /// Distance between reduction steps of A.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub a_cs: usize,
    /// Gathered A rows (`ap` is then the storage base), or null.
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub a_idx: *const u32,
    /// First weight panel.
    pub bp: *const E,
    /// Distance between reduction steps in a panel.
    pub brow: usize,
    /// Distance between panels (read by multi-panel tiles only).
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub bpanel: usize,
    /// C at the tile's top-left element (the storage base when `c_idx` is set).
    pub c: *mut f32,
    pub ldc: usize,
    /// Scattered C rows, or null.
    pub c_idx: *const u32,
    /// Valid rows (`<= MR`).
    pub mr: usize,
    /// Valid columns (`<= NP * NR`).
    pub nc: usize,
    /// Bias at the tile's first column, or null.
    pub bias: *const f32,
    /// Per-row scale of the tile's rows, or null.
    pub row_scale: *const f32,
    pub accumulate: bool,
}

/// A tile kernel. Safety: every pointer in `Tile` covers what it describes.
pub(crate) type TileFn<E> = unsafe fn(&Tile<E>);

impl<E> Tile<E> {
    /// Start of output row `i < mr`.
    ///
    /// # Safety
    /// `i < mr`; the tile's C description is valid.
    #[inline(always)]
    pub(crate) unsafe fn c_row(&self, i: usize) -> *mut f32 {
        // SAFETY: the driver built c / c_idx for rows < mr.
        unsafe {
            let r = if self.c_idx.is_null() { i } else { *self.c_idx.add(i) as usize };
            self.c.add(r * self.ldc)
        }
    }

    /// Start of A row `i` (rows past `mr` repeat the last valid row).
    ///
    /// # Safety
    /// `mr >= 1`; the tile's A description is valid.
    #[inline(always)]
    #[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
    pub(crate) unsafe fn a_row(&self, i: usize) -> *const f32 {
        let i = i.min(self.mr.max(1) - 1);
        // SAFETY: the driver built ap / a_idx for rows < mr.
        unsafe {
            let r = if self.a_idx.is_null() { i } else { *self.a_idx.add(i) as usize };
            self.ap.add(r * self.a_rs)
        }
    }
}

/// A tile family on one instruction set: row tile, panels per wide call,
/// wide tile, one-panel tile.
pub(crate) struct Tiles<E> {
    /// Rows per tile call.
    pub mr: usize,
    /// Panels (of 16 columns) per call of `wide`.
    pub np: usize,
    /// The `mr x 16 np` tile.
    pub wide: TileFn<E>,
    /// The `mr x 16` tile (the last panels).
    pub one: TileFn<E>,
    /// The tiles read A in place (any strides); otherwise A is packed first.
    pub direct: bool,
}

/// A table entry: the tile family for a product with `n` output columns
/// of `shape`, with gathered A rows (`gather`) or a transposed A (`trans`).
/// Depends only on the shapes, never on the thread count.
pub(crate) type TileChooser<E> = fn(shape: Shape, n: usize, gather: bool, trans: bool) -> Tiles<E>;
