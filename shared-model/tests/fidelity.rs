//! Fixed point against the float model it was quantised from.
//!
//! Tolerances (stated here, checked below; measured values are printed with `--nocapture`):
//!
//! * per depth: a random Xavier network with `k` hidden layers of width 64 has
//!   `max |y_fixed - y_float| <= 2e-4 * k * max |y_float|` over the test inputs;
//! * end to end, for each shield shape (Safety Gym's 72 and 88 observations, with narrow `i16`
//!   inputs, among them): `max |Q_fixed - Q_float| <= 1e-3 * (spread of Q)`,
//!   safety actions within `3e-3 * max_action`, and at least 99.9% of shield decisions agree
//!   (the threshold is the median Q, the hardest place to put it).
//!
//! What limits the error: hidden activations are `i16` with one power-of-two scale per layer,
//! so their resolution is `2^-15` to `2^-14` of the layer's largest activation; a layer whose
//! activations reach 30 resolves about `1e-3`. Weights (per channel) and inputs (`i32`) add far
//! less.

use shared_model::golden::SplitMix64;
use shared_model::golden::{nav_like_spec, random_mlp};
use shared_model::quantize::{CalibrationPoint, FloatNetworks, QuantizeOptions, quantize};
use shared_model::{EnvId, FixedShield, Model, Provenance, Source};

const PROVENANCE: Provenance<'static> = Provenance { seed: 7, config_digest: 0, description: Some(b"fidelity test") };

fn inputs(n: usize, seed: u64) -> Vec<([f32; 2], [f32; 2])> {
    let mut rng = SplitMix64(seed);
    let mut out = Vec::new();
    // Random points of the whole box...
    for _ in 0..n / 2 {
        out.push((
            [rng.uniform(-60.0, 20.0) as f32, rng.uniform(-20.0, 20.0) as f32],
            [rng.uniform(-1.0, 1.0) as f32, rng.uniform(-1.0, 1.0) as f32],
        ));
    }
    // ...and "recorded" ones: noisy straight runs from the start region to the goal, the
    // distribution a navigation shield actually sees.
    while out.len() < n {
        let (mut x, mut y) = (-50.0 + rng.uniform(-2.0, 2.0), rng.uniform(-2.0, 2.0));
        for _ in 0..50 {
            x += 1.0 + rng.uniform(-0.1, 0.1);
            y += rng.uniform(-0.3, 0.3);
            out.push(([x as f32, y as f32], [rng.uniform(0.5, 1.0) as f32, rng.uniform(-0.3, 0.3) as f32]));
        }
    }
    out.truncate(n);
    out
}

fn calibration(points: &[([f32; 2], [f32; 2])]) -> Vec<CalibrationPoint> {
    points.iter().map(|(o, a)| CalibrationPoint { obs: o.to_vec(), action: a.to_vec() }).collect()
}

struct Report {
    q_max_err: f64,
    q_spread: f64,
    action_max_err: f64,
    agreement: f64,
    decisions: usize,
}

fn evaluate<const W: usize>(critic_widths: &[usize], policy_widths: &[usize], seed: u64, n: usize) -> Report {
    let mut rng = SplitMix64(seed);
    let critic = [random_mlp(critic_widths, &mut rng), random_mlp(critic_widths, &mut rng)];
    let policy = random_mlp(policy_widths, &mut rng);
    let probe = FloatNetworks { env: EnvId::Custom, spec: nav_like_spec(0.0), critic, policy };
    let vectors = |points: Vec<([f32; 2], [f32; 2])>| -> Vec<(Vec<f32>, Vec<f32>)> {
        points.iter().map(|(o, a)| (o.to_vec(), a.to_vec())).collect()
    };
    let networks_at = |threshold: f32| FloatNetworks { spec: nav_like_spec(threshold), ..probe.clone() };
    measure::<W>(networks_at, &vectors(inputs(n, seed ^ 1)), &calibration(&inputs(400, seed ^ 2)))
}

/// The networks of `networks_at(T)` quantised with `T` at their median float Q on `test`, against
/// their float selves on `test`.
fn measure<const W: usize>(
    networks_at: impl Fn(f32) -> FloatNetworks,
    test: &[(Vec<f32>, Vec<f32>)],
    calib: &[CalibrationPoint],
) -> Report {
    // First pass: find the median float Q, the threshold that makes decisions hardest.
    let probe = networks_at(0.0);
    let views = probe.views();
    let float = views.shield::<W>().unwrap();
    let mut qs: Vec<f32> = test.iter().map(|(o, a)| float.q_value(o, a).unwrap()).collect();
    qs.sort_by(f32::total_cmp);
    let threshold = qs[qs.len() / 2];
    let spread = f64::from(qs[qs.len() - 1] - qs[0]);
    let networks = networks_at(threshold);
    let bytes = quantize(&networks, calib, PROVENANCE, &QuantizeOptions::default()).unwrap();
    let fixed = FixedShield::<W>::new(Model::parse(&bytes).unwrap()).unwrap();
    let views = networks.views();
    let float = views.shield::<W>().unwrap();

    let (mut q_max_err, mut action_max_err, mut agree) = (0f64, 0f64, 0usize);
    for (o, a) in test {
        let (df, dx) = (float.decide(o, a), fixed.decide(o, a));
        q_max_err = q_max_err.max(f64::from((df.q_value.unwrap() - dx.q_value.unwrap()).abs()));
        if df.source() == dx.source() {
            agree += 1;
        }
        // Compare the safety actions whatever the decision.
        let mean = float.policy_mean(o).unwrap();
        let forced = fixed_safety_action(&fixed, o, a.len());
        for (m, f) in mean.iter().zip(&forced) {
            action_max_err = action_max_err.max(f64::from((m.tanh() - f).abs()));
        }
    }
    Report {
        q_max_err,
        q_spread: spread,
        action_max_err,
        agreement: agree as f64 / test.len() as f64,
        decisions: test.len(),
    }
}

/// The fixed shield's safety action at `o`: the same model with a threshold that always fires,
/// under the paper's switch, which executes the safety action.
fn fixed_safety_action<const W: usize>(fixed: &FixedShield<'_, W>, o: &[f32], act_dim: usize) -> Vec<f32> {
    let mut body = fixed.model().body().clone();
    body.spec.threshold = -1e30;
    body.spec.rule = shared_model::ShieldRule::Switch;
    let always = FixedShield::<W>::new(Model::from_body(body).unwrap()).unwrap();
    let d = always.decide(o, &vec![0.0; act_dim]);
    assert_eq!(d.source(), Source::Safety);
    d.action.as_slice().to_vec()
}

#[test]
fn error_grows_gently_with_depth() {
    for hidden in 1..=4usize {
        let mut widths = vec![4];
        widths.extend(std::iter::repeat_n(64, hidden));
        widths.push(1);
        let r = evaluate::<64>(&widths, &[2, 64, 2], 100 + hidden as u64, 600);
        let rel = r.q_max_err / r.q_spread;
        println!(
            "depth {hidden}: max |Q_fixed - Q_float| = {:.3e} (spread {:.3}), relative {rel:.2e}",
            r.q_max_err, r.q_spread
        );
        assert!(rel <= 2e-4 * hidden as f64, "depth {hidden}: relative error {rel:.3e}");
        assert!(r.q_max_err > 0.0, "fixed and float identical: the comparison is not testing anything");
    }
}

#[test]
fn end_to_end_fidelity_for_each_shield_shape() {
    let shapes: [(&str, Vec<usize>, Vec<usize>); 3] = [
        ("compact 32", vec![4, 32, 32, 32, 1], vec![2, 32, 32, 2]),
        ("compact 64", vec![4, 64, 64, 1], vec![2, 64, 64, 2]),
        ("wide 128", vec![4, 128, 128, 128, 1], vec![2, 128, 128, 2]),
    ];
    for (name, critic, policy) in shapes {
        let r = evaluate::<128>(&critic, &policy, 7, 4000);
        report_and_check(name, &r);
    }
}

/// Shields of Safety Gym's observation sizes (72 and 88 values, narrow `i16` inputs), on
/// Safety-Gym-like inputs (`shared_model::golden::gym_like_spec`).
#[test]
fn end_to_end_fidelity_for_wide_observations() {
    use shared_model::golden::{gym_like_inputs, gym_like_spec, random_shield_networks};
    for (obs_dim, hidden) in [(72, &[16, 16][..]), (88, &[16, 16][..]), (72, &[64, 64][..])] {
        let seed = 11 + obs_dim as u64;
        let spec = gym_like_spec(obs_dim, 0.0).unwrap();
        let test: Vec<_> = gym_like_inputs(&spec, 3000, seed ^ 1).into_iter().take(3000).collect();
        let calib: Vec<CalibrationPoint> = gym_like_inputs(&spec, 400, seed ^ 2)
            .into_iter()
            .take(400)
            .map(|(obs, action)| CalibrationPoint { obs, action })
            .collect();
        let networks_at = |t: f32| random_shield_networks(gym_like_spec(obs_dim, t).unwrap(), hidden, seed);
        let r = measure::<128>(networks_at, &test, &calib);
        report_and_check(&format!("{obs_dim} observations, hidden {hidden:?}"), &r);
    }
}

#[test]
fn end_to_end_fidelity_paper_size() {
    let r = evaluate::<512>(&[4, 512, 512, 512, 1], &[2, 512, 512, 2], 11, 2000);
    report_and_check("paper 512", &r);
}

fn report_and_check(name: &str, r: &Report) {
    let rel = r.q_max_err / r.q_spread;
    println!(
        "{name}: max |dQ| {:.3e} = {rel:.2e} of the Q spread; max |d a_safe| {:.2e}; decisions agree {:.2}% of {}",
        r.q_max_err,
        r.action_max_err,
        100.0 * r.agreement,
        r.decisions
    );
    assert!(rel <= 1e-3, "{name}: relative Q error {rel:.3e}");
    assert!(r.action_max_err <= 3e-3, "{name}: safety action error {:.3e}", r.action_max_err);
    assert!(r.agreement >= 0.999, "{name}: agreement {:.4}", r.agreement);
}
