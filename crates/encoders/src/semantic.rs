//! The semantic stream (paper Eq. 1): SigLIP's vision tower, candle-transformers' `siglip`
//! model, returning the post-layernorm patch states (B, P, d_s) — no pooling head.
//! `google/siglip-so400m-patch14-224` gives P = 256, d_s = 1152.

use candle_core::{DType, Device, Module, Tensor};
use candle_nn::VarBuilder;
use candle_transformers::models::siglip;

use crate::error::{in_checkpoint, parse_file, EncoderError, Result};
use crate::hub::{locate, ModelFiles};
use crate::processor::{ImageProcessor, RgbImage, MAX_IMAGE_SIDE};
use crate::weights::mmap_var_builder;

/// The paper's semantic encoder.
pub const DEFAULT_SEMANTIC: &str = "google/siglip-so400m-patch14-224";

/// SigLIP-SO400M/14 at 224: the vision config of the released checkpoint.
pub fn so400m_patch14_224() -> siglip::VisionConfig {
    siglip::VisionConfig::paligemma_3b_224()
}

/// SigLIP's vision tower with its image processor.
pub struct SemanticEncoder {
    model: siglip::VisionModel,
    pub processor: ImageProcessor,
    pub config: siglip::VisionConfig,
    device: Device,
    dtype: DType,
}

/// The vision config inside a SigLIP `config.json`: `vision_config` of a full model, or the
/// top level of a vision-only one.
pub fn parse_vision_config(text: &str) -> std::result::Result<siglip::VisionConfig, String> {
    let json: serde_json::Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
    let vision = json.get("vision_config").unwrap_or(&json);
    if let Some(t) = vision.get("model_type").and_then(|t| t.as_str()) {
        if t != "siglip_vision_model" {
            return Err(format!("model_type `{t}` is not a SigLIP vision model (siglip_vision_model)"));
        }
    } else if json.get("vision_config").is_none() {
        return Err("neither `vision_config` nor a SigLIP vision model's fields".into());
    }
    let cfg: siglip::VisionConfig =
        serde_json::from_value(vision.clone()).map_err(|e| format!("vision config: {e}"))?;
    check_vision_config(&cfg)?;
    Ok(cfg)
}

/// The checks of [`parse_vision_config`]: every size the tower divides by, strides with or
/// allocates from is in range.
pub fn check_vision_config(cfg: &siglip::VisionConfig) -> std::result::Result<(), String> {
    crate::error::check_heads(cfg.hidden_size, cfg.num_attention_heads, "")?;
    crate::error::check_positive(cfg.intermediate_size, "intermediate_size", "4304 for SO400M")?;
    crate::error::check_positive(cfg.num_hidden_layers, "num_hidden_layers", "27 for SO400M")?;
    crate::error::check_eps(cfg.layer_norm_eps, "layer_norm_eps")?;
    if cfg.num_channels != 3 {
        return Err(format!("`num_channels` is {}; expected 3 (RGB images)", cfg.num_channels));
    }
    if cfg.patch_size == 0 {
        return Err("`patch_size` is 0; expected a positive patch size (14 for SO400M)".into());
    }
    if cfg.image_size == 0 || cfg.image_size > MAX_IMAGE_SIDE {
        return Err(format!(
            "`image_size` is {}; expected 1..={MAX_IMAGE_SIDE} pixels (224 for SO400M)",
            cfg.image_size
        ));
    }
    if !cfg.image_size.is_multiple_of(cfg.patch_size) {
        return Err(format!(
            "image_size {} is not a multiple of patch_size {}",
            cfg.image_size, cfg.patch_size
        ));
    }
    Ok(())
}

impl SemanticEncoder {
    /// Loads from a local directory or a repository id in the Hugging Face cache.
    pub fn load(name: &str, dtype: DType, device: &Device) -> Result<Self> {
        let files = locate(name, &["config.json", "model.safetensors"], "semantic encoder").or_else(|e| {
            locate(name, &["config.json", "model.safetensors.index.json"], "semantic encoder").map_err(|_| e)
        })?;
        Self::from_files(&files, dtype, device)
    }

    pub fn from_files(files: &ModelFiles, dtype: DType, device: &Device) -> Result<Self> {
        let config_path = files.require("config.json")?;
        let config = parse_file(&config_path, parse_vision_config)?;
        let processor = match files.get("preprocessor_config.json") {
            Some(p) => ImageProcessor::read(&p)?,
            None => ImageProcessor::siglip(config.image_size),
        };
        let vb = mmap_var_builder(files, dtype, device)?;
        Self::new(config, processor, vb).map_err(in_checkpoint(&files.name))
    }

    /// Builds the tower from a VarBuilder holding `vision_model.*` (full SigLIP checkpoints and
    /// vision-only ones saved by transformers 4) or the tower's tensors at the root (vision-only
    /// ones saved by transformers 5).
    pub fn new(config: siglip::VisionConfig, processor: ImageProcessor, vb: VarBuilder) -> Result<Self> {
        check_vision_config(&config).map_err(|e| EncoderError::Checkpoint(format!("vision config: {e}")))?;
        let (device, dtype) = (vb.device().clone(), vb.dtype());
        let root =
            if vb.contains_tensor("vision_model.post_layernorm.weight") { vb.pp("vision_model") } else { vb };
        let model = siglip::VisionModel::new(&config, false, root)?;
        let (w, h) = processor.output_size(1, 1);
        if processor.resize.is_some() && (w, h) != (config.image_size, config.image_size) {
            return Err(EncoderError::Checkpoint(format!(
                "the image processor resizes to {w}×{h} but the model's image_size is {}",
                config.image_size
            )));
        }
        Ok(Self { model, processor, config, device, dtype })
    }

    /// P: patches per image.
    pub fn num_patches(&self) -> usize {
        (self.config.image_size / self.config.patch_size).pow(2)
    }

    /// d_s.
    pub fn dim(&self) -> usize {
        self.config.hidden_size
    }

    /// The processor's pixel values (B, 3, S, S).
    pub fn pixel_values(&self, images: &[RgbImage]) -> Result<Tensor> {
        let s = self.config.image_size;
        let mut values = Vec::with_capacity(images.len() * 3 * s * s);
        for image in images {
            let px = self.processor.preprocess(image);
            if (px.width, px.height) != (s, s) {
                return Err(EncoderError::Input(format!(
                    "the processor gave a {}×{} image; the model takes {s}×{s}",
                    px.width, px.height
                )));
            }
            values.extend_from_slice(&px.values);
        }
        Ok(Tensor::from_vec(values, (images.len(), 3, s, s), &self.device)?)
    }

    /// Patch states (B, P, d_s) in f32 for pixel values (B, 3, S, S).
    pub fn forward(&self, pixel_values: &Tensor) -> Result<Tensor> {
        let states = self.model.forward(&pixel_values.to_dtype(self.dtype)?)?;
        Ok(states.to_dtype(DType::F32)?)
    }

    /// Patch states (B, P, d_s) of RGB images of any size.
    pub fn encode(&self, images: &[RgbImage]) -> Result<Tensor> {
        self.forward(&self.pixel_values(images)?)
    }
}
