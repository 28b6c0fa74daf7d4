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
use crate::solve::{EdgeIndex, Match, Projector, alignment_score, find_matches, score_map};

/// What started a re-estimation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Trigger {
    Impact,
    Residual,
    /// A refinement asked for by the caller (e.g. once a walking robot stands still after an update: the poses
    /// of a still robot do not drift between the LiDAR edges and the images).
    Refine,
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
    /// The estimate (applied unless `rejected`).
    pub t_head_camera: Isometry3<f64>,
    /// Why the estimate was not applied (the bracket is unchanged): its own uncertainty is beyond
    /// `max_sigma_deg` — the data of these frames cannot decide.
    pub rejected: Option<String>,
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
    /// The updates since a change did not bring the residual back to its level before it: the bracket before them
    /// is restored (this one) and the change reported as not corrected.
    pub reverted: Option<Isometry3<f64>>,
}

/// A new LiDAR edge set on probation: its residuals on the frames it has seen beside the current set.
struct NextEdges {
    edges: Vec<EdgePoint>,
    occluders: Vec<Point3<f32>>,
    residuals: Vec<f64>,
}

/// From a trigger until the residual is back where it was before the change.
struct Recovery {
    /// The baseline before the change: the level the updates must bring the residual back to.
    reference: f64,
    /// The bracket before the first update (restored if the updates do not converge).
    t_camera_head_before: Isometry3<f64>,
    updates: usize,
    /// Of those, applied (not rejected): while none is, the bracket is not changing.
    applied: usize,
    /// Frames in a row at the reference level since the last update.
    good: usize,
}

/// Frames a new edge set is measured on before it replaces the current one.
const HANDOVER_FRAMES: usize = 3;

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
    /// A new edge set being measured beside the current one before it replaces it (see `set_lidar_edges`).
    next_edges: Option<NextEdges>,
    /// After a trigger: until the residual is back at its level before the change (see `push_camera_frame`).
    recovery: Option<Recovery>,
    /// The updates after a change did not converge and were undone: no residual trigger until this time (an
    /// impact or a [`Self::refine`] still can). The change stays unresolved until a refinement succeeds.
    gave_up_until: Option<Stamp>,
    unresolved: bool,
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
            next_edges: None,
            recovery: None,
            gave_up_until: None,
            unresolved: false,
            window: VecDeque::new(),
            baseline: None,
            warmup: Vec::new(),
            above: 0,
            impact: None,
            last_update: None,
            log: Vec::new(),
        }
    }

    /// New LiDAR edges (in the frame `t_edges_lidar` refers to) for the camera frames to be matched against.
    ///
    /// The first set is used at once. A later one (a walking robot's view moves on) is measured beside the current
    /// set for a few frames and then replaces it, the residual baseline moving to its own level: the monitor never
    /// compares one set's residuals with another's baseline (a better or worse set is not a bent bracket). A
    /// re-estimation meanwhile cancels the hand-over: those frames may straddle the change.
    pub fn set_lidar_edges(&mut self, features: &LidarFeatures) {
        if self.lidar_edges.is_empty() {
            self.lidar_edges = features.edges.clone();
            self.occluders = features.occluders.clone();
        } else {
            self.next_edges = Some(NextEdges {
                edges: features.edges.clone(),
                occluders: features.occluders.clone(),
                residuals: Vec::new(),
            });
        }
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

    /// An impact has been seen (IMU spike or [`Self::note_impact`]) and no re-estimation has answered it yet.
    pub fn impact_pending(&self) -> bool {
        self.impact.is_some()
    }

    /// An impact seen elsewhere (the runtime's fall detection): re-estimate on the frames from `stamp` on.
    pub fn note_impact(&mut self, stamp: Stamp) {
        tracing::info!(stamp = stamp.0, "impact reported: recalibration on the next frames");
        self.impact = Some(stamp);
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
        self.residual_against(&self.lidar_edges, &self.occluders, t_camera_lidar, edges)
    }

    fn residual_against(
        &self,
        lidar_edges: &[EdgePoint],
        occluders: &[Point3<f32>],
        t_camera_lidar: &Isometry3<f64>,
        edges: &ImageEdges,
    ) -> (f64, usize) {
        let index = EdgeIndex::new(edges);
        let occl = (!occluders.is_empty()).then_some(occluders);
        let m = find_matches(lidar_edges, t_camera_lidar, &self.proj, &index, &self.solver, self.cfg.gate_px, occl);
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
        let t_camera_edges = self.t_camera_head * t_head_edges;
        let (residual, matches) = self.frame_residual(&t_camera_edges, &edges);
        if let Some(next) = &self.next_edges {
            let (r, _) = self.residual_against(&next.edges, &next.occluders, &t_camera_edges, &edges);
            let r = if r.is_finite() { r } else { self.cfg.gate_px };
            if let Some(n) = self.next_edges.as_mut() {
                n.residuals.push(r);
            }
        }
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
        // In recovery the residual is held to its level before the change; otherwise to the running baseline.
        let high = match &self.recovery {
            Some(r) => res > self.cfg.converged_ratio * r.reference,
            None => self.baseline.is_some() && res > self.cfg.residual_ratio * baseline,
        };
        self.above = if high { self.above + 1 } else { 0 };
        let mut reverted = None;
        if let Some(r) = self.recovery.as_mut() {
            r.good = if high { 0 } else { r.good + 1 };
            if r.good >= 2 * self.cfg.trigger_frames.max(1) {
                tracing::info!(stamp = stamp.0, updates = r.updates, "recalibration converged");
                self.recovery = None;
            }
        }
        // Hand over to a new edge set once it has been measured on a few frames that are not high (never in
        // recovery, never across a trigger: a re-estimation drops the set on probation). Its level on those frames
        // becomes the baseline: fresh edges carry less odometry drift than the current set, and a different set of
        // edges has its own level (neither says anything about the bracket; a bend shows as a jump on the frames).
        if self.above == 0
            && self.recovery.is_none()
            && self.next_edges.as_ref().is_some_and(|n| n.residuals.len() >= HANDOVER_FRAMES)
            && let Some(n) = self.next_edges.take()
        {
            let mut r = n.residuals.clone();
            r.sort_by(f64::total_cmp);
            let level = r[r.len() / 2];
            let b = level;
            self.lidar_edges = n.edges;
            self.occluders = n.occluders;
            self.baseline = Some(b);
            return Ok(FrameReport { stamp, residual_px: residual, matches, baseline_px: b, update: None, reverted });
        }
        if !high
            && self.recovery.is_none()
            && let Some(b) = self.baseline.as_mut()
        {
            *b = 0.95 * *b + 0.05 * res;
        }
        let cooled = self.last_update.is_none_or(|t| stamp.secs_since(t) >= self.cfg.cooldown_s);
        let resting = self.gave_up_until.is_some_and(|t| stamp < t);
        let trigger = if self.impact.is_some() && cooled {
            Some(Trigger::Impact)
        } else if self.above >= self.cfg.trigger_frames && cooled && !resting {
            Some(Trigger::Residual)
        } else {
            None
        };
        let mut update = None;
        if let Some(trig) = trigger {
            // Frames since the cause: the impact, or the run of high residuals.
            let since = match trig {
                Trigger::Impact => self.impact.unwrap_or(stamp),
                Trigger::Residual | Trigger::Refine => {
                    let n = self.above.min(self.window.len());
                    self.window[self.window.len() - n].stamp
                }
            };
            let frames: Vec<usize> = (0..self.window.len()).filter(|&i| self.window[i].stamp >= since).collect();
            let span = frames.first().map_or(0.0, |&i| stamp.secs_since(self.window[i].stamp));
            if frames.len() >= self.cfg.trigger_frames.max(1) && span >= self.cfg.update_s {
                let recovering = self.recovery.get_or_insert(Recovery {
                    reference: self.baseline.unwrap_or(baseline),
                    t_camera_head_before: self.t_camera_head,
                    updates: 0,
                    applied: 0,
                    good: 0,
                });
                if recovering.updates >= self.cfg.max_updates {
                    // The updates did not bring it back: keep the bracket from before the change, say so. When
                    // none was applied (every estimate too uncertain) there is nothing to restore: the bracket is
                    // kept and the change stays unresolved.
                    let before = recovering.t_camera_head_before;
                    let changed = before != self.t_camera_head;
                    if changed {
                        tracing::warn!(
                            stamp = stamp.0,
                            updates = recovering.updates,
                            "recalibration did not converge: the bracket before the change is restored"
                        );
                    } else {
                        tracing::info!(
                            stamp = stamp.0,
                            estimates = recovering.updates,
                            "the edge residual rose but no estimate could decide: the bracket is kept"
                        );
                    }
                    self.t_camera_head = before;
                    self.recovery = None;
                    self.impact = None;
                    self.above = 0;
                    self.last_update = Some(stamp);
                    // Wait for better data (the robot standing still, an impact) before trying again.
                    self.gave_up_until = Some(stamp.add_secs(10.0));
                    self.unresolved = true;
                    reverted = changed.then(|| before.inverse());
                } else {
                    let ev = self.reestimate(stamp, trig, &frames);
                    // The frames a hand-over was measured on may straddle the change: start it again later.
                    self.next_edges = None;
                    if let Some(ev) = ev {
                        tracing::info!(
                            stamp = stamp.0,
                            trigger = ?ev.trigger,
                            rotation_change_deg = ev.rotation_change_deg,
                            translation_change_m = ev.translation_change_m,
                            eta = ev.eta,
                            "extrinsic updated"
                        );
                        if let Some(r) = self.recovery.as_mut() {
                            r.updates += 1;
                            r.applied += usize::from(ev.rejected.is_none());
                            r.good = 0;
                        }
                        self.log.push(ev.clone());
                        self.last_update = Some(stamp);
                        self.impact = None;
                        self.above = 0;
                        update = Some(ev);
                    }
                }
            }
        }
        Ok(FrameReport {
            stamp,
            residual_px: residual,
            matches,
            baseline_px: self.recovery.as_ref().map_or(self.baseline.unwrap_or(baseline), |r| r.reference),
            update,
            reverted,
        })
    }

    /// The coarse start of a re-estimation: a grid of bracket rotations around the current one (camera frame,
    /// ±`search_deg`), scored on blurred edge-distance maps of a few of the frames (the offline solver's coarse
    /// search, rotation only). A bend of a degree moves the edges ≈10 px, where the coarse gates' nearest matches
    /// can be the wrong edges of a repetitive texture; the score counts every edge near its image edge at once.
    fn rotation_search(&self, idx: &[usize]) -> Isometry3<f64> {
        let half = self.cfg.search_deg.to_radians();
        if half <= 0.0 || idx.is_empty() {
            return self.t_camera_head;
        }
        let nr = 4i32;
        let step = half / nr as f64;
        let blur = (self.proj.c.fx * step).clamp(2.0, 12.0);
        let stride = (self.lidar_edges.len() / 500).max(1);
        let sample: Vec<EdgePoint> = self.lidar_edges.iter().step_by(stride).copied().collect();
        let picks: Vec<usize> = {
            let mut p = vec![idx[0], idx[idx.len() / 2], idx[idx.len() - 1]];
            p.dedup();
            p
        };
        let frames: Vec<(Isometry3<f64>, Vec<f32>, usize)> = picks
            .iter()
            .map(|&i| {
                let f = &self.window[i];
                (f.t_head_edges, score_map(&f.edges, blur), f.edges.map.width)
            })
            .collect();
        let score = |t_ch: &Isometry3<f64>| -> f64 {
            frames.iter().map(|(the, map, w)| alignment_score(&sample, &(t_ch * the), &self.proj, map, *w)).sum()
        };
        let t0 = self.t_camera_head;
        let (mut best, mut best_score) = (t0, score(&t0));
        let initial = best_score;
        for a in -nr..=nr {
            for b in -nr..=nr {
                for c in -nr..=nr {
                    let w = Vector3::new(a as f64, b as f64, c as f64) * step;
                    let t = Isometry3::from_parts(Translation3::identity(), UnitQuaternion::from_scaled_axis(w)) * t0;
                    let sc = score(&t);
                    if sc > best_score {
                        (best, best_score) = (t, sc);
                    }
                }
            }
        }
        // Only a clearly better cell moves the start (noise in a flat score must not).
        if best_score > 1.05 * initial { best } else { t0 }
    }

    /// Alg. S3 on the frames `idx` of the window, coarse-to-fine gates; `None` when the data cannot support it.
    fn reestimate(&mut self, stamp: Stamp, trigger: Trigger, idx: &[usize]) -> Option<RecalibEvent> {
        let before = self.t_camera_head;
        let start = self.rotation_search(idx);
        let mut w = cayley_inv(start.rotation.to_rotation_matrix().matrix());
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
        // An estimate less certain than max_sigma_deg is not applied. (Tried: accepting up to 0.2° when the change
        // is over 5σ and brings the window's residual back to its level before the change. On a bend at 6.5 s of
        // the test walk that accepted a wrong 1° turn, a false minimum on the corner's repeated texture, which only
        // the standing refinement undid 11 s later: the frames' residual cannot tell such a minimum from the truth.)
        let rejected = (sigma_rot_deg.is_nan() || sigma_rot_deg > self.cfg.max_sigma_deg).then(|| {
            format!("its own uncertainty σ {sigma_rot_deg:.3}° is over max_sigma_deg = {}°", self.cfg.max_sigma_deg)
        });
        if rejected.is_none() {
            self.t_camera_head = after;
        }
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
            rejected,
        })
    }

    /// Re-estimates on every frame in the window now (see [`Trigger::Refine`]); `None` when there are too few frames or
    /// the data cannot support it. Like any update it is logged, and applied unless rejected.
    pub fn refine(&mut self, stamp: Stamp) -> Option<RecalibEvent> {
        if self.lidar_edges.is_empty() || self.window.len() < self.cfg.trigger_frames.max(1) {
            return None;
        }
        let frames: Vec<usize> = (0..self.window.len()).collect();
        let ev = self.reestimate(stamp, Trigger::Refine, &frames)?;
        tracing::info!(stamp = stamp.0, rotation_change_deg = ev.rotation_change_deg, "extrinsic refined");
        self.next_edges = None;
        self.log.push(ev.clone());
        self.last_update = Some(stamp);
        if ev.rejected.is_none() {
            self.unresolved = false;
            self.gave_up_until = None;
            self.recovery = None;
            self.above = 0;
        }
        Some(ev)
    }

    /// A change the updates could not correct is waiting (see [`FrameReport::reverted`]): a refinement on better
    /// data (a robot standing still) is due.
    pub fn is_unresolved(&self) -> bool {
        self.unresolved
    }

    /// The bracket is in question now: the last frame's residual was high, an impact awaits its update, or a change
    /// is still being corrected by applied updates. (A map should not fuse images placed by it until this clears;
    /// while every estimate is rejected the bracket is not changing, and waiting would only delay the map.)
    pub fn is_in_question(&self) -> bool {
        self.above > 0 || self.impact.is_some() || self.recovery.as_ref().is_some_and(|r| r.applied > 0)
    }

    /// Re-estimations since a change have not yet brought the residual back to its level before it.
    pub fn is_recovering(&self) -> bool {
        self.recovery.is_some()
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
