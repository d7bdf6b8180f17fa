//! # semradiff-runtime
//!
//! The `no_std` core of semradiff: it turns radar spherical cubes plus poses
//! into the Stage I input of Sem-RaDiff (and, in later modules, into a labelled
//! point cloud). It never allocates: every buffer is carved from a caller-owned
//! [`arena::Arena`] whose size a [`arena::Plan`] computes before anything runs.
//!
//! Data flow: `spherical cube + pose` -> [`radar::pfa::Pfa::push_frame`]
//! (top-q filter, CFAR) -> [`radar::pfa::Pfa::accumulate`] (alignment, FOV and
//! grid filter, voxelisation, non-coherent accumulation, top-M, log min-max)
//! -> voxel index `V_c` (M x 3), `I_c` (M), `I_p` (M).
//!
//! Features: `std` (default; `std::error::Error`, threads), `defmt` (logging),
//! `fft` (raw ADC front end via rustfft), `fast-math` (micromath; see [`math`]).
#![cfg_attr(not(feature = "std"), no_std)]
#![forbid(unsafe_op_in_unsafe_fn)]
#![warn(missing_docs)]

pub mod arena;
pub mod error;
pub mod kernels;
mod log;
pub mod math;
pub mod nn;
pub mod ptv3;
pub mod radar;
pub mod semradiff;
pub mod sparse;

pub use arena::{Arena, Plan};
pub use error::{Error, Result};
