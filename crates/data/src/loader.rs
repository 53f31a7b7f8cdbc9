//! Batches on worker threads with prefetch. The frames of step s are fixed by (seed, s) — a
//! seeded shuffle per epoch, cut into batches — so any worker can build any step, a resumed run
//! sees the batches the uninterrupted run would have, and the consumer receives them in order.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{channel, Receiver, Sender};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;

use rand::seq::SliceRandom;
use rand::SeedableRng;

use crate::error::{DataError, Result};
use crate::source::{Sample, SampleSource};

/// A batch: the samples' arrays stacked along a leading batch axis.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    pub step: u64,
    pub size: usize,
    pub samples: Sample,
}

impl Batch {
    /// Stacks samples (all of one shape).
    pub fn stack(step: u64, samples: Vec<Sample>) -> Self {
        let size = samples.len();
        let cat = |f: fn(&Sample) -> &Vec<f32>| samples.iter().flat_map(|s| f(s).iter().copied()).collect();
        let stacked = Sample {
            semantic: cat(|s| &s.semantic),
            depth: cat(|s| &s.depth),
            intrinsics: cat(|s| &s.intrinsics),
            language: cat(|s| &s.language),
            proprio: cat(|s| &s.proprio),
            extrinsics: cat(|s| &s.extrinsics),
            actions: cat(|s| &s.actions),
            action_mask: cat(|s| &s.action_mask),
        };
        Self { step, size, samples: stacked }
    }
}

/// Which frames make up the batch of each step.
#[derive(Debug, Clone)]
pub struct BatchOrder {
    pub frames: Vec<usize>,
    pub batch_size: usize,
    pub seed: u64,
}

impl BatchOrder {
    /// Full batches per pass over the frames (the remainder of a shuffle is dropped; a set
    /// smaller than one batch is repeated to fill it).
    pub fn batches_per_epoch(&self) -> u64 {
        (self.frames.len() / self.batch_size.max(1)).max(1) as u64
    }

    /// The frames of step `step`; `cache` keeps the shuffle of the last epoch seen.
    pub fn frames_of_step(&self, step: u64, cache: &mut Option<(u64, Vec<usize>)>) -> Vec<usize> {
        let epoch = step / self.batches_per_epoch();
        if cache.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let mut order = self.frames.clone();
            let seed = self.seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0x0010_ade5;
            order.shuffle(&mut rand::rngs::StdRng::seed_from_u64(seed));
            *cache = Some((epoch, order));
        }
        let order = &cache.as_ref().expect("filled above").1;
        let first = (step % self.batches_per_epoch()) as usize * self.batch_size;
        (first..first + self.batch_size).map(|i| order[i % order.len()]).collect()
    }
}

/// Builds the batch of the given frames on the calling thread.
pub fn build_batch(source: &SampleSource, step: u64, frames: &[usize]) -> Result<Batch> {
    let samples = frames.iter().map(|&f| source.sample(f)).collect::<Result<Vec<_>>>()?;
    Ok(Batch::stack(step, samples))
}

struct Progress {
    /// The next step a worker will claim.
    claimed: u64,
    /// Steps handed to the consumer.
    consumed: u64,
}

struct Shared {
    progress: Mutex<Progress>,
    wake: Condvar,
    stop: AtomicBool,
}

/// Batches of consecutive steps, built ahead on worker threads.
pub struct Loader {
    rx: Receiver<(u64, Result<Batch>)>,
    pending: BTreeMap<u64, Result<Batch>>,
    next: u64,
    shared: Arc<Shared>,
    workers: Vec<JoinHandle<()>>,
}

impl Loader {
    /// Starts `workers` threads that keep up to `prefetch` batches ready, from step `start`.
    pub fn spawn(
        source: Arc<SampleSource>,
        order: BatchOrder,
        start: u64,
        workers: usize,
        prefetch: usize,
    ) -> Self {
        let shared = Arc::new(Shared {
            progress: Mutex::new(Progress { claimed: start, consumed: start }),
            wake: Condvar::new(),
            stop: AtomicBool::new(false),
        });
        let (tx, rx) = channel();
        let order = Arc::new(order);
        let prefetch = prefetch.max(1) as u64;
        let workers = (0..workers.max(1))
            .map(|i| {
                let (source, order, shared, tx) = (source.clone(), order.clone(), shared.clone(), tx.clone());
                std::thread::Builder::new()
                    .name(format!("gaussvla-loader-{i}"))
                    .spawn(move || work(&source, &order, &shared, &tx, prefetch))
                    .expect("spawning a loader thread")
            })
            .collect();
        Self { rx, pending: BTreeMap::new(), next: start, shared, workers }
    }

    /// The batch of the next step (blocks until it is built).
    pub fn next_batch(&mut self) -> Result<Batch> {
        let batch = loop {
            if let Some(b) = self.pending.remove(&self.next) {
                break b;
            }
            match self.rx.recv() {
                Ok((step, b)) => {
                    self.pending.insert(step, b);
                }
                Err(_) => return Err(DataError::Config("the loader's worker threads stopped".into())),
            }
        };
        self.next += 1;
        let mut progress = self.shared.progress.lock().expect("loader lock");
        progress.consumed = self.next;
        self.shared.wake.notify_all();
        batch
    }
}

fn work(
    source: &SampleSource,
    order: &BatchOrder,
    shared: &Shared,
    tx: &Sender<(u64, Result<Batch>)>,
    prefetch: u64,
) {
    let mut cache = None;
    loop {
        let step = {
            let mut progress = shared.progress.lock().expect("loader lock");
            while progress.claimed >= progress.consumed + prefetch && !shared.stop.load(Ordering::Relaxed) {
                progress = shared.wake.wait(progress).expect("loader lock");
            }
            if shared.stop.load(Ordering::Relaxed) {
                return;
            }
            progress.claimed += 1;
            progress.claimed - 1
        };
        let frames = order.frames_of_step(step, &mut cache);
        let built =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| build_batch(source, step, &frames)))
                .unwrap_or_else(|_| {
                    Err(DataError::Config(format!("the loader panicked building step {step}")))
                });
        if tx.send((step, built)).is_err() {
            return;
        }
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        {
            let _guard = self.shared.progress.lock();
            self.shared.wake.notify_all();
        }
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_epoch_is_a_fresh_shuffle_of_all_frames() {
        let order = BatchOrder { frames: (10..30).collect(), batch_size: 4, seed: 3 };
        assert_eq!(order.batches_per_epoch(), 5);
        let mut cache = None;
        let epoch0: Vec<usize> = (0..5).flat_map(|s| order.frames_of_step(s, &mut cache)).collect();
        let mut sorted = epoch0.clone();
        sorted.sort();
        assert_eq!(sorted, (10..30).collect::<Vec<_>>());
        let epoch1: Vec<usize> = (5..10).flat_map(|s| order.frames_of_step(s, &mut cache)).collect();
        assert_ne!(epoch0, epoch1);
        // Any step can be built without the earlier ones (resume, several workers).
        assert_eq!(order.frames_of_step(7, &mut None), epoch1[8..12].to_vec());
        // A set smaller than a batch fills it by repetition.
        let small = BatchOrder { frames: vec![1, 2], batch_size: 5, seed: 0 };
        assert_eq!(small.frames_of_step(0, &mut None).len(), 5);
    }
}
