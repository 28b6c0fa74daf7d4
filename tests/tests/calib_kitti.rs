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
