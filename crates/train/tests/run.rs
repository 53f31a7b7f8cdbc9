//! `gaussvla train` end to end on generated LeRobot datasets whose actions depend on the
//! images: the tiny model with the trainable patch encoder learns to read them (validation
//! error of sampled chunks far below predicting the mean), and a run stopped and resumed
//! repeats the uninterrupted one.

use std::path::{Path, PathBuf};

use gaussvla_data::generate::{self, GenerateSpec};
use gaussvla_train::config::TrainConfig;
use gaussvla_train::probe::{probe, ProbeOptions, ProbeTarget};
use gaussvla_train::run::{
    open_source, run, RunOptions, EPISODES_FILE, LATEST_FILE, METRICS_FILE, PLOT_FILE,
};

#[path = "support/tiny_encoders.rs"]
mod tiny_encoders;

fn fresh(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gaussvla-run-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn config(dir: &Path, train: &str) -> TrainConfig {
    let text = format!(
        r#"
        [model]
        preset = "tiny"
        [data]
        root = "dataset"
        val_fraction = 0.2
        [[data.cameras]]
        image = "observation.images.top"
        depth = "observation.images.top_depth"
        depth_scale = 0.001
        fovy_deg = {fovy}
        [[data.cameras]]
        image = "observation.images.side"
        flip = "rotate180"
        depth = "observation.images.side_depth"
        depth_scale = 0.001
        fovy_deg = {fovy}
        [train]
        output_dir = "run"
        {train}
        "#,
        fovy = generate::FOVY_DEG
    );
    TrainConfig::from_toml(&text, "train.toml", dir).unwrap()
}

fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join(METRICS_FILE))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn the_tiny_model_learns_to_read_the_images() {
    let dir = fresh("learn");
    let spec = GenerateSpec { episodes: 60, frames: 10, image_size: 56, seed: 5, ..Default::default() };
    generate::write_dataset(&dir.join("dataset"), &spec).unwrap();
    let cfg = config(
        &dir,
        "steps = 400\nbatch_size = 32\nlr = 2e-3\nwarmup_steps = 20\nweight_decay = 0.0\n\
         log_every = 25\nval_every = 100\nval_batches = 4\ncheckpoint_every = 200\nseed = 3",
    );
    let summary = run(&cfg, &RunOptions { quiet: true, ..Default::default() }).unwrap();
    let val = summary.last_val.unwrap();
    eprintln!(
        "val loss {:.4}, sampled-chunk MSE {:.4} vs predict-the-mean {:.4}; {:.1} samples/s, loader wait {:.1}%",
        val.loss,
        val.action_mse,
        val.mean_baseline_mse,
        summary.samples_per_s,
        100.0 * summary.loader_wait_fraction
    );
    assert!(val.action_mse < 0.25 * val.mean_baseline_mse, "{val:?}");
    let out = dir.join("run");
    assert_eq!(std::fs::read_to_string(out.join(LATEST_FILE)).unwrap().trim(), "step-0000400");
    for f in [
        "config.json",
        "model.safetensors",
        "semantic_encoder.safetensors",
        "training_state.safetensors",
        "normalization.json",
        "train_config.toml",
    ] {
        assert!(out.join("checkpoints/step-0000400").join(f).is_file(), "{f}");
    }
    assert!(out.join("checkpoints/step-0000200").is_dir());
    let png = std::fs::read(out.join(PLOT_FILE)).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let m = metrics(&out);
    assert_eq!(m.iter().filter(|v| v["split"] == "train").count(), 16);
    assert_eq!(m.iter().filter(|v| v["split"] == "val").count(), 4);
    // A finished run is not silently overwritten.
    let e = run(&cfg, &RunOptions { quiet: true, ..Default::default() }).unwrap_err().to_string();
    assert!(e.contains("holds an earlier run; pass --resume"), "{e}");

    // The probes of the trained run: the square's position (the state) from each stage.
    let ckpt = out.join("checkpoints/step-0000400");
    let targets = vec![
        ProbeTarget::parse("square=observation.state[0:2]").unwrap(),
        ProbeTarget::parse("from origin=|observation.state[0:2]-observation.state[0:2]|").unwrap(),
    ];
    let opts = ProbeOptions { dataset: None, frames: 300, seed: 1, targets };
    let report = probe(&ckpt, &opts).unwrap();
    let names: Vec<&str> = report.representations.iter().map(|r| r.name.as_str()).collect();
    assert_eq!(names, ["flat 2D patch features", "pooled GST tokens", "DA-CoT tokens R_τ"]);
    assert_eq!(report.scores.len(), 6);
    let probed = report.frames_fit + report.frames_test;
    assert!((150..=300).contains(&probed), "{probed} frames probed");
    for s in &report.scores {
        match s.target.as_str() {
            // A constant target (a distance of a point to itself) has no variance to explain.
            "from origin" => assert!(s.r2.is_nan(), "{s:?}"),
            _ => assert!(s.r2.is_finite() && s.r2 <= 1.0, "{s:?}"),
        }
    }
    // The GST's tokens carry the square's 3D position: a linear read-out explains most of it.
    let gst = report
        .scores
        .iter()
        .find(|s| s.target == "square" && s.representation == "pooled GST tokens")
        .unwrap();
    eprintln!("{}", report.markdown());
    assert!(gst.r2 > 0.5, "{gst:?}");
    let patches = probed * 2 * 16;
    assert!(
        report.opacity.iter().all(|c| c.patches == patches && c.pearson.abs() <= 1.0),
        "{:?}",
        report.opacity
    );
    // Bad targets are named before anything runs.
    let bad = ProbeOptions {
        targets: vec![ProbeTarget::parse("x=observation.state[0:5]").unwrap()],
        ..opts.clone()
    };
    let e = probe(&ckpt, &bad).unwrap_err().to_string();
    assert!(e.contains("feature `observation.state` has 2 values, the range 0:5 does not fit"), "{e}");
    let bad =
        ProbeOptions { targets: vec![ProbeTarget::parse("x=observation.joints[0:1]").unwrap()], ..opts };
    let e = probe(&ckpt, &bad).unwrap_err().to_string();
    assert!(e.contains("no feature `observation.joints`"), "{e}");
}

#[test]
fn a_stopped_and_resumed_run_repeats_the_uninterrupted_one() {
    let dir = fresh("resume");
    let spec = GenerateSpec { episodes: 6, frames: 8, image_size: 56, ..Default::default() };
    generate::write_dataset(&dir.join("dataset"), &spec).unwrap();
    let train = "steps = 12\nbatch_size = 4\nlr = 1e-3\nwarmup_steps = 2\nlog_every = 2\nval_every = 4\n\
                 checkpoint_every = 4\nema_decay = 0.9\nworkers = 2";
    let mut straight = config(&dir, train);
    straight.train.output_dir = dir.join("straight");
    run(&straight, &RunOptions { quiet: true, ..Default::default() }).unwrap();

    let cfg = config(&dir, train);
    let first = run(&cfg, &RunOptions { quiet: true, stop_after: Some(6), ..Default::default() }).unwrap();
    assert_eq!((first.first_step, first.last_step), (0, 6));
    // Killed after step 6: the newest checkpoint is step 6, written at the stop.
    let resumed = run(&cfg, &RunOptions { quiet: true, resume: true, ..Default::default() }).unwrap();
    assert_eq!((resumed.first_step, resumed.last_step), (6, 12));

    let keys = ["step", "split", "loss", "fm", "gst", "cot", "grad_norm", "lr", "action_mse"];
    let strip = |m: Vec<serde_json::Value>| -> Vec<Vec<serde_json::Value>> {
        m.into_iter().map(|v| keys.iter().map(|k| v[*k].clone()).collect()).collect()
    };
    let a = strip(metrics(&dir.join("straight")));
    let b = strip(metrics(&dir.join("run")));
    assert_eq!(a.len(), b.len());
    assert_eq!(a, b);

    // Another config cannot resume this run.
    let mut other = cfg.clone();
    other.train.lr = 5e-4;
    let e =
        run(&other, &RunOptions { quiet: true, resume: true, ..Default::default() }).unwrap_err().to_string();
    assert!(e.contains("started with another config"), "{e}");
}

#[test]
fn precomputed_semantic_features_feed_the_same_policy() {
    let dir = fresh("features");
    let spec =
        GenerateSpec { episodes: 60, frames: 10, seed: 5, semantic: Some((14, 32)), ..Default::default() };
    generate::write_dataset(&dir.join("dataset"), &spec).unwrap();
    let mut cfg = config(
        &dir,
        "steps = 300\nbatch_size = 32\nlr = 2e-3\nwarmup_steps = 20\nweight_decay = 0.0\nlog_every = 50\n\
         val_every = 300\ncheckpoint_every = 300\nseed = 3",
    );
    for (cam, feature) in cfg.data.cameras.iter_mut().zip(generate::SEMANTICS) {
        cam.semantic = Some(feature.to_string());
    }
    let summary = run(&cfg, &RunOptions { quiet: true, ..Default::default() }).unwrap();
    let val = summary.last_val.unwrap();
    eprintln!(
        "features: sampled-chunk MSE {:.4} vs predict-the-mean {:.4}",
        val.action_mse, val.mean_baseline_mse
    );
    assert!(val.action_mse < 0.5 * val.mean_baseline_mse, "{val:?}");
    // No patch encoder was trained, so none is saved.
    let ckpt = summary.checkpoint.unwrap();
    assert!(ckpt.join("model.safetensors").is_file() && !ckpt.join("semantic_encoder.safetensors").exists());

    // Features of the wrong width are named.
    let mut bad = cfg.clone();
    bad.data.cameras[0].semantic = Some("action".into());
    bad.train.output_dir = dir.join("bad");
    let e = run(&bad, &RunOptions { quiet: true, ..Default::default() }).unwrap_err().to_string();
    assert!(e.contains("feature `action` has shape [3], expected [16, 32] (P, d_sem)"), "{e}");
}

fn quiet() -> RunOptions {
    RunOptions { quiet: true, ..Default::default() }
}

/// The directories under `run/checkpoints`, sorted.
fn checkpoint_dirs(run: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
        .map(|d| d.map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    names.sort();
    names
}

/// A diverging update (a huge learning rate) stops the run with an error naming the step and
/// a tensor before its weights are saved: no checkpoint of NaN weights, `latest` left on the
/// last good checkpoint, and no success reported when the bad update is the final step's.
#[test]
fn a_diverging_run_saves_no_checkpoint_and_keeps_latest_on_the_last_good_one() {
    let dir = fresh("diverge");
    let spec = GenerateSpec { episodes: 4, frames: 6, image_size: 56, ..Default::default() };
    generate::write_dataset(&dir.join("dataset"), &spec).unwrap();
    let train = |lr: &str, steps: u64| {
        format!(
            "steps = {steps}\nbatch_size = 4\nlr = {lr}\nwarmup_steps = 0\nweight_decay = 0.0\nlog_every = 1\n\
             val_every = 100\ncheckpoint_every = 1\nema_decay = 0.9\nseed = 3"
        )
    };

    // The final (and only) step diverges: an error, not a success, and nothing saved.
    let mut last = config(&dir, &train("1e300", 1));
    last.train.output_dir = dir.join("last");
    let e = run(&last, &quiet()).unwrap_err().to_string();
    assert!(e.contains("step 1:") && e.contains("NaN or infinite") && e.contains("lower train.lr"), "{e}");
    assert!(e.contains("no earlier checkpoint"), "{e}");
    assert!(!dir.join("last").join(LATEST_FILE).exists());
    assert!(checkpoint_dirs(&dir.join("last")).is_empty(), "{:?}", checkpoint_dirs(&dir.join("last")));

    // Two good steps (checkpoints 1 and 2), then the learning rate explodes at step 3 (the
    // config copy is swapped so that the run resumes under it).
    let good = config(&dir, &train("1e-3", 4));
    run(&good, &RunOptions { stop_after: Some(2), ..quiet() }).unwrap();
    let out = dir.join("run");
    let huge = config(&dir, &train("1e300", 4));
    std::fs::write(out.join("train_config.toml"), huge.to_toml()).unwrap();
    let e = run(&huge, &RunOptions { resume: true, ..quiet() }).unwrap_err().to_string();
    assert!(e.contains("step 3:") && e.contains("tensor `") && e.contains("NaN or infinite"), "{e}");
    assert!(e.contains("still names step-0000002"), "{e}");
    assert_eq!(std::fs::read_to_string(out.join(LATEST_FILE)).unwrap().trim(), "step-0000002");
    assert_eq!(checkpoint_dirs(&out), ["step-0000001", "step-0000002"]);
    // The last good checkpoint loads, and the good run resumes from it.
    gaussvla_model::checkpoint::Checkpoint::load(
        &out.join("checkpoints/step-0000002"),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    std::fs::write(out.join("train_config.toml"), good.to_toml()).unwrap();
    let resumed = run(&good, &RunOptions { resume: true, ..quiet() }).unwrap();
    assert_eq!((resumed.first_step, resumed.last_step), (2, 4));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// `--resume` on a dataset regenerated since the run started is refused: the normalisation
/// recomputed from it differs from the checkpoint's, or its episode split from the one the run
/// trained on. The dataset as it was resumes.
#[test]
fn resuming_on_a_changed_dataset_is_refused() {
    let dir = fresh("changed");
    let data = dir.join("dataset");
    let spec = GenerateSpec { episodes: 6, frames: 6, image_size: 56, ..Default::default() };
    generate::write_dataset(&data, &spec).unwrap();
    let cfg = config(
        &dir,
        "steps = 4\nbatch_size = 4\nlr = 1e-3\nwarmup_steps = 0\nlog_every = 1\nval_every = 100\n\
         checkpoint_every = 2\nseed = 3",
    );
    run(&cfg, &RunOptions { stop_after: Some(2), ..quiet() }).unwrap();
    let ckpt = dir.join("run/checkpoints/step-0000002");
    let split: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ckpt.join(EPISODES_FILE)).unwrap()).unwrap();
    assert_eq!(split["total_episodes"], 6);
    assert_eq!(split["val"].as_array().unwrap().len() + split["train"].as_array().unwrap().len(), 6);

    // Regenerated at the same root with more episodes: the statistics differ.
    std::fs::remove_dir_all(&data).unwrap();
    generate::write_dataset(&data, &GenerateSpec { episodes: 9, ..spec.clone() }).unwrap();
    let e = run(&cfg, &RunOptions { resume: true, ..quiet() }).unwrap_err().to_string();
    assert!(
        e.contains("normalization.json") && e.contains("changed since the run started") && e.contains("new"),
        "{e}"
    );
    assert_eq!(std::fs::read_to_string(dir.join("run").join(LATEST_FILE)).unwrap().trim(), "step-0000002");

    // The dataset as it was, but another split on record: refused, naming episodes.json.
    std::fs::remove_dir_all(&data).unwrap();
    generate::write_dataset(&data, &spec).unwrap();
    let saved = std::fs::read_to_string(ckpt.join(EPISODES_FILE)).unwrap();
    let mut other = split.clone();
    let (train, val) = (other["train"].clone(), other["val"].clone());
    let mut all: Vec<u64> = train
        .as_array()
        .unwrap()
        .iter()
        .chain(val.as_array().unwrap())
        .map(|v| v.as_u64().unwrap())
        .collect();
    all.sort();
    let n_val = val.as_array().unwrap().len();
    other["val"] = serde_json::json!(all[..n_val]);
    other["train"] = serde_json::json!(all[n_val..]);
    assert_ne!(other, split, "another split");
    std::fs::write(ckpt.join(EPISODES_FILE), other.to_string()).unwrap();
    let e = run(&cfg, &RunOptions { resume: true, ..quiet() }).unwrap_err().to_string();
    assert!(e.contains(EPISODES_FILE) && e.contains("other training and held-out episodes"), "{e}");
    std::fs::write(ckpt.join(EPISODES_FILE), "{\"total_episodes\": 6").unwrap();
    let e = run(&cfg, &RunOptions { resume: true, ..quiet() }).unwrap_err().to_string();
    assert!(e.contains(EPISODES_FILE) && e.contains("not a valid episode split"), "{e}");

    // The recorded split, and the dataset it was made from: the run resumes.
    std::fs::write(ckpt.join(EPISODES_FILE), saved).unwrap();
    let resumed = run(&cfg, &RunOptions { resume: true, ..quiet() }).unwrap();
    assert_eq!((resumed.first_step, resumed.last_step), (2, 4));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The feature cache's manifest guards its shards: one that cannot be parsed is an error naming
/// it (the shards are neither reused nor rewritten), so are shards without one, and a dataset
/// regenerated at the same path is told from the one the cache was built of. A non-finite value
/// in a shard is named with the shard, episode and frame where it is read.
#[test]
fn the_feature_cache_refuses_a_damaged_manifest_a_changed_dataset_and_nan_shards() {
    use gaussvla_data::feature_cache::{shard_path, MANIFEST_FILE};
    let dir = fresh("cache");
    let data = dir.join("dataset");
    let spec = GenerateSpec { episodes: 4, frames: 5, image_size: 40, seed: 2, ..Default::default() };
    generate::write_dataset(&data, &spec).unwrap();
    let cfg = tiny_encoders::config(&dir, "depth-anything-v2-metric-hf");
    let model_cfg = cfg.model_config().unwrap();
    let opts = quiet();
    let source = open_source(&cfg, &model_cfg, &opts).unwrap();
    let episodes = source.episodes().to_vec();
    drop(source);
    let cache = cfg.train.feature_cache.clone();
    let manifest = cache.join(MANIFEST_FILE);
    let good = std::fs::read_to_string(&manifest).unwrap();
    assert!(good.contains("dataset_content") && good.contains("total_frames"), "{good}");
    let shard = shard_path(&cache, episodes[1].index);
    let shard_bytes = std::fs::read(&shard).unwrap();

    // Truncated: an error naming cache.json; nothing reused, rewritten or deleted.
    let truncated = &good[..good.len() / 2];
    std::fs::write(&manifest, truncated).unwrap();
    let e = open_source(&cfg, &model_cfg, &opts).err().unwrap().to_string();
    assert!(e.contains(MANIFEST_FILE) && e.contains("delete the cache directory"), "{e}");
    assert_eq!(std::fs::read_to_string(&manifest).unwrap(), truncated);
    assert_eq!(std::fs::read(&shard).unwrap(), shard_bytes);
    // Deleted: the shards beside no manifest are refused as well.
    std::fs::remove_file(&manifest).unwrap();
    let e = open_source(&cfg, &model_cfg, &opts).err().unwrap().to_string();
    assert!(e.contains("holds feature shards but no cache.json"), "{e}");
    assert!(!manifest.exists());
    std::fs::write(&manifest, &good).unwrap();
    open_source(&cfg, &model_cfg, &opts).unwrap();

    // A NaN in a shard: named where the frame is read, not as a NaN loss.
    let mut tensors = candle_core::safetensors::load(&shard, &candle_core::Device::Cpu).unwrap();
    let semantic = tensors.get_mut("semantic").unwrap();
    let mut values =
        semantic.flatten_all().unwrap().to_dtype(candle_core::DType::F32).unwrap().to_vec1::<f32>().unwrap();
    let per_frame = values.len() / episodes[1].len();
    values[2 * per_frame + 7] = f32::NAN;
    *semantic = candle_core::Tensor::from_vec(values, semantic.shape(), &candle_core::Device::Cpu)
        .unwrap()
        .to_dtype(candle_core::DType::F16)
        .unwrap();
    candle_core::safetensors::save(&tensors, &shard).unwrap();
    let source = open_source(&cfg, &model_cfg, &opts).unwrap();
    assert!(source.sample(episodes[1].from + 1).is_ok());
    let e = source.sample(episodes[1].from + 2).err().unwrap().to_string();
    let name = shard.file_name().unwrap().to_string_lossy().into_owned();
    assert!(e.contains(&name) && e.contains(&format!("episode {}, frame 2", episodes[1].index)), "{e}");
    drop(source);
    std::fs::write(&shard, &shard_bytes).unwrap();

    // The dataset copied elsewhere (new timestamps) and trained from there: the same content,
    // so the cache is reused as it is (no shard rewritten, the manifest unchanged).
    let copy = dir.join("copy");
    gaussvla_data::files::copy_tree(&data, &copy).unwrap();
    let mut moved = cfg.clone();
    moved.data.root = copy.clone();
    open_source(&moved, &model_cfg, &opts).unwrap();
    assert_eq!(std::fs::read(&shard).unwrap(), shard_bytes);
    assert_eq!(std::fs::read_to_string(&manifest).unwrap(), good);

    // The dataset regenerated at the same path (another seed: the same episodes and frames):
    // the cache is refused, the change named.
    std::fs::remove_dir_all(&data).unwrap();
    generate::write_dataset(&data, &GenerateSpec { seed: 3, ..spec }).unwrap();
    let e = open_source(&cfg, &model_cfg, &opts).err().unwrap().to_string();
    assert!(e.contains(MANIFEST_FILE) && e.contains("the dataset as it was"), "{e}");
    assert_eq!(std::fs::read_to_string(&manifest).unwrap(), good, "the manifest is left as it was");
    std::fs::remove_dir_all(&dir).unwrap();
}
