//! Uniform replay: a ring of transitions in flat `f32` rows, sampled without replacement.
//!
//! A row is `s (obs_dim), a (2), r, s' (obs_dim), mask`: the paper's environments have two
//! observations ([`ROW`] floats per row), a bridged Gymnasium environment its own width.

use candle_core::{Device, Tensor};
use rand::Rng;

use crate::{Error, Result};

/// Floats per row of a paper environment: `s (2), a (2), r, s' (2), mask`.
pub const ROW: usize = 8;

/// Actions are two-dimensional in every environment the trainer runs.
const ACT: usize = 2;

/// One transition of a paper environment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    /// State.
    pub state: [f32; 2],
    /// Action as sampled (before the plant's clip, as the reference stores it).
    pub action: [f32; 2],
    /// Reward of the agent's role.
    pub reward: f32,
    /// Next state.
    pub next_state: [f32; 2],
    /// 0 for terminal transitions, else 1.
    pub mask: f32,
}

/// One transition of any width (a bridged environment's).
#[derive(Debug, Clone, PartialEq)]
pub struct Experience {
    /// Observation.
    pub state: Vec<f32>,
    /// Action as sampled.
    pub action: [f32; 2],
    /// Reward of the agent's role.
    pub reward: f32,
    /// Next observation.
    pub next_state: Vec<f32>,
    /// 0 for terminal transitions, else 1.
    pub mask: f32,
}

impl From<Transition> for Experience {
    fn from(t: Transition) -> Self {
        Experience {
            state: t.state.to_vec(),
            action: t.action,
            reward: t.reward,
            next_state: t.next_state.to_vec(),
            mask: t.mask,
        }
    }
}

/// A minibatch as tensors.
pub struct Batch {
    /// `[B, obs_dim]`.
    pub state: Tensor,
    /// `[B, 2]`.
    pub action: Tensor,
    /// `[B, 1]`.
    pub reward: Tensor,
    /// `[B, obs_dim]`.
    pub next_state: Tensor,
    /// `[B, 1]`.
    pub mask: Tensor,
}

/// The replay buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    capacity: usize,
    obs_dim: usize,
    rows: Vec<f32>,
    next: usize,
    len: usize,
}

impl Replay {
    /// An empty buffer of `capacity` transitions of a paper environment (memory grows as it
    /// fills).
    pub fn new(capacity: usize) -> Self {
        Self::with_obs_dim(capacity, 2)
    }

    /// An empty buffer of `capacity` transitions with `obs_dim` observations.
    pub fn with_obs_dim(capacity: usize, obs_dim: usize) -> Self {
        Self { capacity, obs_dim, rows: Vec::new(), next: 0, len: 0 }
    }

    /// Floats per row.
    pub fn row_len(&self) -> usize {
        2 * self.obs_dim + ACT + 2
    }

    /// Transitions it can hold.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Add one transition of a paper environment, overwriting the oldest when full.
    pub fn push(&mut self, t: &Transition) -> Result<()> {
        self.push_row(&t.state, t.action, t.reward, &t.next_state, t.mask)
    }

    /// Add one [`Experience`], overwriting the oldest when full.
    pub fn push_experience(&mut self, e: &Experience) -> Result<()> {
        self.push_row(&e.state, e.action, e.reward, &e.next_state, e.mask)
    }

    /// Add one transition of any width, overwriting the oldest when full.
    pub fn push_row(&mut self, state: &[f32], action: [f32; 2], reward: f32, next: &[f32], mask: f32) -> Result<()> {
        if state.len() != self.obs_dim || next.len() != self.obs_dim {
            return Err(Error::Internal(format!(
                "a transition of {} and {} observations into a replay of {}",
                state.len(),
                next.len(),
                self.obs_dim
            )));
        }
        let row = self.row_len();
        let at = if self.rows.len() < self.capacity * row {
            self.rows.resize(self.rows.len() + row, 0.0);
            self.rows.len() - row
        } else {
            self.next * row
        };
        let dst = &mut self.rows[at..at + row];
        let (s, rest) = dst.split_at_mut(self.obs_dim);
        s.copy_from_slice(state);
        rest[..ACT].copy_from_slice(&action);
        rest[ACT] = reward;
        rest[ACT + 1..ACT + 1 + self.obs_dim].copy_from_slice(next);
        rest[ACT + 1 + self.obs_dim] = mask;
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        Ok(())
    }

    /// `batch` distinct transitions, uniformly (fewer if the buffer holds fewer).
    pub fn sample(&self, batch: usize, rng: &mut impl Rng, device: &Device) -> Result<Batch> {
        let n = batch.min(self.len);
        let picks = rand::seq::index::sample(rng, self.len, n);
        let (d, row) = (self.obs_dim, self.row_len());
        let mut state = Vec::with_capacity(n * d);
        let mut action = Vec::with_capacity(n * ACT);
        let mut reward = Vec::with_capacity(n);
        let mut next_state = Vec::with_capacity(n * d);
        let mut mask = Vec::with_capacity(n);
        for i in picks.iter() {
            let r = &self.rows[i * row..(i + 1) * row];
            state.extend_from_slice(&r[..d]);
            action.extend_from_slice(&r[d..d + ACT]);
            reward.push(r[d + ACT]);
            next_state.extend_from_slice(&r[d + ACT + 1..2 * d + ACT + 1]);
            mask.push(r[2 * d + ACT + 1]);
        }
        Ok(Batch {
            state: Tensor::from_vec(state, (n, d), device)?,
            action: Tensor::from_vec(action, (n, ACT), device)?,
            reward: Tensor::from_vec(reward, (n, 1), device)?,
            next_state: Tensor::from_vec(next_state, (n, d), device)?,
            mask: Tensor::from_vec(mask, (n, 1), device)?,
        })
    }

    /// The raw rows, oldest first, plus the write position (for checkpoints).
    pub fn to_parts(&self) -> (Vec<f32>, usize, usize) {
        (self.rows.clone(), self.next, self.len)
    }

    /// Rebuild from [`Self::to_parts`]; rows that do not divide into `obs_dim`-wide transitions,
    /// or fewer than `len` of them, are a corrupt checkpoint.
    pub fn from_parts(capacity: usize, obs_dim: usize, rows: Vec<f32>, next: usize, len: usize) -> Result<Self> {
        let replay = Self { capacity, obs_dim, rows, next, len };
        let row = replay.row_len();
        let held = replay.rows.len() / row;
        if !replay.rows.len().is_multiple_of(row) || held < len || len > capacity || (len > 0 && next >= capacity) {
            return Err(Error::Internal(format!(
                "a replay buffer of {} floats does not hold {len} transitions of {row} floats (next {next}, capacity {capacity})",
                replay.rows.len()
            )));
        }
        Ok(replay)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn t(i: f32) -> Transition {
        Transition { state: [i, 0.0], action: [0.0; 2], reward: i, next_state: [i + 1.0, 0.0], mask: 1.0 }
    }

    #[test]
    fn ring_overwrites_oldest_and_samples_distinct_rows() {
        let mut r = Replay::new(4);
        for i in 0..6 {
            r.push(&t(i as f32)).unwrap();
        }
        assert_eq!(r.len(), 4);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let b = r.sample(4, &mut rng, &Device::Cpu).unwrap();
        let mut rewards: Vec<f32> = b.reward.flatten_all().unwrap().to_vec1().unwrap();
        rewards.sort_by(f32::total_cmp);
        assert_eq!(rewards, vec![2.0, 3.0, 4.0, 5.0]);
        let s: Vec<Vec<f32>> = b.state.to_vec2().unwrap();
        let ns: Vec<Vec<f32>> = b.next_state.to_vec2().unwrap();
        for (a, b) in s.iter().zip(&ns) {
            assert_eq!(a[0] + 1.0, b[0]);
        }
    }

    #[test]
    fn wide_rows_keep_their_columns_apart() {
        let mut r = Replay::with_obs_dim(3, 5);
        let s: Vec<f32> = (0..5).map(|k| k as f32).collect();
        let n: Vec<f32> = (10..15).map(|k| k as f32).collect();
        r.push_row(&s, [20.0, 21.0], 30.0, &n, 0.0).unwrap();
        assert!(r.push_row(&s[..2], [0.0; 2], 0.0, &n, 1.0).is_err());
        let b = r.sample(1, &mut rand_chacha::ChaCha8Rng::seed_from_u64(0), &Device::Cpu).unwrap();
        assert_eq!(b.state.to_vec2::<f32>().unwrap(), vec![s.clone()]);
        assert_eq!(b.action.to_vec2::<f32>().unwrap(), vec![vec![20.0, 21.0]]);
        assert_eq!(b.reward.to_vec2::<f32>().unwrap(), vec![vec![30.0]]);
        assert_eq!(b.next_state.to_vec2::<f32>().unwrap(), vec![n]);
        assert_eq!(b.mask.to_vec2::<f32>().unwrap(), vec![vec![0.0]]);
        let (rows, next, len) = r.to_parts();
        assert_eq!(Replay::from_parts(3, 5, rows.clone(), next, len).unwrap(), r);
        assert!(Replay::from_parts(3, 2, rows, next, len).is_err());
    }
}
