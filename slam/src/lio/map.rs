//! The incremental local map: a voxel hash of running point means (one centroid a cell, frozen after a cap so that
//! the map stops creeping), nearest-neighbour queries over the 27 cells around a point, plane fits, and a sliding
//! local region (cells far from the robot are dropped).

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use nalgebra::{Matrix3, Point3, Vector3};

/// A multiplicative hasher for packed voxel keys (the default SipHash is several times slower here).
#[derive(Default, Clone, Copy)]
pub struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 = (self.0.rotate_left(5) ^ u64::from(*b)).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
        }
    }
    fn write_u64(&mut self, k: u64) {
        // SplitMix64 finalizer: every key bit reaches the low bits the table indexes with (a plain multiply leaves
        // the x coordinate, packed high, out of them, and the table degenerates into long probe chains).
        let mut z = k ^ (k >> 30);
        z = z.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        self.0 = z ^ (z >> 31);
    }
}

pub type KeyMap<V> = HashMap<u64, V, BuildHasherDefault<KeyHasher>>;

/// Packs integer voxel coordinates (21 bits each, ±1 048 576 voxels) into one key.
pub fn pack(ix: i64, iy: i64, iz: i64) -> u64 {
    const M: i64 = (1 << 21) - 1;
    (((ix & M) as u64) << 42) | (((iy & M) as u64) << 21) | ((iz & M) as u64)
}

/// A map cell: the running mean of its points (kept as the mean so that queries do not divide).
#[derive(Debug, Clone, Copy)]
struct Cell {
    mean: Vector3<f64>,
    n: u32,
}

impl Cell {
    fn mean(&self) -> Vector3<f64> {
        self.mean
    }
}

/// Smallest ratio of the middle to the largest scatter eigenvalue for a plane (below: a line).
pub const MIN_PLANARITY: f64 = 0.1;

/// A fitted plane `n·x + d = 0` with the RMS distance of its support points.
#[derive(Debug, Clone, Copy)]
pub struct Plane {
    pub normal: Vector3<f64>,
    pub d: f64,
    pub rms: f64,
    /// Mean distance of the support points from the query (m).
    pub spread: f64,
    /// Eigenvalues of the support points' scatter, ascending (m²).
    pub eig: [f64; 3],
}

/// The local map.
#[derive(Debug, Clone)]
pub struct VoxelMap {
    voxel: f64,
    inv: f64,
    cap: u32,
    cells: KeyMap<Cell>,
}

impl VoxelMap {
    pub fn new(voxel: f64, cap: usize) -> VoxelMap {
        VoxelMap { voxel, inv: 1.0 / voxel, cap: cap.max(1) as u32, cells: KeyMap::default() }
    }

    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    fn coords(&self, p: &Vector3<f64>) -> (i64, i64, i64) {
        ((p.x * self.inv).floor() as i64, (p.y * self.inv).floor() as i64, (p.z * self.inv).floor() as i64)
    }

    /// Adds world points to their cells' means (cells at the cap are left as they are).
    pub fn insert(&mut self, points: impl IntoIterator<Item = Vector3<f64>>) {
        for p in points {
            let (x, y, z) = self.coords(&p);
            let c = self.cells.entry(pack(x, y, z)).or_insert(Cell { mean: Vector3::zeros(), n: 0 });
            if c.n < self.cap {
                c.n += 1;
                c.mean += (p - c.mean) / f64::from(c.n);
            }
        }
    }

    /// Drops the cells whose centre is farther than `radius` from `center`.
    pub fn retain_near(&mut self, center: &Vector3<f64>, radius: f64) {
        let r2 = radius * radius;
        self.cells.retain(|_, c| (c.mean() - center).norm_squared() <= r2);
    }

    /// All cell means within `radius` of `center`.
    pub fn points_near(&self, center: &Vector3<f64>, radius: f64) -> Vec<Point3<f32>> {
        let r2 = radius * radius;
        self.cells
            .values()
            .map(Cell::mean)
            .filter(|m| (m - center).norm_squared() <= r2)
            .map(|m| Point3::new(m.x as f32, m.y as f32, m.z as f32))
            .collect()
    }

    /// Up to `k` nearest cell means within `max_dist` of `p`, searched in the 27 cells around it, nearest first.
    /// Writes into `out` (cleared) and returns how many were found.
    pub fn knn(&self, p: &Vector3<f64>, k: usize, max_dist: f64, out: &mut Vec<(f64, Vector3<f64>)>) -> usize {
        out.clear();
        let (x, y, z) = self.coords(p);
        let max2 = max_dist * max_dist;
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(c) = self.cells.get(&pack(x + dx, y + dy, z + dz)) else { continue };
                    let m = c.mean;
                    let d2 = (m - p).norm_squared();
                    if d2 > max2 {
                        continue;
                    }
                    if out.len() == k && d2 >= out[k - 1].0 {
                        continue;
                    }
                    let at = out.partition_point(|e| e.0 <= d2);
                    if out.len() == k {
                        out.pop();
                    }
                    out.insert(at, (d2, m));
                }
            }
        }
        out.len()
    }

    /// The plane through the `k` nearest map points around `p`, if they are at least `min_pts` and all lie within
    /// `fit_threshold` of it.
    pub fn plane_near(
        &self,
        p: &Vector3<f64>,
        k: usize,
        min_pts: usize,
        max_dist: f64,
        fit_threshold: f64,
        scratch: &mut Vec<(f64, Vector3<f64>)>,
    ) -> Option<Plane> {
        if self.knn(p, k, max_dist, scratch) < min_pts {
            return None;
        }
        let plane = fit_plane(scratch.iter().map(|e| &e.1))?;
        // A line of points (a rosette petal of a sparse map) has no defined normal: demand a 2-D spread.
        if plane.eig[1] < MIN_PLANARITY * plane.eig[2] {
            return None;
        }
        let mut ss = 0.0;
        for (_, q) in scratch.iter() {
            let e = plane.normal.dot(q) + plane.d;
            if e.abs() > fit_threshold {
                return None;
            }
            ss += e * e;
        }
        let n = scratch.len() as f64;
        let spread = scratch.iter().map(|e| e.0.sqrt()).sum::<f64>() / n;
        Some(Plane { rms: (ss / n).sqrt(), spread, ..plane })
    }

    pub fn voxel(&self) -> f64 {
        self.voxel
    }
}

/// Least-squares plane (PCA: the normal is the eigenvector of the smallest eigenvalue of the scatter matrix).
pub fn fit_plane<'a>(pts: impl Iterator<Item = &'a Vector3<f64>> + Clone) -> Option<Plane> {
    let mut n = 0.0;
    let mut mean = Vector3::zeros();
    for p in pts.clone() {
        mean += p;
        n += 1.0;
    }
    if n < 3.0 {
        return None;
    }
    mean /= n;
    let mut c = Matrix3::zeros();
    for p in pts {
        let d = p - mean;
        c += d * d.transpose();
    }
    let (normal, eig) = smallest_eigenvector(&(c / n))?;
    Some(Plane { normal, d: -normal.dot(&mean), rms: 0.0, spread: 0.0, eig })
}

/// The unit eigenvector of the smallest eigenvalue of a symmetric 3×3 matrix, and the eigenvalues (ascending):
/// closed-form eigenvalues (trigonometric solution of the characteristic cubic), then the largest cross product of
/// two rows of `A − λI`.
pub fn smallest_eigenvector(a: &Matrix3<f64>) -> Option<(Vector3<f64>, [f64; 3])> {
    let p1 = a[(0, 1)].powi(2) + a[(0, 2)].powi(2) + a[(1, 2)].powi(2);
    let q = a.trace() / 3.0;
    let p2 = (a[(0, 0)] - q).powi(2) + (a[(1, 1)] - q).powi(2) + (a[(2, 2)] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    if !p.is_finite() || p < 1e-300 {
        return None; // isotropic (or degenerate to a point): no preferred normal
    }
    let b = (a - Matrix3::identity() * q) / p;
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    // Smallest eigenvalue.
    let lambda = q + 2.0 * p * (phi + 2.0 * std::f64::consts::PI / 3.0).cos();
    let largest = q + 2.0 * p * phi.cos();
    let middle = 3.0 * q - lambda - largest;
    let m = a - Matrix3::identity() * lambda;
    let (r0, r1, r2) = (m.row(0).transpose(), m.row(1).transpose(), m.row(2).transpose());
    let cands = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)];
    let best = cands.iter().max_by(|x, y| x.norm_squared().total_cmp(&y.norm_squared()))?;
    let nn = best.norm();
    (nn > 1e-300).then(|| (best / nn, [lambda, middle, largest]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::SymmetricEigen;

    #[test]
    fn smallest_eigenvector_matches_nalgebra() {
        let mats = [
            Matrix3::new(2.0, 0.3, 0.1, 0.3, 1.0, 0.05, 0.1, 0.05, 0.01),
            Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1e-6),
            Matrix3::new(0.5, 0.2, -0.3, 0.2, 0.8, 0.1, -0.3, 0.1, 0.9),
        ];
        for a in mats {
            let e = SymmetricEigen::new(a);
            let i = e.eigenvalues.imin();
            let want = e.eigenvectors.column(i).into_owned();
            let (got, eig) = smallest_eigenvector(&a).expect("well defined");
            let mut want_eig: Vec<f64> = e.eigenvalues.iter().copied().collect();
            want_eig.sort_by(f64::total_cmp);
            for (a, b) in eig.iter().zip(&want_eig) {
                assert!((a - b).abs() < 1e-9, "{eig:?} vs {want_eig:?}");
            }
            assert!(got.dot(&want).abs() > 1.0 - 1e-9, "{got} vs {want}");
        }
    }

    #[test]
    fn finds_a_plane_and_refuses_a_corner() {
        let mut map = VoxelMap::new(0.1, 10);
        let mut pts = Vec::new();
        for i in -10..10 {
            for j in -10..10 {
                pts.push(Vector3::new(f64::from(i) * 0.05, f64::from(j) * 0.05, 1.0));
            }
        }
        map.insert(pts);
        let mut s = Vec::new();
        let pl = map.plane_near(&Vector3::new(0.02, 0.03, 1.01), 5, 5, 1.0, 0.05, &mut s).expect("plane");
        assert!((pl.normal.z.abs() - 1.0).abs() < 1e-9);
        assert!((pl.normal.z + pl.d).abs() < 1e-9, "{pl:?}");
        // A corner: points on two perpendicular planes.
        let mut corner = VoxelMap::new(0.1, 10);
        let mut c = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                c.push(Vector3::new(f64::from(i) * 0.05, f64::from(j) * 0.05, 0.0));
                c.push(Vector3::new(0.0, f64::from(j) * 0.05, f64::from(i) * 0.05));
            }
        }
        corner.insert(c);
        assert!(corner.plane_near(&Vector3::new(0.0, 0.2, 0.0), 8, 5, 1.0, 0.02, &mut s).is_none());
        corner.retain_near(&Vector3::zeros(), 0.2);
        assert!(corner.len() < 10);
    }
}
