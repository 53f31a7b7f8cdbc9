//! `gaussvla train` end to end on generated LeRobot datasets whose actions depend on the
//! images: the tiny model with the trainable patch encoder learns to read them (validation
//! error of sampled chunks far below predicting the mean), and a run stopped and resumed
//! repeats the uninterrupted one.

use std::path::{Path, PathBuf};

use gaussvla_data::generate::{self, GenerateSpec};
use gaussvla_train::config::TrainConfig;
use gaussvla_train::probe::{probe, ProbeOptions, ProbeTarget};
use gaussvla_train::run::{run, RunOptions, LATEST_FILE, METRICS_FILE, PLOT_FILE};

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
