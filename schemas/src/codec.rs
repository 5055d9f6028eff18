//! MessagePack encoding with named fields (maps, not positional arrays), so
//! peers in other languages decode plain maps.

use serde::{de::DeserializeOwned, Deserialize, Serialize};

use crate::error::{ErrorCode, ErrorReply};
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
    VersionMismatch { got: u32, want: u32 },
    #[error("malformed message: no protocol_version field ({0})")]
    NoVersion(rmp_serde::decode::Error),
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
            CodecError::Decode(_) | CodecError::NoVersion(_) => ErrorCode::Malformed,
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

#[derive(Deserialize)]
struct VersionProbe {
    protocol_version: u32,
}

/// Decodes a request, checking `protocol_version` first so that a peer of
/// another version gets [`CodecError::VersionMismatch`] even when the rest
/// of its message has another layout.
pub fn decode_request<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, CodecError> {
    let probe: VersionProbe = rmp_serde::from_slice(bytes).map_err(CodecError::NoVersion)?;
    if probe.protocol_version != PROTOCOL_VERSION {
        return Err(CodecError::VersionMismatch {
            got: probe.protocol_version,
            want: PROTOCOL_VERSION,
        });
    }
    decode(bytes)
}

/// Decodes a reply envelope into the payload or the peer's typed error.
pub fn decode_reply<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, CodecError> {
    let reply: Reply<T> = decode(bytes)?;
    reply.into_result().map_err(CodecError::Remote)
}
