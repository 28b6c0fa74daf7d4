//! Dense, correspondence-free alignment for one frame of a spinning LiDAR (Levinson & Thrun, "Automatic Online
//! Calibration of Cameras and Lasers", RSS 2013). A single ring frame gives only a few hundred edge points in the
//! camera's view, and an outdoor image is full of clutter (foliage): nearest-edge matching (Eq. 5–6) locks on to the
//! wrong edges and pulls the pose. Here no point is matched to anything: every depth discontinuity along a ring
//! votes with a weight `X = jump^γ` for the image's edge strength where it projects, on an inverse distance
//! transform of the image's edges, `D = α E + (1−α) max_q E(q) · γ'^‖p−q‖∞` (a blurred edge map that keeps the
//! strongest nearby edge); the score `J(T) = Σ X_i D(π(T p_i))` is maximised by a local grid search (every ±step
//! combination of the searched parameters: 26 neighbours for the rotation, 3⁵ − 1 or 3⁶ − 1 with the translation)
//! with shrinking steps and a shrinking reach γ' (coarse to fine). The IDT's local mean is subtracted, so clutter
//! (bright everywhere) scores ≈ 0 on average instead of attracting the points.
//! The depth edges are placed half a ring step out from the near return, at its range (as in [`crate::rings`]):
//! the near return lies up to a step inside the object's outline, a bias of up to a step's pixels otherwise.

use msgs::CameraIntrinsics;
use nalgebra::{Isometry3, Point3, UnitQuaternion, Vector3, Vector6};
use rayon::prelude::*;

use crate::cloud::Cloud;
use crate::config::DenseConfig;
use crate::io::Gray;
use crate::solve::Projector;

/// One weighted LiDAR point of the score.
#[derive(Debug, Clone, Copy)]
pub struct DensePoint {
    pub p: Point3<f64>,
    pub w: f64,
}

/// Depth discontinuities along the rings, weighted by `min(jump, cap)^γ` (the near side, half a step out).
pub fn ring_discontinuities(cloud: &Cloud, rings: &[Vec<usize>], cfg: &DenseConfig) -> Vec<DensePoint> {
    let pt = |i: usize| cloud.points[i].p();
    let az = |i: usize| crate::rings::azimuth(cloud, i);
    rings
        .par_iter()
        .flat_map_iter(|ring| {
            let step = crate::rings::median_azimuth_step(cloud, ring);
            let mut out = Vec::new();
            if step <= 0.0 {
                return out;
            }
            let m = ring.len();
            let inten = |k: usize| f64::from(cloud.points[ring[k]].intensity);
            let range = |k: usize| pt(ring[k]).coords.norm();
            // Intensity step between the two returns either side of the pair (k, k+1), on a continuous surface.
            let ijump = |k: usize| -> f64 {
                if k == 0 || k + 2 >= m {
                    return 0.0;
                }
                let rs = [range(k - 1), range(k), range(k + 1), range(k + 2)];
                let (lo, hi) = rs.iter().fold((f64::MAX, 0f64), |(l, h), r| (l.min(*r), h.max(*r)));
                if hi - lo > cfg.continuity_ratio * lo + 0.05 || az(ring[k + 2]) - az(ring[k - 1]) > 5.0 * step {
                    return 0.0;
                }
                ((inten(k + 1) + inten(k + 2)) - (inten(k - 1) + inten(k))).abs() / 2.0
            };
            let ij: Vec<f64> =
                if cfg.intensity_weight > 0.0 { (0..m.saturating_sub(1)).map(ijump).collect() } else { Vec::new() };
            for (k, w) in ring.windows(2).enumerate() {
                let (a, b) = (pt(w[0]), pt(w[1]));
                let (ra, rb) = (a.coords.norm(), b.coords.norm());
                let near_r = ra.min(rb);
                // A gap in the ring (no return: sky, glass) is no outline.
                if az(w[1]) - az(w[0]) > 3.0 * step || near_r < cfg.min_range_m || near_r > cfg.max_range_m {
                    continue;
                }
                let jump = (ra - rb).abs();
                if let Some(&j) = ij.get(k)
                    && j > cfg.min_intensity_jump
                    && (k == 0 || j >= ij[k - 1])
                    && (k + 1 >= ij.len() || j > ij[k + 1])
                {
                    out.push(DensePoint {
                        p: Point3::from(0.5 * (a.coords + b.coords)),
                        w: cfg.intensity_weight * (j.min(cfg.intensity_scale) / cfg.intensity_scale).powf(cfg.gamma),
                    });
                    continue;
                }
                if jump < cfg.min_jump_m + cfg.min_jump_ratio * near_r {
                    continue;
                }
                let (near, far) = if ra < rb { (a, b) } else { (b, a) };
                let far_at_near = far.coords * (near_r / far.coords.norm());
                out.push(DensePoint {
                    p: Point3::from(0.5 * (near.coords + far_at_near)),
                    w: jump.min(cfg.max_jump_m).powf(cfg.gamma),
                });
            }
            out
        })
        .collect()
}

/// The image side: the edge map `E` (the largest absolute difference to the 8 neighbours of the lightly blurred
/// grey image, as in the paper) and its inverse distance transforms, one per reach `γ'`.
pub struct DenseImage {
    pub width: usize,
    pub height: usize,
    pub edge: Vec<f32>,
}

impl DenseImage {
    pub fn new(gray: &Gray, cfg: &DenseConfig) -> DenseImage {
        let (w, h) = (gray.width, gray.height);
        let img: Vec<f32> = gray.data.iter().map(|&v| f32::from(v)).collect();
        let img = if cfg.blur_px > 0.0 { crate::edges2d::gaussian_blur(&img, w, h, cfg.blur_px, None) } else { img };
        let mut edge = vec![0f32; w * h];
        edge.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            if y == 0 || y + 1 >= h {
                return;
            }
            for (x, e) in row.iter_mut().enumerate().take(w - 1).skip(1) {
                let c = img[y * w + x];
                let mut m = 0f32;
                for dy in [-1isize, 0, 1] {
                    for dx in [-1isize, 0, 1] {
                        let q = img[(y as isize + dy) as usize * w + (x as isize + dx) as usize];
                        m = m.max((q - c).abs());
                    }
                }
                *e = m;
            }
        });
        DenseImage { width: w, height: h, edge }
    }

    /// `D = α E + (1−α) max_q E(q) γ'^‖p−q‖∞`: two raster passes of max-propagation (exact for the chessboard
    /// distance).
    pub fn idt(&self, alpha: f64, decay: f64) -> Vec<f32> {
        let (w, h) = (self.width, self.height);
        let g = decay as f32;
        let mut m = self.edge.clone();
        for y in 0..h {
            for x in 0..w {
                let mut v = m[y * w + x];
                if x > 0 {
                    v = v.max(g * m[y * w + x - 1]);
                }
                if y > 0 {
                    let up = (y - 1) * w;
                    v = v.max(g * m[up + x]);
                    if x > 0 {
                        v = v.max(g * m[up + x - 1]);
                    }
                    if x + 1 < w {
                        v = v.max(g * m[up + x + 1]);
                    }
                }
                m[y * w + x] = v;
            }
        }
        for y in (0..h).rev() {
            for x in (0..w).rev() {
                let mut v = m[y * w + x];
                if x + 1 < w {
                    v = v.max(g * m[y * w + x + 1]);
                }
                if y + 1 < h {
                    let dn = (y + 1) * w;
                    v = v.max(g * m[dn + x]);
                    if x > 0 {
                        v = v.max(g * m[dn + x - 1]);
                    }
                    if x + 1 < w {
                        v = v.max(g * m[dn + x + 1]);
                    }
                }
                m[y * w + x] = v;
            }
        }
        let a = alpha as f32;
        self.edge.iter().zip(&m).map(|(e, d)| a * e + (1.0 - a) * d).collect()
    }

    /// The IDT less its local mean over a `(2r+1)²` window: clutter (foliage, fences) is bright everywhere, and
    /// without this a shift that moves points onto it scores as well as alignment; with it a cluttered patch
    /// scores ≈ 0 on average and only an edge that stands out of its surroundings counts.
    pub fn idt_contrast(&self, alpha: f64, decay: f64, r: usize) -> Vec<f32> {
        let d = self.idt(alpha, decay);
        if r == 0 {
            return d;
        }
        let (w, h) = (self.width, self.height);
        // Integral image (f64: 2.3 M pixels of sums).
        let mut ii = vec![0f64; (w + 1) * (h + 1)];
        for y in 0..h {
            let mut row = 0f64;
            for x in 0..w {
                row += f64::from(d[y * w + x]);
                ii[(y + 1) * (w + 1) + x + 1] = ii[y * (w + 1) + x + 1] + row;
            }
        }
        let mut out = vec![0f32; w * h];
        out.par_chunks_mut(w).enumerate().for_each(|(y, o)| {
            let (y0, y1) = (y.saturating_sub(r), (y + r + 1).min(h));
            for (x, v) in o.iter_mut().enumerate() {
                let (x0, x1) = (x.saturating_sub(r), (x + r + 1).min(w));
                let s = ii[y1 * (w + 1) + x1] - ii[y0 * (w + 1) + x1] - ii[y1 * (w + 1) + x0] + ii[y0 * (w + 1) + x0];
                let n = ((y1 - y0) * (x1 - x0)) as f64;
                *v = d[y * w + x] - (s / n) as f32;
            }
        });
        out
    }
}

/// The score `J(T) = Σ w D(π(T p))`, bilinear in the map (so sub-pixel moves count).
pub fn score(points: &[DensePoint], t: &Isometry3<f64>, proj: &Projector, map: &[f32], w: usize) -> f64 {
    let h = map.len() / w.max(1);
    points
        .par_iter()
        .map(|d| {
            let pc = t * d.p;
            let Some(uv) = proj.project(&pc.coords) else { return 0.0 };
            if !(uv.x >= 0.0 && uv.y >= 0.0 && uv.x < (w - 1) as f64 && uv.y < (h - 1) as f64) {
                return 0.0;
            }
            let (x0, y0) = (uv.x.floor() as usize, uv.y.floor() as usize);
            let (fx, fy) = ((uv.x - x0 as f64) as f32, (uv.y - y0 as f64) as f32);
            let i = y0 * w + x0;
            let v = map[i] * (1.0 - fx) * (1.0 - fy)
                + map[i + 1] * fx * (1.0 - fy)
                + map[i + w] * (1.0 - fx) * fy
                + map[i + w + 1] * fx * fy;
            d.w * f64::from(v)
        })
        .sum()
}

/// Left perturbation in the camera frame: rotation about the camera centre by `x[0..3]`, then a shift `x[3..6]`.
fn perturb(t: &Isometry3<f64>, x: &Vector6<f64>) -> Isometry3<f64> {
    let dr = UnitQuaternion::from_scaled_axis(Vector3::new(x[0], x[1], x[2]));
    Isometry3::from_parts((dr * t.translation.vector + Vector3::new(x[3], x[4], x[5])).into(), dr * t.rotation)
}

/// The outcome of one dense search.
#[derive(Debug, Clone)]
pub struct DenseOutcome {
    pub t: Isometry3<f64>,
    /// The score at the end on the finest map, and the start's score on it.
    pub score: f64,
    pub initial_score: f64,
    /// Share of the finest-step neighbours that score below the result (Levinson & Thrun's "F": 1 at a strict
    /// local maximum).
    pub peak_share: f64,
    /// Grid moves made, over all levels.
    pub moves: usize,
}

/// The map of one level. The reach `1/(1−γ')` is capped at a twelfth of the image's short side: a reach made for
/// a 1200-row image would blur a 375-row one (KITTI's) across its height, and its background window would be
/// larger than the image, so the coarse levels would pull the points off instead of towards the edges.
fn frame_map(image: &DenseImage, cfg: &DenseConfig, decay: f64) -> Vec<f32> {
    let short = image.width.min(image.height) as f64;
    let reach = (1.0 / (1.0 - decay).max(1e-3)).min((short / 12.0).max(2.0));
    let r = (cfg.background_reach * reach).round() as usize;
    image.idt_contrast(cfg.alpha, 1.0 - 1.0 / reach, r)
}

/// One frame's share of the score: its points in reach of its image, and its image's maps per level.
pub struct DenseFrame {
    pub points: Vec<DensePoint>,
    // Shared with the subsets of the basin test (the maps are the large part).
    maps: std::sync::Arc<Vec<Vec<f32>>>,
}

/// The search state shared by the starts: per frame (one for a single scan; several scans, each with its own
/// image, for one extrinsic) the points in reach of the image and the maps per level. The score is summed over
/// the frames, so structure that lines up in every frame outvotes what lines up in one by chance.
pub struct DenseProblem<'a> {
    pub frames: Vec<DenseFrame>,
    pub proj: Projector,
    width: usize,
    cfg: &'a DenseConfig,
}

impl<'a> DenseProblem<'a> {
    /// Keeps the points that project within a margin of the image at `around` (the search moves ≤ a few degrees).
    pub fn new(
        points: &[DensePoint],
        image: &DenseImage,
        cam: &CameraIntrinsics,
        around: &Isometry3<f64>,
        cfg: &'a DenseConfig,
    ) -> DenseProblem<'a> {
        DenseProblem::multi(&[(points, image)], cam, around, cfg)
    }

    /// Several frames of one rig (the same camera model, each scan with its own image).
    pub fn multi(
        frames: &[(&[DensePoint], &DenseImage)],
        cam: &CameraIntrinsics,
        around: &Isometry3<f64>,
        cfg: &'a DenseConfig,
    ) -> DenseProblem<'a> {
        let proj = Projector::new(cam);
        let margin = -0.1 * cam.width.max(cam.height) as f64;
        let frames = frames
            .iter()
            .map(|(points, image)| {
                let points: Vec<DensePoint> = points
                    .iter()
                    .filter(|d| proj.project(&(around * d.p).coords).is_some_and(|uv| proj.inside(&uv, margin)))
                    .copied()
                    .collect();
                let maps = cfg.levels.iter().map(|l| frame_map(image, cfg, l.decay)).collect();
                DenseFrame { points, maps: std::sync::Arc::new(maps) }
            })
            .collect();
        DenseProblem { frames, proj, width: cam.width as usize, cfg }
    }

    /// The same problem on a subset of the points (`keep(frame, point)`), sharing the maps; for the basin test's
    /// held-out halves and the leave-one-frame-out spread.
    pub fn subset(&self, keep: impl Fn(usize, usize) -> bool) -> DenseProblem<'a> {
        let frames = self
            .frames
            .iter()
            .enumerate()
            .map(|(f, fr)| DenseFrame {
                points: fr.points.iter().enumerate().filter(|(i, _)| keep(f, *i)).map(|(_, p)| *p).collect(),
                maps: fr.maps.clone(),
            })
            .collect();
        DenseProblem { frames, proj: self.proj.clone(), width: self.width, cfg: self.cfg }
    }

    /// How much the score falls `deg` away about each camera axis (both ways, the smaller fall), as a share of
    /// the score at `t`, on the finest map: a peak that stands out, not a plateau.
    pub fn sharpness(&self, t: &Isometry3<f64>, deg: f64) -> [f64; 3] {
        let last = self.levels().saturating_sub(1);
        self.falls(t, |ax| Vector6::ith(ax, deg.to_radians()), |p| self.level_score(p, last))
    }

    /// How much the score falls when the camera is shifted `delta_m` along each camera axis (both ways, the
    /// smaller fall) with the rotation re-optimised on the two finest levels, as a share of the score at `t`: the
    /// translation's observability (a shift along the optical axis barely rescales a street's far edges, and a
    /// turn absorbs a shift across it for far points; what the turn cannot absorb is what the data says).
    pub fn translation_sharpness(&self, t: &Isometry3<f64>, delta_m: f64) -> [f64; 3] {
        let last = self.levels().saturating_sub(1);
        self.falls(t, |ax| Vector6::ith(3 + ax, delta_m), |p| self.search_from(p, last.saturating_sub(1), true).score)
    }

    /// The smaller fall of `probe` from the finest score at `t`, moving by ±`step(axis)`, for the three axes, as
    /// a share of that score.
    fn falls(
        &self,
        t: &Isometry3<f64>,
        step: impl Fn(usize) -> Vector6<f64>,
        probe: impl Fn(&Isometry3<f64>) -> f64,
    ) -> [f64; 3] {
        let s0 = self.level_score(t, self.levels().saturating_sub(1));
        std::array::from_fn(|ax| {
            let fall = [-1.0, 1.0].map(|sgn| s0 - probe(&perturb(t, &(step(ax) * sgn))));
            fall[0].min(fall[1]) / s0.abs().max(1e-9)
        })
    }

    /// Points in reach of the images, over all frames.
    pub fn points_len(&self) -> usize {
        self.frames.iter().map(|f| f.points.len()).sum()
    }

    fn levels(&self) -> usize {
        self.frames.first().map_or(0, |f| f.maps.len())
    }

    /// The summed score on map `level` (the finest past the last).
    fn level_score(&self, t: &Isometry3<f64>, level: usize) -> f64 {
        let level = level.min(self.levels().saturating_sub(1));
        self.frames.iter().map(|f| score(&f.points, t, &self.proj, &f.maps[level], self.width)).sum()
    }

    /// One frame's score on map `level`.
    pub fn frame_score(&self, frame: usize, t: &Isometry3<f64>, level: usize) -> f64 {
        let level = level.min(self.levels().saturating_sub(1));
        self.frames.get(frame).map_or(0.0, |f| score(&f.points, t, &self.proj, &f.maps[level], self.width))
    }

    /// The searched parameters: the rotation, and with `translation` the shift across the optical axis (camera
    /// x, y) and with `translation_along_axis` along it (z; a shift along the optical axis only rescales the
    /// image about its centre by δz/z, a fraction of a pixel for the far points of a street).
    fn dims(&self, translation_step: bool) -> Vec<usize> {
        let mut d = vec![0, 1, 2];
        if self.cfg.translation && translation_step {
            d.extend([3, 4]);
            if self.cfg.translation_along_axis {
                d.push(5);
            }
        }
        d
    }

    pub fn score_at(&self, t: &Isometry3<f64>, level: usize) -> f64 {
        self.level_score(t, level)
    }

    /// Local grid search from `start` through the levels (each: hill-climb over all ±step combinations until the
    /// centre is best). With `cfg.translation = false` only the rotation moves.
    pub fn search(&self, start: &Isometry3<f64>) -> DenseOutcome {
        self.search_from(start, 0, false)
    }

    /// [`DenseProblem::search`] from level `from_level` on; `rotation_only` keeps the translation.
    pub fn search_from(&self, start: &Isometry3<f64>, from_level: usize, rotation_only: bool) -> DenseOutcome {
        let cfg = self.cfg;
        let mut t = *start;
        let mut moves = 0;
        let last = self.levels().saturating_sub(1);
        for (li, level) in cfg.levels.iter().enumerate().skip(from_level.min(last)) {
            let (rs, ts) = (level.rotation_step_deg.to_radians(), level.translation_step_m);
            // A level without a translation step moves the rotation only (the coarse levels: far points see a
            // shift of centimetres as a rotation, and a coarse shift step only trades against the rotation).
            // Rotation and translation move as two blocks (every ±step combination within a block, the best
            // of both taken): 26 + 26 scores a move instead of the 728 of all six together, and the coupling
            // (a turn traded for a shift) is followed over successive moves.
            let dims = self.dims(ts > 0.0 && !rotation_only);
            let blocks: Vec<Vec<usize>> =
                [dims.iter().copied().filter(|&d| d < 3).collect(), dims.iter().copied().filter(|&d| d >= 3).collect()]
                    .into_iter()
                    .filter(|b: &Vec<usize>| !b.is_empty())
                    .collect();
            let moves_of: Vec<Vector6<f64>> = blocks
                .iter()
                .flat_map(|b| {
                    (1..3usize.pow(b.len() as u32)).map(move |mut c| {
                        let mut x = Vector6::zeros();
                        for &d in b {
                            let s = (c % 3) as f64 - 1.0;
                            c /= 3;
                            x[d] = s * if d < 3 { rs } else { ts };
                        }
                        x
                    })
                })
                .filter(|x| x.iter().any(|v| *v != 0.0))
                .collect();
            let mut best = self.level_score(&t, li);
            for _ in 0..cfg.max_moves {
                let cand: Vec<(f64, Isometry3<f64>)> = moves_of
                    .par_iter()
                    .map(|x| {
                        let tc = perturb(&t, x);
                        (self.level_score(&tc, li), tc)
                    })
                    .collect();
                let Some((s, tc)) = cand.into_iter().max_by(|a, b| a.0.total_cmp(&b.0)) else { break };
                if s <= best {
                    break;
                }
                best = s;
                t = tc;
                moves += 1;
            }
        }
        // The peak test on the finest map and step.
        let best = self.level_score(&t, last);
        let (rs, ts) =
            cfg.levels.last().map(|l| (l.rotation_step_deg.to_radians(), l.translation_step_m)).unwrap_or((0.0, 0.0));
        let mut below = 0usize;
        let mut total = 0usize;
        for d in self.dims(ts > 0.0 && !rotation_only) {
            for s in [-1.0, 1.0] {
                let mut x = Vector6::zeros();
                x[d] = s * if d < 3 { rs } else { ts };
                total += 1;
                if self.level_score(&perturb(&t, &x), last) < best {
                    below += 1;
                }
            }
        }
        DenseOutcome {
            t,
            score: best,
            initial_score: self.score_at(start, last),
            peak_share: below as f64 / total.max(1) as f64,
            moves,
        }
    }

    /// The global step: a grid of rotations about the camera centre (`±grid_deg` in `grid_step_deg` steps) scored
    /// on the coarsest map; the guess and the best distinct cells (≥ 2 steps apart) are each searched, and the
    /// highest final score wins. It agrees with the others when they end within `agree_deg`/`agree_m` of it.
    pub fn solve(&self, init: &Isometry3<f64>) -> DenseSolve {
        let cfg = self.cfg;
        let mut starts = vec![*init];
        if cfg.starts > 1 && cfg.grid_deg > 0.0 && cfg.grid_step_deg > 0.0 {
            let n = (cfg.grid_deg / cfg.grid_step_deg).floor() as i32;
            let step = cfg.grid_step_deg.to_radians();
            let cells: Vec<[i32; 3]> =
                (-n..=n).flat_map(|a| (-n..=n).flat_map(move |b| (-n..=n).map(move |c| [a, b, c]))).collect();
            let mut scored: Vec<([i32; 3], f64)> = cells
                .par_iter()
                .map(|c| {
                    let x = Vector6::new(c[0] as f64 * step, c[1] as f64 * step, c[2] as f64 * step, 0.0, 0.0, 0.0);
                    (*c, self.level_score(&perturb(init, &x), 0))
                })
                .collect();
            scored.sort_by(|a, b| b.1.total_cmp(&a.1));
            let mut picked: Vec<[i32; 3]> = Vec::new();
            for (c, _) in scored {
                if picked.len() + 1 >= cfg.starts {
                    break;
                }
                let far = |p: &[i32; 3]| (0..3).map(|i| (p[i] - c[i]).abs()).max().unwrap_or(0) >= 2;
                if c.iter().map(|v| v.abs()).max().unwrap_or(0) >= 2 && picked.iter().all(far) {
                    picked.push(c);
                }
            }
            starts.extend(picked.iter().map(|c| {
                perturb(init, &Vector6::new(c[0] as f64 * step, c[1] as f64 * step, c[2] as f64 * step, 0.0, 0.0, 0.0))
            }));
        }
        let outcomes: Vec<DenseOutcome> = starts.iter().map(|s| self.search(s)).collect();
        let best = (0..outcomes.len()).max_by(|&a, &b| outcomes[a].score.total_cmp(&outcomes[b].score)).unwrap_or(0);
        let t = outcomes[best].t;
        let agreeing = outcomes
            .iter()
            .filter(|o| {
                o.t.rotation.angle_to(&t.rotation).to_degrees() <= cfg.agree_deg
                    && (o.t.translation.vector - t.translation.vector).norm() <= cfg.agree_m
            })
            .count();
        DenseSolve { best, agreeing, outcomes }
    }
}

/// All starts of [`DenseProblem::solve`] and the winner.
#[derive(Debug, Clone)]
pub struct DenseSolve {
    pub outcomes: Vec<DenseOutcome>,
    pub best: usize,
    /// Starts ending within `agree_deg`/`agree_m` of the winner (itself included).
    pub agreeing: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_idt_decays_with_the_chessboard_distance_from_an_edge() {
        let (w, h) = (21, 15);
        let img = DenseImage {
            width: w,
            height: h,
            edge: {
                let mut e = vec![0f32; w * h];
                e[7 * w + 10] = 90.0;
                e
            },
        };
        let (alpha, decay) = (1.0 / 3.0, 0.9);
        let d = img.idt(alpha, decay);
        for (x, y) in [(10usize, 7usize), (11, 7), (13, 9), (4, 3), (0, 0), (20, 14)] {
            let dist = (x as i32 - 10).abs().max((y as i32 - 7).abs());
            let want = (1.0 - alpha) * 90.0 * decay.powi(dist) + if dist == 0 { alpha * 90.0 } else { 0.0 };
            assert!((f64::from(d[y * w + x]) - want).abs() < 1e-3, "({x}, {y}): {} vs {want}", d[y * w + x]);
        }
        // Less its local mean, a lone edge stands out and a uniform patch is zero.
        let c = img.idt_contrast(alpha, decay, 3);
        // (90 less a 7×7 mean of ≈48; three pixels out the decayed value is about its neighbourhood's mean.)
        assert!(c[7 * w + 10] > 30.0 && c[7 * w + 13].abs() < 3.0, "{} {}", c[7 * w + 10], c[7 * w + 13]);
        let flat = DenseImage { width: w, height: h, edge: vec![40.0; w * h] };
        assert!(flat.idt_contrast(alpha, decay, 3).iter().all(|v| v.abs() < 1e-3));
    }
}
