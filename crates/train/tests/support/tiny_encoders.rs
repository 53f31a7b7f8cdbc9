//! The training config of the frozen-encoder tests (shared by the train and serve tests).

use std::path::Path;

use gaussvla_train::config::TrainConfig;

/// examples/train-tiny-encoders.toml, pointed at `dir` (dataset `dir/dataset`, run `dir/run`),
/// with `depth` as its depth model's fixture.
pub fn config(dir: &Path, depth: &str) -> TrainConfig {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let text = std::fs::read_to_string(root.join("examples/train-tiny-encoders.toml"))
        .unwrap()
        .replace("../crates/", &format!("{}/crates/", root.display()))
        .replace("depth-anything-v2-metric-hf", depth)
        .replace("../runs/demo-data", "dataset")
        .replace("../runs/demo-encoders", "run");
    TrainConfig::from_toml(&text, "train.toml", dir).unwrap()
}
