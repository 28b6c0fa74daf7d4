//! The 3D Gaussian splatting map (the humanoid paper §3.2, §3.4–3.6): isotropic Gaussians, a tile renderer with
//! analytic gradients, gradient tracking of the camera pose, and mapping (densify, optimise, prune, keyframes).
//!
//! - [`model`]: the map, structure-of-arrays (one contiguous array per parameter, ready to upload to a GPU).
//! - [`render`]: projection (Eq. 9), front-to-back compositing of colour, depth and silhouette (Eq. 10–12) in
//!   128×16 tiles with early termination, and the backward pass to every Gaussian parameter and the camera pose.
//! - [`loss`]: the image-gradient losses (Eq. 16–17), L1 terms and the differentiable SSIM (Eq. 22).
//! - [`frame`]: camera frames as the map sees them (rectified RGB, dense depth `D_real` projected from LiDAR points).
//! - [`rgbd`]: `D_real` from an RGB-D camera's depth image (registered or not), fused with the LiDAR's by noise model.
//! - [`track`]: pose refinement from the odometry prior (Eq. 18, Adam on se(3)).
//! - [`map`]: the map update (Eq. 19–25): keyframes, densification (r = D/f), pruning, adaptive weight σ(x).
//! - [`pipeline`]: one frame through tracking and mapping (or held out and rendered), the Table 5 ablations.
//! - [`ply`]: the common 3DGS PLY layout.
//!
//! Cameras are pinhole in the optical frame (z forward, x right, y down); pixel centres at integer coordinates.
//! Poses are `T_camera_world` inside the renderer (it maps world points into the camera) and `T_world_camera` at the
//! API, as everywhere else in the project.

pub mod frame;
pub mod loss;
pub mod map;
pub mod model;
pub mod pipeline;
pub mod ply;
pub mod render;
pub mod rgbd;
pub mod track;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use frame::{Frame, PinholeCamera, project_depth, rectify_rgb};
pub use map::{Keyframe, MapStats, Mapper};
pub use model::Gaussians;
pub use pipeline::{FrameReport, GsSlam, HeldoutEval, PipelineOptions};
pub use render::{PoseGrad, RenderOutput, Renderer};
pub use rgbd::{DepthNoise, DepthSensor, FusionStats, depth_into_colour, fuse_depth, rectify_depth};
pub use track::{TrackResult, track};

/// Errors of the Gaussian map, naming the input and the value at fault.
#[derive(Debug, thiserror::Error)]
pub enum GsError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Toml { path: PathBuf, message: String },
    #[error("{path}: `{key}` = {value}: {reason}")]
    Config { path: PathBuf, key: String, value: String, reason: String },
    #[error("frame {what}: {reason}")]
    Frame { what: String, reason: String },
}

/// Tracking parameters (§3.4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackConfig {
    /// Gradient steps from the odometry prior (the paper: ≈10).
    pub iterations: usize,
    /// How many of them run at half resolution first (coarse to fine, as dense image alignment does): a coarse
    /// step costs about half a full one (the per-Gaussian work does not shrink with the pixels), and its wider
    /// pixels widen the basin the pose converges in.
    pub coarse_iterations: usize,
    /// Adam step sizes on the se(3) increment: translation (m), rotation (rad).
    pub lr_translation: f64,
    pub lr_rotation: f64,
    /// Pixels take part where the rendered silhouette exceeds this (the mask S of Eq. 18).
    pub silhouette_threshold: f32,
    /// Extra L1 terms on depth and colour (0 = the paper's gradient losses only).
    pub w_depth_l1: f32,
    pub w_rgb_l1: f32,
    /// Without a prior (own tracking), a frame whose loss after tracking exceeds this many times the median of the
    /// last 20 tracked frames' is **lost**, and so is every frame after it (there is no relocalisation): not mapped
    /// (a frame mapped from a wrong pose corrupts what the map had; a diverged own-tracking run seeded 1.3·10⁷
    /// Gaussians) and the run says so. 0 = never. The median needs 5 frames first.
    pub lost_loss_factor: f32,
}

impl Default for TrackConfig {
    fn default() -> Self {
        TrackConfig {
            iterations: 10,
            coarse_iterations: 5,
            lr_translation: 0.002,
            lr_rotation: 0.002,
            silhouette_threshold: 0.99,
            w_depth_l1: 1.0,
            w_rgb_l1: 0.0,
            lost_loss_factor: 2.5,
        }
    }
}

/// Mapping parameters (§3.5–3.6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MapConfig {
    /// Gradient steps per mapped frame, spread over the current frame and the selected keyframes.
    pub iterations: usize,
    /// How many of them run at half resolution first (the warm-up at reduced resolution of the original 3DGS
    /// training): the coarse steps place and colour the new Gaussians for about half the cost, and the full
    /// resolution steps after them refine the detail.
    pub coarse_iterations: usize,
    /// Where the coarse level runs, the keyframes' steps all run at the resolution halved this many times
    /// (0: as the current frame's steps; 2: a quarter each way, 160×120 at 640×480): each keyframe had its
    /// full-resolution steps as the current frame, and the later steps on it keep the map consistent with it.
    pub keyframe_halvings: usize,
    /// α of Eq. 23 (opacity regularisation) and β (SSIM term).
    pub alpha_opacity: f32,
    pub beta_ssim: f32,
    /// τ of Eq. 20: the opacity regulariser's target and the pruning threshold.
    pub tau_opacity: f32,
    /// Extra L1 terms on depth and colour: the gradient losses alone do not fix absolute colour or depth.
    pub w_depth_l1: f32,
    pub w_rgb_l1: f32,
    /// Adam step sizes (SplaTAM's values scaled for few iterations).
    pub lr_means: f32,
    pub lr_colors: f32,
    pub lr_opacity: f32,
    pub lr_log_radius: f32,
    /// Opacity of a new Gaussian (the paper: "a default mid-level value").
    pub init_opacity: f32,
    /// New Gaussians where the silhouette is below this ...
    pub densify_silhouette: f32,
    /// ... or where the map's depth lies behind the measured one by more than this many median depth errors.
    pub densify_depth_factor: f32,
    /// One new Gaussian every `densify_stride` pixels each way (1 = per pixel as SplaTAM; its radius grows with it);
    /// 0 = by resolution ([`MapConfig::stride_for`]).
    pub densify_stride: usize,
    /// Every n-th mapped frame becomes a keyframe.
    pub keyframe_every: usize,
    /// Steps of the final refinement over all keyframes after the sequence ([`GsSlam::finish`]; 0 = none).
    pub final_iterations: usize,
    /// Gaussians larger than this fraction of their distance to the camera are pruned (floaters).
    pub max_radius_fraction: f32,
    /// Keep the optimiser's moments across map updates (one optimiser over the map, as 3DGS and MonoGS), stepping
    /// only the Gaussians a view renders; false: fresh moments each update (SplaTAM's way), whose full-size first
    /// steps walk every faintly touched Gaussian ([`model::SparseAdam`]).
    pub keep_optimiser_state: bool,
}

impl Default for MapConfig {
    fn default() -> Self {
        MapConfig {
            iterations: 24,
            coarse_iterations: 16,
            keyframe_halvings: 2,
            alpha_opacity: 0.01,
            beta_ssim: 0.5,
            tau_opacity: 0.005,
            w_depth_l1: 1.0,
            w_rgb_l1: 1.0,
            lr_means: 0.0005,
            lr_colors: 0.01,
            lr_opacity: 0.05,
            lr_log_radius: 0.005,
            init_opacity: 0.5,
            densify_silhouette: 0.5,
            densify_depth_factor: 50.0,
            densify_stride: 0,
            keyframe_every: 2,
            final_iterations: 60,
            max_radius_fraction: 0.1,
            keep_optimiser_state: false,
        }
    }
}

impl MapConfig {
    /// The densification stride for images `width` pixels wide: `densify_stride`, or with 0 one seed per
    /// `width / 320` pixels each way (at least 1), so a frame seeds about as many Gaussians as a 320×240 one. On the
    /// lab sequence at 640×480 a Gaussian per pixel left the map short of converged in the per-frame iterations:
    /// stride 2 renders the held-out views 2.3 dB better (29.0 against 26.7 dB) and maps 2× faster.
    pub fn stride_for(&self, width: usize) -> usize {
        if self.densify_stride == 0 { (width / 320).clamp(1, 16) } else { self.densify_stride }
    }
}

/// The whole configuration (`config/gs.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GsConfig {
    /// λ1 (depth-gradient) and λ2 (RGB-gradient) of Eq. 18–19.
    pub lambda_depth: f32,
    pub lambda_rgb: f32,
    /// Scale λ1, λ2 by σ(x) and 1 − σ(x) with x the valid-depth fraction (Eq. 25).
    pub adaptive_weight: bool,
    /// Points of the odometry's local map within this radius of the camera make `D_real`.
    pub depth_radius_m: f64,
    /// Each projected LiDAR point fills a square of this many pixels a side (the local map is sparser than pixels).
    pub depth_splat_px: usize,
    /// A depth camera's depths outside [min, max] are invalid (the D435i measures from 0.28 m; a Kinect v1 from
    /// about 0.5 m, and both are too noisy to map from beyond a few metres: σ grows with z²).
    pub camera_depth_min_m: f32,
    pub camera_depth_max_m: f32,
    /// The half-resolution steps (`track.coarse_iterations`, `map.coarse_iterations`) run only where the half
    /// resolution image is at least this wide: at 640×480 the coarse level has the pixels a 320×240 frame has, which
    /// map well; at 320×240 a 160×120 level measured 1.6 dB worse held-out PSNR (lab test).
    pub coarse_min_width: usize,
    pub track: TrackConfig,
    pub map: MapConfig,
}

impl Default for GsConfig {
    fn default() -> Self {
        GsConfig {
            lambda_depth: 1.0,
            lambda_rgb: 1.0,
            adaptive_weight: true,
            depth_radius_m: 12.0,
            depth_splat_px: 2,
            camera_depth_min_m: 0.2,
            camera_depth_max_m: 8.0,
            coarse_min_width: 320,
            track: TrackConfig::default(),
            map: MapConfig::default(),
        }
    }
}

impl GsConfig {
    pub fn load(path: &Path) -> Result<GsConfig, GsError> {
        let text = std::fs::read_to_string(path).map_err(|source| GsError::Io { path: path.into(), source })?;
        GsConfig::from_toml_str(&text, path)
    }

    pub fn from_toml_str(text: &str, source: &Path) -> Result<GsConfig, GsError> {
        let cfg: GsConfig = crate::from_toml(text).map_err(|message| GsError::Toml { path: source.into(), message })?;
        cfg.validate(source)?;
        Ok(cfg)
    }

    /// Checks every value a run depends on; the error names the key.
    pub fn validate(&self, source: &Path) -> Result<(), GsError> {
        let bad = |key: &str, value: String, reason: &str| GsError::Config {
            path: source.into(),
            key: key.into(),
            value,
            reason: reason.into(),
        };
        let nonneg = [
            ("lambda_depth", self.lambda_depth),
            ("lambda_rgb", self.lambda_rgb),
            ("track.w_depth_l1", self.track.w_depth_l1),
            ("track.w_rgb_l1", self.track.w_rgb_l1),
            ("track.lost_loss_factor", self.track.lost_loss_factor),
            ("map.alpha_opacity", self.map.alpha_opacity),
            ("map.beta_ssim", self.map.beta_ssim),
            ("map.w_depth_l1", self.map.w_depth_l1),
            ("map.w_rgb_l1", self.map.w_rgb_l1),
            ("map.lr_means", self.map.lr_means),
            ("map.lr_colors", self.map.lr_colors),
            ("map.lr_opacity", self.map.lr_opacity),
            ("map.lr_log_radius", self.map.lr_log_radius),
            ("map.densify_depth_factor", self.map.densify_depth_factor),
        ];
        for (k, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(k, v.to_string(), "must be finite and ≥ 0"));
            }
        }
        for (k, v) in [
            ("track.silhouette_threshold", self.track.silhouette_threshold),
            ("map.densify_silhouette", self.map.densify_silhouette),
        ] {
            if !(0.0..=1.0).contains(&v) {
                return Err(bad(k, v.to_string(), "must be in [0, 1]"));
            }
        }
        for (k, v) in [
            ("map.tau_opacity", self.map.tau_opacity),
            ("map.init_opacity", self.map.init_opacity),
            ("map.max_radius_fraction", self.map.max_radius_fraction),
        ] {
            if !(v > 0.0 && v < 1.0) {
                return Err(bad(k, v.to_string(), "must be in (0, 1)"));
            }
        }
        for (k, v) in [
            ("track.lr_translation", self.track.lr_translation),
            ("track.lr_rotation", self.track.lr_rotation),
            ("depth_radius_m", self.depth_radius_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(k, v.to_string(), "must be finite and ≥ 0"));
            }
        }
        let (lo, hi) = (self.camera_depth_min_m, self.camera_depth_max_m);
        if !(lo.is_finite() && hi.is_finite() && lo >= 0.0 && hi > lo) {
            return Err(bad("camera_depth_max_m", format!("{hi} (min {lo})"), "must be finite, with 0 ≤ min < max"));
        }
        if self.map.densify_stride > 16 {
            return Err(bad("map.densify_stride", self.map.densify_stride.to_string(), "must be in 0..=16 (0: auto)"));
        }
        for (k, v) in [("map.keyframe_every", self.map.keyframe_every), ("depth_splat_px", self.depth_splat_px)] {
            if v == 0 || v > 16 {
                return Err(bad(k, v.to_string(), "must be in 1..=16"));
            }
        }
        if self.map.keyframe_halvings > 3 {
            return Err(bad("map.keyframe_halvings", self.map.keyframe_halvings.to_string(), "must be in 0..=3"));
        }
        for (k, coarse, all) in [
            ("map.coarse_iterations", self.map.coarse_iterations, self.map.iterations),
            ("track.coarse_iterations", self.track.coarse_iterations, self.track.iterations),
        ] {
            if coarse > all {
                return Err(bad(k, coarse.to_string(), &format!("must not exceed the iterations ({all})")));
            }
        }
        if self.map.iterations > 10_000 || self.track.iterations > 10_000 || self.map.final_iterations > 100_000 {
            return Err(bad("iterations", "> 10000".into(), "too many"));
        }
        Ok(())
    }

    /// How many of `iterations` steps run at half resolution for images `width` pixels wide: the first `coarse`,
    /// where the half-resolution image is at least `coarse_min_width` wide, else none.
    pub fn coarse_steps(&self, width: usize, coarse: usize, iterations: usize) -> usize {
        if width / 2 >= self.coarse_min_width.max(1) { coarse.min(iterations) } else { 0 }
    }

    /// λ1 and λ2 for a frame whose `D_real` has valid-pixel fraction `x`: scaled by σ(x) and 1 − σ(x) (Eq. 25)
    /// when the adaptive weight is on.
    pub fn weights(&self, x: f32) -> (f32, f32) {
        if self.adaptive_weight {
            let s = 1.0 / (1.0 + (-x).exp());
            (self.lambda_depth * s, self.lambda_rgb * (1.0 - s))
        } else {
            (self.lambda_depth, self.lambda_rgb)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_rejects_unknown_and_bad_keys() {
        let p = Path::new("gs.toml");
        assert!(GsConfig::from_toml_str("", p).is_ok());
        assert!(GsConfig::from_toml_str("bogus = 1", p).is_err());
        let e = GsConfig::from_toml_str("[map]\ntau_opacity = 2.0", p).expect_err("out of range");
        assert!(e.to_string().contains("map.tau_opacity"), "{e}");
        let e = GsConfig::from_toml_str("[map]\ndensify_stride = 17", p).expect_err("too coarse");
        assert!(e.to_string().contains("densify_stride"), "{e}");
        let e = GsConfig::from_toml_str("[map]\nkeyframe_every = 0", p).expect_err("zero");
        assert!(e.to_string().contains("keyframe_every"), "{e}");
        let e = GsConfig::from_toml_str("[map]\nkeyframe_halvings = 4", p).expect_err("too small");
        assert!(e.to_string().contains("map.keyframe_halvings") && e.to_string().contains("0..=3"), "{e}");
        let e = GsConfig::from_toml_str("[track]\niterations = 4\ncoarse_iterations = 5", p).expect_err("more");
        assert!(e.to_string().contains("track.coarse_iterations") && e.to_string().contains("(4)"), "{e}");
    }

    #[test]
    fn parse_errors_name_the_source_key_and_line() {
        let p = Path::new("gs.toml");
        let e = GsConfig::from_toml_str("lambda_rgb = 1.0\n[map]\niterations = \"many\"\n", p).unwrap_err().to_string();
        assert!(
            e.starts_with(
                "gs.toml: key `map.iterations`: invalid type: string \"many\", expected usize (line 3, column 14)"
            ),
            "{e}"
        );
        let e = GsConfig::from_toml_str("[track]\niterations = 4\nitertions = 5\n", p).unwrap_err().to_string();
        assert!(e.starts_with("gs.toml: key `track`: unknown field `itertions`, expected one of"), "{e}");
        assert!(e.contains("(line 3, column 1)"), "{e}");
    }

    #[test]
    fn the_shipped_config_file_holds_the_defaults() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/gs.toml");
        assert_eq!(GsConfig::load(&p).expect("config/gs.toml loads"), GsConfig::default());
    }

    #[test]
    fn coarse_steps_follow_the_resolution() {
        let cfg = GsConfig::default();
        let (t, m) = (&cfg.track, &cfg.map);
        assert_eq!(cfg.coarse_steps(320, t.coarse_iterations, t.iterations), 0);
        assert_eq!(cfg.coarse_steps(640, t.coarse_iterations, t.iterations), 5);
        assert_eq!(cfg.coarse_steps(1280, m.coarse_iterations, m.iterations), 16);
        // The no-odometry ablation tracks longer; a shorter run has fewer steps to give.
        assert_eq!(cfg.coarse_steps(640, 5, 3), 3);
    }

    #[test]
    fn densify_stride_follows_the_resolution_unless_set() {
        let auto = MapConfig::default();
        assert_eq!([160, 320, 424, 640, 848, 1280].map(|w| auto.stride_for(w)), [1, 1, 1, 2, 2, 4]);
        let fixed = MapConfig { densify_stride: 1, ..MapConfig::default() };
        assert_eq!(fixed.stride_for(640), 1);
    }

    #[test]
    fn adaptive_weight_follows_the_sigmoid() {
        let cfg = GsConfig::default();
        let (a, b) = cfg.weights(0.0);
        assert!((a - 0.5).abs() < 1e-6 && (b - 0.5).abs() < 1e-6);
        let (a, b) = cfg.weights(1.0);
        assert!((a - 0.731_058_6).abs() < 1e-5 && (a + b - 1.0).abs() < 1e-6);
        let off = GsConfig { adaptive_weight: false, ..GsConfig::default() };
        assert_eq!(off.weights(0.3), (1.0, 1.0));
    }
}
