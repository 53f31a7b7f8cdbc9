//! A cache of frozen-encoder outputs for a dataset, so that training reads features instead of
//! running SigLIP and Depth-Anything-V2 on every sample: one safetensors shard per episode,
//! `episode_{index:06}.safetensors`, holding
//!
//! - `semantic` (T, M, P, d_s) f16 — the semantic patch features of the episode's T frames;
//! - `depth` (T, M, P) f32 — depth at the patch centres (sensor or depth encoder);
//!
//! and `language.safetensors` with `language` (tasks, d_l) f32, one embedding per task of
//! `meta/tasks`, plus `cache.json` describing what made them: the encoders, the cameras, the
//! shapes, and the dataset's content ([`DatasetContent`]: episodes, frames, a hash of its
//! metadata and the sizes of its data and video files), so that a dataset regenerated at the
//! same path is not served stale features, and a dataset copied elsewhere keeps its cache. Shards are memory-mapped and read one frame at a time, every value checked finite
//! (a damaged shard is named with the episode and frame); each is written atomically, so an
//! interrupted build resumes at the first episode without a shard.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use half::f16;
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};

use crate::chunks::Episode;
use crate::error::{DataError, Result};
use crate::files::{fnv1a, write_atomic, FNV1A_START};
use crate::lerobot::LeRobotDataset;

pub const MANIFEST_FILE: &str = "cache.json";
pub const LANGUAGE_FILE: &str = "language.safetensors";

/// What made a cache; a cache is reused only when this matches exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheManifest {
    /// The encoders, as configured (paths or repository ids).
    pub encoders: serde_json::Value,
    /// The dataset's directory when the cache was made (for the reader: a cache follows its
    /// dataset's content, not its path).
    pub dataset: PathBuf,
    /// What identifies the dataset's content (`None` in the manifests of older builds, which
    /// recorded none or recorded it otherwise, and therefore match no dataset).
    #[serde(default, deserialize_with = "content_if_current")]
    pub dataset_content: Option<DatasetContent>,
    /// The data config's cameras (image, flip, depth features).
    pub cameras: serde_json::Value,
    pub num_patches: usize,
    pub d_sem: usize,
    pub d_lang: usize,
}

/// A manifest's dataset content, `None` when it is not in this build's form (a cache of an
/// earlier build, which recorded `meta/info.json`'s modification time instead of a hash).
fn content_if_current<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<Option<DatasetContent>, D::Error> {
    let value = Option::<serde_json::Value>::deserialize(d)?;
    Ok(value.and_then(|v| serde_json::from_value(v).ok()))
}

impl CacheManifest {
    /// What differs between the manifest a cache has (`self`) and the one a run expects, each
    /// in words that follow "the cache was made from" (empty when they match).
    pub fn differences(&self, expected: &CacheManifest) -> Vec<String> {
        let mut out = Vec::new();
        if self.encoders != expected.encoders {
            out.push("other encoders".to_string());
        }
        match (&self.dataset_content, &expected.dataset_content) {
            (a, b) if a == b => {}
            (None, _) => {
                out.push("a dataset whose content it did not record (a cache of an older build)".to_string())
            }
            (Some(a), Some(b)) => out.push(format!(
                "the dataset as it was ({}), not as it is now ({})",
                a.describe(),
                b.describe()
            )),
            (Some(_), None) => out.push("a dataset whose content this run does not know".to_string()),
        }
        if self.cameras != expected.cameras {
            out.push("other cameras".to_string());
        }
        if (self.num_patches, self.d_sem, self.d_lang)
            != (expected.num_patches, expected.d_sem, expected.d_lang)
        {
            out.push(format!(
                "other shapes (P = {}, d_sem = {}, d_lang = {}; this run needs {}, {}, {})",
                self.num_patches,
                self.d_sem,
                self.d_lang,
                expected.num_patches,
                expected.d_sem,
                expected.d_lang
            ));
        }
        out
    }
}

/// What identifies a dataset's content, wherever it lies: a dataset regenerated, extended or
/// edited changes at least one of these. Its metadata (`meta/`: `info.json`, the episodes with
/// their per-episode statistics, the tasks) is small and hashed whole; the data and video files,
/// which can be gigabytes, count by their sizes. Neither the path nor any timestamp is part of
/// it, so a dataset copied elsewhere (with or without its timestamps) keeps its cache.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetContent {
    pub total_episodes: usize,
    pub total_frames: usize,
    /// FNV-1a (64-bit, hex) of every file under `meta/`: its path there, its length, its bytes.
    pub meta_fnv1a: String,
    /// Bytes of the files under `meta/`.
    pub meta_bytes: u64,
    /// Bytes of the data (parquet) files.
    pub data_bytes: u64,
    /// Bytes of the files under `videos/` (0 without).
    pub video_bytes: u64,
}

impl DatasetContent {
    /// The content of an opened dataset.
    pub fn of(dataset: &LeRobotDataset) -> Result<Self> {
        let (meta_fnv1a, meta_bytes) = meta_fingerprint(&dataset.root.join("meta"))?;
        Ok(Self {
            total_episodes: dataset.episodes.episodes().len(),
            total_frames: dataset.episodes.total_frames(),
            meta_fnv1a,
            meta_bytes,
            data_bytes: dataset.data_bytes(),
            video_bytes: bytes_under(&dataset.root.join("videos"))?,
        })
    }

    fn describe(&self) -> String {
        format!(
            "{} episodes, {} frames, {} data bytes, {} video bytes, meta/ of {} bytes hashing to {}",
            self.total_episodes,
            self.total_frames,
            self.data_bytes,
            self.video_bytes,
            self.meta_bytes,
            self.meta_fnv1a
        )
    }
}

/// The hash (FNV-1a 64, hex) and byte count of the files under `meta`, in sorted order, each
/// as its relative path, its length and its bytes.
fn meta_fingerprint(meta: &Path) -> Result<(String, u64)> {
    let mut files = Vec::new();
    files_under(meta, meta, 0, &mut files)?;
    files.sort();
    let (mut hash, mut total) = (FNV1A_START, 0u64);
    for relative in &files {
        let path = meta.join(relative);
        let bytes =
            std::fs::read(&path).map_err(|e| DataError::Io { path: path.display().to_string(), error: e })?;
        hash = fnv1a(hash, relative.to_string_lossy().as_bytes());
        hash = fnv1a(hash, &(bytes.len() as u64).to_le_bytes());
        hash = fnv1a(hash, &bytes);
        total += bytes.len() as u64;
    }
    Ok((format!("{hash:016x}"), total))
}

/// The files under `dir` (relative to `root`), to a bounded depth.
fn files_under(root: &Path, dir: &Path, depth: usize, out: &mut Vec<PathBuf>) -> Result<()> {
    let io = |e| DataError::Io { path: dir.display().to_string(), error: e };
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        let meta = std::fs::metadata(&path)
            .map_err(|e| DataError::Io { path: path.display().to_string(), error: e })?;
        if meta.is_dir() {
            if depth < 8 {
                files_under(root, &path, depth + 1, out)?;
            }
        } else {
            out.push(path.strip_prefix(root).unwrap_or(&path).to_path_buf());
        }
    }
    Ok(())
}

/// Bytes of the files under `dir` (0 when it does not exist), to the depth [`files_under`] walks.
fn bytes_under(dir: &Path) -> Result<u64> {
    if !dir.exists() {
        return Ok(0);
    }
    let mut files = Vec::new();
    files_under(dir, dir, 0, &mut files)?;
    files.iter().try_fold(0u64, |total, relative| {
        let path = dir.join(relative);
        let len = std::fs::metadata(&path)
            .map_err(|e| DataError::Io { path: path.display().to_string(), error: e })?
            .len();
        Ok(total.saturating_add(len))
    })
}

/// The shard of episode `index` under `dir`.
pub fn shard_path(dir: &Path, index: u64) -> PathBuf {
    dir.join(format!("episode_{index:06}.safetensors"))
}

fn cache_err(path: &Path, message: String) -> DataError {
    DataError::Stats { file: path.display().to_string(), message }
}

fn serialize(path: &Path, tensors: Vec<(&str, TensorView<'_>)>) -> Result<Vec<u8>> {
    safetensors::tensor::serialize(tensors, None)
        .map_err(|e| cache_err(path, format!("cannot serialise: {e}")))
}

fn view<'a>(path: &Path, dtype: Dtype, shape: Vec<usize>, data: &'a [u8]) -> Result<TensorView<'a>> {
    TensorView::new(dtype, shape, data).map_err(|e| cache_err(path, format!("inconsistent tensor: {e}")))
}

/// Writes one episode's shard: `semantic` T·M·P·d_s values (stored as f16) and `depth` T·M·P.
pub fn write_shard(
    path: &Path,
    frames: usize,
    m: usize,
    p: usize,
    d_sem: usize,
    semantic: &[f32],
    depth: &[f32],
) -> Result<()> {
    if semantic.len() != frames * m * p * d_sem || depth.len() != frames * m * p {
        return Err(cache_err(
            path,
            format!(
                "a shard of {frames} frames needs {} semantic and {} depth values",
                frames * m * p * d_sem,
                frames * m * p
            ),
        ));
    }
    // What reading would refuse is refused here, before it is stored: a non-finite value, or
    // one outside f16's range (which would be stored as an infinity).
    let per_sem = (m * p * d_sem).max(1);
    let halves: Vec<f16> = semantic.iter().map(|v| f16::from_f32(*v)).collect();
    if let Some(i) = halves.iter().position(|h| !h.is_finite()) {
        return Err(cache_err(
            path,
            format!(
                "frame {} of the episode: semantic feature value {} is {}, which f16 cannot hold finitely",
                i / per_sem,
                i % per_sem,
                semantic[i]
            ),
        ));
    }
    if let Some(i) = depth.iter().position(|v| !v.is_finite()) {
        let per_depth = (m * p).max(1);
        return Err(cache_err(
            path,
            format!("frame {} of the episode: depth value {} is {}", i / per_depth, i % per_depth, depth[i]),
        ));
    }
    let sem: Vec<u8> = halves.iter().flat_map(|h| h.to_le_bytes()).collect();
    let dep: Vec<u8> = depth.iter().flat_map(|v| v.to_le_bytes()).collect();
    let bytes = serialize(
        path,
        vec![
            ("semantic", view(path, Dtype::F16, vec![frames, m, p, d_sem], &sem)?),
            ("depth", view(path, Dtype::F32, vec![frames, m, p], &dep)?),
        ],
    )?;
    write_atomic(path, &bytes)
}

/// Writes the task embeddings (tasks × d_l).
pub fn write_language(dir: &Path, embeddings: &[Vec<f32>], d_lang: usize) -> Result<()> {
    let path = dir.join(LANGUAGE_FILE);
    if embeddings.iter().any(|e| e.len() != d_lang) {
        return Err(cache_err(&path, format!("every task embedding must have d_lang = {d_lang} values")));
    }
    let data: Vec<u8> = embeddings.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
    let bytes = serialize(
        &path,
        vec![("language", view(&path, Dtype::F32, vec![embeddings.len(), d_lang], &data)?)],
    )?;
    write_atomic(&path, &bytes)
}

/// Writes the manifest, before the first shard.
pub fn write_manifest(dir: &Path, manifest: &CacheManifest) -> Result<()> {
    let text = serde_json::to_string_pretty(manifest).expect("a manifest serialises");
    write_atomic(&dir.join(MANIFEST_FILE), (text + "\n").as_bytes())
}

/// Reads a cache's manifest: `Ok(None)` when `dir` has no `cache.json` (a new cache). A
/// manifest that exists but cannot be read or parsed (truncated, damaged, of another format) is
/// an error naming it, never taken for an absent one: a build would otherwise reuse the shards
/// beside it under a manifest claiming the new encoders. Like a manifest that does not match,
/// it is refused, and the cache directory is to be deleted (or another one chosen).
pub fn read_manifest(dir: &Path) -> Result<Option<CacheManifest>> {
    let path = dir.join(MANIFEST_FILE);
    let advice = format!(
        "delete the cache directory {} (it is rebuilt) or set train.feature_cache to another directory",
        dir.display()
    );
    let text = match std::fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => {
            return Err(cache_err(
                &path,
                format!("the feature-cache manifest cannot be read ({e}); {advice}"),
            ))
        }
    };
    serde_json::from_str(&text)
        .map(Some)
        .map_err(|e| cache_err(&path, format!("not a valid feature-cache manifest ({e}); {advice}")))
}

/// Whether `dir` holds any episode shard (of any episode).
pub fn has_shards(dir: &Path) -> Result<bool> {
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
        Err(e) => return Err(DataError::Io { path: dir.display().to_string(), error: e }),
    };
    for entry in entries {
        let entry = entry.map_err(|e| DataError::Io { path: dir.display().to_string(), error: e })?;
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with("episode_") && name.ends_with(".safetensors") {
            return Ok(true);
        }
    }
    Ok(false)
}

struct Shard {
    file: candle_core::safetensors::MmapedSafetensors,
    path: PathBuf,
    frames: usize,
}

/// An opened cache, checked against the dataset's episodes and the model's shapes.
pub struct FeatureCache {
    shards: HashMap<u64, Shard>,
    /// Per task, d_l values.
    pub language: Vec<Vec<f32>>,
    m: usize,
    p: usize,
    d_sem: usize,
}

fn f32s(bytes: &[u8]) -> impl Iterator<Item = f32> + '_ {
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

impl FeatureCache {
    /// Opens the shards of `episodes` and the task embeddings, checking every shape.
    pub fn open(
        dir: &Path,
        episodes: &[Episode],
        m: usize,
        p: usize,
        d_sem: usize,
        d_lang: usize,
    ) -> Result<Self> {
        let mut shards = HashMap::with_capacity(episodes.len());
        for e in episodes {
            let path = shard_path(dir, e.index);
            if !path.is_file() {
                return Err(cache_err(
                    &path,
                    format!("missing: the cache has no shard of episode {}", e.index),
                ));
            }
            // SAFETY: the shard is mapped read-only; cache files are only ever replaced by rename.
            let file = unsafe { candle_core::safetensors::MmapedSafetensors::new(&path) }
                .map_err(|err| cache_err(&path, format!("not a readable safetensors shard: {err}")))?;
            let frames = e.len();
            for (name, dtype, shape) in [
                ("semantic", Dtype::F16, vec![frames, m, p, d_sem]),
                ("depth", Dtype::F32, vec![frames, m, p]),
            ] {
                let t = file.get(name).map_err(|err| cache_err(&path, format!("tensor `{name}`: {err}")))?;
                if t.dtype() != dtype || t.shape() != shape.as_slice() {
                    return Err(cache_err(
                        &path,
                        format!(
                            "tensor `{name}` is {:?} {:?}, expected {dtype:?} {shape:?}",
                            t.dtype(),
                            t.shape()
                        ),
                    ));
                }
            }
            shards.insert(e.index, Shard { file, path, frames });
        }
        let lpath = dir.join(LANGUAGE_FILE);
        let bytes = std::fs::read(&lpath)
            .map_err(|e| DataError::Io { path: lpath.display().to_string(), error: e })?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| cache_err(&lpath, format!("not a safetensors file: {e}")))?;
        let t = st.tensor("language").map_err(|e| cache_err(&lpath, format!("tensor `language`: {e}")))?;
        if t.dtype() != Dtype::F32 || t.shape().len() != 2 || t.shape()[1] != d_lang {
            return Err(cache_err(
                &lpath,
                format!("`language` is {:?} {:?}, expected F32 [tasks, {d_lang}]", t.dtype(), t.shape()),
            ));
        }
        let language = f32s(t.data()).collect::<Vec<_>>().chunks(d_lang).map(<[f32]>::to_vec).collect();
        Ok(Self { shards, language, m, p, d_sem })
    }

    /// The semantic features (M·P·d_s) and depth (M·P) of frame `offset` of episode `index`.
    pub fn frame(&self, index: u64, offset: usize) -> Result<(Vec<f32>, Vec<f32>)> {
        let shard = self
            .shards
            .get(&index)
            .ok_or_else(|| DataError::Config(format!("the feature cache has no episode {index}")))?;
        if offset >= shard.frames {
            return Err(cache_err(
                &shard.path,
                format!("frame {offset} is outside the episode's {} frames", shard.frames),
            ));
        }
        let bad = |e: candle_core::Error| cache_err(&shard.path, e.to_string());
        let per_sem = self.m * self.p * self.d_sem;
        let sem = shard.file.get("semantic").map_err(bad)?;
        let bytes = &sem.data()[offset * per_sem * 2..(offset + 1) * per_sem * 2];
        let semantic: Vec<f32> =
            bytes.chunks_exact(2).map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32()).collect();
        let per_depth = self.m * self.p;
        let dep = shard.file.get("depth").map_err(bad)?;
        let depth: Vec<f32> =
            f32s(&dep.data()[offset * per_depth * 4..(offset + 1) * per_depth * 4]).collect();
        // A damaged shard is named here, not as a NaN loss steps later.
        for (name, values) in [("semantic", &semantic), ("depth", &depth)] {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(cache_err(
                    &shard.path,
                    format!(
                        "episode {index}, frame {offset}: tensor `{name}` holds {} at value {i} of the frame; \
                         delete this shard and the next run encodes the episode again",
                        values[i]
                    ),
                ));
            }
        }
        Ok((semantic, depth))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_round_trip_frame_by_frame_and_bad_ones_are_named() {
        let dir = std::env::temp_dir().join(format!("gaussvla-cache-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (m, p, d) = (2, 3, 4);
        let episodes = [Episode { index: 7, from: 0, to: 2 }];
        let semantic: Vec<f32> = (0..2 * m * p * d).map(|v| v as f32 * 0.25).collect();
        let depth: Vec<f32> = (0..2 * m * p).map(|v| 1.0 + v as f32).collect();
        write_shard(&shard_path(&dir, 7), 2, m, p, d, &semantic, &depth).unwrap();
        let manifest = CacheManifest {
            encoders: serde_json::json!({"semantic": "x"}),
            dataset: dir.clone(),
            dataset_content: None,
            cameras: serde_json::json!([]),
            num_patches: p,
            d_sem: d,
            d_lang: 3,
        };
        write_manifest(&dir, &manifest).unwrap();
        write_language(&dir, &[vec![1.0, 2.0, 3.0], vec![4.0, 5.0, 6.0]], 3).unwrap();
        assert_eq!(read_manifest(&dir).unwrap(), Some(manifest));
        let cache = FeatureCache::open(&dir, &episodes, m, p, d, 3).unwrap();
        let (s1, d1) = cache.frame(7, 1).unwrap();
        assert_eq!(s1, semantic[m * p * d..]);
        assert_eq!(d1, depth[m * p..]);
        assert_eq!(cache.language[1], vec![4.0, 5.0, 6.0]);
        assert!(cache.frame(7, 2).is_err() && cache.frame(8, 0).is_err());
        let err = FeatureCache::open(&dir, &episodes, m, p, d + 1, 3).err().unwrap().to_string();
        assert!(err.contains("episode_000007.safetensors") && err.contains("semantic"), "{err}");
        let err = FeatureCache::open(&dir, &[Episode { index: 9, from: 0, to: 2 }], m, p, d, 3)
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("no shard of episode 9"), "{err}");
        std::fs::write(shard_path(&dir, 7), b"garbage").unwrap();
        assert!(FeatureCache::open(&dir, &episodes, m, p, d, 3).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    fn temp(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("gaussvla-cache-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn a_manifest_that_cannot_be_read_is_an_error_not_an_absent_one() {
        let dir = temp("manifest");
        assert_eq!(read_manifest(&dir).unwrap(), None, "no cache.json: a new cache");
        assert!(!has_shards(&dir).unwrap() && !has_shards(&dir.join("none")).unwrap());
        let manifest = CacheManifest {
            encoders: serde_json::json!({"semantic": "x"}),
            dataset: dir.clone(),
            dataset_content: Some(DatasetContent {
                total_episodes: 2,
                total_frames: 10,
                meta_fnv1a: "0123456789abcdef".into(),
                meta_bytes: 100,
                data_bytes: 1000,
                video_bytes: 0,
            }),
            cameras: serde_json::json!([]),
            num_patches: 4,
            d_sem: 8,
            d_lang: 3,
        };
        write_manifest(&dir, &manifest).unwrap();
        assert_eq!(read_manifest(&dir).unwrap().as_ref(), Some(&manifest));
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).unwrap();
        // Truncated, empty, not UTF-8, not a manifest: each named, none taken for "absent".
        for bad in
            [&text.as_bytes()[..text.len() / 2], &b""[..], &b"\xff\xfe{"[..], &b"{\"encoders\": 1}"[..]]
        {
            std::fs::write(&path, bad).unwrap();
            let e = read_manifest(&dir).unwrap_err().to_string();
            assert!(e.contains("cache.json") && e.contains("delete the cache directory"), "{e}");
        }
        // A directory in its place cannot be read either.
        std::fs::remove_file(&path).unwrap();
        std::fs::create_dir(&path).unwrap();
        let e = read_manifest(&dir).unwrap_err().to_string();
        assert!(e.contains("cache.json") && e.contains("cannot be read"), "{e}");
        std::fs::remove_dir(&path).unwrap();
        // A manifest of an older build (no dataset content) parses, and matches no dataset.
        let mut old: serde_json::Value = serde_json::from_str(&text).unwrap();
        old.as_object_mut().unwrap().remove("dataset_content");
        std::fs::write(&path, old.to_string()).unwrap();
        let found = read_manifest(&dir).unwrap().unwrap();
        assert_eq!(found.dataset_content, None);
        let diff = found.differences(&manifest);
        assert_eq!(diff.len(), 1, "{diff:?}");
        assert!(diff[0].contains("a dataset whose content it did not record"), "{diff:?}");
        // One of the build before (the modification time of meta/info.json, no hash): the same.
        let content = old.as_object_mut().unwrap();
        content.insert(
            "dataset_content".into(),
            serde_json::json!({"total_episodes": 2, "total_frames": 10, "info_bytes": 100,
                               "info_modified_ns": 5, "data_bytes": 1000, "video_bytes": 0}),
        );
        std::fs::write(&path, old.to_string()).unwrap();
        assert_eq!(read_manifest(&dir).unwrap().unwrap().dataset_content, None);
        // The dataset's path is recorded but does not decide: a moved dataset keeps its cache.
        let mut moved = manifest.clone();
        moved.dataset = dir.join("elsewhere");
        assert!(manifest.differences(&moved).is_empty());
        assert!(manifest.differences(&manifest).is_empty());
        let mut regenerated = manifest.clone();
        regenerated.dataset_content.as_mut().unwrap().total_episodes = 3;
        let diff = manifest.differences(&regenerated);
        assert!(
            diff.len() == 1 && diff[0].contains("2 episodes") && diff[0].contains("3 episodes"),
            "{diff:?}"
        );
        write_shard(&shard_path(&dir, 0), 1, 1, 4, 8, &[0.5; 32], &[1.0; 4]).unwrap();
        assert!(has_shards(&dir).unwrap());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_dataset_content_changes_when_the_dataset_is_regenerated() {
        let dir = temp("content");
        let root = dir.join("dataset");
        let spec =
            crate::generate::GenerateSpec { episodes: 3, frames: 4, image_size: 16, ..Default::default() };
        crate::generate::write_dataset(&root, &spec).unwrap();
        let first = DatasetContent::of(&LeRobotDataset::open(&root).unwrap()).unwrap();
        assert_eq!((first.total_episodes, first.video_bytes), (3, 0));
        assert!(first.total_frames >= 9 && first.data_bytes > 0 && first.meta_bytes > 0, "{first:?}");
        assert_eq!(DatasetContent::of(&LeRobotDataset::open(&root).unwrap()).unwrap(), first, "stable");
        // Copied elsewhere, every file written anew (new timestamps): the same content.
        let copy = dir.join("copy");
        crate::files::copy_tree(&root, &copy).unwrap();
        assert_eq!(DatasetContent::of(&LeRobotDataset::open(&copy).unwrap()).unwrap(), first, "a copy");
        // One byte of the metadata changed: another fingerprint.
        let info = copy.join("meta/info.json");
        let mut bytes = std::fs::read(&info).unwrap();
        let at = bytes.iter().position(|&b| b == b':').unwrap();
        bytes.insert(at + 1, b' ');
        std::fs::write(&info, &bytes).unwrap();
        let (edited, _) = meta_fingerprint(&copy.join("meta")).unwrap();
        assert_ne!(edited, first.meta_fnv1a, "an edited metadata file");
        // The same path, regenerated (another seed, then more episodes): another content.
        std::fs::remove_dir_all(&root).unwrap();
        crate::generate::write_dataset(&root, &crate::generate::GenerateSpec { seed: 9, ..spec.clone() })
            .unwrap();
        let reseeded = DatasetContent::of(&LeRobotDataset::open(&root).unwrap()).unwrap();
        assert_ne!(reseeded, first);
        std::fs::remove_dir_all(&root).unwrap();
        crate::generate::write_dataset(&root, &crate::generate::GenerateSpec { episodes: 4, ..spec })
            .unwrap();
        let more = DatasetContent::of(&LeRobotDataset::open(&root).unwrap()).unwrap();
        assert_eq!(more.total_episodes, 4);
        assert_ne!(more, first);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A shard with `semantic` and `depth` as given (f16 bits, f32), written without the
    /// checks of [`write_shard`] (as a damaged or foreign file would be).
    fn raw_shard(path: &Path, shape: [usize; 3], d: usize, semantic: &[f16], depth: &[f32]) {
        let [t, m, p] = shape;
        let sem: Vec<u8> = semantic.iter().flat_map(|h| h.to_le_bytes()).collect();
        let dep: Vec<u8> = depth.iter().flat_map(|v| v.to_le_bytes()).collect();
        let bytes = serialize(
            path,
            vec![
                ("semantic", view(path, Dtype::F16, vec![t, m, p, d], &sem).unwrap()),
                ("depth", view(path, Dtype::F32, vec![t, m, p], &dep).unwrap()),
            ],
        )
        .unwrap();
        std::fs::write(path, bytes).unwrap();
    }

    #[test]
    fn non_finite_values_in_a_shard_are_named_with_the_episode_and_frame() {
        let dir = temp("nan");
        let (t, m, p, d) = (3, 1, 2, 2);
        write_language(&dir, &[vec![1.0, 2.0]], 2).unwrap();
        let episodes = [Episode { index: 4, from: 0, to: t }];
        for (bad_sem, bad_depth, name) in [
            (Some(f16::NAN), None, "semantic"),
            (Some(f16::INFINITY), None, "semantic"),
            (Some(f16::NEG_INFINITY), None, "semantic"),
            (None, Some(f32::NAN), "depth"),
        ] {
            let mut semantic = vec![f16::from_f32(0.5); t * m * p * d];
            let mut depth = vec![1.0f32; t * m * p];
            if let Some(v) = bad_sem {
                semantic[2 * m * p * d + 1] = v; // frame 2
            }
            if let Some(v) = bad_depth {
                depth[2 * m * p + 1] = v;
            }
            raw_shard(&shard_path(&dir, 4), [t, m, p], d, &semantic, &depth);
            let cache = FeatureCache::open(&dir, &episodes, m, p, d, 2).unwrap();
            assert!(cache.frame(4, 0).is_ok() && cache.frame(4, 1).is_ok(), "the good frames read");
            let e = cache.frame(4, 2).unwrap_err().to_string();
            assert!(
                e.contains("episode_000004.safetensors")
                    && e.contains("episode 4, frame 2")
                    && e.contains(&format!("`{name}`")),
                "{e}"
            );
        }
        // What reading refuses is not written: NaN, infinities, values past f16's range.
        let path = shard_path(&dir, 5);
        for bad in [f32::NAN, f32::INFINITY, 1e6] {
            let mut semantic = vec![0.5f32; t * m * p * d];
            semantic[m * p * d + 3] = bad;
            let e = write_shard(&path, t, m, p, d, &semantic, &[1.0; 6]).unwrap_err().to_string();
            assert!(e.contains("episode_000005.safetensors") && e.contains("frame 1"), "{e}");
        }
        let mut depth = vec![1.0f32; t * m * p];
        depth[5] = f32::NEG_INFINITY;
        let e = write_shard(&path, t, m, p, d, &[0.5; 12], &depth).unwrap_err().to_string();
        assert!(e.contains("frame 2") && e.contains("depth"), "{e}");
        assert!(!path.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
