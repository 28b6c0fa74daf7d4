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

/// `floor(v)` as an integer without the libm call (baseline x86-64 has no rounding instruction; this runs
/// several times a point). Saturates like `as` for values beyond the i64 range; callers pass finite values.
#[inline]
pub fn floor_i64(v: f64) -> i64 {
    let i = v as i64;
    i - i64::from((i as f64) > v)
}

/// The voxel key of a point for a voxel size given by its inverse.
#[inline]
pub fn key_of(p: &Vector3<f64>, inv: f64) -> u64 {
    pack(floor_i64(p.x * inv), floor_i64(p.y * inv), floor_i64(p.z * inv))
}

/// Cells a block edge (a power of two): the map stores 4 × 4 × 4 cells a hash entry, so that the 27 cells around
/// a point are found with 1–8 hash lookups (3.4 on average) instead of 27, in memory that sits together.
const BLOCK_SHIFT: i64 = 2;
const BLOCK: i64 = 1 << BLOCK_SHIFT;
const BLOCK_MASK: i64 = BLOCK - 1;
const BLOCK_CELLS: usize = (BLOCK * BLOCK * BLOCK) as usize;

/// A map cell: the running mean of its points (kept as the mean so that queries do not divide); `n == 0` is empty.
/// f32 keeps a block in 1 KiB (world coordinates within the local region: µm resolution).
#[derive(Debug, Clone, Copy, Default)]
struct Cell {
    mean: [f32; 3],
    n: u32,
}

impl Cell {
    #[inline]
    fn mean(&self) -> Vector3<f64> {
        Vector3::new(f64::from(self.mean[0]), f64::from(self.mean[1]), f64::from(self.mean[2]))
    }
}

#[derive(Debug, Clone)]
struct Block {
    cells: [Cell; BLOCK_CELLS],
    used: u32,
}

#[inline]
fn slot(x: i64, y: i64, z: i64) -> usize {
    (((x & BLOCK_MASK) << (2 * BLOCK_SHIFT)) | ((y & BLOCK_MASK) << BLOCK_SHIFT) | (z & BLOCK_MASK)) as usize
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
    blocks: KeyMap<Box<Block>>,
    cells: usize,
}

impl VoxelMap {
    pub fn new(voxel: f64, cap: usize) -> VoxelMap {
        VoxelMap { voxel, inv: 1.0 / voxel, cap: cap.max(1) as u32, blocks: KeyMap::default(), cells: 0 }
    }

    /// Occupied cells.
    pub fn len(&self) -> usize {
        self.cells
    }

    pub fn is_empty(&self) -> bool {
        self.cells == 0
    }

    pub fn coords(&self, p: &Vector3<f64>) -> (i64, i64, i64) {
        (floor_i64(p.x * self.inv), floor_i64(p.y * self.inv), floor_i64(p.z * self.inv))
    }

    /// The means of the (up to 27) cells around cell `(x, y, z)`, appended to `out`: every point in that cell
    /// searches the same cells, so a frame gathers them once a cell, not once a point; a block is looked up once.
    pub fn gather(&self, (x, y, z): (i64, i64, i64), out: &mut Vec<Vector3<f64>>) {
        for bx in (x - 1) >> BLOCK_SHIFT..=(x + 1) >> BLOCK_SHIFT {
            let xs = (x - 1).max(bx << BLOCK_SHIFT)..=(x + 1).min((bx << BLOCK_SHIFT) + BLOCK_MASK);
            for by in (y - 1) >> BLOCK_SHIFT..=(y + 1) >> BLOCK_SHIFT {
                let ys = (y - 1).max(by << BLOCK_SHIFT)..=(y + 1).min((by << BLOCK_SHIFT) + BLOCK_MASK);
                for bz in (z - 1) >> BLOCK_SHIFT..=(z + 1) >> BLOCK_SHIFT {
                    let Some(b) = self.blocks.get(&pack(bx, by, bz)) else { continue };
                    let zs = (z - 1).max(bz << BLOCK_SHIFT)..=(z + 1).min((bz << BLOCK_SHIFT) + BLOCK_MASK);
                    for cx in xs.clone() {
                        for cy in ys.clone() {
                            for cz in zs.clone() {
                                let c = &b.cells[slot(cx, cy, cz)];
                                if c.n > 0 {
                                    out.push(c.mean());
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// Adds world points to their cells' means (cells at the cap are left as they are).
    pub fn insert(&mut self, points: impl IntoIterator<Item = Vector3<f64>>) {
        let (inv, cap) = (self.inv, self.cap);
        let blocks = &mut self.blocks;
        let mut added = 0;
        let mut cur: Option<(u64, &mut Block)> = None;
        for p in points {
            let (x, y, z) = (floor_i64(p.x * inv), floor_i64(p.y * inv), floor_i64(p.z * inv));
            let key = pack(x >> BLOCK_SHIFT, y >> BLOCK_SHIFT, z >> BLOCK_SHIFT);
            // Consecutive points of a scan mostly fall into the same block: skip the lookup then.
            if cur.as_ref().map(|c| c.0) != Some(key) {
                let b = blocks
                    .entry(key)
                    .or_insert_with(|| Box::new(Block { cells: [Cell::default(); BLOCK_CELLS], used: 0 }));
                cur = Some((key, b.as_mut()));
            }
            let Some((_, b)) = cur.as_mut() else { continue };
            let c = &mut b.cells[slot(x, y, z)];
            if c.n == 0 {
                b.used += 1;
                added += 1;
            }
            if c.n < cap {
                c.n += 1;
                let k = 1.0 / c.n as f32;
                for a in 0..3 {
                    c.mean[a] += (p[a] as f32 - c.mean[a]) * k;
                }
            }
        }
        self.cells += added;
    }

    /// Drops the cells whose mean is farther than `radius` from `center`.
    pub fn retain_near(&mut self, center: &Vector3<f64>, radius: f64) {
        let r2 = radius * radius;
        let mut removed = 0;
        self.blocks.retain(|_, b| {
            for c in b.cells.iter_mut().filter(|c| c.n > 0) {
                if (c.mean() - center).norm_squared() > r2 {
                    *c = Cell::default();
                    b.used -= 1;
                    removed += 1;
                }
            }
            b.used > 0
        });
        self.cells -= removed;
    }

    /// All cell means within `radius` of `center`.
    pub fn points_near(&self, center: &Vector3<f64>, radius: f64) -> Vec<Point3<f32>> {
        let r2 = radius * radius;
        self.blocks
            .values()
            .flat_map(|b| b.cells.iter())
            .filter(|c| c.n > 0 && (c.mean() - center).norm_squared() <= r2)
            .map(|c| Point3::new(c.mean[0], c.mean[1], c.mean[2]))
            .collect()
    }

    /// Up to `k` nearest cell means within `max_dist` of `p`, searched in the 27 cells around it, nearest first.
    /// Writes into `out` (cleared) and returns how many were found.
    pub fn knn(&self, p: &Vector3<f64>, k: usize, max_dist: f64, out: &mut Vec<(f64, Vector3<f64>)>) -> usize {
        let mut cands = Vec::with_capacity(27);
        self.gather(self.coords(p), &mut cands);
        knn_among(&cands, p, k, max_dist, out)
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
    ) -> Option<Plane> {
        let mut cands = Vec::with_capacity(27);
        self.gather(self.coords(p), &mut cands);
        plane_among(&cands, p, k, min_pts, max_dist, fit_threshold)
    }

    pub fn voxel(&self) -> f64 {
        self.voxel
    }
}

/// Up to `k` of `cands` nearest to `p` within `max_dist`, nearest first, into `out` (cleared); returns the count.
pub fn knn_among(
    cands: &[Vector3<f64>],
    p: &Vector3<f64>,
    k: usize,
    max_dist: f64,
    out: &mut Vec<(f64, Vector3<f64>)>,
) -> usize {
    out.clear();
    if k == 0 {
        return 0;
    }
    let max2 = max_dist * max_dist;
    for m in cands {
        let d2 = (m - p).norm_squared();
        if d2 > max2 || (out.len() == k && d2 >= out[k - 1].0) {
            continue;
        }
        let at = out.partition_point(|e| e.0 <= d2);
        if out.len() == k {
            out.pop();
        }
        out.insert(at, (d2, *m));
    }
    out.len()
}

/// The plane through the `k` of `cands` nearest to `p` (see [`VoxelMap::plane_near`]). Works on the stack: the
/// candidates are at most the 27 cells around a point, and this runs once a point and iteration.
pub fn plane_among(
    cands: &[Vector3<f64>],
    p: &Vector3<f64>,
    k: usize,
    min_pts: usize,
    max_dist: f64,
    fit_threshold: f64,
) -> Option<Plane> {
    let max2 = max_dist * max_dist;
    // The k nearest, kept sorted by insertion (k ≤ 27 is small: cheaper than a selection over all candidates).
    let k = k.clamp(1, 27);
    let mut near = [(0.0f64, 0u8); 27];
    let mut n = 0;
    for (j, m) in cands.iter().enumerate().take(27) {
        let d2 = (m - p).norm_squared();
        if d2 > max2 || (n == k && d2 >= near[n - 1].0) {
            continue;
        }
        let mut at = n.min(k - 1);
        while at > 0 && near[at - 1].0 > d2 {
            near[at] = near[at - 1];
            at -= 1;
        }
        near[at] = (d2, j as u8);
        n = (n + 1).min(k);
    }
    if n < min_pts.max(3) {
        return None;
    }
    let sel = &near[..n];
    let plane = fit_plane(sel.iter().map(|e| &cands[usize::from(e.1)]))?;
    // A line of points (a rosette petal of a sparse map) has no defined normal: demand a 2-D spread.
    if plane.eig[1] < MIN_PLANARITY * plane.eig[2] {
        return None;
    }
    let mut ss = 0.0;
    let mut spread = 0.0;
    for (d2, j) in sel {
        let e = plane.normal.dot(&cands[usize::from(*j)]) + plane.d;
        if e.abs() > fit_threshold {
            return None;
        }
        ss += e * e;
        spread += d2.sqrt();
    }
    let nf = n as f64;
    Some(Plane { rms: (ss / nf).sqrt(), spread: spread / nf, ..plane })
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
    fn blocked_cells_match_a_brute_force_neighbourhood() {
        // Points on both sides of zero (negative block coordinates) and across block edges.
        let mut pts = Vec::new();
        let mut s = 12345u64;
        let mut rnd = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        for _ in 0..3000 {
            pts.push(Vector3::new(rnd() * 2.4 - 1.2, rnd() * 2.4 - 1.2, rnd() * 1.2 - 0.6));
        }
        let mut map = VoxelMap::new(0.15, 3);
        map.insert(pts.iter().copied());
        // Every occupied cell once: the count is the number of distinct cells.
        let mut keys: Vec<(i64, i64, i64)> = pts.iter().map(|p| map.coords(p)).collect();
        keys.sort_unstable();
        keys.dedup();
        assert_eq!(map.len(), keys.len());
        for q in pts.iter().step_by(37) {
            let c = map.coords(q);
            let mut got = Vec::new();
            map.gather(c, &mut got);
            let near: Vec<_> = keys
                .iter()
                .filter(|k| (k.0 - c.0).abs() <= 1 && (k.1 - c.1).abs() <= 1 && (k.2 - c.2).abs() <= 1)
                .collect();
            assert_eq!(got.len(), near.len(), "cell {c:?}");
            for m in &got {
                assert!(near.contains(&&map.coords(m)), "{m} not around {c:?}");
            }
        }
        let before = map.len();
        map.retain_near(&Vector3::zeros(), 0.5);
        assert!(map.len() < before && !map.is_empty());
        assert_eq!(map.points_near(&Vector3::zeros(), 10.0).len(), map.len());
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
        let pl = map.plane_near(&Vector3::new(0.02, 0.03, 1.01), 5, 5, 1.0, 0.05).expect("plane");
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
        assert!(corner.plane_near(&Vector3::new(0.0, 0.2, 0.0), 8, 5, 1.0, 0.02).is_none());
        corner.retain_near(&Vector3::zeros(), 0.2);
        assert!(corner.len() < 10);
    }
}
