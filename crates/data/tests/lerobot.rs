//! LeRobot v3.0 and v2.1 datasets written here with the parquet writer, read back, and every
//! malformation caught with an error naming the file, the episode and the field.

use gaussvla_data::synthetic::{
    action, all_frames, frame_columns, ints, state, write_parquet, write_v21, write_v30, ACTION_DIM,
};
use gaussvla_data::{LeRobotDataset, Version};

fn expected_actions() -> Vec<f32> {
    (0..8).flat_map(action).collect()
}

#[test]
fn a_v30_dataset_reads_back_exactly() {
    let root = write_v30("v30", [(0, 5), (5, 8)], |_| {});
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.info.version, Version::V30);
    assert_eq!(ds.info.fps, 10.0);
    assert_eq!(
        ds.episodes.episodes().iter().map(|e| (e.from, e.to)).collect::<Vec<_>>(),
        vec![(0, 5), (5, 8)]
    );
    assert_eq!(ds.read_feature("action").unwrap(), expected_actions());
    assert_eq!(ds.read_feature("observation.state").unwrap(), (0..8).flat_map(state).collect::<Vec<_>>());
    assert_eq!(ds.tasks, vec!["pick up the cube".to_string()]);
}

#[test]
fn a_v21_dataset_reads_back_exactly() {
    let root = write_v21("v21");
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.info.version, Version::V21);
    assert_eq!(ds.read_feature("action").unwrap(), expected_actions());
    assert_eq!(ds.tasks, vec!["pick up the cube".to_string()]);
}

#[test]
fn tasks_are_looked_up_by_their_task_index_not_their_row() {
    // v2.1: tasks.jsonl in any line order.
    let root = write_v21("tasks-order");
    let tasks = root.join("meta/tasks.jsonl");
    std::fs::write(
        &tasks,
        "{\"task_index\": 1, \"task\": \"open the drawer\"}\n{\"task_index\": 0, \"task\": \"pick\"}\n",
    )
    .unwrap();
    assert_eq!(
        LeRobotDataset::open(&root).unwrap().tasks,
        vec!["pick".to_string(), "open the drawer".into()]
    );
    // A gap, a repeat and a line without its index are refused, naming the file and the line.
    for (text, expected) in [
        (
            "{\"task_index\": 0, \"task\": \"a\"}\n{\"task_index\": 2, \"task\": \"b\"}\n",
            "`task_index` 1 is missing (the next is 2)",
        ),
        (
            "{\"task_index\": 0, \"task\": \"a\"}\n{\"task_index\": 0, \"task\": \"b\"}\n",
            "`task_index` 0 appears twice",
        ),
        (
            "{\"task_index\": 0, \"task\": \"a\"}\n{\"task\": \"b\"}\n",
            "line 2: expected {\"task_index\": integer",
        ),
    ] {
        std::fs::write(&tasks, text).unwrap();
        let e = LeRobotDataset::open(&root).unwrap_err().to_string();
        assert!(e.contains("tasks.jsonl") && e.contains(expected), "{e}");
    }
    // v3.0: rows in any order; a gap is refused.
    let root = write_v30("tasks-v30", [(0, 5), (5, 8)], |_| {});
    let texts = |t: &[&str]| -> arrow_array::ArrayRef {
        std::sync::Arc::new(arrow_array::StringArray::from(t.to_vec()))
    };
    let path = root.join("meta/tasks.parquet");
    write_parquet(&path, vec![("task_index", ints(vec![1, 0])), ("task", texts(&["second", "first"]))]);
    assert_eq!(LeRobotDataset::open(&root).unwrap().tasks, vec!["first".to_string(), "second".into()]);
    write_parquet(&path, vec![("task_index", ints(vec![0, 2])), ("task", texts(&["a", "b"]))]);
    let e = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(e.contains("tasks.parquet") && e.contains("`task_index` 1 is missing"), "{e}");
}

#[test]
fn non_finite_values_name_file_episode_frame_and_field() {
    let root = write_v30("nan", [(0, 5), (5, 8)], |a| a[6][1] = f32::NAN);
    let e = LeRobotDataset::open(&root).unwrap().read_feature("action").unwrap_err().to_string();
    assert!(
        e.contains("file-000.parquet") && e.contains("episode 1, frame 6, field `action`: value 1 is NaN"),
        "{e}"
    );
}

#[test]
fn wrong_widths_missing_features_and_bad_ranges_are_named() {
    let root = write_v30("width", [(0, 5), (5, 8)], |_| {});
    let info = std::fs::read_to_string(root.join("meta/info.json")).unwrap();
    std::fs::write(
        root.join("meta/info.json"),
        info.replace(&format!("\"shape\": [{ACTION_DIM}]"), "\"shape\": [4]"),
    )
    .unwrap();
    let e = LeRobotDataset::open(&root).unwrap().read_feature("action").unwrap_err().to_string();
    assert!(e.contains("episode 0, frame 0, field `action`: 3 values, expected 4"), "{e}");

    let root = write_v30("missing", [(0, 5), (5, 8)], |_| {});
    let e =
        LeRobotDataset::open(&root).unwrap().read_feature("observation.velocity").unwrap_err().to_string();
    assert!(e.contains("info.json") && e.contains("no feature `observation.velocity`"), "{e}");
    let images = std::env::temp_dir().join(format!("gaussvla-lerobot-images-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&images);
    let spec = gaussvla_data::generate::GenerateSpec { episodes: 1, frames: 2, ..Default::default() };
    gaussvla_data::generate::write_dataset(&images, &spec).unwrap();
    let ds = LeRobotDataset::open(&images).unwrap();
    let e = ds.read_feature("observation.images.top").unwrap_err().to_string();
    assert!(e.contains("is image, not numeric"), "{e}");
    let e = ds.read_image_bytes("action").unwrap_err().to_string();
    assert!(e.contains("feature `action` is float32, expected an `image` feature"), "{e}");
    // Written whole beside its place, then renamed: nothing of the temporary directory is left,
    // an empty directory is filled and a non-empty one refused untouched.
    let parent = images.parent().unwrap();
    let leftovers: Vec<_> = std::fs::read_dir(parent)
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| n.starts_with(&format!(".{}.tmp-", images.file_name().unwrap().to_string_lossy())))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    let empty = images.with_file_name(format!("{}-empty", images.file_name().unwrap().to_string_lossy()));
    let _ = std::fs::remove_dir_all(&empty);
    std::fs::create_dir_all(&empty).unwrap();
    gaussvla_data::generate::write_dataset(&empty, &spec).unwrap();
    assert!(LeRobotDataset::open(&empty).is_ok());
    let e = gaussvla_data::generate::write_dataset(&empty, &spec).unwrap_err().to_string();
    assert!(e.contains("exists and is not empty"), "{e}");
    assert!(LeRobotDataset::open(&empty).is_ok());

    // The episode table says 8 frames but one episode's file lacks its last frame.
    let root = write_v21("short");
    let frames: Vec<_> = all_frames().into_iter().filter(|f| f.1 == 1 && f.2 < 2).collect();
    let actions = frames.iter().map(|f| action(f.0)).collect();
    write_parquet(&root.join("data/chunk-000/episode_000001.parquet"), frame_columns(&frames, actions));
    let e = LeRobotDataset::open(&root).unwrap().read_feature("action").unwrap_err().to_string();
    assert!(e.contains("episode 1, frame 7, field `action`: no data file holds this frame"), "{e}");

    let root = write_v30("overlap", [(0, 5), (4, 8)], |_| {});
    let e = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(e.contains("episode 1 (frames 4..8) overlaps"), "{e}");
    let root = write_v30("gap", [(0, 4), (5, 8)], |_| {});
    let e = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(e.contains("frames 4..5 belong to no episode"), "{e}");
}

#[test]
fn truncated_files_and_bad_metadata_are_named() {
    let root = write_v30("truncated", [(0, 5), (5, 8)], |_| {});
    let data = root.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&data).unwrap();
    std::fs::write(&data, &bytes[..bytes.len() / 2]).unwrap();
    let e = LeRobotDataset::open(&root).unwrap().read_feature("action").unwrap_err().to_string();
    assert!(e.contains("file-000.parquet") && e.contains("not a readable parquet file"), "{e}");

    let root = write_v21("badmeta");
    let info = std::fs::read_to_string(root.join("meta/info.json")).unwrap();
    std::fs::write(root.join("meta/info.json"), info.replace("\"v2.1\"", "\"v1.6\"")).unwrap();
    let e = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(
        e.contains("info.json") && e.contains("`codebase_version` Some(\"v1.6\") is not supported"),
        "{e}"
    );
    std::fs::write(root.join("meta/info.json"), info.replace("\"fps\": 10,", "")).unwrap();
    let e = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(e.contains("missing field `fps`"), "{e}");
    std::fs::write(
        root.join("meta/info.json"),
        info.replace("\"total_episodes\": 2", "\"total_episodes\": 3"),
    )
    .unwrap();
    let e = LeRobotDataset::open(&root).unwrap_err().to_string();
    assert!(e.contains("`total_episodes` is 3 but 2 episodes are listed"), "{e}");
}
