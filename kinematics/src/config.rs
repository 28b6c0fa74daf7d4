//! The `robot.toml` schema and its validation. Everything from outside passes through here, once, at load: the rest
//! of the crate works on a model that is known to be well formed.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Translation3, Unit, UnitQuaternion, Vector3};
use serde::Deserialize;

use crate::error::ModelError;
use crate::joints::{Joint, NUM_JOINTS};
use crate::model::{Body, BoxShape, FixedFrame, Inertial, JointInfo, Motion, RobotModel};

/// Frames every consumer relies on.
pub const REQUIRED_FRAMES: [&str; 8] = ["base", "torso", "head", "camera", "lidar", "imu", "l_foot", "r_foot"];

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawModel {
    robot: RawRobot,
    servo: RawServo,
    link: BTreeMap<String, RawLink>,
    joint: BTreeMap<String, RawJoint>,
    #[serde(default)]
    frame: BTreeMap<String, RawFrame>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRobot {
    name: String,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawServo {
    steps_per_turn: i64,
    effort: f64,
    velocity: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawLink {
    mass: f64,
    com: [f64; 3],
    inertia: [f64; 6],
    #[serde(default, rename = "box")]
    shape: Option<RawBox>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBox {
    size: [f64; 3],
    #[serde(default)]
    xyz: [f64; 3],
}

#[derive(Debug, Default, Deserialize, PartialEq, Eq, Clone, Copy)]
#[serde(rename_all = "lowercase")]
enum RawJointType {
    #[default]
    Revolute,
    Fixed,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawJoint {
    #[serde(default, rename = "type")]
    kind: RawJointType,
    parent: String,
    child: String,
    #[serde(default)]
    xyz: [f64; 3],
    #[serde(default)]
    rpy: [f64; 3],
    axis: Option<[f64; 3]>,
    lower: Option<f64>,
    upper: Option<f64>,
    servo_id: Option<i64>,
    sign: Option<i64>,
    zero_offset: Option<i64>,
    effort: Option<f64>,
    velocity: Option<f64>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawFrame {
    parent: String,
    #[serde(default)]
    xyz: [f64; 3],
    #[serde(default)]
    rpy: [f64; 3],
}

fn finite(key: &str, v: f64) -> Result<f64, ModelError> {
    if v.is_finite() { Ok(v) } else { Err(ModelError::NotFinite { key: key.to_string(), value: v }) }
}

fn finite3(key: &str, v: [f64; 3]) -> Result<Vector3<f64>, ModelError> {
    for x in v {
        finite(key, x)?;
    }
    Ok(Vector3::from(v))
}

fn positive(key: &str, v: f64) -> Result<f64, ModelError> {
    finite(key, v)?;
    if v > 0.0 { Ok(v) } else { Err(ModelError::NonPositive { key: key.to_string(), value: v }) }
}

fn missing(key: String) -> ModelError {
    ModelError::Invalid { key, value: "(missing)".into(), reason: "required for a revolute joint".into() }
}

/// URDF placement: translation `xyz`, rotation `Rz(yaw)·Ry(pitch)·Rx(roll)`.
pub(crate) fn placement(xyz: Vector3<f64>, rpy: Vector3<f64>) -> Isometry3<f64> {
    Isometry3::from_parts(Translation3::from(xyz), UnitQuaternion::from_euler_angles(rpy.x, rpy.y, rpy.z))
}

/// Checks a rotational inertia about the COM: symmetric positive definite and physically consistent
/// (each principal moment at most the sum of the other two), as simulators require.
fn inertia_matrix(key: &str, i: [f64; 6]) -> Result<Matrix3<f64>, ModelError> {
    for x in i {
        finite(key, x)?;
    }
    let [ixx, iyy, izz, ixy, ixz, iyz] = i;
    let m = Matrix3::new(ixx, ixy, ixz, ixy, iyy, iyz, ixz, iyz, izz);
    let invalid = |reason: String| ModelError::Invalid { key: key.to_string(), value: format!("{i:?}"), reason };
    for (name, d) in [("ixx", ixx), ("iyy", iyy), ("izz", izz)] {
        if d <= 0.0 {
            return Err(ModelError::NonPositive { key: format!("{key}.{name}"), value: d });
        }
    }
    let eig = m.symmetric_eigenvalues();
    let (a, b, c) = (eig[0], eig[1], eig[2]);
    if a.min(b).min(c) <= 0.0 {
        return Err(invalid("inertia is not positive definite".into()));
    }
    let tol = 1e-12 * (a + b + c);
    if a > b + c + tol || b > a + c + tol || c > a + b + tol {
        return Err(invalid("principal moments violate the triangle inequality".into()));
    }
    Ok(m)
}

/// Parses and validates `robot.toml` text; `source` (the file, or what the caller calls the text) names it in errors.
pub(crate) fn parse(s: &str, source: &Path) -> Result<RobotModel, ModelError> {
    let raw: RawModel = from_toml(s).map_err(|message| ModelError::Parse { path: source.into(), message })?;
    build(raw)
}

/// Deserializes TOML text; a failure reads "key `a.b`: <what serde says> (line L, column C)", an unknown field named
/// with the table it is in as the key.
fn from_toml<'de, T: Deserialize<'de>>(text: &'de str) -> Result<T, String> {
    let at = |e: &toml::de::Error| match e.span().and_then(|s| text.get(..s.start)) {
        Some(before) => {
            let column = before.chars().rev().take_while(|&c| c != '\n').count() + 1;
            format!(" (line {}, column {column})", before.matches('\n').count() + 1)
        }
        None => String::new(),
    };
    let de = toml::Deserializer::parse(text).map_err(|e| format!("{}{}", e.message(), at(&e)))?;
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let e = e.into_inner();
        let unknown = e.message().strip_prefix("unknown field `").and_then(|m| m.split('`').next());
        let key = match unknown.and_then(|field| path.strip_suffix(field)) {
            Some(table) if table.is_empty() || table.ends_with('.') => table.trim_end_matches('.'),
            _ => path.as_str(),
        };
        let key = if key.is_empty() || key == "." { String::new() } else { format!("key `{key}`: ") };
        format!("{key}{}{}", e.message(), at(&e))
    })
}

fn build(raw: RawModel) -> Result<RobotModel, ModelError> {
    if raw.robot.name.trim().is_empty() {
        return Err(ModelError::Invalid {
            key: "robot.name".into(),
            value: "\"\"".into(),
            reason: "must not be empty".into(),
        });
    }
    if raw.servo.steps_per_turn <= 0 {
        return Err(ModelError::NonPositive {
            key: "servo.steps_per_turn".into(),
            value: raw.servo.steps_per_turn as f64,
        });
    }
    if raw.servo.steps_per_turn > 1 << 16 {
        return Err(ModelError::Invalid {
            key: "servo.steps_per_turn".into(),
            value: raw.servo.steps_per_turn.to_string(),
            reason: "must fit a 16-bit position register".into(),
        });
    }
    let steps_per_turn = raw.servo.steps_per_turn as u32;
    let default_effort = positive("servo.effort", raw.servo.effort)?;
    let default_velocity = positive("servo.velocity", raw.servo.velocity)?;

    // Links.
    if !raw.link.contains_key("base") {
        return Err(ModelError::MissingFrame { key: "link.base".into(), name: "base".into() });
    }
    let mut inertials: HashMap<&str, (Inertial, Option<BoxShape>)> = HashMap::new();
    for (name, l) in &raw.link {
        let k = format!("link.{name}");
        let mass = positive(&format!("{k}.mass"), l.mass)?;
        let com = finite3(&format!("{k}.com"), l.com)?;
        let inertia = inertia_matrix(&format!("{k}.inertia"), l.inertia)?;
        let shape = match &l.shape {
            None => None,
            Some(b) => {
                let mut size = [0.0; 3];
                for (i, s) in b.size.iter().enumerate() {
                    size[i] = positive(&format!("{k}.box.size[{i}]"), *s)?;
                }
                Some(BoxShape { size: Vector3::from(size), center: finite3(&format!("{k}.box.xyz"), b.xyz)? })
            }
        };
        inertials.insert(name.as_str(), (Inertial { mass, com, inertia }, shape));
    }

    // Joints: every link but the root has exactly one parent joint.
    let mut parent_joint: HashMap<&str, &str> = HashMap::new();
    let mut joint_infos: [Option<JointInfo>; NUM_JOINTS] = Default::default();
    let mut servo_ids: HashMap<i64, &str> = HashMap::new();
    for (name, j) in &raw.joint {
        let k = format!("joint.{name}");
        if j.kind == RawJointType::Revolute && Joint::from_name(name).is_none() {
            return Err(ModelError::UnknownJoint { key: k, name: name.clone() });
        }
        for (field, link) in [("parent", &j.parent), ("child", &j.child)] {
            if !raw.link.contains_key(link) {
                return Err(ModelError::UnknownLink { key: format!("{k}.{field}"), name: link.clone() });
            }
        }
        if j.child == "base" {
            return Err(ModelError::Structure {
                key: format!("{k}.child"),
                reason: "`base` is the root link and cannot be a child".into(),
            });
        }
        if let Some(other) = parent_joint.insert(j.child.as_str(), name.as_str()) {
            return Err(ModelError::Structure {
                key: format!("{k}.child"),
                reason: format!("link `{}` already has parent joint `{other}`", j.child),
            });
        }
        finite3(&format!("{k}.xyz"), j.xyz)?;
        finite3(&format!("{k}.rpy"), j.rpy)?;
        match j.kind {
            RawJointType::Fixed => {
                let extra = [
                    ("axis", j.axis.is_some()),
                    ("lower", j.lower.is_some()),
                    ("upper", j.upper.is_some()),
                    ("servo_id", j.servo_id.is_some()),
                    ("sign", j.sign.is_some()),
                    ("zero_offset", j.zero_offset.is_some()),
                    ("effort", j.effort.is_some()),
                    ("velocity", j.velocity.is_some()),
                ];
                if let Some((field, _)) = extra.iter().find(|(_, present)| *present) {
                    return Err(ModelError::Invalid {
                        key: format!("{k}.{field}"),
                        value: "(set)".into(),
                        reason: "a fixed joint has no axis, limits or servo".into(),
                    });
                }
            }
            RawJointType::Revolute => {
                let joint = Joint::from_name(name)
                    .ok_or_else(|| ModelError::UnknownJoint { key: k.clone(), name: name.clone() })?;
                let axis_raw = finite3(&format!("{k}.axis"), j.axis.ok_or_else(|| missing(format!("{k}.axis")))?)?;
                let axis = Unit::try_new(axis_raw, 1e-9).ok_or_else(|| ModelError::Invalid {
                    key: format!("{k}.axis"),
                    value: format!("{:?}", j.axis.unwrap_or_default()),
                    reason: "axis must be a non-zero vector".into(),
                })?;
                let lower = finite(&format!("{k}.lower"), j.lower.ok_or_else(|| missing(format!("{k}.lower")))?)?;
                let upper = finite(&format!("{k}.upper"), j.upper.ok_or_else(|| missing(format!("{k}.upper")))?)?;
                if lower >= upper {
                    return Err(ModelError::ReversedLimits { key: k.clone(), lower, upper });
                }
                if lower > 0.0 || upper < 0.0 {
                    return Err(ModelError::ZeroOutsideLimits { key: k.clone(), lower, upper });
                }
                let id = j.servo_id.ok_or_else(|| missing(format!("{k}.servo_id")))?;
                if !(0..=252).contains(&id) {
                    return Err(ModelError::Invalid {
                        key: format!("{k}.servo_id"),
                        value: id.to_string(),
                        reason: "servo ids are 0..=252 (0xFE is broadcast)".into(),
                    });
                }
                if let Some(other) = servo_ids.insert(id, name.as_str()) {
                    return Err(ModelError::DuplicateServoId {
                        key: format!("{k}.servo_id"),
                        id,
                        other: other.to_string(),
                    });
                }
                let sign = j.sign.ok_or_else(|| missing(format!("{k}.sign")))?;
                if sign != 1 && sign != -1 {
                    return Err(ModelError::Invalid {
                        key: format!("{k}.sign"),
                        value: sign.to_string(),
                        reason: "must be 1 or -1".into(),
                    });
                }
                let zero = j.zero_offset.ok_or_else(|| missing(format!("{k}.zero_offset")))?;
                if !(0..steps_per_turn as i64).contains(&zero) {
                    return Err(ModelError::Invalid {
                        key: format!("{k}.zero_offset"),
                        value: zero.to_string(),
                        reason: format!("must be a servo position 0..{steps_per_turn}"),
                    });
                }
                // The whole joint range must be expressible on the servo without wrapping through 0/4095.
                let per_rad = steps_per_turn as f64 / std::f64::consts::TAU;
                for (field, lim) in [("lower", lower), ("upper", upper)] {
                    let s = zero as f64 + sign as f64 * lim * per_rad;
                    if s.round() < 0.0 || s.round() > (steps_per_turn - 1) as f64 {
                        return Err(ModelError::Invalid {
                            key: format!("{k}.{field}"),
                            value: lim.to_string(),
                            reason: format!(
                                "maps to servo step {s:.0}, outside 0..{steps_per_turn} (zero_offset {zero}, sign {sign})"
                            ),
                        });
                    }
                }
                let effort = positive(&format!("{k}.effort"), j.effort.unwrap_or(default_effort))?;
                let velocity = positive(&format!("{k}.velocity"), j.velocity.unwrap_or(default_velocity))?;
                joint_infos[joint.index()] = Some(JointInfo {
                    joint,
                    body: usize::MAX, // set once bodies are ordered
                    axis,
                    lower,
                    upper,
                    servo_id: id as u8,
                    sign: sign as f64,
                    zero_offset: zero as i32,
                    effort,
                    velocity,
                });
            }
        }
    }
    for j in Joint::ALL {
        if joint_infos[j.index()].is_none() {
            return Err(ModelError::MissingJoint { key: format!("joint.{}", j.name()), name: j.name().into() });
        }
    }

    // Bodies in topological order (parents first), from the root `base`; any link not reached is disconnected.
    let mut children: HashMap<&str, Vec<&str>> = HashMap::new();
    for (name, j) in &raw.joint {
        children.entry(j.parent.as_str()).or_default().push(name.as_str());
    }
    let mut bodies: Vec<Body> = Vec::with_capacity(raw.link.len());
    let mut index: HashMap<String, usize> = HashMap::new();
    let (base_inertial, base_shape) = inertials["base"].clone();
    bodies.push(Body {
        name: "base".into(),
        parent: None,
        joint_name: String::new(),
        origin: Isometry3::identity(),
        xyz: Vector3::zeros(),
        rpy: Vector3::zeros(),
        motion: Motion::Root,
        inertial: base_inertial,
        shape: base_shape,
        support: 0,
    });
    index.insert("base".into(), 0);
    let mut next = 0;
    while next < bodies.len() {
        let parent_name = bodies[next].name.clone();
        let mut kids = children.get(parent_name.as_str()).cloned().unwrap_or_default();
        kids.sort_unstable(); // deterministic order, independent of hash state
        for jname in kids {
            let j = &raw.joint[jname];
            let (inertial, shape) = inertials[j.child.as_str()].clone();
            let xyz = Vector3::from(j.xyz);
            let rpy = Vector3::from(j.rpy);
            let (motion, mut support) = match j.kind {
                RawJointType::Fixed => (Motion::Fixed, bodies[next].support),
                RawJointType::Revolute => {
                    let jt = Joint::from_name(jname).expect("checked above");
                    (Motion::Revolute(jt), bodies[next].support)
                }
            };
            if let Motion::Revolute(jt) = motion {
                support |= 1 << jt.index();
            }
            let id = bodies.len();
            if let Motion::Revolute(jt) = motion {
                joint_infos[jt.index()].as_mut().expect("checked").body = id;
            }
            bodies.push(Body {
                name: j.child.clone(),
                parent: Some(next),
                joint_name: jname.to_string(),
                origin: placement(xyz, rpy),
                xyz,
                rpy,
                motion,
                inertial,
                shape,
                support,
            });
            index.insert(j.child.clone(), id);
        }
        next += 1;
    }
    if bodies.len() != raw.link.len() {
        let lost = raw.link.keys().find(|n| !index.contains_key(*n)).cloned().unwrap_or_default();
        return Err(ModelError::Structure {
            key: format!("link.{lost}"),
            reason: "link is not connected to `base` through joints".into(),
        });
    }

    // Fixed frames.
    let mut frames = Vec::new();
    for (name, f) in &raw.frame {
        let k = format!("frame.{name}");
        if raw.link.contains_key(name) {
            return Err(ModelError::DuplicateName { key: k, name: name.clone() });
        }
        if raw.joint.contains_key(name) {
            return Err(ModelError::DuplicateName { key: k, name: name.clone() });
        }
        // URDF export names the frame's fixed joint `<frame>_joint`.
        let joint_name = format!("{name}_joint");
        if raw.joint.contains_key(&joint_name) || raw.link.contains_key(&joint_name) {
            return Err(ModelError::DuplicateName { key: k, name: joint_name });
        }
        let body = *index
            .get(&f.parent)
            .ok_or_else(|| ModelError::UnknownLink { key: format!("{k}.parent"), name: f.parent.clone() })?;
        let xyz = finite3(&format!("{k}.xyz"), f.xyz)?;
        let rpy = finite3(&format!("{k}.rpy"), f.rpy)?;
        frames.push(FixedFrame { name: name.clone(), body, offset: placement(xyz, rpy), xyz, rpy });
    }
    for name in raw.joint.keys() {
        if raw.link.contains_key(name) {
            return Err(ModelError::DuplicateName { key: format!("joint.{name}"), name: name.clone() });
        }
    }
    for name in REQUIRED_FRAMES {
        if !index.contains_key(name) && !frames.iter().any(|f| f.name == name) {
            return Err(ModelError::MissingFrame { key: format!("frame.{name}"), name: name.into() });
        }
    }

    let joints = joint_infos.map(|j| j.expect("checked above"));
    RobotModel::assemble(raw.robot.name, steps_per_turn, bodies, frames, joints)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DEFAULT_MODEL_TOML;
    use toml::{Table, Value};

    fn shipped() -> Table {
        DEFAULT_MODEL_TOML.parse::<Table>().expect("shipped model is TOML")
    }

    fn load(t: &Table) -> Result<RobotModel, ModelError> {
        RobotModel::from_toml_str(&toml::to_string(t).expect("serialises"))
    }

    /// The line (1-based) of the first line of `text` that starts with `prefix`.
    fn line_of(text: &str, prefix: &str) -> usize {
        text.lines().position(|l| l.starts_with(prefix)).expect("line present") + 1
    }

    #[test]
    fn parse_errors_name_the_source_key_and_line() {
        let old = "[joint.l_knee_pitch]\nparent = \"l_thigh\"\n";
        assert!(DEFAULT_MODEL_TOML.contains(old));
        let bad = DEFAULT_MODEL_TOML.replace(old, "[joint.l_knee_pitch]\nparent = 7\n");
        let line = line_of(&bad, "parent = 7");
        let e = RobotModel::from_toml_str(&bad).unwrap_err().to_string();
        assert!(e.contains("<toml>"), "{e}");
        assert!(
            e.contains(&format!(
                "key `joint.l_knee_pitch.parent`: invalid type: integer `7`, expected a string (line {line}, column 10)"
            )),
            "{e}"
        );
        assert_eq!(e.matches("l_knee_pitch").count(), 1, "the key once: {e}");

        let bad = DEFAULT_MODEL_TOML.replace(old, "[joint.l_knee_pitch]\nparnet = \"l_thigh\"\n");
        let line = line_of(&bad, "parnet");
        let e = RobotModel::from_toml_str(&bad).unwrap_err().to_string();
        assert!(e.contains("key `joint.l_knee_pitch`: unknown field `parnet`, expected one of"), "{e}");
        assert!(e.contains(&format!("(line {line}, column 1)")), "{e}");

        // A file's path is named; a syntax error has a line but no key.
        let dir = std::env::temp_dir().join(format!("kinematics-parse-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("robot.toml");
        std::fs::write(&path, "[robot]\nname = \"x\"\n[servo\n").unwrap();
        let e = RobotModel::load(&path).unwrap_err().to_string();
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(e.contains(&path.display().to_string()) && e.contains("(line 3, column "), "{e}");
        assert!(!e.contains("key `"), "{e}");
    }

    fn set(t: &mut Table, path: &[&str], v: Value) {
        let mut cur = t;
        for k in &path[..path.len() - 1] {
            cur = cur.get_mut(*k).and_then(Value::as_table_mut).unwrap_or_else(|| panic!("no table {k}"));
        }
        cur.insert(path[path.len() - 1].to_string(), v);
    }

    fn remove(t: &mut Table, path: &[&str]) {
        let mut cur = t;
        for k in &path[..path.len() - 1] {
            cur = cur.get_mut(*k).and_then(Value::as_table_mut).expect("table");
        }
        cur.remove(path[path.len() - 1]).expect("key exists");
    }

    #[test]
    fn shipped_model_loads_and_is_kid_size() {
        let m = load(&shipped()).expect("shipped model is valid");
        assert!((2.0..=2.5).contains(&m.total_mass()), "mass {}", m.total_mass());
        assert_eq!(m.joint_names()[0], "l_hip_roll");
        for (k, j) in m.joints().iter().enumerate() {
            assert_eq!(j.servo_id as usize, k + 1, "servo ids follow the canonical order");
        }
    }

    #[test]
    fn non_positive_mass_names_the_key() {
        for bad in [0.0, -0.1] {
            let mut t = shipped();
            set(&mut t, &["link", "l_thigh", "mass"], Value::Float(bad));
            match load(&t) {
                Err(ModelError::NonPositive { key, value }) => {
                    assert_eq!(key, "link.l_thigh.mass");
                    assert_eq!(value, bad);
                }
                other => panic!("expected NonPositive, got {other:?}"),
            }
        }
    }

    #[test]
    fn non_positive_lengths_name_the_key() {
        // A zero-length thigh (knee on the hip-pitch axis).
        let mut t = shipped();
        set(&mut t, &["joint", "r_knee_pitch", "xyz"], Value::try_from([0.0, 0.0, 0.0]).unwrap());
        match load(&t) {
            Err(ModelError::NonPositive { key, value }) => {
                assert_eq!(key, "joint.r_knee_pitch.xyz");
                assert_eq!(value, 0.0);
            }
            other => panic!("expected NonPositive, got {other:?}"),
        }
        // A box with a negative side.
        let mut t = shipped();
        set(&mut t, &["link", "head", "box", "size"], Value::try_from([0.05, -0.09, 0.05]).unwrap());
        match load(&t) {
            Err(ModelError::NonPositive { key, .. }) => assert_eq!(key, "link.head.box.size[1]"),
            other => panic!("expected NonPositive, got {other:?}"),
        }
        // Servo effort.
        let mut t = shipped();
        set(&mut t, &["servo", "effort"], Value::Float(0.0));
        assert!(matches!(load(&t), Err(ModelError::NonPositive { key, .. }) if key == "servo.effort"));
    }

    #[test]
    fn reversed_limits_name_the_joint() {
        let mut t = shipped();
        set(&mut t, &["joint", "l_ankle_roll", "lower"], Value::Float(0.7));
        match load(&t) {
            Err(ModelError::ReversedLimits { key, lower, upper }) => {
                assert_eq!(key, "joint.l_ankle_roll");
                assert_eq!((lower, upper), (0.7, 0.6));
            }
            other => panic!("expected ReversedLimits, got {other:?}"),
        }
        let mut t = shipped();
        set(&mut t, &["joint", "l_ankle_roll", "lower"], Value::Float(0.6)); // empty range
        assert!(matches!(load(&t), Err(ModelError::ReversedLimits { .. })));
    }

    #[test]
    fn duplicate_servo_ids_name_both_joints() {
        let mut t = shipped();
        set(&mut t, &["joint", "r_elbow", "servo_id"], Value::Integer(3));
        let e = load(&t).expect_err("duplicate id");
        match &e {
            ModelError::DuplicateServoId { key, id, other } => {
                // BTreeMap order: l_knee_pitch is seen before r_elbow.
                assert_eq!(key, "joint.r_elbow.servo_id");
                assert_eq!(*id, 3);
                assert_eq!(other, "l_knee_pitch");
            }
            other => panic!("expected DuplicateServoId, got {other:?}"),
        }
        assert!(e.to_string().contains("joint.r_elbow.servo_id"), "{e}");
    }

    #[test]
    fn unknown_and_missing_joints_are_named() {
        let mut t = shipped();
        let j = t["joint"]["l_hip_roll"].clone();
        t["joint"].as_table_mut().unwrap().insert("l_hip_yaw".into(), j);
        match load(&t) {
            Err(ModelError::UnknownJoint { key, name }) => {
                assert_eq!(key, "joint.l_hip_yaw");
                assert_eq!(name, "l_hip_yaw");
            }
            other => panic!("expected UnknownJoint, got {other:?}"),
        }
        let mut t = shipped();
        remove(&mut t, &["joint", "head_tilt"]);
        // Without its joint, `head` is disconnected or the joint is missing: either names it.
        let e = load(&t).expect_err("missing joint");
        assert!(matches!(&e, ModelError::MissingJoint { name, .. } if name == "head_tilt"), "{e:?}");
        // A joint that refers to a link that does not exist.
        let mut t = shipped();
        set(&mut t, &["joint", "l_elbow", "child"], Value::String("l_forarm".into()));
        assert!(
            matches!(load(&t), Err(ModelError::UnknownLink { key, name }) if key == "joint.l_elbow.child" && name == "l_forarm")
        );
    }

    #[test]
    fn zero_outside_limits_is_refused() {
        let mut t = shipped();
        set(&mut t, &["joint", "l_knee_pitch", "lower"], Value::Float(0.1));
        match load(&t) {
            Err(ModelError::ZeroOutsideLimits { key, lower, upper }) => {
                assert_eq!(key, "joint.l_knee_pitch");
                assert_eq!((lower, upper), (0.1, 2.3));
            }
            other => panic!("expected ZeroOutsideLimits, got {other:?}"),
        }
        let mut t = shipped();
        set(&mut t, &["joint", "l_elbow", "upper"], Value::Float(-0.1));
        assert!(matches!(load(&t), Err(ModelError::ZeroOutsideLimits { key, .. }) if key == "joint.l_elbow"));
    }

    #[test]
    fn other_bad_values_are_typed_errors() {
        let cases: Vec<(Vec<&str>, Value, &str)> = vec![
            (vec!["joint", "head_pan", "sign"], Value::Integer(2), "joint.head_pan.sign"),
            (vec!["joint", "head_pan", "servo_id"], Value::Integer(254), "joint.head_pan.servo_id"),
            (vec!["joint", "head_pan", "zero_offset"], Value::Integer(4096), "joint.head_pan.zero_offset"),
            (vec!["joint", "head_pan", "axis"], Value::try_from([0.0, 0.0, 0.0]).unwrap(), "joint.head_pan.axis"),
            // ±3.2 rad around 2048 does not fit 0..4096 steps.
            (vec!["joint", "l_shoulder_pitch", "upper"], Value::Float(3.2), "joint.l_shoulder_pitch.upper"),
        ];
        for (path, v, want) in cases {
            let mut t = shipped();
            set(&mut t, &path, v);
            match load(&t) {
                Err(ModelError::Invalid { key, .. }) => assert_eq!(key, want),
                other => panic!("{want}: expected Invalid, got {other:?}"),
            }
        }
        let mut t = shipped();
        set(&mut t, &["link", "torso", "inertia"], Value::try_from([1e-3, 1e-3, 5e-3, 0.0, 0.0, 0.0]).unwrap());
        assert!(matches!(load(&t), Err(ModelError::Invalid { key, .. }) if key == "link.torso.inertia"));
        let mut t = shipped();
        set(&mut t, &["link", "torso", "com"], Value::Float(f64::NAN));
        assert!(matches!(load(&t), Err(ModelError::Parse { .. })));
        let mut t = shipped();
        set(&mut t, &["link", "torso", "com"], Value::try_from([0.0, f64::INFINITY, 0.0]).unwrap());
        assert!(matches!(load(&t), Err(ModelError::NotFinite { key, .. }) if key == "link.torso.com"));
    }

    #[test]
    fn structural_errors_name_the_frame() {
        let mut t = shipped();
        remove(&mut t, &["frame", "lidar"]);
        assert!(matches!(load(&t), Err(ModelError::MissingFrame { name, .. }) if name == "lidar"));
        // The camera must ride on the head (after pan and tilt), not on the neck.
        let mut t = shipped();
        set(&mut t, &["frame", "camera", "parent"], Value::String("neck".into()));
        assert!(matches!(load(&t), Err(ModelError::Structure { key, .. }) if key == "frame.camera"));
        // The LiDAR must not move with a joint.
        let mut t = shipped();
        set(&mut t, &["frame", "lidar", "parent"], Value::String("head".into()));
        assert!(matches!(load(&t), Err(ModelError::Structure { key, .. }) if key == "frame.lidar"));
        // A typo in a field is caught by the schema, with the field named.
        let mut t = shipped();
        set(&mut t, &["joint", "head_pan", "lowr"], Value::Float(-1.0));
        match load(&t) {
            Err(ModelError::Parse { message, .. }) => assert!(message.contains("lowr"), "{message}"),
            other => panic!("expected Parse, got {other:?}"),
        }
        // A joint named like a link: URDF would have two things of one name.
        let mut t = shipped();
        let j = t["joint"]["torso_fixed"].clone();
        t["joint"].as_table_mut().unwrap().remove("torso_fixed");
        t["joint"].as_table_mut().unwrap().insert("torso".into(), j);
        assert!(
            matches!(load(&t), Err(ModelError::DuplicateName { key, name }) if key == "joint.torso" && name == "torso")
        );
        // Two parents for one link.
        let mut t = shipped();
        set(&mut t, &["joint", "r_elbow", "child"], Value::String("l_forearm".into()));
        assert!(matches!(load(&t), Err(ModelError::Structure { .. })));
    }
}
