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
        "pth" | "pt" | "bin" => read_state_dict(path, device),
        _ => Err(EncoderError::Checkpoint(format!(
            "{}: unknown weights format (expected .safetensors, .pth, .pt or .bin)",
            path.display()
        ))),
    }
}

/// The entry `name` of a zip archive, refused if it declares more than `limit` bytes.
fn archive_entry<'a, R: std::io::Read + std::io::Seek>(
    archive: &'a mut zip::ZipArchive<R>,
    name: &str,
    limit: u64,
) -> std::result::Result<zip::read::ZipFile<'a, R>, String> {
    let entry = archive.by_name(name).map_err(|e| format!("`{name}` cannot be read: {e}"))?;
    if entry.size() > limit {
        return Err(format!("`{name}` declares {} bytes, more than the {limit} it may hold", entry.size()));
    }
    Ok(entry)
}

/// Every tensor of a PyTorch state dict: a zip archive of the pickled dict (`<dir>/data.pkl`,
/// read by [`crate::pickle`]) and one entry of raw little-endian values per storage
/// (`<dir>/data/<key>`). Each tensor is checked against its storage before its values are
/// allocated and read.
fn read_state_dict(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>> {
    use std::io::Read;
    let bad = |m: String| EncoderError::Checkpoint(format!("{}: {m}", path.display()));
    let file = std::fs::File::open(path).map_err(|e| bad(format!("cannot read: {e}")))?;
    let file_len = file.metadata().map_err(|e| bad(format!("cannot read: {e}")))?.len();
    let mut archive = zip::ZipArchive::new(std::io::BufReader::new(file))
        .map_err(|e| bad(format!("not a PyTorch state dict (not a zip archive: {e})")))?;
    let names: Vec<String> = archive.file_names().flatten().map(|n| n.into_owned()).collect();
    let pickles: Vec<&String> =
        names.iter().filter(|n| n.ends_with("/data.pkl") || *n == "data.pkl").collect();
    let [pickle_name] = pickles[..] else {
        return Err(bad(format!("{} `data.pkl` entries in the archive; expected one", pickles.len())));
    };
    let dir = &pickle_name[..pickle_name.len() - "data.pkl".len()];
    if let Ok(mut order) = archive_entry(&mut archive, &format!("{dir}byteorder"), 16) {
        let mut text = String::new();
        let _ = order.read_to_string(&mut text);
        if text.trim() != "little" {
            return Err(bad(format!(
                "`{dir}byteorder` is {:?}; only little-endian state dicts are read",
                text.trim()
            )));
        }
    }
    let mut pickle = Vec::new();
    archive_entry(&mut archive, pickle_name, file_len)
        .and_then(|mut e| e.read_to_end(&mut pickle).map_err(|e| format!("`{pickle_name}`: {e}")))
        .map_err(&bad)?;
    let records =
        crate::pickle::state_dict_records(&pickle).map_err(|e| bad(format!("`{pickle_name}`: {e}")))?;
    let mut tensors = HashMap::with_capacity(records.len());
    for record in records {
        let at = |m: String| bad(format!("tensor `{}`: {m}", record.name));
        let (shape, elem) = (&record.shape, record.dtype.size_in_bytes());
        let count = shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .filter(|c| c.checked_add(record.offset).is_some_and(|end| end <= record.storage_len))
            .ok_or_else(|| {
                at(format!(
                    "shape {shape:?} from value {} does not fit its storage `{}` of {} values",
                    record.offset, record.storage, record.storage_len
                ))
            })?;
        // Row-major (C) order, or column-major (Fortran) order as some exporters write. (With
        // count > 0 every partial product of the dims fits, so the checks cannot overflow.)
        let dims = candle_core::Shape::from(shape.clone());
        let fortran =
            count > 0 && !dims.is_contiguous(&record.stride) && dims.is_fortran_contiguous(&record.stride);
        if count > 0 && !dims.is_contiguous(&record.stride) && !fortran {
            return Err(at(format!("strides {:?} for shape {shape:?} are not contiguous", record.stride)));
        }
        let name = format!("{dir}data/{}", record.storage);
        let storage_bytes = record.storage_len.saturating_mul(elem) as u64;
        let mut entry = archive_entry(&mut archive, &name, file_len).map_err(&at)?;
        if entry.size() < storage_bytes {
            return Err(at(format!(
                "its storage `{name}` holds {} bytes, less than its {} {:?} values",
                entry.size(),
                record.storage_len,
                record.dtype
            )));
        }
        std::io::copy(&mut entry.by_ref().take((record.offset * elem) as u64), &mut std::io::sink())
            .map_err(|e| at(format!("`{name}`: {e}")))?;
        let mut values = vec![0u8; count * elem];
        entry.read_exact(&mut values).map_err(|e| at(format!("`{name}`: {e}")))?;
        let tensor = if fortran {
            let reversed: Vec<usize> = shape.iter().rev().copied().collect();
            let order: Vec<usize> = (0..shape.len()).rev().collect();
            Tensor::from_raw_buffer(&values, record.dtype, &reversed, &Device::Cpu)?
                .permute(order)?
                .contiguous()?
        } else {
            Tensor::from_raw_buffer(&values, record.dtype, shape, &Device::Cpu)?
        };
        if tensors.insert(record.name.clone(), tensor.to_device(device)?).is_some() {
            return Err(at("appears twice in the state dict".into()));
        }
    }
    Ok(tensors)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};

    const FIXTURE: &str = "tests/fixtures/depth-anything-v2-original/depth_anything_v2_tiny.pth";

    /// The fixture's `data.pkl` and its other entries, in order.
    fn fixture_entries() -> Vec<(String, Vec<u8>)> {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(FIXTURE);
        let mut archive = zip::ZipArchive::new(std::fs::File::open(path).unwrap()).unwrap();
        (0..archive.len())
            .map(|i| {
                let mut entry = archive.by_index(i).unwrap();
                let mut bytes = Vec::new();
                entry.read_to_end(&mut bytes).unwrap();
                (entry.name().unwrap().to_string(), bytes)
            })
            .collect()
    }

    /// The fixture rewritten with `edit` applied to its entries, as a file of `name`.
    fn edited(name: &str, edit: impl FnOnce(&mut Vec<(String, Vec<u8>)>)) -> PathBuf {
        let mut entries = fixture_entries();
        edit(&mut entries);
        let dir = std::env::temp_dir().join(format!("gaussvla-pth-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(name);
        let mut zip = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
        let stored =
            zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
        for (entry, bytes) in &entries {
            zip.start_file(entry.as_str(), stored).unwrap();
            zip.write_all(bytes).unwrap();
        }
        zip.finish().unwrap();
        path
    }

    /// Replaces the one occurrence of `from` in the archive's pickle by `to`.
    fn patch_pickle(entries: &mut [(String, Vec<u8>)], from: &[u8], to: &[u8]) {
        let pickle = &mut entries.iter_mut().find(|(n, _)| n.ends_with("data.pkl")).unwrap().1;
        let at: Vec<usize> = (0..pickle.len()).filter(|&i| pickle[i..].starts_with(from)).collect();
        assert_eq!(at.len(), 1, "{from:?} occurs {} times in the pickle", at.len());
        pickle.splice(at[0]..at[0] + from.len(), to.iter().copied());
    }

    /// The first tensor's rebuild arguments: storage offset 0, shape (8,), stride (1,).
    const FIRST_SHAPE: &[u8] = b"Q\x4b\x00\x4b\x08\x85q\x08";
    const FIRST_STRIDE: &[u8] = b"\x4b\x01\x85q\x09";

    #[test]
    fn state_dicts_read_as_candle_reads_them() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(FIXTURE);
        let ours = read_tensors(&path, &Device::Cpu).unwrap();
        let candle = candle_core::pickle::read_all(&path).unwrap();
        assert_eq!(ours.len(), candle.len());
        for (name, expected) in candle {
            let got = &ours[&name];
            assert_eq!(got.dims(), expected.dims(), "{name}");
            let diff = (got - &expected).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap();
            assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0, "{name}");
        }
        // A rewritten archive (our test writer) reads the same.
        let copy = read_tensors(&edited("copy.pth", |_| {}), &Device::Cpu).unwrap();
        assert_eq!(copy.len(), ours.len());
    }

    /// torch.save's own files (`python/fixtures/make_state_dict.py`): a module's state_dict (an
    /// OrderedDict with `_metadata`, an int64 counter; pickle protocols 2 and 4) and a dict of layouts (column-major,
    /// views at offsets into one storage, a Parameter, bf16, f16, 0-d, empty, an int entry).
    #[test]
    fn torch_saved_layouts_read_as_their_contiguous_copies() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/state-dict");
        let expected = read_tensors(&dir.join("expected.safetensors"), &Device::Cpu).unwrap();
        let mut compared = 0;
        for (file, prefix) in [("module", "module"), ("mixed", "mixed"), ("module-protocol4", "module")] {
            let got = read_tensors(&dir.join(format!("{file}.pth")), &Device::Cpu).unwrap();
            let file = prefix;
            let mine: Vec<_> = expected.keys().filter(|k| k.starts_with(&format!("{file}."))).collect();
            assert_eq!(got.len(), mine.len(), "{file}: {:?}", got.keys().collect::<Vec<_>>());
            for name in mine {
                let (want, have) = (&expected[name], &got[&name[file.len() + 1..]]);
                assert_eq!((have.dims(), have.dtype()), (want.dims(), want.dtype()), "{name}");
                let as_f64 = |t: &Tensor| {
                    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()
                };
                assert_eq!(as_f64(have), as_f64(want), "{name}");
                compared += 1;
            }
        }
        assert_eq!(compared, 26);
        let counter = read_tensors(&dir.join("module.pth"), &Device::Cpu).unwrap();
        assert_eq!(counter["2.num_batches_tracked"].dtype(), DType::I64);
    }

    #[test]
    fn a_shape_past_its_storage_is_refused_before_it_is_allocated() {
        // (2^31 - 1)² f32 values, 16 EiB: candle's reader (0.11) allocates them before reading any.
        let huge = edited("huge.pth", |e| {
            patch_pickle(e, FIRST_SHAPE, b"Q\x4b\x00J\xff\xff\xff\x7fJ\xff\xff\xff\x7f\x86q\x08");
            patch_pickle(e, FIRST_STRIDE, b"J\xff\xff\xff\x7f\x4b\x01\x86q\x09");
        });
        let err = read_tensors(&huge, &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("huge.pth") && err.contains("depth_head.projects.0.bias"), "{err}");
        assert!(
            err.contains("shape [2147483647, 2147483647] from value 0 does not fit its storage `0` of 8"),
            "{err}"
        );
        // One value more than the storage holds.
        let long = edited("long.pth", |e| patch_pickle(e, FIRST_SHAPE, b"Q\x4b\x00\x4b\x09\x85q\x08"));
        let err = read_tensors(&long, &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("shape [9] from value 0 does not fit its storage `0` of 8 values"), "{err}");
        // From an offset of 2 values, 8 do not fit either.
        let offset = edited("offset.pth", |e| patch_pickle(e, FIRST_SHAPE, b"Q\x4b\x02\x4b\x08\x85q\x08"));
        let err = read_tensors(&offset, &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("shape [8] from value 2 does not fit"), "{err}");
    }

    #[test]
    fn corrupted_pickles_and_archives_are_refused_with_the_file_named() {
        // The first rebuild tuple regrouped as ((storage, offset, shape, stride), False, hooks):
        // candle's reader (0.11) panics on a tuple of fewer than 4 arguments.
        let short = edited("short.pth", |e| {
            patch_pickle(e, b"((X\x07\x00\x00\x00storage", b"(((X\x07\x00\x00\x00storage");
            patch_pickle(e, FIRST_STRIDE, b"\x4b\x01\x85q\x09t");
        });
        let err = read_tensors(&short, &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("short.pth: `archive/data.pkl`: tensor `depth_head.projects.0.bias`: _rebuild_tensor_v2 has 3 arguments; expected at least 4"), "{err}");
        // A storage entry missing.
        let missing = edited("missing.pth", |e| e.retain(|(n, _)| n != "archive/data/0"));
        let err = read_tensors(&missing, &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("`archive/data/0` cannot be read"), "{err}");
        // A big-endian state dict.
        let big = edited("big.pth", |e| {
            e.iter_mut().find(|(n, _)| n.ends_with("/byteorder")).unwrap().1 = b"big".to_vec();
        });
        let err = read_tensors(&big, &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("only little-endian"), "{err}");
        // Not a zip archive at all.
        let text = std::env::temp_dir().join(format!("gaussvla-pth-{}/text.pth", std::process::id()));
        std::fs::write(&text, "not a checkpoint").unwrap();
        let err = read_tensors(&text, &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("text.pth: not a PyTorch state dict (not a zip archive"), "{err}");
    }
}
