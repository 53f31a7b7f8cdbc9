//! Where encoder weights come from: a local directory in Hugging Face layout (`config.json`,
//! `model.safetensors`, …), a single weights file, or a repository id resolved in the Hugging
//! Face cache (`HF_HUB_CACHE`, else `HF_HOME/hub`, else `~/.cache/huggingface/hub`). Nothing is
//! ever downloaded: when files are missing, the error says where it looked and the command that
//! fetches them.

use std::path::{Path, PathBuf};

use crate::error::{EncoderError, Result};

/// The files of one model, found.
#[derive(Debug, Clone)]
pub struct ModelFiles {
    /// What the user named (a path or a repository id), for messages.
    pub name: String,
    /// The directory holding the files (a cache snapshot for repository ids).
    pub dir: PathBuf,
    /// A single weights file the user named instead of a directory.
    pub file: Option<PathBuf>,
}

impl ModelFiles {
    /// `file` inside the model's directory, if present.
    pub fn get(&self, file: &str) -> Option<PathBuf> {
        let path = self.dir.join(file);
        path.is_file().then_some(path)
    }

    /// `file`, or an error naming the directory.
    pub fn require(&self, file: &str) -> Result<PathBuf> {
        self.get(file).ok_or_else(|| {
            EncoderError::Checkpoint(format!("{}: {file} not found in {}", self.name, self.dir.display()))
        })
    }
}

/// The Hugging Face hub cache this process would use.
pub fn cache_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("HF_HUB_CACHE").filter(|d| !d.is_empty()) {
        return PathBuf::from(dir);
    }
    if let Some(home) = std::env::var_os("HF_HOME").filter(|d| !d.is_empty()) {
        return PathBuf::from(home).join("hub");
    }
    hf_hub::Cache::default().path().clone()
}

fn looks_like_repo_id(name: &str) -> bool {
    let parts: Vec<&str> = name.split('/').collect();
    parts.len() == 2
        && parts.iter().all(|p| {
            !p.is_empty()
                && !p.starts_with('.')
                && p.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
        })
}

/// Files the fetch command in errors also names: used when present (processor settings,
/// special tokens), never required.
pub const SUGGESTED_FILES: [&str; 3] =
    ["preprocessor_config.json", "tokenizer_config.json", "special_tokens_map.json"];

/// Finds a model named by a path or a repository id; `required` are the files it needs
/// (`what` names the encoder in errors, e.g. "semantic encoder").
pub fn locate(name: &str, required: &[&str], what: &str) -> Result<ModelFiles> {
    locate_in(name, required, what, &cache_dir())
}

/// [`locate`] with an explicit hub cache directory.
pub fn locate_in(name: &str, required: &[&str], what: &str, cache: &Path) -> Result<ModelFiles> {
    let path = Path::new(name);
    if path.is_file() {
        let dir = path.parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf);
        return Ok(ModelFiles { name: name.to_string(), dir, file: Some(path.to_path_buf()) });
    }
    if path.is_dir() {
        let missing: Vec<&str> = required.iter().copied().filter(|f| !path.join(f).is_file()).collect();
        if !missing.is_empty() {
            return Err(EncoderError::Checkpoint(format!(
                "{what} `{name}`: the directory lacks {}; it needs {} (the files of the Hugging Face repository)",
                missing.join(", "),
                required.join(", ")
            )));
        }
        return Ok(ModelFiles { name: name.to_string(), dir: path.to_path_buf(), file: None });
    }
    if !looks_like_repo_id(name) {
        return Err(EncoderError::Checkpoint(format!(
            "{what} `{name}`: no such file or directory, and not a Hugging Face repository id (owner/name)"
        )));
    }
    let repo = hf_hub::Cache::new(cache.to_path_buf()).model(name.to_string());
    let found: Vec<Option<PathBuf>> = required.iter().map(|f| repo.get(f)).collect();
    if let Some(Some(first)) = found.first() {
        if found.iter().all(Option::is_some) {
            let dir = first.parent().expect("a cached file has a snapshot directory").to_path_buf();
            return Ok(ModelFiles { name: name.to_string(), dir, file: None });
        }
    }
    let missing: Vec<&str> =
        required.iter().zip(&found).filter(|(_, p)| p.is_none()).map(|(f, _)| *f).collect();
    let repo_dir = cache.join(format!("models--{}", name.replace('/', "--")));
    // The optional files that go with these: image processors with weights, special tokens
    // with a tokenizer.
    let extra: &[&str] =
        if required.contains(&"tokenizer.json") { &SUGGESTED_FILES[1..] } else { &SUGGESTED_FILES[..1] };
    Err(EncoderError::Checkpoint(format!(
        "{what} `{name}`: {} not found. Looked in the Hugging Face cache at {} (set HF_HUB_CACHE or \
         HF_HOME for another cache; gaussvla never downloads). Fetch the files with\n    \
         hf download {name} {}\nor name a local directory that holds them.",
        missing.join(", "),
        repo_dir.display(),
        required.iter().chain(extra).copied().collect::<Vec<_>>().join(" ")
    )))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn repo_ids_and_paths_are_told_apart() {
        assert!(looks_like_repo_id("google/siglip-so400m-patch14-224"));
        assert!(looks_like_repo_id("depth-anything/Depth-Anything-V2-Small-hf"));
        assert!(!looks_like_repo_id("./models/siglip"));
        assert!(!looks_like_repo_id("/models/siglip"));
        assert!(!looks_like_repo_id("siglip"));
        assert!(!looks_like_repo_id("a/b/c"));
    }

    #[test]
    fn cached_snapshots_are_found_and_missing_files_name_the_fetch_command() {
        let cache = std::env::temp_dir().join(format!("gaussvla-hub-{}", std::process::id()));
        let repo = cache.join("models--org--tiny");
        std::fs::create_dir_all(repo.join("refs")).unwrap();
        std::fs::create_dir_all(repo.join("snapshots/abc123")).unwrap();
        std::fs::write(repo.join("refs/main"), "abc123").unwrap();
        std::fs::write(repo.join("snapshots/abc123/config.json"), "{}").unwrap();
        let err = locate_in("org/tiny", &["config.json", "model.safetensors"], "semantic encoder", &cache)
            .unwrap_err()
            .to_string();
        assert!(err.contains("model.safetensors not found"), "{err}");
        assert!(err.contains("hf download org/tiny config.json model.safetensors"), "{err}");
        assert!(err.contains(&repo.display().to_string()), "{err}");
        std::fs::write(repo.join("snapshots/abc123/model.safetensors"), "").unwrap();
        let files = locate_in("org/tiny", &["config.json", "model.safetensors"], "x", &cache).unwrap();
        assert_eq!(files.dir, repo.join("snapshots/abc123"));
        assert!(files.get("config.json").is_some() && files.get("tokenizer.json").is_none());
        let err = locate_in("org/absent", &["config.json"], "x", &cache).unwrap_err().to_string();
        assert!(err.contains("hf download org/absent config.json"), "{err}");
        let err = locate_in(&repo.display().to_string(), &["tokenizer.json"], "language encoder", &cache)
            .unwrap_err()
            .to_string();
        assert!(err.contains("lacks tokenizer.json"), "{err}");
        let err = locate_in("nowhere", &["config.json"], "x", &cache).unwrap_err().to_string();
        assert!(err.contains("no such file or directory"), "{err}");
        std::fs::remove_dir_all(&cache).unwrap();
    }
}
