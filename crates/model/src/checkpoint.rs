//! Checkpoints (docs/model.md#checkpoint-tensor-names): a directory with `model.safetensors` (f32 or bf16) and
//! `config.json`, as in Hugging Face model repositories. Writes are atomic; loading names every
//! missing, unexpected, mis-shaped or non-finite tensor.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::config::GaussVlaConfig;
use crate::error::{unreadable_safetensors, ModelError, Result};
use crate::failpoint;
use crate::init::parameter_specs;
use crate::policy::GaussVla;

pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const CONFIG_FILE: &str = "config.json";

/// `.NAME.TAG-PID` beside `path` (named NAME): this process's temporary or set-aside copy of it.
pub fn sibling(path: &Path, tag: &str) -> PathBuf {
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    path.with_file_name(format!(".{name}.{tag}-{}", std::process::id()))
}

/// Writes `path` through a temporary file in the same directory, flushed to the disk, then a
/// rename: readers see the old file or the new one, never a partial one, even after a crash or
/// a power loss.
pub fn write_atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let dir = path.parent().unwrap_or_else(|| Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    let tmp = sibling(path, "tmp");
    let io = |e| ModelError::Io { path: path.display().to_string(), error: e };
    let result = write(&tmp).and_then(|()| {
        if failpoint::triggered(&format!("write-partial:{name}")) {
            let len = std::fs::metadata(&tmp).map(|m| m.len()).unwrap_or(0);
            let _ = std::fs::OpenOptions::new().write(true).open(&tmp).and_then(|f| f.set_len(len / 2));
            failpoint::crash(&format!("write-partial:{name}"));
        }
        std::fs::File::open(&tmp).and_then(|f| f.sync_all()).map_err(io)?;
        failpoint::hit(&format!("write:{name}"));
        std::fs::rename(&tmp, path).map_err(io)?;
        sync_dir(dir).map_err(io)
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Flushes a directory's entries (a rename into it) to the disk.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    #[cfg(unix)]
    std::fs::File::open(if dir.as_os_str().is_empty() { Path::new(".") } else { dir })?.sync_all()?;
    Ok(())
}

/// Puts the finished directory `staged` (a sibling of `dir`) at `dir`. An existing `dir` is
/// exchanged with it in one step where the system can (Linux's `renameat2` with
/// `RENAME_EXCHANGE`), so that `dir` always holds either all the old files or all the new ones;
/// elsewhere it is moved aside first (for that moment `dir` is absent, never mixed). The old
/// contents end at the returned path, for the caller to remove once nothing names them.
pub fn replace_dir(staged: &Path, dir: &Path) -> std::io::Result<Option<PathBuf>> {
    if !dir.exists() {
        std::fs::rename(staged, dir)?;
        return Ok(None);
    }
    #[cfg(target_os = "linux")]
    if exchange(staged, dir).is_ok() {
        return Ok(Some(staged.to_path_buf()));
    }
    let aside = sibling(dir, "old");
    let _ = std::fs::remove_dir_all(&aside);
    std::fs::rename(dir, &aside)?;
    std::fs::rename(staged, dir)?;
    Ok(Some(aside))
}

/// Swaps two paths in one step (fails where the filesystem or kernel lacks it).
#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> std::io::Result<()> {
    use std::os::unix::ffi::OsStrExt;
    let c = |p: &Path| {
        std::ffi::CString::new(p.as_os_str().as_bytes())
            .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, e))
    };
    let (a, b) = (c(a)?, c(b)?);
    // SAFETY: two NUL-terminated paths that live across the call.
    let rc = unsafe {
        libc::syscall(
            libc::SYS_renameat2,
            libc::AT_FDCWD,
            a.as_ptr(),
            libc::AT_FDCWD,
            b.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

/// Writes the directory `dir` as a whole: `write` fills a temporary sibling, flushed to the
/// disk, which then replaces `dir` ([`replace_dir`]). A failure or crash before that leaves
/// `dir` as it was. Since the old directory is removed, one that holds anything but the
/// `owned` files (those `write` makes) is refused rather than replaced.
pub fn write_dir_atomic(dir: &Path, owned: &[&str], write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let io = |path: &Path| {
        let path = path.display().to_string();
        move |e| ModelError::Io { path, error: e }
    };
    let Some(name) = dir.file_name().and_then(|n| n.to_str()) else {
        return Err(ModelError::Checkpoint(format!(
            "{}: name the checkpoint directory itself (such as `ckpt`), not `.` or `..`",
            dir.display()
        )));
    };
    if dir.is_dir() {
        let others: Vec<String> = std::fs::read_dir(dir)
            .map_err(io(dir))?
            .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
            .filter(|n| !owned.contains(&n.as_str()))
            .collect();
        if !others.is_empty() {
            return Err(ModelError::Checkpoint(format!(
                "{} holds files other than {} ({}); it is replaced as a whole, so name a new directory \
                 or an earlier checkpoint of this kind",
                dir.display(),
                owned.join(" and "),
                others.iter().take(5).cloned().collect::<Vec<_>>().join(", ")
            )));
        }
    } else if dir.exists() {
        return Err(ModelError::Checkpoint(format!("{} exists and is not a directory", dir.display())));
    }
    let parent = match dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let staged = sibling(dir, "tmp");
    std::fs::create_dir_all(parent).map_err(io(parent))?;
    let _ = std::fs::remove_dir_all(&staged);
    std::fs::create_dir(&staged).map_err(io(&staged))?;
    let result = write(&staged).and_then(|()| {
        sync_dir(&staged).map_err(io(&staged))?;
        failpoint::hit(&format!("dir:{name}"));
        let old = replace_dir(&staged, dir).map_err(io(dir))?;
        sync_dir(parent).map_err(io(parent))?;
        Ok(old)
    });
    match result {
        Ok(old) => {
            if let Some(old) = old {
                let _ = std::fs::remove_dir_all(old);
            }
            Ok(())
        }
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staged);
            Err(e)
        }
    }
}

/// Writes text to `path` atomically.
pub fn write_text_atomic(path: &Path, text: &str) -> Result<()> {
    write_atomic(path, |tmp| {
        std::fs::write(tmp, text).map_err(|e| ModelError::Io { path: path.display().to_string(), error: e })
    })
}

/// Saves tensors to a safetensors file atomically.
pub fn save_tensors(path: &Path, tensors: &HashMap<String, Tensor>) -> Result<()> {
    write_atomic(path, |tmp| {
        candle_core::safetensors::save(tensors, tmp)
            .map_err(|e| ModelError::Checkpoint(format!("writing {}: {e}", path.display())))
    })
}

/// Saves a checkpoint directory; `dtype` is F32 or BF16.
pub fn save(dir: &Path, cfg: &GaussVlaConfig, weights: &HashMap<String, Tensor>, dtype: DType) -> Result<()> {
    if !matches!(dtype, DType::F32 | DType::BF16) {
        return Err(ModelError::Checkpoint(format!("cannot save as {dtype:?}: use f32 or bf16")));
    }
    std::fs::create_dir_all(dir).map_err(|e| ModelError::Io { path: dir.display().to_string(), error: e })?;
    let converted = weights
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.to_dtype(dtype)?)))
        .collect::<Result<HashMap<_, _>>>()?;
    save_tensors(&dir.join(WEIGHTS_FILE), &converted)?;
    write_text_atomic(&dir.join(CONFIG_FILE), &(cfg.to_json_string() + "\n"))
}

/// Checks `weights` against the parameters `cfg` needs; every problem is listed.
pub fn validate(cfg: &GaussVlaConfig, weights: &HashMap<String, Tensor>, file: &Path) -> Result<()> {
    let specs = parameter_specs(cfg)?;
    let mut problems = Vec::new();
    for spec in &specs {
        match weights.get(&spec.name) {
            None => problems.push(format!(
                "missing tensor `{}` (expected shape {:?})",
                spec.name,
                spec.shape.dims()
            )),
            Some(t) if t.dims() != spec.shape.dims() => problems.push(format!(
                "tensor `{}` has shape {:?}, expected {:?}",
                spec.name,
                t.dims(),
                spec.shape.dims()
            )),
            Some(t) if !matches!(t.dtype(), DType::F32 | DType::BF16 | DType::F16) => problems.push(format!(
                "tensor `{}` has dtype {:?}, expected f32 or bf16",
                spec.name,
                t.dtype()
            )),
            Some(_) => {}
        }
    }
    let expected: std::collections::HashSet<&str> = specs.iter().map(|s| s.name.as_str()).collect();
    let mut unexpected: Vec<&String> = weights.keys().filter(|k| !expected.contains(k.as_str())).collect();
    unexpected.sort();
    for name in unexpected {
        problems.push(format!("unexpected tensor `{name}` (not part of this configuration)"));
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(ModelError::Checkpoint(format!(
            "{} does not match its config ({} problem{}):\n  {}",
            file.display(),
            problems.len(),
            if problems.len() == 1 { "" } else { "s" },
            problems.join("\n  ")
        )))
    }
}

/// A loaded checkpoint: its configuration and f32 weights.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    pub dir: PathBuf,
    pub config: GaussVlaConfig,
    pub weights: HashMap<String, Tensor>,
}

impl Checkpoint {
    /// Reads and validates `DIR/config.json` and `DIR/model.safetensors`.
    pub fn load(dir: &Path, device: &Device) -> Result<Self> {
        let config_path = dir.join(CONFIG_FILE);
        if !config_path.is_file() {
            return Err(ModelError::Checkpoint(format!("{} not found", config_path.display())));
        }
        let config = GaussVlaConfig::load(&config_path)?;
        let weights_path = dir.join(WEIGHTS_FILE);
        if !weights_path.is_file() {
            return Err(ModelError::Checkpoint(format!("{} not found", weights_path.display())));
        }
        let unreadable = |e| ModelError::Checkpoint(unreadable_safetensors(&weights_path, e));
        // Mapped, not read: each tensor is copied once from the page cache (reading the file
        // first doubled the memory touched, and the kernel zeroes every fresh page).
        // SAFETY: checkpoints are written to a temporary file and renamed into place, so a
        // mapped file is never changed under us by this program; the header is validated by
        // safetensors before any tensor is read.
        let mapped =
            unsafe { candle_core::safetensors::MmapedSafetensors::new(&weights_path) }.map_err(unreadable)?;
        let raw = mapped
            .tensors()
            .into_iter()
            .map(|(name, _)| Ok((name.clone(), mapped.load(&name, device).map_err(unreadable)?)))
            .collect::<Result<HashMap<_, _>>>()?;
        drop(mapped);
        validate(&config, &raw, &weights_path)?;
        let mut weights = HashMap::with_capacity(raw.len());
        for (name, t) in raw {
            let t = t.to_dtype(DType::F32)?;
            if !all_finite(&t)? {
                return Err(ModelError::Checkpoint(format!(
                    "{}: tensor `{name}` holds NaN or infinite values",
                    weights_path.display()
                )));
            }
            weights.insert(name, t);
        }
        Ok(Self { dir: dir.to_path_buf(), config, weights })
    }

    /// The policy with these weights (constants: no autograd graph).
    pub fn policy(&self, device: &Device) -> Result<GaussVla> {
        policy_from_weights(&self.config, &self.weights, device)
    }
}

/// Whether every value of an f32 tensor is finite, read in place on the CPU.
fn all_finite(t: &Tensor) -> Result<bool> {
    let (storage, layout) = t.storage_and_layout();
    match (&*storage, layout.contiguous_offsets()) {
        (candle_core::Storage::Cpu(candle_core::CpuStorage::F32(v)), Some((start, end))) => {
            Ok(v[start..end].iter().all(|x| x.is_finite()))
        }
        _ => {
            drop(storage);
            Ok(t.flatten_all()?.to_vec1::<f32>()?.iter().all(|v| v.is_finite()))
        }
    }
}

/// Builds the policy from a map of f32 weights.
pub fn policy_from_weights(
    cfg: &GaussVlaConfig,
    weights: &HashMap<String, Tensor>,
    device: &Device,
) -> Result<GaussVla> {
    policy_from_weights_as(cfg, weights, device, DType::F32)
}

/// [`policy_from_weights`] with the weights cast to `dtype` (bf16 or f16 for inference; the
/// fused ops compute in f32, and sampling keeps its Euler state in f32).
pub fn policy_from_weights_as(
    cfg: &GaussVlaConfig,
    weights: &HashMap<String, Tensor>,
    device: &Device,
    dtype: DType,
) -> Result<GaussVla> {
    let vb = VarBuilder::from_tensors(weights.clone(), dtype, device);
    Ok(GaussVla::new(cfg, vb)?)
}
