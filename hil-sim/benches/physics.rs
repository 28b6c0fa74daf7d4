//! Real-time factor of the physics robot: one simulated second of the walk's control cycle (SYNC_WRITE 18 goals,
//! SYNC_READ 18 states at 100 Hz over the paced bus, in simulated time) with the multibody stepping under the servo
//! models, holding the walk's crouch while the legs sway. Criterion reports the wall time of one simulated second:
//! real-time factor = 1 s / that time. (The gait itself costs ≈8 µs a tick, `cargo bench -p gait`; the whole walk's
//! factor is `humanoid walk --sim --physics --bench --json`.)

use criterion::{Criterion, criterion_group, criterion_main};
use hil_sim::SimBusConfig;
use hil_sim::physics::{self, PhysicsConfig, PhysicsRobot, PhysicsTransport};
use hil_sim::sensors::config::ImuConfig;
use kinematics::{Joint, JointVector};
use servo_ctl::{Bus, Goal, ServoOps, StateFields};

fn crouch(theta: f64, sway: f64) -> JointVector {
    let mut q = JointVector::ZERO;
    for (h, k, a, hr, ar) in [
        (Joint::LHipPitch, Joint::LKneePitch, Joint::LAnklePitch, Joint::LHipRoll, Joint::LAnkleRoll),
        (Joint::RHipPitch, Joint::RKneePitch, Joint::RAnklePitch, Joint::RHipRoll, Joint::RAnkleRoll),
    ] {
        q[h] = -theta;
        q[k] = 2.0 * theta;
        q[a] = -theta;
        q[hr] = sway;
        q[ar] = -sway;
    }
    q
}

fn one_second(c: &mut Criterion, name: &str, cfg: PhysicsConfig) {
    let model = kinematics::default_model().expect("model");
    let ids: Vec<u8> = Joint::ALL.iter().map(|j| model.joint(*j).servo_id).collect();
    let bus_cfg = SimBusConfig { return_delay_us: Some(0), ..SimBusConfig::default() };
    let robot =
        PhysicsRobot::new(&model, &cfg, &bus_cfg, &ImuConfig::default(), &crouch(0.4, 0.0)).expect("robot").shared();
    let mut bus = Bus::new(PhysicsTransport::new(robot.clone()), PhysicsTransport::bus_config());
    let mut tick = 0u64;
    c.bench_function(name, |b| {
        b.iter(|| {
            for _ in 0..100 {
                tick += 1;
                let sway = 0.05 * (tick as f64 * 0.01 * std::f64::consts::TAU * 1.25).sin();
                let steps = model.angles_to_steps(&crouch(0.4, sway)).expect("steps");
                let goals: Vec<Goal> = ids.iter().zip(steps).map(|(&id, s)| Goal::position(id, s as i32)).collect();
                bus.sync_write_goals(&goals).expect("write");
                let states = bus.sync_read_state(&ids, StateFields::Motion).expect("read");
                std::hint::black_box(states);
                let mut r = physics::lock(&robot);
                r.advance_to(tick * 10_000_000);
                std::hint::black_box(r.take_imu());
            }
        })
    });
}

fn bench(c: &mut Criterion) {
    // The shipped world (config/physics.toml = PhysicsConfig::default()): 2 ms, 2 solver iterations, arms and head
    // welded (16 dofs).
    one_second(c, "physics: 1 s simulated, shipped (2 ms, 2 it, arms+head welded)", PhysicsConfig::default());
    let mut cfg = PhysicsConfig::default();
    cfg.world.weld.clear();
    one_second(c, "physics: 1 s simulated, 2 ms, 2 it, all 18 joints (24 dofs)", cfg);
    // The previous session's world, for comparison.
    let mut cfg = PhysicsConfig::default();
    cfg.world.weld.clear();
    cfg.world.dt = 1e-3;
    cfg.world.solver_iterations = 4;
    one_second(c, "physics: 1 s simulated, 1 ms, 4 it, all 18 joints", cfg);
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).measurement_time(std::time::Duration::from_secs(8));
    targets = bench
}
criterion_main!(benches);
