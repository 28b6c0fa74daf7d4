//! The tile renderer and its backward pass.
//!
//! Forward: every Gaussian is projected (Eq. 9: μ₂D = K E μ / d, r₂D = f r / d, d = (E μ)_z) to a circular splat
//! whose footprint ends where its opacity falls below 1/255; splats are sorted by depth once and binned into
//! 128×16-pixel tiles in that order (so each tile's list is front to back); each pixel composites colour, depth and
//! silhouette (Eq. 10–12) with f = min(0.99, o·exp(−‖p − μ₂D‖² / 2r₂D²)) (shifted to fade in from 0 at the 1/255
//! edge, see `ALPHA_K`) and stops once the transmittance drops below 1e-4 (early termination, as 3DGS).
//!
//! The CPU layout (why it is not the GPU's one-thread-per-pixel loop): a tile's per-pixel state lives in small
//! padded buffers that stay in L1/L2, and each splat of the tile's list visits only the rows of its own footprint,
//! eight pixels of a row at a time as SIMD lanes (a pixel-sized splat, the usual one with r = D/f, is one vector
//! per row). The falloff is separable, exp(−dx²/2s²)·exp(−dy²/2s²), so the `exp`s (a polynomial) are computed once
//! per splat and tile, and a lane costs a few multiplies. The lanes are branch-free (masks as 0/1 factors),
//! compiled for SSE2 and AVX2+FMA and picked at run time; rows of tiles run in parallel (rayon). The earlier 4×4
//! tiles with the 16 pixels as lanes wasted most lanes on splats that touch a few of them and gathered each splat
//! nine times a render: this layout is 2.3× faster at 640×480.
//!
//! A pixel's state is its transmittance alone, negative once it has ended (early termination): no liveness or
//! per-pixel walk count is stored, only how far each tile walked, since on this CPU the tile loops are bound by
//! their loads and stores.
//!
//! Backward: each tile walks its list front to back again as far as the forward did, repeating the forward's
//! compositing decisions bit for bit, and takes what lies behind each splat as the final values less what is
//! composited so far (one running sum of ∂L/∂C·C per pixel), which gives ∂L/∂α, ∂L/∂c, ∂L/∂d per (tile, splat)
//! entry; entries are summed per splat,
//! then chained through the projection to the centre, log radius, opacity logit and colour, and to a left se(3)
//! perturbation of the camera pose:
//! `T_camera_world ← Exp(ξ) · T_camera_world`, ξ = (ρ, φ), so ∂p_c/∂ρ = I and ∂p_c/∂φ = −[p_c]×. Tracking takes
//! the pose-only variant ([`Renderer::backward_pose`]), which skips the colour and opacity sums.

// The lane loops index several arrays in lockstep by lane: explicit indices keep them vectorisable and readable.
#![allow(clippy::needless_range_loop)]

use std::borrow::Cow;

use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use super::frame::PinholeCamera;
use super::model::{GaussianGrads, Gaussians};

/// Tile width and height in pixels. Wide tiles: a splat's footprint (7 to 14 pixels across) crosses a tile's side
/// less often, and each crossing costs another entry, its falloff and its partial row segments. Measured, render +
/// backward of a map step at 640×480: 32×16 80 ms, 64×16 74.6, 128×16 73.2, 160×16 73.6, 64×8 81.7; at 320×240:
/// 32×16 39.5, 64×16 38.1, 128×16 37.8. The tile buffers outgrowing L1 costs less than the entries saved.
pub const TILE_W: usize = 128;
pub const TILE_H: usize = 16;
/// Pixels of a row processed together (one AVX2 vector, two SSE2 ones).
const VL: usize = 8;
/// Row stride of the tile buffers: padded so a segment of `VL` lanes starting at any column stays inside.
const STRIDE: usize = TILE_W + VL;
/// Pixels of a tile buffer (padding included).
const TPX: usize = TILE_H * STRIDE;
const ALPHA_MIN: f32 = 1.0 / 255.0;
const ALPHA_MAX: f32 = 0.99;
const T_MIN: f32 = 1e-4;
/// α = (min(o·G, 0.99) − 1/255)·K: a splat fades in from zero at the edge of its footprint, so the image is continuous
/// in every parameter (3DGS cuts at 1/255 instead, a jump that finite differences and Adam both see).
const ALPHA_K: f32 = ALPHA_MAX / (ALPHA_MAX - ALPHA_MIN);
/// Centres nearer than this to the camera plane are not drawn.
pub const NEAR_M: f32 = 0.05;
/// Lane offsets within a segment.
const LANE_X: [f32; VL] = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0];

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

/// ln x for x > 0 (finite): x = 2^e·m with m in [√½, √2), ln m = 2 atanh((m − 1)/(m + 1)) by its series to z⁹
/// (relative error < 1e-7). As `fast_exp`, branch-free arithmetic that vectorises, where libm's `logf` is a call.
#[inline(always)]
pub fn fast_ln(x: f32) -> f32 {
    let bits = x.to_bits() as i32;
    // Exponent of x relative to √½: m = x / 2^e lands in [√½, √2).
    let e = (bits.wrapping_sub(0x3f35_04f3)) >> 23;
    let m = f32::from_bits((bits.wrapping_sub(e.wrapping_shl(23))) as u32);
    let z = (m - 1.0) / (m + 1.0);
    let z2 = z * z;
    let p = 2.0 * z * (1.0 + z2 * (1.0 / 3.0 + z2 * (1.0 / 5.0 + z2 * (1.0 / 7.0 + z2 * (1.0 / 9.0)))));
    e as f32 * std::f32::consts::LN_2 + p
}

/// `a·b + c`, fused where the caller runs with FMA (a plain `mul_add` would be a library call without it).
#[inline(always)]
pub(crate) fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA { a.mul_add(b, c) } else { a * b + c }
}

/// The part of a splat the tile loops read, packed (40 bytes).
#[derive(Debug, Clone, Copy, Default)]
struct Lite {
    u: f32,
    v: f32,
    inv_2s2: f32,
    opacity: f32,
    color: [f32; 3],
    depth: f32,
    s: f32,
    /// Footprint radius in pixels.
    ext: f32,
}

impl From<&Splat> for Lite {
    fn from(s: &Splat) -> Lite {
        Lite {
            u: s.u,
            v: s.v,
            inv_2s2: s.inv_2s2,
            opacity: s.opacity,
            color: s.color,
            depth: s.depth,
            s: s.s,
            ext: s.ext,
        }
    }
}

/// The `VL` lanes of `a` from index `i` (the tile buffers and the column factors are padded, so every segment
/// start is in range).
#[inline(always)]
fn seg(a: &mut [f32], i: usize) -> &mut [f32; VL] {
    (&mut a[i..i + VL]).try_into().expect("padded tile row")
}

/// The same, read-only.
#[inline(always)]
fn seg_ref(a: &[f32], i: usize) -> &[f32; VL] {
    a[i..i + VL].try_into().expect("padded tile row")
}

/// The tile rows and first columns of the segments `sp`'s footprint covers in the tile at (`ox`, `oy`): rows
/// `y0..=y1`, columns `x0..=x1` (tile-local; empty when `y0 > y1` or `x0 > x1`).
#[inline(always)]
fn footprint(sp: &Lite, ox: f32, oy: f32) -> (usize, usize, usize, usize) {
    // A hair wider than the exact footprint: a pixel left out would only have α ≈ 0 (the fade-in), but none should be.
    let e = sp.ext + 1e-3;
    let lo = |c: f32| (c - e).ceil().max(0.0) as usize;
    let hi = |c: f32, n: usize| ((c + e).floor().min(n as f32 - 1.0)).max(-1.0) as isize;
    let (x0, y0) = (lo(sp.u - ox), lo(sp.v - oy));
    let (x1, y1) = (hi(sp.u - ox, TILE_W), hi(sp.v - oy, TILE_H));
    if x1 < x0 as isize || y1 < y0 as isize {
        return (1, 0, 1, 0);
    }
    (x0, x1 as usize, y0, y1 as usize)
}

/// Per-pixel forward state of one tile, in padded rows (`STRIDE` apart).
struct TileOut {
    /// Transmittance; negative (−T) once the pixel has ended, and −1 outside the image, so that no separate
    /// liveness buffer has to be loaded and stored: a pixel composites only while T > 0.
    t: [f32; TPX],
    c: [[f32; TPX]; 3],
    d: [f32; TPX],
}

impl TileOut {
    fn new() -> Box<TileOut> {
        Box::new(TileOut { t: [-1.0; TPX], c: [[0.0; TPX]; 3], d: [0.0; TPX] })
    }

    /// Resets the buffers for the tile whose in-image part is `cols` × `rows` pixels.
    fn reset(&mut self, cols: usize, rows: usize) {
        self.t.fill(-1.0);
        for y in 0..rows {
            self.t[y * STRIDE..y * STRIDE + cols].fill(1.0);
        }
        for c in &mut self.c {
            c.fill(0.0);
        }
        self.d.fill(0.0);
    }
}

/// Per-pixel backward state of one tile.
struct TileBack {
    /// Transmittance in front of the current splat (the walk goes front to back), negative once the pixel ended,
    /// as in [`TileOut`].
    t: [f32; TPX],
    /// ∂L/∂(r, g, b, depth, silhouette) of each pixel.
    gch: [[f32; TPX]; 5],
    /// Σ_c ∂L/∂C_c · C_c over what is composited behind the current splat: the final values' sum to start with,
    /// less each splat's share as the walk passes it.
    behind: [f32; TPX],
}

impl TileBack {
    fn new() -> Box<TileBack> {
        Box::new(TileBack { t: [1.0; TPX], gch: [[0.0; TPX]; 5], behind: [0.0; TPX] })
    }
}

/// The tile kernels compiled twice: for the baseline target (SSE2, 4 lanes a vector) and with AVX2 + FMA (8 lanes),
/// chosen at run time; the release profile does not set `target-cpu`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn forward_tile_avx2(list: &[Lite], ox: f32, oy: f32, o: &mut TileOut) -> usize {
    forward_tile_body::<true>(list, ox, oy, o)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn backward_tile_avx2<const FULL: bool, const SIL: bool>(
    list: &[Lite],
    n_max: usize,
    grads: &mut [[f32; 8]],
    ox: f32,
    oy: f32,
    b: &mut TileBack,
) {
    backward_tile_body::<FULL, SIL, true>(list, n_max, grads, ox, oy, b)
}

pub(crate) fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Returns how many entries of `list` the tile walked before every pixel had ended. `wide`: use the AVX2 kernel
/// where the CPU has it.
fn forward_tile(list: &[Lite], ox: f32, oy: f32, o: &mut TileOut, wide: bool) -> usize {
    #[cfg(target_arch = "x86_64")]
    if wide && has_avx2() {
        // SAFETY: the CPU supports AVX2 and FMA (checked at run time).
        return unsafe { forward_tile_avx2(list, ox, oy, o) };
    }
    forward_tile_body::<false>(list, ox, oy, o)
}

/// `sil`: whether any pixel has a silhouette gradient (the losses here have none, which saves a channel).
#[allow(clippy::too_many_arguments)]
fn backward_tile<const FULL: bool>(
    list: &[Lite],
    n_max: usize,
    grads: &mut [[f32; 8]],
    ox: f32,
    oy: f32,
    b: &mut TileBack,
    sil: bool,
    wide: bool,
) {
    #[cfg(target_arch = "x86_64")]
    if wide && has_avx2() {
        // SAFETY: the CPU supports AVX2 and FMA (checked at run time).
        return unsafe {
            if sil {
                backward_tile_avx2::<FULL, true>(list, n_max, grads, ox, oy, b)
            } else {
                backward_tile_avx2::<FULL, false>(list, n_max, grads, ox, oy, b)
            }
        };
    }
    if sil {
        backward_tile_body::<FULL, true, false>(list, n_max, grads, ox, oy, b)
    } else {
        backward_tile_body::<FULL, false, false>(list, n_max, grads, ox, oy, b)
    }
}

/// The falloff exp(−(dx² + dy²)/2s²) of `sp` is separable: exp(−dx²/2s²)·exp(−dy²/2s²). One entry's column
/// factors (`gx`, by tile column, for the segments from `x0`) and row factors (`gy`, by tile row) cost a few vector
/// `exp`s, after which a segment is a few multiplies: the per-pixel `exp` was most of the kernel's time.
#[inline(always)]
fn falloff(sp: &Lite, ox: f32, oy: f32, x0: usize, x1: usize, gx: &mut [f32; STRIDE], gy: &mut [f32; TILE_H]) {
    let mut x = x0;
    while x <= x1 {
        let fx = ox + x as f32 - sp.u;
        let g = seg(gx, x);
        for l in 0..VL {
            let dx = fx + LANE_X[l];
            g[l] = fast_exp(-dx * dx * sp.inv_2s2);
        }
        x += VL;
    }
    let fy = oy - sp.v;
    for y in 0..TILE_H {
        let dy = fy + y as f32;
        gy[y] = fast_exp(-dy * dy * sp.inv_2s2);
    }
}

/// One pixel's compositing step with a splat of pre-clamp opacity·falloff `raw`, at transmittance `t` (negative:
/// ended): returns (α, the weight α·T, the new transmittance), α and the weight 0 where the pixel does not composite.
/// Shared by the forward and the backward pass, which repeats the forward's decisions bit for bit from it.
#[inline(always)]
fn composite(raw: f32, t: f32) -> (f32, f32, f32) {
    let alpha = (raw.min(ALPHA_MAX) - ALPHA_MIN).max(0.0) * ALPHA_K;
    let w0 = alpha * t;
    // Early termination (3DGS): the splat that would take T below T_MIN ends the pixel, uncomposited. An ended
    // pixel (t < 0) never passes the test again: t − α·t < 0.
    let on = (t - w0) >= T_MIN;
    if on { (alpha, w0, t - w0) } else { (0.0, 0.0, -t.abs()) }
}

/// Composites `list` (front to back) over the tile whose top-left pixel is (`ox`, `oy`), visiting each splat's
/// footprint only. `o` comes reset ([`TileOut::reset`]). Returns how many entries the tile walked: all of them, or
/// fewer where every pixel ended early.
#[inline(always)]
fn forward_tile_body<const FMA: bool>(list: &[Lite], ox: f32, oy: f32, o: &mut TileOut) -> usize {
    let (mut gx, mut gy) = ([0f32; STRIDE], [0f32; TILE_H]);
    for (n, sp) in list.iter().enumerate() {
        // Early termination of the whole tile, checked now and then: a check scans the whole tile (272 vectors at
        // 128×16), and on maps seeded from depth it rarely fires, so every 32 entries it cost 1 % of a map update.
        if n % 256 == 255 && lane_max(&o.t) <= 0.0 {
            return n;
        }
        let (x0, x1, y0, y1) = footprint(sp, ox, oy);
        if y0 > y1 {
            continue;
        }
        falloff(sp, ox, oy, x0, x1, &mut gx, &mut gy);
        for y in y0..=y1 {
            let gyo = gy[y] * sp.opacity;
            let mut x = x0;
            while x <= x1 {
                let i = y * STRIDE + x;
                let g = seg_ref(&gx, x);
                let t = seg(&mut o.t, i);
                let dep = seg(&mut o.d, i);
                let [c0, c1, c2] = &mut o.c;
                let (c0, c1, c2) = (seg(c0, i), seg(c1, i), seg(c2, i));
                // Branch-free (selects), so that the lane loop vectorises. Outside the footprint o·G < 1/255, so
                // α is 0 there without a separate test.
                for l in 0..VL {
                    let (_, wgt, tn) = composite(g[l] * gyo, t[l]);
                    c0[l] = madd::<FMA>(sp.color[0], wgt, c0[l]);
                    c1[l] = madd::<FMA>(sp.color[1], wgt, c1[l]);
                    c2[l] = madd::<FMA>(sp.color[2], wgt, c2[l]);
                    dep[l] = madd::<FMA>(sp.depth, wgt, dep[l]);
                    t[l] = tn;
                }
                x += VL;
            }
        }
    }
    list.len()
}

/// Largest value of a buffer, in `VL` partial maxima (a serial fold would not vectorise).
#[inline(always)]
fn lane_max(a: &[f32; TPX]) -> f32 {
    let mut m = [f32::MIN; VL];
    for chunk in a.chunks_exact(VL) {
        for l in 0..VL {
            m[l] = m[l].max(chunk[l]);
        }
    }
    m.iter().fold(f32::MIN, |a, &b| a.max(b))
}

/// The backward pass of one tile: walks the first `n_max` entries of `list` (as far as the forward pass walked)
/// front to back, repeating the forward's compositing decisions ([`composite`]), and writes
/// ∂L/∂(u, v, s, opacity, r, g, b, depth) of every entry to `grads` (same order as `list`). `b` comes with `t` = 1,
/// each pixel's ∂L/∂(C, D, S) (0 outside the image and for pixels to skip) and `behind` = Σ ∂L/∂C·C of its final
/// values.
/// Front to back, what lies behind splat i follows from the final values less what is composited so far:
/// ∂L/∂α_i = T_i Σ_c g_c c_i − (G_final − G_≤i) / (1 − α_i), with G = Σ_c g_c C_c. So the loop carries T (a
/// multiply) and one running sum per pixel, instead of T (a divide, on the loop-carried path) and one composite
/// per channel as the back-to-front walk does.
/// Without `FULL` only what the pose needs (u, v, s, depth) is summed; without `SIL` the silhouette gradient is
/// taken as zero. With `FMA` the sums are fused multiply-adds (the AVX2 build).
#[inline(always)]
fn backward_tile_body<const FULL: bool, const SIL: bool, const FMA: bool>(
    list: &[Lite],
    n_max: usize,
    grads: &mut [[f32; 8]],
    ox: f32,
    oy: f32,
    b: &mut TileBack,
) {
    let nch = if SIL { 5 } else { 4 };
    let n_max = n_max.min(list.len());
    // Entries no pixel reached have no gradient.
    grads[n_max..].fill([0.0; 8]);
    let (mut gx, mut gy) = ([0f32; STRIDE], [0f32; TILE_H]);
    for m in 0..n_max {
        let sp = &list[m];
        let (x0, x1, y0, y1) = footprint(sp, ox, oy);
        if y0 > y1 {
            grads[m] = [0.0; 8];
            continue;
        }
        falloff(sp, ox, oy, x0, x1, &mut gx, &mut gy);
        let ch = [sp.color[0], sp.color[1], sp.color[2], sp.depth, 1.0];
        let mut e = [[0f32; VL]; 8];
        for y in y0..=y1 {
            let dy = oy + y as f32 - sp.v;
            let gyr = gy[y];
            // As the forward computes it, so that the decisions match bit for bit.
            let gyo = gyr * sp.opacity;
            let dy2 = dy * dy;
            let mut x = x0;
            while x <= x1 {
                let i = y * STRIDE + x;
                let fx = ox + x as f32 - sp.u;
                let gxs = seg_ref(&gx, x);
                let t = seg(&mut b.t, i);
                let behind = seg(&mut b.behind, i);
                let g = [
                    seg_ref(&b.gch[0], i),
                    seg_ref(&b.gch[1], i),
                    seg_ref(&b.gch[2], i),
                    seg_ref(&b.gch[3], i),
                    seg_ref(&b.gch[4], i),
                ];
                for l in 0..VL {
                    let dx = fx + LANE_X[l];
                    let gauss = gxs[l] * gyr;
                    let raw = gxs[l] * gyo;
                    let tl = t[l];
                    let (alpha, wgt, tn) = composite(raw, tl);
                    t[l] = tn;
                    let mut gci = 0f32;
                    for c in 0..nch {
                        gci = madd::<FMA>(g[c][l], ch[c], gci);
                    }
                    let bh = madd::<FMA>(-wgt, gci, behind[l]);
                    behind[l] = bh;
                    let dl_dalpha = madd::<FMA>(tl, gci, -(bh / (1.0 - alpha)));
                    if FULL {
                        for c in 0..3 {
                            e[4 + c][l] = madd::<FMA>(wgt, g[c][l], e[4 + c][l]);
                        }
                    }
                    e[7][l] = madd::<FMA>(wgt, g[3][l], e[7][l]);
                    // α is linear in o·G between the clamps (α > 0: composited and above 1/255); the slope
                    // ALPHA_K and the other per-splat factors are applied to the sums below.
                    let gg = dl_dalpha * (((alpha > 0.0) & (raw < ALPHA_MAX)) as u32 as f32);
                    if FULL {
                        e[3][l] = madd::<FMA>(gg, gauss, e[3][l]);
                    }
                    let p = gg * raw;
                    e[0][l] = madd::<FMA>(p, dx, e[0][l]);
                    e[1][l] = madd::<FMA>(p, dy, e[1][l]);
                    e[2][l] = madd::<FMA>(p, madd::<FMA>(dx, dx, dy2), e[2][l]);
                }
                x += VL;
            }
        }
        // ∂(o·G)/∂(u, v) = o·G·(dx, dy)·2k, ∂(o·G)/∂s = o·G·(dx² + dy²)·2k/s with k = 1/2s².
        let k2 = 2.0 * sp.inv_2s2 * ALPHA_K;
        let scale = [k2, k2, k2 / sp.s, ALPHA_K, 1.0, 1.0, 1.0, 1.0];
        let out = &mut grads[m];
        for c in 0..8 {
            // Pairwise, so the reduction does not serialise.
            let s = &e[c];
            out[c] = scale[c] * (((s[0] + s[1]) + (s[2] + s[3])) + ((s[4] + s[5]) + (s[6] + s[7])));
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
    /// Footprint radius in pixels: where o·exp(−d²/2s²) reaches 1/255.
    ext: f32,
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

/// The working arrays of a render and its backward pass, kept with the output so that a loop that renders into
/// the same [`RenderOutput`] ([`Renderer::render_into`]) allocates nothing per iteration: fresh multi-megabyte
/// buffers every iteration cost ≈9 % of a map update at 640×480 in page faults alone.
#[derive(Debug, Clone, Default)]
struct Scratch {
    /// Every Gaussian's splat, `None` where it is not drawn (index = map index).
    raw: Vec<Option<Splat>>,
    keys: Vec<u64>,
    ranges: Vec<[u32; 4]>,
    fill: Vec<usize>,
    /// Per tile entry, then per splat: ∂L/∂(u, v, s, opacity, r, g, b, depth).
    entry_grads: Vec<[f32; 8]>,
    splat_grads: Vec<[f32; 8]>,
    /// Map index → splat index (`u32::MAX`: not drawn).
    inv: Vec<u32>,
}

/// One rendered view and what the backward pass needs of it.
#[derive(Debug, Clone, Default)]
pub struct RenderOutput {
    pub width: usize,
    pub height: usize,
    /// RGB, interleaved, row-major.
    pub color: Vec<f32>,
    /// Composited depth (Eq. 11), metres; 0 where nothing is drawn.
    pub depth: Vec<f32>,
    /// Silhouette (Eq. 12) in [0, 1].
    pub silhouette: Vec<f32>,
    /// Per tile: how many entries of its list the forward pass walked (the backward walks as far).
    tile_walked: Vec<u32>,
    splats: Vec<Splat>,
    /// Entries (splat indices) of tile k are `entries[offsets[k]..offsets[k + 1]]`, front to back.
    offsets: Vec<usize>,
    entries: Vec<u32>,
    /// `splats` packed for the tile loops, same order.
    lites: Vec<Lite>,
    rot: Matrix3<f32>,
    scratch: Scratch,
}

impl RenderOutput {
    /// Number of Gaussians that reached the image.
    pub fn visible(&self) -> usize {
        self.splats.len()
    }

    /// (tile entries, tile-list entries walked before the tile's pixels ended, on average over tiles): the
    /// renderer's work.
    pub fn work(&self) -> (usize, f64) {
        let walked: u64 = self.tile_walked.iter().map(|&n| n as u64).sum();
        (self.entries.len(), walked as f64 / self.tile_walked.len().max(1) as f64)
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
    /// Whether the tile loops may use the AVX2 kernels (false only in the tests of the baseline ones, which are
    /// what an aarch64 host such as the robot's Pi runs).
    wide: bool,
}

impl Renderer {
    pub fn new(camera: PinholeCamera) -> Renderer {
        Renderer { camera, wide: true }
    }

    /// The renderer of the coarse level: [`PinholeCamera::halved`], the same kernels.
    pub fn halved(&self) -> Renderer {
        Renderer { camera: self.camera.halved(), wide: self.wide }
    }

    fn tiles(&self) -> (usize, usize) {
        (self.camera.width.div_ceil(TILE_W), self.camera.height.div_ceil(TILE_H))
    }

    /// Gaussian `i` projected (Eq. 9), `None` where it is not drawn: behind the near plane, transparent, or off
    /// the image.
    #[inline(always)]
    fn splat_of(&self, g: &Gaussians, rot: &Matrix3<f32>, tr: &Vector3<f32>, i: usize) -> Option<Splat> {
        let c = &self.camera;
        let (w, h) = (c.width as f32, c.height as f32);
        let m = g.means[i];
        let pc = rot * Vector3::new(m[0], m[1], m[2]) + tr;
        if pc.z < NEAR_M || !pc.z.is_finite() {
            return None;
        }
        // `model::sigmoid` by `fast_exp` (clamped where e^x would overflow its exponent bits).
        let opacity = 1.0 / (1.0 + fast_exp((-g.opacity_logit[i]).min(80.0)));
        if opacity < ALPHA_MIN {
            return None;
        }
        let inv_z = 1.0 / pc.z;
        let u = c.fx * pc.x * inv_z + c.cx;
        let v = c.fy * pc.y * inv_z + c.cy;
        let s = (c.fx * fast_exp(g.log_radius[i].min(80.0)) * inv_z).max(1e-4);
        // Where o·exp(−d²/2s²) reaches 1/255: nothing beyond it is composited.
        let extent = s * (2.0 * fast_ln(opacity / ALPHA_MIN)).sqrt();
        if u + extent < -0.5 || v + extent < -0.5 || u - extent > w - 0.5 || v - extent > h - 0.5 {
            return None;
        }
        Some(Splat {
            u,
            v,
            s,
            inv_2s2: 0.5 / (s * s),
            ext: extent,
            depth: pc.z,
            opacity,
            color: g.colors[i],
            pc: [pc.x, pc.y, pc.z],
            id: i as u32,
        })
    }

    fn tile_range(&self, sp: &Splat) -> [u32; 4] {
        let (tw, th) = self.tiles();
        let extent = sp.ext + 1e-3;
        let clampi = |x: f32, hi: usize| (x.max(0.0) as usize).min(hi) as u32;
        // Truncation after the clamp at 0 is the floor (a `floor` call on the baseline target, without SSE4.1).
        let x0 = clampi((sp.u - extent + 0.5) / TILE_W as f32, tw - 1);
        let x1 = clampi((sp.u + extent + 0.5) / TILE_W as f32, tw - 1);
        let y0 = clampi((sp.v - extent + 0.5) / TILE_H as f32, th - 1);
        let y1 = clampi((sp.v + extent + 0.5) / TILE_H as f32, th - 1);
        [x0, x1, y0, y1]
    }

    /// Renders colour, depth and silhouette of `g` seen from `t_camera_world`.
    pub fn render(&self, g: &Gaussians, t_camera_world: &Isometry3<f64>) -> RenderOutput {
        let mut out = RenderOutput::default();
        self.render_into(g, t_camera_world, &mut out);
        out
    }

    /// [`Self::render`] into `out`, reusing its buffers (what the tracking and mapping loops do).
    pub fn render_into(&self, g: &Gaussians, t_camera_world: &Isometry3<f64>, out: &mut RenderOutput) {
        let (w, h) = (self.camera.width, self.camera.height);
        let (tw, th) = self.tiles();
        let rot: Matrix3<f32> = t_camera_world.rotation.to_rotation_matrix().matrix().cast();
        let tr: Vector3<f32> = t_camera_world.translation.vector.cast();
        let RenderOutput { splats, lites, offsets, entries, scratch: sc, .. } = out;
        // An indexed map, so that rayon writes straight into `raw`'s reused capacity (a `filter_map` collect goes
        // through per-thread lists).
        sc.raw.clear();
        sc.raw.par_extend((0..g.len()).into_par_iter().with_min_len(4096).map(|i| self.splat_of(g, &rot, &tr, i)));
        // Sort the splats themselves by depth (keys: positive f32 bits order as the values, then the index for a
        // stable order), then bin into tiles (counting sort) in that order: each tile's list comes out front to back
        // and reads the splats in increasing address order.
        sc.keys.clear();
        sc.keys.par_extend(
            sc.raw
                .par_iter()
                .enumerate()
                .with_min_len(4096)
                .filter_map(|(i, s)| s.as_ref().map(|s| ((s.depth.to_bits() as u64) << 32) | i as u64)),
        );
        sc.keys.par_sort_unstable();
        let raw = &sc.raw;
        splats.clear();
        splats.par_extend(
            sc.keys
                .par_iter()
                .with_min_len(4096)
                .map(|&k| raw[(k & 0xffff_ffff) as usize].expect("keys index drawn splats")),
        );
        // The tile loops' part of each splat, packed: the lists gather from this smaller array.
        lites.clear();
        lites.par_extend(splats.par_iter().with_min_len(4096).map(Lite::from));
        sc.ranges.clear();
        sc.ranges.par_extend(splats.par_iter().with_min_len(4096).map(|s| self.tile_range(s)));
        offsets.clear();
        offsets.resize(tw * th + 1, 0);
        for &[x0, x1, y0, y1] in &sc.ranges {
            let (x0, x1, y0, y1) = (x0 as usize, x1 as usize, y0 as usize, y1 as usize);
            for ty in y0..=y1 {
                for tx in x0..=x1 {
                    offsets[ty * tw + tx + 1] += 1;
                }
            }
        }
        for k in 0..tw * th {
            offsets[k + 1] += offsets[k];
        }
        let offsets = &*offsets;
        sc.fill.clear();
        sc.fill.extend_from_slice(offsets);
        let fill = &mut sc.fill;
        entries.clear();
        entries.resize(offsets[tw * th], 0);
        for (j, &[x0, x1, y0, y1]) in sc.ranges.iter().enumerate() {
            let (x0, x1, y0, y1) = (x0 as usize, x1 as usize, y0 as usize, y1 as usize);
            for ty in y0..=y1 {
                for tx in x0..=x1 {
                    let k = ty * tw + tx;
                    entries[fill[k]] = j as u32;
                    fill[k] += 1;
                }
            }
        }
        let (entries, lites) = (&*entries, &*lites);

        // Every pixel is written below.
        out.color.resize(w * h * 3, 0.0);
        out.depth.resize(w * h, 0.0);
        out.silhouette.resize(w * h, 0.0);
        out.tile_walked.resize(tw * th, 0);
        let RenderOutput { color, depth, silhouette, tile_walked, .. } = out;
        let rows = TILE_H * w;
        color
            .par_chunks_mut(rows * 3)
            .zip(depth.par_chunks_mut(rows))
            .zip(silhouette.par_chunks_mut(rows))
            .zip(tile_walked.par_chunks_mut(tw))
            .enumerate()
            .for_each(|(ty, (((col, dep), sil), nw))| {
                let mut local: Vec<Lite> = Vec::new();
                let mut o = TileOut::new();
                let rows_in = (h - ty * TILE_H).min(TILE_H);
                for tx in 0..tw {
                    let k = ty * tw + tx;
                    let cols_in = (w - tx * TILE_W).min(TILE_W);
                    local.clear();
                    local.extend(entries[offsets[k]..offsets[k + 1]].iter().map(|&j| lites[j as usize]));
                    o.reset(cols_in, rows_in);
                    let (ox, oy) = ((tx * TILE_W) as f32, (ty * TILE_H) as f32);
                    nw[tx] = forward_tile(&local, ox, oy, &mut o, self.wide) as u32;
                    for ly in 0..rows_in {
                        for lx in 0..cols_in {
                            let b = ly * STRIDE + lx;
                            let i = ly * w + tx * TILE_W + lx;
                            col[3 * i] = o.c[0][b];
                            col[3 * i + 1] = o.c[1][b];
                            col[3 * i + 2] = o.c[2][b];
                            dep[i] = o.d[b];
                            sil[i] = 1.0 - o.t[b].abs();
                        }
                    }
                }
            });
        out.width = w;
        out.height = h;
        out.rot = rot;
    }

    /// The gradients of a loss L with respect to every Gaussian parameter and the camera pose, given ∂L/∂C (RGB,
    /// interleaved), ∂L/∂D and ∂L/∂S per pixel of `out` (rendered from `g` by [`Self::render`]).
    pub fn backward(
        &self,
        g: &Gaussians,
        out: &mut RenderOutput,
        dl_color: &[f32],
        dl_depth: &[f32],
        dl_sil: &[f32],
    ) -> (GaussianGrads, PoseGrad) {
        let mut grads = GaussianGrads::default();
        let pose = self.backward_into(g, out, dl_color, dl_depth, dl_sil, &mut grads);
        (grads, pose)
    }

    /// [`Self::backward`] into `grads` (resized to the map), reusing its buffers and `out`'s.
    pub fn backward_into(
        &self,
        g: &Gaussians,
        out: &mut RenderOutput,
        dl_color: &[f32],
        dl_depth: &[f32],
        dl_sil: &[f32],
        grads: &mut GaussianGrads,
    ) -> PoseGrad {
        self.splat_grads::<true>(out, dl_color, dl_depth, dl_sil);
        self.chain(g, out, grads)
    }

    /// The gradient with respect to the camera pose alone (tracking): the same as [`Self::backward`]'s second half,
    /// without the per-Gaussian colour and opacity terms.
    pub fn backward_pose(
        &self,
        out: &mut RenderOutput,
        dl_color: &[f32],
        dl_depth: &[f32],
        dl_sil: &[f32],
    ) -> PoseGrad {
        self.splat_grads::<false>(out, dl_color, dl_depth, dl_sil);
        let c = &self.camera;
        out.splats
            .par_iter()
            .zip(out.scratch.splat_grads.par_iter())
            .with_min_len(4096)
            .map(|(sp, e)| pose_of(&splat_chain(c, sp, e).0, &sp.pc))
            .reduce(|| [0f64; 6], |a, b| std::array::from_fn(|k| a[k] + b[k]))
    }

    /// ∂L/∂(u, v, s, opacity, r, g, b, depth) of every splat of `out` into its `scratch.splat_grads` (colour and
    /// opacity left 0 without `FULL`).
    fn splat_grads<const FULL: bool>(
        &self,
        out: &mut RenderOutput,
        dl_color: &[f32],
        dl_depth: &[f32],
        dl_sil: &[f32],
    ) {
        let sil = dl_sil.iter().any(|&v| v != 0.0);
        let (w, h) = (out.width, out.height);
        let (tw, th) = self.tiles();
        let RenderOutput { entries, offsets, lites, tile_walked, color, depth, silhouette, splats, scratch, .. } = out;
        let (entries, offsets, lites, tile_walked) = (&*entries, &*offsets, &*lites, &*tile_walked);
        let (color, depth, silhouette) = (&*color, &*depth, &*silhouette);
        // Per-entry gradients: [du, dv, ds, d_opacity, dr, dg, db, d_depth]. Every entry is written below (the
        // tile kernel zeroes what it does not reach), so the reused buffer needs no clearing.
        let eg = &mut scratch.entry_grads;
        eg.resize(entries.len(), [0.0; 8]);
        {
            let mut rest: &mut [[f32; 8]] = eg;
            let mut rows = Vec::with_capacity(th);
            for ty in 0..th {
                let len = offsets[(ty + 1) * tw] - offsets[ty * tw];
                let (a, b) = rest.split_at_mut(len);
                rows.push(a);
                rest = b;
            }
            rows.into_par_iter().enumerate().for_each(|(ty, row)| {
                let base = offsets[ty * tw];
                let mut local: Vec<Lite> = Vec::new();
                let mut b = TileBack::new();
                let rows_in = (h - ty * TILE_H).min(TILE_H);
                for tx in 0..tw {
                    let k = ty * tw + tx;
                    let (lo, hi) = (offsets[k], offsets[k + 1]);
                    let ent = &mut row[lo - base..hi - base];
                    let cols_in = (w - tx * TILE_W).min(TILE_W);
                    b.t.fill(1.0);
                    b.behind.fill(0.0);
                    for gc in &mut b.gch {
                        gc.fill(0.0);
                    }
                    let mut any = false;
                    for ly in 0..rows_in {
                        for lx in 0..cols_in {
                            let i = (ty * TILE_H + ly) * w + tx * TILE_W + lx;
                            let gp =
                                [dl_color[3 * i], dl_color[3 * i + 1], dl_color[3 * i + 2], dl_depth[i], dl_sil[i]];
                            if gp == [0.0; 5] {
                                continue;
                            }
                            let fin = [color[3 * i], color[3 * i + 1], color[3 * i + 2], depth[i], silhouette[i]];
                            let bi = ly * STRIDE + lx;
                            for c in 0..5 {
                                b.gch[c][bi] = gp[c];
                                b.behind[bi] += gp[c] * fin[c];
                            }
                            any = true;
                        }
                    }
                    let n_max = tile_walked[k] as usize;
                    if !any || n_max == 0 {
                        ent.fill([0.0; 8]);
                        continue;
                    }
                    local.clear();
                    local.extend(entries[lo..hi].iter().map(|&j| lites[j as usize]));
                    let (ox, oy) = ((tx * TILE_W) as f32, (ty * TILE_H) as f32);
                    backward_tile::<FULL>(&local, n_max, ent, ox, oy, &mut b, sil, self.wide);
                }
            });
        }

        // Sum entries per splat.
        let sg = &mut scratch.splat_grads;
        sg.clear();
        sg.resize(splats.len(), [0.0; 8]);
        for (e, &j) in eg.iter().zip(entries) {
            let s = &mut sg[j as usize];
            for c in 0..8 {
                s[c] += e[c];
            }
        }
    }

    /// Chains the per-splat gradients (`out.scratch.splat_grads`) through the projection to every Gaussian
    /// parameter (into `grads`) and the pose.
    fn chain(&self, g: &Gaussians, out: &mut RenderOutput, grads: &mut GaussianGrads) -> PoseGrad {
        let c = &self.camera;
        let rt = out.rot.transpose();
        let RenderOutput { splats, scratch: sc, .. } = out;
        sc.inv.clear();
        sc.inv.resize(g.len(), u32::MAX);
        for (k, sp) in splats.iter().enumerate() {
            sc.inv[sp.id as usize] = k as u32;
        }
        let n = g.len();
        grads.means.resize(n, [0.0; 3]);
        grads.log_radius.resize(n, 0.0);
        grads.opacity_logit.resize(n, 0.0);
        grads.colors.resize(n, [0.0; 3]);
        let (inv, sg, splats) = (&sc.inv, &sc.splat_grads, &*splats);
        // One pass over the map in order, in parallel: each Gaussian chains its splat's gradient (if it has one)
        // and writes all its parameters' gradients (separate per-parameter gathers through a per-splat array
        // cost twice the memory traffic).
        grads
            .means
            .par_iter_mut()
            .zip(grads.log_radius.par_iter_mut())
            .zip(grads.opacity_logit.par_iter_mut())
            .zip(grads.colors.par_iter_mut())
            .enumerate()
            .with_min_len(4096)
            .map(|(i, (((gm, gr), go), gc))| {
                let Some(k) = Some(inv[i] as usize).filter(|&k| k < splats.len()) else {
                    (*gm, *gr, *go, *gc) = ([0.0; 3], 0.0, 0.0, [0.0; 3]);
                    return [0f64; 6];
                };
                let (sp, e) = (&splats[k], &sg[k]);
                let (gpc, g_logr) = splat_chain(c, sp, e);
                let m = rt * gpc;
                *gm = [m.x, m.y, m.z];
                *gr = g_logr;
                *go = e[3] * sp.opacity * (1.0 - sp.opacity);
                *gc = [e[4], e[5], e[6]];
                pose_of(&gpc, &sp.pc)
            })
            .reduce(|| [0f64; 6], |a, b| std::array::from_fn(|k| a[k] + b[k]))
    }
}

/// A renderer with what a tracking or mapping loop renders and differentiates into: the last render and the
/// per-pixel loss gradients (colour, depth; the silhouette's stays zero, as no loss here has one). One per
/// resolution level of the coarse-to-fine loops.
pub(crate) struct RenderLevel<'a> {
    pub renderer: Cow<'a, Renderer>,
    pub out: RenderOutput,
    pub dl_c: Vec<f32>,
    pub dl_d: Vec<f32>,
    zero_s: Vec<f32>,
}

impl<'a> RenderLevel<'a> {
    pub fn new(renderer: Cow<'a, Renderer>) -> RenderLevel<'a> {
        let n = renderer.camera.pixels();
        RenderLevel {
            renderer,
            out: RenderOutput::default(),
            dl_c: vec![0.0; 3 * n],
            dl_d: vec![0.0; n],
            zero_s: vec![0.0; n],
        }
    }

    /// Renders `g` at `t_camera_world` into `out`.
    pub fn render(&mut self, g: &Gaussians, t_camera_world: &Isometry3<f64>) {
        self.renderer.render_into(g, t_camera_world, &mut self.out);
    }

    /// [`Renderer::backward_into`] of the last render with the gradients in `dl_c`, `dl_d`.
    pub fn backward_into(&mut self, g: &Gaussians, grads: &mut GaussianGrads) -> PoseGrad {
        self.renderer.backward_into(g, &mut self.out, &self.dl_c, &self.dl_d, &self.zero_s, grads)
    }

    /// [`Renderer::backward_pose`] of the last render with the gradients in `dl_c`, `dl_d`.
    pub fn backward_pose(&mut self) -> PoseGrad {
        self.renderer.backward_pose(&mut self.out, &self.dl_c, &self.dl_d, &self.zero_s)
    }
}

/// ∂L/∂p_c (the centre in the camera frame) and ∂L/∂ln r of a splat from its ∂L/∂(u, v, s, ·, ·, ·, ·, depth).
fn splat_chain(c: &PinholeCamera, sp: &Splat, e: &[f32; 8]) -> (Vector3<f32>, f32) {
    let [x, y, z] = sp.pc;
    let inv_z = 1.0 / z;
    let gx = e[0] * c.fx * inv_z;
    let gy = e[1] * c.fy * inv_z;
    let gz = -e[0] * c.fx * x * inv_z * inv_z - e[1] * c.fy * y * inv_z * inv_z + e[7] - e[2] * sp.s * inv_z;
    (Vector3::new(gx, gy, gz), e[2] * sp.s)
}

/// The pose gradient (ρ, φ) of one splat: ∂p_c/∂ρ = I, ∂p_c/∂φ = −[p_c]×.
fn pose_of(gpc: &Vector3<f32>, pc: &[f32; 3]) -> [f64; 6] {
    let p = Vector3::new(pc[0] as f64, pc[1] as f64, pc[2] as f64);
    let gp: Vector3<f64> = gpc.cast();
    let rho_phi = p.cross(&gp);
    [gp.x, gp.y, gp.z, rho_phi.x, rho_phi.y, rho_phi.z]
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
        let mut out = r.render(&g, &pose);
        assert!(out.visible() > 30, "{} visible", out.visible());
        let (grads, gpose) = r.backward(&g, &mut out, &wc, &wd, &ws);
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
        // The pose-only pass gives the same pose gradient.
        let gp2 = r.backward_pose(&mut out, &wc, &wd, &ws);
        for k in 0..6 {
            assert!((gp2[k] - gpose[k]).abs() <= 1e-6 * (1.0 + gpose[k].abs()), "pose {k}: {} vs {}", gp2[k], gpose[k]);
        }
        let zero = vec![0f32; n];
        let (_, gp_nosil) = r.backward(&g, &mut out, &wc, &wd, &zero);
        let gp3 = r.backward_pose(&mut out, &wc, &wd, &zero);
        for k in 0..6 {
            assert!((gp3[k] - gp_nosil[k]).abs() <= 1e-6 * (1.0 + gp_nosil[k].abs()), "pose {k} without silhouette");
        }
    }

    /// Rendering and differentiating into buffers left by another view and a bigger map gives exactly what fresh
    /// buffers give.
    #[test]
    fn reused_buffers_give_the_same_results() {
        let r = Renderer::new(cam());
        let (big, g) = (scene(5, 120), scene(3, 40));
        let pose = Isometry3::from_parts(Translation3::new(0.05, -0.02, 0.1), UnitQuaternion::identity());
        let n = 40 * 30;
        let wc: Vec<f32> = (0..3 * n).map(|i| ((i % 7) as f32 - 3.0) * 0.1).collect();
        let wd: Vec<f32> = (0..n).map(|i| ((i % 5) as f32 - 2.0) * 0.1).collect();
        let ws = vec![0.05f32; n];
        let mut fresh = r.render(&g, &pose);
        let (grads, gpose) = r.backward(&g, &mut fresh, &wc, &wd, &ws);
        let mut reused = r.render(&big, &Isometry3::identity());
        let mut gr = GaussianGrads::default();
        r.backward_into(&big, &mut reused, &wc, &wd, &ws, &mut gr);
        r.render_into(&g, &pose, &mut reused);
        assert_eq!(reused.color, fresh.color);
        assert_eq!(reused.depth, fresh.depth);
        assert_eq!(reused.silhouette, fresh.silhouette);
        let gp = r.backward_into(&g, &mut reused, &wc, &wd, &ws, &mut gr);
        assert_eq!(gr, grads);
        // The pose sums run in rayon's reduction tree, whose shape may differ between runs.
        for k in 0..6 {
            assert!((gp[k] - gpose[k]).abs() <= 1e-9 * (1.0 + gpose[k].abs()), "pose {k}: {} vs {}", gp[k], gpose[k]);
        }
    }

    #[test]
    fn the_baseline_kernels_agree_with_the_dispatched_ones() {
        // On an AVX2 machine this compares the 8-lane FMA kernels with the baseline ones (SSE2 here, NEON on an
        // aarch64 host); elsewhere both are the baseline. They differ by the rounding of fused multiply-adds only:
        // the compositing decisions are the same (no fused operation in them).
        let (wide, base) = (Renderer::new(cam()), Renderer { wide: false, ..Renderer::new(cam()) });
        let g = scene(7, 80);
        let pose = Isometry3::from_parts(Translation3::new(0.03, 0.01, -0.05), UnitQuaternion::identity());
        let n = 40 * 30;
        let wc: Vec<f32> = (0..3 * n).map(|i| ((i % 7) as f32 - 3.0) * 0.1).collect();
        let wd: Vec<f32> = (0..n).map(|i| ((i % 5) as f32 - 2.0) * 0.1).collect();
        let ws = vec![0.05f32; n];
        let (mut a, mut b) = (wide.render(&g, &pose), base.render(&g, &pose));
        assert_eq!(a.tile_walked, b.tile_walked);
        let close = |x: &[f32], y: &[f32], what: &str| {
            for (k, (p, q)) in x.iter().zip(y).enumerate() {
                assert!((p - q).abs() <= 1e-5 * (1.0 + q.abs()), "{what} {k}: {p} vs {q}");
            }
        };
        close(&a.color, &b.color, "colour");
        close(&a.depth, &b.depth, "depth");
        close(&a.silhouette, &b.silhouette, "silhouette");
        let (ga, pa) = wide.backward(&g, &mut a, &wc, &wd, &ws);
        let (gb, pb) = base.backward(&g, &mut b, &wc, &wd, &ws);
        close(&ga.flat(), &gb.flat(), "gradient");
        for k in 0..6 {
            assert!((pa[k] - pb[k]).abs() <= 1e-4 * (1.0 + pb[k].abs()), "pose {k}: {} vs {}", pa[k], pb[k]);
        }
    }

    #[test]
    fn fast_ln_is_accurate() {
        for k in 0..20000 {
            let x = 1e-6f32 * 1.0013f32.powi(k);
            let (a, b) = (fast_ln(x), (x as f64).ln());
            assert!((a as f64 - b).abs() < 2e-7 * (1.0 + b.abs()), "{x}: {a} vs {b}");
        }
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

    #[test]
    fn the_backward_pass_stops_where_the_forward_did() {
        // Three near, nearly opaque layers end the centre pixels (T below 1e-4) before a small far splat, which is
        // then drawn nowhere there: its colour must get exactly no gradient, and the layers must get theirs.
        let r = Renderer::new(cam());
        let mut g = Gaussians::default();
        for z in [1.0, 1.2, 1.4] {
            g.push([0.0, 0.0, z], 0.4, 0.99, [0.2, 0.5, 0.8]);
        }
        g.push([0.0, 0.0, 4.0], 0.04, 0.99, [1.0, 0.0, 0.0]);
        let mut out = r.render(&g, &Isometry3::identity());
        let i = 15 * 40 + 20;
        assert!(out.silhouette[i] > 0.9998, "centre silhouette {}", out.silhouette[i]);
        assert!(out.color[3 * i] < 0.21, "the far splat shows through: {:?}", &out.color[3 * i..3 * i + 3]);
        let n = 40 * 30;
        let (dc, dd, ds) = (vec![1.0f32; 3 * n], vec![0.5f32; n], vec![0.3f32; n]);
        let (grads, _) = r.backward(&g, &mut out, &dc, &dd, &ds);
        assert_eq!(grads.colors[3], [0.0; 3], "hidden splat");
        assert!(grads.colors[0][0] > 0.1, "front layer {:?}", grads.colors[0]);
    }
}
