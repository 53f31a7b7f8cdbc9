//! Separable image resampling exactly as Pillow computes it (`Image.resize`, libImaging's
//! `Resample.c`), because the Hugging Face image processors resize through Pillow: the same
//! filter windows and weights, 8-bit images in Pillow's 22-bit fixed point with a rounding to
//! u8 after each pass (horizontal first), and float maps in f64 weights — the form PyTorch's
//! `interpolate(..., antialias=True)` shares for bicubic and bilinear.

/// A Pillow resampling filter (the `resample` integers of Hugging Face processor configs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Filter {
    Nearest,
    Box,
    Bilinear,
    Hamming,
    Bicubic,
    Lanczos,
}

impl Filter {
    /// Pillow's numbering: 0 nearest, 1 Lanczos, 2 bilinear, 3 bicubic, 4 box, 5 Hamming.
    pub fn from_pil(code: u64) -> Option<Self> {
        Some(match code {
            0 => Self::Nearest,
            1 => Self::Lanczos,
            2 => Self::Bilinear,
            3 => Self::Bicubic,
            4 => Self::Box,
            5 => Self::Hamming,
            _ => return None,
        })
    }

    fn support(self) -> f64 {
        match self {
            Self::Nearest | Self::Box => 0.5,
            Self::Bilinear | Self::Hamming => 1.0,
            Self::Bicubic => 2.0,
            Self::Lanczos => 3.0,
        }
    }

    fn weight(self, x: f64) -> f64 {
        fn sinc(x: f64) -> f64 {
            if x == 0.0 {
                1.0
            } else {
                let px = x * std::f64::consts::PI;
                px.sin() / px
            }
        }
        match self {
            Self::Nearest | Self::Box => {
                if (-0.5..0.5).contains(&x) {
                    1.0
                } else {
                    0.0
                }
            }
            Self::Bilinear => (1.0 - x.abs()).max(0.0),
            Self::Hamming => {
                let x = x.abs();
                if x == 0.0 {
                    1.0
                } else if x >= 1.0 {
                    0.0
                } else {
                    let px = x * std::f64::consts::PI;
                    px.sin() / px * (0.54 + 0.46 * px.cos())
                }
            }
            Self::Bicubic => {
                // Keys' cubic with a = -0.5.
                let a = -0.5;
                let x = x.abs();
                if x < 1.0 {
                    ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
                } else if x < 2.0 {
                    (((x - 5.0) * x + 8.0) * x - 4.0) * a
                } else {
                    0.0
                }
            }
            Self::Lanczos => {
                if (-3.0..3.0).contains(&x) {
                    sinc(x) * sinc(x / 3.0)
                } else {
                    0.0
                }
            }
        }
    }
}

/// The weights of one output pixel: the first input index and one weight per input from it.
struct Window {
    first: usize,
    weights: Vec<f64>,
}

/// Pillow's `precompute_coeffs` for an `in_size` → `out_size` pass over the whole input.
fn windows(in_size: usize, out_size: usize, filter: Filter) -> Vec<Window> {
    let scale = in_size as f64 / out_size as f64;
    let filter_scale = scale.max(1.0);
    let support = filter.support() * filter_scale;
    (0..out_size)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            // C's (int) cast truncates toward zero.
            let xmin = ((center - support + 0.5) as i64).max(0) as usize;
            let xmax = ((center + support + 0.5) as i64).min(in_size as i64) as usize;
            let mut weights: Vec<f64> =
                (xmin..xmax).map(|x| filter.weight((x as f64 - center + 0.5) / filter_scale)).collect();
            let total: f64 = weights.iter().sum();
            if total != 0.0 {
                weights.iter_mut().for_each(|w| *w /= total);
            }
            Window { first: xmin, weights }
        })
        .collect()
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

/// Pillow's `normalize_coeffs_8bpc`: weights in fixed point, rounded half away from zero.
fn fixed_point(window: &Window) -> Vec<i32> {
    let one = (1u32 << PRECISION_BITS) as f64;
    window
        .weights
        .iter()
        .map(|&w| if w < 0.0 { (-0.5 + w * one) as i32 } else { (0.5 + w * one) as i32 })
        .collect()
}

fn clip8(acc: i32) -> u8 {
    (acc >> PRECISION_BITS).clamp(0, 255) as u8
}

/// Resizes an interleaved 8-bit image (`channels` per pixel, row-major) as Pillow's
/// `Image.resize((out_w, out_h), filter)` does.
pub fn resize_u8(
    pixels: &[u8],
    (width, height): (usize, usize),
    channels: usize,
    (out_w, out_h): (usize, usize),
    filter: Filter,
) -> Vec<u8> {
    assert_eq!(pixels.len(), width * height * channels, "image buffer of the wrong size");
    if filter == Filter::Nearest {
        return resize_nearest(pixels, (width, height), channels, (out_w, out_h));
    }
    let round = 1i32 << (PRECISION_BITS - 1);
    let mut current = pixels.to_vec();
    let mut cur_w = width;
    if out_w != width {
        let cols: Vec<(usize, Vec<i32>)> =
            windows(width, out_w, filter).iter().map(|w| (w.first, fixed_point(w))).collect();
        let mut next = vec![0u8; out_w * height * channels];
        for y in 0..height {
            let row = &current[y * width * channels..(y + 1) * width * channels];
            for (xx, (first, k)) in cols.iter().enumerate() {
                for c in 0..channels {
                    let acc = k
                        .iter()
                        .enumerate()
                        .fold(round, |acc, (i, &w)| acc + row[(first + i) * channels + c] as i32 * w);
                    next[(y * out_w + xx) * channels + c] = clip8(acc);
                }
            }
        }
        current = next;
        cur_w = out_w;
    }
    if out_h != height {
        let rows: Vec<(usize, Vec<i32>)> =
            windows(height, out_h, filter).iter().map(|w| (w.first, fixed_point(w))).collect();
        let stride = cur_w * channels;
        let mut next = vec![0u8; out_h * stride];
        for (yy, (first, k)) in rows.iter().enumerate() {
            for x in 0..stride {
                let acc = k
                    .iter()
                    .enumerate()
                    .fold(round, |acc, (i, &w)| acc + current[(first + i) * stride + x] as i32 * w);
                next[yy * stride + x] = clip8(acc);
            }
        }
        current = next;
    }
    current
}

/// Pillow's nearest neighbour: source index `floor((x + 0.5) · in / out)`.
fn resize_nearest(
    pixels: &[u8],
    (width, height): (usize, usize),
    channels: usize,
    (out_w, out_h): (usize, usize),
) -> Vec<u8> {
    let src = |x: usize, n_in: usize, n_out: usize| {
        (((x as f64 + 0.5) * n_in as f64 / n_out as f64) as usize).min(n_in - 1)
    };
    let mut out = Vec::with_capacity(out_w * out_h * channels);
    for yy in 0..out_h {
        let y = src(yy, height, out_h);
        for xx in 0..out_w {
            let x = src(xx, width, out_w);
            out.extend_from_slice(&pixels[(y * width + x) * channels..(y * width + x + 1) * channels]);
        }
    }
    out
}

/// Resizes float maps, `planes` of `height` × `width` each (channel-major), with Pillow's
/// windows and f64 accumulation: PyTorch's `interpolate(mode="bicubic" | "bilinear",
/// align_corners=False, antialias=True)`.
pub fn resize_f32(
    values: &[f32],
    planes: usize,
    (width, height): (usize, usize),
    (out_w, out_h): (usize, usize),
    filter: Filter,
) -> Vec<f32> {
    assert_eq!(values.len(), planes * width * height, "map buffer of the wrong size");
    let cols = windows(width, out_w, filter);
    let rows = windows(height, out_h, filter);
    let mut out = Vec::with_capacity(planes * out_w * out_h);
    let mut horizontal = vec![0f64; out_w * height];
    for plane in values.chunks_exact(width * height) {
        for y in 0..height {
            for (xx, w) in cols.iter().enumerate() {
                horizontal[y * out_w + xx] = w
                    .weights
                    .iter()
                    .enumerate()
                    .map(|(i, k)| plane[y * width + w.first + i] as f64 * k)
                    .sum();
            }
        }
        for w in &rows {
            for xx in 0..out_w {
                let v: f64 = w
                    .weights
                    .iter()
                    .enumerate()
                    .map(|(i, k)| horizontal[(w.first + i) * out_w + xx] * k)
                    .sum();
                out.push(v as f32);
            }
        }
    }
    out
}

/// PyTorch's `interpolate(mode="bicubic", align_corners=False)` without antialiasing (what
/// DINOv2 uses on its position embeddings): Keys' cubic with a = -0.75 at source coordinate
/// `(x + 0.5) · in / out - 0.5`, the border replicated; `planes` maps of `height` × `width`.
pub fn resize_bicubic_torch(
    values: &[f32],
    planes: usize,
    (width, height): (usize, usize),
    (out_w, out_h): (usize, usize),
) -> Vec<f32> {
    assert_eq!(values.len(), planes * width * height, "map buffer of the wrong size");
    fn taps(in_size: usize, out_size: usize) -> Vec<([usize; 4], [f64; 4])> {
        let a = -0.75;
        let near = |x: f64| ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0;
        let far = |x: f64| ((a * x - 5.0 * a) * x + 8.0 * a) * x - 4.0 * a;
        let scale = in_size as f64 / out_size as f64;
        (0..out_size)
            .map(|o| {
                let src = (o as f64 + 0.5) * scale - 0.5;
                let base = src.floor();
                let t = src - base;
                let clamp = |i: f64| (i.max(0.0) as usize).min(in_size - 1);
                let idx = [clamp(base - 1.0), clamp(base), clamp(base + 1.0), clamp(base + 2.0)];
                (idx, [far(t + 1.0), near(t), near(1.0 - t), far(2.0 - t)])
            })
            .collect()
    }
    let cols = taps(width, out_w);
    let rows = taps(height, out_h);
    let mut out = Vec::with_capacity(planes * out_w * out_h);
    for plane in values.chunks_exact(width * height) {
        for (ys, wy) in &rows {
            for (xs, wx) in &cols {
                let mut acc = 0f64;
                for (y, ky) in ys.iter().zip(wy) {
                    let row: f64 = xs.iter().zip(wx).map(|(x, kx)| plane[y * width + x] as f64 * kx).sum();
                    acc += row * ky;
                }
                out.push(acc as f32);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_sizes_leave_images_unchanged() {
        let img: Vec<u8> = (0..5 * 4 * 3).map(|v| (v * 7 % 256) as u8).collect();
        for filter in [Filter::Bicubic, Filter::Bilinear, Filter::Lanczos, Filter::Nearest] {
            assert_eq!(resize_u8(&img, (5, 4), 3, (5, 4), filter), img, "{filter:?}");
        }
    }

    #[test]
    fn constant_images_stay_constant_and_weights_sum_to_one() {
        let img = vec![200u8; 7 * 9];
        for (out_w, out_h) in [(3, 4), (20, 13), (7, 2)] {
            let out = resize_u8(&img, (7, 9), 1, (out_w, out_h), Filter::Bicubic);
            assert!(out.iter().all(|&v| v == 200), "{out_w}×{out_h}");
        }
        for w in windows(37, 16, Filter::Bicubic).iter().chain(windows(16, 37, Filter::Bicubic).iter()) {
            assert!((w.weights.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        }
        let map = vec![0.25f32; 2 * 4 * 4];
        let torch = resize_bicubic_torch(&map, 2, (4, 4), (5, 3));
        assert!(torch.iter().all(|v| (v - 0.25).abs() < 1e-7));
        let out = resize_f32(&map, 2, (4, 4), (7, 3), Filter::Bicubic);
        assert_eq!(out.len(), 2 * 7 * 3);
        assert!(out.iter().all(|v| (v - 0.25).abs() < 1e-7));
    }

    #[test]
    fn halving_with_bilinear_averages_pairs() {
        // Downscaling by 2 widens the triangle to support 2: weights ¼ ¾ ¾ ¼ over 4 inputs,
        // renormalised at the border.
        let row = [0u8, 100, 200, 40];
        let out = resize_u8(&row, (4, 1), 1, (2, 1), Filter::Bilinear);
        let w = windows(4, 2, Filter::Bilinear);
        assert_eq!(w[0].first, 0);
        let expected0: f64 = w[0].weights.iter().zip(&row).map(|(k, &v)| k * v as f64).sum();
        assert_eq!(out[0], expected0.round() as u8);
    }
}
