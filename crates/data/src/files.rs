//! Writing files so that readers see the old file or the new one, never a partial one, even
//! after a crash or a power loss.

use std::path::Path;

use crate::error::{DataError, Result};

/// Writes `bytes` to `path` through a temporary file in the same directory, flushed to the disk,
/// then a rename (the directory's entry is flushed by whoever completes the directory: a
/// checkpoint's writer, say).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let io = |e| DataError::Io { path: path.display().to_string(), error: e };
    let dir = path.parent().unwrap_or_else(|| Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("out");
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    std::fs::File::create(&tmp)
        .and_then(|mut f| std::io::Write::write_all(&mut f, bytes).and_then(|()| f.sync_all()))
        .map_err(io)?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
}
