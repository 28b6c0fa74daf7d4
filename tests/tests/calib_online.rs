//! Online recalibration ("recalibration after impacts"): the robot walks in place in the calibration corner with the
//! head sweeping; camera frames come from hil-sim's head camera on the kinematic head chain, IMU samples from its
//! IMU. Mid-run the camera bracket `T_head_camera` is bent by 1° (a knock): the residual monitor must notice within
//! 2 s of data and the re-estimation bring the estimate back within 0.1° of the bent bracket. Later a second 1° bend
//! comes with an IMU acceleration spike, which must trigger the re-estimation itself (trigger `Impact`).
//! The LiDAR edges come from one dense cloud taken standing; the LiDAR's motion since then (`T_edges_lidar`) is the
//! simulator's truth here, standing in for the odometry.

#[path = "calib_scene.rs"]
mod calib_scene;

use calib::online::{OnlineCalibrator, Trigger};
use calib::{CalibConfig, extract_features};
use calib_scene::build;
use hil_sim::sensors::{HeadCamera, Imu, MotionSource};
use kinematics::{Joint, JointVector};
use msgs::{Image, ImageEncoding, ImuSample, Stamp};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// Walking in place: lateral sway and roll at the 2 Hz gait, bounce and pitch at the 4 Hz step, the head sweeping.
struct WalkInPlace {
    base0: Isometry3<f64>,
}

impl WalkInPlace {
    fn head(t: f64) -> (f64, f64) {
        let tau = std::f64::consts::TAU;
        (0.25 * (tau * t / 3.0).sin(), 0.08 * (tau * t / 2.1 + 0.7).sin())
    }
}

impl MotionSource for WalkInPlace {
    fn t_world_base(&self, t: f64) -> Isometry3<f64> {
        let ph = std::f64::consts::TAU * 2.0 * t;
        let sway = Isometry3::from_parts(
            Translation3::new(0.0, 0.012 * ph.sin(), -0.004 * (2.0 * ph).cos()),
            UnitQuaternion::from_euler_angles(
                0.035 * ph.sin(),
                0.015 * (2.0 * ph + 0.5).sin(),
                0.02 * (ph + 0.3).sin(),
            ),
        );
        self.base0 * sway
    }
    fn joints(&self, t: f64) -> JointVector {
        let mut q = JointVector::ZERO;
        let (pan, tilt) = Self::head(t);
        q[Joint::HeadPan] = pan;
        q[Joint::HeadTilt] = tilt;
        q
    }
}

const RATE_HZ: f64 = 10.0;
const FRAMES: usize = 45;
const T_BEND: f64 = 1.0;
const T_IMPACT: f64 = 3.0;

#[test]
fn a_bent_camera_bracket_is_detected_and_corrected_while_walking() {
    let s = build("config/worlds/calib_corner.toml", 0.0, 0.0, 0.0, 30, 1);
    let cfg = CalibConfig::default();
    let features = extract_features(&s.cloud, &cfg, true).expect("features");
    let model = &s.model;
    let walk = WalkInPlace { base0: s.t_world_base };
    let cam = HeadCamera::new(&s.cfg.camera, &s.cfg.depth).expect("camera");
    let t_base_lidar = model.t_base_lidar();
    let t_world_lidar0 = s.t_world_base * t_base_lidar;

    // The true bracket over time: bent by 1° at T_BEND, and by another 1° (other axis) with the impact.
    let bracket0 = model.t_head_camera();
    let bend = |axis: Vector3<f64>| {
        Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_scaled_axis(axis.normalize() * 1f64.to_radians()),
        )
    };
    let bracket1 = bracket0 * bend(Vector3::new(0.3, 1.0, 0.2));
    let bracket2 = bracket1 * bend(Vector3::new(1.0, -0.2, 0.5));
    let truth_at = |t: f64| {
        if t >= T_IMPACT {
            bracket2
        } else if t >= T_BEND {
            bracket1
        } else {
            bracket0
        }
    };

    let mut online = OnlineCalibrator::new(model.clone(), bracket0, cam.intrinsics(), &cfg);
    online.set_lidar_edges(&features);
    let mut imu = Imu::new(&s.cfg.imu, 5);
    let imu_rate = s.cfg.imu.rate_hz;
    let mut imu_k = 0usize;
    let mut impact_pushed = false;
    let mut updates = Vec::new();
    let mut err_before_impact = f64::NAN;
    let angle = |a: &Isometry3<f64>, b: &Isometry3<f64>| a.rotation.angle_to(&b.rotation).to_degrees();
    for k in 0..FRAMES {
        let t = k as f64 / RATE_HZ;
        // IMU samples up to the frame; the impact is a 6 g spike at T_IMPACT.
        while (imu_k as f64) / imu_rate <= t {
            let ti = imu_k as f64 / imu_rate;
            let (gyro, mut accel) = imu.sample(&walk, &model.t_base_imu(), ti);
            if !impact_pushed && ti >= T_IMPACT {
                accel += Vector3::new(35.0, -20.0, 40.0);
                impact_pushed = true;
            }
            online.push_imu(&ImuSample {
                stamp: Stamp::from_secs_f64(ti),
                frame_id: "imu".into(),
                angular_velocity: gyro,
                linear_acceleration: accel,
                orientation: None,
                gyro_variance: 1e-6,
                accel_variance: 1e-3,
            });
            imu_k += 1;
        }
        let (pan, tilt) = WalkInPlace::head(t);
        let t_world_base = walk.t_world_base(t);
        let t_world_camera = t_world_base * model.t_base_head(pan, tilt) * truth_at(t);
        let f = cam.render(&s.scene, &s.world, &t_world_camera, k as u64, 21, false);
        let c = cam.intrinsics();
        let image = Image::new(Stamp(0), "camera", c.width, c.height, ImageEncoding::Rgb8, f.rgb).expect("image");
        let gray = calib::io::Gray::from_image(&image).expect("rgb");
        let t_edges_lidar = t_world_lidar0.inverse() * t_world_base * t_base_lidar;
        let r = online.push_camera_frame(Stamp::from_secs_f64(t), &gray, pan, tilt, &t_edges_lidar).expect("frame");
        let err = angle(&online.t_head_camera(), &truth_at(t));
        eprintln!(
            "t {t:.1} s residual {:.3} px ({} matches, baseline {:.3}) estimate {err:.3}° off{}",
            r.residual_px,
            r.matches,
            r.baseline_px,
            r.update.as_ref().map_or(String::new(), |u| format!(
                "  UPDATE {:?}: {} frames {} matches η {:.3} σ {:.4}° change {:.3}°",
                u.trigger, u.frames_used, u.matches, u.eta, u.sigma_rot_deg, u.rotation_change_deg
            ))
        );
        if let Some(u) = r.update {
            updates.push((t, u));
        }
        if (t - (T_IMPACT - 1.0 / RATE_HZ)).abs() < 1e-9 {
            err_before_impact = err;
        }
    }
    let err_end = angle(&online.t_head_camera(), &bracket2);
    let terr_end = (online.t_head_camera().translation.vector - bracket2.translation.vector).norm();
    eprintln!("before the impact {err_before_impact:.4}° off; at the end {err_end:.4}° {:.2} mm", terr_end * 1e3);

    // No update while the bracket is intact.
    assert!(updates.iter().all(|(t, _)| *t >= T_BEND), "a false alarm before the bend: {:?}", updates[0].0);
    // The bend is noticed by the residual within 2 s of data, and corrected to ≤ 0.1° before the impact.
    let first = updates.iter().find(|(t, _)| *t >= T_BEND).expect("the bend was never noticed");
    assert_eq!(first.1.trigger, Trigger::Residual);
    assert!(first.0 - T_BEND <= 2.0, "noticed {:.1} s after the bend", first.0 - T_BEND);
    assert!(err_before_impact <= 0.1, "{err_before_impact:.3}° off the bent bracket before the impact");
    // The impact triggers a re-estimation itself, and the second bend is corrected as well.
    let after = updates.iter().find(|(t, _)| *t >= T_IMPACT).expect("no update after the impact");
    assert_eq!(after.1.trigger, Trigger::Impact, "the first update after the impact");
    assert!(after.0 - T_IMPACT <= 2.0, "impact handled {:.1} s late", after.0 - T_IMPACT);
    assert!(err_end <= 0.1 && terr_end <= 0.005, "{err_end:.3}° {:.1} mm off at the end", terr_end * 1e3);
    // Every update is logged.
    assert_eq!(online.log().len(), updates.len());
}
