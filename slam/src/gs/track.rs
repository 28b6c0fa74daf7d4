//! Gradient-based tracking (§3.4): from the odometry's camera pose, a few Adam steps on a left se(3) increment of
//! the pose minimise the silhouette-masked tracking loss (Eq. 18)
//! `S · (λ1 L_depth_grad + λ2 L_rgb_grad)` (+ optional L1 terms), with λ1, λ2 scaled by σ(x) and 1 − σ(x) when the
//! adaptive weight is on (Eq. 25). The pose with the lowest loss seen is returned, so a step that overshoots never
//! makes the result worse than the prior in the loss.

use std::time::Instant;

use nalgebra::Isometry3;

use super::frame::Frame;
use super::loss::{gradient_loss, l1_loss};
use super::model::Gaussians;
use super::render::{RenderOutput, Renderer, perturb};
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

/// Refines `prior_t_world_camera` against `frame` in the map `g` with `iterations` Adam steps (`tc.iterations` is
/// the usual value; the no-odometry ablation passes more).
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
    let n = frame.camera.pixels();
    let (mut dl_c, mut dl_d) = (vec![0f32; 3 * n], vec![0f32; n]);
    let zero_s = vec![0f32; n];
    let mut t_cw = prior_t_world_camera.inverse();
    let (mut best, mut best_loss, mut first_loss, mut masked) = (t_cw, f64::INFINITY, f64::NAN, 0);
    let (mut m, mut v) = ([0f64; 6], [0f64; 6]);
    let lr = [tc.lr_translation, tc.lr_translation, tc.lr_translation, tc.lr_rotation, tc.lr_rotation, tc.lr_rotation];
    let mut out = RenderOutput::default();
    for it in 0..=iterations {
        renderer.render_into(g, &t_cw, &mut out);
        let (loss, n_mask) = tracking_loss(&out, frame, cfg, tc, &mut dl_c, &mut dl_d);
        if it == 0 {
            first_loss = loss;
            masked = n_mask;
            if n_mask == 0 {
                break;
            }
        }
        if loss < best_loss {
            best_loss = loss;
            best = t_cw;
        }
        if it == iterations {
            break;
        }
        let gp = renderer.backward_pose(&mut out, &dl_c, &dl_d, &zero_s);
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
    if !best_loss.is_finite() {
        best_loss = first_loss;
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
