//! Static arenas: the caller owns the memory, the runtime carves it.
//!
//! A [`Plan`] adds up, before anything runs, exactly the bytes a configuration
//! will carve; an [`Arena`] hands out zeroed, 64-byte-aligned sub-slices of a
//! caller-provided `&mut [u8]` in the same order. Both round every carve up to
//! [`ALIGN`] bytes, so `plan.bytes() == arena.high_water()` holds exactly (the
//! tests prove it). A buffer whose start is not 64-byte aligned loses up to 63
//! leading bytes: size such buffers with [`Plan::bytes_unaligned`], or use
//! [`AlignedBuffer`] for a `static`.
//!
//! Nothing is ever freed individually: an arena lives as long as the pipeline
//! that carved it (TensorFlow Lite Micro style). Scratch that is reused between
//! calls is carved once and kept.
//!
//! Plan and carve from one description: a component lists its buffers once,
//! as calls on a [`Carver`]; run on [`Carver::arena`] the calls carve the
//! buffers, run on [`Carver::plan`] they only add up the bytes (by [`Part`],
//! for a breakdown) and hand out empty buffers. A new buffer is added in one
//! place, and the planned bytes equal the arena's high water by construction.

use crate::error::{Error, Result};
use bytemuck::Pod;

/// Alignment (bytes) of every carved buffer: one cache line, enough for any SIMD.
pub const ALIGN: usize = 64;

const fn round_up(n: usize) -> usize {
    n.div_ceil(ALIGN) * ALIGN
}

fn carve_bytes<T>(what: &'static str, len: usize) -> Result<usize> {
    len.checked_mul(core::mem::size_of::<T>())
        .and_then(|b| b.checked_add(ALIGN - 1))
        .map(|b| b / ALIGN * ALIGN)
        .ok_or(Error::CapacityExceeded { what, capacity: usize::MAX / core::mem::size_of::<T>().max(1) })
}

/// Byte count a sequence of carves needs, computed without any memory.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Plan {
    bytes: usize,
}

impl Plan {
    /// An empty plan (0 bytes).
    pub const fn new() -> Self {
        Plan { bytes: 0 }
    }

    /// Adds a carve of `len` elements of `T` (rounded up to [`ALIGN`] bytes).
    /// Saturates instead of overflowing; an absurd plan then fails at carve time.
    pub fn add<T>(&mut self, len: usize) -> &mut Self {
        let b = carve_bytes::<T>("plan", len).unwrap_or(usize::MAX);
        self.bytes = self.bytes.saturating_add(b);
        self
    }

    /// Adds another plan's bytes (e.g. a sub-component's).
    pub fn add_plan(&mut self, other: Plan) -> &mut Self {
        self.bytes = self.bytes.saturating_add(other.bytes);
        self
    }

    /// Exact bytes needed from a 64-byte-aligned buffer start.
    pub const fn bytes(&self) -> usize {
        self.bytes
    }

    /// Bytes needed when the buffer's start alignment is unknown (e.g. a `Vec<u8>`).
    pub const fn bytes_unaligned(&self) -> usize {
        self.bytes.saturating_add(ALIGN - 1)
    }
}

/// A bump allocator over a caller-provided byte buffer.
#[derive(Debug)]
pub struct Arena<'a> {
    rest: &'a mut [u8],
    capacity: usize,
    used: usize,
}

impl<'a> Arena<'a> {
    /// Wraps `buffer`; leading bytes up to the first 64-byte boundary are skipped.
    pub fn new(buffer: &'a mut [u8]) -> Self {
        let skip = buffer.as_ptr().align_offset(ALIGN).min(buffer.len());
        let (_, rest) = buffer.split_at_mut(skip);
        let capacity = rest.len();
        Arena { rest, capacity, used: 0 }
    }

    /// Carves `len` zeroed elements of `T`, 64-byte aligned.
    /// Fails with [`Error::ArenaTooSmall`] naming `what` when the arena is exhausted.
    pub fn alloc<T: Pod>(&mut self, what: &'static str, len: usize) -> Result<&'a mut [T]> {
        let bytes = carve_bytes::<T>(what, len)?;
        if bytes > self.rest.len() {
            return Err(Error::ArenaTooSmall { what, needed: self.used.saturating_add(bytes), got: self.capacity });
        }
        let rest = core::mem::take(&mut self.rest);
        let (head, tail) = rest.split_at_mut(bytes);
        self.rest = tail;
        self.used += bytes;
        head.fill(0);
        let exact = len * core::mem::size_of::<T>();
        // The head starts 64-byte aligned and T's alignment divides 64 for every
        // Pod type the runtime uses, so this cast cannot fail; report, never panic.
        bytemuck::try_cast_slice_mut(&mut head[..exact])
            .map_err(|_| Error::BadConfig { field: what, reason: "element alignment exceeds the arena alignment" })
    }

    /// Moves `value` into a carve of `size_of::<T>()` bytes (planned as
    /// `Plan::add::<T>(1)`) and returns it: for descriptors too large to be
    /// moved around on a small stack (a backbone's layer table). The value
    /// is never dropped (the arena frees nothing), so use it for plain data.
    /// Fails with [`Error::ArenaTooSmall`] like [`Arena::alloc`], and with
    /// [`Error::BadConfig`] for a type aligned beyond [`ALIGN`].
    pub fn place<T>(&mut self, what: &'static str, value: T) -> Result<&'a mut T> {
        if core::mem::align_of::<T>() > ALIGN {
            return Err(Error::BadConfig { field: what, reason: "element alignment exceeds the arena alignment" });
        }
        let size = core::mem::size_of::<T>();
        let head = self.alloc::<u8>(what, size)?;
        let ptr = if size == 0 { core::ptr::NonNull::<T>::dangling().as_ptr() } else { head.as_mut_ptr().cast::<T>() };
        // SAFETY: `head` is an exclusive carve of `size_of::<T>()` bytes that
        // starts 64-byte aligned (T's alignment divides 64, checked above), or
        // `ptr` is the dangling aligned pointer of a zero-sized T; writing the
        // value there and handing out the only reference for the arena's
        // lifetime is sound (nothing else aliases it; never dropping it is a
        // leak, which is safe).
        unsafe {
            ptr.write(value);
            Ok(&mut *ptr)
        }
    }

    /// Bytes carved so far (from the aligned start). Carves are never freed, so
    /// this is also the high-water mark.
    pub fn high_water(&self) -> usize {
        self.used
    }

    /// Bytes still available.
    pub fn remaining(&self) -> usize {
        self.rest.len()
    }

    /// Usable bytes of the buffer (after start alignment).
    pub fn capacity(&self) -> usize {
        self.capacity
    }
}

/// The purpose a buffer is planned under (a field of a plan breakdown).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// Weights and the tables that describe them.
    Weights,
    /// Index structure: coordinates, orders, kernel maps, clusters, codes, tables.
    Structure,
    /// Feature buffers.
    Features,
    /// Per-worker scratch.
    Scratch,
}

impl Part {
    /// Every part, in breakdown order.
    pub const ALL: [Part; 4] = [Part::Weights, Part::Structure, Part::Features, Part::Scratch];

    const fn index(self) -> usize {
        match self {
            Part::Weights => 0,
            Part::Structure => 1,
            Part::Features => 2,
            Part::Scratch => 3,
        }
    }
}

/// Where a description's buffers go: carved from an arena, or only counted.
#[derive(Debug)]
pub enum Carver<'c, 'a> {
    /// Carve each buffer from the arena.
    Arena(&'c mut Arena<'a>),
    /// Count each buffer's bytes (64-byte rounded, as the arena carves)
    /// under the current part; buffers come back empty.
    Plan {
        /// Bytes so far per [`Part`] (in [`Part::ALL`] order).
        parts: [Plan; 4],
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
        Carver::Plan { parts: [Plan::new(); 4], part: Part::Structure }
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

    /// The bytes counted under every part, as one plan (empty for an arena
    /// carver). Each part is a sum of 64-byte rounded carves, so the sum is exact.
    pub fn planned(&self) -> Plan {
        let mut total = Plan::new();
        for p in Part::ALL {
            total.bytes = total.bytes.saturating_add(self.bytes(p));
        }
        total
    }

    fn count(&mut self, plan: Plan) {
        if let Carver::Plan { parts, part } = self {
            parts[part.index()].add_plan(plan);
        }
    }

    /// `len` zeroed values of `T` named `what` (empty when planning); see
    /// [`Arena::alloc`].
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

    /// `T::default()` placed in the arena (see [`Arena::place`]); `None`
    /// when planning, which counts `size_of::<T>()` bytes without building
    /// the value (a large table never lands on the stack for a plan).
    pub fn place_default<T: Default>(&mut self, what: &'static str) -> Result<Option<&'a mut T>> {
        match self {
            Carver::Arena(a) => a.place(what, T::default()).map(Some),
            Carver::Plan { .. } => {
                let mut p = Plan::new();
                p.add::<T>(1);
                self.count(p);
                Ok(None)
            }
        }
    }

    /// A component with its own plan and constructor (a kernel map, a
    /// table, a sampler): `new` carves it from the arena, or, when
    /// planning, `plan` (the bytes `new` carves) is counted and the result
    /// is `None`.
    pub fn carve_with<R>(&mut self, plan: Plan, new: impl FnOnce(&mut Arena<'a>) -> Result<R>) -> Result<Option<R>> {
        match self {
            Carver::Arena(a) => new(a).map(Some),
            Carver::Plan { .. } => {
                self.count(plan);
                Ok(None)
            }
        }
    }
}

/// A 64-byte-aligned byte array for `static` arenas on boards:
/// `static mut ARENA: AlignedBuffer<{ N }> = AlignedBuffer::new();`.
#[repr(C, align(64))]
pub struct AlignedBuffer<const N: usize>(pub [u8; N]);

impl<const N: usize> AlignedBuffer<N> {
    /// A zeroed buffer.
    pub const fn new() -> Self {
        AlignedBuffer([0; N])
    }
}

impl<const N: usize> Default for AlignedBuffer<N> {
    fn default() -> Self {
        Self::new()
    }
}

const _: () = assert!(round_up(1) == ALIGN && round_up(ALIGN) == ALIGN);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn placed_values_are_planned_aligned_and_kept() {
        #[derive(Clone, Copy, PartialEq, Debug)]
        struct Table {
            rows: [(u32, Option<u16>); 100],
            tail: u8,
        }
        let t = Table { rows: [(7, Some(3)); 100], tail: 9 };
        let mut plan = Plan::new();
        plan.add::<f32>(3).add::<Table>(1).add::<()>(1);
        let mut buf = AlignedBuffer::<4096>::new();
        let mut arena = Arena::new(&mut buf.0);
        let _ = arena.alloc::<f32>("a", 3).unwrap();
        let placed = arena.place("table", t).unwrap();
        assert_eq!(*placed, t);
        assert_eq!(placed as *const Table as usize % ALIGN, 0);
        arena.place("unit", ()).unwrap();
        assert_eq!(arena.high_water(), plan.bytes());
        // Too little room is the arena's typed error.
        let mut small = AlignedBuffer::<256>::new();
        let mut arena = Arena::new(&mut small.0);
        assert!(matches!(arena.place("table", t), Err(Error::ArenaTooSmall { what: "table", .. })));
        // A type aligned beyond the arena's 64 bytes is refused, not misplaced.
        #[repr(align(128))]
        struct Wide(#[allow(dead_code)] u8);
        assert!(matches!(arena.place("wide", Wide(1)), Err(Error::BadConfig { field: "wide", .. })));
    }

    #[test]
    fn planning_counts_what_the_arena_carves() {
        #[derive(Default)]
        struct Table([u64; 32], [u64; 8]);
        let mut composite = Plan::new();
        composite.add::<u32>(5).add::<f32>(70);
        let describe = |c: &mut Carver<'_, '_>| -> Result<usize> {
            let a = c.alloc::<f32>("a", 3)?.len();
            c.part(Part::Features);
            let b = c.alloc::<u64>("b", 9)?.len();
            c.part(Part::Weights);
            let t = c.place_default::<Table>("table")?.map_or(0, |t| t.0.len() + t.1.len());
            c.part(Part::Scratch);
            let parts = c.carve_with(composite, |arena| {
                Ok(arena.alloc::<u32>("c", 5)?.len() + arena.alloc::<f32>("d", 70)?.len())
            })?;
            Ok(a + b + t + parts.unwrap_or(0))
        };
        let mut plan = Carver::plan();
        assert_eq!(describe(&mut plan).unwrap(), 0, "planning hands out nothing");
        let by_part = Part::ALL.map(|p| plan.bytes(p));
        assert_eq!(by_part, [320, 64, 128, 64 + 320]);
        assert_eq!(plan.planned().bytes(), by_part.iter().sum::<usize>());
        let mut buf = AlignedBuffer::<4096>::new();
        let mut arena = Arena::new(&mut buf.0);
        {
            let mut carve = Carver::arena(&mut arena);
            assert_eq!(describe(&mut carve).unwrap(), 3 + 9 + 40 + 5 + 70);
            assert_eq!((carve.bytes(Part::Features), carve.planned().bytes()), (0, 0));
        }
        assert_eq!(arena.high_water(), plan.planned().bytes(), "planner == high-water");
    }

    #[test]
    fn plan_equals_high_water() {
        let mut plan = Plan::new();
        plan.add::<f32>(10).add::<u8>(1).add::<[u32; 3]>(100).add::<u64>(0);
        let mut buf = AlignedBuffer::<4096>::new();
        let mut arena = Arena::new(&mut buf.0);
        let a = arena.alloc::<f32>("a", 10).unwrap();
        let b = arena.alloc::<u8>("b", 1).unwrap();
        let c = arena.alloc::<[u32; 3]>("c", 100).unwrap();
        let d = arena.alloc::<u64>("d", 0).unwrap();
        assert_eq!((a.len(), b.len(), c.len(), d.len()), (10, 1, 100, 0));
        assert_eq!(plan.bytes(), arena.high_water());
        assert_eq!(plan.bytes(), 64 + 64 + 1216);
        assert_eq!(a.as_ptr() as usize % ALIGN, 0);
        assert_eq!(c.as_ptr() as usize % ALIGN, 0);
    }

    #[test]
    fn too_small_is_typed() {
        let mut buf = AlignedBuffer::<128>::new();
        let mut arena = Arena::new(&mut buf.0);
        arena.alloc::<f32>("first", 16).unwrap();
        let err = arena.alloc::<f32>("second", 17).unwrap_err();
        assert_eq!(err, Error::ArenaTooSmall { what: "second", needed: 64 + 128, got: 128 });
        // A failed carve leaves the arena usable.
        assert_eq!(arena.alloc::<f32>("third", 16).unwrap().len(), 16);
    }

    #[test]
    fn unaligned_buffer_skips_to_boundary() {
        let mut buf = AlignedBuffer::<256>::new();
        let mut arena = Arena::new(&mut buf.0[3..]);
        assert_eq!(arena.capacity(), 256 - 64);
        let x = arena.alloc::<u32>("x", 1).unwrap();
        assert_eq!(x.as_ptr() as usize % ALIGN, 0);
        let mut plan = Plan::new();
        plan.add::<u32>(1);
        assert!(plan.bytes_unaligned() >= plan.bytes() + 63);
    }

    #[test]
    fn carved_memory_is_zeroed() {
        let mut buf = AlignedBuffer::<128>::new();
        buf.0.fill(0xAA);
        let mut arena = Arena::new(&mut buf.0);
        assert!(arena.alloc::<u32>("z", 8).unwrap().iter().all(|v| *v == 0));
    }

    #[test]
    fn overflowing_sizes_are_errors() {
        let mut buf = AlignedBuffer::<128>::new();
        let mut arena = Arena::new(&mut buf.0);
        assert!(matches!(arena.alloc::<u64>("huge", usize::MAX / 4), Err(Error::CapacityExceeded { .. })));
        let mut plan = Plan::new();
        plan.add::<u64>(usize::MAX / 4);
        assert_eq!(plan.bytes(), usize::MAX);
    }
}
