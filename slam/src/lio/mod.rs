//! LiDAR-inertial odometry: an iterated error-state Kalman filter (FAST-LIO2 style) with reliability-aware updates.
//!
//! The state (R, p, v, b_g, b_a, g) of the IMU frame is propagated at IMU rate ([`state`]); each LiDAR frame is
//! undistorted point by point to its end time with the propagated poses, downsampled, and registered against the
//! incremental local map ([`map`]) by the iterated update ([`update`]); the frame then joins the map. The filter
//! starts after a static period (gravity direction and gyro bias from the mean IMU readings of a still window).
//! LiDAR times are the clock: IMU samples are moved onto it by `time_offset_s` and integrated between frames.

mod config;
pub mod map;
pub mod state;
pub mod sync;
pub mod update;

use std::collections::VecDeque;
use std::time::Instant;

pub use config::LioConfig;
pub use sync::associate_nearest;

use nalgebra::{Isometry3, Matrix3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3};

use map::{KeyMap, VoxelMap};
use state::{BA, BG, Cov, GRAV, POS, ProcessNoise, ROT, State, VEL};

/// Errors of the odometry, naming the input and the value at fault.
#[derive(Debug, thiserror::Error)]
pub enum LioError {
    #[error("{path}: {reason}")]
    Config { path: String, reason: String },
    #[error("config key `{key}`: {reason}")]
    ConfigValue { key: String, reason: String },
    #[error("LiDAR frame at {stamp}: skipped: {reason}")]
    BadFrame { stamp: msgs::Stamp, reason: String },
    #[error("odometry diverged at {stamp}: {reason}")]
    Diverged { stamp: msgs::Stamp, reason: String },
}

/// Where the sensors sit on the base (pelvis).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Extrinsics {
    pub t_base_imu: Isometry3<f64>,
    pub t_base_lidar: Isometry3<f64>,
}

/// How the update of one frame went (for logs and tests).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameDiagnostics {
    /// Valid points of the frame, and after downsampling.
    pub points_valid: usize,
    pub points_downsampled: usize,
    /// Points with a map plane, and rejected by the per-point / block NIS gates.
    pub points_matched: usize,
    pub rejected_points: usize,
    pub rejected_blocks: usize,
    pub iterations: usize,
    /// Mean NIS per degree of freedom at the prior.
    pub nis_per_dof: f64,
    /// Ascending eigenvalues of the translation block of the LiDAR information (1/m²).
    pub info_eig_trans: [f64; 3],
    /// Those eigenvalues over the total point weight: the share of the points' information along each direction.
    pub info_share_trans: [f64; 3],
    /// The least constrained translation direction (world), whether or not it counts as degenerate.
    pub weakest_dir: [f64; 3],
    /// Weak translation directions (world frame) when degenerate.
    pub weak_dirs: Vec<[f64; 3]>,
    /// Process-noise scale used for this frame's propagation (≥ 1).
    pub q_scale: f64,
    /// False when no update ran (first frame, too few matches): the pose is the IMU prediction.
    pub updated: bool,
    pub map_cells: usize,
    /// The update's correction of the IMU prediction: rotation (rad, IMU frame) and position (m, world).
    pub correction: [f64; 6],
    /// Time in the stages: propagation + undistortion + downsampling, the update, the map insertion (ms).
    pub ms_deskew: f64,
    pub ms_update: f64,
    pub ms_map: f64,
    /// Of `ms_update`, the map search and plane fits.
    pub ms_associate: f64,
}

/// The result of one LiDAR frame.
#[derive(Debug, Clone)]
pub struct LioOutput {
    /// The LiDAR frame's end time.
    pub stamp: msgs::Stamp,
    /// world: gravity-aligned (z up), origin/yaw at the initial base pose.
    pub t_world_base: Isometry3<f64>,
    pub v_world: Vector3<f64>,
    /// [rotation, translation] of the base, in the base frame's perturbation (right) convention.
    pub pose_covariance: Matrix6<f64>,
    pub degenerate: bool,
    pub points_used: usize,
    pub ms_total: f64,
    /// This frame's points undistorted to the end time, in world.
    pub deskewed_world: Vec<Point3<f32>>,
    pub diagnostics: FrameDiagnostics,
}

#[derive(Debug, Clone, Copy)]
struct ImuMeas {
    /// On the LiDAR clock, ns.
    t: i64,
    w: Vector3<f64>,
    a: Vector3<f64>,
}

#[derive(Debug, Clone)]
struct Filter {
    x: State,
    cov: Cov,
    /// Time of `x`, ns (LiDAR clock).
    t: i64,
    /// The IMU reading in force at `t`.
    last: ImuMeas,
}

/// One propagated pose inside a frame, with the rates that hold until the next knot.
#[derive(Debug, Clone, Copy)]
struct Knot {
    t: i64,
    rot: Matrix3<f64>,
    pos: Vector3<f64>,
    vel: Vector3<f64>,
    acc: Vector3<f64>,
    omega: Vector3<f64>,
}

/// Running counts over a run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LioStats {
    pub frames_in: u64,
    pub frames_out: u64,
    pub frames_skipped: u64,
    pub frames_initializing: u64,
    pub degenerate_frames: u64,
    pub imu_dropped: u64,
}

/// The odometry.
#[derive(Debug, Clone)]
pub struct Lio {
    cfg: LioConfig,
    extrinsics: Extrinsics,
    t_imu_lidar: Isometry3<f64>,
    t_imu_base: Isometry3<f64>,
    noise: ProcessNoise,
    imu: VecDeque<ImuMeas>,
    last_imu_stamp: Option<msgs::Stamp>,
    init_window: VecDeque<ImuMeas>,
    filter: Option<Filter>,
    map: VoxelMap,
    last_frame_end: Option<msgs::Stamp>,
    last_prune_pos: Vector3<f64>,
    q_scale: f64,
    stats: LioStats,
}

impl Lio {
    pub fn new(cfg: LioConfig, extrinsics: Extrinsics) -> Result<Lio, LioError> {
        cfg.validate()?;
        let t_imu_lidar = extrinsics.t_base_imu.inverse() * extrinsics.t_base_lidar;
        let t_imu_base = extrinsics.t_base_imu.inverse();
        let noise = ProcessNoise {
            gyro: cfg.gyro_noise.powi(2),
            accel: cfg.accel_noise.powi(2),
            gyro_bias: cfg.gyro_bias_walk.powi(2),
            accel_bias: cfg.accel_bias_walk.powi(2),
        };
        let map = VoxelMap::new(cfg.map_voxel_m, cfg.map_points_per_voxel);
        Ok(Lio {
            cfg,
            extrinsics,
            t_imu_lidar,
            t_imu_base,
            noise,
            imu: VecDeque::new(),
            last_imu_stamp: None,
            init_window: VecDeque::new(),
            filter: None,
            map,
            last_frame_end: None,
            last_prune_pos: Vector3::zeros(),
            q_scale: 1.0,
            stats: LioStats::default(),
        })
    }

    pub fn config(&self) -> &LioConfig {
        &self.cfg
    }

    pub fn extrinsics(&self) -> &Extrinsics {
        &self.extrinsics
    }

    pub fn stats(&self) -> &LioStats {
        &self.stats
    }

    /// True once the static-period initialization is done.
    pub fn is_initialized(&self) -> bool {
        self.filter.is_some()
    }

    /// The current estimates of the gyro bias, accelerometer bias (IMU frame) and gravity (world), once initialized.
    pub fn biases_and_gravity(&self) -> Option<(Vector3<f64>, Vector3<f64>, Vector3<f64>)> {
        self.filter.as_ref().map(|f| (f.x.bg, f.x.ba, f.x.grav))
    }

    /// IMU samples in stamp order (out-of-order ones are dropped with a logged reason).
    pub fn push_imu(&mut self, sample: &msgs::ImuSample) {
        let finite = sample.angular_velocity.iter().chain(sample.linear_acceleration.iter()).all(|v| v.is_finite());
        if !finite {
            self.stats.imu_dropped += 1;
            tracing::warn!(stamp = %sample.stamp, "IMU sample dropped: non-finite reading");
            return;
        }
        if let Some(last) = self.last_imu_stamp
            && sample.stamp <= last
        {
            self.stats.imu_dropped += 1;
            tracing::warn!(stamp = %sample.stamp, last = %last, "IMU sample dropped: stamp not after the previous one");
            return;
        }
        self.last_imu_stamp = Some(sample.stamp);
        let m = ImuMeas {
            t: sample.stamp.nanos() - (self.cfg.time_offset_s * 1e9).round() as i64,
            w: sample.angular_velocity,
            a: sample.linear_acceleration,
        };
        if self.filter.is_some() {
            self.imu.push_back(m);
        } else {
            self.init_window.push_back(m);
            self.try_initialize();
        }
    }

    /// Static-period initialization over a sliding window: still enough when the means of the window's quarters
    /// agree (servo vibration and sensor noise average out within a quarter; walking or being carried does not), so
    /// a vibrating, slightly swaying robot still initializes. The window's mean readings are gravity and gyro bias.
    fn try_initialize(&mut self) {
        let need = (self.cfg.init_duration_s * 1e9) as i64;
        loop {
            let (Some(first), Some(last)) = (self.init_window.front(), self.init_window.back()) else { return };
            if last.t - first.t < need {
                return;
            }
            let (t0, last) = (first.t, *last);
            let n = self.init_window.len() as f64;
            let mean_w = self.init_window.iter().map(|m| m.w).sum::<Vector3<f64>>() / n;
            let mean_a = self.init_window.iter().map(|m| m.a).sum::<Vector3<f64>>() / n;
            let span = (last.t - t0).max(1);
            let mut quarters = [(Vector3::zeros(), Vector3::zeros(), 0.0f64); 4];
            for m in &self.init_window {
                let q = (((m.t - t0) * 4 / span) as usize).min(3);
                quarters[q].0 += m.w;
                quarters[q].1 += m.a;
                quarters[q].2 += 1.0;
            }
            let (mut dw, mut da) = (0.0f64, 0.0f64);
            for (w, a, k) in &quarters {
                if *k > 0.0 {
                    dw = dw.max((w / *k - mean_w).norm());
                    da = da.max((a / *k - mean_a).norm());
                }
            }
            if dw <= self.cfg.init_max_gyro_dev && da <= self.cfg.init_max_accel_dev && mean_a.norm() > 5.0 {
                self.initialize(last, mean_w, mean_a);
                self.init_window.clear();
                return;
            }
            tracing::debug!(gyro_dev = dw, accel_dev = da, "not still yet: sliding the initialization window");
            self.init_window.pop_front();
        }
    }

    fn initialize(&mut self, last: ImuMeas, mean_w: Vector3<f64>, mean_a: Vector3<f64>) {
        let r0 = UnitQuaternion::rotation_between(&mean_a, &Vector3::z())
            .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI));
        let r_wb = r0 * self.t_imu_base.rotation;
        let (_, _, yaw) = r_wb.euler_angles();
        let fix = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -yaw);
        let rot = fix * r0;
        let r_wb = rot * self.t_imu_base.rotation;
        let pos = r_wb * self.extrinsics.t_base_imu.translation.vector;
        let x = State {
            rot,
            pos,
            vel: Vector3::zeros(),
            bg: mean_w,
            ba: Vector3::zeros(),
            grav: Vector3::new(0.0, 0.0, -mean_a.norm()),
        };
        let mut cov = Cov::zeros();
        let set = |cov: &mut Cov, i: usize, v: [f64; 3]| {
            for (k, vk) in v.iter().enumerate() {
                cov[(i + k, i + k)] = *vk;
            }
        };
        set(&mut cov, ROT, [1e-4, 1e-4, 1e-6]);
        set(&mut cov, POS, [1e-6; 3]);
        set(&mut cov, VEL, [1e-4; 3]);
        set(&mut cov, BG, [1e-6; 3]);
        set(&mut cov, BA, [self.cfg.init_accel_bias_std.powi(2); 3]);
        // Gravity's direction: its σ in m/s² across the vector, as an angle.
        let g_dir_var = (self.cfg.init_gravity_std / mean_a.norm()).powi(2);
        cov[(GRAV, GRAV)] = g_dir_var;
        cov[(GRAV + 1, GRAV + 1)] = g_dir_var;
        tracing::info!(
            gyro_bias = ?mean_w, gravity = mean_a.norm(), "initialized from a still period of {} s", self.cfg.init_duration_s
        );
        self.last_prune_pos = pos;
        self.filter = Some(Filter { x, cov, t: last.t, last });
    }

    fn bad(&mut self, stamp: msgs::Stamp, reason: String) -> LioError {
        self.stats.frames_skipped += 1;
        tracing::warn!(%stamp, "LiDAR frame skipped: {reason}");
        LioError::BadFrame { stamp, reason }
    }

    /// One LiDAR frame; Ok(None) while initializing (static period); Err(LioError::BadFrame{..}) for a skipped
    /// frame — the filter goes on.
    pub fn push_lidar(&mut self, frame: &msgs::LidarFrame) -> Result<Option<LioOutput>, LioError> {
        let clock = Instant::now();
        self.stats.frames_in += 1;
        let stamp = frame.stamp;
        if frame.points.is_empty() {
            return Err(self.bad(stamp, "empty frame".into()));
        }
        let (rmin2, rmax2) = (self.cfg.min_range_m.powi(2), self.cfg.max_range_m.powi(2));
        let (mut nan, mut out_of_range) = (0usize, 0usize);
        let mut valid: Vec<(u32, Vector3<f64>)> = Vec::with_capacity(frame.points.len());
        for p in &frame.points {
            if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
                nan += 1;
                continue;
            }
            let v = Vector3::new(f64::from(p.x), f64::from(p.y), f64::from(p.z));
            let r2 = v.norm_squared();
            if r2 < rmin2 || r2 > rmax2 {
                out_of_range += 1;
                continue;
            }
            valid.push((p.offset_ns, v));
        }
        if valid.len() < self.cfg.min_points {
            return Err(self.bad(
                stamp,
                format!(
                    "{} of {} points usable (< min_points {}): {nan} non-finite, {out_of_range} outside [{}, {}] m",
                    valid.len(),
                    frame.points.len(),
                    self.cfg.min_points,
                    self.cfg.min_range_m,
                    self.cfg.max_range_m
                ),
            ));
        }
        let max_off = valid.iter().map(|v| v.0).max().unwrap_or(0);
        let end = stamp.add_nanos(i64::from(max_off));
        if let Some(last) = self.last_frame_end
            && end <= last
        {
            return Err(self.bad(stamp, format!("frame end {end} is not after the previous frame's end {last}")));
        }
        let Some(f) = self.filter.as_ref() else {
            self.stats.frames_initializing += 1;
            self.last_frame_end = Some(end);
            return Ok(None);
        };
        if end.nanos() <= f.t {
            self.stats.frames_initializing += 1;
            self.last_frame_end = Some(end);
            return Ok(None);
        }
        let last_imu_t = self.imu.back().map_or(f.last.t, |m| m.t);
        let gap = (end.nanos() - last_imu_t) as f64 * 1e-9;
        if gap > self.cfg.max_imu_gap_s {
            return Err(self.bad(stamp, format!("no IMU data for the last {gap:.3} s of the frame")));
        }
        self.last_frame_end = Some(end);

        // Propagate to the frame's end, keeping the knots for the undistortion.
        let q_scale = self.q_scale;
        let t_end = end.nanos();
        let knots = self.propagate_to(t_end, q_scale);
        let f = self.filter.as_ref().ok_or_else(|| LioError::Diverged { stamp, reason: "lost the filter".into() })?;
        let prior = f.x.clone();
        let prior_cov = f.cov;

        // Undistort every point to the IMU frame at the frame's end.
        let end_knot = knots.last().copied();
        let (r_end_t, p_end) = match end_knot {
            Some(k) => (k.rot.transpose(), k.pos),
            None => (prior.rot.to_rotation_matrix().into_inner().transpose(), prior.pos),
        };
        let (ril, til) =
            (self.t_imu_lidar.rotation.to_rotation_matrix().into_inner(), self.t_imu_lidar.translation.vector);
        let mut deskewed: Vec<Vector3<f64>> = Vec::with_capacity(valid.len());
        let mut ranges: Vec<f64> = Vec::with_capacity(valid.len());
        let mut ki = 0usize;
        for (off, p) in &valid {
            let t = stamp.nanos() + i64::from(*off);
            // Offsets are mostly increasing: walk the knot pointer, step back when a point goes back in time.
            while ki + 1 < knots.len() && knots[ki + 1].t <= t {
                ki += 1;
            }
            while ki > 0 && knots[ki].t > t {
                ki -= 1;
            }
            let pi = ril * p + til;
            let q = match knots.get(ki) {
                Some(k) => {
                    let dt = (t - k.t).max(0) as f64 * 1e-9;
                    // First order in the rotation within one IMU period (≤ a few mrad).
                    let body = pi + k.omega.cross(&pi) * dt;
                    let w = k.rot * body + k.pos + k.vel * dt + 0.5 * k.acc * dt * dt;
                    r_end_t * (w - p_end)
                }
                None => pi,
            };
            deskewed.push(q);
            ranges.push(p.norm());
        }

        // Downsample (first point of each voxel, scan order kept for the NIS blocks).
        let inv = 1.0 / self.cfg.downsample_voxel_m;
        let mut seen: KeyMap<()> = KeyMap::default();
        seen.reserve(deskewed.len() / 2);
        let mut ds_pts = Vec::with_capacity(deskewed.len() / 2);
        let mut ds_rng = Vec::with_capacity(deskewed.len() / 2);
        for (q, r) in deskewed.iter().zip(&ranges) {
            let key = map::key_of(q, inv);
            if seen.insert(key, ()).is_none() {
                ds_pts.push(*q);
                ds_rng.push(*r);
            }
        }

        let mut diag = FrameDiagnostics {
            points_valid: valid.len(),
            points_downsampled: ds_pts.len(),
            q_scale,
            ..Default::default()
        };
        diag.ms_deskew = clock.elapsed().as_secs_f64() * 1e3;
        let mut degenerate = false;
        let mut used = 0;
        let (post, post_cov) = if self.map.is_empty() {
            (prior.clone(), prior_cov)
        } else {
            match update::iterated_update(&prior, &prior_cov, &ds_pts, &ds_rng, &self.map, &self.cfg) {
                Some(rep) if rep.state.is_finite() && rep.cov.iter().all(|v| v.is_finite()) => {
                    diag.points_matched = rep.matched;
                    diag.rejected_points = rep.rejected_points;
                    diag.rejected_blocks = rep.rejected_blocks;
                    diag.iterations = rep.iterations;
                    diag.nis_per_dof = rep.nis_per_dof;
                    diag.info_eig_trans = [rep.info_eig_trans.x, rep.info_eig_trans.y, rep.info_eig_trans.z];
                    diag.info_share_trans = [rep.info_share_trans.x, rep.info_share_trans.y, rep.info_share_trans.z];
                    diag.weakest_dir = [rep.weakest_dir.x, rep.weakest_dir.y, rep.weakest_dir.z];
                    diag.weak_dirs = rep.weak_dirs.iter().map(|v| [v.x, v.y, v.z]).collect();
                    diag.updated = true;
                    diag.ms_associate = rep.ms_associate;
                    degenerate = rep.degenerate;
                    used = rep.used;
                    (rep.state, rep.cov)
                }
                _ => {
                    degenerate = true;
                    tracing::warn!(%stamp, "too few map matches: the pose is the IMU prediction");
                    (prior.clone(), prior_cov)
                }
            }
        };
        // Q inflation (Alg. S4 line 4): the next propagation's process noise grows with this frame's inconsistency.
        self.q_scale = if diag.updated {
            diag.nis_per_dof.clamp(1.0, self.cfg.q_inflation_max)
        } else if self.map.is_empty() {
            1.0
        } else {
            self.cfg.q_inflation_max
        };
        if degenerate {
            self.stats.degenerate_frames += 1;
        }

        diag.ms_update = clock.elapsed().as_secs_f64() * 1e3 - diag.ms_deskew;
        // Correct the filter, put the frame into the map.
        let r_end = post.rot.to_rotation_matrix().into_inner();
        let world: Vec<Vector3<f64>> = deskewed.iter().map(|q| r_end * q + post.pos).collect();
        self.map.insert(world.iter().copied());
        if (post.pos - self.last_prune_pos).norm() > 0.1 * self.cfg.map_radius_m {
            self.map.retain_near(&post.pos, self.cfg.map_radius_m);
            self.last_prune_pos = post.pos;
        }
        diag.map_cells = self.map.len();
        diag.ms_map = clock.elapsed().as_secs_f64() * 1e3 - diag.ms_deskew - diag.ms_update;
        let c = post.boxminus(&prior);
        diag.correction = [c[0], c[1], c[2], c[3], c[4], c[5]];
        if let Some(f) = self.filter.as_mut() {
            f.x = post.clone();
            f.cov = post_cov;
        }

        let t_world_imu = Isometry3::from_parts(Translation3::from(post.pos), post.rot);
        let t_world_base = t_world_imu * self.t_imu_base;
        // Pose covariance of the base: the IMU pose error maps through the fixed extrinsic.
        let pose_covariance = base_pose_covariance(&post_cov, &self.t_imu_base);
        self.stats.frames_out += 1;
        Ok(Some(LioOutput {
            stamp: end,
            t_world_base,
            v_world: post.vel,
            pose_covariance,
            degenerate,
            points_used: used,
            ms_total: clock.elapsed().as_secs_f64() * 1e3,
            deskewed_world: world.iter().map(|w| Point3::new(w.x as f32, w.y as f32, w.z as f32)).collect(),
            diagnostics: diag,
        }))
    }

    /// Propagates the filter through the buffered IMU samples up to `t_end` (ns), returning the knots.
    fn propagate_to(&mut self, t_end: i64, q_scale: f64) -> Vec<Knot> {
        let Some(f) = self.filter.as_mut() else { return Vec::new() };
        let mut knots = Vec::with_capacity(64);
        let knot = |f: &Filter, w: &Vector3<f64>, a: &Vector3<f64>| {
            let rot = f.x.rot.to_rotation_matrix().into_inner();
            Knot { t: f.t, rot, pos: f.x.pos, vel: f.x.vel, acc: rot * (a - f.x.ba) + f.x.grav, omega: w - f.x.bg }
        };
        while let Some(m) = self.imu.front().copied() {
            if m.t > t_end {
                break;
            }
            self.imu.pop_front();
            if m.t <= f.t {
                f.last = m;
                continue;
            }
            // Mid-point readings over the interval between two samples.
            let w = 0.5 * (f.last.w + m.w);
            let a = 0.5 * (f.last.a + m.a);
            knots.push(knot(f, &w, &a));
            let dt = (m.t - f.t) as f64 * 1e-9;
            state::propagate(&mut f.x, &mut f.cov, &w, &a, dt, &self.noise, q_scale);
            f.t = m.t;
            f.last = m;
        }
        if t_end > f.t {
            let (w, a) = (f.last.w, f.last.a);
            knots.push(knot(f, &w, &a));
            let dt = (t_end - f.t) as f64 * 1e-9;
            state::propagate(&mut f.x, &mut f.cov, &w, &a, dt, &self.noise, q_scale);
            f.t = t_end;
        }
        let (w, a) = (f.last.w, f.last.a);
        knots.push(knot(f, &w, &a));
        knots
    }

    /// World-frame points of the local map within `radius` of `center` (the Gaussian map's dense depth prior).
    pub fn map_points_near(&self, center: &Point3<f64>, radius: f64) -> Vec<Point3<f32>> {
        self.map.points_near(&center.coords, radius)
    }
}

/// The covariance of `T_world_base = T_world_imu · T_imu_base` ([rotation, translation], right perturbations) from
/// the filter's IMU pose covariance.
fn base_pose_covariance(cov: &Cov, t_imu_base: &Isometry3<f64>) -> Matrix6<f64> {
    // δθ_b = R_ibᵀ δθ_i ; δp_b (world) = δp_i − R_wi [t_ib]× δθ_i — expressed here with the world-frame δp.
    let rib_t = t_imu_base.rotation.to_rotation_matrix().into_inner().transpose();
    let mut j = Matrix6::<f64>::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&rib_t);
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&Matrix3::identity());
    let _ = state::skew(&t_imu_base.translation.vector);
    let c = cov.fixed_view::<6, 6>(0, 0).into_owned();
    j * c * j.transpose()
}
