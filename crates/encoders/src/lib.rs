//! The frozen encoders of GaussVLA (paper §3.2, dual-stream visual encoding), loaded from real Hugging Face checkpoints:
//! SigLIP's vision tower for the semantic stream (Eq. 1), Depth-Anything-V2 for the geometric
//! stream (Eq. 2), CLIP's text tower for the instruction — each with the image processor or
//! tokenizer it was trained with, reproduced exactly.
//!
//! The policy never sees these types: they produce the docs/model.md#inputs inputs (`semantic`,
//! `depth`, `language`), which cached features and test fixtures provide just as well.

pub mod depth;
pub mod depth_anything;
pub mod error;
pub mod hub;
pub mod language;
pub mod pickle;
pub mod pipeline;
pub mod processor;
pub mod random;
pub mod resample;
pub mod semantic;
pub mod weights;

pub use depth::{DepthEncoder, DepthMap, DepthUnit};
pub use error::{EncoderError, Result};
pub use language::LanguageEncoder;
pub use pipeline::{EncoderSpec, FrozenEncoders};
pub use processor::{ImageProcessor, RgbImage};
pub use semantic::SemanticEncoder;
