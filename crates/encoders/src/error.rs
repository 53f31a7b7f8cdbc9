//! Errors of the encoders: each names the file, tensor or field at fault.

#[derive(Debug, thiserror::Error)]
pub enum EncoderError {
    /// Weights or configs absent, unreadable or of the wrong shape.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// Images, prompts or depth maps the encoders cannot take.
    #[error("input: {0}")]
    Input(String),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, EncoderError>;

/// Prefixes a candle error (e.g. a missing tensor) with the checkpoint it came from.
pub(crate) fn in_checkpoint(what: &str) -> impl Fn(candle_core::Error) -> EncoderError + '_ {
    move |e| EncoderError::Checkpoint(format!("{what}: {e}"))
}

/// `hidden` split into `heads` equal heads, or why not.
pub(crate) fn check_heads(hidden: usize, heads: usize, prefix: &str) -> std::result::Result<(), String> {
    if heads == 0 || !hidden.is_multiple_of(heads) {
        return Err(format!(
            "{prefix}hidden_size {hidden} is not a multiple of {prefix}num_attention_heads {heads}"
        ));
    }
    Ok(())
}
