//! The geometric stream (paper Eq. 2): Depth-Anything-V2 depth maps sampled at the patch
//! centres of the semantic encoder's image.
//!
//! Metric checkpoints (`Depth-Anything-V2-Metric-{Indoor,Outdoor}-*`) give metres, used as they
//! are. Relative checkpoints give affine-invariant *disparity* (larger is nearer, unknown scale
//! and shift); its samples become the `depth` input as `d_r = m / max(disp_r, 0.01·m)` with `m`
//! the median disparity of the image's P samples — a depth with median 1 per image, so that
//! the GST's learned affine correction (Eq. 3) supplies the metric scale. Anything at under a
//! hundredth of the median disparity (sky, far walls) is clamped to 100× the median depth.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use gaussvla_data::camera::{median, patch_centre_depth};

use crate::depth_anything::{hub_name, original_to_hf, DepthAnything, DepthAnythingConfig, DepthSize};
use crate::error::{in_checkpoint, parse_file, EncoderError, Result};
use crate::hub::{locate, ModelFiles};
use crate::processor::{ImageProcessor, RgbImage};
use crate::weights::read_tensors;

/// The paper's depth encoder (ViT-L, relative).
pub const DEFAULT_DEPTH: &str = "depth-anything/Depth-Anything-V2-Large-hf";

/// What a depth map holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DepthUnit {
    /// Affine-invariant inverse depth of a relative model.
    Disparity,
    /// Metres of a metric model.
    Metres,
}

/// One predicted map at the processor's resolution (which keeps the input's aspect ratio).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthMap {
    pub width: usize,
    pub height: usize,
    /// Row-major.
    pub values: Vec<f32>,
    pub unit: DepthUnit,
}

impl DepthMap {
    /// The policy's `depth` input: P values at the patch centres of the `size` × `size`
    /// encoder image (bilinear), disparity converted as the module documentation says.
    pub fn patch_depth(&self, size: usize, patch_size: usize) -> Result<Vec<f32>> {
        let finite = |v: f32| v.is_finite();
        let samples = patch_centre_depth(&self.values, (self.width, self.height), size, patch_size, finite)
            .map_err(EncoderError::Input)?;
        Ok(match self.unit {
            DepthUnit::Metres => samples,
            DepthUnit::Disparity => disparity_to_depth(&samples),
        })
    }
}

/// `d_r = m / max(disp_r, 0.01·m)`, m the median disparity (1 where every sample is 0).
pub fn disparity_to_depth(disparity: &[f32]) -> Vec<f32> {
    let median = if disparity.is_empty() { 0.0 } else { median(&mut disparity.to_vec()) };
    if median <= 0.0 {
        return vec![1.0; disparity.len()];
    }
    disparity.iter().map(|&d| median / d.max(0.01 * median)).collect()
}

/// Depth-Anything-V2 with its image processor.
pub struct DepthEncoder {
    model: DepthAnything,
    pub processor: ImageProcessor,
    device: Device,
    dtype: DType,
}

impl DepthEncoder {
    /// Loads a transformers checkpoint (a directory or repository id with `config.json` and
    /// `model.safetensors`) or an original-repository weights file (`.pth` / `.safetensors`,
    /// `pretrained.*` names), whose architecture comes from a `config.json` beside it or from its
    /// file name (`vits` / `vitb` / `vitl`, `metric_hypersim` → 20 m, `metric_vkitti` → 80 m).
    pub fn load(name: &str, dtype: DType, device: &Device) -> Result<Self> {
        let path = Path::new(name);
        if path.is_file() {
            return Self::load_original(path, dtype, device);
        }
        let files = locate(name, &["config.json", "model.safetensors"], "depth encoder")?;
        Self::from_hf_files(&files, dtype, device)
    }

    fn from_hf_files(files: &ModelFiles, dtype: DType, device: &Device) -> Result<Self> {
        let config_path = files.require("config.json")?;
        let config = read_config(&config_path)?;
        let processor = match files.get("preprocessor_config.json") {
            Some(p) => ImageProcessor::read(&p)?,
            None => ImageProcessor::depth_anything(config.backbone_config.image_size),
        };
        let weights = files.require("model.safetensors")?;
        let tensors = read_tensors(&weights, device)?;
        let tensors = to_hf_names(tensors, &config)?;
        Self::from_tensors(&config, processor, tensors, dtype, device, &weights.display().to_string())
    }

    fn load_original(path: &Path, dtype: DType, device: &Device) -> Result<Self> {
        let dir = path.parent().unwrap_or(Path::new("."));
        let file_name = path.file_name().and_then(|f| f.to_str()).unwrap_or_default().to_lowercase();
        let config = match dir.join("config.json") {
            c if c.is_file() => read_config(&c)?,
            _ => {
                let size = DepthSize::from_name(&file_name).ok_or_else(|| {
                    EncoderError::Checkpoint(format!(
                        "{}: cannot tell the model size from the file name (expected vits, vitb or vitl in it) \
                         and no config.json beside it",
                        path.display()
                    ))
                })?;
                let max_depth = if !file_name.contains("metric") {
                    None
                } else if file_name.contains("hypersim") || file_name.contains("indoor") {
                    Some(20.0)
                } else if file_name.contains("vkitti") || file_name.contains("outdoor") {
                    Some(80.0)
                } else {
                    return Err(EncoderError::Checkpoint(format!(
                        "{}: a metric checkpoint, but neither hypersim/indoor (20 m) nor vkitti/outdoor (80 m) \
                         is in its name; add a config.json with `max_depth` beside it",
                        path.display()
                    )));
                };
                DepthAnythingConfig::released(size, max_depth)
            }
        };
        let processor = match dir.join("preprocessor_config.json") {
            p if p.is_file() => ImageProcessor::read(&p)?,
            _ => ImageProcessor::depth_anything(config.backbone_config.image_size),
        };
        let tensors = read_tensors(path, device)?;
        let tensors = to_hf_names(tensors, &config)?;
        Self::from_tensors(&config, processor, tensors, dtype, device, &path.display().to_string())
    }

    fn from_tensors(
        config: &DepthAnythingConfig,
        processor: ImageProcessor,
        tensors: HashMap<String, Tensor>,
        dtype: DType,
        device: &Device,
        what: &str,
    ) -> Result<Self> {
        let vb = VarBuilder::from_tensors(tensors, dtype, device);
        Self::new(config, processor, vb).map_err(in_checkpoint(what))
    }

    /// Builds the model from a VarBuilder in transformers' naming.
    pub fn new(config: &DepthAnythingConfig, processor: ImageProcessor, vb: VarBuilder) -> Result<Self> {
        let (device, dtype) = (vb.device().clone(), vb.dtype());
        let model = DepthAnything::new(config, vb)?;
        Ok(Self { model, processor, device, dtype })
    }

    pub fn config(&self) -> &DepthAnythingConfig {
        &self.model.config
    }

    pub fn unit(&self) -> DepthUnit {
        match self.model.config.metric_max_depth() {
            Some(_) => DepthUnit::Metres,
            None => DepthUnit::Disparity,
        }
    }

    /// The processor's pixel values (1, 3, h, w) of one image.
    pub fn pixel_values(&self, image: &RgbImage) -> Result<Tensor> {
        let px = self.processor.preprocess(image);
        let p = self.model.config.patch_size;
        if !px.width.is_multiple_of(p) || !px.height.is_multiple_of(p) {
            return Err(EncoderError::Input(format!(
                "the processor gave a {}×{} image, not a multiple of the patch size {p}",
                px.width, px.height
            )));
        }
        Ok(Tensor::from_vec(px.values, (1, 3, px.height, px.width), &self.device)?)
    }

    /// Predicted maps (B, h, w) in f32 for pixel values (B, 3, h, w).
    pub fn forward(&self, pixel_values: &Tensor) -> Result<Tensor> {
        Ok(self.model.forward(&pixel_values.to_dtype(self.dtype)?)?.to_dtype(DType::F32)?)
    }

    /// The backbone's stage states, for debugging.
    pub fn backbone_stages(&self, pixel_values: &Tensor) -> Result<Vec<Tensor>> {
        Ok(self.model.backbone_stages(&pixel_values.to_dtype(self.dtype)?)?)
    }

    /// One depth map per image. On a GPU images of equal size run as one batch; on the CPU one
    /// at a time, which halves the peak memory of two cameras (ViT-L at 518²: 8.9 GB for one
    /// image; two at once were killed at 24 GB); its products are large at batch 1 already.
    pub fn predict(&self, images: &[RgbImage]) -> Result<Vec<DepthMap>> {
        let mut out: Vec<Option<DepthMap>> = vec![None; images.len()];
        let mut groups: Vec<((usize, usize), Vec<usize>)> = Vec::new();
        let batched = !self.device.is_cpu();
        for (i, img) in images.iter().enumerate() {
            let key = (img.width, img.height);
            match groups.iter_mut().find(|(k, _)| batched && *k == key) {
                Some((_, members)) => members.push(i),
                None => groups.push((key, vec![i])),
            }
        }
        for (_, members) in groups {
            let pixels =
                members.iter().map(|&i| self.pixel_values(&images[i])).collect::<Result<Vec<_>>>()?;
            let depth = self.forward(&Tensor::cat(&pixels, 0)?)?;
            let (_, h, w) = depth.dims3()?;
            for (k, &i) in members.iter().enumerate() {
                let values = depth.get(k)?.flatten_all()?.to_vec1::<f32>()?;
                out[i] = Some(DepthMap { width: w, height: h, values, unit: self.unit() });
            }
        }
        Ok(out.into_iter().map(|m| m.expect("every image is in a group")).collect())
    }
}

/// Tensors in either naming, in the names [`DepthAnything`] loads.
fn to_hf_names(
    tensors: HashMap<String, Tensor>,
    config: &DepthAnythingConfig,
) -> Result<HashMap<String, Tensor>> {
    if tensors.keys().any(|k| k.starts_with("pretrained.")) {
        original_to_hf(tensors, config.neck_hidden_sizes.len())
    } else {
        Ok(tensors.into_iter().map(|(k, v)| (hub_name(&k), v)).collect())
    }
}

fn read_config(path: &Path) -> Result<DepthAnythingConfig> {
    parse_file(path, DepthAnythingConfig::parse)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn disparity_becomes_depth_with_median_one() {
        let d = disparity_to_depth(&[2.0, 4.0, 1.0, 0.0, 8.0]);
        assert_eq!(d, vec![1.0, 0.5, 2.0, 100.0, 0.25]);
        assert_eq!(disparity_to_depth(&[0.0, 0.0]), vec![1.0, 1.0]);
        let metric =
            DepthMap { width: 2, height: 2, values: vec![1.0, 2.0, 3.0, 4.0], unit: DepthUnit::Metres };
        assert_eq!(metric.patch_depth(2, 2).unwrap(), vec![2.5]);
        let relative = DepthMap { unit: DepthUnit::Disparity, ..metric };
        assert_eq!(relative.patch_depth(2, 2).unwrap(), vec![1.0]);
    }
}
