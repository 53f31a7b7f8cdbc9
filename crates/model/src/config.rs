//! Model configuration (docs/model.md#configuration and #variants): the field names are the JSON names.

use serde::de::{self, Deserializer};
use serde::{Deserialize, Serialize, Serializer};
use std::path::Path;

use crate::error::{ModelError, Result};

/// Largest count a config may set: layers, heads, queries, Fourier bands, cameras, frames,
/// horizon, Euler steps, the FFN multiplier and the conv width.
pub const MAX_COUNT: usize = 1024;
/// Largest width a config may set: feature and model dimensions, image and patch sides.
pub const MAX_WIDTH: usize = 65536;

/// Which visual tokens feed DA-CoT and the backbone (docs/model.md#variants).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VisualTokens {
    /// Gaussian Spatial Tokenizer: T_o·M·N_g pooled Gaussian tokens.
    Gst,
    /// Every patch token, projected, with a learned position per patch.
    #[serde(rename = "flat2d")]
    Flat2d,
    /// As `flat2d`, on `[f ⊕ d]` (raw patch depth appended).
    #[serde(rename = "flat2d_depth")]
    Flat2dDepth,
}

impl VisualTokens {
    /// The configuration name: `gst`, `flat2d` or `flat2d_depth`.
    pub fn name(self) -> &'static str {
        match self {
            VisualTokens::Gst => "gst",
            VisualTokens::Flat2d => "flat2d",
            VisualTokens::Flat2dDepth => "flat2d_depth",
        }
    }
}

/// The frame of the Gaussian means' Fourier features (docs/model.md#gaussian-spatial-tokenizer and #variants).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GstFrame {
    /// Each camera's own frame (the paper).
    Camera,
    /// A frame shared by all cameras, from their camera-to-world extrinsics.
    World,
}

impl GstFrame {
    pub fn name(self) -> &'static str {
        match self {
            GstFrame::Camera => "camera",
            GstFrame::World => "world",
        }
    }
}

/// An on/off switch. Written as `"on"` / `"off"`; `true` / `false` are accepted on reading.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Switch(pub bool);

impl Switch {
    pub const ON: Switch = Switch(true);
    pub const OFF: Switch = Switch(false);
    pub fn is_on(self) -> bool {
        self.0
    }
}

impl Serialize for Switch {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(if self.0 { "on" } else { "off" })
    }
}

impl<'de> Deserialize<'de> for Switch {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        match serde_json::Value::deserialize(d)? {
            serde_json::Value::Bool(b) => Ok(Switch(b)),
            serde_json::Value::String(s) if s == "on" => Ok(Switch(true)),
            serde_json::Value::String(s) if s == "off" => Ok(Switch(false)),
            other => Err(de::Error::custom(format!("expected \"on\" or \"off\", got {other}"))),
        }
    }
}

/// The GaussVLA configuration. Field names are exactly those of docs/model.md#configuration and #variants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GaussVlaConfig {
    pub t_obs: usize,
    pub num_cameras: usize,
    pub image_size: usize,
    pub patch_size: usize,
    pub d_sem: usize,
    pub d_lang: usize,
    pub fourier_bands: usize,
    pub workspace_radius: f64,
    pub d_gst: usize,
    pub gst_queries: usize,
    pub gst_heads: usize,
    pub d_cot: usize,
    pub cot_queries: usize,
    pub cot_heads: usize,
    pub d_model: usize,
    pub mamba_layers: usize,
    pub d_inner: usize,
    pub d_state: usize,
    pub d_conv: usize,
    pub dt_rank: usize,
    pub decoder_layers: usize,
    pub decoder_heads: usize,
    pub horizon: usize,
    pub action_dim: usize,
    pub euler_steps: usize,
    pub ffn_mult: usize,
    // Ablation variants (docs/model.md#variants).
    pub visual_tokens: VisualTokens,
    pub dacot: Switch,
    pub cot_supervision: Switch,
    pub confidence_bias: Switch,
    /// Width of the robot-state vector read as one extra backbone token; 0 (the paper) for none.
    pub proprio_dim: usize,
    /// The frame of the means' Fourier features: `camera` (the paper) or `world`.
    pub gst_frame: GstFrame,
}

impl Default for GaussVlaConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl GaussVlaConfig {
    /// The paper's configuration (docs/model.md#configuration defaults).
    pub fn paper() -> Self {
        Self {
            t_obs: 1,
            num_cameras: 2,
            image_size: 224,
            patch_size: 14,
            d_sem: 1152,
            d_lang: 512,
            fourier_bands: 10,
            workspace_radius: 0.8,
            d_gst: 512,
            gst_queries: 128,
            gst_heads: 8,
            d_cot: 512,
            cot_queries: 4,
            cot_heads: 8,
            d_model: 512,
            mamba_layers: 5,
            d_inner: 1024,
            d_state: 16,
            d_conv: 4,
            dt_rank: 32,
            decoder_layers: 2,
            decoder_heads: 4,
            horizon: 10,
            action_dim: 7,
            euler_steps: 10,
            ffn_mult: 4,
            visual_tokens: VisualTokens::Gst,
            dacot: Switch::ON,
            cot_supervision: Switch::ON,
            confidence_bias: Switch::ON,
            proprio_dim: 0,
            gst_frame: GstFrame::Camera,
        }
    }

    /// A tiny configuration for tests and CPU experiments (every module present, small dims).
    pub fn tiny() -> Self {
        Self {
            t_obs: 1,
            num_cameras: 2,
            image_size: 56,
            patch_size: 14,
            d_sem: 32,
            d_lang: 16,
            fourier_bands: 4,
            workspace_radius: 0.8,
            d_gst: 32,
            gst_queries: 8,
            gst_heads: 4,
            d_cot: 32,
            cot_queries: 2,
            cot_heads: 4,
            d_model: 32,
            mamba_layers: 2,
            d_inner: 64,
            d_state: 8,
            d_conv: 4,
            dt_rank: 2,
            decoder_layers: 2,
            decoder_heads: 4,
            horizon: 4,
            action_dim: 3,
            euler_steps: 10,
            ffn_mult: 4,
            ..Self::paper()
        }
    }

    /// A named preset: `paper` or `tiny`.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "paper" => Ok(Self::paper()),
            "tiny" => Ok(Self::tiny()),
            other => {
                Err(ModelError::Config(format!("unknown preset `{other}` (expected `paper` or `tiny`)")))
            }
        }
    }

    /// Parses JSON: unknown fields are rejected by name (all of them), a field of the wrong
    /// type is named with its value, missing fields take paper defaults.
    pub fn from_json_str(text: &str) -> Result<Self> {
        let fields = serde_json::from_str::<serde_json::Map<String, serde_json::Value>>(text)
            .map_err(|e| ModelError::Config(format!("expected a JSON object of config fields: {e}")))?;
        let known = Self::field_names();
        let unknown: Vec<String> =
            fields.keys().filter(|k| !known.contains(k)).map(|k| format!("`{k}`")).collect();
        if !unknown.is_empty() {
            let plural = if unknown.len() > 1 { "s" } else { "" };
            return Err(ModelError::Config(format!(
                "unknown field{plural} {} (known: {})",
                unknown.join(", "),
                known.join(", ")
            )));
        }
        // Each field alone, so that every field of the wrong type is named with its value.
        let mistyped: Vec<String> = fields
            .iter()
            .filter_map(|(k, v)| {
                let one = serde_json::Value::Object([(k.clone(), v.clone())].into_iter().collect());
                serde_json::from_value::<Self>(one).err().map(|e| format!("field `{k}` = {v}: {e}"))
            })
            .collect();
        if !mistyped.is_empty() {
            return Err(ModelError::Config(mistyped.join("; ")));
        }
        // From the text itself: a field written twice is an error, not the last one wins.
        let cfg: Self = serde_json::from_str(text).map_err(|e| ModelError::Config(e.to_string()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The JSON field names, in alphabetical order.
    pub fn field_names() -> Vec<String> {
        let json = serde_json::to_value(Self::paper()).expect("config serialises");
        json.as_object().expect("config is an object").keys().cloned().collect()
    }

    pub fn to_json_string(&self) -> String {
        serde_json::to_string_pretty(self).expect("config serialises")
    }

    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ModelError::Config(format!("{}: {e}", path.display())))?;
        Self::from_json_str(&text)
            .map_err(|e| ModelError::Config(format!("{}: {}", path.display(), e.message())))
    }

    /// Sets one field from `key=value` text (the value is JSON, or a bare string).
    pub fn set(&mut self, assignment: &str) -> Result<()> {
        self.set_all(&[assignment])
    }

    /// Sets several fields, then checks the result once (so that related fields, such as
    /// `image_size` and `patch_size`, can change together in any order).
    pub fn set_all<S: AsRef<str>>(&mut self, assignments: &[S]) -> Result<()> {
        let mut cfg = self.clone();
        for a in assignments {
            cfg.set_unchecked(a.as_ref())?;
        }
        cfg.validate()?;
        *self = cfg;
        Ok(())
    }

    /// Sets one field without checking its relations to the others (call [`Self::validate`]).
    pub fn set_unchecked(&mut self, assignment: &str) -> Result<()> {
        let (key, value) = assignment
            .split_once('=')
            .ok_or_else(|| ModelError::Config(format!("`{assignment}`: expected key=value")))?;
        let key = key.trim();
        let value = value.trim();
        let mut json = serde_json::to_value(&*self).expect("config serialises");
        let map = json.as_object_mut().expect("config is an object");
        if !map.contains_key(key) {
            return Err(ModelError::Config(format!(
                "unknown field `{key}` (known: {})",
                Self::field_names().join(", ")
            )));
        }
        let parsed = serde_json::from_str::<serde_json::Value>(value)
            .unwrap_or_else(|_| serde_json::Value::String(value.to_string()));
        map.insert(key.to_string(), parsed);
        *self = serde_json::from_value(json)
            .map_err(|e| ModelError::Config(format!("field `{key}` = `{value}`: {e}")))?;
        Ok(())
    }

    /// Checks the relations between fields that the modules rely on.
    pub fn validate(&self) -> Result<()> {
        let err = |m: String| Err(ModelError::Config(m));
        let positive = [
            ("t_obs", self.t_obs),
            ("num_cameras", self.num_cameras),
            ("image_size", self.image_size),
            ("patch_size", self.patch_size),
            ("d_sem", self.d_sem),
            ("d_lang", self.d_lang),
            ("d_gst", self.d_gst),
            ("gst_queries", self.gst_queries),
            ("gst_heads", self.gst_heads),
            ("d_cot", self.d_cot),
            ("cot_queries", self.cot_queries),
            ("cot_heads", self.cot_heads),
            ("d_model", self.d_model),
            ("mamba_layers", self.mamba_layers),
            ("d_inner", self.d_inner),
            ("d_state", self.d_state),
            ("d_conv", self.d_conv),
            ("dt_rank", self.dt_rank),
            ("decoder_heads", self.decoder_heads),
            ("horizon", self.horizon),
            ("action_dim", self.action_dim),
            ("euler_steps", self.euler_steps),
            ("ffn_mult", self.ffn_mult),
        ];
        for (name, v) in positive {
            if v == 0 {
                return err(format!("`{name}` must be at least 1"));
            }
        }
        // Bounds far above any configuration of the paper, so that a corrupted or mistyped
        // config is refused before anything is sized from it (found by fuzzing the checkpoint
        // loader: `mamba_layers` = 2^64 − 1 built layers without end).
        let counts = [
            ("t_obs", self.t_obs),
            ("num_cameras", self.num_cameras),
            ("fourier_bands", self.fourier_bands),
            ("gst_queries", self.gst_queries),
            ("gst_heads", self.gst_heads),
            ("cot_queries", self.cot_queries),
            ("cot_heads", self.cot_heads),
            ("mamba_layers", self.mamba_layers),
            ("decoder_layers", self.decoder_layers),
            ("decoder_heads", self.decoder_heads),
            ("d_conv", self.d_conv),
            ("ffn_mult", self.ffn_mult),
            ("horizon", self.horizon),
            ("euler_steps", self.euler_steps),
        ];
        let widths = [
            ("image_size", self.image_size),
            ("patch_size", self.patch_size),
            ("d_sem", self.d_sem),
            ("d_lang", self.d_lang),
            ("d_gst", self.d_gst),
            ("d_cot", self.d_cot),
            ("d_model", self.d_model),
            ("d_inner", self.d_inner),
            ("d_state", self.d_state),
            ("dt_rank", self.dt_rank),
            ("action_dim", self.action_dim),
            ("proprio_dim", self.proprio_dim),
        ];
        for (limit, fields) in [(MAX_COUNT, &counts[..]), (MAX_WIDTH, &widths[..])] {
            if let Some((name, v)) = fields.iter().find(|(_, v)| *v > limit) {
                return err(format!("`{name}` is {v}; at most {limit} is accepted"));
            }
        }
        if !self.image_size.is_multiple_of(self.patch_size) {
            return err(format!(
                "`image_size` ({}) must be a multiple of `patch_size` ({})",
                self.image_size, self.patch_size
            ));
        }
        for (dim, heads, dn, hn) in [
            (self.d_gst, self.gst_heads, "d_gst", "gst_heads"),
            (self.d_cot, self.cot_heads, "d_cot", "cot_heads"),
            (self.d_model, self.decoder_heads, "d_model", "decoder_heads"),
        ] {
            if dim % heads != 0 {
                return err(format!("`{dn}` ({dim}) must be divisible by `{hn}` ({heads})"));
            }
        }
        for (name, w) in [("d_cot", self.d_cot), ("d_model", self.d_model)] {
            if w % 2 != 0 {
                return err(format!("`{name}` ({w}) must be even (sin-cos time embedding)"));
            }
        }
        if !(self.workspace_radius.is_finite() && self.workspace_radius > 0.0) {
            return err(format!(
                "`workspace_radius` must be a positive number, got {}",
                self.workspace_radius
            ));
        }
        Ok(())
    }

    /// P: patches per image.
    pub fn num_patches(&self) -> usize {
        let side = self.image_size / self.patch_size;
        side * side
    }

    /// Side of the patch grid.
    pub fn patch_grid(&self) -> usize {
        self.image_size / self.patch_size
    }

    /// d_g = d_s + 6L + 3.
    pub fn d_geo(&self) -> usize {
        self.d_sem + 6 * self.fourier_bands + 3
    }

    pub fn num_images(&self) -> usize {
        self.t_obs * self.num_cameras
    }

    /// Visual tokens per sample: T_o·M·N_g (gst) or T_o·M·P (flat variants).
    pub fn num_visual_tokens(&self) -> usize {
        match self.visual_tokens {
            VisualTokens::Gst => self.num_images() * self.gst_queries,
            _ => self.num_images() * self.num_patches(),
        }
    }

    /// Reasoning tokens in the sequence (0 with `dacot` off).
    pub fn num_reasoning_tokens(&self) -> usize {
        if self.dacot.is_on() {
            self.cot_queries
        } else {
            0
        }
    }

    /// Robot-state tokens in the sequence: 1 with `proprio_dim` > 0, else 0.
    pub fn num_proprio_tokens(&self) -> usize {
        usize::from(self.has_proprio())
    }

    /// Whether the policy reads the robot state (`proprio_dim` > 0).
    pub fn has_proprio(&self) -> bool {
        self.proprio_dim > 0
    }

    /// Backbone sequence length: 2 + proprio + visual + N_r + H.
    pub fn seq_len(&self) -> usize {
        2 + self.num_proprio_tokens() + self.num_visual_tokens() + self.num_reasoning_tokens() + self.horizon
    }

    /// Whether the policy reads camera extrinsics: world-frame Gaussians (the `gst` variant).
    pub fn needs_extrinsics(&self) -> bool {
        self.has_gst() && self.gst_frame == GstFrame::World
    }

    /// Whether the Gaussian tokenizer (and so `gst.mu`, `gst.alpha`, L_GST) exists.
    pub fn has_gst(&self) -> bool {
        self.visual_tokens == VisualTokens::Gst
    }

    /// Width of the visual tokens (d_z).
    pub fn d_visual(&self) -> usize {
        self.d_gst
    }
}
