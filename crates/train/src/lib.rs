//! Training of GaussVLA: AdamW with decoupled weight decay and gradient clipping, the
//! warm-up + cosine learning-rate schedule, and the training step over the total loss.

pub mod adamw;
pub mod config;
pub mod ema;
pub mod features;
pub mod plot;
pub mod probe;
pub mod run;
pub mod schedule;
pub mod trainer;

pub use adamw::{AdamW, AdamWConfig};
pub use ema::Ema;
pub use schedule::LrSchedule;
pub use trainer::{
    initial_encoder_weights, load_encoder, step_rng, Semantic, StepStats, TrainBatch, Trainer, ValStats,
    SEMANTIC_ENCODER_FILE, TRAINING_STATE_FILE,
};
