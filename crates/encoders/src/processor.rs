//! The Hugging Face image processors the encoders were trained with, read from a checkpoint's
//! `preprocessor_config.json`: `SiglipImageProcessor` (resize to a fixed size) and
//! `DPTImageProcessor` (resize keeping the aspect ratio to a multiple of the patch size), each
//! followed by rescale and mean/std normalisation — computed exactly as the Python processors
//! compute them (Pillow's resampling, f64 rescale then f32 normalisation).

use std::path::Path;

use serde::Deserialize;

use crate::error::{EncoderError, Result};
use crate::resample::{resize_u8, Filter};

/// The largest image side a processor or model config may ask for, in pixels (the released
/// checkpoints take 224 to 896): a config beyond it is malformed, not a request to allocate
/// gigabytes per image.
pub const MAX_IMAGE_SIDE: usize = 4096;

/// An RGB image, interleaved HWC u8, as datasets, simulators and cameras give them.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbImage {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

impl RgbImage {
    pub fn new(width: usize, height: usize, pixels: Vec<u8>) -> Result<Self> {
        let needed = width.checked_mul(height).and_then(|n| n.checked_mul(3));
        if width == 0 || height == 0 || needed != Some(pixels.len()) {
            return Err(EncoderError::Input(format!(
                "an RGB image of {width}×{height} needs {} bytes (HWC u8), got {}",
                needed.map_or_else(|| "more than usize::MAX".to_string(), |n| n.to_string()),
                pixels.len()
            )));
        }
        Ok(Self { width, height, pixels })
    }

    /// Decodes a PNG (or any format the `image` crate's enabled codecs read).
    pub fn read(path: &Path) -> Result<Self> {
        let img = image::open(path)
            .map_err(|e| EncoderError::Input(format!("{}: not a readable image: {e}", path.display())))?
            .into_rgb8();
        let (w, h) = (img.width() as usize, img.height() as usize);
        Self::new(w, h, img.into_raw())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
struct SizeSpec {
    height: Option<usize>,
    width: Option<usize>,
    shortest_edge: Option<usize>,
}

fn default_true() -> bool {
    true
}
fn default_rescale() -> f64 {
    1.0 / 255.0
}
fn default_resample() -> u64 {
    3
}

/// The fields of `preprocessor_config.json` that change the pixels (others are ignored).
#[derive(Debug, Clone, PartialEq, Deserialize)]
struct RawProcessor {
    #[serde(default = "default_true")]
    do_resize: bool,
    size: Option<SizeSpec>,
    #[serde(default = "default_resample")]
    resample: u64,
    #[serde(default = "default_true")]
    do_rescale: bool,
    #[serde(default = "default_rescale")]
    rescale_factor: f64,
    #[serde(default = "default_true")]
    do_normalize: bool,
    image_mean: Option<Vec<f64>>,
    image_std: Option<Vec<f64>>,
    #[serde(default)]
    keep_aspect_ratio: bool,
    #[serde(default)]
    ensure_multiple_of: Option<usize>,
    #[serde(default)]
    do_pad: bool,
    #[serde(default)]
    do_center_crop: bool,
}

/// How the processor chooses the resized size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ResizeRule {
    /// Exactly `width` × `height` (SigLIP).
    Fixed { width: usize, height: usize },
    /// DPT: towards `width` × `height`, optionally keeping the aspect ratio, each side rounded
    /// to a multiple of `multiple`.
    Dpt { width: usize, height: usize, keep_aspect_ratio: bool, multiple: usize },
}

/// One image processor.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageProcessor {
    pub resize: Option<ResizeRule>,
    pub filter: Filter,
    pub rescale: Option<f64>,
    pub mean_std: Option<([f32; 3], [f32; 3])>,
}

/// Images prepared for a vision model: (3, height, width) channel-major f32 per image.
#[derive(Debug, Clone, PartialEq)]
pub struct PixelValues {
    pub width: usize,
    pub height: usize,
    pub values: Vec<f32>,
}

impl ImageProcessor {
    /// SigLIP's processor at `size`: bicubic, rescale 1/255, mean = std = 0.5.
    pub fn siglip(size: usize) -> Self {
        Self {
            resize: Some(ResizeRule::Fixed { width: size, height: size }),
            filter: Filter::Bicubic,
            rescale: Some(1.0 / 255.0),
            mean_std: Some(([0.5; 3], [0.5; 3])),
        }
    }

    /// Depth-Anything-V2's processor at `size` (518 for the released models).
    pub fn depth_anything(size: usize) -> Self {
        Self {
            resize: Some(ResizeRule::Dpt {
                width: size,
                height: size,
                keep_aspect_ratio: true,
                multiple: 14,
            }),
            filter: Filter::Bicubic,
            rescale: Some(1.0 / 255.0),
            mean_std: Some(([0.485, 0.456, 0.406], [0.229, 0.224, 0.225])),
        }
    }

    /// Reads `preprocessor_config.json`.
    pub fn read(path: &Path) -> Result<Self> {
        crate::error::parse_file(path, Self::parse)
    }

    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        let raw: RawProcessor =
            serde_json::from_str(text).map_err(|e| format!("not a processor config: {e}"))?;
        if raw.do_pad {
            return Err("`do_pad: true` is not supported (the released checkpoints do not pad)".into());
        }
        if raw.do_center_crop {
            return Err(
                "`do_center_crop: true` is not supported (crops would break the camera intrinsics)".into()
            );
        }
        let filter = Filter::from_pil(raw.resample)
            .ok_or_else(|| format!("`resample` = {} is not a Pillow filter (0–5)", raw.resample))?;
        let resize = if raw.do_resize {
            let size = raw.size.ok_or("`do_resize` without `size`")?;
            let (width, height) =
                match (size.width, size.height, size.shortest_edge) {
                    (Some(w), Some(h), _) => (w, h),
                    (None, None, Some(_)) => return Err(
                        "`size.shortest_edge` resizing is not supported: give `size.height` and `size.width`"
                            .into(),
                    ),
                    _ => return Err("`size` must give `height` and `width`".into()),
                };
            for (field, side) in [("size.height", height), ("size.width", width)] {
                if side == 0 || side > MAX_IMAGE_SIDE {
                    return Err(format!(
                        "`{field}` is {side}; expected 1..={MAX_IMAGE_SIDE} pixels (224 for SigLIP, 518 for \
                         Depth-Anything-V2)"
                    ));
                }
            }
            if let Some(m) = raw.ensure_multiple_of {
                if m == 0 || m > MAX_IMAGE_SIDE {
                    return Err(format!(
                        "`ensure_multiple_of` is {m}; expected 1..={MAX_IMAGE_SIDE} pixels (14, the patch \
                         size, for Depth-Anything-V2)"
                    ));
                }
            }
            Some(match (raw.keep_aspect_ratio, raw.ensure_multiple_of) {
                (false, None) | (false, Some(1)) => ResizeRule::Fixed { width, height },
                (keep_aspect_ratio, multiple) => {
                    ResizeRule::Dpt { width, height, keep_aspect_ratio, multiple: multiple.unwrap_or(1) }
                }
            })
        } else {
            None
        };
        let mean_std = if raw.do_normalize {
            let three = |v: Option<Vec<f64>>, name: &str| -> std::result::Result<[f32; 3], String> {
                let v = v.ok_or_else(|| format!("`do_normalize` without `{name}`"))?;
                match v.as_slice() {
                    [a, b, c] if v.iter().all(|x| (*x as f32).is_finite()) => {
                        Ok([*a as f32, *b as f32, *c as f32])
                    }
                    [_, _, _] => Err(format!("`{name}` must hold finite values, is {v:?}")),
                    _ => Err(format!("`{name}` must hold 3 values (RGB), holds {}", v.len())),
                }
            };
            let std = three(raw.image_std, "image_std")?;
            if std.iter().any(|s| *s <= 0.0) {
                return Err(format!("`image_std` must be positive, is {std:?}"));
            }
            Some((three(raw.image_mean, "image_mean")?, std))
        } else {
            None
        };
        if raw.do_rescale && !(raw.rescale_factor.is_finite() && raw.rescale_factor > 0.0) {
            return Err(format!(
                "`rescale_factor` is {}; expected a positive factor (1/255 = 0.00392156862745098)",
                raw.rescale_factor
            ));
        }
        Ok(Self { resize, filter, rescale: raw.do_rescale.then_some(raw.rescale_factor), mean_std })
    }

    /// The (width, height) an input of `width` × `height` is resized to.
    pub fn output_size(&self, width: usize, height: usize) -> (usize, usize) {
        match self.resize {
            None => (width, height),
            Some(ResizeRule::Fixed { width, height }) => (width, height),
            Some(ResizeRule::Dpt { width: out_w, height: out_h, keep_aspect_ratio, multiple }) => {
                let (mut scale_h, mut scale_w) = (out_h as f64 / height as f64, out_w as f64 / width as f64);
                if keep_aspect_ratio {
                    // The scale closer to 1 wins (transformers' `get_resize_output_image_size`).
                    if (1.0 - scale_w).abs() < (1.0 - scale_h).abs() {
                        scale_h = scale_w;
                    } else {
                        scale_w = scale_h;
                    }
                }
                (
                    constrain_to_multiple(scale_w * width as f64, multiple),
                    constrain_to_multiple(scale_h * height as f64, multiple),
                )
            }
        }
    }

    /// The resized u8 image, before rescale and normalisation.
    pub fn resized(&self, image: &RgbImage) -> RgbImage {
        let (w, h) = self.output_size(image.width, image.height);
        if (w, h) == (image.width, image.height) {
            return image.clone();
        }
        let pixels = resize_u8(&image.pixels, (image.width, image.height), 3, (w, h), self.filter);
        RgbImage { width: w, height: h, pixels }
    }

    /// Resize, rescale and normalise one image to (3, h, w).
    pub fn preprocess(&self, image: &RgbImage) -> PixelValues {
        let resized = self.resized(image);
        let plane = resized.width * resized.height;
        let mut values = vec![0f32; 3 * plane];
        for (i, px) in resized.pixels.chunks_exact(3).enumerate() {
            for c in 0..3 {
                // transformers rescales in f64 and casts to f32, then normalises in f32.
                let mut v = match self.rescale {
                    Some(factor) => (px[c] as f64 * factor) as f32,
                    None => px[c] as f32,
                };
                if let Some((mean, std)) = &self.mean_std {
                    v = (v - mean[c]) / std[c];
                }
                values[c * plane + i] = v;
            }
        }
        PixelValues { width: resized.width, height: resized.height, values }
    }
}

/// transformers' `constrain_to_multiple_of` (no bounds), with Python's `round` (half to even);
/// never below one multiple.
fn constrain_to_multiple(value: f64, multiple: usize) -> usize {
    let m = multiple.max(1) as f64;
    ((value / m).round_ties_even() * m).max(m) as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dpt_sizes_keep_the_aspect_ratio_on_multiples_of_14() {
        let p = ImageProcessor::depth_anything(518);
        assert_eq!(p.output_size(518, 518), (518, 518));
        // 640×480: 518/480 = 1.079 is closer to 1 than 518/640 = 0.809, so both sides scale by
        // 1.079: 690.7 × 518 → 686 (49 × 14) × 518.
        assert_eq!(p.output_size(640, 480), (686, 518));
        assert_eq!(p.output_size(224, 224), (518, 518));
        let s = ImageProcessor::siglip(224);
        assert_eq!(s.output_size(640, 480), (224, 224));
    }

    #[test]
    fn processor_configs_parse_and_bad_ones_say_why() {
        let siglip = r#"{"do_normalize": true, "do_rescale": true, "do_resize": true,
            "image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5], "resample": 3,
            "rescale_factor": 0.00392156862745098, "size": {"height": 224, "width": 224},
            "image_processor_type": "SiglipImageProcessor"}"#;
        assert_eq!(ImageProcessor::parse(siglip).unwrap(), ImageProcessor::siglip(224));
        let dpt = r#"{"do_normalize": true, "do_rescale": true, "do_resize": true, "do_pad": false,
            "ensure_multiple_of": 14, "image_mean": [0.485, 0.456, 0.406], "keep_aspect_ratio": true,
            "image_std": [0.229, 0.224, 0.225], "resample": 3, "rescale_factor": 0.00392156862745098,
            "size": {"height": 518, "width": 518}}"#;
        assert_eq!(ImageProcessor::parse(dpt).unwrap(), ImageProcessor::depth_anything(518));
        assert!(ImageProcessor::parse(r#"{"size": {"shortest_edge": 224}}"#)
            .unwrap_err()
            .contains("shortest_edge"));
        assert!(ImageProcessor::parse(r#"{"size": {"height": 2, "width": 2}, "resample": 9}"#)
            .unwrap_err()
            .contains("resample"));
        assert!(ImageProcessor::parse(
            r#"{"size": {"height": 2, "width": 2}, "image_mean": [0.5], "image_std": [1, 1, 1]}"#
        )
        .unwrap_err()
        .contains("image_mean"));
        assert!(ImageProcessor::parse("[]").unwrap_err().contains("not a processor config"));
        // The DPT config with the fields of `extra` replaced.
        let with = |extra: &str| {
            let mut json: serde_json::Value = serde_json::from_str(dpt).unwrap();
            let extra: serde_json::Value = serde_json::from_str(&format!("{{{extra}}}")).unwrap();
            for (k, v) in extra.as_object().unwrap() {
                json[k] = v.clone();
            }
            ImageProcessor::parse(&json.to_string())
        };
        assert_eq!(with(r#""ensure_multiple_of": 14"#).unwrap(), ImageProcessor::depth_anything(518));
        for (extra, want) in [
            (r#""size": {"height": 200000, "width": 518}"#, "`size.height` is 200000; expected 1..=4096"),
            (r#""size": {"height": 518, "width": 0}"#, "`size.width` is 0; expected 1..=4096"),
            (r#""ensure_multiple_of": 0"#, "`ensure_multiple_of` is 0; expected 1..=4096"),
            (r#""ensure_multiple_of": 1000000"#, "`ensure_multiple_of` is 1000000"),
            (r#""rescale_factor": -1"#, "`rescale_factor` is -1"),
        ] {
            let err = with(extra).unwrap_err();
            assert!(err.contains(want), "{extra}: {err}");
        }
        assert_eq!(
            with(r#""size": {"height": 4096, "width": 4096}"#).unwrap().output_size(4096, 4096),
            (4102, 4102)
        );
    }

    #[test]
    fn normalisation_follows_the_processor() {
        let p = ImageProcessor::siglip(2);
        let img = RgbImage::new(2, 2, vec![0, 255, 51, 0, 255, 51, 0, 255, 51, 0, 255, 51]).unwrap();
        let v = p.preprocess(&img);
        assert_eq!((v.width, v.height), (2, 2));
        assert_eq!(&v.values[..4], &[-1.0; 4]);
        assert_eq!(&v.values[4..8], &[1.0; 4]);
        assert!((v.values[8] - (-0.6)).abs() < 1e-6);
        assert!(RgbImage::new(2, 2, vec![0; 5]).is_err());
        assert!(RgbImage::new(usize::MAX, 2, vec![])
            .unwrap_err()
            .to_string()
            .contains("more than usize::MAX"));
    }
}
