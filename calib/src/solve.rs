//! Matching LiDAR edges to image edges and solving for `T_camera_lidar` (the humanoid paper §2.4).
//!
//! Each LiDAR edge point is projected with the current estimate through the camera's plumb_bob model; its k nearest
//! image edge points (a kd-tree over the sub-pixel edges) give a centroid q̄ and a line normal n (the smallest
//! eigenvector of their scatter, Eq. 5); the residual is nᵀ(π(T p) − q̄) (Eq. 6). A match needs all k neighbours
//! inside the current gate, the neighbours to look like a line, and the projected LiDAR edge direction to agree with
//! the image edge; points the camera cannot see (behind nearer LiDAR points, a z-buffer) are left out.
//! Levenberg–Marquardt on SE(3) (left perturbation in the camera frame, Huber loss) runs on fixed matches, then the
//! matches are redone, through coarse-to-fine gates. Large initial errors fall into false basins (a rotation traded
//! for a translation: 3°/10 cm explain a few depths well), so a coarse pose search first scores a grid of rotations
//! and cross-axis translations around the guess on the image's blurred edge-distance map, and the guess plus the best
//! distinct cells are each refined (multi-start). The global check: the winner is the start with the most inliers
//! at the last gate, and the result is `converged` only when at least `min_agreeing` starts end there. The
//! covariance is σ² H⁻¹ at the end.

use std::num::NonZero;
use std::time::Instant;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use msgs::CameraIntrinsics;
use nalgebra::{
    Isometry3, Matrix2, Matrix2x3, Matrix6, Point3, SymmetricEigen, UnitQuaternion, Vector2, Vector3, Vector6,
};
use rayon::prelude::*;

use crate::CalibError;
use crate::cloud::Cloud;
use crate::config::{CalibConfig, SolverConfig};
use crate::depth::DepthFrame;
use crate::edges2d::{ImageEdges, detect_image_edges};
use crate::features::{EdgeKind, EdgePoint, LidarFeatures, extract_features};
use crate::io::Gray;

/// A calibration's outcome.
#[derive(Debug, Clone)]
pub struct CalibResult {
    pub t_camera_lidar: Isometry3<f64>,
    pub converged: bool,
    /// RMS of the point-to-line residuals of the final matches (the inliers of the last gate, `thresholds_px`'s
    /// last value, 0.7 px by default), pixels.
    pub rmse_px: f64,
    pub matched_points: usize,
    pub matched_geometric: usize,
    pub matched_intensity: usize,
    pub lidar_edges: usize,
    pub geometric_edges: usize,
    pub intensity_edges: usize,
    pub image_edges: usize,
    /// Covariance of the left perturbation `[δθ (rad); δt (m)]` in the camera frame, σ² H⁻¹.
    pub covariance: Matrix6<f64>,
    /// Final-gate matches over the LiDAR edge points that project into the image at the result.
    pub inlier_share: f64,
    /// Whether the coarse pose search ran (it feeds the multi-start).
    pub rotation_searched: bool,
    /// Starts refined, and how many of them ended at the result (within `agree_deg`/`agree_m`).
    pub starts: usize,
    pub starts_agreeing: usize,
    /// Whether the refinement from the initial guess alone reached the result (false: the search rescued it).
    pub init_basin: bool,
    /// Every start's end: the estimate, its final-gate matches and RMSE (the dense mode: the matches at the result
    /// and the start's final score), the initial guess's first.
    pub start_outcomes: Vec<(Isometry3<f64>, usize, f64)>,
    /// Matching rounds of the chosen start (grid moves in the dense mode).
    pub iterations: usize,
    pub seconds: f64,
    /// "edges": point-to-line matching (Eq. 5–6, LM); "dense": the correspondence-free score of [`crate::dense`]
    /// (one spinning-LiDAR frame). In the dense mode `rmse_px` and the matches are the point-to-line statistics
    /// of the ring edges at the result, for comparison (they were not optimised), and the covariance is NaN.
    pub method: &'static str,
    /// Whether the translation was estimated (false: kept from the initial guess, rotated with the camera).
    pub translation_estimated: bool,
    /// Scan/image pairs the result is from.
    pub frames: usize,
    /// The dense mode with several frames: the translation's 1σ per camera axis (x right, y down, z forward),
    /// metres, from the leave-one-frame-out spread (NaN with fewer than 3 frames), and which axes the data fixes
    /// (an unobservable axis keeps the guess's value).
    pub translation_sigma_m: [f64; 3],
    pub translation_observable: [bool; 3],
    /// The dense mode with several frames: how much the score falls over ±`translation_probe_m` along each camera
    /// axis with the rotation re-optimised, as a share of its value (NaN where not measured).
    pub translation_fall: [f64; 3],
    /// The basin test's checks, each passed or not, with what it measured; `converged` is all of them.
    pub checks: Vec<Check>,
    /// With the camera's depth (a stereo pair, a depth image): the optical-axis offset it measured in each round
    /// (first at the edges' own result, then after each search with the axis held). Empty without depth.
    pub depth: Vec<crate::depth::AxisOffset>,
}

/// One check of the basin test (see [`crate::config::DenseConfig`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Check {
    pub name: &'static str,
    pub passed: bool,
    pub detail: String,
}

impl CalibResult {
    /// The checks that failed, as one sentence (empty when all passed).
    pub fn failed_checks(&self) -> String {
        self.checks
            .iter()
            .filter(|c| !c.passed)
            .map(|c| format!("{}: {}", c.name, c.detail))
            .collect::<Vec<_>>()
            .join("; ")
    }
}

impl CalibResult {
    /// 1σ of the rotation (deg, about camera x, y, z) and translation (m).
    pub fn sigmas(&self) -> ([f64; 3], [f64; 3]) {
        // NaN (no covariance, the dense mode) stays NaN rather than reading as a perfect 0.
        let s = |i: usize| {
            let v = self.covariance[(i, i)];
            if v.is_nan() { f64::NAN } else { v.max(0.0).sqrt() }
        };
        ([s(0).to_degrees(), s(1).to_degrees(), s(2).to_degrees()], [s(3), s(4), s(5)])
    }
}

/// Projection of a camera-frame point with the Jacobian `∂(u, v)/∂p_c`, within the radius where the distortion
/// polynomial is still monotonic (beyond it a far-off point could fold back into the image).
#[derive(Debug, Clone)]
pub struct Projector {
    pub c: CameraIntrinsics,
    max_r2: f64,
}

impl Projector {
    pub fn new(c: &CameraIntrinsics) -> Projector {
        // The undistorted radius of the image corners, with a margin; capped where the radial factor turns.
        let corners = [(0.0, 0.0), (c.width as f64, 0.0), (0.0, c.height as f64), (c.width as f64, c.height as f64)];
        let mut r2 = 0f64;
        for (u, v) in corners {
            let xy = c
                .undistort(Vector2::new((u - c.cx) / c.fx, (v - c.cy) / c.fy))
                .unwrap_or(Vector2::new((u - c.cx) / c.fx, (v - c.cy) / c.fy));
            r2 = r2.max(xy.norm_squared());
        }
        let mut max_r2 = r2 * 1.2;
        // d(r·radial)/dr > 0 up to max_r2.
        let [k1, k2, _, _, k3] = c.distortion;
        let mut s = 0.0;
        while s < max_r2 {
            if 1.0 + 3.0 * k1 * s + 5.0 * k2 * s * s + 7.0 * k3 * s * s * s <= 0.05 {
                max_r2 = s;
                break;
            }
            s += max_r2 / 200.0;
        }
        Projector { c: *c, max_r2 }
    }

    pub fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p.z < 0.05 {
            return None;
        }
        let xy = Vector2::new(p.x / p.z, p.y / p.z);
        if xy.norm_squared() > self.max_r2 {
            return None;
        }
        let d = self.c.distort(xy);
        Some(Vector2::new(self.c.fx * d.x + self.c.cx, self.c.fy * d.y + self.c.cy))
    }

    pub fn project_jac(&self, p: &Vector3<f64>) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        if p.z < 0.05 {
            return None;
        }
        let (x, y, iz) = (p.x / p.z, p.y / p.z, 1.0 / p.z);
        let r2 = x * x + y * y;
        if r2 > self.max_r2 {
            return None;
        }
        let [k1, k2, p1, p2, k3] = self.c.distortion;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let dr = k1 + 2.0 * k2 * r2 + 3.0 * k3 * r2 * r2;
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        let dxx = radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x;
        let dxy = 2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y;
        let dyy = radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x;
        let dd = Matrix2::new(self.c.fx * dxx, self.c.fx * dxy, self.c.fy * dxy, self.c.fy * dyy);
        let dn = Matrix2x3::new(iz, 0.0, -x * iz, 0.0, iz, -y * iz);
        Some((Vector2::new(self.c.fx * xd + self.c.cx, self.c.fy * yd + self.c.cy), dd * dn))
    }

    pub fn inside(&self, uv: &Vector2<f64>, margin: f64) -> bool {
        uv.x >= margin
            && uv.y >= margin
            && uv.x <= self.c.width as f64 - 1.0 - margin
            && uv.y <= self.c.height as f64 - 1.0 - margin
    }
}

/// The image side of matching: a kd-tree of edge points and their tangents.
pub struct EdgeIndex<'a> {
    pub edges: &'a ImageEdges,
    tree: ImmutableKdTree<f32, 2>,
}

impl<'a> EdgeIndex<'a> {
    pub fn new(edges: &'a ImageEdges) -> EdgeIndex<'a> {
        let tree = ImmutableKdTree::new_from_slice(&edges.map.points).expect("finite edge points");
        EdgeIndex { edges, tree }
    }
}

/// One point-to-line correspondence: the LiDAR point (in the frame the solve moves) and the image line.
#[derive(Debug, Clone, Copy)]
pub struct Match {
    pub p: Point3<f64>,
    pub n: Vector2<f64>,
    pub q: Vector2<f64>,
    pub kind: EdgeKind,
}

/// A z-buffer of the cloud seen by the camera, for the visibility test.
struct ZBuffer {
    cell: f64,
    w: usize,
    h: usize,
    depth: Vec<f32>,
}

impl ZBuffer {
    fn new(occluders: &[Point3<f32>], t: &Isometry3<f64>, proj: &Projector, cell: f64) -> ZBuffer {
        let w = (proj.c.width as f64 / cell).ceil() as usize + 1;
        let h = (proj.c.height as f64 / cell).ceil() as usize + 1;
        let mut depth = vec![f32::INFINITY; w * h];
        for p in occluders {
            let pc = t * p.cast::<f64>();
            if let Some(uv) = proj.project(&pc.coords)
                && proj.inside(&uv, 0.0)
            {
                let i = (uv.y / cell) as usize * w + (uv.x / cell) as usize;
                depth[i] = depth[i].min(pc.z as f32);
            }
        }
        ZBuffer { cell, w, h, depth }
    }

    fn visible(&self, uv: &Vector2<f64>, z: f64) -> bool {
        let (x, y) = ((uv.x / self.cell) as usize, (uv.y / self.cell) as usize);
        if x >= self.w || y >= self.h {
            return true;
        }
        let zmin = f64::from(self.depth[y * self.w + x]);
        z <= zmin + 0.15 + 0.05 * z
    }
}

/// Finds matches for `points` (already in the frame `t` maps into the camera) within `gate` pixels.
pub fn find_matches(
    points: &[EdgePoint],
    t: &Isometry3<f64>,
    proj: &Projector,
    index: &EdgeIndex,
    cfg: &SolverConfig,
    gate: f64,
    zbuf: Option<&[Point3<f32>]>,
) -> Vec<Match> {
    let zb = zbuf.map(|o| ZBuffer::new(o, t, proj, cfg.occlusion_cell_px));
    let k = NonZero::new(cfg.k_neighbors).unwrap_or(NonZero::<usize>::MIN);
    // The k neighbours run along the edge (pixel-spaced): they may lie up to k/2 px beyond the gate, which itself
    // bounds the point-to-line distance.
    let reach = gate + 0.5 * cfg.k_neighbors as f64;
    let reach2 = (reach * reach) as f32;
    let cos_dir = cfg.max_direction_deg.to_radians().cos();
    points
        .par_iter()
        .filter_map(|e| {
            let pc = t * e.p;
            let (uv, j) = proj.project_jac(&pc.coords)?;
            if !proj.inside(&uv, 1.0) {
                return None;
            }
            if let Some(zb) = &zb
                && !zb.visible(&uv, pc.z)
            {
                return None;
            }
            let nn = index.tree.query(&[uv.x as f32, uv.y as f32]).nearest_n::<SquaredEuclidean<f32>>(k).execute();
            if nn.len() < k.get() || nn.iter().any(|r| r.distance > reach2) {
                return None;
            }
            let pts = &index.edges.map.points;
            let mut c = Vector2::zeros();
            for r in &nn {
                let q = pts[r.item as usize];
                c += Vector2::new(f64::from(q[0]), f64::from(q[1]));
            }
            c /= nn.len() as f64;
            let mut s = Matrix2::zeros();
            for r in &nn {
                let q = pts[r.item as usize];
                let d = Vector2::new(f64::from(q[0]), f64::from(q[1])) - c;
                s += d * d.transpose();
            }
            s /= nn.len() as f64;
            let eig = SymmetricEigen::new(s);
            let (i0, i1) = if eig.eigenvalues[0] <= eig.eigenvalues[1] { (0, 1) } else { (1, 0) };
            let (l0, l1) = (eig.eigenvalues[i0], eig.eigenvalues[i1]);
            if l1 < 1e-6 || l0 / l1 > cfg.max_line_ratio {
                return None;
            }
            let n = eig.eigenvectors.column(i0).into_owned();
            // The LiDAR edge's image direction must run along the image line.
            let d2 = j * (t.rotation * e.dir);
            if d2.norm() < 1e-9 {
                return None;
            }
            let tangent = Vector2::new(-n.y, n.x);
            if (d2.normalize().dot(&tangent)).abs() < cos_dir {
                return None;
            }
            if n.dot(&(uv - c)).abs() > gate {
                return None;
            }
            Some(Match { p: e.p, n, q: c, kind: e.kind })
        })
        .collect()
}

fn huber(r: f64, delta: f64) -> (f64, f64) {
    let a = r.abs();
    if a <= delta { (0.5 * r * r, 1.0) } else { (delta * (a - 0.5 * delta), delta / a) }
}

/// Residuals' normal equations at `t`: (H, g, cost, Σ w r², Σ r², n).
fn normal_equations(
    m: &[Match],
    t: &Isometry3<f64>,
    proj: &Projector,
    delta: f64,
) -> (Matrix6<f64>, Vector6<f64>, f64, f64, f64, usize) {
    m.par_iter()
        .fold(
            || (Matrix6::zeros(), Vector6::zeros(), 0.0, 0.0, 0.0, 0usize),
            |mut acc, mm| {
                let pc = t * mm.p;
                if let Some((uv, jp)) = proj.project_jac(&pc.coords) {
                    let r = mm.n.dot(&(uv - mm.q));
                    let nj = mm.n.transpose() * jp; // 1×3
                    let c = pc.coords;
                    // ∂p_c/∂δθ = −[p_c]×, ∂p_c/∂δt = I.
                    let jr =
                        Vector3::new(nj[1] * -c.z + nj[2] * c.y, nj[0] * c.z - nj[2] * c.x, -nj[0] * c.y + nj[1] * c.x);
                    let jrow = Vector6::new(jr.x, jr.y, jr.z, nj[0], nj[1], nj[2]);
                    let (rho, w) = huber(r, delta);
                    acc.0 += jrow * jrow.transpose() * w;
                    acc.1 += jrow * (w * r);
                    acc.2 += rho;
                    acc.3 += w * r * r;
                    acc.4 += r * r;
                    acc.5 += 1;
                } else {
                    acc.2 += 0.5 * delta * delta * 100.0;
                }
                acc
            },
        )
        .reduce(
            || (Matrix6::zeros(), Vector6::zeros(), 0.0, 0.0, 0.0, 0usize),
            |a, b| (a.0 + b.0, a.1 + b.1, a.2 + b.2, a.3 + b.3, a.4 + b.4, a.5 + b.5),
        )
}

/// Left perturbation `[δθ; δt]` applied to `t`.
pub fn apply_left(delta: &Vector6<f64>, t: &Isometry3<f64>) -> Isometry3<f64> {
    let dr = UnitQuaternion::from_scaled_axis(Vector3::new(delta[0], delta[1], delta[2]));
    let dt = Vector3::new(delta[3], delta[4], delta[5]);
    Isometry3::from_parts((dr * t.translation.vector + dt).into(), dr * t.rotation)
}

/// Levenberg–Marquardt on fixed matches; returns the new estimate and whether the last step was tiny.
pub fn levenberg_marquardt(
    m: &[Match],
    t0: &Isometry3<f64>,
    proj: &Projector,
    cfg: &SolverConfig,
) -> (Isometry3<f64>, bool) {
    let mut t = *t0;
    let mut lambda = 1e-4;
    let (mut h, mut g, mut cost, ..) = normal_equations(m, &t, proj, cfg.huber_px);
    let mut small = false;
    for _ in 0..cfg.lm_iterations {
        let mut a = h;
        for i in 0..6 {
            a[(i, i)] += lambda * h[(i, i)].max(1e-9);
        }
        let Some(step) = a.cholesky().map(|c| c.solve(&-g)) else {
            lambda *= 10.0;
            continue;
        };
        let cand = apply_left(&step, &t);
        let (h2, g2, c2, ..) = normal_equations(m, &cand, proj, cfg.huber_px);
        if c2 < cost {
            t = cand;
            (h, g, cost) = (h2, g2, c2);
            lambda = (lambda * 0.3).max(1e-9);
            let tiny = step.fixed_rows::<3>(0).norm() < 1e-7 && step.fixed_rows::<3>(3).norm() < 1e-6;
            if tiny {
                small = true;
                break;
            }
        } else {
            lambda *= 10.0;
            if lambda > 1e6 {
                small = true;
                break;
            }
        }
    }
    (t, small)
}

/// The distance-transform score map of the image edges: `exp(−d²/2s²)` per pixel, `d` the distance to the nearest
/// edge pixel (a blurred edge image; the blur `s` sets how far the score reaches).
pub(crate) fn score_map(edges: &ImageEdges, s: f64) -> Vec<f32> {
    let k = -1.0 / (2.0 * s * s) as f32;
    edges.distance.iter().map(|d| (d * d * k).exp()).collect()
}

/// Alignment of an estimate: the sum of the score map under the projected points.
pub(crate) fn alignment_score(
    points: &[EdgePoint],
    t: &Isometry3<f64>,
    proj: &Projector,
    map: &[f32],
    w: usize,
) -> f64 {
    points
        .iter()
        .map(|e| {
            let pc = t * e.p;
            match proj.project(&pc.coords) {
                Some(uv) if proj.inside(&uv, 0.0) => f64::from(map[uv.y.round() as usize * w + uv.x.round() as usize]),
                _ => 0.0,
            }
        })
        .sum()
}

/// A rotation about the camera centre (left perturbation by `w`, radians) followed by a camera-frame shift `dt`.
fn perturbed(t: &Isometry3<f64>, w: &Vector3<f64>, dt: &Vector3<f64>) -> Isometry3<f64> {
    let dr = UnitQuaternion::from_scaled_axis(*w);
    Isometry3::from_parts((dr * t.translation.vector + dt).into(), dr * t.rotation)
}

/// The coarse pose search: a grid over rotations (about the camera centre) and camera-frame translations around
/// `t0`, scored by [`alignment_score`] with a blur as wide as the grid step in pixels (coarse-to-fine: the refinement
/// gates take over from there). Returns the initial score and the `keep` best cells that are at least two grid steps
/// apart from each other (the distinct basins the multi-start refines), best first.
fn pose_search(
    points: &[EdgePoint],
    t0: &Isometry3<f64>,
    proj: &Projector,
    edges: &ImageEdges,
    half_deg: f64,
    half_m: f64,
    keep: usize,
) -> (f64, Vec<(Isometry3<f64>, f64)>) {
    let stride = (points.len() / 500).max(1);
    let sample: Vec<EdgePoint> = points.iter().step_by(stride).copied().collect();
    let (nr, nt) = (4i32, 2i32);
    let (rstep, tstep) = ((half_deg / nr as f64).to_radians(), half_m / nt as f64);
    // The blur: the pixel shift of one rotation step, so that neighbouring cells see each other's basin.
    let s_px = (proj.c.fx * rstep).clamp(2.0, 12.0);
    let map = score_map(edges, s_px);
    let width = edges.map.width;
    let initial = alignment_score(&sample, t0, proj, &map, width);
    let rots: Vec<[i32; 3]> =
        (-nr..=nr).flat_map(|a| (-nr..=nr).flat_map(move |b| (-nr..=nr).map(move |c| [a, b, c]))).collect();
    // Translations across the optical axis only: along it a shift barely moves the projection (it changes the
    // scale by δz/z), and the refinement takes it from there.
    let trans: Vec<[i32; 3]> = (-nt..=nt).flat_map(|a| (-nt..=nt).map(move |b| [a, b, 0])).collect();
    let mut scored: Vec<([i32; 6], f64)> = rots
        .par_iter()
        .flat_map_iter(|r| {
            let (sample, map) = (&sample, &map);
            trans.iter().map(move |tr| {
                let w = Vector3::new(r[0] as f64, r[1] as f64, r[2] as f64) * rstep;
                let dt = Vector3::new(tr[0] as f64, tr[1] as f64, tr[2] as f64) * tstep;
                let t = perturbed(t0, &w, &dt);
                ([r[0], r[1], r[2], tr[0], tr[1], tr[2]], alignment_score(sample, &t, proj, map, width))
            })
        })
        .collect();
    scored.sort_by(|a, b| b.1.total_cmp(&a.1));
    let mut picked: Vec<([i32; 6], f64)> = Vec::new();
    for (cell, score) in scored {
        if picked.len() >= keep {
            break;
        }
        if picked.iter().all(|(c, _)| (0..6).map(|i| (c[i] - cell[i]).abs()).max().unwrap_or(0) >= 2) {
            picked.push((cell, score));
        }
    }
    let out = picked
        .into_iter()
        .map(|(c, score)| {
            let w = Vector3::new(c[0] as f64, c[1] as f64, c[2] as f64) * rstep;
            let dt = Vector3::new(c[3] as f64, c[4] as f64, c[5] as f64) * tstep;
            (perturbed(t0, &w, &dt), score)
        })
        .collect();
    (initial, out)
}

/// Covariance σ² H⁻¹ and the residual statistics of matches at `t`.
pub fn statistics(m: &[Match], t: &Isometry3<f64>, proj: &Projector, cfg: &SolverConfig) -> (Matrix6<f64>, f64) {
    let (h, _, _, wr2, r2, n) = normal_equations(m, t, proj, cfg.huber_px);
    let rmse = if n > 0 { (r2 / n as f64).sqrt() } else { f64::NAN };
    let sigma2 = if n > 6 { wr2 / (n - 6) as f64 } else { f64::NAN };
    let cov = h.try_inverse().map(|hi| hi * sigma2).unwrap_or_else(|| Matrix6::from_element(f64::NAN));
    (cov, rmse)
}

/// Calibrates from a cloud and an image: features, image edges, then [`calibrate_with_features`].
pub fn calibrate(
    cloud: &Cloud,
    gray: &Gray,
    intrinsics: &CameraIntrinsics,
    init: &Isometry3<f64>,
    cfg: &CalibConfig,
    with_intensity: bool,
    progress: &(dyn Fn(&str, f64) + Sync),
) -> Result<CalibResult, CalibError> {
    let start = Instant::now();
    if gray.width != intrinsics.width as usize || gray.height != intrinsics.height as usize {
        return Err(CalibError::Input {
            reason: format!(
                "the image is {}×{} but the camera model says {}×{}",
                gray.width, gray.height, intrinsics.width, intrinsics.height
            ),
        });
    }
    progress("image edges", 0.0);
    let edges = detect_image_edges(gray, &cfg.image)?;
    progress("LiDAR edges", 0.1);
    let features = extract_features(cloud, cfg, with_intensity)?;
    let mut r = calibrate_with_features(&features, &edges, intrinsics, init, cfg, progress)?;
    r.seconds = start.elapsed().as_secs_f64();
    Ok(r)
}

/// Matching and solving on extracted features.
pub fn calibrate_with_features(
    features: &LidarFeatures,
    edges: &ImageEdges,
    intrinsics: &CameraIntrinsics,
    init: &Isometry3<f64>,
    cfg: &CalibConfig,
    progress: &(dyn Fn(&str, f64) + Sync),
) -> Result<CalibResult, CalibError> {
    let start = Instant::now();
    let s = &cfg.solver;
    let proj = Projector::new(intrinsics);
    let points = &features.edges;
    let in_view =
        points.iter().filter(|e| proj.project(&(init * e.p).coords).is_some_and(|uv| proj.inside(&uv, 0.0))).count();
    if in_view < s.min_matches {
        return Err(CalibError::NoOverlap {
            reason: format!(
                "it puts {in_view} of {} LiDAR edge points into the {}×{} image (need ≥ {}): wrong frame convention \
                 (T_camera_lidar maps LiDAR points into the camera optical frame, z forward) or a wrong file?",
                points.len(),
                intrinsics.width,
                intrinsics.height,
                s.min_matches
            ),
        });
    }
    if cfg.dense.enabled && !features.dense.is_empty() {
        return dense_frames(&[features], &[edges], &proj, init, cfg, None, progress, start);
    }
    let index = EdgeIndex::new(edges);
    let occl = (!features.occluders.is_empty()).then_some(features.occluders.as_slice());
    // Starts: the initial guess, then the best distinct cells of the coarse pose search.
    let mut starts = vec![*init];
    let mut searched = false;
    if s.rotation_search && s.starts > 1 {
        progress("pose search", 0.2);
        let (initial, cells) =
            pose_search(points, init, &proj, edges, s.rotation_search_deg, s.translation_search_m, s.starts - 1);
        tracing::debug!(initial, best = cells.first().map(|c| c.1), "pose search");
        searched = true;
        starts.extend(cells.into_iter().map(|c| c.0));
    }
    let gate = *s.thresholds_px.last().unwrap_or(&2.0);
    let mut refined: Vec<Refined> = Vec::with_capacity(starts.len());
    for (k, start) in starts.iter().enumerate() {
        progress(&format!("refining start {} of {}", k + 1, starts.len()), 0.3 + 0.7 * k as f64 / starts.len() as f64);
        refined.push(refine(points, start, &proj, &index, s, occl));
    }
    // The best start by its inliers at the final gate (the global check: a false basin explains fewer edges), ties
    // by the residual.
    let best_i = (0..refined.len())
        .max_by(|&a, &b| {
            let (ra, rb) = (&refined[a], &refined[b]);
            ra.matches.len().cmp(&rb.matches.len()).then(rb.rmse.total_cmp(&ra.rmse))
        })
        .unwrap_or(0);
    let start_outcomes: Vec<(Isometry3<f64>, usize, f64)> =
        refined.iter().map(|r| (r.t, r.matches.len(), r.rmse)).collect();
    let best = refined.remove(best_i);
    let m = best.matches;
    if m.len() < s.min_matches {
        return Err(CalibError::Solver {
            reason: format!(
                "{} matches at the final {gate} px gate (need ≥ {}) from the best of {} starts: the edges do not agree",
                m.len(),
                s.min_matches,
                starts.len()
            ),
        });
    }
    let t = best.t;
    let agree = |x: &Isometry3<f64>| {
        x.rotation.angle_to(&t.rotation).to_degrees() <= s.agree_deg
            && (x.translation.vector - t.translation.vector).norm() <= s.agree_m
    };
    let agreeing = 1 + refined.iter().filter(|r| r.matches.len() >= s.min_matches && agree(&r.t)).count();
    let from_init_agrees = best_i == 0 || agree(&start_outcomes[0].0);
    let (covariance, rmse) = statistics(&m, &t, &proj, s);
    let in_view =
        points.iter().filter(|e| proj.project(&(t * e.p).coords).is_some_and(|uv| proj.inside(&uv, 1.0))).count();
    let mg = m.iter().filter(|x| x.kind == EdgeKind::Geometric).count();
    let need = s.min_agreeing.min(starts.len());
    progress("done", 1.0);
    Ok(CalibResult {
        t_camera_lidar: t,
        converged: best.converged && rmse.is_finite() && rmse < 0.5 * gate && agreeing >= need,
        rmse_px: rmse,
        matched_points: m.len(),
        matched_geometric: mg,
        matched_intensity: m.len() - mg,
        inlier_share: m.len() as f64 / in_view.max(1) as f64,
        lidar_edges: points.len(),
        geometric_edges: features.geometric,
        intensity_edges: features.intensity,
        image_edges: edges.map.points.len(),
        covariance,
        rotation_searched: searched,
        starts: starts.len(),
        starts_agreeing: agreeing,
        init_basin: from_init_agrees,
        start_outcomes,
        iterations: best.iterations,
        seconds: start.elapsed().as_secs_f64(),
        method: "edges",
        translation_estimated: true,
        frames: 1,
        translation_sigma_m: strans_of(&covariance),
        translation_observable: [true; 3],
        translation_fall: [f64::NAN; 3],
        depth: Vec::new(),
        checks: vec![
            Check {
                name: "residual",
                passed: rmse.is_finite() && rmse < 0.5 * gate,
                detail: format!("RMSE {rmse:.3} px (< {:.2} px)", 0.5 * gate),
            },
            Check {
                name: "starts agree",
                passed: agreeing >= need,
                detail: format!("{agreeing} of {} starts end at the result (need {need})", starts.len()),
            },
            Check { name: "solver", passed: best.converged, detail: "the last LM step was small".into() },
        ],
    })
}

fn strans_of(c: &Matrix6<f64>) -> [f64; 3] {
    [3, 4, 5].map(|i| if c[(i, i)].is_nan() { f64::NAN } else { c[(i, i)].max(0.0).sqrt() })
}

/// Calibrates one extrinsic from several scans of a spinning LiDAR, each with the camera image taken with it (the
/// rig moved between them: KITTI's frames, a walk's keyframes). The dense score is summed over the frames
/// ([`crate::dense::DenseProblem::multi`]): structure that lines up in every frame outvotes what lines up in one
/// by chance, and the frames together fix the translation one frame cannot. Returns the result with every
/// frame's features and image edges (for the overlay).
pub fn calibrate_frames(
    frames: &[(Cloud, Gray)],
    intrinsics: &CameraIntrinsics,
    init: &Isometry3<f64>,
    cfg: &CalibConfig,
    with_intensity: bool,
    depth: Option<&[DepthFrame]>,
    progress: &(dyn Fn(&str, f64) + Sync),
) -> Result<(CalibResult, Vec<LidarFeatures>, Vec<ImageEdges>), CalibError> {
    let start = Instant::now();
    let mut features = Vec::with_capacity(frames.len());
    let mut edges = Vec::with_capacity(frames.len());
    for (k, (cloud, gray)) in frames.iter().enumerate() {
        progress(&format!("features of frame {} of {}", k + 1, frames.len()), 0.3 * k as f64 / frames.len() as f64);
        features.push(extract_features(cloud, cfg, with_intensity)?);
        edges.push(detect_image_edges(gray, &cfg.image)?);
    }
    let mut r = calibrate_frames_with_features(&features, &edges, intrinsics, init, cfg, depth, progress)?;
    r.seconds = start.elapsed().as_secs_f64();
    Ok((r, features, edges))
}

/// [`calibrate_frames`] on extracted features (one per scan) and image edges (one per image, in the same order):
/// the LiDAR side does not depend on the camera, so a stereo pair's two calibrations share it. `depth`, one per
/// frame where the input has the camera's own depth (a rectified stereo pair, an RGB-D depth image), fixes the
/// translation along the optical axis ([`crate::depth`]); the edges then search the rest with it held.
pub fn calibrate_frames_with_features(
    features: &[LidarFeatures],
    edges: &[ImageEdges],
    intrinsics: &CameraIntrinsics,
    init: &Isometry3<f64>,
    cfg: &CalibConfig,
    depth: Option<&[DepthFrame]>,
    progress: &(dyn Fn(&str, f64) + Sync),
) -> Result<CalibResult, CalibError> {
    let start = Instant::now();
    if features.is_empty() || features.len() != edges.len() {
        return Err(CalibError::Input {
            reason: format!("{} scans and {} images: want one image per scan, ≥ 1", features.len(), edges.len()),
        });
    }
    for (k, (f, e)) in features.iter().zip(edges).enumerate() {
        if e.gray.width != intrinsics.width as usize || e.gray.height != intrinsics.height as usize {
            return Err(CalibError::Input {
                reason: format!(
                    "frame {k}: the image is {}×{} but the camera model says {}×{}",
                    e.gray.width, e.gray.height, intrinsics.width, intrinsics.height
                ),
            });
        }
        if f.dense.is_empty() && features.len() > 1 {
            return Err(CalibError::Input {
                reason: format!(
                    "frame {k}: several frames need ring clouds (a spinning LiDAR's scans; {} rings found here) — a \
                     Livox's frames are accumulated into one dense cloud instead (--bag --frames N)",
                    f.rings
                ),
            });
        }
    }
    if features[0].dense.is_empty() {
        return calibrate_with_features(&features[0], &edges[0], intrinsics, init, cfg, progress);
    }
    let f: Vec<&LidarFeatures> = features.iter().collect();
    let e: Vec<&ImageEdges> = edges.iter().collect();
    if let Some(d) = depth
        && d.len() != features.len()
    {
        return Err(CalibError::Input {
            reason: format!("{} frames of camera depth for {} scans: want one per scan", d.len(), features.len()),
        });
    }
    dense_frames(&f, &e, &Projector::new(intrinsics), init, cfg, depth, progress, start)
}

/// The dense search over one or more frames and its basin test (see [`crate::config::DenseConfig`]): the winner
/// of the starts must be a strict local maximum that other starts reach, that each held-out half of the points
/// reaches again, that stands out of its surroundings, and that lies within the guess's stated uncertainty.
/// Several starts agreeing is not enough: a wrong optimum can attract several.
// The arguments are the shared state of `calibrate_with_features`, passed on rather than rebuilt.
#[allow(clippy::too_many_arguments)]
fn dense_frames(
    features: &[&LidarFeatures],
    edges: &[&ImageEdges],
    proj: &Projector,
    init: &Isometry3<f64>,
    cfg: &CalibConfig,
    depth: Option<&[DepthFrame]>,
    progress: &(dyn Fn(&str, f64) + Sync),
    start: Instant,
) -> Result<CalibResult, CalibError> {
    let s = &cfg.solver;
    let n = features.len();
    let depth = depth.filter(|f| cfg.depth.enabled && !f.is_empty());
    let mut d = cfg.dense.clone();
    if n > 1 && d.multi_frame_translation {
        d.translation = true;
        d.translation_along_axis = true;
    }
    // With the camera's depth the optical axis is the depth's: the edge score searches the rest with it held
    // (along it the score has a sharp wrong optimum on real streets, see crate::depth).
    if depth.is_some() {
        d.translation_along_axis = false;
    }
    progress("dense edge maps", 0.3);
    let images: Vec<crate::dense::DenseImage> =
        edges.iter().map(|e| crate::dense::DenseImage::new(&e.gray, &d)).collect();
    let pairs: Vec<(&[crate::dense::DensePoint], &crate::dense::DenseImage)> =
        features.iter().map(|f| f.dense.as_slice()).zip(images.iter()).collect();
    let problem = crate::dense::DenseProblem::multi(&pairs, &proj.c, init, &d);
    let total: usize = features.iter().map(|f| f.dense.len()).sum();
    if problem.points_len() < s.min_matches {
        return Err(CalibError::NoOverlap {
            reason: format!(
                "it puts {} of {total} weighted ring steps near the {}×{} image (need ≥ {})",
                problem.points_len(),
                proj.c.width,
                proj.c.height,
                s.min_matches
            ),
        });
    }
    let last = d.levels.len().saturating_sub(1);
    // From the middle level on: the spread of a subset's optimum about the result, not a new global search.
    let mid = d.levels.len() / 2;
    // Depth only once the edges have found the rotation: at a guess turned by degrees the LiDAR's points fall on
    // other surfaces' pixels and their disparities say nothing of the axis (measured: shifts of ±50 cm that turned
    // the search 5° away).
    let mut depth_log = Vec::new();
    let mut depth_error = None;
    progress("dense search", 0.4);
    let sol = problem.solve(init);
    let best = sol.outcomes[sol.best].clone();
    let mut t = best.t;
    // Then depth and edges in turn: the axis set from depth, the rest searched again with it held, until a
    // round moves it by < 2 mm (four rounds at most). The last round's depth is applied without a further search
    // (a shift of a few cm along the axis moves the edges a fraction of a pixel). `depth_z` holds each round's
    // axis position, their spread a part of the σ.
    let mut depth_z = Vec::new();
    if let (Some(df), None) = (depth, &depth_error) {
        for round in 0..4 {
            match crate::depth::optical_axis_offset(df, proj, &t, &cfg.depth) {
                // Applied only when the depth itself is sure of it (σ within 3× what the check needs, not at
                // the end of the searched range).
                Ok(o)
                    if o.sigma_m > 3.0 * cfg.depth.max_sigma_m || o.offset_m.abs() >= 0.9 * cfg.depth.max_offset_m =>
                {
                    depth_error = Some(format!(
                        "no sure estimate at the edges' result: {:+.1} cm ± {:.1} cm from {} matches",
                        100.0 * o.offset_m,
                        100.0 * o.sigma_m,
                        o.matches
                    ));
                    depth_log.push(o);
                    break;
                }
                Ok(o) => {
                    let e = o.offset_m;
                    depth_log.push(o);
                    t = shift_along_axis(&t, -e);
                    depth_z.push(t.translation.vector.z);
                    if e.abs() < 0.002 || round == 3 {
                        break;
                    }
                    t = problem.search_from(&t, mid, false).t;
                }
                Err(e) => {
                    depth_error = Some(e.to_string());
                    break;
                }
            }
        }
    }
    // The σ of the axis: the depth's own, or the last two rounds' disagreement if larger.
    if let (Some(o), [.., a, b]) = (depth_log.last_mut(), depth_z.as_slice()) {
        o.sigma_m = o.sigma_m.max((a - b).abs() / 2.0);
    }
    let depth_final = depth_log.last().filter(|_| depth.is_some() && depth_error.is_none()).cloned();
    let translation = d.translation;
    let mut sigma = [f64::NAN; 3];
    let mut observable = [translation; 3];
    let mut translation_fall = None;
    if translation && n >= 3 {
        progress("leave-one-frame-out spread", 0.75);
        let ends: Vec<Vector3<f64>> =
            (0..n).map(|k| problem.subset(|f, _| f != k).search_from(&t, mid, false).t.translation.vector).collect();
        let mean = ends.iter().sum::<Vector3<f64>>() / n as f64;
        let fall = problem.translation_sharpness(&t, d.translation_probe_m);
        for (ax, sg) in sigma.iter_mut().enumerate() {
            let var = ends.iter().map(|e| (e[ax] - mean[ax]).powi(2)).sum::<f64>() * (n - 1) as f64 / n as f64;
            *sg = var.sqrt();
            observable[ax] = *sg <= d.max_translation_sigma_m && fall[ax] >= d.min_translation_sharpness;
        }
        if let Some(o) = &depth_final {
            sigma[2] = o.sigma_m;
            observable[2] = o.sigma_m <= cfg.depth.max_sigma_m;
        }
        translation_fall = Some(fall);
        if observable.iter().any(|o| !o) {
            // The unobservable axes keep the guess's value (turned with the camera), and the rotation settles.
            let kept = t.rotation * init.rotation.inverse() * init.translation.vector;
            let mut v = t.translation.vector;
            for ax in 0..3 {
                if !observable[ax] {
                    v[ax] = kept[ax];
                }
            }
            t = Isometry3::from_parts(v.into(), t.rotation);
            t = problem.search_from(&t, last.saturating_sub(1), true).t;
            // The depth's axis where the result now is (the rotation settled again), its σ kept from the rounds.
            if let (Some(df), Some(before)) = (depth, &depth_final)
                && observable[2]
                && let Ok(mut o) = crate::depth::optical_axis_offset(df, proj, &t, &cfg.depth)
            {
                t = shift_along_axis(&t, -o.offset_m);
                o.sigma_m = o.sigma_m.max(before.sigma_m);
                depth_log.push(o);
            }
        }
    }
    if n < 3
        && let Some(o) = &depth_final
    {
        sigma[2] = o.sigma_m;
        observable[2] = o.sigma_m <= cfg.depth.max_sigma_m;
    }
    progress("basin test", 0.85);
    let need = s.min_agreeing.min(sol.outcomes.len());
    let mut checks = Vec::new();
    // An axis the data does not fix keeps --init's value: acceptable only when the guess's own stated σ is as
    // tight as the data would have had to be (a lever arm from CAD); otherwise that axis is the guess's error,
    // up to its σ, and writing it as calibrated would be a confident answer the data never gave.
    // Where the depth does not fix the axis but the guess states it as tight as the data would have had to (a
    // CAD lever arm), the axis is the guess's — unless the depth says the guess is off by more than both σ allow.
    let mut depth_fallback = None;
    if depth.is_some() && d.init_sigma_m <= d.max_translation_sigma_m {
        let kept = t.rotation * init.rotation.inverse() * init.translation.vector;
        let sure = depth_log.last().filter(|_| depth_error.is_none()).filter(|o| o.sigma_m <= cfg.depth.max_sigma_m);
        if sure.is_none() {
            // The depth's own reading of the guess's axis: where the rounds put it, against the guess's.
            let gap = (t.translation.vector.z - kept.z).abs();
            let sd = depth_log.last().map_or(f64::INFINITY, |o| o.sigma_m);
            let agrees = depth_error.is_some() || gap <= 3.0 * (sd * sd + d.init_sigma_m * d.init_sigma_m).sqrt();
            let mut v = t.translation.vector;
            v.z = kept.z;
            t = problem.search_from(&Isometry3::from_parts(v.into(), t.rotation), last.saturating_sub(1), true).t;
            sigma[2] = d.init_sigma_m;
            depth_fallback = Some((agrees, gap, sd));
        }
    }
    let names = ["x (right)", "y (down)", "z (forward)"];
    let kept: Vec<usize> = (0..3).filter(|&ax| !(observable[ax] || ax == 2 && depth_final.is_some())).collect();
    let init_tight = d.init_sigma_m <= d.max_translation_sigma_m;
    if init_tight {
        for &ax in &kept {
            sigma[ax] = d.init_sigma_m;
        }
    }
    let describe = |ax: usize| match translation_fall {
        Some(fall) => format!(
            "{}: the score falls {:.2} % over ±{} m, 1σ {:.3} m",
            names[ax],
            100.0 * fall[ax],
            d.translation_probe_m,
            sigma[ax]
        ),
        None => format!("{}: not searched ({} frame{})", names[ax], n, if n == 1 { "" } else { "s" }),
    };
    let weak: Vec<String> = kept.iter().map(|&ax| describe(ax)).collect();
    checks.push(Check {
        name: "translation observable",
        passed: kept.is_empty() || init_tight,
        detail: if kept.is_empty() {
            format!(
                "every camera axis: the score falls ≥ {:.1} % over ±{} m and the leave-one-frame-out 1σ ≤ {} m{}",
                100.0 * d.min_translation_sharpness,
                d.translation_probe_m,
                d.max_translation_sigma_m,
                if depth_final.is_some() { " (z: from depth)" } else { "" }
            )
        } else if init_tight {
            format!(
                "camera {} kept from --init, whose stated 1σ {} m is within {} m",
                weak.join("; "),
                d.init_sigma_m,
                d.max_translation_sigma_m
            )
        } else {
            format!(
                "the data do not fix the translation along camera {} (need a fall ≥ {:.1} % and 1σ ≤ {} m over ≥ 3 \
                 frames); it would be --init's, whose stated 1σ is {} m: give more frames where the scene's depth \
                 and direction vary, or state a tighter --init-sigma-m if the guess's translation is known (CAD)",
                weak.join("; "),
                100.0 * d.min_translation_sharpness,
                d.max_translation_sigma_m,
                d.init_sigma_m
            )
        },
    });
    if let Some(df) = depth {
        let mut c = depth_check(df, &depth_log, depth_error.as_deref(), &cfg.depth);
        if let Some((agrees, gap, sd)) = depth_fallback {
            c.passed = agrees;
            c.detail = format!(
                "{}; so the axis is kept from --init (stated 1σ {} m), which the depth {} ({:.1} cm from where it \
                 puts it, σ {:.1} cm)",
                c.detail,
                d.init_sigma_m,
                if agrees { "does not contradict" } else { "contradicts" },
                100.0 * gap,
                100.0 * sd
            );
        }
        checks.push(c);
    }
    let peak = problem.search_from(&t, last, !observable.iter().all(|o| *o)).peak_share;
    checks.push(Check {
        name: "strict peak",
        passed: best.peak_share >= 1.0 && peak >= 1.0,
        detail: format!("{:.0} % of the finest neighbours score lower", 100.0 * peak.min(best.peak_share)),
    });
    checks.push(Check {
        name: "starts agree",
        passed: sol.agreeing >= need,
        detail: format!(
            "{} of {} starts end within {}°/{} m (need {need})",
            sol.agreeing,
            sol.outcomes.len(),
            d.agree_deg,
            d.agree_m
        ),
    });
    let mut worst = (0f64, 0f64);
    for parity in 0..2 {
        let o = problem.subset(|_, i| i % 2 == parity).search_from(&t, mid, !translation);
        worst.0 = worst.0.max(o.t.rotation.angle_to(&t.rotation).to_degrees());
        let mut dt = o.t.translation.vector - t.translation.vector;
        for ax in 0..3 {
            if !observable[ax] {
                dt[ax] = 0.0;
            }
        }
        worst.1 = worst.1.max(dt.norm());
    }
    checks.push(Check {
        name: "held-out halves",
        passed: worst.0 <= d.holdout_agree_deg && worst.1 <= d.holdout_agree_m,
        detail: format!(
            "each half of the points, searched from the result, ends within {:.3}° / {:.3} m (≤ {}° / {} m)",
            worst.0, worst.1, d.holdout_agree_deg, d.holdout_agree_m
        ),
    });
    let sharp = problem.sharpness(&t, d.sharpness_probe_deg);
    let least = sharp.iter().copied().fold(f64::INFINITY, f64::min);
    checks.push(Check {
        name: "sharp peak",
        passed: least >= d.min_sharpness,
        detail: format!(
            "the score falls by ≥ {:.1} % {}° away about every axis (x {:.1} %, y {:.1} %, z {:.1} %; need {:.1} %)",
            100.0 * least,
            d.sharpness_probe_deg,
            100.0 * sharp[0],
            100.0 * sharp[1],
            100.0 * sharp[2],
            100.0 * d.min_sharpness
        ),
    });
    let from_init = (
        t.rotation.angle_to(&init.rotation).to_degrees(),
        (t.translation.vector - t.rotation * init.rotation.inverse() * init.translation.vector).norm(),
    );
    checks.push(Check {
        name: "within the guess's uncertainty",
        passed: from_init.0 <= 3.0 * d.init_sigma_deg && from_init.1 <= 3.0 * d.init_sigma_m,
        detail: format!(
            "{:.2}° / {:.3} m from --init (3σ: {:.1}° / {:.2} m)",
            from_init.0,
            from_init.1,
            3.0 * d.init_sigma_deg,
            3.0 * d.init_sigma_m
        ),
    });
    // The point-to-line RMSE of the ring edges that find a line at the last gate, over all frames, is reported
    // for comparison; their covariance would claim a precision the score does not have, so there is none (NaN).
    let gate = *s.thresholds_px.last().unwrap_or(&2.0);
    let mut m = Vec::new();
    let mut in_view = 0;
    for (f, e) in features.iter().zip(edges) {
        let index = EdgeIndex::new(e);
        let occl = (!f.occluders.is_empty()).then_some(f.occluders.as_slice());
        m.extend(find_matches(&f.edges, &t, proj, &index, s, gate, occl));
        in_view +=
            f.edges.iter().filter(|e| proj.project(&(t * e.p).coords).is_some_and(|uv| proj.inside(&uv, 1.0))).count();
    }
    let rmse = statistics(&m, &t, proj, s).1;
    let mg = m.iter().filter(|x| x.kind == EdgeKind::Geometric).count();
    let agree0 = {
        let o = &sol.outcomes[0].t;
        o.rotation.angle_to(&t.rotation).to_degrees() <= d.agree_deg
            && (o.translation.vector - t.translation.vector).norm() <= d.agree_m
    };
    progress("done", 1.0);
    Ok(CalibResult {
        t_camera_lidar: t,
        converged: checks.iter().all(|c| c.passed),
        rmse_px: rmse,
        matched_points: m.len(),
        matched_geometric: mg,
        matched_intensity: m.len() - mg,
        inlier_share: m.len() as f64 / in_view.max(1) as f64,
        lidar_edges: features.iter().map(|f| f.edges.len()).sum(),
        geometric_edges: features.iter().map(|f| f.geometric).sum(),
        intensity_edges: features.iter().map(|f| f.intensity).sum(),
        image_edges: edges.iter().map(|e| e.map.points.len()).sum(),
        covariance: Matrix6::from_element(f64::NAN),
        rotation_searched: sol.outcomes.len() > 1,
        starts: sol.outcomes.len(),
        starts_agreeing: sol.agreeing,
        init_basin: agree0,
        start_outcomes: sol.outcomes.iter().map(|o| (o.t, m.len(), o.score)).collect(),
        iterations: best.moves,
        seconds: start.elapsed().as_secs_f64(),
        method: "dense",
        translation_estimated: observable.iter().any(|o| *o),
        frames: n,
        translation_sigma_m: sigma,
        translation_observable: observable,
        translation_fall: translation_fall.unwrap_or([f64::NAN; 3]),
        checks,
        depth: depth_log,
    })
}

/// `t` with the camera moved `dz` along its optical axis (the translation's z in the camera frame).
fn shift_along_axis(t: &Isometry3<f64>, dz: f64) -> Isometry3<f64> {
    let mut v = t.translation.vector;
    v.z += dz;
    Isometry3::from_parts(v.into(), t.rotation)
}

/// The basin test's check of the optical axis against the camera's depth: measured (enough textured matches) and
/// precise (σ ≤ `max_sigma_m`, the rounds' disagreement included).
fn depth_check(
    frames: &[DepthFrame],
    log: &[crate::depth::AxisOffset],
    error: Option<&str>,
    cfg: &crate::depth::DepthConfig,
) -> Check {
    let kind = match frames.first().map(|f| &f.source) {
        Some(crate::depth::DepthSource::Stereo { .. }) => "stereo depth",
        _ => "the depth image",
    };
    let (Some(o), None) = (log.last(), error) else {
        return Check {
            name: "optical axis from depth",
            passed: false,
            detail: format!("{kind} gave no estimate: {}", error.unwrap_or("no frames")),
        };
    };
    let first = log.first().map_or(0.0, |f| f.offset_m);
    let per_frame: Vec<String> = o.per_frame_m.iter().map(|v| format!("{:+.1}", 100.0 * v)).collect();
    Check {
        name: "optical axis from depth",
        passed: o.sigma_m <= cfg.max_sigma_m,
        detail: format!(
            "{kind}: {} of {} LiDAR points matched over {} frames; the last round moved the axis {:+.1} cm, 1σ {:.1} \
             cm (need ≤ {:.1} cm; per frame {} cm; the pair's disparity offset {:+.2} px); the edges alone had it {:+.1} \
             cm off",
            o.matches,
            o.tried,
            frames.len(),
            100.0 * o.offset_m,
            100.0 * o.sigma_m,
            100.0 * cfg.max_sigma_m,
            per_frame.join(" "),
            o.disparity_offset_px,
            100.0 * first
        ),
    }
}

/// One start refined through the coarse-to-fine gates.
struct Refined {
    t: Isometry3<f64>,
    converged: bool,
    iterations: usize,
    /// The matches at the final gate and their RMS residual.
    matches: Vec<Match>,
    rmse: f64,
}

fn refine(
    points: &[EdgePoint],
    start: &Isometry3<f64>,
    proj: &Projector,
    index: &EdgeIndex,
    s: &SolverConfig,
    occl: Option<&[Point3<f32>]>,
) -> Refined {
    let mut t = *start;
    let mut iterations = 0;
    let mut converged = false;
    for &gate in &s.thresholds_px {
        for _ in 0..4 {
            let m = find_matches(points, &t, proj, index, s, gate, occl);
            iterations += 1;
            if m.len() < s.min_matches {
                break;
            }
            let (t_new, small) = levenberg_marquardt(&m, &t, proj, s);
            let change =
                (t_new.rotation.angle_to(&t.rotation), (t_new.translation.vector - t.translation.vector).norm());
            t = t_new;
            converged = small || (change.0 < 1e-6 && change.1 < 1e-5);
            if change.0 < 2e-5 && change.1 < 2e-4 {
                break;
            }
        }
    }
    let gate = *s.thresholds_px.last().unwrap_or(&2.0);
    let matches = find_matches(points, &t, proj, index, s, gate, occl);
    let rmse = statistics(&matches, &t, proj, s).1;
    Refined { t, converged, iterations, matches, rmse }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn projection_jacobian_matches_finite_differences() {
        let c = CameraIntrinsics {
            width: 640,
            height: 480,
            fx: 615.0,
            fy: 616.0,
            cx: 320.0,
            cy: 240.0,
            distortion: [-0.05, 0.06, 0.0008, -0.0004, -0.02],
        };
        let p = Projector::new(&c);
        let x = Vector3::new(0.4, -0.3, 1.7);
        let (uv, j) = p.project_jac(&x).unwrap();
        let want = c.project(&Point3::from(x)).unwrap();
        assert!((uv - want).norm() < 1e-9);
        for k in 0..3 {
            let mut d = Vector3::zeros();
            d[k] = 1e-6;
            let num = (p.project(&(x + d)).unwrap() - p.project(&(x - d)).unwrap()) / 2e-6;
            assert!((num - j.column(k)).norm() < 1e-4, "column {k}: {num} vs {}", j.column(k));
        }
    }
}
