//! Training samples from a LeRobot dataset under a data config: for frame t, the T_o
//! observation frames of every model camera (pixels for a trainable patch encoder, or
//! precomputed semantic features), depth at the patch centres, K of the encoder's image, the
//! instruction embedding, the normalised robot state of the last observation frame (when the
//! data config names one), each camera's pose at the last observation frame (for a model with
//! world-frame Gaussians) and the normalised action chunk with its pad mask.
//!
//! Everything that can be checked without decoding every image is checked when the source is
//! built — features, widths, image sizes (from the image headers), intrinsics, normalisation —
//! so that a bad dataset fails before training starts, naming file, episode, frame and field.

use std::path::PathBuf;

use image::{ImageBuffer, Luma};
use serde::{Deserialize, Serialize};

use crate::camera::{
    check_depth_range, check_intrinsics, decode_depth_units, decode_rgb, intrinsics_from_fovy, pose_problem,
    prepare_rgb, sample_patch_depth, CameraSpec, IntrinsicsSource, Mat3, PoseSource, TrainedCamera,
    TrainedCameras,
};
use crate::chunks::{ChunkPlan, Episode};
use crate::error::{DataError, Result};
use crate::feature_cache::FeatureCache;
use crate::language::hashed_text_embedding;
use crate::lerobot::{FeatureInfo, LeRobotDataset};
use crate::normalize::{FeatureStats, NormMode, Normalization, StatsAccumulator};

/// The `[data]` section of a training config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSpec {
    /// Directory of the LeRobot dataset.
    pub root: PathBuf,
    /// The action feature.
    #[serde(default = "default_action")]
    pub action: String,
    /// Normalisation of the actions (and of the robot state).
    #[serde(default = "default_norm")]
    pub normalization: NormMode,
    /// The robot-state feature (e.g. `observation.state`) the model reads as its proprioception
    /// token (model `proprio_dim` > 0); none by default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<String>,
    /// The model's cameras, in order.
    pub cameras: Vec<CameraSpec>,
    /// Fraction of the episodes held out for validation (at least one episode when > 0).
    #[serde(default = "default_val_fraction")]
    pub val_fraction: f64,
    /// Keep the encoded images in memory when the data files total at most this many MiB;
    /// larger datasets read each image from its file when it is sampled.
    #[serde(default = "default_image_memory_mb")]
    pub image_memory_mb: u64,
}

fn default_image_memory_mb() -> u64 {
    4096
}

fn default_action() -> String {
    "action".into()
}
fn default_norm() -> NormMode {
    NormMode::MeanStd
}
fn default_val_fraction() -> f64 {
    0.1
}

/// `dataset.json` of a checkpoint: what a client driving a robot needs to know of the data the
/// policy learned from — the frame rate its actions were recorded at (one action per frame), the
/// robot, and the names of the action and state values in order (LeRobot's motor names), so
/// that a client can map them onto a robot's keys by name and run at the trained rate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainedDataset {
    /// `fps` of `meta/info.json`.
    pub fps: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot_type: Option<String>,
    pub action: TrainedFeature,
    /// The robot-state feature, when the model reads one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub state: Option<TrainedFeature>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainedFeature {
    /// The feature (`action`, `observation.state`).
    pub key: String,
    /// The name of each value, when `info.json` names each once ([`FeatureInfo::value_names`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub names: Option<Vec<String>>,
}

pub const DATASET_FILE: &str = "dataset.json";

impl TrainedDataset {
    /// Writes `path` atomically.
    pub fn save(&self, path: &std::path::Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).expect("a dataset record serialises") + "\n";
        crate::files::write_atomic(path, text.as_bytes())
    }

    /// Reads `path` and checks it against the model's `action_dim` and `proprio_dim`; errors
    /// name the file and the field.
    pub fn load(
        path: &std::path::Path,
        action_dim: usize,
        proprio_dim: usize,
    ) -> std::result::Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let record: Self = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        if !(record.fps.is_finite() && record.fps > 0.0) {
            return Err(format!("{}: `fps` must be a positive number, is {}", path.display(), record.fps));
        }
        let check = |field: &str, feature: &TrainedFeature, dim: usize| match &feature.names {
            Some(names) if names.len() != dim => Err(format!(
                "{}: `{field}.names` has {} names, the model's {field} has {dim} values",
                path.display(),
                names.len()
            )),
            Some(names) if names.iter().collect::<std::collections::BTreeSet<_>>().len() != names.len() => {
                Err(format!("{}: `{field}.names` names a value twice: {names:?}", path.display()))
            }
            _ => Ok(()),
        };
        check("action", &record.action, action_dim)?;
        match (&record.state, proprio_dim) {
            (Some(state), dim) if dim > 0 => check("state", state, dim)?,
            (None, 0) => {}
            (Some(_), _) => {
                return Err(format!(
                    "{}: names a `state`, but the model reads none (proprio_dim = 0)",
                    path.display()
                ))
            }
            (None, dim) => {
                return Err(format!(
                    "{}: names no `state`, but the model reads one (proprio_dim = {dim})",
                    path.display()
                ))
            }
        }
        Ok(record)
    }
}

/// What the model needs to know about the shapes of a sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleShape {
    pub t_obs: usize,
    pub num_cameras: usize,
    pub image_size: usize,
    pub patch_size: usize,
    pub d_sem: usize,
    pub d_lang: usize,
    pub horizon: usize,
    pub action_dim: usize,
    /// Whether the model reads depth (every variant but `flat2d`).
    pub needs_depth: bool,
    /// Width of the robot state the model reads (0: none).
    pub proprio_dim: usize,
    /// Whether the model reads each camera's pose (`gst_frame = world`).
    pub needs_extrinsics: bool,
}

impl SampleShape {
    pub fn num_patches(&self) -> usize {
        (self.image_size / self.patch_size).pow(2)
    }
}

/// The semantic stream of a batch: raw pixels for a trainable patch encoder, or features.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SemanticKind {
    /// (T_o, M, 3, S, S) RGB in [0, 1] per sample.
    Pixels,
    /// (T_o, M, P, d_s) precomputed patch features per sample.
    Features,
}

impl SemanticKind {
    /// Features when every camera names a `semantic` feature, pixels when none does.
    pub fn of_cameras(cameras: &[CameraSpec]) -> std::result::Result<Self, String> {
        match cameras.iter().filter(|c| c.semantic.is_some()).count() {
            0 => Ok(Self::Pixels),
            n if n == cameras.len() => Ok(Self::Features),
            _ => Err("either every camera gives `semantic` features or none does".to_string()),
        }
    }
}

enum Stream {
    /// Encoded image bytes per frame.
    Images(ImageStore),
    /// mp4 segments per episode and the frames' timestamps within their episode.
    #[cfg(feature = "video")]
    Video { segments: Segments, timestamps: Vec<f32> },
    /// Semantic features per frame (P · d_s values each).
    Features(Vec<f32>),
}

/// The video segment of each episode, by episode index.
#[cfg(feature = "video")]
type Segments = std::collections::BTreeMap<u64, crate::lerobot::VideoSegment>;

/// A camera's depth frames.
enum DepthStore {
    /// Encoded depth images per frame (16-bit PNG, TIFF …), in units of the camera's
    /// `depth_scale`.
    Images(ImageStore),
    /// A LeRobot depth video (12-bit codes), dequantised to metres by its own quantiser; the
    /// camera's `depth_scale` does not apply (it says what the sensor sends when served).
    #[cfg(feature = "video")]
    Video { segments: Segments, timestamps: Vec<f32>, quantization: crate::lerobot::DepthQuantization },
}

impl DepthStore {
    /// The depth map of global frame `frame` (of `episode`) in metres, and whether it was
    /// stored in integer units that the camera's `depth_scale` turned into metres.
    fn metres(
        &self,
        dataset: &LeRobotDataset,
        cam: &CameraSpec,
        episode: Episode,
        frame: usize,
    ) -> Result<(crate::camera::DepthImage, bool)> {
        let field = cam.depth.as_deref().unwrap_or_default();
        let at = |m: String| frame_err(dataset, episode.index, frame, field, m);
        match self {
            DepthStore::Images(store) => {
                decode_depth_units(&store.get(dataset, frame)?, cam.depth_scale).map_err(at)
            }
            #[cfg(feature = "video")]
            DepthStore::Video { segments, timestamps, quantization } => {
                let codes = decode_video_codes(
                    &segments[&episode.index],
                    timestamps[frame],
                    dataset.info.fps,
                    (episode, frame, field),
                )?;
                let (w, h) = (codes.width as u32, codes.height as u32);
                let values = codes
                    .frames
                    .into_iter()
                    .next()
                    .unwrap_or_default()
                    .into_iter()
                    .map(|c| quantization.metres(c))
                    .collect();
                crate::camera::depth_map(w, h, values).map(|d| (d, false)).map_err(at)
            }
        }
    }
}

struct CameraData {
    spec: CameraSpec,
    stream: Stream,
    depth: Option<DepthStore>,
    /// K in pixels of the encoder's image: one for all frames, or one per frame.
    intrinsics: Vec<Mat3>,
    /// Camera-to-world poses (16 values each): one for all frames, one per frame, or none when
    /// the model does not read them.
    poses: Vec<[f32; 16]>,
    /// Width and height of the stored images.
    stored_size: (usize, usize),
}

/// One sample's arrays, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    /// Pixels (T_o · M · 3 · S · S) or features (T_o · M · P · d_s).
    pub semantic: Vec<f32>,
    /// T_o · M · P depths in metres (ones when the model reads no depth and none is given).
    pub depth: Vec<f32>,
    /// M · 9.
    pub intrinsics: Vec<f32>,
    /// d_l.
    pub language: Vec<f32>,
    /// proprio_dim, normalised: the robot state of the last observation frame (empty without).
    pub proprio: Vec<f32>,
    /// M · 16: each camera's camera-to-world pose at the last observation frame (empty when the
    /// model does not read poses).
    pub extrinsics: Vec<f32>,
    /// H · d_a, normalised.
    pub actions: Vec<f32>,
    /// H: 1 real, 0 padding.
    pub action_mask: Vec<f32>,
}

/// The samples of a dataset under a data config.
pub struct SampleSource {
    pub dataset: LeRobotDataset,
    pub shape: SampleShape,
    pub plan: ChunkPlan,
    pub semantic: SemanticKind,
    /// The action (and state) normalisation, to save beside checkpoints.
    pub normalization: Normalization,
    cameras: Vec<CameraData>,
    actions: Vec<f32>,
    /// The normalised robot state of every frame (proprio_dim each; empty without).
    states: Vec<f32>,
    task_of_frame: Vec<usize>,
    /// The instruction of each task.
    pub task_texts: Vec<String>,
    task_embeddings: Vec<Vec<f32>>,
    /// Frozen-encoder outputs to read instead of `cameras`' streams.
    cache: Option<FeatureCache>,
    /// The action and robot-state features the data config reads.
    action_key: String,
    state_key: Option<String>,
}

/// One frame as the cameras saw it, each flipped upright as the model sees it: the images for
/// frozen encoders, and the sensor depth in metres where a camera has a depth feature.
pub struct RawFrame {
    pub images: Vec<image::RgbImage>,
    pub depth: Vec<Option<ImageBuffer<Luma<f32>, Vec<f32>>>>,
}

fn config_err(message: String) -> DataError {
    DataError::Config(message)
}

impl SampleSource {
    /// Opens the dataset and checks it against the data config and the model's shapes.
    pub fn open(spec: &DataSpec, shape: SampleShape) -> Result<Self> {
        let dataset = LeRobotDataset::open(&spec.root)?;
        Self::new(dataset, spec, shape)
    }

    pub fn new(dataset: LeRobotDataset, spec: &DataSpec, shape: SampleShape) -> Result<Self> {
        if spec.cameras.len() != shape.num_cameras {
            return Err(config_err(format!(
                "data.cameras lists {} cameras but the model has num_cameras = {}",
                spec.cameras.len(),
                shape.num_cameras
            )));
        }
        let info_path = spec.root.join("meta/info.json");
        let action_feature = dataset.feature(&spec.action)?;
        if action_feature.width() != shape.action_dim {
            return Err(DataError::Stats {
                file: info_path.display().to_string(),
                message: format!(
                    "feature `{}` has {} dimensions but the model has action_dim = {}",
                    spec.action,
                    action_feature.width(),
                    shape.action_dim
                ),
            });
        }
        let mut normalization = Normalization::new();
        let actions = read_normalized(&dataset, &spec.action, spec.normalization, &mut normalization)?;
        let states = match (&spec.state, shape.proprio_dim) {
            (None, 0) => Vec::new(),
            (Some(state), dim) => {
                let width = dataset.feature(state)?.width();
                if width != dim {
                    return Err(DataError::Stats {
                        file: info_path.display().to_string(),
                        message: format!(
                            "data.state: feature `{state}` has {width} dimensions but the model has \
                             proprio_dim = {dim}{}",
                            if dim == 0 { " (set proprio_dim to read the robot state)" } else { "" }
                        ),
                    });
                }
                read_normalized(&dataset, state, spec.normalization, &mut normalization)?
            }
            (None, dim) => {
                return Err(config_err(format!(
                    "the model reads a robot state (proprio_dim = {dim}) but the data config names none: \
                     set data.state (e.g. \"observation.state\")"
                )))
            }
        };

        let lazy = dataset.data_bytes() > spec.image_memory_mb.saturating_mul(1 << 20);
        let mut cameras = Vec::with_capacity(spec.cameras.len());
        for (m, cam) in spec.cameras.iter().enumerate() {
            cameras.push(load_camera(&dataset, m, cam, &shape, lazy)?);
        }
        let semantic = SemanticKind::of_cameras(&spec.cameras).map_err(config_err)?;
        let task_of_frame = dataset.read_task_index()?;
        let texts: Vec<String> = if dataset.tasks.is_empty() {
            // Without a task table, tasks are named by index: one embedding per index up to the
            // largest, which the frame count bounds (a corrupt index must not size the table).
            let n = task_of_frame.iter().max().map_or(0, |t| t + 1);
            if n > task_of_frame.len() {
                return Err(DataError::Stats {
                    file: dataset.root.display().to_string(),
                    message: format!(
                        "`task_index` reaches {} with {} frames and no task table (meta/tasks.*)",
                        n - 1,
                        task_of_frame.len()
                    ),
                });
            }
            (0..n).map(|t| format!("task {t}")).collect()
        } else {
            dataset.tasks.clone()
        };
        let task_embeddings = texts.iter().map(|t| hashed_text_embedding(t, shape.d_lang)).collect();
        let task_texts = texts;
        let plan = ChunkPlan { t_obs: shape.t_obs, horizon: shape.horizon };
        Ok(Self {
            dataset,
            shape,
            plan,
            semantic,
            normalization,
            cameras,
            actions,
            states,
            task_of_frame,
            task_texts,
            task_embeddings,
            cache: None,
            action_key: spec.action.clone(),
            state_key: spec.state.clone(),
        })
    }

    /// Reads semantic features, depth and instruction embeddings from a frozen-encoder cache
    /// from now on (checked: one shard per episode, one embedding per task).
    pub fn use_feature_cache(&mut self, cache: FeatureCache) -> Result<()> {
        if cache.language.len() != self.task_texts.len() {
            return Err(config_err(format!(
                "the feature cache has {} task embeddings but the dataset has {} tasks",
                cache.language.len(),
                self.task_texts.len()
            )));
        }
        self.task_embeddings = cache.language.clone();
        self.semantic = SemanticKind::Features;
        self.cache = Some(cache);
        Ok(())
    }

    /// The cameras' images and sensor depth at global frame `t`.
    pub fn raw_frame(&self, t: usize) -> Result<RawFrame> {
        let episode = self.episode_of(t)?;
        let mut images = Vec::with_capacity(self.cameras.len());
        let mut depth = Vec::with_capacity(self.cameras.len());
        for cam in &self.cameras {
            let mut img = self.camera_image(cam, episode, t)?;
            cam.spec.flip.apply(&mut img);
            images.push(img);
            depth.push(match self.sensor_depth(cam, episode, t)? {
                Some(mut d) => {
                    cam.spec.flip.apply(&mut d);
                    Some(d)
                }
                None => None,
            });
        }
        Ok(RawFrame { images, depth })
    }

    fn episode_of(&self, t: usize) -> Result<Episode> {
        self.dataset.episodes.episode_of(t).copied().ok_or_else(|| {
            config_err(format!(
                "frame {t} is outside the dataset's {} frames",
                self.dataset.info.total_frames
            ))
        })
    }

    fn field_err(&self, episode: Episode, frame: usize, field: &str, message: String) -> DataError {
        frame_err(&self.dataset, episode.index, frame, field, message)
    }

    /// The stored image of a camera at global frame `frame` (before its flip).
    fn camera_image(&self, cam: &CameraData, episode: Episode, frame: usize) -> Result<image::RgbImage> {
        match &cam.stream {
            Stream::Images(bytes) => decode_rgb(&bytes.get(&self.dataset, frame)?)
                .map_err(|m| self.field_err(episode, frame, &cam.spec.image, m)),
            #[cfg(feature = "video")]
            Stream::Video { segments, timestamps } => decode_video_frame(
                &segments[&episode.index],
                timestamps[frame],
                self.dataset.info.fps,
                (episode, frame, &cam.spec.image),
            ),
            Stream::Features(_) => Err(config_err(format!(
                "camera `{}` gives precomputed `semantic` features, not images",
                cam.spec.image
            ))),
        }
    }

    /// A camera's sensor depth in metres at global frame `frame` (before its flip).
    fn sensor_depth(
        &self,
        cam: &CameraData,
        episode: Episode,
        frame: usize,
    ) -> Result<Option<ImageBuffer<Luma<f32>, Vec<f32>>>> {
        match &cam.depth {
            Some(store) => {
                store.metres(&self.dataset, &cam.spec, episode, frame).map(|(depth, _)| Some(depth))
            }
            None => Ok(None),
        }
    }

    /// Each camera's stored image size, as training saw it.
    pub fn trained_cameras(&self) -> TrainedCameras {
        let cameras = self
            .cameras
            .iter()
            .map(|c| TrainedCamera {
                image: c.spec.image.clone(),
                width: c.stored_size.0,
                height: c.stored_size.1,
            })
            .collect();
        TrainedCameras { cameras }
    }

    /// The checkpoint's `dataset.json`: the frame rate, the robot, and the action's and state's
    /// value names.
    pub fn trained_dataset(&self) -> TrainedDataset {
        let feature = |key: &str| TrainedFeature {
            key: key.to_string(),
            names: self.dataset.info.features.get(key).and_then(FeatureInfo::value_names),
        };
        TrainedDataset {
            fps: self.dataset.info.fps,
            robot_type: self.dataset.info.robot_type.clone(),
            action: feature(&self.action_key),
            state: self.state_key.as_deref().map(feature),
        }
    }

    pub fn episodes(&self) -> &[Episode] {
        self.dataset.episodes.episodes()
    }

    /// The mean normalised action over `frames` (the predict-the-mean baseline).
    pub fn action_mean(&self, frames: &[usize]) -> Vec<f32> {
        let d = self.shape.action_dim;
        let mut mean = vec![0f64; d];
        for &f in frames {
            for (m, v) in mean.iter_mut().zip(&self.actions[f * d..(f + 1) * d]) {
                *m += *v as f64;
            }
        }
        mean.iter().map(|m| (m / frames.len().max(1) as f64) as f32).collect()
    }

    /// The sample of global frame `t`.
    pub fn sample(&self, t: usize) -> Result<Sample> {
        let episode = self.episode_of(t)?;
        let s = &self.shape;
        let window = self.plan.window(&episode, t);
        let (size, p) = (s.image_size, s.num_patches());
        let per_image = match self.semantic {
            SemanticKind::Pixels => 3 * size * size,
            SemanticKind::Features => p * s.d_sem,
        };
        let mut semantic = Vec::with_capacity(s.t_obs * s.num_cameras * per_image);
        let mut depth = Vec::with_capacity(s.t_obs * s.num_cameras * p);
        for &frame in &window.observation_frames {
            if let Some(cache) = &self.cache {
                let (sem, dep) = cache.frame(episode.index, frame - episode.from)?;
                semantic.extend(sem);
                depth.extend(dep);
                continue;
            }
            for cam in &self.cameras {
                match &cam.stream {
                    Stream::Features(f) => {
                        semantic.extend_from_slice(&f[frame * per_image..(frame + 1) * per_image])
                    }
                    _ => semantic.extend(
                        prepare_rgb(self.camera_image(cam, episode, frame)?, cam.spec.flip, size).pixels,
                    ),
                }
                match &cam.depth {
                    Some(store) => depth.extend(patch_depth(&self.dataset, store, &cam.spec, frame, s)?),
                    None => depth.extend(std::iter::repeat_n(1.0, p)),
                }
            }
        }
        let intrinsics = self
            .cameras
            .iter()
            .flat_map(|c| {
                let k = if c.intrinsics.len() == 1 { &c.intrinsics[0] } else { &c.intrinsics[t] };
                k.iter().flatten().map(|v| *v as f32).collect::<Vec<_>>()
            })
            .collect();
        let language = self.task_embeddings[self.task_of_frame[t]].clone();
        let (actions, action_mask) = self.plan.action_chunk(&self.actions, s.action_dim, &episode, t);
        let last = window.observation_frames.last().copied().unwrap_or(t);
        let proprio = match s.proprio_dim {
            0 => Vec::new(),
            dim => self.states[last * dim..(last + 1) * dim].to_vec(),
        };
        let extrinsics = self
            .cameras
            .iter()
            .flat_map(|c| match c.poses.len() {
                0 => &[][..],
                1 => &c.poses[0][..],
                _ => &c.poses[last][..],
            })
            .copied()
            .collect();
        Ok(Sample { semantic, depth, intrinsics, language, proprio, extrinsics, actions, action_mask })
    }
}

/// A vector feature of every frame, normalised per dimension with `mode`; its statistics are
/// added to `normalization` (saved beside checkpoints). Non-finite values are refused, naming
/// the episode, frame and dimension.
fn read_normalized(
    dataset: &LeRobotDataset,
    feature: &str,
    mode: NormMode,
    normalization: &mut Normalization,
) -> Result<Vec<f32>> {
    let mut values = dataset.read_feature(feature)?;
    let dim = dataset.feature(feature)?.width().max(1);
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        let frame = i / dim;
        let episode = dataset.episodes.episode_of(frame).map_or(0, |e| e.index);
        return Err(DataError::Stats {
            file: dataset.root.display().to_string(),
            message: format!(
                "episode {episode}, frame {frame}, field `{feature}`: element {} is {} (values must be finite)",
                i % dim,
                values[i]
            ),
        });
    }
    let stats = feature_stats(dataset, feature, &values)?;
    normalization.insert(feature, mode, stats)?;
    normalization.normalizer(feature)?.normalize(&mut values);
    Ok(values)
}

/// Statistics of a feature: the dataset's `meta/stats.json` when it has them, else one pass.
fn feature_stats(dataset: &LeRobotDataset, feature: &str, actions: &[f32]) -> Result<FeatureStats> {
    let dim = dataset.feature(feature)?.width();
    let path = dataset.root.join("meta/stats.json");
    if path.is_file() {
        let text = std::fs::read_to_string(&path)
            .map_err(|e| DataError::Io { path: path.display().to_string(), error: e })?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| DataError::Stats { file: path.display().to_string(), message: e.to_string() })?;
        if value.get(feature).is_some() {
            let stats = FeatureStats::from_lerobot(&value, feature, &path.display().to_string())?;
            if stats.mean.len() != dim {
                return Err(DataError::Stats {
                    file: path.display().to_string(),
                    message: format!(
                        "`{feature}` has statistics of {} dimensions, but the feature has {dim} (meta/info.json): \
                         stale statistics? Delete meta/stats.json to have them computed from the data",
                        stats.mean.len()
                    ),
                });
            }
            return Ok(stats);
        }
    }
    let mut acc = StatsAccumulator::new(dim);
    for row in actions.chunks(dim) {
        acc.push(row);
    }
    Ok(acc.finish())
}

/// (height, width) of an image feature from its `info.json` shape and axis names.
fn image_hw(shape: &[usize], names: &[String]) -> Option<(usize, usize)> {
    match (shape, names.first().map(String::as_str)) {
        ([c, h, w], Some("channel" | "channels")) if *c == 3 || *c == 1 => Some((*h, *w)),
        ([h, w, _], _) => Some((*h, *w)),
        ([h, w], _) => Some((*h, *w)),
        _ => None,
    }
}

fn load_camera(
    dataset: &LeRobotDataset,
    m: usize,
    cam: &CameraSpec,
    shape: &SampleShape,
    lazy: bool,
) -> Result<CameraData> {
    let what = format!("data.cameras[{m}] (`{}`)", cam.image);
    let info_path = dataset.root.join("meta/info.json");
    let stats_err = |message: String| DataError::Stats { file: info_path.display().to_string(), message };
    let feature = dataset.feature(&cam.image)?;
    let (width, height) = feature_size(dataset, &cam.image)?;
    let p = shape.num_patches();
    let stream = if let Some(sem) = &cam.semantic {
        let f = dataset.feature(sem)?;
        if f.width() != p * shape.d_sem {
            return Err(stats_err(format!(
                "feature `{sem}` has shape {:?}, expected [{p}, {}] (P, d_sem)",
                f.shape, shape.d_sem
            )));
        }
        Stream::Features(dataset.read_feature(sem)?)
    } else if feature.dtype == "video" {
        video_stream(dataset, &cam.image, (width, height))?
    } else {
        Stream::Images(read_images(dataset, &cam.image, (width, height), lazy)?)
    };
    let depth = match &cam.depth {
        Some(d) => {
            let f = dataset.feature(d)?;
            if !f.is_depth_map {
                return Err(stats_err(format!("{what}: depth feature `{d}` is not marked `is_depth_map`")));
            }
            let store = match f.depth_quantization {
                Some(quantization) => depth_video(dataset, d, (width, height), quantization)?,
                None => DepthStore::Images(read_images(dataset, d, (width, height), lazy)?),
            };
            // One frame per episode sampled as training samples it, its depths range-checked
            // (a `depth_scale` wrong by 1000× fails here, before training).
            for e in dataset.episodes.episodes() {
                patch_depth(dataset, &store, cam, e.from, shape)?;
            }
            Some(store)
        }
        None if shape.needs_depth => {
            return Err(config_err(format!(
                "{what}: the model reads depth (visual_tokens gst or flat2d_depth) but the camera has no \
                 `depth` feature; give one, or train the flat2d variant"
            )))
        }
        None => None,
    };
    let to_model = |k: &Mat3| cam.model_intrinsics(k, width, height, shape.image_size);
    let intrinsics = match cam.intrinsics_source(&what).map_err(config_err)? {
        IntrinsicsSource::Fovy(f) => vec![to_model(&intrinsics_from_fovy(f, width, height))],
        IntrinsicsSource::Fixed(k) => {
            check_intrinsics("intrinsics", &k, width, height)
                .map_err(|e| config_err(format!("{what}: {e}")))?;
            vec![to_model(&k)]
        }
        IntrinsicsSource::Feature(name) => {
            let f = dataset.feature(&name)?;
            if f.width() != 9 {
                return Err(stats_err(format!(
                    "intrinsics feature `{name}` has shape {:?}, expected [3, 3]",
                    f.shape
                )));
            }
            let values = dataset.read_feature(&name)?;
            values
                .chunks(9)
                .enumerate()
                .map(|(frame, k)| {
                    let k = [[k[0], k[1], k[2]], [k[3], k[4], k[5]], [k[6], k[7], k[8]]]
                        .map(|r| r.map(f64::from));
                    check_intrinsics(&name, &k, width, height)
                        .map_err(|e| stats_err(format!("{what}, frame {frame}: {e}")))?;
                    Ok(to_model(&k))
                })
                .collect::<Result<_>>()?
        }
    };
    for (i, k) in intrinsics.iter().enumerate() {
        let det = gaussvla_model::gst::det_3x3(&std::array::from_fn(|j| k[j / 3][j % 3]));
        if !det.is_finite() || det.abs() < 1e-9 {
            return Err(config_err(format!("{what}: intrinsics of frame {i} are singular: {k:?}")));
        }
    }
    // Poses are checked whenever given; they are kept only for a model that reads them.
    let source = match shape.needs_extrinsics {
        true => Some(cam.required_pose_source(&what).map_err(config_err)?),
        false => cam.pose_source(&what).map_err(config_err)?,
    };
    let poses = match source {
        // A camera-frame model reads no poses: the dataset need not have the feature.
        _ if !shape.needs_extrinsics => Vec::new(),
        None => Vec::new(),
        Some(PoseSource::Fixed(pose)) => vec![pose],
        Some(PoseSource::Feature(name)) => {
            let f = dataset.feature(&name)?;
            if f.width() != 16 {
                return Err(stats_err(format!(
                    "{what}: pose feature `{name}` has shape {:?}, expected [16] (a 4 × 4 camera-to-world \
                     matrix, row-major)",
                    f.shape
                )));
            }
            let values = dataset.read_feature(&name)?;
            let poses: Vec<[f32; 16]> =
                values.chunks_exact(16).map(|p| std::array::from_fn(|k| p[k])).collect();
            if let Some((frame, problem)) =
                poses.iter().enumerate().find_map(|(i, p)| pose_problem(p).map(|m| (i, m)))
            {
                let episode = dataset.episodes.episode_of(frame).map_or(0, |e| e.index);
                return Err(DataError::Stats {
                    file: dataset.root.display().to_string(),
                    message: format!("episode {episode}, frame {frame}, field `{name}`: the pose {problem}"),
                });
            }
            poses
        }
    };
    Ok(CameraData { spec: cam.clone(), stream, depth, intrinsics, poses, stored_size: (width, height) })
}

/// An error at global frame `frame` of `episode`, naming the episode's data file and `field`.
fn frame_err(
    dataset: &LeRobotDataset,
    episode: u64,
    frame: usize,
    field: &str,
    message: String,
) -> DataError {
    DataError::Stats {
        file: dataset.data_file_of(episode).display().to_string(),
        message: format!("episode {episode}, frame {frame}, field `{field}`: {message}"),
    }
}

/// Depth in metres at the patch centres of a camera's depth map at global frame `frame`, as the
/// model reads it (after the camera's flip), checked to lie within 0 … [`MAX_DEPTH_M`] m; errors
/// name the episode, frame and field.
///
/// [`MAX_DEPTH_M`]: crate::camera::MAX_DEPTH_M
fn patch_depth(
    dataset: &LeRobotDataset,
    store: &DepthStore,
    cam: &CameraSpec,
    frame: usize,
    shape: &SampleShape,
) -> Result<Vec<f32>> {
    let field = cam.depth.as_deref().unwrap_or_default();
    let episode = dataset.episodes.episode_of(frame).ok_or_else(|| DataError::Stats {
        file: dataset.root.display().to_string(),
        message: format!("frame {frame} lies in no episode"),
    })?;
    let at = |m: String| frame_err(dataset, episode.index, frame, field, m);
    let (mut depth, integer) = store.metres(dataset, cam, *episode, frame)?;
    let patches = sample_patch_depth(&mut depth, cam.flip, shape.image_size, shape.patch_size).map_err(at)?;
    check_depth_range(&patches, integer, cam.depth_scale).map_err(at)?;
    Ok(patches)
}

/// How far (seconds) a decoded video frame may lie from the time asked for: a quarter of the
/// frame interval.
#[cfg(feature = "video")]
fn video_tolerance_s(fps: f64) -> f64 {
    0.25 / fps
}

/// Decodes the frame at `timestamp` (within its episode) of an episode's video segment, for
/// global frame `frame` of `episode` and video feature `feature`, which errors name with the file.
#[cfg(feature = "video")]
fn decode_video_frame(
    segment: &crate::lerobot::VideoSegment,
    timestamp: f32,
    fps: f64,
    (episode, frame, feature): (Episode, usize, &str),
) -> Result<image::RgbImage> {
    let frames =
        decode_segment_at(segment, timestamp, fps, (episode, frame, feature), crate::video::decode_frames)?;
    let raw = frames.frames.into_iter().next().unwrap_or_default();
    image::RgbImage::from_raw(frames.width as u32, frames.height as u32, raw).ok_or_else(|| {
        let message = format!("decoded frame at {timestamp} s has an inconsistent size");
        segment_err(segment, (episode, frame, feature), message)
    })
}

/// [`decode_video_frame`] for a depth video: the frame's 12-bit codes.
#[cfg(feature = "video")]
fn decode_video_codes(
    segment: &crate::lerobot::VideoSegment,
    timestamp: f32,
    fps: f64,
    at: (Episode, usize, &str),
) -> Result<crate::video::CodeFrames> {
    decode_segment_at(segment, timestamp, fps, at, crate::video::decode_codes)
}

#[cfg(feature = "video")]
fn segment_err(
    segment: &crate::lerobot::VideoSegment,
    (episode, frame, feature): (Episode, usize, &str),
    message: String,
) -> DataError {
    DataError::Stats {
        file: segment.file.display().to_string(),
        message: format!("episode {}, frame {frame}, field `{feature}`: {message}", episode.index),
    }
}

/// The frame at `timestamp` (within its episode) of an episode's segment through `decode`;
/// errors name the file, episode, frame and feature.
#[cfg(feature = "video")]
fn decode_segment_at<T>(
    segment: &crate::lerobot::VideoSegment,
    timestamp: f32,
    fps: f64,
    at: (Episode, usize, &str),
    decode: impl Fn(&std::path::Path, &[f64], f64) -> std::result::Result<T, crate::video::VideoError>,
) -> Result<T> {
    let time = segment.from_timestamp + timestamp as f64;
    decode(&segment.file, &[time], video_tolerance_s(fps)).map_err(|e| {
        // A video error's message begins with the file, which `file` names already.
        let message = e.to_string();
        let file = format!("{}: ", segment.file.display());
        segment_err(segment, at, message.strip_prefix(&file).map_or(message.clone(), str::to_string))
    })
}

/// What is wrong with the `timestamp` of frame `k` of an episode (seconds within it) for
/// decoding its video frame, given the previous frame's: frame k lies at k / fps in the
/// episode's segment, and the decoder finds it within [`video_tolerance_s`]. A negative,
/// out-of-order or far-off timestamp would decode another frame than the row's (another
/// episode's, in a shared file) or fail in the middle of training.
#[cfg(feature = "video")]
fn timestamp_problem(k: usize, ts: f32, previous: Option<f32>, fps: f64) -> Option<String> {
    let (expected, tolerance) = (k as f64 / fps, video_tolerance_s(fps));
    if !ts.is_finite() || ts < 0.0 {
        Some(format!("timestamp {ts} s is not a time within the episode (finite, ≥ 0 s)"))
    } else if let Some(p) = previous.filter(|p| ts < *p) {
        Some(format!("timestamp {ts} s is before the previous frame's ({p} s)"))
    } else if (ts as f64 - expected).abs() > tolerance {
        Some(format!(
            "timestamp {ts} s, but frame {k} of the episode is at {expected} s at {fps} fps (within {tolerance} \
             s): a dropped or repeated frame, another frame rate, or a corrupted timestamp"
        ))
    } else {
        None
    }
}

/// A video camera stream, checked: every frame's timestamp is its frame's time in the episode's
/// segment ([`timestamp_problem`]), and every episode's segment decodes at its last frame, at the
/// size `info.json` gives (a missing, truncated or mis-sized file fails here, before training).
#[cfg(feature = "video")]
fn video_stream(dataset: &LeRobotDataset, feature: &str, expected: (usize, usize)) -> Result<Stream> {
    let size = |seg: &crate::lerobot::VideoSegment, ts: f32, at: (Episode, usize, &str)| {
        decode_video_frame(seg, ts, dataset.info.fps, at).map(|i| (i.width() as usize, i.height() as usize))
    };
    let (segments, timestamps) = checked_video(dataset, feature, expected, size)?;
    Ok(Stream::Video { segments, timestamps })
}

/// A LeRobot depth video, checked as [`video_stream`] checks a camera's (its codes decoded
/// at every episode's last frame).
#[cfg(feature = "video")]
fn depth_video(
    dataset: &LeRobotDataset,
    feature: &str,
    expected: (usize, usize),
    quantization: crate::lerobot::DepthQuantization,
) -> Result<DepthStore> {
    let size = |seg: &crate::lerobot::VideoSegment, ts: f32, at: (Episode, usize, &str)| {
        decode_video_codes(seg, ts, dataset.info.fps, at).map(|c| (c.width, c.height))
    };
    let (segments, timestamps) = checked_video(dataset, feature, expected, size)?;
    Ok(DepthStore::Video { segments, timestamps, quantization })
}

#[cfg(not(feature = "video"))]
fn depth_video(
    dataset: &LeRobotDataset,
    feature: &str,
    _expected: (usize, usize),
    _quantization: crate::lerobot::DepthQuantization,
) -> Result<DepthStore> {
    Err(no_video(dataset, feature))
}

/// The segments and frame timestamps of video `feature`: every timestamp is its frame's time
/// in the episode's segment ([`timestamp_problem`]), and every episode's segment decodes
/// (`size`: the decoded frame's width and height) at its last frame, at the size `info.json`
/// gives.
#[cfg(feature = "video")]
fn checked_video(
    dataset: &LeRobotDataset,
    feature: &str,
    expected: (usize, usize),
    size: impl Fn(&crate::lerobot::VideoSegment, f32, (Episode, usize, &str)) -> Result<(usize, usize)>,
) -> Result<(Segments, Vec<f32>)> {
    let segments = dataset.video_segments(feature)?;
    let timestamps = dataset.read_feature("timestamp")?;
    let fps = dataset.info.fps;
    if timestamps.len() != dataset.info.total_frames {
        return Err(DataError::Stats {
            file: dataset.root.join("meta/info.json").display().to_string(),
            message: format!(
                "feature `timestamp` must hold one value per frame (shape [1]), for video `{feature}`"
            ),
        });
    }
    for e in dataset.episodes.episodes() {
        for (k, frame) in (e.from..e.to).enumerate() {
            let previous = (k > 0).then(|| timestamps[frame - 1]);
            if let Some(problem) = timestamp_problem(k, timestamps[frame], previous, fps) {
                let why = format!("{problem} (video `{feature}` is decoded at each frame's timestamp)");
                return Err(frame_err(dataset, e.index, frame, "timestamp", why));
            }
        }
    }
    for e in dataset.episodes.episodes() {
        let seg = &segments[&e.index];
        let last = timestamps[e.to - 1];
        let (w, h) = size(seg, last, (*e, e.to - 1, feature))?;
        if (w, h) != expected {
            return Err(DataError::Stats {
                file: seg.file.display().to_string(),
                message: format!(
                    "episode {}, field `{feature}`: video is {w}×{h}, but info.json gives {}×{} (width × height)",
                    e.index, expected.0, expected.1
                ),
            });
        }
    }
    Ok((segments, timestamps))
}

#[cfg(not(feature = "video"))]
fn video_stream(dataset: &LeRobotDataset, feature: &str, _expected: (usize, usize)) -> Result<Stream> {
    Err(no_video(dataset, feature))
}

#[cfg(not(feature = "video"))]
fn no_video(dataset: &LeRobotDataset, feature: &str) -> DataError {
    DataError::Stats {
        file: dataset.root.join("meta/info.json").display().to_string(),
        message: format!(
            "feature `{feature}` is a video, and this build has no video support (build gaussvla-data with \
             the `video` feature and FFmpeg's libraries)"
        ),
    }
}

/// The (width, height) of an image or video feature, from its `info.json` shape.
fn feature_size(dataset: &LeRobotDataset, feature: &str) -> Result<(usize, usize)> {
    let f = dataset.feature(feature)?;
    let (h, w) = image_hw(&f.shape, &f.names).ok_or_else(|| DataError::Stats {
        file: dataset.root.join("meta/info.json").display().to_string(),
        message: format!("feature `{feature}`: shape {:?} is not an image shape", f.shape),
    })?;
    Ok((w, h))
}

/// Checks an image or video feature as training does: every image's header, or every frame's
/// timestamp and every episode's video segment decoded at its last frame, at the size
/// `info.json` gives.
pub fn check_visual(dataset: &LeRobotDataset, feature: &str) -> Result<()> {
    let size = feature_size(dataset, feature)?;
    let f = dataset.feature(feature)?;
    match (f.dtype.as_str(), f.depth_quantization) {
        // A depth video's codes, as training reads them.
        ("video", Some(quantization)) => depth_video(dataset, feature, size, quantization).map(|_| ()),
        ("video", None) => video_stream(dataset, feature, size).map(|_| ()),
        _ => read_images(dataset, feature, size, true).map(|_| ()),
    }
}

/// Every frame's image of `feature`, each header checked for the size `info.json` gives: the
/// bytes kept in memory, or (`lazy`) only where each row lies, to be read when sampled.
fn read_images(
    dataset: &LeRobotDataset,
    feature: &str,
    expected: (usize, usize),
    lazy: bool,
) -> Result<ImageStore> {
    let check = |bytes: &[u8]| match crate::camera::encoded_dimensions(bytes) {
        Some((w, h)) if (w as usize, h as usize) == expected => Ok(()),
        Some((w, h)) => Err(format!(
            "image is {w}×{h}, but info.json gives {}×{} (width × height)",
            expected.0, expected.1
        )),
        None => Err("not a decodable image".to_string()),
    };
    Ok(if lazy {
        ImageStore::Lazy {
            feature: feature.to_string(),
            rows: dataset.image_rows(feature, |b, at| check(b).map(|()| at))?,
        }
    } else {
        ImageStore::Memory(dataset.image_rows(feature, |b, _| check(b).map(|()| b.to_vec()))?)
    })
}

/// The encoded images of one feature.
enum ImageStore {
    Memory(Vec<Vec<u8>>),
    /// Read from the data file per sample (datasets larger than `image_memory_mb`).
    Lazy {
        feature: String,
        rows: Vec<crate::lerobot::RowLocation>,
    },
}

impl ImageStore {
    fn get(&self, dataset: &LeRobotDataset, frame: usize) -> Result<std::borrow::Cow<'_, [u8]>> {
        match self {
            ImageStore::Memory(bytes) => Ok(std::borrow::Cow::Borrowed(&bytes[frame])),
            ImageStore::Lazy { feature, rows } => {
                Ok(std::borrow::Cow::Owned(dataset.read_image_at(feature, rows[frame])?))
            }
        }
    }
}

/// Splits episodes into training and validation sets: every `1/val_fraction`-th episode of a
/// seeded shuffle is held out (at least one when `val_fraction > 0` and there are two or more).
pub fn split_episodes(episodes: &[Episode], val_fraction: f64, seed: u64) -> (Vec<Episode>, Vec<Episode>) {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    let mut order: Vec<Episode> = episodes.to_vec();
    order.shuffle(&mut rand::rngs::StdRng::seed_from_u64(seed ^ 0x5eed_da7a));
    let n_val = if val_fraction <= 0.0 || episodes.len() < 2 {
        0
    } else {
        ((episodes.len() as f64 * val_fraction).round() as usize).clamp(1, episodes.len() - 1)
    };
    let mut val = order.split_off(order.len() - n_val);
    order.sort_by_key(|e| e.index);
    val.sort_by_key(|e| e.index);
    (order, val)
}

/// Every global frame of the episodes.
pub fn frames_of(episodes: &[Episode]) -> Vec<usize> {
    episodes.iter().flat_map(|e| e.from..e.to).collect()
}
