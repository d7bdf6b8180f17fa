//! Point Transformer V3 backbone (ptv3.md): configuration, checkpoint
//! names and layouts, and the arena-backed forward pass.

pub mod backbone;
mod block;
pub mod config;
mod forward;
pub mod layout;
pub mod sigma_embed;
mod slab;
pub mod timing;
mod views;
pub mod weights;
mod work;

pub use backbone::{Backbone, GridCoord, PairLoad, PlanBreakdown, Stage, Tap};
pub use config::{DecoderCpe, Head, HeadKind, Limits, Precision, Ptv3Config};
pub use timing::{Op, OpTimes};
pub use weights::{check_weights, LoadOptions, WeightReport, WeightSource};
