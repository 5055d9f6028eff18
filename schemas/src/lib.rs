//! # ccqd wire protocol, version 1
//!
//! The shared vocabulary of every ccqd process: env servers, the optimizer
//! and foreign peers (the Python client, your own simulator). Nothing here
//! does I/O; it defines messages and how they are encoded.
//!
//! Grouped by layer:
//!
//! * [`wire`]: how bytes travel. [`wire::array`]: n-dimensional arrays as
//!   `{dtype, shape, data}` with little-endian bytes; [`wire::codec`]:
//!   MessagePack (named fields) encoding, version checking;
//!   [`wire::strict`]: decoding exactly what PROTOCOL.md writes;
//!   [`wire::keys`]: the zenoh key-expression layout and liveliness tokens;
//!   [`wire::net`] (feature `zenoh`): sessions, clients and queryables.
//! * [`messages`]: what is said. [`messages::env`]: env-server messages
//!   (discovery, task spec, sessions, batched reset and step);
//!   [`messages::rollout`]: server-side rollouts (whole episodes per
//!   request); [`messages::policy`]: policy-service messages (list elites,
//!   fetch parameters, act); [`messages::error`]: the typed error reply and
//!   its codes.
//! * [`nets`]: the policies messages carry. [`nets::mlp`]: the MLP layout
//!   and its reference forward pass; [`nets::conv`]: the convolutional
//!   policy for image observations (Atari) and its reference forward pass;
//!   [`nets::layout`]: which of the two a policy is.
//! * [`episodes`]: how per-step results become fitness and descriptors,
//!   the accounting every evaluator shares.
//! * [`archive`]: the archive file's plain data (`schemas/ARCHIVE.md`).
//! * `golden` (feature `golden`): the example messages of `schemas/golden/`.
//!
//! Every request carries `protocol_version`; [`wire::codec::decode_request`]
//! checks it before decoding anything else, so a peer speaking another
//! version gets [`ErrorCode::VersionMismatch`], not a confusing decode error.
//!
//! ```
//! use ccqd_schemas::{messages::env::ResetRequest, wire::codec, PROTOCOL_VERSION};
//! let req = ResetRequest { protocol_version: PROTOCOL_VERSION, session_id: 7, seeds: None };
//! let bytes = codec::encode(&req).unwrap();
//! let back: ResetRequest = codec::decode_request(&bytes).unwrap();
//! assert_eq!(back, req);
//! ```
//!
//! The full description for other languages is `schemas/PROTOCOL.md`.

pub mod archive;
pub mod episodes;
#[cfg(any(test, feature = "golden"))]
pub mod golden;
pub mod messages;
pub mod nets;
pub mod wire;

pub use messages::error::{ErrorCode, ErrorReply};
pub use wire::array::{Array, ArrayError, DType};
pub use wire::codec::{
    decode, decode_reply, decode_request, encode, encode_reply, CodecError, Reply,
};

/// The protocol version this crate speaks. Every request carries it.
pub const PROTOCOL_VERSION: u32 = 1;
