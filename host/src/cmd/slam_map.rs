//! `humanoid slam map`: the Gaussian splatting map from a recording (the humanoid paper §3).
//!
//! The recording is streamed in log order. The camera pose prior is the odometry's `T_world_base` (the
//! LiDAR-inertial odometry run here, or a TUM trajectory given with `--poses`) interpolated to the image's stamp,
//! through the head chain at that time (`/joint_states` → kinematics) and `/tf_static`'s head → camera:
//! `T_world_camera = T_world_base · T_base_head(q_head) · T_head_camera`. `D_real` is the odometry's local map
//! (`map_points_near`; with `--poses`, the last second of LiDAR frames put into the world at each point's time)
//! projected into that camera. An image waits until a LiDAR frame ends after it, so the prior is interpolated, not
//! extrapolated. Every n-th image is held out (tracked, not mapped) and rendered to `heldout/<stamp_ns>.png`, beside
//! `heldout/compare_<stamp_ns>.png` (render, real image, error image with its scale, PSNR and SSIM). A cut
//! recording (a killed run's `.part`) is used up to its damage.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use kinematics::{Joint, RobotModel};
use msgs::convert::{pose_from_ros, stamp_of, transform_from_ros};
use msgs::ros::{nav_msgs, sensor_msgs, tf2_msgs};
use msgs::{
    CameraIntrinsics, Image, ImuSample, JointStateSample, LidarFrame, Recording, Stamp, Trajectory, frames, topics,
};
use nalgebra::{Isometry3, Point3};
use serde_json::{Value, json};
use slam::gs::{
    DepthNoise, DepthSensor, Frame, FusionStats, GsSlam, PinholeCamera, PipelineOptions, Renderer, depth_into_colour,
    fuse_depth, project_depth, rectify_rgb,
};

#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("input").required(true).args(["bag", "rgbd"])))]
pub struct MapArgs {
    /// The recording (MCAP, ROS 2 profile): /camera/image_raw/compressed (or raw), /camera/camera_info, full LiDAR
    /// frames on /livox/lidar (an older recording's /lidar/points), /imu/data, /joint_states, /tf_static, the depth
    /// camera's /camera/depth where recorded (and /ground_truth/odom, used only to report pose errors).
    #[arg(long)]
    pub(super) bag: Option<PathBuf>,
    /// A real RGB-D sequence instead of a recording: a 7-Scenes folder (frame-XXXXXX.color.*, .depth.png, .pose.txt)
    /// or a TUM RGB-D folder (rgb.txt, depth.txt, groundtruth.txt). The prior is the data set's poses (perturbed by
    /// --prior-noise), --poses (a TUM trajectory of the camera), or none with --no-odometry (the map's own tracking).
    #[arg(long)]
    pub(super) rgbd: Option<PathBuf>,
    /// With --rgbd: each prior pose moved by this translation (m) and rotation (deg), in random directions drawn
    /// from --seed, e.g. `0.02,0.6`.
    #[arg(long, value_delimiter = ',')]
    pub(super) prior_noise: Option<Vec<f64>>,
    /// With --rgbd: how tracking starts from the prior: `pose` (where the prior puts the camera) or `motion` (the
    /// prior's motion since the last frame, applied to where tracking put that frame: how an odometry is used, and
    /// robust to a jump in a reference track, 7-Scenes' 3.6 cm at frame 122).
    #[arg(long, value_enum, default_value = "pose")]
    pub(super) prior_as: PriorAs,
    /// The seed of --prior-noise.
    #[arg(long, default_value_t = 42)]
    pub(super) seed: u64,
    /// Where `D_real` comes from in a recording: `auto` (the LiDAR fused with /camera/depth where the recording has
    /// it, else the LiDAR), `lidar`, `camera` (the depth camera alone: the LiDAR off), `fused`.
    #[arg(long, value_enum, default_value = "auto")]
    pub(super) depth: DepthChoice,
    /// With --rgbd: the colour camera's pinhole `fx,fy,cx,cy` in place of the data set's.
    #[arg(long, value_delimiter = ',')]
    pub(super) colour_intrinsics: Option<Vec<f64>>,
    /// With --rgbd: the depth camera's own pinhole `fx,fy,cx,cy`, where it is not the colour camera's (7-Scenes'
    /// colour and depth are not registered; the data set documents one K for both).
    #[arg(long, value_delimiter = ',')]
    pub(super) depth_intrinsics: Option<Vec<f64>>,
    /// With --rgbd: the depth camera in the colour camera, `x,y,z,roll,pitch,yaw` (m, rad): where the depth is not
    /// registered, it is reprojected into the colour camera through this.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    pub(super) depth_extrinsic: Option<Vec<f64>>,
    /// Every n-th mapped frame is also rendered from the final map at its tracked pose and scored: the training-view
    /// figures SplaTAM and MonoGS publish, reported apart from the held-out ones (0 = none).
    #[arg(long, default_value_t = 5)]
    pub(super) train_eval_every: usize,
    /// Output folder: map.ply, heldout/<stamp_ns>.png (the render), heldout/compare_<stamp_ns>.png (render, real
    /// image and their difference side by side), summary.json.
    #[arg(long)]
    pub(super) out_dir: PathBuf,
    /// Every n-th camera frame is held out: tracked, never mapped, rendered and scored (0 = none).
    #[arg(long, default_value_t = 8)]
    pub(super) holdout_every: usize,
    /// Image scale (0.5 = half resolution).
    #[arg(long, default_value_t = 1.0)]
    pub(super) scale: f64,
    /// Map parameters (default: the shipped gs.toml; see `humanoid config list`).
    #[arg(long)]
    pub(super) config: Option<PathBuf>,
    /// Robot model (head chain; default: the shipped robot.toml).
    #[arg(long)]
    pub(super) robot: Option<PathBuf>,
    /// Odometry parameters (default: the shipped lio.toml).
    #[arg(long)]
    pub(super) lio_config: Option<PathBuf>,
    /// Use this TUM trajectory of T_world_base (e.g. from `humanoid slam odom`) as the prior instead of running
    /// the odometry.
    #[arg(long)]
    pub(super) poses: Option<PathBuf>,
    /// Table 5 ablation: no odometry prior (constant-velocity prediction, 60 tracking iterations).
    #[arg(long)]
    pub(super) no_odometry: bool,
    /// Table 5 ablation: λ1, λ2 not scaled by σ(x).
    #[arg(long)]
    pub(super) no_adaptive_weight: bool,
    /// Run the full method and both ablations and print Table 5.
    #[arg(long)]
    pub(super) ablations: bool,
    /// Stop after this many camera frames.
    #[arg(long)]
    pub(super) max_frames: Option<usize>,
    /// Print the summary as JSON (no progress bar).
    #[arg(long)]
    pub(super) json: bool,
}

/// How a prior is used (`--prior-as`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(super) enum PriorAs {
    Pose,
    Motion,
}

/// Where `D_real` comes from (`--depth`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub(super) enum DepthChoice {
    Auto,
    Lidar,
    Camera,
    Fused,
}

impl DepthChoice {
    fn name(self) -> &'static str {
        match self {
            DepthChoice::Auto => "auto",
            DepthChoice::Lidar => "lidar",
            DepthChoice::Camera => "camera",
            DepthChoice::Fused => "fused",
        }
    }
}

/// What the first pass finds in the recording.
struct BagInfo {
    intrinsics: CameraIntrinsics,
    t_head_camera: Isometry3<f64>,
    t_base_lidar: Isometry3<f64>,
    t_base_imu: Isometry3<f64>,
    /// (stamp, pan, tilt).
    head: Vec<(Stamp, f64, f64)>,
    truth: Option<Trajectory>,
    images: usize,
}

/// The first pass over the recording (it warns, once, when the file is cut; the second pass is quiet).
fn scan_bag(rec: &Recording, model: &RobotModel) -> Result<BagInfo> {
    let mut info = BagInfo {
        intrinsics: CameraIntrinsics { width: 0, height: 0, fx: 0.0, fy: 0.0, cx: 0.0, cy: 0.0, distortion: [0.0; 5] },
        t_head_camera: model.t_head_camera(),
        t_base_lidar: model.t_base_lidar(),
        t_base_imu: model.t_base_imu(),
        head: Vec::new(),
        truth: None,
        images: 0,
    };
    let mut have_info = false;
    let mut truth = Trajectory::new(frames::WORLD, frames::BASE);
    let wanted = [
        topics::CAMERA_INFO.name,
        topics::CAMERA_IMAGE_COMPRESSED.name,
        topics::CAMERA_IMAGE.name,
        topics::TF_STATIC.name,
        topics::JOINT_STATES.name,
        topics::GROUND_TRUTH.name,
    ];
    for m in rec.messages_on(&wanted)? {
        match m.topic.as_str() {
            t if t == topics::CAMERA_INFO.name && !have_info => {
                let ci: sensor_msgs::CameraInfo = m.decode()?;
                info.intrinsics = CameraIntrinsics::from_camera_info(&ci)?;
                have_info = true;
            }
            t if topics::is_camera_colour(t) => info.images += 1,
            t if t == topics::TF_STATIC.name => {
                let tf: tf2_msgs::TFMessage = m.decode()?;
                for t in &tf.transforms {
                    let x = transform_from_ros(&t.transform);
                    match (t.header.frame_id.as_str(), t.child_frame_id.as_str()) {
                        (frames::HEAD, frames::CAMERA) => info.t_head_camera = x,
                        (frames::BASE, frames::LIDAR) => info.t_base_lidar = x,
                        (frames::BASE, frames::IMU) => info.t_base_imu = x,
                        _ => {}
                    }
                }
            }
            t if t == topics::JOINT_STATES.name => {
                let js = JointStateSample::from_ros(&m.decode::<sensor_msgs::JointState>()?)?;
                if let (Some(p), Some(t)) =
                    (js.position_of(Joint::HeadPan.name()), js.position_of(Joint::HeadTilt.name()))
                {
                    info.head.push((js.stamp, p, t));
                }
            }
            t if t == topics::GROUND_TRUTH.name => {
                let o: nav_msgs::Odometry = m.decode()?;
                truth.push(stamp_of(&o.header), pose_from_ros(&o.pose.pose));
            }
            _ => {}
        }
    }
    if !have_info {
        bail!("{}: no {} message", rec.path().display(), topics::CAMERA_INFO.name);
    }
    info.head.sort_by_key(|h| h.0);
    info.truth = (!truth.is_empty()).then_some(truth);
    Ok(info)
}

/// Head pan and tilt at `t`, linear between the joint-state samples (held at the ends; 0 with none).
fn head_at(head: &[(Stamp, f64, f64)], t: Stamp) -> (f64, f64) {
    let i = head.partition_point(|h| h.0 <= t);
    match (i.checked_sub(1).and_then(|k| head.get(k)), head.get(i)) {
        (Some(a), Some(b)) => {
            let s = (t - a.0) as f64 / ((b.0 - a.0) as f64).max(1.0);
            (a.1 + s * (b.1 - a.1), a.2 + s * (b.2 - a.2))
        }
        (Some(a), None) => (a.1, a.2),
        (None, Some(b)) => (b.1, b.2),
        (None, None) => (0.0, 0.0),
    }
}

/// A TUM trajectory (`t x y z qx qy qz qw`, seconds) as the prior: `slam::eval::traj` reads it (the one TUM reader).
pub(super) fn read_tum(path: &Path) -> Result<Trajectory> {
    let poses = slam::eval::traj::read_tum(path)?;
    if poses.len() < 2 {
        bail!("{}: fewer than two poses", path.display());
    }
    let mut tr = Trajectory::new(frames::WORLD, frames::BASE);
    for (t, pose) in poses {
        tr.push(t, pose);
    }
    Ok(tr)
}

/// Where the prior and `D_real` come from.
enum Prior {
    Odometry(Box<slam::lio::Lio>),
    /// A given trajectory and a window of LiDAR frames in the world.
    Poses {
        traj: Trajectory,
        window: VecDeque<(Stamp, Vec<Point3<f32>>)>,
    },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) enum Variant {
    Full,
    NoOdometry,
    NoAdaptiveWeight,
}

impl Variant {
    pub(super) fn label(self) -> &'static str {
        match self {
            Variant::Full => "Full method",
            Variant::NoOdometry => "Without LiDAR odometry",
            Variant::NoAdaptiveWeight => "Without adaptive weight",
        }
    }
}

pub(super) fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

fn write_png(path: &Path, w: usize, h: usize, rgb: &[f32]) -> Result<()> {
    let img = image::RgbImage::from_raw(w as u32, h as u32, Frame::rgb8(rgb)).context("image size")?;
    let tmp = path.with_extension("png.tmp");
    img.save_with_format(&tmp, image::ImageFormat::Png).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("renaming {}", tmp.display()))?;
    Ok(())
}

/// One held-out frame's comparison: the render, the real image and their absolute difference (mean over the colour
/// channels, on a colour scale up to its 99th percentile), with PSNR and SSIM in the title.
fn compare_png(path: &Path, w: usize, h: usize, e: &slam::gs::HeldoutEval) -> Result<()> {
    use crate::plot::{self, magnitude_colour};
    let to_img = |rgb: &[f32]| image::RgbImage::from_raw(w as u32, h as u32, Frame::rgb8(rgb)).context("image size");
    let (render, real) = (to_img(&e.render)?, to_img(&e.target)?);
    let diff: Vec<f32> = e
        .render
        .chunks_exact(3)
        .zip(e.target.chunks_exact(3))
        .map(|(a, b)| (a.iter().zip(b).map(|(x, y)| (x - y).abs()).sum::<f32>() / 3.0).min(1.0))
        .collect();
    let mut sorted = diff.clone();
    sorted.sort_by(f32::total_cmp);
    let p99 = sorted.get(sorted.len() * 99 / 100).copied().unwrap_or(0.0);
    // A round top for the scale, at least 0.05 so a near-perfect render does not show its noise as errors.
    let top = ((f64::from(p99) * 20.0).ceil() / 20.0).max(0.05);
    let mut err_img = image::RgbImage::new(w as u32, h as u32);
    for (px, d) in err_img.pixels_mut().zip(&diff) {
        let c = magnitude_colour(f64::from(*d) / top);
        *px = image::Rgb([c.0, c.1, c.2]);
    }
    let ssim = e.ssim.map_or("n/a".into(), |s| format!("{s:.3}"));
    let title = format!(
        "held-out frame, stamp {:.3} s: PSNR {:.2} dB, SSIM {ssim} (render against the real image)",
        e.stamp_ns as f64 * 1e-9,
        e.psnr_db
    );
    let scale = 560.0 / w as f64;
    let (pw, ph) = ((w as f64 * scale) as u32 + 80, (h as f64 * scale) as u32 + 95);
    let bar_w = 150;
    plot::draw_png(path, (3 * pw + bar_w, ph + 50), |root| {
        let body = plot::title(&root.margin(8, 0, 0, 0), &title)?;
        let (a, rest) = body.split_horizontally(pw);
        let (b, rest) = rest.split_horizontally(pw);
        let (c, bar) = rest.split_horizontally(pw);
        plot::image_chart(&a, "render from the map", &render)?;
        plot::image_chart(&b, "real image", &real)?;
        plot::image_chart(&c, "|render − real| (0..1, mean of R, G, B)", &err_img)?;
        plot::colour_bar(&bar.margin(40, 40, 10, 10), "|difference|", (0.0, top), &magnitude_colour)
    })
}

/// Mean translation (cm) and rotation (deg) of (m, rad) pose errors.
pub(super) fn pose_errors_json(v: &[(f64, f64)]) -> Value {
    json!({
        "trans_cm": mean(&v.iter().map(|e| e.0 * 100.0).collect::<Vec<_>>()),
        "rot_deg": mean(&v.iter().map(|e| e.1.to_degrees()).collect::<Vec<_>>()),
    })
}

pub(super) fn pose_error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let d = a.inverse() * b;
    (d.translation.vector.norm(), d.rotation.angle())
}

/// What a variant collects while its frames go through the map (the recording's and the data sets' alike).
#[derive(Default)]
pub(super) struct Acc {
    pub frames: usize,
    pub heldout: usize,
    pub skipped: usize,
    pub ms_track: Vec<f64>,
    pub ms_map: Vec<f64>,
    pub err_prior: Vec<(f64, f64)>,
    pub err_tracked: Vec<(f64, f64)>,
    pub align: Option<Isometry3<f64>>,
    /// The tracked camera poses of the frames tracking did not lose (for the ATE against the data set's).
    pub tracked: Vec<(Stamp, Isometry3<f64>)>,
    /// Per frame: what tracking saw (the summary's `per_frame`, where a lost track shows first).
    pub per_frame: Vec<Value>,
    pub fusion: FusionStats,
    /// Frames tracking lost (not mapped), and the first of them.
    pub lost: usize,
    pub first_lost: Option<i64>,
}

impl Acc {
    pub fn add_fusion(&mut self, s: &FusionStats) {
        self.fusion.fused += s.fused;
        self.fusion.conflicting += s.conflicting;
        self.fusion.lidar_only += s.lidar_only;
        self.fusion.camera_only += s.camera_only;
    }

    /// Counts one processed frame's report.
    pub fn add(&mut self, rep: &slam::gs::FrameReport) {
        self.frames += 1;
        if let Some(tr) = &rep.track {
            self.ms_track.push(tr.ms);
        }
        if rep.map.is_some() {
            self.ms_map.push(rep.ms_mapping);
        }
        if rep.heldout {
            self.heldout += 1;
        }
        if rep.lost {
            if self.lost == 0 {
                tracing::warn!(
                    "tracking lost the frame at {:.3} s (its loss is far above the recent frames'): it is not mapped",
                    rep.stamp_ns as f64 * 1e-9
                );
            }
            self.lost += 1;
            self.first_lost.get_or_insert(rep.stamp_ns);
        }
        if !rep.lost {
            self.tracked.push((Stamp(rep.stamp_ns), rep.t_world_camera));
        }
        let moved = pose_error(&rep.t_world_camera_initial, &rep.t_world_camera);
        self.per_frame.push(json!({
            "stamp_ns": rep.stamp_ns,
            "heldout": rep.heldout,
            "lost": rep.lost,
            "masked_pixels": rep.track.as_ref().map(|t| t.masked_pixels),
            "track_loss": rep.track.as_ref().map(|t| [t.loss_initial, t.loss_final]),
            "track_moved_cm_deg": [moved.0 * 100.0, moved.1.to_degrees()],
            "gaussians_added": rep.map.as_ref().map(|m| m.added),
        }));
    }
}

/// The end of a variant, whatever its input: the final refinement, the held-out frames and the kept training views
/// rendered and scored (held-out renders and comparisons written), map.ply; the summary's common fields.
pub(super) fn finish_variant(
    slam: &mut GsSlam,
    acc: &Acc,
    out_dir: &Path,
    heldout_dir: &Path,
    camera: &PinholeCamera,
) -> Result<serde_json::Map<String, Value>> {
    let ms_final_refine = slam.finish();
    let (mut psnr, mut ssim, mut per_frame) = (Vec::new(), Vec::new(), Vec::new());
    for e in slam.evaluate_heldout() {
        psnr.push(e.psnr_db);
        ssim.extend(e.ssim);
        per_frame.push(json!({ "stamp_ns": e.stamp_ns, "psnr_db": e.psnr_db, "ssim": e.ssim }));
        write_png(&heldout_dir.join(format!("{}.png", e.stamp_ns)), camera.width, camera.height, &e.render)?;
        let compare = heldout_dir.join(format!("compare_{}.png", e.stamp_ns));
        compare_png(&compare, camera.width, camera.height, &e)
            .with_context(|| format!("drawing {}", compare.display()))?;
    }
    let train = slam.evaluate_training_views();
    let train_psnr: Vec<f64> = train.iter().map(|e| e.psnr_db).collect();
    let train_ssim: Vec<f64> = train.iter().filter_map(|e| e.ssim).collect();
    let map_path = out_dir.join("map.ply");
    slam::gs::ply::write_ply(&slam.mapper.gaussians, &map_path)?;
    let cfg = &slam.cfg;
    let f = acc.fusion;
    let out = json!({
        "resolution": [camera.width, camera.height],
        "frames": acc.frames,
        "heldout_frames": acc.heldout,
        "mapped_frames": acc.ms_map.len(),
        "lost_frames": acc.lost,
        "first_lost_stamp_ns": acc.first_lost,
        "psnr_db": mean(&psnr),
        "ssim": mean(&ssim),
        "lpips": Value::Null,
        "heldout": per_frame,
        "per_frame": acc.per_frame,
        "training_views": {
            "protocol": "mapped frames rendered from the final map at their tracked poses (SplaTAM, MonoGS)",
            "every": slam.opts.train_eval_every,
            "frames": train.len(),
            "psnr_db": mean(&train_psnr),
            "ssim": mean(&train_ssim),
        },
        "depth_pixels": {
            "fused": f.fused, "conflicting": f.conflicting, "lidar_only": f.lidar_only, "camera_only": f.camera_only,
        },
        "gaussians": slam.mapper.gaussians.len(),
        "keyframes": slam.mapper.keyframes.len(),
        "densify_stride": cfg.map.stride_for(camera.width),
        "final_refine_iterations": cfg.map.final_iterations,
        "ms_final_refine": ms_final_refine,
        "map": map_path.display().to_string(),
        "heldout_dir": heldout_dir.display().to_string(),
    });
    match out {
        Value::Object(m) => Ok(m),
        _ => bail!("summary is not an object"),
    }
}

/// The recording and what the first pass found in it, shared by the variants.
struct Bag<'a> {
    rec: &'a Recording,
    info: &'a BagInfo,
    model: &'a RobotModel,
}

fn run_variant(a: &MapArgs, variant: Variant, out_dir: &Path, bar: &ProgressBar, bag: &Bag) -> Result<Value> {
    let (model, info) = (bag.model, bag.info);
    let mut cfg = crate::configs::gs(a.config.as_deref())?;
    if variant == Variant::NoAdaptiveWeight {
        cfg.adaptive_weight = false;
    }
    let opts = PipelineOptions {
        holdout_every: a.holdout_every,
        use_prior: variant != Variant::NoOdometry,
        train_eval_every: a.train_eval_every,
        ..PipelineOptions::default()
    };
    if !(a.scale > 0.0 && a.scale <= 4.0) {
        bail!("--scale {} must be in (0, 4]", a.scale);
    }
    let camera = PinholeCamera::from_intrinsics(&info.intrinsics, a.scale);
    let mut slam = GsSlam::new(cfg.clone(), opts, Renderer::new(camera));
    let heldout_dir = out_dir.join("heldout");
    std::fs::create_dir_all(&heldout_dir).with_context(|| format!("creating {}", heldout_dir.display()))?;

    let mut prior = match &a.poses {
        Some(p) => Prior::Poses { traj: read_tum(p)?, window: VecDeque::new() },
        None => {
            let lio_cfg = crate::configs::lio(a.lio_config.as_deref())?;
            let ext = slam::lio::Extrinsics { t_base_imu: info.t_base_imu, t_base_lidar: info.t_base_lidar };
            Prior::Odometry(Box::new(slam::lio::Lio::new(lio_cfg, ext)?))
        }
    };
    let mut odom = Trajectory::new(frames::WORLD, frames::BASE);
    let mut ms_odometry = Vec::new();
    let mut pending: VecDeque<Image> = VecDeque::new();
    let mut latest: Option<Stamp> = None;

    let mut acc = Acc::default();
    let max_frames = a.max_frames.unwrap_or(usize::MAX);
    let has_depth = bag.rec.count(topics::CAMERA_DEPTH.name) > 0;
    let (use_lidar, use_camera) = match a.depth {
        DepthChoice::Auto => (true, has_depth),
        DepthChoice::Lidar => (true, false),
        DepthChoice::Camera | DepthChoice::Fused if !has_depth => {
            bail!("--depth {}: the recording has no {} messages", a.depth.name(), topics::CAMERA_DEPTH.name)
        }
        DepthChoice::Camera => (false, true),
        DepthChoice::Fused => (true, true),
    };
    let depth_source = match (use_lidar, use_camera) {
        (true, true) => "LiDAR + depth camera (fused by noise model)",
        (false, true) => "depth camera",
        _ => "LiDAR",
    };
    // The recorded depth is registered to the colour image (`/camera/depth`: the colour camera's geometry).
    let sensor_noise = DepthNoise::D435I;
    let depth_sensor = use_camera.then(|| {
        let full = PinholeCamera::from_intrinsics(&info.intrinsics, 1.0);
        DepthSensor::registered(full, cfg.camera_depth_min_m, cfg.camera_depth_max_m, sensor_noise)
    });
    let mut depth_by_stamp: std::collections::HashMap<i64, Image> = std::collections::HashMap::new();

    let mut process =
        |img: &Image, depth_img: Option<&Image>, prior: &Prior, odom: &Trajectory, acc: &mut Acc| -> Result<()> {
            if acc.frames >= max_frames {
                return Ok(());
            }
            let traj = match prior {
                Prior::Odometry(_) => odom,
                Prior::Poses { traj, .. } => traj,
            };
            let Some(t_wb) = traj.at(img.stamp) else {
                acc.skipped += 1;
                return Ok(());
            };
            let (pan, tilt) = head_at(&info.head, img.stamp);
            let t_base_camera = model.t_base_head(pan, tilt) * info.t_head_camera;
            let t_wc = t_wb * t_base_camera;
            let t_cw = t_wc.inverse();
            let points: Vec<Point3<f32>> = match prior {
                Prior::Odometry(lio) => lio.map_points_near(&Point3::from(t_wc.translation.vector), cfg.depth_radius_m),
                Prior::Poses { window, .. } => window.iter().flat_map(|(_, p)| p.iter().copied()).collect(),
            };
            let lidar_depth = || project_depth(&points, &t_cw, &camera, cfg.depth_splat_px);
            let camera_depth = |d: &Image| -> Result<Vec<f32>> {
                let sensor = depth_sensor.as_ref().context("depth sensor")?;
                let m: Vec<f32> = (0..d.height)
                    .flat_map(|v| (0..d.width).map(move |u| (u, v)))
                    .map(|(u, v)| d.depth_m(u, v).unwrap_or(f32::NAN))
                    .collect();
                Ok(depth_into_colour(&m, sensor, &camera)?)
            };
            let (depth, fill_depth_holes) = match (use_lidar, use_camera.then_some(depth_img).flatten()) {
                (true, None) => (lidar_depth(), true),
                (false, Some(d)) => (camera_depth(d)?, false),
                (true, Some(d)) => {
                    let (fused, stats) =
                        fuse_depth(&lidar_depth(), DepthNoise::LIVOX_MID70, &camera_depth(d)?, sensor_noise);
                    acc.add_fusion(&stats);
                    (fused, true)
                }
                (false, None) => {
                    acc.skipped += 1;
                    return Ok(());
                }
            };
            let rgb = rectify_rgb(img, &info.intrinsics, &camera)?;
            let frame = Frame { stamp_ns: img.stamp.nanos(), rgb, depth, camera, fill_depth_holes };
            let rep = slam.process(&frame, &t_wc);
            acc.add(&rep);
            if let Some(gt) = info.truth.as_ref().and_then(|t| t.at(img.stamp)) {
                let gt_wc = gt * t_base_camera;
                // The odometry's world is its own (gravity-aligned at the start): align at the first frame.
                let align = *acc.align.get_or_insert_with(|| gt_wc * rep.t_world_camera.inverse());
                if acc.frames > 1 {
                    acc.err_prior.push(pose_error(&(align * rep.t_world_camera_initial), &gt_wc));
                    acc.err_tracked.push(pose_error(&(align * rep.t_world_camera), &gt_wc));
                }
            }
            bar.inc(1);
            Ok(())
        };

    // Full frames: /livox/lidar, else an older recording's /lidar/points.
    let lidar_topic = bag.rec.full_lidar_topic().unwrap_or(topics::LIDAR).name;
    // The colour images compressed (sim record's and the log's default) or raw.
    let (imu, image) = (topics::IMU.name, bag.rec.colour_topic().unwrap_or(topics::CAMERA_IMAGE.name));
    let t_start = Instant::now();
    let depth_topic = topics::CAMERA_DEPTH.name;
    let mut wanted = vec![imu, lidar_topic, image];
    if use_camera {
        wanted.push(depth_topic);
    }
    // An image's depth has its stamp (the recorder writes both from one render); older ones are dropped once an
    // image after them is processed.
    let take_depth = |stamp: Stamp, depths: &mut std::collections::HashMap<i64, Image>| {
        let d = depths.remove(&stamp.nanos());
        depths.retain(|&t, _| t > stamp.nanos());
        d
    };
    for m in bag.rec.messages_on(&wanted)?.quiet() {
        if acc.frames >= max_frames {
            break;
        }
        match m.topic.as_str() {
            t if t == imu => {
                if let Prior::Odometry(lio) = &mut prior {
                    lio.push_imu(&ImuSample::from_ros(&m.decode::<sensor_msgs::Imu>()?));
                }
            }
            t if t == lidar_topic => {
                let f = LidarFrame::from_pointcloud2(&m.decode::<sensor_msgs::PointCloud2>()?)?;
                let end = f.time_span().map_or(f.stamp, |s| s.1);
                match &mut prior {
                    Prior::Odometry(lio) => match lio.push_lidar(&f) {
                        Ok(Some(o)) => {
                            odom.push(o.stamp, o.t_world_base);
                            ms_odometry.push(o.ms_total);
                            latest = Some(o.stamp);
                        }
                        Ok(None) => {}
                        Err(e) => tracing::warn!("{e}"),
                    },
                    Prior::Poses { traj, window } => {
                        let pts: Vec<Point3<f32>> = f
                            .points
                            .iter()
                            .enumerate()
                            .filter_map(|(i, p)| {
                                let t = f.point_stamp(i)?;
                                let pose = traj.at(t)? * info.t_base_lidar;
                                (p.tag & 0x03 == 0 && p.position().coords.norm() > 0.1)
                                    .then(|| (pose * p.position()).cast())
                            })
                            .collect();
                        window.push_back((end, pts));
                        while window.front().is_some_and(|w| end - w.0 > 1_000_000_000) {
                            window.pop_front();
                        }
                        latest = Some(end);
                    }
                }
                while let Some(img) = pending.front() {
                    if latest.is_none_or(|l| img.stamp > l) {
                        break;
                    }
                    let img = pending.pop_front().context("pending image")?;
                    let d = take_depth(img.stamp, &mut depth_by_stamp);
                    process(&img, d.as_ref(), &prior, &odom, &mut acc)?;
                }
            }
            t if t == image => pending.push_back(m.decode_image()?),
            t if t == depth_topic => {
                let d = m.decode_image()?;
                depth_by_stamp.insert(d.stamp.nanos(), d);
            }
            _ => {}
        }
    }
    for img in std::mem::take(&mut pending) {
        let d = take_depth(img.stamp, &mut depth_by_stamp);
        process(&img, d.as_ref(), &prior, &odom, &mut acc)?;
    }
    let wall_s = t_start.elapsed().as_secs_f64();
    if acc.frames == 0 {
        bail!("no camera frame had a prior pose (odometry not initialised, or --poses does not cover the images)");
    }

    // The final refinement over the keyframes (`map.final_iterations`, 0 = none) before scoring and writing.
    let mut summary = finish_variant(&mut slam, &acc, out_dir, &heldout_dir, &camera)?;
    let ms_odo = if a.poses.is_some() { 0.0 } else { mean(&ms_odometry).unwrap_or(0.0) };
    let ms_track = mean(&acc.ms_track).unwrap_or(0.0);
    let ms_map = mean(&acc.ms_map).unwrap_or(0.0);
    let errs = pose_errors_json;
    let own = json!({
        "variant": variant.label(),
        "prior": match (variant, a.poses.is_some()) {
            (Variant::NoOdometry, _) => "none (constant velocity)",
            (_, true) => "poses (TUM)",
            _ => "odometry",
        },
        "depth_source": depth_source,
        "adaptive_weight": cfg.adaptive_weight,
        "tracking_iterations": if variant == Variant::NoOdometry { slam.opts.no_prior_iterations } else { cfg.track.iterations },
        "skipped_frames": acc.skipped + pending.len(),
        "ms_odometry_per_frame": ms_odo,
        "ms_tracking_per_frame": ms_track,
        "ms_mapping_per_frame": ms_map,
        "table4_s_per_frame": {
            "lidar_inertial_odometry": ms_odo / 1e3,
            "gradient_tracking": ms_track / 1e3,
            "map_update": ms_map / 1e3,
            "total": (ms_odo + ms_track + ms_map) / 1e3,
        },
        "pose_error_vs_truth": info.truth.as_ref().map(|_| json!({
            "prior": errs(&acc.err_prior),
            "tracked": errs(&acc.err_tracked),
        })),
        "wall_s": wall_s,
    });
    if let Value::Object(m) = own {
        summary.extend(m);
    }
    Ok(Value::Object(summary))
}

fn fmt_opt(v: &Value, digits: usize) -> String {
    v.as_f64().map_or("n/a".into(), |x| format!("{x:.digits$}"))
}

pub fn run(a: &MapArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out_dir).with_context(|| format!("creating {}", a.out_dir.display()))?;
    let show = !a.json && std::io::IsTerminal::is_terminal(&std::io::stderr());
    let variants: Vec<Variant> = if a.ablations {
        vec![Variant::NoOdometry, Variant::NoAdaptiveWeight, Variant::Full]
    } else if a.no_odometry {
        vec![Variant::NoOdometry]
    } else if a.no_adaptive_weight {
        vec![Variant::NoAdaptiveWeight]
    } else {
        vec![Variant::Full]
    };
    enum Input {
        Bag(Box<(Recording, BagInfo, RobotModel)>),
        Rgbd(Box<slam::eval::rgbd::RgbdSequence>),
    }
    let input = match (&a.bag, &a.rgbd) {
        (Some(b), None) => {
            if a.prior_noise.is_some()
                || a.depth_intrinsics.is_some()
                || a.depth_extrinsic.is_some()
                || a.colour_intrinsics.is_some()
            {
                bail!("--prior-noise, --colour-intrinsics, --depth-intrinsics and --depth-extrinsic go with --rgbd");
            }
            let model = crate::configs::robot(a.robot.as_deref())?;
            let rec = Recording::open(b).with_context(|| format!("--bag {}", b.display()))?;
            let info = scan_bag(&rec, &model)?;
            Input::Bag(Box::new((rec, info, model)))
        }
        (None, Some(d)) => {
            if a.depth != DepthChoice::Auto && a.depth != DepthChoice::Camera {
                bail!("--depth {}: an RGB-D data set has only the camera's depth", a.depth.name());
            }
            let mut seq = slam::eval::rgbd::RgbdSequence::open(d).with_context(|| format!("--rgbd {}", d.display()))?;
            if let Some(k) = &a.colour_intrinsics {
                let [fx, fy, cx, cy] = k[..] else {
                    bail!("--colour-intrinsics wants fx,fy,cx,cy, got {} values", k.len())
                };
                if !(fx > 0.0 && fy > 0.0 && cx.is_finite() && cy.is_finite()) {
                    bail!("--colour-intrinsics {fx},{fy},{cx},{cy}: focal lengths must be > 0");
                }
                seq.colour = msgs::CameraIntrinsics { fx, fy, cx, cy, ..seq.colour };
            }
            Input::Rgbd(Box::new(seq))
        }
        _ => bail!("give one of --bag and --rgbd"),
    };
    let mut results = Vec::new();
    for v in &variants {
        let bar = if show { ProgressBar::new(0) } else { ProgressBar::hidden() };
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} frames {msg} (ETA {eta})",
            )
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        bar.set_message(v.label());
        let dir =
            if a.ablations { a.out_dir.join(v.label().to_lowercase().replace(' ', "_")) } else { a.out_dir.clone() };
        let n = match &input {
            Input::Bag(b) => b.1.images,
            Input::Rgbd(seq) => seq.entries.len(),
        };
        if show {
            bar.set_length(a.max_frames.map_or(n, |m| m.min(n)) as u64);
        }
        let r = match &input {
            Input::Bag(b) => run_variant(a, *v, &dir, &bar, &Bag { rec: &b.0, info: &b.1, model: &b.2 })?,
            Input::Rgbd(seq) => super::slam_map_rgbd::run_variant(a, *v, &dir, &bar, seq)?,
        };
        bar.finish_and_clear();
        results.push(r);
    }
    let summary = if a.ablations { json!({ "ablations": results }) } else { results.pop().unwrap_or(Value::Null) };
    let text = serde_json::to_string_pretty(&summary)?;
    let path = a.out_dir.join("summary.json");
    let tmp = a.out_dir.join("summary.json.tmp");
    std::fs::write(&tmp, &text).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, &path)?;
    if a.json {
        println!("{text}");
        return Ok(());
    }
    let rows: Vec<&Value> = match summary.get("ablations") {
        Some(Value::Array(v)) => v.iter().collect(),
        _ => vec![&summary],
    };
    println!("Table 5 (held-out frames, never mapped; LPIPS needs network weights not available here)");
    println!("| Method | PSNR | SSIM | LPIPS | training-view PSNR | SSIM | ATE (cm) |\n|---|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} | {} | n/a | {} | {} | {} |",
            r["variant"].as_str().unwrap_or("?"),
            fmt_opt(&r["psnr_db"], 2),
            fmt_opt(&r["ssim"], 3),
            fmt_opt(&r["training_views"]["psnr_db"], 2),
            fmt_opt(&r["training_views"]["ssim"], 3),
            fmt_opt(&r["ate"]["rmse_cm"], 2),
        );
    }
    println!("\nTable 4 (per-frame time, s; {} cores)", rayon::current_num_threads());
    println!("| Module | Time per frame (s) |\n|---|---|");
    for r in &rows {
        let t = &r["table4_s_per_frame"];
        println!(
            "| {}: LiDAR-inertial odometry | {} |",
            r["variant"].as_str().unwrap_or("?"),
            fmt_opt(&t["lidar_inertial_odometry"], 3)
        );
        println!(
            "| {}: Gradient tracking ({} it.) | {} |",
            r["variant"].as_str().unwrap_or("?"),
            r["tracking_iterations"],
            fmt_opt(&t["gradient_tracking"], 3)
        );
        println!("| {}: Map update | {} |", r["variant"].as_str().unwrap_or("?"), fmt_opt(&t["map_update"], 3));
        println!("| {}: Total | {} |", r["variant"].as_str().unwrap_or("?"), fmt_opt(&t["total"], 3));
    }
    for r in &rows {
        println!(
            "\n{}: {} frames ({} held out), {} Gaussians -> {}",
            r["variant"].as_str().unwrap_or("?"),
            r["frames"],
            r["heldout_frames"],
            r["gaussians"],
            r["map"].as_str().unwrap_or("?")
        );
        if let Some(e) = r.get("pose_error_vs_truth").filter(|e| !e.is_null()) {
            println!(
                "  camera pose error vs truth: prior {} cm / {} deg, tracked {} cm / {} deg",
                fmt_opt(&e["prior"]["trans_cm"], 2),
                fmt_opt(&e["prior"]["rot_deg"], 3),
                fmt_opt(&e["tracked"]["trans_cm"], 2),
                fmt_opt(&e["tracked"]["rot_deg"], 3)
            );
        }
    }
    Ok(())
}
