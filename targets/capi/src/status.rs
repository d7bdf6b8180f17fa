//! Status codes, the error message store, and the runtime `Error` -> status
//! mapping.
//!
//! Every call returns a [`semradiff_status`]; a failed call also leaves a
//! message (what and where, e.g. `semradiff_pipeline_push_frame: `cube` has
//! 1000 elements, expected 98304`) that [`semradiff_last_error`] returns.
//! The message lives in a fixed buffer of [`SEMRADIFF_MESSAGE_BYTES`] bytes (longer
//! text is cut at a character boundary and ends in `...`), is written with
//! `core::fmt::Write` and never allocates:
//!
//! - with `std`, one buffer per thread (a `thread_local!`), so threads that
//!   drive different handles each read their own last error;
//! - without `std`, one static buffer for the whole program, written only
//!   when no other write is in progress (an atomic flag); read it from the
//!   thread that made the failed call before making another (single-threaded
//!   use of the message; the calls themselves stay usable from several
//!   threads, see the crate docs).

use core::ffi::c_char;
use core::fmt::{self, Write};
use semradiff_runtime::Error;

/// Status of every call: `SEMRADIFF_OK` (0) or why it failed. A failed call
/// leaves a message for `semradiff_last_error`.
#[repr(u32)]
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[allow(non_camel_case_types)]
pub enum semradiff_status {
    /// Success.
    SEMRADIFF_OK = 0,
    /// A required pointer argument is NULL (the message names it).
    SEMRADIFF_ERR_NULL = 1,
    /// Arena or model storage not 64-byte aligned, a blob given to
    /// `semradiff_model_init` not 64-byte aligned, or a cube not 4-byte
    /// aligned.
    SEMRADIFF_ERR_MISALIGNED = 2,
    /// Arena or model storage shorter than needed (the message gives the
    /// bytes needed and given).
    SEMRADIFF_ERR_TOO_SMALL = 3,
    /// The model bytes were refused: truncated, corrupt, not a model, bad
    /// configuration JSON, unknown tensor names, NaN weights, shapes that do
    /// not match the configuration.
    SEMRADIFF_ERR_MODEL = 4,
    /// `semradiff_limits` invalid: `max_voxels` below the model's M or above
    /// its grid's voxel count, `threads` 0 or above 256, `max_edm_steps` 0 or
    /// above 1000.
    SEMRADIFF_ERR_LIMITS = 5,
    /// Wrong cube length, or a NaN, infinite or negative power (the message
    /// gives the flat index).
    SEMRADIFF_ERR_CUBE = 6,
    /// Non-finite translation or quaternion, quaternion norm off 1, or a
    /// timestamp that is not finite or goes back.
    SEMRADIFF_ERR_POSE = 7,
    /// Bad sampler text, `edm:N` above the pipeline's `max_edm_steps`, a
    /// precision value outside `semradiff_precision`, a precision the model
    /// cannot run in, or a string that is not UTF-8.
    SEMRADIFF_ERR_ARGUMENT = 8,
    /// `semradiff_pipeline_infer` before any frame was pushed (or after a
    /// reset).
    SEMRADIFF_ERR_NO_FRAMES = 9,
    /// A path could not be read, or the system refused a resource (worker
    /// threads).
    SEMRADIFF_ERR_IO = 10,
    /// Not in this build: without `std`, paths, copied bytes, safetensors,
    /// `threads` > 1 and blobs whose header names no runtime preset.
    SEMRADIFF_ERR_UNSUPPORTED = 11,
    /// A panic was caught at the boundary (a bug: please report it with the
    /// message).
    SEMRADIFF_ERR_INTERNAL = 12,
}

use semradiff_status as S;

/// Every status, in value order.
pub const ALL_STATUSES: [semradiff_status; 13] = [
    S::SEMRADIFF_OK,
    S::SEMRADIFF_ERR_NULL,
    S::SEMRADIFF_ERR_MISALIGNED,
    S::SEMRADIFF_ERR_TOO_SMALL,
    S::SEMRADIFF_ERR_MODEL,
    S::SEMRADIFF_ERR_LIMITS,
    S::SEMRADIFF_ERR_CUBE,
    S::SEMRADIFF_ERR_POSE,
    S::SEMRADIFF_ERR_ARGUMENT,
    S::SEMRADIFF_ERR_NO_FRAMES,
    S::SEMRADIFF_ERR_IO,
    S::SEMRADIFF_ERR_UNSUPPORTED,
    S::SEMRADIFF_ERR_INTERNAL,
];

impl semradiff_status {
    /// The enumerator's name as a NUL-terminated C string.
    pub const fn name(self) -> &'static core::ffi::CStr {
        match self {
            S::SEMRADIFF_OK => c"SEMRADIFF_OK",
            S::SEMRADIFF_ERR_NULL => c"SEMRADIFF_ERR_NULL",
            S::SEMRADIFF_ERR_MISALIGNED => c"SEMRADIFF_ERR_MISALIGNED",
            S::SEMRADIFF_ERR_TOO_SMALL => c"SEMRADIFF_ERR_TOO_SMALL",
            S::SEMRADIFF_ERR_MODEL => c"SEMRADIFF_ERR_MODEL",
            S::SEMRADIFF_ERR_LIMITS => c"SEMRADIFF_ERR_LIMITS",
            S::SEMRADIFF_ERR_CUBE => c"SEMRADIFF_ERR_CUBE",
            S::SEMRADIFF_ERR_POSE => c"SEMRADIFF_ERR_POSE",
            S::SEMRADIFF_ERR_ARGUMENT => c"SEMRADIFF_ERR_ARGUMENT",
            S::SEMRADIFF_ERR_NO_FRAMES => c"SEMRADIFF_ERR_NO_FRAMES",
            S::SEMRADIFF_ERR_IO => c"SEMRADIFF_ERR_IO",
            S::SEMRADIFF_ERR_UNSUPPORTED => c"SEMRADIFF_ERR_UNSUPPORTED",
            S::SEMRADIFF_ERR_INTERNAL => c"SEMRADIFF_ERR_INTERNAL",
        }
    }
}

/// A failed call's status; its message is already stored (see [`fail_with`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Failed(pub semradiff_status);

/// What the library's internal functions return.
pub type Outcome<T> = Result<T, Failed>;

/// Stores `args` as the calling thread's message and returns `status` as a
/// [`Failed`]; the guard around the call puts the function name in front.
pub fn fail_with(status: semradiff_status, args: fmt::Arguments<'_>) -> Failed {
    with_message(|m| {
        m.clear();
        let _ = m.write_fmt(args);
    });
    Failed(status)
}

/// `fail(status, format_args!(...))`.
macro_rules! fail {
    ($status:ident, $($arg:tt)*) => {
        $crate::status::fail_with($crate::status::semradiff_status::$status, format_args!($($arg)*))
    };
}
pub(crate) use fail;

/// The status a runtime [`Error`] maps to when nothing more specific is
/// known about the call: arena -> TOO_SMALL, configuration / capacity ->
/// LIMITS, frame shape / values -> CUBE, pose -> POSE, no frames ->
/// NO_FRAMES, weights -> MODEL. Calls that know better (a `BadValue` while
/// loading weights is MODEL, not CUBE) map those cases first.
pub fn status_of(e: &Error) -> semradiff_status {
    match e {
        Error::ArenaTooSmall { .. } => S::SEMRADIFF_ERR_TOO_SMALL,
        Error::ShapeMismatch { .. } | Error::BadValue { .. } | Error::EmptyInput { .. } => S::SEMRADIFF_ERR_CUBE,
        Error::BadPose { .. } => S::SEMRADIFF_ERR_POSE,
        Error::BadConfig { .. } | Error::CapacityExceeded { .. } => S::SEMRADIFF_ERR_LIMITS,
        Error::NoFrames => S::SEMRADIFF_ERR_NO_FRAMES,
        Error::WeightMismatch { .. } | Error::WeightRead { .. } => S::SEMRADIFF_ERR_MODEL,
        Error::OutOfRange { .. } | Error::Duplicate { .. } => S::SEMRADIFF_ERR_INTERNAL,
    }
}

/// Size of the message buffer, NUL included.
pub const SEMRADIFF_MESSAGE_BYTES: usize = 512;
const ELLIPSIS: &str = "...";

/// A NUL-terminated message in a fixed buffer (`repr(C)`: the text starts
/// at the struct's address).
#[repr(C)]
pub struct Message {
    bytes: [u8; SEMRADIFF_MESSAGE_BYTES],
    len: usize,
    truncated: bool,
}

impl Message {
    /// An empty message.
    pub const fn new() -> Self {
        Message { bytes: [0; SEMRADIFF_MESSAGE_BYTES], len: 0, truncated: false }
    }

    /// Forgets the text.
    pub fn clear(&mut self) {
        self.len = 0;
        self.truncated = false;
        self.bytes[0] = 0;
    }

    /// The text.
    pub fn as_str(&self) -> &str {
        // Only whole characters are ever copied in, so this cannot fail.
        core::str::from_utf8(self.bytes.get(..self.len).unwrap_or(&[])).unwrap_or("")
    }

    /// The NUL-terminated text.
    pub fn as_ptr(&self) -> *const c_char {
        self.bytes.as_ptr().cast()
    }
}

impl Default for Message {
    fn default() -> Self {
        Self::new()
    }
}

impl Write for Message {
    fn write_str(&mut self, s: &str) -> fmt::Result {
        if self.truncated {
            return Ok(());
        }
        let text_max = SEMRADIFF_MESSAGE_BYTES - 1; // one byte for the NUL
        if self.len + s.len() <= text_max {
            self.bytes[self.len..self.len + s.len()].copy_from_slice(s.as_bytes());
            self.len += s.len();
        } else {
            // Cut so that the ellipsis fits, at a character boundary of
            // what is kept (of the old text, or of `s`).
            self.truncated = true;
            let limit = text_max - ELLIPSIS.len();
            if self.len > limit {
                let mut keep = limit;
                while keep > 0 && self.bytes[keep] & 0xc0 == 0x80 {
                    keep -= 1;
                }
                self.len = keep;
            } else {
                let mut take = limit - self.len;
                while take > 0 && !s.is_char_boundary(take) {
                    take -= 1;
                }
                self.bytes[self.len..self.len + take].copy_from_slice(&s.as_bytes()[..take]);
                self.len += take;
            }
            self.bytes[self.len..self.len + ELLIPSIS.len()].copy_from_slice(ELLIPSIS.as_bytes());
            self.len += ELLIPSIS.len();
        }
        self.bytes[self.len] = 0;
        Ok(())
    }
}

/// Puts `call: ` in front of the stored message (the guard does this after
/// a failed call, so that inner code only says what went wrong).
pub fn prefix_message(call: &str) {
    with_message(|m| {
        let mut old = [0u8; SEMRADIFF_MESSAGE_BYTES];
        let len = m.len;
        old[..len].copy_from_slice(&m.bytes[..len]);
        let text = core::str::from_utf8(&old[..len]).unwrap_or("");
        m.clear();
        let _ = write!(m, "{call}: {text}");
    });
}

#[cfg(feature = "std")]
mod store {
    use super::Message;
    use core::cell::RefCell;

    std::thread_local! {
        static MESSAGE: RefCell<Message> = const { RefCell::new(Message::new()) };
    }

    /// Runs `f` on the calling thread's message.
    pub fn with_message<R>(f: impl FnOnce(&mut Message) -> R) -> Option<R> {
        MESSAGE.try_with(|m| m.try_borrow_mut().ok().map(|mut m| f(&mut m))).ok().flatten()
    }

    /// The calling thread's message (valid until its next call into the library).
    pub fn message_ptr() -> *const core::ffi::c_char {
        MESSAGE.try_with(|m| m.as_ptr().cast_const().cast()).unwrap_or(c"".as_ptr())
    }
}

#[cfg(not(feature = "std"))]
mod store {
    use super::Message;
    use core::cell::UnsafeCell;
    use core::sync::atomic::{AtomicBool, Ordering};

    struct Static(UnsafeCell<Message>);
    // SAFETY: every access to the cell goes through `with_message`, which
    // takes the `BUSY` flag first, so there is never more than one `&mut`;
    // `message_ptr` only hands out a raw pointer (the C caller reads it under
    // the documented single-threaded use of the message).
    unsafe impl Sync for Static {}

    static MESSAGE: Static = Static(UnsafeCell::new(Message::new()));
    static BUSY: AtomicBool = AtomicBool::new(false);

    /// Runs `f` on the one message unless another write is in progress
    /// (then the message is left as it is and `None` returned).
    pub fn with_message<R>(f: impl FnOnce(&mut Message) -> R) -> Option<R> {
        if BUSY.swap(true, Ordering::Acquire) {
            return None;
        }
        // SAFETY: `BUSY` was false and is now ours: no other reference to
        // the message exists until we clear it below.
        let r = f(unsafe { &mut *MESSAGE.0.get() });
        BUSY.store(false, Ordering::Release);
        Some(r)
    }

    /// The one message.
    pub fn message_ptr() -> *const core::ffi::c_char {
        // `as_ptr` of the buffer without forming a reference to the cell.
        MESSAGE.0.get().cast_const().cast()
    }
}

pub use store::{message_ptr, with_message};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_messages_are_cut_at_a_char_boundary_with_an_ellipsis() {
        let mut m = Message::new();
        for _ in 0..200 {
            let _ = m.write_str("é€");
        }
        let s = m.as_str().to_owned();
        assert!(s.len() < SEMRADIFF_MESSAGE_BYTES && s.ends_with("..."), "{} bytes", s.len());
        assert!(s.len() >= SEMRADIFF_MESSAGE_BYTES - 1 - 3 - 3, "uses the buffer: {}", s.len());
        assert_eq!(m.bytes[s.len()], 0, "NUL-terminated");
        let _ = m.write_str("more");
        assert_eq!(m.as_str(), s, "nothing after the cut");
        m.clear();
        let _ = write!(m, "a{}b", 1);
        assert_eq!(m.as_str(), "a1b");
    }

    #[test]
    fn a_prefix_goes_in_front() {
        let _ = fail_with(semradiff_status::SEMRADIFF_ERR_CUBE, format_args!("`cube` has {} elements", 3));
        prefix_message("semradiff_pipeline_push_frame");
        assert_eq!(
            with_message(|m| m.as_str().to_owned()).unwrap(),
            "semradiff_pipeline_push_frame: `cube` has 3 elements"
        );
    }
}
