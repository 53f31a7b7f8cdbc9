//! Errors of the data crate: each names the file, episode and field at fault.

#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A malformed statistics or normalisation file, or a field within one.
    #[error("{file}: {message}")]
    Stats { file: String, message: String },
    /// Episodes whose index ranges are empty, overlap or leave gaps.
    #[error("episodes: {0}")]
    Episodes(String),
    /// A data config that does not fit the dataset or the model.
    #[error("data config: {0}")]
    Config(String),
    #[error("{path}: {error}")]
    Io { path: String, error: std::io::Error },
    #[cfg(feature = "video")]
    #[error(transparent)]
    Video(#[from] crate::video::VideoError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, DataError>;
