//! The typed error reply every operation may answer with.

use serde::{Deserialize, Serialize};

/// Machine-readable error class. Encoded as its snake_case name.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ErrorCode {
    /// The request's `protocol_version` is not the server's.
    VersionMismatch,
    /// The bytes are not a MessagePack map of the expected message.
    Malformed,
    /// No such task on this server.
    UnknownTask,
    /// No such session (never opened, closed, or expired).
    UnknownSession,
    /// An array has the wrong shape or dtype.
    InvalidShape,
    /// A value is out of its allowed range: NaN or infinite actions, zero envs, a bad seed list.
    InvalidValue,
    /// Opening the session would exceed the server's cap on live envs.
    TooManyEnvs,
    /// The request exceeds the server's size limit.
    TooLarge,
    /// A request that needs a prior step was sent out of order (step before reset).
    BadState,
    /// The server failed in a way that is not the client's fault.
    Internal,
    /// Policy service: no elite matches (an empty or out-of-range cell, an empty archive).
    UnknownElite,
    /// The server does not implement this operation (a foreign server
    /// without server-side rollouts): use the step-by-step operations.
    Unsupported,
}

impl ErrorCode {
    pub fn as_str(self) -> &'static str {
        match self {
            ErrorCode::VersionMismatch => "version_mismatch",
            ErrorCode::Malformed => "malformed",
            ErrorCode::UnknownTask => "unknown_task",
            ErrorCode::UnknownSession => "unknown_session",
            ErrorCode::InvalidShape => "invalid_shape",
            ErrorCode::InvalidValue => "invalid_value",
            ErrorCode::TooManyEnvs => "too_many_envs",
            ErrorCode::TooLarge => "too_large",
            ErrorCode::BadState => "bad_state",
            ErrorCode::Internal => "internal",
            ErrorCode::UnknownElite => "unknown_elite",
            ErrorCode::Unsupported => "unsupported",
        }
    }
}

impl std::fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An error reply: a code to branch on and a message for people.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[error("{code}: {message}")]
pub struct ErrorReply {
    pub code: ErrorCode,
    pub message: String,
}

impl ErrorReply {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ErrorReply {
            code,
            message: message.into(),
        }
    }
}
