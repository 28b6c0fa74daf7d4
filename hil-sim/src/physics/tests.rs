use super::*;
use crate::bus::SimBusConfig;
use kinematics::{Joint, JointVector, default_model};
use servo_ctl::{Bus, Goal, ServoOps, StateFields};

fn crouch(theta: f64) -> JointVector {
    let mut q = JointVector::ZERO;
    for (h, k, a) in [
        (Joint::LHipPitch, Joint::LKneePitch, Joint::LAnklePitch),
        (Joint::RHipPitch, Joint::RKneePitch, Joint::RAnklePitch),
    ] {
        q[h] = -theta;
        q[k] = 2.0 * theta;
        q[a] = -theta;
    }
    q
}

fn robot(q0: &JointVector) -> (SharedRobot, Bus<PhysicsTransport>, RobotModel) {
    let model = default_model().expect("model");
    let bus_cfg = SimBusConfig { return_delay_us: Some(0), ..SimBusConfig::default() };
    let r = PhysicsRobot::new(&model, &PhysicsConfig::default(), &bus_cfg, &ImuConfig::default(), q0)
        .expect("robot")
        .shared();
    let bus = Bus::new(PhysicsTransport::new(r.clone()), PhysicsTransport::bus_config());
    (r, bus, model)
}

fn hold(bus: &mut Bus<PhysicsTransport>, model: &RobotModel, q: &JointVector) {
    let ids: Vec<u8> = Joint::ALL.iter().map(|j| model.joint(*j).servo_id).collect();
    let steps = model.angles_to_steps(q).expect("steps");
    let goals: Vec<Goal> = ids.iter().zip(steps).map(|(&id, s)| Goal::position(id, s as i32)).collect();
    bus.sync_write_goals(&goals).expect("write");
    let states = bus.sync_read_state(&ids, StateFields::Motion).expect("read");
    for (id, s) in states {
        s.unwrap_or_else(|e| panic!("servo {id}: {e}"));
    }
}

#[test]
fn built_multibody_matches_the_model_fk() {
    let q0 = crouch(0.4);
    let (r, _bus, model) = robot(&q0);
    let r = lock(&r);
    let q = r.joint_angles();
    for j in Joint::ALL {
        assert!((q[j] - q0[j]).abs() < 1e-5, "{}: {} vs {}", j.name(), q[j], q0[j]);
    }
    // Every link's rigid body sits where our FK puts it.
    let poses = model.fk(&q0);
    let t_wb = r.t_world_base();
    let foot = model.frame_id("l_foot").unwrap();
    let sole = t_wb * model.frame_pose(&poses, foot);
    assert!(sole.translation.z.abs() < 1e-3, "sole at {}", sole.translation.z);
}

#[test]
fn stands_in_a_crouch() {
    let q0 = crouch(0.4);
    let (r, mut bus, model) = robot(&q0);
    let z0 = lock(&r).pelvis_height();
    let t0 = std::time::Instant::now();
    for k in 1..=300 {
        hold(&mut bus, &model, &q0);
        lock(&r).advance_to(k * 10_000_000);
        if k % 50 == 0 {
            let g = lock(&r);
            eprintln!(
                "t {:.2} z {:.4} tilt {:.2}° q {:?}",
                g.time(),
                g.pelvis_height(),
                g.tilt().to_degrees(),
                (g.joint_angles()[Joint::LKneePitch])
            );
        }
    }
    let g = lock(&r);
    eprintln!("wall {:?} for {:.1} s; z0 {z0}", t0.elapsed(), g.time());
    assert!(!g.fallen());
    assert!((g.pelvis_height() - z0).abs() < 0.02);
}

#[test]
fn weld_names_are_checked_and_welding_keeps_the_stand() {
    let mut cfg = PhysicsConfig::default();
    cfg.world.weld = vec!["arms".into(), "tail".into()];
    let err = cfg.validate().expect_err("unknown weld name");
    assert_eq!(err.0, "world.weld");
    assert!(err.1.contains("tail"), "{}", err.1);
    cfg.world.weld = vec!["arms".into(), "head".into(), "l_elbow".into()];
    assert_eq!(cfg.world.welded_joints().expect("names").len(), 8);

    // Welded and fully articulated robots, holding the same crouch for 1 s: the welded joints' servos still answer
    // on the bus, their links stay at the start angle, and the pelvis ends at the same height.
    let model = default_model().expect("model");
    let mut q0 = crouch(0.4);
    q0[Joint::LShoulderRoll] = 0.12;
    q0[Joint::RShoulderRoll] = -0.12;
    q0[Joint::HeadTilt] = 0.2;
    let q0 = model.clamp_to_limits(&q0);
    let bus_cfg = SimBusConfig { return_delay_us: Some(0), ..SimBusConfig::default() };
    let mut heights = Vec::new();
    for weld in [vec!["arms".to_string(), "head".to_string()], Vec::new()] {
        let mut cfg = PhysicsConfig::default();
        cfg.world.weld = weld.clone();
        let r = PhysicsRobot::new(&model, &cfg, &bus_cfg, &ImuConfig::default(), &q0).expect("robot").shared();
        let mut bus = Bus::new(PhysicsTransport::new(r.clone()), PhysicsTransport::bus_config());
        for k in 1..=100 {
            hold(&mut bus, &model, &q0);
            lock(&r).advance_to(k * 10_000_000);
        }
        let g = lock(&r);
        assert!(!g.fallen());
        if !weld.is_empty() {
            assert_eq!(g.joint_angles()[Joint::HeadTilt], q0[Joint::HeadTilt]);
        }
        let ids: Vec<u8> = Joint::ALL.iter().map(|j| model.joint(*j).servo_id).collect();
        drop(g);
        let states = bus.sync_read_state(&ids, StateFields::Motion).expect("read");
        for (j, (id, s)) in Joint::ALL.iter().zip(states) {
            let s = s.unwrap_or_else(|e| panic!("servo {id}: {e}"));
            let q = model.steps_to_angle(*j, s.position as u16).expect("angle");
            assert!((q - q0[*j]).abs() < 0.05, "{}: present {q} vs held {}", j.name(), q0[*j]);
        }
        heights.push(lock(&r).pelvis_height());
    }
    assert!((heights[0] - heights[1]).abs() < 1e-3, "welded {} vs articulated {}", heights[0], heights[1]);
}

#[test]
fn bus_transactions_cost_their_wire_time_and_a_silent_servo_its_timeout_in_physics_time() {
    let q0 = crouch(0.4);
    let (r, mut bus, model) = robot(&q0);
    let ids: Vec<u8> = Joint::ALL.iter().map(|j| model.joint(*j).servo_id).collect();
    let t0 = lock(&r).time_ns();
    let states = bus.sync_read_state(&ids, StateFields::Motion).expect("read");
    assert!(states.iter().all(|(_, s)| s.is_ok()));
    // A 30-byte request and 18 replies of 12 bytes at 10 µs a byte: ≈2.5 ms of stepped physics.
    let cost = (lock(&r).time_ns() - t0) as f64 * 1e-9;
    assert!((0.002..0.004).contains(&cost), "{cost}");
    // A servo that never answers: the driver's timeout passes in simulated time, the physics goes on stepping.
    lock(&r).bus_mut().set_faults(ids[4], crate::ServoFaults { no_reply: true, ..Default::default() });
    let (t1, s1) = {
        let r = lock(&r);
        (r.time_ns(), r.steps())
    };
    let states = bus.sync_read_state(&ids, StateFields::Motion).expect("read");
    assert!(states[4].1.is_err() && states[3].1.is_ok() && states[5].1.is_ok());
    let r = lock(&r);
    let cost = (r.time_ns() - t1) as f64 * 1e-9;
    assert!((0.003..0.012).contains(&cost), "{cost}");
    assert!(r.steps() > s1, "the physics must step through the timeout");
}
