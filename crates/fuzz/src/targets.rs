//! The code that reads what users and networks hand us, one target each:
//!
//! | target | code under test | input |
//! |---|---|---|
//! | `request` | the server's msgpack decoder (`gaussvla_serve::msgpack`) | a websocket frame |
//! | `observation` | decoder + observation parser (`ObservationSpec::prepare`) for two specs | a frame, mutated as msgpack too |
//! | `metadata` | `LeRobotDataset::open` + every reader, on a v2.1 set | `meta/*.json[l]` of the set |
//! | `parquet` | the same on a v3.0 set | its parquet files (data, episodes, tasks) |
//! | `checkpoint` | `Checkpoint::load`, the policy built from it, `normalization.json` | the three files |
//! | `config` | `TrainConfig::from_toml` and the model config it resolves | `train.toml` |
//! | `served` | `ServedPolicy::load` of a training checkpoint, its metadata, one example request prepared | `config.json`, `train_config.toml`, `normalization.json`, `cameras.json`, `dataset.json` |
//! | `state-dict` | `DepthEncoder::load` of a PyTorch `.pth` (the pickle reader, each tensor's storage, the name mapping) | the archive's entries |

use std::path::{Path, PathBuf};

use candle_core::Device;
use gaussvla_data::camera::{CameraSpec, Flip, CAMERAS_FILE};
use gaussvla_data::generate::{self, GenerateSpec};
use gaussvla_data::normalize::{
    FeatureStats, NormMode, Normalization, Normalizer, StatsAccumulator, NORMALIZATION_FILE,
};
use gaussvla_data::source::{SampleShape, SemanticKind, DATASET_FILE};
use gaussvla_data::LeRobotDataset;
use gaussvla_model::checkpoint::{Checkpoint, CONFIG_FILE, WEIGHTS_FILE};
use gaussvla_serve::ndarray::NdArray;
use gaussvla_serve::observation::ObservationSpec;
use gaussvla_serve::runtime::ServedPolicy;
use gaussvla_serve::server::decode_request;
use gaussvla_train::config::TrainConfig;
use gaussvla_train::run::{run, RunOptions, CONFIG_COPY};
use rmpv::Value;

use crate::engine::Target;
use crate::mutate::{mutate, Rng, INTERESTING};

/// Every target, each with its files under `work` (a scratch directory; tmpfs is fastest).
pub fn all(work: &Path) -> anyhow::Result<Vec<Box<dyn Target>>> {
    std::fs::create_dir_all(work)?;
    Ok(vec![
        Box::new(Request),
        Box::new(Observation::new()),
        Box::new(Dataset::new("metadata", "v2.1", work, &["json", "jsonl"])?),
        Box::new(Dataset::new("parquet", "v3.0", work, &["parquet"])?),
        Box::new(CheckpointFiles::new(work)?),
        Box::new(Config::new(work)),
        Box::new(ServedCheckpoint::new(work)?),
        Box::new(StateDict::new(work)?),
    ])
}

fn packed(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("encoding into memory");
    out
}

/// Inputs of several files: a count, then each file as a 4-byte length and its bytes.
fn bundle(files: &[Vec<u8>]) -> Vec<u8> {
    let mut out = vec![files.len() as u8];
    for f in files {
        out.extend_from_slice(&(f.len() as u32).to_le_bytes());
        out.extend_from_slice(f);
    }
    out
}

/// The files of a [`bundle`] (a cut-short one gives what is there, the rest empty).
fn unbundle(input: &[u8], count: usize) -> Vec<&[u8]> {
    let mut files = Vec::with_capacity(count);
    let mut rest = input.get(1..).unwrap_or_default();
    for _ in 0..count {
        let len = rest.get(..4).map_or(0, |b| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize);
        rest = rest.get(4..).unwrap_or_default();
        let (file, tail) = rest.split_at(len.min(rest.len()));
        files.push(file);
        rest = tail;
    }
    files
}

/// Writes the files of a [`bundle`] into `dir` under `names`.
fn write_bundle(dir: &Path, names: &[&str], input: &[u8]) -> Result<(), String> {
    for (name, bytes) in names.iter().zip(unbundle(input, names.len())) {
        std::fs::write(dir.join(name), bytes).map_err(|e| e.to_string())?;
    }
    Ok(())
}

/// A structure-aware mutation of a bundle: one of its files mutated as bytes, the `favoured`
/// one (if any) half the time, else one at random.
fn mutate_bundle(input: &[u8], count: usize, favoured: Option<usize>, rng: &mut Rng) -> Vec<u8> {
    let mut files: Vec<Vec<u8>> = unbundle(input, count).into_iter().map(<[u8]>::to_vec).collect();
    let i = match favoured {
        Some(f) if rng.below(2) == 0 => f,
        _ => rng.below(count),
    };
    let other = files[rng.below(count)].clone();
    files[i] = mutate(&files[i], &other, rng);
    bundle(&files)
}

/// The server's decoder alone.
struct Request;

impl Target for Request {
    fn name(&self) -> &'static str {
        "request"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        let spec = observation_specs().remove(0);
        vec![
            packed(&spec.example_request(16, "pick up the cube", 1)),
            packed(&Value::Map(vec![(Value::from("k"), Value::Array(vec![Value::Nil; 40]))])),
            packed(&Value::Map(vec![(Value::Binary(b"ext".to_vec()), Value::Ext(3, vec![1, 2, 3]))])),
            vec![0xdf, 0xff, 0xff, 0xff, 0xff],
        ]
    }

    fn run(&self, input: &[u8]) -> Result<(), String> {
        decode_request(input).map(|_| ())
    }
}

/// Two observation specs: RGB + 16-bit depth with a flip and a field of view; and precomputed
/// features + float depth + per-request intrinsics.
fn observation_specs() -> Vec<ObservationSpec> {
    let shape = SampleShape {
        t_obs: 1,
        num_cameras: 2,
        image_size: 16,
        patch_size: 4,
        d_sem: 8,
        d_lang: 16,
        horizon: 4,
        action_dim: 3,
        needs_depth: true,
        proprio_dim: 0,
        needs_extrinsics: false,
    };
    let camera = |image: &str, depth: &str| CameraSpec {
        image: image.into(),
        flip: Flip::None,
        semantic: None,
        depth: Some(depth.into()),
        depth_scale: 0.001,
        fovy_deg: Some(60.0),
        intrinsics: None,
        intrinsics_feature: None,
        pose: None,
        pose_feature: None,
    };
    let pixels = vec![
        camera("top", "top_depth"),
        CameraSpec { flip: Flip::Rotate180, ..camera("side", "side_depth") },
    ];
    let features: Vec<CameraSpec> = ["a", "b"]
        .iter()
        .map(|c| CameraSpec {
            semantic: Some(format!("{c}_features")),
            fovy_deg: None,
            intrinsics_feature: Some(format!("{c}_k")),
            depth_scale: 1.0,
            ..camera(c, &format!("{c}_depth"))
        })
        .collect();
    // World-frame Gaussians: one camera's pose from each request, the other's fixed.
    let posed = vec![
        CameraSpec { pose_feature: Some("top_pose".into()), ..pixels[0].clone() },
        CameraSpec {
            pose: Some([
                [1.0, 0.0, 0.0, 0.5],
                [0.0, -1.0, 0.0, 0.0],
                [0.0, 0.0, -1.0, 1.0],
                [0.0, 0.0, 0.0, 1.0],
            ]),
            ..pixels[1].clone()
        },
    ];
    let world = SampleShape { needs_extrinsics: true, ..shape };
    vec![
        ObservationSpec::new(posed, world, SemanticKind::Pixels, None, None).expect("a valid spec"),
        ObservationSpec::new(pixels, shape, SemanticKind::Pixels, None, None).expect("a valid spec"),
        ObservationSpec::new(features, shape, SemanticKind::Features, Some("default".into()), None)
            .expect("a valid spec"),
    ]
}

/// Decoder and observation parser.
struct Observation {
    specs: Vec<ObservationSpec>,
}

impl Observation {
    fn new() -> Self {
        Self { specs: observation_specs() }
    }
}

/// Names and values a request's fields are mutated to.
const DTYPES: [&str; 9] = ["|u1", "<u2", "<f4", "<f8", "|b1", "<i4", "<i8", ">f4", "<c8"];

fn random_value(rng: &mut Rng, keys: &[String]) -> Value {
    match rng.below(9) {
        0 => Value::from(*rng.pick(&INTERESTING)),
        1 => Value::from((rng.next_u64() as i64 >> rng.below(64)).wrapping_neg()),
        2 => Value::F64(*rng.pick(&[0.0, -1.0, 1e38, f64::NAN, f64::INFINITY, -0.0, 1e-40, 1e300])),
        3 => Value::from(rng.pick(keys).as_str()),
        4 => Value::from(*rng.pick(&DTYPES)),
        5 => Value::Nil,
        6 => Value::Binary((0..rng.below(64)).map(|_| rng.byte()).collect()),
        7 => Value::Array((0..rng.below(4)).map(|_| Value::from(rng.below(70))).collect()),
        _ => {
            // An array whose header and data may or may not agree.
            let dtype = *rng.pick(&DTYPES);
            let shape: Vec<usize> =
                (0..rng.below(4)).map(|_| *rng.pick(&[0, 1, 3, 4, 16, 17, 64, 5000])).collect();
            let item = match dtype {
                "|u1" | "|b1" => 1,
                "<u2" => 2,
                "<f4" | "<i4" | ">f4" => 4,
                _ => 8,
            };
            let n = shape.iter().product::<usize>().min(1 << 16) * item;
            let n = if rng.chance(4) { rng.below(n + 8) } else { n };
            let data: Vec<u8> = (0..n).map(|_| if rng.chance(2) { 0 } else { rng.byte() }).collect();
            let Value::Map(mut entries) =
                NdArray { dtype: gaussvla_serve::ndarray::Dtype::U8, shape, data }.to_value()
            else {
                unreachable!("an ndarray packs as a map")
            };
            for (k, v) in entries.iter_mut() {
                if matches!(k, Value::Binary(b) if b == b"dtype") {
                    *v = Value::from(dtype);
                }
            }
            Value::Map(entries)
        }
    }
}

/// Replaces, removes or duplicates one node of a msgpack tree.
fn mutate_value(v: &mut Value, rng: &mut Rng, keys: &[String], depth: usize) {
    match v {
        Value::Map(entries) if !entries.is_empty() && (depth < 3 && !rng.chance(4)) => match rng.below(6) {
            0 => {
                let i = rng.below(entries.len());
                entries.remove(i);
            }
            1 => {
                let i = rng.below(entries.len());
                let e = entries[i].clone();
                entries.push(e);
            }
            2 => entries.push((Value::from(rng.pick(keys).as_str()), random_value(rng, keys))),
            _ => {
                let i = rng.below(entries.len());
                mutate_value(&mut entries[i].1, rng, keys, depth + 1)
            }
        },
        Value::Array(items) if !items.is_empty() && !rng.chance(3) => {
            let i = rng.below(items.len());
            mutate_value(&mut items[i], rng, keys, depth + 1)
        }
        Value::Binary(b) if !b.is_empty() && rng.chance(2) => {
            let n = 1 + rng.below(8);
            for _ in 0..n {
                let i = rng.below(b.len());
                let random = rng.byte();
                b[i] = *rng.pick(&[0, 0xff, 0x7f, 0x80, random]);
            }
        }
        other => *other = random_value(rng, keys),
    }
}

impl Target for Observation {
    fn name(&self) -> &'static str {
        "observation"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        let mut seeds = Vec::new();
        for (i, spec) in self.specs.iter().enumerate() {
            for size in [16, 5, 33] {
                seeds.push(
                    [i as u8].into_iter().chain(packed(&spec.example_request(size, "stack", 3))).collect(),
                );
            }
        }
        seeds
    }

    fn run(&self, input: &[u8]) -> Result<(), String> {
        let (which, frame) = input.split_first().ok_or("empty input")?;
        let spec = &self.specs[*which as usize % self.specs.len()];
        let request = decode_request(frame)?;
        let prepared = spec.prepare(&request)?;
        let s = &spec.shape;
        let per_camera = match spec.semantic {
            SemanticKind::Pixels => 3 * s.image_size * s.image_size,
            SemanticKind::Features => s.num_patches() * s.d_sem,
        };
        // What a prepared request promises the model: sizes and finite values.
        let ok = prepared.frame.semantic.len() == s.num_cameras * per_camera
            && prepared.frame.depth.len() == s.num_cameras * s.num_patches()
            && prepared.intrinsics.len() == 9 * s.num_cameras
            && prepared.language.len() == s.d_lang;
        assert!(ok, "a prepared observation of the wrong size");
        let finite = |v: &[f32]| v.iter().all(|x| x.is_finite());
        assert!(
            finite(&prepared.frame.semantic) && finite(&prepared.frame.depth) && finite(&prepared.intrinsics),
            "a prepared observation with a non-finite value"
        );
        Ok(())
    }

    fn mutate(&self, input: &[u8], rng: &mut Rng) -> Option<Vec<u8>> {
        let (which, frame) = input.split_first()?;
        let mut value = decode_request(frame).ok()?;
        let spec = &self.specs[*which as usize % self.specs.len()];
        let mut keys: Vec<String> = spec.expected_keys().into_iter().map(|k| k.key).collect();
        keys.extend(["__ndarray__", "data", "dtype", "shape", "__npgeneric__"].map(String::from));
        for _ in 0..1 + rng.below(3) {
            mutate_value(&mut value, rng, &keys, 0);
        }
        Some([*which].into_iter().chain(packed(&value)).collect())
    }

    fn max_len(&self) -> usize {
        4 << 20
    }
}

/// A LeRobot dataset written once; each input replaces one of its files in a working copy,
/// then every reader runs over the copy.
struct Dataset {
    name: &'static str,
    /// The pristine set, and the copy inputs are written into.
    pristine: PathBuf,
    work: PathBuf,
    /// Files (relative) an input may replace.
    files: Vec<PathBuf>,
}

fn files_under(root: &Path, exts: &[&str], out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(root)? {
        let path = entry?.path();
        if path.is_dir() {
            files_under(&path, exts, out)?;
        } else if path.extension().and_then(|e| e.to_str()).is_some_and(|e| exts.contains(&e)) {
            out.push(path);
        }
    }
    Ok(())
}

impl Dataset {
    fn new(name: &'static str, version: &str, work: &Path, exts: &[&str]) -> anyhow::Result<Self> {
        let pristine = work.join(format!("{name}-pristine"));
        let copy = work.join(format!("{name}-work"));
        let _ = std::fs::remove_dir_all(&pristine);
        let _ = std::fs::remove_dir_all(&copy);
        let spec = GenerateSpec {
            episodes: 3,
            frames: 4,
            image_size: 8,
            version: version.into(),
            ..Default::default()
        };
        generate::write_dataset(&pristine, &spec)?;
        gaussvla_data::files::copy_tree(&pristine, &copy)?;
        let mut files = Vec::new();
        files_under(&pristine, exts, &mut files)?;
        files.sort();
        let files = files
            .into_iter()
            .map(|f| f.strip_prefix(&pristine).expect("under the root").to_path_buf())
            .collect();
        Ok(Self { name, pristine, work: copy, files })
    }

    /// Every reader over the working copy.
    fn read_all(&self) -> Result<(), String> {
        let ds = LeRobotDataset::open(&self.work).map_err(|e| e.to_string())?;
        for (name, f) in &ds.info.features {
            if f.is_visual() {
                let images = ds.read_image_bytes(name).map_err(|e| e.to_string())?;
                assert_eq!(images.len(), ds.info.total_frames, "image rows of `{name}`");
            } else if f.dtype.starts_with("float") {
                let values = ds.read_feature(name).map_err(|e| e.to_string())?;
                assert_eq!(values.len(), ds.info.total_frames * f.width(), "values of `{name}`");
            }
        }
        ds.read_task_index().map_err(|e| e.to_string())?;
        let stats_path = self.work.join("meta/stats.json");
        if let Ok(text) = std::fs::read_to_string(&stats_path) {
            let json: serde_json::Value = serde_json::from_str(&text).map_err(|e| e.to_string())?;
            let stats =
                FeatureStats::from_lerobot(&json, "action", "meta/stats.json").map_err(|e| e.to_string())?;
            for mode in [NormMode::MeanStd, NormMode::MinMax, NormMode::Quantiles] {
                if let Ok(n) = Normalizer::new(mode, &stats) {
                    let mut v = vec![0.5f32; n.dim()];
                    n.normalize(&mut v);
                    n.unnormalize(&mut v);
                }
            }
        }
        Ok(())
    }
}

impl Target for Dataset {
    fn name(&self) -> &'static str {
        self.name
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        self.files
            .iter()
            .enumerate()
            .map(|(i, f)| {
                let bytes = std::fs::read(self.pristine.join(f)).expect("the pristine dataset");
                [i as u8].into_iter().chain(bytes).collect()
            })
            .collect()
    }

    fn run(&self, input: &[u8]) -> Result<(), String> {
        let (which, bytes) = input.split_first().ok_or("empty input")?;
        let file = &self.files[*which as usize % self.files.len()];
        // Put back the pristine file however the readers end (a panic included), so that the
        // next input starts from the intact set.
        struct Restore<'a>(&'a Path, PathBuf);
        impl Drop for Restore<'_> {
            fn drop(&mut self) {
                let _ = std::fs::copy(self.0, &self.1);
            }
        }
        let path = self.work.join(file);
        let _restore = Restore(&self.pristine.join(file), path.clone());
        std::fs::write(&path, bytes).map_err(|e| e.to_string())?;
        self.read_all()
    }

    fn mutate(&self, input: &[u8], rng: &mut Rng) -> Option<Vec<u8>> {
        // The same bytes as another file of the set (a parquet file where JSON belongs, …).
        let (_, bytes) = input.split_first()?;
        Some([rng.byte()].into_iter().chain(bytes.iter().copied()).collect())
    }
}

/// A tiny checkpoint: config.json, model.safetensors, normalization.json.
struct CheckpointFiles {
    work: PathBuf,
    seed: Vec<u8>,
}

const CHECKPOINT_FILES: [&str; 3] = [CONFIG_FILE, WEIGHTS_FILE, NORMALIZATION_FILE];

impl CheckpointFiles {
    fn new(work: &Path) -> anyhow::Result<Self> {
        let dir = work.join("checkpoint");
        let _ = std::fs::remove_dir_all(&dir);
        let mut cfg = gaussvla_model::GaussVlaConfig::preset("tiny")?;
        for set in [
            "d_model=8",
            "d_inner=16",
            "d_gst=8",
            "d_cot=8",
            "d_sem=8",
            "image_size=28",
            "mamba_layers=1",
            "decoder_layers=1",
            "gst_heads=2",
            "cot_heads=2",
            "decoder_heads=2",
        ] {
            cfg.set_unchecked(set)?;
        }
        cfg.validate()?;
        let weights = gaussvla_model::init::initial_weights(&cfg, 0, &Device::Cpu)?;
        gaussvla_model::checkpoint::save(&dir, &cfg, &weights, candle_core::DType::F32)?;
        let mut stats = StatsAccumulator::new(cfg.action_dim);
        stats.push(&vec![0.5; cfg.action_dim]);
        stats.push(&vec![-0.5; cfg.action_dim]);
        let mut norm = Normalization::new();
        norm.insert("action", NormMode::MeanStd, stats.finish())?;
        norm.save(&dir.join(NORMALIZATION_FILE))?;
        let files: Vec<Vec<u8>> =
            CHECKPOINT_FILES.iter().map(|f| std::fs::read(dir.join(f))).collect::<Result<_, _>>()?;
        Ok(Self { work: dir, seed: bundle(&files) })
    }
}

impl Target for CheckpointFiles {
    fn name(&self) -> &'static str {
        "checkpoint"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        vec![self.seed.clone()]
    }

    fn run(&self, input: &[u8]) -> Result<(), String> {
        write_bundle(&self.work, &CHECKPOINT_FILES, input)?;
        let ckpt = Checkpoint::load(&self.work, &Device::Cpu).map_err(|e| e.to_string())?;
        ckpt.policy(&Device::Cpu).map_err(|e| e.to_string())?;
        let norm = Normalization::load(&self.work.join(NORMALIZATION_FILE)).map_err(|e| e.to_string())?;
        let n = norm.normalizer("action").map_err(|e| e.to_string())?;
        let mut v = vec![0.25f32; n.dim()];
        n.unnormalize(&mut v);
        Ok(())
    }

    fn mutate(&self, input: &[u8], rng: &mut Rng) -> Option<Vec<u8>> {
        Some(mutate_bundle(input, CHECKPOINT_FILES.len(), None, rng))
    }

    fn max_len(&self) -> usize {
        4 << 20
    }
}

/// `train.toml`, parsed and resolved to a model config.
struct Config {
    base: PathBuf,
}

impl Config {
    fn new(work: &Path) -> Self {
        Self { base: work.join("config") }
    }
}

impl Target for Config {
    fn name(&self) -> &'static str {
        "config"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        let examples = concat!(env!("CARGO_MANIFEST_DIR"), "/../../examples");
        let mut seeds: Vec<Vec<u8>> = std::fs::read_dir(examples)
            .map(|d| {
                d.flatten()
                    .filter(|e| e.path().extension().is_some_and(|x| x == "toml"))
                    .filter_map(|e| std::fs::read(e.path()).ok())
                    .collect()
            })
            .unwrap_or_default();
        seeds.push(
            b"[model]\npreset = \"tiny\"\n[model.set]\nd_model = 64\nvisual_tokens = \"flat2d\"\n[data]\nroot = \"d\"\n\
              action = \"action\"\n[[data.cameras]]\nimage = \"i\"\nintrinsics = [[50.0, 0.0, 8.0], [0.0, 50.0, 8.0], [0.0, 0.0, 1.0]]\n\
              [train]\noutput_dir = \"o\"\nsteps = 10\nbatch_size = 2\nlr = 1e-3\n[encoders]\nsemantic = \"google/siglip\"\n\
              language = \"openai/clip\"\n"
                .to_vec(),
        );
        seeds
    }

    fn run(&self, input: &[u8]) -> Result<(), String> {
        let text = std::str::from_utf8(input).map_err(|e| e.to_string())?;
        let cfg = TrainConfig::from_toml(text, "train.toml", &self.base).map_err(|e| e.to_string())?;
        let model = cfg.model_config()?;
        gaussvla_model::init::parameter_specs(&model).map_err(|e| e.to_string())?;
        let _ = cfg.to_toml();
        Ok(())
    }

    fn max_len(&self) -> usize {
        64 << 10
    }
}

/// A checkpoint of `gaussvla train` (one step of the tiny model on a generated dataset) as the
/// server loads it: its weights stay, and an input is the five text files that say how to serve
/// them. Each run writes them, loads the policy, builds its metadata and prepares one example
/// request.
struct ServedCheckpoint {
    dir: PathBuf,
    seed: Vec<u8>,
}

const SERVED_FILES: [&str; 5] = [CONFIG_FILE, CONFIG_COPY, NORMALIZATION_FILE, CAMERAS_FILE, DATASET_FILE];

impl ServedCheckpoint {
    fn new(work: &Path) -> anyhow::Result<Self> {
        let root = work.join("served");
        let _ = std::fs::remove_dir_all(&root);
        let data = root.join("data");
        let spec = GenerateSpec { episodes: 3, frames: 4, image_size: 16, ..Default::default() };
        generate::write_dataset(&data, &spec)?;
        let example = concat!(env!("CARGO_MANIFEST_DIR"), "/../../examples/train-generated.toml");
        let mut toml = std::fs::read_to_string(example)?;
        for (from, to) in [
            ("../runs/demo-data", data.to_str().ok_or_else(|| anyhow::anyhow!("a non-UTF-8 work path"))?),
            ("../runs/demo", "run"),
            ("steps = 300", "steps = 1"),
            ("batch_size = 32", "batch_size = 2"),
            ("val_every = 100", "val_every = 1"),
            ("checkpoint_every = 100", "checkpoint_every = 1"),
        ] {
            anyhow::ensure!(toml.contains(from), "{example} no longer holds `{from}`");
            toml = toml.replace(from, to);
        }
        let cfg = TrainConfig::from_toml(&toml, "train.toml", &root).map_err(|e| anyhow::anyhow!("{e}"))?;
        let summary = run(&cfg, &RunOptions { quiet: true, ..Default::default() })
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        let dir =
            summary.checkpoint.ok_or_else(|| anyhow::anyhow!("the one-step run wrote no checkpoint"))?;
        let files: Vec<Vec<u8>> =
            SERVED_FILES.iter().map(|f| std::fs::read(dir.join(f))).collect::<Result<_, _>>()?;
        Ok(Self { dir, seed: bundle(&files) })
    }
}

impl Target for ServedCheckpoint {
    fn name(&self) -> &'static str {
        "served"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        vec![self.seed.clone()]
    }

    fn run(&self, input: &[u8]) -> Result<(), String> {
        write_bundle(&self.dir, &SERVED_FILES, input)?;
        let policy =
            ServedPolicy::load(&self.dir, 0, Some("pick up the square".into())).map_err(|e| e.to_string())?;
        let _ = policy.metadata(1 << 20);
        let request = policy.observation.example_request(16, "pick up the square", 1);
        policy.observation.prepare(&request)?;
        Ok(())
    }

    fn mutate(&self, input: &[u8], rng: &mut Rng) -> Option<Vec<u8>> {
        Some(mutate_bundle(input, SERVED_FILES.len(), None, rng))
    }

    fn max_len(&self) -> usize {
        1 << 20
    }
}

/// A Depth-Anything-V2 checkpoint in the original repository's PyTorch format (the encoders'
/// test fixture: a zip of the pickled state dict and one entry per storage), loaded with the
/// `config.json` beside it. An input is the archive's entries, in the fixture's order; each run
/// writes them as a zip of stored entries, so their checksums are always right and the readers
/// behind the zip see every mutation.
struct StateDict {
    dir: PathBuf,
    names: Vec<String>,
    seed: Vec<u8>,
}

const FIXTURE_DIR: &str =
    concat!(env!("CARGO_MANIFEST_DIR"), "/../encoders/tests/fixtures/depth-anything-v2-original");
const STATE_DICT_FILE: &str = "depth_anything_v2_tiny.pth";

impl StateDict {
    fn new(work: &Path) -> anyhow::Result<Self> {
        use std::io::Read;
        let dir = work.join("state-dict");
        std::fs::create_dir_all(&dir)?;
        let fixture = Path::new(FIXTURE_DIR);
        std::fs::copy(fixture.join("config.json"), dir.join("config.json"))?;
        let mut archive = zip::ZipArchive::new(std::fs::File::open(fixture.join(STATE_DICT_FILE))?)?;
        let (mut names, mut files) = (Vec::new(), Vec::new());
        for i in 0..archive.len() {
            let mut entry = archive.by_index(i)?;
            let mut bytes = Vec::new();
            entry.read_to_end(&mut bytes)?;
            names.push(entry.name()?.to_string());
            files.push(bytes);
        }
        anyhow::ensure!(files.len() < 256, "a bundle counts its files in one byte");
        Ok(Self { dir, names, seed: bundle(&files) })
    }
}

impl Target for StateDict {
    fn name(&self) -> &'static str {
        "state-dict"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        vec![self.seed.clone()]
    }

    fn run(&self, input: &[u8]) -> Result<(), String> {
        use std::io::Write;
        let path = self.dir.join(STATE_DICT_FILE);
        let written = (|| -> zip::result::ZipResult<()> {
            let mut zip = zip::ZipWriter::new(std::fs::File::create(&path)?);
            let stored =
                zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
            for (name, bytes) in self.names.iter().zip(unbundle(input, self.names.len())) {
                zip.start_file(name.as_str(), stored)?;
                zip.write_all(bytes)?;
            }
            zip.finish().map(|_| ())
        })();
        written.map_err(|e| format!("writing the archive: {e}"))?;
        let path = path.to_str().ok_or("a scratch path that is not UTF-8")?;
        gaussvla_encoders::DepthEncoder::load(path, candle_core::DType::F32, &Device::Cpu)
            .map(|_| ())
            .map_err(|e| e.to_string())
    }

    fn mutate(&self, input: &[u8], rng: &mut Rng) -> Option<Vec<u8>> {
        // Half the mutations go to the pickle, where the shapes, strides and storage names are.
        let pickle = self.names.iter().position(|n| n.ends_with("data.pkl"));
        Some(mutate_bundle(input, self.names.len(), pickle, rng))
    }

    fn max_len(&self) -> usize {
        4 << 20
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bundles_round_trip_and_cut_short_ones_still_split() {
        let files = vec![b"abc".to_vec(), Vec::new(), vec![7; 300]];
        let b = bundle(&files);
        assert_eq!(unbundle(&b, 3), files.iter().map(Vec::as_slice).collect::<Vec<_>>());
        let cut = unbundle(&b[..10], 3);
        assert_eq!(cut.len(), 3);
        assert_eq!(unbundle(&[], 2), vec![&[] as &[u8], &[]]);
    }
}
