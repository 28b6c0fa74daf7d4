//! Physics in the loop (issue 6): the rapier multibody driven by the simulated servos over the bus stands in the
//! walk's crouch, its IMU reads what a resting IMU reads, and MuJoCo — with the exported MJCF and the same servo
//! gains — puts the pelvis at the same height.

use std::sync::OnceLock;

use gait::{GaitConfig, GaitGenerator};
use hil_sim::SimBusConfig;
use hil_sim::physics::{self, PhysicsConfig, PhysicsRobot, PhysicsTransport, SharedRobot};
use hil_sim::sensors::config::ImuConfig;
use kinematics::{Joint, JointVector, RobotModel, default_model};
use servo_ctl::{Bus, Goal, ServoOps, StateFields};

fn model() -> &'static RobotModel {
    static M: OnceLock<RobotModel> = OnceLock::new();
    M.get_or_init(|| default_model().expect("the shipped model loads"))
}

/// The crouch every walk starts from.
fn crouch() -> JointVector {
    let g = GaitGenerator::new(model(), &GaitConfig::default()).expect("default gait");
    g.initial_posture()
}

fn robot(cfg: &PhysicsConfig, q0: &JointVector) -> (SharedRobot, Bus<PhysicsTransport>) {
    let bus_cfg = SimBusConfig { return_delay_us: Some(0), ..SimBusConfig::default() };
    let r = PhysicsRobot::new(model(), cfg, &bus_cfg, &ImuConfig::default(), q0).expect("robot").shared();
    let bus = Bus::new(PhysicsTransport::new(r.clone()), PhysicsTransport::bus_config());
    (r, bus)
}

/// Holds `q` for `seconds` at 100 Hz over the bus (SYNC_WRITE goals, SYNC_READ state), calling `each` per tick.
fn hold(
    r: &SharedRobot,
    bus: &mut Bus<PhysicsTransport>,
    q: &JointVector,
    seconds: f64,
    mut each: impl FnMut(&PhysicsRobot),
) {
    let m = model();
    let ids: Vec<u8> = Joint::ALL.iter().map(|j| m.joint(*j).servo_id).collect();
    let steps = m.angles_to_steps(q).expect("targets inside the limits");
    let goals: Vec<Goal> = ids.iter().zip(steps).map(|(&id, s)| Goal::position(id, s as i32)).collect();
    let t0 = physics::lock(r).time_ns();
    for k in 1..=(seconds * 100.0).round() as u64 {
        bus.sync_write_goals(&goals).expect("sync write");
        for (id, s) in bus.sync_read_state(&ids, StateFields::Motion).expect("sync read") {
            s.unwrap_or_else(|e| panic!("servo {id}: {e}"));
        }
        let mut g = physics::lock(r);
        g.advance_to(t0 + k * 10_000_000);
        each(&g);
    }
}

#[test]
fn stands_ten_seconds_in_the_crouch_and_the_imu_reads_gravity() {
    let q0 = crouch();
    let (r, mut bus) = robot(&PhysicsConfig::default(), &q0);
    let z0 = physics::lock(&r).pelvis_height();
    let (mut peak_tilt, mut fell, mut zmin, mut zmax) = (0.0f64, false, f64::INFINITY, 0.0f64);
    let mut imu = Vec::new();
    hold(&r, &mut bus, &q0, 10.0, |g| {
        peak_tilt = peak_tilt.max(g.tilt());
        fell |= g.fallen();
        zmin = zmin.min(g.pelvis_height());
        zmax = zmax.max(g.pelvis_height());
    });
    let mut g = physics::lock(&r);
    imu.extend(g.take_imu());
    let (load, temp) = g.servo_extremes();
    eprintln!(
        "stand 10 s: pelvis {z0:.4} -> {:.4} m (range {zmin:.4}..{zmax:.4}), peak tilt {:.2}°, max load {load:.2}, max temp {temp:.1} °C, {} IMU samples",
        g.pelvis_height(),
        peak_tilt.to_degrees(),
        imu.len()
    );
    assert!(!fell, "fell while standing");
    assert!(peak_tilt.to_degrees() < 2.0, "tilted {}°", peak_tilt.to_degrees());
    assert!((g.pelvis_height() - z0).abs() < 0.01, "pelvis sank from {z0} to {}", g.pelvis_height());
    assert!(load > 0.02 && load < 0.9, "the knees carry the robot: max load {load}");
    assert!(temp < 70.0, "{temp} °C");
    // The servos' registers come from the physics: present positions track the true joints.
    let q_true = g.joint_angles();
    let mut worst = 0.0f64;
    for j in Joint::ALL {
        let id = model().joint(j).servo_id;
        let raw = g.bus().servo(id).expect("servo").raw_position();
        let q_reg = model().steps_to_angle(j, raw).expect("angle");
        worst = worst.max((q_reg - q_true[j]).abs());
    }
    assert!(worst < 2.0 * model().rad_per_step(), "register vs physics {worst} rad");
    // IMU at rest (after the first second): 400 Hz, specific force ≈ +g along z, rates ≈ bias.
    let n = imu.len();
    assert!((3990..=4010).contains(&n), "{n} samples in 10 s");
    let rest = &imu[400..];
    let mean = |f: &dyn Fn(&msgs::ImuSample) -> f64| rest.iter().map(f).sum::<f64>() / rest.len() as f64;
    let az = mean(&|s| s.linear_acceleration.z);
    let gx = mean(&|s| s.angular_velocity.x);
    assert!((az - 9.80665).abs() < 0.15, "accel z {az}");
    assert!(gx.abs() < 0.02, "gyro x {gx}");
}

const MUJOCO_STAND: &str = r#"
import sys, json, mujoco, numpy as np
m = mujoco.MjModel.from_xml_path(sys.argv[1])
spec = json.load(open(sys.argv[2]))
d = mujoco.MjData(m)
mujoco.mj_resetData(m, d)
d.qpos[0:3] = [0.0, 0.0, spec["z0"]]
d.qpos[3:7] = [1.0, 0.0, 0.0, 0.0]
for n, v in zip(spec["joints"], spec["q"]):
    d.qpos[m.joint(n).qposadr[0]] = v
    d.ctrl[m.actuator(n).id] = v
mujoco.mj_forward(m, d)
zs = []
for k in range(int(spec["seconds"] / m.opt.timestep)):
    mujoco.mj_step(m, d)
    zs.append(float(d.body("base").xpos[2]))
q = d.body("base").xquat
tilt = float(np.degrees(2 * np.arccos(min(1.0, np.sqrt(q[0]**2 + q[3]**2)))))
print(json.dumps({"z": zs[-1], "zmin": min(zs), "tilt_deg": tilt}))
"#;

/// MuJoCo stands the exported MJCF (position servos kp 17, kv 0.6, the same armature and friction) in the crouch for
/// 5 s; our rapier robot with the servo model does the same through the bus. The pelvis heights agree within 5 mm.
#[test]
fn mujoco_stands_at_the_same_pelvis_height() {
    let Some(py) = humanoid_tests::python_with(&["mujoco"]) else { return };
    let q0 = crouch();
    let mut cfg = PhysicsConfig::default();
    cfg.start.clearance = 0.0;
    let (r, mut bus) = robot(&cfg, &q0);
    let z0 = physics::lock(&r).pelvis_height();
    hold(&r, &mut bus, &q0, 5.0, |_| {});
    let ours = physics::lock(&r).pelvis_height();

    let dir = tempfile::tempdir().expect("tempdir");
    let xml = dir.path().join("robot.xml");
    std::fs::write(&xml, model().to_mjcf()).expect("write mjcf");
    let spec = serde_json::json!({
        "z0": z0, "seconds": 5.0,
        "joints": Joint::ALL.iter().map(|j| j.name()).collect::<Vec<_>>(),
        "q": q0.0.to_vec(),
    });
    let spec_path = dir.path().join("spec.json");
    std::fs::write(&spec_path, spec.to_string()).expect("write spec");
    let out = humanoid_tests::run_python(&py, MUJOCO_STAND, &[xml.to_str().unwrap(), spec_path.to_str().unwrap()]);
    let v: serde_json::Value = serde_json::from_str(out.trim()).expect("json");
    let theirs = v["z"].as_f64().expect("z");
    eprintln!(
        "crouch stand 5 s: start {z0:.4} m, rapier + servo model {ours:.4} m, MuJoCo {theirs:.4} m (tilt {:.2}°): Δ {:.2} mm",
        v["tilt_deg"],
        (ours - theirs) * 1e3
    );
    assert!(v["tilt_deg"].as_f64().unwrap() < 2.0, "MuJoCo's robot tilted: {v}");
    assert!((ours - theirs).abs() < 0.005, "rapier {ours} vs MuJoCo {theirs}");
}
