//! Checkpoints: round trips are bit-exact, bf16 loads, and every malformed piece gets an
//! error naming the file and the tensor or field.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Tensor};
use gaussvla_model::checkpoint::{self, Checkpoint, CONFIG_FILE, WEIGHTS_FILE};
use gaussvla_model::init::initial_weights;
use gaussvla_model::synthetic::{random_inputs, random_normal};
use gaussvla_model::{GaussVla, GaussVlaConfig};

fn outputs(model: &GaussVla, cfg: &GaussVlaConfig) -> candle_core::Result<Vec<f32>> {
    let dev = Device::Cpu;
    let inputs = random_inputs(cfg, 2, 1, &dev)?;
    let noise = random_normal(&[2, cfg.horizon, cfg.action_dim], 2, &dev)?;
    model.sample(&inputs, &noise)?.flatten_all()?.to_vec1::<f32>()
}

fn err_of(dir: &Path) -> String {
    Checkpoint::load(dir, &Device::Cpu).expect_err("load should fail").to_string()
}

#[test]
fn save_then_load_gives_bit_identical_outputs() -> anyhow_free::R {
    let dir = tempdir("roundtrip");
    let cfg = GaussVlaConfig::tiny();
    // With the robot-state token too: config, tensor and outputs round-trip.
    let proprio = GaussVlaConfig { proprio_dim: 4, ..cfg.clone() };
    let weights = initial_weights(&proprio, 3, &Device::Cpu)?;
    let before = outputs(&checkpoint::policy_from_weights(&proprio, &weights, &Device::Cpu)?, &proprio)?;
    checkpoint::save(&dir, &proprio, &weights, DType::F32)?;
    let loaded = Checkpoint::load(&dir, &Device::Cpu)?;
    assert_eq!(loaded.config, proprio);
    assert!(loaded.weights.contains_key("embed.proprio_proj.weight"));
    assert_eq!(before, outputs(&loaded.policy(&Device::Cpu)?, &proprio)?);

    let weights = initial_weights(&cfg, 3, &Device::Cpu)?;
    let before = outputs(&checkpoint::policy_from_weights(&cfg, &weights, &Device::Cpu)?, &cfg)?;
    checkpoint::save(&dir, &cfg, &weights, DType::F32)?;
    let loaded = Checkpoint::load(&dir, &Device::Cpu)?;
    assert_eq!(loaded.config, cfg);
    let after = outputs(&loaded.policy(&Device::Cpu)?, &cfg)?;
    assert_eq!(before, after);
    // No temporary files are left behind.
    let names: Vec<String> =
        std::fs::read_dir(&dir)?.map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    let mut names = names;
    names.sort();
    assert_eq!(names, vec![CONFIG_FILE.to_string(), WEIGHTS_FILE.to_string()]);
    // Saving over an existing checkpoint replaces it.
    let other = initial_weights(&cfg, 4, &Device::Cpu)?;
    checkpoint::save(&dir, &cfg, &other, DType::F32)?;
    let reloaded = outputs(&Checkpoint::load(&dir, &Device::Cpu)?.policy(&Device::Cpu)?, &cfg)?;
    assert_ne!(reloaded, after);
    Ok(())
}

#[test]
fn bf16_checkpoints_load_as_rounded_f32() -> anyhow_free::R {
    let dir = tempdir("bf16");
    let cfg = GaussVlaConfig::tiny();
    let weights = initial_weights(&cfg, 5, &Device::Cpu)?;
    checkpoint::save(&dir, &cfg, &weights, DType::BF16)?;
    let raw = candle_core::safetensors::load(dir.join(WEIGHTS_FILE), &Device::Cpu)?;
    assert!(raw.values().all(|t| t.dtype() == DType::BF16));
    let loaded = Checkpoint::load(&dir, &Device::Cpu)?;
    let name = "backbone.layers.0.mixer.in_proj.weight";
    let expected = weights[name].to_dtype(DType::BF16)?.to_dtype(DType::F32)?;
    let diff = (&loaded.weights[name] - expected)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
    assert_eq!(diff, 0.0);
    assert!(outputs(&loaded.policy(&Device::Cpu)?, &cfg)?.iter().all(|v| v.is_finite()));
    Ok(())
}

#[test]
fn loading_names_every_missing_unexpected_and_misshaped_tensor() -> anyhow_free::R {
    let dir = tempdir("mismatch");
    let cfg = GaussVlaConfig::tiny();
    let mut weights: HashMap<String, Tensor> = initial_weights(&cfg, 6, &Device::Cpu)?;
    weights.remove("gst.queries");
    weights.remove("decoder.layers.1.norm2.bias");
    weights.insert("gst.extra".into(), Tensor::zeros(3, DType::F32, &Device::Cpu)?);
    weights.insert("embed.pos".into(), Tensor::zeros((5, cfg.d_model), DType::F32, &Device::Cpu)?);
    checkpoint::save(&dir, &cfg, &weights, DType::F32)?;
    let msg = err_of(&dir);
    assert!(msg.contains(WEIGHTS_FILE), "{msg}");
    assert!(msg.contains("4 problems"), "{msg}");
    assert!(msg.contains("missing tensor `gst.queries` (expected shape [8, 32])"), "{msg}");
    assert!(msg.contains("missing tensor `decoder.layers.1.norm2.bias`"), "{msg}");
    assert!(msg.contains("unexpected tensor `gst.extra`"), "{msg}");
    assert!(msg.contains("tensor `embed.pos` has shape [5, 32], expected [24, 32]"), "{msg}");
    Ok(())
}

#[test]
fn a_checkpoint_of_another_variant_is_rejected_by_name() -> anyhow_free::R {
    let dir = tempdir("variant");
    let cfg = GaussVlaConfig::tiny();
    let weights = initial_weights(&cfg, 7, &Device::Cpu)?;
    let flat = GaussVlaConfig { visual_tokens: gaussvla_model::VisualTokens::Flat2d, ..cfg };
    checkpoint::save(&dir, &flat, &weights, DType::F32)?;
    let msg = err_of(&dir);
    assert!(msg.contains("missing tensor `flat.proj.weight`"), "{msg}");
    assert!(msg.contains("unexpected tensor `gst.param_head.fc1.weight`"), "{msg}");
    // A config that reads the robot state, over weights without its token.
    let proprio = GaussVlaConfig { proprio_dim: 4, ..GaussVlaConfig::tiny() };
    checkpoint::save(&dir, &proprio, &weights, DType::F32)?;
    let msg = err_of(&dir);
    assert!(msg.contains("missing tensor `embed.proprio_proj.weight` (expected shape [32, 4])"), "{msg}");
    assert!(msg.contains("tensor `embed.pos` has shape [24, 32], expected [25, 32]"), "{msg}");
    Ok(())
}

#[test]
fn corrupt_files_get_errors_naming_them() -> anyhow_free::R {
    let dir = tempdir("corrupt");
    let cfg = GaussVlaConfig::tiny();
    let weights = initial_weights(&cfg, 8, &Device::Cpu)?;
    checkpoint::save(&dir, &cfg, &weights, DType::F32)?;
    // Truncated weights.
    let path = dir.join(WEIGHTS_FILE);
    let bytes = std::fs::read(&path)?;
    std::fs::write(&path, &bytes[..bytes.len() / 2])?;
    let msg = err_of(&dir);
    assert!(msg.contains("model.safetensors") && msg.contains("not a readable safetensors file"), "{msg}");
    // Missing weights.
    std::fs::remove_file(&path)?;
    assert!(err_of(&dir).contains("model.safetensors not found"));
    // Bad config: unknown field, wrong type.
    checkpoint::save(&dir, &cfg, &weights, DType::F32)?;
    std::fs::write(dir.join(CONFIG_FILE), r#"{"d_model": 32, "d_modle": 4}"#)?;
    let msg = err_of(&dir);
    assert!(msg.contains("config.json") && msg.contains("unknown field `d_modle`"), "{msg}");
    std::fs::write(dir.join(CONFIG_FILE), r#"{"horizon": "ten"}"#)?;
    let msg = err_of(&dir);
    assert!(msg.contains("config.json") && msg.contains("horizon"), "{msg}");
    std::fs::write(dir.join(CONFIG_FILE), r#"{"d_gst": 30, "gst_heads": 4}"#)?;
    assert!(err_of(&dir).contains("`d_gst` (30) must be divisible by `gst_heads` (4)"));
    Ok(())
}

#[test]
fn non_finite_weights_are_rejected_by_name() -> anyhow_free::R {
    let dir = tempdir("nan");
    let cfg = GaussVlaConfig::tiny();
    let mut weights = initial_weights(&cfg, 9, &Device::Cpu)?;
    let bad = Tensor::new(&[f32::NAN], &Device::Cpu)?;
    weights.insert("gst.depth_scale".into(), bad);
    checkpoint::save(&dir, &cfg, &weights, DType::F32)?;
    let msg = err_of(&dir);
    assert!(msg.contains("`gst.depth_scale` holds NaN or infinite values"), "{msg}");
    Ok(())
}

#[test]
fn config_json_missing_fields_take_paper_defaults() {
    let cfg = GaussVlaConfig::from_json_str(r#"{"horizon": 20, "dacot": "off"}"#).unwrap();
    assert_eq!(cfg.horizon, 20);
    assert!(!cfg.dacot.is_on());
    assert_eq!(cfg.d_model, GaussVlaConfig::paper().d_model);
    let cfg = GaussVlaConfig::from_json_str(r#"{"confidence_bias": false}"#).unwrap();
    assert!(!cfg.confidence_bias.is_on());
    let text = GaussVlaConfig::tiny().to_json_string();
    assert_eq!(GaussVlaConfig::from_json_str(&text).unwrap(), GaussVlaConfig::tiny());
    assert!(text.contains(r#""visual_tokens": "gst""#) && text.contains(r#""dacot": "on""#));
    for v in [
        gaussvla_model::VisualTokens::Gst,
        gaussvla_model::VisualTokens::Flat2d,
        gaussvla_model::VisualTokens::Flat2dDepth,
    ] {
        let json = serde_json_name(v);
        assert_eq!(json, v.name());
    }
    let err = GaussVlaConfig::from_json_str(r#"{"dacot": "maybe"}"#).unwrap_err().to_string();
    assert!(err.contains("expected \"on\" or \"off\""), "{err}");
    let mut cfg = GaussVlaConfig::tiny();
    cfg.set("visual_tokens=flat2d_depth").unwrap();
    cfg.set("gst_queries=16").unwrap();
    assert_eq!(cfg.visual_tokens, gaussvla_model::VisualTokens::Flat2dDepth);
    assert_eq!(cfg.gst_queries, 16);
    let err = cfg.set("gst_querys=16").unwrap_err().to_string();
    assert!(err.contains("unknown field `gst_querys`"), "{err}");
    // proprio_dim: 0 by default (configs written before it load unchanged), bounded, typed.
    assert_eq!(GaussVlaConfig::from_json_str("{}").unwrap().proprio_dim, 0);
    assert_eq!(GaussVlaConfig::from_json_str(r#"{"proprio_dim": 7}"#).unwrap().seq_len(), 273);
    let err = GaussVlaConfig::from_json_str(r#"{"proprio_dim": 1000000}"#).unwrap_err().to_string();
    assert!(err.contains("`proprio_dim` is 1000000; at most 65536"), "{err}");
    let err = GaussVlaConfig::from_json_str(r#"{"proprio_dim": -1}"#).unwrap_err().to_string();
    assert!(err.contains("field `proprio_dim` = -1"), "{err}");
}

#[test]
fn config_json_errors_name_every_bad_field_and_only_those() {
    let err_of = |text: &str| GaussVlaConfig::from_json_str(text).unwrap_err().to_string();
    // Every unknown field, whatever their order; no known field is blamed.
    let err = err_of(r#"{"zeta": 1, "horizon": 4, "alpha_x": 2, "mid": 3}"#);
    assert!(err.contains("unknown fields `alpha_x`, `mid`, `zeta` (known: action_dim, "), "{err}");
    assert!(!err.contains("horizon`"), "{err}");
    // A type error names its own field, not another one before it.
    let err = err_of(r#"{"aaa": 1, "d_model": "x"}"#);
    assert!(err.contains("unknown field `aaa` (known:") && !err.contains("`d_model`"), "{err}");
    let err = err_of(r#"{"action_dim": 7, "d_model": "x", "horizon": -2}"#);
    assert!(
        err.contains("field `d_model` = \"x\": invalid type") && err.contains("field `horizon` = -2"),
        "{err}"
    );
    assert!(!err.contains("`action_dim`"), "{err}");
    // A field written twice, and text that is not an object of fields.
    assert!(err_of(r#"{"horizon": 4, "horizon": 5}"#).contains("duplicate field `horizon`"));
    assert!(err_of("[1, 2]").contains("expected a JSON object of config fields"));
    assert!(err_of(r#"{"horizon": 4"#).contains("expected a JSON object of config fields"));
}

fn tempdir(tag: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("gaussvla-test-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Tests return errors of either crate.
mod anyhow_free {
    pub type R = Result<(), Box<dyn std::error::Error>>;
}

/// The name serde writes for a variant.
fn serde_json_name(v: gaussvla_model::VisualTokens) -> String {
    let mut cfg = GaussVlaConfig::tiny();
    cfg.visual_tokens = v;
    let text = cfg.to_json_string();
    let start = text.find("\"visual_tokens\": \"").unwrap() + "\"visual_tokens\": \"".len();
    text[start..].split('"').next().unwrap().to_string()
}
