//! The wrapper every `extern "C"` function runs its body in.
//!
//! [`run`] turns the body's [`Outcome`] into a status and, on failure, puts
//! the C function's name in front of the message. With `std` it also
//! catches any panic (`catch_unwind`) and reports it as
//! `SEMRADIFF_ERR_INTERNAL` with the panic's text, so no unwinding ever
//! crosses the C boundary. Without `std` the body is simply called: the
//! library's paths check every input before using it (no indexing or
//! arithmetic that can fail on caller data), so they do not panic by
//! construction, and a panic that happened anyway (a bug) stops in the
//! crate's `#[panic_handler]`.

use crate::status::{prefix_message, semradiff_status, Outcome};

/// Runs `body` for the C function `call`: `Ok` -> `SEMRADIFF_OK`, `Err` ->
/// its status with the message prefixed by `call`; a panic (std) ->
/// `SEMRADIFF_ERR_INTERNAL`.
pub fn run(call: &str, body: impl FnOnce() -> Outcome<()>) -> semradiff_status {
    match catch(body) {
        Ok(()) => semradiff_status::SEMRADIFF_OK,
        Err(failed) => {
            prefix_message(call);
            failed.0
        }
    }
}

#[cfg(feature = "std")]
fn catch(body: impl FnOnce() -> Outcome<()>) -> Outcome<()> {
    // The library's state after a panic is whatever the panicking call left
    // (the handle may be mid-update); the status tells the caller to stop
    // using it. Nothing is shared between handles, so others are unaffected.
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(body)) {
        Ok(outcome) => outcome,
        Err(payload) => {
            let text = payload
                .downcast_ref::<&str>()
                .copied()
                .or_else(|| payload.downcast_ref::<std::string::String>().map(|s| s.as_str()))
                .unwrap_or("(no message)");
            Err(crate::status::fail_with(
                semradiff_status::SEMRADIFF_ERR_INTERNAL,
                format_args!("internal error (a panic, please report it): {text}"),
            ))
        }
    }
}

#[cfg(not(feature = "std"))]
fn catch(body: impl FnOnce() -> Outcome<()>) -> Outcome<()> {
    body()
}
