//! Trajectory metrics as evo computes them: ATE (RMSE of the translation error after an SE(3) Umeyama alignment of
//! the estimate onto the ground truth, ground truth interpolated to the estimate's times), RPE per metre travelled
//! (all pairs about 1 m apart along the estimate's path, like `evo_rpe --delta 1 --delta_unit m --all_pairs`) and
//! between consecutive frames, TUM-format files (`t x y z qx qy qz qw`) and a per-frame timing log.

use std::io::Write;
use std::path::Path;

use msgs::{Stamp, Trajectory};
use nalgebra::{Isometry3, Matrix3, Quaternion, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Errors of the trajectory evaluation, naming the input.
#[derive(Debug, thiserror::Error)]
pub enum TrajError {
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{path}:{line}: {reason}")]
    Parse { path: String, line: usize, reason: String },
    #[error("{what}: {reason}")]
    Metric { what: &'static str, reason: String },
}

/// Reads a TUM trajectory (`t x y z qx qy qz qw`, seconds; `#` comments). Poses must come in increasing time.
pub fn read_tum(path: &Path) -> Result<Vec<(Stamp, Isometry3<f64>)>, TrajError> {
    let name = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| TrajError::Io { path: name.clone(), source })?;
    parse_tum(&text, &name)
}

/// Parses TUM text (see [`read_tum`]); `name` labels errors.
pub fn parse_tum(text: &str, name: &str) -> Result<Vec<(Stamp, Isometry3<f64>)>, TrajError> {
    let mut out: Vec<(Stamp, Isometry3<f64>)> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let err = |reason: String| TrajError::Parse { path: name.to_string(), line: i + 1, reason };
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|s| s.parse::<f64>().map_err(|e| err(format!("`{s}`: {e}"))))
            .collect::<Result<_, _>>()?;
        if v.len() != 8 {
            return Err(err(format!("{} columns, want 8 (t x y z qx qy qz qw)", v.len())));
        }
        if v.iter().any(|x| !x.is_finite()) {
            return Err(err("non-finite value".into()));
        }
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        if (q.norm() - 1.0).abs() > 1e-3 {
            return Err(err(format!("quaternion norm {} is not 1", q.norm())));
        }
        let t = Stamp::from_secs_f64(v[0]);
        if out.last().is_some_and(|(s, _)| *s >= t) {
            return Err(err(format!("time {} is not after the previous line's", v[0])));
        }
        out.push((t, Isometry3::from_parts(Translation3::new(v[1], v[2], v[3]), UnitQuaternion::from_quaternion(q))));
    }
    Ok(out)
}

/// TUM text of a trajectory (9 decimals for time and position).
pub fn format_tum(poses: &[(Stamp, Isometry3<f64>)]) -> String {
    let mut s = String::with_capacity(poses.len() * 100);
    for (t, p) in poses {
        let q = p.rotation.quaternion();
        let v = p.translation.vector;
        s.push_str(&format!(
            "{} {:.9} {:.9} {:.9} {:.12} {:.12} {:.12} {:.12}\n",
            t, v.x, v.y, v.z, q.i, q.j, q.k, q.w
        ));
    }
    s
}

/// Writes a TUM file atomically (temporary file beside it, then rename).
pub fn write_tum(path: &Path, poses: &[(Stamp, Isometry3<f64>)]) -> Result<(), TrajError> {
    write_atomic(path, format_tum(poses).as_bytes())
}

/// Writes `bytes` to `path` through a temporary file and a rename, so no half-written file is left.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrajError> {
    let name = path.display().to_string();
    let io = |source| TrajError::Io { path: name.clone(), source };
    let tmp = path.with_extension(format!(
        "{}.tmp{}",
        path.extension().and_then(|e| e.to_str()).unwrap_or(""),
        std::process::id()
    ));
    let mut f = std::fs::File::create(&tmp).map_err(io)?;
    f.write_all(bytes).map_err(io)?;
    f.sync_all().map_err(io)?;
    drop(f);
    std::fs::rename(&tmp, path).map_err(io)
}

/// The SE(3) Umeyama alignment `T` minimising Σ‖gt_i − T·est_i‖² over positions (no scale).
pub fn umeyama(est: &[Vector3<f64>], gt: &[Vector3<f64>]) -> Result<Isometry3<f64>, TrajError> {
    let n = est.len();
    if n < 3 || gt.len() != n {
        return Err(TrajError::Metric {
            what: "alignment",
            reason: format!("{n} / {} positions (need ≥ 3 pairs)", gt.len()),
        });
    }
    let nf = n as f64;
    let mx = est.iter().sum::<Vector3<f64>>() / nf;
    let my = gt.iter().sum::<Vector3<f64>>() / nf;
    let mut c = Matrix3::zeros();
    for (x, y) in est.iter().zip(gt) {
        c += (y - my) * (x - mx).transpose();
    }
    c /= nf;
    let svd = c.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(TrajError::Metric { what: "alignment", reason: "SVD failed".into() });
    };
    let nonzero = svd.singular_values.iter().filter(|s| **s > f64::EPSILON).count();
    if nonzero < 2 {
        return Err(TrajError::Metric { what: "alignment", reason: "degenerate (collinear) positions".into() });
    }
    let mut s = Matrix3::identity();
    if u.determinant() * vt.determinant() < 0.0 {
        s[(2, 2)] = -1.0;
    }
    let r = u * s * vt;
    let t = my - r * mx;
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok(Isometry3::from_parts(Translation3::from(t), rot))
}

/// Ground truth at each estimate's time (interpolated); estimates outside the ground truth's span are left out.
pub fn associate(est: &[(Stamp, Isometry3<f64>)], gt: &Trajectory) -> Vec<(Stamp, Isometry3<f64>, Isometry3<f64>)> {
    est.iter().filter_map(|(t, p)| gt.at(*t).map(|g| (*t, *p, g))).collect()
}

/// Error statistics of one metric (evo's names).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Stats {
    pub rmse: f64,
    pub mean: f64,
    pub median: f64,
    pub max: f64,
    pub count: usize,
}

impl Stats {
    pub fn of(errors: &[f64]) -> Stats {
        if errors.is_empty() {
            return Stats::default();
        }
        let n = errors.len() as f64;
        let mut s: Vec<f64> = errors.to_vec();
        s.sort_by(f64::total_cmp);
        let median = if s.len() % 2 == 1 { s[s.len() / 2] } else { 0.5 * (s[s.len() / 2 - 1] + s[s.len() / 2]) };
        Stats {
            rmse: (errors.iter().map(|e| e * e).sum::<f64>() / n).sqrt(),
            mean: errors.iter().sum::<f64>() / n,
            median,
            max: s[s.len() - 1],
            count: errors.len(),
        }
    }
}

/// All trajectory metrics of an estimate against ground truth.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TrajMetrics {
    /// ATE after SE(3) alignment (m), as `evo_ape tum gt est -a`.
    pub ate: Stats,
    /// RPE over ≈1 m of path (m per m, and degrees per m), as `evo_rpe … --delta 1 --delta_unit m --all_pairs`.
    pub rpe_trans_per_m: Stats,
    pub rpe_rot_deg_per_m: Stats,
    /// RPE between consecutive frames (m, degrees), as `evo_rpe … --delta 1 --delta_unit f`.
    pub rpe_trans_frame: Stats,
    pub rpe_rot_deg_frame: Stats,
    /// Path length of the ground truth over the evaluated poses (m).
    pub path_length_m: f64,
}

/// ATE: translation error norms after aligning the estimate onto the ground truth.
pub fn ate(est: &[Isometry3<f64>], gt: &[Isometry3<f64>]) -> Result<Stats, TrajError> {
    let pe: Vec<Vector3<f64>> = est.iter().map(|p| p.translation.vector).collect();
    let pg: Vec<Vector3<f64>> = gt.iter().map(|p| p.translation.vector).collect();
    let t = umeyama(&pe, &pg)?;
    let errors: Vec<f64> =
        pe.iter().zip(&pg).map(|(e, g)| (g - (t * nalgebra::Point3::from(*e)).coords).norm()).collect();
    Ok(Stats::of(&errors))
}

fn rel_error(gi: &Isometry3<f64>, gj: &Isometry3<f64>, ei: &Isometry3<f64>, ej: &Isometry3<f64>) -> Isometry3<f64> {
    let q = gi.inverse() * gj;
    let p = ei.inverse() * ej;
    q.inverse() * p
}

/// Pairs `(i, j)` whose path (along the estimate, as evo) is nearest `delta` metres, within 10 % of it.
pub fn pairs_by_path(est: &[Isometry3<f64>], delta: f64) -> Vec<(usize, usize)> {
    let mut acc = Vec::with_capacity(est.len());
    let mut total = 0.0;
    for (i, p) in est.iter().enumerate() {
        if i > 0 {
            total += (p.translation.vector - est[i - 1].translation.vector).norm();
        }
        acc.push(total);
    }
    let tol = 0.1 * delta;
    let mut pairs = Vec::new();
    for i in 0..est.len().saturating_sub(1) {
        // argmin |d - delta| over j > i, first minimum (numpy's argmin).
        let mut best = (i + 1, f64::INFINITY);
        for (j, a) in acc.iter().enumerate().skip(i + 1) {
            let e = (a - acc[i] - delta).abs();
            if e < best.1 {
                best = (j, e);
            }
        }
        if best.1 <= tol {
            pairs.push((i, best.0));
        }
    }
    pairs
}

/// RPE statistics (translation m, rotation degrees) over the given pairs.
pub fn rpe(est: &[Isometry3<f64>], gt: &[Isometry3<f64>], pairs: &[(usize, usize)]) -> (Stats, Stats) {
    let (mut et, mut er) = (Vec::with_capacity(pairs.len()), Vec::with_capacity(pairs.len()));
    for &(i, j) in pairs {
        let e = rel_error(&gt[i], &gt[j], &est[i], &est[j]);
        et.push(e.translation.vector.norm());
        er.push(e.rotation.angle().to_degrees());
    }
    (Stats::of(&et), Stats::of(&er))
}

/// All metrics of `est` against the ground truth `gt` (interpolated to the estimate's times).
pub fn evaluate(est: &[(Stamp, Isometry3<f64>)], gt: &Trajectory) -> Result<TrajMetrics, TrajError> {
    let assoc = associate(est, gt);
    if assoc.len() < 3 {
        return Err(TrajError::Metric {
            what: "ATE",
            reason: format!("only {} estimates inside the ground truth's time span", assoc.len()),
        });
    }
    let e: Vec<Isometry3<f64>> = assoc.iter().map(|a| a.1).collect();
    let g: Vec<Isometry3<f64>> = assoc.iter().map(|a| a.2).collect();
    let ate = ate(&e, &g)?;
    let (rpe_trans_per_m, rpe_rot_deg_per_m) = rpe(&e, &g, &pairs_by_path(&e, 1.0));
    let consecutive: Vec<(usize, usize)> = (0..e.len() - 1).map(|i| (i, i + 1)).collect();
    let (rpe_trans_frame, rpe_rot_deg_frame) = rpe(&e, &g, &consecutive);
    let path_length_m = g.windows(2).map(|w| (w[1].translation.vector - w[0].translation.vector).norm()).sum();
    Ok(TrajMetrics { ate, rpe_trans_per_m, rpe_rot_deg_per_m, rpe_trans_frame, rpe_rot_deg_frame, path_length_m })
}

/// One line of the per-frame timing log.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FrameTiming {
    pub stamp: Stamp,
    pub ms: f64,
    pub points: usize,
    pub degenerate: bool,
}

/// Median and 95th percentile (nearest rank) of per-frame times, ms.
pub fn timing_summary(ms: &[f64]) -> (f64, f64) {
    if ms.is_empty() {
        return (0.0, 0.0);
    }
    let mut s = ms.to_vec();
    s.sort_by(f64::total_cmp);
    let rank = |q: f64| s[((q * s.len() as f64).ceil() as usize).clamp(1, s.len()) - 1];
    let median = if s.len() % 2 == 1 { s[s.len() / 2] } else { 0.5 * (s[s.len() / 2 - 1] + s[s.len() / 2]) };
    (median, rank(0.95))
}

/// The timing log as CSV (`stamp_s,ms,points,degenerate`).
pub fn timing_csv(log: &[FrameTiming]) -> String {
    let mut s = String::from("stamp_s,ms,points,degenerate\n");
    for f in log {
        s.push_str(&format!("{},{:.4},{},{}\n", f.stamp, f.ms, f.points, u8::from(f.degenerate)));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj(n: usize, f: impl Fn(f64) -> Isometry3<f64>) -> Vec<(Stamp, Isometry3<f64>)> {
        (0..n).map(|i| (Stamp(1_000_000_000 + i as i64 * 100_000_000), f(i as f64 * 0.1))).collect()
    }

    #[test]
    fn a_rigidly_moved_copy_has_zero_ate_and_rpe() {
        let gt = traj(100, |t| Isometry3::new(Vector3::new(t.cos(), t.sin(), 0.1 * t), Vector3::new(0.0, 0.1, t)));
        let m = Isometry3::new(Vector3::new(5.0, -2.0, 1.0), Vector3::new(0.3, -0.2, 1.0));
        let est: Vec<_> = gt.iter().map(|(t, p)| (*t, m * p)).collect();
        let mut g = Trajectory::new("world", "base");
        for (t, p) in &gt {
            g.push(*t, *p);
        }
        let r = evaluate(&est, &g).expect("metrics");
        assert!(r.ate.rmse < 1e-9 && r.rpe_trans_per_m.rmse < 1e-9 && r.rpe_rot_deg_frame.rmse < 1e-6, "{r:?}");
        assert!(r.rpe_trans_per_m.count > 10);
    }

    #[test]
    fn tum_roundtrips_and_bad_lines_are_named() {
        let gt = traj(5, |t| Isometry3::new(Vector3::new(t, 2.0 * t, 0.0), Vector3::new(0.0, 0.0, t)));
        let back = parse_tum(&format_tum(&gt), "x").expect("parses");
        for ((a, p), (b, q)) in gt.iter().zip(&back) {
            assert_eq!(a, b);
            assert!((p.translation.vector - q.translation.vector).norm() < 1e-9);
            assert!(p.rotation.angle_to(&q.rotation) < 1e-9);
        }
        let e = parse_tum("1 2 3\n", "f.tum").expect_err("short line");
        assert!(e.to_string().contains("f.tum:1"), "{e}");
        assert!(parse_tum("2 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", "f").is_err());
    }

    #[test]
    fn timing_percentiles() {
        let ms: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(timing_summary(&ms), (50.5, 95.0));
    }
}
