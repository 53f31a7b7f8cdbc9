//! A cache of frozen-encoder outputs for a dataset, so that training reads features instead of
//! running SigLIP and Depth-Anything-V2 on every sample: one safetensors shard per episode,
//! `episode_{index:06}.safetensors`, holding
//!
//! - `semantic` (T, M, P, d_s) f16 — the semantic patch features of the episode's T frames;
//! - `depth` (T, M, P) f32 — depth at the patch centres (sensor or depth encoder);
//!
//! and `language.safetensors` with `language` (tasks, d_l) f32, one embedding per task of
//! `meta/tasks`, plus `cache.json` describing what made them. Shards are memory-mapped and read
//! one frame at a time; each is written atomically, so an interrupted build resumes at the first
//! episode without a shard.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use half::f16;
use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};

use crate::chunks::Episode;
use crate::error::{DataError, Result};
use crate::files::write_atomic;

pub const MANIFEST_FILE: &str = "cache.json";
pub const LANGUAGE_FILE: &str = "language.safetensors";

/// What made a cache; a cache is reused only when this matches exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheManifest {
    /// The encoders, as configured (paths or repository ids).
    pub encoders: serde_json::Value,
    /// The dataset's directory.
    pub dataset: PathBuf,
    /// The data config's cameras (image, flip, depth features).
    pub cameras: serde_json::Value,
    pub num_patches: usize,
    pub d_sem: usize,
    pub d_lang: usize,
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
    let sem: Vec<u8> = semantic.iter().flat_map(|v| f16::from_f32(*v).to_le_bytes()).collect();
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

/// Reads a cache's manifest, if it has one.
pub fn read_manifest(dir: &Path) -> Option<CacheManifest> {
    let text = std::fs::read_to_string(dir.join(MANIFEST_FILE)).ok()?;
    serde_json::from_str(&text).ok()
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
        let semantic = bytes.chunks_exact(2).map(|b| f16::from_le_bytes([b[0], b[1]]).to_f32()).collect();
        let per_depth = self.m * self.p;
        let dep = shard.file.get("depth").map_err(bad)?;
        let depth = f32s(&dep.data()[offset * per_depth * 4..(offset + 1) * per_depth * 4]).collect();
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
            cameras: serde_json::json!([]),
            num_patches: p,
            d_sem: d,
            d_lang: 3,
        };
        write_manifest(&dir, &manifest).unwrap();
        write_language(&dir, &[vec![1.0, 2.0, 3.0], vec![4.0, 5.0, 6.0]], 3).unwrap();
        assert_eq!(read_manifest(&dir), Some(manifest));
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
}
