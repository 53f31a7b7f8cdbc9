//! The GaussVLA policy server: a trained checkpoint behind openpi's websocket policy protocol,
//! so that robot and simulator clients written for openpi (`openpi-client` from PyPI) drive it
//! unchanged.
//!
//! - [`msgpack`]: msgpack decoding with limits checked before allocation;
//! - [`ndarray`]: numpy arrays in msgpack, as openpi's `msgpack_numpy` packs them;
//! - [`observation`]: requests → model inputs, through the checkpoint's data config;
//! - [`runtime`]: the checkpoint as a policy (model, patch encoder, action un-normalisation);
//! - [`server`]: the websocket server, its limits, API key, batching and shutdown;
//! - [`metrics`]: its counters, and `GET /metrics` in Prometheus' text format;
//! - [`loadtest`]: concurrent clients on loopback, with latency percentiles.

pub mod loadtest;
pub mod metrics;
pub mod msgpack;
pub mod ndarray;
pub mod observation;
pub mod runtime;
pub mod server;

pub use runtime::{resolve_checkpoint, ServeError, ServedPolicy};
pub use server::{start, ServerConfig, ServerHandle, ServerStats};
