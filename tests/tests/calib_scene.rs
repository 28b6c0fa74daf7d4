//! Synthetic calibration scenes from the simulator with the true extrinsic, shared by the `calib_*` tests
//! (included with `#[path]`; as its own test binary it holds no tests).

#![allow(dead_code)]

use calib::Cloud;
use calib::io::Gray;
use hil_sim::sensors::{HeadCamera, Mid70, MotionSource, Scene, SensorsConfig, World};
use kinematics::{JointVector, RobotModel};
use msgs::{CameraIntrinsics, Image, ImageEncoding, Stamp};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

/// The robot standing still at a fixed pose.
pub struct Standing(pub Isometry3<f64>);

impl MotionSource for Standing {
    fn t_world_base(&self, _t: f64) -> Isometry3<f64> {
        self.0
    }
    fn joints(&self, _t: f64) -> JointVector {
        JointVector::ZERO
    }
}

pub struct SynthScene {
    pub world: World,
    pub scene: Scene,
    pub model: RobotModel,
    pub cfg: SensorsConfig,
    pub t_world_base: Isometry3<f64>,
    pub cloud: Cloud,
    pub image: Image,
    pub gray: Gray,
    pub intrinsics: CameraIntrinsics,
    pub truth: Isometry3<f64>,
}

pub fn workspace_file(rel: &str) -> std::path::PathBuf {
    humanoid_tests::workspace_root().join(rel)
}

/// Standing at (x, y) with heading `yaw` in `world_file`; `frames` LiDAR frames (0.1 s each) and one image with
/// `supersample`² rays a pixel, head joints at zero.
pub fn build(world_file: &str, x: f64, y: f64, yaw: f64, frames: u64, supersample: u32) -> SynthScene {
    let world = World::load(&workspace_file(world_file)).expect("world loads");
    let scene = Scene::new(&world);
    let model = kinematics::default_model().expect("model");
    let mut cfg = SensorsConfig::default();
    cfg.camera.supersample = supersample;
    let foot = model.t_base_foot(kinematics::Side::Left, &JointVector::ZERO);
    let t_world_base = Isometry3::from_parts(
        Translation3::new(x, y, -foot.translation.vector.z),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    );
    let lidar = Mid70::new(&cfg.lidar).expect("lidar");
    let motion = Standing(t_world_base);
    let t_base_lidar = model.t_base_lidar();
    let scans: Vec<msgs::LidarFrame> =
        (0..frames).map(|k| lidar.scan(k, Stamp(0), &scene, &world, &motion, &t_base_lidar, 7)).collect();
    let cloud = Cloud::from_static_frames(&scans);
    let cam = HeadCamera::new(&cfg.camera, &cfg.depth).expect("camera");
    let t_world_camera = t_world_base * model.t_base_camera(0.0, 0.0);
    let f = cam.render(&scene, &world, &t_world_camera, 0, 11, false);
    let intrinsics = *cam.intrinsics();
    let image = Image::new(Stamp(0), "camera", intrinsics.width, intrinsics.height, ImageEncoding::Rgb8, f.rgb)
        .expect("image size");
    let gray = Gray::from_image(&image).expect("rgb");
    let truth = model.t_camera_lidar(0.0, 0.0);
    SynthScene { world, scene, model, cfg, t_world_base, cloud, image, gray, intrinsics, truth }
}

/// Rotation (deg) and translation (m) between two extrinsics.
pub fn errors(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    (a.rotation.angle_to(&b.rotation).to_degrees(), (a.translation.vector - b.translation.vector).norm())
}

/// `truth` perturbed by `deg` about a random axis and `m` in a random direction (deterministic per `seed`).
pub fn perturb(truth: &Isometry3<f64>, deg: f64, m: f64, seed: u64) -> Isometry3<f64> {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut unit = || {
        let v = Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        if v.norm() < 1e-3 { Vector3::x() } else { v.normalize() }
    };
    let (a, b) = (unit(), unit());
    let dr = UnitQuaternion::from_scaled_axis(a * deg.to_radians());
    Isometry3::from_parts((truth.translation.vector + b * m).into(), dr * truth.rotation)
}
