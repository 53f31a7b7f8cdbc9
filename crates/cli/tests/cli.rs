//! The `gaussvla` binary end to end: init → info → forward → sample, and clean failures.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use candle_core::{Device, Tensor};
use gaussvla_model::synthetic::{random_inputs, random_normal};
use gaussvla_model::GaussVlaConfig;

mod common;

fn gaussvla(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_gaussvla")).args(args).output().expect("run gaussvla")
}

fn ok(out: &Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "failed: {stderr}");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn fails(out: &Output) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(!out.status.success(), "unexpected success");
    assert!(!stderr.contains("panicked"), "panicked: {stderr}");
    stderr
}

fn workdir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gaussvla-cli-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn write_inputs(path: &Path, cfg: &GaussVlaConfig, b: usize) {
    let dev = Device::Cpu;
    let inp = random_inputs(cfg, b, 1, &dev).unwrap();
    let shape = [b, cfg.horizon, cfg.action_dim];
    let tensors = HashMap::from([
        ("semantic".to_string(), inp.semantic),
        ("depth".to_string(), inp.depth),
        ("intrinsics".to_string(), inp.intrinsics),
        ("language".to_string(), inp.language),
        ("tau".to_string(), Tensor::full(0.4f32, b, &dev).unwrap()),
        ("z_tau".to_string(), random_normal(&shape, 2, &dev).unwrap()),
        ("actions".to_string(), random_normal(&shape, 3, &dev).unwrap()),
        ("noise".to_string(), random_normal(&shape, 4, &dev).unwrap()),
    ]);
    candle_core::safetensors::save(&tensors, path).unwrap();
}

#[test]
fn init_info_forward_sample_round_trip() {
    let dir = workdir("e2e");
    let ckpt = dir.join("ckpt");
    let out = ok(&gaussvla(&[
        "init",
        "--preset",
        "tiny",
        "--set",
        "horizon=5",
        "--seed",
        "3",
        "--out",
        ckpt.to_str().unwrap(),
    ]));
    assert!(out.contains("parameters"), "{out}");
    let cfg = GaussVlaConfig::load(&ckpt.join("config.json")).unwrap();
    assert_eq!(cfg.horizon, 5);

    let info = ok(&gaussvla(&["info", "--checkpoint", ckpt.to_str().unwrap()]));
    assert!(
        info.contains("sequence length: 25") && info.contains("backbone.layers.1") && info.contains("total"),
        "{info}"
    );
    assert!(info.contains("full sampling (10 Euler steps"), "{info}");

    let inputs = dir.join("in.safetensors");
    ok(&gaussvla(&[
        "inputs",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--batch",
        "2",
        "--out",
        inputs.to_str().unwrap(),
    ]));
    let fwd = dir.join("fwd.safetensors");
    ok(&gaussvla(&[
        "forward",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--inputs",
        inputs.to_str().unwrap(),
        "--out",
        fwd.to_str().unwrap(),
    ]));
    let t = candle_core::safetensors::load(&fwd, &Device::Cpu).unwrap();
    let mut names: Vec<&str> = t.keys().map(|k| k.as_str()).collect();
    names.sort();
    assert_eq!(
        names,
        [
            "cot_velocity",
            "dacot.tokens",
            "gst.alpha",
            "gst.mu",
            "gst.tokens",
            "loss.cot",
            "loss.fm",
            "loss.gst",
            "velocity"
        ]
    );
    assert_eq!(t["velocity"].dims(), &[2, 5, 3]);
    assert_eq!(t["loss.fm"].dims(), &[] as &[usize]);

    let smp = dir.join("sample.safetensors");
    ok(&gaussvla(&[
        "sample",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--inputs",
        inputs.to_str().unwrap(),
        "--out",
        smp.to_str().unwrap(),
    ]));
    let s = candle_core::safetensors::load(&smp, &Device::Cpu).unwrap();
    assert_eq!(s["actions"].dims(), &[2, 5, 3]);
    // Deterministic: the same inputs give the same actions.
    let smp2 = dir.join("sample2.safetensors");
    ok(&gaussvla(&[
        "sample",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--inputs",
        inputs.to_str().unwrap(),
        "--out",
        smp2.to_str().unwrap(),
    ]));
    assert_eq!(std::fs::read(&smp).unwrap(), std::fs::read(&smp2).unwrap());
}

#[test]
fn bad_inputs_fail_cleanly_with_a_named_error() {
    let dir = workdir("bad");
    let ckpt = dir.join("ckpt");
    ok(&gaussvla(&["init", "--preset", "tiny", "--out", ckpt.to_str().unwrap()]));
    let cfg = GaussVlaConfig::tiny();
    // Inputs of another configuration (wrong d_sem).
    let other = GaussVlaConfig { d_sem: 8, ..cfg };
    let inputs = dir.join("in.safetensors");
    write_inputs(&inputs, &other, 1);
    let err = fails(&gaussvla(&[
        "forward",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--inputs",
        inputs.to_str().unwrap(),
        "--out",
        dir.join("o").to_str().unwrap(),
    ]));
    assert!(
        err.contains("tensor `semantic` has shape [1, 1, 2, 16, 8], expected [B, 1, 2, 16, 32]"),
        "{err}"
    );
    assert!(!dir.join("o").exists());
    // Missing checkpoint.
    let err = fails(&gaussvla(&[
        "sample",
        "--checkpoint",
        dir.join("nope").to_str().unwrap(),
        "--inputs",
        inputs.to_str().unwrap(),
        "--out",
        dir.join("o").to_str().unwrap(),
    ]));
    assert!(err.contains("config.json not found"), "{err}");
    // Unknown configuration field.
    let err = fails(&gaussvla(&[
        "init",
        "--preset",
        "tiny",
        "--set",
        "d_modle=4",
        "--out",
        dir.join("x").to_str().unwrap(),
    ]));
    assert!(err.contains("unknown field `d_modle`"), "{err}");
}

#[test]
fn info_of_the_paper_preset_reports_size_and_flops() {
    let info = ok(&gaussvla(&["info", "--preset", "paper"]));
    assert!(
        info.contains("sequence length: 272 (2 + 256 visual + 4 reasoning + 10 action tokens)"),
        "{info}"
    );
    assert!(info.contains("GFLOP"), "{info}");
    let flat =
        ok(&gaussvla(&["info", "--preset", "paper", "--set", "visual_tokens=flat2d", "--set", "dacot=off"]));
    assert!(flat.contains("sequence length: 524"), "{flat}");
    assert!(flat.contains("flat ") && !flat.contains("dacot "), "{flat}");
    let state = ok(&gaussvla(&["info", "--preset", "paper", "--set", "proprio_dim=4"]));
    assert!(
        state.contains("proprio_dim=4")
            && state.contains(
                "sequence length: 273 (2 + 1 robot-state + 256 visual + 4 reasoning + 10 action tokens)"
            ),
        "{state}"
    );
}

#[test]
fn bench_runs_and_writes_its_report() {
    let dir = workdir("bench");
    let md = dir.join("bench.md");
    let out = ok(&gaussvla(&[
        "bench",
        "--preset",
        "tiny",
        "--iters",
        "1",
        "--train-batch",
        "2",
        "--only",
        "sample,train,scan",
        "--markdown",
        md.to_str().unwrap(),
    ]));
    assert!(out.contains("Sampling: batch 1") && out.contains("Training step: batch 2"), "{out}");
    let report = std::fs::read_to_string(&md).unwrap();
    for section in [
        "machine:",
        "| Mamba backbone |",
        "| eager: every kernel launched from the host |",
        "(CUDA graphs need a CUDA device",
        "| **step** |",
        "fused op, forward + backward",
    ] {
        assert!(report.contains(section), "missing {section}: {report}");
    }
}

#[test]
fn dataset_check_summarises_good_data_and_names_bad_data() {
    let root = gaussvla_data::synthetic::write_v30("cli-check", [(0, 5), (5, 8)], |_| {});
    let out = ok(&gaussvla(&["dataset", "check", root.to_str().unwrap()]));
    for needle in [
        "LeRobot dataset v3.0",
        "2 episodes, 8 frames, 10 fps",
        "task 0: pick up the cube",
        "action",
        "mean ",
        "check: ok",
    ] {
        assert!(out.contains(needle), "missing {needle}: {out}");
    }
    let bad =
        gaussvla_data::synthetic::write_v30("cli-check-bad", [(0, 5), (5, 8)], |a| a[2][0] = f32::INFINITY);
    let err = fails(&gaussvla(&["dataset", "check", bad.to_str().unwrap()]));
    assert!(err.contains("episode 0, frame 2, field `action`: value 0 is inf"), "{err}");
}

#[test]
fn generate_then_train_the_example_config_and_resume() {
    let dir = workdir("train");
    let data = dir.join("demo-data");
    let out =
        ok(&gaussvla(&["dataset", "generate", data.to_str().unwrap(), "--episodes", "6", "--frames", "6"]));
    assert!(out.contains("6 episodes"), "{out}");
    let check = ok(&gaussvla(&["dataset", "check", data.to_str().unwrap()]));
    assert!(
        check.contains("observation.images.top")
            && check.contains("images: 4 × ")
            && check.contains("frames: headers decodable")
            && check.contains(", robot gaussvla_fake")
            && check.contains("[3] j0.pos, j1.pos, j2.pos"),
        "{check}"
    );
    // The example config, shortened and pointed at this directory.
    let example = common::example_config(&[
        ("../runs/demo-data", "demo-data"),
        ("../runs/demo", "run"),
        ("steps = 300", "steps = 6"),
        ("batch_size = 32", "batch_size = 4"),
        ("log_every = 25", "log_every = 2"),
        ("val_every = 100", "val_every = 3"),
        ("checkpoint_every = 100", "checkpoint_every = 3"),
    ]);
    let config = dir.join("train.toml");
    std::fs::write(&config, example).unwrap();
    let cfg = config.to_str().unwrap();
    let first = ok(&gaussvla(&["train", "--config", cfg, "--stop-after", "3"]));
    assert!(first.contains("steps 0..3"), "{first}");
    let again = fails(&gaussvla(&["train", "--config", cfg]));
    assert!(again.contains("pass --resume"), "{again}");
    // Resumed from the config's directory by a relative path: the paths resolve to the same
    // files, and the run's copy of the config names them absolutely (so that `serve` and
    // `probe` find them from the checkpoint wherever they run).
    let resumed = Command::new(env!("CARGO_BIN_EXE_gaussvla"))
        .current_dir(&dir)
        .args(["train", "--config", "train.toml", "--resume"])
        .output()
        .unwrap();
    let resumed = ok(&resumed);
    assert!(resumed.contains("steps 3..6") && resumed.contains("sampled-chunk MSE"), "{resumed}");
    let copy = std::fs::read_to_string(dir.join("run/train_config.toml")).unwrap();
    assert!(copy.contains(&format!("root = \"{}\"", data.display())), "{copy}");
    for f in ["metrics.jsonl", "loss.png", "latest", "checkpoints/step-0000006/model.safetensors"] {
        assert!(dir.join("run").join(f).is_file(), "{f}");
    }
    // A config naming a camera the dataset lacks fails before training, naming both.
    let bad = std::fs::read_to_string(&config)
        .unwrap()
        .replace("observation.images.side\"", "observation.images.wrist\"");
    std::fs::write(dir.join("bad.toml"), bad.replace("output_dir = \"run\"", "output_dir = \"bad\""))
        .unwrap();
    let e = fails(&gaussvla(&["train", "--config", dir.join("bad.toml").to_str().unwrap()]));
    assert!(e.contains("no feature `observation.images.wrist`"), "{e}");
    let e = fails(&gaussvla(&["train", "--config", dir.join("missing.toml").to_str().unwrap()]));
    assert!(e.contains("missing.toml"), "{e}");

    // The same data as LeRobot 0.6 records it (the cameras as AV1 video, depth as 12-bit HEVC
    // depth videos): checked, and trains from the same config.
    let videos = dir.join("demo-data-video");
    ok(&gaussvla(&[
        "dataset",
        "generate",
        videos.to_str().unwrap(),
        "--episodes",
        "6",
        "--frames",
        "6",
        "--video",
        "--depth-video",
    ]));
    let check = ok(&gaussvla(&["dataset", "check", videos.to_str().unwrap()]));
    assert!(
        check.contains("videos: 4 × 6 episodes decode")
            && check.contains("observation.images.top_depth     video    [56, 56, 1] (depth map)")
            && !check.contains("images: "),
        "{check}"
    );
    let text = std::fs::read_to_string(&config).unwrap();
    let video_config = dir.join("video.toml");
    std::fs::write(
        &video_config,
        text.replace("\"demo-data\"", "\"demo-data-video\"").replace("\"run\"", "\"run-video\""),
    )
    .unwrap();
    let out = ok(&gaussvla(&["train", "--config", video_config.to_str().unwrap()]));
    assert!(out.contains("steps 0..6"), "{out}");

    // Serve the trained run, load it from another process, and stop it with Ctrl-C (SIGINT).
    let run = dir.join("run");
    let run = run.to_str().unwrap();
    let mut server = Command::new(env!("CARGO_BIN_EXE_gaussvla"))
        .args(["serve", "--checkpoint", run, "--host", "127.0.0.1", "--port", "0", "--quiet"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdout = std::io::BufReader::new(server.stdout.take().unwrap());
    let mut first = String::new();
    std::io::BufRead::read_line(&mut stdout, &mut first).unwrap();
    let url =
        first.split_whitespace().find(|w| w.starts_with("ws://")).expect("the server's address").to_string();
    assert!(first.contains("step-0000006"), "{first}");
    let load = ok(&gaussvla(&[
        "loadtest",
        "--checkpoint",
        run,
        "--url",
        &url,
        "--clients",
        "2",
        "--requests",
        "10",
    ]));
    assert!(load.contains("10 replies") && load.contains("0 error replies, 0 failed connections"), "{load}");
    let killed = Command::new("kill").args(["-INT", &server.id().to_string()]).status().unwrap();
    assert!(killed.success());
    let status = server.wait().unwrap();
    let mut rest = String::new();
    std::io::Read::read_to_string(&mut stdout, &mut rest).unwrap();
    assert!(
        status.success() && rest.contains("served 2 connections, 10 requests (0 bad, 0 non-finite refused)"),
        "{status:?}: {rest}"
    );
    assert!(
        rest.contains("trained on 10 fps data of a gaussvla_fake robot; actions j0.pos, j1.pos, j2.pos"),
        "{rest}"
    );
    // Closed by default: every interface without a key is refused before anything loads.
    let e = fails(&gaussvla(&["serve", "--checkpoint", run, "--host", "0.0.0.0", "--port", "0"]));
    assert!(e.contains("reachable from other machines") && e.contains("--insecure"), "{e}");
    let e = fails(&gaussvla(&["serve", "--checkpoint", dir.join("nothing").to_str().unwrap()]));
    assert!(e.contains("neither a checkpoint (config.json) nor a training run"), "{e}");
    // Durations that are not a positive, finite number of seconds are refused by name.
    for (command, option, value) in [
        ("serve", "--write-timeout-s", "1e300"),
        ("loadtest", "--duration-s", "-1"),
        ("loadtest", "--duration-s", "nan"),
        ("loadtest", "--sample-metrics-s", "inf"),
        ("loadtest", "--window-s", "0"),
    ] {
        let e = fails(&gaussvla(&[command, "--checkpoint", run, &format!("{option}={value}")]));
        assert!(
            e.contains(&format!("'{option} <")) && e.contains("expected a positive number of seconds"),
            "{e}"
        );
    }
    for value in ["inf", "nan", "0", "5000"] {
        let e = fails(&gaussvla(&["serve", "--checkpoint", run, &format!("--max-message-mb={value}")]));
        assert!(
            e.contains("'--max-message-mb <") && e.contains("expected a positive size, at most 4096 MiB"),
            "{e}"
        );
    }
    let e = fails(&gaussvla(&["loadtest", "--checkpoint", run, "--image-size", "100000"]));
    assert!(e.contains("--image-size 100000: expected 1 to 8192 pixels"), "{e}");
}

#[test]
fn encode_feeds_sample_and_missing_weights_say_how_to_fetch() {
    let dir = workdir("encode");
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../encoders/tests/fixtures");
    let f = |p: &str| fixtures.join(p).display().to_string();
    let features = dir.join("features.safetensors");
    let features_s = features.display().to_string();
    // Camera 0 with a depth sensor (16-bit millimetres, with holes), camera 1 through the model.
    let depth_png = dir.join("depth.png");
    let depth: image::ImageBuffer<image::Luma<u16>, Vec<u16>> =
        image::ImageBuffer::from_fn(40, 30, |x, y| {
            image::Luma([if (x + y) % 7 == 0 { 0 } else { 800 + 10 * x as u16 }])
        });
    depth.save(&depth_png).unwrap();
    let out = ok(&gaussvla(&[
        "encode",
        "--images",
        &f("images/a.png"),
        &f("images/c.png"),
        "--prompt",
        "pick up the red block",
        "--intrinsics",
        "fovy=60",
        "40,40,32,32",
        "--depth-images",
        &depth_png.display().to_string(),
        "-",
        "--semantic-encoder",
        &f("siglip"),
        "--depth-encoder",
        &f("depth-anything-v2-metric-hf"),
        "--language-encoder",
        &f("clip"),
        "--out",
        &features_s,
    ]));
    assert!(out.contains("semantic [1, 1, 2, 16, 32]") && out.contains("language [1, 16]"), "{out}");
    let mut tensors = candle_core::safetensors::load(&features, &Device::Cpu).unwrap();
    let depth_in: Vec<f32> = tensors["depth"].flatten_all().unwrap().to_vec1().unwrap();
    // Sensor metres of image a (0.8 + 0.01·x, holes skipped) and the metric model's (0, 20).
    assert!(depth_in[..16].iter().all(|&d| (0.79..1.2).contains(&d)), "{:?}", &depth_in[..16]);
    assert!(depth_in[16..].iter().all(|&d| d > 0.0 && d < 20.0));
    // K of camera 1 given for its 64×64 image, scaled to the 32×32 encoder image.
    let k: Vec<f32> = tensors["intrinsics"].flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(&k[9..], &[20.0, 0.0, 16.0, 0.0, 20.0, 16.0, 0.0, 0.0, 1.0]);
    // The same millimetres read as metres: beyond the 1000 m that training and the server accept.
    let e = fails(&gaussvla(&[
        "encode",
        "--images",
        &f("images/a.png"),
        "--prompt",
        "pick",
        "--intrinsics",
        "fovy=60",
        "--depth-images",
        &depth_png.display().to_string(),
        "--depth-scale",
        "1",
        "--semantic-encoder",
        &f("siglip"),
        "--depth-encoder",
        "none",
        "--language-encoder",
        &f("clip"),
        "--out",
        &features_s,
    ]));
    assert!(e.contains("depth.png") && e.contains("depth_scale = 0.001"), "{e}");

    // A policy of the encoders' shapes samples from them.
    let ckpt = dir.join("ckpt").display().to_string();
    ok(&gaussvla(&[
        "init",
        "--preset",
        "tiny",
        "--set",
        "image_size=32",
        "--set",
        "patch_size=8",
        "--set",
        "d_sem=32",
        "--set",
        "d_lang=16",
        "--out",
        &ckpt,
    ]));
    let cfg = GaussVlaConfig::load(&dir.join("ckpt/config.json")).unwrap();
    tensors
        .insert("noise".into(), random_normal(&[1, cfg.horizon, cfg.action_dim], 4, &Device::Cpu).unwrap());
    candle_core::safetensors::save(&tensors, &features).unwrap();
    let actions = dir.join("actions.safetensors").display().to_string();
    let out = ok(&gaussvla(&["sample", "--checkpoint", &ckpt, "--inputs", &features_s, "--out", &actions]));
    assert!(out.contains(&format!("actions [1, {}, {}]", cfg.horizon, cfg.action_dim)), "{out}");

    // The paper's encoders are not in this machine's (empty) cache: the error says how to get them.
    let cache = dir.join("hf-cache");
    let out = Command::new(env!("CARGO_BIN_EXE_gaussvla"))
        .args([
            "encode",
            "--images",
            &f("images/a.png"),
            "--prompt",
            "x",
            "--intrinsics",
            "fovy=60",
            "--out",
            &features_s,
        ])
        .env("HF_HUB_CACHE", &cache)
        .output()
        .unwrap();
    let err = fails(&out);
    assert!(err.contains("hf download google/siglip-so400m-patch14-224"), "{err}");
    assert!(err.contains(&cache.display().to_string()), "{err}");
    // One camera, no depth sensor and no depth model, with the given intrinsics.
    let without_depth = |intrinsics: &str| {
        let (a, siglip, clip) = (f("images/a.png"), f("siglip"), f("clip"));
        fails(&gaussvla(&[
            "encode",
            "--images",
            &a,
            "--prompt",
            "x",
            "--intrinsics",
            intrinsics,
            "--semantic-encoder",
            &siglip,
            "--depth-encoder",
            "none",
            "--language-encoder",
            &clip,
            "--out",
            &features_s,
        ]))
    };
    let err = without_depth("fovy=200");
    assert!(err.contains("fovy must lie in (0, 180)"), "{err}");
    let err = without_depth("fovy=60");
    assert!(err.contains("no depth sensor and no depth encoder"), "{err}");
}

/// Fails when `message` says one thing twice in a row: a run of `: `-separated parts followed
/// by the same run ("path: No such file (os error 2): No such file (os error 2)"), or a file
/// path named twice.
fn assert_never_repeats(message: &str) {
    let parts: Vec<&str> = message.trim().trim_start_matches("error: ").split(": ").collect();
    for len in 1..=parts.len() / 2 {
        for at in 0..=parts.len() - 2 * len {
            assert!(
                parts[at..at + len] != parts[at + len..at + 2 * len],
                "repeats {:?}: {message}",
                &parts[at..at + len]
            );
        }
    }
    assert!(message.matches("(os error").count() <= 1, "the OS error twice: {message}");
    for word in message.split([' ', '"', '`', '(', ')']) {
        if word.contains('/') && word.len() > 3 {
            let word = word.trim_end_matches([':', ',', '.']);
            assert!(message.matches(word).count() == 1, "names {word} twice: {message}");
        }
    }
}

#[test]
fn error_messages_never_repeat_their_own_text() {
    let dir = workdir("errors");
    let path = |name: &str| dir.join(name).to_str().unwrap().to_string();
    std::fs::create_dir_all(dir.join("empty")).unwrap();
    std::fs::create_dir_all(dir.join("bad-info/meta")).unwrap();
    std::fs::write(dir.join("bad-info/meta/info.json"), "{bad").unwrap();
    std::fs::create_dir_all(dir.join("bad-config")).unwrap();
    std::fs::write(dir.join("bad-config/config.json"), "{bad").unwrap();
    std::fs::write(dir.join("garbage.safetensors"), "garbage").unwrap();
    std::fs::write(dir.join("bad.toml"), "x = [").unwrap();
    std::fs::write(
        dir.join("no-data.toml"),
        "[model]\npreset = \"tiny\"\n[data]\nroot = \"nowhere\"\n[[data.cameras]]\nimage = \"a\"\nfovy_deg = 60\n\
         [[data.cameras]]\nimage = \"b\"\nfovy_deg = 60\n[train]\noutput_dir = \"out\"\n",
    )
    .unwrap();
    ok(&gaussvla(&["init", "--preset", "tiny", "--out", &path("ckpt")]));
    std::fs::create_dir_all(dir.join("truncated")).unwrap();
    std::fs::copy(dir.join("ckpt/config.json"), dir.join("truncated/config.json")).unwrap();
    let weights = std::fs::read(dir.join("ckpt/model.safetensors")).unwrap();
    std::fs::write(dir.join("truncated/model.safetensors"), &weights[..100]).unwrap();
    ok(&gaussvla(&["dataset", "generate", &path("data")]));
    std::fs::write(dir.join("data/data/chunk-000/file-000.parquet"), "garbage").unwrap();
    let cmd = |parts: &[&str]| -> Vec<String> { parts.iter().map(|p| p.to_string()).collect() };
    let cases = [
        cmd(&["dataset", "check", &path("empty")]),
        cmd(&["dataset", "check", &path("missing")]),
        cmd(&["dataset", "check", &path("bad-info")]),
        cmd(&["dataset", "check", &path("data")]),
        cmd(&["info", "--checkpoint", &path("bad-config")]),
        cmd(&["info", "--checkpoint", &path("missing")]),
        cmd(&["train", "--config", &path("missing.toml")]),
        cmd(&["train", "--config", &path("bad.toml")]),
        cmd(&["train", "--config", &path("no-data.toml")]),
        cmd(&["forward", "--checkpoint", &path("truncated"), "--inputs", &path("x"), "--out", &path("o")]),
        cmd(&[
            "forward",
            "--checkpoint",
            &path("ckpt"),
            "--inputs",
            &path("garbage.safetensors"),
            "--out",
            &path("o"),
        ]),
        cmd(&[
            "forward",
            "--checkpoint",
            &path("ckpt"),
            "--inputs",
            &path("missing.safetensors"),
            "--out",
            &path("o"),
        ]),
        cmd(&["inputs", "--checkpoint", &path("ckpt"), "--out", &path("no/such/dir/x.safetensors")]),
        cmd(&["serve", "--checkpoint", &path("ckpt")]),
        cmd(&["serve", "--checkpoint", &path("missing")]),
        cmd(&["probe", "--checkpoint", &path("missing")]),
    ];
    for args in &cases {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        let message = fails(&gaussvla(&args));
        assert!(message.starts_with("error: "), "{args:?}: {message}");
        assert_never_repeats(&message);
    }
    // The checker itself catches what issue 17 saw.
    let repeated = "error: d/meta/info.json: No such file or directory (os error 2): No such file or directory (os error 2)";
    assert!(std::panic::catch_unwind(|| assert_never_repeats(repeated)).is_err());
}

/// `device-check` on the CPU against itself: every op, the `tiny` model and a training run go
/// through the plumbing scripts/device-check.sh uses on a GPU, and agree exactly.
#[test]
fn device_check_on_the_cpu_passes_and_writes_its_report() {
    let dir = workdir("device-check");
    let report = dir.join("check.md");
    let out = ok(&gaussvla(&[
        "device-check",
        "--device",
        "cpu",
        // The encoders' comparison (about a minute on 2 cores) is left to the GPU machine.
        "--only",
        "ops,models,train",
        "--presets",
        "tiny",
        "--train-steps",
        "30",
        "--markdown",
        report.to_str().unwrap(),
    ]));
    assert!(out.contains("0 failed"), "{out}");
    let md = std::fs::read_to_string(&report).unwrap();
    for check in [
        "selective scan B=2 L=272 D=1024 N=16: every input gradient",
        "AdamW update",
        "`tiny`: gradients of",
        "`tiny`: sampling over recorded buffers, against eager sampling on the device",
    ] {
        assert!(md.contains(check), "{check} missing from\n{md}");
    }
    assert!(md.contains("training steps on one batch"), "{md}");
}

/// A case that stops with an error (here an unknown preset; on a GPU, say, a kernel that fails
/// to launch) is a failed row naming it and the error; the checks after it still run, the
/// report is still written, and the exit status says the check failed.
#[test]
fn device_check_reports_a_broken_case_and_goes_on() {
    let dir = workdir("device-check-broken");
    let report = dir.join("check.md");
    let out = gaussvla(&[
        "device-check",
        "--device",
        "cpu",
        "--only",
        "models,train",
        "--presets",
        "nope",
        "--train-steps",
        "10",
        "--markdown",
        report.to_str().unwrap(),
    ]);
    let stderr = fails(&out);
    assert!(stderr.contains("1 of 3 checks failed"), "{stderr}");
    let md = std::fs::read_to_string(&report).unwrap();
    assert!(md.contains("| `nope`: stopped with an error: config: unknown preset `nope`"), "{md}");
    assert!(md.matches("training steps on one batch").count() == 2, "{md}");
    // Each row is printed as it finishes (a stopped run leaves them in its log).
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.find("`nope`: stopped").unwrap() < stdout.find("training steps").unwrap(), "{stdout}");
}

/// `--device cuda` in a build without the feature names the feature and the build script;
/// a malformed device is refused with the accepted forms.
#[test]
fn cuda_without_the_feature_is_a_clear_error() {
    if gaussvla_model::device::CUDA_BUILT {
        return;
    }
    let dir = workdir("no-cuda");
    let ckpt = dir.join("ckpt");
    ok(&gaussvla(&["init", "--preset", "tiny", "--out", ckpt.to_str().unwrap()]));
    let inputs = dir.join("in.safetensors");
    write_inputs(&inputs, &GaussVlaConfig::tiny(), 1);
    let out = dir.join("out.safetensors");
    let args = |device: &'static str| {
        vec![
            "sample".to_string(),
            "--checkpoint".into(),
            ckpt.to_str().unwrap().into(),
            "--inputs".into(),
            inputs.to_str().unwrap().into(),
            "--out".into(),
            out.to_str().unwrap().into(),
            "--device".into(),
            device.into(),
        ]
    };
    let run = |device: &'static str| {
        let a = args(device);
        gaussvla(&a.iter().map(String::as_str).collect::<Vec<_>>())
    };
    let e = fails(&run("cuda"));
    assert!(e.contains("scripts/build-cuda.sh") && e.contains("`cuda` feature"), "{e}");
    let e = fails(&run("cuda:x"));
    assert!(e.contains("ordinal"), "{e}");
    let e = fails(&gaussvla(&["bench", "--device", "tpu", "--only", "scan"]));
    assert!(e.contains("expected cpu, cuda or cuda:N"), "{e}");
    ok(&run("cpu"));
}

/// `sample --dtype bf16` samples with bf16 weights (f32 actions out); `forward` refuses it.
#[test]
fn sample_in_bf16_and_forward_refuses_it() {
    let dir = workdir("bf16");
    let ckpt = dir.join("ckpt");
    ok(&gaussvla(&["init", "--preset", "tiny", "--out", ckpt.to_str().unwrap()]));
    let inputs = dir.join("in.safetensors");
    write_inputs(&inputs, &GaussVlaConfig::tiny(), 2);
    let (c, i) = (ckpt.to_str().unwrap(), inputs.to_str().unwrap());
    let out = dir.join("a.safetensors");
    ok(&gaussvla(&[
        "sample",
        "--checkpoint",
        c,
        "--inputs",
        i,
        "--out",
        out.to_str().unwrap(),
        "--dtype",
        "bf16",
    ]));
    let actions = candle_core::safetensors::load(&out, &Device::Cpu).unwrap().remove("actions").unwrap();
    assert_eq!(actions.dtype(), candle_core::DType::F32);
    let f = dir.join("f.safetensors");
    let e = fails(&gaussvla(&[
        "forward",
        "--checkpoint",
        c,
        "--inputs",
        i,
        "--out",
        f.to_str().unwrap(),
        "--dtype",
        "bf16",
    ]));
    assert!(e.contains("--dtype bf16 is for `sample`"), "{e}");
}
