//! Planes: least-squares fits and RANSAC with a least-squares refit of the inliers.

use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};
use rand::Rng;

/// The plane `n · p + d = 0`, `n` a unit vector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub d: f64,
}

impl Plane {
    pub fn distance(&self, p: &Point3<f64>) -> f64 {
        self.normal.dot(&p.coords) + self.d
    }
}

/// Centroid, eigenvalues (ascending) and their eigenvectors of a point set's scatter.
pub type Moments = (Point3<f64>, [f64; 3], [Vector3<f64>; 3]);

/// Centroid and covariance eigen-decomposition of `pts[idx]`: eigenvalues ascending, with their vectors.
pub fn moments(pts: &[Point3<f64>], idx: &[usize]) -> Option<Moments> {
    if idx.len() < 3 {
        return None;
    }
    let n = idx.len() as f64;
    let c = idx.iter().fold(Vector3::zeros(), |a, &i| a + pts[i].coords) / n;
    let mut m = Matrix3::zeros();
    for &i in idx {
        let d = pts[i].coords - c;
        m += d * d.transpose();
    }
    m /= n;
    let e = SymmetricEigen::new(m);
    let mut order = [0usize, 1, 2];
    order.sort_by(|a, b| e.eigenvalues[*a].total_cmp(&e.eigenvalues[*b]));
    let vals = order.map(|k| e.eigenvalues[k]);
    let vecs = order.map(|k| e.eigenvectors.column(k).into_owned());
    Some((Point3::from(c), vals, vecs))
}

/// Least-squares plane of `pts[idx]`.
pub fn fit(pts: &[Point3<f64>], idx: &[usize]) -> Option<Plane> {
    let (c, _, v) = moments(pts, idx)?;
    let n = v[0].normalize();
    n.iter().all(|x| x.is_finite()).then(|| Plane { normal: n, d: -n.dot(&c.coords) })
}

/// The best plane of `pts[cand]` by inlier count over `iterations` random triples, refitted (twice) on its inliers.
pub fn ransac<R: Rng>(
    pts: &[Point3<f64>],
    cand: &[usize],
    threshold: f64,
    iterations: usize,
    rng: &mut R,
) -> Option<(Plane, Vec<usize>)> {
    if cand.len() < 3 {
        return None;
    }
    let mut best: Option<(Plane, usize)> = None;
    for _ in 0..iterations {
        let a = pts[cand[rng.random_range(0..cand.len())]];
        let b = pts[cand[rng.random_range(0..cand.len())]];
        let c = pts[cand[rng.random_range(0..cand.len())]];
        let n = (b - a).cross(&(c - a));
        let norm = n.norm();
        if norm < 1e-9 {
            continue;
        }
        let n = n / norm;
        let pl = Plane { normal: n, d: -n.dot(&a.coords) };
        let count = cand.iter().filter(|&&i| pl.distance(&pts[i]).abs() < threshold).count();
        if best.is_none_or(|(_, k)| count > k) {
            best = Some((pl, count));
        }
    }
    let (mut pl, _) = best?;
    for _ in 0..2 {
        let inl: Vec<usize> = cand.iter().copied().filter(|&i| pl.distance(&pts[i]).abs() < threshold).collect();
        pl = fit(pts, &inl)?;
    }
    let inl = cand.iter().copied().filter(|&i| pl.distance(&pts[i]).abs() < threshold).collect();
    Some((pl, inl))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn ransac_finds_the_plane_among_outliers() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut pts = Vec::new();
        for i in 0..400 {
            let (u, v) = ((i % 20) as f64 * 0.05, (i / 20) as f64 * 0.05);
            pts.push(Point3::new(u, v, 0.3 * u - 0.2 * v + 1.0 + 0.002 * rng.random::<f64>()));
        }
        for _ in 0..200 {
            pts.push(Point3::new(rng.random(), rng.random(), rng.random::<f64>() * 3.0));
        }
        let cand: Vec<usize> = (0..pts.len()).collect();
        let (pl, inl) = ransac(&pts, &cand, 0.01, 100, &mut rng).unwrap();
        let want = Vector3::new(0.3, -0.2, -1.0).normalize();
        assert!(pl.normal.dot(&want).abs() > 0.9999, "{:?}", pl.normal);
        assert!(inl.len() >= 400 && inl.len() < 430, "{}", inl.len());
    }
}
