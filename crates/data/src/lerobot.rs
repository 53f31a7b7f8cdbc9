//! LeRobot datasets (format v3.0, and v2.1 or v2.0) from a local directory: `meta/info.json`, the
//! episode index, tasks, and the numeric features of the data parquet files, validated before
//! any training starts. Every error names the file, and where it applies the episode and the
//! field. Image features are read as their encoded bytes; decoding happens in the loader.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use arrow_array::{
    Array, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array, LargeBinaryArray,
    ListArray, RecordBatch, StructArray,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;

use crate::chunks::{Episode, EpisodeIndex};
use crate::error::{DataError, Result};

/// The dataset format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Version {
    V30,
    V21,
}

/// One feature of `info.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureInfo {
    pub dtype: String,
    pub shape: Vec<usize>,
    /// Axis names (`["height", "width", "channel"]`) or value names (`["shoulder_pan.pos", …]`),
    /// when `info.json` gives them (as a list, or as a one-key object `{"motors": [...]}`, as
    /// LeRobot's v2.0 sets do).
    pub names: Vec<String>,
    pub is_depth_map: bool,
    /// A depth-map video's quantiser (LeRobot 0.6 and later record depth as 12-bit codes).
    pub depth_quantization: Option<DepthQuantization>,
}

/// The codes 0 … [`DepthQuantization::QMAX`] of a LeRobot depth video and the metres they
/// stand for: `depth_min` at 0, `depth_max` at QMAX, log-spaced in depth + `shift` (LeRobot's
/// default) or linear. From the feature's `info` in `info.json` (`video.depth_min`,
/// `video.depth_max`, `video.shift`, `video.use_log`), LeRobot's defaults where absent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthQuantization {
    pub depth_min: f64,
    pub depth_max: f64,
    pub shift: f64,
    pub use_log: bool,
}

impl DepthQuantization {
    /// 12-bit codes.
    pub const QMAX: u16 = 4095;
    /// LeRobot's defaults (`DepthEncoderConfig`).
    pub const LEROBOT_DEFAULT: Self = Self { depth_min: 0.01, depth_max: 10.0, shift: 3.5, use_log: true };

    /// From a feature's `info` object; errors say which field is wrong.
    fn from_info(info: Option<&serde_json::Value>) -> std::result::Result<Self, String> {
        let d = Self::LEROBOT_DEFAULT;
        let number = |key: &str, default: f64| match info.and_then(|i| i.get(key)) {
            None | Some(serde_json::Value::Null) => Ok(default),
            Some(v) => v
                .as_f64()
                .filter(|x| x.is_finite())
                .ok_or_else(|| format!("`info.{key}` must be a number, is {v}")),
        };
        let use_log = match info.and_then(|i| i.get("video.use_log")) {
            None | Some(serde_json::Value::Null) => d.use_log,
            Some(v) => {
                v.as_bool().ok_or_else(|| format!("`info.video.use_log` must be true or false, is {v}"))?
            }
        };
        let q = Self {
            depth_min: number("video.depth_min", d.depth_min)?,
            depth_max: number("video.depth_max", d.depth_max)?,
            shift: number("video.shift", d.shift)?,
            use_log,
        };
        if !(q.depth_min >= 0.0 && q.depth_min < q.depth_max) {
            return Err(format!(
                "`info.video.depth_min` ({}) must be at least 0 and below `info.video.depth_max` ({})",
                q.depth_min, q.depth_max
            ));
        }
        if q.use_log && q.depth_min + q.shift <= 0.0 {
            return Err(format!(
                "`info.video.depth_min` + `info.video.shift` ({} + {}) must be positive for log quantisation",
                q.depth_min, q.shift
            ));
        }
        Ok(q)
    }

    /// ln(depth_min + shift) and ln(depth_max + shift): the log quantiser's ends.
    fn log_bounds(&self) -> (f64, f64) {
        ((self.depth_min + self.shift).ln(), (self.depth_max + self.shift).ln())
    }

    /// The code of a depth in metres (the nearest, clamped to 0 … QMAX), as LeRobot quantises
    /// it when it records.
    pub fn code(&self, metres: f64) -> u16 {
        let norm = if self.use_log {
            let (lo, hi) = self.log_bounds();
            ((metres + self.shift).max(f64::MIN_POSITIVE).ln() - lo) / (hi - lo)
        } else {
            (metres - self.depth_min) / (self.depth_max - self.depth_min)
        };
        (norm * f64::from(Self::QMAX)).round().clamp(0.0, f64::from(Self::QMAX)) as u16
    }

    /// The quantiser's fields as LeRobot writes them into a depth video's `info`.
    pub fn to_info(&self) -> serde_json::Value {
        serde_json::json!({
            "video.depth_min": self.depth_min, "video.depth_max": self.depth_max,
            "video.shift": self.shift, "video.use_log": self.use_log,
        })
    }

    /// The depth in metres of a code (above QMAX read as QMAX), as LeRobot dequantises it.
    pub fn metres(&self, code: u16) -> f32 {
        let norm = f64::from(code.min(Self::QMAX)) / f64::from(Self::QMAX);
        let depth = if self.use_log {
            let (lo, hi) = self.log_bounds();
            (lo + norm * (hi - lo)).exp() - self.shift
        } else {
            self.depth_min + norm * (self.depth_max - self.depth_min)
        };
        depth.clamp(self.depth_min, self.depth_max) as f32
    }
}

impl FeatureInfo {
    /// Values per frame.
    pub fn width(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_visual(&self) -> bool {
        matches!(self.dtype.as_str(), "image" | "video")
    }

    /// The names of a vector feature's values in order, when `info.json` names each of them
    /// once (LeRobot's motor names, `["shoulder_pan.pos", …]`); `None` when it gives no names,
    /// fewer or more than the values, or one twice (openpi's LIBERO set names its 8-D state
    /// `["state"]`).
    pub fn value_names(&self) -> Option<Vec<String>> {
        let unique = self.names.iter().collect::<std::collections::BTreeSet<_>>().len() == self.names.len();
        (self.shape.len() == 1
            && self.names.len() == self.width()
            && unique
            && self.names.iter().all(|n| !n.is_empty()))
        .then(|| self.names.clone())
    }
}

/// Where a frame's row lies: the data file (in the dataset's order) and the row within it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RowLocation {
    pub file: usize,
    pub row: usize,
}

/// The rows of an image column (a struct with `bytes`, or plain binary) as byte slices.
fn binary_rows<'a>(col: &'a dyn Array, name: &str) -> std::result::Result<Vec<Option<&'a [u8]>>, String> {
    let binary = match col.as_any().downcast_ref::<StructArray>() {
        Some(s) => s.column_by_name("bytes").ok_or_else(|| {
            format!("column `{name}` is a struct without a `bytes` field: {:?}", col.data_type())
        })?,
        None => col,
    };
    if let Some(b) = binary.as_any().downcast_ref::<BinaryArray>() {
        Ok((0..b.len()).map(|i| b.is_valid(i).then(|| b.value(i))).collect())
    } else if let Some(b) = binary.as_any().downcast_ref::<LargeBinaryArray>() {
        Ok((0..b.len()).map(|i| b.is_valid(i).then(|| b.value(i))).collect())
    } else {
        Err(format!("column `{name}` must hold image bytes, is {:?}", col.data_type()))
    }
}

/// One episode's part of a video file.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSegment {
    pub file: PathBuf,
    /// Time in the file of the episode's first frame, seconds.
    pub from_timestamp: f64,
}

/// `meta/info.json`.
#[derive(Debug, Clone)]
pub struct DatasetInfo {
    pub version: Version,
    /// `codebase_version` as `info.json` gives it (`v2.0` reads as [`Version::V21`]).
    pub codebase_version: String,
    pub fps: f64,
    /// `robot_type` (`so101_follower`), when `info.json` gives one.
    pub robot_type: Option<String>,
    pub total_frames: usize,
    pub total_episodes: usize,
    pub chunks_size: usize,
    pub data_path: String,
    /// Template of the video files (`videos/{video_key}/chunk-…/file-….mp4`), when any.
    pub video_path: Option<String>,
    pub features: BTreeMap<String, FeatureInfo>,
}

/// A LeRobot dataset opened from `root`, with its metadata checked.
#[derive(Debug, Clone)]
pub struct LeRobotDataset {
    pub root: PathBuf,
    pub info: DatasetInfo,
    pub episodes: EpisodeIndex,
    pub tasks: Vec<String>,
    /// The data files holding the frames, each once.
    data_files: Vec<PathBuf>,
    /// The data file of each episode (by episode index), as the episode index lists it.
    episode_files: BTreeMap<u64, PathBuf>,
}

fn err(file: &Path, message: impl Into<String>) -> DataError {
    DataError::Stats { file: file.display().to_string(), message: message.into() }
}

fn read_json(path: &Path) -> Result<serde_json::Value> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| DataError::Io { path: path.display().to_string(), error: e })?;
    serde_json::from_str(&text).map_err(|e| err(path, format!("not valid JSON: {e}")))
}

fn field<'a>(v: &'a serde_json::Value, name: &str, path: &Path) -> Result<&'a serde_json::Value> {
    v.get(name).ok_or_else(|| err(path, format!("missing field `{name}`")))
}

fn usize_field(v: &serde_json::Value, name: &str, path: &Path) -> Result<usize> {
    field(v, name, path)?
        .as_u64()
        .map(|n| n as usize)
        .ok_or_else(|| err(path, format!("field `{name}` must be a whole number")))
}

/// Fills `{name}` and `{name:03d}`-style placeholders of a LeRobot path template.
fn fill_template(template: &str, values: &[(&str, usize)]) -> String {
    let mut out = template.to_string();
    for (name, value) in values {
        for width in [3usize, 6] {
            out = out.replace(&format!("{{{name}:0{width}d}}"), &format!("{value:0width$}"));
        }
        out = out.replace(&format!("{{{name}}}"), &value.to_string());
    }
    out
}

impl DatasetInfo {
    pub fn read(root: &Path) -> Result<Self> {
        let path = root.join("meta/info.json");
        let v = read_json(&path)?;
        let codebase_version = field(&v, "codebase_version", &path)?.as_str();
        let version = match codebase_version {
            Some("v3.0") => Version::V30,
            // v2.0 (openpi's LIBERO set) has v2.1's files; only its statistics differ (one
            // `stats.json` instead of per-episode ones), and those are computed when absent.
            Some("v2.1" | "v2.0") => Version::V21,
            other => {
                return Err(err(
                    &path,
                    format!("`codebase_version` {other:?} is not supported (v3.0, v2.1 or v2.0)"),
                ))
            }
        };
        let fps = field(&v, "fps", &path)?
            .as_f64()
            .filter(|f| *f > 0.0)
            .ok_or_else(|| err(&path, "`fps` must be a positive number"))?;
        let mut features = BTreeMap::new();
        let map = field(&v, "features", &path)?
            .as_object()
            .ok_or_else(|| err(&path, "`features` must be an object"))?;
        for (name, f) in map {
            let dtype = f
                .get("dtype")
                .and_then(|d| d.as_str())
                .ok_or_else(|| err(&path, format!("feature `{name}` has no `dtype`")))?;
            let shape = f
                .get("shape")
                .and_then(|s| s.as_array())
                .and_then(|s| s.iter().map(|d| d.as_u64().map(|d| d as usize)).collect::<Option<Vec<_>>>())
                .ok_or_else(|| err(&path, format!("feature `{name}` has no integer `shape`")))?;
            // Bounded, so that sizes computed from it cannot overflow (2^32 values per frame is
            // past any image or vector a dataset stores), and not empty.
            match shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)) {
                Some(0) => {
                    return Err(err(&path, format!("feature `{name}`: `shape` {shape:?} holds no values")))
                }
                Some(n) if n <= 1 << 32 => {}
                _ => {
                    return Err(err(
                        &path,
                        format!("feature `{name}`: `shape` {shape:?} holds more than 2^32 values per frame"),
                    ))
                }
            }
            // LeRobot flags depth as `info.is_depth_map`, or (earlier) `video.is_depth_map` in
            // `info` or in `video_info`.
            let is_depth_map =
                ["/info/is_depth_map", "/info/video.is_depth_map", "/video_info/video.is_depth_map"]
                    .iter()
                    .any(|p| f.pointer(p).and_then(|b| b.as_bool()).unwrap_or(false));
            let depth_quantization = match (is_depth_map, dtype) {
                (true, "video") => Some(
                    DepthQuantization::from_info(f.get("info"))
                        .map_err(|e| err(&path, format!("depth video `{name}`: {e}")))?,
                ),
                _ => None,
            };
            let names = match f.get("names") {
                Some(serde_json::Value::Object(o)) if o.len() == 1 => {
                    o.values().next().and_then(|n| n.as_array())
                }
                Some(n) => n.as_array(),
                None => None,
            };
            // Only a list of strings names anything (a list with a non-string names nothing).
            let names = names
                .and_then(|n| n.iter().map(|x| x.as_str().map(str::to_string)).collect::<Option<Vec<_>>>())
                .unwrap_or_default();
            features.insert(
                name.clone(),
                FeatureInfo { dtype: dtype.to_string(), shape, names, is_depth_map, depth_quantization },
            );
        }
        Ok(Self {
            version,
            codebase_version: codebase_version.unwrap_or_default().to_string(),
            fps,
            robot_type: v
                .get("robot_type")
                .and_then(|r| r.as_str())
                .filter(|r| !r.is_empty())
                .map(str::to_string),
            total_frames: usize_field(&v, "total_frames", &path)?,
            total_episodes: usize_field(&v, "total_episodes", &path)?,
            chunks_size: usize_field(&v, "chunks_size", &path)?.max(1),
            data_path: field(&v, "data_path", &path)?
                .as_str()
                .ok_or_else(|| err(&path, "`data_path` must be a string"))?
                .to_string(),
            video_path: v.get("video_path").and_then(|p| p.as_str()).map(str::to_string),
            features,
        })
    }
}

/// Runs parquet's reader on `path`, turning a panic of it into an error naming the file: the
/// parquet crate (60.2) panics on some corrupted files instead of returning an error (found by
/// fuzzing, `docs/fuzzing.md`).
fn parquet_guard<T>(path: &Path, read: impl FnOnce() -> Result<T>) -> Result<T> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(read)).unwrap_or_else(|panic| {
        let what = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_default();
        Err(err(path, format!("not a readable parquet file (corrupted: {what})")))
    })
}

/// Checks the dictionary pages of the named columns against their own size before the reader
/// decodes them: parquet (60.2) sizes a dictionary from its page header's value count alone, so
/// one corrupted header in a file of a few kilobytes makes it allocate gigabytes (found by
/// fuzzing). A dictionary's values are plain-encoded, at least `min_size` bytes each.
fn check_dictionaries(path: &Path, columns: &[&str]) -> Result<()> {
    use parquet::basic::Type as Physical;
    use parquet::column::page::Page;
    use parquet::file::reader::{FileReader, SerializedFileReader};
    let file = File::open(path).map_err(|e| DataError::Io { path: path.display().to_string(), error: e })?;
    let reader = SerializedFileReader::new(file)
        .map_err(|e| err(path, format!("not a readable parquet file: {e}")))?;
    let schema = reader.metadata().file_metadata().schema_descr_ptr();
    let leaves: Vec<usize> = (0..schema.num_columns())
        .filter(|&i| {
            schema.column(i).path().parts().first().is_some_and(|root| columns.contains(&root.as_str()))
        })
        .collect();
    for g in 0..reader.num_row_groups() {
        let group = reader.get_row_group(g).map_err(|e| err(path, format!("row group {g}: {e}")))?;
        for &leaf in &leaves {
            if group.metadata().column(leaf).dictionary_page_offset().is_none() {
                continue;
            }
            let column = schema.column(leaf);
            let min_size = match column.physical_type() {
                Physical::BOOLEAN => 0,
                Physical::INT32 | Physical::FLOAT | Physical::BYTE_ARRAY => 4,
                Physical::INT64 | Physical::DOUBLE => 8,
                Physical::INT96 => 12,
                Physical::FIXED_LEN_BYTE_ARRAY => column.type_length().max(0) as usize,
            };
            let mut pages = group.get_column_page_reader(leaf).map_err(|e| err(path, e.to_string()))?;
            if let Some(Page::DictionaryPage { buf, num_values, .. }) =
                pages.get_next_page().map_err(|e| err(path, format!("unreadable (truncated?): {e}")))?
            {
                if (num_values as usize).saturating_mul(min_size) > buf.len() {
                    return Err(err(
                        path,
                        format!(
                            "not a readable parquet file (corrupted: column `{}`, row group {g}: a dictionary of \
                             {num_values} values in {} bytes)",
                            column.path(),
                            buf.len()
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

/// Reads the named columns of every row of a parquet file as record batches.
fn read_batches(path: &Path, columns: &[&str]) -> Result<Vec<RecordBatch>> {
    parquet_guard(path, || {
        check_dictionaries(path, columns)?;
        read_batches_unguarded(path, columns)
    })
}

fn read_batches_unguarded(path: &Path, columns: &[&str]) -> Result<Vec<RecordBatch>> {
    let file = File::open(path).map_err(|e| DataError::Io { path: path.display().to_string(), error: e })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| err(path, format!("not a readable parquet file: {e}")))?;
    let schema = builder.parquet_schema();
    let arrow_schema = builder.schema().clone();
    let mut roots = Vec::new();
    for c in columns {
        let i = arrow_schema.index_of(c).map_err(|_| err(path, format!("missing column `{c}`")))?;
        roots.push(i);
    }
    let mask = ProjectionMask::roots(schema, roots);
    let reader = builder.with_projection(mask).build().map_err(|e| err(path, e.to_string()))?;
    reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| err(path, format!("unreadable (truncated?): {e}")))
}

/// Task texts of a v3.0 `meta/tasks.parquet`, in `task_index` order. pandas writes the text as
/// the frame's index (`task` or `__index_level_0__`).
fn read_tasks_v30(path: &Path) -> Result<Vec<String>> {
    let text_column = parquet_guard(path, || {
        let file =
            File::open(path).map_err(|e| DataError::Io { path: path.display().to_string(), error: e })?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| err(path, format!("not a readable parquet file: {e}")))?;
        Ok(["task", "__index_level_0__"].into_iter().find(|c| builder.schema().index_of(c).is_ok()))
    })?;
    let mut columns = vec!["task_index"];
    columns.extend(text_column);
    let mut tasks = Vec::new();
    let mut first_row = 0;
    for batch in read_batches(path, &columns)? {
        let index = int_column(&batch, "task_index", path, first_row)?;
        let texts = text_column.and_then(|c| batch.column_by_name(c)).and_then(|c| {
            c.as_any().downcast_ref::<arrow_array::StringArray>().map(|s| {
                (0..s.len()).map(|i| s.is_valid(i).then(|| s.value(i).to_string())).collect::<Vec<_>>()
            })
        });
        for (row, i) in index.iter().enumerate() {
            let text = match texts.as_ref().map(|t| t[row].clone()) {
                None => format!("task {i}"),
                Some(Some(text)) => text,
                Some(None) => {
                    return Err(err(path, format!("row {}: task {i} has a null text", first_row + row)))
                }
            };
            tasks.push((*i, text));
        }
        first_row += batch.num_rows();
    }
    tasks_by_index(path, tasks)
}

/// The task table from its (`task_index`, text) rows in any order: position k holds the text of
/// task k. The indices must be 0, 1, …, N − 1, each once (as LeRobot writes them): a frame's
/// `task_index` is looked up by position, so a gap or a repeat would give frames another task's
/// instruction.
fn tasks_by_index(path: &Path, mut rows: Vec<(i64, String)>) -> Result<Vec<String>> {
    rows.sort_by_key(|(i, _)| *i);
    for (k, (i, _)) in rows.iter().enumerate() {
        if *i != k as i64 {
            let problem = if k > 0 && rows[k - 1].0 == *i {
                format!("`task_index` {i} appears twice")
            } else {
                format!("`task_index` {k} is missing (the next is {i})")
            };
            return Err(err(
                path,
                format!("{problem}: the {} tasks must be numbered 0 to {}", rows.len(), rows.len() - 1),
            ));
        }
    }
    Ok(rows.into_iter().map(|(_, t)| t).collect())
}

/// The int64 column `name` of a batch (nulls kept).
fn int_array<'a>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a Int64Array> {
    let col = batch.column_by_name(name).ok_or_else(|| err(path, format!("missing column `{name}`")))?;
    col.as_any()
        .downcast_ref::<Int64Array>()
        .ok_or_else(|| err(path, format!("column `{name}` must be int64, is {:?}", col.data_type())))
}

/// The int64 column `name` of a batch whose first row is row `first_row` of the file; a null
/// is refused, naming the row.
fn int_column(batch: &RecordBatch, name: &str, path: &Path, first_row: usize) -> Result<Vec<i64>> {
    let ints = int_array(batch, name, path)?;
    match (0..ints.len()).find(|&r| ints.is_null(r)) {
        Some(r) => Err(err(path, format!("row {}: column `{name}` is null", first_row + r))),
        None => Ok(ints.values().to_vec()),
    }
}

/// Value `r` of an int64 column; `None` when null.
fn int_at(ints: &Int64Array, r: usize) -> Option<i64> {
    (r < ints.len() && ints.is_valid(r)).then(|| ints.value(r))
}

/// The float values of a numeric column (float32 or float64, null-aware).
enum Floats<'a> {
    F32(&'a Float32Array),
    F64(&'a Float64Array),
}

impl Floats<'_> {
    fn of(a: &dyn Array) -> Option<Floats<'_>> {
        if let Some(f) = a.as_any().downcast_ref::<Float32Array>() {
            return Some(Floats::F32(f));
        }
        a.as_any().downcast_ref::<Float64Array>().map(Floats::F64)
    }

    /// Value `i`; `None` when null (or past the end).
    fn get(&self, i: usize) -> Option<f64> {
        match self {
            Floats::F32(f) => (i < f.len() && f.is_valid(i)).then(|| f64::from(f.value(i))),
            Floats::F64(f) => (i < f.len() && f.is_valid(i)).then(|| f.value(i)),
        }
    }

    /// Values `range` as one row, or the position (within the row) of a null.
    fn row<T>(
        &self,
        range: std::ops::Range<usize>,
        conv: fn(f64) -> T,
    ) -> std::result::Result<Vec<T>, String> {
        let start = range.start;
        range.map(|i| self.get(i).map(conv).ok_or_else(|| format!("value {} is null", i - start))).collect()
    }
}

/// A null row of a numeric column.
const NULL_ROW: &str = "null (no value)";

/// Each row's values of a numeric column, or what is wrong with the row.
type FloatRows<T> = Vec<std::result::Result<Vec<T>, String>>;

/// Each row's float values of a numeric feature column (scalars, fixed-size lists or lists of
/// float32 or float64, as f32), or what is wrong with the row: null, or holding a null value.
/// `None` when the column does not hold floats.
fn float_rows(col: &dyn Array) -> Option<FloatRows<f32>> {
    float_rows_as(col, |v| v as f32)
}

/// [`float_rows`] with each value turned by `conv` (from f64, exact for float32 columns).
fn float_rows_as<T>(col: &dyn Array, conv: fn(f64) -> T) -> Option<FloatRows<T>> {
    if let Some(l) = col.as_any().downcast_ref::<FixedSizeListArray>() {
        let w = l.value_length().max(0) as usize;
        let values = Floats::of(l.values().as_ref())?;
        return Some(
            (0..l.len())
                .map(|r| match l.is_null(r) {
                    true => Err(NULL_ROW.to_string()),
                    false => {
                        let start = l.value_offset_at(r);
                        values.row(start..start + w, conv)
                    }
                })
                .collect(),
        );
    }
    fn list_rows<O: arrow_array::OffsetSizeTrait, T>(
        l: &arrow_array::GenericListArray<O>,
        conv: fn(f64) -> T,
    ) -> Option<FloatRows<T>> {
        let values = Floats::of(l.values().as_ref())?;
        let offsets = l.value_offsets();
        Some(
            (0..l.len())
                .map(|r| match l.is_null(r) {
                    true => Err(NULL_ROW.to_string()),
                    false => {
                        let (a, b) = (offsets[r].as_usize(), offsets[r + 1].as_usize());
                        values.row(a..b.max(a), conv)
                    }
                })
                .collect(),
        )
    }
    if let Some(l) = col.as_any().downcast_ref::<ListArray>() {
        return list_rows(l, conv);
    }
    if let Some(l) = col.as_any().downcast_ref::<arrow_array::LargeListArray>() {
        return list_rows(l, conv);
    }
    let values = Floats::of(col)?;
    Some(
        (0..col.len())
            .map(|r| values.get(r).map(|v| vec![conv(v)]).ok_or_else(|| NULL_ROW.to_string()))
            .collect(),
    )
}

/// The `episode_index` and the int64 `columns` of each row of a v3.0 episode-table batch whose
/// first row is row `first_row` of the file: nulls and negative values are refused, naming the
/// row or its episode and the column.
fn episode_rows(
    batch: &RecordBatch,
    columns: &[&str],
    path: &Path,
    first_row: usize,
) -> Result<Vec<(u64, Vec<usize>)>> {
    let index = int_array(batch, "episode_index", path)?;
    let arrays = columns.iter().map(|c| int_array(batch, c, path)).collect::<Result<Vec<_>>>()?;
    (0..batch.num_rows())
        .map(|r| {
            let row = first_row + r;
            let episode = match int_at(index, r) {
                Some(e) => u64::try_from(e)
                    .map_err(|_| err(path, format!("row {row}: `episode_index` {e} is negative")))?,
                None => return Err(err(path, format!("row {row}: column `episode_index` is null"))),
            };
            let values = columns
                .iter()
                .zip(&arrays)
                .map(|(c, a)| match int_at(a, r) {
                    Some(v) => usize::try_from(v).map_err(|_| {
                        err(path, format!("episode {episode}: `{c}` is {v}, must be 0 or more"))
                    }),
                    None => Err(err(path, format!("episode {episode}: column `{c}` is null"))),
                })
                .collect::<Result<Vec<_>>>()?;
            Ok((episode, values))
        })
        .collect()
}

impl LeRobotDataset {
    /// Opens and checks the metadata: info, episodes (contiguous, non-overlapping index
    /// ranges covering every frame) and tasks.
    pub fn open(root: &Path) -> Result<Self> {
        let info = DatasetInfo::read(root)?;
        let (episodes, mut data_files, tasks) = match info.version {
            Version::V30 => Self::episodes_v30(root, &info)?,
            Version::V21 => Self::episodes_v21(root, &info)?,
        };
        if episodes.len() != info.total_episodes {
            return Err(err(
                &root.join("meta/info.json"),
                format!(
                    "`total_episodes` is {} but {} episodes are listed",
                    info.total_episodes,
                    episodes.len()
                ),
            ));
        }
        // `episodes` and `data_files` are parallel: each episode's data file.
        let episode_files = episodes.iter().map(|e| e.index).zip(data_files.iter().cloned()).collect();
        let index = EpisodeIndex::new(episodes, info.total_frames)?;
        data_files.sort();
        data_files.dedup();
        Ok(Self { root: root.to_path_buf(), info, episodes: index, tasks, data_files, episode_files })
    }

    /// The parquet files of a v3.0 episode table.
    fn episode_files_v30(root: &Path) -> Result<Vec<PathBuf>> {
        let dir = root.join("meta/episodes");
        let mut files = Vec::new();
        for chunk in std::fs::read_dir(&dir)
            .map_err(|e| DataError::Io { path: dir.display().to_string(), error: e })?
        {
            let chunk =
                chunk.map_err(|e| DataError::Io { path: dir.display().to_string(), error: e })?.path();
            for f in std::fs::read_dir(&chunk)
                .map_err(|e| DataError::Io { path: chunk.display().to_string(), error: e })?
            {
                let f = f.map_err(|e| DataError::Io { path: chunk.display().to_string(), error: e })?.path();
                if f.extension().is_some_and(|e| e == "parquet") {
                    files.push(f);
                }
            }
        }
        files.sort();
        Ok(files)
    }

    fn episodes_v30(root: &Path, info: &DatasetInfo) -> Result<(Vec<Episode>, Vec<PathBuf>, Vec<String>)> {
        let files = Self::episode_files_v30(root)?;
        let cols =
            ["length", "dataset_from_index", "dataset_to_index", "data/chunk_index", "data/file_index"];
        let mut episodes = Vec::new();
        let mut data = Vec::new();
        for f in &files {
            let mut first_row = 0;
            let mut columns = vec!["episode_index"];
            columns.extend(cols);
            for batch in read_batches(f, &columns)? {
                // One row per episode: its index and the columns of `cols`, in order.
                for (index, r) in episode_rows(&batch, &cols, f, first_row)? {
                    let (from, to) = (r[1], r[2]);
                    if r[0] != to.saturating_sub(from) {
                        return Err(err(
                            f,
                            format!(
                                "episode {index}: `length` {} disagrees with index range {from}..{to}",
                                r[0]
                            ),
                        ));
                    }
                    let episode = Episode { index, from, to };
                    let file = root
                        .join(fill_template(&info.data_path, &[("chunk_index", r[3]), ("file_index", r[4])]));
                    episodes.push(episode);
                    data.push(file);
                }
                first_row += batch.num_rows();
            }
        }
        let tasks_path = root.join("meta/tasks.parquet");
        let tasks = if tasks_path.is_file() { read_tasks_v30(&tasks_path)? } else { Vec::new() };
        Ok((episodes, data, tasks))
    }

    fn episodes_v21(root: &Path, info: &DatasetInfo) -> Result<(Vec<Episode>, Vec<PathBuf>, Vec<String>)> {
        let path = root.join("meta/episodes.jsonl");
        let text = std::fs::read_to_string(&path)
            .map_err(|e| DataError::Io { path: path.display().to_string(), error: e })?;
        let mut rows = Vec::new();
        for (line_no, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
            let v: serde_json::Value =
                serde_json::from_str(line).map_err(|e| err(&path, format!("line {}: {e}", line_no + 1)))?;
            let idx = v
                .get("episode_index")
                .and_then(|x| x.as_u64())
                .ok_or_else(|| err(&path, format!("line {}: missing `episode_index`", line_no + 1)))?;
            let len = v.get("length").and_then(|x| x.as_u64()).ok_or_else(|| {
                err(&path, format!("line {}: episode {idx}: missing `length`", line_no + 1))
            })?;
            rows.push((idx, len as usize));
        }
        rows.sort();
        let mut from = 0usize;
        let mut episodes = Vec::new();
        let mut data = Vec::new();
        for (idx, len) in rows {
            // Checked: a `length` of 2⁶⁴ − 1 (found by fuzzing) would overflow the frame count.
            let to = from.checked_add(len).ok_or_else(|| {
                err(&path, format!("episode {idx}: `length` {len} takes the frame count past any dataset's"))
            })?;
            let episode = Episode { index: idx, from, to };
            let chunk = idx as usize / info.chunks_size;
            let file = root.join(fill_template(
                &info.data_path,
                &[("episode_chunk", chunk), ("episode_index", idx as usize)],
            ));
            episodes.push(episode);
            data.push(file);
            from = to;
        }
        let tasks_path = root.join("meta/tasks.jsonl");
        let tasks = match std::fs::read_to_string(&tasks_path) {
            Ok(t) => {
                let rows = t
                    .lines()
                    .enumerate()
                    .filter(|(_, l)| !l.trim().is_empty())
                    .map(|(n, l)| {
                        let line = |m: String| err(&tasks_path, format!("line {}: {m}", n + 1));
                        let v: serde_json::Value =
                            serde_json::from_str(l).map_err(|e| line(e.to_string()))?;
                        let index = v.get("task_index").and_then(|i| i.as_i64());
                        let text = v.get("task").and_then(|t| t.as_str());
                        match (index, text) {
                            (Some(i), Some(t)) => Ok((i, t.to_string())),
                            _ => Err(line("expected {\"task_index\": integer, \"task\": text}".into())),
                        }
                    })
                    .collect::<Result<Vec<_>>>()?;
                tasks_by_index(&tasks_path, rows)?
            }
            Err(_) => Vec::new(),
        };
        Ok((episodes, data, tasks))
    }

    /// Every frame of a numeric feature (frames × width, row-major), checked: present, float,
    /// of the width `info.json` gives, finite, and stored in frame order with the episode
    /// indices of the episode table.
    pub fn read_feature(&self, name: &str) -> Result<Vec<f32>> {
        let feature = self.feature(name)?;
        if feature.is_visual() {
            return Err(err(
                &self.info_path(),
                format!("feature `{name}` is {}, not numeric", feature.dtype),
            ));
        }
        let width = feature.width();
        let rows = self.read_rows(name, |_, col| {
            let rows = float_rows(col)
                .ok_or_else(|| format!("column `{name}` must hold floats, is {:?}", col.data_type()))?;
            Ok(rows
                .into_iter()
                .map(|row| {
                    let row = row?;
                    if row.len() != width {
                        return Err(format!(
                            "{} values, expected {width} (shape {:?})",
                            row.len(),
                            feature.shape
                        ));
                    }
                    match row.iter().position(|v| !v.is_finite()) {
                        Some(i) => Err(format!("value {i} is {}", row[i])),
                        None => Ok(row),
                    }
                })
                .collect())
        })?;
        Ok(rows.concat())
    }

    /// The `task_index` of every frame, checked against the task table when there is one.
    pub fn read_task_index(&self) -> Result<Vec<usize>> {
        let tasks = self.tasks.len();
        self.read_rows("task_index", |_, col| {
            let ints = col
                .as_any()
                .downcast_ref::<Int64Array>()
                .ok_or_else(|| format!("column `task_index` must be int64, is {:?}", col.data_type()))?;
            Ok((0..ints.len())
                .map(|r| match int_at(ints, r).map(usize::try_from) {
                    None => Err("null (no task)".to_string()),
                    Some(Ok(t)) if tasks == 0 || t < tasks => Ok(t),
                    _ => Err(format!("`task_index` {} is not one of the {tasks} tasks", ints.value(r))),
                })
                .collect())
        })
    }

    /// The encoded bytes (PNG, JPEG or TIFF) of every frame of an `image` feature, stored in
    /// the parquet as a struct of `bytes` and `path` (or as plain binary).
    pub fn read_image_bytes(&self, name: &str) -> Result<Vec<Vec<u8>>> {
        self.image_rows(name, |bytes, _| Ok(bytes.to_vec()))
    }

    /// `f` of every frame's encoded image of an `image` feature and of where its row lies
    /// (keep the bytes, or only check them and keep the location).
    pub fn image_rows<T>(
        &self,
        name: &str,
        mut f: impl FnMut(&[u8], RowLocation) -> std::result::Result<T, String>,
    ) -> Result<Vec<T>> {
        let feature = self.feature(name)?;
        if feature.dtype != "image" {
            return Err(err(
                &self.info_path(),
                format!("feature `{name}` is {}, expected an `image` feature", feature.dtype),
            ));
        }
        self.read_rows(name, |at, col| {
            Ok(binary_rows(col, name)?
                .into_iter()
                .enumerate()
                .map(|(r, bytes)| match bytes {
                    Some(bytes) if !bytes.is_empty() => {
                        f(bytes, RowLocation { file: at.file, row: at.row + r })
                    }
                    _ => Err("no image bytes (null or empty)".to_string()),
                })
                .collect())
        })
    }

    /// The encoded image of feature `name` in the row at `at`, read from its data file alone
    /// (only the row group holding it, only the pages holding the row).
    pub fn read_image_at(&self, name: &str, at: RowLocation) -> Result<Vec<u8>> {
        let path = self.data_files.get(at.file).ok_or_else(|| err(&self.info_path(), "no such data file"))?;
        // The location came from `image_rows`, whose pass over the column checked its
        // dictionaries (`check_dictionaries`); the per-sample read need not again.
        parquet_guard(path, || Self::read_image_unguarded(path, name, at))
    }

    fn read_image_unguarded(path: &Path, name: &str, at: RowLocation) -> Result<Vec<u8>> {
        use parquet::arrow::arrow_reader::{RowSelection, RowSelector};
        let file =
            File::open(path).map_err(|e| DataError::Io { path: path.display().to_string(), error: e })?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| err(path, format!("not a readable parquet file: {e}")))?;
        // The row group holding the row, and the index of its first row.
        let mut first = 0usize;
        let mut found = None;
        for (g, meta) in builder.metadata().row_groups().iter().enumerate() {
            let rows = meta.num_rows().max(0) as usize;
            if at.row < first + rows {
                found = Some((g, first));
                break;
            }
            first += rows;
        }
        let (group, first) = found.ok_or_else(|| err(path, format!("row {} is not in the file", at.row)))?;
        let column =
            builder.schema().index_of(name).map_err(|_| err(path, format!("missing column `{name}`")))?;
        let mask = ProjectionMask::roots(builder.parquet_schema(), [column]);
        let selection = RowSelection::from(vec![RowSelector::skip(at.row - first), RowSelector::select(1)]);
        let reader = builder
            .with_row_groups(vec![group])
            .with_projection(mask)
            .with_row_selection(selection)
            .build()
            .map_err(|e| err(path, e.to_string()))?;
        let unreadable =
            |e: &dyn std::fmt::Display| err(path, format!("row {}, field `{name}`: unreadable: {e}", at.row));
        for batch in reader {
            let batch = batch.map_err(|e| unreadable(&e))?;
            if let Some(col) = batch.column_by_name(name) {
                if let Some(Some(bytes)) =
                    binary_rows(col.as_ref(), name).map_err(|e| unreadable(&e))?.first()
                {
                    return Ok(bytes.to_vec());
                }
            }
        }
        Err(unreadable(&"no image bytes"))
    }

    /// The data file holding episode `episode`'s frames (the dataset's directory for an episode
    /// it does not list), to name in errors about its frames.
    pub fn data_file_of(&self, episode: u64) -> &Path {
        self.episode_files.get(&episode).map_or(&self.root, PathBuf::as_path)
    }

    /// Bytes of the data parquet files on disk.
    pub fn data_bytes(&self) -> u64 {
        self.data_files.iter().filter_map(|f| std::fs::metadata(f).ok()).map(|m| m.len()).sum()
    }

    /// Where each episode's frames of the `video` feature `key` lie: the file and the time of
    /// the episode's first frame in it (v3.0 packs episodes into shared files; v2.1 has one
    /// file per episode, starting at 0).
    pub fn video_segments(&self, key: &str) -> Result<BTreeMap<u64, VideoSegment>> {
        let template = self.info.video_path.as_deref().ok_or_else(|| {
            err(&self.info_path(), format!("feature `{key}` is a video but info.json has no `video_path`"))
        })?;
        let template = template.replace("{video_key}", key);
        let mut out = BTreeMap::new();
        match self.info.version {
            Version::V30 => {
                let chunk = format!("videos/{key}/chunk_index");
                let file = format!("videos/{key}/file_index");
                let from = format!("videos/{key}/from_timestamp");
                for f in Self::episode_files_v30(&self.root)? {
                    let mut first_row = 0;
                    for batch in read_batches(&f, &["episode_index", &chunk, &file, &from])? {
                        let rows = episode_rows(&batch, &[&chunk, &file], &f, first_row)?;
                        first_row += batch.num_rows();
                        let col = batch
                            .column_by_name(&from)
                            .ok_or_else(|| err(&f, format!("missing column `{from}`")))?;
                        let starts = float_rows_as(col.as_ref(), |v| v)
                            .filter(|s| s.len() == rows.len())
                            .ok_or_else(|| {
                                err(
                                    &f,
                                    format!(
                                        "column `{from}` must hold one time in seconds (float) per episode, is {:?}",
                                        col.data_type()
                                    ),
                                )
                            })?;
                        for ((e, c), start) in rows.into_iter().zip(starts) {
                            let at = |m: String| err(&f, format!("episode {e}: column `{from}`: {m}"));
                            let start = match start.map_err(at)?[..] {
                                [t] if t.is_finite() && t >= 0.0 => t,
                                [t] => {
                                    return Err(at(format!("{t} is not a time in the file (finite, ≥ 0 s)")))
                                }
                                ref v => {
                                    return Err(at(format!(
                                        "{} values, expected one time in seconds",
                                        v.len()
                                    )))
                                }
                            };
                            let path = self.root.join(fill_template(
                                &template,
                                &[("chunk_index", c[0]), ("file_index", c[1])],
                            ));
                            let segment = VideoSegment { file: path, from_timestamp: start };
                            if out.insert(e, segment).is_some() {
                                return Err(err(&f, format!("episode {e} is listed twice")));
                            }
                        }
                    }
                }
            }
            Version::V21 => {
                for e in self.episodes.episodes() {
                    let path = self.root.join(fill_template(
                        &template,
                        &[
                            ("episode_chunk", e.index as usize / self.info.chunks_size),
                            ("episode_index", e.index as usize),
                        ],
                    ));
                    out.insert(e.index, VideoSegment { file: path, from_timestamp: 0.0 });
                }
            }
        }
        if let Some(e) = self.episodes.episodes().iter().find(|e| !out.contains_key(&e.index)) {
            return Err(err(
                &self.info_path(),
                format!("episode {}: no video segment for feature `{key}`", e.index),
            ));
        }
        Ok(out)
    }

    fn info_path(&self) -> PathBuf {
        self.root.join("meta/info.json")
    }

    /// The feature `name` of `info.json`.
    pub fn feature(&self, name: &str) -> Result<&FeatureInfo> {
        self.info.features.get(name).ok_or_else(|| {
            let known: Vec<&str> = self.info.features.keys().map(String::as_str).collect();
            err(&self.info_path(), format!("no feature `{name}` (features: {})", known.join(", ")))
        })
    }

    /// One value per frame of column `name`, from every data file: `extract` turns a batch's
    /// column into one value (or a problem) per row; rows are placed by their `index`, which
    /// must be in range, belong to the episode the row names, and occur exactly once.
    fn read_rows<T>(
        &self,
        name: &str,
        mut extract: impl FnMut(
            RowLocation,
            &dyn Array,
        ) -> std::result::Result<Vec<std::result::Result<T, String>>, String>,
    ) -> Result<Vec<T>> {
        let total = self.info.total_frames;
        let mut out: Vec<Option<T>> = (0..total).map(|_| None).collect();
        for (file_index, file) in self.data_files.iter().enumerate() {
            let mut first_row = 0;
            for batch in read_batches(file, &[name, "index", "episode_index"])? {
                let at = RowLocation { file: file_index, row: first_row };
                let index = int_column(&batch, "index", file, first_row)?;
                let episode_index = int_array(&batch, "episode_index", file)?;
                let col = batch
                    .column_by_name(name)
                    .ok_or_else(|| err(file, format!("missing column `{name}`")))?;
                let values = extract(at, col.as_ref()).map_err(|m| err(file, m))?;
                for (r, value) in values.into_iter().enumerate() {
                    let frame = index[r];
                    let ep = int_at(episode_index, r).ok_or_else(|| {
                        err(
                            file,
                            format!(
                                "row {}, frame {frame}, field `{name}`: `episode_index` is null",
                                first_row + r
                            ),
                        )
                    })?;
                    let at = format!("episode {ep}, frame {frame}, field `{name}`");
                    let value = value.map_err(|m| err(file, format!("{at}: {m}")))?;
                    let frame = usize::try_from(frame)
                        .ok()
                        .filter(|f| *f < total)
                        .ok_or_else(|| err(file, format!("{at}: `index` {frame} outside 0..{total}")))?;
                    match self.episodes.episode_of(frame) {
                        Some(e) if e.index as i64 == ep => {}
                        _ => {
                            return Err(err(
                                file,
                                format!(
                                    "{at}: frame {frame} does not belong to episode {ep} in the episode table"
                                ),
                            ))
                        }
                    }
                    if out[frame].replace(value).is_some() {
                        return Err(err(file, format!("{at}: frame {frame} is stored twice")));
                    }
                }
                first_row += batch.num_rows();
            }
        }
        out.into_iter()
            .enumerate()
            .map(|(frame, v)| {
                v.ok_or_else(|| {
                    let ep = self.episodes.episode_of(frame).map_or(0, |e| e.index);
                    err(
                        &self.root.join(&self.info.data_path),
                        format!("episode {ep}, frame {frame}, field `{name}`: no data file holds this frame"),
                    )
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_templates_are_filled() {
        let t = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
        assert_eq!(
            fill_template(t, &[("chunk_index", 0), ("file_index", 12)]),
            "data/chunk-000/file-012.parquet"
        );
        let t = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet";
        assert_eq!(
            fill_template(t, &[("episode_chunk", 1), ("episode_index", 1234)]),
            "data/chunk-001/episode_001234.parquet"
        );
    }
}
