//! How bytes travel: arrays, the MessagePack codec and its strict decoding,
//! the zenoh key expressions, and (feature `zenoh`) the sessions, clients
//! and queryables built on them.

pub mod array;
pub mod codec;
pub mod keys;
#[cfg(feature = "zenoh")]
pub mod net;
pub mod strict;
