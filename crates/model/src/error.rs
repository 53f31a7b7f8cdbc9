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
    #[error("{path}: {error}")]
    Io { path: String, error: std::io::Error },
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

/// A safetensors reader's error for a file the message names already: candle's own path
/// wrapper (`path: "…" …`) is dropped, so that the path is not said twice.
pub fn unreadable_safetensors(path: &std::path::Path, error: candle_core::Error) -> String {
    let inner = match error {
        candle_core::Error::WithPath { inner, .. } => *inner,
        other => other,
    };
    format!("{}: not a readable safetensors file: {inner}", path.display())
}

pub type Result<T> = std::result::Result<T, ModelError>;
