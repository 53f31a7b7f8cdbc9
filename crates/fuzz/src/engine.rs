//! The mutation engine: seeds → stacked mutations → the target, each input checked for panics,
//! hangs and memory; inputs that reach something new join the corpus.
//!
//! "Something new" is, in every build, a new kind of outcome (the target's error message with
//! its numbers blanked: a parser that says something it has not said before has taken a new
//! path), and, in a build instrumented with LLVM's SanitizerCoverage (see `coverage`), a new
//! edge or hit-count bucket of the code, as libFuzzer judges it.

use std::collections::HashSet;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use gaussvla_data::files::{fnv1a, FNV1A_START};

use crate::alloc;
use crate::coverage;
use crate::mutate::{mutate, Rng};

/// What a target does with one input.
pub trait Target: Send + Sync {
    fn name(&self) -> &'static str;
    /// Valid (and some invalid) inputs to start from.
    fn seeds(&self) -> Vec<Vec<u8>>;
    /// Runs the code under test on `input`; `Err` is a clean refusal (expected for most inputs).
    fn run(&self, input: &[u8]) -> Result<(), String>;
    /// A structure-aware mutation, when the target has one (tried on some of the inputs).
    fn mutate(&self, _input: &[u8], _rng: &mut Rng) -> Option<Vec<u8>> {
        None
    }
    /// The largest input worth trying.
    fn max_len(&self) -> usize {
        1 << 20
    }
}

/// How long and how hard to fuzz.
#[derive(Debug, Clone)]
pub struct Options {
    pub iterations: u64,
    pub seed: u64,
    /// One input taking longer than this is a hang: the input is saved and the process stops.
    pub timeout: Duration,
    /// One input allocating more than this (above what was live before it) is a failure.
    pub max_input_bytes: u64,
    /// Where failing inputs are written.
    pub out: PathBuf,
    /// Print a status line this often (None: quiet).
    pub report_every: Option<Duration>,
}

/// A failing input.
#[derive(Debug, Clone)]
pub struct Failure {
    pub kind: &'static str,
    pub message: String,
    pub path: PathBuf,
}

/// What a campaign did.
#[derive(Debug, Clone, Default)]
pub struct Summary {
    pub target: String,
    pub iterations: u64,
    pub seconds: f64,
    /// Inputs that ran without an error (accepted), and refusals.
    pub accepted: u64,
    pub refused: u64,
    pub corpus: usize,
    /// Kinds of outcome seen (distinct error messages, numbers blanked).
    pub outcomes: usize,
    /// Coverage counters hit at least once (0 without instrumentation).
    pub edges: usize,
    /// The most any one input allocated above what was live before it, and the slowest input.
    pub max_input_bytes: u64,
    pub max_input_ms: f64,
    pub failures: Vec<Failure>,
}

impl Summary {
    pub fn line(&self) -> String {
        format!(
            "{:<12} {:>9} inputs in {:>6.1} s ({:>6.0}/s): {} accepted, {} refused, corpus {}, {} outcomes, {} \
             edges; max per input {:.1} MiB, {:.1} ms; {} failures",
            self.target,
            self.iterations,
            self.seconds,
            self.iterations as f64 / self.seconds.max(1e-9),
            self.accepted,
            self.refused,
            self.corpus,
            self.outcomes,
            self.edges,
            self.max_input_bytes as f64 / 1048576.0,
            self.max_input_ms,
            self.failures.len()
        )
    }

    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "target": self.target, "iterations": self.iterations, "seconds": self.seconds,
            "accepted": self.accepted, "refused": self.refused, "corpus": self.corpus,
            "outcomes": self.outcomes, "edges": self.edges,
            "max_input_mib": self.max_input_bytes as f64 / 1048576.0, "max_input_ms": self.max_input_ms,
            "failures": self.failures.iter().map(|f| serde_json::json!({
                "kind": f.kind, "message": f.message, "input": f.path.display().to_string(),
            })).collect::<Vec<_>>(),
        })
    }
}

/// An error message with its digits blanked: one kind of outcome per code path, not per value.
fn outcome_kind(result: &Result<(), String>) -> u64 {
    let text = match result {
        Ok(()) => "ok",
        Err(e) => e.as_str(),
    };
    let mut hash = FNV1A_START;
    let mut last_digit = false;
    for b in text.bytes().take(160) {
        let digit = b.is_ascii_digit();
        if digit && last_digit {
            continue;
        }
        last_digit = digit;
        hash = fnv1a(hash, &[if digit { b'#' } else { b }]);
    }
    hash
}

/// The panic message of the last panic caught on this thread, with its location.
fn panic_message() -> &'static Mutex<Option<String>> {
    static LAST: Mutex<Option<String>> = Mutex::new(None);
    &LAST
}

fn install_panic_hook() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        std::panic::set_hook(Box::new(|info| {
            let payload = info
                .payload()
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| info.payload().downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic without a message".into());
            let at = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
            *panic_message().lock().unwrap_or_else(|e| e.into_inner()) = Some(format!("{payload}{at}"));
        }));
    });
}

fn save(out: &Path, target: &str, kind: &str, input: &[u8]) -> PathBuf {
    let hash = fnv1a(FNV1A_START, input);
    let path = out.join(format!("{target}-{kind}-{hash:016x}"));
    let _ = std::fs::create_dir_all(out);
    let _ = std::fs::write(&path, input);
    path
}

/// The input running now and when it started, for the watchdog.
struct Current {
    input: Mutex<Vec<u8>>,
    started_ms: AtomicU64,
    epoch: Instant,
}

/// Aborts the process when one input runs past the timeout, saving it first.
fn spawn_watchdog(current: Arc<Current>, timeout: Duration, out: PathBuf, target: &'static str) {
    std::thread::spawn(move || loop {
        std::thread::sleep(Duration::from_millis(100));
        let started = current.started_ms.load(Ordering::Relaxed);
        if started == 0 {
            continue;
        }
        let now = current.epoch.elapsed().as_millis() as u64;
        if now.saturating_sub(started) > timeout.as_millis() as u64 {
            let input = current.input.lock().unwrap_or_else(|e| e.into_inner()).clone();
            let path = save(&out, target, "hang", &input);
            eprintln!(
                "fuzz {target}: HANG: one input ran over {:.1} s; saved to {}",
                timeout.as_secs_f64(),
                path.display()
            );
            std::process::exit(3);
        }
    });
}

/// Runs `target` on one input: its outcome in words (`accepted`, or the refusal), or the panic.
pub fn run_once(target: &dyn Target, input: &[u8]) -> Result<String, String> {
    install_panic_hook();
    match catch_unwind(AssertUnwindSafe(|| target.run(input))) {
        Ok(Ok(())) => Ok("accepted".into()),
        Ok(Err(e)) => Ok(format!("refused: {e}")),
        Err(_) => Err(panic_message().lock().unwrap_or_else(|e| e.into_inner()).take().unwrap_or_default()),
    }
}

/// Fuzzes `target` for `opts.iterations` inputs.
pub fn fuzz(target: &dyn Target, opts: &Options) -> Summary {
    install_panic_hook();
    let name = target.name();
    let mut rng =
        Rng::new(opts.seed ^ name.bytes().fold(0u64, |h, b| h.wrapping_mul(31).wrapping_add(b as u64)));
    let mut corpus: Vec<Vec<u8>> = target.seeds();
    assert!(!corpus.is_empty(), "target {name} has no seeds");
    let seeds = corpus.len();
    let mut outcomes = HashSet::new();
    let mut summary = Summary { target: name.to_string(), ..Default::default() };
    let current = Arc::new(Current {
        input: Mutex::new(Vec::new()),
        started_ms: AtomicU64::new(0),
        epoch: Instant::now(),
    });
    spawn_watchdog(current.clone(), opts.timeout, opts.out.clone(), name);
    alloc::set_limit(opts.max_input_bytes);
    let start = Instant::now();
    let mut last_report = Instant::now();
    coverage::reset();
    for i in 0..opts.iterations {
        // The seeds first, as they are; then mutations of corpus entries.
        let input = if (i as usize) < seeds {
            corpus[i as usize].clone()
        } else {
            let parent = &corpus[rng.below(corpus.len())];
            let structured = if rng.below(3) == 0 { target.mutate(parent, &mut rng) } else { None };
            let mut input = structured.unwrap_or_else(|| {
                let other = &corpus[rng.below(corpus.len())];
                mutate(parent, other, &mut rng)
            });
            input.truncate(target.max_len());
            input
        };
        *current.input.lock().unwrap_or_else(|e| e.into_inner()) = input.clone();
        alloc::set_current_input(&input);
        current.started_ms.store(current.epoch.elapsed().as_millis().max(1) as u64, Ordering::Relaxed);
        let began = Instant::now();
        let base = alloc::begin_input();
        let result = catch_unwind(AssertUnwindSafe(|| target.run(&input)));
        let peak = alloc::peak_since(base);
        let ms = began.elapsed().as_secs_f64() * 1e3;
        current.started_ms.store(0, Ordering::Relaxed);
        summary.max_input_bytes = summary.max_input_bytes.max(peak);
        summary.max_input_ms = summary.max_input_ms.max(ms);
        summary.iterations += 1;
        let result = match result {
            Ok(r) => r,
            Err(_) => {
                let message =
                    panic_message().lock().unwrap_or_else(|e| e.into_inner()).take().unwrap_or_default();
                // One input saved per distinct panic.
                if !summary.failures.iter().any(|f| f.message == message) {
                    let path = save(&opts.out, name, "panic", &input);
                    eprintln!("fuzz {name}: PANIC: {message}; input saved to {}", path.display());
                    summary.failures.push(Failure { kind: "panic", message, path });
                }
                continue;
            }
        };
        match &result {
            Ok(()) => summary.accepted += 1,
            Err(_) => summary.refused += 1,
        }
        let new_outcome = outcomes.insert(outcome_kind(&result));
        let new_edges = coverage::collect_new();
        if (new_outcome || new_edges) && (i as usize) >= seeds && corpus.len() < 4096 {
            corpus.push(input);
        }
        if let Some(every) = opts.report_every {
            if last_report.elapsed() >= every {
                summary.seconds = start.elapsed().as_secs_f64();
                summary.corpus = corpus.len();
                summary.outcomes = outcomes.len();
                summary.edges = coverage::edges();
                eprintln!("fuzz {}", summary.line());
                last_report = Instant::now();
            }
        }
    }
    summary.seconds = start.elapsed().as_secs_f64();
    summary.corpus = corpus.len();
    summary.outcomes = outcomes.len();
    summary.edges = coverage::edges();
    summary
}
