//! URDF and MJCF generated from the model, so robot.toml stays the only description. Numbers are written in Rust's
//! shortest round-trip form: a parser reads back exactly the same f64, which is what lets pinocchio agree to 1e-9.

use std::fmt::Write;

use nalgebra::{Isometry3, UnitQuaternion, Vector3};

use crate::model::{Body, Motion, RobotModel};

/// MuJoCo position-servo gains for the STS3215 (hardware.md: kp ≈ 17 N·m/rad, kd ≈ 0.6 N·m·s/rad) and the joint
/// terms of the same fit (armature, Coulomb and viscous friction).
const MJ_KP: f64 = 17.0;
const MJ_KV: f64 = 0.6;
const MJ_ARMATURE: f64 = 0.028;
const MJ_FRICTIONLOSS: f64 = 0.052;
const MJ_DAMPING: f64 = 0.059;
/// D435i colour camera vertical field of view, degrees (MJCF takes degrees here even with angle="radian").
const MJ_CAMERA_FOVY_DEG: f64 = 42.0;

fn v3(v: &Vector3<f64>) -> String {
    format!("{} {} {}", v.x, v.y, v.z)
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// MJCF quaternion order: w x y z.
fn mj_quat(q: &UnitQuaternion<f64>) -> String {
    let c = q.coords;
    format!("{} {} {} {}", c.w, c.x, c.y, c.z)
}

impl RobotModel {
    /// The model as URDF (fixed base `base`; sensor and sole frames as massless links on fixed joints named
    /// `<frame>_joint`).
    pub fn to_urdf(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(s, "<?xml version=\"1.0\"?>");
        let _ = writeln!(s, "<!-- Generated from config/robot.toml by the kinematics crate; do not edit. -->");
        let _ = writeln!(s, "<robot name=\"{}\">", esc(self.name()));
        for b in self.bodies() {
            self.urdf_link(&mut s, b);
        }
        for f in self.fixed_frames() {
            let _ = writeln!(s, "  <link name=\"{}\"/>", esc(&f.name));
        }
        for b in self.bodies().iter().skip(1) {
            let parent = &self.bodies()[b.parent.unwrap_or(0)].name;
            let kind = if matches!(b.motion, Motion::Revolute(_)) { "revolute" } else { "fixed" };
            let _ = writeln!(s, "  <joint name=\"{}\" type=\"{kind}\">", esc(&b.joint_name));
            let _ = writeln!(s, "    <parent link=\"{}\"/>", esc(parent));
            let _ = writeln!(s, "    <child link=\"{}\"/>", esc(&b.name));
            let _ = writeln!(s, "    <origin xyz=\"{}\" rpy=\"{}\"/>", v3(&b.xyz), v3(&b.rpy));
            if let Motion::Revolute(j) = b.motion {
                let info = self.joint(j);
                let _ = writeln!(s, "    <axis xyz=\"{}\"/>", v3(&info.axis));
                let _ = writeln!(
                    s,
                    "    <limit lower=\"{}\" upper=\"{}\" effort=\"{}\" velocity=\"{}\"/>",
                    info.lower, info.upper, info.effort, info.velocity
                );
            }
            let _ = writeln!(s, "  </joint>");
        }
        for f in self.fixed_frames() {
            let _ = writeln!(s, "  <joint name=\"{}_joint\" type=\"fixed\">", esc(&f.name));
            let _ = writeln!(s, "    <parent link=\"{}\"/>", esc(&self.bodies()[f.body].name));
            let _ = writeln!(s, "    <child link=\"{}\"/>", esc(&f.name));
            let _ = writeln!(s, "    <origin xyz=\"{}\" rpy=\"{}\"/>", v3(&f.xyz), v3(&f.rpy));
            let _ = writeln!(s, "  </joint>");
        }
        let _ = writeln!(s, "</robot>");
        s
    }

    fn urdf_link(&self, s: &mut String, b: &Body) {
        let i = &b.inertial;
        let m = &i.inertia;
        let _ = writeln!(s, "  <link name=\"{}\">", esc(&b.name));
        let _ = writeln!(s, "    <inertial>");
        let _ = writeln!(s, "      <origin xyz=\"{}\" rpy=\"0 0 0\"/>", v3(&i.com));
        let _ = writeln!(s, "      <mass value=\"{}\"/>", i.mass);
        let _ = writeln!(
            s,
            "      <inertia ixx=\"{}\" ixy=\"{}\" ixz=\"{}\" iyy=\"{}\" iyz=\"{}\" izz=\"{}\"/>",
            m[(0, 0)],
            m[(0, 1)],
            m[(0, 2)],
            m[(1, 1)],
            m[(1, 2)],
            m[(2, 2)]
        );
        let _ = writeln!(s, "    </inertial>");
        if let Some(shape) = &b.shape {
            for tag in ["visual", "collision"] {
                let _ = writeln!(s, "    <{tag}>");
                let _ = writeln!(s, "      <origin xyz=\"{}\" rpy=\"0 0 0\"/>", v3(&shape.center));
                let _ = writeln!(s, "      <geometry><box size=\"{}\"/></geometry>", v3(&shape.size));
                let _ = writeln!(s, "    </{tag}>");
            }
        }
        let _ = writeln!(s, "  </link>");
    }

    /// The model as MJCF for MuJoCo: floating base on a floor, standing with the soles on it at q = 0; position
    /// actuators named after the joints; IMU gyro/accelerometer, a `camera` (MuJoCo convention: looks along −z) and
    /// sites for every fixed frame. Only robot–floor contacts (no self-collision).
    pub fn to_mjcf(&self) -> String {
        let poses = self.fk(&crate::JointVector::ZERO);
        let sole_z = ["l_foot", "r_foot"]
            .iter()
            .filter_map(|f| self.frame_id(f).ok())
            .map(|id| self.frame_pose(&poses, id).translation.z)
            .fold(0.0_f64, f64::min);
        let mut s = String::new();
        let _ = writeln!(s, "<!-- Generated from config/robot.toml by the kinematics crate; do not edit. -->");
        let _ = writeln!(s, "<mujoco model=\"{}\">", esc(self.name()));
        let _ = writeln!(s, "  <compiler angle=\"radian\" autolimits=\"true\"/>");
        let _ = writeln!(s, "  <option timestep=\"0.002\" integrator=\"implicitfast\"/>");
        let _ = writeln!(s, "  <default>");
        let _ = writeln!(
            s,
            "    <joint armature=\"{MJ_ARMATURE}\" damping=\"{MJ_DAMPING}\" frictionloss=\"{MJ_FRICTIONLOSS}\"/>"
        );
        let _ = writeln!(s, "    <geom contype=\"1\" conaffinity=\"0\" friction=\"0.8 0.02 0.001\"/>");
        let _ = writeln!(s, "    <position kp=\"{MJ_KP}\" kv=\"{MJ_KV}\"/>");
        let _ = writeln!(s, "  </default>");
        let _ = writeln!(s, "  <worldbody>");
        let _ = writeln!(s, "    <light pos=\"0 0 3\" dir=\"0 0 -1\"/>");
        let _ =
            writeln!(s, "    <geom name=\"floor\" type=\"plane\" size=\"10 10 0.1\" contype=\"0\" conaffinity=\"1\"/>");
        self.mjcf_body(&mut s, 0, &Isometry3::translation(0.0, 0.0, -sole_z), 2);
        let _ = writeln!(s, "  </worldbody>");
        let _ = writeln!(s, "  <actuator>");
        for j in self.joints() {
            let _ = writeln!(
                s,
                "    <position name=\"{0}\" joint=\"{0}\" ctrlrange=\"{1} {2}\" forcerange=\"{3} {4}\"/>",
                j.joint.name(),
                j.lower,
                j.upper,
                -j.effort,
                j.effort
            );
        }
        let _ = writeln!(s, "  </actuator>");
        if self.frame_id("imu").is_ok() {
            let _ = writeln!(s, "  <sensor>");
            let _ = writeln!(s, "    <gyro name=\"imu_gyro\" site=\"imu\"/>");
            let _ = writeln!(s, "    <accelerometer name=\"imu_accel\" site=\"imu\"/>");
            let _ = writeln!(s, "    <framequat name=\"imu_quat\" objtype=\"site\" objname=\"imu\"/>");
            let _ = writeln!(s, "  </sensor>");
        }
        let _ = writeln!(s, "</mujoco>");
        s
    }

    fn mjcf_body(&self, s: &mut String, i: usize, placement: &Isometry3<f64>, depth: usize) {
        let pad = "  ".repeat(depth);
        let b = &self.bodies()[i];
        let _ = writeln!(
            s,
            "{pad}<body name=\"{}\" pos=\"{}\" quat=\"{}\">",
            esc(&b.name),
            v3(&placement.translation.vector),
            mj_quat(&placement.rotation)
        );
        match b.motion {
            Motion::Root => {
                let _ = writeln!(s, "{pad}  <freejoint name=\"root\"/>");
            }
            Motion::Revolute(j) => {
                let info = self.joint(j);
                let _ = writeln!(
                    s,
                    "{pad}  <joint name=\"{}\" type=\"hinge\" axis=\"{}\" range=\"{} {}\" actuatorfrcrange=\"{} {}\"/>",
                    j.name(),
                    v3(&info.axis),
                    info.lower,
                    info.upper,
                    -info.effort,
                    info.effort
                );
            }
            Motion::Fixed => {}
        }
        let m = &b.inertial.inertia;
        let _ = writeln!(
            s,
            "{pad}  <inertial pos=\"{}\" mass=\"{}\" fullinertia=\"{} {} {} {} {} {}\"/>",
            v3(&b.inertial.com),
            b.inertial.mass,
            m[(0, 0)],
            m[(1, 1)],
            m[(2, 2)],
            m[(0, 1)],
            m[(0, 2)],
            m[(1, 2)]
        );
        if let Some(shape) = &b.shape {
            let _ = writeln!(
                s,
                "{pad}  <geom name=\"{}_box\" type=\"box\" size=\"{}\" pos=\"{}\"/>",
                esc(&b.name),
                v3(&(shape.size / 2.0)),
                v3(&shape.center)
            );
        }
        for f in self.fixed_frames().iter().filter(|f| f.body == i) {
            let _ = writeln!(
                s,
                "{pad}  <site name=\"{}\" pos=\"{}\" quat=\"{}\"/>",
                esc(&f.name),
                v3(&f.offset.translation.vector),
                mj_quat(&f.offset.rotation)
            );
            if f.name == "camera" {
                // MuJoCo cameras look along −z with y up; the optical frame looks along +z with y down.
                let q = f.offset.rotation * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
                let _ = writeln!(
                    s,
                    "{pad}  <camera name=\"camera\" pos=\"{}\" quat=\"{}\" fovy=\"{MJ_CAMERA_FOVY_DEG}\"/>",
                    v3(&f.offset.translation.vector),
                    mj_quat(&q)
                );
            }
        }
        for (k, child) in self.bodies().iter().enumerate().skip(i + 1) {
            if child.parent == Some(i) {
                self.mjcf_body(s, k, &child.origin, depth + 1);
            }
        }
        let _ = writeln!(s, "{pad}</body>");
    }
}
