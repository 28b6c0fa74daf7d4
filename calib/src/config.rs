//! The calibration's knobs (`config/calib.toml`), validated on load; unknown keys are errors.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::CalibError;

/// Depth-continuous edges from planes fitted per voxel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GeometricConfig {
    /// Voxel edge: 0.5 m indoors, 1.0 m outdoors (the paper, livox_camera_calib).
    pub voxel_m: f64,
    pub min_voxel_points: usize,
    pub ransac_threshold_m: f64,
    pub ransac_iterations: usize,
    pub min_plane_points: usize,
    pub max_planes_per_voxel: usize,
    /// Two planes form an edge when the angle between their normals lies in [min, max].
    pub min_angle_deg: f64,
    pub max_angle_deg: f64,
    /// A line sample is kept only where both planes have points within this distance of it.
    pub edge_band_m: f64,
    pub edge_sample_m: f64,
    pub min_edge_length_m: f64,
}

impl Default for GeometricConfig {
    fn default() -> Self {
        GeometricConfig {
            voxel_m: 0.5,
            min_voxel_points: 60,
            ransac_threshold_m: 0.04,
            ransac_iterations: 150,
            min_plane_points: 60,
            max_planes_per_voxel: 3,
            min_angle_deg: 30.0,
            max_angle_deg: 150.0,
            edge_band_m: 0.08,
            edge_sample_m: 0.01,
            min_edge_length_m: 0.08,
        }
    }
}

/// Intensity edges from per-plane virtual images (§2.2.3, §2.3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct IntensityConfig {
    pub enabled: bool,
    pub max_planes: usize,
    pub plane_threshold_m: f64,
    pub min_plane_points: usize,
    pub min_plane_area_m2: f64,
    /// θ_l of Eq. 3: the LiDAR's field of view (Mid-70: 70.4°; a spinning LiDAR: 360°).
    pub lidar_fov_deg: f64,
    /// Angular size of a virtual pixel; 0 = from the cloud's point spacing (ψ_l = θ_l / pixel).
    pub virtual_pixel_deg: f64,
    /// Neighbourhood outlier filter: a pixel this far (intensity units) from its neighbours' median is dropped.
    pub outlier_threshold: f64,
    /// Passes of hole filling (an empty pixel with ≥ 3 filled neighbours takes their mean); a spinning LiDAR's
    /// rings leave wider gaps than a Mid-70's rosette.
    pub fill_passes: usize,
    /// σ of Eq. 2, virtual pixels.
    pub sigma_px: f64,
    pub canny_low: f64,
    pub canny_high: f64,
    /// Edges this close to the plane's own outline are the plane's boundary, not texture.
    pub boundary_margin_px: f64,
    pub min_contour_px: usize,
}

impl Default for IntensityConfig {
    fn default() -> Self {
        IntensityConfig {
            enabled: true,
            max_planes: 10,
            plane_threshold_m: 0.03,
            min_plane_points: 1500,
            min_plane_area_m2: 0.25,
            lidar_fov_deg: 70.4,
            virtual_pixel_deg: 0.0,
            outlier_threshold: 30.0,
            fill_passes: 2,
            sigma_px: 1.0,
            canny_low: 10.0,
            canny_high: 25.0,
            boundary_margin_px: 3.0,
            min_contour_px: 6,
        }
    }
}

/// Image edges (§2.2.1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImageConfig {
    pub sigma_px: f64,
    /// Hysteresis thresholds on the Sobel gradient magnitude of the blurred 8-bit grey image.
    pub canny_low: f64,
    pub canny_high: f64,
    /// Contours (8-connected edge chains) shorter than this are texture noise.
    pub min_contour_px: usize,
}

impl Default for ImageConfig {
    fn default() -> Self {
        ImageConfig { sigma_px: 1.0, canny_low: 20.0, canny_high: 50.0, min_contour_px: 25 }
    }
}

/// Matching and the Levenberg–Marquardt solve (§2.4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolverConfig {
    pub k_neighbors: usize,
    /// Coarse-to-fine matching gates, pixels: a match needs its k neighbours within the gate.
    pub thresholds_px: Vec<f64>,
    /// The k neighbours must look like a line: smallest/largest eigenvalue of S_i below this.
    pub max_line_ratio: f64,
    /// The projected LiDAR edge and the image edge must agree in direction within this angle.
    pub max_direction_deg: f64,
    pub lm_iterations: usize,
    /// Huber loss width, pixels.
    pub huber_px: f64,
    /// The coarse pose search (rotation and translation grid scored on the image's edge-distance map) that feeds
    /// the multi-start; off = a single start from the initial guess.
    pub rotation_search: bool,
    /// Half-width of the search box's rotations (about the camera axes), degrees.
    pub rotation_search_deg: f64,
    /// Half-width of the search box's translations, metres.
    pub translation_search_m: f64,
    /// Starts refined through the gates: the initial guess plus the best distinct cells of the pose search.
    pub starts: usize,
    /// Two refined starts agree when they end within this rotation (deg) and translation (m) of each other; the
    /// result is `converged` only when at least `min_agreeing` starts reach it (a lone basin is not trusted).
    pub agree_deg: f64,
    pub agree_m: f64,
    pub min_agreeing: usize,
    pub min_matches: usize,
    /// Edge points hidden from the camera behind nearer LiDAR points (z-buffer on this grid, pixels) are dropped.
    pub occlusion_cell_px: f64,
}

impl Default for SolverConfig {
    fn default() -> Self {
        SolverConfig {
            k_neighbors: 14,
            thresholds_px: vec![20.0, 10.0, 5.0, 3.0, 1.5, 0.7],
            max_line_ratio: 0.15,
            max_direction_deg: 25.0,
            lm_iterations: 12,
            huber_px: 1.0,
            rotation_search: true,
            rotation_search_deg: 5.0,
            translation_search_m: 0.1,
            starts: 5,
            agree_deg: 0.05,
            agree_m: 0.005,
            min_agreeing: 2,
            min_matches: 30,
            occlusion_cell_px: 8.0,
        }
    }
}

/// Online recalibration (Alg. S3 and the monitor).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OnlineConfig {
    /// Frames kept for re-estimation, seconds.
    pub window_s: f64,
    /// η0 of Alg. S3.
    pub eta0: f64,
    /// λ of the damped Gauss–Newton step.
    pub damping: f64,
    pub max_iterations: usize,
    /// ε_tol on ‖δ‖.
    pub tolerance: f64,
    /// Reference uncertainty (degrees) that σ_pred² is counted in: η = η0 / (1 + (σ_rot/ref)²).
    pub sigma_ref_deg: f64,
    /// An IMU specific-force spike above this (m/s², gravity removed) is an impact.
    pub impact_accel: f64,
    /// A residual this many times its running baseline, `trigger_frames` frames in a row, triggers re-estimation.
    pub residual_ratio: f64,
    pub trigger_frames: usize,
    /// Gate for the monitor's residual, pixels (matches beyond it count as misaligned).
    pub gate_px: f64,
    /// Minimum time between re-estimations, seconds.
    pub cooldown_s: f64,
    /// A triggered re-estimation waits until the frames since its cause span this long (and are at least
    /// `trigger_frames`): more frames, more matches, a better-constrained update than the first few give.
    pub update_s: f64,
    /// After a trigger the residual must come back within this ratio of its level before the change; until it does,
    /// it triggers again (a partial update is followed by another) ...
    pub converged_ratio: f64,
    /// ... at most this many times: then the bracket from before the change is restored and the change reported
    /// as not corrected (never a confident wrong answer).
    pub max_updates: usize,
    /// An estimate whose own rotation uncertainty is above this is not applied (the frames cannot decide) [deg].
    pub max_sigma_deg: f64,
    /// A re-estimation starts from the best of a grid of bracket rotations within this of the current one [deg]
    /// (0: no search).
    pub search_deg: f64,
    /// Whether an update estimates the translation too (at the fine gates). A knock bends the bracket — degrees
    /// of rotation, millimetres of shift — and over a short window the shift trades against the rotation (scene
    /// depths alike), so by default only the rotation is re-estimated and the translation kept from the offline
    /// calibration.
    pub translation: bool,
    /// 1σ prior on the bracket's translation change in one update, metres (with `translation`).
    pub translation_prior_m: f64,
}

impl Default for OnlineConfig {
    fn default() -> Self {
        OnlineConfig {
            window_s: 1.0,
            eta0: 1.0,
            damping: 1e-3,
            max_iterations: 120,
            tolerance: 1e-7,
            sigma_ref_deg: 0.2,
            impact_accel: 30.0,
            residual_ratio: 1.5,
            trigger_frames: 3,
            gate_px: 6.0,
            cooldown_s: 0.5,
            update_s: 0.6,
            converged_ratio: 1.2,
            max_updates: 4,
            max_sigma_deg: 0.08,
            search_deg: 1.5,
            translation: false,
            translation_prior_m: 0.003,
        }
    }
}

/// Which LiDAR features: plane-based (voxel plane pairs + intensity images) or ring-based (one spinning frame).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RingMode {
    /// Rings when the cloud's elevations cluster into scan lines (one frame of a spinning LiDAR), else planes.
    Auto,
    On,
    Off,
}

/// Edges along the rings of one spinning-LiDAR frame ([`crate::rings`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RingConfig {
    pub mode: RingMode,
    /// Sorted elevations farther apart than this start a new ring, degrees.
    pub ring_gap_deg: f64,
    pub min_ring_points: usize,
    /// A cloud is a ring cloud when at least this many rings hold ≥ 90 % of its points.
    pub min_rings: usize,
    /// A depth-discontinuity edge: neighbours on a ring differ in range by more than `depth_jump_m` plus
    /// `depth_jump_ratio` times the nearer range.
    pub depth_jump_m: f64,
    pub depth_jump_ratio: f64,
    /// An intensity edge: the surface is continuous (range difference below this ratio, + 5 cm) and the mean
    /// intensity of two returns either side differs by more than `intensity_jump` (file units).
    pub continuity_ratio: f64,
    pub intensity_jump: f64,
    pub min_range_m: f64,
    pub max_range_m: f64,
    /// Neighbours for an edge point's direction lie within `neighbour_radius_m + neighbour_radius_ratio · range`.
    pub neighbour_radius_m: f64,
    pub neighbour_radius_ratio: f64,
    /// The neighbours' largest scatter eigenvalue over the second: at least this (they form a line).
    pub min_linearity: f64,
}

impl Default for RingConfig {
    fn default() -> Self {
        RingConfig {
            mode: RingMode::Auto,
            ring_gap_deg: 0.05,
            min_ring_points: 300,
            min_rings: 8,
            depth_jump_m: 0.3,
            depth_jump_ratio: 0.05,
            continuity_ratio: 0.03,
            intensity_jump: 25.0,
            min_range_m: 2.0,
            max_range_m: 60.0,
            neighbour_radius_m: 0.15,
            neighbour_radius_ratio: 0.015,
            min_linearity: 4.0,
        }
    }
}

/// One coarse-to-fine level of the dense search: the IDT's reach and the grid steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DenseLevel {
    /// γ' of the inverse distance transform, per pixel (0.98: an edge still counts a third 50 px away).
    pub decay: f64,
    pub rotation_step_deg: f64,
    pub translation_step_m: f64,
}

/// Dense, correspondence-free alignment of one spinning-LiDAR frame ([`crate::dense`], Levinson & Thrun 2013).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DenseConfig {
    /// Use it for ring clouds (instead of point-to-line matching of the ring edges, which locks on to clutter).
    pub enabled: bool,
    /// Weight of a depth discontinuity: `min(jump, max_jump_m)^gamma`.
    pub gamma: f64,
    pub min_jump_m: f64,
    pub min_jump_ratio: f64,
    pub max_jump_m: f64,
    pub min_range_m: f64,
    pub max_range_m: f64,
    /// Intensity steps along a ring on a continuous surface (range spread of the four returns below
    /// `continuity_ratio` · range + 5 cm): local maxima above `min_intensity_jump` (file units) vote with
    /// `intensity_weight · (min(step, intensity_scale) / intensity_scale)^gamma` (0 = depth edges only).
    pub min_intensity_jump: f64,
    pub intensity_scale: f64,
    pub intensity_weight: f64,
    pub continuity_ratio: f64,
    /// σ of the blur before the edge map, pixels (0: none).
    pub blur_px: f64,
    /// α of the IDT: the share of the pixel's own edge strength.
    pub alpha: f64,
    pub levels: Vec<DenseLevel>,
    /// The local mean of the IDT is subtracted over a window of this many reaches `1/(1−γ')` (0: off), so
    /// clutter does not attract (see [`crate::dense::DenseImage::idt_contrast`]).
    pub background_reach: f64,
    /// Hill-climbing moves per level at most.
    pub max_moves: usize,
    /// Whether the translation is searched too (false: rotation only): across the optical axis (camera x, y),
    /// and along it (z) only with `translation_along_axis`. From one street frame neither is reliable (on the
    /// OpenCalib pairs it ends 3–11 cm off and its `converged` is not to be trusted), hence off by default.
    pub translation: bool,
    pub translation_along_axis: bool,
    /// The global step: rotations within ±`grid_deg` in `grid_step_deg` steps on the coarsest map; `starts`
    /// searches (the guess + the best distinct cells); the result agrees with a start ending within
    /// `agree_deg`/`agree_m` of it.
    pub grid_deg: f64,
    pub grid_step_deg: f64,
    pub starts: usize,
    pub agree_deg: f64,
    pub agree_m: f64,
    /// With several frames (each scan with its own image) the translation is searched too, along every camera
    /// axis; an axis whose leave-one-frame-out spread exceeds `max_translation_sigma_m` is reported unobservable
    /// and keeps the guess's value.
    pub multi_frame_translation: bool,
    pub max_translation_sigma_m: f64,
    /// ... and whose score falls by less than `min_translation_sharpness` of its value over ±`translation_probe_m`
    /// (the rotation re-optimised) is not fixed by the data either.
    pub translation_probe_m: f64,
    pub min_translation_sharpness: f64,
    /// The basin test for `converged` (besides a strict peak and agreeing starts): the two halves of the points
    /// (every other point), each searched from the result on the finest map, must end within
    /// `holdout_agree_deg`/`holdout_agree_m` of it; the score must fall by ≥ `min_sharpness` of its value
    /// `sharpness_probe_deg` away about every camera axis; and the result must lie within
    /// `init_sigma_deg`/`init_sigma_m` × 3 of the guess (its stated uncertainty). A translation axis the data
    /// leave open keeps the guess's value, and is accepted only when `init_sigma_m` ≤ `max_translation_sigma_m`
    /// (the guess's translation known that well, e.g. from CAD); otherwise the run cannot decide.
    pub holdout_agree_deg: f64,
    pub holdout_agree_m: f64,
    pub min_sharpness: f64,
    pub sharpness_probe_deg: f64,
    pub init_sigma_deg: f64,
    pub init_sigma_m: f64,
}

impl Default for DenseConfig {
    fn default() -> Self {
        let l =
            |decay, rotation_step_deg, translation_step_m| DenseLevel { decay, rotation_step_deg, translation_step_m };
        DenseConfig {
            enabled: true,
            gamma: 0.5,
            min_jump_m: 0.3,
            min_jump_ratio: 0.05,
            max_jump_m: 10.0,
            min_range_m: 2.0,
            max_range_m: 60.0,
            min_intensity_jump: 20.0,
            intensity_scale: 50.0,
            intensity_weight: 4.0,
            continuity_ratio: 0.03,
            blur_px: 1.0,
            alpha: 1.0 / 3.0,
            levels: vec![
                l(0.99, 1.0, 0.0),
                l(0.98, 0.5, 0.0),
                l(0.95, 0.2, 0.02),
                l(0.9, 0.1, 0.01),
                l(0.8, 0.05, 0.005),
                l(0.8, 0.02, 0.002),
            ],
            max_moves: 40,
            background_reach: 3.0,
            translation: false,
            translation_along_axis: false,
            grid_deg: 6.0,
            grid_step_deg: 1.0,
            starts: 5,
            agree_deg: 0.1,
            agree_m: 0.01,
            multi_frame_translation: true,
            max_translation_sigma_m: 0.03,
            translation_probe_m: 0.05,
            min_translation_sharpness: 0.02,
            holdout_agree_deg: 0.3,
            holdout_agree_m: 0.05,
            min_sharpness: 0.05,
            sharpness_probe_deg: 1.0,
            init_sigma_deg: 3.0,
            init_sigma_m: 0.1,
        }
    }
}

/// All of `config/calib.toml`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibConfig {
    pub geometric: GeometricConfig,
    pub intensity: IntensityConfig,
    pub rings: RingConfig,
    pub dense: DenseConfig,
    pub image: ImageConfig,
    pub solver: SolverConfig,
    pub online: OnlineConfig,
    pub depth: crate::depth::DepthConfig,
}

/// Deserializes TOML text; a failure reads "key `a.b`: <what serde says> (line L, column C)", an unknown field named
/// with the table it is in as the key.
fn from_toml<'de, T: Deserialize<'de>>(text: &'de str) -> Result<T, String> {
    let at = |e: &toml::de::Error| match e.span().and_then(|s| text.get(..s.start)) {
        Some(before) => {
            let column = before.chars().rev().take_while(|&c| c != '\n').count() + 1;
            format!(" (line {}, column {column})", before.matches('\n').count() + 1)
        }
        None => String::new(),
    };
    let de = toml::Deserializer::parse(text).map_err(|e| format!("{}{}", e.message(), at(&e)))?;
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let e = e.into_inner();
        let unknown = e.message().strip_prefix("unknown field `").and_then(|m| m.split('`').next());
        let key = match unknown.and_then(|field| path.strip_suffix(field)) {
            Some(table) if table.is_empty() || table.ends_with('.') => table.trim_end_matches('.'),
            _ => path.as_str(),
        };
        let key = if key.is_empty() || key == "." { String::new() } else { format!("key `{key}`: ") };
        format!("{key}{}{}", e.message(), at(&e))
    })
}

impl CalibConfig {
    pub fn load(path: &Path) -> Result<CalibConfig, CalibError> {
        let text =
            std::fs::read_to_string(path).map_err(|source| CalibError::Io { path: path.to_path_buf(), source })?;
        CalibConfig::from_toml_str(&text, path)
    }

    pub fn from_toml_str(text: &str, source: &Path) -> Result<CalibConfig, CalibError> {
        let cfg: CalibConfig =
            from_toml(text).map_err(|reason| CalibError::Format { path: source.to_path_buf(), reason })?;
        cfg.validate(source)?;
        Ok(cfg)
    }

    /// Checks ranges; the error names the key.
    pub fn validate(&self, source: &Path) -> Result<(), CalibError> {
        let err =
            |key: &str, reason: String| CalibError::Config { path: source.to_path_buf(), key: key.to_string(), reason };
        let pos = |key: &str, v: f64| -> Result<(), CalibError> {
            if v.is_finite() && v > 0.0 { Ok(()) } else { Err(err(key, format!("{v} must be > 0"))) }
        };
        let g = &self.geometric;
        pos("geometric.voxel_m", g.voxel_m)?;
        pos("geometric.ransac_threshold_m", g.ransac_threshold_m)?;
        pos("geometric.edge_band_m", g.edge_band_m)?;
        pos("geometric.edge_sample_m", g.edge_sample_m)?;
        if g.min_plane_points < 3 {
            return Err(err("geometric.min_plane_points", format!("{} must be >= 3", g.min_plane_points)));
        }
        if !(0.0 < g.min_angle_deg && g.min_angle_deg < g.max_angle_deg && g.max_angle_deg < 180.0) {
            return Err(err(
                "geometric.min_angle_deg",
                format!("need 0 < min ({}) < max ({}) < 180", g.min_angle_deg, g.max_angle_deg),
            ));
        }
        let i = &self.intensity;
        pos("intensity.plane_threshold_m", i.plane_threshold_m)?;
        pos("intensity.lidar_fov_deg", i.lidar_fov_deg)?;
        pos("intensity.sigma_px", i.sigma_px)?;
        if !(i.virtual_pixel_deg.is_finite() && i.virtual_pixel_deg >= 0.0) {
            return Err(err("intensity.virtual_pixel_deg", format!("{} must be >= 0", i.virtual_pixel_deg)));
        }
        if !(i.canny_low > 0.0 && i.canny_low <= i.canny_high) {
            return Err(err(
                "intensity.canny_low",
                format!("need 0 < low ({}) <= high ({})", i.canny_low, i.canny_high),
            ));
        }
        let r = &self.rings;
        pos("rings.ring_gap_deg", r.ring_gap_deg)?;
        pos("rings.depth_jump_m", r.depth_jump_m)?;
        pos("rings.intensity_jump", r.intensity_jump)?;
        pos("rings.max_range_m", r.max_range_m)?;
        pos("rings.min_linearity", r.min_linearity)?;
        let d = &self.dense;
        pos("dense.gamma", d.gamma)?;
        pos("dense.max_jump_m", d.max_jump_m)?;
        pos("dense.max_range_m", d.max_range_m)?;
        pos("dense.intensity_scale", d.intensity_scale)?;
        pos("dense.agree_deg", d.agree_deg)?;
        pos("dense.agree_m", d.agree_m)?;
        pos("dense.max_translation_sigma_m", d.max_translation_sigma_m)?;
        pos("dense.translation_probe_m", d.translation_probe_m)?;
        pos("dense.holdout_agree_deg", d.holdout_agree_deg)?;
        pos("dense.holdout_agree_m", d.holdout_agree_m)?;
        pos("dense.sharpness_probe_deg", d.sharpness_probe_deg)?;
        pos("dense.init_sigma_deg", d.init_sigma_deg)?;
        pos("dense.init_sigma_m", d.init_sigma_m)?;
        let nonneg = |key: &str, v: f64| -> Result<(), CalibError> {
            if v.is_finite() && v >= 0.0 { Ok(()) } else { Err(err(key, format!("{v} must be >= 0"))) }
        };
        nonneg("dense.min_jump_m", d.min_jump_m)?;
        nonneg("dense.min_sharpness", d.min_sharpness)?;
        nonneg("dense.min_translation_sharpness", d.min_translation_sharpness)?;
        nonneg("dense.intensity_weight", d.intensity_weight)?;
        nonneg("dense.blur_px", d.blur_px)?;
        nonneg("dense.background_reach", d.background_reach)?;
        nonneg("dense.grid_deg", d.grid_deg)?;
        nonneg("dense.grid_step_deg", d.grid_step_deg)?;
        if !(0.0..=1.0).contains(&d.alpha) {
            return Err(err("dense.alpha", format!("{} must be in [0, 1]", d.alpha)));
        }
        if d.starts < 1 {
            return Err(err("dense.starts", format!("{} must be >= 1", d.starts)));
        }
        if d.levels.is_empty() {
            return Err(err("dense.levels", "must hold at least one level".to_string()));
        }
        for (i, l) in d.levels.iter().enumerate() {
            let ok = l.decay > 0.0 && l.decay < 1.0 && l.rotation_step_deg > 0.0 && l.translation_step_m >= 0.0;
            if !ok {
                return Err(err(
                    &format!("dense.levels[{i}]"),
                    format!(
                        "need 0 < decay ({}) < 1, rotation_step_deg ({}) > 0, translation_step_m ({}) >= 0",
                        l.decay, l.rotation_step_deg, l.translation_step_m
                    ),
                ));
            }
        }
        let o = &self.online;
        pos("online.window_s", o.window_s)?;
        pos("online.eta0", o.eta0)?;
        pos("online.sigma_ref_deg", o.sigma_ref_deg)?;
        pos("online.impact_accel", o.impact_accel)?;
        pos("online.gate_px", o.gate_px)?;
        pos("online.max_sigma_deg", o.max_sigma_deg)?;
        nonneg("online.search_deg", o.search_deg)?;
        pos("online.translation_prior_m", o.translation_prior_m)?;
        nonneg("online.damping", o.damping)?;
        nonneg("online.cooldown_s", o.cooldown_s)?;
        nonneg("online.update_s", o.update_s)?;
        if o.update_s >= o.window_s {
            return Err(err("online.update_s", format!("{} must be < online.window_s ({})", o.update_s, o.window_s)));
        }
        if !(o.residual_ratio.is_finite() && o.residual_ratio > 1.0) {
            return Err(err("online.residual_ratio", format!("{} must be > 1", o.residual_ratio)));
        }
        if !(o.converged_ratio.is_finite() && o.converged_ratio > 1.0 && o.converged_ratio <= o.residual_ratio) {
            return Err(err(
                "online.converged_ratio",
                format!("{} must be in (1, residual_ratio = {}]", o.converged_ratio, o.residual_ratio),
            ));
        }
        for (key, v) in [
            ("online.trigger_frames", o.trigger_frames),
            ("online.max_iterations", o.max_iterations),
            ("online.max_updates", o.max_updates),
        ] {
            if v == 0 {
                return Err(err(key, "0 must be >= 1".to_string()));
            }
        }
        let m = &self.image;
        pos("image.sigma_px", m.sigma_px)?;
        if !(m.canny_low > 0.0 && m.canny_low <= m.canny_high) {
            return Err(err("image.canny_low", format!("need 0 < low ({}) <= high ({})", m.canny_low, m.canny_high)));
        }
        let s = &self.solver;
        if s.k_neighbors < 2 {
            return Err(err("solver.k_neighbors", format!("{} must be >= 2", s.k_neighbors)));
        }
        if s.thresholds_px.is_empty() || s.thresholds_px.iter().any(|t| !(t.is_finite() && *t > 0.0)) {
            return Err(err(
                "solver.thresholds_px",
                format!("{:?} must be a non-empty list of values > 0", s.thresholds_px),
            ));
        }
        pos("solver.huber_px", s.huber_px)?;
        pos("solver.rotation_search_deg", s.rotation_search_deg)?;
        pos("solver.translation_search_m", s.translation_search_m)?;
        pos("solver.agree_deg", s.agree_deg)?;
        pos("solver.agree_m", s.agree_m)?;
        if s.starts < 1 {
            return Err(err("solver.starts", format!("{} must be >= 1", s.starts)));
        }
        pos("solver.occlusion_cell_px", s.occlusion_cell_px)?;
        self.depth.validate(source)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_and_bad_keys_are_named() {
        let e = CalibConfig::from_toml_str("[solver]\nhubber_px = 1.0\n", Path::new("c.toml")).unwrap_err();
        assert!(e.to_string().contains("hubber_px"), "{e}");
        let e = CalibConfig::from_toml_str("[geometric]\nvoxel_m = -1.0\n", Path::new("c.toml")).unwrap_err();
        assert!(e.to_string().contains("geometric.voxel_m") && e.to_string().contains("-1"), "{e}");
        assert_eq!(CalibConfig::from_toml_str("", Path::new("c.toml")).unwrap(), CalibConfig::default());
    }

    #[test]
    fn parse_errors_name_the_source_key_and_line() {
        let p = Path::new("c.toml");
        let e = CalibConfig::from_toml_str("[solver]\nhuber_px = \"wide\"\n", p).unwrap_err().to_string();
        assert!(e.starts_with("c.toml: key `solver.huber_px`: invalid type: string \"wide\", expected f64"), "{e}");
        assert!(e.ends_with("(line 2, column 12)"), "{e}");
        let e = CalibConfig::from_toml_str("[geometric]\nvoxel_m = 0.2\n\n[solver]\nhubber_px = 1.0\n", p).unwrap_err();
        let e = e.to_string();
        assert!(e.starts_with("c.toml: key `solver`: unknown field `hubber_px`, expected one of"), "{e}");
        assert!(e.ends_with("(line 5, column 1)"), "{e}");
        assert!(CalibConfig::from_toml_str("[solver\n", p).unwrap_err().to_string().contains("(line 1, column "));
    }

    #[test]
    fn the_shipped_config_is_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/calib.toml");
        assert_eq!(CalibConfig::load(&path).unwrap(), CalibConfig::default());
    }
}
