//! The three frozen encoders together, as the paper runs them: camera images and an instruction
//! in, the policy's docs/model.md#inputs inputs out (`semantic`, `depth`, `language`). Depth comes from
//! Depth-Anything-V2 or, for cameras that have one, from a depth sensor.

use candle_core::{DType, Device};
use serde::{Deserialize, Serialize};

use gaussvla_data::source::RawFrame;

use crate::depth::{DepthEncoder, DEFAULT_DEPTH};
use crate::error::{EncoderError, Result};
use crate::language::{LanguageEncoder, DEFAULT_LANGUAGE};
use crate::processor::RgbImage;
use crate::semantic::{SemanticEncoder, DEFAULT_SEMANTIC};

fn default_semantic() -> String {
    DEFAULT_SEMANTIC.into()
}
fn default_language() -> String {
    DEFAULT_LANGUAGE.into()
}
fn default_depth() -> Option<String> {
    Some(DEFAULT_DEPTH.into())
}

/// Which checkpoints to run: local directories, weights files or Hugging Face repository ids
/// (the `[encoders]` section of a training config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderSpec {
    #[serde(default = "default_semantic")]
    pub semantic: String,
    /// Monocular depth; `none` (or absent from the TOML when written as `depth = "none"`) when
    /// every camera has a depth sensor.
    #[serde(default = "default_depth")]
    pub depth: Option<String>,
    #[serde(default = "default_language")]
    pub language: String,
}

impl Default for EncoderSpec {
    fn default() -> Self {
        Self { semantic: default_semantic(), depth: default_depth(), language: default_language() }
    }
}

/// The shapes the policy expects of the encoders.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PolicyShape {
    pub image_size: usize,
    pub patch_size: usize,
    pub d_sem: usize,
    pub d_lang: usize,
}

impl PolicyShape {
    /// The encoder-facing part of a policy's sample shape.
    pub fn of(shape: &gaussvla_data::source::SampleShape) -> Self {
        Self {
            image_size: shape.image_size,
            patch_size: shape.patch_size,
            d_sem: shape.d_sem,
            d_lang: shape.d_lang,
        }
    }
}

/// Depth measured by a sensor for one camera image, in metres, already registered to it
/// (same view; any resolution). Non-finite or non-positive pixels are holes.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorDepth {
    pub width: usize,
    pub height: usize,
    pub metres: Vec<f32>,
}

/// One frame's encodings of M cameras.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameFeatures {
    /// M · P · d_s.
    pub semantic: Vec<f32>,
    /// M · P.
    pub depth: Vec<f32>,
}

/// SigLIP, Depth-Anything-V2 (optional) and CLIP.
pub struct FrozenEncoders {
    pub semantic: SemanticEncoder,
    pub depth: Option<DepthEncoder>,
    pub language: LanguageEncoder,
}

impl FrozenEncoders {
    pub fn load(spec: &EncoderSpec, dtype: DType, device: &Device) -> Result<Self> {
        let semantic = SemanticEncoder::load(&spec.semantic, dtype, device)?;
        let depth = spec
            .depth
            .as_deref()
            .filter(|d| *d != "none")
            .map(|d| DepthEncoder::load(d, dtype, device))
            .transpose()?;
        let language = LanguageEncoder::load(&spec.language, dtype, device)?;
        Ok(Self::new(semantic, depth, language))
    }

    pub fn new(semantic: SemanticEncoder, depth: Option<DepthEncoder>, language: LanguageEncoder) -> Self {
        Self { semantic, depth, language }
    }

    /// The policy shape these encoders produce.
    pub fn shape(&self) -> PolicyShape {
        let c = &self.semantic.config;
        PolicyShape {
            image_size: c.image_size,
            patch_size: c.patch_size,
            d_sem: c.hidden_size,
            d_lang: self.language.dim(),
        }
    }

    /// Fails, naming both values, when the encoders do not produce what `policy` reads.
    pub fn check(&self, policy: &PolicyShape) -> Result<()> {
        let ours = self.shape();
        let pairs = [
            ("image_size", ours.image_size, policy.image_size),
            ("patch_size", ours.patch_size, policy.patch_size),
            ("d_sem", ours.d_sem, policy.d_sem),
            ("d_lang", ours.d_lang, policy.d_lang),
        ];
        for (name, enc, pol) in pairs {
            if enc != pol {
                return Err(EncoderError::Checkpoint(format!(
                    "the encoders give {name} = {enc} but the policy has {name} = {pol}"
                )));
            }
        }
        Ok(())
    }

    /// Semantic features and patch depth of one frame: `images[m]` of camera m (upright, as
    /// the policy sees it), with its sensor depth where it has one.
    pub fn encode_frame(&self, images: &[RgbImage], sensor: &[Option<SensorDepth>]) -> Result<FrameFeatures> {
        if sensor.len() != images.len() {
            return Err(EncoderError::Input(format!(
                "{} images but {} depth entries",
                images.len(),
                sensor.len()
            )));
        }
        let shape = self.shape();
        let semantic = self.semantic.encode(images)?.flatten_all()?.to_vec1::<f32>()?;
        let need_model: Vec<usize> = (0..images.len()).filter(|&m| sensor[m].is_none()).collect();
        let mut predicted = match (&self.depth, need_model.is_empty()) {
            (_, true) => Vec::new(),
            (Some(model), false) => {
                let imgs: Vec<RgbImage> = need_model.iter().map(|&m| images[m].clone()).collect();
                model.predict(&imgs)?
            }
            (None, false) => {
                return Err(EncoderError::Input(format!(
                    "camera {} has no depth sensor and no depth encoder is loaded",
                    need_model[0]
                )))
            }
        }
        .into_iter();
        let mut depth = Vec::with_capacity(images.len() * shape.image_size.pow(2) / shape.patch_size.pow(2));
        for (m, s) in sensor.iter().enumerate() {
            let values = match s {
                Some(s) => gaussvla_data::camera::patch_centre_depth(
                    &s.metres,
                    (s.width, s.height),
                    shape.image_size,
                    shape.patch_size,
                    gaussvla_data::camera::valid_sensor_depth,
                )
                .map_err(|e| EncoderError::Input(format!("camera {m}'s sensor depth: {e}")))?,
                None => predicted
                    .next()
                    .expect("one map per camera without a sensor")
                    .patch_depth(shape.image_size, shape.patch_size)?,
            };
            depth.extend(values);
        }
        Ok(FrameFeatures { semantic, depth })
    }

    /// [`Self::encode_frame`] of a dataset frame as the cameras saw it.
    pub fn encode_raw(&self, raw: RawFrame) -> Result<FrameFeatures> {
        let images = raw
            .images
            .into_iter()
            .map(|img| RgbImage::new(img.width() as usize, img.height() as usize, img.into_raw()))
            .collect::<Result<Vec<_>>>()?;
        let sensor: Vec<Option<SensorDepth>> = raw
            .depth
            .into_iter()
            .map(|d| {
                d.map(|d| SensorDepth {
                    width: d.width() as usize,
                    height: d.height() as usize,
                    metres: d.into_raw(),
                })
            })
            .collect();
        self.encode_frame(&images, &sensor)
    }

    /// The instruction embedding (d_l). Callers that see a prompt again keep it (the server's
    /// prompt cache, the feature cache's `language.safetensors`).
    pub fn encode_prompt(&self, prompt: &str) -> Result<Vec<f32>> {
        Ok(self.language.encode(&[prompt])?.flatten_all()?.to_vec1::<f32>()?)
    }
}
