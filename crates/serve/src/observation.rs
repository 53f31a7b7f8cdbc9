//! Requests → model inputs. A request is a msgpack map of observations whose keys are the
//! feature names of the checkpoint's data config: each camera's RGB image (HWC uint8, any
//! size), its depth (HW or HW1; float metres, or integers times the camera's `depth_scale`),
//! precomputed semantic features or per-frame intrinsics where the config reads them, and the
//! instruction under `prompt`. Every frame goes through the same preparation as in training
//! (`gaussvla_data::camera`): flip, resize to S × S, depth at the patch centres, K through the
//! flip and resize. A model with `proprio_dim` > 0 also reads the robot state under the data
//! config's `state` key (e.g. `observation.state`, float, (proprio_dim)), normalised as in
//! training. A model with world-frame Gaussians (`gst_frame = world`) reads each camera's pose:
//! the data config's fixed `pose`, or the request's array under its `pose_feature` key
//! (camera-to-world, float (4, 4) or (16,), metres). Other keys (the state or poses, for a model
//! that does not read them) are ignored.

use std::collections::{HashMap, VecDeque};
use std::sync::{Arc, Mutex};

use gaussvla_data::camera::{
    check_intrinsics, depth_map, intrinsics_from_fovy, pose_problem, prepare_rgb, sample_patch_depth,
    CameraSpec, IntrinsicsSource, Mat3, PoseSource, TrainedCameras,
};
use gaussvla_data::language::hashed_text_embedding;
use gaussvla_data::source::{SampleShape, SemanticKind};
use gaussvla_encoders::pipeline::{FrozenEncoders, SensorDepth};
use gaussvla_encoders::RgbImage as EncoderImage;
use image::RgbImage;
use rmpv::Value;

use crate::ndarray::{Dtype, NdArray};

/// Key of the instruction text.
pub const PROMPT_KEY: &str = "prompt";
/// Largest image side the server accepts.
pub const MAX_IMAGE_SIDE: usize = 4096;
/// Longest instruction accepted, in bytes of UTF-8 (CLIP reads 77 tokens, a few hundred
/// characters; the hashed stand-in reads the text whole).
pub const MAX_PROMPT_BYTES: usize = 2048;
/// Bytes of instruction texts and embeddings the cache keeps; the oldest go first.
pub const PROMPT_CACHE_BYTES: usize = 8 << 20;
/// Farthest depth accepted, in metres: the training pipeline's bound.
pub use gaussvla_data::camera::MAX_DEPTH_M;
/// Largest magnitude of a precomputed semantic feature.
pub const MAX_FEATURE_ABS: f32 = 1e6;
/// Largest magnitude of a robot-state value (joint angles, positions in metres, grippers).
pub const MAX_STATE_ABS: f32 = 1e6;

/// One time step of all M cameras, prepared for the model.
#[derive(Debug, Clone, PartialEq)]
pub struct PreparedFrame {
    /// M × (3·S·S) pixels in [0, 1], or M × (P·d_s) features.
    pub semantic: Vec<f32>,
    /// M × P depths in metres.
    pub depth: Vec<f32>,
}

/// One request, prepared.
#[derive(Debug, Clone)]
pub struct PreparedObservation {
    pub frame: PreparedFrame,
    /// M × 9, row-major K in pixels of the encoder's image.
    pub intrinsics: Vec<f32>,
    /// d_l.
    pub language: Arc<Vec<f32>>,
    /// proprio_dim, normalised (models that read the robot state).
    pub proprio: Option<Vec<f32>>,
    /// M × 16, each camera's camera-to-world pose (models with `gst_frame = world`).
    pub extrinsics: Option<Vec<f32>>,
}

/// The robot-state key a model reads, and the normalisation of training.
#[derive(Debug, Clone)]
pub struct StateInput {
    pub key: String,
    pub normalizer: gaussvla_data::Normalizer,
}

/// One key of a request: numpy dtype (or `str`), shape (−1 where any size goes) and meaning.
#[derive(Debug, Clone, PartialEq)]
pub struct ObservationKey {
    pub key: String,
    pub dtype: &'static str,
    pub shape: Vec<i64>,
    pub description: String,
    pub required: bool,
}

impl ObservationKey {
    pub fn to_value(&self) -> Value {
        Value::Map(vec![
            (Value::from("dtype"), Value::from(self.dtype)),
            (Value::from("shape"), Value::Array(self.shape.iter().map(|&d| Value::from(d)).collect())),
            (Value::from("description"), Value::from(self.description.as_str())),
            (Value::from("required"), Value::Boolean(self.required)),
        ])
    }
}

impl std::fmt::Display for ObservationKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let optional = if self.required { "" } else { ", optional" };
        write!(f, "`{}` ({} {:?}{optional}: {})", self.key, self.dtype, self.shape, self.description)
    }
}

/// How requests map onto the model's inputs.
pub struct ObservationSpec {
    pub cameras: Vec<CameraSpec>,
    pub shape: SampleShape,
    pub semantic: SemanticKind,
    /// Used when a request has no `prompt`.
    pub default_prompt: Option<String>,
    /// The frozen encoders that turn each request's images and prompt into features, when the
    /// checkpoint was trained on them.
    pub encoders: Option<Arc<FrozenEncoders>>,
    /// The robot state, for a model with `proprio_dim` > 0 (set by [`Self::with_state`]).
    pub state: Option<StateInput>,
    /// Each camera's pose source, for a model that reads poses (else empty).
    poses: Vec<PoseSource>,
    /// Each camera's stored image size in training, when the checkpoint records it.
    pub trained_sizes: Option<Vec<(usize, usize)>>,
    prompts: Mutex<PromptCache>,
}

/// Instruction embeddings by text, bounded by bytes: the oldest entry goes first.
#[derive(Default)]
struct PromptCache {
    entries: HashMap<String, Arc<Vec<f32>>>,
    order: VecDeque<String>,
    bytes: usize,
}

impl PromptCache {
    fn cost(text: &str, embedding: &[f32]) -> usize {
        // The text twice (map key and order), the embedding, and bookkeeping.
        2 * text.len() + 4 * embedding.len() + 128
    }

    fn insert(&mut self, text: &str, embedding: Arc<Vec<f32>>, budget: usize) {
        let cost = Self::cost(text, &embedding);
        if cost > budget || self.entries.contains_key(text) {
            return;
        }
        while self.bytes + cost > budget {
            let Some(old) = self.order.pop_front() else { break };
            if let Some(e) = self.entries.remove(&old) {
                self.bytes -= Self::cost(&old, &e);
            }
        }
        self.bytes += cost;
        self.order.push_back(text.to_string());
        self.entries.insert(text.to_string(), embedding);
    }
}

fn describe(dtype: Dtype, shape: &[usize]) -> String {
    format!("{} {shape:?}", dtype.name())
}

impl ObservationSpec {
    pub fn new(
        cameras: Vec<CameraSpec>,
        shape: SampleShape,
        semantic: SemanticKind,
        default_prompt: Option<String>,
        encoders: Option<Arc<FrozenEncoders>>,
    ) -> Result<Self, String> {
        if cameras.len() != shape.num_cameras {
            return Err(format!(
                "the data config has {} cameras, the model {}",
                cameras.len(),
                shape.num_cameras
            ));
        }
        let depth_model = encoders.as_ref().is_some_and(|e| e.depth.is_some());
        let mut poses = Vec::new();
        for (m, cam) in cameras.iter().enumerate() {
            let what = format!("data.cameras[{m}]");
            cam.intrinsics_source(&what)?;
            // Checked whenever given; kept only for a model that reads poses.
            if shape.needs_extrinsics {
                poses.push(cam.required_pose_source(&what)?);
            } else {
                cam.pose_source(&what)?;
            }
            if shape.needs_depth && cam.depth.is_none() && !depth_model {
                return Err(format!(
                    "data.cameras[{m}] (`{}`) has no depth feature, and the model reads depth",
                    cam.image
                ));
            }
        }
        let semantic = if encoders.is_some() { SemanticKind::Features } else { semantic };
        if let Some(p) = &default_prompt {
            check_prompt(p).map_err(|e| format!("the default prompt: {e}"))?;
        }
        Ok(Self {
            cameras,
            shape,
            semantic,
            default_prompt,
            encoders,
            state: None,
            poses,
            trained_sizes: None,
            prompts: Mutex::default(),
        })
    }

    /// The spec with the robot-state key of a model that reads one (`shape.proprio_dim` > 0);
    /// `normalizer` is training's for that feature.
    pub fn with_state(mut self, state: Option<StateInput>) -> Result<Self, String> {
        match (&state, self.shape.proprio_dim) {
            (None, 0) => {}
            (Some(s), dim) if s.normalizer.dim() == dim && dim > 0 => {}
            (Some(s), dim) => {
                return Err(format!(
                    "the state `{}` is normalised over {} dimensions, the model's proprio_dim is {dim}",
                    s.key,
                    s.normalizer.dim()
                ))
            }
            (None, dim) => {
                return Err(format!(
                    "the model reads a robot state (proprio_dim = {dim}) but data.state is not set"
                ))
            }
        }
        self.state = state;
        Ok(self)
    }

    /// The spec with each camera's stored image size in training (`cameras.json` of a
    /// checkpoint), checked against the cameras.
    pub fn with_trained_cameras(mut self, trained: TrainedCameras) -> Result<Self, String> {
        let keys: Vec<&str> = trained.cameras.iter().map(|c| c.image.as_str()).collect();
        let expected: Vec<&str> = self.cameras.iter().map(|c| c.image.as_str()).collect();
        if keys != expected {
            return Err(format!("it lists the cameras {keys:?}, the data config {expected:?}"));
        }
        if let Some(c) = trained.cameras.iter().find(|c| c.width == 0 || c.height == 0) {
            return Err(format!("camera `{}` has a {}×{} image", c.image, c.width, c.height));
        }
        self.trained_sizes = Some(trained.cameras.iter().map(|c| (c.width, c.height)).collect());
        Ok(self)
    }

    /// Each camera as trained, for a client to configure itself: its image key and stored
    /// size, flip, intrinsics (K of the stored image, the field of view, or the key that
    /// carries K), pose (fixed, or the key that carries it) and depth key with the dtypes and
    /// units it accepts, and whether the model reads the depth and the pose.
    pub fn camera_metadata(&self) -> Value {
        let matrix = |rows: Vec<Vec<f64>>| {
            Value::Array(
                rows.into_iter().map(|r| Value::Array(r.into_iter().map(Value::F64).collect())).collect(),
            )
        };
        let cameras = self.cameras.iter().enumerate().map(|(m, cam)| {
            let mut entry = vec![
                (Value::from("image"), Value::from(cam.image.as_str())),
                (Value::from("flip"), Value::from(cam.flip.name())),
            ];
            let size = self.trained_sizes.as_ref().map(|s| s[m]);
            if let Some((w, h)) = size {
                entry.push((Value::from("width"), Value::from(w as u64)));
                entry.push((Value::from("height"), Value::from(h as u64)));
            }
            match cam.intrinsics_source("camera") {
                Ok(IntrinsicsSource::Fovy(f)) => {
                    entry.push((Value::from("fovy_deg"), Value::F64(f)));
                    if let Some((w, h)) = size {
                        let k = intrinsics_from_fovy(f, w, h);
                        entry.push((
                            Value::from("intrinsics"),
                            matrix(k.iter().map(|r| r.to_vec()).collect()),
                        ));
                    }
                }
                Ok(IntrinsicsSource::Fixed(k)) => {
                    entry.push((Value::from("intrinsics"), matrix(k.iter().map(|r| r.to_vec()).collect())))
                }
                Ok(IntrinsicsSource::Feature(key)) => {
                    entry.push((Value::from("intrinsics_key"), Value::from(key.as_str())))
                }
                Err(_) => {}
            }
            match cam.pose_source("camera") {
                Ok(Some(PoseSource::Fixed(p))) => entry.push((
                    Value::from("pose"),
                    matrix(p.chunks(4).map(|r| r.iter().map(|v| *v as f64).collect()).collect()),
                )),
                Ok(Some(PoseSource::Feature(key))) => {
                    entry.push((Value::from("pose_key"), Value::from(key.as_str())))
                }
                _ => {}
            }
            entry.push((Value::from("reads_pose"), Value::Boolean(!self.poses.is_empty())));
            if let Some(d) = &cam.depth {
                let units = format!("<f4: metres; |u1 or <u2: units of {} m", cam.depth_scale);
                entry.push((Value::from("depth"), Value::from(d.as_str())));
                entry.push((Value::from("depth_scale"), Value::F64(cam.depth_scale)));
                entry.push((
                    Value::from("depth_dtypes"),
                    Value::Array(["<f4", "|u1", "<u2"].map(Value::from).to_vec()),
                ));
                entry.push((Value::from("depth_units"), Value::from(units)));
            }
            entry.push((Value::from("reads_depth"), Value::Boolean(self.shape.needs_depth)));
            if let Some(f) = &cam.semantic {
                entry.push((Value::from("semantic"), Value::from(f.as_str())));
            }
            Value::Map(entry)
        });
        Value::Array(cameras.collect())
    }

    /// The keys a request carries, each with its dtype and shape (for the metadata frame).
    pub fn expected_keys(&self) -> Vec<ObservationKey> {
        let key = |key: &str, dtype: &'static str, shape: &[i64], description: String| ObservationKey {
            key: key.to_string(),
            dtype,
            shape: shape.to_vec(),
            description,
            required: true,
        };
        let mut keys = Vec::new();
        for cam in &self.cameras {
            match (&cam.semantic, self.semantic) {
                (Some(f), SemanticKind::Features) if self.encoders.is_none() => {
                    let (p, d) = (self.shape.num_patches() as i64, self.shape.d_sem as i64);
                    keys.push(key(f, "<f4", &[p, d], "semantic patch features (P, d_s)".into()))
                }
                _ => keys.push(key(&cam.image, "|u1", &[-1, -1, 3], "RGB image (H, W, 3), any size".into())),
            }
            if let (Some(d), true) = (&cam.depth, self.shape.needs_depth) {
                let what = format!(
                    "depth (H, W) of the image's size: <f4 metres, or |u1/<u2 units of {} m",
                    cam.depth_scale
                );
                keys.push(key(d, "<f4", &[-1, -1], what));
            }
            if let Some(k) = &cam.intrinsics_feature {
                keys.push(key(k, "<f4", &[3, 3], "intrinsics K in pixels of the sent image".into()));
            }
        }
        for pose in &self.poses {
            if let PoseSource::Feature(k) = pose {
                let what = "camera-to-world pose, metres, pinhole axes (x right, y down, z ahead)";
                keys.push(key(k, "<f4", &[4, 4], what.into()));
            }
        }
        if let Some(state) = &self.state {
            let dim = self.shape.proprio_dim as i64;
            keys.push(key(
                &state.key,
                "<f4",
                &[dim],
                "robot state (proprio_dim), in the dataset's units".into(),
            ));
        }
        keys.push(ObservationKey {
            required: self.default_prompt.is_none(),
            ..key(PROMPT_KEY, "str", &[], "the instruction".into())
        });
        keys
    }

    /// The instruction embedding of `text` (CLIP's with frozen encoders, else the hashed
    /// stand-in), computed once per distinct text and kept within [`PROMPT_CACHE_BYTES`].
    pub fn language(&self, text: &str) -> Result<Arc<Vec<f32>>, String> {
        check_prompt(text).map_err(|e| format!("`{PROMPT_KEY}`: {e}"))?;
        if let Some(e) = self.prompts.lock().unwrap_or_else(|e| e.into_inner()).entries.get(text) {
            return Ok(e.clone());
        }
        let e = Arc::new(match &self.encoders {
            Some(enc) => enc.encode_prompt(text).map_err(|e| format!("`{PROMPT_KEY}`: {e}"))?,
            None => hashed_text_embedding(text, self.shape.d_lang),
        });
        self.prompts.lock().unwrap_or_else(|e| e.into_inner()).insert(text, e.clone(), PROMPT_CACHE_BYTES);
        Ok(e)
    }

    /// Bytes the instruction cache holds now.
    pub fn prompt_cache_bytes(&self) -> usize {
        self.prompts.lock().unwrap_or_else(|e| e.into_inner()).bytes
    }

    /// Validates and prepares one request (a msgpack map). Errors name the key and what it
    /// should hold.
    pub fn prepare(&self, request: &Value) -> Result<PreparedObservation, String> {
        let Value::Map(entries) = request else {
            return Err(format!("a request must be a msgpack map of observations, got {}", kind_of(request)));
        };
        let mut map: HashMap<&str, &Value> = HashMap::with_capacity(entries.len());
        for (k, v) in entries {
            let key = match k {
                Value::String(s) => s.as_str(),
                Value::Binary(b) => std::str::from_utf8(b).ok(),
                _ => None,
            }
            .ok_or_else(|| format!("request keys must be strings, got {}", kind_of(k)))?;
            map.insert(key, v);
        }
        let array = |key: &str| -> Result<NdArray, String> {
            let v = map.get(key).ok_or_else(|| self.missing(key))?;
            NdArray::from_value(v)
                .map_err(|e| format!("`{key}`: {e}"))?
                .ok_or_else(|| format!("`{key}`: expected a numpy array, got {}", kind_of(v)))
        };
        // The instruction first: it is cheap to check, and its embedding is usually cached.
        let language = match map.get(PROMPT_KEY) {
            Some(Value::String(text)) => self.language(
                text.as_str().ok_or_else(|| format!("`{PROMPT_KEY}`: the instruction is not valid UTF-8"))?,
            )?,
            Some(other) => return Err(format!("`{PROMPT_KEY}`: expected a string, got {}", kind_of(other))),
            None => self.language(self.default_prompt.as_deref().ok_or_else(|| self.missing(PROMPT_KEY))?)?,
        };
        let s = &self.shape;
        let (size, p) = (s.image_size, s.num_patches());
        let mut frame = PreparedFrame {
            semantic: Vec::with_capacity(s.num_cameras * 3 * size * size),
            depth: Vec::with_capacity(s.num_cameras * p),
        };
        let mut intrinsics = Vec::with_capacity(s.num_cameras * 9);
        // With frozen encoders: each camera's upright image and sensor depth, encoded together.
        let mut raw_images = Vec::new();
        let mut sensor = Vec::new();
        for cam in &self.cameras {
            // The sent image's size (the size K from a field of view refers to); with
            // precomputed features, that of the depth map, else the encoder's.
            let image_size = match (&cam.semantic, self.semantic) {
                _ if self.encoders.is_some() => {
                    let mut img = rgb_image(&cam.image, &array(&cam.image)?)?;
                    let dims = (img.width() as usize, img.height() as usize);
                    cam.flip.apply(&mut img);
                    raw_images
                        .push(EncoderImage::new(dims.0, dims.1, img.into_raw()).map_err(|e| e.to_string())?);
                    sensor.push(match (&cam.depth, s.needs_depth) {
                        (Some(key), true) => {
                            let mut depth = depth_image(key, &array(key)?, cam.depth_scale, Some(dims))?;
                            cam.flip.apply(&mut depth);
                            Some(SensorDepth { width: dims.0, height: dims.1, metres: depth.into_raw() })
                        }
                        _ => None,
                    });
                    Some(dims)
                }
                (Some(key), SemanticKind::Features) => {
                    let a = array(key)?;
                    let want = [p, s.d_sem];
                    if a.dtype != Dtype::F32 || a.shape != want {
                        return Err(format!(
                            "`{key}`: expected <f4 {want:?} semantic patch features, got {}",
                            describe(a.dtype, &a.shape)
                        ));
                    }
                    frame.semantic.extend(bounded(key, a.to_f32(), MAX_FEATURE_ABS)?);
                    None
                }
                _ => {
                    let img = rgb_image(&cam.image, &array(&cam.image)?)?;
                    let prepared = prepare_rgb(img, cam.flip, size);
                    frame.semantic.extend(prepared.pixels);
                    Some(prepared.stored_size)
                }
            };
            let depth_size = match (&cam.depth, s.needs_depth) {
                _ if self.encoders.is_some() => None,
                (Some(key), true) => {
                    let a = array(key)?;
                    let mut depth = depth_image(key, &a, cam.depth_scale, image_size)?;
                    let dims = (depth.width() as usize, depth.height() as usize);
                    let patch_depth = sample_patch_depth(&mut depth, cam.flip, size, s.patch_size)
                        .map_err(|e| format!("`{key}`: {e}"))?;
                    frame.depth.extend(patch_depth);
                    Some(dims)
                }
                _ => {
                    frame.depth.extend(std::iter::repeat_n(1.0, p));
                    None
                }
            };
            let (width, height) = image_size.or(depth_size).unwrap_or((size, size));
            let stored_k = match cam.intrinsics_source("camera")? {
                IntrinsicsSource::Fovy(f) => intrinsics_from_fovy(f, width, height),
                IntrinsicsSource::Fixed(k) => k,
                IntrinsicsSource::Feature(key) => {
                    let k = intrinsics_matrix(&key, &array(&key)?)?;
                    check_intrinsics(&key, &k, width, height)?;
                    k
                }
            };
            let k = cam.model_intrinsics(&stored_k, width, height, size);
            intrinsics.extend(k.iter().flatten().map(|v| *v as f32));
        }
        if let Some(enc) = &self.encoders {
            let features = enc.encode_frame(&raw_images, &sensor).map_err(|e| e.to_string())?;
            frame = PreparedFrame { semantic: features.semantic, depth: features.depth };
        }
        let proprio = match &self.state {
            Some(state) => {
                let key = state.key.as_str();
                let a = array(key)?;
                let dim = self.shape.proprio_dim;
                if !a.dtype.is_float() || !(a.shape == [dim] || a.shape == [1, dim]) {
                    return Err(format!(
                        "`{key}`: expected the robot state as <f4 [{dim}], got {}",
                        describe(a.dtype, &a.shape)
                    ));
                }
                let mut values = bounded(key, a.to_f32(), MAX_STATE_ABS)?;
                state.normalizer.normalize(&mut values);
                Some(values)
            }
            None => None,
        };
        let extrinsics = match self.poses.is_empty() {
            true => None,
            false => {
                let mut values = Vec::with_capacity(16 * self.poses.len());
                for pose in &self.poses {
                    match pose {
                        PoseSource::Fixed(p) => values.extend_from_slice(p),
                        PoseSource::Feature(key) => values.extend(camera_pose(key, &array(key)?)?),
                    }
                }
                Some(values)
            }
        };
        Ok(PreparedObservation { frame, intrinsics, language, proprio, extrinsics })
    }

    fn missing(&self, key: &str) -> String {
        let keys: Vec<String> = self.expected_keys().iter().map(ToString::to_string).collect();
        format!("the request has no `{key}`; the server expects {}", keys.join(", "))
    }
}

fn kind_of(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "a boolean",
        Value::Integer(_) => "an integer",
        Value::F32(_) | Value::F64(_) => "a float",
        Value::String(_) => "a string",
        Value::Binary(_) => "binary data",
        Value::Array(_) => "a list",
        Value::Map(_) => "a map",
        Value::Ext(..) => "an extension value",
    }
}

/// `values`, when each is finite and at most `max` in magnitude.
fn bounded(key: &str, values: Vec<f32>, max: f32) -> Result<Vec<f32>, String> {
    match values.iter().position(|v| v.is_nan() || v.abs() > max) {
        Some(i) => Err(format!(
            "`{key}`: element {i} is {} (values must be finite, within ±{})",
            readable(values[i]),
            readable(max)
        )),
        None => Ok(values),
    }
}

/// A number as a person reads it: 1e38 rather than 39 digits.
fn readable(v: f32) -> String {
    if v.abs() >= 1e6 {
        format!("{v:e}")
    } else {
        v.to_string()
    }
}

/// An instruction the server accepts: at most [`MAX_PROMPT_BYTES`].
pub(crate) fn check_prompt(text: &str) -> Result<(), String> {
    if text.len() > MAX_PROMPT_BYTES {
        return Err(format!(
            "the instruction is {} bytes long; at most {MAX_PROMPT_BYTES} are accepted (CLIP reads 77 tokens)",
            text.len()
        ));
    }
    Ok(())
}

/// A camera-to-world pose: float (4, 4) or (16,), checked by [`pose_problem`].
fn camera_pose(key: &str, a: &NdArray) -> Result<Vec<f32>, String> {
    if !a.dtype.is_float() || !(a.shape == [4, 4] || a.shape == [16]) {
        return Err(format!(
            "`{key}`: expected a camera-to-world pose <f4 [4, 4], got {}",
            describe(a.dtype, &a.shape)
        ));
    }
    let pose = a.to_f32();
    match pose_problem(&pose) {
        Some(p) => Err(format!("`{key}`: the pose {p}")),
        None => Ok(pose),
    }
}

fn check_side(key: &str, h: usize, w: usize) -> Result<(), String> {
    if h == 0 || w == 0 || h > MAX_IMAGE_SIDE || w > MAX_IMAGE_SIDE {
        return Err(format!("`{key}`: image of {h}×{w} pixels (each side must be 1 … {MAX_IMAGE_SIDE})"));
    }
    Ok(())
}

/// An HWC uint8 RGB image.
fn rgb_image(key: &str, a: &NdArray) -> Result<RgbImage, String> {
    let (h, w) = match (a.dtype, a.shape.as_slice()) {
        (Dtype::U8, &[h, w, 3]) => (h, w),
        _ => {
            return Err(format!(
                "`{key}`: expected an RGB image |u1 [H, W, 3] (height, width, channel), got {}",
                describe(a.dtype, &a.shape)
            ))
        }
    };
    check_side(key, h, w)?;
    RgbImage::from_raw(w as u32, h as u32, a.data.clone())
        .ok_or_else(|| format!("`{key}`: inconsistent image size"))
}

/// A depth map in metres, of the camera image's size.
fn depth_image(
    key: &str,
    a: &NdArray,
    scale: f64,
    image_size: Option<(usize, usize)>,
) -> Result<image::ImageBuffer<image::Luma<f32>, Vec<f32>>, String> {
    let (h, w) = match a.shape.as_slice() {
        &[h, w] | &[h, w, 1] => (h, w),
        _ => {
            return Err(format!("`{key}`: expected a depth map [H, W] or [H, W, 1], got shape {:?}", a.shape))
        }
    };
    check_side(key, h, w)?;
    if let Some((width, height)) = image_size.filter(|&dims| dims != (w, h)) {
        return Err(format!(
            "`{key}`: depth is {h}×{w} but its camera image is {height}×{width} (height × width)"
        ));
    }
    let values = match a.dtype {
        Dtype::F32 | Dtype::F64 => a.to_f32(),
        Dtype::U8 | Dtype::U16 => a.to_f32().into_iter().map(|v| (v as f64 * scale) as f32).collect(),
        other => {
            return Err(format!(
                "`{key}`: depth must be <f4/<f8 metres or |u1/<u2 units of {scale} m, got {}",
                other.name()
            ))
        }
    };
    // NaN, +inf and 0 mark pixels without a measurement; anything else must be a distance.
    let corrupt = |v: f32| v < 0.0 || (v.is_finite() && v > MAX_DEPTH_M);
    if let Some(i) = values.iter().position(|&v| corrupt(v)) {
        return Err(format!(
            "`{key}`: pixel (row {}, column {}) holds {} m; depth must be within 0 … {MAX_DEPTH_M} m (0, NaN \
             or +inf mark a pixel without a measurement)",
            i / w,
            i % w,
            readable(values[i])
        ));
    }
    depth_map(w as u32, h as u32, values).map_err(|e| format!("`{key}`: {e}"))
}

/// A 3×3 K from a [3, 3] or [9] float array.
fn intrinsics_matrix(key: &str, a: &NdArray) -> Result<Mat3, String> {
    if !a.dtype.is_float() || !(a.shape == [3, 3] || a.shape == [9]) {
        return Err(format!("`{key}`: expected intrinsics <f4 [3, 3], got {}", describe(a.dtype, &a.shape)));
    }
    let v = bounded(key, a.to_f32(), f32::MAX)?;
    Ok([[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]].map(|r| r.map(f64::from)))
}

impl ObservationSpec {
    /// A valid request of this spec: random `size` × `size` images, depth 1 m (f32), features,
    /// intrinsics or poses where the config reads them, and `prompt`. For load tests and examples.
    pub fn example_request(&self, size: usize, prompt: &str, seed: u64) -> Value {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let mut byte = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 56) as u8
        };
        let mut entries = Vec::new();
        for cam in &self.cameras {
            match (&cam.semantic, self.semantic) {
                (Some(key), SemanticKind::Features) => {
                    let (p, d) = (self.shape.num_patches(), self.shape.d_sem);
                    let values: Vec<f32> = (0..p * d).map(|_| byte() as f32 / 255.0 - 0.5).collect();
                    entries.push((Value::from(key.as_str()), NdArray::from_f32(&[p, d], &values).to_value()));
                }
                _ => {
                    let data = (0..size * size * 3).map(|_| byte()).collect();
                    let img = NdArray { dtype: Dtype::U8, shape: vec![size, size, 3], data };
                    entries.push((Value::from(cam.image.as_str()), img.to_value()));
                }
            }
            if let Some(key) = &cam.depth {
                let depth = NdArray::from_f32(&[size, size], &vec![1.0; size * size]);
                entries.push((Value::from(key.as_str()), depth.to_value()));
            }
            if let Some(key) = &cam.intrinsics_feature {
                let k = intrinsics_from_fovy(60.0, size, size);
                let values: Vec<f32> = k.iter().flatten().map(|v| *v as f32).collect();
                entries.push((Value::from(key.as_str()), NdArray::from_f32(&[3, 3], &values).to_value()));
            }
        }
        for pose in &self.poses {
            if let PoseSource::Feature(key) = pose {
                // A camera 1 m above the origin, looking down.
                let values =
                    [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 1.0];
                entries.push((Value::from(key.as_str()), NdArray::from_f32(&[4, 4], &values).to_value()));
            }
        }
        if let Some(state) = &self.state {
            let values: Vec<f32> = (0..self.shape.proprio_dim).map(|_| byte() as f32 / 255.0 - 0.5).collect();
            let array = NdArray::from_f32(&[values.len()], &values);
            entries.push((Value::from(state.key.as_str()), array.to_value()));
        }
        entries.push((Value::from(PROMPT_KEY), Value::from(prompt)));
        Value::Map(entries)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use gaussvla_data::camera::{Flip, Mat4};

    #[test]
    fn the_prompt_cache_stays_within_its_bytes() {
        let mut cache = PromptCache::default();
        let embedding = Arc::new(vec![0.5f32; 64]);
        let budget = 10 * PromptCache::cost(&"p".repeat(100), &embedding);
        for i in 0..1000 {
            let text = format!("{i:0100}");
            cache.insert(&text, embedding.clone(), budget);
            assert!(cache.bytes <= budget, "{} > {budget} after {i}", cache.bytes);
            assert_eq!(cache.entries.len(), cache.order.len());
        }
        // The newest ten are kept, the oldest gone; the byte count is exact.
        assert_eq!(cache.entries.len(), 10);
        assert!(cache.entries.contains_key(&format!("{:0100}", 999)));
        assert!(!cache.entries.contains_key(&format!("{:0100}", 989)));
        let exact: usize = cache.entries.iter().map(|(t, e)| PromptCache::cost(t, e)).sum();
        assert_eq!(cache.bytes, exact);
        // An entry larger than the whole budget is not kept, and evicts nothing.
        let before = cache.bytes;
        cache.insert(&"q".repeat(budget), embedding.clone(), budget);
        assert!(!cache.entries.contains_key(&"q".repeat(budget)) && cache.bytes == before);
        // Re-inserting a cached text changes nothing.
        let before = cache.bytes;
        cache.insert(&format!("{:0100}", 999), embedding, budget);
        assert_eq!(cache.bytes, before);
        assert!(check_prompt(&"é".repeat(MAX_PROMPT_BYTES / 2)).is_ok());
        assert!(check_prompt(&"é".repeat(MAX_PROMPT_BYTES / 2 + 1)).unwrap_err().contains("2050 bytes"));
    }

    fn world_shape() -> SampleShape {
        SampleShape {
            t_obs: 1,
            num_cameras: 2,
            image_size: 16,
            patch_size: 4,
            d_sem: 8,
            d_lang: 16,
            horizon: 4,
            action_dim: 3,
            needs_depth: true,
            proprio_dim: 0,
            needs_extrinsics: true,
        }
    }

    #[test]
    fn poses_come_from_the_config_or_the_request_and_are_described() {
        let fixed: Mat4 =
            [[0.0, -1.0, 0.0, 0.3], [1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.5], [0.0, 0.0, 0.0, 1.0]];
        let camera = |image: &str, fovy| CameraSpec {
            depth: Some(format!("{image}_depth")),
            depth_scale: 0.001,
            ..CameraSpec::new(image, fovy)
        };
        let cameras = vec![
            CameraSpec { pose: Some(fixed), flip: Flip::Rotate180, ..camera("a", 60.0) },
            CameraSpec { pose_feature: Some("b_pose".into()), ..camera("b", 45.0) },
        ];
        let spec =
            ObservationSpec::new(cameras.clone(), world_shape(), SemanticKind::Pixels, None, None).unwrap();
        let request = spec.example_request(16, "go", 3);
        let prepared = spec.prepare(&request).unwrap();
        let poses = prepared.extrinsics.unwrap();
        // Camera a: the config's fixed pose; camera b: the request's (example_request's).
        let fixed_values: Vec<f32> = fixed.iter().flatten().map(|v| *v as f32).collect();
        assert_eq!(&poses[..16], &fixed_values[..]);
        let Value::Map(entries) = &request else { unreachable!() };
        let sent = entries.iter().find(|(k, _)| k.as_str() == Some("b_pose")).unwrap();
        assert_eq!(&poses[16..], &NdArray::from_value(&sent.1).unwrap().unwrap().to_f32()[..]);
        assert!(spec.expected_keys().iter().any(|k| k.key == "b_pose" && k.shape == [4, 4]));
        // Each camera described as trained.
        let spec = spec.with_trained_cameras(TrainedCameras {
            cameras: vec![
                gaussvla_data::camera::TrainedCamera { image: "a".into(), width: 64, height: 48 },
                gaussvla_data::camera::TrainedCamera { image: "b".into(), width: 32, height: 32 },
            ],
        });
        let text = spec.unwrap().camera_metadata().to_string().replace(' ', "");
        for part in [
            "\"flip\":\"rotate180\"",
            "\"width\":64",
            "\"height\":48",
            "\"pose\":[[0,-1,0,0.3",
            "\"pose_key\":\"b_pose\"",
            "\"depth\":\"a_depth\"",
        ] {
            assert!(text.contains(part), "{part} not in {text}");
        }
        // K of the trained 64 × 48 image from fovy 60°: f = 24 / tan 30°.
        assert!(text.contains("\"intrinsics\":[[41.569219381653"), "{text}");
        // A camera-frame model needs no pose, and a world-frame one without a pose is refused.
        let plain = ObservationSpec::new(
            vec![camera("a", 60.0), camera("b", 45.0)],
            SampleShape { needs_extrinsics: false, ..world_shape() },
            SemanticKind::Pixels,
            None,
            None,
        )
        .unwrap();
        assert!(plain.prepare(&plain.example_request(16, "go", 1)).unwrap().extrinsics.is_none());
        let e = ObservationSpec::new(
            vec![camera("a", 60.0), camera("b", 45.0)],
            world_shape(),
            SemanticKind::Pixels,
            None,
            None,
        )
        .err()
        .unwrap();
        assert!(e.contains("data.cameras[0]") && e.contains("gst_frame = world"), "{e}");
        // Trained sizes of other cameras are refused.
        let mismatch = TrainedCameras {
            cameras: vec![gaussvla_data::camera::TrainedCamera { image: "z".into(), width: 8, height: 8 }],
        };
        let spec = ObservationSpec::new(cameras, world_shape(), SemanticKind::Pixels, None, None).unwrap();
        assert!(spec.with_trained_cameras(mismatch).err().unwrap().contains("lists the cameras"));
    }
}
