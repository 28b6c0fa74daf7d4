//! Real data: KITTI raw drive 2011_09_26_drive_0009 (../shared/data/kitti_raw_2011_09_26_drive_0009, 13 frames of a
//! Velodyne HDL-64E and the rectified stereo colour cameras): the drive, its scans and the day's calibration read by
//! KITTI's convention, checked against the figures its README gives.

use calib::kitti::KittiDrive;
use nalgebra::Point3;

fn drive() -> KittiDrive {
    let root = humanoid_tests::shared_dir().join("data/kitti_raw_2011_09_26_drive_0009");
    // The date folder (holding one drive) and the drive folder itself open alike.
    let a = KittiDrive::open(&root.join("2011_09_26")).expect("the date folder");
    let b = KittiDrive::open(&root.join("2011_09_26/2011_09_26_drive_0009_sync")).expect("the drive folder");
    assert_eq!(a.dir, b.dir);
    a
}

#[test]
fn the_drive_reads_and_its_calibration_projects_as_the_dataset_says() {
    let d = drive();
    assert_eq!(d.frames.len(), 13);
    let cam2 = d.camera(2).unwrap();
    assert_eq!((cam2.intrinsics.width, cam2.intrinsics.height), (1242, 375));
    // The README: t2 = K⁻¹ P_rect_02[:,3] = (0.0598, −0.0004, 0.0027) m, and the stereo baseline 0.5327 m.
    let cam3 = d.camera(3).unwrap();
    let rel = cam2.reference_t_camera_lidar * cam3.reference_t_camera_lidar.inverse();
    let t = rel.translation.vector;
    assert!((t.x - 0.5327).abs() < 5e-4 && t.y.abs() < 5e-3 && t.z.abs() < 1e-3, "camera 3 in camera 2: {t}");
    assert!(rel.rotation.angle() < 1e-9, "both rectified cameras share one orientation");

    // Frame 0: 16 847 of the 61 040 points ahead of the scanner (x > 0) land inside image_02.
    let (cloud, image) = d.frame(0, 2).unwrap();
    assert_eq!((image.width, image.height), (1242, 375));
    assert!((111_000..123_000).contains(&cloud.points.len()), "{} points", cloud.points.len());
    assert!(cloud.points.iter().all(|p| (0.0..=1.0).contains(&p.intensity)), "reflectance 0–1");
    let k = &cam2.intrinsics;
    let ahead: Vec<_> = cloud.points.iter().filter(|p| p.x > 0.0).collect();
    let inside = ahead
        .iter()
        .filter(|p| {
            let c = cam2.reference_t_camera_lidar * Point3::new(p.x as f64, p.y as f64, p.z as f64);
            let (u, v) = (k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy);
            c.z > 0.0 && (0.0..k.width as f64).contains(&u) && (0.0..k.height as f64).contains(&v)
        })
        .count();
    assert_eq!(ahead.len(), 61_040);
    assert!((16_800..16_900).contains(&inside), "{inside} of {} inside image_02", ahead.len());
    assert_eq!(calib::io::read_cloud(&d.dir.join("velodyne_points/data/0000000000.bin")).unwrap().points, cloud.points);

    let e = d.frame(13, 2).unwrap_err().to_string();
    assert!(e.contains("frame 13") && e.contains("0..=12"), "{e}");
    assert!(d.camera(1).unwrap_err().to_string().contains("2 (left) and 3 (right)"));
}

#[test]
fn the_velodyne_rings_come_from_the_read_out_order_and_the_reflectance_is_scaled() {
    // The .bin has no ring field; the lasers are read out one by one, each a revolution from −π to +π, so the
    // ring is the count of azimuth wraps. Elevation clustering finds nothing on an HDL-64E (its lasers' elevations
    // spread with range), the read-out order finds all 64 (65 pieces: the first laser is cut at the scan's start).
    let d = drive();
    let (cloud, _) = d.frame(0, 2).unwrap();
    assert!(cloud.has_rings());
    let cfg = calib::CalibConfig::default();
    let rings = calib::rings::rings(&cloud, &cfg.rings);
    assert_eq!(rings.len(), 65, "rings from the read-out order");
    let mut no_index = cloud.clone();
    no_index.points.iter_mut().for_each(|p| p.ring = calib::NO_RING);
    assert!(calib::rings::rings(&no_index, &cfg.rings).is_empty(), "the elevations alone do not cluster");
    // Each ring's points lie at one elevation within ~1.2° (the laser's range-dependent spread), and neighbouring
    // rings step down.
    let elev = |i: usize| {
        let p = &cloud.points[i];
        f64::from(p.z).atan2(f64::from(p.x).hypot(f64::from(p.y))).to_degrees()
    };
    let medians: Vec<f64> = rings
        .iter()
        .map(|r| {
            let mut e: Vec<f64> = r.iter().map(|&i| elev(i)).collect();
            e.sort_by(f64::total_cmp);
            e[e.len() / 2]
        })
        .collect();
    assert!(medians[1] > 1.5 && medians[64] < -22.0, "top {} bottom {}", medians[1], medians[64]);
    // Reflectance 0–1 is found as such and brought to the thresholds' 0–255.
    let (n, unit) = cloud.normalised();
    assert_eq!(unit, calib::IntensityUnit::Unit);
    assert!(n.points.iter().any(|p| p.intensity > 200.0));
    let f = calib::extract_features(&cloud, &cfg, true).unwrap();
    assert_eq!((f.rings, f.intensity_unit), (65, Some(calib::IntensityUnit::Unit)));
    assert!(
        f.dense.len() > 5000 && f.intensity > 500,
        "{} dense steps, {} intensity edges",
        f.dense.len(),
        f.intensity
    );
}

fn frames(d: &KittiDrive, range: std::ops::RangeInclusive<usize>, camera: u8) -> Vec<(calib::Cloud, calib::io::Gray)> {
    range
        .map(|i| {
            let (cloud, image) = d.frame(i, camera).unwrap();
            (cloud, calib::io::Gray::from_image(&image).unwrap())
        })
        .collect()
}

#[test]
fn five_frames_hold_the_rotation_and_refuse_a_translation_they_do_not_fix() {
    // The edges alone (no stereo depth: the ablation of the test below).
    // Five scan/image pairs (frames 0–4, camera 2) from the dataset's calibration: the joint dense search keeps the
    // rotation within 0.2° of it. The translation is searched too, but along camera x the score has no peak once
    // the rotation is re-optimised (a shift across the view of far edges is a turn), so the result is not
    // `converged` and says which axis: what the CLI turns into "cannot decide … the old calibration stays".
    let d = drive();
    let cam = d.camera(2).unwrap();
    let cfg = calib::CalibConfig::default();
    let f = frames(&d, 0..=4, 2);
    let reference = cam.reference_t_camera_lidar;
    let (r, feats, _) =
        calib::solve::calibrate_frames(&f, &cam.intrinsics, &reference, &cfg, true, None, &|_, _| {}).unwrap();
    let deg = r.t_camera_lidar.rotation.angle_to(&reference.rotation).to_degrees();
    let cm = 100.0 * (r.t_camera_lidar.translation.vector - reference.translation.vector).norm();
    eprintln!(
        "5 frames from the reference: {deg:.3}° {cm:.1} cm, σ {:?}, checks: {}",
        r.translation_sigma_m,
        r.failed_checks()
    );
    assert_eq!((r.frames, feats.len()), (5, 5));
    assert!(deg < 0.2, "{deg}°");
    assert!(r.translation_sigma_m.iter().all(|s| s.is_finite() && *s < 0.05), "{:?}", r.translation_sigma_m);
    assert!(!r.converged && r.failed_checks().contains("camera x"), "{}", r.failed_checks());
    // The checks that passed are the basin's: a strict, sharp peak the halves come back to.
    for name in ["strict peak", "held-out halves", "sharp peak", "within the guess's uncertainty"] {
        assert!(r.checks.iter().any(|c| c.name == name && c.passed), "{name}: {:?}", r.checks);
    }
}

/// The translation along the optical axis from the rectified stereo pair (calib::depth): at the dataset's
/// calibration the LiDAR's depths and the pair's disparities agree within their σ (the pair's own constant
/// disparity offset, −0.75 px on this day's rectification, profiled out: read as an axis offset it would be 35
/// cm); a guess moved 20 cm or 15 cm along the axis is measured as moved within 5 cm, for either camera (only the
/// surfaces facing the camera say so: the road, parallel to the axis, cannot); and a calibration from a guess
/// 15 cm off along the axis and 1.5° turned is never written wrong.
#[test]
fn the_stereo_pair_measures_the_optical_axis_the_edges_cannot() {
    use nalgebra::{Isometry3, UnitQuaternion, Vector3};
    let d = drive();
    let cfg = calib::CalibConfig::default();
    for camera in [2u8, 3] {
        let cam = d.camera(camera).unwrap();
        let depth: Vec<_> = (0..=4).map(|i| d.depth_frame(i, camera).unwrap()).collect();
        let proj = calib::solve::Projector::new(&cam.intrinsics);
        let r = cam.reference_t_camera_lidar;
        let at = |dz: f64| {
            let t = Isometry3::from_parts((r.translation.vector + Vector3::z() * dz).into(), r.rotation);
            calib::depth::optical_axis_offset(&depth, &proj, &t, &cfg.depth).unwrap()
        };
        let o = at(0.0);
        eprintln!(
            "camera {camera} at the reference: {:+.1} cm ± {:.1} cm, {} of {} matched, disparity offset {:+.2} px, per \
             frame {:?}",
            100.0 * o.offset_m,
            100.0 * o.sigma_m,
            o.matches,
            o.tried,
            o.disparity_offset_px,
            o.per_frame_m
        );
        // At the reference: consistent with it, and honest about how little the street's camera-facing surfaces
        // give (σ 3–4 cm over 5 frames, more than the check's 2 cm: the run then cannot decide the axis).
        assert!(o.matches > 5000 && o.sigma_m < 0.06 && o.offset_m.abs() <= 3.0 * o.sigma_m, "{o:?}");
        assert!((o.disparity_offset_px + 0.75).abs() < 0.2, "{} px", o.disparity_offset_px);
        for dz in [-0.2, 0.15] {
            let s = at(dz);
            eprintln!(
                "camera {camera} moved {dz}: {:+.3} ± {:.3} m, c {:+.2} px",
                s.offset_m, s.sigma_m, s.disparity_offset_px
            );
            assert!((s.offset_m - o.offset_m - dz).abs() < 0.05, "moved {dz} m, measured {:+.3} m", s.offset_m);
        }
    }
    let cam = d.camera(2).unwrap();
    let r = cam.reference_t_camera_lidar;
    let depth: Vec<_> = (0..=4).map(|i| d.depth_frame(i, 2).unwrap()).collect();
    let turn = UnitQuaternion::from_scaled_axis(Vector3::new(0.6, -1.0, 0.4).normalize() * 1.5f64.to_radians());
    let init = Isometry3::from_parts((r.translation.vector + Vector3::new(0.0, 0.0, 0.15)).into(), turn * r.rotation);
    let f = frames(&d, 0..=4, 2);
    let (res, _, _) =
        calib::solve::calibrate_frames(&f, &cam.intrinsics, &init, &cfg, true, Some(&depth), &|_, _| {}).unwrap();
    let dv = res.t_camera_lidar.translation.vector - r.translation.vector;
    let deg = res.t_camera_lidar.rotation.angle_to(&r.rotation).to_degrees();
    eprintln!(
        "from 1.5°/15 cm along the axis: {deg:.3}°, off by {:.1?} cm (camera x y z), converged {}: {}",
        (dv * 100.0).as_slice(),
        res.converged,
        res.failed_checks()
    );
    assert!(!res.depth.is_empty() && res.checks.iter().any(|c| c.name == "optical axis from depth"));
    assert!(!res.converged || (deg <= 1.0 && dv.norm() <= 0.1), "written wrong: {deg:.3}° {:.3} m", dv.norm());
}
