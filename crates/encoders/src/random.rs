//! Encoders of the released architectures with random weights (candle's default
//! initialisations), for benchmarks: the time of a forward pass depends on the shapes alone.

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use candle_transformers::models::siglip;
use tokenizers::models::wordlevel::WordLevel;
use tokenizers::{AddedToken, Tokenizer};

use crate::depth::DepthEncoder;
use crate::depth_anything::DepthAnythingConfig;
use crate::error::{EncoderError, Result};
use crate::language::{LanguageEncoder, TextConfig};
use crate::processor::ImageProcessor;
use crate::semantic::SemanticEncoder;

/// An encoder and its parameter count.
pub struct Random<T> {
    pub encoder: T,
    pub parameters: usize,
}

fn count(map: &VarMap) -> usize {
    map.all_vars().iter().map(|v| v.elem_count()).sum()
}

pub fn semantic(config: siglip::VisionConfig, device: &Device) -> Result<Random<SemanticEncoder>> {
    let map = VarMap::new();
    let processor = ImageProcessor::siglip(config.image_size);
    let encoder = SemanticEncoder::new(
        config,
        processor,
        VarBuilder::from_varmap(&map, DType::F32, device).pp("vision_model"),
    )?;
    Ok(Random { encoder, parameters: count(&map) })
}

pub fn depth(config: &DepthAnythingConfig, device: &Device) -> Result<Random<DepthEncoder>> {
    let map = VarMap::new();
    let processor = ImageProcessor::depth_anything(config.backbone_config.image_size);
    let encoder = DepthEncoder::new(config, processor, VarBuilder::from_varmap(&map, DType::F32, device))?;
    Ok(Random { encoder, parameters: count(&map) })
}

/// With a one-word tokenizer: benchmarks feed token ids.
pub fn language(config: TextConfig, device: &Device) -> Result<Random<LanguageEncoder>> {
    let map = VarMap::new();
    let vocab = [("<|endoftext|>".to_string(), 0u32)].into_iter().collect();
    let model = WordLevel::builder()
        .vocab(vocab)
        .unk_token("<|endoftext|>".into())
        .build()
        .map_err(|e| EncoderError::Checkpoint(format!("benchmark tokenizer: {e}")))?;
    let mut tokenizer = Tokenizer::new(model);
    tokenizer
        .add_special_tokens([AddedToken::from("<|endoftext|>", true)])
        .map_err(|e| EncoderError::Checkpoint(format!("benchmark tokenizer: {e}")))?;
    let vb = VarBuilder::from_varmap(&map, DType::F32, device);
    let encoder = LanguageEncoder::new(config, tokenizer, "<|endoftext|>", "<|endoftext|>", vb)?;
    Ok(Random { encoder, parameters: count(&map) })
}
