//! Plan and carve from one description (the weights' single-walk pattern,
//! applied to work buffers): a constructor lists its buffers once, as calls
//! on a [`Carver`]; run on [`Carver::arena`] the calls carve the buffers,
//! run on [`Carver::plan`] they only add up the bytes, by [`Part`]. So a new
//! buffer is added in one place and the planner cannot disagree with the
//! arena's high-water mark.

use crate::arena::{Arena, Plan};
use crate::error::Result;
use crate::sparse::coord_table::CoordTable;
use crate::sparse::kernel_map::KernelMap;
use bytemuck::Pod;

/// The purpose a buffer is planned under (a field of a plan breakdown).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// Level structure: coordinates, orders, kernel maps, clusters, codes, tables.
    Structure,
    /// Feature buffers.
    Features,
    /// Per-worker scratch.
    Scratch,
}

impl Part {
    const fn index(self) -> usize {
        match self {
            Part::Structure => 0,
            Part::Features => 1,
            Part::Scratch => 2,
        }
    }
}

/// Where a description's buffers go: into an arena, or only counted.
pub enum Carver<'c, 'a> {
    /// Carve each buffer from the arena.
    Arena(&'c mut Arena<'a>),
    /// Count each buffer's bytes (64-byte rounded, as the arena carves)
    /// under the current part; buffers come back empty.
    Plan {
        /// Bytes so far per [`Part`] (structure, features, scratch).
        parts: [Plan; 3],
        /// The part the next buffers count under.
        part: Part,
    },
}

impl<'c, 'a> Carver<'c, 'a> {
    /// Carves from `arena`.
    pub fn arena(arena: &'c mut Arena<'a>) -> Self {
        Carver::Arena(arena)
    }

    /// Counts only, starting under [`Part::Structure`].
    pub const fn plan() -> Self {
        Carver::Plan { parts: [Plan::new(), Plan::new(), Plan::new()], part: Part::Structure }
    }

    /// The following buffers belong to `p` (for the planner's breakdown).
    pub fn part(&mut self, p: Part) {
        if let Carver::Plan { part, .. } = self {
            *part = p;
        }
    }

    /// Bytes counted under `p` (0 for an arena carver).
    pub fn bytes(&self, p: Part) -> usize {
        match self {
            Carver::Plan { parts, .. } => parts[p.index()].bytes(),
            Carver::Arena(_) => 0,
        }
    }

    /// Bytes counted under every part (0 for an arena carver).
    pub fn total(&self) -> usize {
        self.bytes(Part::Structure) + self.bytes(Part::Features) + self.bytes(Part::Scratch)
    }

    fn count(&mut self, plan: Plan) {
        if let Carver::Plan { parts, part } = self {
            parts[part.index()].add_plan(plan);
        }
    }

    /// `len` values of `T` named `what` (empty when planning).
    pub fn alloc<T: Pod>(&mut self, what: &'static str, len: usize) -> Result<&'a mut [T]> {
        match self {
            Carver::Arena(a) => a.alloc::<T>(what, len),
            Carver::Plan { .. } => {
                let mut p = Plan::new();
                p.add::<T>(len);
                self.count(p);
                Ok(&mut [])
            }
        }
    }

    /// A kernel map for `cap` points, kernel `k` (`None` when planning).
    pub fn kernel_map(&mut self, cap: usize, k: usize) -> Result<Option<KernelMap<'a>>> {
        match self {
            Carver::Arena(a) => KernelMap::new(cap, k, a).map(Some),
            Carver::Plan { .. } => {
                self.count(KernelMap::plan(cap, k));
                Ok(None)
            }
        }
    }

    /// A coordinate table for `cap` points (an empty one when planning).
    pub fn coord_table(&mut self, cap: usize) -> Result<CoordTable<'a>> {
        match self {
            Carver::Arena(a) => CoordTable::new(cap, a),
            Carver::Plan { .. } => {
                self.count(CoordTable::plan(cap));
                Ok(CoordTable::empty())
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn planning_counts_what_the_arena_carves() {
        let mut buf = crate::arena::AlignedBuffer::<4096>::new();
        let mut arena = Arena::new(&mut buf.0);
        let describe = |c: &mut Carver<'_, '_>| -> Result<usize> {
            let a = c.alloc::<f32>("a", 3)?.len();
            c.part(Part::Features);
            let b = c.alloc::<u64>("b", 9)?.len();
            c.part(Part::Scratch);
            let k = c.kernel_map(5, 3)?.is_some();
            let _table = c.coord_table(4)?;
            Ok(a + b + usize::from(k))
        };
        let mut plan = Carver::plan();
        assert_eq!(describe(&mut plan).unwrap(), 0, "planning hands out nothing");
        assert_eq!((plan.bytes(Part::Structure), plan.bytes(Part::Features)), (64, 128));
        assert_eq!(plan.bytes(Part::Scratch), KernelMap::plan(5, 3).bytes() + CoordTable::plan(4).bytes());
        let total = plan.total();
        assert_eq!(
            total,
            [Part::Structure, Part::Features, Part::Scratch].iter().map(|&p| plan.bytes(p)).sum::<usize>()
        );
        {
            let mut carve = Carver::arena(&mut arena);
            assert_eq!(describe(&mut carve).unwrap(), 3 + 9 + 1);
            assert_eq!(carve.bytes(Part::Features), 0);
        }
        assert_eq!(arena.high_water(), total, "planner == high-water");
    }
}
