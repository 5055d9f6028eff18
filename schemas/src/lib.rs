//! # ccqd wire protocol, version 1
//!
//! The shared vocabulary of every ccqd process: env servers, the optimizer
//! and foreign peers (the Python client, your own simulator). Nothing here
//! does I/O; it defines messages and how they are encoded.
//!
//! * [`array`]: n-dimensional arrays as `{dtype, shape, data}` with
//!   little-endian bytes.
//! * [`env`]: env-server messages (discovery, task spec, sessions, batched
//!   reset and step).
//! * [`policy`]: policy-service messages (list elites, fetch parameters, act).
//! * [`mlp`]: the policy network layout and its reference forward pass.
//! * [`conv`]: the convolutional policy for image observations (Atari) and
//!   its reference forward pass.
//! * [`layout`]: which of the two a policy is.
//! * [`rollout`]: server-side rollouts (whole episodes per request) and the
//!   episode accounting every evaluator shares.
//! * [`error`]: the typed error reply and its codes.
//! * [`keys`]: the zenoh key-expression layout and liveliness tokens.
//! * [`codec`]: MessagePack (named fields) encoding, version checking.
//!
//! Every request carries `protocol_version`; [`codec::decode_request`]
//! checks it before decoding anything else, so a peer speaking another
//! version gets [`ErrorCode::VersionMismatch`], not a confusing decode error.
//!
//! ```
//! use ccqd_schemas::{codec, env::ResetRequest, PROTOCOL_VERSION};
//! let req = ResetRequest { protocol_version: PROTOCOL_VERSION, session_id: 7, seeds: None };
//! let bytes = codec::encode(&req).unwrap();
//! let back: ResetRequest = codec::decode_request(&bytes).unwrap();
//! assert_eq!(back, req);
//! ```
//!
//! The full description for other languages is `schemas/PROTOCOL.md`.

pub mod array;
pub mod codec;
pub mod conv;
pub mod env;
pub mod error;
pub mod golden;
pub mod keys;
pub mod layout;
pub mod mlp;
#[cfg(feature = "zenoh")]
pub mod net;
pub mod policy;
pub mod rollout;
pub mod strict;

pub use array::{Array, ArrayError, DType};
pub use codec::{decode, decode_reply, decode_request, encode, encode_reply, CodecError, Reply};
pub use error::{ErrorCode, ErrorReply};

/// The protocol version this crate speaks. Every request carries it.
pub const PROTOCOL_VERSION: u32 = 1;
