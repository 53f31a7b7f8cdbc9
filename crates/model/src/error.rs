//! Errors of the model crate: each names the file, tensor or field at fault.

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("config: {0}")]
    Config(String),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("input: {0}")]
    Input(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
}

impl ModelError {
    /// The message without the variant prefix.
    pub fn message(&self) -> String {
        match self {
            ModelError::Config(m) | ModelError::Checkpoint(m) | ModelError::Input(m) => m.clone(),
            other => other.to_string(),
        }
    }
}

pub type Result<T> = std::result::Result<T, ModelError>;
