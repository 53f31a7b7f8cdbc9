//! Data for training GaussVLA from robot demonstrations: per-dimension normalisation
//! statistics (from a dataset's `stats.json` or one streaming pass) saved beside checkpoints as
//! `normalization.json`, and the sample windows of an episode — T_o observation frames ending
//! at t and the next H actions, padded at the episode's end with a pad mask.

pub mod camera;
pub mod chunks;
pub mod error;
pub mod feature_cache;
pub mod files;
pub mod generate;
pub mod language;
pub mod lerobot;
pub mod loader;
pub mod normalize;
pub mod source;
pub mod synthetic;
#[cfg(feature = "video")]
pub mod video;

pub use chunks::{ChunkPlan, Episode, EpisodeIndex};
pub use error::{DataError, Result};
pub use lerobot::{DatasetInfo, DepthQuantization, FeatureInfo, LeRobotDataset, Version};
pub use normalize::{FeatureStats, NormMode, Normalization, Normalizer, StatsAccumulator};
