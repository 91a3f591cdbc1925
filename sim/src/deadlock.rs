//! Deadlock counting over an episode record (reference `deadlock_detection_aaa.py`).
//!
//! The detector itself is `shared_model::DeadlockDetector` (fixed capacity, so the firmware can
//! run the very same window); this module feeds it a recorded episode.

pub use shared_model::{DeadlockDetector, MatchMode};

use crate::runner::EpisodeRecord;

/// The reference's look-ahead (`main` passes 20; the function's default is 10).
pub const LOOK_AHEAD: usize = 20;

/// Cycles in one episode: steps where the shield intervened and the next state repeats one of
/// the last [`LOOK_AHEAD`] states (the current one included).
pub fn count_cycles(record: &EpisodeRecord, mode: MatchMode<f64>) -> u32 {
    let mut detector = DeadlockDetector::<f64, 2, LOOK_AHEAD>::new(mode);
    for step in &record.steps {
        detector.step(&step.state, step.source.intervened(), &step.next_state);
    }
    detector.cycles()
}
