//! `config/lio.toml`: the odometry's parameters. Every key has a default (the values of config/lio.toml); a file
//! only overrides what it names, unknown keys are errors, values are range-checked with errors naming the key.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::LioError;

/// All parameters of the odometry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LioConfig {
    /// LiDAR time = IMU time + this offset (seconds): a LiDAR stamp t corresponds to IMU time t - offset.
    pub time_offset_s: f64,
    /// Points nearer / farther than this (m) are dropped.
    pub min_range_m: f64,
    pub max_range_m: f64,
    /// Voxel size of the per-frame downsampling (m).
    pub downsample_voxel_m: f64,
    /// Voxel size of the map (m); at most `map_points_per_voxel` points a voxel.
    pub map_voxel_m: f64,
    pub map_points_per_voxel: usize,
    /// Map voxels farther than this from the current position are dropped (sliding local region, m).
    pub map_radius_m: f64,
    /// Neighbours for a plane fit, and the largest distance (m) a neighbour may have.
    pub plane_neighbors: usize,
    pub plane_max_dist_m: f64,
    /// Largest point-to-plane distance of a neighbour for the plane to count as one (m).
    pub plane_fit_threshold_m: f64,
    /// Iterations of the iterated update and its convergence threshold (on the error-state step).
    pub max_iterations: usize,
    pub convergence_eps: f64,
    /// Static period for the initialization (s) and its stillness limits: the largest deviation of a quarter
    /// window's mean reading from the window's mean (rad/s, m/s²).
    pub init_duration_s: f64,
    pub init_max_gyro_dev: f64,
    pub init_max_accel_dev: f64,
    /// Continuous-time IMU noise densities: gyro (rad/s/√Hz), accel (m/s²/√Hz), bias random walks.
    pub gyro_noise: f64,
    pub accel_noise: f64,
    pub gyro_bias_walk: f64,
    pub accel_bias_walk: f64,
    /// Base point-to-plane measurement standard deviation (m), and the range-proportional part (m per m).
    pub meas_std_m: f64,
    pub meas_std_per_m: f64,
    /// Weight of the plane-fit residual in the measurement variance (Σ(U) term).
    pub plane_quality_weight: f64,
    /// Chi-square gate probability for the NIS of a residual block.
    pub nis_gate_probability: f64,
    /// Points a residual block.
    pub nis_block_size: usize,
    /// Process-noise inflation: Q is scaled up by at most this factor when the update's uncertainty is high.
    pub q_inflation_max: f64,
    /// Degeneracy (LOAM/FAST-LIO style, on the translation block of the LiDAR information Λ): a direction v is
    /// degenerate when it holds less than `degeneracy_share` of the matched points' information (λ_v / Σ 1/R_eff,
    /// the weighted mean of (n·v)², independent of the point count) and the LiDAR alone would fix the position
    /// along it worse than `degeneracy_min_std_m` (λ_v^−½): few plane normals constrain it, and not enough points.
    pub degeneracy_share: f64,
    pub degeneracy_min_std_m: f64,
    /// Share of the LiDAR information kept along a degenerate translation direction (0 = left to the IMU alone).
    pub degenerate_info_scale: f64,
    /// Largest gap (s) between the last IMU sample and a LiDAR frame's end: beyond it the frame is skipped.
    pub max_imu_gap_s: f64,
    /// Initial standard deviations: accelerometer bias (m/s²) and gravity across its direction (m/s²; gravity
    /// lives on a sphere whose radius is the still period's mean specific force, so this is an angle σ/|g|).
    pub init_accel_bias_std: f64,
    pub init_gravity_std: f64,
    /// Fewer usable points than this: the frame is skipped.
    pub min_points: usize,
}

impl Default for LioConfig {
    fn default() -> Self {
        LioConfig {
            time_offset_s: 0.0,
            min_range_m: 0.3,
            max_range_m: 60.0,
            downsample_voxel_m: 0.1,
            map_voxel_m: 0.15,
            map_points_per_voxel: 20,
            map_radius_m: 60.0,
            plane_neighbors: 8,
            plane_max_dist_m: 0.5,
            plane_fit_threshold_m: 0.06,
            max_iterations: 4,
            convergence_eps: 1e-3,
            init_duration_s: 1.0,
            init_max_gyro_dev: 0.05,
            init_max_accel_dev: 0.3,
            gyro_noise: 2e-3,
            accel_noise: 0.02,
            gyro_bias_walk: 1e-4,
            accel_bias_walk: 1e-3,
            meas_std_m: 0.015,
            meas_std_per_m: 0.0,
            plane_quality_weight: 1.0,
            nis_gate_probability: 0.999,
            nis_block_size: 16,
            q_inflation_max: 4.0,
            degeneracy_share: 0.002,
            degeneracy_min_std_m: 0.005,
            degenerate_info_scale: 0.3,
            max_imu_gap_s: 0.2,
            init_accel_bias_std: 0.05,
            init_gravity_std: 0.02,
            min_points: 50,
        }
    }
}

impl LioConfig {
    /// Reads and validates a TOML file.
    pub fn load(path: &Path) -> Result<LioConfig, LioError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| LioError::Config { path: path.display().to_string(), reason: e.to_string() })?;
        Self::from_toml_str(&text).map_err(|e| match e {
            LioError::Config { reason, .. } => LioError::Config { path: path.display().to_string(), reason },
            other => other,
        })
    }

    /// [`LioConfig::from_toml_str`] whose errors name `source` (the file or built-in config the text came from).
    pub fn from_toml_named(text: &str, source: &Path) -> Result<LioConfig, LioError> {
        Self::from_toml_str(text).map_err(|e| match e {
            LioError::Config { reason, .. } => LioError::Config { path: source.display().to_string(), reason },
            other => other,
        })
    }

    /// Parses and validates TOML text.
    pub fn from_toml_str(text: &str) -> Result<LioConfig, LioError> {
        let cfg: LioConfig =
            crate::from_toml(text).map_err(|reason| LioError::Config { path: "<toml>".into(), reason })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Range checks, each error naming the key.
    pub fn validate(&self) -> Result<(), LioError> {
        let bad = |key: &str, reason: &str| Err(LioError::ConfigValue { key: key.into(), reason: reason.into() });
        let pos = [
            ("min_range_m", self.min_range_m),
            ("max_range_m", self.max_range_m),
            ("downsample_voxel_m", self.downsample_voxel_m),
            ("map_voxel_m", self.map_voxel_m),
            ("map_radius_m", self.map_radius_m),
            ("plane_max_dist_m", self.plane_max_dist_m),
            ("plane_fit_threshold_m", self.plane_fit_threshold_m),
            ("convergence_eps", self.convergence_eps),
            ("init_duration_s", self.init_duration_s),
            ("init_max_gyro_dev", self.init_max_gyro_dev),
            ("init_max_accel_dev", self.init_max_accel_dev),
            ("gyro_noise", self.gyro_noise),
            ("accel_noise", self.accel_noise),
            ("gyro_bias_walk", self.gyro_bias_walk),
            ("accel_bias_walk", self.accel_bias_walk),
            ("meas_std_m", self.meas_std_m),
            ("max_imu_gap_s", self.max_imu_gap_s),
            ("init_accel_bias_std", self.init_accel_bias_std),
            ("init_gravity_std", self.init_gravity_std),
        ];
        for (k, v) in pos {
            if !(v.is_finite() && v > 0.0) {
                return bad(k, &format!("must be finite and > 0, got {v}"));
            }
        }
        let nonneg = [
            ("meas_std_per_m", self.meas_std_per_m),
            ("plane_quality_weight", self.plane_quality_weight),
            ("degeneracy_share", self.degeneracy_share),
            ("degeneracy_min_std_m", self.degeneracy_min_std_m),
        ];
        for (k, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return bad(k, &format!("must be finite and >= 0, got {v}"));
            }
        }
        if !(0.0..=1.0).contains(&self.degenerate_info_scale) {
            return bad("degenerate_info_scale", &format!("must be in [0, 1], got {}", self.degenerate_info_scale));
        }
        if !self.time_offset_s.is_finite() || self.time_offset_s.abs() > 1.0 {
            return bad("time_offset_s", &format!("must be within ±1 s, got {}", self.time_offset_s));
        }
        if self.max_range_m <= self.min_range_m {
            return bad("max_range_m", "must exceed min_range_m");
        }
        if !(self.nis_gate_probability > 0.0 && self.nis_gate_probability < 1.0) {
            return bad("nis_gate_probability", &format!("must be in (0, 1), got {}", self.nis_gate_probability));
        }
        if !(self.q_inflation_max.is_finite() && self.q_inflation_max >= 1.0) {
            return bad("q_inflation_max", &format!("must be >= 1, got {}", self.q_inflation_max));
        }
        if self.plane_neighbors < 3 || self.plane_neighbors > 32 {
            return bad("plane_neighbors", &format!("must be in 3..=32, got {}", self.plane_neighbors));
        }
        if self.map_points_per_voxel == 0 {
            return bad("map_points_per_voxel", "must be >= 1");
        }
        if self.max_iterations == 0 {
            return bad("max_iterations", "must be >= 1");
        }
        if self.nis_block_size == 0 {
            return bad("nis_block_size", "must be >= 1");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_file_equals_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/lio.toml");
        assert_eq!(LioConfig::load(&path).expect("config/lio.toml loads"), LioConfig::default());
    }

    #[test]
    fn unknown_keys_and_bad_values_are_named() {
        let e = LioConfig::from_toml_str("max_rnage_m = 3.0").expect_err("unknown key");
        assert!(e.to_string().contains("max_rnage_m"), "{e}");
        let e = LioConfig::from_toml_str("map_voxel_m = -1.0").expect_err("negative");
        assert!(e.to_string().contains("map_voxel_m"), "{e}");
        let e = LioConfig::from_toml_str("nis_gate_probability = 1.5").expect_err("probability");
        assert!(e.to_string().contains("nis_gate_probability"), "{e}");
    }

    #[test]
    fn parse_errors_name_the_source_key_and_line() {
        // The file is flat: a wrong type names its key, an unknown key itself.
        let e = LioConfig::from_toml_str("# lio\nmin_range_m = 0.3\nmax_iterations = \"four\"\n").unwrap_err();
        let e = e.to_string();
        assert!(
            e.starts_with(
                "<toml>: key `max_iterations`: invalid type: string \"four\", expected usize (line 3, column 18)"
            ),
            "{e}"
        );
        let e = LioConfig::from_toml_str("min_range_m = 0.3\nmax_rnage_m = 3.0").unwrap_err().to_string();
        assert!(
            e.contains("<toml>: unknown field `max_rnage_m`, expected one of") && e.contains("(line 2, column 1)"),
            "{e}"
        );
        let path = std::env::temp_dir().join(format!("lio-parse-{}.toml", std::process::id()));
        std::fs::write(&path, "max_iterations = 4.5\n").unwrap();
        let e = LioConfig::load(&path).unwrap_err().to_string();
        std::fs::remove_file(&path).unwrap();
        assert!(
            e.starts_with(&format!("{}: key `max_iterations`: invalid type: floating point", path.display())),
            "{e}"
        );
        assert!(e.contains("(line 1, column 18)"), "{e}");
    }
}
