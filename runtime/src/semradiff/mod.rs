//! Sem-RaDiff's diffusion parts (spec "Stage II"): reproducible noise, EDM /
//! consistency-model preconditioning, the sigma embedding's sinusoidal part,
//! and the samplers (one-step and multi-step consistency, EDM Heun). The
//! samplers drive any network through the [`sampler::Denoiser`] trait, so the
//! same code serves the PTv3 Stage II network and the analytic test denoisers.

pub mod model;
pub mod noise;
pub mod pipeline;
pub mod precond;
pub mod sampler;
pub mod sigma_embed;
