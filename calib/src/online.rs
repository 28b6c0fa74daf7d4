//! Online recalibration while the robot walks ("recalibration after impacts").
//!
//! The camera rides on the head, the LiDAR on the chest, so `T_camera_lidar` changes with the head joints; what a
//! knock can bend is the static camera bracket, `T_head_camera`. [`OnlineCalibrator`] estimates exactly that: for a
//! camera frame with head joints `q`, a LiDAR edge point goes to the head frame through the kinematic chain,
//! `p_h = T_base_head(q)⁻¹ · T_base_lidar · p_l`, and into the camera as `T_camera_head · p_h`. Frames with different
//! head poses constrain the one static transform together.
//!
//! A monitor tracks the edge-alignment residual of every camera frame (RMS point-to-line distance of the matches
//! inside a gate). An impact (an IMU specific-force spike) or a residual above `residual_ratio` times its running
//! baseline for `trigger_frames` frames in a row triggers a re-estimation on the recent frames: the fusion
//! supplement's Alg. S3 — Cayley rotation parameters ω and translation p, damped Gauss–Newton steps
//! δ = −(JᵀJ + λI)⁻¹Jᵀr, applied with the step size η = η0 / (1 + σ²), σ² the estimate's own rotation variance
//! (from JᵀJ) in units of `sigma_ref_deg`², so a poorly constrained update moves slowly. Coarse gates solve for
//! the rotation alone; by default the fine gates do too (`online.translation = false`: a knock bends the bracket, and
//! over a one-second window a shift trades against the rotation), else they solve all six with a prior tying the
//! translation to its value before the update. The new extrinsic is
//! applied at once (the next frame uses it) and every update is logged ([`RecalibEvent`], `tracing` at info).
//!
//! Runtime API, per camera frame (the host calls these from its camera thread):
//! 1. [`OnlineCalibrator::set_lidar_edges`] whenever a new dense cloud (the odometry's local map around the LiDAR,
//!    in the LiDAR frame) has been turned into features with [`crate::extract_features`] — every few seconds;
//! 2. [`OnlineCalibrator::push_imu`] for every IMU sample (impact detection);
//! 3. [`OnlineCalibrator::push_camera_frame`] with the image, the head joint angles at its exposure time and the
//!    LiDAR's pose then in the frame the edges are in (`T_edges_lidar`, from the odometry; identity when the robot
//!    stands still); it returns a [`FrameReport`] (residual, whether an update happened);
//! 4. [`OnlineCalibrator::t_camera_lidar`] gives the extrinsic to use for that frame (head chain + current bracket).

use std::collections::VecDeque;

use kinematics::RobotModel;
use msgs::{CameraIntrinsics, ImuSample, Stamp};
use nalgebra::{Isometry3, Matrix3, Matrix6, Point3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6};

use crate::CalibError;
use crate::config::{CalibConfig, ImageConfig, OnlineConfig, SolverConfig};
use crate::edges2d::{ImageEdges, detect_image_edges};
use crate::features::{EdgePoint, LidarFeatures};
use crate::io::Gray;
use crate::solve::{EdgeIndex, Match, Projector, find_matches};

/// What started a re-estimation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Trigger {
    Impact,
    Residual,
}

/// One applied update.
#[derive(Debug, Clone)]
pub struct RecalibEvent {
    pub stamp: Stamp,
    pub trigger: Trigger,
    pub frames_used: usize,
    pub matches: usize,
    pub iterations: usize,
    pub eta: f64,
    pub sigma_rot_deg: f64,
    pub rotation_change_deg: f64,
    pub translation_change_m: f64,
    pub t_head_camera: Isometry3<f64>,
}

/// The monitor's view of one camera frame.
#[derive(Debug, Clone)]
pub struct FrameReport {
    pub stamp: Stamp,
    /// RMS point-to-line distance of the matches inside the gate, pixels (NaN with no matches).
    pub residual_px: f64,
    pub matches: usize,
    pub baseline_px: f64,
    pub update: Option<RecalibEvent>,
}

struct Frame {
    stamp: Stamp,
    /// Edge points (edge-cloud frame) into the head frame at this frame's time.
    t_head_edges: Isometry3<f64>,
    edges: ImageEdges,
    residual: f64,
}

/// The online recalibrator (see the module docs).
pub struct OnlineCalibrator {
    cfg: OnlineConfig,
    solver: SolverConfig,
    image: ImageConfig,
    model: RobotModel,
    proj: Projector,
    t_camera_head: Isometry3<f64>,
    lidar_edges: Vec<EdgePoint>,
    /// The thinned cloud for the camera-side visibility test (edge-cloud frame).
    occluders: Vec<Point3<f32>>,
    window: VecDeque<Frame>,
    baseline: Option<f64>,
    warmup: Vec<f64>,
    above: usize,
    impact: Option<Stamp>,
    last_update: Option<Stamp>,
    log: Vec<RecalibEvent>,
}

/// Cayley map ω ↦ R = (I − [ω]×)⁻¹ (I + [ω]×) (rotation by 2·atan‖ω‖ about ω).
pub fn cayley(w: &Vector3<f64>) -> Matrix3<f64> {
    let s = w.cross_matrix();
    let i = Matrix3::identity();
    (i - s).try_inverse().unwrap_or(i) * (i + s)
}

/// The inverse of [`cayley`]: ω = tan(θ/2)·axis.
pub fn cayley_inv(r: &Matrix3<f64>) -> Vector3<f64> {
    let sa = UnitQuaternion::from_matrix(r).scaled_axis();
    let th = sa.norm();
    if th < 1e-12 { sa * 0.5 } else { sa / th * (th / 2.0).tan() }
}

impl OnlineCalibrator {
    pub fn new(
        model: RobotModel,
        t_head_camera: Isometry3<f64>,
        intrinsics: &CameraIntrinsics,
        cfg: &CalibConfig,
    ) -> OnlineCalibrator {
        OnlineCalibrator {
            cfg: cfg.online.clone(),
            solver: cfg.solver.clone(),
            image: cfg.image.clone(),
            model,
            proj: Projector::new(intrinsics),
            t_camera_head: t_head_camera.inverse(),
            lidar_edges: Vec::new(),
            occluders: Vec::new(),
            window: VecDeque::new(),
            baseline: None,
            warmup: Vec::new(),
            above: 0,
            impact: None,
            last_update: None,
            log: Vec::new(),
        }
    }

    /// Replaces the LiDAR edges (in the LiDAR frame) the camera frames are matched against.
    pub fn set_lidar_edges(&mut self, features: &LidarFeatures) {
        self.lidar_edges = features.edges.clone();
        self.occluders = features.occluders.clone();
    }

    /// The current estimate of the static bracket `T_head_camera`.
    pub fn t_head_camera(&self) -> Isometry3<f64> {
        self.t_camera_head.inverse()
    }

    /// `T_camera_lidar(q)` with the current bracket: the extrinsic to use for a frame taken at head joints `q`.
    pub fn t_camera_lidar(&self, q_pan: f64, q_tilt: f64) -> Isometry3<f64> {
        self.t_camera_head * self.t_head_lidar(q_pan, q_tilt)
    }

    fn t_head_lidar(&self, q_pan: f64, q_tilt: f64) -> Isometry3<f64> {
        self.model.t_base_head(q_pan, q_tilt).inverse() * self.model.t_base_lidar()
    }

    /// Every update so far.
    pub fn log(&self) -> &[RecalibEvent] {
        &self.log
    }

    /// An IMU sample: a specific force this far from 1 g is an impact.
    pub fn push_imu(&mut self, s: &ImuSample) {
        let excess = (s.linear_acceleration.norm() - 9.80665).abs();
        if excess > self.cfg.impact_accel {
            tracing::info!(stamp = s.stamp.0, excess, "impact: recalibration on the next frames");
            self.impact = Some(s.stamp);
        }
    }

    fn frame_residual(&self, t_camera_lidar: &Isometry3<f64>, edges: &ImageEdges) -> (f64, usize) {
        let index = EdgeIndex::new(edges);
        let occl = (!self.occluders.is_empty()).then_some(self.occluders.as_slice());
        let m =
            find_matches(&self.lidar_edges, t_camera_lidar, &self.proj, &index, &self.solver, self.cfg.gate_px, occl);
        let r2: f64 = m
            .iter()
            .map(|mm| {
                let uv = self.proj.project(&(t_camera_lidar * mm.p).coords).unwrap_or(mm.q);
                mm.n.dot(&(uv - mm.q)).powi(2)
            })
            .sum();
        (if m.is_empty() { f64::NAN } else { (r2 / m.len() as f64).sqrt() }, m.len())
    }

    /// One camera frame at head joints `(q_pan, q_tilt)`, the LiDAR then at `t_edges_lidar` in the frame of the
    /// edges given to [`Self::set_lidar_edges`]: monitor, and re-estimate when triggered.
    pub fn push_camera_frame(
        &mut self,
        stamp: Stamp,
        gray: &Gray,
        q_pan: f64,
        q_tilt: f64,
        t_edges_lidar: &Isometry3<f64>,
    ) -> Result<FrameReport, CalibError> {
        if self.lidar_edges.is_empty() {
            return Err(CalibError::Input { reason: "no LiDAR edges yet: call set_lidar_edges first".into() });
        }
        let edges = detect_image_edges(gray, &self.image)?;
        let t_head_edges = self.t_head_lidar(q_pan, q_tilt) * t_edges_lidar.inverse();
        let (residual, matches) = self.frame_residual(&(self.t_camera_head * t_head_edges), &edges);
        self.window.push_back(Frame { stamp, t_head_edges, edges, residual });
        while self.window.front().is_some_and(|f| stamp.secs_since(f.stamp) > self.cfg.window_s) {
            self.window.pop_front();
        }
        // Baseline: the median of the first frames, then a slow running mean of frames that look aligned.
        let res = if residual.is_finite() { residual } else { self.cfg.gate_px };
        let baseline = match self.baseline {
            None => {
                self.warmup.push(res);
                if self.warmup.len() >= 3 {
                    let mut w = self.warmup.clone();
                    w.sort_by(f64::total_cmp);
                    self.baseline = Some(w[w.len() / 2]);
                }
                res
            }
            Some(b) => b,
        };
        let high = self.baseline.is_some() && res > self.cfg.residual_ratio * baseline;
        self.above = if high { self.above + 1 } else { 0 };
        if !high && let Some(b) = self.baseline.as_mut() {
            *b = 0.95 * *b + 0.05 * res;
        }
        let cooled = self.last_update.is_none_or(|t| stamp.secs_since(t) >= self.cfg.cooldown_s);
        let trigger = if self.impact.is_some() && cooled {
            Some(Trigger::Impact)
        } else if self.above >= self.cfg.trigger_frames && cooled {
            Some(Trigger::Residual)
        } else {
            None
        };
        let mut update = None;
        if let Some(trig) = trigger {
            // Frames since the cause: the impact, or the run of high residuals.
            let since = match trig {
                Trigger::Impact => self.impact.unwrap_or(stamp),
                Trigger::Residual => {
                    let n = self.above.min(self.window.len());
                    self.window[self.window.len() - n].stamp
                }
            };
            let frames: Vec<usize> = (0..self.window.len()).filter(|&i| self.window[i].stamp >= since).collect();
            if frames.len() >= self.cfg.trigger_frames.max(1) {
                let ev = self.reestimate(stamp, trig, &frames);
                if let Some(ev) = ev {
                    tracing::info!(
                        stamp = stamp.0,
                        trigger = ?ev.trigger,
                        rotation_change_deg = ev.rotation_change_deg,
                        translation_change_m = ev.translation_change_m,
                        eta = ev.eta,
                        "extrinsic updated"
                    );
                    self.log.push(ev.clone());
                    self.last_update = Some(stamp);
                    self.impact = None;
                    self.above = 0;
                    update = Some(ev);
                }
            }
        }
        Ok(FrameReport {
            stamp,
            residual_px: residual,
            matches,
            baseline_px: self.baseline.unwrap_or(baseline),
            update,
        })
    }

    /// Alg. S3 on the frames `idx` of the window, coarse-to-fine gates; `None` when the data cannot support it.
    fn reestimate(&mut self, stamp: Stamp, trigger: Trigger, idx: &[usize]) -> Option<RecalibEvent> {
        let before = self.t_camera_head;
        let mut w = cayley_inv(before.rotation.to_rotation_matrix().matrix());
        let mut p = before.translation.vector;
        let gates = [self.cfg.gate_px * 3.0, self.cfg.gate_px * 1.5, self.cfg.gate_px * 0.6, self.cfg.gate_px * 0.35];
        let mut iterations = 0;
        let (mut eta, mut sigma_rot_deg, mut n_matches) = (self.cfg.eta0, f64::NAN, 0);
        let indices: Vec<EdgeIndex> = idx.iter().map(|&i| EdgeIndex::new(&self.window[i].edges)).collect();
        let occluders: Vec<Vec<Point3<f32>>> = idx
            .iter()
            .map(|&i| {
                let t = self.window[i].t_head_edges.cast::<f32>();
                self.occluders.iter().map(|o| t * o).collect()
            })
            .collect();
        // A knock bends the bracket: rotation by degrees, translation by millimetres. The coarse gates (where
        // wrong matches are common) solve for the rotation alone; the fine gates for all six parameters, the
        // translation tied to its value before the update by a prior of `translation_prior_m` (in pixel units:
        // the residuals are ~1 px).
        let p_before = p;
        let prior = 1.0 / self.cfg.translation_prior_m.powi(2);
        'outer: for (gi, gate) in gates.into_iter().enumerate() {
            let rotation_only = gi < 2 || !self.cfg.translation;
            for _ in 0..(self.cfg.max_iterations / gates.len()).max(1) {
                let t = Isometry3::from_parts(Translation3::from(p), UnitQuaternion::from_matrix(&cayley(&w)));
                // Matches of every frame, with points moved into the head frame.
                let mut all: Vec<Match> = Vec::new();
                for (j, &i) in idx.iter().enumerate() {
                    let f = &self.window[i];
                    let pts: Vec<EdgePoint> = self
                        .lidar_edges
                        .iter()
                        .map(|e| EdgePoint {
                            p: f.t_head_edges * e.p,
                            dir: f.t_head_edges.rotation * e.dir,
                            kind: e.kind,
                        })
                        .collect();
                    let occl = (!occluders[j].is_empty()).then_some(occluders[j].as_slice());
                    let m = find_matches(&pts, &t, &self.proj, &indices[j], &self.solver, gate, occl);
                    all.extend(m);
                }
                n_matches = all.len();
                if all.len() < self.solver.min_matches {
                    break 'outer;
                }
                // ∂R/∂ω_k by central differences of the Cayley map (exact enough, 3 evaluations).
                let h = 1e-6;
                let dr: Vec<Matrix3<f64>> = (0..3)
                    .map(|kk| {
                        let mut e = Vector3::zeros();
                        e[kk] = h;
                        (cayley(&(w + e)) - cayley(&(w - e))) / (2.0 * h)
                    })
                    .collect();
                let r_mat = cayley(&w);
                let (mut jtj, mut jtr, mut wr2) = (Matrix6::zeros(), Vector6::zeros(), 0.0);
                for mm in &all {
                    let pc = r_mat * mm.p.coords + p;
                    let Some((uv, jp)) = self.proj.project_jac(&pc) else { continue };
                    let r = mm.n.dot(&(uv - mm.q));
                    let nj = mm.n.transpose() * jp;
                    let mut row = Vector6::zeros();
                    for kk in 0..3 {
                        row[kk] = (nj * (dr[kk] * mm.p.coords))[0];
                        row[3 + kk] = nj[kk];
                    }
                    let wgt = if r.abs() <= self.solver.huber_px { 1.0 } else { self.solver.huber_px / r.abs() };
                    jtj += row * row.transpose() * wgt;
                    jtr += row * (wgt * r);
                    wr2 += wgt * r * r;
                }
                // σ_pred²: the rotation variance of this estimate (dθ ≈ 2 dω) in units of sigma_ref².
                let sigma2_px = wr2 / (all.len().saturating_sub(6).max(1)) as f64;
                let cov = jtj.try_inverse().map(|c| c * sigma2_px);
                sigma_rot_deg = cov
                    .map(|c| 2.0 * (c[(0, 0)] + c[(1, 1)] + c[(2, 2)]).max(0.0).sqrt())
                    .unwrap_or(f64::INFINITY)
                    .to_degrees();
                let sigma2 = (sigma_rot_deg / self.cfg.sigma_ref_deg).powi(2);
                eta = self.cfg.eta0 / (1.0 + sigma2);
                let mut a = jtj;
                let mut b = jtr;
                for d in 0..6 {
                    a[(d, d)] += self.cfg.damping * jtj[(d, d)].max(1e-12) + 1e-12;
                }
                for d in 3..6 {
                    if rotation_only {
                        // Translation held: decouple it and ask for no step.
                        for e in 0..6 {
                            a[(d, e)] = 0.0;
                            a[(e, d)] = 0.0;
                        }
                        a[(d, d)] = 1.0;
                        b[d] = 0.0;
                    } else {
                        a[(d, d)] += prior;
                        b[d] += prior * (p[d - 3] - p_before[d - 3]);
                    }
                }
                let Some(delta) = a.cholesky().map(|c| c.solve(&-b)) else { break 'outer };
                w += delta.fixed_rows::<3>(0) * eta;
                p += delta.fixed_rows::<3>(3) * eta;
                iterations += 1;
                if delta.norm() < self.cfg.tolerance {
                    break;
                }
            }
        }
        if iterations == 0 {
            return None;
        }
        let after = Isometry3::from_parts(
            Translation3::from(p),
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(cayley(&w))),
        );
        self.t_camera_head = after;
        Some(RecalibEvent {
            stamp,
            trigger,
            frames_used: idx.len(),
            matches: n_matches,
            iterations,
            eta,
            sigma_rot_deg,
            rotation_change_deg: after.rotation.angle_to(&before.rotation).to_degrees(),
            translation_change_m: (after.translation.vector - before.translation.vector).norm(),
            t_head_camera: after.inverse(),
        })
    }

    /// Residuals of the frames still in the window (for logs and tests).
    pub fn window_residuals(&self) -> Vec<(Stamp, f64)> {
        self.window.iter().map(|f| (f.stamp, f.residual)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cayley_round_trips() {
        let w = Vector3::new(0.1, -0.2, 0.05);
        let r = cayley(&w);
        assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
        assert!((cayley_inv(&r) - w).norm() < 1e-12);
        let angle = UnitQuaternion::from_matrix(&r).angle();
        assert!((angle - 2.0 * w.norm().atan()).abs() < 1e-12);
    }
}
