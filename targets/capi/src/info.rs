//! What the library is: version, ABI version, kernel set, status names and
//! the last error message.

use crate::status::{message_ptr, ALL_STATUSES};
use core::ffi::c_char;

/// The ABI version of this header and library: bumped on every change that
/// breaks a caller built against an earlier header (a changed signature,
/// struct layout or status meaning). Compare it with `semradiff_abi_version()`.
pub const SEMRADIFF_ABI_VERSION: u32 = 1;

const VERSION: &str = concat!(env!("CARGO_PKG_VERSION"), "\0");

/// The library's version, e.g. `"0.1.0"` (a static NUL-terminated string).
#[no_mangle]
pub extern "C" fn semradiff_version() -> *const c_char {
    VERSION.as_ptr().cast()
}

/// `SEMRADIFF_ABI_VERSION` of the built library (a caller compiled against
/// another header value should refuse to run).
#[no_mangle]
pub extern "C" fn semradiff_abi_version() -> u32 {
    SEMRADIFF_ABI_VERSION
}

/// The kernel set the runtime's table chose for this CPU: `"generic"`,
/// `"avx2"`, `"avx512"`, `"avx512-vnni"`, `"amx"`, `"neon"`,
/// `"neon-dotprod"` (a static NUL-terminated string).
#[no_mangle]
pub extern "C" fn semradiff_kernels() -> *const c_char {
    use semradiff_runtime::kernels::KernelSet as K;
    let name = match semradiff_runtime::kernels::kernel_set() {
        K::Generic => c"generic",
        K::Avx2 => c"avx2",
        K::Avx512 => c"avx512",
        K::Avx512Vnni => c"avx512-vnni",
        K::Amx => c"amx",
        K::Neon => c"neon",
        K::NeonDot => c"neon-dotprod",
    };
    name.as_ptr()
}

/// The enumerator name of status value `status` (`"SEMRADIFF_ERR_CUBE"`,
/// ...); `"unknown"` for a value that is not a `semradiff_status`. A static
/// NUL-terminated string.
#[no_mangle]
pub extern "C" fn semradiff_status_name(status: u32) -> *const c_char {
    match ALL_STATUSES.iter().find(|s| **s as u32 == status) {
        Some(s) => s.name().as_ptr(),
        None => c"unknown".as_ptr(),
    }
}

/// The message of the calling thread's last failed call, naming the
/// function and what was wrong (`""` if no call has failed). Valid until
/// this thread's next call into the library. Without std there is one
/// message for the whole program (see the crate's threading notes).
#[no_mangle]
pub extern "C" fn semradiff_last_error() -> *const c_char {
    message_ptr()
}
