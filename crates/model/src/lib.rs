//! GaussVLA: the geometry-aware vision-language-action policy of the paper, on candle.
//!
//! Data flows one way: frozen-encoder features ([`PolicyInputs`]) → Gaussian Spatial Tokenizer
//! ([`gst`]) → DA-CoT ([`dacot`]) → token embedding ([`embed`]) → Mamba backbone ([`mamba`]) →
//! action decoder ([`decoder`]) → velocity and CoT heads, trained by flow matching ([`flow`]).

pub mod config;
pub mod device;
pub mod error;
pub mod ops;

pub use config::{GaussVlaConfig, GstFrame, Switch, VisualTokens};
pub use error::{ModelError, Result};

pub mod dacot;
pub mod decoder;
pub mod embed;
pub mod flat;
pub mod flow;
pub mod graph;
pub mod gst;
pub mod mamba;
pub mod nn;
pub mod patch_encoder;
pub mod policy;

pub use policy::{GaussVla, Losses, ObservationCache, PolicyInputs, VelocityOutput};
pub mod checkpoint;
pub mod failpoint;
pub mod flops;
pub mod init;
pub mod interface;
pub mod profile;
pub mod synthetic;
