//! `gaussvla-fuzz`: fuzz one target or all of them (see `docs/fuzzing.md`).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Result};
use clap::Parser;
use gaussvla_fuzz::{alloc, coverage, fuzz, targets, Options};

#[global_allocator]
static ALLOC: alloc::Counting = alloc::Counting;

#[derive(Parser)]
#[command(about = "Fuzz GaussVLA's decoders and parsers: panics, hangs and memory per input")]
struct Args {
    /// `request`, `observation`, `metadata`, `parquet`, `checkpoint`, `config`, `served`, `state-dict`, or `all`.
    #[arg(long, default_value = "all")]
    target: String,
    /// Inputs per target.
    #[arg(long, default_value_t = 1_000_000)]
    iterations: u64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Seconds one input may take before it counts as a hang.
    #[arg(long, default_value_t = 10.0)]
    timeout_s: f64,
    /// MiB one input may allocate (above what was live before it).
    #[arg(long, default_value_t = 512)]
    max_input_mb: u64,
    /// Scratch files of the targets (tmpfs is fastest).
    #[arg(long, default_value = "/dev/shm/gaussvla-fuzz")]
    work: PathBuf,
    /// Failing inputs and the JSON report.
    #[arg(long, default_value = "runs/fuzz")]
    out: PathBuf,
    /// Seconds between status lines.
    #[arg(long, default_value_t = 30.0)]
    report_s: f64,
    /// Run saved inputs once each instead of fuzzing (a failing input's file name starts with
    /// its target's name), printing each outcome.
    #[arg(long, num_args = 1..)]
    replay: Vec<PathBuf>,
}

fn main() -> Result<()> {
    let args = Args::parse();
    let work = args.work.join(std::process::id().to_string());
    let all = targets::all(&work)?;
    if !args.replay.is_empty() {
        let mut panics = 0;
        for path in &args.replay {
            let file = path.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            let target = all
                .iter()
                .find(|t| file.starts_with(&format!("{}-", t.name())))
                .or_else(|| all.iter().find(|t| t.name() == args.target))
                .ok_or_else(|| anyhow::anyhow!("{}: name a target with --target", path.display()))?;
            let input = std::fs::read(path)?;
            match gaussvla_fuzz::engine::run_once(target.as_ref(), &input) {
                Ok(outcome) => println!("{}: {} → {outcome}", path.display(), target.name()),
                Err(panic) => {
                    println!("{}: {} → PANIC {panic}", path.display(), target.name());
                    panics += 1;
                }
            }
        }
        let _ = std::fs::remove_dir_all(&work);
        if panics > 0 {
            bail!("{panics} of {} inputs panicked", args.replay.len());
        }
        return Ok(());
    }
    let chosen: Vec<_> = all.iter().filter(|t| args.target == "all" || t.name() == args.target).collect();
    if chosen.is_empty() {
        let names: Vec<_> = all.iter().map(|t| t.name()).collect();
        bail!("--target {}: not one of {} (or all)", args.target, names.join(", "));
    }
    eprintln!(
        "gaussvla-fuzz: {} target(s), {} inputs each, coverage feedback {}",
        chosen.len(),
        args.iterations,
        if coverage::instrumented() { "on (SanitizerCoverage)" } else { "off (outcome feedback only)" }
    );
    let opts = Options {
        iterations: args.iterations,
        seed: args.seed,
        timeout: Duration::from_secs_f64(args.timeout_s),
        max_input_bytes: args.max_input_mb << 20,
        out: args.out.clone(),
        report_every: Some(Duration::from_secs_f64(args.report_s)),
    };
    let mut reports = Vec::new();
    let mut failed = false;
    for target in chosen {
        let summary = fuzz(target.as_ref(), &opts);
        println!("{}", summary.line());
        for f in &summary.failures {
            println!("  {}: {} ({})", f.kind, f.message, f.path.display());
        }
        failed |= !summary.failures.is_empty();
        reports.push(summary.to_json());
    }
    std::fs::create_dir_all(&args.out)?;
    let report = args.out.join(format!("report-{}.json", args.target));
    let text = serde_json::to_string_pretty(&serde_json::json!({
        "instrumented": coverage::instrumented(), "seed": args.seed, "targets": reports,
    }))? + "\n";
    gaussvla_model::checkpoint::write_text_atomic(&report, &text)?;
    println!("wrote {}", report.display());
    let _ = std::fs::remove_dir_all(&work);
    if failed {
        bail!("failures found; their inputs are under {}", args.out.display());
    }
    Ok(())
}
