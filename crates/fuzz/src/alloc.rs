//! A counting global allocator: live and peak bytes, and a limit per input. An input whose code
//! asks for more than the limit (above what was live when it started) is written to
//! `fuzz-oom-input` in the working directory with raw system calls, and the process aborts:
//! the decoders must size their allocations from what they were given, not from what a header
//! claims.
//!
//! Install it in the binary that fuzzes: `#[global_allocator] static A: Counting = Counting;`.
//! Without it, the counts stay zero and no limit applies.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicPtr, AtomicU64, AtomicUsize, Ordering};

pub struct Counting;

static LIVE: AtomicU64 = AtomicU64::new(0);
static PEAK: AtomicU64 = AtomicU64::new(0);
static BASE: AtomicU64 = AtomicU64::new(0);
static LIMIT: AtomicU64 = AtomicU64::new(u64::MAX);
static INPUT: AtomicPtr<u8> = AtomicPtr::new(std::ptr::null_mut());
static INPUT_LEN: AtomicUsize = AtomicUsize::new(0);

/// Writes the current input to `fuzz-oom-input` without allocating.
fn dump_input() {
    let (ptr, len) = (INPUT.load(Ordering::Relaxed), INPUT_LEN.load(Ordering::Relaxed));
    #[cfg(unix)]
    // SAFETY: `ptr`/`len` describe the input of the running iteration, alive until it ends
    // (`set_current_input`); open/write/close take no Rust memory.
    unsafe {
        let msg = b"fuzz: an input allocated beyond the limit; it is in ./fuzz-oom-input\n";
        libc::write(2, msg.as_ptr().cast(), msg.len());
        let fd =
            libc::open(c"fuzz-oom-input".as_ptr(), libc::O_WRONLY | libc::O_CREAT | libc::O_TRUNC, 0o644);
        if fd >= 0 && !ptr.is_null() {
            libc::write(fd, ptr.cast(), len);
            libc::close(fd);
        }
    }
    let _ = (ptr, len);
}

fn grow(size: usize) -> bool {
    let live = LIVE.fetch_add(size as u64, Ordering::Relaxed) + size as u64;
    PEAK.fetch_max(live, Ordering::Relaxed);
    if live.saturating_sub(BASE.load(Ordering::Relaxed)) > LIMIT.load(Ordering::Relaxed) {
        LIMIT.store(u64::MAX, Ordering::Relaxed);
        dump_input();
        return false;
    }
    true
}

// SAFETY: every call forwards to the system allocator; only counters are added.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if !grow(layout.size()) {
            std::process::abort();
        }
        System.alloc(layout)
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if !grow(layout.size()) {
            std::process::abort();
        }
        System.alloc_zeroed(layout)
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size() as u64, Ordering::Relaxed);
        System.dealloc(ptr, layout)
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if new_size > layout.size() {
            if !grow(new_size - layout.size()) {
                std::process::abort();
            }
        } else {
            LIVE.fetch_sub((layout.size() - new_size) as u64, Ordering::Relaxed);
        }
        System.realloc(ptr, layout, new_size)
    }
}

/// The most one input may allocate above what was live when it started.
pub fn set_limit(bytes: u64) {
    LIMIT.store(bytes, Ordering::Relaxed);
}

/// Records the input running now (written out if it breaks the limit).
pub fn set_current_input(input: &[u8]) {
    INPUT.store(input.as_ptr() as *mut u8, Ordering::Relaxed);
    INPUT_LEN.store(input.len(), Ordering::Relaxed);
}

/// Starts an input: the live bytes now, which its peak is measured from.
pub fn begin_input() -> u64 {
    let live = LIVE.load(Ordering::Relaxed);
    BASE.store(live, Ordering::Relaxed);
    PEAK.store(live, Ordering::Relaxed);
    live
}

/// The most bytes live above `base` since [`begin_input`].
pub fn peak_since(base: u64) -> u64 {
    PEAK.load(Ordering::Relaxed).saturating_sub(base)
}
