//! Crash points, for the tests of crash safety: with `GAUSSVLA_FAILPOINT=NAME` (or `NAME@N`,
//! the N-th time) the process kills itself when it reaches the point `NAME`, as `kill -9` would
//! stop it there: no destructors, no buffers flushed, temporary files left behind. Unset (always, but
//! in those tests), a point costs one load of a cached flag.
//!
//! Points: `write:FILE` (a file written to its temporary name, not yet renamed over FILE),
//! `write-partial:FILE` (half of it written), `dir:NAME` (a directory written whole by
//! `checkpoint::write_dir_atomic`, complete under its temporary name), `checkpoint:before-rename` (a checkpoint directory
//! complete under its temporary name), `checkpoint:before-latest` (renamed into place, `latest`
//! not yet updated).

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

/// The environment variable that arms a point.
pub const ENV: &str = "GAUSSVLA_FAILPOINT";

/// The armed point and the hit that triggers it (1 = the first).
fn armed() -> Option<&'static (String, u64)> {
    static ARMED: OnceLock<Option<(String, u64)>> = OnceLock::new();
    ARMED
        .get_or_init(|| {
            let spec = std::env::var(ENV).ok()?;
            match spec.rsplit_once('@') {
                Some((name, n)) => Some((name.to_string(), n.parse().ok()?)),
                None => Some((spec, 1)),
            }
        })
        .as_ref()
}

/// Whether the point `name` is armed and reached for the time that triggers it.
pub fn triggered(name: &str) -> bool {
    static HITS: AtomicU64 = AtomicU64::new(0);
    match armed() {
        Some((armed, n)) if armed == name => HITS.fetch_add(1, Ordering::Relaxed) + 1 == *n,
        _ => false,
    }
}

/// Stops the process with SIGKILL (elsewhere: an abort), as a crash at the point `name` would.
pub fn crash(name: &str) -> ! {
    eprintln!("{ENV}: crashing at `{name}`");
    #[cfg(unix)]
    // SAFETY: kill(2) on this process' own id has no memory effects on it.
    unsafe {
        libc::kill(libc::getpid(), libc::SIGKILL);
    }
    std::process::abort()
}

/// Crashes here when the point `name` is armed and due.
pub fn hit(name: &str) {
    if triggered(name) {
        crash(name);
    }
}
