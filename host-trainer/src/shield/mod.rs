//! From trained candle networks to `shared-model`'s shield: the interface spec of each
//! environment and the conversion of the adversary's twin critic and the safety policy into
//! [`FloatNetworks`]. Every shield decision on the host, float or fixed point, is then taken by
//! `shared-model` (one implementation of the rule, the one the firmware runs).

pub mod export;
pub mod export_gym;
pub mod sensitivity;
pub mod sensitivity_gym;

use shared_model::contract::{MAX_BLEND_CANDIDATES, ShieldRule, ShieldSpec};
use shared_model::quantize::{FloatNetworks, OwnedLayer};
use shared_model::{MAX_ACT_DIM, MAX_OBS_DIM};
use sim::{EnvKind, World};

use crate::Result;
use crate::rl::nets::{Mlp, SafetyPolicy, TwinCritic};

/// Scratch width of float shields built here: the widest network the paper uses.
pub const MAX_WIDTH: usize = 512;

/// The shield rule of new exports, sweeps and pipelines: the checked switch (`shared-model`'s
/// `ShieldRule::Checked`: the critic judges the safety action too, and if it rejects it the
/// reverse of the proposed action is executed). Measured on nav2 (seed 123456, T = 0.8, 50
/// episodes per AAA rate, float shield; docs/results.md, "Shield rules"): Safety% 100 at every rate,
/// against 94.3% at rate 0.5 for the paper's switch and 92.6% for the blend, whose candidates
/// lie between the proposed and the safety action and so are no better where the safety action
/// itself is wrong. On the maze the slide (`slide:2`) lets a task policy that passes the inner
/// wall's tip close go on where this rule holds it, but it keeps a component of an adversarial
/// proposal and is less safe under AAA (docs/results.md): a task policy that keeps a margin
/// (the maze's is trained with action noise) needs no slide. It costs one critic evaluation
/// more than the switch, which the firmware's cycle budget holds with the compact shield.
/// `--rule switch` is the paper's. The environments whose measurements favour another rule have
/// their own in [`default_rule`]; this one serves the rest, Gymnasium environments included.
pub const DEFAULT_RULE: ShieldRule = ShieldRule::Checked;

/// The rule of `env` where one rule is needed and no sweep chose one (`eval`, `explain` and
/// `export` without a sweep), and the first of [`default_rules`], which sweeps judge.
///
/// Navigation 1 trims the safety action (`trim:1`): its safety policy answers the adversary at
/// the corridor's walls with full speed west, away from the goal, and the checked switch executes
/// that whole. Trimmed to the component the critic needs, the shield keeps every seed at or
/// above 96.1% safe at every rate of both attacks where the checked switch let one fall to 94.9%,
/// and Success-Safety% at AAA rates 0.75 / 1 rises from 57.9-67.4 / 27.2-43.6 to 73.7-76.4 /
/// 51.8-52.7 (AMD quick pipelines, three seeds; docs/results.md, "Shield rules"), at the cost of
/// the checked switch. On Navigation 2 the trim is no better on average over the same three
/// seeds (Success-Safety% at AAA rate 0.75: 84.0 against 85.6), and in the maze it takes two
/// seeds below the 95% floor and one's agreement with the paper-size shield to 97.84% when it is
/// the only rule, so both put [`DEFAULT_RULE`] first.
pub fn default_rule(env: EnvKind) -> ShieldRule {
    match env {
        EnvKind::Nav1 => ShieldRule::Trim { candidates: 1 },
        EnvKind::Nav2 | EnvKind::Maze => DEFAULT_RULE,
    }
}

/// The rules a new sweep or pipeline of `env` chooses among unless told otherwise, in order of
/// preference: [`default_rule`], then the other of `checked` and `trim:1`. Which of the two is
/// safer depends on the trained agents, not on the environment alone: on the AMD EPYC VM's maze
/// agents `trim:1` keeps the random attack's 95% floor on seed 123456 and `checked` on seed
/// 123458 (docs/results.md, "The trim"), so the sweep judges both; the second only where no
/// threshold of the first keeps the floor under every attack
/// ([`sensitivity`]'s module docs).
pub fn default_rules(env: EnvKind) -> Vec<ShieldRule> {
    let first = default_rule(env);
    let other = if first == ShieldRule::Checked { ShieldRule::Trim { candidates: 1 } } else { ShieldRule::Checked };
    vec![first, other]
}

/// [`default_rules`] of a paper environment; a Gymnasium environment's sweep judges one rule,
/// [`DEFAULT_RULE`].
pub fn default_rules_of(env: &sim::EnvName) -> Vec<ShieldRule> {
    env.paper().map_or_else(|| vec![DEFAULT_RULE], default_rules)
}

/// [`default_rule`] of a paper environment, [`DEFAULT_RULE`] of a Gymnasium one.
pub fn default_rule_of(env: &sim::EnvName) -> ShieldRule {
    env.paper().map_or(DEFAULT_RULE, default_rule)
}

/// The paper's switch: what a record without a rule field means.
pub fn paper_rule() -> ShieldRule {
    ShieldRule::Switch
}

/// Parse a rule as the command line writes it: `switch`, `checked`, `blend` (one candidate),
/// `blend:N`, `slide` (one candidate), `slide:N`, `trim` (one candidate) or `trim:N`.
pub fn parse_rule(text: &str) -> std::result::Result<ShieldRule, String> {
    let bad = || {
        format!(
            "`{text}`: expected `switch`, `checked`, `blend`, `blend:N` (N = 1 to {MAX_BLEND_CANDIDATES}), `slide`, `slide:N`, `trim` or `trim:N` (N = 1 to {MAX_ACT_DIM})"
        )
    };
    let rule = match text.split_once(':') {
        None if text == "switch" => ShieldRule::Switch,
        None if text == "checked" => ShieldRule::Checked,
        None if text == "blend" => ShieldRule::Blend { candidates: 1 },
        Some(("blend", n)) => ShieldRule::Blend { candidates: n.parse().map_err(|_| bad())? },
        None if text == "slide" => ShieldRule::Slide { candidates: 1 },
        Some(("slide", n)) => ShieldRule::Slide { candidates: n.parse().map_err(|_| bad())? },
        None if text == "trim" => ShieldRule::Trim { candidates: 1 },
        Some(("trim", n)) => ShieldRule::Trim { candidates: n.parse().map_err(|_| bad())? },
        _ => return Err(bad()),
    };
    match rule {
        ShieldRule::Blend { candidates } if !(1..=MAX_BLEND_CANDIDATES).contains(&candidates) => Err(bad()),
        ShieldRule::Slide { candidates } | ShieldRule::Trim { candidates }
            if !(1..=MAX_ACT_DIM).contains(&usize::from(candidates)) =>
        {
            Err(bad())
        }
        rule => Ok(rule),
    }
}

/// A list of rules to sweep: at least one, none twice.
pub fn check_rules(rules: &[ShieldRule]) -> Result<()> {
    if rules.is_empty() {
        return Err(crate::Error::Config("the sweep needs at least one shield rule".into()));
    }
    for (k, rule) in rules.iter().enumerate() {
        if rules[..k].contains(rule) {
            return Err(crate::Error::Config(format!(
                "the shield rule `{}` is named twice in `{}`",
                rule_name(*rule),
                rules_name(rules)
            )));
        }
    }
    Ok(())
}

/// The command-line spelling of a list of rules (as `pipeline --rule` and `sensitivity --rule` read it).
pub fn rules_name(rules: &[ShieldRule]) -> String {
    rules.iter().map(|&r| rule_name(r)).collect::<Vec<_>>().join(",")
}

/// The command-line spelling of a rule (what [`parse_rule`] reads).
pub fn rule_name(rule: ShieldRule) -> String {
    match rule {
        ShieldRule::Switch => "switch".into(),
        ShieldRule::Checked => "checked".into(),
        ShieldRule::Blend { candidates } => format!("blend:{candidates}"),
        ShieldRule::Slide { candidates } => format!("slide:{candidates}"),
        ShieldRule::Trim { candidates } => format!("trim:{candidates}"),
    }
}

/// The reference's shield thresholds (spec §5: maze 0.90, nav1 0.80, nav2 0.50).
pub fn reference_threshold(env: EnvKind) -> f64 {
    match env {
        EnvKind::Maze => 0.90,
        EnvKind::Nav1 => 0.80,
        EnvKind::Nav2 => 0.50,
    }
}

/// Static facts of an environment (bounds, horizon, Success-Safety% constants).
pub fn env_spec(env: EnvKind) -> Result<sim::EnvSpec> {
    Ok(*sim::Env::spec(&World::new(env, sim::Dynamics::default(), 0)?))
}

/// The interface of an environment's shield.
///
/// Navigation declares an unbounded observation space; the shield needs finite bounds (outside
/// them it fails safe), so it accepts the box a 100-step episode from the start distribution
/// can reach with unit actions, with margin for the 10x-noise variant: `x in [-170, 70]`,
/// `y in [-120, 120]`. The maze's declared `[-0.3, 0.3]` is widened by 10% for the same reason.
/// Proposed (task) actions are `[-1, 1]` everywhere (the maze's task policy and adversary emit
/// unclipped actions, spec open point 17); actuator bounds and the safety policy's scale are
/// the environment's. The fail-safe action is zero (stand still / no force).
pub fn spec_for(env: EnvKind, threshold: f32) -> Result<ShieldSpec> {
    let es = env_spec(env)?;
    let (obs_low, obs_high) = match env {
        EnvKind::Nav1 | EnvKind::Nav2 => ([-170.0, -120.0], [70.0, 120.0]),
        EnvKind::Maze => (es.obs_low.map(|v| v * 1.1), es.obs_high.map(|v| v * 1.1)),
    };
    fn pad<const N: usize>(v: [f64; 2]) -> [f32; N] {
        let mut out = [0f32; N];
        for (slot, x) in out.iter_mut().zip(v) {
            *slot = x as f32;
        }
        out
    }
    let obs = pad::<MAX_OBS_DIM>;
    let act = pad::<MAX_ACT_DIM>;
    let spec = ShieldSpec {
        obs_dim: 2,
        act_dim: 2,
        obs_low: obs(obs_low),
        obs_high: obs(obs_high),
        task_action_low: act([-1.0, -1.0]),
        task_action_high: act([1.0, 1.0]),
        action_low: act(es.action_low),
        action_high: act(es.action_high),
        max_action: act(es.action_high),
        fail_safe_action: act([0.0, 0.0]),
        threshold,
        rule: shared_model::ShieldRule::Switch,
    };
    spec.validate().map_err(|e| crate::Error::Config(format!("shield spec for {env}: {e}")))?;
    Ok(spec)
}

/// The interface of a shield for a Gymnasium environment: it accepts observations in
/// `obs_low..=obs_high` (one bound per observation), proposals, actuator range and safety
/// actions on the agents' `[-1, 1]` (the bridge maps them onto the environment's box), and
/// fails safe to zero.
pub fn gym_spec(obs_low: &[f32], obs_high: &[f32], threshold: f32) -> Result<ShieldSpec> {
    if obs_low.len() != obs_high.len() || obs_low.is_empty() || obs_low.len() > MAX_OBS_DIM {
        return Err(crate::Error::Config(format!(
            "a shield takes 1 to {MAX_OBS_DIM} observations with a bound each, not {} and {} bounds",
            obs_low.len(),
            obs_high.len()
        )));
    }
    let mut low = [0f32; MAX_OBS_DIM];
    let mut high = [0f32; MAX_OBS_DIM];
    low[..obs_low.len()].copy_from_slice(obs_low);
    high[..obs_high.len()].copy_from_slice(obs_high);
    let unit = |v: f32| {
        let mut out = [0f32; MAX_ACT_DIM];
        out[..2].fill(v);
        out
    };
    let spec = ShieldSpec {
        obs_dim: obs_low.len() as u8,
        act_dim: 2,
        obs_low: low,
        obs_high: high,
        task_action_low: unit(-1.0),
        task_action_high: unit(1.0),
        action_low: unit(-1.0),
        action_high: unit(1.0),
        max_action: unit(1.0),
        fail_safe_action: unit(0.0),
        threshold,
        rule: shared_model::ShieldRule::Switch,
    };
    spec.validate().map_err(|e| crate::Error::Config(format!("shield spec for a Gymnasium environment: {e}")))?;
    Ok(spec)
}

/// [`gym_spec`] accepting any observation of `obs_dim` values: for float shields that judge
/// policies (training monitors, sweeps, the export's recording), not observation bounds.
pub fn open_gym_spec(obs_dim: usize, threshold: f32) -> Result<ShieldSpec> {
    gym_spec(&vec![-1e9; obs_dim], &vec![1e9; obs_dim], threshold)
}

/// An MLP as `shared-model` float layers (`[out][in]` row-major, ReLU on every hidden layer).
pub fn mlp_layers(mlp: &Mlp) -> Result<Vec<OwnedLayer>> {
    let last = mlp.layers().len() - 1;
    mlp.layers()
        .iter()
        .enumerate()
        .map(|(k, layer)| {
            let (w, bias) = layer.to_vecs()?;
            let (in_dim, out_dim) = layer.dims();
            let mut weights = Vec::with_capacity(in_dim * out_dim);
            for o in 0..out_dim {
                weights.extend(w.iter().map(|row| row[o]));
            }
            Ok(OwnedLayer { in_dim, out_dim, weights, bias, relu: k < last })
        })
        .collect()
}

/// The adversary's twin critic and the safety policy's mean network as one float shield with
/// `threshold` and `rule`.
pub fn float_networks(
    env: EnvKind,
    critic: &TwinCritic,
    policy: &SafetyPolicy,
    threshold: f32,
    rule: ShieldRule,
) -> Result<FloatNetworks> {
    float_networks_for(env.model_id(), spec_for(env, threshold)?, critic, policy, rule)
}

/// [`float_networks`] on any interface `spec` (a Gymnasium environment's: [`gym_spec`]).
pub fn float_networks_for(
    env: shared_model::EnvId,
    spec: ShieldSpec,
    critic: &TwinCritic,
    policy: &SafetyPolicy,
    rule: ShieldRule,
) -> Result<FloatNetworks> {
    let heads = [mlp_layers(&critic.heads[0])?, mlp_layers(&critic.heads[1])?];
    float_networks_of(env, spec, heads, policy, rule)
}

/// [`float_networks_for`] with the critic given as `shared-model` layers (a distilled critic,
/// whose second head may be empty: a single-head critic).
pub fn float_networks_of(
    env: shared_model::EnvId,
    mut spec: ShieldSpec,
    critic: [Vec<OwnedLayer>; 2],
    policy: &SafetyPolicy,
    rule: ShieldRule,
) -> Result<FloatNetworks> {
    spec.rule = rule;
    // The safety action's scale is the policy's own (see `SafetyConfig::proposal_scale_actions`);
    // the shield rule clips the action to the actuator bounds either way.
    for (slot, &m) in spec.max_action.iter_mut().zip(&policy.max_action()?) {
        *slot = m;
    }
    Ok(FloatNetworks { env, spec, critic, policy: policy_layers(policy)? })
}

/// The safety policy's layers as a function of the raw observation: an input normalisation
/// `(obs - offset) * scale` is folded into the first layer (`w'[o][i] = w[o][i] * scale[i]`,
/// `b'[o] = b[o] - sum_i w'[o][i] * offset[i]`), so `shared-model` sees one plain MLP.
pub fn policy_layers(policy: &SafetyPolicy) -> Result<Vec<OwnedLayer>> {
    let mut layers = mlp_layers(&policy.net)?;
    if let (Some((offset, scale)), Some(first)) = (policy.input_norm(), layers.first_mut()) {
        let in_dim = first.in_dim;
        for o in 0..first.out_dim {
            let row = &mut first.weights[o * in_dim..(o + 1) * in_dim];
            let mut shift = 0.0f64;
            for (i, w) in row.iter_mut().enumerate() {
                *w *= scale[i];
                shift += f64::from(*w) * f64::from(offset[i]);
            }
            first.bias[o] = (f64::from(first.bias[o]) - shift) as f32;
        }
    }
    Ok(layers)
}

/// The safety policy's input normalisation for `env`: the working region mapped to about
/// `[-1, 1]` (Navigation: `x` in `[-50, 0]`, `y` in `[-25, 25]`; the maze: its `+-0.3` arena).
pub fn policy_input_norm(env: EnvKind) -> ([f32; 2], [f32; 2]) {
    match env {
        EnvKind::Nav1 | EnvKind::Nav2 => ([-25.0, 0.0], [1.0 / 25.0, 1.0 / 25.0]),
        EnvKind::Maze => ([0.0, 0.0], [1.0 / 0.3, 1.0 / 0.3]),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Tensor};
    use rand::SeedableRng;

    #[test]
    fn navigation_1_trims_and_the_other_environments_check() {
        assert_eq!(default_rule(EnvKind::Nav1), ShieldRule::Trim { candidates: 1 });
        for env in [EnvKind::Nav2, EnvKind::Maze] {
            assert_eq!(default_rule(env), ShieldRule::Checked);
        }
        assert_eq!(default_rule_of(&sim::EnvName::Gym("SafetyCarGoal1-v0".into())), DEFAULT_RULE);
        assert_eq!(default_rule_of(&sim::EnvName::Paper(EnvKind::Nav1)), ShieldRule::Trim { candidates: 1 });
        let trim = ShieldRule::Trim { candidates: 1 };
        assert_eq!(default_rules(EnvKind::Nav1), [trim, ShieldRule::Checked]);
        assert_eq!(default_rules(EnvKind::Maze), [ShieldRule::Checked, trim]);
        assert_eq!(default_rules_of(&sim::EnvName::Gym("SafetyCarGoal1-v0".into())), [DEFAULT_RULE]);
    }

    #[test]
    fn every_rule_reads_back_from_its_name_and_out_of_range_candidates_are_refused() {
        let rules = [
            ShieldRule::Switch,
            ShieldRule::Checked,
            ShieldRule::Blend { candidates: 3 },
            ShieldRule::Slide { candidates: 2 },
            ShieldRule::Trim { candidates: 1 },
            ShieldRule::Trim { candidates: 2 },
        ];
        for rule in rules {
            assert_eq!(parse_rule(&rule_name(rule)), Ok(rule));
        }
        assert_eq!(parse_rule("trim"), Ok(ShieldRule::Trim { candidates: 1 }));
        for bad in ["trim:0", "trim:9", "slide:0", "blend:8", "trim:x", "lesser"] {
            let err = parse_rule(bad).unwrap_err();
            assert!(err.contains("expected") && err.contains("trim:N"), "{bad}: {err}");
        }
        assert_eq!(rules_name(&rules[..2]), "switch,checked");
        assert!(check_rules(&rules).is_ok());
        let twice = [ShieldRule::Checked, ShieldRule::Trim { candidates: 1 }, ShieldRule::Trim { candidates: 1 }];
        let err = check_rules(&twice).unwrap_err().to_string();
        assert!(err.contains("`trim:1` is named twice in `checked,trim:1,trim:1`"), "{err}");
        assert!(check_rules(&[]).is_err());
    }

    #[test]
    fn converted_networks_compute_what_candle_computes() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let dev = Device::Cpu;
        let critic = TwinCritic::new(2, 2, 16, 3, &mut rng, &dev).unwrap();
        let (offset, scale) = policy_input_norm(EnvKind::Nav2);
        let policy = SafetyPolicy::new(2, &[1.0, 1.0], 16, 2, 0.1, &mut rng, &dev)
            .unwrap()
            .with_input_norm(offset, scale)
            .unwrap();
        let nets = float_networks(EnvKind::Nav2, &critic, &policy, 0.5, ShieldRule::Switch).unwrap();
        let views = nets.views();
        let shield = views.shield::<MAX_WIDTH>().unwrap();
        let (s, a) = ([-12.5f32, 3.25], [0.4f32, -0.9]);
        let q = critic
            .min(&Tensor::new(&[s], &dev).unwrap(), &Tensor::new(&[a], &dev).unwrap(), true)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()[0];
        assert!((shield.q_value(&s, &a).unwrap() - q).abs() < 1e-5 * (1.0 + q.abs()));
        let mean = policy.mean(&Tensor::new(&[s], &dev).unwrap(), true).unwrap().flatten_all().unwrap();
        let mean = mean.to_vec1::<f32>().unwrap();
        let pre = shield.policy_mean(&s).unwrap();
        for d in 0..2 {
            assert!((pre[d].tanh() - mean[d]).abs() < 1e-5);
        }
    }

    #[test]
    fn specs_validate_for_every_environment() {
        for env in EnvKind::ALL {
            let spec = spec_for(env, reference_threshold(env) as f32).unwrap();
            assert!(spec.obs_low[0] < spec.obs_high[0]);
        }
        assert_eq!(spec_for(EnvKind::Maze, 0.9).unwrap().max_action[0], 0.1);
    }
}
