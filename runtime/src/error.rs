//! The runtime's error type: every failure names what was wrong.

use std::fmt;

/// What went wrong in the runtime.
#[derive(Debug, Clone, PartialEq)]
pub enum RuntimeError {
    /// The IR asks for something the runtime does not build.
    Unsupported(String),
    /// The IR is inconsistent (a bug in the producer or a hand-edited file).
    InvalidIr(String),
    /// An input tensor or context has the wrong shape, or is missing.
    Input(String),
    /// A checkpoint could not be read, or does not fit this spec.
    Checkpoint(String),
    /// A file could not be read or written.
    Io(String),
}

impl fmt::Display for RuntimeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RuntimeError::Unsupported(m) => write!(f, "unsupported: {m}"),
            RuntimeError::InvalidIr(m) => write!(f, "invalid IR: {m}"),
            RuntimeError::Input(m) => write!(f, "bad input: {m}"),
            RuntimeError::Checkpoint(m) => write!(f, "checkpoint: {m}"),
            RuntimeError::Io(m) => write!(f, "{m}"),
        }
    }
}

impl std::error::Error for RuntimeError {}

impl RuntimeError {
    /// The same error with `note` after its message (what was done about it).
    pub fn noting(self, note: &str) -> Self {
        match self {
            RuntimeError::Unsupported(m) => RuntimeError::Unsupported(format!("{m}; {note}")),
            RuntimeError::InvalidIr(m) => RuntimeError::InvalidIr(format!("{m}; {note}")),
            RuntimeError::Input(m) => RuntimeError::Input(format!("{m}; {note}")),
            RuntimeError::Checkpoint(m) => RuntimeError::Checkpoint(format!("{m}; {note}")),
            RuntimeError::Io(m) => RuntimeError::Io(format!("{m}; {note}")),
        }
    }
}

/// The runtime's result type.
pub type Result<T> = std::result::Result<T, RuntimeError>;
