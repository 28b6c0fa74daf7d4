//! Edges of one frame of a spinning LiDAR, along its rings (scan lines). Such a frame is too sparse for voxel
//! planes meeting in lines (a few points per plane pair), but every ring is a dense profile: a jump in range between
//! neighbouring returns is an object's outline (depth-discontinuity edge; the near side is the edge, the far side
//! is background seen past it), and a jump in intensity on a continuous surface is a painted line or a change of
//! material (lane markings, signs). The rings come from the points' elevation angles, which cluster around the
//! lasers' fixed elevations; a cloud whose elevations do not cluster (a Livox rosette, an accumulated cloud) has no
//! rings, and the plane features apply instead. Each edge point gets its direction from its neighbours on the
//! adjacent rings (the principal axis of the nearby edge points of the same kind); lone points are dropped.

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Point3, SymmetricEigen, Vector3};
use rayon::prelude::*;

use crate::cloud::Cloud;
use crate::config::RingConfig;
use crate::features::{EdgeKind, EdgePoint};

/// The points of each ring, sorted by azimuth (indices into the cloud); empty when the cloud has no rings. The
/// laser index decides when every point has one ([`Cloud::has_rings`]: a `ring`/`line` field, KITTI's read-out
/// order); otherwise the elevations must cluster.
pub fn rings(cloud: &Cloud, cfg: &RingConfig) -> Vec<Vec<usize>> {
    let n = cloud.points.len();
    if n < 1000 {
        return Vec::new();
    }
    let az = |i: usize| f64::from(cloud.points[i].y).atan2(f64::from(cloud.points[i].x));
    if cloud.has_rings() {
        let mut by: std::collections::BTreeMap<u16, Vec<usize>> = std::collections::BTreeMap::new();
        for (i, p) in cloud.points.iter().enumerate() {
            by.entry(p.ring).or_default().push(i);
        }
        // A short piece (a laser cut at the scan's start) is still a ring; only a handful of returns is not.
        return by
            .into_values()
            .filter(|g| g.len() >= cfg.min_ring_points.min(100))
            .map(|mut g| {
                g.sort_by(|&a, &b| az(a).total_cmp(&az(b)));
                g
            })
            .collect();
    }
    let elev = |i: usize| {
        let p = &cloud.points[i];
        f64::from(p.z).atan2(f64::from(p.x).hypot(f64::from(p.y))).to_degrees()
    };
    let mut order: Vec<(f64, usize)> = (0..n).map(|i| (elev(i), i)).collect();
    order.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut groups: Vec<Vec<usize>> = vec![vec![order[0].1]];
    for w in order.windows(2) {
        if w[1].0 - w[0].0 > cfg.ring_gap_deg {
            groups.push(Vec::new());
        }
        if let Some(g) = groups.last_mut() {
            g.push(w[1].1);
        }
    }
    let min_pts = cfg.min_ring_points;
    let in_rings: usize = groups.iter().filter(|g| g.len() >= min_pts).map(|g| g.len()).sum();
    let count = groups.iter().filter(|g| g.len() >= min_pts).count();
    if count < cfg.min_rings || (in_rings as f64) < 0.9 * n as f64 {
        return Vec::new();
    }
    groups
        .into_iter()
        .filter(|g| g.len() >= min_pts)
        .map(|mut g| {
            g.sort_by(|&a, &b| az(a).total_cmp(&az(b)));
            g
        })
        .collect()
}

/// Depth-discontinuity and intensity edges along the rings (see the module docs).
pub fn ring_edges(cloud: &Cloud, rings: &[Vec<usize>], cfg: &RingConfig) -> Vec<EdgePoint> {
    let pt = |i: usize| cloud.points[i].p();
    let range = |i: usize| pt(i).coords.norm();
    let inten = |i: usize| f64::from(cloud.points[i].intensity);
    let raw: Vec<(Point3<f64>, EdgeKind)> = rings
        .par_iter()
        .flat_map_iter(|ring| {
            let m = ring.len();
            let az = |i: usize| azimuth(cloud, i);
            // Typical azimuth step of this ring: neighbours farther apart than a few steps are a gap, not an edge.
            let step = median_azimuth_step(cloud, ring);
            let mut out = Vec::new();
            if step <= 0.0 {
                return out;
            }
            let jumps: Vec<f64> = (0..m.saturating_sub(1))
                .map(|k| {
                    let (a, b) = (ring[k], ring[k + 1]);
                    let (ra, rb) = (range(a), range(b));
                    let continuous = (ra - rb).abs() < cfg.continuity_ratio * ra.min(rb) + 0.05;
                    if az(b) - az(a) > 3.0 * step || !continuous {
                        return 0.0;
                    }
                    // Two returns a side against noise.
                    let side = |ks: [usize; 2]| ks.iter().map(|&k| inten(ring[k])).sum::<f64>() / 2.0;
                    if k == 0 || k + 2 >= m {
                        return 0.0;
                    }
                    (side([k + 1, k + 2]) - side([k - 1, k])).abs()
                })
                .collect();
            for k in 0..m.saturating_sub(1) {
                let (a, b) = (ring[k], ring[k + 1]);
                let (ra, rb) = (range(a), range(b));
                if ra.min(rb) > cfg.max_range_m || ra.min(rb) < cfg.min_range_m || az(b) - az(a) > 3.0 * step {
                    continue;
                }
                if (ra - rb).abs() > cfg.depth_jump_m + cfg.depth_jump_ratio * ra.min(rb) {
                    // The outline lies between the last return on the object and the first past it: half a
                    // step out from the near return, at its range.
                    let (near, far) = if ra < rb { (pt(a), pt(b)) } else { (pt(b), pt(a)) };
                    let far_at_near = far.coords * (near.coords.norm() / far.coords.norm());
                    out.push((Point3::from(0.5 * (near.coords + far_at_near)), EdgeKind::Geometric));
                } else if jumps[k] > cfg.intensity_jump
                    && (k == 0 || jumps[k] >= jumps[k - 1])
                    && (k + 1 >= jumps.len() || jumps[k] > jumps[k + 1])
                {
                    out.push((Point3::from((pt(a).coords + pt(b).coords) * 0.5), EdgeKind::Intensity));
                }
            }
            out
        })
        .collect();
    // Directions from the neighbours of the same kind (the edge runs across the rings).
    let mut edges = Vec::new();
    for kind in [EdgeKind::Geometric, EdgeKind::Intensity] {
        let pts: Vec<Point3<f64>> = raw.iter().filter(|r| r.1 == kind).map(|r| r.0).collect();
        if pts.len() < 3 {
            continue;
        }
        let arr: Vec<[f64; 3]> = pts.iter().map(|p| [p.x, p.y, p.z]).collect();
        let Ok(tree) = ImmutableKdTree::<f64, 3>::new_from_slice(&arr) else { continue };
        let k = std::num::NonZero::new(8).unwrap_or(std::num::NonZero::<usize>::MIN);
        let found: Vec<EdgePoint> = pts
            .par_iter()
            .filter_map(|p| {
                let radius = cfg.neighbour_radius_m + cfg.neighbour_radius_ratio * p.coords.norm();
                let nn = tree.query(&[p.x, p.y, p.z]).nearest_n::<SquaredEuclidean<f64>>(k).execute();
                let near: Vec<Vector3<f64>> =
                    nn.iter().filter(|r| r.distance <= radius * radius).map(|r| pts[r.item as usize].coords).collect();
                if near.len() < 3 {
                    return None;
                }
                let c = near.iter().sum::<Vector3<f64>>() / near.len() as f64;
                let s = near.iter().fold(nalgebra::Matrix3::zeros(), |acc, q| acc + (q - c) * (q - c).transpose());
                let e = SymmetricEigen::new(s);
                let mut ord = [0usize, 1, 2];
                ord.sort_by(|&a, &b| e.eigenvalues[b].total_cmp(&e.eigenvalues[a]));
                let (l0, l1) = (e.eigenvalues[ord[0]], e.eigenvalues[ord[1]]);
                if l0 <= 0.0 || l1 > l0 / cfg.min_linearity {
                    return None;
                }
                let dir = e.eigenvectors.column(ord[0]).normalize();
                Some(EdgePoint { p: *p, dir, kind })
            })
            .collect();
        edges.extend(found);
    }
    edges
}

/// Azimuth of point `i` about the sensor's z axis [rad].
pub(crate) fn azimuth(cloud: &Cloud, i: usize) -> f64 {
    f64::from(cloud.points[i].y).atan2(f64::from(cloud.points[i].x))
}

/// The median azimuth step between neighbours along `ring` (0 when the ring has no forward step).
pub(crate) fn median_azimuth_step(cloud: &Cloud, ring: &[usize]) -> f64 {
    let mut steps: Vec<f64> =
        ring.windows(2).map(|w| azimuth(cloud, w[1]) - azimuth(cloud, w[0])).filter(|d| *d > 0.0).collect();
    steps.sort_by(f64::total_cmp);
    steps.get(steps.len() / 2).copied().unwrap_or(0.0)
}
