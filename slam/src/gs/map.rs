//! The map update (§3.5–3.6). For each mapped frame at its tracked pose:
//! 1. densify: new Gaussians where the map does not explain the pixels — silhouette below a threshold, or the map's
//!    depth behind `D_real` by more than k× the median depth error — at the back-projected `D_real` (holes filled
//!    from neighbours, then from the nearest data by push-pull), radius r = D/f (Eq. 24) times the sampling stride, the pixel's colour, mid opacity;
//! 2. optimise `L_map + α L_opacity + β (1 − SSIM)` (Eq. 19–23; L_map unmasked, plus L1 terms) with Adam on
//!    every parameter, cycling over the current frame and the selected keyframes: the most recent one and the one
//!    overlapping most with the current view (overlap: the share of the current frame's back-projected depth that
//!    lands inside the keyframe's image); the first `map.coarse_iterations` steps at half resolution
//!    (where that is at least `coarse_min_width` wide), and there the keyframes' steps at the resolution halved
//!    `map.keyframe_halvings` times;
//! 3. prune nearly transparent (o < τ) and oversized Gaussians;
//! 4. every n-th mapped frame becomes a keyframe;
//! 5. after the sequence, [`Mapper::refine`] optimises over all keyframes in turn (`map.final_iterations`).

use std::borrow::Cow;
use std::time::Instant;

use nalgebra::{Isometry3, Point3};

use super::frame::{Frame, fill_all, fill_holes};
use super::loss::{SsimScratch, SsimTarget, gradient_loss, l1_loss, ssim_loss_to};
use super::model::{GaussianGrads, Gaussians, MapOptimiser, sigmoid};
use super::render::{RenderLevel, RenderOutput, Renderer};
use super::{GsConfig, MapConfig};

/// A mapped frame kept for later optimisation.
#[derive(Debug, Clone)]
pub struct Keyframe {
    pub frame: Frame,
    pub t_camera_world: Isometry3<f64>,
}

/// What one map update did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MapStats {
    pub added: usize,
    pub pruned: usize,
    pub gaussians: usize,
    /// Keyframes optimised together with the current frame.
    pub keyframes_used: usize,
    /// Loss of the current frame at its first and last full-resolution step (NaN when every step is coarse).
    pub loss_first: f64,
    pub loss_last: f64,
    /// Steps that ran below full resolution (of `map.iterations`).
    pub coarse_steps: usize,
    pub ms_densify: f64,
    pub ms_optimise: f64,
    pub ms: f64,
}

/// The Gaussian map and its keyframes.
#[derive(Debug, Clone)]
pub struct Mapper {
    pub gaussians: Gaussians,
    pub keyframes: Vec<Keyframe>,
    pub renderer: Renderer,
    /// The optimiser's moments, one a Gaussian parameter, kept across updates (`map.keep_optimiser_state`).
    opt: MapOptimiser,
    mapped: usize,
}

/// The map loss of one view (Eq. 23 without the opacity term) and its pixel gradients.
/// `ssim`: the frame's prepared SSIM side (none when β = 0).
fn map_view_loss(
    out: &RenderOutput,
    frame: &Frame,
    ssim: Option<(&SsimTarget, &mut SsimScratch)>,
    cfg: &GsConfig,
    dl_c: &mut [f32],
    dl_d: &mut [f32],
) -> f64 {
    let mc = &cfg.map;
    let (w, h) = (out.width, out.height);
    dl_c.fill(0.0);
    dl_d.fill(0.0);
    let (l1, l2) = cfg.weights(frame.depth_density());
    let mut loss = gradient_loss(&out.depth, &frame.depth, w, h, 1, None, l1, dl_d);
    loss += gradient_loss(&out.color, &frame.rgb, w, h, 3, None, l2, dl_c);
    loss += l1_loss(&out.depth, &frame.depth, 1, None, mc.w_depth_l1, dl_d);
    loss += l1_loss(&out.color, &frame.rgb, 3, None, mc.w_rgb_l1, dl_c);
    if let Some((t, scratch)) = ssim {
        loss += ssim_loss_to(&out.color, t, mc.beta_ssim, dl_c, scratch).0;
    }
    loss
}

/// One resolution level of the map optimisation: its renderer and buffers, and per view, made on the view's first
/// step at this level, its frame at that resolution and the SSIM's target side of it (the views do not change while
/// they are optimised). A view gets them only at the levels it steps at.
struct MapLevel<'a> {
    view: RenderLevel<'a>,
    frames: Vec<Option<(Cow<'a, Frame>, Option<SsimTarget>)>>,
}

impl<'a> MapLevel<'a> {
    fn new(renderer: &'a Renderer, halvings: usize, n_views: usize) -> MapLevel<'a> {
        let r = match halvings {
            0 => Cow::Borrowed(renderer),
            h => Cow::Owned((1..h).fold(renderer.halved(), |r, _| r.halved())),
        };
        MapLevel { view: RenderLevel::new(r), frames: (0..n_views).map(|_| None).collect() }
    }
}

/// `frame` with its resolution halved `halvings` times, and the SSIM's target side of it (none when β = 0).
fn level_frame<'a>(frame: &'a Frame, halvings: usize, cfg: &GsConfig) -> (Cow<'a, Frame>, Option<SsimTarget>) {
    let f = match halvings {
        0 => Cow::Borrowed(frame),
        h => Cow::Owned((1..h).fold(frame.halved(), |f, _| f.halved())),
    };
    let c = &f.camera;
    let ssim = (cfg.map.beta_ssim > 0.0).then(|| SsimTarget::new(&f.rgb, c.width, c.height, 3));
    (f, ssim)
}

/// Adam over every Gaussian parameter, one view per step as `schedule` says (indices into `views`), the first
/// `n_coarse` steps at half resolution, and where the coarse level runs (`n_coarse > 0`) the steps on the views not
/// flagged `true` (the keyframes) at the resolution halved `map.keyframe_halvings` times; returns the first and last
/// full-resolution loss of the current frame and how many steps ran below full resolution.
fn optimise<'a>(
    gaussians: &mut Gaussians,
    opt: &mut MapOptimiser,
    renderer: &'a Renderer,
    views: &[(&'a Frame, Isometry3<f64>, bool)],
    schedule: &[usize],
    n_coarse: usize,
    cfg: &GsConfig,
) -> (f64, f64, usize) {
    let mc = &cfg.map;
    if views.is_empty() {
        return (f64::NAN, f64::NAN, 0);
    }
    let n_coarse = n_coarse.min(schedule.len());
    // How many times a step's resolution is halved; the levels (by halvings) are made on their first step.
    let halvings = |step: usize, is_current: bool| match (n_coarse > 0, is_current) {
        (false, _) => 0,
        (true, false) if mc.keyframe_halvings > 0 => mc.keyframe_halvings,
        _ => usize::from(step < n_coarse),
    };
    let mut levels: Vec<Option<MapLevel>> = Vec::new();
    if !mc.keep_optimiser_state {
        *opt = MapOptimiser::default();
    }
    opt.resize(gaussians.len());
    let (mut loss_first, mut loss_last) = (f64::NAN, f64::NAN);
    let mut ssim_scratch = SsimScratch::default();
    let mut gr = GaussianGrads::default();
    let mut n_coarse_run = 0;
    for (step, &k) in schedule.iter().enumerate() {
        let (frame, pose, is_current) = views[k];
        let h = halvings(step, is_current);
        n_coarse_run += usize::from(h > 0);
        if levels.len() <= h {
            levels.resize_with(h + 1, || None);
        }
        let MapLevel { view: v, frames } = levels[h].get_or_insert_with(|| MapLevel::new(renderer, h, views.len()));
        let (frame_h, ssim_t) = &*frames[k].get_or_insert_with(|| level_frame(frame, h, cfg));
        v.render(gaussians, &pose);
        let ssim_k = ssim_t.as_ref().map(|t| (t, &mut ssim_scratch));
        let loss = map_view_loss(&v.out, frame_h, ssim_k, cfg, &mut v.dl_c, &mut v.dl_d);
        if is_current && h == 0 {
            if loss_first.is_nan() {
                loss_first = loss;
            }
            loss_last = loss;
        }
        v.backward_into(gaussians, &mut gr);
        // α·L_opacity = α·mean|o − τ| (Eq. 20) over the Gaussians this view renders. Over all of them, the
        // regulariser's small but steady pull would be the only gradient of the Gaussians out of view, which Adam
        // normalises to full-size steps: the parts of the map seen only by older frames faded to τ within a few
        // frames and were pruned (a 24-frame lab run at 640×480 lost a quarter of its first held-out view).
        let visible = v.out.visible();
        if mc.alpha_opacity > 0.0 && visible > 0 {
            let k = mc.alpha_opacity / visible as f32;
            for i in v.out.visible_ids() {
                let o = sigmoid(gaussians.opacity_logit[i]);
                gr.opacity_logit[i] += k * (o - mc.tau_opacity).signum() * o * (1.0 - o);
            }
        }
        let g = &mut *gaussians;
        opt.means.step(g.means.as_flattened_mut(), gr.means.as_flattened(), mc.lr_means);
        opt.log_radius.step(&mut g.log_radius, &gr.log_radius, mc.lr_log_radius);
        opt.opacity_logit.step(&mut g.opacity_logit, &gr.opacity_logit, mc.lr_opacity);
        opt.colors.step(g.colors.as_flattened_mut(), gr.colors.as_flattened(), mc.lr_colors);
    }
    (loss_first, loss_last, n_coarse_run)
}

impl Mapper {
    /// The final map refinement after the sequence (as MonoGS and Photo-SLAM do): `iterations` steps over all
    /// keyframes in turn, then pruning of transparent Gaussians. Returns the milliseconds spent.
    pub fn refine(&mut self, iterations: usize, cfg: &GsConfig) -> f64 {
        let t0 = Instant::now();
        if self.keyframes.is_empty() || iterations == 0 {
            return 0.0;
        }
        let views: Vec<(&Frame, Isometry3<f64>, bool)> =
            self.keyframes.iter().map(|k| (&k.frame, k.t_camera_world, false)).collect();
        let schedule: Vec<usize> = (0..iterations).map(|it| it % views.len()).collect();
        optimise(&mut self.gaussians, &mut self.opt, &self.renderer, &views, &schedule, 0, cfg);
        let tau = cfg.map.tau_opacity;
        let g = &self.gaussians;
        let keep: Vec<bool> = (0..g.len()).map(|i| sigmoid(g.opacity_logit[i]) >= tau).collect();
        self.gaussians.retain(|i| keep[i]);
        self.opt.retain(&keep);
        t0.elapsed().as_secs_f64() * 1e3
    }

    pub fn new(renderer: Renderer) -> Mapper {
        Mapper {
            gaussians: Gaussians::default(),
            keyframes: Vec::new(),
            renderer,
            opt: MapOptimiser::default(),
            mapped: 0,
        }
    }

    /// The share of `frame`'s depth pixels (sampled) that, seen from `kf`, fall inside its image.
    pub fn overlap(frame: &Frame, t_camera_world: &Isometry3<f64>, kf: &Keyframe) -> f32 {
        let cam = &frame.camera;
        let t_wc = t_camera_world.inverse();
        let t_kc = kf.t_camera_world * t_wc;
        let step = ((cam.pixels() / 1500).max(1) as f64).sqrt().ceil() as usize;
        let (mut inside, mut total) = (0usize, 0usize);
        for v in (0..cam.height).step_by(step) {
            for u in (0..cam.width).step_by(step) {
                let d = frame.depth[v * cam.width + u];
                if !d.is_finite() {
                    continue;
                }
                total += 1;
                let p = Point3::new(
                    (u as f64 - cam.cx as f64) / cam.fx as f64 * d as f64,
                    (v as f64 - cam.cy as f64) / cam.fy as f64 * d as f64,
                    d as f64,
                );
                let q = t_kc * p;
                if q.z > 0.05 {
                    let kc = &kf.frame.camera;
                    let pu = kc.fx as f64 * q.x / q.z + kc.cx as f64;
                    let pv = kc.fy as f64 * q.y / q.z + kc.cy as f64;
                    if pu >= 0.0 && pv >= 0.0 && pu < kc.width as f64 && pv < kc.height as f64 {
                        inside += 1;
                    }
                }
            }
        }
        if total == 0 { 0.0 } else { inside as f32 / total as f32 }
    }

    /// The keyframes to optimise with `frame`: the most recent and the one overlapping most (if another).
    pub fn select_keyframes(&self, frame: &Frame, t_camera_world: &Isometry3<f64>) -> Vec<usize> {
        let Some(last) = self.keyframes.len().checked_sub(1) else { return Vec::new() };
        let mut sel = vec![last];
        let best = (0..last)
            .map(|k| (k, Self::overlap(frame, t_camera_world, &self.keyframes[k])))
            .filter(|(_, o)| *o > 0.0)
            .max_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((k, _)) = best {
            sel.push(k);
        }
        sel
    }

    /// Adds Gaussians where the map does not explain `frame` seen from `t_camera_world`; returns how many.
    pub fn densify(&mut self, frame: &Frame, t_camera_world: &Isometry3<f64>, mc: &MapConfig) -> usize {
        let cam = frame.camera;
        let (w, h) = (cam.width, cam.height);
        let out = self.renderer.render(&self.gaussians, t_camera_world);
        let mut errs: Vec<f32> = (0..w * h)
            .filter(|&i| frame.depth[i].is_finite() && out.silhouette[i] > 0.5)
            .map(|i| (out.depth[i] / out.silhouette[i] - frame.depth[i]).abs())
            .collect();
        let median = if errs.is_empty() {
            f32::INFINITY
        } else {
            let mid = errs.len() / 2;
            *errs.select_nth_unstable_by(mid, |a, b| a.total_cmp(b)).1
        };
        let filled: Cow<[f32]> = if frame.fill_depth_holes {
            Cow::Owned(fill_all(&fill_holes(&frame.depth, w, h, 3), w, h))
        } else {
            Cow::Borrowed(&frame.depth)
        };
        let t_wc: Isometry3<f32> = t_camera_world.inverse().cast();
        let stride = mc.stride_for(w);
        let f = cam.focal();
        let mut added = 0;
        for v in (stride / 2..h).step_by(stride) {
            for u in (stride / 2..w).step_by(stride) {
                let i = v * w + u;
                let d = filled[i];
                if !d.is_finite() || d <= super::render::NEAR_M {
                    continue;
                }
                let unexplained = out.silhouette[i] < mc.densify_silhouette
                    || (frame.depth[i].is_finite()
                        && out.depth[i] / out.silhouette[i].max(1e-6) > frame.depth[i]
                        && (out.depth[i] / out.silhouette[i].max(1e-6) - frame.depth[i]).abs()
                            > mc.densify_depth_factor * median);
                if !unexplained {
                    continue;
                }
                let pc = Point3::new((u as f32 - cam.cx) / cam.fx * d, (v as f32 - cam.cy) / cam.fy * d, d);
                let pw = t_wc * pc;
                let c = [frame.rgb[3 * i], frame.rgb[3 * i + 1], frame.rgb[3 * i + 2]];
                self.gaussians.push([pw.x, pw.y, pw.z], d / f * stride as f32, mc.init_opacity, c);
                added += 1;
            }
        }
        added
    }

    /// Removes nearly transparent Gaussians and those larger than `max_radius_fraction` of their distance to the
    /// camera at `t_camera_world`; returns how many.
    pub fn prune(&mut self, t_camera_world: &Isometry3<f64>, mc: &MapConfig) -> usize {
        let centre = t_camera_world.inverse().translation.vector.cast::<f32>();
        let g = &self.gaussians;
        let keep: Vec<bool> = (0..g.len())
            .map(|i| {
                let m = g.means[i];
                let dist = ((m[0] - centre.x).powi(2) + (m[1] - centre.y).powi(2) + (m[2] - centre.z).powi(2)).sqrt();
                sigmoid(g.opacity_logit[i]) >= mc.tau_opacity
                    && g.log_radius[i].exp() <= mc.max_radius_fraction * dist.max(0.5)
            })
            .collect();
        self.opt.retain(&keep);
        self.gaussians.retain(|i| keep[i])
    }

    /// One map update with `frame` at its tracked pose `t_world_camera` (§3.5): densify, optimise with the
    /// selected keyframes, prune, maybe keep it as a keyframe.
    pub fn update(&mut self, frame: &Frame, t_world_camera: &Isometry3<f64>, cfg: &GsConfig) -> MapStats {
        let t0 = Instant::now();
        let mc = &cfg.map;
        let t_cw = t_world_camera.inverse();
        let added = self.densify(frame, &t_cw, mc);
        let ms_densify = t0.elapsed().as_secs_f64() * 1e3;
        let kfs = self.select_keyframes(frame, &t_cw);
        let t1 = Instant::now();
        let views: Vec<(&Frame, Isometry3<f64>, bool)> = std::iter::once((frame, t_cw, true))
            .chain(kfs.iter().map(|&k| (&self.keyframes[k].frame, self.keyframes[k].t_camera_world, false)))
            .collect();
        // The current frame every other step, the keyframes in turn between.
        let schedule: Vec<usize> = (0..mc.iterations)
            .map(|it| if it % 2 == 0 || kfs.is_empty() { 0 } else { 1 + (it / 2) % kfs.len() })
            .collect();
        let n_coarse = cfg.coarse_steps(frame.camera.width, mc.coarse_iterations, schedule.len());
        let (loss_first, loss_last, coarse_steps) =
            optimise(&mut self.gaussians, &mut self.opt, &self.renderer, &views, &schedule, n_coarse, cfg);
        let ms_optimise = t1.elapsed().as_secs_f64() * 1e3;
        let pruned = self.prune(&t_cw, mc);
        self.mapped += 1;
        if (self.mapped - 1).is_multiple_of(mc.keyframe_every) {
            self.keyframes.push(Keyframe { frame: frame.clone(), t_camera_world: t_cw });
        }
        MapStats {
            added,
            pruned,
            gaussians: self.gaussians.len(),
            keyframes_used: kfs.len(),
            loss_first,
            loss_last,
            coarse_steps,
            ms_densify,
            ms_optimise,
            ms: t0.elapsed().as_secs_f64() * 1e3,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gs::PinholeCamera;

    /// A textured wall 2 m in front of a camera at the origin (optical frame = world), depth on every other pixel.
    fn wall(cam: PinholeCamera) -> Frame {
        let n = cam.pixels();
        let rgb = (0..n).flat_map(|i| {
            let (u, v) = (i % cam.width, i / cam.width);
            let c = if (u / 4 + v / 4) % 2 == 0 { 0.8 } else { 0.2 };
            [c, 0.5, 1.0 - c]
        });
        let depth = (0..n).map(|i| if i % 2 == 0 { 2.0 } else { f32::NAN }).collect();
        Frame { stamp_ns: 0, rgb: rgb.collect(), depth, camera: cam, fill_depth_holes: true }
    }

    fn mapper_with_a_gaussian_out_of_view(cfg: &GsConfig) -> (Mapper, Frame, usize) {
        let cam = PinholeCamera { width: 48, height: 32, fx: 40.0, fy: 40.0, cx: 23.5, cy: 15.5 };
        let frame = wall(cam);
        let mut m = Mapper::new(Renderer::new(cam));
        m.update(&frame, &Isometry3::identity(), cfg);
        // Behind the camera: no view of this update renders it.
        m.gaussians.push([0.0, 0.0, -2.0], 0.02, 0.5, [0.5; 3]);
        let id = m.gaussians.len() - 1;
        (m, frame, id)
    }

    #[test]
    fn the_opacity_regulariser_leaves_gaussians_out_of_view_alone() {
        let cfg = GsConfig::default();
        let (mut m, frame, id) = mapper_with_a_gaussian_out_of_view(&cfg);
        let before = m.gaussians.opacity_logit[id];
        for _ in 0..4 {
            let stats = m.update(&frame, &Isometry3::identity(), &cfg);
            assert!(stats.loss_last < stats.loss_first, "{stats:?}");
        }
        // Pruning keeps the order of the survivors, and the wall's Gaussians come first.
        let last = m.gaussians.len() - 1;
        assert_eq!(m.gaussians.means[last], [0.0, 0.0, -2.0], "the unseen Gaussian was pruned");
        assert_eq!(m.gaussians.opacity_logit[last], before);
    }

    #[test]
    fn keyframe_steps_run_coarse_where_the_coarse_level_runs() {
        for (halvings, width, expected) in [(2, 1, 8 + 8), (1, 1, 8 + 8), (0, 1, 8), (2, 1000, 0)] {
            let mut cfg = GsConfig { coarse_min_width: width, ..GsConfig::default() };
            cfg.map.iterations = 24;
            cfg.map.coarse_iterations = 8;
            cfg.map.keyframe_halvings = halvings;
            let (mut m, frame, _) = mapper_with_a_gaussian_out_of_view(&cfg);
            assert_eq!(m.keyframes.len(), 1);
            // 24 steps, the keyframe's on the odd ones: 8 of them after the first 8 coarse steps.
            let stats = m.update(&frame, &Isometry3::identity(), &cfg);
            assert_eq!((stats.keyframes_used, stats.coarse_steps), (1, expected), "{halvings} {width}");
            assert!(stats.loss_last < stats.loss_first, "{stats:?}");
        }
    }

    #[test]
    fn coarse_steps_map_the_frame_too() {
        for coarse in [0, 8, 24] {
            let mut cfg = GsConfig { coarse_min_width: 1, ..GsConfig::default() };
            cfg.map.coarse_iterations = coarse;
            let (mut m, frame, _) = mapper_with_a_gaussian_out_of_view(&cfg);
            let stats = m.update(&frame, &Isometry3::identity(), &cfg);
            if coarse == 24 {
                // No full-resolution step: no full-resolution loss to report.
                assert!(stats.loss_first.is_nan() && stats.loss_last.is_nan(), "{stats:?}");
            } else {
                assert!(stats.loss_last < stats.loss_first, "coarse {coarse}: {stats:?}");
            }
            let out = m.renderer.render(&m.gaussians, &Isometry3::identity());
            let err: f32 =
                out.color.iter().zip(&frame.rgb).map(|(a, b)| (a - b).abs()).sum::<f32>() / frame.rgb.len() as f32;
            assert!(err < 0.1, "coarse {coarse}: mean colour error {err}");
        }
    }

    #[test]
    fn a_depth_cameras_invalid_pixels_never_become_gaussians() {
        let cam = PinholeCamera { width: 48, height: 32, fx: 40.0, fy: 40.0, cx: 23.5, cy: 15.5 };
        // The right half measured nothing (a window, a black surface, beyond range).
        let mut frame = wall(cam);
        frame.depth = (0..cam.pixels()).map(|i| if i % 48 < 24 { 2.0 } else { f32::NAN }).collect();
        let mc = MapConfig { densify_stride: 1, ..MapConfig::default() };
        let right_half = |m: &Mapper| m.gaussians.means.iter().filter(|p| p[0] > 0.0).count();
        let mut camera_depth = Mapper::new(Renderer::new(cam));
        let added =
            camera_depth.densify(&Frame { fill_depth_holes: false, ..frame.clone() }, &Isometry3::identity(), &mc);
        assert_eq!(added, 24 * 32, "one per valid pixel");
        assert_eq!(right_half(&camera_depth), 0, "a Gaussian where the depth camera measured nothing");
        // A LiDAR's holes are unobserved, not invalid: they are filled from the neighbours.
        let mut lidar_depth = Mapper::new(Renderer::new(cam));
        assert_eq!(lidar_depth.densify(&frame, &Isometry3::identity(), &mc), 48 * 32);
        assert!(right_half(&lidar_depth) > 0);
    }
}
