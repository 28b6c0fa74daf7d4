//! `config/sensors.toml`: the sensor models' parameters, the scripted motion and the recording rates. Every key has
//! a default (the values documented in `docs/hardware.md`); a file only overrides what it names, unknown keys are
//! errors, and values are range-checked with errors that name the key.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::SensorError;

/// Livox Mid-70.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarConfig {
    /// Frames a second (points are split into frames by time).
    pub frame_rate_hz: f64,
    pub points_per_second: f64,
    /// Prism speeds, rpm (signed: the two turn in opposite directions).
    pub prism1_rpm: f64,
    pub prism2_rpm: f64,
    /// Prism angles at t = 0, degrees.
    pub prism1_phase_deg: f64,
    pub prism2_phase_deg: f64,
    /// Wedge angle of each prism, degrees, and their refractive index.
    pub wedge_deg: f64,
    pub refractive_index: f64,
    /// Beam divergence (full angles), degrees: horizontal × vertical.
    pub divergence_deg: [f64; 2],
    /// 1σ range noise, metres.
    pub range_noise_m: f64,
    pub min_range_m: f64,
    /// Maximum range for a target of `reference_reflectance` at normal incidence (range ∝ √(ρ cos θ)).
    pub max_range_m: f64,
    pub reference_reflectance: f64,
    /// Probability that a return is lost for no geometric reason.
    pub dropout_probability: f64,
    /// 1σ noise of the reported reflectivity (0–255 scale).
    pub intensity_noise: f64,
    /// Returns hitting a surface more obliquely than this get Livox tag "moderate-confidence noise".
    pub grazing_tag_deg: f64,
}

impl Default for LidarConfig {
    fn default() -> Self {
        LidarConfig {
            frame_rate_hz: 10.0,
            points_per_second: 100_000.0,
            prism1_rpm: 7294.0,
            prism2_rpm: -4664.0,
            prism1_phase_deg: 0.0,
            prism2_phase_deg: 0.0,
            wedge_deg: 29.7,
            refractive_index: 1.5095,
            divergence_deg: [0.03, 0.28],
            range_noise_m: 0.02,
            min_range_m: 0.05,
            max_range_m: 260.0,
            reference_reflectance: 0.8,
            dropout_probability: 0.002,
            intensity_noise: 2.0,
            grazing_tag_deg: 80.0,
        }
    }
}

/// The head camera (RealSense D435i colour stream, optionally its aligned depth).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub width: u32,
    pub height: u32,
    pub rate_hz: f64,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Radial-tangential (plumb_bob): k1, k2, p1, p2, k3.
    pub distortion: [f64; 5],
    /// 1σ pixel noise, in 8-bit counts.
    pub noise_dn: f64,
    /// Gain applied to the shaded colour before gamma.
    pub exposure: f64,
    /// Display gamma (1 = linear output).
    pub gamma: f64,
    /// Samples a pixel side (1 = one ray a pixel; 2 = 4 rays, anti-aliased).
    pub supersample: u32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            width: 640,
            height: 480,
            rate_hz: 30.0,
            fx: 615.4,
            fy: 615.7,
            cx: 320.7,
            cy: 243.3,
            distortion: [-0.055, 0.062, 0.0008, -0.0004, -0.02],
            noise_dn: 2.0,
            exposure: 1.0,
            gamma: 2.2,
            supersample: 1,
        }
    }
}

/// Aligned depth (32FC1 metres in the colour camera's geometry), stereo-like noise growing with z².
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthConfig {
    pub enabled: bool,
    pub min_m: f64,
    pub max_m: f64,
    /// Stereo baseline (m), depth imager focal length (px) and 1σ sub-pixel disparity error (px):
    /// σ_z = z² · subpixel / (focal · baseline).
    pub baseline_m: f64,
    pub focal_px: f64,
    pub subpixel: f64,
    /// Probability a pixel has no measurement.
    pub invalid_probability: f64,
    /// Surfaces seen more obliquely than this give no measurement.
    pub max_incidence_deg: f64,
}

impl Default for DepthConfig {
    fn default() -> Self {
        DepthConfig {
            enabled: false,
            min_m: 0.28,
            max_m: 10.0,
            baseline_m: 0.05,
            focal_px: 385.0,
            subpixel: 0.08,
            invalid_probability: 0.01,
            max_incidence_deg: 82.0,
        }
    }
}

/// IMU (WHEELTEC N100 class MEMS): continuous-time noise densities, as Kalibr and FAST-LIO configs state them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImuConfig {
    pub rate_hz: f64,
    /// rad/s/√Hz
    pub gyro_noise_density: f64,
    /// rad/s²/√Hz
    pub gyro_bias_random_walk: f64,
    /// m/s²/√Hz
    pub accel_noise_density: f64,
    /// m/s³/√Hz
    pub accel_bias_random_walk: f64,
    /// 1σ of the turn-on biases, rad/s and m/s².
    pub gyro_bias_initial: f64,
    pub accel_bias_initial: f64,
    pub gravity: f64,
    /// Added to every IMU stamp (a LiDAR–IMU clock offset to estimate), seconds.
    pub time_offset_s: f64,
}

impl Default for ImuConfig {
    fn default() -> Self {
        ImuConfig {
            rate_hz: 400.0,
            gyro_noise_density: 2.0e-4,
            gyro_bias_random_walk: 2.0e-5,
            accel_noise_density: 1.5e-3,
            accel_bias_random_walk: 3.0e-4,
            gyro_bias_initial: 2.0e-3,
            accel_bias_initial: 2.0e-2,
            gravity: 9.80665,
            time_offset_s: 0.0,
        }
    }
}

/// The scripted humanoid-like motion along the world's path.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MotionConfig {
    /// Standing still at the start (for IMU initialisation), then ramping up to `speed`.
    pub still_s: f64,
    pub ramp_s: f64,
    pub speed: f64,
    /// Lateral sway frequency (steps come at twice this).
    pub sway_hz: f64,
    pub sway_m: f64,
    pub bounce_m: f64,
    pub roll_rad: f64,
    pub pitch_rad: f64,
    pub yaw_rad: f64,
    /// Forward lean while walking.
    pub lean_rad: f64,
    /// Knee bend of the standing crouch (sets the pelvis height through the leg kinematics).
    pub crouch_knee_rad: f64,
    /// Servo vibration: frequencies (Hz), and amplitudes of rotation (rad) and translation (m) at full walk.
    pub vibration_hz: Vec<f64>,
    pub vibration_rad: f64,
    pub vibration_m: f64,
    /// Head sweeps: pan amplitude/period and tilt offset/amplitude/period.
    pub head_pan_rad: f64,
    pub head_pan_period_s: f64,
    pub head_tilt_offset_rad: f64,
    pub head_tilt_rad: f64,
    pub head_tilt_period_s: f64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        MotionConfig {
            still_s: 2.0,
            ramp_s: 1.5,
            speed: 0.12,
            sway_hz: 2.0,
            sway_m: 0.012,
            bounce_m: 0.004,
            roll_rad: 0.035,
            pitch_rad: 0.015,
            yaw_rad: 0.02,
            lean_rad: 0.05,
            crouch_knee_rad: 0.7,
            vibration_hz: vec![23.0, 31.0, 47.0],
            vibration_rad: 0.0015,
            vibration_m: 0.0002,
            head_pan_rad: 0.5,
            head_pan_period_s: 9.0,
            head_tilt_offset_rad: 0.0,
            head_tilt_rad: 0.2,
            head_tilt_period_s: 6.3,
        }
    }
}

/// Rates of the state topics and the clock of the recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordingConfig {
    /// `/joint_states` and `/tf` (the head joints).
    pub joint_rate_hz: f64,
    /// `/ground_truth/odom`.
    pub truth_rate_hz: f64,
    /// Stamp of simulated t = 0, nanoseconds since the Unix epoch.
    pub start_time_ns: i64,
    /// Colour images as `jpeg` or `png` (`sensor_msgs/CompressedImage` on `/camera/image_raw/compressed`) or `raw`
    /// (`sensor_msgs/Image` on `/camera/image_raw`). Depth is always raw.
    pub image_format: msgs::ImageFormat,
    /// 1..=100.
    pub jpeg_quality: u8,
}

impl Default for RecordingConfig {
    fn default() -> Self {
        RecordingConfig {
            joint_rate_hz: 100.0,
            truth_rate_hz: 200.0,
            start_time_ns: 1_700_000_000_000_000_000,
            image_format: msgs::ImageFormat::Jpeg,
            jpeg_quality: 90,
        }
    }
}

/// All of `config/sensors.toml`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorsConfig {
    pub lidar: LidarConfig,
    pub camera: CameraConfig,
    pub depth: DepthConfig,
    pub imu: ImuConfig,
    pub motion: MotionConfig,
    pub recording: RecordingConfig,
}

impl SensorsConfig {
    pub fn load(path: &Path) -> Result<SensorsConfig, SensorError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| SensorError::Io { path: path.to_path_buf(), source })?;
        SensorsConfig::from_toml_str(&text, path)
    }

    pub fn from_toml_str(text: &str, source: &Path) -> Result<SensorsConfig, SensorError> {
        let cfg: SensorsConfig =
            crate::from_toml(text).map_err(|message| SensorError::Toml { path: source.to_path_buf(), message })?;
        cfg.validate(source)?;
        Ok(cfg)
    }

    /// Range checks, naming the key.
    pub fn validate(&self, source: &Path) -> Result<(), SensorError> {
        let err = |key: &str, v: f64, want: &str| SensorError::Config {
            path: source.to_path_buf(),
            key: key.to_string(),
            reason: format!("{v} {want}"),
        };
        let pos = |key: &str, v: f64| if v.is_finite() && v > 0.0 { Ok(()) } else { Err(err(key, v, "must be > 0")) };
        let nonneg =
            |key: &str, v: f64| if v.is_finite() && v >= 0.0 { Ok(()) } else { Err(err(key, v, "must be >= 0")) };
        let prob = |key: &str, v: f64| {
            if (0.0..1.0).contains(&v) { Ok(()) } else { Err(err(key, v, "must be a probability in [0, 1)")) }
        };
        let l = &self.lidar;
        pos("lidar.frame_rate_hz", l.frame_rate_hz)?;
        pos("lidar.points_per_second", l.points_per_second)?;
        if l.points_per_second / l.frame_rate_hz > 1.0e6 {
            return Err(err("lidar.points_per_second", l.points_per_second, "gives more than 10^6 points a frame"));
        }
        for (k, v) in [("lidar.prism1_rpm", l.prism1_rpm), ("lidar.prism2_rpm", l.prism2_rpm)] {
            if !v.is_finite() || v == 0.0 {
                return Err(err(k, v, "must be a non-zero speed"));
            }
        }
        if !(l.wedge_deg > 0.0 && l.wedge_deg < 60.0) {
            return Err(err("lidar.wedge_deg", l.wedge_deg, "must lie in (0, 60) degrees"));
        }
        if !(l.refractive_index > 1.0 && l.refractive_index < 4.0) {
            return Err(err("lidar.refractive_index", l.refractive_index, "must lie in (1, 4)"));
        }
        nonneg("lidar.divergence_deg[0]", l.divergence_deg[0])?;
        nonneg("lidar.divergence_deg[1]", l.divergence_deg[1])?;
        nonneg("lidar.range_noise_m", l.range_noise_m)?;
        nonneg("lidar.min_range_m", l.min_range_m)?;
        pos("lidar.max_range_m", l.max_range_m)?;
        if l.max_range_m <= l.min_range_m {
            return Err(err("lidar.max_range_m", l.max_range_m, "must exceed lidar.min_range_m"));
        }
        pos("lidar.reference_reflectance", l.reference_reflectance)?;
        prob("lidar.dropout_probability", l.dropout_probability)?;
        nonneg("lidar.intensity_noise", l.intensity_noise)?;

        let c = &self.camera;
        if c.width == 0 || c.height == 0 || c.width > 8192 || c.height > 8192 {
            return Err(SensorError::Config {
                path: source.to_path_buf(),
                key: "camera.width/height".into(),
                reason: format!("{}x{} must be 1..8192 each", c.width, c.height),
            });
        }
        pos("camera.rate_hz", c.rate_hz)?;
        pos("camera.fx", c.fx)?;
        pos("camera.fy", c.fy)?;
        for (i, d) in c.distortion.iter().enumerate() {
            if !d.is_finite() || d.abs() > 2.0 {
                return Err(err(&format!("camera.distortion[{i}]"), *d, "must be finite and |d| <= 2"));
            }
        }
        nonneg("camera.noise_dn", c.noise_dn)?;
        pos("camera.exposure", c.exposure)?;
        pos("camera.gamma", c.gamma)?;
        if !(1..=4).contains(&c.supersample) {
            return Err(err("camera.supersample", f64::from(c.supersample), "must be 1..4"));
        }

        let d = &self.depth;
        nonneg("depth.min_m", d.min_m)?;
        pos("depth.max_m", d.max_m)?;
        if d.max_m <= d.min_m {
            return Err(err("depth.max_m", d.max_m, "must exceed depth.min_m"));
        }
        pos("depth.baseline_m", d.baseline_m)?;
        pos("depth.focal_px", d.focal_px)?;
        nonneg("depth.subpixel", d.subpixel)?;
        prob("depth.invalid_probability", d.invalid_probability)?;

        let i = &self.imu;
        pos("imu.rate_hz", i.rate_hz)?;
        nonneg("imu.gyro_noise_density", i.gyro_noise_density)?;
        nonneg("imu.gyro_bias_random_walk", i.gyro_bias_random_walk)?;
        nonneg("imu.accel_noise_density", i.accel_noise_density)?;
        nonneg("imu.accel_bias_random_walk", i.accel_bias_random_walk)?;
        nonneg("imu.gyro_bias_initial", i.gyro_bias_initial)?;
        nonneg("imu.accel_bias_initial", i.accel_bias_initial)?;
        pos("imu.gravity", i.gravity)?;
        if !i.time_offset_s.is_finite() || i.time_offset_s.abs() > 1.0 {
            return Err(err("imu.time_offset_s", i.time_offset_s, "must lie within ±1 s"));
        }

        let m = &self.motion;
        nonneg("motion.still_s", m.still_s)?;
        pos("motion.ramp_s", m.ramp_s)?;
        nonneg("motion.speed", m.speed)?;
        if m.speed > 1.0 {
            return Err(err("motion.speed", m.speed, "m/s is beyond a 45 cm humanoid (max 1)"));
        }
        pos("motion.sway_hz", m.sway_hz)?;
        for (k, v) in [
            ("motion.sway_m", m.sway_m),
            ("motion.bounce_m", m.bounce_m),
            ("motion.roll_rad", m.roll_rad),
            ("motion.pitch_rad", m.pitch_rad),
            ("motion.yaw_rad", m.yaw_rad),
            ("motion.vibration_rad", m.vibration_rad),
            ("motion.vibration_m", m.vibration_m),
            ("motion.head_pan_rad", m.head_pan_rad),
            ("motion.head_tilt_rad", m.head_tilt_rad),
        ] {
            nonneg(k, v)?;
        }
        if !m.lean_rad.is_finite() || m.lean_rad.abs() > 0.5 {
            return Err(err("motion.lean_rad", m.lean_rad, "must lie within ±0.5 rad"));
        }
        if !(0.0..=2.0).contains(&m.crouch_knee_rad) {
            return Err(err("motion.crouch_knee_rad", m.crouch_knee_rad, "must lie in 0..2 rad"));
        }
        for (n, f) in m.vibration_hz.iter().enumerate() {
            pos(&format!("motion.vibration_hz[{n}]"), *f)?;
        }
        pos("motion.head_pan_period_s", m.head_pan_period_s)?;
        pos("motion.head_tilt_period_s", m.head_tilt_period_s)?;

        let r = &self.recording;
        pos("recording.joint_rate_hz", r.joint_rate_hz)?;
        pos("recording.truth_rate_hz", r.truth_rate_hz)?;
        if r.start_time_ns < 0 {
            return Err(err("recording.start_time_ns", r.start_time_ns as f64, "must be >= 0"));
        }
        if !(1..=100).contains(&r.jpeg_quality) {
            return Err(err("recording.jpeg_quality", f64::from(r.jpeg_quality), "must be in 1..=100"));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_a_file_overrides_only_what_it_names() {
        let c = SensorsConfig::from_toml_str("[lidar]\nrange_noise_m = 0.03\n", Path::new("s.toml")).expect("valid");
        assert_eq!(c.lidar.range_noise_m, 0.03);
        assert_eq!(c.lidar.prism1_rpm, 7294.0);
        assert_eq!(c.camera, CameraConfig::default());
    }

    #[test]
    fn errors_name_the_key() {
        let e =
            SensorsConfig::from_toml_str("[imu]\nrate_hz = -1\n", Path::new("s.toml")).expect_err("bad").to_string();
        assert!(e.contains("imu.rate_hz") && e.contains("-1") && e.contains("s.toml"), "{e}");
        let e = SensorsConfig::from_toml_str("[camera]\nfps = 30\n", Path::new("s.toml")).expect_err("bad").to_string();
        assert!(e.contains("fps"), "{e}");
        let e = SensorsConfig::from_toml_str("[recording]\njpeg_quality = 0\n", Path::new("s.toml")).unwrap_err();
        let e = e.to_string();
        assert!(e.contains("recording.jpeg_quality") && e.contains("s.toml"), "{e}");
        let e = SensorsConfig::from_toml_str("[recording]\nimage_format = \"gif\"\n", Path::new("s.toml")).unwrap_err();
        let e = e.to_string();
        assert!(e.contains("recording.image_format") && e.contains("gif") && e.contains("jpeg"), "{e}");
        let c = SensorsConfig::from_toml_str("[recording]\nimage_format = \"raw\"\n", Path::new("s.toml")).unwrap();
        assert_eq!(c.recording.image_format, msgs::ImageFormat::Raw);
    }

    #[test]
    fn parse_errors_name_the_source_key_and_line() {
        let p = Path::new("s.toml");
        let e = SensorsConfig::from_toml_str("[imu]\nrate_hz = \"fast\"\n", p).unwrap_err().to_string();
        assert!(e.starts_with("s.toml: key `imu.rate_hz`: invalid type: string \"fast\", expected "), "{e}");
        assert!(e.ends_with("(line 2, column 11)"), "{e}");
        let e = SensorsConfig::from_toml_str("[lidar]\nrange_noise_m = 0.03\nrange_nosie_m = 0.03\n", p).unwrap_err();
        let e = e.to_string();
        assert!(e.starts_with("s.toml: key `lidar`: unknown field `range_nosie_m`, expected one of"), "{e}");
        assert!(e.ends_with("(line 3, column 1)"), "{e}");
    }
}
