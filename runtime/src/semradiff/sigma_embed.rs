//! The sinusoidal part of the sigma embedding (spec "Stage II"); it is
//! computed inside the Stage II backbone, so it lives in
//! [`crate::ptv3::sigma_embed`] and is re-exported here.

pub use crate::ptv3::sigma_embed::sinusoidal;
