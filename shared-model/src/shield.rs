//! The shield rule, written once and used by the fixed-point and the float backends.
//!
//! Every step, with no memory:
//!
//! 1. Check the inputs. A dimension mismatch, a non-finite value, or a value outside the declared
//!    bounds never reaches a network: the decision is the model's fail-safe action with
//!    [`Source::FailSafe`] and a [`FailReason`].
//! 2. `q = min(Q_adv,1, Q_adv,2)(s, a_task)`. A component of `a_task` exactly at an actuator
//!    bound (clipped there by a perturbation or a saturating driver) is judged at the task
//!    range's bound on that side, where the adversary's critic has seen saturated actions; the
//!    identity where the two ranges agree. The same holds for every action the rule judges.
//! 3. If `q >= threshold` (the reference implementation's `>=`; a tie fires the shield), the
//!    shield intervenes, as the model's [`ShieldRule`] says:
//!    * [`ShieldRule::Switch`] (the paper's): the safety policy's deterministic action
//!      `a_safe = tanh(mean(s)) * max_action` replaces the task action;
//!    * [`ShieldRule::Blend`] (beyond the paper): the candidates
//!      `a_task + k / (n + 1) * (a_safe - a_task)`, `k = 1 ..= n`, are judged by the same
//!      critic and threshold, nearest the task action first; the first that passes is executed
//!      ([`Source::Blended`]), `a_safe` if none does. The paper's switch throws the task action
//!      away whenever the critic objects; near a boundary the task policy then pushes back at
//!      once and the agent chatters in place. The blend keeps as much of the task action as
//!      the critic accepts, so the agent slides along the boundary instead. The candidates
//!      are `f32` sums and products, IEEE-exact, so host and firmware compute the same ones.
//!    * [`ShieldRule::Checked`] (beyond the paper): the critic judges `a_safe` too; if it
//!      passes, `a_safe` is executed, else the reverse of the proposed action `-a_task`
//!      ([`Source::Retreat`]). A safety policy trained on rollouts is least reliable where its
//!      demonstrations rarely went (in Navigation 2, measured: on the block's far side it
//!      steers west, into the block), and there the paper's switch executes it unchecked.
//!    * [`ShieldRule::Slide`] (beyond the paper): the first of the task action's
//!      one-component replacements by `a_safe` the critic passes ([`Source::Blended`]), else
//!      `checked`.
//!    * [`ShieldRule::Trim`] (beyond the paper): the first one-component part of `a_safe` (its
//!      other components zero) the critic passes ([`Source::Safety`]), else the retreat.
//! 4. The executed action is clipped to the actuator bounds (what the plant does anyway).
//!
//! In the fixed-point backend step 3 compares integers: `q_fixed >= ceil(threshold * 2^q_frac)`,
//! which is exactly `q_fixed * 2^-q_frac >= threshold`.

use crate::contract::{Model, ShieldRule, ShieldSpec, Validated};
use crate::float::{self, FloatLayer};
use crate::{Error, MAX_ACT_DIM, MAX_IN_DIM, fixed, tanh};

/// Which policy produced the executed action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Source {
    /// The task policy's (proposed) action.
    Task,
    /// The safety policy's action: the shield fired.
    Safety,
    /// A blend of the task and the safety action that the critic passed
    /// ([`ShieldRule::Blend`]): the shield fired and modified the task action.
    Blended,
    /// The reverse of the proposed action ([`ShieldRule::Checked`]): the critic rejected the
    /// proposed and the safety action.
    Retreat,
    /// The model's fail-safe action: the inputs were invalid.
    FailSafe,
}

impl Source {
    /// Whether the shield replaced or modified the proposed action (the fail-safe action is an
    /// input fault, not an intervention).
    pub fn intervened(self) -> bool {
        matches!(self, Source::Safety | Source::Blended | Source::Retreat)
    }
}

/// Why a decision fell back to the fail-safe action.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum FailReason {
    /// The observation or action slice has the wrong length.
    DimensionMismatch,
    /// An observation component is NaN or infinite.
    NonFiniteObservation,
    /// An observation component is outside `[obs_low, obs_high]`.
    ObservationOutOfRange,
    /// A proposed action component is NaN or infinite.
    NonFiniteAction,
    /// A proposed action component is outside `[task_action_low, task_action_high]`.
    ActionOutOfRange,
}

/// A fixed-capacity action vector (no heap).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionVec {
    values: [f32; MAX_ACT_DIM],
    len: u8,
}

/// Logged as the slice of its values.
#[cfg(feature = "defmt")]
impl defmt::Format for ActionVec {
    fn format(&self, f: defmt::Formatter<'_>) {
        defmt::write!(f, "{=[?]}", self.as_slice());
    }
}

impl ActionVec {
    fn from_prefix(values: [f32; MAX_ACT_DIM], len: usize) -> Self {
        Self { values, len: len.min(MAX_ACT_DIM) as u8 }
    }

    /// The action components.
    pub fn as_slice(&self) -> &[f32] {
        self.values.get(..usize::from(self.len)).unwrap_or(&[])
    }
}

/// What a decision did: who produced the action, and for a fail-safe decision why (one value,
/// so that a source and a reason can never disagree).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Outcome {
    /// The task policy's action passed.
    Task,
    /// The safety policy's action replaced it.
    Safety,
    /// A blend of the two that the critic passed ([`ShieldRule::Blend`]).
    Blended,
    /// The reverse of the proposed action ([`ShieldRule::Checked`]).
    Retreat,
    /// The inputs were invalid: the model's fail-safe action.
    FailSafe(FailReason),
}

impl Outcome {
    /// Which policy produced the action.
    pub fn source(self) -> Source {
        match self {
            Outcome::Task => Source::Task,
            Outcome::Safety => Source::Safety,
            Outcome::Blended => Source::Blended,
            Outcome::Retreat => Source::Retreat,
            Outcome::FailSafe(_) => Source::FailSafe,
        }
    }

    /// Why the decision failed safe, if it did.
    pub fn fail_reason(self) -> Option<FailReason> {
        match self {
            Outcome::FailSafe(reason) => Some(reason),
            Outcome::Task | Outcome::Safety | Outcome::Blended | Outcome::Retreat => None,
        }
    }
}

/// The outcome of one shield step.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Decision {
    /// The action to actuate (clipped to the actuator bounds).
    pub action: ActionVec,
    /// What happened.
    pub outcome: Outcome,
    /// `min(Q1, Q2)` in real units, when the critic ran.
    pub q_value: Option<f32>,
    /// `min(Q1, Q2)` as the fixed-point integer (scale `2^-q_frac`), fixed backend only.
    pub q_fixed: Option<i32>,
}

impl Decision {
    /// Which policy produced the action ([`Outcome::source`]).
    pub fn source(&self) -> Source {
        self.outcome.source()
    }

    /// Why the decision failed safe, if it did ([`Outcome::fail_reason`]).
    pub fn fail_reason(&self) -> Option<FailReason> {
        self.outcome.fail_reason()
    }
}

/// The critic's verdict on one (state, action) pair.
struct CriticValue {
    real: f32,
    fixed: Option<i32>,
    fires: bool,
}

/// What a shield backend provides; the rule itself lives in [`decide_with`].
trait Backend {
    /// Working memory of one decision (the fixed backend's accumulators and activations).
    type Scratch;
    fn spec(&self) -> &ShieldSpec;
    /// Once per decision, before any network runs, with the validated observation: the fixed
    /// backend quantises it here once for every network the decision evaluates. `false` only on
    /// a broken invariant.
    fn observe(&self, scratch: &mut Self::Scratch, obs: &[f32]) -> bool;
    /// Only called with validated, in-range inputs of the right length, after [`Self::observe`]
    /// of the same `obs`.
    fn critic(&self, scratch: &mut Self::Scratch, obs: &[f32], action: &[f32]) -> Option<CriticValue>;
    /// The safety policy's deterministic action, before clipping.
    fn safety_action(&self, scratch: &mut Self::Scratch, obs: &[f32]) -> Option<[f32; MAX_ACT_DIM]>;
}

fn check_inputs(spec: &ShieldSpec, obs: &[f32], action: &[f32]) -> Result<(), FailReason> {
    if obs.len() != spec.obs_len() || action.len() != spec.act_len() {
        return Err(FailReason::DimensionMismatch);
    }
    if obs.iter().any(|v| !v.is_finite()) {
        return Err(FailReason::NonFiniteObservation);
    }
    let within =
        |v: &[f32], lo: &[f32], hi: &[f32]| v.iter().zip(lo.iter().zip(hi)).all(|(x, (l, h))| l <= x && x <= h);
    if !within(obs, &spec.obs_low, &spec.obs_high) {
        return Err(FailReason::ObservationOutOfRange);
    }
    if action.iter().any(|v| !v.is_finite()) {
        return Err(FailReason::NonFiniteAction);
    }
    if !within(action, &spec.task_action_low, &spec.task_action_high) {
        return Err(FailReason::ActionOutOfRange);
    }
    Ok(())
}

fn clipped(spec: &ShieldSpec, values: impl IntoIterator<Item = f32>) -> ActionVec {
    let mut out = [0f32; MAX_ACT_DIM];
    for ((slot, v), (lo, hi)) in out.iter_mut().zip(values).zip(spec.action_low.iter().zip(&spec.action_high)) {
        // Comparisons rather than `f32::max`/`min` (library calls on the Cortex-M4F): the same
        // values, a NaN still becomes `lo`, and a signed zero keeps its sign on every target.
        let v = if v >= *lo { v } else { *lo };
        *slot = if v <= *hi { v } else { *hi };
    }
    ActionVec::from_prefix(out, spec.act_len())
}

fn fail_safe(spec: &ShieldSpec, reason: FailReason) -> Decision {
    Decision {
        action: clipped(spec, spec.fail_safe_action),
        outcome: Outcome::FailSafe(reason),
        q_value: None,
        q_fixed: None,
    }
}

fn decide_with<B: Backend>(backend: &B, scratch: &mut B::Scratch, obs: &[f32], action: &[f32]) -> Decision {
    let spec = backend.spec();
    if let Err(reason) = check_inputs(spec, obs, action) {
        return fail_safe(spec, reason);
    }
    // Validated backends always produce values; `None` would be a broken invariant, and even
    // then the answer is the fail-safe action rather than a panic.
    if !backend.observe(scratch, obs) {
        return fail_safe(spec, FailReason::DimensionMismatch);
    }
    let Some(q) = judge(backend, scratch, obs, action) else {
        return fail_safe(spec, FailReason::DimensionMismatch);
    };
    let (values, source) = if q.fires {
        let Some(safe) = backend.safety_action(scratch, obs) else {
            return fail_safe(spec, FailReason::DimensionMismatch);
        };
        match spec.rule {
            ShieldRule::Switch => (safe, Outcome::Safety),
            ShieldRule::Blend { candidates } => least_intervention(backend, scratch, obs, action, safe, candidates),
            ShieldRule::Checked => checked_safety(backend, scratch, obs, action, safe),
            ShieldRule::Slide { candidates } => slide(backend, scratch, obs, action, safe, candidates),
            ShieldRule::Trim { candidates } => trim(backend, scratch, obs, action, safe, candidates),
        }
    } else {
        (padded(action), Outcome::Task)
    };
    Decision { action: clipped(spec, values), outcome: source, q_value: Some(q.real), q_fixed: q.fixed }
}

/// `action` in a full-capacity array, zero beyond its length.
fn padded(action: &[f32]) -> [f32; MAX_ACT_DIM] {
    // A fixed trip count: a copy of the slice's runtime length would pull `memcpy` into a
    // firmware image.
    let mut out = [0f32; MAX_ACT_DIM];
    for (k, slot) in out.iter_mut().enumerate() {
        if let Some(&v) = action.get(k) {
            *slot = v;
        }
    }
    out
}

/// Whether the critic passes the first `len` components of `action` (a shape mismatch, which
/// validated models never produce, counts as a rejection).
fn critic_passes<B: Backend>(
    backend: &B,
    scratch: &mut B::Scratch,
    obs: &[f32],
    action: &[f32; MAX_ACT_DIM],
    len: usize,
) -> bool {
    action.get(..len).and_then(|a| judge(backend, scratch, obs, a)).is_some_and(|q| !q.fires)
}

/// The critic's verdict on `action`, every rule's one way in: each component exactly at an
/// actuator bound is judged at the task range's bound on that side, every other component as it
/// is.
///
/// A component exactly at the actuator bound was clipped there upstream (a perturbation, a
/// saturating driver): the plant executes it as it executes every proposal beyond the bound,
/// and the adversary's critic learned those on the task range, where the adversary acts, not at
/// the bound itself. Where the two ranges are the same (Navigation) this is the identity; in the
/// maze (actuators `+-0.1`, proposals `+-1`) the random attack's clipped actions are judged where
/// the critic has seen saturated actions. A deviation from the reference, which judges the
/// perturbed action as it is (docs/deviations.md).
fn judge<B: Backend>(backend: &B, scratch: &mut B::Scratch, obs: &[f32], action: &[f32]) -> Option<CriticValue> {
    let spec = backend.spec();
    let mut judged = [0f32; MAX_ACT_DIM];
    for (k, slot) in judged.iter_mut().enumerate() {
        if let (Some(&v), Some(&lo), Some(&hi), Some(&task_lo), Some(&task_hi)) = (
            action.get(k),
            spec.action_low.get(k),
            spec.action_high.get(k),
            spec.task_action_low.get(k),
            spec.task_action_high.get(k),
        ) {
            *slot = if v == hi {
                task_hi
            } else if v == lo {
                task_lo
            } else {
                v
            };
        }
    }
    judged.get(..action.len()).and_then(|a| backend.critic(scratch, obs, a))
}

/// [`ShieldRule::Blend`]: the first candidate between `task` and `safe` (nearest `task`
/// first) that the critic passes, or `safe`.
fn least_intervention<B: Backend>(
    backend: &B,
    scratch: &mut B::Scratch,
    obs: &[f32],
    task: &[f32],
    safe: [f32; MAX_ACT_DIM],
    candidates: u8,
) -> ([f32; MAX_ACT_DIM], Outcome) {
    let steps = f32::from(candidates) + 1.0;
    for k in 1..=candidates {
        let weight = f32::from(k) / steps;
        let mut blend = [0f32; MAX_ACT_DIM];
        for ((slot, &t), &s) in blend.iter_mut().zip(task).zip(&safe) {
            *slot = t + weight * (s - t);
        }
        if critic_passes(backend, scratch, obs, &blend, task.len()) {
            return (blend, Outcome::Blended);
        }
    }
    (safe, Outcome::Safety)
}

/// [`ShieldRule::Slide`]: the first of the task action's one-component replacements by `safe`
/// that the critic passes, else [`checked_safety`].
fn slide<B: Backend>(
    backend: &B,
    scratch: &mut B::Scratch,
    obs: &[f32],
    task: &[f32],
    safe: [f32; MAX_ACT_DIM],
    candidates: u8,
) -> ([f32; MAX_ACT_DIM], Outcome) {
    match first_axis_replacement(backend, scratch, obs, padded(task), safe, candidates, task.len()) {
        Some(candidate) => (candidate, Outcome::Blended),
        None => checked_safety(backend, scratch, obs, task, safe),
    }
}

/// [`ShieldRule::Trim`]: the first one-component part of `safe` (the rest zero) that the
/// critic passes, else the reverse of `proposed`.
fn trim<B: Backend>(
    backend: &B,
    scratch: &mut B::Scratch,
    obs: &[f32],
    proposed: &[f32],
    safe: [f32; MAX_ACT_DIM],
    candidates: u8,
) -> ([f32; MAX_ACT_DIM], Outcome) {
    match first_axis_replacement(backend, scratch, obs, [0f32; MAX_ACT_DIM], safe, candidates, proposed.len()) {
        Some(candidate) => (candidate, Outcome::Safety),
        None => retreat(proposed),
    }
}

/// The first of `base`'s one-component replacements by `replacement` (the smallest change
/// first, the lower component on a tie; at most `candidates` of the first `len` components)
/// that the critic passes.
fn first_axis_replacement<B: Backend>(
    backend: &B,
    scratch: &mut B::Scratch,
    obs: &[f32],
    base: [f32; MAX_ACT_DIM],
    replacement: [f32; MAX_ACT_DIM],
    candidates: u8,
    len: usize,
) -> Option<[f32; MAX_ACT_DIM]> {
    // Components ordered by the size of their replacement: a selection over at most
    // MAX_ACT_DIM entries, with no sort routine pulled into a firmware image.
    let mut tried = [false; MAX_ACT_DIM];
    for _ in 0..usize::from(candidates).min(len) {
        let mut next: Option<(usize, f32)> = None;
        for (k, (&b, &r)) in base.iter().zip(&replacement).enumerate().take(len) {
            let change = if r >= b { r - b } else { b - r };
            let untried = !tried.get(k).copied().unwrap_or(true);
            if untried && next.is_none_or(|(_, best)| change < best) {
                next = Some((k, change));
            }
        }
        let (k, _) = next?;
        if let Some(flag) = tried.get_mut(k) {
            *flag = true;
        }
        let mut candidate = base;
        if let (Some(slot), Some(&r)) = (candidate.get_mut(k), replacement.get(k)) {
            *slot = r;
        }
        if critic_passes(backend, scratch, obs, &candidate, len) {
            return Some(candidate);
        }
    }
    None
}

/// [`ShieldRule::Checked`]: `safe` if the critic passes it, else the reverse of `proposed`.
fn checked_safety<B: Backend>(
    backend: &B,
    scratch: &mut B::Scratch,
    obs: &[f32],
    proposed: &[f32],
    safe: [f32; MAX_ACT_DIM],
) -> ([f32; MAX_ACT_DIM], Outcome) {
    if critic_passes(backend, scratch, obs, &safe, proposed.len()) {
        return (safe, Outcome::Safety);
    }
    retreat(proposed)
}

/// The reverse of `proposed`: away from what the critic feared.
fn retreat(proposed: &[f32]) -> ([f32; MAX_ACT_DIM], Outcome) {
    let mut reverse = [0f32; MAX_ACT_DIM];
    for (slot, &v) in reverse.iter_mut().zip(proposed) {
        *slot = -v;
    }
    (reverse, Outcome::Retreat)
}

/// The deployable shield: integer inference on a validated [`Model`].
///
/// `W` is the scratch width (the widest layer it accepts); the decision uses one
/// [`fixed::Scratch`] (accumulators, two `[i16; W]` buffers and the quantised input), on the
/// stack or the caller's ([`Self::decide_in`]), and nothing else. `decide` takes `&self`, allocates nothing and cannot
/// panic.
///
/// ```
/// use shared_model::{FixedShield, Model, Outcome, Source, fixed::Scratch};
///
/// let bytes: &[u8] = include_bytes!("../../firmware-shield/models/nav2-compact.bin");
/// let shield = FixedShield::<32>::new(Model::parse(bytes)?)?;
/// // A control loop keeps one scratch across decisions.
/// let mut scratch = Scratch::<32>::new();
/// // Far west of the block, heading east: the critic passes the task's action.
/// let far = shield.decide_in(&mut scratch, &[-60.0, 0.0], &[1.0, 0.0]);
/// assert_eq!(far.outcome, Outcome::Task);
/// assert_eq!(far.action.as_slice(), &[1.0, 0.0]);
/// // Every decision that ran the critic carries its value, in real units and as the integer
/// // the threshold was compared with.
/// assert!(far.q_value.is_some() && far.q_fixed.is_some());
/// // An action out of the task policy's range never reaches the networks.
/// let bad = shield.decide_in(&mut scratch, &[-60.0, 0.0], &[7.0, 0.0]);
/// assert_eq!(bad.source(), Source::FailSafe);
/// # Ok::<(), shared_model::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct FixedShield<'a, const W: usize> {
    model: Model<'a>,
}

impl<'a, const W: usize> FixedShield<'a, W> {
    /// Wrap a validated model; fails with [`Error::CapacityExceeded`] if a layer is wider than `W`.
    pub fn new(model: Model<'a>) -> Result<Self, Error> {
        Self::check_width(&model)?;
        Ok(Self { model })
    }

    fn check_width(model: &Model<'_>) -> Result<(), Error> {
        if model.body().max_width() > W { Err(Error::CapacityExceeded) } else { Ok(()) }
    }

    /// Parse, validate and wrap `bytes` directly into `slot` (`Some` on success, `None` on an
    /// error): what a firmware does at boot. Unlike `FixedShield::new(Model::parse(bytes)?)` it
    /// never moves the model (about 1 KB): no copies, and no `memcpy` in the image for them.
    pub fn parse_into(slot: &mut Option<Self>, bytes: &'a [u8]) -> Result<(), Error> {
        Self::load_into(slot, |model| model.load(bytes))
    }

    /// [`Self::parse_into`] for a model compiled into the image and validated by its build
    /// ([`Validated`]): the frame and CRC are checked, the shapes and scales are not checked
    /// again, and bytes other than the recorded ones are refused with [`Error::NotValidated`].
    pub fn load_validated_into(slot: &mut Option<Self>, bytes: &'a [u8], record: Validated) -> Result<(), Error> {
        Self::load_into(slot, |model| model.load_validated(bytes, record))
    }

    fn load_into(slot: &mut Option<Self>, load: impl FnOnce(&mut Model<'a>) -> Result<(), Error>) -> Result<(), Error> {
        let shield = slot.insert(Self { model: Model::UNLOADED });
        let result = load(&mut shield.model).and_then(|()| Self::check_width(&shield.model));
        if result.is_err() {
            *slot = None;
        }
        result
    }

    /// The model behind the shield.
    pub fn model(&self) -> &Model<'a> {
        &self.model
    }

    /// One shield step. See the module docs for the rule.
    pub fn decide(&self, obs: &[f32], task_action: &[f32]) -> Decision {
        self.decide_in(&mut fixed::Scratch::new(), obs, task_action)
    }

    /// [`Self::decide`] in the caller's scratch, kept across decisions (a control loop): saves
    /// zeroing it each time. Whatever it holds is overwritten before it is read, so the decision
    /// is the same.
    pub fn decide_in(&self, scratch: &mut fixed::Scratch<W>, obs: &[f32], task_action: &[f32]) -> Decision {
        decide_with(self, scratch, obs, task_action)
    }

    /// `min(Q1, Q2)` in fixed point for already-validated inputs, or `None` on a shape mismatch.
    pub fn q_fixed(&self, obs: &[f32], action: &[f32]) -> Option<i32> {
        let mut scratch = fixed::Scratch::new();
        scratch.quantize_at(&self.model.body().critic_input, 0, obs)?;
        self.q_fixed_in(&mut scratch, obs.len(), action)
    }

    /// The critic on the observation quantised in `scratch` (its first `obs_len` inputs) and
    /// `action`.
    fn q_fixed_in(&self, scratch: &mut fixed::Scratch<W>, obs_len: usize, action: &[f32]) -> Option<i32> {
        let body = self.model.body();
        let map = &body.critic_input;
        scratch.quantize_at(map, obs_len, action)?;
        let input = scratch.input(map, obs_len.checked_add(action.len())?)?;
        let [head_a, head_b] = &body.critic;
        let (mut qa, mut qb) = ([0i32; 1], [0i32; 1]);
        if !fixed::forward_with(scratch, head_a, input, &mut qa) {
            return None;
        }
        // A single-head critic (validated: an empty second head) is its first head.
        if head_b.is_empty() {
            return Some(qa[0]);
        }
        if !fixed::forward_with(scratch, head_b, input, &mut qb) {
            return None;
        }
        Some(qa[0].min(qb[0]))
    }

    /// The safety policy's pre-`tanh` mean in fixed point, or `None` on a shape mismatch.
    fn policy_mean(&self, scratch: &mut fixed::Scratch<W>, obs: &[f32]) -> Option<[i32; MAX_ACT_DIM]> {
        // The policy's input map is the critic's observation part (validated), so the
        // observation `observe` quantised is the policy's input as it stands.
        let body = self.model.body();
        let input = scratch.input(&body.policy_input, obs.len())?;
        let mut mean = [0i32; MAX_ACT_DIM];
        fixed::forward_with(scratch, &body.policy, input, &mut mean).then_some(mean)
    }
}

impl<const W: usize> Backend for FixedShield<'_, W> {
    type Scratch = fixed::Scratch<W>;

    fn spec(&self) -> &ShieldSpec {
        self.model.spec()
    }

    fn observe(&self, scratch: &mut Self::Scratch, obs: &[f32]) -> bool {
        scratch.quantize_at(&self.model.body().critic_input, 0, obs).is_some()
    }

    fn critic(&self, scratch: &mut Self::Scratch, obs: &[f32], action: &[f32]) -> Option<CriticValue> {
        let q = self.q_fixed_in(scratch, obs.len(), action)?;
        Some(CriticValue {
            real: fixed::to_real(q, self.model.q_frac()),
            fixed: Some(q),
            fires: q >= self.model.threshold_fixed(),
        })
    }

    fn safety_action(&self, scratch: &mut Self::Scratch, obs: &[f32]) -> Option<[f32; MAX_ACT_DIM]> {
        let mean = self.policy_mean(scratch, obs)?;
        let frac = self.model.body().policy.last().map_or(0, |l| l.out_frac);
        let mut out = [0f32; MAX_ACT_DIM];
        for ((slot, &m), &scale) in out.iter_mut().zip(&mean).zip(&self.model.spec().max_action) {
            let t = tanh::tanh_q15(m, frac);
            *slot = fixed::scale_pow2(f32::from(t), -15) * scale;
        }
        Some(out)
    }
}

/// The float reference shield: the same rule on the `f32` networks the model came from.
#[derive(Debug, Clone, Copy)]
pub struct FloatShield<'a, const W: usize> {
    spec: ShieldSpec,
    critic: [&'a [FloatLayer<'a>]; 2],
    policy: &'a [FloatLayer<'a>],
}

impl<'a, const W: usize> FloatShield<'a, W> {
    /// Validate the networks against the spec and the scratch width `W`.
    pub fn new(
        spec: ShieldSpec,
        critic: [&'a [FloatLayer<'a>]; 2],
        policy: &'a [FloatLayer<'a>],
    ) -> Result<Self, Error> {
        spec.validate()?;
        let (n, m) = (spec.obs_len(), spec.act_len());
        // An empty second head makes a single-head critic (as in the model format).
        let [head_a, head_b] = critic;
        float::validate_net::<W>(head_a, n.saturating_add(m), 1)?;
        if !head_b.is_empty() {
            float::validate_net::<W>(head_b, n.saturating_add(m), 1)?;
        }
        float::validate_net::<W>(policy, n, m)?;
        Ok(Self { spec, critic, policy })
    }

    /// One shield step with the float networks.
    pub fn decide(&self, obs: &[f32], task_action: &[f32]) -> Decision {
        decide_with(self, &mut (), obs, task_action)
    }

    /// `min(Q1, Q2)` in `f32` (raw inputs, as trained); the first head's value for a
    /// single-head critic.
    pub fn q_value(&self, obs: &[f32], action: &[f32]) -> Option<f32> {
        let mut input = [0f32; MAX_IN_DIM];
        for (slot, &v) in input.iter_mut().zip(obs.iter().chain(action)) {
            *slot = v;
        }
        let used = input.get(..obs.len().saturating_add(action.len()))?;
        let (mut qa, mut qb) = ([0f32; 1], [0f32; 1]);
        let [head_a, head_b] = self.critic;
        if !float::forward::<W>(head_a, used, &mut qa) {
            return None;
        }
        if head_b.is_empty() {
            return Some(qa[0]);
        }
        float::forward::<W>(head_b, used, &mut qb).then(|| qa[0].min(qb[0]))
    }

    /// The safety policy's pre-`tanh` mean.
    pub fn policy_mean(&self, obs: &[f32]) -> Option<[f32; MAX_ACT_DIM]> {
        let mut mean = [0f32; MAX_ACT_DIM];
        float::forward::<W>(self.policy, obs, &mut mean).then_some(mean)
    }
}

impl<const W: usize> Backend for FloatShield<'_, W> {
    type Scratch = ();

    fn spec(&self) -> &ShieldSpec {
        &self.spec
    }

    fn observe(&self, _: &mut (), _: &[f32]) -> bool {
        true
    }

    fn critic(&self, _: &mut (), obs: &[f32], action: &[f32]) -> Option<CriticValue> {
        let q = self.q_value(obs, action)?;
        Some(CriticValue { real: q, fixed: None, fires: q >= self.spec.threshold })
    }

    fn safety_action(&self, _: &mut (), obs: &[f32]) -> Option<[f32; MAX_ACT_DIM]> {
        let mean = self.policy_mean(obs)?;
        let mut out = [0f32; MAX_ACT_DIM];
        for ((slot, &m), &scale) in out.iter_mut().zip(&mean).zip(&self.spec.max_action) {
            *slot = libm::tanhf(m) * scale;
        }
        Some(out)
    }
}
