//! Crash safety of checkpoints: a training run killed at each step of a checkpoint write (through
//! the failpoints of `gaussvla_model::failpoint`, which abort the process as `kill -9` would)
//! leaves `latest` naming a complete checkpoint that loads, and `--resume` then finishes the run
//! with exactly the losses of a run that was never interrupted.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod common;

fn gaussvla(args: &[&str], failpoint: Option<&str>) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_gaussvla"));
    cmd.args(args).env_remove(gaussvla_model::failpoint::ENV);
    if let Some(point) = failpoint {
        cmd.env(gaussvla_model::failpoint::ENV, point);
    }
    cmd.output().expect("run gaussvla")
}

fn ok(out: &Output) -> String {
    assert!(out.status.success(), "failed: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A training config of 8 steps with a checkpoint every 2, writing to `dir/run`.
fn config(dir: &Path, data: &Path) -> PathBuf {
    let text = common::example_config(&[
        ("../runs/demo-data", data.to_str().unwrap()),
        ("../runs/demo", "run"),
        ("steps = 300", "steps = 8"),
        ("batch_size = 32", "batch_size = 4"),
        ("log_every = 25", "log_every = 1"),
        ("val_every = 100", "val_every = 4"),
        ("checkpoint_every = 100", "checkpoint_every = 2"),
    ]);
    let path = dir.join("train.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// The (step, split, loss) of each metrics line.
fn losses(run: &Path) -> Vec<(u64, String, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (
                v["step"].as_u64().unwrap(),
                v["split"].as_str().unwrap().to_string(),
                v["loss"].as_f64().unwrap(),
            )
        })
        .collect()
}

#[test]
fn a_run_killed_while_writing_a_checkpoint_resumes_from_the_previous_one() {
    let root = std::env::temp_dir().join(format!("gaussvla-crash-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let data = root.join("data");
    ok(&gaussvla(&["dataset", "generate", data.to_str().unwrap(), "--episodes", "6", "--frames", "6"], None));

    let reference = root.join("reference");
    std::fs::create_dir_all(&reference).unwrap();
    ok(&gaussvla(&["train", "--config", config(&reference, &data).to_str().unwrap()], None));
    let expected = losses(&reference.join("run"));
    assert_eq!(expected.iter().filter(|l| l.1 == "train").count(), 8);

    // The second checkpoint (step 4) is cut short at each point of its writing.
    let points = [
        "write-partial:model.safetensors@2",
        "write:model.safetensors@2",
        "write-partial:training_state.safetensors@2",
        "write:train_config.toml@3",
        "checkpoint:before-rename@2",
        "checkpoint:before-latest@2",
        "write-partial:latest@2",
        "write:latest@2",
    ];
    for point in points {
        let dir = root.join(point.replace([':', '@', '.'], "-"));
        std::fs::create_dir_all(&dir).unwrap();
        let cfg = config(&dir, &data);
        let run = dir.join("run");
        let crashed = gaussvla(&["train", "--config", cfg.to_str().unwrap()], Some(point));
        let stderr = String::from_utf8_lossy(&crashed.stderr);
        assert!(!crashed.status.success() && stderr.contains("crashing at"), "{point}: {stderr}");

        // `latest` names the checkpoint of step 2, complete: it loads and describes itself.
        let latest = std::fs::read_to_string(run.join("latest")).unwrap();
        assert_eq!(latest.trim(), "step-0000002", "{point}");
        let checkpoint = run.join("checkpoints").join(latest.trim());
        let info = ok(&gaussvla(&["info", "--checkpoint", checkpoint.to_str().unwrap()], None));
        assert!(info.contains("total"), "{point}: {info}");

        let resumed = ok(&gaussvla(&["train", "--config", cfg.to_str().unwrap(), "--resume"], None));
        assert!(resumed.contains("steps 2..8"), "{point}: {resumed}");
        assert_eq!(losses(&run), expected, "{point}: the resumed run's losses differ");
        // Nothing is left of the cut-short write but the finished checkpoints.
        let mut left: Vec<String> = std::fs::read_dir(run.join("checkpoints"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        left.sort();
        assert_eq!(left, ["step-0000002", "step-0000004", "step-0000006", "step-0000008"], "{point}");
    }

    // Killed before its first checkpoint: `--resume` starts from step 0.
    let dir = root.join("before-first");
    std::fs::create_dir_all(&dir).unwrap();
    let cfg = config(&dir, &data);
    let crashed = gaussvla(&["train", "--config", cfg.to_str().unwrap()], Some("checkpoint:before-rename"));
    assert!(!crashed.status.success());
    assert!(!dir.join("run/latest").exists());
    let resumed = ok(&gaussvla(&["train", "--config", cfg.to_str().unwrap(), "--resume"], None));
    assert!(resumed.contains("steps 0..8"), "{resumed}");
    assert_eq!(losses(&dir.join("run")), expected);
    let _ = std::fs::remove_dir_all(&root);
}

/// `gaussvla init` over an existing checkpoint, killed while writing each file and just before
/// the directory is put in place, leaves the old checkpoint whole; finished, it replaces it whole.
#[test]
fn an_interrupted_init_leaves_the_old_checkpoint_whole() {
    let root = std::env::temp_dir().join(format!("gaussvla-crash-init-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let ckpt = root.join("ckpt");
    let ckpt_arg = ckpt.to_str().unwrap();
    ok(&gaussvla(&["init", "--preset", "tiny", "--seed", "1", "--out", ckpt_arg], None));
    let files = |dir: &Path| -> Vec<(String, Vec<u8>)> {
        let mut files: Vec<_> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| {
                let e = e.unwrap();
                (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap())
            })
            .collect();
        files.sort();
        files
    };
    let before = files(&ckpt);
    assert_eq!(before.len(), 2);
    for point in
        ["write-partial:model.safetensors", "write:model.safetensors", "write:config.json", "dir:ckpt"]
    {
        let out = gaussvla(
            &["init", "--preset", "tiny", "--set", "d_model=64", "--seed", "2", "--out", ckpt_arg],
            Some(point),
        );
        assert!(!out.status.success(), "{point}: the failpoint did not stop init");
        assert!(files(&ckpt) == before, "{point}: the old checkpoint changed");
    }
    ok(&gaussvla(
        &["init", "--preset", "tiny", "--set", "d_model=64", "--seed", "2", "--out", ckpt_arg],
        None,
    ));
    let after = files(&ckpt);
    assert_eq!(after.len(), 2);
    assert!(after.iter().zip(&before).all(|(a, b)| a.0 == b.0 && a.1 != b.1), "not every file was replaced");
    ok(&gaussvla(&["info", "--checkpoint", ckpt_arg], None));
    // A directory with other files in it is refused, not replaced: nothing is lost.
    std::fs::write(ckpt.join("notes.txt"), "mine").unwrap();
    let out = gaussvla(&["init", "--preset", "tiny", "--out", ckpt_arg], None);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success()
            && err.contains("holds files other than config.json and model.safetensors (notes.txt)"),
        "{err}"
    );
    assert_eq!(std::fs::read_to_string(ckpt.join("notes.txt")).unwrap(), "mine");
    assert!(files(&ckpt).iter().filter(|f| f.0 != "notes.txt").eq(after.iter()));
    let out = gaussvla(&["init", "--preset", "tiny", "--out", root.to_str().unwrap()], None);
    assert!(!out.status.success(), "init over the folder holding the checkpoint");
    assert!(ckpt.join("notes.txt").is_file());
    let _ = std::fs::remove_dir_all(&root);
}
