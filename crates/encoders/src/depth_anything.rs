//! Depth-Anything-V2 (DINOv2 backbone, DPT neck and head), computing exactly what transformers'
//! `DepthAnythingForDepthEstimation` computes, with its tensor names.
//!
//! candle-transformers 0.11 has this model, but it differs from the released one (LayerNorm eps
//! 1e-5 against 1e-6, nearest rather than bicubic position-embedding interpolation, a padded
//! last 1×1 convolution, a fixed 37 × 37 grid, no metric head) and expects the original
//! repository's names, so parity with transformers needs this file. Checkpoints in the
//! original naming (`pretrained.*`, `depth_head.*`, as `.pth` or `.safetensors`) are renamed
//! onto these modules by [`original_to_hf`].

use std::collections::HashMap;

use candle_core::{DType, Module, Tensor};
use candle_nn::{
    conv2d, conv2d_no_bias, layer_norm, linear, Conv2d, Conv2dConfig, ConvTranspose2d, LayerNorm, Linear,
    VarBuilder,
};
use serde::Deserialize;

use crate::error::{EncoderError, Result};
use crate::processor::MAX_IMAGE_SIDE;
use crate::resample::resize_bicubic_torch;

fn default_mlp_ratio() -> f64 {
    4.0
}
fn default_eps() -> f64 {
    1e-6
}
fn default_true() -> bool {
    true
}
fn default_act() -> String {
    "gelu".into()
}
fn default_patch() -> usize {
    14
}
fn default_image_size() -> usize {
    518
}

/// The DINOv2 backbone's fields of `backbone_config`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Dinov2Config {
    pub hidden_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    #[serde(default = "default_mlp_ratio")]
    pub mlp_ratio: f64,
    #[serde(default = "default_act")]
    pub hidden_act: String,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
    #[serde(default = "default_image_size")]
    pub image_size: usize,
    #[serde(default = "default_patch")]
    pub patch_size: usize,
    #[serde(default = "default_true")]
    pub qkv_bias: bool,
    #[serde(default)]
    pub use_swiglu_ffn: bool,
    /// 1-based indices of the layers whose outputs feed the neck (`stageN`).
    #[serde(default)]
    pub out_indices: Option<Vec<usize>>,
    #[serde(default)]
    pub out_features: Option<Vec<String>>,
    #[serde(default = "default_true")]
    pub apply_layernorm: bool,
}

/// The largest up- or downsampling factor of a reassemble layer (the released models use 4 and 1/2).
pub const MAX_REASSEMBLE_FACTOR: f64 = 16.0;

fn default_reassemble_factors() -> Vec<f64> {
    vec![4.0, 2.0, 1.0, 0.5]
}
fn default_head_in_index() -> i64 {
    -1
}
fn default_head_hidden() -> usize {
    32
}
fn default_depth_type() -> String {
    "relative".into()
}

/// `config.json` of a transformers Depth-Anything checkpoint (the fields that shape the model).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct DepthAnythingConfig {
    pub backbone_config: Dinov2Config,
    pub reassemble_hidden_size: usize,
    #[serde(default = "default_patch")]
    pub patch_size: usize,
    #[serde(default = "default_reassemble_factors")]
    pub reassemble_factors: Vec<f64>,
    pub neck_hidden_sizes: Vec<usize>,
    pub fusion_hidden_size: usize,
    #[serde(default = "default_head_in_index")]
    pub head_in_index: i64,
    #[serde(default = "default_head_hidden")]
    pub head_hidden_size: usize,
    #[serde(default = "default_depth_type")]
    pub depth_estimation_type: String,
    #[serde(default)]
    pub max_depth: Option<f64>,
}

/// The released model sizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthSize {
    Small,
    Base,
    Large,
}

impl DepthSize {
    /// From the original checkpoints' file names (`depth_anything_v2_vits.pth`, …) or
    /// `small` / `base` / `large`.
    pub fn from_name(name: &str) -> Option<Self> {
        let n = name.to_lowercase();
        if n.contains("vits") || n.contains("small") {
            Some(Self::Small)
        } else if n.contains("vitb") || n.contains("base") {
            Some(Self::Base)
        } else if n.contains("vitl") || n.contains("large") {
            Some(Self::Large)
        } else {
            None
        }
    }
}

impl DepthAnythingConfig {
    /// The architecture of a released checkpoint: relative, or metric with `max_depth` metres
    /// (20 for the indoor Hypersim models, 80 for the outdoor Virtual KITTI ones).
    pub fn released(size: DepthSize, metric_max_depth: Option<f64>) -> Self {
        let (hidden, layers, heads, out_indices, neck, fusion) = match size {
            DepthSize::Small => (384, 12, 6, vec![3, 6, 9, 12], vec![48, 96, 192, 384], 64),
            DepthSize::Base => (768, 12, 12, vec![3, 6, 9, 12], vec![96, 192, 384, 768], 128),
            DepthSize::Large => (1024, 24, 16, vec![5, 12, 18, 24], vec![256, 512, 1024, 1024], 256),
        };
        Self {
            backbone_config: Dinov2Config {
                hidden_size: hidden,
                num_hidden_layers: layers,
                num_attention_heads: heads,
                mlp_ratio: 4.0,
                hidden_act: "gelu".into(),
                layer_norm_eps: 1e-6,
                image_size: 518,
                patch_size: 14,
                qkv_bias: true,
                use_swiglu_ffn: false,
                out_indices: Some(out_indices),
                out_features: None,
                apply_layernorm: true,
            },
            reassemble_hidden_size: hidden,
            patch_size: 14,
            reassemble_factors: default_reassemble_factors(),
            neck_hidden_sizes: neck,
            fusion_hidden_size: fusion,
            head_in_index: -1,
            head_hidden_size: 32,
            depth_estimation_type: if metric_max_depth.is_some() { "metric" } else { "relative" }.into(),
            max_depth: metric_max_depth,
        }
    }

    /// Reads and checks `config.json`.
    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        let cfg: Self =
            serde_json::from_str(text).map_err(|e| format!("not a Depth-Anything config: {e}"))?;
        cfg.validate()?;
        Ok(cfg)
    }

    fn validate(&self) -> std::result::Result<(), String> {
        let b = &self.backbone_config;
        if b.use_swiglu_ffn {
            return Err("backbone_config.use_swiglu_ffn (DINOv2 giant) is not supported".into());
        }
        if b.hidden_act != "gelu" {
            return Err(format!(
                "backbone_config.hidden_act `{}` is not supported (expected `gelu`)",
                b.hidden_act
            ));
        }
        crate::error::check_heads(b.hidden_size, b.num_attention_heads, "backbone_config.")?;
        if !(b.mlp_ratio.is_finite() && b.mlp_ratio > 0.0 && b.hidden_size as f64 * b.mlp_ratio >= 1.0) {
            return Err(format!(
                "`backbone_config.mlp_ratio` is {}; expected a positive ratio of the MLP width to hidden_size \
                 (4 in the released models)",
                b.mlp_ratio
            ));
        }
        crate::error::check_eps(b.layer_norm_eps, "backbone_config.layer_norm_eps")?;
        if self.patch_size == 0 {
            return Err(
                "`patch_size` is 0; expected a positive patch size (14 in the released models)".into()
            );
        }
        if b.patch_size != self.patch_size {
            return Err(format!(
                "patch_size {} differs from backbone_config.patch_size {}",
                self.patch_size, b.patch_size
            ));
        }
        if b.image_size < b.patch_size || b.image_size > MAX_IMAGE_SIDE {
            return Err(format!(
                "`backbone_config.image_size` is {}; expected {}..={MAX_IMAGE_SIDE}, at least one patch \
                 (patch_size {}) and at most the largest image side supported (518 in the released models)",
                b.image_size, b.patch_size, b.patch_size
            ));
        }
        let n = self.neck_hidden_sizes.len();
        let layers = self.stage_layers()?;
        if n == 0 || self.reassemble_factors.len() != n || layers.len() != n {
            return Err(format!(
                "neck_hidden_sizes ({n}), reassemble_factors ({}) and the backbone's out_indices ({}) must have \
                 one entry per stage",
                self.reassemble_factors.len(),
                layers.len()
            ));
        }
        if let Some((i, _)) = self.neck_hidden_sizes.iter().enumerate().find(|(_, &c)| c == 0) {
            return Err(format!(
                "`neck_hidden_sizes[{i}]` is 0; expected a positive channel count (48, 96, 192, 384 in the \
                 released small model)"
            ));
        }
        for (i, &f) in self.reassemble_factors.iter().enumerate() {
            let whole = f.fract() == 0.0;
            let ok = f.is_finite()
                && if f > 1.0 {
                    whole && f <= MAX_REASSEMBLE_FACTOR
                } else {
                    f >= 1.0 / MAX_REASSEMBLE_FACTOR
                };
            if !ok {
                return Err(format!(
                    "`reassemble_factors[{i}]` is {f}; expected a positive factor, a whole number up to \
                     {MAX_REASSEMBLE_FACTOR} when upsampling or at least 1/{MAX_REASSEMBLE_FACTOR} when \
                     downsampling (4, 2, 1, 0.5 in the released models)"
                ));
            }
        }
        if self.reassemble_hidden_size != b.hidden_size {
            return Err(format!(
                "reassemble_hidden_size {} differs from backbone_config.hidden_size {}",
                self.reassemble_hidden_size, b.hidden_size
            ));
        }
        if self.fusion_hidden_size < 2 {
            return Err(format!(
                "`fusion_hidden_size` is {}; expected at least 2, the head halves it (64 in the released \
                 small model)",
                self.fusion_hidden_size
            ));
        }
        if self.head_hidden_size == 0 {
            return Err(
                "`head_hidden_size` is 0; expected a positive channel count (32 in the released models)"
                    .into(),
            );
        }
        match (self.depth_estimation_type.as_str(), self.max_depth) {
            ("relative", _) => {}
            ("metric", Some(d)) if d > 0.0 && d.is_finite() => {}
            ("metric", _) => return Err("a metric model needs a positive `max_depth`".into()),
            (other, _) => {
                return Err(format!("depth_estimation_type `{other}` must be `relative` or `metric`"))
            }
        }
        if self.head_in_index != -1 && !(0..n as i64).contains(&self.head_in_index) {
            return Err(format!("head_in_index {} is outside the {n} fused stages", self.head_in_index));
        }
        Ok(())
    }

    /// 1-based backbone layers feeding the neck.
    fn stage_layers(&self) -> std::result::Result<Vec<usize>, String> {
        let b = &self.backbone_config;
        let layers = match (&b.out_indices, &b.out_features) {
            (Some(idx), _) => idx.clone(),
            (None, Some(names)) => names
                .iter()
                .map(|s| {
                    s.strip_prefix("stage")
                        .and_then(|n| n.parse().ok())
                        .ok_or(format!("`backbone_config.out_features` entry `{s}` is not `stageN`"))
                })
                .collect::<std::result::Result<_, _>>()?,
            (None, None) => return Err("backbone_config needs out_indices or out_features".into()),
        };
        if let Some(bad) = layers.iter().find(|&&l| l == 0 || l > b.num_hidden_layers) {
            return Err(format!("backbone stage {bad} is outside layers 1..={}", b.num_hidden_layers));
        }
        Ok(layers)
    }

    /// Metres for metric models; `None` for relative ones (their output is disparity).
    pub fn metric_max_depth(&self) -> Option<f64> {
        (self.depth_estimation_type == "metric").then(|| self.max_depth.unwrap_or(1.0))
    }
}

struct Attention {
    query: Linear,
    key: Linear,
    value: Linear,
    out: Linear,
    heads: usize,
}

impl Attention {
    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let (b, n, d) = xs.dims3()?;
        let head_dim = d / self.heads;
        let split = |t: Tensor| t.reshape((b, n, self.heads, head_dim))?.transpose(1, 2)?.contiguous();
        let q = split(self.query.forward(xs)?)?;
        let k = split(self.key.forward(xs)?)?;
        let v = split(self.value.forward(xs)?)?;
        let scores = (q.matmul(&k.t()?)? * (head_dim as f64).powf(-0.5))?;
        let weights = candle_nn::ops::softmax_last_dim(&scores)?;
        let out = weights.matmul(&v)?.transpose(1, 2)?.reshape((b, n, d))?;
        self.out.forward(&out)
    }
}

struct Layer {
    norm1: LayerNorm,
    attention: Attention,
    layer_scale1: Tensor,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    layer_scale2: Tensor,
}

impl Layer {
    fn new(cfg: &Dinov2Config, vb: VarBuilder) -> candle_core::Result<Self> {
        let d = cfg.hidden_size;
        let hidden = (d as f64 * cfg.mlp_ratio) as usize;
        let att = vb.pp("attention");
        let lin = |n: usize, m: usize, vb: VarBuilder| {
            if cfg.qkv_bias {
                linear(n, m, vb)
            } else {
                candle_nn::linear_no_bias(n, m, vb)
            }
        };
        Ok(Self {
            norm1: layer_norm(d, cfg.layer_norm_eps, vb.pp("norm1"))?,
            attention: Attention {
                query: lin(d, d, att.pp("attention.query"))?,
                key: lin(d, d, att.pp("attention.key"))?,
                value: lin(d, d, att.pp("attention.value"))?,
                out: linear(d, d, att.pp("output.dense"))?,
                heads: cfg.num_attention_heads,
            },
            layer_scale1: vb.get(d, "layer_scale1.lambda1")?,
            norm2: layer_norm(d, cfg.layer_norm_eps, vb.pp("norm2"))?,
            fc1: linear(d, hidden, vb.pp("mlp.fc1"))?,
            fc2: linear(hidden, d, vb.pp("mlp.fc2"))?,
            layer_scale2: vb.get(d, "layer_scale2.lambda1")?,
        })
    }

    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let attended = self.attention.forward(&self.norm1.forward(xs)?)?.broadcast_mul(&self.layer_scale1)?;
        let xs = (xs + attended)?;
        let mlp = self.fc2.forward(&self.fc1.forward(&self.norm2.forward(&xs)?)?.gelu_erf()?)?;
        xs + mlp.broadcast_mul(&self.layer_scale2)?
    }
}

/// DINOv2 as transformers' `Dinov2Backbone` with `reshape_hidden_states = False`.
struct Backbone {
    patch_embed: Conv2d,
    cls_token: Tensor,
    /// (1 + N, D) learned positions of the pretraining grid.
    position_embeddings: Tensor,
    layers: Vec<Layer>,
    layernorm: LayerNorm,
    stages: Vec<usize>,
    patch_size: usize,
    apply_layernorm: bool,
}

impl Backbone {
    fn new(cfg: &DepthAnythingConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let b = &cfg.backbone_config;
        let d = b.hidden_size;
        let emb = vb.pp("embeddings");
        let grid = b.image_size / b.patch_size;
        let conv = Conv2dConfig { stride: b.patch_size, ..Default::default() };
        Ok(Self {
            patch_embed: conv2d(3, d, b.patch_size, conv, emb.pp("patch_embeddings.projection"))?,
            cls_token: emb.get((1, 1, d), "cls_token")?,
            position_embeddings: emb.get((1, grid * grid + 1, d), "position_embeddings")?.squeeze(0)?,
            layers: (0..b.num_hidden_layers)
                .map(|i| Layer::new(b, vb.pp(format!("encoder.layer.{i}"))))
                .collect::<candle_core::Result<_>>()?,
            layernorm: layer_norm(d, b.layer_norm_eps, vb.pp("layernorm"))?,
            stages: cfg.stage_layers().map_err(candle_core::Error::Msg)?,
            patch_size: b.patch_size,
            apply_layernorm: b.apply_layernorm,
        })
    }

    /// Positions for a `gh` × `gw` grid: bicubic interpolation of the pretraining grid, unless
    /// it is the same square grid.
    fn positions(&self, gh: usize, gw: usize) -> candle_core::Result<Tensor> {
        let (n1, d) = self.position_embeddings.dims2()?;
        let grid = (n1.saturating_sub(1) as f64).sqrt().round() as usize;
        if grid == 0 || grid * grid + 1 != n1 || gh == 0 || gw == 0 {
            return Err(candle_core::Error::Msg(format!(
                "cannot interpolate {n1} position embeddings (a class token and a square grid) to a \
                 {gh}×{gw} grid"
            )));
        }
        if gh * gw == n1 - 1 && gh == gw {
            return Ok(self.position_embeddings.clone());
        }
        let patch = self.position_embeddings.narrow(0, 1, n1 - 1)?.to_dtype(DType::F32)?;
        let planes = patch.t()?.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let resized = resize_bicubic_torch(&planes, d, (grid, grid), (gw, gh));
        let resized = Tensor::from_vec(resized, (d, gh * gw), self.position_embeddings.device())?
            .t()?
            .to_dtype(self.position_embeddings.dtype())?;
        Tensor::cat(&[&self.position_embeddings.narrow(0, 0, 1)?, &resized], 0)
    }

    /// The normalised token states (B, 1 + gh·gw, D) of each stage.
    fn forward(&self, pixels: &Tensor) -> candle_core::Result<Vec<Tensor>> {
        let (b, _, h, w) = pixels.dims4()?;
        let (gh, gw) = (h / self.patch_size, w / self.patch_size);
        let patches = self.patch_embed.forward(pixels)?.flatten_from(2)?.transpose(1, 2)?;
        let d = patches.dim(2)?;
        let cls = self.cls_token.broadcast_as((b, 1, d))?;
        let mut xs =
            Tensor::cat(&[&cls, &patches], 1)?.broadcast_add(&self.positions(gh, gw)?.unsqueeze(0)?)?;
        let mut out = Vec::with_capacity(self.stages.len());
        for (i, layer) in self.layers.iter().enumerate() {
            xs = layer.forward(&xs)?;
            if self.stages.contains(&(i + 1)) {
                out.push(if self.apply_layernorm { self.layernorm.forward(&xs)? } else { xs.clone() });
            }
        }
        Ok(out)
    }
}

enum Resize {
    Up(ConvTranspose2d),
    Same,
    Down(Conv2d),
}

struct Reassemble {
    projection: Conv2d,
    resize: Resize,
}

/// ReLU → conv3×3 → ReLU → conv3×3, plus the input.
struct ResidualUnit {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl ResidualUnit {
    fn new(f: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let c = Conv2dConfig { padding: 1, ..Default::default() };
        Ok(Self {
            conv1: conv2d(f, f, 3, c, vb.pp("convolution1"))?,
            conv2: conv2d(f, f, 3, c, vb.pp("convolution2"))?,
        })
    }

    fn forward(&self, xs: &Tensor) -> candle_core::Result<Tensor> {
        let ys = self.conv2.forward(&self.conv1.forward(&xs.relu()?)?.relu()?)?;
        ys + xs
    }
}

struct Fusion {
    projection: Conv2d,
    residual1: ResidualUnit,
    residual2: ResidualUnit,
}

impl Fusion {
    /// Adds the refined `skip` (resized to `xs` if needed), refines, upsamples (to `size`, or
    /// ×2) with align_corners bilinear interpolation, and projects.
    fn forward(
        &self,
        xs: &Tensor,
        skip: Option<&Tensor>,
        size: Option<(usize, usize)>,
    ) -> candle_core::Result<Tensor> {
        let (_, _, h, w) = xs.dims4()?;
        let mut xs = xs.clone();
        if let Some(skip) = skip {
            let skip =
                if skip.dims() != xs.dims() { skip.upsample_bilinear2d(h, w, false)? } else { skip.clone() };
            xs = (xs + self.residual1.forward(&skip)?)?;
        }
        let xs = self.residual2.forward(&xs)?;
        let (th, tw) = size.unwrap_or((2 * h, 2 * w));
        self.projection.forward(&xs.upsample_bilinear2d(th, tw, true)?)
    }
}

struct Head {
    conv1: Conv2d,
    conv2: Conv2d,
    conv3: Conv2d,
    in_index: i64,
    metric_max_depth: Option<f64>,
}

/// The Depth-Anything-V2 network.
pub struct DepthAnything {
    backbone: Backbone,
    reassemble: Vec<Reassemble>,
    convs: Vec<Conv2d>,
    fusion: Vec<Fusion>,
    head: Head,
    patch_size: usize,
    pub config: DepthAnythingConfig,
}

impl DepthAnything {
    /// Builds the model from a VarBuilder in transformers' naming.
    pub fn new(cfg: &DepthAnythingConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        cfg.validate().map_err(candle_core::Error::Msg)?;
        let backbone = Backbone::new(cfg, vb.pp("backbone"))?;
        let neck = vb.pp("neck");
        let d = cfg.reassemble_hidden_size;
        let f = cfg.fusion_hidden_size;
        let mut reassemble = Vec::new();
        for (i, (&c, &factor)) in cfg.neck_hidden_sizes.iter().zip(&cfg.reassemble_factors).enumerate() {
            let vb = neck.pp(format!("reassemble_stage.layers.{i}"));
            let resize = if factor > 1.0 {
                let k = factor as usize;
                let tc = candle_nn::ConvTranspose2dConfig { stride: k, ..Default::default() };
                Resize::Up(candle_nn::conv_transpose2d(c, c, k, tc, vb.pp("resize"))?)
            } else if factor == 1.0 {
                Resize::Same
            } else {
                let stride = (1.0 / factor).round() as usize;
                Resize::Down(conv2d(
                    c,
                    c,
                    3,
                    Conv2dConfig { padding: 1, stride, ..Default::default() },
                    vb.pp("resize"),
                )?)
            };
            reassemble.push(Reassemble {
                projection: conv2d(d, c, 1, Default::default(), vb.pp("projection"))?,
                resize,
            });
        }
        let pad1 = Conv2dConfig { padding: 1, ..Default::default() };
        let convs = cfg
            .neck_hidden_sizes
            .iter()
            .enumerate()
            .map(|(i, &c)| conv2d_no_bias(c, f, 3, pad1, neck.pp(format!("convs.{i}"))))
            .collect::<candle_core::Result<_>>()?;
        let fusion = (0..cfg.neck_hidden_sizes.len())
            .map(|i| {
                let vb = neck.pp(format!("fusion_stage.layers.{i}"));
                Ok(Fusion {
                    projection: conv2d(f, f, 1, Default::default(), vb.pp("projection"))?,
                    residual1: ResidualUnit::new(f, vb.pp("residual_layer1"))?,
                    residual2: ResidualUnit::new(f, vb.pp("residual_layer2"))?,
                })
            })
            .collect::<candle_core::Result<_>>()?;
        let hv = vb.pp("head");
        let head = Head {
            conv1: conv2d(f, f / 2, 3, pad1, hv.pp("conv1"))?,
            conv2: conv2d(f / 2, cfg.head_hidden_size, 3, pad1, hv.pp("conv2"))?,
            conv3: conv2d(cfg.head_hidden_size, 1, 1, Default::default(), hv.pp("conv3"))?,
            in_index: cfg.head_in_index,
            metric_max_depth: cfg.metric_max_depth(),
        };
        Ok(Self {
            backbone,
            reassemble,
            convs,
            fusion,
            head,
            patch_size: cfg.patch_size,
            config: cfg.clone(),
        })
    }

    /// The token states of the backbone's stages (for debugging and parity tests).
    pub fn backbone_stages(&self, pixels: &Tensor) -> candle_core::Result<Vec<Tensor>> {
        self.backbone.forward(pixels)
    }

    /// Predicted depth (B, H, W) for pixels (B, 3, H, W), H and W multiples of the patch size:
    /// disparity for relative models, metres for metric ones.
    pub fn forward(&self, pixels: &Tensor) -> candle_core::Result<Tensor> {
        let (b, _, h, w) = pixels.dims4()?;
        let (gh, gw) = (h / self.patch_size, w / self.patch_size);
        if gh == 0 || gw == 0 {
            return Err(candle_core::Error::Msg(format!(
                "pixel values of {h}×{w} are smaller than one {p}×{p} patch",
                p = self.patch_size
            )));
        }
        let stages = self.backbone.forward(pixels)?;
        let mut features = Vec::with_capacity(stages.len());
        for ((tokens, layer), conv) in stages.iter().zip(&self.reassemble).zip(&self.convs) {
            let d = tokens.dim(2)?;
            let map =
                tokens.narrow(1, 1, gh * gw)?.reshape((b, gh, gw, d))?.permute((0, 3, 1, 2))?.contiguous()?;
            let map = layer.projection.forward(&map)?;
            let map = match &layer.resize {
                Resize::Up(t) => t.forward(&map)?,
                Resize::Same => map,
                Resize::Down(c) => c.forward(&map)?,
            };
            features.push(conv.forward(&map)?);
        }
        // Fusion runs from the deepest stage up.
        features.reverse();
        let size_of = |t: &Tensor| -> candle_core::Result<(usize, usize)> { Ok((t.dim(2)?, t.dim(3)?)) };
        let mut fused = Vec::with_capacity(features.len());
        let mut current = self.fusion[0].forward(
            &features[0],
            None,
            Some(size_of(&features[1.min(features.len() - 1)])?),
        )?;
        fused.push(current.clone());
        for i in 1..features.len() {
            let size = if i + 1 < features.len() { Some(size_of(&features[i + 1])?) } else { None };
            current = self.fusion[i].forward(&current, Some(&features[i]), size)?;
            fused.push(current.clone());
        }
        let index = if self.head.in_index < 0 { fused.len() - 1 } else { self.head.in_index as usize };
        let xs = self.head.conv1.forward(&fused[index])?;
        let xs = xs.upsample_bilinear2d(gh * self.patch_size, gw * self.patch_size, true)?;
        let xs = self.head.conv3.forward(&self.head.conv2.forward(&xs)?.relu()?)?;
        let depth = match self.head.metric_max_depth {
            None => xs.relu()?,
            Some(max_depth) => (candle_nn::ops::sigmoid(&xs)? * max_depth)?,
        };
        depth.squeeze(1)
    }
}

/// transformers 5 renamed DINOv2's attention (`attention.q_proj`, …, `attention.o_proj`); the
/// released checkpoints use the earlier names, which this module loads. Maps either onto them.
pub fn hub_name(name: &str) -> String {
    for (new, old) in [
        (".attention.q_proj.", ".attention.attention.query."),
        (".attention.k_proj.", ".attention.attention.key."),
        (".attention.v_proj.", ".attention.attention.value."),
        (".attention.o_proj.", ".attention.output.dense."),
    ] {
        if name.contains(new) {
            return name.replace(new, old);
        }
    }
    name.to_string()
}

/// Renames a checkpoint of the original repository (`pretrained.*`, `depth_head.*`) onto
/// transformers' names, splitting each fused `qkv` projection into query, key and value (the
/// inverse of transformers' `convert_depth_anything_to_hf.py`). Unknown names are an error.
pub fn original_to_hf(
    tensors: HashMap<String, Tensor>,
    num_stages: usize,
) -> Result<HashMap<String, Tensor>> {
    let mut out = HashMap::with_capacity(tensors.len() + 32);
    let unknown = |name: &str| {
        EncoderError::Checkpoint(format!("tensor `{name}` is not part of a Depth-Anything-V2 checkpoint"))
    };
    for (name, tensor) in tensors {
        if let Some(rest) = name.strip_prefix("pretrained.") {
            let mapped = match rest {
                "cls_token" => "backbone.embeddings.cls_token".to_string(),
                "mask_token" => "backbone.embeddings.mask_token".to_string(),
                "pos_embed" => "backbone.embeddings.position_embeddings".to_string(),
                "norm.weight" | "norm.bias" => format!("backbone.layernorm.{}", &rest[5..]),
                _ if rest.starts_with("patch_embed.proj.") => {
                    format!(
                        "backbone.embeddings.patch_embeddings.projection.{}",
                        &rest["patch_embed.proj.".len()..]
                    )
                }
                _ => {
                    let block = rest.strip_prefix("blocks.").ok_or_else(|| unknown(&name))?;
                    let (index, field) = block.split_once('.').ok_or_else(|| unknown(&name))?;
                    let layer = format!("backbone.encoder.layer.{index}");
                    if let Some(suffix) = field.strip_prefix("attn.qkv.") {
                        let d = tensor.dim(0)? / 3;
                        for (i, part) in ["query", "key", "value"].iter().enumerate() {
                            out.insert(
                                format!("{layer}.attention.attention.{part}.{suffix}"),
                                tensor.narrow(0, i * d, d)?,
                            );
                        }
                        continue;
                    }
                    let f = match field {
                        "ls1.gamma" => "layer_scale1.lambda1".to_string(),
                        "ls2.gamma" => "layer_scale2.lambda1".to_string(),
                        _ if field.starts_with("attn.proj.") => {
                            format!("attention.output.dense.{}", &field[10..])
                        }
                        _ if field.starts_with("norm1.")
                            || field.starts_with("norm2.")
                            || field.starts_with("mlp.fc") =>
                        {
                            field.to_string()
                        }
                        _ => return Err(unknown(&name)),
                    };
                    format!("{layer}.{f}")
                }
            };
            out.insert(mapped, tensor);
        } else if let Some(rest) = name.strip_prefix("depth_head.") {
            out.insert(head_name(rest, num_stages).ok_or_else(|| unknown(&name))?, tensor);
        } else {
            return Err(unknown(&name));
        }
    }
    Ok(out)
}

/// transformers' name of a `depth_head.*` tensor: refinenet k (1-based, shallowest first)
/// is fusion layer `num_stages - k` (the fusion runs deepest first).
fn head_name(rest: &str, num_stages: usize) -> Option<String> {
    let (first, tail) = rest.split_once('.')?;
    match first {
        "projects" => {
            let (i, t) = tail.split_once('.')?;
            Some(format!("neck.reassemble_stage.layers.{i}.projection.{t}"))
        }
        "resize_layers" => {
            let (i, t) = tail.split_once('.')?;
            Some(format!("neck.reassemble_stage.layers.{i}.resize.{t}"))
        }
        "scratch" => {
            let (module, t) = tail.split_once('.')?;
            if let Some(k) = module.strip_prefix("layer").and_then(|m| m.strip_suffix("_rn")) {
                let k: usize = k.parse().ok()?;
                return Some(format!("neck.convs.{}.{t}", k.checked_sub(1)?));
            }
            if let Some(k) = module.strip_prefix("refinenet") {
                let k: usize = k.parse().ok()?;
                let layer = format!("neck.fusion_stage.layers.{}", num_stages.checked_sub(k)?);
                let (unit, t2) = t.split_once('.')?;
                return Some(match unit {
                    "out_conv" => format!("{layer}.projection.{t2}"),
                    "resConfUnit1" | "resConfUnit2" => {
                        let (conv, t3) = t2.split_once('.')?;
                        let c = match conv {
                            "conv1" => "convolution1",
                            "conv2" => "convolution2",
                            _ => return None,
                        };
                        format!("{layer}.residual_layer{}.{c}.{t3}", &unit[11..])
                    }
                    _ => return None,
                });
            }
            match module {
                "output_conv1" => Some(format!("head.conv1.{t}")),
                "output_conv2" => {
                    let (i, t2) = t.split_once('.')?;
                    match i {
                        "0" => Some(format!("head.conv2.{t2}")),
                        "2" => Some(format!("head.conv3.{t2}")),
                        _ => None,
                    }
                }
                _ => None,
            }
        }
        _ => None,
    }
}

/// Predicted maps (B, H, W) to per-image vectors.
pub fn maps_to_vecs(depth: &Tensor) -> candle_core::Result<Vec<Vec<f32>>> {
    let b = depth.dim(0)?;
    (0..b).map(|i| depth.get(i)?.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn original_names_map_onto_transformers_names() {
        assert_eq!(
            head_name("scratch.refinenet4.out_conv.weight", 4).unwrap(),
            "neck.fusion_stage.layers.0.projection.weight"
        );
        assert_eq!(
            head_name("scratch.refinenet1.resConfUnit2.conv1.bias", 4).unwrap(),
            "neck.fusion_stage.layers.3.residual_layer2.convolution1.bias"
        );
        assert_eq!(head_name("scratch.layer3_rn.weight", 4).unwrap(), "neck.convs.2.weight");
        assert_eq!(head_name("scratch.output_conv2.2.bias", 4).unwrap(), "head.conv3.bias");
        assert_eq!(
            head_name("resize_layers.3.weight", 4).unwrap(),
            "neck.reassemble_stage.layers.3.resize.weight"
        );
        assert!(head_name("scratch.output_conv2.1.weight", 4).is_none());
        assert_eq!(
            hub_name("backbone.encoder.layer.3.attention.q_proj.bias"),
            "backbone.encoder.layer.3.attention.attention.query.bias"
        );
        let qkv = Tensor::arange(0f32, 6.0, &Device::Cpu).unwrap().reshape((6, 1)).unwrap();
        let mut t = HashMap::new();
        t.insert("pretrained.blocks.0.attn.qkv.weight".to_string(), qkv);
        let out = original_to_hf(t, 4).unwrap();
        let k = &out["backbone.encoder.layer.0.attention.attention.key.weight"];
        assert_eq!(k.flatten_all().unwrap().to_vec1::<f32>().unwrap(), vec![2.0, 3.0]);
        let mut bad = HashMap::new();
        bad.insert(
            "pretrained.blocks.0.attn.qkv_extra".to_string(),
            Tensor::zeros(1, DType::F32, &Device::Cpu).unwrap(),
        );
        assert!(original_to_hf(bad, 4).is_err());
    }

    #[test]
    fn released_configs_validate_and_bad_ones_say_why() {
        for size in [DepthSize::Small, DepthSize::Base, DepthSize::Large] {
            DepthAnythingConfig::released(size, None).validate().unwrap();
            assert_eq!(DepthAnythingConfig::released(size, Some(20.0)).metric_max_depth(), Some(20.0));
        }
        assert_eq!(
            DepthSize::from_name("depth_anything_v2_metric_hypersim_vitl.pth"),
            Some(DepthSize::Large)
        );
        let mut cfg = DepthAnythingConfig::released(DepthSize::Small, None);
        cfg.neck_hidden_sizes.pop();
        assert!(cfg.validate().unwrap_err().contains("one entry per stage"));
        let mut cfg = DepthAnythingConfig::released(DepthSize::Small, None);
        cfg.depth_estimation_type = "metric".into();
        assert!(cfg.validate().unwrap_err().contains("max_depth"));
        assert!(DepthAnythingConfig::parse("{}").unwrap_err().contains("not a Depth-Anything config"));
    }

    #[test]
    fn fields_used_as_divisors_strides_or_sizes_are_bounded() {
        let check = |edit: &dyn Fn(&mut DepthAnythingConfig), want: &str| {
            let mut cfg = DepthAnythingConfig::released(DepthSize::Small, None);
            edit(&mut cfg);
            let err = cfg.validate().unwrap_err();
            assert!(err.contains(want), "{want}: {err}");
        };
        check(
            &|c| {
                c.patch_size = 0;
                c.backbone_config.patch_size = 0;
            },
            "`patch_size` is 0",
        );
        for f in [-0.5, 0.0, 1e-300, f64::NAN, f64::INFINITY, 1.5, 32.0] {
            check(&|c| c.reassemble_factors[3] = f, &format!("`reassemble_factors[3]` is {f}"));
        }
        check(
            &|c| c.backbone_config.image_size = 13,
            "`backbone_config.image_size` is 13; expected 14..=4096",
        );
        check(&|c| c.backbone_config.image_size = 5000, "`backbone_config.image_size` is 5000");
        check(&|c| c.neck_hidden_sizes[0] = 0, "`neck_hidden_sizes[0]` is 0");
        check(&|c| c.fusion_hidden_size = 1, "`fusion_hidden_size` is 1");
        check(&|c| c.head_hidden_size = 0, "`head_hidden_size` is 0");
        check(&|c| c.backbone_config.mlp_ratio = f64::NAN, "`backbone_config.mlp_ratio` is NaN");
        check(&|c| c.backbone_config.layer_norm_eps = -1.0, "`backbone_config.layer_norm_eps` is -1");
        let mut cfg = DepthAnythingConfig::released(DepthSize::Small, None);
        cfg.depth_estimation_type = "metric".into();
        cfg.max_depth = Some(f64::INFINITY);
        assert!(cfg.validate().unwrap_err().contains("max_depth"));
        // The bounds keep what the released models and sensible variants use.
        let mut cfg = DepthAnythingConfig::released(DepthSize::Large, None);
        cfg.reassemble_factors = vec![16.0, 2.0, 1.0, 1.0 / 16.0];
        cfg.backbone_config.image_size = 14;
        cfg.validate().unwrap();
    }
}
