//! One calibration of one cloud–image pair, end to end (`calib::calibrate`: image edges, LiDAR edges, pose search,
//! multi-start refinement, statistics): the goal is ≤ 10 s. The pair is the synthetic calibration corner
//! (`config/worlds/calib_corner.toml`) seen by the simulator's Mid-70 for 5 s (≈490 000 points) and its 640×480 head
//! camera, from the true extrinsic turned by 2° and moved by 5 cm.

use std::path::Path;

use calib::io::Gray;
use calib::{CalibConfig, Cloud};
use criterion::{Criterion, criterion_group, criterion_main};
use hil_sim::sensors::{HeadCamera, Mid70, MotionSource, Scene, SensorsConfig, World};
use kinematics::JointVector;
use msgs::{Image, ImageEncoding, Stamp};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

struct Standing(Isometry3<f64>);

impl MotionSource for Standing {
    fn t_world_base(&self, _t: f64) -> Isometry3<f64> {
        self.0
    }
    fn joints(&self, _t: f64) -> JointVector {
        JointVector::ZERO
    }
}

fn bench(c: &mut Criterion) {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let world = World::load(&root.join("config/worlds/calib_corner.toml")).expect("world");
    let scene = Scene::new(&world);
    let model = kinematics::default_model().expect("model");
    let mut cfg = SensorsConfig::default();
    cfg.camera.supersample = 2;
    let foot = model.t_base_foot(kinematics::Side::Left, &JointVector::ZERO);
    let base =
        Isometry3::from_parts(Translation3::new(0.0, 0.0, -foot.translation.vector.z), UnitQuaternion::identity());
    let lidar = Mid70::new(&cfg.lidar).expect("lidar");
    let frames: Vec<msgs::LidarFrame> =
        (0..50).map(|k| lidar.scan(k, Stamp(0), &scene, &world, &Standing(base), &model.t_base_lidar(), 7)).collect();
    let cloud = Cloud::from_static_frames(&frames);
    let cam = HeadCamera::new(&cfg.camera, &cfg.depth).expect("camera");
    let f = cam.render(&scene, &world, &(base * model.t_base_camera(0.0, 0.0)), 0, 11, false);
    let k = *cam.intrinsics();
    let image = Image::new(Stamp(0), "camera", k.width, k.height, ImageEncoding::Rgb8, f.rgb).expect("image");
    let gray = Gray::from_image(&image).expect("rgb");
    let truth = model.t_camera_lidar(0.0, 0.0);
    let dr = UnitQuaternion::from_scaled_axis(Vector3::new(1.0, -1.0, 0.5).normalize() * 2f64.to_radians());
    let init = Isometry3::from_parts(
        (truth.translation.vector + Vector3::new(0.03, -0.03, 0.025)).into(),
        dr * truth.rotation,
    );
    let ccfg = CalibConfig::default();
    let quiet = |_: &str, _: f64| {};
    let mut g = c.benchmark_group("calibrate");
    g.sample_size(10);
    g.bench_function("corner_490k_points_640x480", |b| {
        b.iter(|| {
            let r = calib::calibrate(&cloud, &gray, &k, &init, &ccfg, true, &quiet).expect("calibrates");
            assert!(r.converged);
            r
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
