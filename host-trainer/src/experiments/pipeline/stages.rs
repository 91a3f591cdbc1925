//! The pipeline's stages: the units of work of one training seed and what each needs first.
//!
//! The local executor runs them in order in one process; the Ray executor runs every stage of
//! every seed as its own `host-trainer pipeline --stage NAME` process, in the order these
//! dependencies allow. Both call the same stage code, so they write the same files.

use crate::config::Algo;
use crate::experiments::scenario::AttackKind;
use crate::{Error, Result};

/// The parts the threshold grid is swept in as separate stages.
pub const SWEEP_GROUPS: u8 = 3;

/// One unit of a seed's work; it reads its inputs from, and writes its outputs into, the seed's
/// directory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Train the task policy (`task/`).
    Task,
    /// Train the adversary (`adversary/`).
    Adversary,
    /// Train one baseline (`baselines/ALGO/`).
    Baseline(Algo),
    /// Train the safety policy (`safety/`).
    Safety,
    /// Sweep one part of the first shield rule's threshold grid
    /// (`safety/sensitivity/group-K.json`; `K` from 0 to [`SWEEP_GROUPS`] - 1).
    SweepGroup(u8),
    /// Sweep the threshold (`safety/sensitivity/`): the grid's parts (those not swept yet), the
    /// task policy alone, the refinement, any later rule the choice needs, and the choice.
    Sweep,
    /// Distil, quantise and check the compact shield (`ENV-compact.bin` and its reports).
    Export,
    /// Evaluate every method under one attack (`eval-ATTACK/`).
    Eval(AttackKind),
    /// The exported shield's safety-CAPS page (`explain-aaa-1/`).
    Explain,
}

impl Stage {
    /// Every stage of a seed, in an order that respects [`Stage::needs`].
    pub fn all(baselines: &[Algo]) -> Vec<Stage> {
        let mut stages = vec![Stage::Task, Stage::Adversary];
        stages.extend(baselines.iter().map(|&a| Stage::Baseline(a)));
        stages.extend([Stage::Safety]);
        stages.extend((0..SWEEP_GROUPS).map(Stage::SweepGroup));
        stages.extend([
            Stage::Sweep,
            Stage::Export,
            Stage::Eval(AttackKind::Aaa),
            Stage::Eval(AttackKind::Random),
            Stage::Explain,
        ]);
        stages
    }

    /// The stages of the same seed that must have finished before this one starts.
    pub fn needs(self, baselines: &[Algo]) -> Vec<Stage> {
        match self {
            Stage::Task | Stage::Adversary | Stage::Baseline(_) => Vec::new(),
            Stage::Safety => vec![Stage::Task, Stage::Adversary],
            Stage::SweepGroup(_) => vec![Stage::Safety],
            Stage::Sweep => (0..SWEEP_GROUPS).map(Stage::SweepGroup).collect(),
            Stage::Export => vec![Stage::Sweep],
            Stage::Eval(_) => {
                let mut needs = vec![Stage::Export];
                needs.extend(baselines.iter().map(|&a| Stage::Baseline(a)));
                needs
            }
            Stage::Explain => vec![Stage::Export],
        }
    }

    /// The name `--stage` takes: `task`, `adversary`, `baseline-ALGO`, `safety`, `sweep-K` (K
    /// from 1), `sweep`, `export`, `eval-aaa`, `eval-random`, `explain`.
    pub fn name(self) -> String {
        match self {
            Stage::Task => "task".into(),
            Stage::Adversary => "adversary".into(),
            Stage::Baseline(a) => format!("baseline-{}", a.name()),
            Stage::Safety => "safety".into(),
            Stage::SweepGroup(k) => format!("sweep-{}", k + 1),
            Stage::Sweep => "sweep".into(),
            Stage::Export => "export".into(),
            Stage::Eval(attack) => format!("eval-{}", attack.name()),
            Stage::Explain => "explain".into(),
        }
    }

    /// The stage a name stands for (the inverse of [`Stage::name`]).
    pub fn parse(text: &str) -> Result<Stage> {
        let baselines = crate::experiments::pipeline::BASELINES;
        Stage::all(&baselines)
            .into_iter()
            .find(|s| s.name() == text)
            .ok_or_else(|| Error::Config(format!("unknown pipeline stage `{text}`: expected one of {}", names())))
    }
}

/// Every stage name, for error messages.
fn names() -> String {
    Stage::all(&crate::experiments::pipeline::BASELINES).into_iter().map(Stage::name).collect::<Vec<_>>().join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_name_parses_back_and_unknown_names_are_refused() {
        for stage in Stage::all(&crate::experiments::pipeline::BASELINES) {
            assert_eq!(Stage::parse(&stage.name()).unwrap(), stage);
        }
        let err = Stage::parse("evaluate").unwrap_err().to_string();
        assert!(err.contains("unknown pipeline stage `evaluate`") && err.contains("eval-random"), "{err}");
    }

    #[test]
    fn the_order_puts_every_stage_after_what_it_needs() {
        let baselines = [Algo::Lr, Algo::Rcpo];
        let order = Stage::all(&baselines);
        for (k, stage) in order.iter().enumerate() {
            for need in stage.needs(&baselines) {
                let at = order.iter().position(|s| *s == need).expect("a need is a stage of the seed");
                assert!(at < k, "{} comes before {}", stage.name(), need.name());
            }
        }
        assert!(Stage::Eval(AttackKind::Aaa).needs(&baselines).contains(&Stage::Baseline(Algo::Rcpo)));
        assert!(!order.contains(&Stage::Baseline(Algo::Sqrl)));
    }
}
