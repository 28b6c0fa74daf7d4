//! The gait against the servo simulator (issue 5): the measured joints follow the targets, and a refused walk puts
//! no byte on the bus. Real time (the simulated servos run on the wall clock), so the walks are short.

use std::time::{Duration, Instant};

use gait::{GaitConfig, GaitError, GaitGenerator};
use hil_sim::servo::ServoParams;
use hil_sim::{SharedBus, SimBusConfig, SimTransport, link::lock};
use kinematics::{Joint, JointVector, RobotModel, default_model};
use servo_ctl::{Bus, BusConfig, Goal, ServoOps, StateFields};

fn sim() -> (Bus<SimTransport>, SharedBus) {
    let shared = hil_sim::shared_bus(
        &SimBusConfig { servos: 18, return_delay_us: Some(0), pacing: true, ..SimBusConfig::default() },
        &ServoParams::default(),
    );
    let cfg = BusConfig { return_delay: Duration::ZERO, latency: Duration::from_millis(2), ..BusConfig::default() };
    (Bus::new(SimTransport::new(shared.clone()), cfg), shared)
}

fn ids(m: &RobotModel) -> Vec<u8> {
    Joint::ALL.iter().map(|j| m.joint(*j).servo_id).collect()
}

/// One control tick: write the targets, read the joints back.
fn cycle(bus: &mut Bus<SimTransport>, m: &RobotModel, q: &JointVector) -> JointVector {
    let steps = m.angles_to_steps(q).expect("targets inside limits");
    let goals: Vec<Goal> = ids(m).iter().zip(steps).map(|(&id, s)| Goal::position(id, s as i32)).collect();
    bus.sync_write_goals(&goals).expect("sync write");
    let states = bus.sync_read_state(&ids(m), StateFields::Motion).expect("sync read");
    let mut out = JointVector::ZERO;
    for (j, (id, r)) in Joint::ALL.iter().zip(states) {
        let s = r.unwrap_or_else(|e| panic!("servo {id}: {e}"));
        out[*j] = m.steps_to_angle(*j, s.position as u16).expect("a position");
    }
    out
}

/// The host's order of events: build (and so check) the gait first, then move. Returns the tracking RMS over the walk.
fn walk_on(bus: &mut Bus<SimTransport>, m: &RobotModel, cfg: &GaitConfig) -> Result<(f64, f64, usize), GaitError> {
    let mut g = GaitGenerator::new(m, cfg)?;
    let dt = Duration::from_secs_f64(g.dt());
    let start = Instant::now();
    let mut next = Duration::ZERO;
    let pace = |next: &mut Duration| {
        let now = start.elapsed();
        if *next > now {
            std::thread::sleep(*next - now);
        }
        *next += dt;
    };
    // Slow move from wherever the servos are to the crouch.
    let from = cycle(bus, m, &JointVector::ZERO);
    let to = g.initial_posture();
    let n = 150;
    for k in 1..=n {
        let s = k as f64 / n as f64;
        let q = from.lerp(&to, s * s * (3.0 - 2.0 * s));
        pace(&mut next);
        cycle(bus, m, &q);
    }
    let (mut sq, mut count, mut worst) = (0.0, 0usize, 0.0f64);
    while let Some(t) = g.next_tick()? {
        pace(&mut next);
        let meas = cycle(bus, m, &t.q);
        for j in Joint::ALL {
            let e = meas[j] - t.q[j];
            sq += e * e;
            worst = worst.max(e.abs());
            count += 1;
        }
    }
    Ok(((sq / count as f64).sqrt(), worst, count / 18))
}

fn short_walk() -> GaitConfig {
    let mut c = GaitConfig::default();
    c.walk.steps = 3;
    c.walk.start_duration = 0.8;
    c.walk.stop_duration = 0.8;
    c
}

#[test]
fn measured_joints_follow_the_targets_in_the_simulator() {
    let m = default_model().expect("model");
    let (mut bus, _shared) = sim();
    let (rms, worst, ticks) = walk_on(&mut bus, &m, &short_walk()).expect("valid walk");
    println!("servo simulator, {ticks} walk ticks: tracking RMS {rms:.4} rad, worst {worst:.4} rad");
    assert!(rms < 0.05, "tracking RMS {rms} rad");
}

#[test]
fn invalid_parameters_are_refused_before_the_first_servo_moves() {
    let m = default_model().expect("model");
    let (mut bus, shared) = sim();
    for bad in [
        {
            let mut c = short_walk();
            c.walk.step_length = 0.19;
            c
        },
        {
            let mut c = short_walk();
            c.walk.period = 0.12;
            c
        },
        {
            let mut c = short_walk();
            c.preview.zmp_offset_y = 0.04;
            c
        },
    ] {
        lock(&shared).start_capture();
        let r = walk_on(&mut bus, &m, &bad);
        let cap = lock(&shared).take_capture();
        let e = r.expect_err("refused");
        println!("refused: {e}");
        assert!(cap.host_bytes.is_empty(), "{} bytes went out before the refusal", cap.host_bytes.len());
    }
}
