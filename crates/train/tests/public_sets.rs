//! The public LIBERO sets users train on load unchanged under the example configs: openpi's
//! (`physical-intelligence/libero`, LeRobot v2.0: `image`, `wrist_image`, `state`, `actions`)
//! and LeRobot's (v3.0: `observation.images.image`, `observation.images.image2`,
//! `observation.state`, `action`), each built here with the same schema (names, dtypes, shapes,
//! format version, file layout) by `gaussvla_data::generate`.

use std::path::PathBuf;

use gaussvla_data::generate::{self, GenerateSpec, Layout};
use gaussvla_data::source::SampleSource;
use gaussvla_train::config::TrainConfig;
use gaussvla_train::run::sample_shape;

fn example(name: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../examples")).join(name)
}

#[test]
fn the_example_configs_read_schema_identical_sets() {
    for (layout, config, version, state) in [
        (Layout::OpenpiLibero, "train-libero.toml", "v2.0", "state"),
        (Layout::OpenpiLibero, "train-libero-flat2d.toml", "v2.0", "state"),
        (Layout::LerobotLibero, "train-libero-lerobot.toml", "v3.0", "observation.state"),
    ] {
        let root = std::env::temp_dir().join(format!("gaussvla-public-{config}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let spec = GenerateSpec { episodes: 3, frames: 4, image_size: 256, layout, ..Default::default() };
        generate::write_dataset(&root, &spec).unwrap();
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(root.join("meta/info.json")).unwrap()).unwrap();
        assert_eq!(info["codebase_version"], version);
        let mut cfg = TrainConfig::load(&example(config)).unwrap();
        cfg.data.root = root.clone();
        let model = cfg.model_config().unwrap();
        let mut shape = sample_shape(&model);
        // With [encoders], the depth encoder gives the depth these sets do not have.
        shape.needs_depth &= cfg.encoders.is_none();
        let source = SampleSource::open(&cfg.data, shape).unwrap_or_else(|e| panic!("{config}: {e}"));
        assert_eq!(source.dataset.info.codebase_version, version);
        assert_eq!(source.dataset.feature(&cfg.data.action).unwrap().width(), 7, "{config}");
        assert_eq!(source.dataset.feature(state).unwrap().width(), 8, "{config}");
        assert_eq!(source.task_texts, [generate::LIBERO_TASK]);
        let sample = source.sample(2).unwrap();
        let s = model.image_size;
        assert_eq!(sample.semantic.len(), model.t_obs * 2 * 3 * s * s, "{config}");
        assert_eq!(sample.actions.len(), model.horizon * 7);
        // The state is read as proprioception when asked for.
        let with_state = gaussvla_data::source::DataSpec { state: Some(state.into()), ..cfg.data.clone() };
        let proprio = gaussvla_data::source::SampleShape { proprio_dim: 8, ..shape };
        assert_eq!(SampleSource::open(&with_state, proprio).unwrap().sample(1).unwrap().proprio.len(), 8);
        let _ = std::fs::remove_dir_all(&root);
    }
}
