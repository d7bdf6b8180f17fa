//! Kernel maps: for every point and every offset of a `k x k x k`
//! submanifold kernel, the index of the neighbour (or [`NONE`]).
//!
//! Offset `o = (i k + j) k + l` (row-major over the spconv weight axes
//! k0, k1, k2) is the displacement `(i - c, j - c, l - c)` with `c = k / 2`,
//! axis k0 <-> grid column 0 (ptv3.md, "SubMConv3d convention").

use super::coord_table::CoordTable;
pub use super::coord_table::NONE;
use super::serialize::{sort_by_code, Keyed};
use crate::arena::{Arena, Plan};
use crate::error::{Error, Result};
use crate::kernels::{Executor, SharedMut};

/// Largest kernel size a map or a convolution accepts.
pub const MAX_KERNEL: usize = 9;

/// `k` must be odd (a centred kernel) and `1..=MAX_KERNEL`.
pub(crate) fn check_kernel(k: usize) -> Result<()> {
    if k == 0 || k.is_multiple_of(2) || k > MAX_KERNEL {
        return Err(Error::BadConfig { field: "kernel size", reason: "must be odd and 1..=MAX_KERNEL" });
    }
    Ok(())
}

/// Where a convolution finds the neighbours of its output points.
///
/// # Safety
/// `preferred_order`, when `Some`, must be a permutation of `0..points()`:
/// convolutions give each listed point's output row to one task.
pub unsafe trait Neighbors: Sync {
    /// Kernel size `k`.
    fn kernel(&self) -> usize;
    /// Points (rows) of the level.
    fn points(&self) -> usize;
    /// Fills `out[o]` (`k^3` entries) with the neighbour of point `i` at
    /// offset `o`, or [`NONE`].
    fn fill(&self, i: usize, out: &mut [u32]);
    /// Fills the rows of several points (`out[r k^3 ..]` for `points[r]`);
    /// providers may exploit the order the points come in.
    fn fill_chunk(&self, points: &[u32], out: &mut [u32]) {
        let k3 = self.kernel().pow(3);
        for (&i, row) in points.iter().zip(out.chunks_exact_mut(k3)) {
            self.fill(i as usize, row);
        }
    }
    /// A processing order of the points that `fill_chunk` likes (`None`:
    /// index order).
    fn preferred_order(&self) -> Option<&[u32]> {
        None
    }
}

/// The 48-bit lexicographic key of a voxel (x major, z minor).
#[inline]
pub fn lex_key(c: [u32; 3]) -> u64 {
    ((c[0] as u64) << 32) | ((c[1] as u64) << 16) | c[2] as u64
}

/// Neighbours found by merging sorted key lists: for each `(dx, dy)` of the
/// kernel, the points of a lexicographically sorted run look their column
/// `(x + dx, y + dy)` up with one pointer that only moves forward.
#[derive(Clone, Copy, Debug)]
pub struct LexNeighbors<'t> {
    coords: &'t [[u32; 3]],
    lex: &'t [u32],
    keys: &'t [u64],
    k: usize,
}

impl<'t> LexNeighbors<'t> {
    /// From [`lex_sort`]'s output for `coords`; checks that `lex` is a
    /// permutation with ascending `keys` (O(n), no memory).
    pub fn new(coords: &'t [[u32; 3]], lex: &'t [u32], keys: &'t [u64], k: usize) -> Result<Self> {
        check_kernel(k)?;
        let n = coords.len();
        let sorted = keys.len() == n && lex.len() == n && keys.windows(2).all(|w| w[0] < w[1]);
        let consistent =
            sorted && lex.iter().zip(keys).all(|(&i, &kk)| (i as usize) < n && lex_key(coords[i as usize]) == kk);
        // Strictly ascending keys of distinct points, each matching its
        // point, make `lex` injective, hence a permutation.
        if !consistent {
            return Err(Error::BadConfig { field: "lex order", reason: "not the sorted order of the points" });
        }
        Ok(LexNeighbors { coords, lex, keys, k })
    }
}

/// Sorts `coords` lexicographically: `lex[r]` = point of rank `r`, `keys[r]`
/// its [`lex_key`]. `a` and `b` are sort scratch (`coords.len()` each).
pub fn lex_sort(
    coords: &[[u32; 3]],
    keys: &mut [u64],
    lex: &mut [u32],
    a: &mut [Keyed],
    b: &mut [Keyed],
) -> Result<()> {
    let n = coords.len();
    if keys.len() < n || lex.len() < n {
        return Err(Error::ShapeMismatch { what: "lex_sort", expected: n, got: keys.len().min(lex.len()) });
    }
    let (keys, lex) = (&mut keys[..n], &mut lex[..n]);
    for (kk, &c) in keys.iter_mut().zip(coords) {
        *kk = lex_key(c);
    }
    sort_by_code(keys, 48, a, b, lex)?;
    for (kk, &i) in keys.iter_mut().zip(lex.iter()) {
        *kk = lex_key(coords[i as usize]);
    }
    Ok(())
}

// SAFETY: `lex` is a permutation (built by `lex_sort`, checked in `LexNeighbors::new`).
unsafe impl Neighbors for LexNeighbors<'_> {
    fn kernel(&self) -> usize {
        self.k
    }
    fn points(&self) -> usize {
        self.coords.len()
    }
    fn fill(&self, i: usize, out: &mut [u32]) {
        self.fill_chunk(&[i as u32], out);
    }
    fn preferred_order(&self) -> Option<&[u32]> {
        Some(self.lex)
    }
    fn fill_chunk(&self, points: &[u32], out: &mut [u32]) {
        let k = self.k;
        let (k3, h) = (k * k * k, (k / 2) as i64);
        let rows = &mut out[..points.len() * k3];
        rows.fill(NONE);
        let keys = self.keys;
        for dx in -h..=h {
            for dy in -h..=h {
                let base = ((dx + h) as usize * k + (dy + h) as usize) * k;
                // Invariant: j == first index with keys[j] >= lo (of the last point).
                let mut j: Option<usize> = None;
                for (r, &i) in points.iter().enumerate() {
                    let c = self.coords[i as usize];
                    let (x, y, z) = (c[0] as i64 + dx, c[1] as i64 + dy, c[2] as i64);
                    if !(0..1 << 16).contains(&x) || !(0..1 << 16).contains(&y) {
                        continue;
                    }
                    let lo = lex_key([x as u32, y as u32, (z - h).max(0) as u32]);
                    let hi = lex_key([x as u32, y as u32, (z + h).min(0xffff) as u32]);
                    let start = match j {
                        // Sorted input moves forward a little: step.
                        Some(jj) if jj == 0 || keys[jj - 1] < lo => {
                            let mut jj = jj;
                            let mut steps = 0;
                            while jj < keys.len() && keys[jj] < lo && steps < 32 {
                                jj += 1;
                                steps += 1;
                            }
                            if jj < keys.len() && keys[jj] < lo {
                                jj + keys[jj..].partition_point(|&kj| kj < lo)
                            } else {
                                jj
                            }
                        }
                        // First point, or the target moved back: search.
                        _ => keys.partition_point(|&kj| kj < lo),
                    };
                    j = Some(start);
                    let mut t = start;
                    while t < keys.len() && keys[t] <= hi {
                        let dz = (keys[t] & 0xffff) as i64 - z;
                        rows[r * k3 + base + (dz + h) as usize] = self.lex[t];
                        t += 1;
                    }
                }
            }
        }
    }
}

/// Displacement of offset `o` of a size-`k` kernel.
#[inline]
pub fn offset_delta(o: usize, k: usize) -> [i32; 3] {
    let c = (k / 2) as i32;
    [(o / (k * k)) as i32 - c, ((o / k) % k) as i32 - c, (o % k) as i32 - c]
}

/// Neighbours looked up in a [`CoordTable`] on demand (no storage).
#[derive(Clone, Copy, Debug)]
pub struct TableNeighbors<'t> {
    /// The level's table.
    pub table: &'t CoordTable<'t>,
    /// The level's coordinates.
    pub coords: &'t [[u32; 3]],
    /// Kernel size.
    pub k: usize,
}

// SAFETY: no preferred order.
unsafe impl Neighbors for TableNeighbors<'_> {
    fn kernel(&self) -> usize {
        self.k
    }
    fn points(&self) -> usize {
        self.coords.len()
    }
    fn fill(&self, i: usize, out: &mut [u32]) {
        let c = self.coords[i];
        let k3 = self.k * self.k * self.k;
        let center = k3 / 2;
        for (o, slot) in out.iter_mut().enumerate().take(k3) {
            *slot = if o == center { i as u32 } else { self.table.find_offset(c, offset_delta(o, self.k)) };
        }
    }
}

/// A stored kernel map `[points][k^3]` (u32), built once per level.
#[derive(Debug)]
pub struct KernelMap<'a> {
    nbr: &'a mut [u32],
    k: usize,
    n: usize,
    capacity: usize,
}

impl Default for KernelMap<'_> {
    /// A k3 map of capacity 0 (what a working set without buffers holds).
    fn default() -> Self {
        KernelMap { nbr: &mut [], k: 3, n: 0, capacity: 0 }
    }
}

/// Points per build task.
const BUILD_ROWS: usize = 256;
/// Points per build task in a provider's preferred order (stack rows).
const BUILD_CHUNK: usize = 128;

impl<'a> KernelMap<'a> {
    /// Arena bytes for up to `max_points` points and kernel `k`.
    pub fn plan(max_points: usize, k: usize) -> Plan {
        let mut p = Plan::new();
        p.add::<u32>(max_points.saturating_mul(k * k * k));
        p
    }

    /// Carves an empty map (`k` odd, `1..=`[`MAX_KERNEL`]).
    pub fn new(max_points: usize, k: usize, arena: &mut Arena<'a>) -> Result<Self> {
        check_kernel(k)?;
        let nbr = arena.alloc::<u32>("kernel_map", max_points.saturating_mul(k * k * k))?;
        Ok(KernelMap { nbr, k, n: 0, capacity: max_points })
    }

    /// Fills the map for `coords` (whose table is `table`), in parallel.
    pub fn build(&mut self, coords: &[[u32; 3]], table: &CoordTable<'_>, exec: &dyn Executor) -> Result<()> {
        if table.len() != coords.len() {
            return Err(Error::BadConfig { field: "kernel_map", reason: "the table was not built from these points" });
        }
        let src = TableNeighbors { table, coords, k: self.k };
        self.build_from(&src, exec)
    }

    /// Fills the map from any neighbour provider (points visited in its
    /// preferred order), in parallel.
    pub fn build_from(&mut self, src: &dyn Neighbors, exec: &dyn Executor) -> Result<()> {
        let n = src.points();
        if n > self.capacity {
            return Err(Error::CapacityExceeded { what: "kernel_map", capacity: self.capacity });
        }
        if src.kernel() != self.k {
            return Err(Error::BadConfig { field: "kernel_map", reason: "kernel size differs" });
        }
        let k3 = self.k * self.k * self.k;
        if let Some(order) = src.preferred_order() {
            let out = SharedMut::new(&mut self.nbr[..n * k3]);
            exec.run(n.div_ceil(BUILD_CHUNK), &|t, _| {
                let r0 = t * BUILD_CHUNK;
                let pts = &order[r0..(r0 + BUILD_CHUNK).min(n)];
                let mut rows = [NONE; 27 * BUILD_CHUNK];
                let rows = &mut rows[..if k3 <= 27 { pts.len() * k3 } else { 0 }];
                if rows.is_empty() {
                    for &i in pts {
                        // SAFETY: each point's row is written by the task holding it.
                        src.fill(i as usize, unsafe { out.part(i as usize * k3, k3) });
                    }
                    return;
                }
                src.fill_chunk(pts, rows);
                for (&i, row) in pts.iter().zip(rows.chunks_exact(k3)) {
                    // SAFETY: `order` is a permutation, so row i belongs to this task.
                    unsafe { out.part(i as usize * k3, k3) }.copy_from_slice(row);
                }
            });
            return self.finish(n);
        }
        let out = SharedMut::new(&mut self.nbr[..n * k3]);
        exec.run(n.div_ceil(BUILD_ROWS), &|t, _| {
            let r0 = t * BUILD_ROWS;
            let r1 = (r0 + BUILD_ROWS).min(n);
            // SAFETY: task t alone writes rows r0..r1.
            let rows = unsafe { out.part(r0 * k3, (r1 - r0) * k3) };
            for (i, row) in (r0..r1).zip(rows.chunks_exact_mut(k3)) {
                src.fill(i, row);
            }
        });
        self.finish(n)
    }

    /// Accepts a filled map of `n` points once every entry is a point
    /// (`< n`) or [`NONE`]: a [`Neighbors`] source built from other points
    /// is an error here, not an out-of-bounds read in a convolution.
    fn finish(&mut self, n: usize) -> Result<()> {
        let k3 = self.k * self.k * self.k;
        if let Some(at) = self.nbr[..n * k3].iter().position(|&j| j != NONE && j as usize >= n) {
            self.n = 0;
            return Err(Error::OutOfRange {
                what: "kernel_map",
                index: at / k3,
                value: self.nbr[at] as usize,
                limit: n,
            });
        }
        self.n = n;
        Ok(())
    }

    /// Neighbours of point `i` (`k^3` entries).
    pub fn row(&self, i: usize) -> &[u32] {
        let k3 = self.k * self.k * self.k;
        &self.nbr[i * k3..(i + 1) * k3]
    }
}

// SAFETY: no preferred order.
unsafe impl Neighbors for KernelMap<'_> {
    fn kernel(&self) -> usize {
        self.k
    }
    fn points(&self) -> usize {
        self.n
    }
    fn fill(&self, i: usize, out: &mut [u32]) {
        let r = self.row(i);
        out[..r.len()].copy_from_slice(r);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::Serial;

    #[test]
    fn offsets_follow_the_spconv_axes() {
        assert_eq!(offset_delta(0, 3), [-1, -1, -1]);
        assert_eq!(offset_delta(13, 3), [0, 0, 0]);
        // W[:, 2, 1, 1, :] (o = 21) reads the input at p + (1, 0, 0).
        assert_eq!(offset_delta((2 * 3 + 1) * 3 + 1, 3), [1, 0, 0]);
        assert_eq!(offset_delta(124, 5), [2, 2, 2]);
    }

    #[test]
    fn sorted_merge_equals_hash_lookups() {
        let mut seed = 99u64;
        let mut rnd = |m: u32| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed % m as u64) as u32
        };
        let mut coords: std::vec::Vec<[u32; 3]> = std::vec::Vec::new();
        let mut seen = std::collections::HashSet::new();
        while coords.len() < 900 {
            // Dense blobs, edges at 0 and near 2^16.
            let c = match rnd(3) {
                0 => [rnd(9), rnd(8), rnd(7)],
                1 => [65_530 + rnd(6), rnd(5), 65_531 + rnd(5)],
                _ => [rnd(40), 100 + rnd(30), rnd(64)],
            };
            if seen.insert(c) {
                coords.push(c);
            }
        }
        let n = coords.len();
        let mut buf = vec![0u8; CoordTable::plan(n).bytes() + 64];
        let mut arena = Arena::new(&mut buf);
        let mut t = CoordTable::new(n, &mut arena).unwrap();
        t.build("c", &coords).unwrap();
        let (mut keys, mut lex) = (vec![0u64; n], vec![0u32; n]);
        let (mut a, mut b) = (vec![Keyed::default(); n], vec![Keyed::default(); n]);
        lex_sort(&coords, &mut keys, &mut lex, &mut a, &mut b).unwrap();
        for k in [1usize, 3, 5] {
            let k3 = k * k * k;
            let hash = TableNeighbors { table: &t, coords: &coords, k };
            let merge = LexNeighbors::new(&coords, &lex, &keys, k).unwrap();
            // Chunks in the preferred (sorted) order, and single points in index order.
            for chunk in lex.chunks(37) {
                let mut rows = vec![0u32; chunk.len() * k3];
                merge.fill_chunk(chunk, &mut rows);
                for (&i, row) in chunk.iter().zip(rows.chunks(k3)) {
                    let mut want = vec![0u32; k3];
                    hash.fill(i as usize, &mut want);
                    assert_eq!(row, &want[..], "k {k} point {i}");
                }
            }
            let mut one = vec![0u32; k3];
            let mut want = vec![0u32; k3];
            for i in (0..n).rev().step_by(7) {
                merge.fill(i, &mut one);
                hash.fill(i, &mut want);
                assert_eq!(one, want);
            }
        }
        assert!(LexNeighbors::new(&coords, &lex[..n - 1], &keys, 3).is_err());
    }

    #[test]
    fn stored_map_equals_lookups() {
        let coords: std::vec::Vec<[u32; 3]> = (0..300u32).map(|i| [i % 7, (i / 7) % 6, i / 42]).collect();
        let mut buf = vec![0u8; (CoordTable::plan(300).bytes() + KernelMap::plan(300, 3).bytes()) + 64];
        let mut arena = Arena::new(&mut buf);
        let mut t = CoordTable::new(300, &mut arena).unwrap();
        t.build("c", &coords).unwrap();
        let mut m = KernelMap::new(300, 3, &mut arena).unwrap();
        m.build(&coords, &t, &Serial).unwrap();
        for (i, c) in coords.iter().enumerate() {
            for o in 0..27 {
                let d = offset_delta(o, 3);
                let want = coords
                    .iter()
                    .position(|q| (0..3).all(|a| q[a] as i32 == c[a] as i32 + d[a]))
                    .map_or(NONE, |p| p as u32);
                assert_eq!(m.row(i)[o], want);
            }
        }
    }

    #[test]
    fn bad_kernels_and_mismatched_tables_are_errors() {
        let coords: std::vec::Vec<[u32; 3]> = (0..300u32).map(|i| [i % 7, (i / 7) % 6, i / 42]).collect();
        let mut buf = vec![0u8; (CoordTable::plan(300).bytes() + KernelMap::plan(300, 3).bytes()) + 64];
        let mut arena = Arena::new(&mut buf);
        for k in [0, 2, 4, MAX_KERNEL + 2] {
            let r = KernelMap::new(10, k, &mut arena).map(|_| ());
            assert!(matches!(r, Err(Error::BadConfig { field: "kernel size", .. })), "k {k}: {r:?}");
            let r = LexNeighbors::new(&[], &[], &[], k).map(|_| ());
            assert!(matches!(r, Err(Error::BadConfig { field: "kernel size", .. })), "k {k}: {r:?}");
        }
        let mut t = CoordTable::new(300, &mut arena).unwrap();
        let mut m = KernelMap::new(300, 3, &mut arena).unwrap();
        t.build("c", &coords).unwrap();
        // A table of 300 points with the first 100 of them.
        let r = m.build(&coords[..100], &t, &Serial);
        assert!(matches!(r, Err(Error::BadConfig { field: "kernel_map", .. })), "{r:?}");
        // A neighbour source pointing past the points is refused after the fill.
        let src = TableNeighbors { table: &t, coords: &coords[..100], k: 3 };
        let r = m.build_from(&src, &Serial);
        assert!(matches!(r, Err(Error::OutOfRange { what: "kernel_map", limit: 100, .. })), "{r:?}");
        // A failed table build leaves nothing behind to be found.
        let mut dup = coords.clone();
        dup[200] = dup[3];
        assert!(matches!(t.build("c", &dup), Err(Error::Duplicate { index: 200, .. })));
        assert_eq!((t.len(), t.find(coords[3]), t.find(coords[299])), (0, NONE, NONE));
    }
}
