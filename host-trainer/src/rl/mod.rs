//! The learning core: networks, the SAC update (written out and through candle's autograd),
//! Adam and the replay buffer. Nothing here knows about run directories or environments beyond
//! their dimensions.

pub mod adam;
pub mod cpu_slices;
pub mod fused;
pub mod nets;
pub mod replay;
pub mod sac;
