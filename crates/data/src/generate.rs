//! Generated demonstration datasets in LeRobot format whose actions depend on the images: each
//! episode shows a coloured square on a grey table plane, seen by two cameras (`top` upright,
//! `side` stored upside-down as simulators render it) with planar depth in millimetres. The
//! square drifts sideways at a speed set by its colour, and the action of frame t is the
//! square's image position at t and its colour — all visible in one frame, so a policy that
//! looks can predict the chunk and one that predicts the mean cannot. Each camera's pose is stored
//! per frame (`observation.extrinsics.{top,side}`, camera-to-world, row-major); it turns about
//! the vertical by a few degrees from one episode to the next.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{
    ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Int64Array, RecordBatch, StringArray,
    StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use image::{ImageBuffer, Luma, Rgb, RgbImage};
use parquet::arrow::ArrowWriter;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use crate::error::{DataError, Result};

/// What to generate.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateSpec {
    pub episodes: usize,
    /// Frames per episode (each episode gets between ¾ and all of them).
    pub frames: usize,
    /// Side of the square images.
    pub image_size: usize,
    pub fps: u32,
    pub seed: u64,
    /// `v3.0` (one data file) or `v2.1` (one file per episode).
    pub version: String,
    /// Store the RGB cameras as mp4 video (AV1 when this FFmpeg can encode it) instead of PNG.
    pub video: bool,
    /// Also store precomputed semantic features `observation.semantic.{top,side}` of shape
    /// (P, d) for (patch_size, d): each patch's mean colour of the upright view, zero-padded
    /// (a stand-in for cached encoder features).
    pub semantic: Option<(usize, usize)>,
    /// Store depth as float32 TIFF in metres (LeRobot's depth images) instead of 16-bit PNG
    /// in millimetres.
    pub tiff_depth: bool,
    /// Store depth as LeRobot 0.6 and later record a depth camera: an mp4 of 12-bit codes
    /// (lossless HEVC, gray12le) under LeRobot's default log quantiser, flagged
    /// `is_depth_map` with the quantiser's `video.depth_*` fields in its `info`.
    pub depth_video: bool,
    /// Whose feature names the dataset uses (ours, or a public LIBERO set's schema).
    pub layout: Layout,
}

/// Whose feature names, widths and format version a generated dataset has. The public LIBERO
/// layouts have no depth and no camera poses; their extra state and action dimensions (beyond
/// the square's x, y and colour) are smooth functions of the frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Layout {
    /// Ours: `observation.images.{top,side}` with depth and poses, a 2-D state, a 3-D action;
    /// the format version of `GenerateSpec::version`.
    #[default]
    Gaussvla,
    /// openpi's LIBERO set (`physical-intelligence/libero`, LeRobot v2.0): `image`,
    /// `wrist_image`, `state` (8), `actions` (7).
    OpenpiLibero,
    /// LeRobot's LIBERO set (v3.0): `observation.images.image`, `observation.images.image2`,
    /// `observation.state` (8), `action` (7), each feature with its `fps`.
    LerobotLibero,
}

impl Layout {
    pub fn cameras(self) -> [&'static str; 2] {
        match self {
            Layout::Gaussvla => CAMERAS,
            Layout::OpenpiLibero => ["image", "wrist_image"],
            Layout::LerobotLibero => ["observation.images.image", "observation.images.image2"],
        }
    }

    /// The state feature and its width.
    pub fn state(self) -> (&'static str, usize) {
        match self {
            Layout::Gaussvla => ("observation.state", 2),
            Layout::OpenpiLibero => ("state", 8),
            Layout::LerobotLibero => ("observation.state", 8),
        }
    }

    /// The action feature and its width.
    pub fn action(self) -> (&'static str, usize) {
        match self {
            Layout::Gaussvla => ("action", ACTION_DIM),
            Layout::OpenpiLibero => ("actions", 7),
            Layout::LerobotLibero => ("action", 7),
        }
    }

    fn is_ours(self) -> bool {
        self == Layout::Gaussvla
    }

    /// The `codebase_version` written, and whether its files are laid out as v3.0's.
    fn version(self, requested: &str) -> Result<(&str, bool)> {
        match (self, requested) {
            (Layout::OpenpiLibero, _) => Ok(("v2.0", false)),
            (Layout::LerobotLibero, _) => Ok(("v3.0", true)),
            (_, "v3.0") => Ok(("v3.0", true)),
            (_, "v2.1") => Ok(("v2.1", false)),
            (_, v) => Err(DataError::Config(format!("generate: version `{v}` (expected v3.0 or v2.1)"))),
        }
    }

    fn task(self) -> &'static str {
        match self {
            Layout::Gaussvla => TASK,
            _ => LIBERO_TASK,
        }
    }
}

/// The `robot_type` of our layout: the robot of `python/run_robot.py --fake`, whose recordings
/// the generated sets stand for (its joints name the actions).
pub const FAKE_ROBOT_TYPE: &str = "gaussvla_fake";

/// The instruction of the LIBERO layouts' episodes (one of LIBERO-Spatial's).
pub const LIBERO_TASK: &str =
    "pick up the black bowl between the plate and the ramekin and place it on the plate";

/// `width` values for frame `frame`: `head`, then smooth functions of the frame.
fn padded(head: &[f32], width: usize, frame: usize) -> Vec<f32> {
    let mut out = head.to_vec();
    out.extend((head.len()..width).map(|k| (0.3 * frame as f32 + k as f32).sin()));
    out
}

impl Default for GenerateSpec {
    fn default() -> Self {
        Self {
            episodes: 8,
            frames: 20,
            image_size: 56,
            fps: 10,
            seed: 0,
            version: "v3.0".into(),
            video: false,
            semantic: None,
            tiff_depth: false,
            depth_video: false,
            layout: Layout::Gaussvla,
        }
    }
}

/// Field of view of both generated cameras (degrees).
pub const FOVY_DEG: f64 = 60.0;
/// Depth of the table plane and of the square, metres.
pub const TABLE_DEPTH: f64 = 1.2;
pub const SQUARE_DEPTH: f64 = 0.8;
pub const ACTION_DIM: usize = 3;
pub const TASK: &str = "follow the square";

fn io(path: &Path) -> impl Fn(std::io::Error) -> DataError + '_ {
    move |e| DataError::Io { path: path.display().to_string(), error: e }
}

fn other(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::Stats { file: path.display().to_string(), message: e.to_string() }
}

/// Writes one record batch of `columns` to `path` (creating its directory), in row groups of
/// 16 rows (so that readers meet several, as in real datasets).
pub fn write_parquet(path: &Path, columns: Vec<(&str, ArrayRef)>) -> Result<()> {
    std::fs::create_dir_all(path.parent().unwrap_or(Path::new("."))).map_err(io(path))?;
    let fields: Vec<Field> =
        columns.iter().map(|(n, a)| Field::new(*n, a.data_type().clone(), true)).collect();
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema.clone(), columns.into_iter().map(|(_, a)| a).collect())
        .map_err(|e| other(path, e))?;
    let file = File::create(path).map_err(io(path))?;
    let props =
        parquet::file::properties::WriterProperties::builder().set_max_row_group_row_count(Some(16)).build();
    let mut w = ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| other(path, e))?;
    w.write(&batch).map_err(|e| other(path, e))?;
    w.close().map_err(|e| other(path, e))?;
    Ok(())
}

/// A fixed-size list column of f32 rows.
pub fn float_list(rows: &[Vec<f32>], width: usize) -> ArrayRef {
    let values = Float32Array::from(rows.concat());
    let item = Arc::new(Field::new("item", DataType::Float32, true));
    Arc::new(FixedSizeListArray::new(item, width as i32, Arc::new(values), None))
}

pub fn int_column(v: Vec<i64>) -> ArrayRef {
    Arc::new(Int64Array::from(v))
}

/// An image column as LeRobot stores it: a struct of `bytes` and `path`.
pub fn image_column(images: &[Vec<u8>]) -> ArrayRef {
    let bytes: ArrayRef = Arc::new(BinaryArray::from_iter_values(images.iter().map(|b| b.as_slice())));
    let paths: ArrayRef = Arc::new(StringArray::from(vec![None::<&str>; images.len()]));
    let fields = Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]);
    Arc::new(StructArray::new(fields, vec![bytes, paths], None))
}

fn png(img: &image::DynamicImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .expect("PNG encoding into memory");
    out
}

/// One episode's hidden state: square centre (fractions of the image), colour, drift.
struct Square {
    x: f64,
    y: f64,
    colour: f64,
}

impl Square {
    fn at(&self, frame: usize) -> (f64, f64) {
        // Drift of ±0.01 image widths per frame, set by the colour.
        (self.x + (self.colour - 0.5) * 0.02 * frame as f64, self.y)
    }

    fn action(&self, frame: usize) -> Vec<f32> {
        let (x, y) = self.at(frame);
        vec![(2.0 * x - 1.0) as f32, (2.0 * y - 1.0) as f32, self.colour as f32]
    }

    /// RGB (raw HWC) and depth (PNG in mm, or float TIFF in metres) of the view; `flip`
    /// stores it rotated by 180°.
    fn render(&self, frame: usize, size: usize, flip: bool, tiff_depth: bool) -> (RgbImage, Vec<u8>) {
        let (x, y) = self.at(frame);
        let half = size as f64 * 0.12;
        let (cx, cy) = (x * size as f64, y * size as f64);
        let colour = Rgb([(255.0 * self.colour) as u8, 60, (255.0 * (1.0 - self.colour)) as u8]);
        let mut rgb = RgbImage::from_pixel(size as u32, size as u32, Rgb([128, 128, 128]));
        let table_mm = (TABLE_DEPTH * 1000.0) as u16;
        let mut depth: ImageBuffer<Luma<u16>, Vec<u16>> =
            ImageBuffer::from_pixel(size as u32, size as u32, Luma([table_mm]));
        for v in 0..size {
            for u in 0..size {
                let inside = ((u as f64 + 0.5) - cx).abs() < half && ((v as f64 + 0.5) - cy).abs() < half;
                if inside {
                    let (pu, pv) = if flip { (size - 1 - u, size - 1 - v) } else { (u, v) };
                    rgb.put_pixel(pu as u32, pv as u32, colour);
                    depth.put_pixel(pu as u32, pv as u32, Luma([(SQUARE_DEPTH * 1000.0) as u16]));
                }
            }
        }
        if tiff_depth {
            let metres: Vec<f32> = depth.into_raw().into_iter().map(|mm| mm as f32 / 1000.0).collect();
            let mut out = std::io::Cursor::new(Vec::new());
            tiff::encoder::TiffEncoder::new(&mut out)
                .and_then(|mut e| {
                    e.write_image::<tiff::encoder::colortype::Gray32Float>(size as u32, size as u32, &metres)
                })
                .expect("TIFF encoding into memory");
            return (rgb, out.into_inner());
        }
        (rgb, png(&image::DynamicImage::ImageLuma16(depth)))
    }
}

/// One generated episode: its place in the dataset and its frames per camera.
#[derive(Default)]
struct EpisodeFrames {
    index: usize,
    from: usize,
    len: usize,
    /// PNG of each camera's RGB frames.
    png: [Vec<Vec<u8>>; 2],
    /// Raw HWC RGB of each camera's frames (for video).
    rgb: [Vec<Vec<u8>>; 2],
    /// PNG (16-bit millimetres) of each camera's depth.
    depth: [Vec<Vec<u8>>; 2],
    actions: Vec<Vec<f32>>,
    state: Vec<Vec<f32>>,
    /// Each camera's camera-to-world pose per frame (16 values).
    poses: [Vec<Vec<f32>>; 2],
    /// Precomputed features of the upright view (both cameras see it).
    semantic: Vec<Vec<f32>>,
}

/// Mean colour (in [0, 1]) of each `patch` × `patch` tile, row-major, zero-padded to `dim`.
fn patch_features(img: &RgbImage, patch: usize, dim: usize) -> Vec<f32> {
    let grid = img.width() as usize / patch;
    let mut out = vec![0f32; grid * grid * dim];
    for (i, row) in out.chunks_mut(dim).enumerate() {
        let (py, px) = (i / grid, i % grid);
        for y in py * patch..(py + 1) * patch {
            for x in px * patch..(px + 1) * patch {
                let p = img.get_pixel(x as u32, y as u32).0;
                for c in 0..3.min(dim) {
                    row[c] += p[c] as f32 / (255.0 * (patch * patch) as f32);
                }
            }
        }
    }
    out
}

/// The precomputed semantic features of a generated dataset (with `semantic`).
pub const SEMANTICS: [&str; 2] = ["observation.semantic.top", "observation.semantic.side"];

/// The per-frame camera-pose features of a generated dataset.
pub const POSES: [&str; 2] = ["observation.extrinsics.top", "observation.extrinsics.side"];

/// Camera `camera`'s camera-to-world pose (row-major 4 × 4) in episode `episode`: the top camera
/// looks straight down from 1.2 m, the side camera from the side, each turned about the
/// world's vertical by 3° per episode.
pub fn camera_pose(camera: usize, episode: usize) -> [f32; 16] {
    let yaw = (3.0 * episode as f64).to_radians();
    let (c, s) = (yaw.cos(), yaw.sin());
    // Optical axis down (top) or towards −x and down (side), both proper rotations.
    let (base, t): ([[f64; 3]; 3], [f64; 3]) = match camera {
        0 => ([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]], [0.0, 0.0, TABLE_DEPTH]),
        _ => ([[0.0, 0.6, -0.8], [1.0, 0.0, 0.0], [0.0, -0.8, -0.6]], [0.9, 0.1, 0.7]),
    };
    let yaw_m = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]];
    let mut pose = [0f32; 16];
    for r in 0..3 {
        for col in 0..3 {
            pose[4 * r + col] = (0..3).map(|k| yaw_m[r][k] * base[k][col]).sum::<f64>() as f32;
        }
        pose[4 * r + 3] = (0..3).map(|k| yaw_m[r][k] * t[k]).sum::<f64>() as f32;
    }
    pose[15] = 1.0;
    pose
}

/// The image features of a generated dataset.
pub const CAMERAS: [&str; 2] = ["observation.images.top", "observation.images.side"];
pub const DEPTHS: [&str; 2] = ["observation.images.top_depth", "observation.images.side_depth"];

/// Writes the dataset under `root` (which must not exist or be empty). It is written whole into
/// a temporary directory beside `root`, then renamed into place: a run that stops midway
/// leaves no `root` that looks like a dataset (scripts take `meta/info.json` as "made").
pub fn write_dataset(root: &Path, spec: &GenerateSpec) -> Result<()> {
    if spec.episodes == 0 || spec.frames == 0 || spec.image_size < 8 {
        return Err(DataError::Config(
            "generate: need ≥ 1 episode, ≥ 1 frame and images of ≥ 8 pixels".into(),
        ));
    }
    if root.exists() && std::fs::read_dir(root).map_err(io(root))?.next().is_some() {
        return Err(DataError::Config(format!("{}: exists and is not empty", root.display())));
    }
    let name = root
        .file_name()
        .ok_or_else(|| DataError::Config(format!("{}: not a directory name", root.display())))?;
    let tmp = root.with_file_name(format!(".{}.tmp-{}", name.to_string_lossy(), std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    let written = write_dataset_into(&tmp, spec).and_then(|()| {
        if root.exists() {
            std::fs::remove_dir(root).map_err(io(root))?;
        }
        std::fs::rename(&tmp, root).map_err(io(root))
    });
    if written.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    written
}

fn write_dataset_into(root: &Path, spec: &GenerateSpec) -> Result<()> {
    let layout = spec.layout;
    let (version, v30) = layout.version(&spec.version)?;
    if !layout.is_ours() && (spec.video || spec.semantic.is_some() || spec.tiff_depth || spec.depth_video) {
        return Err(DataError::Config("generate: the LIBERO layouts have PNG images only".into()));
    }
    if spec.tiff_depth && spec.depth_video {
        return Err(DataError::Config("generate: depth is stored as TIFF or as video, not both".into()));
    }
    let cameras = layout.cameras();
    let ((state_key, state_dim), (action_key, action_dim)) = (layout.state(), layout.action());
    let mut rng = StdRng::seed_from_u64(spec.seed);
    let lengths: Vec<usize> = (0..spec.episodes)
        .map(|_| rng.random_range((spec.frames * 3).div_ceil(4).max(1)..=spec.frames))
        .collect();
    let squares: Vec<Square> = (0..spec.episodes)
        .map(|_| Square {
            x: rng.random_range(0.3..0.7),
            y: rng.random_range(0.2..0.8),
            colour: rng.random_range(0.0..1.0),
        })
        .collect();
    let total: usize = lengths.iter().sum();
    std::fs::create_dir_all(root.join("meta")).map_err(io(root))?;

    let data_path = if v30 {
        "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    } else {
        "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
    };
    let s = spec.image_size;
    let image_feature = |depth: bool| {
        let dtype = if spec.video && !depth { "video" } else { "image" };
        let mut f = serde_json::json!({"dtype": dtype, "shape": [s, s, if depth { 1 } else { 3 }],
            "names": ["height", "width", "channel"]});
        if layout.is_ours() {
            f["info"] = serde_json::json!({"is_depth_map": depth});
        }
        f
    };
    let vector = |width: usize, names: serde_json::Value| serde_json::json!({"dtype": "float32", "shape": [width], "names": names});
    let (state_names, action_names) = match layout {
        // The action (the square's x, y and colour) is named as the three joints of
        // `python/run_robot.py --fake`'s robot, whose keys the client maps the actions onto by
        // name: the generated set stands for that robot's recordings.
        Layout::Gaussvla => {
            (serde_json::json!(["x", "y"]), serde_json::json!(["j0.pos", "j1.pos", "j2.pos"]))
        }
        _ => (serde_json::json!(["state"]), serde_json::json!(["actions"])),
    };
    let mut features = serde_json::json!({
        "timestamp": {"dtype": "float32", "shape": [1], "names": null},
        "frame_index": {"dtype": "int64", "shape": [1], "names": null},
        "episode_index": {"dtype": "int64", "shape": [1], "names": null},
        "index": {"dtype": "int64", "shape": [1], "names": null},
        "task_index": {"dtype": "int64", "shape": [1], "names": null},
    });
    features[action_key] = vector(action_dim, action_names);
    features[state_key] = vector(state_dim, state_names);
    for c in cameras {
        features[c] = image_feature(false);
    }
    if layout.is_ours() {
        for d in DEPTHS {
            features[d] = image_feature(true);
            if spec.depth_video {
                let mut info = crate::lerobot::DepthQuantization::LEROBOT_DEFAULT.to_info();
                info["is_depth_map"] = serde_json::json!(true);
                info["video.codec"] = serde_json::json!("hevc");
                info["video.pix_fmt"] = serde_json::json!("gray12le");
                info["depth_unit"] = serde_json::json!("mm");
                features[d] = serde_json::json!({"dtype": "video", "shape": [s, s, 1],
                    "names": ["height", "width", "channels"], "info": info});
            }
        }
        for p in POSES {
            features[p] = vector(16, serde_json::Value::Null);
        }
    }
    if layout == Layout::LerobotLibero {
        for f in features.as_object_mut().expect("an object").values_mut() {
            f["fps"] = serde_json::json!(spec.fps as f64);
        }
    }
    if let Some((patch, dim)) = spec.semantic {
        if patch == 0 || !s.is_multiple_of(patch) || dim == 0 {
            return Err(DataError::Config(format!(
                "generate: semantic ({patch}, {dim}) must tile the {s}² image"
            )));
        }
        for name in SEMANTICS {
            features[name] =
                serde_json::json!({"dtype": "float32", "shape": [(s / patch).pow(2), dim], "names": null});
        }
    }
    let info = serde_json::json!({
        "codebase_version": version, "robot_type": if layout.is_ours() { FAKE_ROBOT_TYPE } else { "panda" },
        "fps": spec.fps,
        "total_frames": total, "total_episodes": spec.episodes, "total_tasks": 1, "chunks_size": 1000,
        "data_path": data_path, "features": features,
        "video_path": if v30 {
            "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
        } else {
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        },
    });
    let info_path = root.join("meta/info.json");
    std::fs::write(&info_path, serde_json::to_string_pretty(&info).expect("json") + "\n")
        .map_err(io(&info_path))?;

    // Every episode's frames, rendered.
    let mut from = 0;
    let mut per_episode = Vec::new();
    for (index, (&len, sq)) in lengths.iter().zip(&squares).enumerate() {
        let mut ep = EpisodeFrames { index, from, len, ..Default::default() };
        for f in 0..len {
            for (c, flip) in [false, true].into_iter().enumerate() {
                let (rgb, depth) = sq.render(f, s, flip, spec.tiff_depth);
                ep.png[c].push(png(&image::DynamicImage::ImageRgb8(rgb.clone())));
                ep.rgb[c].push(rgb.into_raw());
                ep.depth[c].push(depth);
            }
            if let Some((patch, dim)) = spec.semantic {
                let upright = patch_features(&sq.render(f, s, false, false).0, patch, dim);
                ep.semantic.push(upright);
            }
            for (c, poses) in ep.poses.iter_mut().enumerate() {
                poses.push(camera_pose(c, index).to_vec());
            }
            ep.actions.push(padded(&sq.action(f), action_dim, f));
            ep.state.push(padded(&sq.action(f)[..2], state_dim, f));
        }
        per_episode.push(ep);
        from += len;
    }
    if spec.video {
        write_videos(root, spec, v30, &per_episode)?;
    }
    if spec.depth_video {
        write_depth_videos(root, spec, v30, &per_episode)?;
    }
    let columns = |eps: &[EpisodeFrames]| {
        let images = |get: fn(&EpisodeFrames) -> &Vec<Vec<u8>>| -> ArrayRef {
            image_column(&eps.iter().flat_map(|e| get(e).iter().cloned()).collect::<Vec<_>>())
        };
        let rows = |get: fn(&EpisodeFrames) -> &Vec<Vec<f32>>| -> Vec<Vec<f32>> {
            eps.iter().flat_map(|e| get(e).iter().cloned()).collect()
        };
        let frame_index: Vec<i64> = eps.iter().flat_map(|e| 0..e.len as i64).collect();
        let mut columns = vec![
            (action_key, float_list(&rows(|e| &e.actions), action_dim)),
            (state_key, float_list(&rows(|e| &e.state), state_dim)),
            (
                "timestamp",
                Arc::new(Float32Array::from(
                    frame_index.iter().map(|f| *f as f32 / spec.fps as f32).collect::<Vec<_>>(),
                )) as ArrayRef,
            ),
            ("frame_index", int_column(frame_index.clone())),
            (
                "episode_index",
                int_column(eps.iter().flat_map(|e| std::iter::repeat_n(e.index as i64, e.len)).collect()),
            ),
            (
                "index",
                int_column(eps.iter().flat_map(|e| (e.from..e.from + e.len).map(|i| i as i64)).collect()),
            ),
            ("task_index", int_column(vec![0; eps.iter().map(|e| e.len).sum()])),
        ];
        if let Some((patch, dim)) = spec.semantic {
            let width = (s / patch).pow(2) * dim;
            for name in SEMANTICS {
                columns.push((name, float_list(&rows(|e| &e.semantic), width)));
            }
        }
        if layout.is_ours() {
            columns.insert(2, (POSES[0], float_list(&rows(|e| &e.poses[0]), 16)));
            columns.insert(3, (POSES[1], float_list(&rows(|e| &e.poses[1]), 16)));
            if !spec.depth_video {
                columns.insert(4, (DEPTHS[0], images(|e| &e.depth[0])));
                columns.insert(5, (DEPTHS[1], images(|e| &e.depth[1])));
            }
        }
        if !spec.video {
            columns.insert(2, (cameras[0], images(|e| &e.png[0])));
            columns.insert(3, (cameras[1], images(|e| &e.png[1])));
        }
        columns
    };
    if v30 {
        write_parquet(&root.join("data/chunk-000/file-000.parquet"), columns(&per_episode))?;
        // The episode table's segment columns of each video feature: the cameras', and the
        // depth maps' when they are videos.
        let depth_videos = if spec.depth_video { &DEPTHS[..] } else { &[] };
        let video_columns: Vec<[String; 3]> = match layout.is_ours() {
            true => CAMERAS
                .iter()
                .chain(depth_videos)
                .map(|key| {
                    ["chunk_index", "file_index", "from_timestamp"].map(|c| format!("videos/{key}/{c}"))
                })
                .collect(),
            false => Vec::new(),
        };
        let n = spec.episodes;
        let starts: ArrayRef = Arc::new(arrow_array::Float64Array::from(
            per_episode.iter().map(|e| e.from as f64 / spec.fps as f64).collect::<Vec<_>>(),
        ));
        let mut table = vec![
            ("episode_index", int_column((0..n as i64).collect())),
            ("length", int_column(lengths.iter().map(|l| *l as i64).collect())),
            ("dataset_from_index", int_column(per_episode.iter().map(|e| e.from as i64).collect())),
            ("dataset_to_index", int_column(per_episode.iter().map(|e| (e.from + e.len) as i64).collect())),
            ("data/chunk_index", int_column(vec![0; n])),
            ("data/file_index", int_column(vec![0; n])),
        ];
        for [chunk, file, from] in &video_columns {
            table.push((chunk, int_column(vec![0; n])));
            table.push((file, int_column(vec![0; n])));
            table.push((from, starts.clone()));
        }
        write_parquet(&root.join("meta/episodes/chunk-000/file-000.parquet"), table)?;
        let task: ArrayRef = Arc::new(StringArray::from(vec![layout.task()]));
        write_parquet(
            &root.join("meta/tasks.parquet"),
            vec![("task_index", int_column(vec![0])), ("task", task)],
        )?;
    } else {
        let mut episodes_jsonl = String::new();
        for e in per_episode.chunks(1) {
            let (idx, len) = (e[0].index, e[0].len);
            write_parquet(&root.join(format!("data/chunk-000/episode_{idx:06}.parquet")), columns(e))?;
            episodes_jsonl += &format!(
                "{{\"episode_index\": {idx}, \"tasks\": [\"{}\"], \"length\": {len}}}\n",
                layout.task()
            );
        }
        let p = root.join("meta/episodes.jsonl");
        std::fs::write(&p, episodes_jsonl).map_err(io(&p))?;
        let p = root.join("meta/tasks.jsonl");
        std::fs::write(&p, format!("{{\"task_index\": 0, \"task\": \"{}\"}}\n", layout.task()))
            .map_err(io(&p))?;
    }
    Ok(())
}

/// The RGB cameras as mp4: one file per camera holding every episode (v3.0), or one per
/// episode and camera (v2.1).
#[cfg(feature = "video")]
fn write_videos(root: &Path, spec: &GenerateSpec, v30: bool, episodes: &[EpisodeFrames]) -> Result<()> {
    let codec = crate::video::test_encoder()
        .ok_or_else(|| DataError::Config("generate: this FFmpeg has no usable video encoder".into()))?;
    let s = spec.image_size;
    for (c, key) in CAMERAS.iter().enumerate() {
        if v30 {
            let all: Vec<Vec<u8>> = episodes.iter().flat_map(|e| e.rgb[c].iter().cloned()).collect();
            let path = root.join(format!("videos/{key}/chunk-000/file-000.mp4"));
            std::fs::create_dir_all(path.parent().expect("has a parent")).map_err(io(&path))?;
            crate::video::encode_video(&path, s, s, spec.fps, &all, codec)?;
        } else {
            for (e, ep) in episodes.iter().enumerate() {
                let path = root.join(format!("videos/chunk-000/{key}/episode_{e:06}.mp4"));
                std::fs::create_dir_all(path.parent().expect("has a parent")).map_err(io(&path))?;
                crate::video::encode_video(&path, s, s, spec.fps, &ep.rgb[c], codec)?;
            }
        }
    }
    Ok(())
}

#[cfg(not(feature = "video"))]
fn write_videos(_root: &Path, _spec: &GenerateSpec, _v30: bool, _episodes: &[EpisodeFrames]) -> Result<()> {
    Err(DataError::Config("generate: video needs gaussvla-data built with the `video` feature".into()))
}

/// The depth maps as LeRobot depth videos (12-bit codes of LeRobot's default quantiser,
/// lossless HEVC), laid out as [`write_videos`] lays out the cameras.
#[cfg(feature = "video")]
fn write_depth_videos(root: &Path, spec: &GenerateSpec, v30: bool, episodes: &[EpisodeFrames]) -> Result<()> {
    let quantization = crate::lerobot::DepthQuantization::LEROBOT_DEFAULT;
    let codes = |png: &Vec<u8>| -> Result<Vec<u16>> {
        let mm = image::load_from_memory(png)
            .map_err(|e| DataError::Config(format!("generate: a rendered depth map: {e}")))?
            .into_luma16()
            .into_raw();
        Ok(mm.into_iter().map(|d| quantization.code(f64::from(d) / 1000.0)).collect())
    };
    let s = spec.image_size;
    for (c, key) in DEPTHS.iter().enumerate() {
        let encode = |path: std::path::PathBuf, frames: Vec<Vec<u16>>| -> Result<()> {
            std::fs::create_dir_all(path.parent().expect("has a parent")).map_err(io(&path))?;
            Ok(crate::video::encode_codes(&path, s, s, spec.fps, &frames, "libx265")?)
        };
        if v30 {
            let all =
                episodes.iter().flat_map(|e| e.depth[c].iter().map(codes)).collect::<Result<Vec<_>>>()?;
            encode(root.join(format!("videos/{key}/chunk-000/file-000.mp4")), all)?;
        } else {
            for (e, ep) in episodes.iter().enumerate() {
                let frames = ep.depth[c].iter().map(codes).collect::<Result<Vec<_>>>()?;
                encode(root.join(format!("videos/chunk-000/{key}/episode_{e:06}.mp4")), frames)?;
            }
        }
    }
    Ok(())
}

#[cfg(not(feature = "video"))]
fn write_depth_videos(
    _root: &Path,
    _spec: &GenerateSpec,
    _v30: bool,
    _episodes: &[EpisodeFrames],
) -> Result<()> {
    Err(DataError::Config("generate: depth video needs gaussvla-data built with the `video` feature".into()))
}
