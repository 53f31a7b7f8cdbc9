//! Training on the frozen encoders' cached features: the cache is built once (SigLIP for the
//! semantic stream, a depth sensor for one camera and Depth-Anything-V2 for the other, CLIP for
//! the instructions), holds what the encoders give, is reused by the next run, and refuses to
//! serve a run with other encoders. Uses the tiny parity fixtures of the encoders crate.

use candle_core::{DType, Device};
use gaussvla_data::feature_cache::{shard_path, FeatureCache, LANGUAGE_FILE, MANIFEST_FILE};
use gaussvla_data::generate::{self, GenerateSpec};
use gaussvla_encoders::pipeline::FrozenEncoders;

use gaussvla_train::run::{open_source, run, RunOptions};

#[path = "support/tiny_encoders.rs"]
mod tiny_encoders;
use tiny_encoders::config;

#[test]
fn training_builds_reuses_and_guards_the_feature_cache() {
    let dir = std::env::temp_dir().join(format!("gaussvla-encoders-run-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let spec = GenerateSpec { episodes: 6, frames: 5, image_size: 40, seed: 2, ..Default::default() };
    generate::write_dataset(&dir.join("dataset"), &spec).unwrap();
    let cfg = config(&dir, "depth-anything-v2-metric-hf");
    let opts = RunOptions { quiet: true, ..Default::default() };
    let summary = run(&cfg, &opts).unwrap();
    assert!(summary.last_val.unwrap().loss.is_finite());

    let cache_dir = dir.join("run/features");
    for f in [MANIFEST_FILE, LANGUAGE_FILE] {
        assert!(cache_dir.join(f).is_file(), "{f}");
    }
    let model_cfg = cfg.model_config().unwrap();
    let source = open_source(&cfg, &model_cfg, &opts).unwrap();
    let episodes = source.episodes().to_vec();
    let shard = shard_path(&cache_dir, episodes[1].index);
    let written = std::fs::metadata(&shard).unwrap().modified().unwrap();

    // The cache holds what the encoders give for the frame (f16 features, f32 depth).
    let encoders = FrozenEncoders::load(cfg.encoders.as_ref().unwrap(), DType::F32, &Device::Cpu).unwrap();
    let t = episodes[1].from + 2;
    let raw = source.raw_frame(t).unwrap();
    assert!(raw.depth[0].is_some() && raw.depth[1].is_none(), "camera 0 has a sensor, camera 1 has none");
    let direct = encoders.encode_raw(raw).unwrap();
    let cache = FeatureCache::open(&cache_dir, &episodes, 2, 16, 32, 16).unwrap();
    let (semantic, depth) = cache.frame(episodes[1].index, 2).unwrap();
    let worst = semantic
        .iter()
        .zip(&direct.semantic)
        .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
        .fold(0f32, f32::max);
    assert!(worst < 2e-3, "f16 semantic features differ by {worst}");
    assert_eq!(depth, direct.depth);
    // Sensor depth (camera 0) is in metres of the generated scene; the metric model's (camera 1)
    // lies in (0, 20).
    assert!(depth[..16].iter().all(|&d| d > 0.1 && d < 5.0), "{:?}", &depth[..16]);
    assert!(depth[16..].iter().all(|&d| d > 0.0 && d < 20.0));
    let sample = source.sample(t).unwrap();
    let task_embeddings: Vec<Vec<f32>> =
        source.task_texts.iter().map(|t| encoders.encode_prompt(t).unwrap()).collect();
    assert!(task_embeddings.contains(&sample.language), "the instruction embedding is CLIP's");
    assert_eq!(
        std::fs::metadata(&shard).unwrap().modified().unwrap(),
        written,
        "the second open reused the shard"
    );

    // Other encoders, same cache: refused, naming the manifest.
    let other = config(&dir, "depth-anything-v2-relative-hf");
    let err = open_source(&other, &model_cfg, &opts).err().unwrap().to_string();
    assert!(err.contains("other encoders") && err.contains(MANIFEST_FILE), "{err}");
    // Encoders whose shapes the model cannot take: refused when they load, before any encoding.
    let mut fresh = cfg.clone();
    fresh.train.feature_cache = dir.join("other-cache");
    let mut wider = model_cfg.clone();
    wider.d_sem = 64;
    let err = open_source(&fresh, &wider, &opts).err().unwrap().to_string();
    assert!(err.contains("d_sem = 32 but the policy has d_sem = 64"), "{err}");
    assert!(!shard_path(&fresh.train.feature_cache, episodes[0].index).exists());
    std::fs::remove_dir_all(&dir).unwrap();
}
