//! # host-trainer (skeleton)
//!
//! Will train, per environment of `sim`, the task policy and the adversary (SAC in candle), the
//! safety policy, and export the shield to the `shared-model` contract (issues 4, 5 and 7).
//! Nothing is implemented yet; the crate exists so the workspace has its final shape.
