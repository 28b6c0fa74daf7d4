//! The validated robot model: a tree of bodies joined by revolute and fixed joints, named frames on them, and the
//! chains (legs, head) folded out of the tree at load. Whole-body FK, COM and Jacobians live here.

use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Matrix3x2, Matrix6, Matrix6x2, Point3, SMatrix, Unit, Vector3};

use crate::chain::{Chain, then_rotate};
use crate::config;
use crate::error::{KinematicsError, ModelError};
use crate::ik::LegGeometry;
use crate::joints::{Joint, JointVector, NUM_JOINTS, Side};

/// Mass properties of a link, in the link frame; `inertia` is about the COM.
#[derive(Debug, Clone, PartialEq)]
pub struct Inertial {
    pub mass: f64,
    pub com: Vector3<f64>,
    pub inertia: Matrix3<f64>,
}

/// A box-shaped collision/visual geometry, axis-aligned in the link frame.
#[derive(Debug, Clone, PartialEq)]
pub struct BoxShape {
    pub size: Vector3<f64>,
    pub center: Vector3<f64>,
}

/// How a body moves relative to its parent.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Motion {
    /// The root, `base`.
    Root,
    /// Rigidly attached (e.g. `torso` on `base`).
    Fixed,
    /// Rotates about the joint's axis by the joint's angle.
    Revolute(Joint),
}

/// A link of the tree, with its parent joint.
#[derive(Debug, Clone)]
pub struct Body {
    pub name: String,
    /// Index of the parent body; `None` for `base`.
    pub parent: Option<usize>,
    /// Name of the joint from the parent (empty for `base`).
    pub joint_name: String,
    /// `T_parent_joint` at q = 0 (URDF joint origin).
    pub origin: Isometry3<f64>,
    /// The origin as written in robot.toml (kept for exact export).
    pub xyz: Vector3<f64>,
    pub rpy: Vector3<f64>,
    pub motion: Motion,
    pub inertial: Inertial,
    pub shape: Option<BoxShape>,
    /// Bit k set when joint k moves this body.
    pub(crate) support: u32,
}

/// A massless frame rigidly attached to a body (sensor mounts, soles, hands).
#[derive(Debug, Clone)]
pub struct FixedFrame {
    pub name: String,
    pub body: usize,
    pub offset: Isometry3<f64>,
    pub xyz: Vector3<f64>,
    pub rpy: Vector3<f64>,
}

/// An actuated joint: geometry, limits and its servo.
#[derive(Debug, Clone)]
pub struct JointInfo {
    pub joint: Joint,
    /// The body this joint moves (its child link).
    pub body: usize,
    /// Unit axis in the joint frame.
    pub axis: Unit<Vector3<f64>>,
    pub lower: f64,
    pub upper: f64,
    pub servo_id: u8,
    /// +1 or -1: servo steps grow with the joint angle, or against it.
    pub sign: f64,
    /// Servo position (steps) at q = 0.
    pub zero_offset: i32,
    /// N·m.
    pub effort: f64,
    /// rad/s.
    pub velocity: f64,
}

impl JointInfo {
    /// True when `q` lies within the limits (inclusive).
    pub fn within_limits(&self, q: f64) -> bool {
        q >= self.lower && q <= self.upper
    }
}

/// Index of a named frame: a body (link) or a fixed frame. Get one with [`RobotModel::frame_id`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FrameId(pub(crate) usize);

/// Poses of every body in the `base` frame (`T_base_body`), from one FK pass. Allocate once with
/// [`RobotModel::new_poses`] and refill with [`RobotModel::fk_into`]: no allocation per tick.
#[derive(Debug, Clone)]
pub struct LinkPoses {
    pub(crate) bodies: Vec<Isometry3<f64>>,
    /// Scratch for the COM Jacobian: mass-weighted COM sums of each subtree.
    pub(crate) weighted: Vec<Vector3<f64>>,
}

impl LinkPoses {
    /// `T_base_body` of body `i` (index into [`RobotModel::bodies`]).
    pub fn body(&self, i: usize) -> &Isometry3<f64> {
        &self.bodies[i]
    }
}

/// How the camera–LiDAR extrinsic moves with the two head joints `(pan, tilt)`:
/// `R_cl(q + δq) ≈ R_cl(q) · Exp(d_rotation · δq)` (right perturbation, rotation vector in the LiDAR frame) and
/// `t_cl(q + δq) ≈ t_cl(q) + d_translation · δq` (in the camera frame), where `T_camera_lidar = (R_cl, t_cl)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExtrinsicJacobian {
    pub d_rotation: Matrix3x2<f64>,
    pub d_translation: Matrix3x2<f64>,
}

impl ExtrinsicJacobian {
    /// `[d_rotation; d_translation]` as one 6×2 matrix.
    pub fn as_matrix(&self) -> Matrix6x2<f64> {
        let mut m = Matrix6x2::zeros();
        m.fixed_view_mut::<3, 2>(0, 0).copy_from(&self.d_rotation);
        m.fixed_view_mut::<3, 2>(3, 0).copy_from(&self.d_translation);
        m
    }

    /// Propagates a head-joint covariance (2×2, rad²) to the extrinsic `[δθ; δt]` (6×6): `J Σ Jᵀ`.
    pub fn covariance(&self, sigma_q: &nalgebra::Matrix2<f64>) -> Matrix6<f64> {
        let j = self.as_matrix();
        j * sigma_q * j.transpose()
    }
}

/// The robot model loaded from `robot.toml`. Cheap to share (`&RobotModel` everywhere); immutable after load.
#[derive(Debug, Clone)]
pub struct RobotModel {
    name: String,
    steps_per_turn: u32,
    bodies: Vec<Body>,
    fixed_frames: Vec<FixedFrame>,
    joints: [JointInfo; NUM_JOINTS],
    total_mass: f64,
    subtree_mass: Vec<f64>,
    pub(crate) legs: [Chain<5>; 2],
    pub(crate) leg_geometry: [Result<LegGeometry, String>; 2],
    head: Chain<2>,
    t_base_lidar: Isometry3<f64>,
    t_base_imu: Isometry3<f64>,
    t_head_camera: Isometry3<f64>,
}

/// Folds the path `base → … → (body, offset)` into a chain, checking it crosses exactly the `expected` joints.
fn extract_chain<const N: usize>(
    bodies: &[Body],
    joints: &[JointInfo; NUM_JOINTS],
    body: usize,
    offset: Isometry3<f64>,
    expected: [Joint; N],
) -> Result<Chain<N>, String> {
    let mut path = Vec::new();
    let mut b = Some(body);
    while let Some(i) = b {
        path.push(i);
        b = bodies[i].parent;
    }
    path.reverse();
    let mut acc = Isometry3::identity();
    let mut pre = [Isometry3::identity(); N];
    let mut axes = [Vector3::x_axis(); N];
    let mut found = Vec::new();
    for &i in &path[1..] {
        acc *= bodies[i].origin;
        if let Motion::Revolute(j) = bodies[i].motion {
            if found.len() < N {
                pre[found.len()] = acc;
                axes[found.len()] = joints[j.index()].axis;
            }
            found.push(j);
            acc = Isometry3::identity();
        }
    }
    if found != expected {
        let names = |v: &[Joint]| v.iter().map(|j| j.name()).collect::<Vec<_>>().join(", ");
        return Err(format!("path from base crosses joints [{}], expected [{}]", names(&found), names(&expected)));
    }
    Ok(Chain { pre, axes, joints: expected, tip: acc * offset })
}

impl RobotModel {
    /// Loads and validates a model file.
    pub fn load(path: &Path) -> Result<RobotModel, ModelError> {
        let s = std::fs::read_to_string(path).map_err(|source| ModelError::Io { path: path.to_path_buf(), source })?;
        config::parse(&s, path)
    }

    /// Parses and validates a model from TOML text (errors call it `<toml>`).
    pub fn from_toml_str(s: &str) -> Result<RobotModel, ModelError> {
        config::parse(s, Path::new("<toml>"))
    }

    /// [`RobotModel::from_toml_str`] whose errors name `source` (the file or built-in config the text came from).
    pub fn from_toml_named(s: &str, source: &Path) -> Result<RobotModel, ModelError> {
        config::parse(s, source)
    }

    pub(crate) fn assemble(
        name: String,
        steps_per_turn: u32,
        bodies: Vec<Body>,
        fixed_frames: Vec<FixedFrame>,
        joints: [JointInfo; NUM_JOINTS],
    ) -> Result<RobotModel, ModelError> {
        let mut subtree_mass: Vec<f64> = bodies.iter().map(|b| b.inertial.mass).collect();
        for i in (1..bodies.len()).rev() {
            let p = bodies[i].parent.expect("non-root has a parent");
            subtree_mass[p] += subtree_mass[i];
        }
        let total_mass = subtree_mass[0];

        let locate = |name: &str| -> Option<(usize, Isometry3<f64>)> {
            if let Some(i) = bodies.iter().position(|b| b.name == name) {
                return Some((i, Isometry3::identity()));
            }
            fixed_frames.iter().find(|f| f.name == name).map(|f| (f.body, f.offset))
        };
        let frame = |name: &str| {
            locate(name).ok_or_else(|| ModelError::MissingFrame { key: format!("frame.{name}"), name: name.into() })
        };
        let structure = |key: String| move |reason: String| ModelError::Structure { key, reason };

        let mut legs = Vec::new();
        let mut leg_geometry = Vec::new();
        for side in Side::BOTH {
            let (b, off) = frame(side.foot_frame())?;
            let chain = extract_chain(&bodies, &joints, b, off, Joint::leg(side))
                .map_err(structure(format!("frame.{}", side.foot_frame())))?;
            // Thigh and shank: the knee and ankle must sit away from the previous joint, or IK is singular.
            for (k, joint) in [(2, Joint::leg(side)[2]), (3, Joint::leg(side)[3])] {
                let len = chain.pre[k].translation.vector.norm();
                if len <= 0.0 {
                    return Err(ModelError::NonPositive { key: format!("joint.{}.xyz", joint.name()), value: len });
                }
            }
            leg_geometry.push(LegGeometry::from_chain(&chain));
            legs.push(chain);
        }
        let legs: [Chain<5>; 2] = [legs[0].clone(), legs[1].clone()];
        let leg_geometry: [Result<LegGeometry, String>; 2] = [leg_geometry[0].clone(), leg_geometry[1].clone()];

        let (hb, hoff) = frame("head")?;
        let head = extract_chain(&bodies, &joints, hb, hoff, [Joint::HeadPan, Joint::HeadTilt])
            .map_err(structure("link.head".into()))?;
        let rigid = |name: &str| -> Result<Isometry3<f64>, ModelError> {
            let (b, off) = frame(name)?;
            extract_chain::<0>(&bodies, &joints, b, off, []).map(|c| c.tip).map_err(|r| ModelError::Structure {
                key: format!("frame.{name}"),
                reason: format!("must be rigidly attached to base: {r}"),
            })
        };
        let t_base_lidar = rigid("lidar")?;
        let t_base_imu = rigid("imu")?;
        let (cb, coff) = frame("camera")?;
        let cam = extract_chain(&bodies, &joints, cb, coff, [Joint::HeadPan, Joint::HeadTilt]).map_err(|r| {
            ModelError::Structure { key: "frame.camera".into(), reason: format!("must ride on the head: {r}") }
        })?;
        // Camera and head share the two joints; what differs is fixed, and is the camera in the head frame.
        let t_head_camera = head.tip.inverse() * cam.tip;
        if (head.pre[0].translation.vector - cam.pre[0].translation.vector).norm() > 1e-12
            || (head.pre[1].translation.vector - cam.pre[1].translation.vector).norm() > 1e-12
        {
            return Err(ModelError::Structure { key: "frame.camera".into(), reason: "must ride on the head".into() });
        }

        Ok(RobotModel {
            name,
            steps_per_turn,
            bodies,
            fixed_frames,
            joints,
            total_mass,
            subtree_mass,
            legs,
            leg_geometry,
            head,
            t_base_lidar,
            t_base_imu,
            t_head_camera,
        })
    }

    // ------------------------------------------------------------------ structure

    /// The robot's name (`robot.name`).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Servo steps a turn (4096 for the STS3215).
    pub fn steps_per_turn(&self) -> u32 {
        self.steps_per_turn
    }

    /// The 18 joint names in canonical order (servo ids 1..=18 in the shipped model).
    pub fn joint_names(&self) -> Vec<&str> {
        Joint::ALL.iter().map(|j| j.name()).collect()
    }

    /// Geometry, limits and servo of one joint.
    pub fn joint(&self, j: Joint) -> &JointInfo {
        &self.joints[j.index()]
    }

    /// All joints in canonical order.
    pub fn joints(&self) -> &[JointInfo; NUM_JOINTS] {
        &self.joints
    }

    /// Bodies in topological order (`bodies()[0]` is `base`).
    pub fn bodies(&self) -> &[Body] {
        &self.bodies
    }

    /// Massless frames (sensors, soles, hands).
    pub fn fixed_frames(&self) -> &[FixedFrame] {
        &self.fixed_frames
    }

    /// Total mass, kg.
    pub fn total_mass(&self) -> f64 {
        self.total_mass
    }

    /// Clamps every joint of `q` into its limits.
    pub fn clamp_to_limits(&self, q: &JointVector) -> JointVector {
        let mut out = *q;
        for j in &self.joints {
            out[j.joint] = q[j.joint].clamp(j.lower, j.upper);
        }
        out
    }

    /// The first joint of `q` outside its limits, as an error.
    pub fn check_limits(&self, q: &JointVector) -> Result<(), KinematicsError> {
        for j in &self.joints {
            let v = q[j.joint];
            if !v.is_finite() {
                return Err(KinematicsError::NotFinite { what: j.joint.name().into(), value: v });
            }
            if !j.within_limits(v) {
                return Err(KinematicsError::JointLimit {
                    joint: j.joint.name(),
                    value: v,
                    lower: j.lower,
                    upper: j.upper,
                });
            }
        }
        Ok(())
    }

    // ------------------------------------------------------------------ frames

    /// Number of named frames (bodies and fixed frames).
    pub fn num_frames(&self) -> usize {
        self.bodies.len() + self.fixed_frames.len()
    }

    /// The frame called `name` (a link or a fixed frame).
    pub fn frame_id(&self, name: &str) -> Result<FrameId, KinematicsError> {
        if let Some(i) = self.bodies.iter().position(|b| b.name == name) {
            return Ok(FrameId(i));
        }
        self.fixed_frames
            .iter()
            .position(|f| f.name == name)
            .map(|i| FrameId(self.bodies.len() + i))
            .ok_or_else(|| KinematicsError::UnknownFrame { name: name.into() })
    }

    /// Every frame id, bodies first.
    pub fn frame_ids(&self) -> impl Iterator<Item = FrameId> + '_ {
        (0..self.num_frames()).map(FrameId)
    }

    /// The frame's name.
    pub fn frame_name(&self, id: FrameId) -> &str {
        match self.bodies.get(id.0) {
            Some(b) => &b.name,
            None => &self.fixed_frames[id.0 - self.bodies.len()].name,
        }
    }

    /// The body a frame is attached to, and the frame in that body.
    fn frame_parts(&self, id: FrameId) -> (usize, Option<&Isometry3<f64>>) {
        match self.bodies.get(id.0) {
            Some(_) => (id.0, None),
            None => {
                let f = &self.fixed_frames[id.0 - self.bodies.len()];
                (f.body, Some(&f.offset))
            }
        }
    }

    // ------------------------------------------------------------------ whole-body FK

    /// A pose buffer sized for this model.
    pub fn new_poses(&self) -> LinkPoses {
        LinkPoses {
            bodies: vec![Isometry3::identity(); self.bodies.len()],
            weighted: vec![Vector3::zeros(); self.bodies.len()],
        }
    }

    /// Whole-body FK into `out` (`T_base_body` for every body). No allocation when `out` came from
    /// [`RobotModel::new_poses`].
    pub fn fk_into(&self, q: &JointVector, out: &mut LinkPoses) {
        if out.bodies.len() != self.bodies.len() {
            *out = self.new_poses();
        }
        out.bodies[0] = Isometry3::identity();
        for (i, b) in self.bodies.iter().enumerate().skip(1) {
            let p = b.parent.unwrap_or(0);
            let parent = out.bodies[p];
            out.bodies[i] = match b.motion {
                Motion::Revolute(j) => then_rotate(&(parent * b.origin), &self.joints[j.index()].axis, q[j]),
                Motion::Fixed | Motion::Root => parent * b.origin,
            };
        }
    }

    /// Whole-body FK (allocates the result; use [`RobotModel::fk_into`] in loops).
    pub fn fk(&self, q: &JointVector) -> LinkPoses {
        let mut p = self.new_poses();
        self.fk_into(q, &mut p);
        p
    }

    /// `T_base_frame` from a finished FK pass.
    pub fn frame_pose(&self, poses: &LinkPoses, id: FrameId) -> Isometry3<f64> {
        match self.frame_parts(id) {
            (b, None) => poses.bodies[b],
            (b, Some(off)) => poses.bodies[b] * off,
        }
    }

    /// `T_base_frame` for one frame, walking only its own path to the root.
    pub fn t_base_frame(&self, q: &JointVector, id: FrameId) -> Isometry3<f64> {
        let (mut b, off) = self.frame_parts(id);
        let mut t = off.copied().unwrap_or_else(Isometry3::identity);
        while let Some(p) = self.bodies[b].parent {
            let body = &self.bodies[b];
            let local = match body.motion {
                Motion::Revolute(j) => then_rotate(&body.origin, &self.joints[j.index()].axis, q[j]),
                _ => body.origin,
            };
            t = local * t;
            b = p;
        }
        t
    }

    /// `T_a_b = T_base_a⁻¹ · T_base_b` from a finished FK pass.
    pub fn relative_pose(&self, poses: &LinkPoses, a: FrameId, b: FrameId) -> Isometry3<f64> {
        self.frame_pose(poses, a).inverse() * self.frame_pose(poses, b)
    }

    /// Geometric Jacobian of a frame's origin, 6×18, in the `base` frame: rows 0..3 linear, 3..6 angular velocity.
    pub fn frame_jacobian(&self, poses: &LinkPoses, id: FrameId) -> SMatrix<f64, 6, NUM_JOINTS> {
        let (b, _) = self.frame_parts(id);
        let p = self.frame_pose(poses, id).translation.vector;
        let mut jac = SMatrix::<f64, 6, NUM_JOINTS>::zeros();
        let support = self.bodies[b].support;
        for j in &self.joints {
            if support & (1 << j.joint.index()) == 0 {
                continue;
            }
            let t = &poses.bodies[j.body];
            let w = t.rotation * j.axis.into_inner();
            let v = w.cross(&(p - t.translation.vector));
            let c = j.joint.index();
            jac.fixed_view_mut::<3, 1>(0, c).copy_from(&v);
            jac.fixed_view_mut::<3, 1>(3, c).copy_from(&w);
        }
        jac
    }

    // ------------------------------------------------------------------ centre of mass

    /// Whole-body COM in `base` from a finished FK pass (the paper's Eq. 29 sums, in 3-D).
    pub fn com_from_poses(&self, poses: &LinkPoses) -> Vector3<f64> {
        let mut s = Vector3::zeros();
        for (b, t) in self.bodies.iter().zip(&poses.bodies) {
            s += b.inertial.mass * (t * Point3::from(b.inertial.com)).coords;
        }
        s / self.total_mass
    }

    /// Whole-body COM in `base`.
    pub fn com(&self, q: &JointVector) -> Vector3<f64> {
        let mut p = self.new_poses();
        self.fk_into(q, &mut p);
        self.com_from_poses(&p)
    }

    /// COM and its Jacobian `∂com/∂q` (3×18, in `base`) from a finished FK pass. Uses `poses` as scratch; no
    /// allocation. O(bodies): each joint's column is `axis × (Σ_subtree m·c − M_subtree·o) / M`.
    pub fn com_jacobian_from_poses(&self, poses: &mut LinkPoses) -> (Vector3<f64>, SMatrix<f64, 3, NUM_JOINTS>) {
        for (i, b) in self.bodies.iter().enumerate() {
            poses.weighted[i] = b.inertial.mass * (poses.bodies[i] * Point3::from(b.inertial.com)).coords;
        }
        for i in (1..self.bodies.len()).rev() {
            let p = self.bodies[i].parent.unwrap_or(0);
            let w = poses.weighted[i];
            poses.weighted[p] += w;
        }
        let mut jac = SMatrix::<f64, 3, NUM_JOINTS>::zeros();
        for j in &self.joints {
            let t = &poses.bodies[j.body];
            let w = t.rotation * j.axis.into_inner();
            let arm = poses.weighted[j.body] - self.subtree_mass[j.body] * t.translation.vector;
            jac.fixed_view_mut::<3, 1>(0, j.joint.index()).copy_from(&(w.cross(&arm) / self.total_mass));
        }
        (poses.weighted[0] / self.total_mass, jac)
    }

    /// COM and its Jacobian (3×18) in `base`.
    pub fn com_jacobian(&self, q: &JointVector) -> (Vector3<f64>, SMatrix<f64, 3, NUM_JOINTS>) {
        let mut p = self.new_poses();
        self.fk_into(q, &mut p);
        self.com_jacobian_from_poses(&mut p)
    }

    /// Whole-body COM in a foot's sole frame (x, y: the COM's ground projection relative to the support foot, the
    /// static ZMP of Eq. 29; z: COM height above the sole).
    pub fn com_in_foot(&self, support: Side, q: &JointVector) -> Vector3<f64> {
        (self.t_foot_base(support, q) * Point3::from(self.com(q))).coords
    }

    // ------------------------------------------------------------------ legs (Eq. 26-27)

    /// `T_base_foot` (sole frame) from the leg's five angles, hip to ankle.
    #[inline]
    pub fn leg_fk(&self, side: Side, angles: &[f64; 5]) -> Isometry3<f64> {
        self.legs[side.index()].eval(angles)
    }

    /// Geometric Jacobian of the sole frame w.r.t. the leg's five angles, in `base` (rows: linear, angular).
    pub fn leg_jacobian(&self, side: Side, angles: &[f64; 5]) -> (Isometry3<f64>, SMatrix<f64, 6, 5>) {
        let (t, cols) = self.legs[side.index()].jacobian(angles);
        let mut m = SMatrix::<f64, 6, 5>::zeros();
        for (k, c) in cols.iter().enumerate() {
            for (r, v) in c.iter().enumerate() {
                m[(r, k)] = *v;
            }
        }
        (t, m)
    }

    /// `T_base_foot` of one side from a full joint vector.
    pub fn t_base_foot(&self, side: Side, q: &JointVector) -> Isometry3<f64> {
        self.leg_fk(side, &q.leg(side))
    }

    /// `T_foot_base`: the pelvis seen from a (support) foot — the paper's Eq. 26, `T_6^0`.
    pub fn t_foot_base(&self, support: Side, q: &JointVector) -> Isometry3<f64> {
        self.t_base_foot(support, q).inverse()
    }

    /// `T_support_swing`: the swing foot seen from the support foot, Eq. 26 composed with Eq. 27.
    pub fn t_support_swing(&self, support: Side, q: &JointVector) -> Isometry3<f64> {
        self.t_foot_base(support, q) * self.t_base_foot(support.other(), q)
    }

    // ------------------------------------------------------------------ head and sensors

    /// `T_base_lidar` (fixed: the LiDAR is on the chest).
    pub fn t_base_lidar(&self) -> Isometry3<f64> {
        self.t_base_lidar
    }

    /// `T_base_imu` (fixed).
    pub fn t_base_imu(&self) -> Isometry3<f64> {
        self.t_base_imu
    }

    /// `T_head_camera`: the camera optical frame in the head frame (fixed; the head is after pan and tilt).
    pub fn t_head_camera(&self) -> Isometry3<f64> {
        self.t_head_camera
    }

    /// Replaces the camera bracket with a calibrated one (the robot's calibration file, an online update): every
    /// head-chain transform after this uses it.
    pub fn set_t_head_camera(&mut self, t_head_camera: Isometry3<f64>) {
        self.t_head_camera = t_head_camera;
    }

    /// `T_base_head(q_pan, q_tilt)`.
    #[inline]
    pub fn t_base_head(&self, q_pan: f64, q_tilt: f64) -> Isometry3<f64> {
        self.head.eval(&[q_pan, q_tilt])
    }

    /// `T_base_camera(q_pan, q_tilt) = T_base_head · T_head_camera`.
    #[inline]
    pub fn t_base_camera(&self, q_pan: f64, q_tilt: f64) -> Isometry3<f64> {
        self.t_base_head(q_pan, q_tilt) * self.t_head_camera
    }

    /// `T_camera_lidar(q) = T_head_camera⁻¹ · T_base_head(q)⁻¹ · T_base_lidar`: the extrinsic that follows the head.
    #[inline]
    pub fn t_camera_lidar(&self, q_pan: f64, q_tilt: f64) -> Isometry3<f64> {
        self.t_base_camera(q_pan, q_tilt).inverse() * self.t_base_lidar
    }

    /// `T_camera_lidar(q)` and its Jacobian w.r.t. `(q_pan, q_tilt)`; see [`ExtrinsicJacobian`] for the convention.
    pub fn camera_lidar_jacobian(&self, q_pan: f64, q_tilt: f64) -> (Isometry3<f64>, ExtrinsicJacobian) {
        let (t_base_head, lines) = self.head.eval_axes(&[q_pan, q_tilt]);
        let t_cl = (t_base_head * self.t_head_camera).inverse() * self.t_base_lidar;
        let t_lb = self.t_base_lidar.inverse();
        let mut d_rotation = Matrix3x2::zeros();
        let mut d_translation = Matrix3x2::zeros();
        for (k, line) in lines.iter().enumerate() {
            // Turning the head by +δ about a line fixed in base moves the LiDAR, seen from the camera, by −δ about
            // the same line; as a right (body) twist in the LiDAR frame: ω = −a_l, v = −(o_l × a_l).
            let a = t_lb.rotation * line.axis;
            let o = (t_lb * line.point).coords;
            let w = -a;
            let v = -o.cross(&a);
            d_rotation.set_column(k, &w);
            d_translation.set_column(k, &(t_cl.rotation * v));
        }
        (t_cl, ExtrinsicJacobian { d_rotation, d_translation })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::default_model;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_q(m: &RobotModel, rng: &mut ChaCha8Rng) -> JointVector {
        let mut q = JointVector::ZERO;
        for j in m.joints() {
            q[j.joint] = rng.random_range(j.lower..=j.upper);
        }
        q
    }

    fn close(a: &Isometry3<f64>, b: &Isometry3<f64>, tol: f64) -> bool {
        (a.translation.vector - b.translation.vector).norm() < tol
            && crate::ik::rotation_distance(&a.rotation.to_rotation_matrix(), &b.rotation.to_rotation_matrix()) < tol
    }

    #[test]
    fn zero_pose_matches_the_drawing() {
        let m = default_model().unwrap();
        let p = m.fk(&JointVector::ZERO);
        let at = |n: &str| m.frame_pose(&p, m.frame_id(n).unwrap()).translation.vector;
        assert!((at("l_foot") - Vector3::new(0.0, 0.04, -0.243)).norm() < 1e-15);
        assert!((at("r_foot") - Vector3::new(0.0, -0.04, -0.243)).norm() < 1e-15);
        assert!((at("lidar") - Vector3::new(0.06, 0.0, 0.085)).norm() < 1e-15);
        // Optical frame: z forward, x right, y down.
        let r = m.t_base_camera(0.0, 0.0).rotation;
        assert!((r * Vector3::z() - Vector3::x()).norm() < 1e-15);
        assert!((r * Vector3::x() + Vector3::y()).norm() < 1e-15);
        assert!((r * Vector3::y() + Vector3::z()).norm() < 1e-15);
        // About 45 cm tall: sole to the top of the head box.
        let head_top = m.t_base_head(0.0, 0.0).translation.z + 0.045;
        assert!((0.40..0.50).contains(&(head_top - at("l_foot").z)));
    }

    #[test]
    fn single_frame_fk_and_leg_chains_agree_with_whole_body_fk() {
        let m = default_model().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut poses = m.new_poses();
        for _ in 0..200 {
            let q = random_q(&m, &mut rng);
            m.fk_into(&q, &mut poses);
            for id in m.frame_ids() {
                assert!(close(&m.t_base_frame(&q, id), &m.frame_pose(&poses, id), 1e-14), "{}", m.frame_name(id));
            }
            for side in Side::BOTH {
                let foot = m.frame_pose(&poses, m.frame_id(side.foot_frame()).unwrap());
                assert!(close(&m.t_base_foot(side, &q), &foot, 1e-14));
                // Eq. 26-27: support foot -> pelvis -> swing foot.
                let swing = m.frame_pose(&poses, m.frame_id(side.other().foot_frame()).unwrap());
                assert!(close(&m.t_support_swing(side, &q), &(foot.inverse() * swing), 1e-14));
            }
            let (pan, tilt) = (q[Joint::HeadPan], q[Joint::HeadTilt]);
            let head = m.frame_pose(&poses, m.frame_id("head").unwrap());
            let cam = m.frame_pose(&poses, m.frame_id("camera").unwrap());
            let lidar = m.frame_pose(&poses, m.frame_id("lidar").unwrap());
            assert!(close(&m.t_base_head(pan, tilt), &head, 1e-14));
            assert!(close(&m.t_base_camera(pan, tilt), &cam, 1e-14));
            assert!(close(&m.t_camera_lidar(pan, tilt), &(cam.inverse() * lidar), 1e-14));
            let formula = m.t_head_camera().inverse() * m.t_base_head(pan, tilt).inverse() * m.t_base_lidar();
            assert!(close(&m.t_camera_lidar(pan, tilt), &formula, 1e-14));
        }
    }

    #[test]
    fn head_pan_and_tilt_turn_the_camera_the_right_way() {
        let m = default_model().unwrap();
        let fwd = |pan, tilt| m.t_base_camera(pan, tilt).rotation * Vector3::z();
        // Pan +90° about +z: looking left.
        assert!((fwd(std::f64::consts::FRAC_PI_2, 0.0) - Vector3::y()).norm() < 1e-15);
        // Tilt > 0 about +y: looking down.
        assert!(fwd(0.0, 0.5).z < -0.4);
        // The LiDAR seen from the camera at rest: forward (camera +z) and below (camera +y) the camera.
        let p = m.t_camera_lidar(0.0, 0.0).translation.vector;
        assert!(p.z > 0.0 && p.y > 0.0, "{p:?}");
    }

    #[test]
    fn com_jacobian_matches_finite_differences() {
        let m = default_model().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let h = 1e-6;
        for _ in 0..50 {
            let q = random_q(&m, &mut rng);
            let (com, jac) = m.com_jacobian(&q);
            assert!((com - m.com(&q)).norm() < 1e-15);
            for j in Joint::ALL {
                let (mut a, mut b) = (q, q);
                a[j] += h;
                b[j] -= h;
                let fd = (m.com(&a) - m.com(&b)) / (2.0 * h);
                let col = jac.column(j.index());
                assert!((fd - col).norm() < 1e-9, "{j}: fd {fd:?} vs {col:?}");
            }
        }
    }

    #[test]
    fn frame_jacobian_matches_finite_differences() {
        let m = default_model().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let h = 1e-6;
        for name in ["l_foot", "r_hand", "camera"] {
            let id = m.frame_id(name).unwrap();
            let q = random_q(&m, &mut rng);
            let jac = m.frame_jacobian(&m.fk(&q), id);
            for j in Joint::ALL {
                let (mut a, mut b) = (q, q);
                a[j] += h;
                b[j] -= h;
                let (ta, tb) = (m.t_base_frame(&a, id), m.t_base_frame(&b, id));
                let v = (ta.translation.vector - tb.translation.vector) / (2.0 * h);
                let w = (ta.rotation * tb.rotation.inverse()).scaled_axis() / (2.0 * h);
                let c = jac.column(j.index());
                assert!((v - c.fixed_rows::<3>(0)).norm() < 1e-9, "{name}/{j} linear");
                assert!((w - c.fixed_rows::<3>(3)).norm() < 1e-9, "{name}/{j} angular");
            }
        }
    }

    #[test]
    fn extrinsic_jacobian_matches_finite_differences() {
        let m = default_model().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let h = 1e-6;
        let (pan_info, tilt_info) = (m.joint(Joint::HeadPan).clone(), m.joint(Joint::HeadTilt).clone());
        for _ in 0..100 {
            let pan = rng.random_range(pan_info.lower..pan_info.upper);
            let tilt = rng.random_range(tilt_info.lower..tilt_info.upper);
            let (t, jac) = m.camera_lidar_jacobian(pan, tilt);
            assert!(close(&t, &m.t_camera_lidar(pan, tilt), 1e-15));
            for k in 0..2 {
                let d = if k == 0 { (h, 0.0) } else { (0.0, h) };
                let tp = m.t_camera_lidar(pan + d.0, tilt + d.1);
                let tm = m.t_camera_lidar(pan - d.0, tilt - d.1);
                // Right perturbation of the rotation; additive translation.
                let w = (tm.rotation.inverse() * tp.rotation).scaled_axis() / (2.0 * h);
                let v = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
                assert!(
                    (w - jac.d_rotation.column(k)).norm() < 1e-9,
                    "rot col {k}: {w:?} vs {:?}",
                    jac.d_rotation.column(k)
                );
                assert!((v - jac.d_translation.column(k)).norm() < 1e-9, "trans col {k}");
            }
            // Covariance propagation is J Σ Jᵀ.
            let cov = jac.covariance(&nalgebra::Matrix2::identity());
            assert!((cov - jac.as_matrix() * jac.as_matrix().transpose()).norm() < 1e-15);
        }
        // Sanity of the rotation part: pan turns about base z, so in the LiDAR frame (aligned with base) the
        // LiDAR turns by −δ about z as seen from the camera.
        let (_, jac) = m.camera_lidar_jacobian(0.0, 0.0);
        assert!((jac.d_rotation.column(0) - (-Vector3::z())).norm() < 1e-15);
    }

    #[test]
    fn com_in_the_support_foot_frame() {
        let m = default_model().unwrap();
        let q = JointVector::ZERO;
        let c = m.com(&q);
        let in_left = m.com_in_foot(Side::Left, &q);
        assert!((in_left - (c - Vector3::new(0.0, 0.04, -0.243))).norm() < 1e-15);
        // Standing straight the COM is above the midpoint of the feet, ~26 cm up.
        assert!((in_left.y + 0.04).abs() < 1e-3 && (0.2..0.3).contains(&in_left.z), "{in_left:?}");
        // Leaning the left leg's hip roll moves the pelvis, and the COM, in the foot frame.
        let mut q2 = q;
        q2[Joint::LHipRoll] = 0.1;
        q2[Joint::LAnkleRoll] = -0.1;
        assert!(m.com_in_foot(Side::Left, &q2).y < in_left.y - 0.01);
    }

    #[test]
    fn limits_are_checked_and_clamped() {
        let m = default_model().unwrap();
        let mut q = JointVector::ZERO;
        assert!(m.check_limits(&q).is_ok());
        q[Joint::LKneePitch] = -0.2;
        assert!(matches!(m.check_limits(&q), Err(KinematicsError::JointLimit { joint: "l_knee_pitch", .. })));
        assert_eq!(m.clamp_to_limits(&q)[Joint::LKneePitch], 0.0);
        q[Joint::LKneePitch] = f64::NAN;
        assert!(matches!(m.check_limits(&q), Err(KinematicsError::NotFinite { .. })));
        assert!(matches!(m.frame_id("l_sole"), Err(KinematicsError::UnknownFrame { .. })));
    }
}
