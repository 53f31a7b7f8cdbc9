//! A short slice of every fuzz target, as CI runs it: each target's seeds and a few thousand
//! mutations with no panic, no hang and under 256 MiB per input. `gaussvla-fuzz` runs the long
//! campaign (`docs/fuzzing.md`).

use std::time::Duration;

use gaussvla_fuzz::{alloc, fuzz, targets, Options};

#[global_allocator]
static ALLOC: alloc::Counting = alloc::Counting;

#[test]
fn every_target_survives_a_slice_of_mutated_inputs() {
    let iterations = std::env::var("GAUSSVLA_FUZZ_SLICE").ok().and_then(|n| n.parse().ok()).unwrap_or(3000);
    let work = std::env::temp_dir().join(format!("gaussvla-fuzz-slice-{}", std::process::id()));
    let opts = Options {
        iterations,
        seed: 0x51ce,
        timeout: Duration::from_secs(20),
        max_input_bytes: 256 << 20,
        out: work.join("failures"),
        report_every: None,
    };
    let mut lines = Vec::new();
    for target in targets::all(&work).unwrap() {
        let summary = fuzz(target.as_ref(), &opts);
        eprintln!("{}", summary.line());
        assert!(summary.failures.is_empty(), "{}: {:#?}", summary.line(), summary.failures);
        assert_eq!(summary.iterations, iterations);
        // The seeds are accepted and the mutations mostly refused: both paths are exercised.
        assert!(summary.accepted > 0 && summary.refused > 0, "{}", summary.line());
        assert!(summary.max_input_bytes > 0, "the counting allocator saw nothing");
        lines.push(summary.line());
    }
    assert_eq!(lines.len(), 8);
    let _ = std::fs::remove_dir_all(&work);
}

/// Inputs the long campaign found (a panic of the parquet reader on two corrupted files, and a
/// checkpoint whose `d_lang` of 2³² made building the parameter list allocate without bound, and
/// one whose `mamba_layers` of 2⁶⁴ − 1 built layers without end; the coverage campaign: an
/// episode `length` of 2⁶⁴ − 1 in a v2.1 `episodes.jsonl` overflowed the frame count, and a parquet
/// dictionary page claiming 1.35 G values in 8 bytes made the parquet reader allocate 5 GiB):
/// each is now refused with an error, within the memory limit.
#[test]
fn what_the_campaign_found_stays_fixed() {
    let work = std::env::temp_dir().join(format!("gaussvla-fuzz-regressions-{}", std::process::id()));
    let targets = targets::all(&work).unwrap();
    alloc::set_limit(256 << 20);
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/regressions");
    let mut replayed = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_str().unwrap().to_string();
        let target =
            targets.iter().find(|t| name.starts_with(&format!("{}-", t.name()))).expect("a target prefix");
        let input = std::fs::read(&path).unwrap();
        let outcome = gaussvla_fuzz::engine::run_once(target.as_ref(), &input);
        let outcome = outcome.unwrap_or_else(|panic| panic!("{name} panicked: {panic}"));
        assert!(outcome.starts_with("refused: "), "{name}: {outcome}");
        replayed += 1;
    }
    assert_eq!(replayed, 6);
    let _ = std::fs::remove_dir_all(&work);
}
