//! Losses on rendered images and their gradients with respect to the rendered pixels.
//!
//! - Image-gradient losses (Eq. 16–17): Σ_p ‖∇I_render(p) − ∇I_real(p)‖² with forward differences in x and y,
//!   over pixels where both ends are valid (a depth where `D_real` has one; inside the silhouette mask when tracking).
//! - L1 terms on depth and colour (not in the paper's equations; the gradient losses alone leave absolute colour and
//!   depth free, so the map update adds them, SplaTAM-style).
//! - The training SSIM (Eq. 22): 11×11 Gaussian window σ 1.5, zero padding, mean over every pixel and channel, with
//!   its analytic gradient.
//!
//! Every loss is normalised by the pixel count, so weights do not depend on the resolution.

use rayon::prelude::*;

use super::render::{has_avx2, madd};
use crate::eval::image::gaussian_window;

/// Σ x² in eight partial sums (a single running sum does not vectorise).
fn sum_sq(x: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for (a, v) in acc.iter_mut().zip(c) {
            *a += v * v;
        }
    }
    chunks.remainder().iter().map(|v| v * v).sum::<f32>() + acc.iter().sum::<f32>()
}

/// Row `v`'s residual `d = render − target`, NaN where the value does not count (the target is not finite, or the
/// mask forbids the pixel): a difference of residuals is then finite exactly where both ends count, and no
/// separate validity rows are needed (which kept the row buffers in L1). `CH`: the channels (interleaved).
fn residual_row<const CH: usize>(
    render: &[f32],
    target: &[f32],
    mask: Option<&[bool]>,
    w: usize,
    v: usize,
    d: &mut [f32],
) {
    let rl = w * CH;
    let (r, t) = (&render[v * rl..(v + 1) * rl], &target[v * rl..(v + 1) * rl]);
    match mask {
        // A non-finite target makes the difference NaN by itself.
        None => d.iter_mut().zip(r.iter().zip(t)).for_each(|(d, (r, t))| *d = r - t),
        Some(mk) => {
            for (u, &mu) in mk[v * w..(v + 1) * w].iter().enumerate() {
                for c in 0..CH {
                    let k = u * CH + c;
                    d[k] = if mu { r[k] - t[k] } else { f32::NAN };
                }
            }
        }
    }
}

/// `x` where it is finite, else 0 (a select, which vectorises).
#[inline(always)]
fn finite_or_zero(x: f32) -> f32 {
    if x.is_finite() { x } else { 0.0 }
}

/// Adds `weight · Σ ‖∇r − ∇t‖² / n_pixels` over the `channels` interleaved channels of `render` against `target`
/// and its gradient to `grad`. A pixel counts where `target` is finite and `mask` (if any) is true at both ends.
#[allow(clippy::too_many_arguments)]
pub fn gradient_loss(
    render: &[f32],
    target: &[f32],
    w: usize,
    h: usize,
    channels: usize,
    mask: Option<&[bool]>,
    weight: f32,
    grad: &mut [f32],
) -> f64 {
    match channels {
        1 => gradient_loss_ch::<1>(render, target, w, h, mask, weight, grad),
        3 => gradient_loss_ch::<3>(render, target, w, h, mask, weight, grad),
        c => panic!("gradient_loss: {c} channels (1 or 3 expected)"),
    }
}

fn gradient_loss_ch<const CH: usize>(
    render: &[f32],
    target: &[f32],
    w: usize,
    h: usize,
    mask: Option<&[bool]>,
    weight: f32,
    grad: &mut [f32],
) -> f64 {
    if weight == 0.0 || w == 0 || h == 0 {
        return 0.0;
    }
    let norm = weight / (w * h) as f32;
    let rl = w * CH;
    // ∇r − ∇t = ∇d for the residual d = r − t, to the right (within row v) and down (row v to v + 1). One pass,
    // rows in parallel: each row makes the residuals of itself and its neighbours (up to three times rather than
    // stored), counts its own differences in the loss, and gathers its pixels' share of the gradient.
    let k2 = 2.0 * norm;
    grad.par_chunks_mut(rl)
        .enumerate()
        .with_min_len(4)
        .map_init(
            || vec![0f32; 4 * rl],
            |buf, (v, gr)| {
                let (dp, rest) = buf.split_at_mut(rl);
                let (dh, rest) = rest.split_at_mut(rl);
                let (dn, ex) = rest.split_at_mut(rl);
                residual_row::<CH>(render, target, mask, w, v, dh);
                // Outside the image nothing counts.
                if v > 0 {
                    residual_row::<CH>(render, target, mask, w, v - 1, dp);
                } else {
                    dp.fill(f32::NAN);
                }
                if v + 1 < h {
                    residual_row::<CH>(render, target, mask, w, v + 1, dn);
                } else {
                    dn.fill(f32::NAN);
                }
                for k in 0..rl - CH {
                    ex[k] = finite_or_zero(dh[k + CH] - dh[k]);
                }
                ex[rl - CH..].fill(0.0);
                // Σ of the down differences² in eight lanes (one running sum would not vectorise).
                let mut acc = [0f32; 8];
                for k in 0..rl {
                    let down = finite_or_zero(dn[k] - dh[k]);
                    let up = finite_or_zero(dh[k] - dp[k]);
                    acc[k % 8] += down * down;
                    gr[k] += k2 * (up - ex[k] - down);
                }
                for k in CH..rl {
                    gr[k] += k2 * ex[k - CH];
                }
                (norm * (sum_sq(ex) + acc.iter().sum::<f32>())) as f64
            },
        )
        .sum()
}

/// Adds `weight · Σ |r − t| / n_pixels` (where `target` is finite and `mask` allows) and its gradient.
pub fn l1_loss(
    render: &[f32],
    target: &[f32],
    channels: usize,
    mask: Option<&[bool]>,
    weight: f32,
    grad: &mut [f32],
) -> f64 {
    if weight == 0.0 {
        return 0.0;
    }
    let n_px = render.len() / channels;
    let norm = weight / n_px as f32;
    // Pixels in parallel, a few thousand at a time; a value counts where the target is finite and the mask allows
    // its pixel (selects, so that the loop vectorises; the sums in eight lanes).
    let px = 4096;
    grad.par_chunks_mut(px * channels)
        .enumerate()
        .map(|(b, gs)| {
            let base = b * px * channels;
            let (r, t) = (&render[base..base + gs.len()], &target[base..base + gs.len()]);
            let mut acc = [0f32; 8];
            let mut term = |k: usize, g: &mut f32, ok: bool| {
                let e = if ok { r[k] - t[k] } else { 0.0 };
                acc[k % 8] += e.abs();
                *g += if ok { norm * e.signum() } else { 0.0 };
            };
            match mask {
                None => gs.iter_mut().enumerate().for_each(|(k, g)| term(k, g, t[k].is_finite())),
                Some(m) => {
                    let m = &m[b * px..b * px + gs.len() / channels];
                    for (p, (&mk, gp)) in m.iter().zip(gs.chunks_exact_mut(channels)).enumerate() {
                        for (c, g) in gp.iter_mut().enumerate() {
                            let k = p * channels + c;
                            term(k, g, mk && t[k].is_finite());
                        }
                    }
                }
            }
            (norm * acc.iter().sum::<f32>()) as f64
        })
        .sum()
}

/// Pixels of a row filtered together: their sums stay in registers over the taps (a tap-by-tap pass over the
/// whole row loaded and stored the row once a tap, which bound the filter by its stores), and enough independent
/// sums to hide the multiply-add latency.
const BLOCK: usize = 32;

/// `out[u] = Σ_j k_j · src(j)[u]` over `out`'s length, the taps in order (so the sums are the same, bit for bit, as
/// a tap-by-tap pass). `src(j)` is the j-th tap's source, at least as long as `out`.
#[inline(always)]
fn taps_into<'a, const FMA: bool>(k: &[f32], src: impl Fn(usize) -> &'a [f32], out: &mut [f32]) {
    let n = out.len();
    let mut base = 0;
    while base + BLOCK <= n {
        let mut acc = [0f32; BLOCK];
        for (j, &kj) in k.iter().enumerate() {
            let s: &[f32; BLOCK] = src(j)[base..base + BLOCK].try_into().expect("a block");
            for l in 0..BLOCK {
                acc[l] = madd::<FMA>(kj, s[l], acc[l]);
            }
        }
        out[base..base + BLOCK].copy_from_slice(&acc);
        base += BLOCK;
    }
    for (u, o) in out.iter_mut().enumerate().skip(base) {
        let mut acc = 0f32;
        for (j, &kj) in k.iter().enumerate() {
            acc = madd::<FMA>(kj, src(j)[u], acc);
        }
        *o = acc;
    }
}

/// One row of the horizontal pass: `row = Σ_j k_j · pad[j..j + w]` (`pad`: the row with `k.len() / 2` zeros each
/// side).
#[inline(always)]
fn hpass_body<const FMA: bool>(pad: &[f32], k: &[f32], row: &mut [f32]) {
    let w = row.len();
    taps_into::<FMA>(k, |j| &pad[j..j + w], row);
}

/// One row `v` of the vertical pass over the horizontally filtered `tmp` (zero rows outside the image: those taps
/// are left out).
#[inline(always)]
fn vpass_body<const FMA: bool>(tmp: &[f32], h: usize, k: &[f32], v: usize, row: &mut [f32]) {
    let (w, r) = (row.len(), k.len() / 2);
    let (y0, y1) = (v.saturating_sub(r), (v + r).min(h - 1));
    taps_into::<FMA>(&k[y0 + r - v..=y1 + r - v], |j| &tmp[(y0 + j) * w..(y0 + j + 1) * w], row);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn hpass_avx2(pad: &[f32], k: &[f32], row: &mut [f32]) {
    hpass_body::<true>(pad, k, row)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn vpass_avx2(tmp: &[f32], h: usize, k: &[f32], v: usize, row: &mut [f32]) {
    vpass_body::<true>(tmp, h, k, v, row)
}

fn hpass(pad: &[f32], k: &[f32], row: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU supports AVX2 and FMA (checked at run time).
        return unsafe { hpass_avx2(pad, k, row) };
    }
    hpass_body::<false>(pad, k, row)
}

fn vpass(tmp: &[f32], h: usize, k: &[f32], v: usize, row: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: as above.
        return unsafe { vpass_avx2(tmp, h, k, v, row) };
    }
    vpass_body::<false>(tmp, h, k, v, row)
}

/// Separable filtering with `k` and zero padding of the `w`×`h` image whose row `v` `src(v, row)` writes, into
/// `out`, through `tmp` (both resized; every value is written, so reused buffers need no clearing). The source
/// as a function lets a caller filter x², x·y... without making those images first.
fn filter_into(
    w: usize,
    h: usize,
    k: &[f32],
    src: impl Fn(usize, &mut [f32]) + Sync,
    tmp: &mut Vec<f32>,
    out: &mut Vec<f32>,
) {
    let r = k.len() / 2;
    tmp.resize(w * h, 0.0);
    out.resize(w * h, 0.0);
    tmp.par_chunks_mut(w).enumerate().with_min_len(8).for_each_init(
        || vec![0f32; w + 2 * r],
        |pad, (v, row)| {
            src(v, &mut pad[r..r + w]);
            hpass(pad, k, row);
        },
    );
    let tmp = &*tmp;
    out.par_chunks_mut(w).enumerate().with_min_len(8).for_each(|(v, row)| vpass(tmp, h, k, v, row));
}

/// [`filter_into`] of the `w`-wide image `img`, into new buffers.
fn filter_zero(img: &[f32], w: usize, k: &[f32]) -> Vec<f32> {
    let (mut tmp, mut out) = (Vec::new(), Vec::new());
    filter_into(w, img.len() / w, k, |v, row| row.copy_from_slice(&img[v * w..(v + 1) * w]), &mut tmp, &mut out);
    out
}

/// One pixel's SSIM from μx, μy, E[x²], E[y²], E[xy], and its partial derivatives with respect to μx, E[x²] and
/// E[xy] (taken as independent, without dividing by A1, A2): (S, ∂S/∂μx, ∂S/∂E[x²], ∂S/∂E[xy]).
#[inline(always)]
fn ssim_px(ux: f32, uy: f32, sxx: f32, syy: f32, sxy: f32) -> [f32; 4] {
    let (c1, c2) = (SSIM_C1, SSIM_C2);
    let a1 = 2.0 * ux * uy + c1;
    let a2 = 2.0 * (sxy - ux * uy) + c2;
    let b1 = ux * ux + uy * uy + c1;
    let b2 = (sxx - ux * ux) + (syy - uy * uy) + c2;
    // Two divisions rather than five.
    let (ib1, ib2) = (1.0 / b1, 1.0 / b2);
    let ibb = ib1 * ib2;
    let s = a1 * a2 * ibb;
    [s, 2.0 * uy * (a2 - a1) * ibb - s * 2.0 * ux * (ib1 - ib2), -s * ib2, 2.0 * a1 * ibb]
}

/// The SSIM map of one row from its μx, μy, E[x²], E[y²], E[xy] (`inp`), its derivatives into `out` (as
/// [`ssim_px`]); returns the row's SSIM sum. Branch-free, so it vectorises.
#[inline(always)]
fn ssim_row_body(inp: [&[f32]; 5], out: [&mut [f32]; 3]) -> f64 {
    // A function rather than a closure: a closure would not take on the caller's target features.
    #[inline(always)]
    fn px(u: usize, [mx, my, sxx, syy, sxy]: &[&[f32]; 5], [dm, dxx, dxy]: &mut [&mut [f32]; 3]) -> f32 {
        let [s, d_mu, d_xx, d_xy] = ssim_px(mx[u], my[u], sxx[u], syy[u], sxy[u]);
        (dm[u], dxx[u], dxy[u]) = (d_mu, d_xx, d_xy);
        s
    }
    // The slices cut to one length, so that the bounds checks go.
    let n = out[0].len();
    let inp = inp.map(|v| &v[..n]);
    let mut out = out.map(|v| &mut v[..n]);
    // Eight partial sums (one running sum would not vectorise).
    let mut acc = [0f32; 8];
    for base in (0..n - n % 8).step_by(8) {
        for (l, a) in acc.iter_mut().enumerate() {
            *a += px(base + l, &inp, &mut out);
        }
    }
    let tail: f32 = (n - n % 8..n).map(|u| px(u, &inp, &mut out)).sum();
    acc.iter().map(|&a| a as f64).sum::<f64>() + tail as f64
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn ssim_row_avx2(inp: [&[f32]; 5], out: [&mut [f32]; 3]) -> f64 {
    ssim_row_body(inp, out)
}

fn ssim_row(inp: [&[f32]; 5], out: [&mut [f32]; 3]) -> f64 {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: as above.
        return unsafe { ssim_row_avx2(inp, out) };
    }
    ssim_row_body(inp, out)
}

const SSIM_C1: f32 = 1e-4;
const SSIM_C2: f32 = 9e-4;

/// The target side of the training SSIM, which does not change while a view is optimised: per channel its plane,
/// local mean μy and E[y²]. Made once per view and map update, it saves two of the eight filterings of each step.
#[derive(Debug, Clone)]
pub struct SsimTarget {
    w: usize,
    h: usize,
    /// Per channel: (y, μy, E[y²]).
    planes: Vec<[Vec<f32>; 3]>,
}

fn window() -> Vec<f32> {
    gaussian_window(1.5, 3.5).into_iter().map(|v| v as f32).collect()
}

impl SsimTarget {
    /// From the `w`×`h` image `target` with `channels` interleaved channels.
    pub fn new(target: &[f32], w: usize, h: usize, channels: usize) -> SsimTarget {
        let k = window();
        let planes = (0..channels)
            .into_par_iter()
            .map(|c| {
                let y: Vec<f32> = (0..w * h).map(|i| target[i * channels + c]).collect();
                let my = filter_zero(&y, w, &k);
                let syy = filter_zero(&y.iter().map(|v| v * v).collect::<Vec<_>>(), w, &k);
                [y, my, syy]
            })
            .collect();
        SsimTarget { w, h, planes }
    }
}

/// Working buffers of [`ssim_loss_to`], per channel, for a loop that calls it again and again: fresh ones would
/// be tens of megabytes a call at 640×480 to allocate and clear.
#[derive(Debug, Clone, Default)]
pub struct SsimScratch {
    /// Per channel: x, the filter's intermediate, then μx, E[x²], E[xy] (after the SSIM map: the filtered
    /// derivatives), then ∂S/∂μx, ∂S/∂E[x²], ∂S/∂E[xy].
    per: Vec<[Vec<f32>; 8]>,
}

/// Adds `weight · (1 − SSIM(render, target))` (training SSIM, see the module text) over `channels` interleaved
/// channels and its gradient with respect to `render`; returns the loss and the SSIM.
pub fn ssim_loss(
    render: &[f32],
    target: &[f32],
    w: usize,
    h: usize,
    channels: usize,
    weight: f32,
    grad: &mut [f32],
) -> (f64, f64) {
    let t = SsimTarget::new(target, w, h, channels);
    ssim_loss_to(render, &t, weight, grad, &mut SsimScratch::default())
}

/// [`ssim_loss`] against a prepared target, with reused working buffers.
pub fn ssim_loss_to(
    render: &[f32],
    target: &SsimTarget,
    weight: f32,
    grad: &mut [f32],
    scratch: &mut SsimScratch,
) -> (f64, f64) {
    let k = window();
    let (w, h, channels) = (target.w, target.h, target.planes.len());
    let n = (w * h * channels) as f32;
    scratch.per.resize_with(channels, Default::default);
    let row = |v: usize| v * w..(v + 1) * w;
    // Channels in parallel (each filtering in parallel by rows too).
    let ssim_sum: f64 = scratch
        .per
        .par_iter_mut()
        .zip(target.planes.par_iter())
        .enumerate()
        .map(|(c, (bufs, [y, my, syy]))| {
            let [x, tmp, mx, sxx, sxy, d_mu, d_sxx, d_sxy] = bufs;
            x.resize(w * h, 0.0);
            x.par_chunks_mut(w).enumerate().with_min_len(8).for_each(|(v, xr)| {
                for (u, o) in xr.iter_mut().enumerate() {
                    *o = render[(v * w + u) * channels + c];
                }
            });
            let x = &*x;
            filter_into(w, h, &k, |v, o| o.copy_from_slice(&x[row(v)]), tmp, mx);
            filter_into(w, h, &k, |v, o| o.iter_mut().zip(&x[row(v)]).for_each(|(o, p)| *o = p * p), tmp, sxx);
            let xy = |v: usize, o: &mut [f32]| {
                for ((o, p), q) in o.iter_mut().zip(&x[row(v)]).zip(&y[row(v)]) {
                    *o = p * q;
                }
            };
            filter_into(w, h, &k, xy, tmp, sxy);
            for d in [&mut *d_mu, &mut *d_sxx, &mut *d_sxy] {
                d.resize(w * h, 0.0);
            }
            let sum: f64 = d_mu
                .par_chunks_mut(w)
                .zip(d_sxx.par_chunks_mut(w))
                .zip(d_sxy.par_chunks_mut(w))
                .enumerate()
                .with_min_len(8)
                .map(|(v, ((dm, dxx), dxy))| {
                    let r = row(v);
                    ssim_row([mx, my, sxx, syy, sxy].map(|p| &p[r.clone()]), [dm, dxx, dxy])
                })
                .sum();
            if weight != 0.0 {
                // The adjoint of zero-padded filtering with a symmetric window is the same filtering; the
                // filtered derivatives take the place of μx, E[x²], E[xy], which are no longer needed.
                for (d, o) in [(&*d_mu, &mut *mx), (&*d_sxx, &mut *sxx), (&*d_sxy, &mut *sxy)] {
                    filter_into(w, h, &k, |v, r| r.copy_from_slice(&d[row(v)]), tmp, o);
                }
            }
            sum
        })
        .sum();
    if weight != 0.0 {
        // ∂/∂x = filtered ∂S/∂μx + 2x · filtered ∂S/∂E[x²] + y · filtered ∂S/∂E[xy], into the interleaved
        // gradient, rows in parallel.
        let scale = -weight / n;
        let per = &scratch.per;
        grad.par_chunks_mut(w * channels).enumerate().with_min_len(8).for_each(|(v, gr)| {
            for (c, (bufs, [y, _, _])) in per.iter().zip(&target.planes).enumerate() {
                let [x, _, g_mu, g_xx, g_xy, ..] = bufs;
                for u in 0..w {
                    let i = v * w + u;
                    gr[u * channels + c] += scale * (g_mu[i] + 2.0 * x[i] * g_xx[i] + y[i] * g_xy[i]);
                }
            }
        });
    }
    let ssim = ssim_sum / n as f64;
    (weight as f64 * (1.0 - ssim), ssim)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn fd_check(f: &dyn Fn(&[f32], &mut [f32]) -> f64, x: &[f32]) {
        let mut g = vec![0f32; x.len()];
        f(x, &mut g);
        let mut scratch = vec![0f32; x.len()];
        for k in (0..x.len()).step_by(7) {
            let h = 1e-3;
            let mut xp = x.to_vec();
            xp[k] += h;
            let lp = f(&xp, &mut scratch);
            xp[k] -= 2.0 * h;
            let lm = f(&xp, &mut scratch);
            let num = (lp - lm) / (2.0 * h as f64);
            assert!((num - g[k] as f64).abs() < 2e-3 * (1.0 + num.abs()) + 1e-5, "{k}: {num} vs {}", g[k]);
        }
    }

    #[test]
    fn loss_gradients_match_finite_differences() {
        let (w, h) = (17, 13);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let x: Vec<f32> = (0..w * h * 3).map(|_| rng.random_range(0.1..0.9)).collect();
        let clean: Vec<f32> = (0..w * h * 3).map(|_| rng.random_range(0.1..0.9)).collect();
        let mut t = clean.clone();
        t[5] = f32::NAN;
        let mask: Vec<bool> = (0..w * h).map(|i| i % 5 != 0).collect();
        fd_check(&|x, g| gradient_loss(x, &t, w, h, 3, Some(&mask), 2.0, g), &x);
        // One channel with holes, as D_real: unmasked (mapping) and masked (tracking).
        let depth: Vec<f32> = x[..w * h].to_vec();
        let d_real: Vec<f32> = (0..w * h).map(|i| if i % 3 == 1 { f32::NAN } else { clean[i] + 1.0 }).collect();
        fd_check(&|x, g| gradient_loss(x, &d_real, w, h, 1, None, 1.5, g), &depth);
        fd_check(&|x, g| gradient_loss(x, &d_real, w, h, 1, Some(&mask), 1.5, g), &depth);
        let td: Vec<f32> = t.iter().map(|v| v + 1.0).collect();
        fd_check(&|x, g| l1_loss(x, &td, 3, Some(&mask), 1.5, g), &x);
        fd_check(&|x, g| ssim_loss(x, &clean, w, h, 3, 0.5, g).0, &x);
    }

    #[test]
    fn gradient_loss_is_the_sum_over_valid_differences() {
        // Against the definition, pair by pair in f64: Σ over right and down neighbours that both count.
        let (w, h) = (19, 11);
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        for ch in [1, 3] {
            let r: Vec<f32> = (0..w * h * ch).map(|_| rng.random_range(0.0..2.0)).collect();
            let t: Vec<f32> =
                (0..w * h * ch).map(|i| if i % 7 == 3 { f32::NAN } else { rng.random_range(0.0..2.0) }).collect();
            let mask: Vec<bool> = (0..w * h).map(|i| i % 4 != 1).collect();
            for m in [None, Some(&mask[..])] {
                let ok = |u: usize, v: usize, c: usize| {
                    t[(v * w + u) * ch + c].is_finite() && m.is_none_or(|m| m[v * w + u])
                };
                let val = |a: &[f32], u: usize, v: usize, c: usize| a[(v * w + u) * ch + c] as f64;
                let mut want = 0f64;
                for v in 0..h {
                    for u in 0..w {
                        for c in 0..ch {
                            for (u1, v1) in [(u + 1, v), (u, v + 1)] {
                                if u1 < w && v1 < h && ok(u, v, c) && ok(u1, v1, c) {
                                    let e = (val(&r, u1, v1, c) - val(&r, u, v, c))
                                        - (val(&t, u1, v1, c) - val(&t, u, v, c));
                                    want += e * e;
                                }
                            }
                        }
                    }
                }
                want *= 2.0 / (w * h) as f64;
                let mut g = vec![0f32; r.len()];
                let got = gradient_loss(&r, &t, w, h, ch, m, 2.0, &mut g);
                assert!((got - want).abs() < 1e-5 * want, "{ch} channels, mask {}: {got} vs {want}", m.is_some());
            }
        }
    }

    #[test]
    fn filtering_matches_a_direct_convolution() {
        // Whatever kernel the CPU dispatches to (AVX2 + FMA here), against a direct 2-D sum in f64.
        let (w, h) = (23, 14);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let img: Vec<f32> = (0..w * h).map(|_| rng.random_range(-1.0..1.0)).collect();
        let k = window();
        let r = (k.len() / 2) as isize;
        let out = filter_zero(&img, w, &k);
        for v in 0..h as isize {
            for u in 0..w as isize {
                let mut want = 0f64;
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (x, y) = (u + dx, v + dy);
                        if x >= 0 && y >= 0 && x < w as isize && y < h as isize {
                            let kk = k[(dx + r) as usize] as f64 * k[(dy + r) as usize] as f64;
                            want += kk * img[y as usize * w + x as usize] as f64;
                        }
                    }
                }
                let got = out[v as usize * w + u as usize] as f64;
                assert!((got - want).abs() < 1e-5, "({u}, {v}): {got} vs {want}");
            }
        }
    }

    #[test]
    fn reused_ssim_buffers_give_the_same_results() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut img = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(0.0..1.0)).collect() };
        let (w, h) = (19, 15);
        let (x, y) = (img(w * h * 3), img(w * h * 3));
        let (big_x, big_y) = (img(31 * 22 * 3), img(31 * 22 * 3));
        let mut fresh = vec![0f32; w * h * 3];
        let want = ssim_loss(&x, &y, w, h, 3, 0.5, &mut fresh);
        // Buffers left behind by a larger image, then this one.
        let mut scratch = SsimScratch::default();
        let mut g_big = vec![0f32; big_x.len()];
        ssim_loss_to(&big_x, &SsimTarget::new(&big_y, 31, 22, 3), 0.5, &mut g_big, &mut scratch);
        let mut reused = vec![0f32; w * h * 3];
        let got = ssim_loss_to(&x, &SsimTarget::new(&y, w, h, 3), 0.5, &mut reused, &mut scratch);
        assert_eq!(got, want);
        assert_eq!(reused, fresh);
    }

    #[test]
    fn ssim_of_equal_images_is_one() {
        let (w, h) = (16, 12);
        let x: Vec<f32> = (0..w * h).map(|i| (i % 7) as f32 / 7.0).collect();
        let mut g = vec![0f32; w * h];
        let (l, s) = ssim_loss(&x, &x, w, h, 1, 1.0, &mut g);
        assert!((s - 1.0).abs() < 1e-5 && l.abs() < 1e-5);
        assert!(g.iter().all(|v| v.abs() < 1e-4));
    }
}
