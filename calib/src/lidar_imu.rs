//! LiDAR–IMU initialization from the first seconds of motion, after LI-Init (Zhu et al., "Robust Real-time
//! LiDAR-inertial Initialization", IROS 2022). It owns the clock offset between the LiDAR and the IMU, the extrinsic
//! `T_imu_lidar` (rotation and lever arm), their uncertainties, and the refusal when the motion does not decide them.
//!
//! Input: LiDAR-only poses `T_world_lidar` (any odometry; `world` need not be level) and raw IMU samples. Three
//! stages, each closed-form or one-dimensional, so no initial guess is needed:
//! 1. time offset: Pearson correlation of angular-rate magnitudes (rotation-invariant, so it needs no extrinsic):
//!    the LiDAR's rate from consecutive poses, the gyro's averaged exactly over the same interval shifted by the
//!    candidate offset; a grid over ±window, the peak refined by a parabola;
//! 2. rotation: hand-eye on the aligned rates, `ω_imu = R ω_lidar + b_g`, by Kabsch on the centred rates (bias
//!    included, closed form); the offset is then refined jointly by minimizing this fit's residual over the offset
//!    (golden section), which uses the rates' directions, not only their magnitudes;
//! 3. lever arm: the second divided difference of the IMU's position `p_lidar + R_world_lidar p_lidar_imu` over
//!    three poses equals the hat-kernel integral of its acceleration, which the IMU gives as
//!    `R_world_imu (f − b_a) + g` (`R_world_imu` integrated from the gyro between poses). That is linear in
//!    (p, g, b_a) and differentiates the noisy poses only once. Lever-arm directions whose information (Schur
//!    complement of the normal matrix) is too small are reported unobservable and left at 0.
//!
//! 1σ figures come from the least-squares residuals. Every stage checks its excitation and its fit, and refuses
//! (`CalibError::Input` / `Solver`, naming the figure and its threshold) rather than give a confident wrong answer.

use nalgebra::{Isometry3, Matrix3, Matrix6, SMatrix, SVector, SymmetricEigen, Translation3, UnitQuaternion, Vector3};

use crate::CalibError;

type Matrix3x9 = SMatrix<f64, 3, 9>;
type Matrix9 = SMatrix<f64, 9, 9>;
type Vector9 = SVector<f64, 9>;
type Matrix3x6 = SMatrix<f64, 3, 6>;

/// Step of the gyro integration inside the acceleration windows (s).
const INTEGRATION_STEP_S: f64 = 1e-3;
/// A lever-arm axis with more than this share in the unobservable subspace is unobservable.
const UNOBSERVABLE_AXIS_SHARE: f64 = 0.1;

/// Settings of [`estimate_lidar_imu`]; `Default` gives the values documented on each field.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarImuConfig {
    /// Largest |time offset| searched, s (the correlation window is ± this). 0.2.
    pub max_time_offset_s: f64,
    /// Grid step of the correlation search, s; the peak is refined below it. 0.001.
    pub search_step_s: f64,
    /// Least total length of the LiDAR intervals with IMU data around them, s. 5.
    pub min_duration_s: f64,
    /// Consecutive poses farther apart than this are not differenced, s. 0.3.
    pub max_pose_gap_s: f64,
    /// Largest gap between IMU samples over the LiDAR's span, s. 0.05.
    pub max_imu_gap_s: f64,
    /// Least RMS of the LiDAR's angular rate about its mean, rad/s. 0.2.
    pub min_rotation_excitation_rad_s: f64,
    /// Least RMS rate about the second-best-excited axis, rad/s (hand-eye needs two axes). 0.05.
    pub min_second_axis_excitation_rad_s: f64,
    /// Least peak of the rate-magnitude correlation. 0.8.
    pub min_correlation: f64,
    /// Least margin of the peak over the highest correlation outside its lobe (else ambiguous). 0.05.
    pub min_peak_margin: f64,
    /// Rate residuals above this many RMS are outliers (failed odometry frames), dropped before refinement. 4.
    pub outlier_sigmas: f64,
    /// Largest hand-eye residual RMS over the gyro rate's RMS about its mean. 0.25.
    pub max_rate_residual_ratio: f64,
    /// Largest 1σ of the time offset, s. 0.002.
    pub max_time_offset_std_s: f64,
    /// Largest 1σ of the rotation about any axis, degrees. 0.5.
    pub max_rotation_std_deg: f64,
    /// Half width of the acceleration windows (three poses about this far apart), s. 0.3.
    pub accel_half_window_s: f64,
    /// Prior 1σ of the accelerometer bias, m/s² (keeps it apart from gravity when the IMU tilts little). 0.3.
    pub accel_bias_prior_std: f64,
    /// A lever-arm direction is observable when its RMS gain `|α×u + ω×(ω×u)|` reaches this, rad/s², ... 0.3.
    pub min_lever_arm_excitation_rad_s2: f64,
    /// ... and its 1σ is at most this, m. 0.01.
    pub max_translation_std_m: f64,
    /// |g| must come out within this range, m/s² (else the poses' scale or the IMU's units are wrong). [9.3, 10.3].
    pub gravity_range_m_s2: [f64; 2],
}

impl Default for LidarImuConfig {
    fn default() -> Self {
        LidarImuConfig {
            max_time_offset_s: 0.2,
            search_step_s: 0.001,
            min_duration_s: 5.0,
            max_pose_gap_s: 0.3,
            max_imu_gap_s: 0.05,
            min_rotation_excitation_rad_s: 0.2,
            min_second_axis_excitation_rad_s: 0.05,
            min_correlation: 0.8,
            min_peak_margin: 0.05,
            outlier_sigmas: 4.0,
            max_rate_residual_ratio: 0.25,
            max_time_offset_std_s: 0.002,
            max_rotation_std_deg: 0.5,
            accel_half_window_s: 0.3,
            accel_bias_prior_std: 0.3,
            min_lever_arm_excitation_rad_s2: 0.3,
            max_translation_std_m: 0.01,
            gravity_range_m_s2: [9.3, 10.3],
        }
    }
}

impl LidarImuConfig {
    /// Every value finite and in range.
    pub fn validate(&self) -> Result<(), CalibError> {
        let bad = |key: &str, v: f64, why: &str| CalibError::Input { reason: format!("config `{key}` = {v}: {why}") };
        let positive = [
            ("max_time_offset_s", self.max_time_offset_s),
            ("search_step_s", self.search_step_s),
            ("min_duration_s", self.min_duration_s),
            ("max_pose_gap_s", self.max_pose_gap_s),
            ("max_imu_gap_s", self.max_imu_gap_s),
            ("outlier_sigmas", self.outlier_sigmas),
            ("max_rate_residual_ratio", self.max_rate_residual_ratio),
            ("max_time_offset_std_s", self.max_time_offset_std_s),
            ("max_rotation_std_deg", self.max_rotation_std_deg),
            ("accel_half_window_s", self.accel_half_window_s),
            ("accel_bias_prior_std", self.accel_bias_prior_std),
            ("max_translation_std_m", self.max_translation_std_m),
        ];
        for (k, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(k, v, "must be finite and > 0"));
            }
        }
        let non_negative = [
            ("min_rotation_excitation_rad_s", self.min_rotation_excitation_rad_s),
            ("min_second_axis_excitation_rad_s", self.min_second_axis_excitation_rad_s),
            ("min_peak_margin", self.min_peak_margin),
            ("min_lever_arm_excitation_rad_s2", self.min_lever_arm_excitation_rad_s2),
        ];
        for (k, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(k, v, "must be finite and ≥ 0"));
            }
        }
        if !(self.min_correlation.is_finite() && self.min_correlation.abs() <= 1.0) {
            return Err(bad("min_correlation", self.min_correlation, "must lie within [-1, 1]"));
        }
        if self.search_step_s * 4.0 > self.max_time_offset_s {
            return Err(bad("search_step_s", self.search_step_s, "must be at most a quarter of max_time_offset_s"));
        }
        let [g0, g1] = self.gravity_range_m_s2;
        if !(g0.is_finite() && g1.is_finite() && 0.0 < g0 && g0 < g1) {
            return Err(bad("gravity_range_m_s2", g0, "must be finite with 0 < min < max"));
        }
        Ok(())
    }
}

/// What [`estimate_lidar_imu`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct LidarImuResult {
    /// IMU stamp − LiDAR stamp of the same instant, s (`config/lio.toml`'s `time_offset_s`).
    pub time_offset_s: f64,
    pub time_offset_std_s: f64,
    /// Maps LiDAR-frame points into the IMU frame. Unobservable lever-arm axes are 0 there: not to be trusted.
    pub t_imu_lidar: Isometry3<f64>,
    /// 1σ of the rotation about the IMU's x, y, z axes, degrees.
    pub rotation_std_deg: Vector3<f64>,
    /// 1σ of the lever arm along the IMU's axes, m (infinite for unobservable axes).
    pub translation_std_m: Vector3<f64>,
    /// Which of the lever arm's IMU axes the motion decided.
    pub translation_observable: [bool; 3],
    /// RMS lever-arm gain of the information's eigendirections, ascending, rad/s².
    pub lever_arm_excitation_rad_s2: [f64; 3],
    /// Nuisances: gyro and accelerometer biases (IMU frame), gravity in the poses' world frame.
    pub gyro_bias: Vector3<f64>,
    pub accel_bias: Vector3<f64>,
    pub gravity_world: Vector3<f64>,
    /// Peak of the rate-magnitude correlation (Pearson, ≤ 1), its curvature `−c''` at the peak (1/s²: sharper is
    /// larger) and its margin over the highest correlation outside the peak's lobe (over the window's lowest when
    /// the lobe fills the window).
    pub correlation_peak: f64,
    pub correlation_sharpness: f64,
    pub correlation_margin: f64,
    /// RMS of the LiDAR's angular rate about its mean, rad/s.
    pub rotation_excitation_rad_s: f64,
    /// RMS hand-eye residual (rad/s) and acceleration-window residual (m/s).
    pub rate_residual_rms_rad_s: f64,
    pub accel_residual_rms_m_s: f64,
    /// Rate intervals used and dropped as outliers; acceleration windows used.
    pub rate_intervals: usize,
    pub rate_outliers: usize,
    pub accel_windows: usize,
}

/// Estimates the LiDAR–IMU time offset and extrinsic. `lidar`: `(stamp s, T_world_lidar)` in stamp order, stamps on
/// the LiDAR clock as `Stamp::as_secs_f64`; `imu`: the raw samples in stamp order.
pub fn estimate_lidar_imu(
    lidar: &[(f64, Isometry3<f64>)],
    imu: &[msgs::ImuSample],
    cfg: &LidarImuConfig,
) -> Result<LidarImuResult, CalibError> {
    let readings: Vec<_> =
        imu.iter().map(|s| (s.stamp.as_secs_f64(), s.angular_velocity, s.linear_acceleration)).collect();
    estimate_lidar_imu_from_readings(lidar, &readings, cfg)
}

/// [`estimate_lidar_imu`] on plain `(stamp s, gyro rad/s, specific force m/s²)` readings.
pub fn estimate_lidar_imu_from_readings(
    lidar: &[(f64, Isometry3<f64>)],
    imu: &[(f64, Vector3<f64>, Vector3<f64>)],
    cfg: &LidarImuConfig,
) -> Result<LidarImuResult, CalibError> {
    cfg.validate()?;
    let input = |reason: String| CalibError::Input { reason };
    let solver = |reason: String| CalibError::Solver { reason };

    // Inputs: finite, in order; times relative to the first pose.
    if lidar.len() < 3 {
        return Err(input(format!("{} LiDAR poses: at least 3 needed", lidar.len())));
    }
    if imu.len() < 2 {
        return Err(input(format!("{} IMU samples: at least 2 needed", imu.len())));
    }
    let t_ref = lidar[0].0;
    for (i, (t, p)) in lidar.iter().enumerate() {
        let finite =
            t.is_finite() && p.translation.vector.iter().chain(p.rotation.coords.iter()).all(|v| v.is_finite());
        if !finite {
            return Err(input(format!("LiDAR pose {i}: not finite")));
        }
        if i > 0 && *t <= lidar[i - 1].0 {
            return Err(input(format!("LiDAR pose {i}: stamp {t} not after the previous one")));
        }
    }
    for (i, (t, w, a)) in imu.iter().enumerate() {
        if !(t.is_finite() && w.iter().chain(a.iter()).all(|v| v.is_finite())) {
            return Err(input(format!("IMU sample {i}: not finite")));
        }
        if i > 0 && *t <= imu[i - 1].0 {
            return Err(input(format!("IMU sample {i}: stamp {t} not after the previous one")));
        }
    }
    let poses: Vec<(f64, Isometry3<f64>)> = lidar.iter().map(|(t, p)| (t - t_ref, *p)).collect();
    let series = ImuSeries::new(imu.iter().map(|(t, w, a)| (t - t_ref, *w, *a)));

    // Rate intervals with IMU data for every offset searched (and the refinement's bracket).
    let w_max = cfg.max_time_offset_s;
    let slack = w_max + refine_bracket(cfg) + 0.01;
    let (imu_t0, imu_t1) = (series.t[0], series.t[series.t.len() - 1]);
    let intervals: Vec<Interval> = poses
        .windows(2)
        .filter(|p| p[1].0 - p[0].0 <= cfg.max_pose_gap_s && p[0].0 - slack >= imu_t0 && p[1].0 + slack <= imu_t1)
        .map(|p| {
            let dt = p[1].0 - p[0].0;
            Interval { t0: p[0].0, t1: p[1].0, w: (p[0].1.rotation.inverse() * p[1].1.rotation).scaled_axis() / dt }
        })
        .collect();
    let duration: f64 = intervals.iter().map(|i| i.t1 - i.t0).sum();
    if duration < cfg.min_duration_s {
        return Err(input(format!(
            "usable LiDAR–IMU overlap {duration:.2} s ({} intervals) below {} s (IMU {:.2}..{:.2} s, LiDAR \
             {:.2}..{:.2} s, ±{:.2} s searched)",
            intervals.len(),
            cfg.min_duration_s,
            imu_t0,
            imu_t1,
            poses[0].0,
            poses[poses.len() - 1].0,
            w_max
        )));
    }
    let (span0, span1) = (intervals[0].t0 - slack, intervals[intervals.len() - 1].t1 + slack);
    let max_gap =
        series.t.windows(2).filter(|t| t[1] >= span0 && t[0] <= span1).map(|t| t[1] - t[0]).fold(0.0, f64::max);
    if max_gap > cfg.max_imu_gap_s {
        return Err(input(format!("IMU gap {max_gap:.3} s above {} s", cfg.max_imu_gap_s)));
    }

    // Excitation of the rotation.
    let n = intervals.len() as f64;
    let mean_w = intervals.iter().map(|i| i.w).sum::<Vector3<f64>>() / n;
    let cov_w = intervals.iter().map(|i| (i.w - mean_w) * (i.w - mean_w).transpose()).sum::<Matrix3<f64>>() / n;
    let mut eig_w: Vec<f64> = SymmetricEigen::new(cov_w).eigenvalues.iter().map(|v| v.max(0.0)).collect();
    eig_w.sort_by(f64::total_cmp);
    let excitation = cov_w.trace().max(0.0).sqrt();
    if excitation < cfg.min_rotation_excitation_rad_s {
        return Err(input(format!(
            "rotation excitation {excitation:.3} rad/s below {} rad/s: the LiDAR barely turns (static or translating \
             only)",
            cfg.min_rotation_excitation_rad_s
        )));
    }
    let second = eig_w[1].sqrt();
    if second < cfg.min_second_axis_excitation_rad_s {
        return Err(input(format!(
            "rotation excitation about the second axis {second:.3} rad/s below {} rad/s: turning about one axis \
             leaves the rotation about it undecided",
            cfg.min_second_axis_excitation_rad_s
        )));
    }

    // 1. Offset from the rate-magnitude correlation.
    let peak = correlation_peak(&intervals, &series, cfg)?;
    if peak.value < cfg.min_correlation {
        return Err(solver(format!(
            "rate-magnitude correlation peak {:.3} below {} (at {:+.4} s)",
            peak.value, cfg.min_correlation, peak.offset
        )));
    }
    if peak.margin < cfg.min_peak_margin {
        return Err(solver(format!(
            "rate-magnitude correlation ambiguous: peak {:.3} at {:+.4} s only {:.3} above a rival (need {})",
            peak.value, peak.offset, peak.margin, cfg.min_peak_margin
        )));
    }

    // 2. Hand-eye rotation; outliers out; the offset refined on the vector residual.
    let all: Vec<usize> = (0..intervals.len()).collect();
    let first = hand_eye(&intervals, &all, &series, peak.offset);
    let rms0 = (first.ssr / n).sqrt();
    let inliers: Vec<usize> = all
        .iter()
        .copied()
        .filter(|&k| {
            let iv = &intervals[k];
            let y = series.mean_gyro(iv.t0 + peak.offset, iv.t1 + peak.offset);
            (y - first.r * iv.w - first.bias).norm() <= cfg.outlier_sigmas * rms0
        })
        .collect();
    let m = inliers.len();
    if (m as f64) < 0.8 * n || m < 10 {
        return Err(solver(format!(
            "{} of {} rate intervals are outliers of the hand-eye fit (beyond {}× its RMS {rms0:.4} rad/s)",
            intervals.len() - m,
            intervals.len(),
            cfg.outlier_sigmas
        )));
    }
    let ssr_at = |d: f64| hand_eye(&intervals, &inliers, &series, d).ssr;
    let r = refine_bracket(cfg);
    let (lo, hi) = (peak.offset - r, peak.offset + r);
    let d = golden_section(ssr_at, lo, hi, 1e-6);
    if d - lo < 1e-4 || hi - d < 1e-4 {
        return Err(solver(format!(
            "offset refinement hit its bracket {lo:+.4}..{hi:+.4} s: the rate directions disagree with the \
             magnitudes' peak {:+.4} s",
            peak.offset
        )));
    }
    if d.abs() > w_max {
        return Err(solver(format!("offset {d:+.4} s outside the searched ±{w_max} s")));
    }
    let fit = hand_eye(&intervals, &inliers, &series, d);
    let dof = (3 * m) as f64 - 7.0;
    let sigma2 = fit.ssr / dof;
    let h = 2e-3;
    let curv = (ssr_at(d + h) - 2.0 * fit.ssr + ssr_at(d - h)) / (h * h);
    if curv <= 0.0 {
        return Err(solver("hand-eye residual not convex in the time offset".into()));
    }
    let time_std = (2.0 * sigma2 / curv).sqrt();
    let rate_rms = (fit.ssr / m as f64).sqrt();
    let ratio = rate_rms / fit.spread_rms;
    if ratio > cfg.max_rate_residual_ratio {
        return Err(solver(format!(
            "hand-eye residual {rate_rms:.4} rad/s is {ratio:.2} of the gyro rate's RMS (max {}): rates do not \
             match under one rotation",
            cfg.max_rate_residual_ratio
        )));
    }
    if time_std > cfg.max_time_offset_std_s {
        return Err(solver(format!(
            "time offset 1σ {:.2} ms above {:.2} ms",
            time_std * 1e3,
            cfg.max_time_offset_std_s * 1e3
        )));
    }
    let mut info = Matrix6::<f64>::zeros();
    for &k in &inliers {
        let v = fit.r * intervals[k].w;
        let mut j = Matrix3x6::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&v.cross_matrix());
        j.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-Matrix3::identity()));
        info += j.transpose() * j;
    }
    let cov_rot = info
        .try_inverse()
        .ok_or_else(|| solver("hand-eye information singular".into()))?
        .fixed_view::<3, 3>(0, 0)
        .into_owned()
        * sigma2;
    let rotation_std_deg = cov_rot.diagonal().map(|v| v.max(0.0).sqrt().to_degrees());
    if rotation_std_deg.max() > cfg.max_rotation_std_deg {
        return Err(solver(format!(
            "rotation 1σ {:.3}° (about IMU x, y, z: {:.3}, {:.3}, {:.3}) above {}°",
            rotation_std_deg.max(),
            rotation_std_deg.x,
            rotation_std_deg.y,
            rotation_std_deg.z,
            cfg.max_rotation_std_deg
        )));
    }

    // 3. Lever arm, gravity and accelerometer bias.
    let lever = lever_arm(&poses, &series, d, &fit, cfg)?;
    let g = lever.gravity.norm();
    let [g0, g1] = cfg.gravity_range_m_s2;
    if !(g0..=g1).contains(&g) {
        return Err(solver(format!(
            "gravity came out {g:.3} m/s², outside {g0}..{g1}: the poses' scale, the IMU's units or the offset are \
             wrong"
        )));
    }

    let rotation = UnitQuaternion::from_matrix(&fit.r);
    Ok(LidarImuResult {
        time_offset_s: d,
        time_offset_std_s: time_std,
        t_imu_lidar: Isometry3::from_parts(Translation3::from(lever.p), rotation),
        rotation_std_deg,
        translation_std_m: lever.std,
        translation_observable: lever.observable,
        lever_arm_excitation_rad_s2: lever.excitation,
        gyro_bias: fit.bias,
        accel_bias: lever.accel_bias,
        gravity_world: lever.gravity,
        correlation_peak: peak.value,
        correlation_sharpness: peak.sharpness,
        correlation_margin: peak.margin,
        rotation_excitation_rad_s: excitation,
        rate_residual_rms_rad_s: rate_rms,
        accel_residual_rms_m_s: lever.residual_rms,
        rate_intervals: m,
        rate_outliers: intervals.len() - m,
        accel_windows: lever.windows,
    })
}

/// Half width of the joint refinement's bracket around the correlation peak, s.
fn refine_bracket(cfg: &LidarImuConfig) -> f64 {
    (5.0 * cfg.search_step_s).max(0.01)
}

/// The gyro as a piecewise-linear signal, with its running integral for exact interval means.
struct ImuSeries {
    t: Vec<f64>,
    w: Vec<Vector3<f64>>,
    a: Vec<Vector3<f64>>,
    cw: Vec<Vector3<f64>>,
}

impl ImuSeries {
    fn new(samples: impl Iterator<Item = (f64, Vector3<f64>, Vector3<f64>)>) -> ImuSeries {
        let (mut t, mut w, mut a) = (Vec::new(), Vec::new(), Vec::new());
        for (ti, wi, ai) in samples {
            t.push(ti);
            w.push(wi);
            a.push(ai);
        }
        let mut cw = vec![Vector3::zeros(); t.len()];
        for i in 1..t.len() {
            cw[i] = cw[i - 1] + (w[i - 1] + w[i]) * (0.5 * (t[i] - t[i - 1]));
        }
        ImuSeries { t, w, a, cw }
    }

    /// The segment `[t[i], t[i+1]]` holding `x` (the end segments outside).
    fn seg(&self, x: f64) -> usize {
        self.t.partition_point(|&ti| ti <= x).saturating_sub(1).min(self.t.len() - 2)
    }

    fn accel_at(&self, x: f64) -> Vector3<f64> {
        let i = self.seg(x);
        let u = (x - self.t[i]) / (self.t[i + 1] - self.t[i]);
        self.a[i] * (1.0 - u) + self.a[i + 1] * u
    }

    /// ∫ gyro from the first sample to `x`.
    fn gyro_integral(&self, x: f64) -> Vector3<f64> {
        let i = self.seg(x);
        let (h, u) = (self.t[i + 1] - self.t[i], x - self.t[i]);
        self.cw[i] + self.w[i] * u + (self.w[i + 1] - self.w[i]) * (0.5 * u * u / h)
    }

    /// Mean gyro over `[a, b]`, a < b.
    fn mean_gyro(&self, a: f64, b: f64) -> Vector3<f64> {
        (self.gyro_integral(b) - self.gyro_integral(a)) / (b - a)
    }
}

/// Consecutive LiDAR poses: their times and the mean angular rate between them (LiDAR frame).
struct Interval {
    t0: f64,
    t1: f64,
    w: Vector3<f64>,
}

struct Peak {
    offset: f64,
    value: f64,
    sharpness: f64,
    margin: f64,
}

/// Pearson correlation of |ω_lidar| and |mean gyro| over the grid of offsets; the peak refined by a parabola.
fn correlation_peak(iv: &[Interval], imu: &ImuSeries, cfg: &LidarImuConfig) -> Result<Peak, CalibError> {
    let x: Vec<f64> = iv.iter().map(|i| i.w.norm()).collect();
    let steps = (cfg.max_time_offset_s / cfg.search_step_s).floor() as i64;
    let corr = |d: f64| {
        let y: Vec<f64> = iv.iter().map(|i| imu.mean_gyro(i.t0 + d, i.t1 + d).norm()).collect();
        pearson(&x, &y)
    };
    let grid: Vec<f64> = (-steps..=steps).map(|j| j as f64 * cfg.search_step_s).collect();
    let c: Vec<f64> = grid.iter().map(|&d| corr(d)).collect();
    let best = (0..c.len()).max_by(|&a, &b| c[a].total_cmp(&c[b])).unwrap_or(0);
    if best == 0 || best + 1 == c.len() {
        return Err(CalibError::Solver {
            reason: format!(
                "rate-magnitude correlation peaks at the window's edge ({:+.3} s, {:.3}): the offset may lie beyond \
                 ±{} s",
                grid[best], c[best], cfg.max_time_offset_s
            ),
        });
    }
    // The peak's lobe: monotone descent on both sides; the rival is the best value outside it.
    let (mut lo, mut hi) = (best, best);
    while lo > 0 && c[lo - 1] < c[lo] {
        lo -= 1;
    }
    while hi + 1 < c.len() && c[hi + 1] < c[hi] {
        hi += 1;
    }
    let outside = c[..lo].iter().chain(&c[hi + 1..]).copied().fold(f64::NEG_INFINITY, f64::max);
    let rival = if outside.is_finite() { outside } else { c.iter().copied().fold(f64::INFINITY, f64::min) };
    // Parabola through points ±k steps away (about 5 ms: less sensitive to the grid).
    let k = ((0.005 / cfg.search_step_s).round() as usize).clamp(1, best.min(c.len() - 1 - best));
    let hk = k as f64 * cfg.search_step_s;
    let (cm, c0, cp) = (c[best - k], c[best], c[best + k]);
    let denom = cm - 2.0 * c0 + cp;
    let delta = if denom < 0.0 { (0.5 * (cm - cp) / denom * hk).clamp(-hk, hk) } else { 0.0 };
    let value = c0 - 0.25 * (cm - cp) * delta / hk;
    Ok(Peak { offset: grid[best] + delta, value, sharpness: -denom / (hk * hk), margin: value - rival })
}

fn pearson(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx) * (a - mx);
        syy += (b - my) * (b - my);
    }
    if sxx <= 0.0 || syy <= 0.0 { 0.0 } else { sxy / (sxx * syy).sqrt() }
}

/// Hand-eye on rates: `y = R x + b` by Kabsch on the centred rates.
struct HandEye {
    r: Matrix3<f64>,
    bias: Vector3<f64>,
    ssr: f64,
    /// RMS of the gyro rates about their mean.
    spread_rms: f64,
}

fn hand_eye(iv: &[Interval], idx: &[usize], imu: &ImuSeries, d: f64) -> HandEye {
    let n = idx.len() as f64;
    let ys: Vec<Vector3<f64>> = idx.iter().map(|&k| imu.mean_gyro(iv[k].t0 + d, iv[k].t1 + d)).collect();
    let mx = idx.iter().map(|&k| iv[k].w).sum::<Vector3<f64>>() / n;
    let my = ys.iter().sum::<Vector3<f64>>() / n;
    let mut h = Matrix3::zeros();
    for (&k, y) in idx.iter().zip(&ys) {
        h += (y - my) * (iv[k].w - mx).transpose();
    }
    let svd = h.svd(true, true);
    let r = match (svd.u, svd.v_t) {
        (Some(u), Some(vt)) => {
            let s = (u * vt).determinant().signum();
            u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, s)) * vt
        }
        _ => Matrix3::identity(),
    };
    let bias = my - r * mx;
    let ssr = idx.iter().zip(&ys).map(|(&k, y)| (y - r * iv[k].w - bias).norm_squared()).sum();
    let spread_rms = (ys.iter().map(|y| (y - my).norm_squared()).sum::<f64>() / n).sqrt();
    HandEye { r, bias, ssr, spread_rms }
}

/// Minimum of a unimodal `f` on `[a, b]`.
fn golden_section(f: impl Fn(f64) -> f64, mut a: f64, mut b: f64, tol: f64) -> f64 {
    let g = (5f64.sqrt() - 1.0) / 2.0;
    let (mut x1, mut x2) = (b - g * (b - a), a + g * (b - a));
    let (mut f1, mut f2) = (f(x1), f(x2));
    while b - a > tol {
        if f1 < f2 {
            b = x2;
            x2 = x1;
            f2 = f1;
            x1 = b - g * (b - a);
            f1 = f(x1);
        } else {
            a = x1;
            x1 = x2;
            f1 = f2;
            x2 = a + g * (b - a);
            f2 = f(x2);
        }
    }
    0.5 * (a + b)
}

struct LeverArm {
    p: Vector3<f64>,
    std: Vector3<f64>,
    observable: [bool; 3],
    excitation: [f64; 3],
    gravity: Vector3<f64>,
    accel_bias: Vector3<f64>,
    residual_rms: f64,
    windows: usize,
}

/// `∫ K R_world_imu f dτ` and `∫ K R_world_imu dτ` from `tb` to `te` (either side), K falling from 1 at `tb` to 0
/// at `te`, `R_world_imu` integrated from `qb` at `tb` with the bias-corrected gyro.
fn half_window(
    imu: &ImuSeries,
    qb: UnitQuaternion<f64>,
    (tb, te): (f64, f64),
    d: f64,
    bg: &Vector3<f64>,
) -> (Vector3<f64>, Matrix3<f64>) {
    let m = (((te - tb).abs() / INTEGRATION_STEP_S).ceil() as usize).max(1);
    let h = (te - tb) / m as f64;
    let mut q = qb;
    let mut r_prev = q.to_rotation_matrix().into_inner();
    let mut f_prev = imu.accel_at(tb + d);
    let mut k_prev = 1.0;
    let (mut f_int, mut r_int) = (Vector3::zeros(), Matrix3::zeros());
    for j in 0..m {
        let (ta, tn) = (tb + j as f64 * h, tb + (j + 1) as f64 * h);
        let w = imu.mean_gyro(ta.min(tn) + d, ta.max(tn) + d) - bg;
        q *= UnitQuaternion::from_scaled_axis(w * h);
        let r = q.to_rotation_matrix().into_inner();
        let f = imu.accel_at(tn + d);
        let k = 1.0 - (j + 1) as f64 / m as f64;
        let half = 0.5 * h.abs();
        f_int += (r_prev * f_prev * k_prev + r * f * k) * half;
        r_int += (r_prev * k_prev + r * k) * half;
        (r_prev, f_prev, k_prev) = (r, f, k);
    }
    (f_int, r_int)
}

/// Lever arm from acceleration windows of three poses `(a, b, c)`: with `p_li` the IMU's origin in the LiDAR frame,
/// `Δ²[p_wl] + Δ²[R_wl] p_li = ∫K R_wi (f − b_a) dτ + (∫K) g` (Δ² the second divided difference, K the hat).
fn lever_arm(
    poses: &[(f64, Isometry3<f64>)],
    imu: &ImuSeries,
    d: f64,
    fit: &HandEye,
    cfg: &LidarImuConfig,
) -> Result<LeverArm, CalibError> {
    let solver = |reason: String| CalibError::Solver { reason };
    let dt_med = {
        let mut dts: Vec<f64> = poses.windows(2).map(|p| p[1].0 - p[0].0).collect();
        dts.sort_by(f64::total_cmp);
        dts[dts.len() / 2]
    };
    let s = ((cfg.accel_half_window_s / dt_med).round() as usize).max(1);
    let r_li = fit.r.transpose();
    let q_li = UnitQuaternion::from_matrix(&r_li);
    let (imu_t0, imu_t1) = (imu.t[0], imu.t[imu.t.len() - 1]);
    let mut rows: Vec<(Matrix3x9, Vector3<f64>)> = Vec::new();
    let mut h2_sum = 0.0;
    for b in s..poses.len().saturating_sub(s) {
        let (a, c) = (b - s, b + s);
        let (ta, tb, tc) = (poses[a].0, poses[b].0, poses[c].0);
        if poses[a..=c].windows(2).any(|p| p[1].0 - p[0].0 > cfg.max_pose_gap_s) || ta + d < imu_t0 || tc + d > imu_t1 {
            continue;
        }
        let (d1, d2) = (tb - ta, tc - tb);
        let rm = |i: usize| poses[i].1.rotation.to_rotation_matrix().into_inner();
        let pv = |i: usize| poses[i].1.translation.vector;
        let dr = (rm(c) - rm(b)) / d2 - (rm(b) - rm(a)) / d1;
        let dp = (pv(c) - pv(b)) / d2 - (pv(b) - pv(a)) / d1;
        let qb = poses[b].1.rotation * q_li;
        let (f2, r2) = half_window(imu, qb, (tb, tc), d, &fit.bias);
        let (f1, r1) = half_window(imu, qb, (tb, ta), d, &fit.bias);
        let hk = 0.5 * (tc - ta);
        let mut row = Matrix3x9::zeros();
        row.fixed_view_mut::<3, 3>(0, 0).copy_from(&dr);
        row.fixed_view_mut::<3, 3>(0, 3).copy_from(&(-Matrix3::identity() * hk));
        row.fixed_view_mut::<3, 3>(0, 6).copy_from(&(r1 + r2));
        rows.push((row, f1 + f2 - dp));
        h2_sum += hk * hk;
    }
    if rows.len() < 20 {
        return Err(solver(format!("{} acceleration windows: at least 20 needed", rows.len())));
    }
    let mut nm = Matrix9::zeros();
    let mut rhs = Vector9::zeros();
    for (a, z) in &rows {
        nm += a.transpose() * a;
        rhs += a.transpose() * z;
    }
    // Two passes: the accelerometer-bias prior is weighted by the residual's σ of the first.
    let mut sigma = 0.01;
    let mut out = None;
    for _ in 0..2 {
        let mut nb = nm;
        let w = (sigma / cfg.accel_bias_prior_std).powi(2);
        for i in 6..9 {
            nb[(i, i)] += w;
        }
        let n_pp = nb.fixed_view::<3, 3>(0, 0).into_owned();
        let n_pn = nb.fixed_view::<3, 6>(0, 3).into_owned();
        let n_nn = nb.fixed_view::<6, 6>(3, 3).into_owned();
        let n_nn_inv = n_nn
            .cholesky()
            .ok_or_else(|| solver("gravity and accelerometer bias not separable from the windows".into()))?
            .inverse();
        let schur = n_pp - n_pn * n_nn_inv * n_pn.transpose();
        let rhs_p = rhs.fixed_rows::<3>(0) - n_pn * n_nn_inv * rhs.fixed_rows::<6>(3);
        let eig = SymmetricEigen::new(schur);
        let inflate = s as f64; // overlapping windows share data: about s-fold fewer independent ones
        let mut p_li = Vector3::zeros();
        let mut cov = Matrix3::zeros();
        let mut unobs = Matrix3::zeros();
        let mut exc = [0.0; 3];
        for (i, e) in exc.iter_mut().enumerate() {
            let (lam, v) = (eig.eigenvalues[i].max(0.0), eig.eigenvectors.column(i).into_owned());
            *e = (lam / h2_sum).sqrt();
            let std_dir = if lam > 0.0 { sigma * (inflate / lam).sqrt() } else { f64::INFINITY };
            if *e >= cfg.min_lever_arm_excitation_rad_s2 && std_dir <= cfg.max_translation_std_m {
                p_li += v * (v.dot(&rhs_p) / lam);
                cov += v * v.transpose() * (sigma * sigma * inflate / lam);
            } else {
                unobs += v * v.transpose();
            }
        }
        exc.sort_by(f64::total_cmp);
        let nuis = n_nn_inv * (rhs.fixed_rows::<6>(3) - n_pn.transpose() * p_li);
        let mut x = Vector9::zeros();
        x.fixed_rows_mut::<3>(0).copy_from(&p_li);
        x.fixed_rows_mut::<6>(3).copy_from(&nuis);
        let ssr: f64 = rows.iter().map(|(a, z)| (a * x - z).norm_squared()).sum();
        sigma = (ssr / (3 * rows.len() - 9) as f64).sqrt();
        // Into the IMU frame: p_imu_lidar = −R p_li.
        let p = -fit.r * p_li;
        let cov_i = fit.r * cov * fit.r.transpose();
        let unobs_i = fit.r * unobs * fit.r.transpose();
        let mut observable = [false; 3];
        let mut std = Vector3::repeat(f64::INFINITY);
        for i in 0..3 {
            let sd = cov_i[(i, i)].max(0.0).sqrt();
            if unobs_i[(i, i)] <= UNOBSERVABLE_AXIS_SHARE && sd <= cfg.max_translation_std_m {
                observable[i] = true;
                std[i] = sd;
            }
        }
        out = Some(LeverArm {
            p,
            std,
            observable,
            excitation: exc,
            gravity: nuis.fixed_rows::<3>(0).into_owned(),
            accel_bias: nuis.fixed_rows::<3>(3).into_owned(),
            residual_rms: sigma,
            windows: rows.len(),
        });
    }
    out.ok_or_else(|| solver("lever arm not solved".into()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use msgs::{ImuSample, Stamp};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::f64::consts::TAU;

    const EPOCH_NS: i64 = 1_700_000_000_000_000_000;
    const GRAVITY: f64 = 9.80665;

    /// `(axis, amplitude, frequency Hz, phase rad)` sinusoids of the IMU's rotation vector and position.
    struct Motion {
        rot: Vec<(usize, f64, f64, f64)>,
        pos: Vec<(usize, f64, f64, f64)>,
    }

    impl Motion {
        fn rich() -> Motion {
            Motion {
                rot: vec![
                    (0, 0.25, 0.37, 0.3),
                    (1, 0.20, 0.61, 1.1),
                    (2, 0.30, 0.29, 2.0),
                    (0, 0.04, 1.13, 0.7),
                    (1, 0.03, 1.41, 2.5),
                ],
                pos: vec![(0, 0.15, 0.23, 0.0), (1, 0.10, 0.41, 1.0), (2, 0.05, 0.53, 2.0)],
            }
        }

        fn eval(terms: &[(usize, f64, f64, f64)], t: f64, deriv: u32) -> Vector3<f64> {
            let mut v = Vector3::zeros();
            for &(ax, amp, f, ph) in terms {
                let w = TAU * f;
                v[ax] += match deriv {
                    0 => amp * (w * t + ph).sin(),
                    _ => -amp * w * w * (w * t + ph).sin(),
                };
            }
            v
        }

        /// R_world_imu: a fixed tilt, then the rotation vector's sinusoids.
        fn r_wi(&self, t: f64) -> UnitQuaternion<f64> {
            UnitQuaternion::from_euler_angles(0.1, -0.05, 0.3)
                * UnitQuaternion::from_scaled_axis(Self::eval(&self.rot, t, 0))
        }

        fn omega(&self, t: f64) -> Vector3<f64> {
            let e = 1e-5;
            (self.r_wi(t - e).inverse() * self.r_wi(t + e)).scaled_axis() / (2.0 * e)
        }
    }

    fn gauss(rng: &mut ChaCha8Rng) -> f64 {
        let (u1, u2): (f64, f64) = (rng.random::<f64>().max(1e-300), rng.random());
        (-2.0 * u1.ln()).sqrt() * (TAU * u2).cos()
    }

    fn gauss3(rng: &mut ChaCha8Rng, s: f64) -> Vector3<f64> {
        Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * s
    }

    fn truth() -> Isometry3<f64> {
        let axis = nalgebra::Unit::new_normalize(Vector3::new(1.0, -2.0, 0.5));
        Isometry3::from_parts(
            Translation3::new(0.04, -0.02, 0.02),
            UnitQuaternion::from_axis_angle(&axis, 3f64.to_radians()),
        )
    }

    /// IMU at 200 Hz (stamps ahead by `offset`), LiDAR poses at 10 Hz in the first LiDAR pose's frame.
    fn simulate(
        motion: &Motion,
        t_imu_lidar: &Isometry3<f64>,
        offset: f64,
        duration: f64,
        seed: u64,
    ) -> (Vec<(f64, Isometry3<f64>)>, Vec<ImuSample>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (bg, ba) = (Vector3::new(0.01, -0.02, 0.015), Vector3::new(0.05, -0.03, 0.08));
        let g = Vector3::new(0.0, 0.0, -GRAVITY);
        let imu: Vec<ImuSample> = (0..=(duration * 200.0) as i64)
            .map(|i| {
                let t = i as f64 / 200.0;
                let r = motion.r_wi(t);
                let a = Motion::eval(&motion.pos, t, 2);
                ImuSample {
                    stamp: Stamp::from_nanos(EPOCH_NS + ((t + offset) * 1e9).round() as i64),
                    frame_id: "imu".into(),
                    angular_velocity: motion.omega(t) + bg + gauss3(&mut rng, 0.01),
                    linear_acceleration: r.inverse() * (a - g) + ba + gauss3(&mut rng, 0.05),
                    orientation: None,
                    gyro_variance: 1e-4,
                    accel_variance: 2.5e-3,
                }
            })
            .collect();
        let t_wl = |t: f64| {
            Isometry3::from_parts(Translation3::from(Motion::eval(&motion.pos, t, 0)), motion.r_wi(t)) * t_imu_lidar
        };
        let origin = t_wl(0.0).inverse();
        let lidar = (0..=(duration * 10.0) as i64)
            .map(|k| {
                let t = k as f64 / 10.0;
                let mut p = origin * t_wl(t);
                p.rotation *= UnitQuaternion::from_scaled_axis(gauss3(&mut rng, 3e-4));
                p.translation.vector += gauss3(&mut rng, 1e-3);
                (EPOCH_NS as f64 * 1e-9 + t, p)
            })
            .collect();
        (lidar, imu)
    }

    #[test]
    fn recovers_offset_rotation_and_lever_arm_after_30_s() {
        let t_true = truth();
        let offset = 0.020;
        let (lidar, imu) = simulate(&Motion::rich(), &t_true, offset, 30.0, 7);
        let r = estimate_lidar_imu(&lidar, &imu, &LidarImuConfig::default()).expect("a rich motion is decided");
        let dt_ms = (r.time_offset_s - offset) * 1e3;
        let rot_err = (r.t_imu_lidar.rotation.inverse() * t_true.rotation).angle().to_degrees();
        let dp = r.t_imu_lidar.translation.vector - t_true.translation.vector;
        eprintln!(
            "offset error {dt_ms:+.3} ms (1σ {:.3} ms), rotation error {rot_err:.4}° (1σ {:.4?}), translation error \
             {:.3?} cm |{:.3}| (1σ {:.3?} cm), peak {:.4} sharpness {:.1} margin {:.3}, gravity {:.3}, gyro bias \
             {:.4?}, accel bias {:.3?}, excitation {:.2?}",
            r.time_offset_std_s * 1e3,
            r.rotation_std_deg.as_slice(),
            (dp * 100.0).as_slice(),
            dp.norm() * 100.0,
            (r.translation_std_m * 100.0).as_slice(),
            r.correlation_peak,
            r.correlation_sharpness,
            r.correlation_margin,
            r.gravity_world.norm(),
            r.gyro_bias.as_slice(),
            r.accel_bias.as_slice(),
            r.lever_arm_excitation_rad_s2,
        );
        assert!(dt_ms.abs() < 1.0, "offset error {dt_ms} ms");
        assert!(rot_err < 0.3, "rotation error {rot_err}°");
        assert!(dp.norm() < 0.01, "translation error {} m", dp.norm());
        assert_eq!(r.translation_observable, [true; 3]);
        assert!(r.correlation_peak > 0.9, "peak {}", r.correlation_peak);
        assert!((r.gyro_bias - Vector3::new(0.01, -0.02, 0.015)).norm() < 0.005, "gyro bias {}", r.gyro_bias);
        assert!((r.gravity_world.norm() - GRAVITY).abs() < 0.05, "gravity {}", r.gravity_world.norm());
        // The 1σ figures are honest: the errors lie within a few of them.
        for i in 0..3 {
            assert!(
                dp[i].abs() < 4.0 * r.translation_std_m[i] + 1e-3,
                "axis {i}: {} vs σ {}",
                dp[i],
                r.translation_std_m[i]
            );
        }
        assert!(dt_ms.abs() < 4.0 * r.time_offset_std_s * 1e3 + 0.1, "offset {dt_ms} ms vs σ {}", r.time_offset_std_s);
    }

    #[test]
    fn recovers_a_negative_offset_from_plain_readings() {
        let t_true = truth();
        let (lidar, imu) = simulate(&Motion::rich(), &t_true, -0.075, 30.0, 11);
        let readings: Vec<_> =
            imu.iter().map(|s| (s.stamp.as_secs_f64(), s.angular_velocity, s.linear_acceleration)).collect();
        let r = estimate_lidar_imu_from_readings(&lidar, &readings, &LidarImuConfig::default()).expect("decided");
        assert!((r.time_offset_s + 0.075).abs() < 1e-3, "offset {}", r.time_offset_s);
        let dp = (r.t_imu_lidar.translation.vector - t_true.translation.vector).norm();
        assert!(dp < 0.01, "translation error {dp} m");
    }

    fn refusal(motion: &Motion, offset: f64) -> String {
        let (lidar, imu) = simulate(motion, &truth(), offset, 30.0, 3);
        match estimate_lidar_imu(&lidar, &imu, &LidarImuConfig::default()) {
            Ok(r) => panic!("a confident answer from poor motion: {r:?}"),
            Err(e @ (CalibError::Input { .. } | CalibError::Solver { .. })) => e.to_string(),
            Err(e) => panic!("unexpected error kind: {e}"),
        }
    }

    #[test]
    fn refuses_a_static_trajectory() {
        let why = refusal(&Motion { rot: vec![], pos: vec![] }, 0.02);
        assert!(why.contains("rotation excitation"), "{why}");
    }

    #[test]
    fn refuses_a_pure_translation() {
        let why = refusal(&Motion { rot: vec![], pos: Motion::rich().pos }, 0.02);
        assert!(why.contains("rotation excitation"), "{why}");
    }

    #[test]
    fn refuses_turning_about_one_axis() {
        let why =
            refusal(&Motion { rot: vec![(2, 0.4, 0.37, 0.0), (2, 0.1, 0.9, 1.0)], pos: Motion::rich().pos }, 0.02);
        assert!(why.contains("second axis"), "{why}");
    }

    #[test]
    fn refuses_an_offset_beyond_the_window() {
        let why = refusal(&Motion::rich(), 0.35);
        assert!(why.contains("correlation"), "{why}");
    }

    #[test]
    fn refuses_too_short_an_overlap() {
        let (lidar, imu) = simulate(&Motion::rich(), &truth(), 0.02, 3.0, 5);
        let e = estimate_lidar_imu(&lidar, &imu, &LidarImuConfig::default()).unwrap_err();
        assert!(e.to_string().contains("overlap"), "{e}");
    }

    #[test]
    fn rejects_unordered_imu() {
        let (lidar, mut imu) = simulate(&Motion::rich(), &truth(), 0.02, 10.0, 5);
        imu.swap(10, 11);
        let e = estimate_lidar_imu(&lidar, &imu, &LidarImuConfig::default()).unwrap_err();
        assert!(e.to_string().contains("IMU sample 11"), "{e}");
    }

    #[test]
    fn flags_the_lever_arm_along_a_dominant_turning_axis_unobservable() {
        // Mostly yaw, a little roll: the rotation is decided, the lever arm along z barely moves the IMU.
        let t_true = truth();
        let motion = Motion { rot: vec![(2, 0.4, 0.37, 0.0), (0, 0.05, 0.5, 1.0)], pos: Motion::rich().pos };
        let (lidar, imu) = simulate(&motion, &t_true, 0.02, 30.0, 9);
        let r = estimate_lidar_imu(&lidar, &imu, &LidarImuConfig::default()).expect("rotation decided");
        assert_eq!(r.translation_observable, [true, true, false]);
        assert!(r.translation_std_m.z.is_infinite());
        assert!(r.lever_arm_excitation_rad_s2[0] < 0.3, "{:?}", r.lever_arm_excitation_rad_s2);
        let dp = r.t_imu_lidar.translation.vector - t_true.translation.vector;
        for i in 0..2 {
            assert!(dp[i].abs() < 3.0 * r.translation_std_m[i] && dp[i].abs() < 0.02, "axis {i}: {dp}");
        }
        assert!((r.time_offset_s - 0.02).abs() < 1e-3, "offset {}", r.time_offset_s);
    }
}
