//! Uniform replay: a ring of transitions in flat `f32` rows, sampled without replacement.

use candle_core::{Device, Tensor};
use rand::Rng;

use crate::Result;

/// Floats per row: `s (2), a (2), r, s' (2), mask`.
pub const ROW: usize = 8;

/// One transition.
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

/// A minibatch as tensors.
pub struct Batch {
    /// `[B, 2]`.
    pub state: Tensor,
    /// `[B, 2]`.
    pub action: Tensor,
    /// `[B, 1]`.
    pub reward: Tensor,
    /// `[B, 2]`.
    pub next_state: Tensor,
    /// `[B, 1]`.
    pub mask: Tensor,
}

/// The replay buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    capacity: usize,
    rows: Vec<f32>,
    next: usize,
    len: usize,
}

impl Replay {
    /// An empty buffer of `capacity` transitions (memory grows as it fills).
    pub fn new(capacity: usize) -> Self {
        Self { capacity, rows: Vec::new(), next: 0, len: 0 }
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

    /// Add one transition, overwriting the oldest when full.
    pub fn push(&mut self, t: &Transition) {
        let row =
            [t.state[0], t.state[1], t.action[0], t.action[1], t.reward, t.next_state[0], t.next_state[1], t.mask];
        if self.rows.len() < self.capacity * ROW {
            self.rows.extend_from_slice(&row);
        } else {
            self.rows[self.next * ROW..(self.next + 1) * ROW].copy_from_slice(&row);
        }
        self.next = (self.next + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// `batch` distinct transitions, uniformly (fewer if the buffer holds fewer).
    pub fn sample(&self, batch: usize, rng: &mut impl Rng, device: &Device) -> Result<Batch> {
        let n = batch.min(self.len);
        let picks = rand::seq::index::sample(rng, self.len, n);
        let mut cols: [Vec<f32>; ROW] = Default::default();
        for c in cols.iter_mut() {
            c.reserve(n);
        }
        for i in picks.iter() {
            for (c, v) in cols.iter_mut().zip(&self.rows[i * ROW..(i + 1) * ROW]) {
                c.push(*v);
            }
        }
        let pair = |a: &[f32], b: &[f32]| -> Result<Tensor> {
            let data: Vec<f32> = a.iter().zip(b).flat_map(|(x, y)| [*x, *y]).collect();
            Ok(Tensor::from_vec(data, (n, 2), device)?)
        };
        let col = |a: &[f32]| -> Result<Tensor> { Ok(Tensor::from_slice(a, (n, 1), device)?) };
        Ok(Batch {
            state: pair(&cols[0], &cols[1])?,
            action: pair(&cols[2], &cols[3])?,
            reward: col(&cols[4])?,
            next_state: pair(&cols[5], &cols[6])?,
            mask: col(&cols[7])?,
        })
    }

    /// The raw rows, oldest first, plus the write position (for checkpoints).
    pub fn to_parts(&self) -> (Vec<f32>, usize, usize) {
        (self.rows.clone(), self.next, self.len)
    }

    /// Rebuild from [`Self::to_parts`].
    pub fn from_parts(capacity: usize, rows: Vec<f32>, next: usize, len: usize) -> Self {
        Self { capacity, rows, next, len }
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
            r.push(&t(i as f32));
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
}
