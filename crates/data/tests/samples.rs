//! Generated image datasets (PNG in parquet, both versions) through the data config: pixels,
//! depth at the patch centres, intrinsics through flips and resizes, action chunks, the
//! validation split, the prefetching loader, and errors for bad images and configs.

use std::path::PathBuf;
use std::sync::Arc;

use gaussvla_data::camera::{CameraSpec, Flip};
use gaussvla_data::generate::{
    self, GenerateSpec, CAMERAS, DEPTHS, FOVY_DEG, POSES, SQUARE_DEPTH, TABLE_DEPTH,
};
use gaussvla_data::loader::{build_batch, BatchOrder, Loader};
use gaussvla_data::source::{
    check_visual, frames_of, split_episodes, DataSpec, SampleShape, SampleSource, SemanticKind,
};
use gaussvla_data::{LeRobotDataset, NormMode};

fn fresh(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gaussvla-samples-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn shape() -> SampleShape {
    SampleShape {
        t_obs: 2,
        num_cameras: 2,
        image_size: 56,
        patch_size: 14,
        d_sem: 32,
        d_lang: 16,
        horizon: 4,
        action_dim: 3,
        needs_depth: true,
        proprio_dim: 0,
        needs_extrinsics: false,
    }
}

fn spec(root: PathBuf) -> DataSpec {
    let camera = |m: usize, flip| CameraSpec {
        flip,
        depth: Some(DEPTHS[m].to_string()),
        depth_scale: 0.001,
        ..CameraSpec::new(CAMERAS[m], FOVY_DEG)
    };
    DataSpec {
        root,
        action: "action".into(),
        normalization: NormMode::MeanStd,
        state: None,
        cameras: vec![camera(0, Flip::None), camera(1, Flip::Rotate180)],
        val_fraction: 0.25,
        image_memory_mb: 4096,
    }
}

fn generated(tag: &str, version: &str, image_size: usize) -> PathBuf {
    let root = fresh(tag);
    let gen =
        GenerateSpec { episodes: 4, frames: 8, image_size, version: version.into(), ..Default::default() };
    generate::write_dataset(&root, &gen).unwrap();
    root
}

#[test]
fn samples_of_both_versions_are_consistent_across_cameras() {
    for version in ["v3.0", "v2.1"] {
        // Stored at 64 px, resized to the encoder's 56.
        let root = generated(&format!("consistent-{version}"), version, 64);
        let source = SampleSource::open(&spec(root), shape()).unwrap();
        assert_eq!(source.semantic, SemanticKind::Pixels);
        let s = source.sample(3).unwrap();
        let plane = 3 * 56 * 56;
        assert_eq!(s.semantic.len(), 2 * 2 * plane);
        // `side` is stored upside-down; flipped back it is the `top` view, pixel for pixel.
        assert_eq!(s.semantic[..plane], s.semantic[plane..2 * plane]);
        assert!(s.semantic.iter().all(|v| (0.0..=1.0).contains(v)));
        // Depth at the 16 patch centres: the square (0.8 m) on the table (1.2 m).
        assert_eq!(s.depth.len(), 2 * 2 * 16);
        assert!(s
            .depth
            .iter()
            .all(|d| (*d - SQUARE_DEPTH as f32).abs() < 1e-3 || (*d - TABLE_DEPTH as f32).abs() < 1e-3));
        assert!(s.depth.iter().any(|d| (*d - SQUARE_DEPTH as f32).abs() < 1e-3));
        assert_eq!(s.depth[..16], s.depth[16..32]);
        // K of the 56-pixel image: f = 0.5·56/tan(30°), centre 28, equal after the flip.
        let f = 0.5 * 56.0 / (FOVY_DEG.to_radians() / 2.0).tan();
        assert!((s.intrinsics[0] as f64 - f).abs() < 1e-4 && (s.intrinsics[2] - 28.0).abs() < 1e-5);
        let flipped = &s.intrinsics[9..];
        // The flip negates the focal lengths: u' = W − u.
        assert!((flipped[0] as f64 + f).abs() < 1e-4 && (flipped[2] - 28.0).abs() < 1e-5);
        assert_eq!(s.language.len(), 16);
        assert_eq!(s.actions.len(), 4 * 3);
        // Normalised actions (mean/std over the dataset).
        let norm = source.normalization.normalizer("action").unwrap();
        let mut raw = s.actions[..3].to_vec();
        norm.unnormalize(&mut raw);
        assert!(raw[2] >= 0.0 && raw[2] <= 1.0, "colour {raw:?}");
    }
}

#[test]
fn float_tiff_depth_reads_like_millimetre_png() {
    let png_root = fresh("depth-png");
    let tiff_root = fresh("depth-tiff");
    let gen = GenerateSpec { episodes: 2, frames: 4, ..Default::default() };
    generate::write_dataset(&png_root, &gen).unwrap();
    generate::write_dataset(&tiff_root, &GenerateSpec { tiff_depth: true, ..gen }).unwrap();
    let mut tiff_spec = spec(tiff_root);
    for cam in &mut tiff_spec.cameras {
        cam.depth_scale = 1.0; // metres
    }
    let (a, b) = (
        SampleSource::open(&spec(png_root), shape()).unwrap(),
        SampleSource::open(&tiff_spec, shape()).unwrap(),
    );
    for t in 0..a.dataset.info.total_frames {
        let (x, y) = (a.sample(t).unwrap(), b.sample(t).unwrap());
        assert!(x.depth.iter().zip(&y.depth).all(|(p, q)| (p - q).abs() < 1e-6));
        assert_eq!(x.semantic, y.semantic);
    }
}

#[test]
fn images_read_from_their_files_equal_images_kept_in_memory() {
    for version in ["v3.0", "v2.1"] {
        let root = generated(&format!("lazy-{version}"), version, 56);
        let memory = SampleSource::open(&spec(root.clone()), shape()).unwrap();
        // A budget of 0 MiB: every image (and depth map) is read from its parquet row.
        let lazy = SampleSource::open(&DataSpec { image_memory_mb: 0, ..spec(root) }, shape()).unwrap();
        for t in 0..memory.dataset.info.total_frames {
            assert_eq!(memory.sample(t).unwrap(), lazy.sample(t).unwrap(), "{version} frame {t}");
        }
    }
}

#[test]
fn windows_pad_at_the_end_of_an_episode() {
    let root = generated("pad", "v3.0", 56);
    let source = SampleSource::open(&spec(root), shape()).unwrap();
    let first = source.episodes()[0];
    let last = source.sample(first.to - 1).unwrap();
    assert_eq!(last.action_mask, vec![1.0, 0.0, 0.0, 0.0]);
    assert_eq!(last.actions[..3], last.actions[9..12]);
    // T_o = 2 at the first frame repeats it.
    let start = source.sample(first.from).unwrap();
    let half = start.semantic.len() / 2;
    assert_eq!(start.semantic[..half], start.semantic[half..]);
}

#[test]
fn the_loader_yields_the_batches_of_the_order_in_sequence() {
    let root = generated("loader", "v3.0", 56);
    let source = Arc::new(SampleSource::open(&spec(root), shape()).unwrap());
    let (train, val) = split_episodes(source.episodes(), 0.25, 7);
    assert_eq!((train.len(), val.len()), (3, 1));
    let order = BatchOrder { frames: frames_of(&train), batch_size: 3, seed: 11 };
    let mut loader = Loader::spawn(source.clone(), order.clone(), 2, 2, 3);
    for step in 2..8 {
        let batch = loader.next_batch().unwrap();
        assert_eq!(batch.step, step);
        let expected = build_batch(&source, step, &order.frames_of_step(step, &mut None)).unwrap();
        assert_eq!(batch, expected);
        assert_eq!(batch.size, 3);
    }
}

#[test]
fn the_robot_state_is_that_of_the_last_observation_frame_normalised_like_the_actions() {
    let root = generated("state", "v3.0", 56);
    let with_state = DataSpec { state: Some("observation.state".into()), ..spec(root.clone()) };
    let shape = SampleShape { proprio_dim: 2, ..shape() };
    let source = SampleSource::open(&with_state, shape).unwrap();
    let raw = source.dataset.read_feature("observation.state").unwrap();
    let normalizer = source.normalization.normalizer("observation.state").unwrap();
    assert_eq!(normalizer.dim(), 2);
    // Mean/std statistics over the stored states: normalised, they have mean 0 and std 1.
    let mut all = raw.clone();
    normalizer.normalize(&mut all);
    for d in 0..2 {
        let column: Vec<f64> = all.iter().skip(d).step_by(2).map(|v| *v as f64).collect();
        let mean = column.iter().sum::<f64>() / column.len() as f64;
        let var = column.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / column.len() as f64;
        assert!(
            mean.abs() < 1e-4 && (var.sqrt() - 1.0).abs() < 1e-2,
            "dim {d}: mean {mean}, std {}",
            var.sqrt()
        );
    }
    let episode = source.episodes()[1];
    for t in [episode.from, episode.from + 3, episode.to - 1] {
        let sample = source.sample(t).unwrap();
        // T_o = 2: the window ends at frame t, whose state the token reads.
        assert_eq!(sample.proprio, all[2 * t..2 * t + 2].to_vec(), "frame {t}");
    }
    // Without a state, samples carry none.
    let plain = SampleSource::open(&spec(root.clone()), SampleShape { proprio_dim: 0, ..shape }).unwrap();
    assert!(plain.sample(episode.from).unwrap().proprio.is_empty());
    assert!(plain.normalization.normalizer("observation.state").is_err());

    // Mismatches are named.
    let e =
        SampleSource::open(&with_state, SampleShape { proprio_dim: 3, ..shape }).err().unwrap().to_string();
    assert!(
        e.contains(
            "data.state: feature `observation.state` has 2 dimensions but the model has proprio_dim = 3"
        ),
        "{e}"
    );
    let e =
        SampleSource::open(&with_state, SampleShape { proprio_dim: 0, ..shape }).err().unwrap().to_string();
    assert!(e.contains("set proprio_dim"), "{e}");
    let e = SampleSource::open(&spec(root.clone()), shape).err().unwrap().to_string();
    assert!(e.contains("proprio_dim = 2") && e.contains("set data.state"), "{e}");
    let missing = DataSpec { state: Some("observation.joints".into()), ..spec(root) };
    let e = SampleSource::open(&missing, shape).err().unwrap().to_string();
    assert!(e.contains("no feature `observation.joints`"), "{e}");
}

#[test]
fn bad_images_and_configs_are_named() {
    let root = generated("bad", "v3.0", 56);
    let mut s = spec(root.clone());
    s.cameras.pop();
    let e = SampleSource::open(&s, shape()).err().unwrap().to_string();
    assert!(e.contains("lists 1 cameras but the model has num_cameras = 2"), "{e}");

    let mut s = spec(root.clone());
    s.cameras[1].depth = None;
    let e = SampleSource::open(&s, shape()).err().unwrap().to_string();
    assert!(e.contains("data.cameras[1]") && e.contains("no `depth` feature"), "{e}");
    // … which the flat2d variant does not need.
    assert!(SampleSource::open(&s, SampleShape { needs_depth: false, ..shape() }).is_ok());

    let mut s = spec(root.clone());
    s.cameras[0].image = "observation.images.wrist".into();
    let e = SampleSource::open(&s, shape()).err().unwrap().to_string();
    assert!(
        e.contains("no feature `observation.images.wrist`") && e.contains("observation.images.top"),
        "{e}"
    );

    // Fixed intrinsics are those of a camera: positive focal lengths, last row (0, 0, 1).
    let mut s = spec(root.clone());
    s.cameras[1].fovy_deg = None;
    s.cameras[1].intrinsics = Some([[-40.0, 0.0, 28.0], [0.0, 40.0, 28.0], [0.0, 0.0, 1.0]]);
    let e = SampleSource::open(&s, shape()).err().unwrap().to_string();
    assert!(
        e.contains("data.cameras[1]")
            && e.contains("`intrinsics`: not a camera's intrinsics")
            && e.contains("focal lengths"),
        "{e}"
    );
    s.cameras[1].intrinsics = Some([[40.0, 0.0, 28.0], [0.0, 40.0, 28.0], [0.0, 0.5, 1.0]]);
    let e = SampleSource::open(&s, shape()).err().unwrap().to_string();
    assert!(e.contains("its last row must be (0, 0, 1)"), "{e}");
    s.cameras[1].intrinsics = Some([[40.0, 0.0, 28.0], [0.0, 40.0, 28.0], [0.0, 0.0, 1.0]]);
    assert!(SampleSource::open(&s, shape()).is_ok());

    let mut s = spec(root.clone());
    s.cameras[0].depth = Some(CAMERAS[1].into());
    let e = SampleSource::open(&s, shape()).err().unwrap().to_string();
    assert!(e.contains("is not marked `is_depth_map`"), "{e}");

    let e = SampleSource::open(&spec(root.clone()), SampleShape { action_dim: 7, ..shape() })
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("`action` has 3 dimensions but the model has action_dim = 7"), "{e}");

    // Images of another size than info.json says.
    let info_path = root.join("meta/info.json");
    let info = std::fs::read_to_string(&info_path).unwrap();
    std::fs::write(&info_path, info.replacen("56,\n        56,", "48,\n        56,", 1)).unwrap();
    let e = SampleSource::open(&spec(root), shape()).err().unwrap().to_string();
    assert!(
        e.contains("episode 0, frame 0, field `observation.images.")
            && e.contains("image is 56×56, but info.json gives 56×48"),
        "{e}"
    );
}

#[test]
fn stale_statistics_and_oversized_shapes_are_refused() {
    let root = generated("stale-stats", "v3.0", 56);
    let stats = root.join("meta/stats.json");
    // Statistics of another width than the feature (3 action dimensions), or of none.
    for mean in ["[0.0, 0.0]", "[]"] {
        let text = format!(
            r#"{{"action": {{"mean": {mean}, "std": {mean}, "min": {mean}, "max": {mean}, "count": [24]}}}}"#
        );
        std::fs::write(&stats, text).unwrap();
        let e = SampleSource::open(&spec(root.clone()), shape()).err().unwrap().to_string();
        assert!(
            e.contains("stats.json") && e.contains("but the feature has 3") && e.contains("stale"),
            "{e}"
        );
    }
    std::fs::remove_file(&stats).unwrap();
    assert!(SampleSource::open(&spec(root.clone()), shape()).is_ok());
    // A shape whose product overflows.
    let info_path = root.join("meta/info.json");
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&info_path).unwrap()).unwrap();
    for (bad, expected) in [
        (serde_json::json!([4294967296u64, 4294967296u64]), "holds more than 2^32 values per frame"),
        (serde_json::json!([0]), "`shape` [0] holds no values"),
    ] {
        let mut edited = info.clone();
        edited["features"]["action"]["shape"] = bad;
        std::fs::write(&info_path, edited.to_string()).unwrap();
        let e = SampleSource::open(&spec(root.clone()), shape()).err().unwrap().to_string();
        assert!(e.contains("info.json") && e.contains(expected), "{e}");
    }
    // Without a task table, a corrupt `task_index` may not size the table of task embeddings.
    let root = generated("huge-task-index", "v3.0", 56);
    std::fs::remove_file(root.join("meta/tasks.parquet")).unwrap();
    let frames = SampleSource::open(&spec(root.clone()), shape())
        .unwrap()
        .episodes()
        .iter()
        .map(|e| e.to - e.from)
        .sum();
    let mut index = vec![0i64; frames];
    index[1] = 1 << 40;
    replace_column(&root, "task_index", generate::int_column(index));
    let e = SampleSource::open(&spec(root), shape()).err().unwrap().to_string();
    assert!(
        e.contains(&format!("`task_index` reaches {} with {frames} frames and no task table", 1u64 << 40)),
        "{e}"
    );
}

#[test]
fn undecodable_image_bytes_are_named() {
    let root = fresh("corrupt");
    generate::write_dataset(&root, &GenerateSpec { episodes: 2, frames: 3, ..Default::default() }).unwrap();
    // Rewrite the data file with garbage bytes in one image of episode 1.
    let ds = gaussvla_data::LeRobotDataset::open(&root).unwrap();
    let mut images = ds.read_image_bytes(CAMERAS[0]).unwrap();
    let bad = ds.episodes.episodes()[1].from;
    images[bad] = b"\x89PNG but not really".to_vec();
    replace_column(&root, CAMERAS[0], generate::image_column(&images));
    let e = SampleSource::open(&spec(root), SampleShape { t_obs: 1, ..shape() }).err().unwrap().to_string();
    assert!(
        e.contains(&format!("episode 1, frame {bad}, field `observation.images.top`: not a decodable image")),
        "{e}"
    );
}

/// Rewrites the v3.0 data file of `root` with column `name` replaced by `column`.
fn replace_column(root: &std::path::Path, name: &str, column: arrow_array::ArrayRef) {
    replace_column_in(&root.join("data/chunk-000/file-000.parquet"), name, column)
}

/// Rewrites the parquet file `file` with column `name` replaced by `column`.
fn replace_column_in(file: &std::path::Path, name: &str, column: arrow_array::ArrayRef) {
    let file = file.to_path_buf();
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(
        std::fs::File::open(&file).unwrap(),
    )
    .unwrap()
    .build()
    .unwrap();
    let batch = reader.collect::<Result<Vec<_>, _>>().unwrap().remove(0);
    let schema = batch.schema();
    let columns: Vec<(&str, arrow_array::ArrayRef)> = schema
        .fields()
        .iter()
        .zip(batch.columns())
        .map(|(f, c)| (f.name().as_str(), if f.name() == name { column.clone() } else { c.clone() }))
        .collect();
    generate::write_parquet(&file, columns).unwrap();
}

#[test]
fn camera_poses_come_from_the_data_config_and_are_checked() {
    let root = generated("poses", "v3.0", 56);
    let world = SampleShape { needs_extrinsics: true, ..shape() };
    let with_features = |root: &PathBuf| {
        let mut s = spec(root.clone());
        for (cam, key) in s.cameras.iter_mut().zip(POSES) {
            cam.pose_feature = Some(key.into());
        }
        s
    };
    // Per-frame poses: each sample carries every camera's pose at its last observation frame,
    // through the flip of the side camera unchanged (the flip is in K).
    let source = SampleSource::open(&with_features(&root), world).unwrap();
    for episode in source.episodes().to_vec() {
        let sample = source.sample(episode.from + 1).unwrap();
        let expected: Vec<f32> =
            (0..2).flat_map(|c| generate::camera_pose(c, episode.index as usize)).collect();
        assert_eq!(sample.extrinsics, expected, "episode {}", episode.index);
    }
    let batch = build_batch(&source, 0, &[0, 9]).unwrap();
    assert_eq!(batch.samples.extrinsics.len(), 2 * 2 * 16);
    // A camera-frame model reads no poses, even where the config gives them.
    let camera_frame = SampleSource::open(&with_features(&root), shape()).unwrap();
    assert!(camera_frame.sample(3).unwrap().extrinsics.is_empty());
    // A fixed pose serves every frame.
    let fixed = generate::camera_pose(0, 0);
    let mut s = spec(root.clone());
    for cam in &mut s.cameras {
        cam.pose = Some(std::array::from_fn(|r| std::array::from_fn(|c| fixed[4 * r + c] as f64)));
    }
    let sample = SampleSource::open(&s, world).unwrap().sample(7).unwrap();
    assert_eq!(sample.extrinsics, [fixed, fixed].concat());

    // Errors name the camera, field, and for the dataset the episode and frame.
    let e = SampleSource::open(&spec(root.clone()), world).err().unwrap().to_string();
    assert!(e.contains("data.cameras[0]") && e.contains("gst_frame = world") && e.contains("`pose`"), "{e}");
    let mut both = with_features(&root);
    both.cameras[1].pose = Some(std::array::from_fn(|r| std::array::from_fn(|c| (r == c) as u8 as f64)));
    let e = SampleSource::open(&both, shape()).err().unwrap().to_string();
    assert!(e.contains("data.cameras[1]") && e.contains("only one of `pose` and `pose_feature`"), "{e}");
    let mut scaled = spec(root.clone());
    scaled.cameras[0].pose = Some(std::array::from_fn(|r| {
        std::array::from_fn(|c| if r == c { [2.0, 2.0, 2.0, 1.0][r] } else { 0.0 })
    }));
    let e = SampleSource::open(&scaled, shape()).err().unwrap().to_string();
    assert!(e.contains("data.cameras[0]") && e.contains("`pose` has a rotation that is not proper"), "{e}");
    let mut millimetres = spec(root.clone());
    let mut far = fixed;
    far[3] = 1200.0;
    millimetres.cameras[0].pose =
        Some(std::array::from_fn(|r| std::array::from_fn(|c| far[4 * r + c] as f64)));
    let e = SampleSource::open(&millimetres, world).err().unwrap().to_string();
    assert!(e.contains("translation of 1200 m") && e.contains("metres"), "{e}");
    let mut narrow = with_features(&root);
    narrow.cameras[0].pose_feature = Some("observation.state".into());
    let e = SampleSource::open(&narrow, world).err().unwrap().to_string();
    assert!(e.contains("pose feature `observation.state` has shape [2], expected [16]"), "{e}");
    // A pose in the dataset that is not a rotation (a mirror).
    let ds = gaussvla_data::LeRobotDataset::open(&root).unwrap();
    let mut poses = ds.read_feature(POSES[1]).unwrap();
    let bad = ds.episodes.episodes()[2].from + 1;
    for k in 0..3 {
        poses[16 * bad + 4 * k] *= -1.0;
    }
    let rows: Vec<Vec<f32>> = poses.chunks(16).map(<[f32]>::to_vec).collect();
    replace_column(&root, POSES[1], generate::float_list(&rows, 16));
    let e = SampleSource::open(&with_features(&root), world).err().unwrap().to_string();
    assert!(
        e.contains(&format!(
            "episode 2, frame {bad}, field `{}`: the pose has a rotation that is not proper",
            POSES[1]
        )) && e.contains("det R = -1"),
        "{e}"
    );
}

/// The same generated dataset (3 episodes of 4 to 6 frames, 64 px, `version`) twice: with PNG
/// images and depth, and as `video` makes it.
fn png_and_video(
    tag: &str,
    version: &str,
    video: impl Fn(GenerateSpec) -> GenerateSpec,
) -> (PathBuf, PathBuf) {
    let (png_root, video_root) = (fresh(&format!("{tag}-png")), fresh(tag));
    let gen = GenerateSpec {
        episodes: 3,
        frames: 6,
        image_size: 64,
        version: version.into(),
        ..Default::default()
    };
    generate::write_dataset(&png_root, &gen).unwrap();
    generate::write_dataset(&video_root, &video(gen)).unwrap();
    (png_root, video_root)
}

#[test]
fn video_cameras_decode_to_the_frames_png_stores() {
    for version in ["v3.0", "v2.1"] {
        let (png_root, video_root) =
            png_and_video(&format!("video-{version}"), version, |g| GenerateSpec { video: true, ..g });
        let from_png = SampleSource::open(&spec(png_root), shape()).unwrap();
        let from_video = SampleSource::open(&spec(video_root.clone()), shape()).unwrap();
        // Every frame of the last episode (a late segment of the shared v3.0 file).
        let last = *from_png.episodes().last().unwrap();
        for t in last.from..last.to {
            let (a, b) = (from_png.sample(t).unwrap(), from_video.sample(t).unwrap());
            let mean_abs: f32 = a.semantic.iter().zip(&b.semantic).map(|(x, y)| (x - y).abs()).sum::<f32>()
                / a.semantic.len() as f32;
            assert!(mean_abs < 0.03, "{version} frame {t}: mean |png − video| = {mean_abs}");
            assert_eq!((a.depth, a.actions, a.intrinsics), (b.depth, b.actions, b.intrinsics));
        }
        // A truncated video fails when the source is opened, naming file, episode and field.
        let file = match version {
            "v3.0" => video_root.join("videos/observation.images.top/chunk-000/file-000.mp4"),
            _ => video_root.join("videos/chunk-000/observation.images.top/episode_000002.mp4"),
        };
        let bytes = std::fs::read(&file).unwrap();
        std::fs::write(&file, &bytes[..bytes.len() / 2]).unwrap();
        let e = SampleSource::open(&spec(video_root.clone()), shape()).err().unwrap().to_string();
        assert!(
            e.contains(&file.display().to_string()) && e.contains("field `observation.images.top`"),
            "{e}"
        );
        std::fs::remove_file(&file).unwrap();
        let e = SampleSource::open(&spec(video_root), shape()).err().unwrap().to_string();
        assert!(e.contains("not found") || e.contains("No such file"), "{e}");
    }
}

#[test]
fn lerobot_depth_videos_read_as_the_millimetres_they_quantise() {
    // LeRobot 0.6 and later record a depth camera as 12-bit log-quantised codes in an HEVC
    // video; read back, they are the depth maps to within a quantum (< 1 mm near 1 m).
    for version in ["v3.0", "v2.1"] {
        let (png_root, video_root) = png_and_video(&format!("depth-video-{version}"), version, |g| {
            GenerateSpec { video: true, depth_video: true, ..g }
        });
        let from_png = SampleSource::open(&spec(png_root), shape()).unwrap();
        let from_video = SampleSource::open(&spec(video_root.clone()), shape()).unwrap();
        let (mut worst, mut n) = (0f32, 0);
        for t in 0..from_png.dataset.info.total_frames {
            let (a, b) = (from_png.sample(t).unwrap(), from_video.sample(t).unwrap());
            for (p, q) in a.depth.iter().zip(&b.depth) {
                worst = worst.max((p - q).abs());
                n += 1;
            }
            // The full maps, as the frozen depth encoder's pipeline reads them.
            let (a, b) = (from_png.raw_frame(t).unwrap(), from_video.raw_frame(t).unwrap());
            for (x, y) in a.depth.iter().zip(&b.depth) {
                let (x, y) = (x.as_ref().unwrap(), y.as_ref().unwrap());
                assert!(x.iter().zip(y.iter()).all(|(p, q)| (p - q).abs() < 1e-3), "{version} frame {t}");
            }
        }
        assert!(
            n > 0 && worst < 1e-3 && worst > 0.0,
            "{version}: worst |png − video| = {worst} m over {n} patches"
        );
        // The quantiser is read from info.json: another depth_max reads other depths.
        let info = video_root.join("meta/info.json");
        let text = std::fs::read_to_string(&info).unwrap();
        std::fs::write(&info, text.replace("\"video.depth_max\": 10.0", "\"video.depth_max\": 20.0"))
            .unwrap();
        let stretched = SampleSource::open(&spec(video_root.clone()), shape()).unwrap();
        assert!(stretched.sample(0).unwrap().depth[0] > from_video.sample(0).unwrap().depth[0] + 0.1);
        // A quantiser that maps nothing is named.
        std::fs::write(&info, text.replace("\"video.depth_max\": 10.0", "\"video.depth_max\": 0.0")).unwrap();
        let e = SampleSource::open(&spec(video_root.clone()), shape()).err().unwrap().to_string();
        assert!(e.contains("_depth`: `info.video.depth_min` (0.01) must be at least 0 and below"), "{e}");
        std::fs::write(&info, &text).unwrap();
        // An RGB video given as a camera's depth is refused when the source opens.
        let mut wrong = spec(video_root.clone());
        wrong.cameras[0].depth = Some(CAMERAS[0].into());
        let e = SampleSource::open(&wrong, shape()).err().unwrap().to_string();
        assert!(e.contains("is not marked `is_depth_map`"), "{e}");
    }
}

/// A generated v3.0 video dataset (3 episodes of 6 to 8 frames, 64 px).
fn generated_video(tag: &str) -> PathBuf {
    let root = fresh(tag);
    let gen = GenerateSpec { episodes: 3, frames: 8, image_size: 64, video: true, ..Default::default() };
    generate::write_dataset(&root, &gen).unwrap();
    root
}

#[test]
fn every_video_timestamp_is_checked_and_decode_errors_name_the_frame() {
    let root = generated_video("video-timestamps");
    let data = root.join("data/chunk-000/file-000.parquet");
    let original = std::fs::read(&data).unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let timestamps = ds.read_feature("timestamp").unwrap();
    let first = ds.episodes.episodes()[0];
    assert!(first.len() >= 6);
    let mid = first.from + 3;
    let with = |edit: &dyn Fn(&mut Vec<f32>)| {
        let mut edited = timestamps.clone();
        edit(&mut edited);
        edited
    };
    let cases = [
        // Mid-episode: far past the episode's segment, negative, out of order.
        ("huge", with(&|t| t[mid] = 1e9), "timestamp 1000000000 s, but frame 3 of the episode is at 0.3 s"),
        ("negative", with(&|t| t[mid] = -5.0), "timestamp -5 s is not a time within the episode"),
        ("backwards", with(&|t| t[mid] = 0.1), "timestamp 0.1 s is before the previous frame's (0.2 s)"),
        // A dropped frame: the rest of the episode one frame late (its last frame would decode
        // the next episode's first, in the shared file).
        (
            "drift",
            with(&|t| (mid..first.to).for_each(|f| t[f] = (f - first.from + 1) as f32 / 10.0)),
            "timestamp 0.4 s, but frame 3 of the episode is at 0.3 s at 10 fps (within 0.025 s)",
        ),
    ];
    for (what, edited, expected) in cases {
        replace_column(&root, "timestamp", Arc::new(arrow_array::Float32Array::from(edited)));
        let at = format!("{}: episode 0, frame {mid}, field `timestamp`: {expected}", data.display());
        let e = SampleSource::open(&spec(root.clone()), shape()).err().unwrap().to_string();
        assert!(e.contains(&at) && e.contains("video `observation.images.top`"), "{what}: {e}");
        // `dataset check` runs the same check.
        let ds = LeRobotDataset::open(&root).unwrap();
        let e = check_visual(&ds, CAMERAS[0]).unwrap_err().to_string();
        assert!(e.contains(&at), "{what}: {e}");
    }
    std::fs::write(&data, &original).unwrap();

    // A decode that fails while sampling names the file, episode, frame and field.
    let source = SampleSource::open(&spec(root.clone()), SampleShape { t_obs: 1, ..shape() }).unwrap();
    let video = root.join("videos/observation.images.top/chunk-000/file-000.mp4");
    std::fs::remove_file(&video).unwrap();
    let last = *source.episodes().last().unwrap();
    let e = source.sample(last.from + 2).err().unwrap().to_string();
    assert!(
        e.contains(&video.display().to_string())
            && e.contains(&format!(
                "episode {}, frame {}, field `observation.images.top`: ",
                last.index,
                last.from + 2
            ))
            && e.contains("video file not found")
            && e.matches(&video.display().to_string()).count() == 1,
        "{e}"
    );
}

#[test]
fn malformed_video_segment_columns_are_errors_naming_file_episode_and_column() {
    let root = generated_video("video-segments");
    let episodes = root.join("meta/episodes/chunk-000/file-000.parquet");
    let original = std::fs::read(&episodes).unwrap();
    let from = "videos/observation.images.top/from_timestamp";
    let chunk = "videos/observation.images.top/chunk_index";
    let ds = LeRobotDataset::open(&root).unwrap();
    let starts: Vec<f64> = ds.episodes.episodes().iter().map(|e| e.from as f64 / 10.0).collect();
    let with = |k: usize, v: Option<f64>| -> arrow_array::ArrayRef {
        let mut s: Vec<Option<f64>> = starts.iter().copied().map(Some).collect();
        s[k] = v;
        Arc::new(arrow_array::Float64Array::from(s))
    };
    let empty_lists = arrow_array::ListArray::from_iter_primitive::<arrow_array::types::Float64Type, _, _>(
        (0..3).map(|_| Some(Vec::<Option<f64>>::new())),
    );
    let cases: Vec<(&str, arrow_array::ArrayRef, String)> = vec![
        // list<double> of empty lists (read as starts[r] past the end before).
        (
            from,
            Arc::new(empty_lists),
            format!("episode 0: column `{from}`: 0 values, expected one time in seconds"),
        ),
        (from, with(1, None), format!("episode 1: column `{from}`: null (no value)")),
        (from, with(0, Some(f64::NAN)), format!("episode 0: column `{from}`: NaN is not a time in the file")),
        (
            from,
            with(2, Some(-1e18)),
            format!("episode 2: column `{from}`: -1000000000000000000 is not a time"),
        ),
        (
            from,
            Arc::new(arrow_array::StringArray::from(vec!["0", "1", "2"])),
            format!("column `{from}` must hold one time in seconds (float) per episode, is Utf8"),
        ),
        (
            chunk,
            Arc::new(arrow_array::Int64Array::from(vec![Some(0), None, Some(0)])),
            format!("episode 1: column `{chunk}` is null"),
        ),
        (
            chunk,
            generate::int_column(vec![-1, 0, 0]),
            format!("episode 0: `{chunk}` is -1, must be 0 or more"),
        ),
        (
            chunk,
            Arc::new(arrow_array::Int32Array::from(vec![0, 0, 0])),
            format!("column `{chunk}` must be int64"),
        ),
    ];
    for (name, column, expected) in cases {
        replace_column_in(&episodes, name, column);
        let e = SampleSource::open(&spec(root.clone()), shape()).err().unwrap().to_string();
        assert!(e.contains(&episodes.display().to_string()) && e.contains(&expected), "{e}");
        std::fs::write(&episodes, &original).unwrap();
    }
    assert!(SampleSource::open(&spec(root), shape()).is_ok());
}

#[test]
fn depth_beyond_1000_m_is_refused_suggesting_the_depth_scale() {
    // 16-bit millimetres with `depth_scale` left at 1.0: the table reads as 1200 m.
    let root = generated("depth-scale", "v3.0", 56);
    let mut s = spec(root.clone());
    for cam in &mut s.cameras {
        cam.depth_scale = 1.0;
    }
    let e = SampleSource::open(&s, shape()).err().unwrap().to_string();
    assert!(
        e.contains("episode 0, frame 0, field `observation.images.top_depth`: patch ")
            && e.contains("outside 0 … 1000 m")
            && e.contains("set `depth_scale = 0.001`"),
        "{e}"
    );
    assert_eq!(gaussvla_data::camera::MAX_DEPTH_M, 1000.0);
    // Float metres scaled wrongly: refused, without the millimetre hint.
    let root = fresh("depth-scale-tiff");
    let gen = GenerateSpec { episodes: 3, frames: 6, tiff_depth: true, ..Default::default() };
    generate::write_dataset(&root, &gen).unwrap();
    let mut s = spec(root.clone());
    s.cameras[1].depth_scale = 1000.0;
    let e = SampleSource::open(&s, shape()).err().unwrap().to_string();
    assert!(
        e.contains("field `observation.images.side_depth`: patch ")
            && e.contains("stores floats")
            && !e.contains("0.001"),
        "{e}"
    );
    // A far depth mid-episode (past the frame checked when the source opens) fails its sample.
    let ds = LeRobotDataset::open(&root).unwrap();
    let mut depths = ds.read_image_bytes(DEPTHS[0]).unwrap();
    let bad = ds.episodes.episodes()[1].from + 2;
    let mut far = std::io::Cursor::new(Vec::new());
    tiff::encoder::TiffEncoder::new(&mut far)
        .unwrap()
        .write_image::<tiff::encoder::colortype::Gray32Float>(56, 56, &vec![5000.0; 56 * 56])
        .unwrap();
    depths[bad] = far.into_inner();
    replace_column(&root, DEPTHS[0], generate::image_column(&depths));
    let mut s = spec(root.clone());
    for cam in &mut s.cameras {
        cam.depth_scale = 1.0;
    }
    let source = SampleSource::open(&s, SampleShape { t_obs: 1, ..shape() }).unwrap();
    assert!(source.sample(bad - 1).is_ok());
    let e = source.sample(bad).err().unwrap().to_string();
    assert!(
        e.starts_with(&root.join("data/chunk-000/file-000.parquet").display().to_string())
            && e.contains(&format!(
                "episode 1, frame {bad}, field `observation.images.top_depth`: patch 0 has depth 5000 m"
            )),
        "{e}"
    );
}
