//! Gradient-based tracking (§3.4): from the odometry's camera pose, a few Adam steps on a left se(3) increment of
//! the pose minimise the silhouette-masked tracking loss (Eq. 18)
//! `S · (λ1 L_depth_grad + λ2 L_rgb_grad)` (+ optional L1 terms), with λ1, λ2 scaled by σ(x) and 1 − σ(x) when the
//! adaptive weight is on (Eq. 25). The first `track.coarse_iterations` steps run at half resolution (coarse to
//! fine). The pose with the lowest full-resolution loss seen is returned, so a step that overshoots never
//! makes the result worse than the prior in the loss.

use std::borrow::Cow;
use std::time::Instant;

use nalgebra::Isometry3;

use super::frame::Frame;
use super::loss::{gradient_loss, l1_loss};
use super::model::Gaussians;
use super::render::{RenderLevel, RenderOutput, Renderer, perturb};
use super::{GsConfig, TrackConfig};

/// What tracking found.
#[derive(Debug, Clone)]
pub struct TrackResult {
    pub t_world_camera: Isometry3<f64>,
    pub loss_initial: f64,
    pub loss_final: f64,
    /// Pixels inside the silhouette mask at the prior.
    pub masked_pixels: usize,
    pub iterations: usize,
    pub ms: f64,
}

/// The tracking loss of one rendered view and its gradient with respect to the rendered colour and depth.
pub(crate) fn tracking_loss(
    out: &RenderOutput,
    frame: &Frame,
    cfg: &GsConfig,
    tc: &TrackConfig,
    dl_color: &mut [f32],
    dl_depth: &mut [f32],
) -> (f64, usize) {
    let (w, h) = (out.width, out.height);
    let mask: Vec<bool> = out.silhouette.iter().map(|&s| s > tc.silhouette_threshold).collect();
    let n_mask = mask.iter().filter(|m| **m).count();
    let (l1, l2) = cfg.weights(frame.depth_density());
    dl_color.fill(0.0);
    dl_depth.fill(0.0);
    let mut loss = gradient_loss(&out.depth, &frame.depth, w, h, 1, Some(&mask), l1, dl_depth);
    loss += gradient_loss(&out.color, &frame.rgb, w, h, 3, Some(&mask), l2, dl_color);
    loss += l1_loss(&out.depth, &frame.depth, 1, Some(&mask), tc.w_depth_l1, dl_depth);
    loss += l1_loss(&out.color, &frame.rgb, 3, Some(&mask), tc.w_rgb_l1, dl_color);
    (loss, n_mask)
}

/// One resolution level of the tracking: its renderer and buffers, and the frame at that resolution.
struct Level<'a> {
    view: RenderLevel<'a>,
    frame: Cow<'a, Frame>,
}

impl Level<'_> {
    /// Renders `g` at `t_cw`: the loss and the masked pixels; the pixel gradients are kept for the backward pass.
    fn evaluate(&mut self, g: &Gaussians, t_cw: &Isometry3<f64>, cfg: &GsConfig) -> (f64, usize) {
        let v = &mut self.view;
        v.render(g, t_cw);
        tracking_loss(&v.out, &self.frame, cfg, &cfg.track, &mut v.dl_c, &mut v.dl_d)
    }
}

/// Refines `prior_t_world_camera` against `frame` in the map `g` with `iterations` Adam steps (`tc.iterations` is
/// the usual value; the no-odometry ablation passes more), the first `tc.coarse_iterations` of them at half
/// resolution where the frame is wide enough ([`GsConfig::coarse_steps`]). The losses compared, and reported,
/// are the full-resolution ones.
pub fn track(
    renderer: &Renderer,
    g: &Gaussians,
    frame: &Frame,
    prior_t_world_camera: &Isometry3<f64>,
    cfg: &GsConfig,
    iterations: usize,
) -> TrackResult {
    let t0 = Instant::now();
    let tc = &cfg.track;
    let n_coarse = cfg.coarse_steps(frame.camera.width, tc.coarse_iterations, iterations);
    let mut fine = Level { view: RenderLevel::new(Cow::Borrowed(renderer)), frame: Cow::Borrowed(frame) };
    let mut coarse = (n_coarse > 0)
        .then(|| Level { view: RenderLevel::new(Cow::Owned(renderer.halved())), frame: Cow::Owned(frame.halved()) });
    let mut t_cw = prior_t_world_camera.inverse();
    let (first_loss, masked) = fine.evaluate(g, &t_cw, cfg);
    let (mut best, mut best_loss) = (t_cw, first_loss);
    let (mut m, mut v) = ([0f64; 6], [0f64; 6]);
    let lr = [tc.lr_translation, tc.lr_translation, tc.lr_translation, tc.lr_rotation, tc.lr_rotation, tc.lr_rotation];
    for it in 0..=iterations {
        // Every full-resolution pose after the prior (whose render `fine` holds) is scored: the fine steps' and,
        // after the last step, the final one.
        if it > 0 && (it >= n_coarse || it == iterations) {
            let (loss, _) = fine.evaluate(g, &t_cw, cfg);
            if loss < best_loss {
                (best_loss, best) = (loss, t_cw);
            }
        }
        if it == iterations || masked == 0 {
            break;
        }
        let gp = match coarse.as_mut().filter(|_| it < n_coarse) {
            Some(c) => {
                c.evaluate(g, &t_cw, cfg);
                c.view.backward_pose()
            }
            None => fine.view.backward_pose(),
        };
        let k = (it + 1) as i32;
        let mut step = [0f64; 6];
        for j in 0..6 {
            m[j] = 0.9 * m[j] + 0.1 * gp[j];
            v[j] = 0.999 * v[j] + 0.001 * gp[j] * gp[j];
            let mh = m[j] / (1.0 - 0.9f64.powi(k));
            let vh = v[j] / (1.0 - 0.999f64.powi(k));
            step[j] = -lr[j] * mh / (vh.sqrt() + 1e-12);
        }
        t_cw = perturb(&t_cw, &step);
    }
    TrackResult {
        t_world_camera: best.inverse(),
        loss_initial: first_loss,
        loss_final: best_loss,
        masked_pixels: masked,
        iterations,
        ms: t0.elapsed().as_secs_f64() * 1e3,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gs::PinholeCamera;
    use nalgebra::{Translation3, UnitQuaternion};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A wall of coloured Gaussians 2 m in front of the camera, and the frame the camera sees at the origin.
    fn scene() -> (Renderer, Gaussians, Frame) {
        let cam = PinholeCamera { width: 64, height: 48, fx: 100.0, fy: 100.0, cx: 31.5, cy: 23.5 };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut g = Gaussians::default();
        for iy in -30..=30 {
            for ix in -40..=40 {
                let (x, y) = (ix as f32 * 0.02, iy as f32 * 0.02);
                let z = 2.0 + 0.3 * (x * 4.0).sin();
                // Blobs of about 10 cm (6 px) and some grain.
                let mut c =
                    |k: f32| 0.5 + 0.3 * (x * 31.0 + k).sin() * (y * 23.0 - k).cos() + 0.1 * rng.random::<f32>();
                g.push([x, y, z], 0.02, 0.9, [c(0.0), c(1.0), c(2.0)]);
            }
        }
        let r = Renderer::new(cam);
        let out = r.render(&g, &Isometry3::identity());
        let frame = Frame { stamp_ns: 0, rgb: out.color, depth: out.depth, camera: cam, fill_depth_holes: true };
        (r, g, frame)
    }

    /// Mean pixel distance between where the map's centres project from `t_world_camera` and from the truth
    /// (the origin): the error the images see, in which a translation and a rotation that nearly cancel on a wall
    /// count as what they are.
    fn reprojection_px(r: &Renderer, g: &Gaussians, t_world_camera: &Isometry3<f64>) -> f64 {
        let c = &r.camera;
        let t_cw = t_world_camera.inverse();
        let px = |p: nalgebra::Point3<f64>| (c.fx as f64 * p.x / p.z, c.fy as f64 * p.y / p.z);
        let sum: f64 = g
            .means
            .iter()
            .map(|m| {
                let p = nalgebra::Point3::new(m[0] as f64, m[1] as f64, m[2] as f64);
                let (a, b) = (px(p), px(t_cw * p));
                ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt()
            })
            .sum();
        sum / g.len() as f64
    }

    #[test]
    fn tracking_coarse_to_fine_reduces_the_pose_error() {
        let (r, g, frame) = scene();
        let prior = Isometry3::from_parts(
            Translation3::new(0.02, -0.01, 0.015),
            UnitQuaternion::from_euler_angles(0.004, -0.003, 0.002),
        );
        let before = reprojection_px(&r, &g, &prior);
        for coarse in [0, 5, 10] {
            let mut cfg = GsConfig { coarse_min_width: 1, ..GsConfig::default() };
            cfg.track.coarse_iterations = coarse;
            let res = track(&r, &g, &frame, &prior, &cfg, 10);
            let after = reprojection_px(&r, &g, &res.t_world_camera);
            assert!(after < 0.75 * before, "coarse {coarse}: {before:.2} -> {after:.2} px");
            // Both losses are full-resolution ones, so they compare.
            assert!(res.loss_final < 0.5 * res.loss_initial, "coarse {coarse}: {res:?}");
            assert!(res.masked_pixels > 64 * 48 / 2);
            eprintln!("coarse {coarse}: {before:.2} -> {after:.2} px");
        }
    }
}
