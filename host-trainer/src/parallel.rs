//! The trainer's parallelism: one rayon pool for everything that runs side by side (the SAC
//! update's independent passes, the evaluation's and the sweep's episodes, the pipeline's
//! concurrent training runs), sized by `--threads` (default: the cores available).
//!
//! Results never depend on the thread count: every parallel task draws from its own seeded
//! streams, and results are collected in task order (`cargo test -p host-trainer --test threads`
//! compares one and two threads). candle's own per-op parallelism stays off
//! (`RAYON_NUM_THREADS=1`, set by the binary): at these sizes splitting one matmul costs more
//! than it gains, splitting the work between independent passes does not.

use std::sync::OnceLock;

use rayon::prelude::*;

use crate::{Error, Result};

/// `None` when the OS refused the threads: then everything runs on the calling thread, with the
/// same results.
static POOL: OnceLock<Option<rayon::ThreadPool>> = OnceLock::new();

/// The cores available to this process (at least 1).
pub fn available_threads() -> usize {
    std::thread::available_parallelism().map_or(1, std::num::NonZeroUsize::get)
}

fn build(threads: usize) -> Option<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new().num_threads(threads).thread_name(|k| format!("trainer-{k}")).build().ok()
}

/// Size the pool (once, before the first parallel task; the binary does it from `--threads`).
/// Without a call the pool has [`available_threads`] workers.
pub fn configure(threads: usize) -> Result<()> {
    if threads == 0 {
        return Err(Error::Config("--threads must be at least 1".into()));
    }
    let mut built = false;
    let pool = POOL.get_or_init(|| {
        built = true;
        build(threads)
    });
    let running = pool.as_ref().map_or(1, rayon::ThreadPool::current_num_threads);
    if !built && running != threads {
        return Err(Error::Internal(format!("the thread pool already runs {running} threads, not {threads}")));
    }
    Ok(())
}

fn pool() -> Option<&'static rayon::ThreadPool> {
    POOL.get_or_init(|| build(available_threads())).as_ref()
}

/// The threads the pool runs.
pub fn threads() -> usize {
    pool().map_or(1, rayon::ThreadPool::current_num_threads)
}

/// `a` and `b`, side by side when a worker is free; both results, in that order.
pub fn join<A: Send, B: Send>(a: impl FnOnce() -> A + Send, b: impl FnOnce() -> B + Send) -> (A, B) {
    match pool() {
        Some(pool) => pool.install(|| rayon::join(a, b)),
        None => (a(), b()),
    }
}

/// `f` of every item, in parallel, collected in the items' order; the first error in that order
/// is returned.
pub fn try_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> Result<R> + Sync + Send) -> Result<Vec<R>> {
    let results: Vec<Result<R>> = match pool() {
        Some(pool) => pool.install(|| items.par_iter().map(&f).collect()),
        None => items.iter().map(&f).collect(),
    };
    results.into_iter().collect()
}
