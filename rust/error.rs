//! The one error type of the kernels. Every variant names the argument at fault, so the
//! bindings can pass the message through unchanged.

use std::fmt;

#[derive(Debug, Clone, PartialEq)]
pub enum KernelError {
    /// Two buffers that must match element for element do not.
    LengthMismatch {
        name: &'static str,
        len: usize,
        other: &'static str,
        other_len: usize,
    },
    /// A scalar argument is outside its domain.
    InvalidScalar {
        name: &'static str,
        value: f64,
        expected: &'static str,
    },
    /// A Kronecker factor, its root, or a layer's place in the buffer is unusable.
    InvalidFactor { name: &'static str, reason: String },
    /// The segment boundaries of a buffer do not describe it.
    InvalidSegments { reason: String },
    /// A Fisher (squared-gradient) entry is NaN, infinite or negative.
    InvalidEntry {
        name: &'static str,
        index: usize,
        value: f32,
    },
    /// One row of a batched call (an ensemble member) is at fault.
    InRow { row: usize, error: Box<KernelError> },
}

impl KernelError {
    /// This error, as that of row `row` of a batched call.
    #[must_use]
    pub fn in_row(self, row: usize) -> Self {
        Self::InRow {
            row,
            error: Box::new(self),
        }
    }
}

impl fmt::Display for KernelError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::LengthMismatch {
                name,
                len,
                other,
                other_len,
            } => write!(
                f,
                "{name} has {len} elements but {other} has {other_len}; they must match"
            ),
            Self::InvalidScalar {
                name,
                value,
                expected,
            } => write!(f, "{name} must be {expected}, got {value}"),
            Self::InvalidFactor { name, reason } => write!(f, "{name} {reason}"),
            Self::InvalidSegments { reason } => write!(f, "segments {reason}"),
            Self::InRow { row, error } => write!(f, "row {row}: {error}"),
            Self::InvalidEntry { name, index, value } => {
                // Spelled as Python spells it, so both paths give one message.
                let value = if value.is_nan() {
                    "nan".to_owned()
                } else {
                    value.to_string()
                };
                write!(
                    f,
                    "{name} must be finite and non-negative, got {value} at flat index {index}"
                )
            }
        }
    }
}

impl std::error::Error for KernelError {}
