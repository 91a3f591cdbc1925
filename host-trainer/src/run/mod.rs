//! What every training run shares: seeded random streams ([`streams`]), the run directory with
//! its checkpoints and metrics ([`dir`]), and the loop skeleton with resume, evaluation, best
//! model, progress and checkpoints ([`episodes`]). The trainers in [`crate::agents`] say only
//! what an episode is.

pub mod dir;
pub mod episodes;
pub mod streams;
