//! # firmware-shield (skeleton)
//!
//! Will hold the fixed-rate control loop that runs a `shared-model` shield on a Cortex-M4F
//! (issue 6): sensor/actuator traits, boot-time model validation, overrun and fail-safe
//! handling, and the QEMU image. Today it only re-exports the shield it will run, so that the
//! `no_std` build of the crate graph is exercised in CI from the start.
#![no_std]

pub use shared_model::{Decision, FixedShield, Model, Source};
