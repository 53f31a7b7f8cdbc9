//! `train.toml`: the model (a preset plus field overrides, or a checkpoint to start from), the
//! data config, and the optimisation, with the paper's hyperparameters as defaults.

use std::path::{Path, PathBuf};

use gaussvla_data::source::DataSpec;
use gaussvla_encoders::EncoderSpec;
use gaussvla_model::GaussVlaConfig;
use serde::{Deserialize, Serialize};

/// The whole training config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub model: ModelSection,
    pub data: DataSpec,
    /// The frozen encoders (SigLIP, Depth-Anything-V2, CLIP) whose cached outputs the model
    /// trains on; without this section the cameras' `semantic` features or the trainable patch
    /// encoder feed the semantic stream, and instructions get hashed embeddings.
    #[serde(default)]
    pub encoders: Option<EncoderSpec>,
    #[serde(default)]
    pub train: TrainSection,
}

/// `[model]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// `paper` or `tiny`.
    #[serde(default = "default_preset")]
    pub preset: String,
    /// Fields of the model config (docs/model.md#configuration names) that differ from the preset.
    #[serde(default)]
    pub set: toml::Table,
    /// Start from the weights (and config) of this checkpoint instead of a random init.
    #[serde(default)]
    pub init_checkpoint: Option<PathBuf>,
}

fn default_preset() -> String {
    "paper".into()
}

/// `[train]`: the paper's optimisation (AdamW lr 2.5e-5, weight decay 1e-4, batch 256, cosine
/// schedule) and the run's bookkeeping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSection {
    /// Where metrics, the plot and checkpoints go.
    pub output_dir: PathBuf,
    pub steps: u64,
    pub batch_size: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Linear warm-up steps of the learning rate.
    pub warmup_steps: u64,
    /// The cosine decays to this fraction of `lr`.
    pub lr_floor_fraction: f64,
    /// Clip the global gradient norm (0: no clipping).
    pub grad_clip: f64,
    /// Keep an exponential moving average of the weights with this decay.
    pub ema_decay: Option<f64>,
    /// Seeds initialisation, the split, the shuffles and τ, ε.
    pub seed: u64,
    /// Log training metrics every this many steps.
    pub log_every: u64,
    /// Evaluate on the validation episodes every this many steps (and at the end).
    pub val_every: u64,
    /// Validation batches per evaluation (of `batch_size`; fewer if the split is smaller).
    pub val_batches: usize,
    /// Write a checkpoint every this many steps (and at the end).
    pub checkpoint_every: u64,
    /// Loader threads and batches kept ready.
    pub workers: usize,
    pub prefetch: usize,
    /// Where the frozen encoders' outputs are cached (relative: to `output_dir`).
    pub feature_cache: PathBuf,
    /// `f32`, or `bf16`: mixed precision (f32 master weights and AdamW moments, forward and
    /// backward in bf16, the fused ops accumulating in f32, the losses in f32).
    pub precision: Precision,
}

/// The arithmetic of the forward and backward passes of training.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    /// Mixed precision: the weights are kept and updated in f32 and cast to bf16 for each step.
    Bf16,
}

impl Precision {
    /// How reports name it.
    pub fn describe(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16 mixed precision",
        }
    }
}

impl Default for TrainSection {
    fn default() -> Self {
        Self {
            output_dir: PathBuf::from("runs/gaussvla"),
            steps: 30_000,
            batch_size: 256,
            lr: 2.5e-5,
            weight_decay: 1e-4,
            warmup_steps: 1000,
            lr_floor_fraction: 0.1,
            grad_clip: 1.0,
            ema_decay: None,
            seed: 0,
            log_every: 10,
            val_every: 500,
            val_batches: 4,
            checkpoint_every: 1000,
            workers: 2,
            prefetch: 4,
            feature_cache: PathBuf::from("features"),
            precision: Precision::F32,
        }
    }
}

/// A config problem, naming the file and the field.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {message}")]
pub struct ConfigError {
    pub file: String,
    pub message: String,
}

impl TrainConfig {
    /// Parses TOML text; relative paths are taken relative to `base` (the file's directory).
    pub fn from_toml(text: &str, file: &str, base: &Path) -> Result<Self, ConfigError> {
        let err = |message: String| ConfigError { file: file.to_string(), message };
        let mut cfg: Self = toml::from_str(text).map_err(|e| err(e.to_string()))?;
        for p in
            [Some(&mut cfg.data.root), Some(&mut cfg.train.output_dir), cfg.model.init_checkpoint.as_mut()]
                .into_iter()
                .flatten()
        {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        }
        if cfg.train.feature_cache.is_relative() {
            cfg.train.feature_cache = cfg.train.output_dir.join(&cfg.train.feature_cache);
        }
        // Encoders named by a path that exists beside the config are local; others are
        // repository ids.
        if let Some(enc) = cfg.encoders.as_mut() {
            for name in
                [Some(&mut enc.semantic), enc.depth.as_mut(), Some(&mut enc.language)].into_iter().flatten()
            {
                let local = base.join(&*name);
                if Path::new(name.as_str()).is_relative() && local.exists() {
                    *name = local.display().to_string();
                }
            }
        }
        cfg.check().map_err(err)?;
        Ok(cfg)
    }

    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError { file: file.clone(), message: e.to_string() })?;
        // Paths resolve against the config's directory made absolute, so that the copy a run
        // saves beside its checkpoints still points at the same files from anywhere.
        let dir = path.parent().unwrap_or(Path::new(""));
        let base = match std::env::current_dir() {
            Ok(cwd) if dir.is_relative() => cwd.join(dir),
            _ => dir.to_path_buf(),
        };
        Self::from_toml(&text, &file, &base)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("the training config serialises")
    }

    /// The model config: the preset with the `[model.set]` fields applied (or the config of
    /// `init_checkpoint`, which `set` may not change).
    pub fn model_config(&self) -> Result<GaussVlaConfig, String> {
        let mut cfg = match &self.model.init_checkpoint {
            Some(dir) => {
                if !self.model.set.is_empty() {
                    return Err("model.set cannot change the config of model.init_checkpoint".into());
                }
                let path = dir.join(gaussvla_model::checkpoint::CONFIG_FILE);
                GaussVlaConfig::load(&path).map_err(|e| e.to_string())?
            }
            None => GaussVlaConfig::preset(&self.model.preset).map_err(|e| format!("model.preset: {e}"))?,
        };
        // All fields first, then one check: related fields may change together.
        for (key, value) in &self.model.set {
            let json = serde_json::to_string(value).map_err(|e| format!("model.set.{key}: {e}"))?;
            cfg.set_unchecked(&format!("{key}={json}")).map_err(|e| format!("model.set.{key}: {e}"))?;
        }
        cfg.validate().map_err(|e| format!("model.set: {e}"))?;
        Ok(cfg)
    }

    /// Checks ranges and the model config.
    pub fn check(&self) -> Result<(), String> {
        let t = &self.train;
        let positive = [
            ("steps", t.steps as f64),
            ("batch_size", t.batch_size as f64),
            ("lr", t.lr),
            ("log_every", t.log_every as f64),
            ("val_every", t.val_every as f64),
            ("checkpoint_every", t.checkpoint_every as f64),
            ("workers", t.workers as f64),
            ("prefetch", t.prefetch as f64),
        ];
        for (name, v) in positive {
            if !(v > 0.0 && v.is_finite()) {
                return Err(format!("train.{name} = {v} must be positive"));
            }
        }
        // Threads and batches in flight: far above what a machine has cores for.
        for (name, v) in [("workers", t.workers), ("prefetch", t.prefetch)] {
            if v > 256 {
                return Err(format!("train.{name} = {v}: at most 256"));
            }
        }
        if !(t.weight_decay >= 0.0 && t.grad_clip >= 0.0) {
            return Err("train.weight_decay and train.grad_clip must be ≥ 0".into());
        }
        if !(0.0..=1.0).contains(&t.lr_floor_fraction) {
            return Err(format!("train.lr_floor_fraction = {} must lie in [0, 1]", t.lr_floor_fraction));
        }
        if let Some(d) = t.ema_decay {
            if !(0.0..1.0).contains(&d) {
                return Err(format!("train.ema_decay = {d} must lie in [0, 1)"));
            }
        }
        if !(0.0..1.0).contains(&self.data.val_fraction) {
            return Err(format!("data.val_fraction = {} must lie in [0, 1)", self.data.val_fraction));
        }
        self.model_config().map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MINIMAL: &str = r#"
        [model]
        preset = "tiny"
        [data]
        root = "data/demo"
        [[data.cameras]]
        image = "observation.images.top"
        depth = "observation.images.top_depth"
        fovy_deg = 45
    "#;

    #[test]
    fn defaults_are_the_papers_and_paths_are_relative_to_the_file() {
        let cfg = TrainConfig::from_toml(MINIMAL, "train.toml", Path::new("/experiments/exp")).unwrap();
        assert_eq!((cfg.train.lr, cfg.train.weight_decay, cfg.train.batch_size), (2.5e-5, 1e-4, 256));
        assert_eq!(cfg.data.root, PathBuf::from("/experiments/exp/data/demo"));
        assert_eq!(cfg.data.cameras[0].fovy_deg, Some(45.0));
        assert_eq!(cfg.model_config().unwrap(), GaussVlaConfig::tiny());
        // The resolved config round-trips through its TOML.
        let again = TrainConfig::from_toml(&cfg.to_toml(), "saved.toml", Path::new("/")).unwrap();
        assert_eq!(again, cfg);
    }

    #[test]
    fn the_example_configs_parse() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let cfg = TrainConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
                assert_eq!(
                    cfg.data.cameras.len(),
                    cfg.model_config().unwrap().num_cameras,
                    "{}",
                    path.display()
                );
                n += 1;
            }
        }
        assert!(n >= 3);
        let libero = TrainConfig::load(&dir.join("train-libero.toml")).unwrap();
        let enc = libero.encoders.unwrap();
        assert_eq!(enc.semantic, "google/siglip-so400m-patch14-224", "repository ids stay ids");
        assert_eq!(libero.train.feature_cache, Path::new("/data/cache/libero-siglip-da2l-clip"));
    }

    #[test]
    fn model_fields_are_set_by_name_and_errors_name_the_field() {
        let text =
            MINIMAL.replacen("[data]", "[model.set]\nhorizon = 6\nvisual_tokens = \"flat2d\"\n[data]", 1);
        let cfg = TrainConfig::from_toml(&text, "t.toml", Path::new(".")).unwrap();
        let model = cfg.model_config().unwrap();
        assert_eq!(model.horizon, 6);
        assert_eq!(model.visual_tokens.name(), "flat2d");

        // Related fields change together, whatever their order (TOML tables are sorted).
        let text = MINIMAL.replacen("[data]", "[model.set]\nimage_size = 96\npatch_size = 12\n[data]", 1);
        let model = TrainConfig::from_toml(&text, "t.toml", Path::new(".")).unwrap().model_config().unwrap();
        assert_eq!((model.image_size, model.patch_size, model.num_patches()), (96, 12, 64));
        let bad = MINIMAL.replacen("[data]", "[model.set]\nimage_size = 96\n[data]", 1);
        let e = TrainConfig::from_toml(&bad, "t.toml", Path::new(".")).unwrap_err().to_string();
        assert!(
            e.contains("model.set: config: `image_size` (96) must be a multiple of `patch_size` (14)"),
            "{e}"
        );
        let bad = MINIMAL.replacen("[data]", "[model.set]\nhorizn = 6\n[data]", 1);
        let e = TrainConfig::from_toml(&bad, "t.toml", Path::new(".")).unwrap_err().to_string();
        assert!(e.starts_with("t.toml: model.set.horizn:") && e.contains("unknown field `horizn`"), "{e}");
        let bad = MINIMAL.replacen("[data]", "[train]\nlr = -1.0\n[data]", 1);
        let e = TrainConfig::from_toml(&bad, "t.toml", Path::new(".")).unwrap_err().to_string();
        assert!(e.contains("train.lr = -1 must be positive"), "{e}");
        let bad = MINIMAL.replacen("[data]", "[train]\nworkers = 100000\n[data]", 1);
        let e = TrainConfig::from_toml(&bad, "t.toml", Path::new(".")).unwrap_err().to_string();
        assert!(e.contains("train.workers = 100000: at most 256"), "{e}");
        let bad = MINIMAL.replacen("[data]", "[train]\nbatch = 3\n[data]", 1);
        let e = TrainConfig::from_toml(&bad, "t.toml", Path::new(".")).unwrap_err().to_string();
        assert!(e.contains("unknown field `batch`"), "{e}");
        let mixed = MINIMAL.replacen("[data]", "[train]\nprecision = \"bf16\"\n[data]", 1);
        let cfg = TrainConfig::from_toml(&mixed, "t.toml", Path::new(".")).unwrap();
        assert_eq!(cfg.train.precision, Precision::Bf16);
        let bad = MINIMAL.replacen("[data]", "[train]\nprecision = \"fp8\"\n[data]", 1);
        let e = TrainConfig::from_toml(&bad, "t.toml", Path::new(".")).unwrap_err().to_string();
        assert!(e.contains("precision") && e.contains("fp8") && e.contains("bf16"), "{e}");
        let bad = MINIMAL.replace("fovy_deg = 45", "fovy_deg = \"wide\"");
        let e = TrainConfig::from_toml(&bad, "t.toml", Path::new(".")).unwrap_err().to_string();
        assert!(e.contains("fovy_deg"), "{e}");
    }
}
