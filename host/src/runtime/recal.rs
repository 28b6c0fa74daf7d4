//! Online recalibration of the camera bracket in the runtime (`[calib.online]`): `calib::online::OnlineCalibrator`
//! (the edge-alignment monitor through the head chain, the impact detector, the damped update of the fusion
//! supplement's Alg. S3) on its own thread, fed from the odometry thread.
//!
//! - **LiDAR edges**: every `edge_every_s` the last `edge_frames` LiDAR frames are put into the odometry frame,
//!   each point by the odometry pose at its own time, and their geometric and intensity edges extracted
//!   (`calib::extract_features`); the edges live in `odom`, so a camera frame's LiDAR pose in their frame is
//!   `T_odom_base(t_image) · T_base_lidar`.
//! - **Camera frames**: every `every`-th image, once the odometry has a pose after it, with the head joints at its
//!   stamp. The monitor's residual and each update go to `/calib/events` (JSON: before, after, the evidence).
//! - **Impacts**: every IMU sample (a specific-force spike), and the runtime's own fall detection.
//! - **Applying**: with `apply = "auto"` an update replaces the shared [`Bracket`] at once — the Gaussian map places
//!   the next images with it and the loop's `/tf` says so — and is published on `/calib/head_camera`; the session
//!   writes it to the calibration file at a clean exit. With `log-only` nothing the robot uses changes.
//!
//! In simulation the odometry thread waits for each monitored image's verdict before it places images in the map
//! (a run is then the same every time); on the robot it never waits and the map takes the bracket as it is then.

use std::collections::VecDeque;
use std::sync::Arc;
use std::thread::JoinHandle;

use anyhow::{Context, Result};
use calib::online::{OnlineCalibrator, RecalibEvent, Trigger};
use calib::{CalibConfig, Cloud};
use crossbeam_channel::{Receiver, Sender, bounded};
use kinematics::RobotModel;
use msgs::convert::{header, transform_to_ros};
use msgs::ros::{geometry_msgs as gm, std_msgs};
use msgs::{ImuSample, LidarFrame, Stamp, Trajectory, frames, topics};
use nalgebra::Isometry3;

use super::calibration::Bracket;
use super::config::{ApplyMode, OnlineSection};
use super::odometry::OdomPose;
use super::sensors::CameraShot;
use super::session::Out;
use crate::configs::ConfigText;
use crate::ros::RosOut;

/// What the recalibration reports at the end of a run.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RecalSummary {
    pub apply: &'static str,
    pub frames_monitored: u64,
    /// Frames that could not be monitored (no edges yet, no image edges, ...).
    pub frames_skipped: u64,
    pub edge_sets: u64,
    pub impacts: u64,
    /// Re-estimations accepted (applied with `apply = "auto"`, only logged with `log-only`) ...
    pub updates: usize,
    /// ... and not accepted (their own uncertainty too large: the frames could not decide).
    pub rejected: usize,
    /// Changes the updates could not correct: the bracket from before them was restored.
    pub reverts: u64,
    /// Monitored frames with the bracket in question (high residual, an impact or a change being corrected); with
    /// `apply = "auto"` the Gaussian map fuses no image while it is.
    pub frames_in_question: u64,
    pub residual_px_median: Option<f64>,
    pub updates_detail: Vec<UpdateSummary>,
    /// The bracket at the start and at the end (`x y z qx qy qz qw`), and the rotation between them [deg].
    pub t_head_camera_start: String,
    pub t_head_camera_end: String,
    pub rotation_change_deg: f64,
    /// Simulation only (scoring): the angle between the bracket in use at the end and the simulated robot's true,
    /// possibly bent one [deg] — and at the start.
    pub truth_error_start_deg: Option<f64>,
    pub truth_error_end_deg: Option<f64>,
    pub file_written: Option<String>,
    pub file_backup: Option<String>,
    pub note: Option<String>,
}

/// One update, as logged.
#[derive(Debug, Clone, serde::Serialize)]
pub struct UpdateSummary {
    pub t_s: f64,
    pub trigger: &'static str,
    pub frames_used: usize,
    pub matches: usize,
    pub rotation_change_deg: f64,
    pub translation_change_m: f64,
    pub sigma_rot_deg: f64,
    pub eta: f64,
    pub residual_before_px: f64,
    pub applied: bool,
    /// Why the estimate was not used (its uncertainty), when it was not.
    pub rejected: Option<String>,
}

enum Job {
    Imu(ImuSample),
    Impact(Stamp),
    Edges(Cloud, Stamp),
    /// An image, the LiDAR's pose at it by the odometry, and how long the robot has been still [s].
    Camera {
        shot: Arc<CameraShot>,
        t_odom_lidar: Isometry3<f64>,
        still_s: f64,
        reply: Option<Sender<()>>,
    },
}

/// The odometry thread's half: collects LiDAR frames and images, places them by the odometry, hands them over.
pub struct RecalFeeder {
    tx: Sender<Job>,
    blocking: bool,
    every: u64,
    seen: u64,
    edge_frames: usize,
    edge_every_ns: i64,
    last_edges: Option<Stamp>,
    frames: VecDeque<Arc<LidarFrame>>,
    poses: Trajectory,
    pending: VecDeque<Arc<CameraShot>>,
    t_base_lidar: Isometry3<f64>,
    /// Since when the odometry says the robot stands still.
    still_since: Option<Stamp>,
}

/// The odometry says "still" below these mean speeds over a second (a standing robot's pose noise is ≈ 3 mm and
/// 0.03° a frame; a stepping one moves centimetres).
const STILL_MPS: f64 = 0.01;
const STILL_DEG_S: f64 = 0.3;

/// The recalibration thread's handle.
pub struct RecalThread {
    handle: JoinHandle<Result<RecalSummary>>,
    impacts: Sender<Job>,
}

impl RecalThread {
    /// Tells the monitor the robot fell (an impact: recalibrate on the next frames).
    pub fn fallen(&self, stamp: Stamp) {
        let _ = self.impacts.try_send(Job::Impact(stamp));
    }

    /// Waits for the thread (after its feeder is dropped) and returns its summary.
    pub fn finish(self) -> Result<RecalSummary> {
        drop(self.impacts);
        self.handle.join().map_err(|_| anyhow::anyhow!("the recalibration thread panicked"))?
    }
}

/// Starts the recalibration thread on the bracket in use.
pub fn start(
    model: &RobotModel,
    bracket: Bracket,
    calib_cfg: Option<&ConfigText>,
    online: &OnlineSection,
    blocking: bool,
    out: Out,
) -> Result<(RecalFeeder, RecalThread)> {
    let cfg = match calib_cfg {
        // The calibration crate's errors name the file and the key.
        Some(c) => CalibConfig::from_toml_str(&c.text, &c.path())?,
        None => CalibConfig::default(),
    };
    let (tx, rx) = bounded::<Job>(4096);
    let (m, apply, edge_frames) = (model.clone(), online.apply, online.edge_frames as usize);
    let handle = std::thread::Builder::new()
        .name("recalibration".into())
        .spawn(move || serve(m, bracket, cfg, apply, edge_frames, rx, out))
        .context("starting the recalibration thread")?;
    let feeder = RecalFeeder {
        tx: tx.clone(),
        blocking,
        every: online.every.max(1) as u64,
        seen: 0,
        edge_frames: online.edge_frames.max(1) as usize,
        edge_every_ns: (online.edge_every_s * 1e9) as i64,
        last_edges: None,
        frames: VecDeque::new(),
        poses: Trajectory::new(frames::ODOM, frames::BASE),
        pending: VecDeque::new(),
        t_base_lidar: model.t_base_lidar(),
        still_since: None,
    };
    Ok((feeder, RecalThread { handle, impacts: tx }))
}

impl RecalFeeder {
    fn send(&self, j: Job) {
        if self.blocking {
            let _ = self.tx.send(j);
        } else {
            let _ = self.tx.try_send(j);
        }
    }

    pub fn on_imu(&mut self, s: &ImuSample) {
        self.send(Job::Imu(s.clone()));
    }

    /// An image: every `every`-th is kept until the odometry has a pose after it.
    pub fn on_camera(&mut self, shot: Arc<CameraShot>) {
        self.seen += 1;
        if (self.seen - 1).is_multiple_of(self.every) {
            self.pending.push_back(shot);
        }
    }

    /// A new odometry pose with the frame it came from.
    pub fn on_pose(&mut self, p: &OdomPose, frame: &Arc<LidarFrame>) {
        // Still: the pose a second ago is within the noise of a standing robot.
        let ago = self.poses.at(p.stamp.add_secs(-1.0));
        let still = ago.is_some_and(|a| {
            let d = a.inverse() * p.t_odom_base;
            d.translation.vector.norm() < STILL_MPS && d.rotation.angle().to_degrees() < STILL_DEG_S
        });
        self.still_since = if still { Some(self.still_since.unwrap_or(p.stamp)) } else { None };
        self.poses.push(p.stamp, p.t_odom_base);
        self.frames.push_back(frame.clone());
        while self.frames.len() > self.edge_frames {
            self.frames.pop_front();
        }
        // Every `edge_every_s` from the last `edge_frames` (the first set as soon as there are that many: the
        // monitor's baseline starts with it, and a set from fewer frames has too few edges to notice a bend).
        let due = self.last_edges.is_none_or(|l| p.stamp - l >= self.edge_every_ns);
        if due && self.frames.len() >= self.edge_frames {
            let cloud = self.cloud();
            if cloud.len() > 1000 {
                self.last_edges = Some(p.stamp);
                self.send(Job::Edges(cloud, p.stamp));
            }
        }
        while let Some(shot) = self.pending.front().cloned() {
            if shot.image.stamp > p.stamp {
                break;
            }
            self.pending.pop_front();
            let Some(t_ob) = self.poses.at(shot.image.stamp) else { continue };
            let t_odom_lidar = t_ob * self.t_base_lidar;
            let still_s = self.still_since.map_or(0.0, |s| shot.image.stamp.secs_since(s).max(0.0));
            if self.blocking {
                // Wait for the verdict on this image, so the map (next in this thread) uses the same bracket every
                // run.
                let (rtx, rrx) = bounded(1);
                let _ = self.tx.send(Job::Camera { shot, t_odom_lidar, still_s, reply: Some(rtx) });
                let _ = rrx.recv();
            } else {
                let _ = self.tx.try_send(Job::Camera { shot, t_odom_lidar, still_s, reply: None });
            }
        }
        // Keep the poses the frames and pending images still need.
        let keep_from = self
            .frames
            .front()
            .map_or(p.stamp, |f| f.stamp)
            .min(self.pending.front().map_or(p.stamp, |s| s.image.stamp));
        if self.poses.len() > 4 * self.edge_frames + 16 {
            let mut recent = Trajectory::new(frames::ODOM, frames::BASE);
            for (t, x) in self.poses.samples().iter().filter(|(t, _)| *t >= keep_from.add_secs(-0.5)) {
                recent.push(*t, *x);
            }
            self.poses = recent;
        }
    }

    /// The last frames in `odom`, each point by the pose at its own time (points outside the poses are dropped).
    fn cloud(&self) -> Cloud {
        let mut c = Cloud::default();
        for f in &self.frames {
            for (i, p) in f.points.iter().enumerate() {
                // Tags 0x03: noise returns (Livox); they blur edges.
                if p.tag & 0x03 != 0 || p.position().coords.norm() < 0.1 {
                    continue;
                }
                let Some(t) = f.point_stamp(i) else { continue };
                let Some(pose) = self.poses.at(t) else { continue };
                let q = pose * self.t_base_lidar * p.position();
                c.push_checked(q.x, q.y, q.z, f64::from(p.intensity));
            }
        }
        c
    }
}

fn iso_text(t: &Isometry3<f64>) -> String {
    let v = t.translation.vector;
    let q = t.rotation;
    format!("{:.6} {:.6} {:.6} {:.6} {:.6} {:.6} {:.6}", v.x, v.y, v.z, q.i, q.j, q.k, q.w)
}

fn serve(
    model: RobotModel,
    bracket: Bracket,
    cfg: CalibConfig,
    apply: ApplyMode,
    edge_frames: usize,
    rx: Receiver<Job>,
    out: Out,
) -> Result<RecalSummary> {
    let start = bracket.get();
    let mut s = RecalSummary {
        apply: match apply {
            ApplyMode::Auto => "auto",
            ApplyMode::LogOnly => "log-only",
        },
        t_head_camera_start: iso_text(&start),
        ..RecalSummary::default()
    };
    let mut cal: Option<OnlineCalibrator> = None;
    let mut edges: Option<calib::LidarFeatures> = None;
    let mut residuals = Vec::new();
    let mut t0: Option<Stamp> = None;
    let mut last_residual = f64::NAN;
    let mut pending_impact: Option<Stamp> = None;
    let mut refine_due = false;
    // A refinement that could not decide is tried again only on a fresh window of images.
    let mut last_refine: Option<Stamp> = None;
    // The edges of `edge_frames` frames (10 Hz) and the calibrator's window of images, all standing.
    let refine_still_s = edge_frames as f64 / 10.0 + cfg.online.window_s;
    for job in rx.iter() {
        match job {
            Job::Imu(imu) => {
                t0.get_or_insert(imu.stamp);
                let before = cal.as_ref().map(|c| c.impact_pending());
                if let Some(c) = &mut cal {
                    c.push_imu(&imu);
                    if before == Some(false) && c.impact_pending() {
                        s.impacts += 1;
                        emit(&out, imu.stamp, serde_json::json!({"kind": "impact", "source": "imu"}));
                    }
                }
            }
            Job::Impact(stamp) => {
                s.impacts += 1;
                emit(&out, stamp, serde_json::json!({"kind": "impact", "source": "fall"}));
                match &mut cal {
                    Some(c) => c.note_impact(stamp),
                    None => pending_impact = Some(stamp),
                }
            }
            Job::Edges(cloud, stamp) => match calib::extract_features(&cloud, &cfg, true) {
                Ok(f) => {
                    s.edge_sets += 1;
                    emit(
                        &out,
                        stamp,
                        serde_json::json!({"kind": "edges", "points": cloud.len(), "edges": f.edges.len()}),
                    );
                    if let Some(c) = &mut cal {
                        c.set_lidar_edges(&f);
                    }
                    edges = Some(f);
                }
                Err(e) => tracing::debug!("recalibration: no LiDAR edges from {} points: {e}", cloud.len()),
            },
            Job::Camera { shot, t_odom_lidar, still_s, reply } => {
                let stamp = shot.image.stamp;
                let c = cal.get_or_insert_with(|| {
                    let mut c = OnlineCalibrator::new(model.clone(), bracket.get(), &shot.intrinsics, &cfg);
                    if let Some(f) = &edges {
                        c.set_lidar_edges(f);
                    }
                    if let Some(i) = pending_impact.take() {
                        c.note_impact(i);
                    }
                    c
                });
                if edges.is_none() {
                    s.frames_skipped += 1;
                } else {
                    match calib::io::Gray::from_image(&shot.image)
                        .and_then(|g| c.push_camera_frame(stamp, &g, shot.head_pan, shot.head_tilt, &t_odom_lidar))
                    {
                        Ok(r) => {
                            s.frames_monitored += 1;
                            if r.residual_px.is_finite() {
                                residuals.push(r.residual_px);
                            }
                            emit(
                                &out,
                                stamp,
                                serde_json::json!({"kind": "residual", "residual_px": r.residual_px,
                                    "matches": r.matches, "baseline_px": r.baseline_px,
                                    "still_s": still_s}),
                            );
                            let t_s = t0.map_or(0.0, |t| stamp.secs_since(t));
                            if let Some(u) = r.update {
                                refine_due |= u.rejected.is_none();
                                on_update(&mut s, &out, &bracket, apply, &u, t_s, last_residual);
                            }
                            // An update made while walking is refined once the robot has stood still long enough
                            // for its LiDAR edges and a window of images to come from standing poses.
                            // So is a change the walking updates could not correct, or one still being corrected.
                            if (refine_due || c.is_unresolved() || c.is_recovering())
                                && still_s >= refine_still_s
                                && last_refine.is_none_or(|l| stamp.secs_since(l) >= cfg.online.window_s)
                                && let Some(u) = c.refine(stamp)
                            {
                                last_refine = Some(stamp);
                                refine_due = false;
                                on_update(&mut s, &out, &bracket, apply, &u, t_s, r.residual_px);
                            }
                            if let Some(before) = r.reverted {
                                s.reverts += 1;
                                tracing::warn!(
                                    "recalibration at {stamp}: the updates did not bring the residual back; the bracket \
                                     from before them is restored"
                                );
                                if apply == ApplyMode::Auto {
                                    bracket.set(before);
                                    let m = gm::TransformStamped {
                                        header: header(stamp, frames::HEAD),
                                        child_frame_id: frames::CAMERA.into(),
                                        transform: transform_to_ros(&before),
                                    };
                                    out.log(topics::CALIB_HEAD_CAMERA, stamp, &m);
                                    out.ros.send(RosOut::CalibBracket(m));
                                }
                                emit(&out, stamp, serde_json::json!({"kind": "reverted", "after": iso_text(&before)}));
                            }
                            last_residual = r.residual_px;
                            // The map waits while the bracket is in question (auto: log-only changes nothing).
                            let q = c.is_in_question();
                            if q {
                                s.frames_in_question += 1;
                            }
                            if apply == ApplyMode::Auto {
                                bracket.set_in_question(q);
                            }
                        }
                        Err(e) => {
                            s.frames_skipped += 1;
                            tracing::debug!("recalibration: image at {stamp}: {e}");
                        }
                    }
                }
                if let Some(r) = reply {
                    let _ = r.send(());
                }
            }
        }
    }
    let end = bracket.get();
    s.t_head_camera_end = iso_text(&end);
    s.rotation_change_deg = end.rotation.angle_to(&start.rotation).to_degrees();
    s.updates = s.updates_detail.iter().filter(|u| u.rejected.is_none()).count();
    s.rejected = s.updates_detail.len() - s.updates;
    if !residuals.is_empty() {
        residuals.sort_by(f64::total_cmp);
        s.residual_px_median = Some(residuals[residuals.len() / 2]);
    }
    Ok(s)
}

/// Emits `/calib/events` JSON.
fn emit(out: &Out, stamp: Stamp, v: serde_json::Value) {
    out.log(topics::CALIB_EVENTS, stamp, &std_msgs::String { data: v.to_string() });
}

fn on_update(
    s: &mut RecalSummary,
    out: &Out,
    bracket: &Bracket,
    apply: ApplyMode,
    u: &RecalibEvent,
    t_s: f64,
    residual_before: f64,
) {
    let before = bracket.get();
    let applied = apply == ApplyMode::Auto && u.rejected.is_none();
    if applied {
        bracket.set(u.t_head_camera);
        let m = gm::TransformStamped {
            header: header(u.stamp, frames::HEAD),
            child_frame_id: frames::CAMERA.into(),
            transform: transform_to_ros(&u.t_head_camera),
        };
        out.log(topics::CALIB_HEAD_CAMERA, u.stamp, &m);
        out.ros.send(RosOut::CalibBracket(m));
    }
    let trigger = match u.trigger {
        Trigger::Impact => "impact",
        Trigger::Residual => "residual",
        Trigger::Refine => "refine (standing still)",
    };
    let why_not = match (&u.rejected, apply) {
        (Some(r), _) => format!(" (not applied: {r})"),
        (None, ApplyMode::LogOnly) => " (log-only: not applied)".to_string(),
        (None, ApplyMode::Auto) => String::new(),
    };
    tracing::info!(
        "recalibration at {t_s:.2} s ({trigger}): T_head_camera turned {:.3}° and moved {:.1} mm{why_not}",
        u.rotation_change_deg,
        u.translation_change_m * 1e3,
    );
    emit(
        out,
        u.stamp,
        serde_json::json!({
            "kind": "update",
            "trigger": trigger,
            "applied": applied,
            "rejected": u.rejected,
            "before": iso_text(&before),
            "after": iso_text(&u.t_head_camera),
            "rotation_change_deg": u.rotation_change_deg,
            "translation_change_m": u.translation_change_m,
            "frames_used": u.frames_used,
            "matches": u.matches,
            "iterations": u.iterations,
            "eta": u.eta,
            "sigma_rot_deg": u.sigma_rot_deg,
            "residual_before_px": residual_before,
        }),
    );
    s.updates_detail.push(UpdateSummary {
        t_s,
        trigger,
        frames_used: u.frames_used,
        matches: u.matches,
        rotation_change_deg: u.rotation_change_deg,
        translation_change_m: u.translation_change_m,
        sigma_rot_deg: u.sigma_rot_deg,
        eta: u.eta,
        residual_before_px: residual_before,
        applied,
        rejected: u.rejected.clone(),
    });
}
