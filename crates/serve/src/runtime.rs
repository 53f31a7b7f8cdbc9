//! A trained checkpoint as a policy: the model, its patch encoder or frozen encoders (SigLIP,
//! Depth-Anything-V2, CLIP, when it was trained on them), the data config that maps
//! observation keys onto cameras, and the action normalisation that turns sampled chunks back
//! into robot units. [`ServedPolicy::infer`] runs one batch of prepared observations.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{Device, Tensor};
use gaussvla_data::camera::{TrainedCameras, CAMERAS_FILE};
use gaussvla_data::normalize::{Normalization, NORMALIZATION_FILE};
use gaussvla_data::source::{SemanticKind, TrainedDataset, DATASET_FILE};
use gaussvla_data::Normalizer;
use gaussvla_encoders::pipeline::{EncoderSpec, FrozenEncoders, PolicyShape};
use gaussvla_model::checkpoint::{Checkpoint, CONFIG_FILE};
use gaussvla_model::graph::{self, GraphSampler};
use gaussvla_model::patch_encoder::PatchEncoder;
use gaussvla_model::{GaussVla, GaussVlaConfig, PolicyInputs};
use gaussvla_train::config::TrainConfig;
use gaussvla_train::run::{sample_shape, CONFIG_COPY, LATEST_FILE};
use gaussvla_train::trainer::{load_encoder, SEMANTIC_ENCODER_FILE};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rmpv::Value;

use crate::observation::{ObservationSpec, PreparedFrame, PreparedObservation, StateInput};

#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ServeError(pub String);

impl From<candle_core::Error> for ServeError {
    fn from(e: candle_core::Error) -> Self {
        Self(e.to_string())
    }
}

/// One request's window of T_o frames (oldest first), intrinsics and instruction.
#[derive(Debug, Clone)]
pub struct InferInput {
    pub frames: Vec<Arc<PreparedFrame>>,
    pub intrinsics: Vec<f32>,
    pub language: Arc<Vec<f32>>,
    /// The normalised robot state of the newest frame (models with `proprio_dim` > 0).
    pub proprio: Option<Vec<f32>>,
    /// M × 16 camera-to-world poses of the newest frame (models with `gst_frame = world`).
    pub extrinsics: Option<Vec<f32>>,
}

impl InferInput {
    /// The input of a window of `frames` (oldest first) whose newest request is `newest`.
    pub fn of(frames: Vec<Arc<PreparedFrame>>, newest: PreparedObservation) -> Self {
        let PreparedObservation { intrinsics, language, proprio, extrinsics, .. } = newest;
        Self { frames, intrinsics, language, proprio, extrinsics }
    }
}

pub struct ServedPolicy {
    /// The checkpoint directory served.
    pub dir: PathBuf,
    pub config: GaussVlaConfig,
    pub observation: Arc<ObservationSpec>,
    /// The dataset's action feature (for the metadata).
    pub action_feature: String,
    /// The checkpoint's `dataset.json` (frame rate, robot, value names); checkpoints from
    /// before it was written have none.
    pub trained_dataset: Option<TrainedDataset>,
    model: GaussVla,
    encoder: Option<PatchEncoder>,
    normalizer: Normalizer,
    device: Device,
    rng: StdRng,
    /// Samplers whose Euler steps replay as CUDA graphs, one per batch size seen
    /// ([`Self::with_cuda_graphs`]); `None` samples eagerly.
    graphs: Option<Vec<GraphSampler>>,
}

/// A checkpoint directory, or a run directory whose `latest` names one.
pub fn resolve_checkpoint(path: &Path) -> Result<PathBuf, ServeError> {
    if path.join(CONFIG_FILE).is_file() {
        return Ok(path.to_path_buf());
    }
    let latest = path.join(LATEST_FILE);
    if latest.is_file() {
        let name =
            std::fs::read_to_string(&latest).map_err(|e| ServeError(format!("{}: {e}", latest.display())))?;
        let name = name.trim();
        // One directory name under checkpoints/: not a path that leads elsewhere.
        let mut parts = Path::new(name).components();
        if !matches!((parts.next(), parts.next()), (Some(std::path::Component::Normal(_)), None)) {
            return Err(ServeError(format!(
                "{}: `{name}` is not the name of a checkpoint directory under checkpoints/",
                latest.display()
            )));
        }
        let dir = path.join("checkpoints").join(name);
        if dir.join(CONFIG_FILE).is_file() {
            return Ok(dir);
        }
        return Err(ServeError(format!(
            "{} names {}, which has no {CONFIG_FILE}",
            latest.display(),
            dir.display()
        )));
    }
    Err(ServeError(format!(
        "{}: neither a checkpoint ({CONFIG_FILE}) nor a training run (`{LATEST_FILE}`)",
        path.display()
    )))
}

impl ServedPolicy {
    /// Loads a training checkpoint: model, patch encoder (when it has one), the data config
    /// (`train_config.toml`) and `normalization.json`. `seed` seeds the sampling noise.
    pub fn load(path: &Path, seed: u64, default_prompt: Option<String>) -> Result<Self, ServeError> {
        Self::load_with(path, seed, default_prompt, None)
    }

    /// [`Self::load`], with the frozen encoders of `encoders` instead of those the run was
    /// trained with (the same models elsewhere on disk, say).
    pub fn load_with(
        path: &Path,
        seed: u64,
        default_prompt: Option<String>,
        encoders: Option<EncoderSpec>,
    ) -> Result<Self, ServeError> {
        Self::load_on(path, seed, default_prompt, encoders, &Device::Cpu)
    }

    /// [`Self::load_with`] on `device` (the model, the patch encoder and the frozen encoders).
    pub fn load_on(
        path: &Path,
        seed: u64,
        default_prompt: Option<String>,
        encoders: Option<EncoderSpec>,
        device: &Device,
    ) -> Result<Self, ServeError> {
        Self::load_on_as(path, seed, default_prompt, encoders, device, candle_core::DType::F32)
    }

    /// [`Self::load_on`] with the policy's weights in `dtype` (bf16: activations in bf16, the
    /// fused ops and the Euler state in f32; the encoders stay f32).
    pub fn load_on_as(
        path: &Path,
        seed: u64,
        default_prompt: Option<String>,
        encoders: Option<EncoderSpec>,
        device: &Device,
        dtype: candle_core::DType,
    ) -> Result<Self, ServeError> {
        let dir = resolve_checkpoint(path)?;
        let device = device.clone();
        let ckpt = Checkpoint::load(&dir, &device).map_err(|e| ServeError(e.to_string()))?;
        let config = ckpt.config.clone();
        let model =
            gaussvla_model::checkpoint::policy_from_weights_as(&config, &ckpt.weights, &device, dtype)
                .map_err(|e| ServeError(e.to_string()))?;
        let train_path = dir.join(CONFIG_COPY);
        if !train_path.is_file() {
            return Err(ServeError(format!(
                "{} not found: the server maps observation keys onto cameras through the training config a \
                 checkpoint of `gaussvla train` carries",
                train_path.display()
            )));
        }
        let train =
            TrainConfig::load(&train_path).map_err(|e| ServeError(format!("{}: {}", e.file, e.message)))?;
        let shape = sample_shape(&config);
        let semantic = SemanticKind::of_cameras(&train.data.cameras)
            .map_err(|e| ServeError(format!("{}: {e}", train_path.display())))?;
        let frozen = match encoders.or_else(|| train.encoders.clone()) {
            Some(spec) => {
                let enc = FrozenEncoders::load(&spec, candle_core::DType::F32, &device)
                    .map_err(|e| ServeError(e.to_string()))?;
                enc.check(&PolicyShape::of(&sample_shape(&config)))
                    .map_err(|e| ServeError(format!("{}: {e}", dir.display())))?;
                Some(Arc::new(enc))
            }
            None => None,
        };
        let encoder = load_encoder(&dir, &config, &device)?;
        if semantic == SemanticKind::Pixels && encoder.is_none() && frozen.is_none() {
            return Err(ServeError(format!(
                "{}: the data config feeds images, but the checkpoint has no {SEMANTIC_ENCODER_FILE}",
                dir.display()
            )));
        }
        let norm_path = dir.join(NORMALIZATION_FILE);
        let normalization = Normalization::load(&norm_path)
            .map_err(|e| ServeError(format!("{}: {e}", norm_path.display())))?;
        let state = match &train.data.state {
            Some(key) => Some(StateInput {
                key: key.clone(),
                normalizer: normalization
                    .normalizer(key)
                    .map_err(|e| ServeError(format!("{}: {e}", norm_path.display())))?,
            }),
            None => None,
        };
        if let Some(prompt) = &default_prompt {
            crate::observation::check_prompt(prompt)
                .map_err(|e| ServeError(format!("the default prompt: {e}")))?;
        }
        let observation =
            ObservationSpec::new(train.data.cameras.clone(), shape, semantic, default_prompt, frozen)
                .and_then(|spec| spec.with_state(state))
                .map_err(|e| ServeError(format!("{}: {e}", train_path.display())))?;
        // Checkpoints from before cameras.json was written describe no trained image size.
        let cameras_path = dir.join(CAMERAS_FILE);
        let observation = match cameras_path.is_file() {
            true => TrainedCameras::load(&cameras_path)
                .and_then(|trained| observation.with_trained_cameras(trained))
                .map_err(|e| ServeError(format!("{}: {e}", cameras_path.display())))?,
            false => observation,
        };
        let observation = Arc::new(observation);
        let dataset_path = dir.join(DATASET_FILE);
        let trained_dataset = match dataset_path.is_file() {
            true => Some(
                TrainedDataset::load(&dataset_path, config.action_dim, config.proprio_dim)
                    .map_err(ServeError)?,
            ),
            false => None,
        };
        if let Some(d) = &trained_dataset {
            if d.action.key != train.data.action
                || d.state.as_ref().map(|s| &s.key) != train.data.state.as_ref()
            {
                return Err(ServeError(format!(
                    "{}: names the features `{}`/{:?}, its {CONFIG_COPY} reads `{}`/{:?}",
                    dataset_path.display(),
                    d.action.key,
                    d.state.as_ref().map(|s| &s.key),
                    train.data.action,
                    train.data.state
                )));
            }
        }
        let normalizer = normalization
            .normalizer(&train.data.action)
            .map_err(|e| ServeError(format!("{}: {e}", norm_path.display())))?;
        if normalizer.dim() != config.action_dim {
            return Err(ServeError(format!(
                "{}: `{}` has {} dimensions, the model's action_dim is {}",
                norm_path.display(),
                train.data.action,
                normalizer.dim(),
                config.action_dim
            )));
        }
        Ok(Self {
            dir,
            config,
            observation,
            action_feature: train.data.action,
            trained_dataset,
            model,
            encoder,
            graphs: None,
            normalizer,
            device,
            rng: StdRng::seed_from_u64(seed),
        })
    }

    /// Action chunks (each H × d_a, row-major, in the dataset's units) for a batch of inputs,
    /// sampled with the configured Euler steps from fresh noise.
    pub fn infer(&mut self, batch: &[&InferInput]) -> Result<Vec<Vec<f32>>, ServeError> {
        // A copy (a few numbers): sampling below borrows the policy mutably.
        let cfg = &self.config.clone();
        let (b, t, m, p) = (batch.len(), cfg.t_obs, cfg.num_cameras, cfg.num_patches());
        let mut semantic = Vec::new();
        let mut depth = Vec::with_capacity(b * t * m * p);
        let mut intrinsics = Vec::with_capacity(b * m * 9);
        let mut language = Vec::with_capacity(b * cfg.d_lang);
        let mut proprio = Vec::with_capacity(b * cfg.proprio_dim);
        let mut extrinsics = Vec::with_capacity(b * m * 16);
        for input in batch {
            if input.frames.len() != t {
                return Err(ServeError(format!(
                    "{} frames in a window, the model reads {t}",
                    input.frames.len()
                )));
            }
            for frame in &input.frames {
                semantic.extend_from_slice(&frame.semantic);
                depth.extend_from_slice(&frame.depth);
            }
            intrinsics.extend_from_slice(&input.intrinsics);
            language.extend_from_slice(&input.language);
            match &input.proprio {
                Some(state) if state.len() == cfg.proprio_dim => proprio.extend_from_slice(state),
                None if cfg.proprio_dim == 0 => {}
                _ => {
                    return Err(ServeError(format!(
                        "an input's robot state does not have the model's {} dimensions",
                        cfg.proprio_dim
                    )))
                }
            }
            match &input.extrinsics {
                Some(poses) if poses.len() == m * 16 => extrinsics.extend_from_slice(poses),
                None if !cfg.needs_extrinsics() => {}
                _ => {
                    return Err(ServeError(format!(
                        "an input does not have the poses of the model's {m} cameras"
                    )))
                }
            }
        }
        let dev = &self.device;
        let semantic = match &self.encoder {
            Some(encoder) if self.observation.semantic == SemanticKind::Pixels => {
                let s = cfg.image_size;
                encoder.encode_observations(&Tensor::from_vec(semantic, (b, t, m, 3, s, s), dev)?)?
            }
            _ => Tensor::from_vec(semantic, (b, t, m, p, cfg.d_sem), dev)?,
        };
        let inputs = PolicyInputs {
            semantic,
            depth: Tensor::from_vec(depth, (b, t, m, p), dev)?,
            intrinsics: Tensor::from_vec(intrinsics, (b, m, 3, 3), dev)?,
            language: Tensor::from_vec(language, (b, cfg.d_lang), dev)?,
            proprio: cfg
                .has_proprio()
                .then(|| Tensor::from_vec(proprio, (b, cfg.proprio_dim), dev))
                .transpose()?,
            extrinsics: cfg
                .needs_extrinsics()
                .then(|| Tensor::from_vec(extrinsics, (b, m, 4, 4), dev))
                .transpose()?,
        };
        let noise = gaussvla_model::synthetic::random_normal(
            &[b, cfg.horizon, cfg.action_dim],
            self.rng.random(),
            dev,
        )?;
        let mut actions = self.sample(&inputs, &noise)?.flatten_all()?.to_vec1::<f32>()?;
        self.normalizer.unnormalize(&mut actions);
        Ok(actions.chunks(cfg.horizon * cfg.action_dim).map(<[f32]>::to_vec).collect())
    }

    /// Replays the Euler steps of each batch size as a CUDA graph, captured at the first
    /// request of that size (docs/gpu.md#cuda-graphs). Needs a CUDA device.
    pub fn with_cuda_graphs(mut self) -> Result<Self, ServeError> {
        if !graph::can_capture(&self.device) {
            return Err(ServeError(format!(
                "CUDA graphs need a CUDA device and a CUDA build; this policy runs on {}",
                gaussvla_model::device::name(&self.device)
            )));
        }
        self.graphs = Some(Vec::new());
        Ok(self)
    }

    /// Actions of one batch: replayed from the batch size's graph when graphs are on (a capture
    /// that fails turns them off, with a warning, and samples eagerly), else eager.
    fn sample(&mut self, inputs: &PolicyInputs, noise: &Tensor) -> Result<Tensor, ServeError> {
        let batch = noise.dim(0)?;
        let Some(graphs) = &mut self.graphs else { return Ok(self.model.sample(inputs, noise)?) };
        let at = match graphs.iter().position(|g| g.batch() == batch) {
            Some(at) => at,
            None => match GraphSampler::new(&self.model, inputs, noise) {
                Ok(sampler) => {
                    eprintln!(
                        "captured the {} Euler steps at batch {batch} as a CUDA graph",
                        self.config.euler_steps
                    );
                    graphs.push(sampler);
                    graphs.len() - 1
                }
                Err(e) => {
                    eprintln!("warning: CUDA graph capture at batch {batch} failed ({e}); sampling eagerly from now on");
                    self.graphs = None;
                    return Ok(self.model.sample(inputs, noise)?);
                }
            },
        };
        let sampler = &mut graphs[at];
        Ok(sampler.sample(inputs, noise)?)
    }

    /// What the server sends when a client connects.
    pub fn metadata(&self, max_message_bytes: usize) -> Value {
        let cfg = &self.config;
        let keys = self
            .observation
            .expected_keys()
            .into_iter()
            .map(|k| (Value::from(k.key.as_str()), k.to_value()))
            .collect();
        let mut entries = vec![
            (Value::from("server"), Value::from("gaussvla")),
            (Value::from("version"), Value::from(env!("CARGO_PKG_VERSION"))),
            (Value::from("checkpoint"), Value::from(self.dir.display().to_string())),
            (Value::from("observation_keys"), Value::Map(keys)),
            (Value::from("cameras"), self.observation.camera_metadata()),
            (Value::from("gst_frame"), Value::from(cfg.gst_frame.name())),
            (Value::from("action_feature"), Value::from(self.action_feature.as_str())),
            (Value::from("action_horizon"), Value::from(cfg.horizon as u64)),
            (Value::from("action_dim"), Value::from(cfg.action_dim as u64)),
            (Value::from("t_obs"), Value::from(cfg.t_obs as u64)),
            (Value::from("image_size"), Value::from(cfg.image_size as u64)),
            (Value::from("visual_tokens"), Value::from(cfg.visual_tokens.name())),
            (Value::from("proprio_dim"), Value::from(cfg.proprio_dim as u64)),
            (Value::from("euler_steps"), Value::from(cfg.euler_steps as u64)),
            (Value::from("max_message_bytes"), Value::from(max_message_bytes as u64)),
        ];
        // What a robot client maps by name and runs at (docs/serving.md#protocol).
        if let Some(d) = &self.trained_dataset {
            let names = |n: &Option<Vec<String>>| {
                n.as_ref().map(|n| Value::Array(n.iter().map(|x| Value::from(x.as_str())).collect()))
            };
            entries.push((Value::from("fps"), Value::from(d.fps)));
            if let Some(robot) = &d.robot_type {
                entries.push((Value::from("robot_type"), Value::from(robot.as_str())));
            }
            if let Some(n) = names(&d.action.names) {
                entries.push((Value::from("action_names"), n));
            }
            if let Some(n) = d.state.as_ref().and_then(|s| names(&s.names)) {
                entries.push((Value::from("state_names"), n));
            }
        }
        Value::Map(entries)
    }
}
