//! Helpers shared by the CLI's test files.

/// `examples/train-generated.toml` with each (from, to) replacement applied in order: the
/// example, pointed at a test's directories and shortened.
pub fn example_config(replacements: &[(&str, &str)]) -> String {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../examples/train-generated.toml");
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    replacements.iter().fold(text, |text, (from, to)| {
        assert!(text.contains(from), "the example config has no `{from}`");
        text.replace(from, to)
    })
}
