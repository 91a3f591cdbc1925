//! The `f32` reference path: the same network shapes as [`crate::fixed`], in floating point.
//!
//! This is the model the fixed-point networks were quantised from (raw, unnormalised inputs, as
//! the trainer saw them). It exists so that every fixed-point result can be compared with its
//! origin; it is not bit-exact across targets and is never what the firmware runs.

use crate::Error;

/// One dense layer in `f32`: `y = W x + b`, `W` row-major `[out_dim][in_dim]` (the PyTorch and
/// candle layout), optional ReLU.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FloatLayer<'a> {
    /// Input width.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
    /// `out_dim * in_dim` weights, row-major.
    pub weights: &'a [f32],
    /// `out_dim` biases.
    pub bias: &'a [f32],
    /// Whether ReLU follows.
    pub relu: bool,
}

impl FloatLayer<'_> {
    /// Check that the slices have the declared sizes and every parameter is finite.
    pub fn validate(&self) -> Result<(), Error> {
        let expected = self.in_dim.checked_mul(self.out_dim).ok_or(Error::CapacityExceeded)?;
        if self.in_dim == 0 || self.out_dim == 0 || self.weights.len() != expected || self.bias.len() != self.out_dim {
            return Err(Error::ShapeMismatch);
        }
        if self.weights.iter().chain(self.bias).any(|v| !v.is_finite()) {
            return Err(Error::BadSpec);
        }
        Ok(())
    }

    /// `y = W x + b` (then ReLU). Writes `min(out_dim, y.len())` outputs.
    pub fn apply(&self, x: &[f32], y: &mut [f32]) {
        let rows = self.weights.chunks_exact(self.in_dim.max(1));
        for ((slot, row), &b) in y.iter_mut().zip(rows).zip(self.bias) {
            let v = row.iter().zip(x).fold(b, |acc, (&w, &xi)| acc + w * xi);
            *slot = if self.relu { v.max(0.0) } else { v };
        }
    }
}

/// Validate a whole network: layers chain, widths fit `W`, ReLU on hidden layers only.
pub fn validate_net<const W: usize>(layers: &[FloatLayer<'_>], in_dim: usize, out_dim: usize) -> Result<(), Error> {
    let (last, hidden) = layers.split_last().ok_or(Error::ShapeMismatch)?;
    let mut width = in_dim;
    for layer in layers {
        layer.validate()?;
        if layer.in_dim != width {
            return Err(Error::ShapeMismatch);
        }
        width = layer.out_dim;
    }
    if last.out_dim != out_dim || last.relu || hidden.iter().any(|l| !l.relu) {
        return Err(Error::ShapeMismatch);
    }
    if in_dim > W || hidden.iter().any(|l| l.out_dim > W) {
        return Err(Error::CapacityExceeded);
    }
    Ok(())
}

/// Run a validated network. Two `[f32; W]` buffers live on the stack.
pub fn forward<const W: usize>(layers: &[FloatLayer<'_>], input: &[f32], out: &mut [f32]) -> bool {
    let Some((last, hidden)) = layers.split_last() else {
        return false;
    };
    let mut a = [0f32; W];
    let mut b = [0f32; W];
    let (mut src, mut dst) = (&mut a, &mut b);
    if input.len() > W {
        return false;
    }
    for (slot, &v) in src.iter_mut().zip(input) {
        *slot = v;
    }
    let mut width = input.len();
    for layer in hidden {
        let (Some(x), Some(y)) = (src.get(..width), dst.get_mut(..layer.out_dim)) else {
            return false;
        };
        layer.apply(x, y);
        core::mem::swap(&mut src, &mut dst);
        width = layer.out_dim;
    }
    match src.get(..width) {
        Some(x) => {
            last.apply(x, out);
            true
        }
        None => false,
    }
}
