//! Seeded random streams: every random number of a run comes from one of these.

use candle_core::{Device, Tensor};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Stream `stream` of the generator seeded with `seed` (each trainer names its streams).
pub fn rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

/// Where a generator is, for checkpoints (`word_pos` as a decimal string: it is a `u128`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RngPos {
    stream: u64,
    word_pos: String,
}

impl RngPos {
    /// The position of `r`.
    pub fn of(r: &ChaCha8Rng) -> Self {
        Self { stream: r.get_stream(), word_pos: r.get_word_pos().to_string() }
    }

    /// The generator of `seed` at this position.
    pub fn restore(&self, seed: u64) -> Result<ChaCha8Rng> {
        let mut r = rng(seed, self.stream);
        let pos: u128 = self
            .word_pos
            .parse()
            .map_err(|_| Error::Internal(format!("a checkpoint's RNG position `{}` is not a number", self.word_pos)))?;
        r.set_word_pos(pos);
        Ok(r)
    }
}

/// Two standard-normal draws (one action's reparameterisation noise).
pub fn normal_pair(rng: &mut dyn RngCore) -> [f32; 2] {
    [StandardNormal.sample(&mut *rng), StandardNormal.sample(&mut *rng)]
}

/// `[rows, 2]` standard-normal noise from a seeded generator (candle's RNG cannot be seeded).
pub fn noise(rng: &mut ChaCha8Rng, rows: usize, device: &Device) -> Result<Tensor> {
    let data: Vec<f32> = (0..rows * 2).map(|_| StandardNormal.sample(&mut *rng)).collect();
    Ok(Tensor::from_vec(data, (rows, 2), device)?)
}
