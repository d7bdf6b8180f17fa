//! The runtime's one error type. Every failure says what and where.

use core::fmt;

/// Result alias used across the runtime.
pub type Result<T> = core::result::Result<T, Error>;

/// What is wrong with a floating-point input value.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum BadValue {
    /// Not a number.
    NaN,
    /// Positive or negative infinity.
    Infinite,
    /// Below zero where only non-negative values are allowed (e.g. power).
    Negative,
}

/// A typed runtime error. `what` fields name the input or buffer concerned.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Error {
    /// The caller's arena cannot hold what the plan needs.
    ArenaTooSmall {
        /// Buffer being carved when the arena ran out.
        what: &'static str,
        /// Bytes the whole plan needs (from the aligned start of the buffer).
        needed: usize,
        /// Bytes the arena offers (from the aligned start of the buffer).
        got: usize,
    },
    /// An input slice has the wrong length.
    ShapeMismatch {
        /// Which input.
        what: &'static str,
        /// Expected element count.
        expected: usize,
        /// Element count given.
        got: usize,
    },
    /// An input holds NaN, infinity or a negative value where it must not.
    BadValue {
        /// Which input.
        what: &'static str,
        /// Flat element index of the first offending value.
        index: usize,
        /// What is wrong with it.
        kind: BadValue,
    },
    /// A pose is unusable (non-finite, non-unit quaternion beyond tolerance...).
    BadPose {
        /// Why.
        reason: &'static str,
    },
    /// A configuration value is out of range or inconsistent.
    BadConfig {
        /// The offending field.
        field: &'static str,
        /// Why.
        reason: &'static str,
    },
    /// An index-like input value is outside its valid range.
    OutOfRange {
        /// Which input.
        what: &'static str,
        /// Position of the offending element in the input.
        index: usize,
        /// The offending value.
        value: usize,
        /// Exclusive upper bound.
        limit: usize,
    },
    /// An input that must hold distinct entries holds one twice.
    Duplicate {
        /// Which input.
        what: &'static str,
        /// Position of the second occurrence.
        index: usize,
    },
    /// An operation needs at least one frame and none was pushed.
    NoFrames,
    /// A fixed capacity (planned from the configuration) would be exceeded.
    CapacityExceeded {
        /// Which buffer.
        what: &'static str,
        /// Its capacity in elements.
        capacity: usize,
    },
    /// An input that must hold at least one element is empty.
    EmptyInput {
        /// Which input.
        what: &'static str,
    },
    /// Model weights do not match the configuration. The counts say how many
    /// tensors are missing, unexpected, of the wrong shape, or of a conv
    /// layout that cannot be told apart; `ptv3::weights::WeightReport`
    /// lists every offending name and shape.
    WeightMismatch {
        /// Expected tensors the source does not hold.
        missing: usize,
        /// Tensors under the prefix the configuration does not use.
        extra: usize,
        /// Tensors whose shape is neither accepted layout.
        misshaped: usize,
        /// Conv weights whose shape fits both spconv layouts.
        ambiguous: usize,
        /// Tensors holding NaN or infinity (when values were scanned).
        non_finite: usize,
    },
    /// A weight source could not deliver a tensor it listed.
    WeightRead {
        /// Why (from the source).
        reason: &'static str,
    },
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Error::ArenaTooSmall { what, needed, got } => {
                write!(f, "arena too small while carving `{what}`: needs {needed} bytes, got {got}")
            }
            Error::ShapeMismatch { what, expected, got } => {
                write!(f, "`{what}` has {got} elements, expected {expected}")
            }
            Error::BadValue { what, index, kind } => {
                let k = match kind {
                    BadValue::NaN => "NaN",
                    BadValue::Infinite => "an infinite value",
                    BadValue::Negative => "a negative value",
                };
                write!(f, "`{what}` holds {k} at flat index {index}")
            }
            Error::BadPose { reason } => write!(f, "bad pose: {reason}"),
            Error::BadConfig { field, reason } => write!(f, "bad configuration `{field}`: {reason}"),
            Error::OutOfRange { what, index, value, limit } => {
                write!(f, "`{what}`[{index}] = {value} is out of range (must be < {limit})")
            }
            Error::Duplicate { what, index } => write!(f, "`{what}`[{index}] repeats an earlier entry"),
            Error::NoFrames => write!(f, "no frame has been pushed yet"),
            Error::CapacityExceeded { what, capacity } => {
                write!(f, "`{what}` would exceed its planned capacity of {capacity}")
            }
            Error::EmptyInput { what } => write!(f, "`{what}` is empty"),
            Error::WeightMismatch { missing, extra, misshaped, ambiguous, non_finite } => write!(
                f,
                "weights do not match the configuration: {missing} missing, {extra} unexpected, \
                 {misshaped} mis-shaped, {ambiguous} of ambiguous conv layout, {non_finite} non-finite \
                 (see the weight report)"
            ),
            Error::WeightRead { reason } => write!(f, "weight source failed: {reason}"),
        }
    }
}

#[cfg(feature = "std")]
impl std::error::Error for Error {}

/// Checks that `values` are finite and non-negative; the error names the first
/// offending flat index. `-0.0` counts as zero.
pub fn check_non_negative(what: &'static str, values: &[f32]) -> Result<()> {
    match values.iter().position(|v| !(*v >= 0.0 && v.is_finite())) {
        None => Ok(()),
        Some(index) => Err(Error::BadValue { what, index, kind: classify(values[index]) }),
    }
}

/// Checks that `values` are finite; the error names the first offending index.
pub fn check_finite(what: &'static str, values: &[f32]) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(index) => Err(Error::BadValue { what, index, kind: classify(values[index]) }),
    }
}

fn classify(v: f32) -> BadValue {
    if v.is_nan() {
        BadValue::NaN
    } else if v.is_infinite() {
        BadValue::Infinite
    } else {
        BadValue::Negative
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checks_name_first_bad_index() {
        assert_eq!(check_non_negative("cube", &[0.0, -0.0, 1.0]), Ok(()));
        assert_eq!(
            check_non_negative("cube", &[0.0, 1.0, -2.0, f32::NAN]),
            Err(Error::BadValue { what: "cube", index: 2, kind: BadValue::Negative })
        );
        assert_eq!(
            check_finite("x", &[0.0, f32::INFINITY]),
            Err(Error::BadValue { what: "x", index: 1, kind: BadValue::Infinite })
        );
        assert_eq!(check_finite("x", &[f32::NAN]), Err(Error::BadValue { what: "x", index: 0, kind: BadValue::NaN }));
    }
}
