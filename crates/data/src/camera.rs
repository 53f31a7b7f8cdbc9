//! Cameras of the data config: which dataset image feature feeds each of the model's M cameras,
//! the flip that brings the stored image upright, the pinhole intrinsics, the camera's pose (for
//! world-frame Gaussians) and the depth source, and the per-frame preprocessing — decode, flip, resize to the encoder's square image, sample
//! depth at the patch centres (paper Eq. 2) — with K carried through each step.

pub use gaussvla_model::interface::pose_problem;
use image::{imageops, DynamicImage, ImageBuffer, Luma, RgbImage};
use serde::{Deserialize, Serialize};

/// A flip or rotation applied to the stored image before the model sees it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Flip {
    #[default]
    None,
    /// Mirror left–right.
    Horizontal,
    /// Mirror top–bottom.
    Vertical,
    /// Rotate by 180° (simulators that render upside-down).
    Rotate180,
}

impl Flip {
    /// The name the data config uses.
    pub fn name(self) -> &'static str {
        match self {
            Flip::None => "none",
            Flip::Horizontal => "horizontal",
            Flip::Vertical => "vertical",
            Flip::Rotate180 => "rotate180",
        }
    }

    fn mirrors(self) -> (bool, bool) {
        match self {
            Flip::None => (false, false),
            Flip::Horizontal => (true, false),
            Flip::Vertical => (false, true),
            Flip::Rotate180 => (true, true),
        }
    }

    /// The intrinsics of the flipped image of a `width` × `height` image with intrinsics `k`:
    /// a mirror maps the continuous coordinate u to W − u, so K' = F·K.
    pub fn apply_to_intrinsics(self, k: &Mat3, width: usize, height: usize) -> Mat3 {
        let (h, v) = self.mirrors();
        let f = [
            [if h { -1.0 } else { 1.0 }, 0.0, if h { width as f64 } else { 0.0 }],
            [0.0, if v { -1.0 } else { 1.0 }, if v { height as f64 } else { 0.0 }],
            [0.0, 0.0, 1.0],
        ];
        matmul(&f, k)
    }

    /// Flips an image (RGB or depth) in place.
    pub fn apply<P: image::Pixel>(self, img: &mut ImageBuffer<P, Vec<P::Subpixel>>) {
        let (h, v) = self.mirrors();
        if h {
            imageops::flip_horizontal_in_place(img);
        }
        if v {
            imageops::flip_vertical_in_place(img);
        }
    }
}

pub type Mat3 = [[f64; 3]; 3];

fn matmul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

/// The pinhole K of a `width` × `height` image with vertical field of view `fovy_deg`
/// (square pixels, principal point at the centre): f = H / (2 tan(fovy / 2)).
pub fn intrinsics_from_fovy(fovy_deg: f64, width: usize, height: usize) -> Mat3 {
    let f = 0.5 * height as f64 / (fovy_deg.to_radians() / 2.0).tan();
    [[f, 0.0, width as f64 / 2.0], [0.0, f, height as f64 / 2.0], [0.0, 0.0, 1.0]]
}

/// A pinhole K of a `width` × `height` image within physical ranges: finite, last row
/// (0, 0, 1), focal lengths from 0.005 to 200 image sides (fields of view from about 180° down
/// to 0.3°), skew below the focal length, principal point within one side of the image.
pub fn check_intrinsics(key: &str, k: &Mat3, width: usize, height: usize) -> Result<(), String> {
    let side = width.max(height).max(1) as f64;
    let [[fx, skew, cx], [zero_x, fy, cy], last] = *k;
    let problem = if k.iter().flatten().any(|v| !v.is_finite()) {
        Some("it holds a non-finite value".to_string())
    } else if zero_x != 0.0 || last != [0.0, 0.0, 1.0] {
        Some("its last row must be (0, 0, 1) and K[1][0] zero".to_string())
    } else if [fx, fy].iter().any(|&f| !(0.005 * side..=200.0 * side).contains(&f)) {
        Some(format!("focal lengths {fx} and {fy} px must be within 0.005 … 200 × {side} px"))
    } else if skew.abs() >= fx {
        Some(format!("the skew {skew} must be smaller than fx = {fx}"))
    } else if !(-side..=2.0 * side).contains(&cx) || !(-side..=2.0 * side).contains(&cy) {
        Some(format!("the principal point ({cx}, {cy}) lies more than one side outside the image"))
    } else {
        None
    };
    match problem {
        Some(p) => Err(format!("`{key}`: not a camera's intrinsics for a {width}×{height} image: {p}")),
        None => Ok(()),
    }
}

/// K of the image resized from `width` × `height` to `size` × `size`.
pub fn resize_intrinsics(k: &Mat3, width: usize, height: usize, size: usize) -> Mat3 {
    let (sx, sy) = (size as f64 / width as f64, size as f64 / height as f64);
    matmul(&[[sx, 0.0, 0.0], [0.0, sy, 0.0], [0.0, 0.0, 1.0]], k)
}

/// One model camera of the data config.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    /// The dataset's image feature, e.g. `observation.images.top`.
    pub image: String,
    /// Flip applied to the stored image (and its depth) before the model sees it.
    #[serde(default)]
    pub flip: Flip,
    /// A numeric feature of precomputed semantic patch features (P × d_s per frame), used
    /// instead of encoding `image` with the trainable patch encoder.
    #[serde(default)]
    pub semantic: Option<String>,
    /// The dataset's depth feature (`is_depth_map`) registered to this camera. Without one,
    /// only the `flat2d` variant, which ignores depth, can train.
    #[serde(default)]
    pub depth: Option<String>,
    /// Metres per stored depth unit (0.001 for 16-bit millimetres).
    #[serde(default = "default_depth_scale")]
    pub depth_scale: f64,
    /// Vertical field of view in degrees (principal point at the centre) …
    #[serde(default)]
    pub fovy_deg: Option<f64>,
    /// … or K in pixels of the stored image …
    #[serde(default)]
    pub intrinsics: Option<Mat3>,
    /// … or a per-frame numeric feature holding K (9 values, row-major, stored-image pixels).
    #[serde(default)]
    pub intrinsics_feature: Option<String>,
    /// The camera's fixed pose: camera-to-world (4 × 4, metres) in the pinhole axes K uses
    /// (x right, y down, z ahead) of the stored image; flips and resizes leave it as it is …
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose: Option<Mat4>,
    /// … or a per-frame numeric feature holding it (16 values, row-major). Models with
    /// `gst_frame = world` read one of the two; others ignore them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose_feature: Option<String>,
}

pub type Mat4 = [[f64; 4]; 4];

/// Where a camera's pose comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum PoseSource {
    /// 16 values, row-major, checked.
    Fixed([f32; 16]),
    Feature(String),
}

fn default_depth_scale() -> f64 {
    1.0
}

/// Where a camera's K comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum IntrinsicsSource {
    Fixed(Mat3),
    Fovy(f64),
    Feature(String),
}

impl CameraSpec {
    /// A camera fed by `image`, upright, with vertical field of view `fovy_deg`.
    pub fn new(image: &str, fovy_deg: f64) -> Self {
        Self {
            image: image.to_string(),
            flip: Flip::None,
            semantic: None,
            depth: None,
            depth_scale: 1.0,
            fovy_deg: Some(fovy_deg),
            intrinsics: None,
            intrinsics_feature: None,
            pose: None,
            pose_feature: None,
        }
    }

    /// The pose source given, if any (a fixed pose checked by [`pose_problem`]); `what` names
    /// the camera in errors.
    pub fn pose_source(&self, what: &str) -> Result<Option<PoseSource>, String> {
        match (&self.pose, &self.pose_feature) {
            (Some(pose), None) => {
                let values: [f32; 16] = std::array::from_fn(|k| pose[k / 4][k % 4] as f32);
                match pose_problem(&values) {
                    Some(p) => Err(format!("{what}: `pose` {p}")),
                    None => Ok(Some(PoseSource::Fixed(values))),
                }
            }
            (None, Some(f)) => Ok(Some(PoseSource::Feature(f.clone()))),
            (None, None) => Ok(None),
            (Some(_), Some(_)) => Err(format!("{what}: give only one of `pose` and `pose_feature`")),
        }
    }

    /// The pose source of a camera of a model that reads poses (`gst_frame = world`).
    pub fn required_pose_source(&self, what: &str) -> Result<PoseSource, String> {
        self.pose_source(what)?.ok_or_else(|| {
            format!(
                "{what}: the model reads camera poses (gst_frame = world): give `pose` (4 × 4 \
                 camera-to-world, metres) or `pose_feature` (a per-frame feature of 16 values)"
            )
        })
    }

    /// K in pixels of the encoder's `size` × `size` image, from K of the stored
    /// `width` × `height` image: through this camera's flip, then the resize.
    pub fn model_intrinsics(&self, k: &Mat3, width: usize, height: usize, size: usize) -> Mat3 {
        resize_intrinsics(&self.flip.apply_to_intrinsics(k, width, height), width, height, size)
    }

    /// The one intrinsics source given; `what` names the camera in errors.
    pub fn intrinsics_source(&self, what: &str) -> Result<IntrinsicsSource, String> {
        match (&self.fovy_deg, &self.intrinsics, &self.intrinsics_feature) {
            (Some(f), None, None) if *f > 0.0 && *f < 180.0 => Ok(IntrinsicsSource::Fovy(*f)),
            (Some(f), None, None) => Err(format!("{what}: `fovy_deg` = {f} must lie in (0, 180)")),
            (None, Some(k), None) => Ok(IntrinsicsSource::Fixed(*k)),
            (None, None, Some(f)) => Ok(IntrinsicsSource::Feature(f.clone())),
            (None, None, None) => Err(format!(
                "{what}: no intrinsics: give one of `fovy_deg`, `intrinsics` (3×3) or `intrinsics_feature`"
            )),
            _ => Err(format!("{what}: give only one of `fovy_deg`, `intrinsics` and `intrinsics_feature`")),
        }
    }
}

/// Each camera's stored image size in training, saved beside checkpoints ([`CAMERAS_FILE`]) so
/// that a server can tell its clients the size K (from `fovy_deg`) refers to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainedCameras {
    pub cameras: Vec<TrainedCamera>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainedCamera {
    /// The image feature.
    pub image: String,
    pub width: usize,
    pub height: usize,
}

pub const CAMERAS_FILE: &str = "cameras.json";

impl TrainedCameras {
    /// Writes `path` atomically.
    pub fn save(&self, path: &std::path::Path) -> crate::error::Result<()> {
        let text = serde_json::to_string_pretty(self).expect("cameras serialise") + "\n";
        crate::files::write_atomic(path, text.as_bytes())
    }

    /// Reads `path`; errors name it.
    pub fn load(path: &std::path::Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))
    }
}

/// One camera image prepared for the model.
#[derive(Debug, Clone)]
pub struct PreparedImage {
    /// (3, S, S) RGB in [0, 1], channel-major.
    pub pixels: Vec<f32>,
    /// Width and height of the stored image, before flip and resize.
    pub stored_size: (usize, usize),
}

/// Decodes an encoded RGB image (PNG, or what the `image` crate's enabled codecs read).
pub fn decode_rgb(bytes: &[u8]) -> Result<RgbImage, String> {
    image::load_from_memory(bytes).map(DynamicImage::into_rgb8).map_err(|e| format!("undecodable image: {e}"))
}

/// Flips and resizes an RGB image to `size` × `size` and returns it channel-major in [0, 1].
pub fn prepare_rgb(mut img: RgbImage, flip: Flip, size: usize) -> PreparedImage {
    let stored_size = (img.width() as usize, img.height() as usize);
    flip.apply(&mut img);
    if stored_size != (size, size) {
        img = imageops::resize(&img, size as u32, size as u32, imageops::FilterType::Triangle);
    }
    let plane = size * size;
    let mut pixels = vec![0f32; 3 * plane];
    for (i, p) in img.pixels().enumerate() {
        for c in 0..3 {
            pixels[c * plane + i] = p.0[c] as f32 / 255.0;
        }
    }
    PreparedImage { pixels, stored_size }
}

/// The farthest depth, in metres, a depth map may hold: past any distance a robot's camera
/// measures. Depth beyond it is a unit error (millimetres read as metres: a `depth_scale` left at
/// 1.0) or corruption; training refuses it in the patch depths it samples, and the server in
/// every pixel of a request.
pub const MAX_DEPTH_M: f32 = 1000.0;

/// A depth map in metres.
pub type DepthImage = ImageBuffer<Luma<f32>, Vec<f32>>;

/// Decodes a depth map (8- or 16-bit grey PNG or TIFF, or float TIFF) into metres with `scale`
/// per stored unit.
pub fn decode_depth(bytes: &[u8], scale: f64) -> Result<ImageBuffer<Luma<f32>, Vec<f32>>, String> {
    decode_depth_units(bytes, scale).map(|(depth, _)| depth)
}

/// [`decode_depth`], and whether the stored samples were integers (units that `scale` turns
/// into metres, e.g. 16-bit millimetres) rather than floats.
pub fn decode_depth_units(bytes: &[u8], scale: f64) -> Result<(DepthImage, bool), String> {
    if is_tiff(bytes) {
        return decode_tiff_depth(bytes, scale);
    }
    let img = image::load_from_memory(bytes).map_err(|e| format!("undecodable depth image: {e}"))?;
    let (w, h) = (img.width(), img.height());
    let values: Vec<f32> = match img {
        DynamicImage::ImageLuma16(g) => g.into_raw().into_iter().map(|v| (v as f64 * scale) as f32).collect(),
        DynamicImage::ImageLuma8(g) => g.into_raw().into_iter().map(|v| (v as f64 * scale) as f32).collect(),
        other => {
            return Err(format!(
                "depth image must be single-channel (8/16-bit, or float TIFF), is {:?}",
                other.color()
            ))
        }
    };
    Ok((depth_map(w, h, values)?, true))
}

/// Checks depths in metres (the patch depths sampled from a depth map) against the physical
/// range 0 … [`MAX_DEPTH_M`]. `integer` says whether the map stored integer units, which `scale`
/// (the camera's `depth_scale`) turned into metres: a 16-bit millimetre map read with the
/// default scale of 1.0 gives depths of hundreds to thousands of metres, and the error says so.
pub fn check_depth_range(depths: &[f32], integer: bool, scale: f64) -> Result<(), String> {
    let Some((i, d)) = depths.iter().enumerate().find(|(_, d)| !(0.0..=MAX_DEPTH_M).contains(*d)) else {
        return Ok(());
    };
    let hint = if integer && scale == 1.0 {
        "the depth image stores integer units and `depth_scale` is 1 (metres per unit): for 16-bit \
         millimetres set `depth_scale = 0.001` (the camera's field in the data config; `encode \
         --depth-scale 0.001`)"
            .to_string()
    } else if integer {
        format!("check the camera's `depth_scale` ({scale} m per stored unit)")
    } else {
        format!("the depth image stores floats, read as metres times `depth_scale` ({scale}); check it")
    };
    Err(format!(
        "patch {i} has depth {d} m, outside 0 … {MAX_DEPTH_M} m (no camera measures that far; the server \
         refuses such depth): {hint}"
    ))
}

fn is_tiff(bytes: &[u8]) -> bool {
    bytes.starts_with(b"II*\0") || bytes.starts_with(b"MM\0*")
}

/// A depth map in metres, `w` × `h` row-major; non-finite and non-positive values mark pixels
/// without a measurement (see [`valid_sensor_depth`]).
pub fn depth_map(w: u32, h: u32, values: Vec<f32>) -> Result<ImageBuffer<Luma<f32>, Vec<f32>>, String> {
    ImageBuffer::from_raw(w, h, values).ok_or_else(|| "depth image has an inconsistent size".to_string())
}

/// Width and height from an encoded image's header (PNG, TIFF of any sample type, …).
pub fn encoded_dimensions(bytes: &[u8]) -> Option<(u32, u32)> {
    if is_tiff(bytes) {
        return tiff::decoder::Decoder::new(std::io::Cursor::new(bytes)).ok()?.dimensions().ok();
    }
    image::ImageReader::new(std::io::Cursor::new(bytes)).with_guessed_format().ok()?.into_dimensions().ok()
}

/// A single-channel TIFF (u8, u16, f32 or f64 samples) in metres, and whether its samples are
/// integers.
fn decode_tiff_depth(bytes: &[u8], scale: f64) -> Result<(DepthImage, bool), String> {
    use tiff::decoder::{Decoder, DecodingResult};
    let bad = |e: tiff::TiffError| format!("undecodable depth TIFF: {e}");
    let mut decoder = Decoder::new(std::io::Cursor::new(bytes)).map_err(bad)?;
    let (w, h) = decoder.dimensions().map_err(bad)?;
    let (values, integer): (Vec<f32>, bool) = match decoder.read_image().map_err(bad)? {
        DecodingResult::U8(v) => (v.into_iter().map(|x| (x as f64 * scale) as f32).collect(), true),
        DecodingResult::U16(v) => (v.into_iter().map(|x| (x as f64 * scale) as f32).collect(), true),
        DecodingResult::F32(v) => (v.into_iter().map(|x| (x as f64 * scale) as f32).collect(), false),
        DecodingResult::F64(v) => (v.into_iter().map(|x| (x * scale) as f32).collect(), false),
        _ => return Err("depth TIFF must hold u8, u16, f32 or f64 samples".into()),
    };
    if values.len() != (w * h) as usize {
        return Err(format!(
            "depth TIFF must be single-channel: {} samples for {w}×{h} pixels",
            values.len()
        ));
    }
    Ok((depth_map(w, h, values)?, integer))
}

/// Whether a sensor depth value is a measurement: finite and positive (RGB-D cameras and
/// simulators write 0, or NaN, where they measured nothing).
pub fn valid_sensor_depth(v: f32) -> bool {
    v.is_finite() && v > 0.0
}

/// Depth at the P patch centres of a sensor's depth map (paper Eq. 2), after the camera's flip:
/// [`patch_centre_depth`] with invalid pixels skipped.
pub fn sample_patch_depth(
    depth: &mut ImageBuffer<Luma<f32>, Vec<f32>>,
    flip: Flip,
    size: usize,
    patch_size: usize,
) -> Result<Vec<f32>, String> {
    flip.apply(depth);
    let dims = (depth.width() as usize, depth.height() as usize);
    patch_centre_depth(depth.as_raw(), dims, size, patch_size, valid_sensor_depth)
}

/// The median (mean of the middle two for an even count) of a non-empty slice, sorted in place.
pub fn median(values: &mut [f32]) -> f32 {
    values.sort_by(f32::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        0.5 * (values[n / 2 - 1] + values[n / 2])
    }
}

/// Depth at the P patch centres (paper Eq. 2) of the `size` × `size` encoder image, read from
/// a `width` × `height` map of the same view (any resolution): patch (i, j) has centre
/// ((j + ½)·p, (i + ½)·p) in encoder pixels, which is bilinearly interpolated between the four
/// nearest map pixels (pixel centres at half-integers, PyTorch's `align_corners=False`, clamped
/// at the border). Pixels failing `valid` are skipped and the weights of the others
/// renormalised; a centre with no valid neighbour takes the median of the valid pixels of its
/// patch, and a patch with none the median of the image's other patches. A map with no valid
/// pixel at all is an error.
pub fn patch_centre_depth(
    map: &[f32],
    (width, height): (usize, usize),
    size: usize,
    patch_size: usize,
    valid: impl Fn(f32) -> bool,
) -> Result<Vec<f32>, String> {
    if width == 0 || height == 0 || map.len() != width * height {
        return Err(format!(
            "a {width}×{height} depth map needs {} values, has {}",
            width * height,
            map.len()
        ));
    }
    let grid = size / patch_size;
    let (sx, sy) = (width as f64 / size as f64, height as f64 / size as f64);
    let at = |x: usize, y: usize| map[y * width + x];
    let mut out: Vec<Option<f32>> = Vec::with_capacity(grid * grid);
    for i in 0..grid {
        for j in 0..grid {
            let u = (j as f64 + 0.5) * patch_size as f64;
            let v = (i as f64 + 0.5) * patch_size as f64;
            let x = (u * sx - 0.5).clamp(0.0, (width - 1) as f64);
            let y = (v * sy - 0.5).clamp(0.0, (height - 1) as f64);
            let (x0, y0) = (x.floor() as usize, y.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
            let (fx, fy) = (x - x0 as f64, y - y0 as f64);
            let taps = [
                (x0, y0, (1.0 - fx) * (1.0 - fy)),
                (x1, y0, fx * (1.0 - fy)),
                (x0, y1, (1.0 - fx) * fy),
                (x1, y1, fx * fy),
            ];
            let (mut sum, mut weight) = (0f64, 0f64);
            for (tx, ty, w) in taps {
                let d = at(tx, ty);
                if w > 0.0 && valid(d) {
                    sum += w * d as f64;
                    weight += w;
                }
            }
            if weight > 0.0 {
                out.push(Some((sum / weight) as f32));
                continue;
            }
            // Fall back to the valid pixels of the patch's window in the map.
            let span = |k: usize, scale: f64, n: usize| {
                let lo = ((k * patch_size) as f64 * scale).floor() as usize;
                let hi = (((k + 1) * patch_size) as f64 * scale).ceil() as usize;
                (lo.min(n - 1), hi.clamp(lo + 1, n))
            };
            let ((xa, xb), (ya, yb)) = (span(j, sx, width), span(i, sy, height));
            let mut inside: Vec<f32> = (ya..yb)
                .flat_map(|yy| (xa..xb).map(move |xx| (xx, yy)))
                .map(|(xx, yy)| at(xx, yy))
                .filter(|d| valid(*d))
                .collect();
            out.push((!inside.is_empty()).then(|| median(&mut inside)));
        }
    }
    let mut known: Vec<f32> = out.iter().flatten().copied().collect();
    if known.is_empty() {
        return Err(format!("the {width}×{height} depth map has no valid pixel"));
    }
    let fallback = median(&mut known);
    Ok(out.into_iter().map(|d| d.unwrap_or(fallback)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_outside_physical_ranges_are_refused() {
        let k = intrinsics_from_fovy(60.0, 640, 480);
        assert!(check_intrinsics("k", &k, 640, 480).is_ok());
        let with = |f: &dyn Fn(&mut Mat3)| {
            let mut bad = k;
            f(&mut bad);
            check_intrinsics("k", &bad, 640, 480).unwrap_err()
        };
        assert!(with(&|k| k[0][0] = f64::NAN).contains("non-finite"));
        assert!(with(&|k| k[0][0] = -400.0).contains("focal lengths"));
        assert!(with(&|k| k[1][1] = 1e38).contains("focal lengths"));
        assert!(with(&|k| k[0][0] = 1.0).contains("within 0.005 … 200 × 640 px"));
        assert!(with(&|k| k[2][2] = 0.0).contains("last row"));
        assert!(with(&|k| k[1][0] = 3.0).contains("last row"));
        assert!(with(&|k| k[0][1] = 1e4).contains("skew"));
        assert!(with(&|k| k[0][2] = 5000.0).contains("principal point"));
        assert!(with(&|k| k[1][2] = -700.0).contains("principal point"));
        // Wide and narrow lenses within range pass.
        assert!(check_intrinsics("k", &intrinsics_from_fovy(170.0, 640, 480), 640, 480).is_ok());
        assert!(check_intrinsics("k", &intrinsics_from_fovy(1.0, 640, 480), 640, 480).is_ok());
    }

    fn project(k: &Mat3, p: [f64; 3]) -> (f64, f64) {
        let q: Vec<f64> = (0..3).map(|i| (0..3).map(|j| k[i][j] * p[j]).sum()).collect();
        (q[0] / q[2], q[1] / q[2])
    }

    #[test]
    fn flipped_intrinsics_project_to_the_flipped_pixel() {
        let k = intrinsics_from_fovy(60.0, 80, 40);
        let p = [0.1, -0.05, 1.3];
        let (u, v) = project(&k, p);
        for (flip, expected) in [
            (Flip::None, (u, v)),
            (Flip::Horizontal, (80.0 - u, v)),
            (Flip::Vertical, (u, 40.0 - v)),
            (Flip::Rotate180, (80.0 - u, 40.0 - v)),
        ] {
            let (fu, fv) = project(&flip.apply_to_intrinsics(&k, 80, 40), p);
            assert!((fu - expected.0).abs() < 1e-9 && (fv - expected.1).abs() < 1e-9, "{flip:?}");
        }
        let resized = resize_intrinsics(&k, 80, 40, 56);
        let (ru, rv) = project(&resized, p);
        assert!((ru - u * 56.0 / 80.0).abs() < 1e-9 && (rv - v * 56.0 / 40.0).abs() < 1e-9);
    }

    #[test]
    fn flips_and_resizes_leave_the_pose_as_it_is() {
        // A scene point seen by the stored camera lands, in the flipped and resized model
        // image, where the model K puts it; back-projecting that pixel at its depth through the
        // model K (as the GST does, Eq. 4) gives the same camera-frame point, so the stored
        // camera's pose maps it to the same world point whatever the flip.
        let k = intrinsics_from_fovy(50.0, 80, 60);
        let p = [0.2, -0.1, 1.5];
        for flip in [Flip::None, Flip::Horizontal, Flip::Vertical, Flip::Rotate180] {
            let cam = CameraSpec { flip, ..CameraSpec::new("x", 50.0) };
            let km = cam.model_intrinsics(&k, 80, 60, 32);
            let (u, v) = project(&km, p);
            let inv = gaussvla_model::gst::invert_3x3(&std::array::from_fn(|i| km[i / 3][i % 3])).unwrap();
            let back: Vec<f64> =
                (0..3).map(|r| p[2] * (inv[3 * r] * u + inv[3 * r + 1] * v + inv[3 * r + 2])).collect();
            for (b, want) in back.iter().zip(p) {
                assert!((b - want).abs() < 1e-9, "{flip:?}: {back:?} vs {p:?}");
            }
        }
    }

    #[test]
    fn fovy_gives_the_simulators_focal_length() {
        // Meta-World: f = 0.5·H / tan(fovy / 2).
        let k = intrinsics_from_fovy(90.0, 224, 224);
        assert!((k[0][0] - 112.0).abs() < 1e-9 && k[0][2] == 112.0 && k[1][2] == 112.0);
    }

    #[test]
    fn images_flip_resize_and_sample_consistently() {
        // A 4×2 image whose top-left pixel is red.
        let mut img = RgbImage::new(4, 2);
        img.put_pixel(0, 0, image::Rgb([255, 0, 0]));
        let prepared = prepare_rgb(img.clone(), Flip::Rotate180, 4);
        // Resized to 4×4 the red lands at the bottom right after the rotation.
        assert!(prepared.pixels[15] > 0.2 && prepared.pixels[0] == 0.0);
        assert_eq!(prepared.stored_size, (4, 2));
        let same = prepare_rgb(img, Flip::None, 4);
        assert!(same.pixels[0] > 0.2);

        let values: Vec<f32> = (1..17).map(|v| v as f32).collect();
        let depth = ImageBuffer::from_raw(4, 4, values).unwrap();
        // 2×2 patches of side 2 on a 4×4 image: centres at (1, 1), (3, 1), (1, 3), (3, 3) in
        // pixel-edge coordinates, i.e. between pixels 0 and 1 (and 2 and 3) of the map.
        let sample = |d: &ImageBuffer<Luma<f32>, Vec<f32>>, flip| {
            sample_patch_depth(&mut d.clone(), flip, 4, 2).unwrap()
        };
        assert_eq!(sample(&depth, Flip::None), vec![3.5, 5.5, 11.5, 13.5]);
        assert_eq!(sample(&depth, Flip::Horizontal), vec![5.5, 3.5, 13.5, 11.5]);
    }

    #[test]
    fn patch_depth_is_bilinear_and_skips_invalid_pixels() {
        // A horizontal ramp sampled at other resolutions: bilinear reproduces it exactly.
        let map: Vec<f32> = (0..8 * 6).map(|k| 1.0 + (k % 8) as f32).collect();
        let d = patch_centre_depth(&map, (8, 6), 16, 4, valid_sensor_depth).unwrap();
        // Patch centres u = 2, 6, 10, 14 of 16 → map x = u·8/16 − ½ = 0.5, 2.5, 4.5, 6.5.
        assert_eq!(&d[..4], &[1.5, 3.5, 5.5, 7.5]);
        // Zeros are holes: the valid neighbours' weights are renormalised…
        let mut holes = map.clone();
        holes[0] = 0.0;
        holes[8] = f32::NAN;
        let d = patch_centre_depth(&holes, (8, 6), 16, 4, valid_sensor_depth).unwrap();
        assert_eq!(d[0], 2.0);
        // …a centre without valid neighbours takes its patch's median…
        let mut block = map.clone();
        for k in [0, 1, 8, 9] {
            block[k] = 0.0;
        }
        let d = patch_centre_depth(&block, (8, 6), 16, 4, valid_sensor_depth).unwrap();
        assert!(d[0] > 0.0 && d[0].is_finite());
        // …and a patch without any, the median of the others.
        let mut column = map.clone();
        for y in 0..6 {
            for x in 0..2 {
                column[y * 8 + x] = 0.0;
            }
        }
        let d = patch_centre_depth(&column, (8, 6), 16, 4, valid_sensor_depth).unwrap();
        assert_eq!(d[0], 5.5);
        assert!(patch_centre_depth(&[0.0; 4], (2, 2), 4, 2, valid_sensor_depth)
            .unwrap_err()
            .contains("no valid pixel"));
        assert!(patch_centre_depth(&[1.0; 3], (2, 2), 4, 2, valid_sensor_depth).is_err());
    }

    #[test]
    fn depth_maps_decode_in_metres() {
        let img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(2, 1, vec![1500, 250]).unwrap();
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        let depth = decode_depth(&png, 0.001).unwrap();
        assert_eq!(depth.into_raw(), vec![1.5, 0.25]);
        // LeRobot stores depth images as TIFF: 16-bit millimetres, or float metres.
        let mut tif = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut tif), image::ImageFormat::Tiff).unwrap();
        assert_eq!(decode_depth(&tif, 0.001).unwrap().into_raw(), vec![1.5, 0.25]);
        let mut tif = std::io::Cursor::new(Vec::new());
        tiff::encoder::TiffEncoder::new(&mut tif)
            .unwrap()
            .write_image::<tiff::encoder::colortype::Gray32Float>(2, 1, &[1.25, 0.5])
            .unwrap();
        assert_eq!(decode_depth(tif.get_ref(), 1.0).unwrap().into_raw(), vec![1.25, 0.5]);
        let mut nan = std::io::Cursor::new(Vec::new());
        tiff::encoder::TiffEncoder::new(&mut nan)
            .unwrap()
            .write_image::<tiff::encoder::colortype::Gray32Float>(2, 1, &[f32::NAN, 0.5])
            .unwrap();
        // NaN marks a pixel without a measurement: it decodes, and sampling skips it.
        let mut with_hole = decode_depth(nan.get_ref(), 1.0).unwrap();
        assert_eq!(sample_patch_depth(&mut with_hole, Flip::None, 2, 2).unwrap(), vec![0.5]);
        let truncated = &tif.get_ref()[..12];
        assert!(decode_depth(truncated, 1.0).unwrap_err().contains("undecodable depth TIFF"));
        assert!(decode_depth(b"not an image", 1.0).unwrap_err().contains("undecodable"));
        let rgb = RgbImage::new(2, 2);
        let mut png = Vec::new();
        rgb.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        assert!(decode_depth(&png, 1.0).unwrap_err().contains("single-channel"));
    }

    #[test]
    fn depth_beyond_the_physical_range_is_refused_with_the_unit_hint() {
        assert!(check_depth_range(&[0.5, 1.2, MAX_DEPTH_M], true, 0.001).is_ok());
        // 16-bit millimetres read as metres.
        let e = check_depth_range(&[1.2, 1200.0], true, 1.0).unwrap_err();
        assert!(e.contains("patch 1 has depth 1200 m") && e.contains("depth_scale = 0.001"), "{e}");
        let e = check_depth_range(&[5000.0], true, 0.01).unwrap_err();
        assert!(e.contains("0 … 1000 m") && e.contains("(0.01 m per stored unit)"), "{e}");
        assert!(!e.contains("0.001"), "{e}");
        let e = check_depth_range(&[f32::NAN], false, 1.0).unwrap_err();
        assert!(e.contains("stores floats"), "{e}");
        assert!(check_depth_range(&[-1.0], false, 1.0).is_err());
        // Whether the stored samples were integers comes with the decoded map.
        let img: ImageBuffer<Luma<u16>, Vec<u16>> = ImageBuffer::from_raw(1, 1, vec![1500]).unwrap();
        let mut png = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        assert!(decode_depth_units(&png, 1.0).unwrap().1);
        let mut tif = std::io::Cursor::new(Vec::new());
        tiff::encoder::TiffEncoder::new(&mut tif)
            .unwrap()
            .write_image::<tiff::encoder::colortype::Gray32Float>(1, 1, &[1.5])
            .unwrap();
        assert!(!decode_depth_units(tif.get_ref(), 1.0).unwrap().1);
    }

    #[test]
    fn exactly_one_intrinsics_source() {
        let mut cam = CameraSpec::new("observation.images.top", 45.0);
        assert_eq!(cam.intrinsics_source("camera 0"), Ok(IntrinsicsSource::Fovy(45.0)));
        cam.intrinsics = Some(intrinsics_from_fovy(45.0, 10, 10));
        assert!(cam.intrinsics_source("camera 0").unwrap_err().contains("only one"));
        cam.fovy_deg = None;
        cam.intrinsics = None;
        assert!(cam.intrinsics_source("camera 0").unwrap_err().contains("no intrinsics"));
        cam.fovy_deg = Some(200.0);
        assert!(cam.intrinsics_source("camera 0").unwrap_err().contains("(0, 180)"));
    }
}
