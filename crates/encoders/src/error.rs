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

/// Names the checkpoint in candle's errors (a missing or mis-shaped tensor), as building a
/// model from `what`'s weights reports them.
pub(crate) fn in_checkpoint(what: &str) -> impl Fn(EncoderError) -> EncoderError + '_ {
    move |e| match e {
        EncoderError::Candle(c) => EncoderError::Checkpoint(format!("{what}: {c}")),
        other => other,
    }
}

/// Reads a checkpoint's text file (a config) and parses it; errors name the file.
pub(crate) fn parse_file<T>(
    path: &std::path::Path,
    parse: impl FnOnce(&str) -> std::result::Result<T, String>,
) -> Result<T> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| EncoderError::Checkpoint(format!("{}: cannot read: {e}", path.display())))?;
    parse(&text).map_err(|e| EncoderError::Checkpoint(format!("{}: {e}", path.display())))
}

/// `hidden` split into `heads` equal heads, or why not.
pub(crate) fn check_heads(hidden: usize, heads: usize, prefix: &str) -> std::result::Result<(), String> {
    if hidden == 0 {
        return Err(format!("`{prefix}hidden_size` is 0; expected a positive width"));
    }
    if heads == 0 || !hidden.is_multiple_of(heads) {
        return Err(format!(
            "{prefix}hidden_size {hidden} is not a multiple of {prefix}num_attention_heads {heads}"
        ));
    }
    Ok(())
}

/// A layer norm's epsilon: finite and positive, or why not.
pub(crate) fn check_eps(eps: f64, field: &str) -> std::result::Result<(), String> {
    if !(eps.is_finite() && eps > 0.0) {
        return Err(format!("`{field}` is {eps}; expected a small positive epsilon such as 1e-6"));
    }
    Ok(())
}

/// A count that must be at least 1 (layers, widths, vocabulary entries), or why not.
pub(crate) fn check_positive(value: usize, field: &str, example: &str) -> std::result::Result<(), String> {
    if value == 0 {
        return Err(format!("`{field}` is 0; expected a positive value ({example})"));
    }
    Ok(())
}
