//! The tile renderer and its backward pass.
//!
//! Forward: every Gaussian is projected (Eq. 9: μ₂D = K E μ / d, r₂D = f r / d, d = (E μ)_z) to a circular splat
//! whose footprint ends where its opacity falls below 1/255; splats are sorted by depth once and binned into
//! 4×4-pixel tiles in that order (so each tile's list is front to back); each pixel composites colour, depth and
//! silhouette (Eq. 10–12) with f = min(0.99, o·exp(−‖p − μ₂D‖² / 2r₂D²)) (shifted to fade in from 0 at the 1/255
//! edge, see `ALPHA_K`) and stops once the transmittance drops below 1e-4 (early termination, as 3DGS). The 16
//! pixels of a tile are SIMD lanes: each splat of the list is applied to all of them branch-free (masks as 0/1
//! factors, a polynomial `exp`), compiled for SSE2 and AVX2+FMA and picked at run time. Rows of tiles run in
//! parallel (rayon).
//!
//! Backward: for each pixel, the same splats are walked back to front from the stored final transmittance, recovering the transmittance by division
//! (α ≤ 0.99 keeps that well conditioned) and the colour "behind" each splat by a running sum, which gives
//! ∂L/∂α, ∂L/∂c, ∂L/∂d per (tile, splat) entry; entries are summed per splat, then chained through the projection to
//! the centre, log radius, opacity logit and colour, and to a left se(3) perturbation of the camera pose:
//! `T_camera_world ← Exp(ξ) · T_camera_world`, ξ = (ρ, φ), so ∂p_c/∂ρ = I and ∂p_c/∂φ = −[p_c]×.

// The lane loops index several arrays in lockstep by lane: explicit indices keep them vectorisable and readable.
#![allow(clippy::needless_range_loop)]

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use super::frame::PinholeCamera;
use super::model::{GaussianGrads, Gaussians, sigmoid};

/// Tile side in pixels: small, because a CPU walks every splat of a tile for every pixel of it.
pub const TILE: usize = 4;
const ALPHA_MIN: f32 = 1.0 / 255.0;
const ALPHA_MAX: f32 = 0.99;
const T_MIN: f32 = 1e-4;
/// α = (min(o·G, 0.99) − 1/255)·K: a splat fades in from zero at the edge of its footprint, so the image is continuous
/// in every parameter (3DGS cuts at 1/255 instead, a jump that finite differences and Adam both see).
const ALPHA_K: f32 = ALPHA_MAX / (ALPHA_MAX - ALPHA_MIN);
/// Centres nearer than this to the camera plane are not drawn.
pub const NEAR_M: f32 = 0.05;

/// e^x for the splat falloff (x in about [−6, 0]): 2^(x·log₂e) split into 2^n (exponent bits) · 2^f, |f| ≤ ½, with a
/// degree-6 Taylor polynomial (relative error < 1e-6). libm's `expf` was a fifth of the render time. Forward and
/// backward use this same function, so the analytic gradients stay those of the image actually rendered.
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    // Round to nearest with the 1.5·2²³ trick (no SSE4.1 `roundps` needed, so the tile loops vectorise on SSE2).
    const MAGIC: f32 = 12_582_912.0;
    let t = (x * std::f32::consts::LOG2_E).max(-125.0);
    let k = t + MAGIC;
    let n = k - MAGIC;
    let ni = (k.to_bits() as i32).wrapping_sub(MAGIC.to_bits() as i32);
    let f = (t - n) * std::f32::consts::LN_2;
    let p = 1.0 + f * (1.0 + f * (0.5 + f * (1.0 / 6.0 + f * (1.0 / 24.0 + f * (1.0 / 120.0 + f * (1.0 / 720.0))))));
    // Wrapping ops: no overflow checks (test profile) in the lane loops, which would stop them vectorising.
    f32::from_bits((ni.wrapping_add(127) as u32).wrapping_shl(23)) * p
}

/// Pixels of a tile, processed as lanes: every splat of the tile's list is applied to all of them at once,
/// branch-free, so the compiler vectorises the lane loops.
const LANES: usize = TILE * TILE;

/// The part of a splat the tile loops read, packed (40 bytes).
#[derive(Debug, Clone, Copy, Default)]
struct Lite {
    u: f32,
    v: f32,
    inv_2s2: f32,
    power_min: f32,
    opacity: f32,
    color: [f32; 3],
    depth: f32,
    s: f32,
}

impl From<&Splat> for Lite {
    fn from(s: &Splat) -> Lite {
        Lite {
            u: s.u,
            v: s.v,
            inv_2s2: s.inv_2s2,
            power_min: s.power_min,
            opacity: s.opacity,
            color: s.color,
            depth: s.depth,
            s: s.s,
        }
    }
}

/// Lane sums without reassociating a serial reduction (which would not vectorise): four partial sums.
#[inline(always)]
fn lane_sum(a: &[f32; LANES]) -> f32 {
    let mut s4 = [0f32; 4];
    for chunk in a.chunks_exact(4) {
        for j in 0..4 {
            s4[j] += chunk[j];
        }
    }
    (s4[0] + s4[1]) + (s4[2] + s4[3])
}

/// The tile kernels compiled twice: for the baseline target (SSE2, 4 lanes a vector) and with AVX2 + FMA (8 lanes),
/// chosen at run time; the release profile does not set `target-cpu`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn forward_tile_avx2(list: &[Lite], px: &[f32; LANES], py: &[f32; LANES], live: [f32; LANES]) -> TileOut {
    forward_tile_body(list, px, py, live)
}

#[cfg(target_arch = "x86_64")]
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx2,fma")]
fn backward_tile_avx2(
    list: &[Lite],
    grads: &mut [[f32; 8]],
    px: &[f32; LANES],
    py: &[f32; LANES],
    walked: &[f32; LANES],
    final_t: &[f32; LANES],
    gch: &[[f32; LANES]; 5],
) {
    backward_tile_body(list, grads, px, py, walked, final_t, gch)
}

fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

fn forward_tile(list: &[Lite], px: &[f32; LANES], py: &[f32; LANES], live: [f32; LANES]) -> TileOut {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU supports AVX2 and FMA (checked at run time).
        return unsafe { forward_tile_avx2(list, px, py, live) };
    }
    forward_tile_body(list, px, py, live)
}

#[allow(clippy::too_many_arguments)]
fn backward_tile(
    list: &[Lite],
    grads: &mut [[f32; 8]],
    px: &[f32; LANES],
    py: &[f32; LANES],
    walked: &[f32; LANES],
    final_t: &[f32; LANES],
    gch: &[[f32; LANES]; 5],
) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU supports AVX2 and FMA (checked at run time).
        return unsafe { backward_tile_avx2(list, grads, px, py, walked, final_t, gch) };
    }
    backward_tile_body(list, grads, px, py, walked, final_t, gch)
}

/// Pixel coordinates of tile (`tx`, `ty`) as lanes (row-major in the tile) and 1 where the pixel is in the image.
fn tile_lanes(tx: usize, ty: usize, w: usize, h: usize) -> ([f32; LANES], [f32; LANES], [f32; LANES]) {
    let (mut px, mut py, mut live) = ([0f32; LANES], [0f32; LANES], [0f32; LANES]);
    for l in 0..LANES {
        let (x, y) = (tx * TILE + l % TILE, ty * TILE + l / TILE);
        px[l] = x as f32;
        py[l] = y as f32;
        live[l] = if x < w && y < h { 1.0 } else { 0.0 };
    }
    (px, py, live)
}

/// Per-pixel forward state of one tile.
struct TileOut {
    t: [f32; LANES],
    c: [[f32; LANES]; 3],
    d: [f32; LANES],
    walked: [f32; LANES],
}

/// Composites `list` (front to back) over the tile's pixels at (`px`, `py`); `live` is 1 for pixels inside the image.
#[inline(always)]
fn forward_tile_body(list: &[Lite], px: &[f32; LANES], py: &[f32; LANES], mut live: [f32; LANES]) -> TileOut {
    let mut o = TileOut { t: [1.0; LANES], c: [[0.0; LANES]; 3], d: [0.0; LANES], walked: [0.0; LANES] };
    for (n, sp) in list.iter().enumerate() {
        let mut any = [0f32; LANES];
        let next = (n + 1) as f32;
        // Branch-free (masks as 0/1 factors), so that the lane loop vectorises.
        for l in 0..LANES {
            let (dx, dy) = (px[l] - sp.u, py[l] - sp.v);
            let power = -(dx * dx + dy * dy) * sp.inv_2s2;
            let raw = (sp.opacity * fast_exp(power.max(-80.0))).min(ALPHA_MAX);
            let inside = ((power > sp.power_min) & (raw > ALPHA_MIN)) as u32 as f32;
            let alpha = (raw - ALPHA_MIN) * ALPHA_K * inside;
            let t = o.t[l];
            let test_t = t * (1.0 - alpha);
            // Early termination (3DGS): the splat that would take T below T_MIN ends the pixel, uncomposited.
            let keep = (test_t >= T_MIN) as u32 as f32;
            let on = live[l] * keep;
            live[l] *= keep;
            let wgt = alpha * t * on;
            o.c[0][l] += sp.color[0] * wgt;
            o.c[1][l] += sp.color[1] * wgt;
            o.c[2][l] += sp.color[2] * wgt;
            o.d[l] += sp.depth * wgt;
            o.t[l] = on * test_t + (1.0 - on) * t;
            let hit = on * inside;
            o.walked[l] = hit * next + (1.0 - hit) * o.walked[l];
            any[l] = live[l];
        }
        if lane_sum(&any) == 0.0 {
            break;
        }
    }
    o
}

/// The backward pass of one tile: walks `list` back to front from each pixel's last composited splat and adds
/// ∂L/∂(u, v, s, opacity, r, g, b, depth) of every entry to `grads` (same order as `list`).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn backward_tile_body(
    list: &[Lite],
    grads: &mut [[f32; 8]],
    px: &[f32; LANES],
    py: &[f32; LANES],
    walked: &[f32; LANES],
    final_t: &[f32; LANES],
    gch: &[[f32; LANES]; 5],
) {
    let n_max = walked.iter().fold(0f32, |a, &b| a.max(b)) as usize;
    let mut t = *final_t;
    // Colour, depth and silhouette composited behind the current splat.
    let mut acc = [[0f32; LANES]; 5];
    let mut e = [[0f32; LANES]; 8];
    for m in (0..n_max).rev() {
        let sp = &list[m];
        let ch = [sp.color[0], sp.color[1], sp.color[2], sp.depth, 1.0];
        let k2 = 2.0 * sp.inv_2s2;
        let inv_s = 1.0 / sp.s;
        let mf = m as f32;
        for l in 0..LANES {
            let (dx, dy) = (px[l] - sp.u, py[l] - sp.v);
            let q = dx * dx + dy * dy;
            let power = -q * sp.inv_2s2;
            let gauss = fast_exp(power.max(-80.0));
            let raw = sp.opacity * gauss;
            let rawc = raw.min(ALPHA_MAX);
            let on = ((mf < walked[l]) & (power > sp.power_min) & (rawc > ALPHA_MIN)) as u32 as f32;
            let alpha = (rawc - ALPHA_MIN) * ALPHA_K * on;
            t[l] /= 1.0 - alpha;
            let wgt = alpha * t[l];
            let mut dl_dalpha = 0f32;
            for c in 0..5 {
                dl_dalpha += gch[c][l] * (ch[c] - acc[c][l]);
                acc[c][l] = ch[c] * alpha + (1.0 - alpha) * acc[c][l];
            }
            dl_dalpha *= t[l];
            e[4][l] = wgt * gch[0][l];
            e[5][l] = wgt * gch[1][l];
            e[6][l] = wgt * gch[2][l];
            e[7][l] = wgt * gch[3][l];
            let lin = on * ((raw < ALPHA_MAX) as u32 as f32);
            let g = dl_dalpha * ALPHA_K * lin;
            e[3][l] = g * gauss;
            let dpow = g * raw * k2;
            e[0][l] = dpow * dx;
            e[1][l] = dpow * dy;
            e[2][l] = dpow * q * inv_s;
        }
        let out = &mut grads[m];
        for c in 0..8 {
            out[c] += lane_sum(&e[c]);
        }
    }
}

/// A projected Gaussian.
#[derive(Debug, Clone, Copy, Default)]
struct Splat {
    u: f32,
    v: f32,
    /// Pixel-space standard deviation r₂D.
    s: f32,
    inv_2s2: f32,
    /// ln(ALPHA_MIN / o): pixels with a lower exponent are outside the footprint (checked before `exp`).
    power_min: f32,
    depth: f32,
    opacity: f32,
    color: [f32; 3],
    /// Centre in the camera frame.
    pc: [f32; 3],
    /// Index into the map.
    id: u32,
}

/// The gradient of a loss with respect to the left se(3) perturbation of `T_camera_world`: (ρ translation, φ rotation).
pub type PoseGrad = [f64; 6];

/// Applies the left perturbation ξ = (ρ, φ) to `T_camera_world`.
pub fn perturb(t_camera_world: &Isometry3<f64>, xi: &[f64; 6]) -> Isometry3<f64> {
    let d = Isometry3::from_parts(
        Translation3::new(xi[0], xi[1], xi[2]),
        UnitQuaternion::from_scaled_axis(Vector3::new(xi[3], xi[4], xi[5])),
    );
    d * t_camera_world
}

/// One rendered view and what the backward pass needs of it.
#[derive(Debug, Clone)]
pub struct RenderOutput {
    pub width: usize,
    pub height: usize,
    /// RGB, interleaved, row-major.
    pub color: Vec<f32>,
    /// Composited depth (Eq. 11), metres; 0 where nothing is drawn.
    pub depth: Vec<f32>,
    /// Silhouette (Eq. 12) in [0, 1].
    pub silhouette: Vec<f32>,
    final_t: Vec<f32>,
    /// Number of tile entries walked per pixel.
    n_walked: Vec<u32>,
    splats: Vec<Splat>,
    /// Entries (splat indices) of tile k are `entries[offsets[k]..offsets[k + 1]]`, front to back.
    offsets: Vec<usize>,
    entries: Vec<u32>,
    rot: Matrix3<f32>,
}

impl RenderOutput {
    /// Number of Gaussians that reached the image.
    pub fn visible(&self) -> usize {
        self.splats.len()
    }

    /// (tile entries, Gaussians walked per pixel on average): the renderer's work.
    pub fn work(&self) -> (usize, f64) {
        let walked: u64 = self.n_walked.iter().map(|&n| n as u64).sum();
        (self.entries.len(), walked as f64 / self.n_walked.len().max(1) as f64)
    }

    /// Map indices of the visible Gaussians.
    pub fn visible_ids(&self) -> impl Iterator<Item = usize> + '_ {
        self.splats.iter().map(|s| s.id as usize)
    }
}

/// Renders a [`Gaussians`] map through one pinhole camera.
#[derive(Debug, Clone)]
pub struct Renderer {
    pub camera: PinholeCamera,
}

impl Renderer {
    pub fn new(camera: PinholeCamera) -> Renderer {
        Renderer { camera }
    }

    fn tiles(&self) -> (usize, usize) {
        (self.camera.width.div_ceil(TILE), self.camera.height.div_ceil(TILE))
    }

    fn project(&self, g: &Gaussians, rot: &Matrix3<f32>, tr: &Vector3<f32>) -> Vec<Splat> {
        let c = &self.camera;
        let (w, h) = (c.width as f32, c.height as f32);
        let projected: Vec<Option<Splat>> = (0..g.len())
            .into_par_iter()
            .with_min_len(4096)
            .map(|i| {
                let m = g.means[i];
                let pc = rot * Vector3::new(m[0], m[1], m[2]) + tr;
                if pc.z < NEAR_M || !pc.z.is_finite() {
                    return None;
                }
                let opacity = sigmoid(g.opacity_logit[i]);
                if opacity < ALPHA_MIN {
                    return None;
                }
                let inv_z = 1.0 / pc.z;
                let u = c.fx * pc.x * inv_z + c.cx;
                let v = c.fy * pc.y * inv_z + c.cy;
                let s = (c.fx * g.log_radius[i].exp() * inv_z).max(1e-4);
                // Where o·exp(−d²/2s²) reaches 1/255: nothing beyond it is composited.
                let extent = s * (2.0 * (opacity / ALPHA_MIN).ln()).sqrt();
                if u + extent < -0.5 || v + extent < -0.5 || u - extent > w - 0.5 || v - extent > h - 0.5 {
                    return None;
                }
                Some(Splat {
                    u,
                    v,
                    s,
                    inv_2s2: 0.5 / (s * s),
                    power_min: (ALPHA_MIN / opacity).ln(),
                    depth: pc.z,
                    opacity,
                    color: g.colors[i],
                    pc: [pc.x, pc.y, pc.z],
                    id: i as u32,
                })
            })
            .collect();
        projected.into_iter().flatten().collect()
    }

    fn tile_range(&self, sp: &Splat) -> (usize, usize, usize, usize) {
        let (tw, th) = self.tiles();
        let extent = sp.s * (2.0 * (sp.opacity / ALPHA_MIN).ln()).sqrt();
        let clampi = |x: f32, hi: usize| (x.max(0.0) as usize).min(hi);
        let x0 = clampi(((sp.u - extent + 0.5) / TILE as f32).floor(), tw - 1);
        let x1 = clampi(((sp.u + extent + 0.5) / TILE as f32).floor(), tw - 1);
        let y0 = clampi(((sp.v - extent + 0.5) / TILE as f32).floor(), th - 1);
        let y1 = clampi(((sp.v + extent + 0.5) / TILE as f32).floor(), th - 1);
        (x0, x1, y0, y1)
    }

    /// Renders colour, depth and silhouette of `g` seen from `t_camera_world`.
    pub fn render(&self, g: &Gaussians, t_camera_world: &Isometry3<f64>) -> RenderOutput {
        let (w, h) = (self.camera.width, self.camera.height);
        let (tw, th) = self.tiles();
        let rot: Matrix3<f32> = t_camera_world.rotation.to_rotation_matrix().matrix().cast();
        let tr: Vector3<f32> = t_camera_world.translation.vector.cast();
        let splats = self.project(g, &rot, &tr);

        // Bin into tiles (counting sort) in global depth order, so each tile's list comes out front to back
        // without a sort per tile.
        let mut order: Vec<u32> = (0..splats.len() as u32).collect();
        order.par_sort_unstable_by(|&a, &b| {
            splats[a as usize].depth.total_cmp(&splats[b as usize].depth).then(a.cmp(&b))
        });
        let mut counts = vec![0usize; tw * th + 1];
        let ranges: Vec<(usize, usize, usize, usize)> = splats.iter().map(|s| self.tile_range(s)).collect();
        for &(x0, x1, y0, y1) in &ranges {
            for ty in y0..=y1 {
                for tx in x0..=x1 {
                    counts[ty * tw + tx + 1] += 1;
                }
            }
        }
        for k in 0..tw * th {
            counts[k + 1] += counts[k];
        }
        let offsets = counts;
        let mut fill = offsets.clone();
        let mut entries = vec![0u32; offsets[tw * th]];
        for &j in &order {
            let (x0, x1, y0, y1) = ranges[j as usize];
            for ty in y0..=y1 {
                for tx in x0..=x1 {
                    let k = ty * tw + tx;
                    entries[fill[k]] = j;
                    fill[k] += 1;
                }
            }
        }

        let mut color = vec![0f32; w * h * 3];
        let mut depth = vec![0f32; w * h];
        let mut silhouette = vec![0f32; w * h];
        let mut final_t = vec![1f32; w * h];
        let mut n_walked = vec![0u32; w * h];
        let rows = TILE * w;
        color
            .par_chunks_mut(rows * 3)
            .zip(depth.par_chunks_mut(rows))
            .zip(silhouette.par_chunks_mut(rows))
            .zip(final_t.par_chunks_mut(rows))
            .zip(n_walked.par_chunks_mut(rows))
            .enumerate()
            .for_each(|(ty, ((((col, dep), sil), ft), nw))| {
                let mut local: Vec<Lite> = Vec::new();
                for tx in 0..tw {
                    let k = ty * tw + tx;
                    local.clear();
                    local.extend(entries[offsets[k]..offsets[k + 1]].iter().map(|&j| Lite::from(&splats[j as usize])));
                    let (px, py, live) = tile_lanes(tx, ty, w, h);
                    let o = forward_tile(&local, &px, &py, live);
                    for l in 0..LANES {
                        if live[l] == 0.0 {
                            continue;
                        }
                        let (x, ly) = (tx * TILE + l % TILE, l / TILE);
                        let i = ly * w + x;
                        col[3 * i] = o.c[0][l];
                        col[3 * i + 1] = o.c[1][l];
                        col[3 * i + 2] = o.c[2][l];
                        dep[i] = o.d[l];
                        sil[i] = 1.0 - o.t[l];
                        ft[i] = o.t[l];
                        nw[i] = o.walked[l] as u32;
                    }
                }
            });
        RenderOutput { width: w, height: h, color, depth, silhouette, final_t, n_walked, splats, offsets, entries, rot }
    }

    /// The gradients of a loss L with respect to every Gaussian parameter and the camera pose, given ∂L/∂C (RGB,
    /// interleaved), ∂L/∂D and ∂L/∂S per pixel of `out` (rendered from `g` by [`Self::render`]).
    pub fn backward(
        &self,
        g: &Gaussians,
        out: &RenderOutput,
        dl_color: &[f32],
        dl_depth: &[f32],
        dl_sil: &[f32],
    ) -> (GaussianGrads, PoseGrad) {
        let (w, h) = (out.width, out.height);
        let (tw, th) = self.tiles();
        // Per-entry gradients: [du, dv, ds, d_opacity, dr, dg, db, d_depth].
        let mut eg = vec![[0f32; 8]; out.entries.len()];
        {
            let mut rest: &mut [[f32; 8]] = &mut eg;
            let mut rows = Vec::with_capacity(th);
            for ty in 0..th {
                let len = out.offsets[(ty + 1) * tw] - out.offsets[ty * tw];
                let (a, b) = rest.split_at_mut(len);
                rows.push(a);
                rest = b;
            }
            rows.into_par_iter().enumerate().for_each(|(ty, row)| {
                let base = out.offsets[ty * tw];
                let mut local: Vec<Lite> = Vec::new();
                for tx in 0..tw {
                    let k = ty * tw + tx;
                    let (a, b) = (out.offsets[k], out.offsets[k + 1]);
                    let (px, py, live) = tile_lanes(tx, ty, w, h);
                    let mut walked = [0f32; LANES];
                    let mut final_t = [1f32; LANES];
                    let mut gch = [[0f32; LANES]; 5];
                    let mut any = false;
                    for l in 0..LANES {
                        if live[l] == 0.0 {
                            continue;
                        }
                        let i = (ty * TILE + l / TILE) * w + tx * TILE + l % TILE;
                        let g = [dl_color[3 * i], dl_color[3 * i + 1], dl_color[3 * i + 2], dl_depth[i], dl_sil[i]];
                        if out.n_walked[i] == 0 || g == [0.0; 5] {
                            continue;
                        }
                        walked[l] = out.n_walked[i] as f32;
                        final_t[l] = out.final_t[i];
                        for c in 0..5 {
                            gch[c][l] = g[c];
                        }
                        any = true;
                    }
                    if !any {
                        continue;
                    }
                    local.clear();
                    local.extend(out.entries[a..b].iter().map(|&j| Lite::from(&out.splats[j as usize])));
                    backward_tile(&local, &mut row[a - base..b - base], &px, &py, &walked, &final_t, &gch);
                }
            });
        }

        // Sum entries per splat.
        let mut sg = vec![[0f32; 8]; out.splats.len()];
        for (e, &j) in eg.iter().zip(&out.entries) {
            let s = &mut sg[j as usize];
            for c in 0..8 {
                s[c] += e[c];
            }
        }

        // Chain through the projection.
        let c = &self.camera;
        let rt = out.rot.transpose();
        #[allow(clippy::type_complexity)]
        let per: Vec<([f32; 3], f32, f32, [f32; 3], [f64; 6])> = out
            .splats
            .par_iter()
            .zip(sg.par_iter())
            .with_min_len(1024)
            .map(|(sp, e)| {
                let [x, y, z] = sp.pc;
                let inv_z = 1.0 / z;
                let gx = e[0] * c.fx * inv_z;
                let gy = e[1] * c.fy * inv_z;
                let gz =
                    -e[0] * c.fx * x * inv_z * inv_z - e[1] * c.fy * y * inv_z * inv_z + e[7] - e[2] * sp.s * inv_z;
                let gpc = Vector3::new(gx, gy, gz);
                let gm = rt * gpc;
                let g_logr = e[2] * sp.s;
                let g_logit = e[3] * sp.opacity * (1.0 - sp.opacity);
                let p = Vector3::new(x as f64, y as f64, z as f64);
                let gp: Vector3<f64> = gpc.cast();
                let rho_phi = p.cross(&gp);
                (
                    [gm.x, gm.y, gm.z],
                    g_logr,
                    g_logit,
                    [e[4], e[5], e[6]],
                    [gp.x, gp.y, gp.z, rho_phi.x, rho_phi.y, rho_phi.z],
                )
            })
            .collect();
        let mut grads = GaussianGrads::zeros(g.len());
        let mut pose = [0f64; 6];
        for (sp, (gm, glr, glo, gcol, gpose)) in out.splats.iter().zip(per) {
            let i = sp.id as usize;
            grads.means[i] = gm;
            grads.log_radius[i] = glr;
            grads.opacity_logit[i] = glo;
            grads.colors[i] = gcol;
            for k in 0..6 {
                pose[k] += gpose[k];
            }
        }
        (grads, pose)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn cam() -> PinholeCamera {
        PinholeCamera { width: 40, height: 30, fx: 36.0, fy: 35.0, cx: 19.6, cy: 14.8 }
    }

    /// A small random map in front of the camera, overlapping in depth.
    fn scene(seed: u64, n: usize) -> Gaussians {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut g = Gaussians::default();
        for _ in 0..n {
            let z = rng.random_range(1.5..3.0f32);
            g.push(
                [rng.random_range(-1.0..1.0) * z * 0.45, rng.random_range(-1.0..1.0) * z * 0.35, z],
                rng.random_range(0.05..0.2),
                rng.random_range(0.2..0.9),
                [rng.random(), rng.random(), rng.random()],
            );
        }
        g
    }

    /// L = Σ w·(C, D, S) with fixed random weights: its gradient by the backward pass against central differences.
    #[test]
    fn backward_matches_finite_differences() {
        let r = Renderer::new(cam());
        let g = scene(3, 40);
        let pose = Isometry3::from_parts(
            Translation3::new(0.05, -0.02, 0.1),
            UnitQuaternion::from_euler_angles(0.02, -0.03, 0.01),
        );
        let n = 40 * 30;
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let wc: Vec<f32> = (0..3 * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let wd: Vec<f32> = (0..n).map(|_| rng.random_range(-0.3..0.3)).collect();
        let ws: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let loss = |g: &Gaussians, p: &Isometry3<f64>| -> f64 {
            let o = r.render(g, p);
            let mut l = 0f64;
            for (w, c) in wc.iter().zip(&o.color) {
                l += (w * c) as f64;
            }
            for i in 0..n {
                l += (wd[i] * o.depth[i] + ws[i] * o.silhouette[i]) as f64;
            }
            l
        };
        let out = r.render(&g, &pose);
        assert!(out.visible() > 30, "{} visible", out.visible());
        let (grads, gpose) = r.backward(&g, &out, &wc, &wd, &ws);
        let analytic = grads.flat();
        let x0 = g.flat_params();
        let h = 1e-3f32;
        let mut checked = 0;
        let mut worst = 0f64;
        for k in (0..x0.len()).step_by(3) {
            let mut gp = g.clone();
            let mut xp = x0.clone();
            xp[k] += h;
            gp.set_flat_params(&xp);
            let lp = loss(&gp, &pose);
            xp[k] -= 2.0 * h;
            gp.set_flat_params(&xp);
            let lm = loss(&gp, &pose);
            let num = (lp - lm) / (2.0 * h as f64);
            let a = analytic[k] as f64;
            let err = (num - a).abs() / (1.0 + num.abs().max(a.abs()));
            worst = worst.max(err);
            assert!(err < 2e-2, "param {k}: numeric {num}, analytic {a}");
            checked += 1;
        }
        assert!(checked > 80);
        for k in 0..6 {
            let mut xi = [0f64; 6];
            xi[k] = 1e-4;
            let lp = loss(&g, &perturb(&pose, &xi));
            xi[k] = -1e-4;
            let lm = loss(&g, &perturb(&pose, &xi));
            let num = (lp - lm) / 2e-4;
            let err = (num - gpose[k]).abs() / (1.0 + num.abs());
            assert!(err < 2e-2, "pose {k}: numeric {num}, analytic {}", gpose[k]);
        }
        eprintln!("worst relative error {worst:.2e}");
    }

    #[test]
    fn fast_exp_is_accurate() {
        for k in 0..=2000 {
            let x = -8.0 + k as f32 * 0.004;
            let (a, b) = (fast_exp(x), x.exp());
            assert!((a - b).abs() <= 1e-6 * b, "{x}: {a} vs {b}");
        }
    }

    #[test]
    fn compositing_is_front_to_back_and_terminates() {
        // Two opaque-ish Gaussians on the optical axis: the near one's colour dominates and hides the far one.
        let r = Renderer::new(cam());
        let mut g = Gaussians::default();
        g.push([0.0, 0.0, 3.0], 0.5, 0.99, [0.0, 0.0, 1.0]);
        g.push([0.0, 0.0, 1.0], 0.3, 0.99, [1.0, 0.0, 0.0]);
        let o = r.render(&g, &Isometry3::identity());
        let i = 15 * 40 + 20;
        assert!(o.color[3 * i] > 0.95 && o.color[3 * i + 2] < 0.02, "{:?}", &o.color[3 * i..3 * i + 3]);
        assert!((o.depth[i] - 0.99 * 1.0 - 0.0099 * 3.0).abs() < 0.02, "depth {}", o.depth[i]);
        assert!(o.silhouette[i] > 0.99);
        // Nothing behind the camera is drawn.
        let mut b = Gaussians::default();
        b.push([0.0, 0.0, -1.0], 0.5, 0.99, [1.0; 3]);
        let o = r.render(&b, &Isometry3::identity());
        assert_eq!(o.visible(), 0);
        assert!(o.silhouette.iter().all(|&s| s == 0.0));
    }
}
