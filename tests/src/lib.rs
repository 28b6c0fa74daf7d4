//! Helpers for the cross-crate tests in `tests/tests/`: locating the workspace, the shared data, and the Python peers
//! (vendor SDK, pinocchio, mcap readers) that results are checked against. Owns no robot logic.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The workspace root (the folder holding the root `Cargo.toml`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// A `host.toml` in `dir` for `humanoid run` on the simulated robot: the workspace's robot, gait, room world and
/// sensors, then `extra` (which goes on inside `[sim]` until it opens its own table).
pub fn host_toml(dir: &Path, extra: &str) -> PathBuf {
    let c = workspace_root().join("config");
    let text = format!(
        "[files]\nrobot = {:?}\ngait = {:?}\n[sim]\nworld = {:?}\nsensors = {:?}\n{extra}",
        c.join("robot.toml"),
        c.join("gait.toml"),
        c.join("worlds/room.toml"),
        c.join("sensors.toml"),
    );
    let p = dir.join("host.toml");
    std::fs::write(&p, text).expect("write host.toml");
    p
}

/// A gait file's text with its roll gyro gains (`ankle_roll`, `hip_roll` of `[balance]`) removed, whatever their
/// values: the same gait open loop. Panics if there were none to remove.
pub fn without_roll_feedback(gait: &str) -> String {
    let open: String = gait
        .lines()
        .map(|l| if l.starts_with("ankle_roll") || l.starts_with("hip_roll") { "# gain removed" } else { l })
        .collect::<Vec<_>>()
        .join("\n");
    assert!(open.contains("# gain removed"), "the gait has roll feedback to remove");
    open
}

/// `../shared` beside the project root: read-only reference data.
pub fn shared_dir() -> PathBuf {
    workspace_root().join("..").join("shared")
}

/// True when the run must not skip peer tests (set by `./run-tests` and so by CI).
pub fn peers_required() -> bool {
    std::env::var("HUMANOID_REQUIRE_PEERS").map(|v| v == "1").unwrap_or(false)
}

/// The Python interpreter of the peers' venv if it can import every module in `modules`.
///
/// Looks at `$HUMANOID_PYTHON`, then `<root>/.venv/bin/python`. When the peers are missing this returns `None` after
/// printing a visible SKIP line, unless [`peers_required`] is set, in which case it panics: CI never skips.
pub fn python_with(modules: &[&str]) -> Option<PathBuf> {
    let candidates: Vec<PathBuf> = std::env::var_os("HUMANOID_PYTHON")
        .map(PathBuf::from)
        .into_iter()
        .chain(std::iter::once(workspace_root().join(".venv/bin/python")))
        .collect();
    let probe = modules.iter().map(|m| format!("import {m}")).collect::<Vec<_>>().join("; ");
    for py in &candidates {
        if !py.exists() {
            continue;
        }
        let ok = Command::new(py).args(["-c", &probe]).output().map(|o| o.status.success()).unwrap_or(false);
        if ok {
            return Some(py.clone());
        }
    }
    let msg = format!(
        "python peers {modules:?} not found (looked at {candidates:?}); run ./run-tests, which creates .venv from tests/requirements.txt"
    );
    if peers_required() {
        panic!("{msg}");
    }
    eprintln!("SKIP: {msg}");
    None
}

/// Runs `python -c script args...` and returns stdout, panicking with stderr on failure.
pub fn run_python(py: &Path, script: &str, args: &[&str]) -> String {
    let out = Command::new(py).arg("-c").arg(script).args(args).output().expect("python runs");
    assert!(
        out.status.success(),
        "python failed ({}):\n{}\n--- stdout ---\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Runs the calling test again inside a private network namespace with only loopback (`unshare -n`), so its sockets
/// see nothing of the machine's network. Returns `true` in the namespace (run the body there), `false` outside
/// (the body ran in the child; this asserted it passed). Without `unshare` permission it skips, unless peers are
/// required (CI), where it fails.
pub fn in_netns(test: &str) -> bool {
    if std::env::var_os("HUMANOID_IN_NETNS").is_some() {
        return true;
    }
    let ok = Command::new("unshare").args(["-n", "true"]).status().is_ok_and(|s| s.success());
    if !ok {
        assert!(!peers_required(), "unshare -n is needed for the network tests");
        eprintln!("SKIP: unshare -n is not permitted here");
        return false;
    }
    let exe = std::env::current_exe().expect("the test binary");
    let out = Command::new("unshare")
        .args(["-n", "sh", "-c", "ip link set lo up && ip link set lo multicast on; exec \"$0\" \"$@\""])
        .arg(exe)
        .args(["--exact", test, "--nocapture", "--test-threads=1"])
        .env("HUMANOID_IN_NETNS", "1")
        .output()
        .expect("unshare runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    eprintln!("{text}");
    assert!(out.status.success() && text.contains("1 passed"), "{test} failed inside the namespace");
    false
}

/// A Cyclone DDS config for a private namespace: loopback only, unicast discovery to 127.0.0.1 (written to `dir`).
pub fn cyclone_loopback_config(dir: &Path) -> PathBuf {
    let xml = dir.join("cyclonedds.xml");
    std::fs::write(
        &xml,
        "<CycloneDDS><Domain id=\"any\"><General><Interfaces><NetworkInterface name=\"lo\"/></Interfaces>\
         </General><Discovery><ParticipantIndex>auto</ParticipantIndex><Peers><Peer address=\"127.0.0.1\"/>\
         </Peers></Discovery></Domain></CycloneDDS>",
    )
    .expect("writing the Cyclone DDS config");
    xml
}

/// ROS 2 message types as Cyclone DDS IDL structs (Python), in .msg field order, with the imports a peer script
/// needs: what the runtime publishes (JointState, Odometry, PointStamped, Twist, Image, CameraInfo) and what a lab's
/// drivers publish (Image, CameraInfo, PointCloud2, Imu; livox_ros_driver2's CustomMsg). A script is this + its own.
pub const ROS2_IDL: &str = r#"
import sys, time, struct, math
from dataclasses import dataclass
from cyclonedds.core import Policy, Qos
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl.types import array, float32, float64, int32, sequence, uint8, uint32, uint64
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from cyclonedds.util import duration

@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32

@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str

@dataclass
class Image(IdlStruct, typename="sensor_msgs::msg::dds_::Image_"):
    header: Header
    height: uint32
    width: uint32
    encoding: str
    is_bigendian: uint8
    step: uint32
    data: sequence[uint8]

@dataclass
class RegionOfInterest(IdlStruct, typename="sensor_msgs::msg::dds_::RegionOfInterest_"):
    x_offset: uint32
    y_offset: uint32
    height: uint32
    width: uint32
    do_rectify: bool

@dataclass
class CameraInfo(IdlStruct, typename="sensor_msgs::msg::dds_::CameraInfo_"):
    header: Header
    height: uint32
    width: uint32
    distortion_model: str
    d: sequence[float64]
    k: array[float64, 9]
    r: array[float64, 9]
    p: array[float64, 12]
    binning_x: uint32
    binning_y: uint32
    roi: RegionOfInterest

@dataclass
class PointField(IdlStruct, typename="sensor_msgs::msg::dds_::PointField_"):
    name: str
    offset: uint32
    datatype: uint8
    count: uint32

@dataclass
class PointCloud2(IdlStruct, typename="sensor_msgs::msg::dds_::PointCloud2_"):
    header: Header
    height: uint32
    width: uint32
    fields: sequence[PointField]
    is_bigendian: bool
    point_step: uint32
    row_step: uint32
    data: sequence[uint8]
    is_dense: bool

@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64

@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64

@dataclass
class Imu(IdlStruct, typename="sensor_msgs::msg::dds_::Imu_"):
    header: Header
    orientation: Quaternion
    orientation_covariance: array[float64, 9]
    angular_velocity: Vector3
    angular_velocity_covariance: array[float64, 9]
    linear_acceleration: Vector3
    linear_acceleration_covariance: array[float64, 9]

@dataclass
class JointState(IdlStruct, typename="sensor_msgs::msg::dds_::JointState_"):
    header: Header
    name: sequence[str]
    position: sequence[float64]
    velocity: sequence[float64]
    effort: sequence[float64]

@dataclass
class Point(IdlStruct, typename="geometry_msgs::msg::dds_::Point_"):
    x: float64
    y: float64
    z: float64

@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Point
    orientation: Quaternion

@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose
    covariance: array[float64, 36]

@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3

@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist
    covariance: array[float64, 36]

@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance

@dataclass
class PointStamped(IdlStruct, typename="geometry_msgs::msg::dds_::PointStamped_"):
    header: Header
    point: Point

@dataclass
class CustomPoint(IdlStruct, typename="livox_ros_driver2::msg::dds_::CustomPoint_"):
    offset_time: uint32
    x: float32
    y: float32
    z: float32
    reflectivity: uint8
    tag: uint8
    line: uint8

@dataclass
class CustomMsg(IdlStruct, typename="livox_ros_driver2::msg::dds_::CustomMsg_"):
    header: Header
    timebase: uint64
    point_num: uint32
    lidar_id: uint8
    rsvd: array[uint8, 3]
    points: sequence[CustomPoint]

"#;

/// A publisher of what `realsense2_camera` (bgr8 colour, aligned 16UC1 depth, camera_info: its topic names and
/// reliable QoS) and `livox_ros_driver2` (`/livox/lidar` PointCloud2 in its layout, `/livox/imu` in g) publish, at
/// 10 Hz (images, clouds) and ≈200 Hz (IMU). Arguments: seconds, and what to publish (`camera,lidar,imu`).
/// Prints `ready` once its writers exist. Run it as `ROS2_IDL + ROS2_SENSOR_PUBLISHER`.
pub const ROS2_SENSOR_PUBLISHER: &str = r#"seconds = float(sys.argv[1])
what = sys.argv[2].split(",") if len(sys.argv) > 2 else ["camera", "lidar", "imu"]
dp = DomainParticipant(0)
# realsense2_camera's default QoS for images and camera_info: reliable, volatile, keep last.
cam_qos = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.Durability.Volatile, Policy.History.KeepLast(5))
# livox_ros_driver2 publishes with the default (reliable) QoS too.
img = DataWriter(dp, Topic(dp, "rt/camera/camera/color/image_raw", Image), qos=cam_qos)
dep = DataWriter(dp, Topic(dp, "rt/camera/camera/aligned_depth_to_color/image_raw", Image), qos=cam_qos)
inf = DataWriter(dp, Topic(dp, "rt/camera/camera/color/camera_info", CameraInfo), qos=cam_qos)
pc = DataWriter(dp, Topic(dp, "rt/livox/lidar", PointCloud2), qos=cam_qos)
imu = DataWriter(dp, Topic(dp, "rt/livox/imu", Imu), qos=cam_qos)
W, H = 64, 48
# bgr8: blue 10, green 20, red 200 everywhere, so the channel order shows in the log.
bgr = bytes([10, 20, 200]) * (W * H)
depth = struct.pack("<%dH" % (W * H), *([1500] * (W * H)))
fields = [PointField("x", 0, 7, 1), PointField("y", 4, 7, 1), PointField("z", 8, 7, 1), PointField("intensity", 12, 7, 1),
          PointField("tag", 16, 2, 1), PointField("line", 17, 2, 1), PointField("timestamp", 18, 8, 1)]
N = 2000
print("ready", flush=True)
t0 = time.time()
k = 0
next_frame = t0
while time.time() - t0 < seconds:
    now = time.time()
    sec, ns = int(now), int((now % 1) * 1e9)
    h = lambda f: Header(Time(sec, ns), f)
    if "imu" in what: imu.write(Imu(h("livox_frame"), Quaternion(0, 0, 0, 1), [0.0] * 9, Vector3(0.01, 0.0, 0.0), [0.0] * 9,
                  Vector3(0.0, 0.0, 1.0), [0.0] * 9))
    if now >= next_frame:
        next_frame += 0.1
        if "camera" in what:
            img.write(Image(h("camera_color_optical_frame"), H, W, "bgr8", 0, W * 3, bgr))
            dep.write(Image(h("camera_color_optical_frame"), H, W, "16UC1", 0, W * 2, depth))
        if "camera" in what: inf.write(CameraInfo(h("camera_color_optical_frame"), H, W, "plumb_bob", [0.0] * 5,
                             [60.0, 0, 32.0, 0, 60.0, 24.0, 0, 0, 1], [1, 0, 0, 0, 1, 0, 0, 0, 1],
                             [60.0, 0, 32.0, 0, 0, 60.0, 24.0, 0, 0, 0, 1, 0], 0, 0, RegionOfInterest(0, 0, 0, 0, False)))
        k += 1
        if "lidar" not in what:
            continue
        t_ns = int(now * 1e9)
        buf = bytearray()
        for i in range(N):
            a = i * 0.01
            buf += struct.pack("<ffffBBd", 3.0 * math.cos(a), 3.0 * math.sin(a), 0.5, 40.0, 0, 0, float(t_ns + i * 50000))
        pc.write(PointCloud2(h("livox_frame"), 1, N, fields, False, 26, 26 * N, bytes(buf), True))
    time.sleep(0.005)
print("sent", k, flush=True)
"#;
