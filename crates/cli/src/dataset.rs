//! `gaussvla dataset check`: the validation training runs first, and a summary.

use std::fmt::Write;
use std::path::Path;

use anyhow::Result;
use gaussvla_data::{LeRobotDataset, StatsAccumulator};

/// Index columns every LeRobot frame carries; they are checked, not summarised.
const INDEX_COLUMNS: [&str; 5] = ["timestamp", "frame_index", "episode_index", "index", "task_index"];

fn fmt_values(v: &[f64]) -> String {
    let shown: Vec<String> = v.iter().take(8).map(|x| format!("{x:.4}")).collect();
    let more = if v.len() > 8 { format!(", … ({} in all)", v.len()) } else { String::new() };
    format!("[{}{more}]", shown.join(", "))
}

pub fn check(path: &Path) -> Result<String> {
    let ds = LeRobotDataset::open(path)?;
    let info = &ds.info;
    let mut out = String::new();
    let version = &info.codebase_version;
    writeln!(
        out,
        "LeRobot dataset {version} at {}: {} episodes, {} frames, {} fps, {} tasks{}",
        path.display(),
        ds.episodes.episodes().len(),
        info.total_frames,
        info.fps,
        ds.tasks.len(),
        info.robot_type.as_ref().map(|r| format!(", robot {r}")).unwrap_or_default()
    )?;
    let lengths: Vec<usize> = ds.episodes.episodes().iter().map(|e| e.len()).collect();
    let (min, max) = (lengths.iter().min().copied().unwrap_or(0), lengths.iter().max().copied().unwrap_or(0));
    writeln!(out, "episode length: {min} to {max} frames")?;
    for (i, task) in ds.tasks.iter().enumerate().take(5) {
        writeln!(out, "task {i}: {task}")?;
    }
    if ds.tasks.len() > 5 {
        writeln!(out, "… and {} more tasks", ds.tasks.len() - 5)?;
    }
    writeln!(out, "\nfeatures:")?;
    for (name, f) in &info.features {
        let depth = if f.is_depth_map { " (depth map)" } else { "" };
        // A vector's value names: what a robot client maps the policy's actions by.
        let names = f.value_names().map(|n| format!(" {}", n.join(", "))).unwrap_or_default();
        writeln!(out, "  {name:<32} {:<8} {:?}{depth}{names}", f.dtype, f.shape)?;
    }
    writeln!(out, "\nstatistics (one pass over the data files):")?;
    for (name, f) in &info.features {
        if f.is_visual() || INDEX_COLUMNS.contains(&name.as_str()) || !f.dtype.starts_with("float") {
            continue;
        }
        let values = ds.read_feature(name)?;
        let mut acc = StatsAccumulator::new(f.width());
        for frame in values.chunks(f.width()) {
            acc.push(frame);
        }
        let s = acc.finish();
        writeln!(out, "  {name}")?;
        for (label, v) in [("mean", &s.mean), ("std", &s.std), ("min", &s.min), ("max", &s.max)] {
            writeln!(out, "    {label:<5} {}", fmt_values(v))?;
        }
    }
    // (dtype, features checked, what each check covered)
    let mut checked = [
        ("image", 0, info.total_frames, "frames: headers decodable"),
        (
            "video",
            0,
            ds.episodes.episodes().len(),
            "episodes decode at their last frame, every frame's timestamp checked",
        ),
    ];
    for (name, f) in info.features.iter().filter(|(_, f)| f.is_visual()) {
        gaussvla_data::source::check_visual(&ds, name)?;
        checked.iter_mut().filter(|c| c.0 == f.dtype).for_each(|c| c.1 += 1);
    }
    for (kind, count, per, what) in checked.iter().filter(|c| c.1 > 0) {
        writeln!(out, "{kind}s: {count} × {per} {what}, at the sizes info.json gives")?;
    }
    ds.read_task_index()?;
    writeln!(out, "\ncheck: ok")?;
    Ok(out)
}
