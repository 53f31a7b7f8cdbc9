//! Reading encoder weights: `model.safetensors`, sharded safetensors
//! (`model.safetensors.index.json`), or a PyTorch state dict (`.pth`, `.bin`, `.pt`).

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::error::{EncoderError, Result};
use crate::hub::ModelFiles;

/// The safetensors files of a model directory.
pub fn safetensors_files(files: &ModelFiles) -> Result<Vec<PathBuf>> {
    if let Some(file) = &files.file {
        return Ok(vec![file.clone()]);
    }
    if let Some(single) = files.get("model.safetensors") {
        return Ok(vec![single]);
    }
    let index = files.get("model.safetensors.index.json").ok_or_else(|| {
        EncoderError::Checkpoint(format!(
            "{}: neither model.safetensors nor model.safetensors.index.json in {}",
            files.name,
            files.dir.display()
        ))
    })?;
    let json: serde_json::Value =
        crate::error::parse_file(&index, |t| serde_json::from_str(t).map_err(|e| format!("not JSON: {e}")))?;
    let map = json
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| EncoderError::Checkpoint(format!("{}: no `weight_map` object", index.display())))?;
    let shards: BTreeSet<&str> = map.values().filter_map(|v| v.as_str()).collect();
    shards.into_iter().map(|s| files.require(s)).collect()
}

/// A memory-mapped VarBuilder over a model's safetensors.
pub fn mmap_var_builder(files: &ModelFiles, dtype: DType, device: &Device) -> Result<VarBuilder<'static>> {
    let paths = safetensors_files(files)?;
    for p in &paths {
        check_safetensors_header(p)?;
    }
    // SAFETY: the files are memory-mapped read-only; like every mmap user we rely on them not
    // being truncated while the process runs.
    unsafe { VarBuilder::from_mmaped_safetensors(&paths, dtype, device) }
        .map_err(|e| EncoderError::Checkpoint(format!("{}: {e}", files.name)))
}

/// Fails early, with the file's name, on a file that is not safetensors.
fn check_safetensors_header(path: &Path) -> Result<()> {
    use std::io::Read;
    let bad =
        |m: String| EncoderError::Checkpoint(format!("{}: not a safetensors file ({m})", path.display()));
    let mut file = std::fs::File::open(path).map_err(|e| bad(e.to_string()))?;
    let len = file.metadata().map_err(|e| bad(e.to_string()))?.len();
    let mut head = [0u8; 8];
    file.read_exact(&mut head).map_err(|_| bad(format!("{len} bytes, shorter than a header")))?;
    let header_len = u64::from_le_bytes(head);
    if header_len > 100 << 20 || header_len + 8 > len {
        return Err(bad(format!("a header of {header_len} bytes in a file of {len}")));
    }
    let mut header = vec![0u8; header_len as usize];
    file.read_exact(&mut header).map_err(|e| bad(e.to_string()))?;
    serde_json::from_slice::<serde_json::Map<String, serde_json::Value>>(&header)
        .map(|_| ())
        .map_err(|e| bad(format!("header is not a JSON object: {e}")))
}

/// Every tensor of a safetensors or PyTorch file, in memory.
pub fn read_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("");
    let bad = |e: candle_core::Error| EncoderError::Checkpoint(format!("{}: {e}", path.display()));
    match ext {
        "safetensors" => candle_core::safetensors::load(path, device).map_err(bad),
        "pth" | "pt" | "bin" => {
            let tensors = candle_core::pickle::read_all(path).map_err(bad)?;
            tensors.into_iter().map(|(n, t)| Ok((n, t.to_device(device).map_err(bad)?))).collect()
        }
        _ => Err(EncoderError::Checkpoint(format!(
            "{}: unknown weights format (expected .safetensors, .pth, .pt or .bin)",
            path.display()
        ))),
    }
}
