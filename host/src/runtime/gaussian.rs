//! The Gaussian map (`slam::gs`) on its own thread. The odometry thread places each camera image: the odometry pose
//! interpolated to the image's stamp, times the head-compensated extrinsic `T_base_head(pan, tilt) · T_head_camera`
//! (the head joints at the image; the bracket in use, which online recalibration may have just corrected), and
//! `D_real` rendered from the odometry's local map around the camera. This
//! thread tracks the image against the map from that prior (paper §3.4) and then maps it (§3.5–3.6), publishing the
//! tracked camera pose on `/gs/camera_pose`.
//!
//! In simulation the odometry waits for the map thread (nothing is dropped; runs are repeatable); on the robot a busy
//! map thread drops images and counts them, the odometry never waits.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::thread::JoinHandle;

use anyhow::{Context, Result};
use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use kinematics::RobotModel;
use msgs::convert::{header, pose_to_ros};
use msgs::ros::{geometry_msgs as gm, sensor_msgs};
use msgs::{Stamp, Trajectory};
use nalgebra::{Isometry3, Point3};
use slam::gs::{Frame, GsConfig, GsSlam, PinholeCamera, PipelineOptions, Renderer, project_depth, rectify_rgb};

use super::calibration::Bracket;
use super::sensors::CameraShot;
use crate::configs::ConfigText;

/// What the map thread reports at the end.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct GsSummary {
    /// Images tracked and mapped.
    pub frames: u64,
    /// Images the map thread was too busy for (robot only), or that came before the odometry's first pose.
    pub dropped: u64,
    pub unplaced: u64,
    /// Images that waited because online recalibration had the camera bracket in question when they came (a bend
    /// being found and corrected), then placed by the settled bracket.
    pub held_calibration: u64,
    pub gaussians: usize,
    pub ms_tracking_mean: f64,
    pub ms_mapping_mean: f64,
    /// How far tracking moved the camera from the odometry's prior, on average [m] and [deg].
    pub correction_m_mean: f64,
    pub correction_deg_mean: f64,
    /// The final refinement over the keyframes before the map is written or scored (0 when neither).
    pub ms_final_refine: f64,
    pub map: Option<String>,
    /// `gs.holdout_every` > 0: images tracked but not mapped, rendered from the final map and scored.
    pub heldout: usize,
    pub heldout_psnr_db: Option<f64>,
    pub heldout_ssim: Option<f64>,
    /// Each held-out image: its stamp [s, run clock] and PSNR [dB].
    pub heldout_frames: Vec<(f64, f64)>,
}

/// One placed image for the map thread.
struct Job {
    frame: Frame,
    prior_t_odom_camera: Isometry3<f64>,
}

/// The odometry thread's half: places images and hands them over.
pub struct GsPlacer {
    model: RobotModel,
    bracket: Bracket,
    cfg: GsConfig,
    scale: f64,
    every: u64,
    seen: u64,
    pending: VecDeque<Arc<CameraShot>>,
    poses: Trajectory,
    tx: Sender<Job>,
    blocking: bool,
    dropped: Arc<AtomicU64>,
    held: Arc<AtomicU64>,
    /// Images placed by the odometry, waiting for the bracket to be settled (at most MAX_WAITING).
    waiting: VecDeque<(Arc<CameraShot>, Isometry3<f64>)>,
    unplaced: u64,
}

/// Images that wait for a bracket in question, at most (the oldest beyond it are not mapped; counted unplaced).
const MAX_WAITING: usize = 64;

/// The map thread's handle.
pub struct GsThread {
    handle: JoinHandle<Result<GsSummary>>,
    dropped: Arc<AtomicU64>,
    held: Arc<AtomicU64>,
}

impl GsThread {
    /// Waits for the map thread (after its placer is dropped) and returns its summary.
    pub fn finish(self, unplaced: u64) -> Result<GsSummary> {
        let mut s = self.handle.join().map_err(|_| anyhow::anyhow!("the Gaussian map thread panicked"))??;
        s.dropped = self.dropped.load(Ordering::Relaxed);
        s.held_calibration = self.held.load(Ordering::Relaxed);
        s.unplaced = unplaced;
        Ok(s)
    }
}

/// What the map thread hands out.
pub enum GsOut {
    /// Each tracked camera pose (in `odom`).
    Pose(Stamp, gm::PoseStamped),
    /// The map's centres with colour, for viewers (`topics::GS_PREVIEW`), at most every [`PREVIEW_EVERY_S`].
    Preview(Stamp, sensor_msgs::PointCloud2),
}

/// Seconds of the images' time between two previews of the map.
pub const PREVIEW_EVERY_S: f64 = 1.0;
/// Most centres in one preview (every n-th Gaussian beyond it): ≈ 320 kB a message.
pub const PREVIEW_POINTS: usize = 20_000;

/// Starts the map thread; `publish` gets each tracked camera pose and the map's previews.
#[allow(clippy::too_many_arguments)]
pub fn start(
    model: &RobotModel,
    bracket: Bracket,
    cfg: Option<&ConfigText>,
    scale: f64,
    every: u32,
    holdout_every: u32,
    map_out: Option<PathBuf>,
    blocking: bool,
    publish: impl FnMut(GsOut) + Send + 'static,
) -> Result<(GsPlacer, GsThread)> {
    let cfg = match cfg {
        // slam::gs's errors name the file and the key.
        Some(c) => GsConfig::from_toml_str(&c.text, &c.path())?,
        None => GsConfig::default(),
    };
    let (tx, rx) = bounded::<Job>(1);
    let dropped = Arc::new(AtomicU64::new(0));
    let held = Arc::new(AtomicU64::new(0));
    let thread_cfg = cfg.clone();
    let handle = std::thread::Builder::new()
        .name("gaussian-map".into())
        .spawn(move || map_thread(thread_cfg, rx, map_out, holdout_every as usize, publish))
        .context("starting the Gaussian map thread")?;
    let placer = GsPlacer {
        model: model.clone(),
        bracket,
        cfg,
        scale,
        every: every.max(1) as u64,
        seen: 0,
        pending: VecDeque::new(),
        poses: Trajectory::new(msgs::frames::ODOM, msgs::frames::BASE),
        tx,
        blocking,
        dropped: dropped.clone(),
        held: held.clone(),
        waiting: VecDeque::new(),
        unplaced: 0,
    };
    Ok((placer, GsThread { handle, dropped, held }))
}

impl GsPlacer {
    /// An image from the sensors: kept until the odometry has a pose after it.
    pub fn on_camera(&mut self, shot: Arc<CameraShot>) {
        self.seen += 1;
        if (self.seen - 1).is_multiple_of(self.every) {
            self.pending.push_back(shot);
        }
    }

    /// A new odometry pose: every image up to it can now be placed. `map_points_near` is the odometry's local map.
    /// While online recalibration has the bracket in question, images wait (with their odometry pose) and are
    /// placed, in order, by the bracket in use once it is settled: the images between a bend and its correction are
    /// placed by the corrected bracket, not smeared into the map by the wrong one.
    pub fn on_pose(
        &mut self,
        stamp: Stamp,
        t_odom_base: &Isometry3<f64>,
        map_points_near: impl Fn(&Point3<f64>, f64) -> Vec<Point3<f32>>,
    ) {
        self.poses.push(stamp, *t_odom_base);
        while let Some(shot) = self.pending.front().cloned() {
            if shot.image.stamp > stamp {
                break;
            }
            self.pending.pop_front();
            let Some(t_ob) = self.poses.at(shot.image.stamp) else {
                // Before the odometry's first pose (it initialises on a still period): nothing to place it by.
                self.unplaced += 1;
                continue;
            };
            if self.bracket.in_question() {
                self.held.fetch_add(1, Ordering::Relaxed);
                self.waiting.push_back((shot, t_ob));
                if self.waiting.len() > MAX_WAITING {
                    self.waiting.pop_front();
                    self.unplaced += 1;
                }
                continue;
            }
            while let Some((w, t)) = self.waiting.pop_front() {
                self.place(&w, &t, &map_points_near);
            }
            self.place(&shot, &t_ob, &map_points_near);
        }
        if !self.bracket.in_question() {
            while let Some((w, t)) = self.waiting.pop_front() {
                self.place(&w, &t, &map_points_near);
            }
        }
        // Poses older than any image still to come are not needed (images arrive in stamp order).
        if self.poses.len() > 64 {
            let mut recent = Trajectory::new(msgs::frames::ODOM, msgs::frames::BASE);
            for (t, p) in &self.poses.samples()[self.poses.len() - 8..] {
                recent.push(*t, *p);
            }
            self.poses = recent;
        }
    }

    /// Places one image by the bracket in use and hands it to the map thread.
    fn place(
        &mut self,
        shot: &CameraShot,
        t_ob: &Isometry3<f64>,
        map_points_near: &impl Fn(&Point3<f64>, f64) -> Vec<Point3<f32>>,
    ) {
        let t_oc = t_ob * self.model.t_base_head(shot.head_pan, shot.head_tilt) * self.bracket.get();
        let camera = PinholeCamera::from_intrinsics(&shot.intrinsics, self.scale);
        let points = map_points_near(&Point3::from(t_oc.translation.vector), self.cfg.depth_radius_m);
        let depth = project_depth(&points, &t_oc.inverse(), &camera, self.cfg.depth_splat_px);
        let rgb = match rectify_rgb(&shot.image, &shot.intrinsics, &camera) {
            Ok(rgb) => rgb,
            Err(e) => {
                tracing::warn!("camera image at {}: {e}", shot.image.stamp);
                self.unplaced += 1;
                return;
            }
        };
        let job = Job {
            frame: Frame { stamp_ns: shot.image.stamp.nanos(), rgb, depth, camera, fill_depth_holes: true },
            prior_t_odom_camera: t_oc,
        };
        if self.blocking {
            let _ = self.tx.send(job);
        } else if let Err(TrySendError::Full(_)) = self.tx.try_send(job) {
            self.dropped.fetch_add(1, Ordering::Relaxed);
        }
    }

    /// Images never mapped for want of a pose or a settled bracket (those still waiting at the end count too).
    pub fn unplaced(&self) -> u64 {
        self.unplaced + self.waiting.len() as u64
    }
}

/// Every n-th centre of the map, at most [`PREVIEW_POINTS`], with its colour.
fn preview(g: &slam::gs::model::Gaussians, stamp: Stamp) -> sensor_msgs::PointCloud2 {
    let stride = g.len().div_ceil(PREVIEW_POINTS).max(1);
    let points: Vec<_> = (0..g.len()).step_by(stride).map(|i| (g.means[i], g.colors[i])).collect();
    msgs::convert::coloured_points_to_pointcloud2(stamp, msgs::frames::ODOM, &points)
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() { 0.0 } else { v.iter().sum::<f64>() / v.len() as f64 }
}

fn map_thread(
    cfg: GsConfig,
    rx: Receiver<Job>,
    map_out: Option<PathBuf>,
    holdout_every: usize,
    mut publish: impl FnMut(GsOut),
) -> Result<GsSummary> {
    // A live run maps every image unless asked to hold some out for scoring.
    let opts = PipelineOptions { holdout_every, ..PipelineOptions::default() };
    let mut slam: Option<GsSlam> = None;
    let (mut track_ms, mut map_ms, mut corr_m, mut corr_deg) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut frames = 0u64;
    let mut last_preview: Option<Stamp> = None;
    for job in rx.iter() {
        let s = slam.get_or_insert_with(|| GsSlam::new(cfg.clone(), opts.clone(), Renderer::new(job.frame.camera)));
        let rep = s.process(&job.frame, &job.prior_t_odom_camera);
        frames += 1;
        if let Some(t) = &rep.track {
            track_ms.push(t.ms);
            let d = job.prior_t_odom_camera.inverse() * rep.t_world_camera;
            corr_m.push(d.translation.vector.norm());
            corr_deg.push(d.rotation.angle().to_degrees());
        }
        map_ms.push(rep.ms_mapping);
        let stamp = Stamp(rep.stamp_ns);
        publish(GsOut::Pose(
            stamp,
            gm::PoseStamped { header: header(stamp, msgs::frames::ODOM), pose: pose_to_ros(&rep.t_world_camera) },
        ));
        if last_preview.is_none_or(|t| (stamp.0 - t.0) as f64 * 1e-9 >= PREVIEW_EVERY_S) {
            last_preview = Some(stamp);
            publish(GsOut::Preview(stamp, preview(&s.mapper.gaussians, stamp)));
        }
    }
    // The map that is written or scored gets the same final refinement over its keyframes as `humanoid slam map`'s.
    let mut ms_final_refine = 0.0;
    if let Some(s) = slam.as_mut()
        && (map_out.is_some() || holdout_every > 0)
    {
        ms_final_refine = s.finish();
    }
    let map = match (&map_out, slam.as_ref()) {
        (Some(path), Some(s)) => {
            slam::gs::ply::write_ply(&s.mapper.gaussians, path)
                .with_context(|| format!("writing the Gaussian map {}", path.display()))?;
            Some(path.display().to_string())
        }
        _ => None,
    };
    let evals = slam.as_ref().map(|s| s.evaluate_heldout()).unwrap_or_default();
    let psnr: Vec<f64> = evals.iter().map(|e| e.psnr_db).collect();
    let ssim: Vec<f64> = evals.iter().filter_map(|e| e.ssim).collect();
    let gaussians = slam.as_ref().map_or(0, |s| s.mapper.gaussians.len());
    Ok(GsSummary {
        frames,
        dropped: 0,
        unplaced: 0,
        held_calibration: 0,
        gaussians,
        ms_tracking_mean: mean(&track_ms),
        ms_mapping_mean: mean(&map_ms),
        correction_m_mean: mean(&corr_m),
        correction_deg_mean: mean(&corr_deg),
        ms_final_refine,
        map,
        heldout: evals.len(),
        heldout_frames: evals.iter().map(|e| (e.stamp_ns as f64 * 1e-9, e.psnr_db)).collect(),
        heldout_psnr_db: (!psnr.is_empty()).then(|| mean(&psnr)),
        heldout_ssim: (!ssim.is_empty()).then(|| mean(&ssim)),
    })
}
