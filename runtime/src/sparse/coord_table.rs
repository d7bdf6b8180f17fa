//! Open-addressing hash table from a voxel coordinate to its point index,
//! carved from the arena (linear probing, load factor <= 1/2).
//!
//! Keys pack `(x, y, z)` with 16 bits each (coordinates are `< 2^16`, the
//! serialization limit). Building rejects a repeated coordinate with
//! [`Error::Duplicate`] naming the first index that repeats an earlier one.

use crate::arena::{Arena, Plan};
use crate::error::{Error, Result};

/// Returned by lookups when no point sits at the coordinate.
pub const NONE: u32 = u32::MAX;
const EMPTY: u64 = u64::MAX;
const COORD_LIMIT: u32 = 1 << 16;

/// The table: `slots` keys and values, `slots` a power of two `>= 2 max_points`.
#[derive(Debug)]
pub struct CoordTable<'a> {
    keys: &'a mut [u64],
    vals: &'a mut [u32],
    shift: u32,
    len: usize,
    max_points: usize,
}

/// Slot count for `max_points` points.
pub fn slots_for(max_points: usize) -> usize {
    max_points.saturating_mul(2).next_power_of_two().max(16)
}

#[inline]
fn pack(c: [u32; 3]) -> u64 {
    ((c[0] as u64) << 32) | ((c[1] as u64) << 16) | c[2] as u64
}

impl<'a> CoordTable<'a> {
    /// Arena bytes of a table for `max_points` points.
    pub fn plan(max_points: usize) -> Plan {
        let s = slots_for(max_points);
        let mut p = Plan::new();
        p.add::<u64>(s).add::<u32>(s);
        p
    }

    /// A table without slots (capacity 0; `build` of any point fails).
    pub fn empty() -> Self {
        CoordTable { keys: &mut [], vals: &mut [], shift: 63, len: 0, max_points: 0 }
    }

    /// Carves an empty table for up to `max_points` points.
    pub fn new(max_points: usize, arena: &mut Arena<'a>) -> Result<Self> {
        let s = slots_for(max_points);
        let keys = arena.alloc::<u64>("coord_table.keys", s)?;
        let vals = arena.alloc::<u32>("coord_table.vals", s)?;
        keys.fill(EMPTY);
        Ok(CoordTable { keys, vals, shift: 64 - s.trailing_zeros(), len: 0, max_points })
    }

    /// Points in the table.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    #[inline]
    fn slot(&self, key: u64) -> usize {
        (key.wrapping_mul(0x9e37_79b9_7f4a_7c15) >> self.shift) as usize
    }

    /// Replaces the contents with `coords` (point `i` -> value `i`).
    /// Errors: more than `max_points` points, a coordinate `>= 2^16`, or a
    /// coordinate seen before (`Duplicate` names the later index).
    pub fn build(&mut self, what: &'static str, coords: &[[u32; 3]]) -> Result<()> {
        let r = self.fill(what, coords);
        if r.is_err() {
            // No half-built table: a failed build finds nothing.
            self.keys.fill(EMPTY);
            self.len = 0;
        }
        r
    }

    fn fill(&mut self, what: &'static str, coords: &[[u32; 3]]) -> Result<()> {
        if coords.len() > self.max_points {
            return Err(Error::CapacityExceeded { what, capacity: self.max_points });
        }
        self.len = 0;
        if self.keys.is_empty() {
            return Ok(()); // `empty()`: no points
        }
        self.keys.fill(EMPTY);
        let mask = self.keys.len() - 1;
        for (i, &c) in coords.iter().enumerate() {
            let m = c[0].max(c[1]).max(c[2]);
            if m >= COORD_LIMIT {
                return Err(Error::OutOfRange { what, index: i, value: m as usize, limit: COORD_LIMIT as usize });
            }
            let key = pack(c);
            let mut s = self.slot(key);
            loop {
                let k = self.keys[s];
                if k == EMPTY {
                    self.keys[s] = key;
                    self.vals[s] = i as u32;
                    break;
                }
                if k == key {
                    return Err(Error::Duplicate { what, index: i });
                }
                s = (s + 1) & mask;
            }
        }
        self.len = coords.len();
        Ok(())
    }

    /// Index of the point at `c`, or [`NONE`].
    #[inline]
    pub fn find(&self, c: [u32; 3]) -> u32 {
        if c[0].max(c[1]).max(c[2]) >= COORD_LIMIT {
            return NONE;
        }
        if self.keys.is_empty() {
            return NONE;
        }
        let key = pack(c);
        let mask = self.keys.len() - 1;
        let mut s = self.slot(key);
        loop {
            let k = self.keys[s];
            if k == key {
                return self.vals[s];
            }
            if k == EMPTY {
                return NONE;
            }
            s = (s + 1) & mask;
        }
    }

    /// Index of the point at `c + d`, or [`NONE`] (also when `c + d` leaves
    /// the non-negative 16-bit range).
    #[inline]
    pub fn find_offset(&self, c: [u32; 3], d: [i32; 3]) -> u32 {
        let mut q = [0u32; 3];
        for a in 0..3 {
            match c[a].checked_add_signed(d[a]) {
                Some(v) => q[a] = v,
                None => return NONE,
            }
        }
        self.find(q)
    }
}

impl Default for CoordTable<'_> {
    /// [`CoordTable::empty`].
    fn default() -> Self {
        Self::empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::arena::AlignedBuffer;

    #[test]
    fn finds_what_was_inserted_and_nothing_else() {
        let coords: std::vec::Vec<[u32; 3]> = (0..500u32).map(|i| [i % 13, (i / 13) % 7, i / 91 * 3]).collect();
        let mut buf = vec![0u8; CoordTable::plan(600).bytes_unaligned()];
        let mut arena = Arena::new(&mut buf);
        let mut t = CoordTable::new(600, &mut arena).unwrap();
        assert_eq!(CoordTable::plan(600).bytes(), arena.high_water());
        t.build("c", &coords).unwrap();
        assert_eq!(t.len(), 500);
        for (i, &c) in coords.iter().enumerate() {
            assert_eq!(t.find(c), i as u32);
        }
        assert_eq!(t.find([13, 0, 0]), NONE);
        assert_eq!(t.find_offset([0, 0, 0], [-1, 0, 0]), NONE);
        assert_eq!(t.find_offset([0, 0, 0], [1, 0, 0]), 1);
        assert_eq!(t.find([70_000, 0, 0]), NONE);
    }

    #[test]
    fn duplicates_and_limits_are_errors() {
        let mut buf = AlignedBuffer::<4096>::new();
        let mut arena = Arena::new(&mut buf.0);
        let mut t = CoordTable::new(8, &mut arena).unwrap();
        let e = t.build("grid_coord", &[[1, 2, 3], [4, 5, 6], [7, 8, 9], [4, 5, 6], [1, 2, 3]]);
        assert_eq!(e, Err(Error::Duplicate { what: "grid_coord", index: 3 }));
        let e = t.build("grid_coord", &[[0, 0, 0]; 9]);
        assert_eq!(e, Err(Error::CapacityExceeded { what: "grid_coord", capacity: 8 }));
        let e = t.build("grid_coord", &[[0, 0, 0], [0, 1 << 16, 0]]);
        assert!(matches!(e, Err(Error::OutOfRange { index: 1, .. })));
        // Rebuilding after an error works.
        t.build("grid_coord", &[[5, 5, 5]]).unwrap();
        assert_eq!(t.find([5, 5, 5]), 0);
        assert_eq!(t.find([1, 2, 3]), NONE);
    }
}
