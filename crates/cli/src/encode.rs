//! `gaussvla encode`: camera images and an instruction through the frozen encoders to the
//! policy inputs of docs/model.md#inputs, as a safetensors file that `forward` and `sample` read.

use std::collections::HashMap;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};
use gaussvla_data::camera::{
    check_depth_range, decode_depth_units, intrinsics_from_fovy, resize_intrinsics, Mat3,
};
use gaussvla_encoders::pipeline::{EncoderSpec, FrozenEncoders, SensorDepth};
use gaussvla_encoders::RgbImage;
use gaussvla_model::checkpoint;

#[derive(clap::Args)]
pub struct EncoderArgs {
    /// Semantic encoder: a directory in Hugging Face layout or a repository id in the HF cache.
    #[arg(long, default_value = gaussvla_encoders::semantic::DEFAULT_SEMANTIC)]
    pub semantic_encoder: String,
    /// Depth encoder: a directory, an original-repository weights file (.pth / .safetensors), a
    /// repository id, or `none` when every camera has a depth sensor.
    #[arg(long, default_value = gaussvla_encoders::depth::DEFAULT_DEPTH)]
    pub depth_encoder: String,
    /// Language encoder (CLIP with tokenizer.json).
    #[arg(long, default_value = gaussvla_encoders::language::DEFAULT_LANGUAGE)]
    pub language_encoder: String,
}

impl EncoderArgs {
    pub fn spec(&self) -> EncoderSpec {
        EncoderSpec {
            semantic: self.semantic_encoder.clone(),
            depth: (self.depth_encoder != "none").then(|| self.depth_encoder.clone()),
            language: self.language_encoder.clone(),
        }
    }
}

#[derive(clap::Args)]
pub struct EncodeArgs {
    #[command(flatten)]
    pub device: crate::DeviceArg,
    /// One image per camera (PNG), in the policy's camera order.
    #[arg(long, num_args = 1.., required = true)]
    images: Vec<PathBuf>,
    /// The instruction.
    #[arg(long)]
    prompt: String,
    /// K of each camera in pixels of its image: `fovy=DEG` (principal point at the centre),
    /// `fx,fy,cx,cy`, or nine row-major numbers; one for all cameras or one per camera.
    #[arg(long, num_args = 1.., required = true)]
    intrinsics: Vec<String>,
    /// Depth-sensor images registered to the cameras (16-bit PNG or TIFF), one per camera,
    /// `-` for a camera without one (its depth then comes from the depth encoder).
    #[arg(long, num_args = 1..)]
    depth_images: Vec<String>,
    /// Metres per stored depth unit.
    #[arg(long, default_value_t = 0.001)]
    depth_scale: f64,
    #[command(flatten)]
    encoders: EncoderArgs,
    /// Output safetensors (written atomically).
    #[arg(long)]
    out: PathBuf,
}

/// K from `fovy=DEG`, `fx,fy,cx,cy` or nine numbers, for a `width` × `height` image.
pub fn parse_intrinsics(text: &str, width: usize, height: usize) -> Result<Mat3> {
    if let Some(f) = text.strip_prefix("fovy=") {
        let f: f64 =
            f.trim().parse().with_context(|| format!("--intrinsics `{text}`: fovy is not a number"))?;
        if !(f > 0.0 && f < 180.0) {
            bail!("--intrinsics `{text}`: fovy must lie in (0, 180) degrees");
        }
        return Ok(intrinsics_from_fovy(f, width, height));
    }
    let v: Vec<f64> = text
        .split(',')
        .map(|s| s.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .with_context(|| format!("--intrinsics `{text}`: expected fovy=DEG, fx,fy,cx,cy or nine numbers"))?;
    let k = match v.as_slice() {
        [fx, fy, cx, cy] => [[*fx, 0.0, *cx], [0.0, *fy, *cy], [0.0, 0.0, 1.0]],
        [a, b, c, d, e, f, g, h, i] => [[*a, *b, *c], [*d, *e, *f], [*g, *h, *i]],
        _ => bail!("--intrinsics `{text}`: {} numbers; expected 4 (fx,fy,cx,cy) or 9", v.len()),
    };
    gaussvla_data::camera::check_intrinsics(&format!("--intrinsics {text}"), &k, width, height)
        .map_err(anyhow::Error::msg)?;
    Ok(k)
}

pub fn run(args: EncodeArgs, device: &Device) -> Result<()> {
    let m = args.images.len();
    if args.intrinsics.len() != 1 && args.intrinsics.len() != m {
        bail!(
            "--intrinsics: give one for all cameras or one per camera ({m}), got {}",
            args.intrinsics.len()
        );
    }
    if !args.depth_images.is_empty() && args.depth_images.len() != m {
        bail!("--depth-images: give one per camera ({m}, `-` for none), got {}", args.depth_images.len());
    }
    let images = args
        .images
        .iter()
        .map(|p| RgbImage::read(p).map_err(anyhow::Error::from))
        .collect::<Result<Vec<_>>>()?;
    // (path, whether it stores integer units) of each camera's depth image, for the range check.
    let mut sensor_units: Vec<Option<(String, bool)>> = vec![None; m];
    let sensor = (0..m)
        .map(|i| match args.depth_images.get(i).map(String::as_str) {
            None | Some("-") => Ok(None),
            Some(path) => {
                let bytes = std::fs::read(path).with_context(|| format!("reading {path}"))?;
                let (map, integer) = decode_depth_units(&bytes, args.depth_scale)
                    .map_err(|e| anyhow::anyhow!("{path}: {e}"))?;
                sensor_units[i] = Some((path.to_string(), integer));
                Ok(Some(SensorDepth {
                    width: map.width() as usize,
                    height: map.height() as usize,
                    metres: map.into_raw(),
                }))
            }
        })
        .collect::<Result<Vec<_>>>()?;
    // K of each camera in pixels of its image, checked before the encoders load.
    let stored_k = images
        .iter()
        .enumerate()
        .map(|(i, img)| {
            parse_intrinsics(
                &args.intrinsics[if args.intrinsics.len() == 1 { 0 } else { i }],
                img.width,
                img.height,
            )
        })
        .collect::<Result<Vec<_>>>()?;
    let encoders = FrozenEncoders::load(&args.encoders.spec(), DType::F32, device)?;
    let shape = encoders.shape();
    let k_model: Vec<f32> = images
        .iter()
        .zip(&stored_k)
        .flat_map(|(img, k)| {
            resize_intrinsics(k, img.width, img.height, shape.image_size).into_iter().flatten()
        })
        .map(|v| v as f32)
        .collect();
    let features = encoders.encode_frame(&images, &sensor)?;
    let language = encoders.encode_prompt(&args.prompt)?;
    let p = (shape.image_size / shape.patch_size).pow(2);
    // Sensor depth within the physical range training and the server accept.
    for (camera, units) in sensor_units.iter().enumerate() {
        if let Some((path, integer)) = units {
            check_depth_range(&features.depth[camera * p..(camera + 1) * p], *integer, args.depth_scale)
                .map_err(|e| anyhow::anyhow!("{path}: {e}"))?;
        }
    }
    let tensors: HashMap<String, Tensor> = [
        ("semantic", Tensor::from_vec(features.semantic, (1, 1, m, p, shape.d_sem), device)?),
        ("depth", Tensor::from_vec(features.depth, (1, 1, m, p), device)?),
        ("intrinsics", Tensor::from_vec(k_model, (1, m, 3, 3), device)?),
        ("language", Tensor::from_vec(language, (1, shape.d_lang), device)?),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    checkpoint::save_tensors(&args.out, &tensors)?;
    let mut names: Vec<_> = tensors.iter().map(|(k, v)| format!("{k} {:?}", v.dims())).collect();
    names.sort();
    println!("wrote {}: {}", args.out.display(), names.join(", "));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::parse_intrinsics;

    #[test]
    fn intrinsics_options_are_those_of_a_camera() {
        let k = parse_intrinsics("615.2,615.0,320.1,240.3", 640, 480).unwrap();
        assert_eq!(k, [[615.2, 0.0, 320.1], [0.0, 615.0, 240.3], [0.0, 0.0, 1.0]]);
        assert!((parse_intrinsics("fovy=45", 640, 480).unwrap()[1][1] - 579.4).abs() < 0.1);
        for (text, expected) in [
            ("-615,615,320,240", "focal lengths"),
            ("615,0,320,0,615,240,0,0.5,1", "last row must be (0, 0, 1)"),
            ("615,615,9000,240", "principal point"),
            ("615,615,nan,240", "non-finite"),
            ("615,615,320", "3 numbers; expected 4"),
            ("fovy=180", "fovy must lie in (0, 180)"),
        ] {
            let e = parse_intrinsics(text, 640, 480).unwrap_err().to_string();
            assert!(e.contains(&format!("--intrinsics {text}")) || e.contains(&format!("`{text}`")), "{e}");
            assert!(e.contains(expected), "{text}: {e}");
        }
    }
}
