//! h2r-remote: policies across a process boundary, over openpi's websocket protocol
//! (`openpi_client.WebsocketClientPolicy` and openpi's `WebsocketPolicyServer`): a binary
//! msgpack-numpy frame of metadata from the server first, then one observation dict per request
//! and one action dict per reply, errors as a text frame and a close.
//!
//! - [`msgpack_numpy`]: the array encoding, byte for byte as openpi writes it.
//! - [`protocol`]: the metadata keys, the observation dict h2r sends and the action chunk it reads.
//! - [`client::WsPolicy`]: `h2r eval --policy ws://HOST:PORT`.
//! - [`server::Server`]: `h2r serve`, any h2r policy for any openpi client.

#![forbid(unsafe_code)]

pub mod client;
pub mod msgpack_numpy;
pub mod protocol;
pub mod server;

pub use client::{is_remote, WsOptions, WsPolicy};
pub use server::{ServeOptions, Server};
