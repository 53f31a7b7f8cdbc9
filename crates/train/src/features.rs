//! Building the frozen-encoder feature cache of a dataset (`gaussvla_data::feature_cache`):
//! every frame of every camera through SigLIP and Depth-Anything-V2 (or the camera's depth
//! sensor), every task's instruction through CLIP, written episode by episode so that an
//! interrupted build resumes where it stopped.
//!
//! A cache is reused only under its manifest (`cache.json`): one that records other encoders,
//! cameras, shapes or a dataset of other content ([`DatasetContent`]: regenerated, extended or
//! edited since the cache was built; where the dataset lies does not matter) is refused, naming
//! the file; so is a manifest that exists but cannot be read or parsed, and shards with no
//! manifest beside them.
//! Nothing is deleted: the message says to delete the cache directory (it is then rebuilt) or
//! to set `train.feature_cache` to another one.

use std::io::IsTerminal;
use std::path::Path;
use std::time::Instant;

use gaussvla_data::feature_cache::{self, shard_path, CacheManifest, DatasetContent, FeatureCache};
use gaussvla_data::source::{DataSpec, SampleSource};
use gaussvla_data::LeRobotDataset;
use gaussvla_encoders::pipeline::{FrozenEncoders, PolicyShape};
use gaussvla_encoders::EncoderSpec;

use crate::run::{RunError, RunResult};

/// The manifest a cache of `data` (opened as `dataset`) under these encoders, for a policy of
/// `shape`, must have.
pub fn manifest(
    spec: &EncoderSpec,
    data: &DataSpec,
    dataset: &LeRobotDataset,
    shape: &PolicyShape,
) -> RunResult<CacheManifest> {
    Ok(CacheManifest {
        encoders: serde_json::to_value(spec).expect("an encoder spec serialises"),
        dataset: data.root.clone(),
        dataset_content: Some(DatasetContent::of(dataset)?),
        cameras: serde_json::to_value(&data.cameras).expect("cameras serialise"),
        num_patches: (shape.image_size / shape.patch_size).pow(2),
        d_sem: shape.d_sem,
        d_lang: shape.d_lang,
    })
}

/// Opens the cache at `dir`, first encoding the episodes that have no shard yet (and the
/// instructions, if they are not cached). `load` gives the encoders, called only when there is
/// something to encode: a complete cache opens without them. A manifest that does not match
/// `expected`, cannot be read or parsed, or is missing beside existing shards is refused (see
/// the module's documentation), before anything is encoded or written.
pub fn build_cache(
    source: &SampleSource,
    load: impl FnOnce() -> RunResult<FrozenEncoders>,
    expected: &CacheManifest,
    dir: &Path,
    progress: bool,
) -> RunResult<FeatureCache> {
    let io = |e: std::io::Error| RunError(format!("{}: {e}", dir.display()));
    let manifest_path = dir.join(feature_cache::MANIFEST_FILE);
    let has_manifest = match feature_cache::read_manifest(dir)? {
        // Every field but the dataset's path, which it records for the reader only.
        Some(found) if !found.differences(expected).is_empty() => {
            return Err(RunError(format!(
                "{}: this feature cache does not fit this run: it was made from {} ({}); delete it or set \
                 train.feature_cache to another directory",
                dir.display(),
                found.differences(expected).join(", "),
                manifest_path.display()
            )))
        }
        Some(_) => true,
        // The manifest is written before the first shard: shards without one are of unknown
        // origin (a manifest deleted by hand), not to be claimed for these encoders.
        None if feature_cache::has_shards(dir)? => {
            return Err(RunError(format!(
                "{}: holds feature shards but no {} saying what made them; delete the directory (it is \
                 rebuilt) or set train.feature_cache to another directory",
                dir.display(),
                feature_cache::MANIFEST_FILE
            )))
        }
        None => false,
    };
    let (m, p, d) = (source.shape.num_cameras, expected.num_patches, expected.d_sem);
    let todo: Vec<_> =
        source.episodes().iter().filter(|e| !shard_path(dir, e.index).is_file()).copied().collect();
    let frames: usize = todo.iter().map(|e| e.len()).sum();
    let language_cached = dir.join(feature_cache::LANGUAGE_FILE).is_file();
    let encoders = if frames > 0 || !language_cached { Some(load()?) } else { None };
    if !has_manifest {
        std::fs::create_dir_all(dir).map_err(io)?;
        feature_cache::write_manifest(dir, expected)?;
    }
    if let (Some(encoders), true) = (&encoders, frames > 0) {
        let started = Instant::now();
        let bar = (progress && std::io::stderr().is_terminal()).then(|| {
            let bar = indicatif::ProgressBar::new(frames as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template(
                    "encoding {elapsed_precise} [{bar:30}] {pos}/{len} frames {per_sec} ETA {eta}",
                )
                .expect("a valid template"),
            );
            bar
        });
        let mut done = 0usize;
        for episode in &todo {
            let mut semantic = Vec::with_capacity(episode.len() * m * p * d);
            let mut depth = Vec::with_capacity(episode.len() * m * p);
            for t in episode.from..episode.to {
                let raw = source.raw_frame(t)?;
                let frame = encoders
                    .encode_raw(raw)
                    .map_err(|e| RunError(format!("episode {}, frame {t}: {e}", episode.index)))?;
                semantic.extend(frame.semantic);
                depth.extend(frame.depth);
                done += 1;
                if let Some(bar) = &bar {
                    bar.inc(1);
                }
            }
            feature_cache::write_shard(
                &shard_path(dir, episode.index),
                episode.len(),
                m,
                p,
                d,
                &semantic,
                &depth,
            )?;
            if bar.is_none() && progress {
                eprintln!(
                    "feature cache: episode {} done, {done}/{frames} frames, {:.1} frames/s",
                    episode.index,
                    done as f64 / started.elapsed().as_secs_f64()
                );
            }
        }
        if let Some(bar) = bar {
            bar.finish_and_clear();
        }
    }
    if let Some(encoders) = &encoders {
        let language = source
            .task_texts
            .iter()
            .map(|text| encoders.encode_prompt(text))
            .collect::<Result<Vec<_>, _>>()?;
        feature_cache::write_language(dir, &language, expected.d_lang)?;
    }
    Ok(FeatureCache::open(dir, source.episodes(), m, p, d, expected.d_lang)?)
}
