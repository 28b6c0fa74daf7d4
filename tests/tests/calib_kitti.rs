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
        calib::solve::calibrate_frames(&f, &cam.intrinsics, &reference, &cfg, true, &|_, _| {}).unwrap();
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
