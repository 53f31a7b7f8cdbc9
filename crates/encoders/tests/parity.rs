//! Parity with transformers: tiny random-config SigLIP, CLIP and Depth-Anything-V2 models,
//! their processors' outputs and the models' outputs, made by
//! `python/fixtures/make_encoder_fixtures.py` (see `tests/fixtures/manifest.json`).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use gaussvla_encoders::hub::{locate_in, ModelFiles};
use gaussvla_encoders::{DepthEncoder, DepthUnit, LanguageEncoder, RgbImage, SemanticEncoder};

const TOLERANCE: f32 = 1e-4;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn expected(model: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixtures().join(model).join("expected.safetensors"), &Device::Cpu).unwrap()
}

fn image(name: &str) -> RgbImage {
    RgbImage::read(&fixtures().join("images").join(format!("{name}.png"))).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_dtype(DType::F32).unwrap().to_vec1().unwrap()
}

/// max |a − b| / max |b|.
fn relative_error(actual: &Tensor, expected: &Tensor) -> f32 {
    assert_eq!(actual.dims(), expected.dims(), "shapes differ");
    let (a, b) = (values(actual), values(expected));
    let scale = b.iter().fold(0f32, |m, v| m.max(v.abs())).max(f32::MIN_POSITIVE);
    a.iter().zip(&b).fold(0f32, |m, (x, y)| m.max((x - y).abs())) / scale
}

fn assert_close(what: &str, actual: &Tensor, expected: &Tensor) {
    let err = relative_error(actual, expected);
    assert!(err <= TOLERANCE, "{what}: relative error {err:.3e} > {TOLERANCE:e}");
}

fn local(dir: &str) -> ModelFiles {
    ModelFiles { name: dir.to_string(), dir: fixtures().join(dir), file: None }
}

#[test]
fn siglip_preprocessing_is_the_processors_exactly() {
    let encoder = SemanticEncoder::from_files(&local("siglip"), DType::F32, &Device::Cpu).unwrap();
    let want = expected("siglip");
    for k in ["a", "b", "c"] {
        let resized = encoder.processor.resized(&image(k));
        let expected_pixels: Vec<u8> =
            want[&format!("resized.{k}")].flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(resized.pixels, expected_pixels, "image {k}: Pillow's bicubic resize");
        let pixel_values = encoder.pixel_values(&[image(k)]).unwrap();
        assert_eq!(
            values(&pixel_values),
            values(&want[&format!("pixel_values.{k}")]),
            "image {k}: pixel values"
        );
    }
}

#[test]
fn siglip_patch_states_match_transformers_for_both_checkpoint_layouts() {
    let want = expected("siglip");
    for dir in ["siglip", "siglip-vision"] {
        let encoder = SemanticEncoder::from_files(&local(dir), DType::F32, &Device::Cpu).unwrap();
        assert_eq!((encoder.num_patches(), encoder.dim()), (16, 32));
        let images: Vec<RgbImage> = ["a", "b", "c"].iter().map(|k| image(k)).collect();
        let states = encoder.encode(&images).unwrap();
        for (i, k) in ["a", "b", "c"].iter().enumerate() {
            assert_close(
                &format!("{dir} {k}"),
                &states.get(i).unwrap().unsqueeze(0).unwrap(),
                &want[&format!("last_hidden_state.{k}")],
            );
        }
    }
}

#[test]
fn clip_tokens_and_text_embeddings_match_transformers() {
    let encoder = LanguageEncoder::from_files(&local("clip"), DType::F32, &Device::Cpu).unwrap();
    let prompts: Vec<String> =
        serde_json::from_str(&std::fs::read_to_string(fixtures().join("clip/prompts.json")).unwrap())
            .unwrap();
    let prompts: Vec<&str> = prompts.iter().map(String::as_str).collect();
    let want = expected("clip");
    let ids = encoder.token_ids(&prompts).unwrap();
    let embeddings = encoder.encode(&prompts).unwrap();
    assert_eq!(embeddings.dims(), &[prompts.len(), 16]);
    for (k, prompt) in prompts.iter().enumerate() {
        let expected_ids: Vec<i64> = want[&format!("input_ids.{k}")].to_vec1().unwrap();
        let ours: Vec<i64> = ids[k].iter().map(|&v| v as i64).collect();
        assert_eq!(ours, expected_ids, "token ids of {prompt:?}");
        assert_close(prompt, &embeddings.get(k).unwrap(), &want[&format!("text_embeds.{k}")]);
    }
    assert!(encoder.forward(&[vec![0; 5]]).unwrap_err().to_string().contains("77 ids"));
}

fn check_depth(encoder: &DepthEncoder, dir: &str) {
    let want = expected(dir);
    for k in ["a", "b", "c"] {
        let resized = encoder.processor.resized(&image(k));
        let expected_pixels: Vec<u8> =
            want[&format!("resized.{k}")].flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(resized.pixels, expected_pixels, "{dir} image {k}: resize (keep aspect, multiple of 14)");
        let pixels = encoder.pixel_values(&image(k)).unwrap();
        assert_eq!(
            values(&pixels),
            values(&want[&format!("pixel_values.{k}")]),
            "{dir} image {k}: pixel values"
        );
    }
    for k in ["a", "b", "c", "small"] {
        let pixels = &want[&format!("pixel_values.{k}")];
        let stages = encoder.backbone_stages(pixels).unwrap();
        assert_close(
            &format!("{dir} {k} backbone"),
            stages.last().unwrap(),
            &want[&format!("backbone_last.{k}")],
        );
        let depth = encoder.forward(pixels).unwrap();
        assert_close(&format!("{dir} {k} depth"), &depth, &want[&format!("predicted_depth.{k}")]);
    }
    // Whole images through `predict`, batched by size, give the same maps.
    let maps = encoder.predict(&[image("a"), image("c"), image("a")]).unwrap();
    assert_eq!((maps[0].width, maps[0].height), (56, 42));
    assert_eq!(maps[0], maps[2]);
    let map_c = Tensor::from_vec(maps[1].values.clone(), (1, 56, 56), &Device::Cpu).unwrap();
    assert_close(&format!("{dir} predict c"), &map_c, &want["predicted_depth.c"]);
}

#[test]
fn depth_anything_hf_relative_and_metric_match_transformers() {
    let relative = DepthEncoder::load(
        fixtures().join("depth-anything-v2-relative-hf").to_str().unwrap(),
        DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(relative.unit(), DepthUnit::Disparity);
    check_depth(&relative, "depth-anything-v2-relative-hf");
    let metric = DepthEncoder::load(
        fixtures().join("depth-anything-v2-metric-hf").to_str().unwrap(),
        DType::F32,
        &Device::Cpu,
    )
    .unwrap();
    assert_eq!(metric.unit(), DepthUnit::Metres);
    check_depth(&metric, "depth-anything-v2-metric-hf");
    let depth = metric.predict(&[image("c")]).unwrap();
    assert!(depth[0].values.iter().all(|&v| v > 0.0 && v < 20.0), "metric depth lies in (0, max_depth)");
}

#[test]
fn depth_anything_original_naming_loads_onto_the_same_modules() {
    let want = expected("depth-anything-v2-relative-hf");
    for file in ["depth_anything_v2_tiny.pth", "depth_anything_v2_tiny.safetensors"] {
        let path = fixtures().join("depth-anything-v2-original").join(file);
        let encoder = DepthEncoder::load(path.to_str().unwrap(), DType::F32, &Device::Cpu).unwrap();
        for k in ["a", "small"] {
            let depth = encoder.forward(&want[&format!("pixel_values.{k}")]).unwrap();
            assert_close(&format!("{file} {k}"), &depth, &want[&format!("predicted_depth.{k}")]);
        }
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
    }
}

#[test]
fn models_load_from_the_hugging_face_cache_layout_and_missing_ones_say_how_to_fetch() {
    let cache = std::env::temp_dir().join(format!("gaussvla-parity-cache-{}", std::process::id()));
    let repo = cache.join("models--google--siglip-tiny");
    copy_dir(&fixtures().join("siglip"), &repo.join("snapshots/0123abcd"));
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), "0123abcd").unwrap();
    let files =
        locate_in("google/siglip-tiny", &["config.json", "model.safetensors"], "semantic encoder", &cache)
            .unwrap();
    let encoder = SemanticEncoder::from_files(&files, DType::F32, &Device::Cpu).unwrap();
    let want = expected("siglip");
    assert_close("cached siglip", &encoder.encode(&[image("b")]).unwrap(), &want["last_hidden_state.b"]);

    let err = locate_in(
        "google/siglip-so400m-patch14-224",
        &["config.json", "model.safetensors"],
        "semantic encoder",
        &cache,
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("hf download google/siglip-so400m-patch14-224 config.json model.safetensors"),
        "{err}"
    );
    let err = match SemanticEncoder::load("/nonexistent/siglip", DType::F32, &Device::Cpu) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a missing directory loaded"),
    };
    assert!(err.contains("/nonexistent/siglip"), "{err}");
    std::fs::remove_dir_all(&cache).unwrap();
}

#[test]
fn corrupt_checkpoints_name_the_file() {
    let dir = std::env::temp_dir().join(format!("gaussvla-corrupt-{}", std::process::id()));
    copy_dir(&fixtures().join("siglip"), &dir);
    std::fs::write(dir.join("model.safetensors"), b"not safetensors at all").unwrap();
    let files = ModelFiles { name: "corrupt".into(), dir: dir.clone(), file: None };
    let err = SemanticEncoder::from_files(&files, DType::F32, &Device::Cpu).err().unwrap().to_string();
    assert!(err.contains("model.safetensors") && err.contains("not a safetensors file"), "{err}");
    // A config that is not SigLIP's.
    std::fs::copy(fixtures().join("clip/config.json"), dir.join("config.json")).unwrap();
    let err = SemanticEncoder::from_files(&files, DType::F32, &Device::Cpu).err().unwrap().to_string();
    assert!(err.contains("config.json"), "{err}");
    // Depth weights of the wrong shapes name the tensor.
    let ddir = dir.join("depth");
    copy_dir(&fixtures().join("depth-anything-v2-relative-hf"), &ddir);
    std::fs::copy(fixtures().join("depth-anything-v2-metric-hf/config.json"), ddir.join("config.json"))
        .unwrap();
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ddir.join("config.json")).unwrap()).unwrap();
    cfg["fusion_hidden_size"] = 24.into();
    std::fs::write(ddir.join("config.json"), cfg.to_string()).unwrap();
    let err = DepthEncoder::load(ddir.to_str().unwrap(), DType::F32, &Device::Cpu).err().unwrap().to_string();
    assert!(err.contains("model.safetensors") && err.contains("neck."), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn the_released_configs_parse_to_the_released_architectures() {
    use gaussvla_encoders::depth_anything::{DepthAnythingConfig, DepthSize};
    use gaussvla_encoders::language::TextConfig;
    let read = |f: &str| std::fs::read_to_string(fixtures().join("real-configs").join(f)).unwrap();
    let siglip =
        gaussvla_encoders::semantic::parse_vision_config(&read("siglip-so400m-patch14-224.json")).unwrap();
    let so400m = gaussvla_encoders::semantic::so400m_patch14_224();
    assert_eq!(
        (siglip.hidden_size, siglip.intermediate_size, siglip.num_hidden_layers, siglip.num_attention_heads),
        (so400m.hidden_size, so400m.intermediate_size, so400m.num_hidden_layers, so400m.num_attention_heads)
    );
    assert_eq!((siglip.image_size, siglip.patch_size, siglip.hidden_size), (224, 14, 1152));
    assert_eq!(
        TextConfig::parse(&read("clip-vit-base-patch32.json")).unwrap(),
        TextConfig::vit_base_patch32()
    );
    for (file, size) in [
        ("depth-anything-v2-small.json", DepthSize::Small),
        ("depth-anything-v2-base.json", DepthSize::Base),
        ("depth-anything-v2-large.json", DepthSize::Large),
    ] {
        let parsed = DepthAnythingConfig::parse(&read(file)).unwrap();
        let mut released = DepthAnythingConfig::released(size, None);
        released.max_depth = parsed.max_depth;
        released.backbone_config.out_features = parsed.backbone_config.out_features.clone();
        assert_eq!(parsed, released, "{file}");
    }
}
