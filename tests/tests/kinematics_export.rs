//! URDF and MJCF export. The URDF is checked in depth by pinocchio (kinematics_pinocchio.rs); here: both documents
//! are well-formed and complete (every joint, frame, actuator; names as in robot.toml), and — where MuJoCo is
//! installed — the MJCF loads, its FK matches ours, and the robot stands on its position servos.

use kinematics::{Joint, JointVector, RobotModel};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

fn model() -> RobotModel {
    RobotModel::load(&humanoid_tests::workspace_root().join("config/robot.toml")).expect("config/robot.toml loads")
}

const STRUCTURE_SCRIPT: &str = r#"
import json, sys
import xml.etree.ElementTree as ET
urdf = ET.parse(sys.argv[1]).getroot()
mjcf = ET.parse(sys.argv[2]).getroot()
out = {
  "urdf_links": sorted(l.get("name") for l in urdf.findall("link")),
  "urdf_revolute": sorted(j.get("name") for j in urdf.findall("joint") if j.get("type") == "revolute"),
  "urdf_fixed": sorted(j.get("name") for j in urdf.findall("joint") if j.get("type") == "fixed"),
  "mjcf_bodies": sorted(b.get("name") for b in mjcf.iter("body")),
  "mjcf_hinges": sorted(j.get("name") for j in mjcf.find("worldbody").iter("joint")),
  "mjcf_sites": sorted(s.get("name") for s in mjcf.iter("site")),
  "mjcf_actuators": [a.get("joint") for a in mjcf.find("actuator")],
  "mjcf_angle": mjcf.find("compiler").get("angle"),
  "mjcf_free": [f.get("name") for f in mjcf.iter("freejoint")],
}
print(json.dumps(out))
"#;

fn strings(v: &Value) -> Vec<String> {
    v.as_array().expect("array").iter().map(|s| s.as_str().expect("string").to_string()).collect()
}

#[test]
fn urdf_and_mjcf_are_well_formed_and_complete() {
    let Some(py) = humanoid_tests::python_with(&["xml.etree.ElementTree"]) else { return };
    let m = model();
    let dir = tempfile::tempdir().expect("tempdir");
    let (u, j) = (dir.path().join("h.urdf"), dir.path().join("h.xml"));
    std::fs::write(&u, m.to_urdf()).expect("write");
    std::fs::write(&j, m.to_mjcf()).expect("write");
    let out = humanoid_tests::run_python(&py, STRUCTURE_SCRIPT, &[u.to_str().unwrap(), j.to_str().unwrap()]);
    let out: Value = serde_json::from_str(&out).expect("json");

    let mut joints: Vec<String> = Joint::ALL.iter().map(|j| j.name().to_string()).collect();
    let actuators = strings(&out["mjcf_actuators"]);
    assert_eq!(actuators, joints, "one position actuator per joint, canonical order");
    joints.sort();
    assert_eq!(strings(&out["urdf_revolute"]), joints);
    assert_eq!(strings(&out["mjcf_hinges"]), joints);
    let mut bodies: Vec<String> = m.bodies().iter().map(|b| b.name.clone()).collect();
    bodies.sort();
    assert_eq!(strings(&out["mjcf_bodies"]), bodies);
    let mut links = bodies.clone();
    links.extend(m.fixed_frames().iter().map(|f| f.name.clone()));
    links.sort();
    assert_eq!(strings(&out["urdf_links"]), links, "every body and every fixed frame is a URDF link");
    let mut sites: Vec<String> = m.fixed_frames().iter().map(|f| f.name.clone()).collect();
    sites.sort();
    assert_eq!(strings(&out["mjcf_sites"]), sites);
    assert_eq!(out["mjcf_angle"], "radian");
    assert_eq!(strings(&out["mjcf_free"]), ["root"]);
    // Fixed joints: torso plus one per fixed frame.
    assert_eq!(strings(&out["urdf_fixed"]).len(), 1 + m.fixed_frames().len());
}

const MUJOCO_SCRIPT: &str = r#"
import json, sys
import mujoco, numpy as np
m = mujoco.MjModel.from_xml_path(sys.argv[1])
spec = json.load(open(sys.argv[2]))
d = mujoco.MjData(m)
out = {"mass": float(m.body_subtreemass[m.body("base").id]), "fk": []}
for qs in spec["q"]:
    d.qpos[:] = 0
    d.qpos[3] = 1.0  # base at the origin, upright: poses come out in `base`
    for n, v in zip(spec["joints"], qs):
        d.qpos[m.joint(n).qposadr[0]] = v
    mujoco.mj_kinematics(m, d)
    row = {}
    for b in spec["bodies"]:
        row[b] = [float(x) for x in d.body(b).xpos] + [float(x) for x in d.body(b).xmat]
    for s in spec["sites"]:
        row[s] = [float(x) for x in d.site(s).xpos] + [float(x) for x in d.site(s).xmat]
    out["fk"].append(row)
# Stand for 2 s on the position servos, all targets 0, from the exported standing height.
mujoco.mj_resetData(m, d)
for _ in range(int(2.0 / m.opt.timestep)):
    mujoco.mj_step(m, d)
out["base_after"] = [float(x) for x in d.body("base").xpos]
out["base_quat_after"] = [float(x) for x in d.body("base").xquat]
print(json.dumps(out))
"#;

/// MuJoCo (a peer, pinned in tests/requirements.txt) loads our MJCF, agrees with our FK, and the robot stands.
#[test]
fn mjcf_matches_our_fk_in_mujoco_and_stands() {
    let Some(py) = humanoid_tests::python_with(&["mujoco"]) else { return };
    let m = model();
    let dir = tempfile::tempdir().expect("tempdir");
    let xml = dir.path().join("h.xml");
    std::fs::write(&xml, m.to_mjcf()).expect("write");
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let qs: Vec<JointVector> = (0..100)
        .map(|_| {
            let mut q = JointVector::ZERO;
            for j in m.joints() {
                q[j.joint] = rng.random_range(j.lower..=j.upper);
            }
            q
        })
        .collect();
    let bodies: Vec<String> = m.bodies().iter().map(|b| b.name.clone()).collect();
    let sites: Vec<String> = m.fixed_frames().iter().map(|f| f.name.clone()).collect();
    let spec = json!({
        "joints": Joint::ALL.iter().map(|j| j.name()).collect::<Vec<_>>(),
        "bodies": bodies, "sites": sites,
        "q": qs.iter().map(|q| q.0.to_vec()).collect::<Vec<_>>(),
    });
    let spec_path = dir.path().join("spec.json");
    std::fs::write(&spec_path, spec.to_string()).expect("write");
    let out = humanoid_tests::run_python(&py, MUJOCO_SCRIPT, &[xml.to_str().unwrap(), spec_path.to_str().unwrap()]);
    let out: Value = serde_json::from_str(&out).expect("json");
    assert!((out["mass"].as_f64().unwrap() - m.total_mass()).abs() < 1e-9);
    let mut worst = 0.0_f64;
    for (k, q) in qs.iter().enumerate() {
        let poses = m.fk(q);
        for id in m.frame_ids() {
            let t = m.frame_pose(&poses, id);
            let v: Vec<f64> =
                out["fk"][k][m.frame_name(id)].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
            let dp = (t.translation.vector - nalgebra::Vector3::new(v[0], v[1], v[2])).norm();
            let dr = (t.rotation.to_rotation_matrix().matrix() - nalgebra::Matrix3::from_row_slice(&v[3..12])).norm();
            worst = worst.max(dp).max(dr);
        }
    }
    println!("MuJoCo FK vs ours over 100 configs: worst {worst:.2e}");
    // MuJoCo normalises quaternions it is given in float text; 1e-9 is still far below anything physical.
    assert!(worst < 1e-9, "{worst:e}");
    let base = out["base_after"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect::<Vec<_>>();
    let quat_w = out["base_quat_after"][0].as_f64().unwrap();
    let standing = m.fk(&JointVector::ZERO);
    let sole = m.frame_pose(&standing, m.frame_id("l_foot").unwrap()).translation.z;
    println!(
        "MuJoCo stand test: base at {base:?} after 2 s (started at z = {}), tilt {:.2}°",
        -sole,
        2.0 * quat_w.min(1.0).acos().to_degrees()
    );
    assert!((base[2] + sole).abs() < 0.01, "the robot stays up on its servos");
    assert!(2.0 * quat_w.min(1.0).acos() < 0.05, "and upright");
}
