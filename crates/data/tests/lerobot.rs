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

/// A v3.0 dataset whose data file has column `name` replaced by `column`.
fn with_data_column(tag: &str, name: &str, column: arrow_array::ArrayRef) -> std::path::PathBuf {
    let root = write_v30(tag, [(0, 5), (5, 8)], |_| {});
    let frames = all_frames();
    let mut columns = frame_columns(&frames, frames.iter().map(|f| action(f.0)).collect());
    columns.iter_mut().filter(|c| c.0 == name).for_each(|c| c.1 = column.clone());
    write_parquet(&root.join("data/chunk-000/file-000.parquet"), columns);
    root
}

/// An `action` column (fixed-size lists of f32) whose rows and values may be null.
fn nullable_actions(rows: Vec<Option<Vec<Option<f32>>>>) -> arrow_array::ArrayRef {
    use arrow_array::builder::{FixedSizeListBuilder, Float32Builder};
    let mut b = FixedSizeListBuilder::new(Float32Builder::new(), ACTION_DIM as i32);
    for row in rows {
        match row {
            Some(values) => {
                values.into_iter().for_each(|v| b.values().append_option(v));
                b.append(true);
            }
            None => {
                (0..ACTION_DIM).for_each(|_| b.values().append_null());
                b.append(false);
            }
        }
    }
    std::sync::Arc::new(b.finish())
}

#[test]
fn nulls_are_refused_naming_file_episode_frame_and_field() {
    let rows = || -> Vec<Option<Vec<Option<f32>>>> {
        (0..8).map(|f| Some(action(f).into_iter().map(Some).collect())).collect()
    };
    // A null row, and a null value in a row, of a fixed-size list feature.
    let mut null_row = rows();
    null_row[6] = None;
    let mut null_value = rows();
    null_value[2].as_mut().unwrap()[1] = None;
    for (tag, actions, expected) in [
        ("null-row", null_row, "episode 1, frame 6, field `action`: null (no value)"),
        ("null-value", null_value, "episode 0, frame 2, field `action`: value 1 is null"),
    ] {
        let root = with_data_column(tag, "action", nullable_actions(actions));
        let e = LeRobotDataset::open(&root).unwrap().read_feature("action").unwrap_err().to_string();
        assert!(e.contains("file-000.parquet") && e.contains(expected), "{e}");
    }
    // The same in a variable-length list column, and in a scalar one.
    let list = arrow_array::ListArray::from_iter_primitive::<arrow_array::types::Float64Type, _, _>(
        (0..8).map(|f| {
            Some(action(f).into_iter().enumerate().map(move |(d, v)| (f != 4 || d != 2).then_some(v as f64)))
        }),
    );
    let root = with_data_column("null-list-value", "action", std::sync::Arc::new(list));
    let e = LeRobotDataset::open(&root).unwrap().read_feature("action").unwrap_err().to_string();
    assert!(e.contains("episode 0, frame 4, field `action`: value 2 is null"), "{e}");
    let timestamps =
        arrow_array::Float32Array::from((0..8).map(|f| (f != 7).then_some(0.1)).collect::<Vec<_>>());
    let root = with_data_column("null-scalar", "timestamp", std::sync::Arc::new(timestamps));
    let e = LeRobotDataset::open(&root).unwrap().read_feature("timestamp").unwrap_err().to_string();
    assert!(e.contains("episode 1, frame 7, field `timestamp`: null (no value)"), "{e}");

    // Null integers: a task index, an episode index, a frame index.
    let nulls = |at: usize, value: i64| -> arrow_array::ArrayRef {
        std::sync::Arc::new(arrow_array::Int64Array::from(
            (0..8).map(|f| (f != at).then_some(if value < 0 { f as i64 } else { value })).collect::<Vec<_>>(),
        ))
    };
    let root = with_data_column("null-task", "task_index", nulls(5, 0));
    let e = LeRobotDataset::open(&root).unwrap().read_task_index().unwrap_err().to_string();
    assert!(
        e.contains("file-000.parquet") && e.contains("episode 1, frame 5, field `task_index`: null"),
        "{e}"
    );
    let episode_of = arrow_array::Int64Array::from(
        all_frames().iter().map(|f| (f.0 != 3).then_some(f.1 as i64)).collect::<Vec<_>>(),
    );
    let root = with_data_column("null-episode", "episode_index", std::sync::Arc::new(episode_of));
    let e = LeRobotDataset::open(&root).unwrap().read_feature("action").unwrap_err().to_string();
    assert!(e.contains("row 3, frame 3, field `action`: `episode_index` is null"), "{e}");
    let root = with_data_column("null-index", "index", nulls(2, -1));
    let e = LeRobotDataset::open(&root).unwrap().read_feature("action").unwrap_err().to_string();
    assert!(e.contains("file-000.parquet") && e.contains("row 2: column `index` is null"), "{e}");

    // In the episode table: a null, a negative value.
    let root = write_v30("null-episode-table", [(0, 5), (5, 8)], |_| {});
    let table = |chunk: Vec<Option<i64>>| {
        vec![
            ("episode_index", ints(vec![0, 1])),
            ("length", ints(vec![5, 3])),
            ("dataset_from_index", ints(vec![0, 5])),
            ("dataset_to_index", ints(vec![5, 8])),
            ("data/chunk_index", std::sync::Arc::new(arrow_array::Int64Array::from(chunk)) as _),
            ("data/file_index", ints(vec![0, 0])),
        ]
    };
    let episodes = root.join("meta/episodes/chunk-000/file-000.parquet");
    for (chunk, expected) in [
        (vec![Some(0), None], "episode 1: column `data/chunk_index` is null"),
        (vec![Some(-1), Some(0)], "episode 0: `data/chunk_index` is -1, must be 0 or more"),
    ] {
        write_parquet(&episodes, table(chunk));
        let e = LeRobotDataset::open(&root).unwrap_err().to_string();
        assert!(e.contains("meta/episodes/chunk-000/file-000.parquet") && e.contains(expected), "{e}");
    }
}

#[test]
fn value_names_and_the_robot_are_read_from_info_json() {
    use gaussvla_data::source::{TrainedDataset, TrainedFeature};
    use gaussvla_data::synthetic::STATE_DIM;
    use serde_json::json;
    let root = write_v30("names", [(0, 5), (5, 8)], |_| {});
    let info = root.join("meta/info.json");
    let text = std::fs::read_to_string(&info).unwrap();
    let names: Vec<String> = (0..ACTION_DIM).map(|i| format!("j{i}.pos")).collect();
    let open_with = |action_names: serde_json::Value, state_names: serde_json::Value| {
        let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
        v["robot_type"] = json!("so101_follower");
        v["features"]["action"]["names"] = action_names;
        v["features"]["observation.state"]["names"] = state_names;
        std::fs::write(&info, v.to_string()).unwrap();
        LeRobotDataset::open(&root).unwrap()
    };
    // A list (LeRobot v3.0) and a one-key object (v2.0's `{"motors": [...]}`).
    let ds = open_with(json!(names), json!({ "motors": names[..STATE_DIM] }));
    assert_eq!(ds.info.robot_type.as_deref(), Some("so101_follower"));
    assert_eq!(ds.info.features["action"].value_names(), Some(names.clone()));
    assert_eq!(ds.info.features["observation.state"].value_names(), Some(names[..STATE_DIM].to_vec()));
    // What does not name each value once names none: too few (openpi's `["state"]`), a name
    // twice, a non-string, no names.
    for bad in [
        json!(["actions"]),
        json!(["a", "a", "b"]),
        json!(["a", 1, "b"]),
        json!(null),
        json!({"a": [], "b": []}),
    ] {
        let ds = open_with(bad.clone(), json!(null));
        assert_eq!(ds.info.features["action"].value_names(), None, "{bad}");
    }

    // A checkpoint's dataset.json, checked against the model's widths.
    let dir = std::env::temp_dir().join(format!("gaussvla-dataset-json-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("dataset.json");
    let record = TrainedDataset {
        fps: 15.0,
        robot_type: Some("so101_follower".into()),
        action: TrainedFeature { key: "action".into(), names: Some(names.clone()) },
        state: Some(TrainedFeature { key: "observation.state".into(), names: None }),
    };
    record.save(&path).unwrap();
    assert_eq!(TrainedDataset::load(&path, ACTION_DIM, STATE_DIM).unwrap(), record);
    for (dims, expected) in [
        ((ACTION_DIM + 1, STATE_DIM), "`action.names` has 3 names, the model's action has 4 values"),
        ((ACTION_DIM, 0), "names a `state`, but the model reads none (proprio_dim = 0)"),
    ] {
        let e = TrainedDataset::load(&path, dims.0, dims.1).unwrap_err();
        assert!(e.starts_with(&path.display().to_string()) && e.contains(expected), "{e}");
    }
    let edited = |edit: &dyn Fn(&mut serde_json::Value)| {
        let mut v = serde_json::to_value(&record).unwrap();
        edit(&mut v);
        std::fs::write(&path, v.to_string()).unwrap();
        TrainedDataset::load(&path, ACTION_DIM, STATE_DIM).unwrap_err()
    };
    assert!(edited(&|v| v["fps"] = json!(0.0)).contains("`fps` must be a positive number, is 0"));
    assert!(edited(&|v| v["action"]["names"] = json!(["a", "a", "b"]))
        .contains("`action.names` names a value twice"));
    assert!(edited(&|v| v["speed"] = json!(1)).contains("unknown field `speed`"));
    std::fs::remove_dir_all(&dir).unwrap();
}
