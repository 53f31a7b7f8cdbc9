//! Training of GaussVLA: AdamW with decoupled weight decay and gradient clipping, the
//! warm-up + cosine learning-rate schedule, and the training step over the total loss.

pub mod adamw;
pub mod ema;
pub mod schedule;
pub mod trainer;

pub use adamw::{AdamW, AdamWConfig};
pub use ema::Ema;
pub use schedule::LrSchedule;
pub use trainer::{step_rng, StepStats, TrainBatch, Trainer, TRAINING_STATE_FILE};
