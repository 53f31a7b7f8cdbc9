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

/// SigLIP's vision tower of `config` with its weights in `dtype`.
pub fn semantic(
    config: siglip::VisionConfig,
    dtype: DType,
    device: &Device,
) -> Result<Random<SemanticEncoder>> {
    let map = VarMap::new();
    let processor = ImageProcessor::siglip(config.image_size);
    let encoder = SemanticEncoder::new(
        config,
        processor,
        VarBuilder::from_varmap(&map, dtype, device).pp("vision_model"),
    )?;
    Ok(Random { encoder, parameters: count(&map) })
}

/// Depth-Anything-V2 of `config` with its weights in `dtype`.
pub fn depth(config: &DepthAnythingConfig, dtype: DType, device: &Device) -> Result<Random<DepthEncoder>> {
    let map = VarMap::new();
    let processor = ImageProcessor::depth_anything(config.backbone_config.image_size);
    let encoder = DepthEncoder::new(config, processor, VarBuilder::from_varmap(&map, dtype, device))?;
    Ok(Random { encoder, parameters: count(&map) })
}

/// One set of random weights (drawn on the CPU) as two encoders: on the CPU and on `device`
/// (the device check compares their outputs). `build` constructs the encoder from a VarBuilder.
pub fn on_cpu_and<T>(device: &Device, build: impl Fn(VarBuilder) -> Result<T>) -> Result<(T, T)> {
    let map = VarMap::new();
    let cpu = build(VarBuilder::from_varmap(&map, DType::F32, &Device::Cpu))?;
    let tensors = map
        .data()
        .lock()
        .map_err(|_| EncoderError::Checkpoint("random weights: poisoned lock".into()))?
        .iter()
        .map(|(name, var)| Ok((name.clone(), var.as_tensor().to_device(device)?)))
        .collect::<Result<std::collections::HashMap<_, _>>>()?;
    let other = build(VarBuilder::from_tensors(tensors, DType::F32, device))?;
    Ok((cpu, other))
}

/// A SigLIP vision tower, a Depth-Anything-V2 and a CLIP text tower of `semantic`, `depth` and
/// `language` configurations, each as [`on_cpu_and`] pairs.
pub fn semantic_pair(
    config: siglip::VisionConfig,
    device: &Device,
) -> Result<(SemanticEncoder, SemanticEncoder)> {
    on_cpu_and(device, |vb| {
        SemanticEncoder::new(config.clone(), ImageProcessor::siglip(config.image_size), vb.pp("vision_model"))
    })
}

/// See [`semantic_pair`].
pub fn depth_pair(config: &DepthAnythingConfig, device: &Device) -> Result<(DepthEncoder, DepthEncoder)> {
    on_cpu_and(device, |vb| {
        DepthEncoder::new(config, ImageProcessor::depth_anything(config.backbone_config.image_size), vb)
    })
}

/// See [`semantic_pair`] (the one-word tokenizer of [`language`]).
pub fn language_pair(config: TextConfig, device: &Device) -> Result<(LanguageEncoder, LanguageEncoder)> {
    on_cpu_and(device, |vb| {
        LanguageEncoder::new(config.clone(), one_word_tokenizer()?, "<|endoftext|>", "<|endoftext|>", vb)
    })
}

fn one_word_tokenizer() -> Result<Tokenizer> {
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
    Ok(tokenizer)
}

/// With a one-word tokenizer: benchmarks feed token ids. Weights in `dtype`.
pub fn language(config: TextConfig, dtype: DType, device: &Device) -> Result<Random<LanguageEncoder>> {
    let map = VarMap::new();
    let vb = VarBuilder::from_varmap(&map, dtype, device);
    let encoder = LanguageEncoder::new(config, one_word_tokenizer()?, "<|endoftext|>", "<|endoftext|>", vb)?;
    Ok(Random { encoder, parameters: count(&map) })
}
