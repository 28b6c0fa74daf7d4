//! The reliability-aware iterated update (supplement Alg. S4 on FAST-LIO2's iterated update): point-to-plane
//! residuals with per-point covariance `R_eff = R_base + Σ(U)` (range and plane-fit quality), a chi-square gate on
//! the normalized innovation squared of points and of residual blocks, the update in information form (residuals
//! far outnumber the 18 states), a Joseph-form covariance, and degeneracy from the eigenvalues of the information.

use nalgebra::{Cholesky, DMatrix, DVector, Matrix3, Matrix6, SymmetricEigen, Vector3, Vector6};

use super::config::LioConfig;
use super::map::{KeyMap, VoxelMap, pack, plane_among};
use super::state::{Cov, DIM, ErrVec, POS, ROT, State};

/// What the update did.
#[derive(Debug, Clone)]
pub struct UpdateReport {
    pub state: State,
    pub cov: Cov,
    pub iterations: usize,
    /// Points with a plane that passed the gates in the last iteration.
    pub used: usize,
    pub matched: usize,
    pub rejected_points: usize,
    pub rejected_blocks: usize,
    /// Mean NIS per degree of freedom of the accepted points at the prior (≈ 1 when the noise model fits).
    pub nis_per_dof: f64,
    /// Eigenvalues (ascending) of the translation and rotation blocks of the LiDAR information.
    pub info_eig_trans: Vector3<f64>,
    pub info_eig_rot: Vector3<f64>,
    /// The translation eigenvalues over the total point weight Σ 1/R_eff: the weighted mean of (n·v)² over the
    /// matched points, the share of the points' information along each eigenvector (0…1, sums to 1).
    pub info_share_trans: Vector3<f64>,
    /// The eigenvector of the smallest translation eigenvalue (world).
    pub weakest_dir: Vector3<f64>,
    pub degenerate: bool,
    /// Weak translation directions (world frame) that were left to the IMU.
    pub weak_dirs: Vec<Vector3<f64>>,
    /// Time spent searching the map and fitting planes (ms).
    pub ms_associate: f64,
}

/// The normal quantile (Acklam's rational approximation, |error| < 1.2e-9).
#[allow(clippy::excessive_precision)] // the published coefficients, digit for digit
pub fn normal_quantile(p: f64) -> f64 {
    let a = [
        -3.969683028665376e+01,
        2.209460984245205e+02,
        -2.759285104469687e+02,
        1.383577518672690e+02,
        -3.066479806614716e+01,
        2.506628277459239e+00,
    ];
    let b = [
        -5.447609879822406e+01,
        1.615858368580409e+02,
        -1.556989798598866e+02,
        6.680131188771972e+01,
        -1.328068155288572e+01,
    ];
    let c = [
        -7.784894002430293e-03,
        -3.223964580411365e-01,
        -2.400758277161838e+00,
        -2.549732539343734e+00,
        4.374664141464968e+00,
        2.938163982698783e+00,
    ];
    let d = [7.784695709041462e-03, 3.224671290700398e-01, 2.445134137142996e+00, 3.754408661907416e+00];
    let pl = 0.02425;
    if p < pl {
        let q = (-2.0 * p.ln()).sqrt();
        (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5])
            / ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1.0)
    } else if p <= 1.0 - pl {
        let q = p - 0.5;
        let r = q * q;
        (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q
            / (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1.0)
    } else {
        -normal_quantile(1.0 - p)
    }
}

/// The chi-square quantile for `k` degrees of freedom (Wilson–Hilferty; within 1 % for k ≥ 1 at p ≤ 0.9999).
pub fn chi2_quantile(k: usize, p: f64) -> f64 {
    let k = k.max(1) as f64;
    let z = normal_quantile(p);
    let h = 2.0 / (9.0 * k);
    k * (1.0 - h + z * h.sqrt()).powi(3)
}

struct Residual {
    /// Index into the frame's points.
    idx: usize,
    h: Vector6<f64>,
    z: f64,
    var: f64,
}

/// Per-point gate probability (1 dof): a point is an outlier when its NIS exceeds this quantile.
const POINT_GATE_P: f64 = 0.9999;
/// Iterations that re-search the map; later ones keep the planes (the state moves by millimetres by then).
const REASSOCIATE_ITERS: usize = 1;

/// Runs the iterated update of one frame. `pts` are the downsampled points in the IMU frame at the frame's end,
/// `ranges` their ranges from the LiDAR.
pub fn iterated_update(
    prior: &State,
    cov: &Cov,
    pts: &[Vector3<f64>],
    ranges: &[f64],
    map: &VoxelMap,
    cfg: &LioConfig,
) -> Option<UpdateReport> {
    let p_inv = Cholesky::new(*cov)?.inverse();
    let pose_cov = cov.fixed_view::<6, 6>(0, 0).into_owned();
    let point_gate = chi2_quantile(1, POINT_GATE_P);
    let block_gate = chi2_quantile(cfg.nis_block_size, cfg.nis_gate_probability);
    let mut x = prior.clone();
    let mut excluded = vec![false; pts.len()];
    let mut planes: Vec<Option<(Vector3<f64>, f64, f64)>> = vec![None; pts.len()];
    let mut report = None;
    let (mut rejected_points, mut rejected_blocks, mut nis_sum, mut nis_n) = (0usize, 0usize, 0.0, 0usize);
    let mut matched = 0;
    let mut ms_associate = 0.0;

    for it in 0..cfg.max_iterations {
        let r = x.rot.to_rotation_matrix().into_inner();
        if it < REASSOCIATE_ITERS {
            let t0 = std::time::Instant::now();
            matched = 0;
            // The points of one map cell search the same 27 cells: gather their means once a cell (the hash
            // lookups, cache misses in a large map, were most of the association time).
            let mut cell_cands: KeyMap<(u32, u32)> = KeyMap::default();
            cell_cands.reserve(pts.len());
            let mut arena: Vec<Vector3<f64>> = Vec::with_capacity(pts.len() * 8);
            for (i, p) in pts.iter().enumerate() {
                if excluded[i] {
                    continue;
                }
                let w = r * p + x.pos;
                let c = map.coords(&w);
                let (start, len) = *cell_cands.entry(pack(c.0, c.1, c.2)).or_insert_with(|| {
                    let start = arena.len();
                    map.gather(c, &mut arena);
                    (start as u32, (arena.len() - start) as u32)
                });
                let cands = &arena[start as usize..(start + len) as usize];
                planes[i] = plane_among(
                    cands,
                    &w,
                    cfg.plane_neighbors,
                    cfg.plane_neighbors.clamp(3, 5),
                    cfg.plane_max_dist_m,
                    cfg.plane_fit_threshold_m,
                )
                .map(|pl| (pl.normal, pl.d, pl.rms));
                matched += usize::from(planes[i].is_some());
            }
            ms_associate += t0.elapsed().as_secs_f64() * 1e3;
        }
        let mut res: Vec<Residual> = Vec::with_capacity(pts.len());
        for (i, p) in pts.iter().enumerate() {
            let (Some((n, d, rms)), false) = (planes[i], excluded[i]) else { continue };
            let w = r * p + x.pos;
            let z = n.dot(&w) + d;
            let rn = r.transpose() * n;
            let jr = p.cross(&rn);
            let h = Vector6::new(jr.x, jr.y, jr.z, n.x, n.y, n.z);
            // R_eff = R_base + Σ(U): base noise, a range-proportional part (beam footprint, angular error), and
            // the plane's own misfit (poorly supported planes count less).
            let var = cfg.meas_std_m.powi(2)
                + (cfg.meas_std_per_m * ranges[i]).powi(2)
                + cfg.plane_quality_weight * rms * rms;
            res.push(Residual { idx: i, h, z, var });
        }
        if it == 0 {
            // Consistency gates at the prior (Alg. S4 lines 12–14): single points, then blocks of consecutive
            // (scan-order, so spatially coherent) points with their full innovation covariance.
            let mut kept = Vec::with_capacity(res.len());
            for e in res.drain(..) {
                let s = (e.h.transpose() * pose_cov * e.h)[(0, 0)] + e.var;
                if e.z * e.z / s > point_gate {
                    excluded[e.idx] = true;
                    rejected_points += 1;
                } else {
                    kept.push(e);
                }
            }
            let b = cfg.nis_block_size;
            let mut out = Vec::with_capacity(kept.len());
            for block in kept.chunks(b) {
                let m = block.len();
                let mut hmat = DMatrix::<f64>::zeros(m, 6);
                let mut z = DVector::<f64>::zeros(m);
                for (j, e) in block.iter().enumerate() {
                    hmat.row_mut(j).copy_from(&e.h.transpose());
                    z[j] = e.z;
                }
                let pc = DMatrix::from_iterator(6, 6, pose_cov.iter().copied());
                let mut s = &hmat * pc * hmat.transpose();
                for (j, e) in block.iter().enumerate() {
                    s[(j, j)] += e.var;
                }
                let nis = Cholesky::new(s).map(|c| z.dot(&c.solve(&z))).unwrap_or(f64::INFINITY);
                let gate = if m == b { block_gate } else { chi2_quantile(m, cfg.nis_gate_probability) };
                if nis > gate {
                    rejected_blocks += 1;
                    for e in block {
                        excluded[e.idx] = true;
                    }
                } else {
                    nis_sum += nis;
                    nis_n += m;
                    out.extend(block.iter().map(|e| Residual { idx: e.idx, h: e.h, z: e.z, var: e.var }));
                }
            }
            res = out;
        }
        if res.len() < cfg.min_points.min(pts.len()).max(6) {
            return None;
        }

        // Information form: Λ = Hᵀ R⁻¹ H (6×6, only the pose columns of H are non-zero), g = Hᵀ R⁻¹ z.
        let mut lam = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        let mut wsum = 0.0;
        for e in &res {
            let wgt = 1.0 / e.var;
            lam += e.h * e.h.transpose() * wgt;
            g += e.h * (e.z * wgt);
            wsum += wgt;
        }
        lam = 0.5 * (lam + lam.transpose());
        let (eig_t, eig_r, weak, weakest, share) = degeneracy(&lam, wsum, cfg);
        let degenerate = !weak.is_empty();
        let weak_world: Vec<Vector3<f64>> = weak.clone();
        if !weak.is_empty() && cfg.degenerate_info_scale < 1.0 {
            // Leave the weak translation directions to the IMU: scale the LiDAR information along them.
            let mut t = Matrix6::<f64>::identity();
            let mut proj = Matrix3::<f64>::identity();
            let s = cfg.degenerate_info_scale.max(0.0).sqrt();
            for v in &weak {
                proj -= (1.0 - s) * v * v.transpose();
            }
            t.fixed_view_mut::<3, 3>(3, 3).copy_from(&proj);
            lam = t * lam * t.transpose();
            g = t * g;
        }

        let mut lam_full = Cov::zeros();
        lam_full.fixed_view_mut::<6, 6>(ROT, ROT).copy_from(&lam);
        let mut g_full = ErrVec::zeros();
        g_full.fixed_rows_mut::<6>(ROT).copy_from(&g);
        let m_mat = p_inv + lam_full;
        let m_inv = Cholesky::new(m_mat)?.inverse();
        let dx_prior = x.boxminus(prior);
        // FAST-LIO2 Eq. 18 in information form: δx = −M⁻¹ (Hᵀ R⁻¹ z + P⁻¹ (x ⊟ x̂)).
        let dx = -(m_inv * (g_full + p_inv * dx_prior));
        x = x.boxplus(&dx);
        let step = dx.fixed_rows::<3>(ROT).norm() + dx.fixed_rows::<3>(POS).norm();

        // Joseph form: P⁺ = (I − KH) P (I − KH)ᵀ + K R Kᵀ, with KH = M⁻¹Λ and K R Kᵀ = M⁻¹ Λ M⁻¹.
        let kh = m_inv * lam_full;
        let a = Cov::identity() - kh;
        let mut p_new = a * cov * a.transpose() + m_inv * lam_full * m_inv;
        p_new = 0.5 * (p_new + p_new.transpose());
        report = Some(UpdateReport {
            state: x.clone(),
            cov: p_new,
            iterations: it + 1,
            used: res.len(),
            matched,
            rejected_points,
            rejected_blocks,
            nis_per_dof: if nis_n > 0 { nis_sum / nis_n as f64 } else { 0.0 },
            info_eig_trans: eig_t,
            info_eig_rot: eig_r,
            info_share_trans: share,
            weakest_dir: weakest,
            degenerate,
            weak_dirs: weak_world,
            ms_associate,
        });
        if step < cfg.convergence_eps && it + 1 >= REASSOCIATE_ITERS {
            break;
        }
    }
    let _ = DIM;
    report
}

/// What [`degeneracy`] finds: the ascending eigenvalues of the translation and rotation blocks of Λ, the
/// degenerate translation directions, the weakest one, and the eigenvalues' shares of the point weight.
type Degeneracy = (Vector3<f64>, Vector3<f64>, Vec<Vector3<f64>>, Vector3<f64>, Vector3<f64>);

/// Degeneracy of the translation (see [`LioConfig::degeneracy_share`]): `wsum` is Σ 1/R_eff of the points in Λ.
/// Translation only: a narrow-FOV LiDAR always has a weaker rotation about its axis; that is reported, not flagged.
fn degeneracy(lam: &Matrix6<f64>, wsum: f64, cfg: &LioConfig) -> Degeneracy {
    let sorted = |m: Matrix3<f64>| {
        let e = SymmetricEigen::new(m);
        let mut idx = [0usize, 1, 2];
        idx.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
        let vals = Vector3::new(e.eigenvalues[idx[0]], e.eigenvalues[idx[1]], e.eigenvalues[idx[2]]);
        let vecs: Vec<Vector3<f64>> = idx.iter().map(|&i| e.eigenvectors.column(i).into_owned()).collect();
        (vals, vecs)
    };
    let (et, vt) = sorted(lam.fixed_view::<3, 3>(3, 3).into_owned());
    let (er, _) = sorted(lam.fixed_view::<3, 3>(0, 0).into_owned());
    let share = et / wsum.max(f64::MIN_POSITIVE);
    let min_info = cfg.degeneracy_min_std_m.powi(-2);
    let weak = (0..3).filter(|&i| share[i] < cfg.degeneracy_share && et[i] < min_info).map(|i| vt[i]).collect();
    (et, er, weak, vt[0], share)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chi2_quantiles_are_close_to_tables() {
        // Table values: χ²(1, 0.999) = 10.828, χ²(16, 0.999) = 39.252, χ²(16, 0.99) = 32.000.
        assert!((chi2_quantile(16, 0.999) - 39.252).abs() / 39.252 < 0.01);
        assert!((chi2_quantile(16, 0.99) - 32.000).abs() / 32.0 < 0.01);
        assert!((chi2_quantile(1, 0.999) - 10.828).abs() / 10.828 < 0.05);
        assert!((normal_quantile(0.975) - 1.959964).abs() < 1e-6);
    }
}

#[cfg(test)]
mod convergence {
    use super::*;
    use crate::lio::state::State;
    use nalgebra::UnitQuaternion;

    /// Points on the inside of a 6 × 5 × 2.6 m box, seen from `origin`, on a dense spherical grid.
    fn box_points() -> Vec<Vector3<f64>> {
        box_points_in(Vector3::new(-3.0, -2.5, -0.4), Vector3::new(3.0, 2.5, 2.2))
    }

    fn box_points_in(lo: Vector3<f64>, hi: Vector3<f64>) -> Vec<Vector3<f64>> {
        let mut out = Vec::new();
        for i in 0..120 {
            for j in 0..60 {
                let az = i as f64 / 120.0 * std::f64::consts::TAU;
                let el = (j as f64 / 60.0 - 0.5) * 2.8;
                let d = Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
                let mut best = 60.0; // the range limit: farther faces return nothing
                for k in 0..3 {
                    for b in [lo[k], hi[k]] {
                        let t = b / d[k];
                        if t > 0.0 && t < best {
                            best = t;
                        }
                    }
                }
                if best < 60.0 {
                    out.push(d * best);
                }
            }
        }
        out
    }

    #[test]
    fn a_long_corridor_is_degenerate_along_its_axis_only() {
        let cfg = LioConfig::default();
        // Walls 2 m apart, floor and ceiling, the ends 300 m away (beyond the range).
        let pts = box_points_in(Vector3::new(-300.0, -1.0, -0.4), Vector3::new(300.0, 1.0, 2.2));
        let mut map = VoxelMap::new(cfg.map_voxel_m, cfg.map_points_per_voxel);
        map.insert(pts.iter().copied());
        let truth = State {
            rot: UnitQuaternion::identity(),
            pos: Vector3::zeros(),
            vel: Vector3::zeros(),
            bg: Vector3::zeros(),
            ba: Vector3::zeros(),
            grav: Vector3::new(0.0, 0.0, -9.81),
        };
        let prior = State { pos: Vector3::new(0.0, 0.01, -0.01), ..truth.clone() };
        let mut cov = Cov::identity() * 1e-4;
        for i in 0..6 {
            cov[(i, i)] = 1e-3;
        }
        let ranges: Vec<f64> = pts.iter().map(|p| p.norm()).collect();
        let rep = iterated_update(&prior, &cov, &pts, &ranges, &map, &cfg).expect("update");
        assert!(rep.degenerate, "{:?}", rep.info_share_trans);
        assert_eq!(rep.weak_dirs.len(), 1, "{:?}", rep.weak_dirs);
        assert!(rep.weak_dirs[0].x.abs() > 0.99, "{}", rep.weak_dirs[0]);
        // Across the corridor the walls fix the position.
        let e = rep.state.pos - truth.pos;
        assert!(e.y.abs() < 2e-3 && e.z.abs() < 2e-3, "{e}");
    }

    #[test]
    fn iterated_update_returns_a_perturbed_prior_to_the_truth() {
        let cfg = LioConfig::default();
        let pts = box_points();
        let mut map = VoxelMap::new(cfg.map_voxel_m, cfg.map_points_per_voxel);
        map.insert(pts.iter().copied());
        let truth = State {
            rot: UnitQuaternion::identity(),
            pos: Vector3::zeros(),
            vel: Vector3::zeros(),
            bg: Vector3::zeros(),
            ba: Vector3::zeros(),
            grav: Vector3::new(0.0, 0.0, -9.81),
        };
        let prior = State {
            rot: UnitQuaternion::from_euler_angles(0.02, -0.01, 0.015),
            pos: Vector3::new(0.03, -0.02, 0.01),
            ..truth.clone()
        };
        let mut cov = Cov::identity() * 1e-4;
        for i in 0..6 {
            cov[(i, i)] = 1e-3;
        }
        let ranges: Vec<f64> = pts.iter().map(|p| p.norm()).collect();
        let rep = iterated_update(&prior, &cov, &pts, &ranges, &map, &cfg).expect("update");
        let e = rep.state.boxminus(&truth);
        assert!(e.fixed_rows::<3>(0).norm() < 1e-3, "rotation error {}", e.fixed_rows::<3>(0));
        assert!(e.fixed_rows::<3>(3).norm() < 2e-3, "position error {}", e.fixed_rows::<3>(3));
        assert!(!rep.degenerate);
    }
}
