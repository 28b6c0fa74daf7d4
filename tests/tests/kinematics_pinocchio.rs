//! The kinematics crate against an independent implementation: pinocchio loads the URDF we export and computes FK,
//! the COM and the COM Jacobian for 1000 random configurations within the joint limits. Every frame must agree to
//! 1e-9 m in position and 1e-9 rad in rotation, the COM to 1e-9 m, the COM Jacobian to 1e-9.

use std::io::Write;

use kinematics::{Joint, JointVector, RobotModel};
use nalgebra::{Matrix3, Rotation3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};

const N_CONFIGS: usize = 1000;
const TOL: f64 = 1e-9;

const PIN_SCRIPT: &str = r#"
import json, sys
import pinocchio as pin
urdf = open(sys.argv[1]).read()
spec = json.load(open(sys.argv[2]))
# Floating base at identity: every pose comes out in `base`, and the root link's mass counts in the COM.
model = pin.buildModelFromXML(urdf, pin.JointModelFreeFlyer())
data = model.createData()
for f in spec["frames"]:
    assert model.existFrame(f), f"pinocchio has no frame {f}"
for n in spec["joints"]:
    assert model.existJointName(n), f"pinocchio has no joint {n}"
jids = [model.getJointId(n) for n in spec["joints"]]
iq = [model.joints[j].idx_q for j in jids]
iv = [model.joints[j].idx_v for j in jids]
fids = [model.getFrameId(f) for f in spec["frames"]]
out = {"nq": model.nq, "mass": pin.computeTotalMass(model), "poses": [], "com": [], "jcom": []}
for qs in spec["q"]:
    q = pin.neutral(model)
    for i, v in zip(iq, qs):
        q[i] = v
    pin.forwardKinematics(model, data, q)
    pin.updateFramePlacements(model, data)
    out["poses"].append([[float(x) for x in data.oMf[f].translation] + [float(x) for x in data.oMf[f].rotation.flatten()] for f in fids])
    out["com"].append([float(x) for x in pin.centerOfMass(model, data, q)])
    J = pin.jacobianCenterOfMass(model, data, q)
    out["jcom"].append([[float(J[r, v]) for r in range(3)] for v in iv])
print(json.dumps(out))
"#;

fn model() -> RobotModel {
    RobotModel::load(&humanoid_tests::workspace_root().join("config/robot.toml")).expect("config/robot.toml loads")
}

fn random_q(m: &RobotModel, rng: &mut ChaCha8Rng) -> JointVector {
    let mut q = JointVector::ZERO;
    for j in m.joints() {
        q[j.joint] = rng.random_range(j.lower..=j.upper);
    }
    q
}

fn f(v: &Value) -> f64 {
    v.as_f64().expect("number")
}

#[test]
fn fk_com_and_com_jacobian_agree_with_pinocchio() {
    let Some(py) = humanoid_tests::python_with(&["pinocchio"]) else { return };
    let m = model();
    let dir = tempfile::tempdir().expect("tempdir");
    let urdf_path = dir.path().join("humanoid.urdf");
    std::fs::write(&urdf_path, m.to_urdf()).expect("write urdf");

    let mut rng = ChaCha8Rng::seed_from_u64(2024);
    let mut qs: Vec<JointVector> = (0..N_CONFIGS).map(|_| random_q(&m, &mut rng)).collect();
    // Include the limits' corners and zero, where sign errors show most.
    qs[0] = JointVector::ZERO;
    for j in m.joints() {
        qs[1][j.joint] = j.lower;
        qs[2][j.joint] = j.upper;
    }
    let frames: Vec<String> = m.frame_ids().map(|id| m.frame_name(id).to_string()).collect();
    let spec = json!({
        "joints": Joint::ALL.iter().map(|j| j.name()).collect::<Vec<_>>(),
        "frames": frames,
        "q": qs.iter().map(|q| q.0.to_vec()).collect::<Vec<_>>(),
    });
    let spec_path = dir.path().join("spec.json");
    std::fs::File::create(&spec_path).and_then(|mut fh| fh.write_all(spec.to_string().as_bytes())).expect("write spec");

    let out = humanoid_tests::run_python(&py, PIN_SCRIPT, &[urdf_path.to_str().unwrap(), spec_path.to_str().unwrap()]);
    let out: Value = serde_json::from_str(&out).expect("pinocchio output is JSON");
    assert_eq!(out["nq"].as_u64(), Some(7 + 18), "free-flyer + 18 revolute joints");
    assert!((f(&out["mass"]) - m.total_mass()).abs() < 1e-12, "total mass");

    let (mut worst_p, mut worst_r, mut worst_com, mut worst_jcom) = (0.0_f64, 0.0_f64, 0.0_f64, 0.0_f64);
    let mut poses = m.new_poses();
    for (k, q) in qs.iter().enumerate() {
        m.fk_into(q, &mut poses);
        let pin_poses = out["poses"][k].as_array().expect("poses");
        for (id, pp) in m.frame_ids().zip(pin_poses) {
            let t = m.frame_pose(&poses, id);
            let v: Vec<f64> = pp.as_array().expect("pose").iter().map(f).collect();
            let dp = ((t.translation.x - v[0]).powi(2)
                + (t.translation.y - v[1]).powi(2)
                + (t.translation.z - v[2]).powi(2))
            .sqrt();
            let r_pin = Rotation3::from_matrix_unchecked(Matrix3::from_row_slice(&v[3..12]));
            // Rotation error as an angle, computed without acos (which loses half the digits near 0).
            let dr = 2.0
                * ((t.rotation.to_rotation_matrix().matrix() - r_pin.matrix()).norm() / (2.0 * 2f64.sqrt()))
                    .min(1.0)
                    .asin();
            assert!(dp <= TOL, "config {k}, frame {}: position off by {dp:e} m", m.frame_name(id));
            assert!(dr <= TOL, "config {k}, frame {}: rotation off by {dr:e} rad", m.frame_name(id));
            worst_p = worst_p.max(dp);
            worst_r = worst_r.max(dr);
        }
        let (com, jcom) = m.com_jacobian_from_poses(&mut poses);
        let c: Vec<f64> = out["com"][k].as_array().expect("com").iter().map(f).collect();
        let dc = ((com.x - c[0]).powi(2) + (com.y - c[1]).powi(2) + (com.z - c[2]).powi(2)).sqrt();
        assert!(dc <= TOL, "config {k}: COM off by {dc:e} m");
        worst_com = worst_com.max(dc);
        for j in Joint::ALL {
            let col: Vec<f64> = out["jcom"][k][j.index()].as_array().expect("jcom").iter().map(f).collect();
            for r in 0..3 {
                let d = (jcom[(r, j.index())] - col[r]).abs();
                assert!(d <= TOL, "config {k}: COM Jacobian ({r}, {j}) off by {d:e}");
                worst_jcom = worst_jcom.max(d);
            }
        }
    }
    println!(
        "pinocchio agreement over {} configs × {} frames: position {worst_p:.2e} m, rotation {worst_r:.2e} rad, COM {worst_com:.2e} m, COM Jacobian {worst_jcom:.2e}",
        qs.len(),
        m.num_frames()
    );
}
