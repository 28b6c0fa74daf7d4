//! One camera frame through the map: track from the prior (the odometry's head-compensated camera pose), then
//! either update the map (a mapped frame) or keep it for evaluation (a held-out frame: tracked, never mapped;
//! rendered from the final map at its tracked pose by [`GsSlam::evaluate_heldout`]). The Table 5 ablations are options: without the odometry prior the pose is predicted
//! at constant velocity from the last two estimates and tracked with more iterations (the paper: 60); without the
//! adaptive weight λ1, λ2 are used as they are ([`GsConfig::adaptive_weight`]).

use std::time::Instant;

use nalgebra::Isometry3;

use super::GsConfig;
use super::frame::Frame;
use super::map::{MapStats, Mapper};
use super::render::Renderer;
use super::track::{TrackResult, track};
use crate::eval::image::{psnr, ssim};

/// How a run treats its frames.
#[derive(Debug, Clone, PartialEq)]
pub struct PipelineOptions {
    /// Every n-th frame (the n-th, 2n-th, ...) is held out; 0 = none.
    pub holdout_every: usize,
    /// Start tracking from the odometry prior (false: the "without LiDAR odometry" ablation).
    pub use_prior: bool,
    /// Tracking iterations without the prior (the paper: 60).
    pub no_prior_iterations: usize,
    /// Every n-th mapped frame (the first, the n+1-th, ...) is kept to be rendered from the final map at its
    /// tracked pose: the training-view figures SplaTAM and MonoGS publish (views the map was fitted to, so not a
    /// test of novel views; kept apart from the held-out ones). 0 = none.
    pub train_eval_every: usize,
}

impl Default for PipelineOptions {
    fn default() -> Self {
        PipelineOptions { holdout_every: 8, use_prior: true, no_prior_iterations: 60, train_eval_every: 0 }
    }
}

/// What became of one frame.
#[derive(Debug, Clone)]
pub struct FrameReport {
    pub stamp_ns: i64,
    pub heldout: bool,
    /// Without a prior, tracking lost the frame ([`super::TrackConfig::lost_loss_factor`]; every frame after the
    /// first lost one is lost too): it was neither mapped nor scored, and its pose is not to be trusted.
    pub lost: bool,
    /// The pose tracking started from and the one it returned.
    pub t_world_camera_initial: Isometry3<f64>,
    pub t_world_camera: Isometry3<f64>,
    pub track: Option<TrackResult>,
    pub map: Option<MapStats>,
    pub ms_tracking: f64,
    pub ms_mapping: f64,
}

/// The Gaussian SLAM back end: the map, its keyframes, the recent poses.
#[derive(Debug, Clone)]
pub struct GsSlam {
    pub cfg: GsConfig,
    pub opts: PipelineOptions,
    pub mapper: Mapper,
    frames: usize,
    poses: Vec<Isometry3<f64>>,
    /// Held-out frames and their tracked poses, rendered at the end.
    heldout: Vec<(Frame, Isometry3<f64>)>,
    /// Training views kept for the final evaluation: stamp, rgb8 (a quarter of the memory of the f32 frame, and
    /// 8-bit is what the image was), tracked pose.
    train_views: Vec<(i64, Vec<u8>, Isometry3<f64>)>,
    mapped: usize,
    /// The last tracked frames' final losses (lost frames not included).
    recent_losses: std::collections::VecDeque<f64>,
    /// Without a prior, once tracking has lost a frame there is nothing to find the next one from (no
    /// relocalisation): every frame after it is lost too, and the map keeps what it had.
    lost_for_good: bool,
}

impl GsSlam {
    pub fn new(cfg: GsConfig, opts: PipelineOptions, renderer: Renderer) -> GsSlam {
        GsSlam {
            cfg,
            opts,
            mapper: Mapper::new(renderer),
            frames: 0,
            poses: Vec::new(),
            heldout: Vec::new(),
            train_views: Vec::new(),
            mapped: 0,
            recent_losses: std::collections::VecDeque::new(),
            lost_for_good: false,
        }
    }

    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Whether the frame at `index` (0-based, in arrival order) is held out. The first frame never is.
    pub fn is_heldout(&self, index: usize) -> bool {
        let n = self.opts.holdout_every;
        n > 0 && index > 0 && (index + 1).is_multiple_of(n)
    }

    /// Processes one frame; `prior_t_world_camera` is the odometry's camera pose at the frame's stamp (used for
    /// the first frame even without the prior, to anchor the map in the odometry's world frame).
    pub fn process(&mut self, frame: &Frame, prior_t_world_camera: &Isometry3<f64>) -> FrameReport {
        let index = self.frames;
        self.frames += 1;
        let heldout = self.is_heldout(index);
        let initial = if self.opts.use_prior || self.poses.is_empty() {
            *prior_t_world_camera
        } else if self.poses.len() == 1 {
            self.poses[0]
        } else {
            let (a, b) = (self.poses[self.poses.len() - 2], self.poses[self.poses.len() - 1]);
            b * (a.inverse() * b)
        };
        let t0 = Instant::now();
        let tracked = (!self.mapper.gaussians.is_empty()).then(|| {
            let iters = if self.opts.use_prior { self.cfg.track.iterations } else { self.opts.no_prior_iterations };
            track(&self.mapper.renderer, &self.mapper.gaussians, frame, &initial, &self.cfg, iters)
        });
        let ms_tracking = t0.elapsed().as_secs_f64() * 1e3;
        let pose = tracked.as_ref().map_or(initial, |t| t.t_world_camera);
        self.poses.push(pose);
        // Only without a prior: there each frame starts from the last ones' poses, so one bad frame runs away (on
        // 7-Scenes the error doubled each frame from frame 34). With the odometry's prior every frame starts from
        // an independent pose, and a frame whose loss jumps there is evidence the runtime's online recalibration
        // acts on (a bent camera bracket), not a lost track: it is mapped and scored as before.
        let lost = !self.opts.use_prior
            && (self.lost_for_good || tracked.as_ref().is_some_and(|t| self.is_lost(t.loss_final)));
        self.lost_for_good |= lost;
        if let Some(t) = tracked.as_ref().filter(|_| !lost) {
            self.recent_losses.push_back(t.loss_final);
            if self.recent_losses.len() > 20 {
                self.recent_losses.pop_front();
            }
        }
        let mut report = FrameReport {
            stamp_ns: frame.stamp_ns,
            heldout,
            lost,
            t_world_camera_initial: initial,
            t_world_camera: pose,
            track: tracked,
            map: None,
            ms_tracking,
            ms_mapping: 0.0,
        };
        if lost {
            // Neither mapped nor scored: a render at a lost pose measures the tracking failure, which the report
            // carries, not the map.
        } else if heldout {
            self.heldout.push((frame.clone(), pose));
        } else {
            let t1 = Instant::now();
            report.map = Some(self.mapper.update(frame, &pose, &self.cfg));
            report.ms_mapping = t1.elapsed().as_secs_f64() * 1e3;
            let n = self.opts.train_eval_every;
            if n > 0 && self.mapped.is_multiple_of(n) {
                self.train_views.push((frame.stamp_ns, Frame::rgb8(&frame.rgb), pose));
            }
            self.mapped += 1;
        }
        report
    }

    /// Whether a tracked loss is far above the recent ones (`track.lost_loss_factor` × their median).
    fn is_lost(&self, loss: f64) -> bool {
        let k = f64::from(self.cfg.track.lost_loss_factor);
        if k <= 0.0 || self.recent_losses.len() < 5 {
            return false;
        }
        let mut v: Vec<f64> = self.recent_losses.iter().copied().collect();
        let mid = v.len() / 2;
        let median = *v.select_nth_unstable_by(mid, f64::total_cmp).1;
        // A NaN loss is lost too.
        loss.is_nan() || loss > k * median
    }

    /// Ends the sequence: the final map refinement over the keyframes (`map.final_iterations` steps); returns its
    /// milliseconds. Call before [`Self::evaluate_heldout`] and writing the map.
    pub fn finish(&mut self) -> f64 {
        let iters = self.cfg.map.final_iterations;
        self.mapper.refine(iters, &self.cfg)
    }

    /// Renders every held-out frame from the final map at its tracked pose and scores it against the frame (the
    /// usual protocol: the map has then also seen the frames after it, as it has the ones before).
    pub fn evaluate_heldout(&self) -> Vec<HeldoutEval> {
        self.heldout.iter().map(|(frame, pose)| self.score(frame.stamp_ns, frame.rgb.clone(), pose)).collect()
    }

    /// Renders the kept training views ([`PipelineOptions::train_eval_every`]) from the final map at their tracked
    /// poses and scores them: SplaTAM's and MonoGS's published protocol, not a test of unseen views.
    pub fn evaluate_training_views(&self) -> Vec<HeldoutEval> {
        self.train_views
            .iter()
            .map(|(stamp, rgb8, pose)| self.score(*stamp, rgb8.iter().map(|&v| f32::from(v) / 255.0).collect(), pose))
            .collect()
    }

    fn score(&self, stamp_ns: i64, target: Vec<f32>, pose: &Isometry3<f64>) -> HeldoutEval {
        let out = self.mapper.renderer.render(&self.mapper.gaussians, &pose.inverse());
        let cam = self.mapper.renderer.camera;
        let render: Vec<f32> = out.color.iter().map(|v| v.clamp(0.0, 1.0)).collect();
        HeldoutEval {
            stamp_ns,
            psnr_db: psnr(&render, &target),
            ssim: ssim(&render, &target, cam.width, cam.height, 3),
            t_world_camera: *pose,
            render,
            target,
        }
    }

    /// Every frame's tracked pose, in arrival order (held-out frames included).
    pub fn poses(&self) -> &[Isometry3<f64>] {
        &self.poses
    }
}

/// One held-out frame rendered from the final map.
#[derive(Debug, Clone)]
pub struct HeldoutEval {
    pub stamp_ns: i64,
    pub t_world_camera: Isometry3<f64>,
    /// RGB in [0, 1], interleaved.
    pub render: Vec<f32>,
    pub target: Vec<f32>,
    pub psnr_db: f64,
    /// `None` for images smaller than the SSIM window.
    pub ssim: Option<f64>,
}
