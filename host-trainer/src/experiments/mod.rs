//! Running the trained agents: seeded scenarios, the paper's perturbation sweeps, safety-CAPS
//! explanations, the pipeline
//! and its report, processor-in-the-loop episodes, plots, benchmarks, and the provenance line
//! every report carries.

pub mod bench;
pub mod eval;
pub mod eval_gym;
pub mod explain;
pub mod pil;
pub mod pipeline;
pub mod plot;
pub mod provenance;
pub mod scenario;
