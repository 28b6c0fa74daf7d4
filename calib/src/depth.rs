//! The camera's own depth against the LiDAR's: the translation along the optical axis, which edges cannot fix.
//!
//! A shift δz of the camera along its optical axis moves an edge point by `f·δz·x/z²` pixels — a fraction of a
//! pixel for a street's points — and on the shared KITTI drive the dense edge score even *prefers* a camera 27 cm
//! off along it (a sharp, self-consistent wrong optimum that every shape test of the peak passes). What measures z
//! directly is depth: an RGB-D camera's depth image (the robot's D435i), or the disparity of a rectified stereo pair
//! (KITTI's two colour cameras). A LiDAR point at camera depth `Z` (at the extrinsic being tested) appears in the
//! right image `d = f·b/Z_true` pixels left of where it is in the left one; when the extrinsic is off by `e_z` along
//! the optical axis, `Z = Z_true + e_z` for every point, so the disparities measured at the points' pixels give
//! `e_z` with a precision no edge score has (at 8 m on KITTI a 0.3 px disparity error is 5 cm for one point, and
//! thousands of points vote).
//!
//! Per point: the left image's `(2r+1)²` patch at the point's pixel, matched along the right image's row by
//! normalised cross-correlation over `±search_px` around the disparity the LiDAR predicts, sub-pixel by a parabola;
//! kept only where the patch has texture, the peak is inside the search, clear of the second peak, and its NCC high.
//! Then `e_z` minimises a Cauchy loss of `(d_i − f·b/(Z_i − e_z) − c)/σ_d` over all points of all frames, with `c`
//! the pair's constant disparity offset profiled out (its median residual: a rectified pair is not perfectly
//! rectified — KITTI's disparities sit 0.7 px below the LiDAR's at every range from 10 to 30 m, which read as an
//! optical-axis offset would put the camera 35 cm off — and a constant cannot be an `e_z`, whose effect falls
//! as 1/Z²). A 1-D search, robust to the occluded points the LiDAR sees and the camera does not; its σ is the
//! larger of the profile loss's curvature and the spread of the per-frame estimates over √frames (the frames'
//! shared errors — rectification, time stamps — do not average out over points). Written here, not taken from a stereo crate:
//! we need the disparity at given pixels against a prediction, not a dense disparity map.

use nalgebra::{Isometry3, Matrix3, Point3, SymmetricEigen, Vector3};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::CalibError;
use crate::io::Gray;
use crate::solve::Projector;

/// `[depth]` of calib.toml: the stereo (or depth image) check of the optical axis.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthConfig {
    /// Use the second camera's (or the depth image's) depth when the input has one.
    pub enabled: bool,
    /// Patch half-size, pixels (4: 9×9).
    pub patch_radius: usize,
    /// Disparities searched either side of the LiDAR's prediction, pixels (a start 20 cm off at 3 m is 9 px on
    /// KITTI).
    pub search_px: usize,
    /// A match is kept at NCC ≥ this, with the best other local maximum at least `min_ncc_margin` lower.
    pub min_ncc: f64,
    pub min_ncc_margin: f64,
    /// Grey-level standard deviation a patch needs (untextured patches match anywhere).
    pub min_texture: f64,
    /// Points used: camera depth within these, at most `max_points` per frame (evenly thinned).
    pub min_depth_m: f64,
    pub max_depth_m: f64,
    pub max_points: usize,
    /// σ of one disparity, pixels: the scale of the Cauchy loss.
    pub disparity_sigma_px: f64,
    /// The offsets searched, ± metres.
    pub max_offset_m: f64,
    /// The optical axis counts as fixed by depth when its σ is at most this.
    pub max_sigma_m: f64,
    /// Points with a kept match needed per frame (fewer: the frame gives no estimate).
    pub min_matches: usize,
}

impl Default for DepthConfig {
    fn default() -> Self {
        DepthConfig {
            enabled: true,
            patch_radius: 4,
            search_px: 12,
            min_ncc: 0.85,
            min_ncc_margin: 0.05,
            min_texture: 4.0,
            min_depth_m: 2.0,
            max_depth_m: 30.0,
            max_points: 6000,
            disparity_sigma_px: 0.5,
            max_offset_m: 0.5,
            max_sigma_m: 0.02,
            min_matches: 200,
        }
    }
}

impl DepthConfig {
    /// Range checks; the error names the key.
    pub fn validate(&self, source: &std::path::Path) -> Result<(), CalibError> {
        let err = |key: &str, reason: String| CalibError::Config {
            path: source.to_path_buf(),
            key: format!("depth.{key}"),
            reason,
        };
        for (k, v) in [
            ("min_ncc_margin", self.min_ncc_margin),
            ("min_texture", self.min_texture),
            ("disparity_sigma_px", self.disparity_sigma_px),
            ("max_offset_m", self.max_offset_m),
            ("max_sigma_m", self.max_sigma_m),
            ("min_depth_m", self.min_depth_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(err(k, format!("{v} must be a positive number")));
            }
        }
        if !(self.min_ncc > 0.0 && self.min_ncc < 1.0) {
            return Err(err("min_ncc", format!("{} must lie in (0, 1)", self.min_ncc)));
        }
        if !(self.max_depth_m.is_finite() && self.max_depth_m > self.min_depth_m) {
            return Err(err(
                "max_depth_m",
                format!("{} must exceed min_depth_m {}", self.max_depth_m, self.min_depth_m),
            ));
        }
        if self.patch_radius == 0 || self.patch_radius > 15 {
            return Err(err("patch_radius", format!("{} must be 1–15 pixels", self.patch_radius)));
        }
        if self.search_px < 2 || self.search_px > 64 {
            return Err(err("search_px", format!("{} must be 2–64 pixels", self.search_px)));
        }
        if self.max_points == 0 || self.min_matches == 0 {
            return Err(err("max_points", "max_points and min_matches must be ≥ 1".into()));
        }
        Ok(())
    }
}

/// One frame's depth evidence: the LiDAR scan (its frame), each point's local surface normal (None off a plane)
/// and the camera's depth at the same instant.
pub struct DepthFrame {
    pub points: Vec<Point3<f64>>,
    pub normals: Vec<Option<Vector3<f64>>>,
    pub source: DepthSource,
}

impl DepthFrame {
    /// The frame with its points' normals: the 10 nearest scan points within 0.1 m + 2 % of the range, whose
    /// spread is a plane (the smallest eigenvalue of their scatter under a twentieth of the middle one).
    pub fn new(points: Vec<Point3<f64>>, source: DepthSource) -> DepthFrame {
        use kiddo::{ImmutableKdTree, SquaredEuclidean};
        let arr: Vec<[f64; 3]> = points.iter().map(|p| [p.x, p.y, p.z]).collect();
        let normals = match ImmutableKdTree::<f64, 3>::new_from_slice(&arr) {
            Ok(tree) => {
                let k = std::num::NonZero::new(10).unwrap_or(std::num::NonZero::<usize>::MIN);
                points
                    .par_iter()
                    .map(|p| {
                        let r = 0.1 + 0.02 * p.coords.norm();
                        let nn = tree.query(&[p.x, p.y, p.z]).nearest_n::<SquaredEuclidean<f64>>(k).execute();
                        let near: Vec<Vector3<f64>> =
                            nn.iter().filter(|q| q.distance <= r * r).map(|q| points[q.item as usize].coords).collect();
                        if near.len() < 6 {
                            return None;
                        }
                        let c = near.iter().sum::<Vector3<f64>>() / near.len() as f64;
                        let m = near.iter().fold(Matrix3::zeros(), |acc, q| acc + (q - c) * (q - c).transpose());
                        let e = SymmetricEigen::new(m);
                        let mut ord = [0usize, 1, 2];
                        ord.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
                        (e.eigenvalues[ord[0]] < 0.05 * e.eigenvalues[ord[1]])
                            .then(|| e.eigenvectors.column(ord[0]).normalize())
                    })
                    .collect()
            }
            Err(_) => vec![None; points.len()],
        };
        DepthFrame { points, normals, source }
    }
}

/// Where the camera's depth comes from.
pub enum DepthSource {
    /// A rectified stereo pair: `left` is the calibrated camera's image, `right` the other camera's, which sits
    /// `baseline_m` along this camera's +x (negative: to its left) with the same intrinsics and rotation (KITTI's
    /// image_02/image_03 after rectification; calibrating camera 3, camera 2 is at −0.54 m).
    Stereo { left: Gray, right: Gray, baseline_m: f64 },
    /// A depth image registered to the calibrated camera (metres, 0 or non-finite = none), as an RGB-D camera's
    /// aligned depth.
    Image { width: usize, height: usize, depth_m: Vec<f32>, sigma_m_at_1m: f64 },
}

/// The optical-axis offset the camera's depth measures at one extrinsic.
#[derive(Debug, Clone, Serialize)]
pub struct AxisOffset {
    /// `e_z`: how far the extrinsic puts the points beyond where the camera sees them (subtract it from the
    /// translation's z), metres.
    pub offset_m: f64,
    /// Its 1σ, metres.
    pub sigma_m: f64,
    /// Per frame: the frame's own estimate (NaN where it had too few matches).
    pub per_frame_m: Vec<f64>,
    /// Matches kept, over the points tried.
    pub matches: usize,
    pub tried: usize,
    /// RMS of the disparity (or depth-image) residuals of the inliers at the estimate, pixels (or metres).
    pub rms_residual: f64,
    /// The stereo pair's constant disparity offset estimated with it, pixels (0 for a depth image).
    pub disparity_offset_px: f64,
    /// The mean Cauchy loss per match at the estimate (how well the LiDAR's depths and the camera's agree).
    pub mean_loss: f64,
}

/// One kept measurement: the LiDAR depth `z` at the tested extrinsic, what the camera measured (a disparity in
/// pixels, or a depth in metres) and the scale of its error.
#[derive(Debug, Clone, Copy)]
struct Obs {
    z: f64,
    measured: f64,
    sigma: f64,
    /// Disparity = fb/z (stereo) or depth = z (depth image).
    fb: Option<f64>,
    /// The point's surface: `n·p` and `n_z` in the camera frame (the camera looks along the ray through the
    /// point as the extrinsic places it, and sees the surface where that ray meets it).
    n_dot_p: f64,
    n_z: f64,
}

impl Obs {
    /// What the camera should measure if the extrinsic is `e` too far along the axis. The camera's pixel is the
    /// point's as placed, `p' = p + e·ẑ`; the ray through it meets the point's surface `n·x = n·p` at depth
    /// `Z'·(n·p' − e n_z)/(n·p')`: a surface facing the camera shows all of `e`, the road (n ⊥ ẑ) none of it —
    /// there the shifted point lies on the surface itself, and a model without the surface reads the road's
    /// points as "no offset" whatever the offset is.
    fn model(&self, e: f64) -> f64 {
        let z = self.z * (self.n_dot_p - e * self.n_z) / self.n_dot_p;
        if z <= 0.05 {
            return f64::INFINITY;
        }
        self.fb.map_or(z, |fb| fb / z)
    }

    /// The residual in σ, with the pair's constant disparity offset `c` (pixels; 0 for a depth image).
    fn residual(&self, e: f64, c: f64) -> f64 {
        (self.measured - self.model(e) - if self.fb.is_some() { c } else { 0.0 }) / self.sigma
    }
}

fn cauchy(r: f64) -> f64 {
    if r.is_finite() { (1.0 + r * r).ln() } else { 50.0 }
}

/// The NCC of this camera's patch at `(u, v)` with the other camera's patch `d` pixels along the row (towards
/// −u when the other camera is to the right, `dir` = 1; towards +u when it is to the left, `dir` = −1), both
/// fully inside.
#[allow(clippy::too_many_arguments)]
fn ncc(this: &Gray, other: &Gray, u: usize, v: usize, d: usize, dir: isize, r: usize, mean: f64, norm: f64) -> f64 {
    let w = this.width;
    let (mut so, mut soo, mut sto) = (0f64, 0f64, 0f64);
    let n = ((2 * r + 1) * (2 * r + 1)) as f64;
    let shift = -dir * d as isize;
    for y in v - r..=v + r {
        let row = y * w;
        for x in u - r..=u + r {
            let a = f64::from(this.data[row + x]) - mean;
            let b = f64::from(other.data[(row + x).wrapping_add_signed(shift)]);
            so += b;
            soo += b * b;
            sto += a * b;
        }
    }
    let var_o = soo - so * so / n;
    if var_o <= 1e-9 {
        return -1.0;
    }
    sto / (norm * var_o.sqrt())
}

/// The disparity at the left pixel `(u, v)`, searched over `d_pred ± search`, or None (no texture, no clear peak).
fn disparity_at(
    this: &Gray,
    other: &Gray,
    u: usize,
    v: usize,
    d_pred: f64,
    dir: isize,
    cfg: &DepthConfig,
) -> Option<(f64, f64)> {
    let r = cfg.patch_radius;
    let (w, h) = (this.width, this.height);
    if u < r || v < r || u + r >= w || v + r >= h {
        return None;
    }
    let n = ((2 * r + 1) * (2 * r + 1)) as f64;
    let (mut s, mut ss) = (0f64, 0f64);
    for y in v - r..=v + r {
        for x in u - r..=u + r {
            let a = f64::from(this.data[y * w + x]);
            s += a;
            ss += a * a;
        }
    }
    let mean = s / n;
    let var = (ss / n - mean * mean).max(0.0);
    if var.sqrt() < cfg.min_texture {
        return None;
    }
    let norm = (var * n).sqrt();
    let lo = (d_pred - cfg.search_px as f64).floor().max(0.0) as usize;
    let hi = (d_pred + cfg.search_px as f64).ceil() as usize;
    // The other patch must stay inside: u − d − r ≥ 0 (other to the right) or u + d + r < w (to the left).
    let room = if dir > 0 { u.saturating_sub(r) } else { w.saturating_sub(u + r + 1) };
    let hi = hi.min(room);
    if hi < lo + 4 {
        return None;
    }
    let scores: Vec<f64> = (lo..=hi).map(|d| ncc(this, other, u, v, d, dir, r, mean, norm)).collect();
    let (k, &best) = scores.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    if best < cfg.min_ncc || k == 0 || k + 1 == scores.len() {
        return None;
    }
    // The best other local maximum (a smooth texture's correlation falls slowly about its peak: neighbours of
    // the peak are not rivals; a repeated pattern's next peak is).
    let second = (1..scores.len() - 1)
        .filter(|&i| i.abs_diff(k) >= 2 && scores[i] > scores[i - 1] && scores[i] >= scores[i + 1])
        .map(|i| scores[i])
        .fold(f64::NEG_INFINITY, f64::max);
    if best - second < cfg.min_ncc_margin {
        return None;
    }
    let (a, b, c) = (scores[k - 1], best, scores[k + 1]);
    let den = a - 2.0 * b + c;
    let sub = if den < -1e-12 { 0.5 * (a - c) / den } else { 0.0 };
    Some(((lo + k) as f64 + sub.clamp(-0.5, 0.5), best))
}

/// The frame's kept measurements at extrinsic `t`.
fn observations(frame: &DepthFrame, proj: &Projector, t: &Isometry3<f64>, cfg: &DepthConfig) -> (Vec<Obs>, usize) {
    let c = &proj.c;
    // (u, v, Z, n·p, n_z) of the points on a surface not seen edge-on (|cos| ≥ 0.2 between ray and normal).
    let in_view: Vec<(f64, f64, f64, f64, f64)> = frame
        .points
        .iter()
        .zip(&frame.normals)
        .filter_map(|(p, n)| {
            let pc = t * p;
            if pc.z < cfg.min_depth_m || pc.z > cfg.max_depth_m {
                return None;
            }
            let n = t.rotation * (*n)?;
            let n_dot_p = n.dot(&pc.coords);
            if n_dot_p.abs() < 0.2 * pc.coords.norm() {
                return None;
            }
            let uv = proj.project(&pc.coords)?;
            proj.inside(&uv, cfg.patch_radius as f64 + 1.0).then_some((uv.x, uv.y, pc.z, n_dot_p, n.z))
        })
        .collect();
    let stride = in_view.len().div_ceil(cfg.max_points).max(1);
    let tried: Vec<(f64, f64, f64, f64, f64)> = in_view.into_iter().step_by(stride).collect();
    let n = tried.len();
    let obs = match &frame.source {
        DepthSource::Stereo { left, right, baseline_m } => {
            // The disparity's magnitude; its direction is the other camera's side.
            let fb = c.fx * baseline_m.abs();
            let dir = if *baseline_m > 0.0 { 1 } else { -1 };
            tried
                .par_iter()
                .filter_map(|&(u, v, z, n_dot_p, n_z)| {
                    let (ui, vi) = (u.round() as usize, v.round() as usize);
                    let (d, _) = disparity_at(left, right, ui, vi, fb / z, dir, cfg)?;
                    Some(Obs { z, measured: d, sigma: cfg.disparity_sigma_px, fb: Some(fb), n_dot_p, n_z })
                })
                .collect()
        }
        DepthSource::Image { width, height, depth_m, sigma_m_at_1m } => tried
            .iter()
            .filter_map(|&(u, v, z, n_dot_p, n_z)| {
                let (ui, vi) = (u.round() as usize, v.round() as usize);
                if ui >= *width || vi >= *height {
                    return None;
                }
                let m = f64::from(depth_m[vi * width + ui]);
                (m.is_finite() && m > 0.0).then_some(Obs {
                    z,
                    measured: m,
                    sigma: sigma_m_at_1m * m * m + 1e-3,
                    fb: None,
                    n_dot_p,
                    n_z,
                })
            })
            .collect(),
    };
    (obs, n)
}

/// The pair's constant disparity offset at `e`: the median of the stereo residuals (a rectified pair's residual
/// misalignment — on KITTI 0.7 px, the same at 10 m as at 30 m — shifts every disparity alike, where an
/// optical-axis offset shifts them by `f·b·e/Z²`: the near points tell the two apart). 0 without stereo.
fn disparity_offset(obs: &[Obs], e: f64) -> f64 {
    let mut r: Vec<f64> =
        obs.iter().filter(|o| o.fb.is_some()).map(|o| o.measured - o.model(e)).filter(|v| v.is_finite()).collect();
    if r.is_empty() {
        return 0.0;
    }
    let mid = r.len() / 2;
    *r.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// The summed Cauchy loss at `e` with the residuals' scale widened `k` times, the disparity offset profiled out.
fn cost(obs: &[Obs], e: f64, k: f64) -> f64 {
    let c = disparity_offset(obs, e);
    obs.iter().map(|o| cauchy(o.residual(e, c) / k)).sum()
}

/// The robust 1-D minimiser of [`cost`] over `±max`, graduated: the loss's scale starts 8× wide and halves to
/// its own, each stage a coarse-to-fine grid about the last stage's best. At its own scale alone a guess 20 cm
/// off along the axis leaves the near points — the only ones whose disparity it moves by pixels — as outliers of
/// a loss the far majority satisfies with the constant offset, and the estimate stays at 0.
fn fit(obs: &[Obs], max: f64) -> f64 {
    let mut centre = 0.0;
    for (stage, k) in [8.0, 4.0, 2.0, 1.0].into_iter().enumerate() {
        let mut reach = max / f64::from(1u32 << stage);
        let mut step = reach / 25.0;
        let mut best = (centre, cost(obs, centre, k));
        for _ in 0..3 {
            let n = (reach / step).round() as i64;
            let cand: Vec<(f64, f64)> = (-n..=n)
                .into_par_iter()
                .map(|i| (centre + i as f64 * step).clamp(-max, max))
                .map(|e| (e, cost(obs, e, k)))
                .collect();
            for (e, c) in cand {
                if c < best.1 {
                    best = (e, c);
                }
            }
            centre = best.0;
            reach = 2.0 * step;
            step /= 10.0;
        }
    }
    centre
}

/// The optical-axis offset of extrinsic `t` (camera ← LiDAR) that the frames' camera depth measures.
pub fn optical_axis_offset(
    frames: &[DepthFrame],
    proj: &Projector,
    t: &Isometry3<f64>,
    cfg: &DepthConfig,
) -> Result<AxisOffset, CalibError> {
    let mut all = Vec::new();
    let mut per_frame = Vec::with_capacity(frames.len());
    let mut tried = 0;
    for f in frames {
        match &f.source {
            DepthSource::Stereo { left, right, baseline_m }
                if left.width != right.width
                    || left.height != right.height
                    || !(baseline_m.is_finite() && *baseline_m != 0.0) =>
            {
                return Err(CalibError::Input {
                    reason: format!(
                        "stereo depth: the right image is {}×{} against the left's {}×{}, baseline {baseline_m} m \
                         (want equal sizes and a baseline other than 0)",
                        right.width, right.height, left.width, left.height
                    ),
                });
            }
            DepthSource::Image { width, height, depth_m, sigma_m_at_1m }
                if depth_m.len() != width * height || !(sigma_m_at_1m.is_finite() && *sigma_m_at_1m >= 0.0) =>
            {
                return Err(CalibError::Input {
                    reason: format!(
                        "depth image: {} values for {width}×{height}, σ at 1 m {sigma_m_at_1m} (want one value a \
                         pixel and σ ≥ 0)",
                        depth_m.len()
                    ),
                });
            }
            _ => {}
        }
        let (obs, n) = observations(f, proj, t, cfg);
        tried += n;
        per_frame.push(if obs.len() >= cfg.min_matches { fit(&obs, cfg.max_offset_m) } else { f64::NAN });
        if obs.len() >= cfg.min_matches {
            all.extend(obs);
        }
    }
    if all.is_empty() {
        return Err(CalibError::NoOverlap {
            reason: format!(
                "the camera's depth: no frame has {} textured matches of its LiDAR points ({tried} tried)",
                cfg.min_matches
            ),
        });
    }
    let e = fit(&all, cfg.max_offset_m);
    let c = disparity_offset(&all, e);
    // The profile loss's curvature (≈ a χ² near its minimum, so σ² = 2 / J''), over ±5 mm.
    let h = 0.005;
    let curv = (cost(&all, e + h, 1.0) - 2.0 * cost(&all, e, 1.0) + cost(&all, e - h, 1.0)) / (h * h);
    let formal = if curv > 0.0 { (2.0 / curv).sqrt() } else { f64::INFINITY };
    let (mut ss, mut inl) = (0.0, 0usize);
    for o in &all {
        let r = o.residual(e, c);
        if r.abs() <= 3.0 {
            ss += (r * o.sigma).powi(2);
            inl += 1;
        }
    }
    let good: Vec<f64> = per_frame.iter().copied().filter(|v| v.is_finite()).collect();
    let spread = if good.len() >= 2 {
        let m = good.iter().sum::<f64>() / good.len() as f64;
        (good.iter().map(|v| (v - m).powi(2)).sum::<f64>() / (good.len() - 1) as f64).sqrt()
            / (good.len() as f64).sqrt()
    } else {
        f64::INFINITY
    };
    // One frame alone cannot show its shared error: its σ is the formal one, never below 1 cm.
    let sigma = if good.len() >= 2 { formal.max(spread) } else { formal.max(0.01) };
    Ok(AxisOffset {
        offset_m: e,
        sigma_m: sigma,
        per_frame_m: per_frame,
        matches: all.len(),
        tried,
        rms_residual: if inl > 0 { (ss / inl as f64).sqrt() } else { f64::NAN },
        disparity_offset_px: c,
        mean_loss: cost(&all, e, 1.0) / all.len() as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use msgs::CameraIntrinsics;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    /// A textured wall and a nearer textured box seen by a rectified stereo pair, rendered exactly.
    fn scene(fx: f64, baseline: f64) -> (CameraIntrinsics, Gray, Gray, Vec<Point3<f64>>) {
        let (w, h) = (320usize, 160usize);
        let cam = CameraIntrinsics {
            width: w as u32,
            height: h as u32,
            fx,
            fy: fx,
            cx: 160.0,
            cy: 80.0,
            distortion: [0.0; 5],
        };
        // Depth of the scene at a left-camera ray (x/z, y/z): a box at 4 m in the middle, a wall at 9 m.
        let depth = |a: f64, b: f64| if a.abs() < 0.25 && b.abs() < 0.2 { 4.0 } else { 9.0 };
        // Texture on the surfaces by world position (so both eyes see the same paint).
        let paint = |x: f64, y: f64, z: f64| {
            let s = (x * 13.0).sin() * (y * 11.0).cos() + (x * 31.0 + y * 17.0 + z).sin() * 0.5;
            (128.0 + 80.0 * s).clamp(0.0, 255.0) as u8
        };
        let render = |shift: f64| {
            let mut data = vec![0u8; w * h];
            for v in 0..h {
                for u in 0..w {
                    // Ray in this camera; the point where it meets the scene, by fixed-point on the depth.
                    let (a, b) = ((u as f64 - cam.cx) / fx, (v as f64 - cam.cy) / fx);
                    let mut z = 9.0;
                    for _ in 0..3 {
                        let x = a * z + shift;
                        z = depth(x / z, b);
                    }
                    data[v * w + u] = paint(a * z + shift, b * z, z);
                }
            }
            Gray { width: w, height: h, data }
        };
        let left = render(0.0);
        let right = render(baseline);
        let mut pts = Vec::new();
        for v in (10..h - 10).step_by(3) {
            for u in (20..w - 20).step_by(3) {
                let (a, b) = ((u as f64 - cam.cx) / fx, (v as f64 - cam.cy) / fx);
                let z = depth(a, b);
                pts.push(Point3::new(a * z, b * z, z));
            }
        }
        (cam, left, right, pts)
    }

    #[test]
    fn stereo_depth_finds_the_optical_axis_offset_and_its_sign() {
        let (cam, left, right, pts) = scene(400.0, 0.5);
        let proj = Projector::new(&cam);
        let cfg = DepthConfig { min_matches: 50, ..DepthConfig::default() };
        let frame = DepthFrame::new(pts, DepthSource::Stereo { left, right, baseline_m: 0.5 });
        // The LiDAR frame is the camera frame here; an extrinsic 15 cm too far forward, a little turned.
        for ez in [0.15, -0.1, 0.0] {
            let t = Isometry3::from_parts(
                Translation3::new(0.01, -0.02, ez),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.002, 0.0)),
            );
            let off = optical_axis_offset(std::slice::from_ref(&frame), &proj, &t, &cfg).unwrap();
            assert!(off.matches > 300, "{} matches", off.matches);
            assert!((off.offset_m - ez).abs() < 0.02, "offset {:.3} m for {ez} m (σ {:.3})", off.offset_m, off.sigma_m);
            assert!(off.sigma_m < 0.02 && off.sigma_m >= 0.01, "σ {}", off.sigma_m);
            assert!(off.disparity_offset_px.abs() < 0.2, "{} px", off.disparity_offset_px);
        }
    }

    #[test]
    fn a_pair_whose_disparities_are_all_shifted_is_not_read_as_an_axis_offset() {
        // The right image one pixel to the left (every disparity +1 px, as an imperfectly rectified pair): read as
        // an optical-axis offset it would be 30 cm at 9 m; profiled out as the pair's constant it is 1 px.
        let (cam, left, right, pts) = scene(400.0, 0.5);
        let mut shifted = right.clone();
        for v in 0..right.height {
            for u in 0..right.width - 1 {
                shifted.data[v * right.width + u] = right.data[v * right.width + u + 1];
            }
        }
        let cfg = DepthConfig { min_matches: 50, ..DepthConfig::default() };
        let frame = DepthFrame::new(pts, DepthSource::Stereo { left, right: shifted, baseline_m: 0.5 });
        let t = Isometry3::translation(0.0, 0.0, 0.06);
        let off = optical_axis_offset(std::slice::from_ref(&frame), &Projector::new(&cam), &t, &cfg).unwrap();
        assert!((off.offset_m - 0.06).abs() < 0.02, "offset {:.3} m", off.offset_m);
        assert!((off.disparity_offset_px - 1.0).abs() < 0.2, "{} px", off.disparity_offset_px);
    }

    #[test]
    fn the_right_camera_of_a_pair_is_measured_against_the_left_one() {
        // Calibrating the right camera: the other one sits 0.5 m to its left (baseline −0.5 m), the disparities
        // run the other way along the row.
        let (cam, left, right, pts) = scene(400.0, 0.5);
        let in_right: Vec<Point3<f64>> = pts.iter().map(|p| Point3::new(p.x - 0.5, p.y, p.z)).collect();
        let cfg = DepthConfig { min_matches: 50, ..DepthConfig::default() };
        let frame = DepthFrame::new(in_right, DepthSource::Stereo { left: right, right: left, baseline_m: -0.5 });
        for ez in [0.1, -0.05] {
            let t = Isometry3::translation(0.0, 0.0, ez);
            let off = optical_axis_offset(std::slice::from_ref(&frame), &Projector::new(&cam), &t, &cfg).unwrap();
            assert!((off.offset_m - ez).abs() < 0.02, "offset {:.3} m for {ez} m", off.offset_m);
            assert!(off.disparity_offset_px.abs() < 0.2, "{} px", off.disparity_offset_px);
        }
    }

    #[test]
    fn an_untextured_pair_gives_no_estimate_rather_than_a_guess() {
        let (cam, left, _, pts) = scene(400.0, 0.5);
        let flat = Gray { width: left.width, height: left.height, data: vec![120; left.data.len()] };
        let frame = DepthFrame::new(pts, DepthSource::Stereo { left: flat.clone(), right: flat, baseline_m: 0.5 });
        let e = optical_axis_offset(&[frame], &Projector::new(&cam), &Isometry3::identity(), &DepthConfig::default());
        assert!(matches!(e, Err(CalibError::NoOverlap { .. })), "{e:?}");
    }

    #[test]
    fn a_depth_image_of_the_wrong_size_is_refused_by_what_is_wrong() {
        let (cam, _, _, pts) = scene(400.0, 0.5);
        let frame = DepthFrame::new(
            pts,
            DepthSource::Image { width: 320, height: 160, depth_m: vec![1.0; 100], sigma_m_at_1m: 0.002 },
        );
        let e = optical_axis_offset(&[frame], &Projector::new(&cam), &Isometry3::identity(), &DepthConfig::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("100 values for 320×160"), "{e}");
    }

    #[test]
    fn a_registered_depth_image_gives_the_offset_through_occluded_points() {
        let (cam, _, _, pts) = scene(400.0, 0.5);
        let (w, h) = (cam.width as usize, cam.height as usize);
        let mut depth = vec![0f32; w * h];
        for v in 0..h {
            for u in 0..w {
                let (a, b) = ((u as f64 - cam.cx) / 400.0, (v as f64 - cam.cy) / 400.0);
                depth[v * w + u] = if a.abs() < 0.25 && b.abs() < 0.2 { 4.0 } else { 9.0 };
            }
        }
        // A fifth of the LiDAR's points lie behind something the camera sees (parallax): depth 3 m nearer.
        let mut pts = pts;
        for p in pts.iter_mut().step_by(5) {
            *p = Point3::new(p.x, p.y, p.z) * 1.0;
            p.z += 3.0;
        }
        let frame =
            DepthFrame::new(pts, DepthSource::Image { width: w, height: h, depth_m: depth, sigma_m_at_1m: 0.002 });
        let t = Isometry3::translation(0.0, 0.0, -0.08);
        let cfg = DepthConfig { min_matches: 50, ..DepthConfig::default() };
        let off = optical_axis_offset(&[frame], &Projector::new(&cam), &t, &cfg).unwrap();
        assert!((off.offset_m + 0.08).abs() < 0.005, "offset {:.4} m", off.offset_m);
    }
}
