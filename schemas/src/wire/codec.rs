//! MessagePack encoding with named fields (maps, not positional arrays), so
//! peers in other languages decode plain maps.

use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::messages::error::{ErrorCode, ErrorReply};
use crate::wire::strict::{self, StrictError};
use crate::PROTOCOL_VERSION;

/// Every reply is `{"ok": <reply>}` or `{"error": {"code", "message"}}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reply<T> {
    Ok(T),
    Error(ErrorReply),
}

impl<T> Reply<T> {
    pub fn into_result(self) -> Result<T, ErrorReply> {
        match self {
            Reply::Ok(t) => Ok(t),
            Reply::Error(e) => Err(e),
        }
    }
}

impl<T> From<Result<T, ErrorReply>> for Reply<T> {
    fn from(r: Result<T, ErrorReply>) -> Self {
        match r {
            Ok(t) => Reply::Ok(t),
            Err(e) => Reply::Error(e),
        }
    }
}

/// Encoding or decoding failed.
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    #[error("cannot encode message: {0}")]
    Encode(#[from] rmp_serde::encode::Error),
    #[error("malformed message: {0}")]
    Decode(#[from] rmp_serde::decode::Error),
    #[error("protocol version mismatch: peer speaks {got}, this side speaks {want}")]
    VersionMismatch { got: u64, want: u32 },
    #[error("malformed message: no protocol_version (an unsigned integer) in a map")]
    NoVersion,
    /// A request that is not what PROTOCOL.md writes (see [`crate::wire::strict`]).
    #[error("malformed message: {0}")]
    Strict(StrictError),
    /// The peer answered with a typed error.
    #[error("peer replied with error {0}")]
    Remote(ErrorReply),
}

impl CodecError {
    /// The error reply a server sends back for this failure.
    pub fn to_reply(&self) -> ErrorReply {
        let code = match self {
            CodecError::VersionMismatch { .. } => ErrorCode::VersionMismatch,
            CodecError::Remote(e) => e.code,
            CodecError::Encode(_) => ErrorCode::Internal,
            CodecError::Strict(StrictError::UnknownDType(_)) => ErrorCode::InvalidShape,
            CodecError::Strict(StrictError::TooManyValues) => ErrorCode::TooLarge,
            CodecError::Decode(_) | CodecError::NoVersion | CodecError::Strict(_) => {
                ErrorCode::Malformed
            }
        };
        ErrorReply::new(code, self.to_string())
    }
}

/// Encodes any message as MessagePack with named fields.
pub fn encode<T: Serialize>(msg: &T) -> Result<Vec<u8>, CodecError> {
    Ok(rmp_serde::to_vec_named(msg)?)
}

/// Encodes a reply envelope.
pub fn encode_reply<T: Serialize>(reply: &Reply<T>) -> Result<Vec<u8>, CodecError> {
    encode(reply)
}

/// Decodes any message without a version check (replies, golden files).
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, CodecError> {
    Ok(rmp_serde::from_slice(bytes)?)
}

/// Decodes a request, checking `protocol_version` first so that a peer of
/// another version gets [`CodecError::VersionMismatch`] even when the rest
/// of its message has another layout; then strictly, as the document
/// writes messages ([`crate::wire::strict`]).
pub fn decode_request<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, CodecError> {
    let message = strict::Message::parse(bytes).map_err(CodecError::Strict)?;
    // Any unsigned integer: every value but ours is a version mismatch.
    let version = message
        .field("protocol_version")
        .and_then(|v| v.as_u64())
        .ok_or(CodecError::NoVersion)?;
    if version != PROTOCOL_VERSION as u64 {
        return Err(CodecError::VersionMismatch {
            got: version,
            want: PROTOCOL_VERSION,
        });
    }
    message.decode().map_err(CodecError::Strict)
}

/// Decodes a reply envelope into the payload or the peer's typed error.
pub fn decode_reply<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, CodecError> {
    let reply: Reply<T> = decode(bytes)?;
    reply.into_result().map_err(CodecError::Remote)
}
