//! The control loop on the host: statuses, counters, fail-safe paths, overruns.

use std::cell::Cell;

use firmware_shield::{
    Actuators, Clock, ControlLoop, FailCause, FailReason, Mailbox, MailboxSensors, Pacer, Reading, Sensors, Status,
};

const MODEL: &[u8] = include_bytes!("../../shared-model/tests/golden/model.bin");
const VECTORS: &str = include_str!("../../shared-model/tests/golden/vectors.txt");
const W: usize = shared_model::golden::GOLDEN_WIDTH;

/// A clock that advances by `step` ticks per read.
struct FakeClock {
    t: Cell<u32>,
    step: u32,
}

impl Clock for FakeClock {
    fn now(&self) -> u32 {
        let t = self.t.get();
        self.t.set(t.wrapping_add(self.step));
        t
    }
}

fn clock(step: u32) -> FakeClock {
    FakeClock { t: Cell::new(u32::MAX - 3), step } // starts near wrap-around on purpose
}

fn bits(s: &str) -> f32 {
    f32::from_bits(u32::from_str_radix(s, 16).unwrap())
}

#[test]
fn every_golden_vector_passes_through_the_loop_unchanged() {
    let mut ctl = ControlLoop::<W>::boot(MODEL, &[0.0, 0.0], 1000);
    assert_eq!(ctl.model_error(), None);
    let c = clock(7);
    for line in VECTORS.lines() {
        let f: Vec<&str> = line.split(' ').collect();
        let out = ctl.step(&[bits(f[0]), bits(f[1])], &[bits(f[2]), bits(f[3])], &c);
        let expected = match f[4] {
            "T" => matches!(out.status, Status::Task),
            "S" => matches!(out.status, Status::Safety),
            _ => matches!(out.status, Status::FailSafe(FailCause::Input(_))),
        };
        assert!(expected, "{line}: {:?}", out.status);
        let got: Vec<String> = out.action().iter().map(|v| format!("{:08x}", v.to_bits())).collect();
        assert_eq!(got, f[6..].to_vec(), "{line}");
        assert_eq!(out.elapsed, 7);
    }
    let n = ctl.counters();
    assert_eq!(n.ticks as usize, VECTORS.lines().count());
    assert_eq!(n.task + n.safety + n.invalid_input, n.ticks);
    assert!(n.task > 0 && n.safety > 0 && n.invalid_input > 0);
}

#[test]
fn overrun_actuates_the_fail_safe_action() {
    let mut ctl = ControlLoop::<W>::boot(MODEL, &[0.0, 0.0], 10);
    let out = ctl.step(&[-30.0, 1.0], &[0.5, 0.5], &clock(11));
    assert_eq!(out.status, Status::Overrun);
    assert_eq!(out.action(), &[0.0, 0.0]); // the model's fail-safe action
    assert_eq!(out.elapsed, 11);
    assert_eq!(ctl.counters().overrun, 1);
    let out = ctl.step(&[-30.0, 1.0], &[0.5, 0.5], &clock(10));
    assert_ne!(out.status, Status::Overrun); // exactly the budget is in time
}

#[test]
fn a_corrupt_model_leaves_a_safe_loop_that_counts() {
    let mut corrupt = MODEL.to_vec();
    corrupt[100] ^= 4;
    let mut ctl = ControlLoop::<W>::boot(&corrupt, &[0.25, -0.25], 1000);
    assert_eq!(ctl.model_error(), Some(shared_model::Error::Checksum));
    for _ in 0..3 {
        let out = ctl.step(&[-30.0, 1.0], &[0.5, 0.5], &clock(1));
        assert_eq!(out.status, Status::FailSafe(FailCause::Model(shared_model::Error::Checksum)));
        assert_eq!(out.action(), &[0.25, -0.25]);
    }
    assert_eq!(ctl.counters().model_fault, 3);
    // A model wider than the loop's scratch is refused the same way.
    let narrow = ControlLoop::<8>::boot(MODEL, &[0.0, 0.0], 1000);
    assert_eq!(narrow.model_error(), Some(shared_model::Error::CapacityExceeded));
}

#[test]
fn a_model_validated_by_the_build_loads_and_other_bytes_leave_the_loop_safe() {
    let record = shared_model::Validated::check(MODEL).unwrap();
    let mut trusted = ControlLoop::<W>::new(&[0.25, -0.25], 1000);
    trusted.load_validated(MODEL, record);
    assert_eq!(trusted.model_error(), None);
    let mut checked = ControlLoop::<W>::boot(MODEL, &[0.25, -0.25], 1000);
    for line in VECTORS.lines().take(200) {
        let f: Vec<&str> = line.split(' ').collect();
        let (obs, act) = ([bits(f[0]), bits(f[1])], [bits(f[2]), bits(f[3])]);
        let (a, b) = (trusted.step(&obs, &act, &clock(1)), checked.step(&obs, &act, &clock(1)));
        assert_eq!((a.status, a.action()), (b.status, b.action()), "{line}");
    }
    let mut corrupt = MODEL.to_vec();
    corrupt[100] ^= 4;
    let mut ctl = ControlLoop::<W>::new(&[0.25, -0.25], 1000);
    ctl.load_validated(&corrupt, record);
    assert_eq!(ctl.model_error(), Some(shared_model::Error::Checksum));
    let other = include_bytes!("../models/nav2-compact.bin");
    ctl.load_validated(other, record);
    assert_eq!(ctl.model_error(), Some(shared_model::Error::NotValidated));
    let out = ctl.step(&[-30.0, 1.0], &[0.5, 0.5], &clock(1));
    assert_eq!(out.status, Status::FailSafe(FailCause::Model(shared_model::Error::NotValidated)));
    assert_eq!(out.action(), &[0.25, -0.25]);
}

/// Readings served last first (`None`: a sensor fault); the current one is kept so that the
/// reading can borrow it.
struct Script {
    queue: Vec<Option<(Vec<f32>, Vec<f32>)>>,
    current: (Vec<f32>, Vec<f32>),
}
impl Sensors for Script {
    fn read(&mut self) -> Option<Reading<'_>> {
        self.current = self.queue.pop().flatten()?;
        Some(Reading { obs: &self.current.0, proposed: &self.current.1 })
    }
}
struct Log(Vec<Vec<f32>>);
impl Actuators for Log {
    fn write(&mut self, action: &[f32]) {
        self.0.push(action.to_vec());
    }
}

#[test]
fn ticks_read_decide_and_actuate_including_sensor_faults() {
    let mut ctl = ControlLoop::<W>::boot(MODEL, &[0.0, 0.0], 1000);
    let reading = |obs: [f32; 2], act: [f32; 2]| Some((obs.to_vec(), act.to_vec()));
    let queue = vec![reading([f32::NAN, 0.0], [0.1, 0.1]), None, reading([-30.0, 1.0], [0.5, 0.5])];
    let mut sensors = Script { queue, current: (vec![], vec![]) };
    let mut actuators = Log(Vec::new());
    let c = clock(1);
    let first = ctl.tick(&mut sensors, &mut actuators, &c);
    assert!(matches!(first.status, Status::Task | Status::Safety));
    assert_eq!(ctl.tick(&mut sensors, &mut actuators, &c).status, Status::FailSafe(FailCause::SensorFault));
    assert_eq!(
        ctl.tick(&mut sensors, &mut actuators, &c).status,
        Status::FailSafe(FailCause::Input(FailReason::NonFiniteObservation))
    );
    assert_eq!(actuators.0.len(), 3);
    assert_eq!(actuators.0[1], vec![0.0, 0.0]);
    assert_eq!(ctl.counters().sensor_fault, 1);
}

/// A pacer that reports the boundaries passed at each wait from a script, and a clock.
struct ScriptedTime {
    passed: Vec<u32>,
    clock: FakeClock,
}
impl Pacer for ScriptedTime {
    fn wait_tick(&mut self) -> u32 {
        self.passed.pop().unwrap_or(1)
    }
}
impl Clock for ScriptedTime {
    fn now(&self) -> u32 {
        self.clock.now()
    }
}

/// `run` waits before every tick, counts the boundaries a late tick slept through, stops when
/// told, and its readings come whole through a mailbox.
#[test]
fn run_paces_every_tick_and_counts_missed_periods() {
    let mut ctl = ControlLoop::<W>::boot(MODEL, &[0.0, 0.0], 1000);
    let mailbox = Mailbox::<4>::new();
    mailbox.publish_f32(&[-30.0, 1.0, 0.5, 0.5]);
    let mut sensors = MailboxSensors::<2, 4>::new(&mailbox, u32::MAX);
    let mut actuators = Log(Vec::new());
    let mut time = ScriptedTime { passed: vec![1, 3, 1, 2, 1], clock: clock(5) };
    let mut seen = 0;
    ctl.run(&mut sensors, &mut actuators, &mut time, |out| {
        assert!(matches!(out.status, Status::Task | Status::Safety), "{:?}", out.status);
        seen += 1;
        seen < 5
    });
    assert_eq!(seen, 5);
    assert_eq!(actuators.0.len(), 5);
    let n = ctl.counters();
    assert_eq!((n.ticks, n.missed_periods, n.sensor_fault), (5, 3, 0));
}
