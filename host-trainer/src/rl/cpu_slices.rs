//! Plain-slice access to candle's CPU `f32` tensors: read one, or change one in place.
//!
//! candle gives every op a fresh output buffer, and an element-wise chain such as
//! `(x w).broadcast_add(b).relu()` costs one buffer and one pass per op. The fused SAC update
//! ([`crate::rl::fused`]), Adam and the Polyak blend instead run one loop over a buffer they own
//! (a matmul's fresh output, a parameter) through candle's in-place custom ops, which take the
//! storage's write lock: no unsafe code, no aliasing.
//!
//! Only contiguous `f32` CPU tensors are accepted; anything else is an error, never a silent
//! copy.

use std::cell::RefCell;

use candle_core::{CpuStorage, InplaceOp1, InplaceOp2, Layout, Storage, Tensor};

fn contiguous(layout: &Layout, what: &str) -> candle_core::Result<(usize, usize)> {
    layout.contiguous_offsets().ok_or_else(|| candle_core::Error::Msg(format!("{what}: tensor is not contiguous")))
}

fn not_f32(what: &str) -> candle_core::Error {
    candle_core::Error::Msg(format!("{what}: only f32 CPU tensors are supported"))
}

/// Run `f` on the elements of `t` (row-major).
pub fn read<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> candle_core::Result<R> {
    let (storage, layout) = t.storage_and_layout();
    let (start, end) = contiguous(layout, "read")?;
    match &*storage {
        Storage::Cpu(CpuStorage::F32(v)) => Ok(f(&v[start..end])),
        _ => Err(not_f32("read")),
    }
}

struct InPlace<F>(RefCell<F>);

impl<F: FnMut(&mut [f32])> InplaceOp1 for InPlace<F> {
    fn name(&self) -> &'static str {
        "host-trainer-in-place"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> candle_core::Result<()> {
        let (start, end) = contiguous(layout, self.name())?;
        match storage {
            CpuStorage::F32(v) => {
                (self.0.borrow_mut())(&mut v[start..end]);
                Ok(())
            }
            _ => Err(not_f32(self.name())),
        }
    }
}

struct InPlaceWith<F>(RefCell<F>);

impl<F: FnMut(&mut [f32], &[f32])> InplaceOp2 for InPlaceWith<F> {
    fn name(&self) -> &'static str {
        "host-trainer-in-place-with"
    }

    fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> candle_core::Result<()> {
        let (a, b) = contiguous(l1, self.name())?;
        let (c, d) = contiguous(l2, self.name())?;
        match (s1, s2) {
            (CpuStorage::F32(dst), CpuStorage::F32(src)) => {
                (self.0.borrow_mut())(&mut dst[a..b], &src[c..d]);
                Ok(())
            }
            _ => Err(not_f32(self.name())),
        }
    }
}

/// Change the elements of `t` in place. Every tensor sharing `t`'s storage (its clones, its
/// detached views) sees the change: call it on buffers the caller owns, or on parameters.
pub fn modify(t: &Tensor, f: impl FnMut(&mut [f32])) -> candle_core::Result<()> {
    t.inplace_op1(&InPlace(RefCell::new(f)))
}

/// Change the elements of `t` in place, reading those of `src` (a distinct tensor).
pub fn modify_with(t: &Tensor, src: &Tensor, f: impl FnMut(&mut [f32], &[f32])) -> candle_core::Result<()> {
    t.inplace_op2(src, &InPlaceWith(RefCell::new(f)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn modifies_in_place_and_views_see_it() {
        let t = Tensor::new(&[[1.0f32, 2.0], [3.0, 4.0]], &Device::Cpu).unwrap();
        let view = t.detach();
        let other = Tensor::new(&[[10.0f32, 20.0], [30.0, 40.0]], &Device::Cpu).unwrap();
        modify_with(&t, &other, |d, s| d.iter_mut().zip(s).for_each(|(d, s)| *d += s)).unwrap();
        modify(&t, |d| d[0] = -1.0).unwrap();
        assert_eq!(view.to_vec2::<f32>().unwrap(), vec![vec![-1.0, 22.0], vec![33.0, 44.0]]);
        assert_eq!(read(&t, |d| d.iter().sum::<f32>()).unwrap(), 98.0);
    }

    #[test]
    fn refuses_strided_and_non_f32_tensors() {
        let t = Tensor::new(&[[1.0f32, 2.0], [3.0, 4.0]], &Device::Cpu).unwrap();
        assert!(read(&t.t().unwrap(), |_| ()).is_err());
        assert!(modify(&t.t().unwrap(), |_| ()).is_err());
        let ints = Tensor::new(&[1u32, 2], &Device::Cpu).unwrap();
        assert!(read(&ints, |_| ()).is_err());
    }
}
