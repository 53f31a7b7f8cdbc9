//! Small LeRobot datasets of both formats, written with the parquet writer, for tests and
//! examples: two episodes (5 and 3 frames) of `action` (3) and `observation.state` (2) with
//! known values and the index columns (image and video datasets: `generate`).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::{ArrayRef, Float32Array};

pub const ACTION_DIM: usize = 3;
pub const STATE_DIM: usize = 2;
/// Two episodes of 5 and 3 frames.
pub const LENGTHS: [usize; 2] = [5, 3];

pub fn action(frame: usize) -> Vec<f32> {
    (0..ACTION_DIM).map(|d| frame as f32 + 0.1 * d as f32).collect()
}

pub fn state(frame: usize) -> Vec<f32> {
    (0..STATE_DIM).map(|d| -(frame as f32) - 0.5 * d as f32).collect()
}

pub fn list(rows: Vec<Vec<f32>>, width: usize) -> ArrayRef {
    crate::generate::float_list(&rows, width)
}

pub fn ints(v: Vec<i64>) -> ArrayRef {
    crate::generate::int_column(v)
}

/// Writes one record batch of `columns` to `path` (creating its directory).
pub fn write_parquet(path: &Path, columns: Vec<(&str, ArrayRef)>) {
    crate::generate::write_parquet(path, columns).unwrap();
}

/// The frame columns of frames `frames` (global indices) with the given episode of each.
pub fn frame_columns(
    frames: &[(usize, usize, usize)],
    actions: Vec<Vec<f32>>,
) -> Vec<(&'static str, ArrayRef)> {
    vec![
        ("action", list(actions, ACTION_DIM)),
        ("observation.state", list(frames.iter().map(|f| state(f.0)).collect(), STATE_DIM)),
        (
            "timestamp",
            Arc::new(Float32Array::from(frames.iter().map(|f| f.2 as f32 / 10.0).collect::<Vec<_>>())),
        ),
        ("frame_index", ints(frames.iter().map(|f| f.2 as i64).collect())),
        ("episode_index", ints(frames.iter().map(|f| f.1 as i64).collect())),
        ("index", ints(frames.iter().map(|f| f.0 as i64).collect())),
        ("task_index", ints(frames.iter().map(|_| 0).collect())),
    ]
}

/// (global frame, episode, frame within episode) of every frame.
pub fn all_frames() -> Vec<(usize, usize, usize)> {
    let mut out = Vec::new();
    let mut g = 0;
    for (e, len) in LENGTHS.iter().enumerate() {
        for f in 0..*len {
            out.push((g, e, f));
            g += 1;
        }
    }
    out
}

fn info_json(version: &str, data_path: &str) -> String {
    format!(
        r#"{{"codebase_version": "{version}", "fps": 10, "total_frames": 8, "total_episodes": 2,
            "chunks_size": 1000, "data_path": "{data_path}",
            "features": {{
              "action": {{"dtype": "float32", "shape": [{ACTION_DIM}], "names": null}},
              "observation.state": {{"dtype": "float32", "shape": [{STATE_DIM}], "names": null}},
              "timestamp": {{"dtype": "float32", "shape": [1], "names": null}},
              "frame_index": {{"dtype": "int64", "shape": [1], "names": null}},
              "episode_index": {{"dtype": "int64", "shape": [1], "names": null}},
              "index": {{"dtype": "int64", "shape": [1], "names": null}},
              "task_index": {{"dtype": "int64", "shape": [1], "names": null}}}}}}"#
    )
}

/// An empty dataset directory with `meta/` under the temporary directory.
pub fn fresh(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("gaussvla-lerobot-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("meta")).unwrap();
    dir
}

/// A v3.0 dataset: one data file for both episodes; `edit` may change the actions written.
/// Writes a v3.0 dataset (one data file); `ranges` are the episode table's index ranges and
/// `edit` may change the actions before they are written.
pub fn write_v30(tag: &str, ranges: [(usize, usize); 2], edit: impl Fn(&mut Vec<Vec<f32>>)) -> PathBuf {
    let root = fresh(tag);
    std::fs::write(
        root.join("meta/info.json"),
        info_json("v3.0", "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"),
    )
    .unwrap();
    write_parquet(
        &root.join("meta/episodes/chunk-000/file-000.parquet"),
        vec![
            ("episode_index", ints(vec![0, 1])),
            ("length", ints(ranges.iter().map(|r| (r.1 - r.0) as i64).collect())),
            ("dataset_from_index", ints(ranges.iter().map(|r| r.0 as i64).collect())),
            ("dataset_to_index", ints(ranges.iter().map(|r| r.1 as i64).collect())),
            ("data/chunk_index", ints(vec![0, 0])),
            ("data/file_index", ints(vec![0, 0])),
        ],
    );
    let task: ArrayRef = Arc::new(arrow_array::StringArray::from(vec!["pick up the cube"]));
    write_parquet(&root.join("meta/tasks.parquet"), vec![("task_index", ints(vec![0])), ("task", task)]);
    let frames = all_frames();
    let mut actions: Vec<Vec<f32>> = frames.iter().map(|f| action(f.0)).collect();
    edit(&mut actions);
    write_parquet(&root.join("data/chunk-000/file-000.parquet"), frame_columns(&frames, actions));
    root
}

/// Writes a v2.1 dataset (one data file per episode).
pub fn write_v21(tag: &str) -> PathBuf {
    let root = fresh(tag);
    std::fs::write(
        root.join("meta/info.json"),
        info_json("v2.1", "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"),
    )
    .unwrap();
    std::fs::write(
        root.join("meta/episodes.jsonl"),
        "{\"episode_index\": 0, \"tasks\": [\"pick\"], \"length\": 5}\n{\"episode_index\": 1, \"tasks\": [\"pick\"], \"length\": 3}\n",
    )
    .unwrap();
    std::fs::write(root.join("meta/tasks.jsonl"), "{\"task_index\": 0, \"task\": \"pick up the cube\"}\n")
        .unwrap();
    let frames = all_frames();
    for e in 0..2 {
        let mine: Vec<_> = frames.iter().copied().filter(|f| f.1 == e).collect();
        let actions = mine.iter().map(|f| action(f.0)).collect();
        write_parquet(
            &root.join(format!("data/chunk-000/episode_{e:06}.parquet")),
            frame_columns(&mine, actions),
        );
    }
    root
}
