//! The compute core's error type.

/// Errors of the compute core: every message names the op and what was expected and found.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Shapes that do not fit the op.
    #[error("{op}: {detail}")]
    Shape {
        /// The op that rejected its inputs.
        op: &'static str,
        /// What was expected and what was found.
        detail: String,
    },
    /// An input of the wrong element type.
    #[error("{op}: expected dtype {expected:?}, found {found:?}")]
    DType {
        /// The op that rejected its inputs.
        op: &'static str,
        /// The dtype the op needs.
        expected: crate::DType,
        /// The dtype it got.
        found: crate::DType,
    },
    /// Inputs on different devices, or a device that is not available.
    #[error("{op}: {detail}")]
    Device {
        /// The op or call that failed.
        op: &'static str,
        /// What was expected and what was found.
        detail: String,
    },
    /// A wgpu failure (adapter, device, validation, mapping).
    #[error("gpu: {0}")]
    Gpu(String),
    /// A bad argument that is not a shape (e.g. K > N, M > N, a zero stride).
    #[error("{op}: {detail}")]
    Invalid {
        /// The op that rejected its arguments.
        op: &'static str,
        /// What was expected and what was found.
        detail: String,
    },
}

/// Result with the compute core's error.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// A shape error for `op`.
    pub fn shape(op: &'static str, detail: impl Into<String>) -> Self {
        Error::Shape { op, detail: detail.into() }
    }
    /// An invalid-argument error for `op`.
    pub fn invalid(op: &'static str, detail: impl Into<String>) -> Self {
        Error::Invalid { op, detail: detail.into() }
    }
}
