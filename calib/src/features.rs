//! LiDAR edge features from the dense cloud (the humanoid paper §2.2.2–2.3):
//!
//! - geometric edges: the cloud is cut into voxels; RANSAC fits up to a few planes in each; two planes whose normals
//!   are 30°–150° apart meet in a line, and the line is kept where *both* planes have points next to it
//!   (depth-continuous edges: no foreground bleeding as with depth-discontinuity edges), sampled along the line;
//! - intensity edges: large planes are found by RANSAC over the whole cloud and split into connected pieces; each is
//!   rendered into a virtual intensity image by a virtual camera at the LiDAR origin looking at the piece, with the
//!   adaptive resolution and focal length of Eq. 3–4 (first projection with θ_c = θ_l, then re-centred and narrowed
//!   to the piece); a neighbourhood outlier filter, hole filling, Gaussian smoothing (Eq. 2, as a normalised
//!   convolution inside the footprint), Canny, and the removal of the piece's own outline leave the reflectance
//!   texture, whose edge pixels are cast back onto the plane.
//!
//! The virtual camera sits at the LiDAR, not at the current extrinsic's camera: the features are a property of the
//! surfaces, computed once, and the LiDAR viewpoint is where the sampling is even.

use std::collections::HashMap;

use nalgebra::{Matrix3, Point3, Rotation3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::CalibError;
use crate::cloud::Cloud;
use crate::config::{CalibConfig, GeometricConfig, IntensityConfig, RingMode};
use crate::edges2d::{canny, chamfer};
use crate::plane::{self, Plane};

/// Where an edge point came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EdgeKind {
    Geometric,
    Intensity,
}

/// A point on a LiDAR edge, in the LiDAR frame, with the edge's unit direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EdgePoint {
    pub p: Point3<f64>,
    pub dir: Vector3<f64>,
    pub kind: EdgeKind,
}

/// What [`extract_features`] found.
#[derive(Debug, Clone, Default)]
pub struct LidarFeatures {
    pub edges: Vec<EdgePoint>,
    pub geometric: usize,
    pub intensity: usize,
    /// Voxels with at least one plane, and plane pairs that formed an edge.
    pub voxel_planes: usize,
    pub edge_lines: usize,
    /// Large planes used for intensity images.
    pub large_planes: usize,
    /// Rings found (ring features of a spinning LiDAR's frame; 0 = plane features).
    pub rings: usize,
    /// A thinned copy of the cloud for the camera-side occlusion test.
    pub occluders: Vec<Point3<f32>>,
    /// Ring clouds with `dense.enabled`: the weighted depth and intensity steps the dense mode scores
    /// ([`crate::dense`]); empty otherwise (the point-to-line solver runs).
    pub dense: Vec<crate::dense::DensePoint>,
    /// The unit the cloud's intensities came in; the thresholds apply after scaling them to 0–255.
    pub intensity_unit: Option<crate::cloud::IntensityUnit>,
}

type Key = (i32, i32, i32);

fn voxel_key(p: &Point3<f64>, size: f64) -> Key {
    ((p.x / size).floor() as i32, (p.y / size).floor() as i32, (p.z / size).floor() as i32)
}

fn seed_of(k: Key) -> u64 {
    (k.0 as i64 as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (k.1 as i64 as u64).wrapping_mul(0xBF58_476D_1CE4_E5B9)
        ^ (k.2 as i64 as u64).wrapping_mul(0x94D0_49BB_1331_11EB)
}

/// Edges of the dense cloud; an error when it yields none (no planes, or no two planes meeting).
pub fn extract_features(cloud: &Cloud, cfg: &CalibConfig, with_intensity: bool) -> Result<LidarFeatures, CalibError> {
    if cloud.len() < 100 {
        return Err(CalibError::NoLidarEdges { reason: format!("{} points: too few for any plane", cloud.len()) });
    }
    let (cloud, unit) = cloud.normalised();
    let mut f = extract_normalised(&cloud, cfg, with_intensity)?;
    f.intensity_unit = Some(unit);
    Ok(f)
}

fn extract_normalised(cloud: &Cloud, cfg: &CalibConfig, with_intensity: bool) -> Result<LidarFeatures, CalibError> {
    let pts: Vec<Point3<f64>> = cloud.points.iter().map(|p| p.p()).collect();
    if cfg.rings.mode != RingMode::Off {
        let rings = crate::rings::rings(cloud, &cfg.rings);
        if rings.is_empty() && cfg.rings.mode == RingMode::On {
            return Err(CalibError::NoLidarEdges {
                reason: format!(
                    "rings.mode = \"on\" but the {} points carry no laser index (`ring`/`line` field) and their \
                     elevations do not form ≥ {} rings (gaps of {}°)",
                    pts.len(),
                    cfg.rings.min_rings,
                    cfg.rings.ring_gap_deg
                ),
            });
        }
        if !rings.is_empty() {
            let mut edges = crate::rings::ring_edges(cloud, &rings, &cfg.rings);
            if !with_intensity {
                edges.retain(|e| e.kind == EdgeKind::Geometric);
            }
            let geometric = edges.iter().filter(|e| e.kind == EdgeKind::Geometric).count();
            if edges.is_empty() {
                return Err(CalibError::NoLidarEdges {
                    reason: format!("no edges in {} points along {} rings", pts.len(), rings.len()),
                });
            }
            let dense = if cfg.dense.enabled {
                let mut d = cfg.dense.clone();
                if !with_intensity {
                    d.intensity_weight = 0.0;
                }
                crate::dense::ring_discontinuities(cloud, &rings, &d)
            } else {
                Vec::new()
            };
            return Ok(LidarFeatures {
                geometric,
                intensity: edges.len() - geometric,
                rings: rings.len(),
                dense,
                edges,
                occluders: pts.iter().map(|p| p.cast::<f32>()).collect(),
                ..Default::default()
            });
        }
    }
    let (geo, voxel_planes, edge_lines) = geometric_edges(&pts, &cfg.geometric);
    let mut f = LidarFeatures { geometric: geo.len(), voxel_planes, edge_lines, edges: geo, ..Default::default() };
    if with_intensity && cfg.intensity.enabled {
        let (ie, planes) = intensity_edges(cloud, &pts, &cfg.intensity);
        f.intensity = ie.len();
        f.large_planes = planes;
        f.edges.extend(ie);
    }
    let stride = (pts.len() / 150_000).max(1);
    f.occluders = pts.iter().step_by(stride).map(|p| p.cast::<f32>()).collect();
    if f.edges.is_empty() {
        return Err(CalibError::NoLidarEdges {
            reason: format!(
                "no edges in {} points: {} voxels held a plane, {} plane pairs met at {}–{}°, {} large planes for intensity",
                pts.len(),
                voxel_planes,
                edge_lines,
                cfg.geometric.min_angle_deg,
                cfg.geometric.max_angle_deg,
                f.large_planes
            ),
        });
    }
    Ok(f)
}

// ------------------------------------------------------------------------------------------------ geometric

fn geometric_edges(pts: &[Point3<f64>], cfg: &GeometricConfig) -> (Vec<EdgePoint>, usize, usize) {
    let mut voxels: HashMap<Key, Vec<usize>> = HashMap::new();
    for (i, p) in pts.iter().enumerate() {
        voxels.entry(voxel_key(p, cfg.voxel_m)).or_default().push(i);
    }
    let mut keys: Vec<(Key, Vec<usize>)> =
        voxels.into_iter().filter(|(_, v)| v.len() >= cfg.min_voxel_points).collect();
    keys.sort_by_key(|(k, _)| *k);
    let per_voxel: Vec<(Vec<EdgePoint>, usize, usize)> =
        keys.par_iter().map(|(k, idx)| voxel_edges(pts, *k, idx, cfg)).collect();
    let mut out = Vec::new();
    let (mut vp, mut lines) = (0, 0);
    for (e, p, l) in per_voxel {
        out.extend(e);
        vp += usize::from(p > 0);
        lines += l;
    }
    (out, vp, lines)
}

fn voxel_edges(pts: &[Point3<f64>], key: Key, idx: &[usize], cfg: &GeometricConfig) -> (Vec<EdgePoint>, usize, usize) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed_of(key));
    let mut remaining: Vec<usize> = idx.to_vec();
    let mut planes: Vec<(Plane, Vec<usize>)> = Vec::new();
    let mut tries = 0;
    while planes.len() < cfg.max_planes_per_voxel
        && remaining.len() >= cfg.min_plane_points
        && tries < 2 * cfg.max_planes_per_voxel
    {
        tries += 1;
        let Some((pl, inl)) = plane::ransac(pts, &remaining, cfg.ransac_threshold_m, cfg.ransac_iterations, &mut rng)
        else {
            break;
        };
        if inl.len() < cfg.min_plane_points {
            break;
        }
        let set: std::collections::HashSet<usize> = inl.iter().copied().collect();
        remaining.retain(|i| !set.contains(i));
        // A plane must be a surface, not a line of points (the rosette can leave thin stripes in a voxel).
        if let Some((_, ev, _)) = plane::moments(pts, &inl)
            && ev[1] < (0.03 * cfg.voxel_m).powi(2)
        {
            continue;
        }
        planes.push((pl, inl));
    }
    let mut out = Vec::new();
    let mut lines = 0;
    let cos_min = cfg.min_angle_deg.to_radians().cos();
    let cos_max = cfg.max_angle_deg.to_radians().cos();
    let lo = Vector3::new(key.0 as f64, key.1 as f64, key.2 as f64) * cfg.voxel_m;
    let centre = lo + Vector3::repeat(0.5 * cfg.voxel_m);
    for a in 0..planes.len() {
        for b in a + 1..planes.len() {
            let (pa, ia) = &planes[a];
            let (pb, ib) = &planes[b];
            let c = pa.normal.dot(&pb.normal);
            if !(c <= cos_min && c >= cos_max) {
                continue;
            }
            let line = |pa: &Plane, pb: &Plane| -> Option<(Vector3<f64>, Vector3<f64>)> {
                let d = pa.normal.cross(&pb.normal).normalize();
                // The line point nearest the voxel centre: n_a·x = -d_a, n_b·x = -d_b, d·x = d·centre.
                let m = Matrix3::from_rows(&[pa.normal.transpose(), pb.normal.transpose(), d.transpose()]);
                let mi = m.try_inverse()?;
                Some((d, mi * Vector3::new(-pa.d, -pb.d, d.dot(&centre))))
            };
            let Some((d, x0)) = line(pa, pb) else { continue };
            // Support of a plane next to the line: its points within the band that lie clearly off the other
            // plane (points near the line are inliers of both planes, and would let the line run on where only
            // one surface exists).
            let band = cfg.edge_band_m.max(2.0 * cfg.ransac_threshold_m);
            let bins_of = |inl: &[usize], other: &Plane| -> HashMap<i64, ()> {
                let mut h = HashMap::new();
                for &i in inl {
                    let v = pts[i].coords - x0;
                    let s = v.dot(&d);
                    let off = other.distance(&pts[i]).abs();
                    if (v - d * s).norm() < band && off > cfg.ransac_threshold_m {
                        h.insert((s / cfg.edge_sample_m).floor() as i64, ());
                    }
                }
                h
            };
            let (ha, hb) = (bins_of(ia, pb), bins_of(ib, pa));
            let near = |h: &HashMap<i64, ()>, k: i64| (k - 2..=k + 2).any(|j| h.contains_key(&j));
            let mut keep: Vec<i64> =
                ha.keys().chain(hb.keys()).copied().filter(|k| near(&ha, *k) && near(&hb, *k)).collect();
            keep.sort_unstable();
            keep.dedup();
            // Runs of consecutive bins (gaps of ≤ 2 bins bridged) long enough to be an edge.
            let mut runs: Vec<(i64, i64)> = Vec::new();
            for k in keep {
                match runs.last_mut() {
                    Some(r) if k - r.1 <= 3 => r.1 = k,
                    _ => runs.push((k, k)),
                }
            }
            let mut any = false;
            for (s0, s1) in runs {
                if ((s1 - s0 + 1) as f64) * cfg.edge_sample_m < cfg.min_edge_length_m {
                    continue;
                }
                for k in s0..=s1 {
                    let p = x0 + d * ((k as f64 + 0.5) * cfg.edge_sample_m);
                    // Inside the voxel (with a small margin): the neighbour voxel owns the rest of the line.
                    let inside = (0..3).all(|j| p[j] >= lo[j] - 0.01 && p[j] <= lo[j] + cfg.voxel_m + 0.01);
                    if inside {
                        out.push(EdgePoint { p: Point3::from(p), dir: d, kind: EdgeKind::Geometric });
                        any = true;
                    }
                }
            }
            lines += usize::from(any);
        }
    }
    (out, planes.len(), lines)
}

// ------------------------------------------------------------------------------------------------ intensity

/// Large planes over the whole cloud, split into connected pieces (indices into `pts`).
fn large_planes(pts: &[Point3<f64>], cfg: &IntensityConfig) -> Vec<(Plane, Vec<usize>)> {
    let mut rng = ChaCha8Rng::seed_from_u64(0x1a7e_5e17);
    let mut free: Vec<bool> = vec![true; pts.len()];
    let mut out = Vec::new();
    let cell = 0.1f64;
    for _ in 0..cfg.max_planes * 2 {
        if out.len() >= cfg.max_planes {
            break;
        }
        let avail: Vec<usize> = (0..pts.len()).filter(|i| free[*i]).collect();
        if avail.len() < cfg.min_plane_points {
            break;
        }
        let stride = (avail.len() / 40_000).max(1);
        let sample: Vec<usize> = avail.iter().step_by(stride).copied().collect();
        let Some((pl, _)) = plane::ransac(pts, &sample, cfg.plane_threshold_m, 300, &mut rng) else { break };
        let inl: Vec<usize> =
            avail.iter().copied().filter(|&i| pl.distance(&pts[i]).abs() < cfg.plane_threshold_m).collect();
        if inl.len() < cfg.min_plane_points {
            break;
        }
        for &i in &inl {
            free[i] = false;
        }
        // Connected pieces on a grid in the plane.
        let helper = if pl.normal.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
        let u = helper.cross(&pl.normal).normalize();
        let v = pl.normal.cross(&u);
        let mut cells: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
        for &i in &inl {
            let c = pts[i].coords;
            cells.entry(((c.dot(&u) / cell).floor() as i64, (c.dot(&v) / cell).floor() as i64)).or_default().push(i);
        }
        let mut label: HashMap<(i64, i64), usize> = HashMap::new();
        let keys: Vec<(i64, i64)> = cells.keys().copied().collect();
        let mut n_labels = 0;
        for k in keys {
            if label.contains_key(&k) {
                continue;
            }
            let mut stack = vec![k];
            label.insert(k, n_labels);
            while let Some(c) = stack.pop() {
                for dx in -1..=1 {
                    for dy in -1..=1 {
                        let nb = (c.0 + dx, c.1 + dy);
                        if cells.contains_key(&nb) && !label.contains_key(&nb) {
                            label.insert(nb, n_labels);
                            stack.push(nb);
                        }
                    }
                }
            }
            n_labels += 1;
        }
        let mut pieces: Vec<(usize, Vec<usize>)> = (0..n_labels).map(|_| (0, Vec::new())).collect();
        for (k, idx) in &cells {
            let l = label[k];
            pieces[l].0 += 1;
            pieces[l].1.extend(idx);
        }
        for (ncells, idx) in pieces {
            if idx.len() >= cfg.min_plane_points / 2 && ncells as f64 * cell * cell >= cfg.min_plane_area_m2 {
                let refit = plane::fit(pts, &idx).unwrap_or(pl);
                out.push((refit, idx));
            }
        }
    }
    out
}

/// Median angular spacing of neighbouring points as seen from the LiDAR (for the automatic virtual pixel).
fn angular_spacing(pts: &[Point3<f64>]) -> f64 {
    use kiddo::{ImmutableKdTree, SquaredEuclidean};
    let stride = (pts.len() / 20_000).max(1);
    let dirs: Vec<[f64; 3]> = pts
        .iter()
        .step_by(stride)
        .filter(|p| p.coords.norm() > 0.1)
        .map(|p| {
            let d = p.coords.normalize();
            [d.x, d.y, d.z]
        })
        .collect();
    if dirs.len() < 10 {
        return 0.2f64.to_radians();
    }
    // Every point of the cloud in the tree; sampled queries.
    let all: Vec<[f64; 3]> = pts
        .iter()
        .filter(|p| p.coords.norm() > 0.1)
        .map(|p| {
            let d = p.coords.normalize();
            [d.x, d.y, d.z]
        })
        .collect();
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(&all).expect("finite directions");
    let mut d: Vec<f64> = dirs
        .iter()
        .map(|q| {
            let r = tree.query(q).nearest_n::<SquaredEuclidean<f64>>(std::num::NonZero::new(2).expect("2")).execute();
            r.get(1).map(|x| x.distance.sqrt()).unwrap_or(0.0)
        })
        .filter(|x| *x > 1e-7)
        .collect();
    if d.is_empty() {
        return 0.2f64.to_radians();
    }
    d.sort_by(f64::total_cmp);
    d[d.len() / 2]
}

fn intensity_edges(cloud: &Cloud, pts: &[Point3<f64>], cfg: &IntensityConfig) -> (Vec<EdgePoint>, usize) {
    let planes = large_planes(pts, cfg);
    if planes.is_empty() {
        return (Vec::new(), 0);
    }
    // A virtual pixel twice the median spacing: most pixels then hold a point.
    let pixel =
        if cfg.virtual_pixel_deg > 0.0 { cfg.virtual_pixel_deg.to_radians() } else { 2.0 * angular_spacing(pts) };
    let theta_l = cfg.lidar_fov_deg.to_radians();
    let psi_l = theta_l / pixel;
    // A plane around a spinning LiDAR (the road) spans all azimuths: one virtual camera cannot hold it, so pieces
    // are cut into 60° azimuth sectors first.
    let sector = 60f64.to_radians();
    let mut views: Vec<(Plane, Vec<usize>)> = Vec::new();
    for (pl, idx) in &planes {
        if cfg.lidar_fov_deg <= 120.0 {
            // A forward-looking LiDAR (Mid-70: 70.4°): one virtual camera holds any plane it sees.
            views.push((*pl, idx.clone()));
            continue;
        }
        let mut by: HashMap<i64, Vec<usize>> = HashMap::new();
        for &i in idx {
            by.entry((pts[i].y.atan2(pts[i].x) / sector).floor() as i64).or_default().push(i);
        }
        let mut keys: Vec<i64> = by.keys().copied().collect();
        keys.sort_unstable();
        for k in keys {
            let v = by.remove(&k).unwrap_or_default();
            if v.len() >= cfg.min_plane_points / 4 {
                views.push((*pl, v));
            }
        }
    }
    let edges: Vec<Vec<EdgePoint>> =
        views.par_iter().map(|(pl, idx)| plane_intensity_edges(cloud, pts, pl, idx, psi_l, theta_l, cfg)).collect();
    (edges.concat(), planes.len())
}

/// The virtual camera: rotation (camera axes in the LiDAR frame), focal length, principal point, size.
struct VirtualCamera {
    r: Rotation3<f64>,
    f: f64,
    cx: f64,
    cy: f64,
}

fn look_rotation(z: Vector3<f64>) -> Rotation3<f64> {
    let z = z.normalize();
    let helper = if z.z.abs() < 0.9 { Vector3::z() } else { Vector3::x() };
    let x = helper.cross(&z).normalize();
    let y = z.cross(&x);
    Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]))
}

fn plane_intensity_edges(
    cloud: &Cloud,
    pts: &[Point3<f64>],
    pl: &Plane,
    idx: &[usize],
    psi_l: f64,
    theta_l: f64,
    cfg: &IntensityConfig,
) -> Vec<EdgePoint> {
    // First projection: θ_c = θ_l, ψ_c = ψ_l (Eq. 3–4), looking at the centroid.
    let c = idx.iter().fold(Vector3::zeros(), |a, &i| a + pts[i].coords) / idx.len() as f64;
    let r0 = look_rotation(c);
    let mut lo = [f64::MAX; 2];
    let mut hi = [f64::MIN; 2];
    let max_tan = 80f64.to_radians().tan();
    for &i in idx {
        let q = r0.inverse() * pts[i].coords;
        if q.z <= 1e-3 {
            continue;
        }
        let (x, y) = (q.x / q.z, q.y / q.z);
        if x.abs() > max_tan || y.abs() > max_tan {
            continue;
        }
        lo = [lo[0].min(x), lo[1].min(y)];
        hi = [hi[0].max(x), hi[1].max(y)];
    }
    if lo[0] >= hi[0] || lo[1] >= hi[1] {
        return Vec::new();
    }
    // Re-centre on the footprint and narrow the field of view to it; keep the angular resolution.
    let mid = Vector3::new(0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), 1.0);
    let r = r0 * look_rotation(mid);
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    let proj: Vec<Option<(f64, f64)>> = idx
        .iter()
        .map(|&i| {
            let q = r.inverse() * pts[i].coords;
            (q.z > 1e-3 && (q.x / q.z).abs() < max_tan && (q.y / q.z).abs() < max_tan).then(|| (q.x / q.z, q.y / q.z))
        })
        .collect();
    for (x, y) in proj.iter().flatten() {
        lo = [lo[0].min(*x), lo[1].min(*y)];
        hi = [hi[0].max(*x), hi[1].max(*y)];
    }
    let half = [(hi[0].max(-lo[0])).atan(), (hi[1].max(-lo[1])).atan()];
    let theta_c = 2.0 * half[0].max(half[1]);
    let psi_c = psi_l.min(psi_l * theta_c / theta_l);
    let f = psi_c / (2.0 * (theta_c / 2.0).tan());
    let w = ((2.0 * f * half[0].tan()).ceil() as usize + 3).min(3000);
    let h = ((2.0 * f * half[1].tan()).ceil() as usize + 3).min(3000);
    let cam = VirtualCamera { r, f, cx: (w as f64 - 1.0) / 2.0, cy: (h as f64 - 1.0) / 2.0 };
    if w < 8 || h < 8 {
        return Vec::new();
    }
    // Mean intensity per pixel.
    let mut sum = vec![0f32; w * h];
    let mut cnt = vec![0u16; w * h];
    for (k, pr) in proj.iter().enumerate() {
        let Some((x, y)) = pr else { continue };
        let (u, v) = ((cam.f * x + cam.cx).round(), (cam.f * y + cam.cy).round());
        if u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
            continue;
        }
        let j = v as usize * w + u as usize;
        sum[j] += cloud.points[idx[k]].intensity;
        cnt[j] = cnt[j].saturating_add(1);
    }
    let mut img: Vec<f32> = sum.iter().zip(&cnt).map(|(s, n)| if *n > 0 { s / f32::from(*n) } else { 0.0 }).collect();
    let mut filled: Vec<bool> = cnt.iter().map(|n| *n > 0).collect();
    // Neighbourhood outlier filter: isolated pixels, and pixels far from their neighbours' median, go.
    let mut keep = filled.clone();
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if !filled[i] {
                continue;
            }
            let mut nb = [0f32; 8];
            let mut n = 0;
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                    if (dx, dy) == (0, 0) || xx < 0 || yy < 0 || xx >= w as i64 || yy >= h as i64 {
                        continue;
                    }
                    let k = yy as usize * w + xx as usize;
                    if filled[k] {
                        nb[n] = img[k];
                        n += 1;
                    }
                }
            }
            if n == 0 {
                keep[i] = false;
                continue;
            }
            let s = &mut nb[..n];
            s.sort_by(f32::total_cmp);
            let med = s[n / 2];
            // Outliers only where the neighbours agree with each other (not across a texture edge).
            let spread = s[n - 1] - s[0];
            if n >= 3 && (img[i] - med).abs() > cfg.outlier_threshold as f32 && spread < cfg.outlier_threshold as f32 {
                keep[i] = false;
            }
        }
    }
    filled = keep;
    // Fill holes (pixels the rosette skipped) from their neighbours: two passes.
    for _ in 0..cfg.fill_passes {
        let mut next = filled.clone();
        let mut next_img = img.clone();
        for y in 1..h.saturating_sub(1) {
            for x in 1..w.saturating_sub(1) {
                let i = y * w + x;
                if filled[i] {
                    continue;
                }
                let (mut s, mut n) = (0f32, 0);
                for k in [i - w - 1, i - w, i - w + 1, i - 1, i + 1, i + w - 1, i + w, i + w + 1] {
                    if filled[k] {
                        s += img[k];
                        n += 1;
                    }
                }
                if n >= 3 {
                    next[i] = true;
                    next_img[i] = s / n as f32;
                }
            }
        }
        filled = next;
        img = next_img;
    }
    let e = canny(&img, w, h, cfg.sigma_px, cfg.canny_low, cfg.canny_high, cfg.min_contour_px, Some(&filled));
    // The piece's own outline: edges within the margin of an empty pixel (or the image border) are dropped.
    let empty: Vec<bool> = filled.iter().map(|f| !f).collect();
    let dist = chamfer(&empty, w, h);
    let margin = (cfg.boundary_margin_px + cfg.sigma_px) as f32;
    let ray = |u: f64, v: f64| cam.r * Vector3::new((u - cam.cx) / cam.f, (v - cam.cy) / cam.f, 1.0);
    let hit = |d: Vector3<f64>| -> Option<Vector3<f64>> {
        let den = pl.normal.dot(&d);
        if den.abs() < 1e-6 {
            return None;
        }
        let t = -pl.d / den;
        (t > 0.0).then(|| d * t)
    };
    // Each edge point onto the line through its neighbours along the contour: averages the sub-pixel noise of a
    // sparse virtual image down by the square root of the neighbours.
    let smoothed = smooth_along_lines(&e.points, 8.0);
    let mut out = Vec::new();
    for (k, p) in smoothed.iter().enumerate() {
        let Some(p) = p else { continue };
        let (u, v) = (f64::from(p[0]), f64::from(p[1]));
        let (iu, iv) = (u.round().clamp(0.0, w as f64 - 1.0) as usize, v.round().clamp(0.0, h as f64 - 1.0) as usize);
        let (x, y) = (iu.min(w - 1), iv.min(h - 1));
        if dist[y * w + x] < margin || x < 2 || y < 2 || x + 2 >= w || y + 2 >= h {
            continue;
        }
        let t = e.tangents[k];
        let (Some(a), Some(b)) = (hit(ray(u, v)), hit(ray(u + f64::from(t[0]), v + f64::from(t[1])))) else { continue };
        let dir = b - a;
        if dir.norm() < 1e-9 {
            continue;
        }
        out.push(EdgePoint { p: Point3::from(a), dir: dir.normalize(), kind: EdgeKind::Intensity });
    }
    out
}

/// Moves every point onto the least-squares line of the points within `radius`; `None` where they do not form a
/// line (corners, blobs).
pub fn smooth_along_lines(points: &[[f32; 2]], radius: f32) -> Vec<Option<[f32; 2]>> {
    use kiddo::{ImmutableKdTree, SquaredEuclidean};
    if points.is_empty() {
        return Vec::new();
    }
    let tree: ImmutableKdTree<f32, 2> = ImmutableKdTree::new_from_slice(points).expect("finite points");
    points
        .iter()
        .map(|p| {
            let nb = tree.query(p).within::<SquaredEuclidean<f32>>(radius * radius).execute();
            if nb.len() < 4 {
                return None;
            }
            let n = nb.len() as f32;
            let (mut mx, mut my) = (0f32, 0f32);
            for r in &nb {
                let q = points[r.item as usize];
                mx += q[0];
                my += q[1];
            }
            let (mx, my) = (mx / n, my / n);
            let (mut sxx, mut sxy, mut syy) = (0f32, 0f32, 0f32);
            for r in &nb {
                let q = points[r.item as usize];
                let (dx, dy) = (q[0] - mx, q[1] - my);
                sxx += dx * dx;
                sxy += dx * dy;
                syy += dy * dy;
            }
            // Eigenvalues of the 2×2 scatter.
            let tr = sxx + syy;
            let det = sxx * syy - sxy * sxy;
            let disc = (0.25 * tr * tr - det).max(0.0).sqrt();
            let (l1, l0) = (0.5 * tr + disc, 0.5 * tr - disc);
            if l1 <= 0.0 || l0 / l1 > 0.05 {
                return None;
            }
            // Direction of the largest eigenvalue.
            let (dx, dy) = if sxy.abs() > 1e-9 {
                (l1 - syy, sxy)
            } else if sxx >= syy {
                (1.0, 0.0)
            } else {
                (0.0, 1.0)
            };
            let norm = (dx * dx + dy * dy).sqrt();
            let (dx, dy) = (dx / norm, dy / norm);
            let t = (p[0] - mx) * dx + (p[1] - my) * dy;
            Some([mx + t * dx, my + t * dy])
        })
        .collect()
}
