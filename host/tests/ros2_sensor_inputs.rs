//! Sensors from a lab's own ROS 2 drivers: a Cyclone DDS participant (the `cyclonedds` Python peer) publishes what
//! `realsense2_camera` publishes (bgr8 colour, aligned 16UC1 depth, camera_info — its topic names and its reliable
//! QoS) and what `livox_ros_driver2` publishes (`/livox/lidar` PointCloud2 in its layout, `/livox/imu` in g), inside
//! a private network namespace; `humanoid run --port` against the servo twin takes them by `[sensors.*] driver =
//! "ros2"`, and the run's log holds them as our own types: rgb8 images with the channels in the right order, the
//! depth, every LiDAR point with its time, the IMU in m/s².

use std::io::BufRead;
use std::process::{Command, Stdio};

use msgs::ros::sensor_msgs;

#[test]
fn realsense_and_livox_ros2_topics_reach_the_run_as_its_own_sensors() {
    let Some(py) = humanoid_tests::python_with(&["cyclonedds"]) else { return };
    if !humanoid_tests::in_netns("realsense_and_livox_ros2_topics_reach_the_run_as_its_own_sensors") {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let xml = humanoid_tests::cyclone_loopback_config(dir.path());
    let script = dir.path().join("pub.py");
    std::fs::write(&script, format!("{}{}", humanoid_tests::ROS2_IDL, humanoid_tests::ROS2_SENSOR_PUBLISHER)).unwrap();
    let mut publisher = Command::new(&py)
        .arg(&script)
        .arg("14")
        .env("CYCLONEDDS_URI", format!("file://{}", xml.display()))
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    let mut out = std::io::BufReader::new(publisher.stdout.take().unwrap());
    out.read_line(&mut line).unwrap();
    assert_eq!(line.trim(), "ready");
    let mut twin = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .args(["servo", "sim", "--pty", "--return-delay-us", "0", "--duration", "30"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut pty = String::new();
    std::io::BufReader::new(twin.stdout.take().unwrap()).read_line(&mut pty).unwrap();
    let cfg = dir.path().join("host.toml");
    std::fs::write(
        &cfg,
        // Ten missed replies, as in robot_devices.rs: the pty twin's tty worker is late now and then on two loaded
        // cores (CI lost two replies in a row to servo 1 with the default of 2); what is tested is the sensors' path.
        "[safety]\nmax_missed_replies = 10\n[sensors.camera]\ndriver = \"ros2\"\n[sensors.lidar]\ndriver = \"ros2\"\n\
         [sensors.imu]\ndriver = \"ros2\"\n",
    )
    .unwrap();
    let log = dir.path().join("run.mcap");
    let run = Command::new(env!("CARGO_BIN_EXE_humanoid"))
        .args(["run", "--port", pty.trim(), "--duration", "8", "--json"])
        .arg("--config")
        .arg(&cfg)
        .arg("--mcap")
        .arg(&log)
        .output()
        .unwrap();
    let _ = twin.kill();
    let _ = twin.wait();
    let _ = publisher.wait();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&run.stderr));
    let s: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    assert_eq!(s["sensor_source"], "devices", "{s}");
    let report = s["sensor_report"].as_str().unwrap_or("");
    // An image that comes before the first camera_info cannot be placed and is dropped (said so); nothing else is.
    assert!(report.contains("messages refused"), "{report}");
    let refused: u64 =
        report.split(" messages refused").next().and_then(|a| a.rsplit(' ').next()).unwrap().parse().unwrap();
    assert!(refused <= 2, "{report}");
    assert!(refused == 0 || report.contains("before any camera_info"), "{report}");
    let rec = msgs::Recording::open(&log).unwrap();
    // The log keeps the images as JPEG (log.image_format).
    let jpeg = msgs::topics::CAMERA_IMAGE_COMPRESSED.name;
    assert!(rec.count(jpeg) >= 30, "{} images", rec.count(jpeg));
    assert!(rec.count("/camera/depth") >= 30, "{} depth images", rec.count("/camera/depth"));
    assert!(rec.count("/livox/lidar") >= 30, "{} LiDAR frames", rec.count("/livox/lidar"));
    assert!(rec.count("/imu/data") >= 600, "{} IMU samples", rec.count("/imu/data"));
    let mut checked = [false; 3];
    for m in rec.messages_on(&[jpeg, "/livox/lidar", "/imu/data"]).unwrap() {
        match m.topic.as_str() {
            t if t == jpeg && !checked[0] => {
                let i = m.decode_image().unwrap();
                assert_eq!((i.encoding, i.width, i.height), (msgs::ImageEncoding::Rgb8, 64, 48));
                let near = i.data[..3].iter().zip([200u8, 20, 10]).all(|(a, b)| a.abs_diff(b) <= 8);
                assert!(near, "bgr8 turned into rgb8 (JPEG within 8 counts): {:?}", &i.data[..3]);
                checked[0] = true;
            }
            "/livox/lidar" if !checked[1] => {
                let c: sensor_msgs::PointCloud2 = m.decode().unwrap();
                let f = msgs::LidarFrame::from_pointcloud2(&c).unwrap();
                assert_eq!(f.points.len(), 2000);
                let last = f.points.last().unwrap();
                // livox_ros_driver2's `timestamp` is absolute nanoseconds as f64: 256 ns steps at today's Unix times.
                let dt = i64::from(last.offset_ns) - 1999 * 50_000;
                assert!(dt.abs() <= 256, "per-point time from livox_ros_driver2's timestamp field: {dt} ns off");
                assert!((last.x - 3.0 * (19.99f32).cos()).abs() < 1e-4);
                checked[1] = true;
            }
            "/imu/data" if !checked[2] => {
                let i: sensor_msgs::Imu = m.decode().unwrap();
                assert!((i.linear_acceleration.z - 9.80665).abs() < 1e-9, "{}", i.linear_acceleration.z);
                checked[2] = true;
            }
            _ => {}
        }
    }
    assert_eq!(checked, [true; 3]);
}

/// livox_ros_driver2's CustomMsg as Cyclone DDS's own serializer writes it (its IDL in field order) decodes into our
/// type, and becomes a frame with each point's time.
#[test]
fn livox_custom_msg_from_cyclone_decodes_field_for_field() {
    let Some(py) = humanoid_tests::python_with(&["cyclonedds"]) else { return };
    let script = format!(
        "{}\nm = CustomMsg(Header(Time(5, 7), 'livox_frame'), 123456789000, 3, 1, [0, 0, 0], \
         [CustomPoint(0, 1.5, -2.0, 0.25, 40, 0x10, 0), CustomPoint(10000, 3.0, 0.5, -0.5, 200, 0, 0), \
         CustomPoint(20000, 0.1, 0.2, 0.3, 7, 2, 0)])\nprint(m.serialize().hex())\n",
        humanoid_tests::ROS2_IDL
    );
    let hex = humanoid_tests::run_python(&py, &script, &[]);
    let hex = hex.trim();
    let bytes: Vec<u8> = (0..hex.len()).step_by(2).map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap()).collect();
    let m: host::ros::input::CustomMsg = msgs::cdr::from_slice(&bytes).unwrap();
    assert_eq!((m.timebase, m.point_num, m.lidar_id, m.points.len()), (123_456_789_000, 3, 1, 3));
    assert_eq!(m.header.frame_id, "livox_frame");
    let f = m.to_frame("lidar");
    assert_eq!(f.stamp, msgs::Stamp(123_456_789_000));
    assert_eq!((f.points[1].offset_ns, f.points[1].x, f.points[1].intensity), (10_000, 3.0, 200.0));
    assert_eq!(f.points[0].tag, 0x10);
}
