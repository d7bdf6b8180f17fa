//! One description of a component's work buffers for both planning and
//! carving (the weights' single-walk pattern): a component writes one
//! `carve` function that takes every buffer from a [`Carve`]; run on a
//! [`Planner`] it only counts the bytes (the exact [`Plan`]), run on an
//! [`Arena`] it carves them. A new buffer is added in one place, and the
//! planned bytes equal the arena's high water by construction.

use crate::arena::{Arena, Plan};
use crate::error::Result;
use bytemuck::Pod;

/// A source of work buffers: counted ([`Planner`]) or carved ([`Arena`]).
pub(crate) trait Carve<'a> {
    /// `len` elements of `T` named `what` (the planner returns an empty slice).
    fn take<T: Pod>(&mut self, what: &'static str, len: usize) -> Result<&'a mut [T]>;
}

/// Counts the buffers a `carve` function takes.
#[derive(Default)]
pub(crate) struct Planner(pub(crate) Plan);

impl<'a> Carve<'a> for Planner {
    fn take<T: Pod>(&mut self, _what: &'static str, len: usize) -> Result<&'a mut [T]> {
        self.0.add::<T>(len);
        Ok(&mut [])
    }
}

impl<'a> Carve<'a> for Arena<'a> {
    fn take<T: Pod>(&mut self, what: &'static str, len: usize) -> Result<&'a mut [T]> {
        self.alloc(what, len)
    }
}
