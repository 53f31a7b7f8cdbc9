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
    gaussvla_data::files::copy_tree(from, to).unwrap();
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

/// A copy of fixture `dir` in a fresh temporary directory, with the JSON of `file` changed by
/// `edit`.
fn mutated(dir: &str, file: &str, tag: &str, edit: impl FnOnce(&mut serde_json::Value)) -> PathBuf {
    let to = std::env::temp_dir().join(format!("gaussvla-bad-{tag}-{}", std::process::id()));
    if to.exists() {
        std::fs::remove_dir_all(&to).unwrap();
    }
    copy_dir(&fixtures().join(dir), &to);
    let mut json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(to.join(file)).unwrap()).unwrap();
    edit(&mut json);
    std::fs::write(to.join(file), json.to_string()).unwrap();
    to
}

/// Loads the fixture `dir` with `file` edited and returns the error, which must name the file
/// and hold each of `wants`.
fn load_error(dir: &str, file: &str, tag: &str, edit: impl FnOnce(&mut serde_json::Value), wants: &[&str]) {
    let path = mutated(dir, file, tag, edit);
    let files = ModelFiles { name: tag.into(), dir: path.clone(), file: None };
    let err = if dir.starts_with("depth") {
        DepthEncoder::load(path.to_str().unwrap(), DType::F32, &Device::Cpu).err().map(|e| e.to_string())
    } else if dir == "clip" {
        LanguageEncoder::from_files(&files, DType::F32, &Device::Cpu).err().map(|e| e.to_string())
    } else {
        SemanticEncoder::from_files(&files, DType::F32, &Device::Cpu).err().map(|e| e.to_string())
    };
    std::fs::remove_dir_all(&path).unwrap();
    let err = err.unwrap_or_else(|| panic!("{tag}: a bad {file} loaded"));
    let named = path.join(file).display().to_string();
    assert!(err.contains(&named), "{tag}: the error does not name {named}: {err}");
    for want in wants {
        assert!(err.contains(want), "{tag}: the error does not say {want:?}: {err}");
    }
}

const DEPTH: &str = "depth-anything-v2-relative-hf";

#[test]
fn depth_configs_with_zero_patch_sizes_say_so() {
    load_error(
        DEPTH,
        "config.json",
        "patch0",
        |c| {
            c["patch_size"] = 0.into();
            c["backbone_config"]["patch_size"] = 0.into();
        },
        &["`patch_size` is 0", "14 in the released models"],
    );
    load_error(
        DEPTH,
        "config.json",
        "backbone-patch0",
        |c| c["backbone_config"]["patch_size"] = 0.into(),
        &["backbone_config.patch_size 0"],
    );
}

#[test]
fn depth_configs_with_bad_reassemble_factors_say_which() {
    for (i, factor, tag) in [
        (3, serde_json::json!(-0.5), "rf-negative"),
        (3, serde_json::json!(1e-300), "rf-tiny"),
        (3, serde_json::json!(0), "rf-zero"),
        (0, serde_json::json!(2.5), "rf-fraction"),
        (0, serde_json::json!(1000), "rf-huge"),
    ] {
        let field = format!("`reassemble_factors[{i}]` is {}", factor.as_f64().unwrap());
        load_error(
            DEPTH,
            "config.json",
            tag,
            |c| c["reassemble_factors"][i] = factor,
            &[&field, "expected a positive factor", "4, 2, 1, 0.5 in the released models"],
        );
    }
}

#[test]
fn depth_configs_with_images_smaller_than_a_patch_or_huge_say_so() {
    for (size, tag) in [(13, "img13"), (0, "img0"), (200_000, "img-huge")] {
        let field = format!("`backbone_config.image_size` is {size}; expected 14..=4096");
        load_error(
            DEPTH,
            "config.json",
            tag,
            |c| c["backbone_config"]["image_size"] = size.into(),
            &[&field],
        );
    }
}

#[test]
fn depth_configs_with_zero_or_mismatched_widths_say_which_field() {
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, Edit, &str); 10] = [
        ("neck0", |c| c["neck_hidden_sizes"][2] = 0.into(), "`neck_hidden_sizes[2]` is 0"),
        (
            "neck-len",
            |c| {
                c["neck_hidden_sizes"].as_array_mut().unwrap().pop();
            },
            "neck_hidden_sizes (3), reassemble_factors (4) and the backbone's out_indices (4)",
        ),
        ("fusion1", |c| c["fusion_hidden_size"] = 1.into(), "`fusion_hidden_size` is 1; expected at least 2"),
        ("headh0", |c| c["head_hidden_size"] = 0.into(), "`head_hidden_size` is 0"),
        ("hidden0", |c| c["backbone_config"]["hidden_size"] = 0.into(), "`backbone_config.hidden_size` is 0"),
        (
            "heads3",
            |c| c["backbone_config"]["num_attention_heads"] = 3.into(),
            "backbone_config.hidden_size 32 is not a multiple of backbone_config.num_attention_heads 3",
        ),
        (
            "heads0",
            |c| c["backbone_config"]["num_attention_heads"] = 0.into(),
            "backbone_config.num_attention_heads 0",
        ),
        ("mlp", |c| c["backbone_config"]["mlp_ratio"] = (-1.0).into(), "`backbone_config.mlp_ratio` is -1"),
        (
            "eps",
            |c| c["backbone_config"]["layer_norm_eps"] = 0.into(),
            "`backbone_config.layer_norm_eps` is 0",
        ),
        (
            "stage-range",
            |c| c["backbone_config"]["out_indices"] = serde_json::json!([1, 2, 3, 5]),
            "backbone stage 5 is outside layers 1..=4",
        ),
    ];
    for (tag, edit, want) in cases {
        load_error(DEPTH, "config.json", tag, edit, &[want]);
    }
}

#[test]
fn depth_processors_asking_for_huge_images_say_so() {
    load_error(
        DEPTH,
        "preprocessor_config.json",
        "pp-size",
        |c| c["size"] = serde_json::json!({"height": 200_000, "width": 200_000}),
        &["`size.height` is 200000; expected 1..=4096 pixels"],
    );
    load_error(
        DEPTH,
        "preprocessor_config.json",
        "pp-multiple",
        |c| c["ensure_multiple_of"] = 1_000_000_000u64.into(),
        &["`ensure_multiple_of` is 1000000000; expected 1..=4096"],
    );
    load_error(
        DEPTH,
        "preprocessor_config.json",
        "pp-multiple0",
        |c| c["ensure_multiple_of"] = 0.into(),
        &["`ensure_multiple_of` is 0"],
    );
}

#[test]
fn depth_pixels_smaller_than_a_patch_are_an_error() {
    let encoder =
        DepthEncoder::load(fixtures().join(DEPTH).to_str().unwrap(), DType::F32, &Device::Cpu).unwrap();
    let tiny = Tensor::zeros((1, 3, 10, 10), DType::F32, &Device::Cpu).unwrap();
    let err = encoder.forward(&tiny).err().unwrap().to_string();
    assert!(err.contains("smaller than one 14×14 patch"), "{err}");
}

#[test]
fn siglip_configs_with_zero_or_huge_sizes_say_which_field() {
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, &str, Edit, &str); 7] = [
        ("siglip", "sg-img0", |c| c["vision_config"]["image_size"] = 0.into(), "`image_size` is 0"),
        ("siglip-vision", "sgv-img0", |c| c["image_size"] = 0.into(), "`image_size` is 0"),
        (
            "siglip-vision",
            "sgv-img-huge",
            |c| c["image_size"] = 200_000.into(),
            "`image_size` is 200000; expected 1..=4096",
        ),
        ("siglip-vision", "sgv-patch0", |c| c["patch_size"] = 0.into(), "`patch_size` is 0"),
        ("siglip-vision", "sgv-hidden0", |c| c["hidden_size"] = 0.into(), "`hidden_size` is 0"),
        (
            "siglip-vision",
            "sgv-channels",
            |c| c["num_channels"] = 4.into(),
            "`num_channels` is 4; expected 3",
        ),
        ("siglip-vision", "sgv-mlp0", |c| c["intermediate_size"] = 0.into(), "`intermediate_size` is 0"),
    ];
    for (dir, tag, edit, want) in cases {
        load_error(dir, "config.json", tag, edit, &[want]);
    }
    load_error(
        "siglip",
        "preprocessor_config.json",
        "sg-pp-size",
        |c| c["size"] = serde_json::json!({"height": 224, "width": 100_000}),
        &["`size.width` is 100000"],
    );
}

#[test]
fn clip_configs_with_zero_or_huge_sizes_say_which_field() {
    type Edit = fn(&mut serde_json::Value);
    let cases: [(&str, Edit, &str); 8] = [
        ("cl-vocab0", |c| c["text_config"]["vocab_size"] = 0.into(), "`vocab_size` is 0"),
        (
            "cl-pos0",
            |c| c["text_config"]["max_position_embeddings"] = 0.into(),
            "`max_position_embeddings` is 0; expected 2..=4096",
        ),
        (
            "cl-pos-huge",
            |c| c["text_config"]["max_position_embeddings"] = 1_000_000_000u64.into(),
            "`max_position_embeddings` is 1000000000",
        ),
        ("cl-hidden0", |c| c["text_config"]["hidden_size"] = 0.into(), "`hidden_size` is 0"),
        (
            "cl-heads",
            |c| c["text_config"]["num_attention_heads"] = 5.into(),
            "hidden_size 32 is not a multiple of num_attention_heads 5",
        ),
        ("cl-mlp0", |c| c["text_config"]["intermediate_size"] = 0.into(), "`intermediate_size` is 0"),
        ("cl-layers0", |c| c["text_config"]["num_hidden_layers"] = 0.into(), "`num_hidden_layers` is 0"),
        ("cl-proj0", |c| c["projection_dim"] = 0.into(), "`projection_dim` is 0"),
    ];
    for (tag, edit, want) in cases {
        load_error("clip", "config.json", tag, edit, &[want]);
    }
}
