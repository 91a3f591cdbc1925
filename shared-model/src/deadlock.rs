//! The deadlock window of the reference's deadlock detector (spec section 8), fixed capacity.
//!
//! Per episode: at each step the current state `s_t` is written into a ring buffer of the last
//! `L` states (overwriting the oldest once full). If the safety policy chose the action at this
//! step and the next state `s_{t+1}` equals one of the buffered states (`s_t` included), one
//! cycle is counted. The reference compares with exact float equality ([`MatchMode::Exact`]),
//! which in practice detects "no motion at all"; [`MatchMode::Tolerance`] matches within a
//! max-norm distance instead.
//!
//! Storage is a `[[T; D]; L]` array, so the detector runs on the firmware as well.

/// A scalar the detector can compare.
pub trait Scalar: Copy + Default + PartialEq + PartialOrd {
    /// `|a - b|`.
    fn abs_diff(self, other: Self) -> Self;
}

impl Scalar for f32 {
    fn abs_diff(self, other: Self) -> Self {
        (self - other).abs()
    }
}

impl Scalar for f64 {
    fn abs_diff(self, other: Self) -> Self {
        (self - other).abs()
    }
}

/// How a next state is matched against the buffered states.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MatchMode<T> {
    /// Element-wise `==`, as the reference does (NaN never matches).
    Exact,
    /// Every component within the given distance (inclusive).
    Tolerance(T),
}

/// Ring buffer of the last `L` states of dimension `D`, plus the cycle count.
///
/// ```
/// use shared_model::{DeadlockDetector, MatchMode};
///
/// // The last 10 positions; a step counts when the safety policy acted and the agent came
/// // back within 0.5 of where it was.
/// let mut detector = DeadlockDetector::<f32, 2, 10>::new(MatchMode::Tolerance(0.5));
/// assert!(!detector.step(&[0.0, 0.0], true, &[1.0, 0.0])); // moved on
/// assert!(detector.step(&[1.0, 0.0], true, &[0.2, 0.1])); // back where it was two steps ago
/// assert!(!detector.step(&[0.2, 0.1], false, &[1.0, 0.0])); // the task policy acted: no cycle
/// assert_eq!(detector.cycles(), 1);
/// ```
#[derive(Debug, Clone)]
pub struct DeadlockDetector<T: Scalar, const D: usize, const L: usize> {
    states: [[T; D]; L],
    len: usize,
    next: usize,
    mode: MatchMode<T>,
    cycles: u32,
}

impl<T: Scalar, const D: usize, const L: usize> DeadlockDetector<T, D, L> {
    /// An empty window (the reference uses `L = 20`).
    pub fn new(mode: MatchMode<T>) -> Self {
        Self { states: [[T::default(); D]; L], len: 0, next: 0, mode, cycles: 0 }
    }

    /// Forget all states and the count (start of an episode).
    pub fn reset(&mut self) {
        self.len = 0;
        self.next = 0;
        self.cycles = 0;
    }

    /// Record one step: `state` is `s_t`, `safety_acted` whether the safety policy chose the
    /// action, `next_state` is `s_{t+1}`. Returns whether this step counted as a cycle.
    pub fn step(&mut self, state: &[T; D], safety_acted: bool, next_state: &[T; D]) -> bool {
        self.push(state);
        if !safety_acted {
            return false;
        }
        let hit = self.buffered().iter().any(|s| self.matches(s, next_state));
        if hit {
            self.cycles = self.cycles.saturating_add(1);
        }
        hit
    }

    /// Cycles counted since the last reset.
    pub fn cycles(&self) -> u32 {
        self.cycles
    }

    /// The states currently in the window (in storage order).
    pub fn buffered(&self) -> &[[T; D]] {
        self.states.get(..self.len).unwrap_or(&[])
    }

    fn push(&mut self, state: &[T; D]) {
        if L == 0 {
            return;
        }
        if let Some(slot) = self.states.get_mut(self.next) {
            *slot = *state;
        }
        self.next = if self.next.saturating_add(1) >= L { 0 } else { self.next.saturating_add(1) };
        self.len = self.len.saturating_add(1).min(L);
    }

    fn matches(&self, a: &[T; D], b: &[T; D]) -> bool {
        match self.mode {
            MatchMode::Exact => a == b,
            MatchMode::Tolerance(tol) => a.iter().zip(b).all(|(x, y)| x.abs_diff(*y) <= tol),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_only_when_safety_acted_and_state_repeats() {
        let mut d = DeadlockDetector::<f64, 2, 3>::new(MatchMode::Exact);
        assert!(!d.step(&[0.0, 0.0], true, &[1.0, 0.0]));
        assert!(d.step(&[1.0, 0.0], true, &[1.0, 0.0])); // no motion: matches s_t itself
        assert!(!d.step(&[1.0, 0.0], false, &[0.0, 0.0])); // task acted: never counted
        // Window (capacity 3) is now [2,0], [1,0], [1,0]: s0 was evicted, s1 is still there.
        assert!(!d.step(&[2.0, 0.0], true, &[0.0, 0.0]));
        assert!(d.step(&[3.0, 0.0], true, &[1.0, 0.0]));
        assert_eq!(d.cycles(), 2);
    }

    #[test]
    fn window_forgets_states_older_than_l() {
        let mut d = DeadlockDetector::<f64, 1, 3>::new(MatchMode::Exact);
        // Push states 0,1,2: the window holds all three; a return to 0 is a cycle.
        d.step(&[0.0], false, &[1.0]);
        d.step(&[1.0], false, &[2.0]);
        assert!(d.step(&[2.0], true, &[0.0]));
        // Push 3: 0 is evicted (window 1,2,3), so a return to 0 is not a cycle.
        assert!(!d.step(&[3.0], true, &[0.0]));
        // Push 0: 1 is evicted (window 2,3,0).
        assert!(!d.step(&[0.0], true, &[1.0]));
        // Push 4: 2 is evicted (window 3,0,4); 3 is still there.
        assert!(d.step(&[4.0], true, &[3.0]));
        assert_eq!(d.cycles(), 2);
        d.reset();
        assert_eq!(d.cycles(), 0);
        assert!(d.buffered().is_empty());
    }

    #[test]
    fn tolerance_mode_matches_nearby_states() {
        let mut exact = DeadlockDetector::<f32, 2, 20>::new(MatchMode::Exact);
        let mut loose = DeadlockDetector::<f32, 2, 20>::new(MatchMode::Tolerance(1e-3));
        let (s, s2) = ([1.0, 2.0], [1.0005, 2.0]);
        assert!(!exact.step(&s, true, &s2));
        assert!(loose.step(&s, true, &s2));
        assert!(!loose.step(&s, true, &[1.002, 2.0]));
        assert!(!exact.step(&[f32::NAN, 0.0], true, &[f32::NAN, 0.0]));
    }
}
