//! Serving a run trained on the frozen encoders: the server runs SigLIP, Depth-Anything-V2 (for
//! the camera without a depth sensor) and CLIP on each request, sees exactly the features
//! training read from its cache, and answers with actions. Tiny parity-fixture encoders.

use std::path::Path;

use futures_util::{SinkExt, StreamExt};
use gaussvla_data::feature_cache::FeatureCache;
use gaussvla_data::generate::{self, GenerateSpec};
use gaussvla_encoders::EncoderSpec;
use gaussvla_serve::ndarray::{field, Dtype, NdArray};
use gaussvla_serve::observation::PROMPT_KEY;
use gaussvla_serve::server::decode_request;
use gaussvla_serve::{start, ServedPolicy, ServerConfig};
use gaussvla_train::config::TrainConfig;
use gaussvla_train::run::{open_source, run, RunOptions};

#[path = "../../train/tests/support/tiny_encoders.rs"]
mod tiny_encoders;
use rmpv::Value;
use tiny_encoders::config;
use tokio_tungstenite::tungstenite::Message;

fn train(dir: &Path) -> TrainConfig {
    let cfg = config(dir, "depth-anything-v2-metric-hf");
    run(&cfg, &RunOptions { quiet: true, ..Default::default() }).unwrap();
    cfg
}

fn ndarray_image(bytes: &[u8]) -> Value {
    let rgb = image::load_from_memory(bytes).unwrap().into_rgb8();
    NdArray {
        dtype: Dtype::U8,
        shape: vec![rgb.height() as usize, rgb.width() as usize, 3],
        data: rgb.into_raw(),
    }
    .to_value()
}

#[test]
fn the_server_runs_the_frozen_encoders_as_training_did() {
    let dir = std::env::temp_dir().join(format!("gaussvla-serve-encoders-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let spec = GenerateSpec { episodes: 4, frames: 5, image_size: 40, seed: 4, ..Default::default() };
    generate::write_dataset(&dir.join("dataset"), &spec).unwrap();
    let cfg = train(&dir);

    let mut policy = ServedPolicy::load(&dir.join("run"), 1, None).unwrap();
    let keys: Vec<String> = policy.observation.expected_keys().iter().map(|k| k.key.clone()).collect();
    assert_eq!(
        keys,
        ["observation.images.top", "observation.images.top_depth", "observation.images.side", PROMPT_KEY],
        "images of any size, sensor depth only for the camera that has a sensor"
    );

    // Frame t as a client sends it: stored images (the side camera upside-down) and 16-bit mm.
    let ds = gaussvla_data::LeRobotDataset::open(&dir.join("dataset")).unwrap();
    let t = 7;
    let depth = image::load_from_memory(&ds.read_image_bytes("observation.images.top_depth").unwrap()[t])
        .unwrap()
        .into_luma16();
    let depth_value = NdArray {
        dtype: Dtype::U16,
        shape: vec![depth.height() as usize, depth.width() as usize],
        data: depth.as_raw().iter().flat_map(|v| v.to_le_bytes()).collect(),
    }
    .to_value();
    let model_cfg = cfg.model_config().unwrap();
    let source = open_source(&cfg, &model_cfg, &RunOptions { quiet: true, ..Default::default() }).unwrap();
    let sample = source.sample(t).unwrap();
    let task = source
        .task_texts
        .iter()
        .find(|text| policy.observation.language(text).unwrap().as_slice() == sample.language.as_slice());
    let prompt = task.expect("the sample's instruction is one of the tasks, embedded by CLIP").clone();
    let request = Value::Map(vec![
        (Value::from(PROMPT_KEY), Value::from(prompt.as_str())),
        (
            Value::from("observation.images.top"),
            ndarray_image(&ds.read_image_bytes("observation.images.top").unwrap()[t]),
        ),
        (Value::from("observation.images.top_depth"), depth_value),
        (
            Value::from("observation.images.side"),
            ndarray_image(&ds.read_image_bytes("observation.images.side").unwrap()[t]),
        ),
    ]);

    // The server's features are the training cache's (f16 rounding aside).
    let prepared = policy.observation.prepare(&request).unwrap();
    let episodes = source.episodes().to_vec();
    let episode = episodes.iter().find(|e| (e.from..e.to).contains(&t)).unwrap();
    let cache = FeatureCache::open(&cfg.train.feature_cache, &episodes, 2, 16, 32, 16).unwrap();
    let (semantic, depth) = cache.frame(episode.index, t - episode.from).unwrap();
    let worst = prepared
        .frame
        .semantic
        .iter()
        .zip(&semantic)
        .map(|(a, b)| (a - b).abs() / b.abs().max(1.0))
        .fold(0f32, f32::max);
    assert!(worst < 2e-3, "semantic features differ from the cache by {worst}");
    assert_eq!(prepared.frame.depth, depth);
    assert_eq!(prepared.intrinsics, sample.intrinsics);

    // One request through the websocket server.
    let input = gaussvla_serve::runtime::InferInput::of(
        vec![std::sync::Arc::new(prepared.frame.clone())],
        prepared.clone(),
    );
    assert_eq!(policy.infer(&[&input]).unwrap()[0].len(), model_cfg.horizon * model_cfg.action_dim);
    let handle = start(
        policy,
        "127.0.0.1:0".parse().unwrap(),
        ServerConfig { log_connections: false, ..Default::default() },
    )
    .unwrap();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let actions = rt.block_on(async {
        let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{}", handle.addr)).await.unwrap();
        let _metadata = ws.next().await.unwrap().unwrap();
        let mut bytes = Vec::new();
        rmpv::encode::write_value(&mut bytes, &request).unwrap();
        ws.send(Message::binary(bytes)).await.unwrap();
        let Some(Ok(Message::Binary(reply))) = ws.next().await else { panic!("no binary reply") };
        let Value::Map(m) = decode_request(&reply).unwrap() else { panic!("reply is not a map") };
        NdArray::from_value(field(&m, "actions").unwrap()).unwrap().unwrap()
    });
    assert_eq!(actions.shape, vec![model_cfg.horizon, model_cfg.action_dim]);
    assert!(actions.to_f32().iter().all(|v| v.is_finite()));
    handle.shutdown().unwrap();

    // Encoders that are not where the run says: the error names the path.
    let moved = EncoderSpec { semantic: "/moved/siglip".into(), ..cfg.encoders.clone().unwrap() };
    let err = ServedPolicy::load_with(&dir.join("run"), 1, None, Some(moved)).err().unwrap().to_string();
    assert!(err.contains("/moved/siglip"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
