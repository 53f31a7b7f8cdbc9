//! The policy server end to end, on a tiny model trained for a few steps on a generated
//! dataset: replies equal training-time preprocessing plus sampling, openpi-client drives it,
//! bad clients get errors or a closed connection and never stop it, concurrent clients are
//! batched, and shutdown closes every connection.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use candle_core::{Device, Tensor};
use futures_util::{SinkExt, StreamExt};
use gaussvla_data::generate::{self, GenerateSpec};
use gaussvla_data::source::{DataSpec, SampleSource};
use gaussvla_model::checkpoint::Checkpoint;
use gaussvla_model::PolicyInputs;
use gaussvla_serve::loadtest::{self, LoadSpec};
use gaussvla_serve::metrics::scrape;
use gaussvla_serve::ndarray::{field, Dtype, NdArray};
use gaussvla_serve::observation::{MAX_PROMPT_BYTES, PROMPT_KEY};
use gaussvla_serve::server::decode_request;
use gaussvla_serve::{resolve_checkpoint, start, ServedPolicy, ServerConfig, ServerHandle};
use gaussvla_train::config::TrainConfig;
use gaussvla_train::run::{run, sample_shape, RunOptions};
use gaussvla_train::trainer::load_encoder;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rmpv::Value;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::Message;

const SEED: u64 = 11;

/// A run directory of the tiny model trained 40 steps on generated data (built once).
fn trained_run() -> &'static (PathBuf, TrainConfig) {
    static RUN: OnceLock<(PathBuf, TrainConfig)> = OnceLock::new();
    RUN.get_or_init(|| train_run("default", "", ""))
}

/// Trains the example config, shortened, with `model_set` lines in `[model.set]` and
/// `data_set` lines in `[data]`, under a fresh directory named by `tag`.
fn train_run(tag: &str, model_set: &str, data_set: &str) -> (PathBuf, TrainConfig) {
    train_run_with(tag, model_set, data_set, |text| text)
}

/// [`train_run`] with the config text edited by `edit` before it is read.
fn train_run_with(
    tag: &str,
    model_set: &str,
    data_set: &str,
    edit: impl Fn(String) -> String,
) -> (PathBuf, TrainConfig) {
    let dir = std::env::temp_dir().join(format!("gaussvla-serve-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let spec = GenerateSpec { episodes: 12, frames: 10, image_size: 64, seed: 2, ..Default::default() };
    generate::write_dataset(&dir.join("dataset"), &spec).unwrap();
    // The example config, pointed at this directory and shortened.
    let text =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../../examples/train-generated.toml"))
            .unwrap()
            .replace("[data]", &format!("[model.set]\n{model_set}\n\n[data]\n{data_set}"))
            .replace("../runs/demo-data", "dataset")
            .replace("../runs/demo", "run")
            .replace("steps = 300", "steps = 40")
            .replace("batch_size = 32", "batch_size = 8")
            .replace("val_every = 100", "val_every = 40")
            .replace("checkpoint_every = 100", "checkpoint_every = 40");
    let cfg = TrainConfig::from_toml(&edit(text), "train.toml", &dir).unwrap();
    run(&cfg, &RunOptions { quiet: true, ..Default::default() }).unwrap();
    (dir.join("run"), cfg)
}

fn server(config: ServerConfig) -> ServerHandle {
    server_of(&trained_run().0, config)
}

fn server_of(run_dir: &Path, config: ServerConfig) -> ServerHandle {
    let policy = ServedPolicy::load(run_dir, SEED, None).unwrap();
    start(policy, "127.0.0.1:0".parse().unwrap(), ServerConfig { log_connections: false, ..config }).unwrap()
}

fn packed(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).unwrap();
    out
}

fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

fn image(rgb: &image::RgbImage) -> Value {
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    NdArray { dtype: Dtype::U8, shape: vec![h, w, 3], data: rgb.as_raw().clone() }.to_value()
}

/// Frame `t` of the generated dataset as a client sends it: the stored images (the `side`
/// camera upside-down, as rendered) and 16-bit depth in millimetres.
fn dataset_request(root: &Path, t: usize, prompt: &str) -> Value {
    let ds = gaussvla_data::LeRobotDataset::open(root).unwrap();
    let mut entries = vec![(PROMPT_KEY, Value::from(prompt))];
    for (rgb, depth) in generate::CAMERAS.iter().zip(generate::DEPTHS) {
        let bytes = &ds.read_image_bytes(rgb).unwrap()[t];
        entries.push((rgb, image(&image::load_from_memory(bytes).unwrap().into_rgb8())));
        let d = image::load_from_memory(&ds.read_image_bytes(depth).unwrap()[t]).unwrap().into_luma16();
        let data = d.as_raw().iter().flat_map(|v| v.to_le_bytes()).collect();
        let shape = vec![d.height() as usize, d.width() as usize];
        entries.push((depth, NdArray { dtype: Dtype::U16, shape, data }.to_value()));
    }
    map(entries)
}

fn actions_of(reply: &[u8]) -> Vec<f32> {
    let Value::Map(m) = decode_request(reply).unwrap() else { panic!("reply is not a map") };
    let a = NdArray::from_value(field(&m, "actions").unwrap()).unwrap().unwrap();
    assert_eq!(a.dtype, Dtype::F32);
    a.to_f32()
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap()
}

type Client = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(handle: &ServerHandle) -> Client {
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{}", handle.addr)).await.unwrap();
    match ws.next().await {
        Some(Ok(Message::Binary(meta))) => {
            let Value::Map(m) = decode_request(&meta).unwrap() else { panic!("metadata is not a map") };
            assert_eq!(field(&m, "server").and_then(Value::as_str), Some("gaussvla"));
        }
        other => panic!("expected the metadata frame, got {other:?}"),
    }
    ws
}

async fn ask(ws: &mut Client, request: Vec<u8>) -> Message {
    ws.send(Message::binary(request)).await.unwrap();
    tokio::time::timeout(Duration::from_secs(30), ws.next()).await.expect("a reply in 30 s").unwrap().unwrap()
}

async fn ask_error(ws: &mut Client, request: Vec<u8>, expected: &str) {
    match ask(ws, request).await {
        Message::Text(t) => assert!(t.contains(expected), "expected `{expected}` in: {t}"),
        other => panic!("expected an error text frame with `{expected}`, got {other:?}"),
    }
}

/// A request with the robot state of frame `t` added under `observation.state`, as stored.
fn with_state(request: Value, root: &Path, t: usize) -> Value {
    let ds = gaussvla_data::LeRobotDataset::open(root).unwrap();
    let width = ds.feature(STATE).unwrap().width();
    let state = &ds.read_feature(STATE).unwrap()[t * width..(t + 1) * width];
    let Value::Map(mut entries) = request else { unreachable!() };
    entries.push((Value::from(STATE), NdArray::from_f32(&[width], state).to_value()));
    Value::Map(entries)
}

const STATE: &str = "observation.state";

/// `request` with every camera's pose of frame `t` (4 × 4) under its pose feature.
fn with_poses(request: Value, root: &Path, t: usize) -> Value {
    let ds = gaussvla_data::LeRobotDataset::open(root).unwrap();
    let Value::Map(mut entries) = request else { unreachable!() };
    for key in generate::POSES {
        let pose = &ds.read_feature(key).unwrap()[16 * t..16 * (t + 1)];
        entries.push((Value::from(key), NdArray::from_f32(&[4, 4], pose).to_value()));
    }
    Value::Map(entries)
}

/// The example config's cameras reading their per-frame pose features.
fn with_pose_features(text: String) -> String {
    text.replace(
        "image = \"observation.images.top\"",
        &format!("image = \"observation.images.top\"\npose_feature = \"{}\"", generate::POSES[0]),
    )
    .replace(
        "image = \"observation.images.side\"",
        &format!("image = \"observation.images.side\"\npose_feature = \"{}\"", generate::POSES[1]),
    )
}

#[test]
fn a_world_frame_model_reads_the_poses_the_request_carries() {
    let (run_dir, cfg) = train_run_with("world", "gst_frame = \"world\"", "", with_pose_features);
    served_actions_equal_the_training_pipeline(&run_dir, &cfg, 4);
    let policy = ServedPolicy::load(&run_dir, SEED, None).unwrap();
    let keys = policy.observation.expected_keys();
    for key in generate::POSES {
        assert!(keys.iter().any(|k| k.key == key && k.shape == [4, 4] && k.required), "{keys:?}");
    }
    // The metadata describes each camera as trained.
    let metadata = policy.metadata(1 << 20).to_string().replace(' ', "");
    for part in [
        "\"gst_frame\":\"world\"",
        "\"pose_key\":\"observation.extrinsics.side\"",
        "\"flip\":\"rotate180\"",
        "\"width\":64",
        "\"fovy_deg\":60",
        "\"depth_scale\":0.001",
        "\"reads_pose\":true",
    ] {
        assert!(metadata.contains(part), "{part} not in {metadata}");
    }
    let handle = server_of(&run_dir, ServerConfig::default());
    let root = cfg.data.root.clone();
    let side = generate::POSES[1];
    let request = |pose: Option<Value>| {
        let Value::Map(entries) = with_poses(dataset_request(&root, 3, generate::TASK), &root, 3) else {
            unreachable!()
        };
        let mut entries: Vec<_> = entries.into_iter().filter(|(k, _)| k.as_str() != Some(side)).collect();
        entries.extend(pose.map(|p| (Value::from(side), p)));
        packed(&Value::Map(entries))
    };
    let pose = generate::camera_pose(1, 0);
    let moved = {
        let mut p = pose;
        p[3] += 0.3;
        p
    };
    let mut mirrored = pose;
    for r in 0..3 {
        mirrored[4 * r] *= -1.0;
    }
    runtime().block_on(async {
        let mut ws = connect(&handle).await;
        ask_error(&mut ws, request(None), &format!("the request has no `{side}`")).await;
        let flat = NdArray::from_f32(&[3, 4], &pose[..12]).to_value();
        ask_error(
            &mut ws,
            request(Some(flat)),
            &format!("`{side}`: expected a camera-to-world pose <f4 [4, 4]"),
        )
        .await;
        let bad = NdArray::from_f32(&[4, 4], &mirrored).to_value();
        ask_error(
            &mut ws,
            request(Some(bad)),
            &format!("`{side}`: the pose has a rotation that is not proper"),
        )
        .await;
        let good = NdArray::from_f32(&[16], &pose).to_value();
        assert!(matches!(ask(&mut ws, request(Some(good))).await, Message::Binary(_)));
    });
    handle.shutdown().unwrap();
    // The pose changes the observation the model reads, and nothing else…
    let prepare = |p: &[f32; 16]| {
        let Value::Map(mut entries) = with_poses(dataset_request(&root, 3, generate::TASK), &root, 3) else {
            unreachable!()
        };
        entries.retain(|(k, _)| k.as_str() != Some(side));
        entries.push((Value::from(side), NdArray::from_f32(&[4, 4], p).to_value()));
        policy.observation.prepare(&Value::Map(entries)).unwrap()
    };
    let (home, shifted) = (prepare(&pose), prepare(&moved));
    assert_eq!(home.frame, shifted.frame);
    assert_eq!(&home.extrinsics.as_ref().unwrap()[16..], &pose[..]);
    assert_eq!(&shifted.extrinsics.as_ref().unwrap()[16..], &moved[..]);
    // … and the actions, from the same noise.
    let act = |o: &gaussvla_serve::observation::PreparedObservation| {
        let input =
            gaussvla_serve::runtime::InferInput::of(vec![std::sync::Arc::new(o.frame.clone())], o.clone());
        ServedPolicy::load(&run_dir, SEED, None).unwrap().infer(&[&input]).unwrap().remove(0)
    };
    assert_eq!(act(&home), act(&prepare(&pose)));
    assert_ne!(act(&home), act(&shifted));
    // A camera-frame model of the same data config reads no poses.
    let camera = ServedPolicy::load(&trained_run().0, SEED, None).unwrap();
    assert!(camera.observation.expected_keys().iter().all(|k| !k.key.contains("extrinsics")));
}

/// CUDA graphs are refused where nothing can be captured, with the device named.
#[test]
fn cuda_graphs_on_the_cpu_are_refused() {
    let policy = ServedPolicy::load(&trained_run().0, SEED, None).unwrap();
    let e = policy.with_cuda_graphs().err().expect("the CPU captures no graph").to_string();
    assert!(e.contains("CUDA graphs need a CUDA device") && e.contains("runs on cpu"), "{e}");
}

#[test]
fn replies_are_training_preprocessing_then_sampling() {
    let (run_dir, cfg) = trained_run();
    served_actions_equal_the_training_pipeline(run_dir, cfg, 7);
}

#[test]
fn a_model_with_proprioception_reads_the_state_the_request_carries() {
    let (run_dir, cfg) = train_run("proprio", "proprio_dim = 2", "state = \"observation.state\"");
    served_actions_equal_the_training_pipeline(&run_dir, &cfg, 5);
    // The state is listed in the metadata, required, and checked.
    let policy = ServedPolicy::load(&run_dir, SEED, None).unwrap();
    let keys = policy.observation.expected_keys();
    assert!(keys.iter().any(|k| k.key == STATE && k.shape == [2] && k.required), "{keys:?}");
    // The metadata gives the data's frame rate, robot and value names (the checkpoint's
    // dataset.json), which a robot client maps by and runs at.
    let metadata = policy.metadata(1 << 20).to_string().replace(' ', "");
    for part in [
        "\"fps\":10",
        "\"robot_type\":\"gaussvla_fake\"",
        "\"action_names\":[\"j0.pos\",\"j1.pos\",\"j2.pos\"]",
        "\"state_names\":[\"x\",\"y\"]",
    ] {
        assert!(metadata.contains(part), "{part} not in {metadata}");
    }
    let dataset_json = resolve_checkpoint(&run_dir).unwrap().join("dataset.json");
    let written = std::fs::read_to_string(&dataset_json).unwrap();
    std::fs::write(&dataset_json, written.replace("\"j2.pos\"", "\"j0.pos\"")).unwrap();
    let e = ServedPolicy::load(&run_dir, SEED, None).err().unwrap().to_string();
    assert!(e.contains("dataset.json: `action.names` names a value twice"), "{e}");
    std::fs::write(&dataset_json, written).unwrap();
    let handle = server_of(&run_dir, ServerConfig::default());
    let root = cfg.data.root.clone();
    let request = |state: Option<Value>| {
        let Value::Map(mut entries) = dataset_request(&root, 3, generate::TASK) else { unreachable!() };
        entries.extend(state.map(|s| (Value::from(STATE), s)));
        packed(&Value::Map(entries))
    };
    runtime().block_on(async {
        let mut ws = connect(&handle).await;
        ask_error(&mut ws, request(None), "the request has no `observation.state`").await;
        let wide = NdArray::from_f32(&[3], &[0.1, 0.2, 0.3]).to_value();
        ask_error(&mut ws, request(Some(wide)), "`observation.state`: expected the robot state as <f4 [2]")
            .await;
        let nan = NdArray::from_f32(&[2], &[0.1, f32::NAN]).to_value();
        ask_error(&mut ws, request(Some(nan)), "`observation.state`: element 1 is NaN").await;
        let text = Value::from("0.1, 0.2");
        ask_error(&mut ws, request(Some(text)), "`observation.state`: expected a numpy array").await;
        // … and the connection still serves a good request.
        let good = NdArray::from_f32(&[2], &[0.4, 0.6]).to_value();
        assert!(matches!(ask(&mut ws, request(Some(good))).await, Message::Binary(_)));
    });
    handle.shutdown().unwrap();
}

/// The server's reply to frame `t` of the run's dataset equals the frame through the training
/// pipeline, sampled with the server's first noise and un-normalised.
fn served_actions_equal_the_training_pipeline(run_dir: &Path, cfg: &TrainConfig, t: usize) {
    let root = &cfg.data.root;
    let handle = server_of(run_dir, ServerConfig::default());
    let mut request = dataset_request(root, t, generate::TASK);
    if cfg.data.state.is_some() {
        request = with_state(request, root, t);
    }
    if cfg.data.cameras.iter().any(|c| c.pose_feature.is_some()) {
        request = with_poses(request, root, t);
    }
    let reply = runtime().block_on(async {
        let mut ws = connect(&handle).await;
        ask(&mut ws, packed(&request)).await
    });
    let Message::Binary(reply) = reply else { panic!("expected actions, got {reply:?}") };
    let served = actions_of(&reply);
    handle.shutdown().unwrap();

    // The same frame through the training pipeline, the same noise, un-normalised.
    let device = Device::Cpu;
    let dir = resolve_checkpoint(run_dir).unwrap();
    let ckpt = Checkpoint::load(&dir, &device).unwrap();
    let model_cfg = ckpt.config.clone();
    let shape = sample_shape(&model_cfg);
    let source = SampleSource::open(&DataSpec { val_fraction: 0.0, ..cfg.data.clone() }, shape).unwrap();
    let sample = source.sample(t).unwrap();
    let (m, s, p) = (model_cfg.num_cameras, model_cfg.image_size, model_cfg.num_patches());
    let encoder = load_encoder(&dir, &model_cfg, &device).unwrap().unwrap();
    let pixels = Tensor::from_vec(sample.semantic, (1, 1, m, 3, s, s), &device).unwrap();
    let inputs = PolicyInputs {
        semantic: encoder.encode_observations(&pixels).unwrap(),
        depth: Tensor::from_vec(sample.depth, (1, 1, m, p), &device).unwrap(),
        intrinsics: Tensor::from_vec(sample.intrinsics, (1, m, 3, 3), &device).unwrap(),
        language: Tensor::from_vec(sample.language, (1, model_cfg.d_lang), &device).unwrap(),
        proprio: model_cfg
            .has_proprio()
            .then(|| Tensor::from_vec(sample.proprio.clone(), (1, model_cfg.proprio_dim), &device).unwrap()),
        extrinsics: model_cfg
            .needs_extrinsics()
            .then(|| Tensor::from_vec(sample.extrinsics.clone(), (1, m, 4, 4), &device).unwrap()),
    };
    let shape_a = [1, model_cfg.horizon, model_cfg.action_dim];
    let noise_seed: u64 = StdRng::seed_from_u64(SEED).random();
    let noise = gaussvla_model::synthetic::random_normal(&shape_a, noise_seed, &device).unwrap();
    let model = ckpt.policy(&device).unwrap();
    let mut expected =
        model.sample(&inputs, &noise).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
    source.normalization.normalizer(&cfg.data.action).unwrap().unnormalize(&mut expected);
    assert_eq!(served.len(), model_cfg.horizon * model_cfg.action_dim);
    for (a, b) in served.iter().zip(&expected) {
        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "served {served:?}\nexpected {expected:?}");
    }
}

#[test]
fn bad_requests_get_errors_and_the_connection_survives() {
    let (_, cfg) = trained_run();
    let handle = server(ServerConfig { max_message_bytes: 256 << 10, ..Default::default() });
    let good = dataset_request(&cfg.data.root, 3, generate::TASK);
    let Value::Map(entries) = good.clone() else { unreachable!() };
    let with = |key: &str, value: Option<Value>| -> Vec<u8> {
        let mut e: Vec<(Value, Value)> =
            entries.iter().filter(|(k, _)| k.as_str() != Some(key)).cloned().collect();
        if let Some(v) = value {
            e.push((Value::from(key), v));
        }
        packed(&Value::Map(e))
    };
    let top = generate::CAMERAS[0];
    let top_depth = generate::DEPTHS[0];
    runtime().block_on(async {
        let mut ws = connect(&handle).await;
        ask_error(&mut ws, vec![0x85, 0xa1], "not a msgpack value").await;
        ask_error(&mut ws, packed(&Value::from(3)), "must be a msgpack map").await;
        let mut trailing = packed(&good);
        trailing.push(0);
        ask_error(&mut ws, trailing, "1 bytes after the msgpack value").await;
        ask_error(&mut ws, with(top, None), &format!("has no `{top}`")).await;
        let float_image = NdArray::from_f32(&[64, 64, 3], &vec![0.5; 64 * 64 * 3]).to_value();
        ask_error(&mut ws, with(top, Some(float_image)), "expected an RGB image |u1 [H, W, 3]").await;
        let short = NdArray { dtype: Dtype::U8, shape: vec![64, 64, 3], data: vec![0; 100] }.to_value();
        ask_error(&mut ws, with(top, Some(short)), "needs 12288 bytes of data, has 100").await;
        let small_depth = NdArray::from_f32(&[32, 64], &vec![1.0; 32 * 64]).to_value();
        ask_error(
            &mut ws,
            with(top_depth, Some(small_depth)),
            "depth is 32×64 but its camera image is 64×64",
        )
        .await;
        // NaN and 0 mark pixels without a measurement; a map with no measurement at all is refused.
        let mut holes = vec![0.0; 64 * 64];
        holes[5] = f32::NAN;
        ask_error(
            &mut ws,
            with(top_depth, Some(NdArray::from_f32(&[64, 64], &holes).to_value())),
            "no valid pixel",
        )
        .await;
        ask_error(&mut ws, with(PROMPT_KEY, Some(Value::from(1))), "`prompt`: expected a string").await;
        ask_error(&mut ws, with(PROMPT_KEY, None), "has no `prompt`").await;
        let long = Value::from("x".repeat(MAX_PROMPT_BYTES + 1));
        ask_error(&mut ws, with(PROMPT_KEY, Some(long)), "at most 2048 are accepted").await;
        // Corrupted depth: one pixel of about 1e38 m (a flipped exponent bit), a negative one.
        for (value, shown) in [(1e38f32, "1e38 m"), (-0.5, "-0.5 m")] {
            let mut depth = vec![1.0f32; 64 * 64];
            depth[64 * 5 + 9] = value;
            let bad = NdArray::from_f32(&[64, 64], &depth).to_value();
            let expected = format!("pixel (row 5, column 9) holds {shown}; depth must be within 0 … 1000 m");
            ask_error(&mut ws, with(top_depth, Some(bad)), &expected).await;
        }
        // A list of a million nils is refused from its first byte, never decoded.
        let mut nils = vec![0xdd, 0x00, 0x0f, 0x42, 0x40];
        nils.resize(5 + 1_000_000, 0xc0);
        ask_error(&mut ws, nils[..200_000].to_vec(), "must be a msgpack map of observations, got a list")
            .await;
        ws.send(Message::text("hello")).await.unwrap();
        match ws.next().await.unwrap().unwrap() {
            Message::Text(t) => assert!(t.contains("binary frames of msgpack"), "{t}"),
            other => panic!("{other:?}"),
        }
        // After all that, the connection still answers.
        assert!(matches!(ask(&mut ws, packed(&good)).await, Message::Binary(_)));

        // An oversized frame closes the connection with 1009.
        let mut big = connect(&handle).await;
        big.send(Message::binary(vec![0u8; 300 << 10])).await.unwrap();
        match big.next().await {
            Some(Ok(Message::Close(Some(frame)))) => assert_eq!(frame.code, CloseCode::Size),
            other => panic!("expected a close frame (1009), got {other:?}"),
        }
        // The first connection is unaffected.
        assert!(matches!(ask(&mut ws, packed(&good)).await, Message::Binary(_)));
    });
    // Abrupt disconnects: mid-handshake, mid-frame, and with a request in flight.
    let addr = handle.addr;
    let mut half = std::net::TcpStream::connect(addr).unwrap();
    half.write_all(b"GET / HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n").unwrap();
    drop(half);
    runtime().block_on(async {
        let mut ws = connect(&handle).await;
        ws.send(Message::binary(packed(&good))).await.unwrap();
        drop(ws);
        let ws = connect(&handle).await;
        let mut raw = ws.into_inner();
        // A binary frame header claiming 1000 bytes, then only 10.
        tokio::io::AsyncWriteExt::write_all(
            &mut raw,
            &[0x82, 0xfe, 0x03, 0xe8, 1, 2, 3, 4, 0, 0, 0, 0, 0, 0],
        )
        .await
        .unwrap();
        drop(raw);
        let mut ws = connect(&handle).await;
        assert!(matches!(ask(&mut ws, packed(&good)).await, Message::Binary(_)));
    });
    let stats = handle.stats.clone();
    handle.shutdown().unwrap();
    let bad = stats.bad_requests.load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(bad, 15, "{}", stats.summary());
}

#[test]
fn health_and_plain_http_answers() {
    let handle = server(ServerConfig::default());
    let get = |request: &str| {
        let mut s = std::net::TcpStream::connect(handle.addr).unwrap();
        s.write_all(request.as_bytes()).unwrap();
        let mut reply = String::new();
        s.read_to_string(&mut reply).unwrap();
        reply
    };
    assert!(get("GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n").starts_with("HTTP/1.1 200 OK"));
    let plain = get("GET / HTTP/1.1\r\nHost: x\r\n\r\n");
    assert!(plain.starts_with("HTTP/1.1 426") && plain.contains("openpi-client"), "{plain}");
    assert!(get("POST / HTTP/1.1\r\nHost: x\r\n\r\n").starts_with("HTTP/1.1 405"));
    assert!(get("\x16\x03\x01garbage\r\n\r\n").starts_with("HTTP/1.1 400"));
    // Bare-LF heads (`printf … | nc`), query strings, oversized heads and too many headers.
    let started = std::time::Instant::now();
    assert!(get("GET /healthz HTTP/1.1\nHost: x\n\n").starts_with("HTTP/1.1 200 OK"));
    assert!(started.elapsed() < Duration::from_secs(5), "answered at once, not after the handshake timeout");
    assert!(get("GET /healthz?probe=1 HTTP/1.1\r\n\r\n").starts_with("HTTP/1.1 200 OK"));
    assert!(get("GET /metrics?x=1 HTTP/1.1\r\n\r\n").contains("gaussvla_"));
    let long = format!("GET / HTTP/1.1\r\nX-Long: {}\r\n\r\n", "a".repeat(16 << 10));
    let reply = get(&long);
    assert!(reply.starts_with("HTTP/1.1 431"), "{reply}");
    let many: String = (0..70).map(|i| format!("X-{i}: y\r\n")).collect();
    let reply = get(&format!("GET / HTTP/1.1\r\n{many}\r\n"));
    assert!(reply.starts_with("HTTP/1.1 431") && reply.contains("more than 64 headers"), "{reply}");
    handle.shutdown().unwrap();
}

#[test]
fn idle_sockets_are_bounded_and_the_server_recovers() {
    // max_connections 1: at most 2·1 + 16 = 18 sockets are held; the next one is closed at once.
    let handle = server(ServerConfig { max_connections: 1, ..Default::default() });
    let idle: Vec<_> = (0..18).map(|_| std::net::TcpStream::connect(handle.addr).unwrap()).collect();
    std::thread::sleep(Duration::from_millis(300));
    let mut extra = std::net::TcpStream::connect(handle.addr).unwrap();
    extra.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let _ = extra.write_all(b"GET /healthz HTTP/1.1\r\n\r\n");
    let mut reply = Vec::new();
    let read = extra.read_to_end(&mut reply);
    assert!(read.is_err() || reply.is_empty(), "closed without an answer: {read:?} {reply:?}");
    drop(idle);
    std::thread::sleep(Duration::from_millis(300));
    let mut s = std::net::TcpStream::connect(handle.addr).unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\n\r\n").unwrap();
    let mut reply = String::new();
    s.read_to_string(&mut reply).unwrap();
    assert!(reply.starts_with("HTTP/1.1 200 OK"), "{reply}");
    handle.shutdown().unwrap();
}

#[test]
fn a_client_that_does_not_read_is_dropped_and_others_are_served() {
    let (_, cfg) = trained_run();
    let handle = server(ServerConfig {
        write_timeout: Duration::from_millis(500),
        send_buffer_bytes: Some(4096),
        ..Default::default()
    });
    let good = packed(&dataset_request(&cfg.data.root, 2, generate::TASK));
    runtime().block_on(async {
        // A client with a tiny receive buffer that sends requests and never reads.
        let socket = tokio::net::TcpSocket::new_v4().unwrap();
        socket.set_recv_buffer_size(1024).unwrap();
        let stream = socket.connect(handle.addr).await.unwrap();
        let (mut slow, _) =
            tokio_tungstenite::client_async(format!("ws://{}", handle.addr), stream).await.unwrap();
        let start = Instant::now();
        let mut sent = 0;
        while start.elapsed() < Duration::from_secs(20) {
            match tokio::time::timeout(Duration::from_secs(2), slow.send(Message::binary(good.clone()))).await
            {
                Ok(Ok(())) => sent += 1,
                _ => break,
            }
            if handle.stats.dropped.load(std::sync::atomic::Ordering::Relaxed) > 0 {
                break;
            }
        }
        // The client's sends fail once the server has closed the socket, which can be just
        // before the server counts the drop: wait for the count.
        let counted = Instant::now();
        while handle.stats.dropped.load(std::sync::atomic::Ordering::Relaxed) == 0
            && counted.elapsed() < Duration::from_secs(5)
        {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert_eq!(
            handle.stats.dropped.load(std::sync::atomic::Ordering::Relaxed),
            1,
            "after {sent} requests"
        );
        let mut ws = connect(&handle).await;
        assert!(matches!(ask(&mut ws, good.clone()).await, Message::Binary(_)));
    });
    handle.shutdown().unwrap();
}

#[test]
fn concurrent_clients_are_batched_and_shutdown_closes_them() {
    let (run_dir, _) = trained_run();
    let handle = server(ServerConfig::default());
    let policy = ServedPolicy::load(run_dir, 0, None).unwrap();
    let request = packed(&policy.observation.example_request(64, "follow the square", 1));
    let url = format!("ws://{}", handle.addr);
    let report = loadtest::run_blocking(LoadSpec {
        sample_every: Some(Duration::from_millis(200)),
        ..LoadSpec::new(url.clone(), 4, 120, Duration::from_secs(60), request.clone())
    })
    .unwrap();
    eprintln!("{}; server: {}", report.summary(), handle.stats.summary());
    assert_eq!((report.ok, report.errors, report.failures), (120, 0, 0), "{}", report.summary());
    assert_eq!(report.action_shape, vec![policy.config.horizon, policy.config.action_dim]);
    assert!(report.percentile_ms(0.5) <= report.percentile_ms(0.99));
    let stats = &handle.stats;
    let batches = stats.batches.load(std::sync::atomic::Ordering::Relaxed);
    assert!(batches < 120, "4 clients in {batches} forward passes for 120 requests: never batched");
    // The memory was sampled from /metrics, whose counters agree with the clients'.
    assert!(report.memory.len() >= 2 && report.memory.iter().all(|m| m.1 > 1e6), "{:?}", report.memory);
    let text = runtime().block_on(loadtest::http_get(&url, "/metrics", None)).unwrap();
    let metric = |name: &str| scrape(&text, name).unwrap_or_else(|| panic!("no {name} in:\n{text}"));
    assert_eq!(metric("gaussvla_requests_total"), 120.0);
    assert_eq!(metric("gaussvla_request_errors_total"), 0.0);
    assert_eq!(metric("gaussvla_batches_total"), batches as f64);
    assert_eq!(metric("gaussvla_batch_size_count"), batches as f64);
    assert_eq!(metric("gaussvla_batch_size_sum"), 120.0);
    assert_eq!(metric("gaussvla_request_duration_seconds_count"), 120.0);
    assert_eq!(metric("gaussvla_connections_total"), 4.0);
    assert!(metric("gaussvla_prompt_cache_bytes") > 0.0);
    let windows = report.windows(1.0);
    assert_eq!(windows.iter().map(|w| w.replies).sum::<usize>(), 120);
    assert!(windows.iter().all(|w| w.p50_ms <= w.p99_ms));

    // Shutdown with clients connected: each gets close 1001, and the server stops promptly.
    runtime().block_on(async {
        let mut a = connect(&handle).await;
        let mut b = connect(&handle).await;
        assert!(matches!(ask(&mut a, request.clone()).await, Message::Binary(_)));
        let stopper = handle.stopper();
        let start = Instant::now();
        stopper.send(true).unwrap();
        for ws in [&mut a, &mut b] {
            match tokio::time::timeout(Duration::from_secs(5), ws.next()).await.unwrap() {
                Some(Ok(Message::Close(Some(frame)))) => assert_eq!(frame.code, CloseCode::Away),
                other => panic!("expected close 1001, got {other:?}"),
            }
        }
        assert!(start.elapsed() < Duration::from_secs(5));
    });
    handle.wait().unwrap();
}

/// The Python interpreter with openpi-client: `GAUSSVLA_PYTHON`, or the venv
/// `python/setup.sh --client-only` makes.
fn client_python() -> PathBuf {
    if let Some(p) = std::env::var_os("GAUSSVLA_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../python/.venv/bin/python");
    assert!(
        venv.exists(),
        "openpi-client is needed for this test: run `python/setup.sh --client-only` (or set GAUSSVLA_PYTHON)"
    );
    venv
}

#[test]
fn openpi_client_from_pypi_drives_the_server() {
    let (run_dir, _) = trained_run();
    let handle = server(ServerConfig { api_key: Some("openpi-key".into()), ..Default::default() });
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../python/tests/openpi_client_check.py");
    let out = Command::new(client_python())
        .arg(&script)
        .args(["--port", &handle.addr.port().to_string(), "--image-size", "64", "--api-key", "openpi-key"])
        .output()
        .expect("running the openpi-client check");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "openpi-client check failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // The two keyless handshakes the script tried were refused and counted.
    assert_eq!(handle.stats.unauthorized.load(std::sync::atomic::Ordering::Relaxed), 2);
    handle.shutdown().unwrap();

    // The first reply equals in-process inference on the same observation and seed.
    let line: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    let served: Vec<f32> = line["actions"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|r| r.as_array().unwrap().clone())
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    let size = 64usize;
    let mut entries = vec![(PROMPT_KEY.to_string(), Value::from("follow the square"))];
    let data = (0..size * size * 3)
        .map(|i| ((i / 3 % size) * 7 + (i / 3 / size) * 13 + (i % 3) * 51) % 256)
        .map(|v| v as u8)
        .collect();
    let img = NdArray { dtype: Dtype::U8, shape: vec![size, size, 3], data }.to_value();
    let depth: Vec<f32> =
        (0..size * size).map(|i| (0.5 + 0.01 * ((i % size + i / size) % 50) as f64) as f32).collect();
    for (rgb, d) in generate::CAMERAS.iter().zip(generate::DEPTHS) {
        entries.push((rgb.to_string(), img.clone()));
        entries.push((d.to_string(), NdArray::from_f32(&[size, size], &depth).to_value()));
    }
    let request = Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect());
    let mut policy = ServedPolicy::load(run_dir, SEED, None).unwrap();
    let prepared = policy.observation.prepare(&request).unwrap();
    let input =
        gaussvla_serve::runtime::InferInput::of(vec![std::sync::Arc::new(prepared.frame.clone())], prepared);
    let expected = policy.infer(&[&input]).unwrap().remove(0);
    assert_eq!(served.len(), expected.len());
    for (a, b) in served.iter().zip(&expected) {
        assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "served {served:?}\nexpected {expected:?}");
    }
}

#[test]
fn each_connection_keeps_its_last_t_obs_frames() {
    let (run_dir, cfg) = train_run("tobs2", "t_obs = 2", "");
    let policy = ServedPolicy::load(&run_dir, SEED, None).unwrap();
    assert_eq!(policy.config.t_obs, 2);
    let handle = start(
        policy,
        "127.0.0.1:0".parse().unwrap(),
        ServerConfig { log_connections: false, ..Default::default() },
    )
    .unwrap();
    let requests: Vec<Value> = [2, 3].map(|t| dataset_request(&cfg.data.root, t, generate::TASK)).into();
    let served: Vec<Vec<f32>> = runtime().block_on(async {
        let mut ws = connect(&handle).await;
        let mut out = Vec::new();
        for r in &requests {
            let Message::Binary(reply) = ask(&mut ws, packed(r)).await else { panic!("expected actions") };
            out.push(actions_of(&reply));
        }
        out
    });
    handle.shutdown().unwrap();
    // The first request is seen as [f2, f2] (the first frame repeated, as training windows
    // start), the second as [f2, f3]; the same noise sequence from the same seed.
    let mut policy = ServedPolicy::load(&run_dir, SEED, None).unwrap();
    let prepared: Vec<_> = requests.iter().map(|r| policy.observation.prepare(r).unwrap()).collect();
    let frame = |i: usize| std::sync::Arc::new(prepared[i].frame.clone());
    for (k, window) in [[0, 0], [0, 1]].iter().enumerate() {
        let frames = window.iter().map(|&i| frame(i)).collect();
        let input = gaussvla_serve::runtime::InferInput::of(frames, prepared[window[1]].clone());
        let expected = policy.infer(&[&input]).unwrap().remove(0);
        for (a, b) in served[k].iter().zip(&expected) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "request {k}: {:?} vs {expected:?}", served[k]);
        }
    }
    assert_ne!(served[0], served[1]);
}

/// A copy of the trained checkpoint whose velocity head is poisoned with finite but huge
/// weights, so that the policy's actions overflow.
fn poisoned_checkpoint() -> PathBuf {
    let src = resolve_checkpoint(&trained_run().0).unwrap();
    let dst = std::env::temp_dir().join(format!("gaussvla-serve-poisoned-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dst);
    std::fs::create_dir_all(&dst).unwrap();
    for entry in std::fs::read_dir(&src).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), dst.join(entry.file_name())).unwrap();
    }
    let weights_path = dst.join("model.safetensors");
    let mut weights = candle_core::safetensors::load(&weights_path, &Device::Cpu).unwrap();
    let head = weights.get_mut("velocity_head.weight").expect("the velocity head's weight");
    *head = (head.ones_like().unwrap() * 1e38).unwrap();
    candle_core::safetensors::save(&weights, &weights_path).unwrap();
    dst
}

#[test]
fn nonfinite_actions_are_never_sent() {
    let (_, cfg) = trained_run();
    let policy = ServedPolicy::load(&poisoned_checkpoint(), SEED, None).unwrap();
    let handle = start(
        policy,
        "127.0.0.1:0".parse().unwrap(),
        ServerConfig { log_connections: false, ..Default::default() },
    )
    .unwrap();
    let good = packed(&dataset_request(&cfg.data.root, 3, generate::TASK));
    runtime().block_on(async {
        let mut ws = connect(&handle).await;
        for _ in 0..2 {
            ask_error(&mut ws, good.clone(), "refused: the policy produced a non-finite action").await;
        }
        let text = loadtest::http_get(&format!("ws://{}", handle.addr), "/metrics", None).await.unwrap();
        assert_eq!(scrape(&text, "gaussvla_nonfinite_actions_refused_total"), Some(2.0), "{text}");
        assert_eq!(scrape(&text, "gaussvla_request_errors_total"), Some(2.0), "{text}");
    });
    handle.shutdown().unwrap();
}

#[test]
fn the_api_key_guards_the_websocket_and_metrics() {
    let handle = server(ServerConfig { api_key: Some("s3cret".into()), ..Default::default() });
    let url = format!("ws://{}", handle.addr);
    let http = |request: String| {
        let mut s = std::net::TcpStream::connect(handle.addr).unwrap();
        s.write_all(request.as_bytes()).unwrap();
        let mut reply = String::new();
        s.read_to_string(&mut reply).unwrap();
        reply
    };
    let upgrade = |auth: &str| {
        http(format!(
            "GET / HTTP/1.1\r\nHost: x\r\n{auth}Upgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ))
    };
    for auth in [
        "",
        "Authorization: Api-Key wrong\r\n",
        "Authorization: Bearer s3cret\r\n",
        "Authorization: Api-Key s3cret0\r\n",
    ] {
        let reply = upgrade(auth);
        assert!(reply.starts_with("HTTP/1.1 401 Unauthorized"), "{auth}: {reply}");
        assert!(reply.contains("WWW-Authenticate: Api-Key") && reply.contains("api_key"), "{reply}");
    }
    // /healthz stays open for load balancers; /metrics needs the key.
    assert!(http("GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n".into()).starts_with("HTTP/1.1 200 OK"));
    assert!(http("GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n".into()).starts_with("HTTP/1.1 401"));
    runtime().block_on(async {
        let text = loadtest::http_get(&url, "/metrics", Some("s3cret")).await.unwrap();
        assert_eq!(scrape(&text, "gaussvla_unauthorized_total"), Some(5.0), "{text}");
        assert_eq!(scrape(&text, "gaussvla_connections_total"), Some(0.0), "{text}");
        // With the key (any case of the scheme), the websocket opens and answers.
        let mut request =
            tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(url.as_str())
                .unwrap();
        request.headers_mut().insert("Authorization", "api-key s3cret".parse().unwrap());
        let (mut ws, _) = tokio_tungstenite::connect_async(request).await.unwrap();
        assert!(matches!(ws.next().await, Some(Ok(Message::Binary(_)))));
    });
    handle.shutdown().unwrap();
}

/// A masked client frame (RFC 6455 §5.2) of `opcode` with a payload under 126 bytes.
fn client_frame(opcode: u8, payload: &[u8]) -> Vec<u8> {
    let mask = [0x37, 0xfa, 0x21, 0x3d];
    let mut frame = vec![0x80 | opcode, 0x80 | payload.len() as u8];
    frame.extend_from_slice(&mask);
    frame.extend(payload.iter().enumerate().map(|(i, b)| b ^ mask[i % 4]));
    frame
}

/// The close code of the close frame the server answers `frame` with, on a fresh connection.
fn close_reply(handle: &ServerHandle, frame: Vec<u8>) -> Option<u16> {
    runtime().block_on(async {
        let ws = connect(handle).await;
        let mut raw = ws.into_inner();
        tokio::io::AsyncWriteExt::write_all(&mut raw, &frame).await.unwrap();
        let mut reply = Vec::new();
        let _ = tokio::time::timeout(
            Duration::from_secs(5),
            tokio::io::AsyncReadExt::read_to_end(&mut raw, &mut reply),
        )
        .await;
        // An unmasked server close frame: 0x88, length, then the code.
        match reply.as_slice() {
            [0x88, len, hi, lo, ..] if *len >= 2 => Some(u16::from_be_bytes([*hi, *lo])),
            _ => None,
        }
    })
}

#[test]
fn close_frames_and_invalid_text_get_their_close_codes() {
    let handle = server(ServerConfig::default());
    // A close with a code that may not be sent (999) is answered with 1002, a normal one echoed.
    assert_eq!(close_reply(&handle, client_frame(0x8, &999u16.to_be_bytes())), Some(1002));
    assert_eq!(close_reply(&handle, client_frame(0x8, &1000u16.to_be_bytes())), Some(1000));
    // A text frame that is not UTF-8 closes with 1007 (invalid frame payload data).
    assert_eq!(close_reply(&handle, client_frame(0x1, &[b'o', 0xff, 0xfe])), Some(1007));
    // The server still serves.
    let (_, cfg) = trained_run();
    let good = packed(&dataset_request(&cfg.data.root, 1, generate::TASK));
    runtime().block_on(async {
        let mut ws = connect(&handle).await;
        assert!(matches!(ask(&mut ws, good).await, Message::Binary(_)));
    });
    handle.shutdown().unwrap();
}

#[test]
fn robot_client_drives_a_fake_lerobot_robot() {
    // python/tests/robot_check.py: a fake LeRobot robot at 15 Hz through the real client, with a
    // stalled server, a dropped connection, refused requests and Ctrl-C injected.
    let handle = server(ServerConfig { api_key: Some("robot-key".into()), ..Default::default() });
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../python/tests/robot_check.py");
    let out = Command::new(client_python())
        .arg(&script)
        .args(["--port", &handle.addr.port().to_string(), "--api-key", "robot-key"])
        .output()
        .expect("running the robot check");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "robot check failed:\n{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    eprintln!("robot check: {report}");
    assert!(report["faults"]["server_disconnects"].as_u64().unwrap() >= 1);
    handle.shutdown().unwrap();
}

#[test]
fn latest_names_a_checkpoint_of_its_own_run_only() {
    let (run, _) = trained_run();
    let dir = std::env::temp_dir().join(format!("gaussvla-serve-latest-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let elsewhere = resolve_checkpoint(run).unwrap();
    for name in [elsewhere.display().to_string(), "../other/step-0000001".into(), "".into(), "a/b".into()] {
        std::fs::write(dir.join("latest"), &name).unwrap();
        let e = resolve_checkpoint(&dir).unwrap_err().to_string();
        assert!(e.contains("is not the name of a checkpoint directory under checkpoints/"), "{name}: {e}");
    }
}

#[test]
fn an_overlong_default_prompt_is_blamed_on_itself() {
    let (run, _) = trained_run();
    let e = ServedPolicy::load(run, 0, Some("x".repeat(5000))).err().unwrap().to_string();
    assert!(e.starts_with("the default prompt: ") && !e.contains("train_config.toml"), "{e}");
}
