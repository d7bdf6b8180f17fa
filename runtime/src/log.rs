//! Logging shim: `defmt` when the feature is on, nothing otherwise.

/// Debug-level log line (defmt on embedded targets; compiled out elsewhere).
macro_rules! debug {
    ($($arg:tt)*) => {{
        #[cfg(feature = "defmt")]
        defmt::debug!($($arg)*);
    }};
}
pub(crate) use debug;
