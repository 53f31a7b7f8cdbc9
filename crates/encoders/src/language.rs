//! The language stream: CLIP's text tower (candle-transformers' `clip::text_model`), pooled at
//! the end-of-text token as transformers pools it and projected by `text_projection` — not
//! normalised. `openai/clip-vit-base-patch32` gives d_l = 512. Prompts are tokenised with the
//! checkpoint's `tokenizer.json`, truncated and padded to 77 tokens.

use candle_core::{DType, Device, IndexOp, Module, Tensor};
use candle_nn::{linear_no_bias, Linear, VarBuilder};
use candle_transformers::models::clip::text_model::{Activation, ClipTextConfig, ClipTextTransformer};
use serde::Deserialize;
use tokenizers::{PaddingParams, PaddingStrategy, Tokenizer, TruncationParams};

use crate::error::{in_checkpoint, parse_file, EncoderError, Result};
use crate::hub::{locate, ModelFiles};
use crate::weights::mmap_var_builder;

/// The paper's language encoder.
pub const DEFAULT_LANGUAGE: &str = "openai/clip-vit-base-patch32";

fn default_act() -> String {
    "quick_gelu".into()
}
fn default_eps() -> f64 {
    1e-5
}
fn default_positions() -> usize {
    77
}
fn default_eos() -> u32 {
    2
}

/// The longest prompt a config may ask for, in tokens (CLIP's is 77): every prompt is padded
/// to `max_position_embeddings`, so it sizes each prompt's attention.
pub const MAX_TEXT_POSITIONS: usize = 4096;
/// The start and end tokens.
const MIN_TEXT_POSITIONS: usize = 2;
/// Token ids are u32.
const MAX_VOCAB: u64 = 1 << 32;

/// The text fields of a CLIP `config.json` (`text_config` of a full model, or the top level of
/// a text-only one; `projection_dim` from either).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct TextConfig {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    #[serde(default = "default_positions")]
    pub max_position_embeddings: usize,
    #[serde(default = "default_act")]
    pub hidden_act: String,
    #[serde(default = "default_eps")]
    pub layer_norm_eps: f64,
    /// transformers pools at the argmax of the ids when this is 2 (the released configs'
    /// legacy value, where end-of-text has the largest id), else at the first `eos_token_id`.
    #[serde(default = "default_eos")]
    pub eos_token_id: u32,
    #[serde(default)]
    pub projection_dim: Option<usize>,
}

impl TextConfig {
    /// CLIP ViT-B/32's text tower.
    pub fn vit_base_patch32() -> Self {
        Self {
            vocab_size: 49408,
            hidden_size: 512,
            intermediate_size: 2048,
            num_hidden_layers: 12,
            num_attention_heads: 8,
            max_position_embeddings: 77,
            hidden_act: "quick_gelu".into(),
            layer_norm_eps: 1e-5,
            eos_token_id: 2,
            projection_dim: Some(512),
        }
    }

    pub fn parse(text: &str) -> std::result::Result<Self, String> {
        let json: serde_json::Value = serde_json::from_str(text).map_err(|e| format!("not JSON: {e}"))?;
        let section = json.get("text_config").unwrap_or(&json);
        let mut cfg: Self =
            serde_json::from_value(section.clone()).map_err(|e| format!("text config: {e}"))?;
        if let Some(p) = json.get("projection_dim").and_then(|p| p.as_u64()) {
            cfg.projection_dim = Some(usize::try_from(p).unwrap_or(usize::MAX));
        }
        cfg.validate()?;
        Ok(cfg)
    }

    /// The checks of [`TextConfig::parse`]: every size the tower divides by or allocates from is
    /// in range.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let cfg = self;
        if cfg.hidden_act != "quick_gelu" {
            return Err(format!(
                "hidden_act `{}` is not supported (candle's CLIP text model has quick_gelu)",
                cfg.hidden_act
            ));
        }
        if (cfg.layer_norm_eps - 1e-5).abs() > 1e-12 {
            return Err(format!(
                "layer_norm_eps {} is not supported (candle's CLIP text model uses 1e-5)",
                cfg.layer_norm_eps
            ));
        }
        crate::error::check_heads(cfg.hidden_size, cfg.num_attention_heads, "")?;
        crate::error::check_positive(cfg.vocab_size, "vocab_size", "49408 for CLIP")?;
        if cfg.vocab_size as u64 > MAX_VOCAB {
            return Err(format!(
                "`vocab_size` is {}; expected at most {MAX_VOCAB} (token ids are u32; 49408 for CLIP)",
                cfg.vocab_size
            ));
        }
        crate::error::check_positive(cfg.intermediate_size, "intermediate_size", "2048 for CLIP ViT-B/32")?;
        crate::error::check_positive(cfg.num_hidden_layers, "num_hidden_layers", "12 for CLIP ViT-B/32")?;
        if !(MIN_TEXT_POSITIONS..=MAX_TEXT_POSITIONS).contains(&cfg.max_position_embeddings) {
            return Err(format!(
                "`max_position_embeddings` is {}; expected {MIN_TEXT_POSITIONS}..={MAX_TEXT_POSITIONS} \
                 tokens, room for the start and end tokens (77 for CLIP)",
                cfg.max_position_embeddings
            ));
        }
        match cfg.projection_dim {
            None => return Err("no `projection_dim`: the checkpoint needs a text projection".into()),
            Some(0) => {
                return Err("`projection_dim` is 0; expected a positive width (512 for CLIP ViT-B/32)".into())
            }
            Some(_) => {}
        }
        Ok(())
    }

    fn candle(&self) -> ClipTextConfig {
        ClipTextConfig {
            vocab_size: self.vocab_size,
            embed_dim: self.hidden_size,
            activation: Activation::QuickGelu,
            intermediate_size: self.intermediate_size,
            max_position_embeddings: self.max_position_embeddings,
            pad_with: None,
            num_hidden_layers: self.num_hidden_layers,
            num_attention_heads: self.num_attention_heads,
            projection_dim: self.projection_dim.unwrap_or(self.hidden_size),
        }
    }
}

/// CLIP's text tower, its projection and its tokenizer.
pub struct LanguageEncoder {
    model: ClipTextTransformer,
    projection: Linear,
    tokenizer: Tokenizer,
    pub config: TextConfig,
    end_of_text: u32,
    device: Device,
}

fn special_token(files: &ModelFiles, key: &str) -> Option<String> {
    for file in ["special_tokens_map.json", "tokenizer_config.json"] {
        let Some(path) = files.get(file) else { continue };
        let Ok(text) = std::fs::read_to_string(path) else { continue };
        let Ok(json) = serde_json::from_str::<serde_json::Value>(&text) else { continue };
        match json.get(key) {
            Some(serde_json::Value::String(s)) => return Some(s.clone()),
            Some(v) => {
                if let Some(s) = v.get("content").and_then(|c| c.as_str()) {
                    return Some(s.to_string());
                }
            }
            None => {}
        }
    }
    None
}

impl LanguageEncoder {
    /// Loads from a local directory or a repository id in the Hugging Face cache.
    pub fn load(name: &str, dtype: DType, device: &Device) -> Result<Self> {
        let files =
            locate(name, &["config.json", "model.safetensors", "tokenizer.json"], "language encoder")?;
        Self::from_files(&files, dtype, device)
    }

    pub fn from_files(files: &ModelFiles, dtype: DType, device: &Device) -> Result<Self> {
        let config_path = files.require("config.json")?;
        let config = parse_file(&config_path, TextConfig::parse)?;
        let tokenizer_path = files.require("tokenizer.json")?;
        let tokenizer = Tokenizer::from_file(&tokenizer_path).map_err(|e| {
            EncoderError::Checkpoint(format!("{}: not a tokenizer: {e}", tokenizer_path.display()))
        })?;
        let eos = special_token(files, "eos_token").unwrap_or_else(|| "<|endoftext|>".into());
        let pad = special_token(files, "pad_token").unwrap_or_else(|| eos.clone());
        let vb = mmap_var_builder(files, dtype, device)?;
        Self::new(config, tokenizer, &eos, &pad, vb).map_err(in_checkpoint(&files.name))
    }

    /// Builds the tower from a VarBuilder holding `text_model.*` and `text_projection.weight`.
    pub fn new(
        config: TextConfig,
        mut tokenizer: Tokenizer,
        eos: &str,
        pad: &str,
        vb: VarBuilder,
    ) -> Result<Self> {
        config.validate().map_err(|e| EncoderError::Checkpoint(format!("text config: {e}")))?;
        let token = |t: &str| {
            tokenizer
                .token_to_id(t)
                .ok_or_else(|| EncoderError::Checkpoint(format!("the tokenizer has no token `{t}`")))
        };
        let end_of_text = token(eos)?;
        let pad_id = token(pad)?;
        let max_length = config.max_position_embeddings;
        tokenizer
            .with_truncation(Some(TruncationParams { max_length, ..Default::default() }))
            .map_err(|e| EncoderError::Checkpoint(format!("tokenizer truncation: {e}")))?;
        tokenizer.with_padding(Some(PaddingParams {
            strategy: PaddingStrategy::Fixed(max_length),
            pad_id,
            pad_token: pad.to_string(),
            ..Default::default()
        }));
        let device = vb.device().clone();
        let model = ClipTextTransformer::new(vb.pp("text_model"), &config.candle())?;
        let projection = linear_no_bias(
            config.hidden_size,
            config.projection_dim.unwrap_or(config.hidden_size),
            vb.pp("text_projection"),
        )?;
        Ok(Self { model, projection, tokenizer, config, end_of_text, device })
    }

    /// d_l.
    pub fn dim(&self) -> usize {
        self.config.projection_dim.unwrap_or(self.config.hidden_size)
    }

    /// Token ids (77 each) as transformers' tokenizer gives them with
    /// `padding="max_length", truncation=True`.
    pub fn token_ids(&self, prompts: &[&str]) -> Result<Vec<Vec<u32>>> {
        prompts
            .iter()
            .map(|p| {
                self.tokenizer
                    .encode(*p, true)
                    .map(|e| e.get_ids().to_vec())
                    .map_err(|e| EncoderError::Input(format!("cannot tokenise {p:?}: {e}")))
            })
            .collect()
    }

    /// The position transformers pools at.
    fn pooled_position(&self, ids: &[u32]) -> usize {
        if self.config.eos_token_id == 2 {
            // First maximum, as torch.argmax.
            ids.iter().enumerate().fold(0, |best, (i, &v)| if v > ids[best] { i } else { best })
        } else {
            ids.iter().position(|&v| v == self.end_of_text).unwrap_or(0)
        }
    }

    /// Projected text embeddings (B, d_l) for token ids.
    pub fn forward(&self, ids: &[Vec<u32>]) -> Result<Tensor> {
        let len = self.config.max_position_embeddings;
        if let Some(bad) =
            ids.iter().find(|t| t.len() != len || t.iter().any(|&v| v as usize >= self.config.vocab_size))
        {
            return Err(EncoderError::Input(format!(
                "token ids must be {len} ids below {}, got {} ids",
                self.config.vocab_size,
                bad.len()
            )));
        }
        let flat: Vec<u32> = ids.iter().flatten().copied().collect();
        let input = Tensor::from_vec(flat, (ids.len(), len), &self.device)?;
        let states = self.model.forward_with_mask(&input, usize::MAX)?;
        let pooled = ids
            .iter()
            .enumerate()
            .map(|(b, t)| states.i((b, self.pooled_position(t)))?.unsqueeze(0))
            .collect::<candle_core::Result<Vec<_>>>()?;
        let pooled = Tensor::cat(&pooled, 0)?;
        Ok(self.projection.forward(&pooled)?.to_dtype(DType::F32)?)
    }

    /// Embeddings (B, d_l) of prompts.
    pub fn encode(&self, prompts: &[&str]) -> Result<Tensor> {
        self.forward(&self.token_ids(prompts)?)
    }
}
