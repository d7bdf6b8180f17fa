//! # semradiff C ABI (`libsemradiff.a`, `libsemradiff.so`, `semradiff.h`)
//!
//! Radar cubes and poses in, labelled 3D points out, from C or C++, with
//! the same bits as the Rust `Pipeline`. The header `include/semradiff.h`
//! is generated from this crate by cbindgen (`tests/header.rs` fails when
//! the committed one differs; `SEMRADIFF_BLESS=1` rewrites it).
//!
//! ## Call sequence
//!
//! ```text
//! semradiff_model_open_path("tiny-int8.srb", &model)        // or _open_bytes, _init (caller storage)
//! semradiff_model_default_limits(model, &limits)            // adjust threads, max_edm_steps, precision
//! semradiff_pipeline_arena_bytes(model, &limits, &bytes)
//! arena = aligned_alloc(64, bytes)
//! semradiff_pipeline_create(model, &limits, arena, bytes, &pipe)
//! semradiff_model_close(model)                              // the weights are in the arena now
//! for each frame:
//!     semradiff_pipeline_push_frame(pipe, cube, R*E*A, &pose)
//!     semradiff_pipeline_infer(pipe, seed, "cd", &stats)    // NULL sampler = the model's default
//!     semradiff_pipeline_points(pipe, &points, &count)      // valid until the next push
//! semradiff_pipeline_destroy(pipe); free(arena)
//! ```
//!
//! Every function returns a `semradiff_status` (the `void` ones accept
//! NULL and cannot fail); a failed call leaves a message for
//! `semradiff_last_error` that names the function and what and where, as
//! the runtime's `Error` does.
//!
//! ## Threading contract
//!
//! - Handles are independent: calls on *different* pipelines or models may
//!   run concurrently on different threads.
//! - One pipeline handle is used by one thread at a time: push, infer,
//!   reset, points and frames on the same handle must not overlap (lock
//!   around them if threads share it). A handle may move between threads.
//! - A model may be read by several threads at once (`semradiff_pipeline_*`
//!   creation, the `semradiff_model_*` queries), but not while it is being
//!   closed.
//! - `semradiff_version`, `semradiff_abi_version`, `semradiff_kernels`,
//!   `semradiff_status_name`: any thread, any time.
//! - The error message is per thread with `std`. Without `std` there is one
//!   message for the program: read it on the thread that failed before
//!   another call anywhere fails (single-threaded use of the message).
//! - With `std` and `limits.threads > 1`, the pipeline owns `threads - 1`
//!   worker threads for its lifetime; push and infer run on them and on the
//!   calling thread, with the same bits as one thread.
//!
//! ## no_std
//!
//! Without the `std` feature the crate is `#![no_std]` and builds as a
//! static library for `thumbv7em-none-eabihf` and `aarch64-unknown-none`:
//! models in caller storage only (`semradiff_model_init`), blobs whose header
//! names a runtime preset (configured by that preset, the firmware's rule,
//! `semradiff_quant::blob::preset_of`), one thread, no clock (times 0). A
//! `#[panic_handler]` parks the core; the call paths check every input
//! before use, so none of them panics on bad input by construction.
//!
//! ## Files
//!
//! - [`status`]: the status enum, the message store, `Error` -> status;
//! - [`guard`]: the wrapper every `extern "C"` function runs in (panics);
//! - [`types`]: the `#[repr(C)]` structs;
//! - [`info`]: version, ABI version, kernels, status names, last error;
//! - [`model`]: opening and querying models;
//! - [`pipeline`]: the arena, push, infer, points.
// Without `std` the crate is `no_std` on bare-metal targets (`target_os =
// "none"`). On a hosted target the same no_std code paths build and their
// unit tests run (`--no-default-features`), linked against the platform's
// std: the test harness needs it, and a hosted staticlib / cdylib needs
// its unwinding runtime.
#![cfg_attr(all(not(feature = "std"), not(test), target_os = "none"), no_std)]
#![warn(missing_docs)]
#![allow(non_camel_case_types)]

pub mod guard;
pub mod info;
pub mod model;
pub mod pipeline;
pub mod status;
pub mod types;

#[cfg(all(test, not(feature = "std")))]
mod nostd_tests;

pub use info::*;
pub use model::*;
pub use pipeline::*;
pub use status::semradiff_status;
pub use types::*;

/// Without std there is no unwinding: a panic (a bug; the call paths do not
/// panic on bad input) parks the core.
#[cfg(all(not(feature = "std"), not(test), target_os = "none"))]
#[panic_handler]
fn park(_: &core::panic::PanicInfo<'_>) -> ! {
    loop {
        core::hint::spin_loop();
    }
}
