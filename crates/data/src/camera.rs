//! Cameras of the data config: which dataset image feature feeds each of the model's M cameras,
//! the flip that brings the stored image upright, the pinhole intrinsics and the depth source,
//! and the per-frame preprocessing — decode, flip, resize to the encoder's square image, sample
//! depth at the patch centres (paper Eq. 2) — with K carried through each step.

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

    fn apply<P: image::Pixel>(self, img: &mut ImageBuffer<P, Vec<P::Subpixel>>) {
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
        }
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

/// Decodes a depth map (8- or 16-bit grey PNG or TIFF, or float TIFF) into metres with `scale`
/// per stored unit.
pub fn decode_depth(bytes: &[u8], scale: f64) -> Result<ImageBuffer<Luma<f32>, Vec<f32>>, String> {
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
    depth_map(w, h, values)
}

fn is_tiff(bytes: &[u8]) -> bool {
    bytes.starts_with(b"II*\0") || bytes.starts_with(b"MM\0*")
}

/// A depth map of finite metres, `w` × `h` row-major.
pub fn depth_map(w: u32, h: u32, values: Vec<f32>) -> Result<ImageBuffer<Luma<f32>, Vec<f32>>, String> {
    if let Some(v) = values.iter().find(|v| !v.is_finite()) {
        return Err(format!("depth image holds a non-finite value ({v})"));
    }
    ImageBuffer::from_raw(w, h, values).ok_or_else(|| "depth image has an inconsistent size".to_string())
}

/// Width and height from an encoded image's header (PNG, TIFF of any sample type, …).
pub fn encoded_dimensions(bytes: &[u8]) -> Option<(u32, u32)> {
    if is_tiff(bytes) {
        return tiff::decoder::Decoder::new(std::io::Cursor::new(bytes)).ok()?.dimensions().ok();
    }
    image::ImageReader::new(std::io::Cursor::new(bytes)).with_guessed_format().ok()?.into_dimensions().ok()
}

/// A single-channel TIFF (u8, u16, f32 or f64 samples) in metres.
fn decode_tiff_depth(bytes: &[u8], scale: f64) -> Result<ImageBuffer<Luma<f32>, Vec<f32>>, String> {
    use tiff::decoder::{Decoder, DecodingResult};
    let bad = |e: tiff::TiffError| format!("undecodable depth TIFF: {e}");
    let mut decoder = Decoder::new(std::io::Cursor::new(bytes)).map_err(bad)?;
    let (w, h) = decoder.dimensions().map_err(bad)?;
    let values: Vec<f32> = match decoder.read_image().map_err(bad)? {
        DecodingResult::U8(v) => v.into_iter().map(|x| (x as f64 * scale) as f32).collect(),
        DecodingResult::U16(v) => v.into_iter().map(|x| (x as f64 * scale) as f32).collect(),
        DecodingResult::F32(v) => v.into_iter().map(|x| (x as f64 * scale) as f32).collect(),
        DecodingResult::F64(v) => v.into_iter().map(|x| (x * scale) as f32).collect(),
        _ => return Err("depth TIFF must hold u8, u16, f32 or f64 samples".into()),
    };
    if values.len() != (w * h) as usize {
        return Err(format!(
            "depth TIFF must be single-channel: {} samples for {w}×{h} pixels",
            values.len()
        ));
    }
    depth_map(w, h, values)
}

/// Depth at the P patch centres of the flipped, resized image (paper Eq. 2), nearest stored
/// pixel: patch (i, j) has centre ((j + ½)·p, (i + ½)·p) in pixels of the `size` image.
pub fn sample_patch_depth(
    depth: &mut ImageBuffer<Luma<f32>, Vec<f32>>,
    flip: Flip,
    size: usize,
    patch_size: usize,
) -> Vec<f32> {
    flip.apply(depth);
    let (w, h) = (depth.width() as usize, depth.height() as usize);
    let grid = size / patch_size;
    let mut out = Vec::with_capacity(grid * grid);
    for i in 0..grid {
        for j in 0..grid {
            let (u, v) = ((j as f64 + 0.5) * patch_size as f64, (i as f64 + 0.5) * patch_size as f64);
            let x = ((u * w as f64 / size as f64) as usize).min(w - 1);
            let y = ((v * h as f64 / size as f64) as usize).min(h - 1);
            out.push(depth.get_pixel(x as u32, y as u32).0[0]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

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

        let values: Vec<f32> = (0..16).map(|v| v as f32).collect();
        let mut depth = ImageBuffer::from_raw(4, 4, values).unwrap();
        // 2×2 patches of side 2 on a 4×4 image: centres at pixels (1, 1), (3, 1), (1, 3), (3, 3).
        assert_eq!(sample_patch_depth(&mut depth.clone(), Flip::None, 4, 2), vec![5.0, 7.0, 13.0, 15.0]);
        assert_eq!(sample_patch_depth(&mut depth, Flip::Horizontal, 4, 2), vec![6.0, 4.0, 14.0, 12.0]);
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
        assert!(decode_depth(nan.get_ref(), 1.0).unwrap_err().contains("non-finite"));
        let truncated = &tif.get_ref()[..12];
        assert!(decode_depth(truncated, 1.0).unwrap_err().contains("undecodable depth TIFF"));
        assert!(decode_depth(b"not an image", 1.0).unwrap_err().contains("undecodable"));
        let rgb = RgbImage::new(2, 2);
        let mut png = Vec::new();
        rgb.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        assert!(decode_depth(&png, 1.0).unwrap_err().contains("single-channel"));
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
