//! Fuzzing on stable Rust of everything that reads what users and networks hand us: the
//! server's request decoder and observation parser, the LeRobot metadata and parquet readers,
//! the checkpoint loader, the training config and the encoders' PyTorch state-dict reader
//! ([`targets`]).
//!
//! [`engine`] mutates seed inputs ([`mutate`]), runs each under `catch_unwind`, a watchdog
//! (a hang stops the run with the input saved) and a counting allocator with a limit per input
//! ([`alloc`]), and keeps inputs that reach a new outcome or, in an instrumented build, new code
//! ([`coverage`]). `gaussvla-fuzz` runs it; `tests/slice.rs` runs a short slice of every target in
//! CI. `docs/fuzzing.md` says how to run the long campaign and what it found.

pub mod alloc;
pub mod coverage;
pub mod engine;
pub mod mutate;
pub mod targets;

pub use engine::{fuzz, Options, Summary, Target};
