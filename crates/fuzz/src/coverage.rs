//! Code coverage as feedback, when the build is instrumented by LLVM's SanitizerCoverage with
//! inline 8-bit counters — stable rustc flags, no nightly needed (`scripts/fuzz.sh --coverage`):
//!
//! ```text
//! RUSTFLAGS="-Cpasses=sancov-module -Cllvm-args=-sanitizer-coverage-level=3 \
//!            -Cllvm-args=-sanitizer-coverage-inline-8bit-counters"
//! ```
//!
//! Each instrumented module registers its counters through `__sanitizer_cov_8bit_counters_init`
//! before `main`; every edge the code takes increments one. After each input the engine reads
//! them as libFuzzer does (a counter's hit count in buckets 1, 2, 3, 4–7, 8–15, 16–31, 32–127,
//! 128+), keeps the input when it reached a new (edge, bucket), and clears them. In a build
//! without the flags, nothing registers and the engine runs on its outcome feedback alone.

use std::sync::Mutex;

/// The counter regions registered, as (start, end) addresses.
static REGIONS: Mutex<Vec<(usize, usize)>> = Mutex::new(Vec::new());
/// Buckets seen per counter, over all regions in order.
static SEEN: Mutex<Vec<u8>> = Mutex::new(Vec::new());

/// Called by SanitizerCoverage's module constructors with each module's counters.
///
/// # Safety
/// `start..end` must be the module's counter array, alive for the whole program (as LLVM
/// guarantees).
#[no_mangle]
pub unsafe extern "C" fn __sanitizer_cov_8bit_counters_init(start: *mut u8, end: *mut u8) {
    if start < end {
        REGIONS.lock().unwrap_or_else(|e| e.into_inner()).push((start as usize, end as usize));
    }
}

fn bucket(count: u8) -> u8 {
    match count {
        0 => 0,
        1 => 1,
        2 => 2,
        3 => 4,
        4..=7 => 8,
        8..=15 => 16,
        16..=31 => 32,
        32..=127 => 64,
        128..=255 => 128,
    }
}

/// Whether this build counts coverage.
pub fn instrumented() -> bool {
    !REGIONS.lock().unwrap_or_else(|e| e.into_inner()).is_empty()
}

fn for_each_region(mut f: impl FnMut(&mut [u8], usize)) {
    let regions = REGIONS.lock().unwrap_or_else(|e| e.into_inner());
    let mut offset = 0;
    for &(start, end) in regions.iter() {
        // SAFETY: a registered region is a live counter array of the program (see above);
        // counters are bytes that instrumented code increments without synchronisation, which
        // at worst loses a count.
        let counters = unsafe { std::slice::from_raw_parts_mut(start as *mut u8, end - start) };
        f(counters, offset);
        offset += end - start;
    }
}

/// Clears the counters (before the first input).
pub fn reset() {
    for_each_region(|c, _| c.fill(0));
}

/// Records the counters of the input just run, clears them, and says whether it reached a new
/// (edge, bucket).
pub fn collect_new() -> bool {
    let mut seen = SEEN.lock().unwrap_or_else(|e| e.into_inner());
    let mut new = false;
    for_each_region(|counters, offset| {
        if seen.len() < offset + counters.len() {
            seen.resize(offset + counters.len(), 0);
        }
        // Most counters are zero: skip them eight at a time.
        // SAFETY: u64 has no invalid bit patterns; align_to_mut splits off unaligned ends.
        let (head, words, tail) = unsafe { counters.align_to_mut::<u64>() };
        let mut visit = |bytes: &mut [u8], base: usize| {
            for (j, c) in bytes.iter_mut().enumerate() {
                if *c != 0 {
                    let b = bucket(*c);
                    let s = &mut seen[base + j];
                    if b & !*s != 0 {
                        *s |= b;
                        new = true;
                    }
                    *c = 0;
                }
            }
        };
        visit(head, offset);
        let mut base = offset + head.len();
        for w in words.iter_mut() {
            if *w != 0 {
                visit(&mut w.to_ne_bytes(), base);
                *w = 0;
            }
            base += 8;
        }
        visit(tail, base);
    });
    new
}

/// Counters hit at least once so far.
pub fn edges() -> usize {
    SEEN.lock().unwrap_or_else(|e| e.into_inner()).iter().filter(|&&s| s != 0).count()
}
