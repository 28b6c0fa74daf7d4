//! The control loop at tick level: a `Runtime` built as `humanoid run` builds it (the command-steered walker) and as
//! `humanoid walk` builds it (a fixed footstep plan), ticked against the in-process twin, with the faults its safety
//! checks exist for injected between ticks: a silent servo, an overload, a late tick, a command outside the limits.
//! The same checks guard both, because both are the same `Runtime`.

use gait::{GaitConfig, GaitGenerator, OnlineWalker, WalkCommand};
use host::runtime::clock::Clock;
use host::runtime::config::RuntimeConfig;
use host::runtime::control::{AfterTrip, GaitSource, Phase, Runtime, TickInput, TickReport};
use host::runtime::plant::{Plant, PlantKind, SimPlant};
use host::runtime::safety::Trip;
use kinematics::{Joint, RobotModel};
use servo_ctl::StatusBits;

fn model() -> RobotModel {
    kinematics::default_model().unwrap()
}

fn cfg() -> RuntimeConfig {
    let mut c = RuntimeConfig::shipped().unwrap().0;
    c.control.crouch_time_s = 0.5;
    c
}

/// `humanoid run`'s gait: the online walker, commanded forward once walking.
fn online(m: &RobotModel, c: &RuntimeConfig) -> GaitSource {
    let g = GaitConfig::default();
    GaitSource::Online(Box::new(OnlineWalker::new(m, &g, c.command).unwrap()))
}

/// `humanoid walk`'s gait: eight steps of the default plan.
fn plan(m: &RobotModel) -> GaitSource {
    let mut g = GaitConfig::default();
    g.walk.steps = 8;
    GaitSource::Plan(Box::new(GaitGenerator::new(m, &g).unwrap()))
}

fn both() -> Vec<(&'static str, GaitSource)> {
    let (m, c) = (model(), cfg());
    vec![("run", online(&m, &c)), ("walk", plan(&m))]
}

/// A runtime on the kinematic twin, started; walking (commanded forward in `run`'s case) after the crouch.
fn started(gait: GaitSource) -> (Runtime, SimPlant) {
    let (m, c) = (model(), cfg());
    let mut plant = SimPlant::new(0, 0.0, Vec::new());
    let mut rt = Runtime::new(&m, gait, &c, AfterTrip::Hold, plant.has_imu(), None);
    rt.start(&mut plant).unwrap();
    (rt, plant)
}

fn tick(rt: &mut Runtime, plant: &mut dyn Plant) -> TickReport {
    rt.tick(plant, TickInput::default()).unwrap()
}

/// Ticks until the walk is 1.5 s under way (forward command given at its start).
fn walk_a_while(rt: &mut Runtime, plant: &mut SimPlant) -> Vec<TickReport> {
    let mut reps = Vec::new();
    let mut commanded = false;
    for _ in 0..2000 {
        let mut input = TickInput::default();
        if rt.phase() == Phase::Walk && !commanded && matches!(rt.gait(), GaitSource::Online(_)) {
            input.commands.push((WalkCommand { forward_speed: 0.06, lateral_step: 0.0 }, "test"));
            commanded = true;
        }
        let r = rt.tick(plant, input).unwrap();
        let walking = r.phase == Phase::Walk && rt.walk_time(r.stamp).is_some_and(|w| w > 1.5);
        reps.push(r);
        if walking {
            return reps;
        }
    }
    panic!("never walked");
}

/// After a trip: no gait tick, and every joint moves slower than the settle speed (×1.5 smoothstep peak).
fn settles_slowly(reps: &[TickReport], dt: f64) {
    assert!(reps.iter().all(|r| r.gait.is_none()), "the gait went on after the trip");
    let sent: Vec<_> = reps.iter().filter_map(|r| r.sent).collect();
    for w in sent.windows(2) {
        for j in Joint::ALL {
            let v = (w[1][j] - w[0][j]).abs() / dt;
            assert!(v <= 0.5 * 1.5 + 1e-6, "{} moved at {v:.3} rad/s after the trip", j.name());
        }
    }
}

#[test]
fn a_silent_servo_trips_both_at_its_second_missed_reply() {
    for (who, gait) in both() {
        let (mut rt, mut plant) = started(gait);
        walk_a_while(&mut rt, &mut plant);
        hil_sim::link::lock(plant.sim_bus())
            .set_faults(5, hil_sim::ServoFaults { no_reply: true, ..Default::default() });
        let first = tick(&mut rt, &mut plant);
        assert!(rt.trip().is_none(), "{who}: one missed reply is tolerated (max_missed_replies = 2)");
        assert!(!first.measured_all && first.gait.is_some());
        let second = tick(&mut rt, &mut plant);
        match rt.trip() {
            Some(Trip::NoReply { id: 5, missed: 2, .. }) => {}
            other => panic!("{who}: {other:?}"),
        }
        assert_eq!(second.phase, Phase::Faulted, "{who}");
        assert!(second.events.iter().any(|e| e.kind == "safety_trip"), "{who}: {:?}", second.events);
        let after: Vec<TickReport> = (0..150).map(|_| tick(&mut rt, &mut plant)).collect();
        settles_slowly(&after, rt.dt());
        assert_eq!(rt.phase(), Phase::Faulted, "{who}: held until told to stop");
    }
}

#[test]
fn an_overload_trips_both_at_once() {
    for (who, gait) in both() {
        let (mut rt, mut plant) = started(gait);
        walk_a_while(&mut rt, &mut plant);
        hil_sim::link::lock(plant.sim_bus()).force_error_bits(3, StatusBits::OVERLOAD);
        tick(&mut rt, &mut plant);
        match rt.trip() {
            Some(Trip::ServoError { id: 3, bits, .. }) => {
                assert!(bits.to_uppercase().contains("OVERLOAD"), "{who}: {bits}")
            }
            other => panic!("{who}: {other:?}"),
        }
        let after: Vec<TickReport> = (0..100).map(|_| tick(&mut rt, &mut plant)).collect();
        settles_slowly(&after, rt.dt());
    }
}

/// A plant whose clock jumps 60 ms inside one chosen tick (a loop stalled by the OS, a blocking call).
struct Stalling {
    inner: SimPlant,
    stall_at: Option<f64>,
}

impl Plant for Stalling {
    fn kind(&self) -> PlantKind {
        self.inner.kind()
    }
    fn clock(&self) -> &dyn Clock {
        self.inner.clock()
    }
    fn bus(&mut self) -> &mut dyn servo_ctl::ServoBus {
        self.inner.bus()
    }
    fn before_tick(&mut self, t: f64, walk_t: Option<f64>) -> Vec<String> {
        if let (Some(at), Some(w)) = (self.stall_at, walk_t)
            && w >= at
        {
            self.stall_at = None;
            let now = self.inner.sim_clock().now();
            self.inner.sim_clock().advance_to(now.add_secs(0.06));
            return vec!["stalled 60 ms".into()];
        }
        self.inner.before_tick(t, walk_t)
    }
}

#[test]
fn a_late_tick_trips_the_watchdog_in_both() {
    for (who, gait) in both() {
        let (m, c) = (model(), cfg());
        let mut plant = Stalling { inner: SimPlant::new(0, 0.0, Vec::new()), stall_at: Some(1.0) };
        let mut rt = Runtime::new(&m, gait, &c, AfterTrip::Hold, false, None);
        rt.start(&mut plant).unwrap();
        let mut late = None;
        for _ in 0..1000 {
            let r = tick(&mut rt, &mut plant);
            if rt.trip().is_some() {
                late = Some(r);
                break;
            }
        }
        let r = late.unwrap_or_else(|| panic!("{who}: the stall never tripped"));
        match rt.trip() {
            Some(Trip::Watchdog { late_ms, overruns: 1 }) => assert!(*late_ms > 50.0, "{who}: {late_ms}"),
            other => panic!("{who}: {other:?}"),
        }
        assert!(r.late_ns > 50_000_000, "{who}: {}", r.late_ns);
        // The slots it overran are skipped, not burst through: the next tick is one slot after the late one.
        let next = tick(&mut rt, &mut plant);
        assert!(next.late_ns <= 0, "{who}: the tick after a stall is on time again ({} ns)", next.late_ns);
        let after: Vec<TickReport> = (0..100).map(|_| tick(&mut rt, &mut plant)).collect();
        settles_slowly(&after, rt.dt());
    }
}

#[test]
fn a_command_outside_the_limits_is_refused_and_moves_nothing() {
    let (m, c) = (model(), cfg());
    // run: the online walker refuses a command past [command] with the reason and keeps walking as it was.
    let (mut rt, mut plant) = started(online(&m, &c));
    walk_a_while(&mut rt, &mut plant);
    let before = rt.counters().clone();
    let too_fast = WalkCommand { forward_speed: 0.3, lateral_step: 0.0 };
    let r = rt.tick(&mut plant, TickInput { commands: vec![(too_fast, "test")], ..TickInput::default() }).unwrap();
    let e = r.events.iter().find(|e| e.kind == "command_refused").expect("refused");
    assert!(e.detail.contains("forward_speed = 0.3") && e.detail.contains("max_forward_speed"), "{}", e.detail);
    assert_eq!(rt.counters().commands_refused, before.commands_refused + 1);
    assert!(rt.trip().is_none() && r.phase == Phase::Walk);
    let nan = WalkCommand { forward_speed: f64::NAN, lateral_step: 0.0 };
    let r = rt.tick(&mut plant, TickInput { commands: vec![(nan, "test")], ..TickInput::default() }).unwrap();
    assert!(
        r.events.iter().any(|e| e.kind == "command_refused" && e.detail.contains("not a finite")),
        "{:?}",
        r.events
    );
    if let GaitSource::Online(w) = rt.gait() {
        assert_eq!(w.command().forward_speed, 0.06, "the command in force is unchanged");
    }
    // walk: a fixed plan takes no commands at all; the plan goes on.
    let (mut rt, mut plant) = started(plan(&m));
    walk_a_while(&mut rt, &mut plant);
    let cmd = WalkCommand { forward_speed: 0.05, lateral_step: 0.0 };
    let r = rt.tick(&mut plant, TickInput { commands: vec![(cmd, "test")], ..TickInput::default() }).unwrap();
    assert!(r.events.iter().any(|e| e.kind == "command_refused" && e.detail.contains("fixed footstep plan")));
    assert!(r.gait.is_some() && rt.trip().is_none());
    // Before the crouch is reached nothing is taken either.
    let (mut rt, mut plant) = started(online(&m, &c));
    let r = rt.tick(&mut plant, TickInput { commands: vec![(cmd, "test")], ..TickInput::default() }).unwrap();
    assert!(r.events.iter().any(|e| e.kind == "command_refused" && e.detail.contains("ramp")), "{:?}", r.events);
}

#[test]
fn every_target_written_is_inside_the_joint_limits_and_the_servo_speed() {
    for (who, gait) in both() {
        let (mut rt, mut plant) = started(gait);
        let m = model();
        let reps = walk_a_while(&mut rt, &mut plant);
        let sent: Vec<_> = reps.iter().filter_map(|r| r.sent).collect();
        for q in &sent {
            for j in Joint::ALL {
                assert!(m.joint(j).within_limits(q[j]), "{who}: {} = {}", j.name(), q[j]);
            }
        }
        for w in sent.windows(2) {
            for j in Joint::ALL {
                assert!((w[1][j] - w[0][j]).abs() <= 5.2 * rt.dt() + 1e-9, "{who}: {} too fast", j.name());
            }
        }
    }
}

#[test]
fn a_plan_ends_in_the_settle_and_a_stop_waits_for_double_support() {
    let m = model();
    let (mut rt, mut plant) = started(plan(&m));
    let mut n = 0;
    while !tick(&mut rt, &mut plant).done {
        n += 1;
        assert!(n < 5000, "the plan never ended");
    }
    assert_eq!(rt.stopped_by(), Some(host::runtime::control::StopReason::PlanEnd));
    assert!(rt.trip().is_none());
    assert_eq!(rt.final_phase(), "double");

    // A stop mid-plan: gait ticks go on until a double-support tick, then only the settle.
    let (mut rt, mut plant) = started(plan(&m));
    walk_a_while(&mut rt, &mut plant);
    let stop = TickInput { stop: Some(host::runtime::control::StopReason::Signal), ..TickInput::default() };
    let mut reps = vec![rt.tick(&mut plant, stop).unwrap()];
    while !reps.last().unwrap().done {
        reps.push(tick(&mut rt, &mut plant));
    }
    let last_gait = reps.iter().rposition(|r| r.gait.is_some()).unwrap();
    assert_eq!(reps[last_gait].gait.as_ref().unwrap().support, gait::Support::Double);
    assert_eq!(rt.final_phase(), "double");
}
