//! Wall-clock time per model component, for the benchmark's breakdown (off unless enabled;
//! candle's CPU ops are synchronous, so a scope's wall time is its compute time; on a GPU,
//! whose launches are asynchronous, [`sync_on`] makes each scope wait for its device).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// The components of the paper's Table 8 breakdown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Component {
    /// Visual tokens: GST lift + pool, or the flat patch projection.
    Gst,
    DaCot,
    /// Token embedding and positions.
    Embed,
    Mamba,
    Decoder,
    /// Velocity and CoT heads.
    Heads,
}

impl Component {
    pub const ALL: [Component; 6] = [
        Component::Gst,
        Component::DaCot,
        Component::Embed,
        Component::Mamba,
        Component::Decoder,
        Component::Heads,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Component::Gst => "GST (lift + pool)",
            Component::DaCot => "DA-CoT",
            Component::Embed => "token embedding",
            Component::Mamba => "Mamba backbone",
            Component::Decoder => "action decoder",
            Component::Heads => "velocity + CoT heads",
        }
    }
}

static ENABLED: AtomicBool = AtomicBool::new(false);
static TOTALS: Mutex<[Duration; 6]> = Mutex::new([Duration::ZERO; 6]);
static SYNC: Mutex<Option<candle_core::Device>> = Mutex::new(None);

/// Each timed scope waits for `device` before and after it (a GPU's launches are asynchronous,
/// so a scope would otherwise time only its launches). `None` (the default) waits for nothing.
pub fn sync_on(device: Option<&candle_core::Device>) {
    *SYNC.lock().expect("profile lock") = device.filter(|d| !d.is_cpu()).cloned();
}

fn sync() {
    if let Some(d) = SYNC.lock().expect("profile lock").as_ref() {
        // A failed synchronisation shows again in the op that follows; timing goes on.
        let _ = d.synchronize();
    }
}

/// Turns timing on (and clears the totals) or off.
pub fn enable(on: bool) {
    ENABLED.store(on, Ordering::SeqCst);
    *TOTALS.lock().expect("profile lock") = [Duration::ZERO; 6];
}

/// The accumulated time per component since [`enable`].
pub fn totals() -> Vec<(Component, Duration)> {
    let t = TOTALS.lock().expect("profile lock");
    Component::ALL.iter().map(|&c| (c, t[c as usize])).collect()
}

/// Times a closure under a component when profiling is on.
#[inline]
pub fn timed<T>(component: Component, f: impl FnOnce() -> T) -> T {
    if !ENABLED.load(Ordering::Relaxed) {
        return f();
    }
    sync();
    let start = Instant::now();
    let out = f();
    sync();
    TOTALS.lock().expect("profile lock")[component as usize] += start.elapsed();
    out
}
