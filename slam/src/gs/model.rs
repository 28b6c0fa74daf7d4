//! The map: isotropic Gaussians as a structure of arrays. Each parameter is one contiguous `f32` array in the
//! parametrisation the optimiser works in (log radius, opacity logit, raw colour), so that a GPU backend can upload
//! the arrays as they are and the CPU renderer reads them with unit stride.

use rayon::prelude::*;

/// Isotropic Gaussians (centre μ, radius r, opacity o, view-independent RGB c; §3.2).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Gaussians {
    /// World-frame centres, metres.
    pub means: Vec<[f32; 3]>,
    /// ln r.
    pub log_radius: Vec<f32>,
    /// logit o (o = 1 / (1 + e^−x)).
    pub opacity_logit: Vec<f32>,
    /// Linear RGB in [0, 1] (not clamped while optimising; clamped when written out).
    pub colors: Vec<[f32; 3]>,
}

#[inline]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[inline]
pub fn logit(p: f32) -> f32 {
    let p = p.clamp(1e-6, 1.0 - 1e-6);
    (p / (1.0 - p)).ln()
}

impl Gaussians {
    pub fn len(&self) -> usize {
        self.means.len()
    }

    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    pub fn push(&mut self, mean: [f32; 3], radius: f32, opacity: f32, color: [f32; 3]) {
        self.means.push(mean);
        self.log_radius.push(radius.max(1e-6).ln());
        self.opacity_logit.push(logit(opacity));
        self.colors.push(color);
    }

    pub fn opacity(&self, i: usize) -> f32 {
        sigmoid(self.opacity_logit[i])
    }

    pub fn radius(&self, i: usize) -> f32 {
        self.log_radius[i].exp()
    }

    /// Keeps the Gaussians for which `keep(i)` is true, in order.
    pub fn retain(&mut self, keep: impl Fn(usize) -> bool) -> usize {
        let mask: Vec<bool> = (0..self.len()).map(&keep).collect();
        let before = self.len();
        fn filter<T: Copy>(v: &mut Vec<T>, mask: &[bool]) {
            let mut i = 0;
            v.retain(|_| {
                let k = mask[i];
                i += 1;
                k
            });
        }
        filter(&mut self.means, &mask);
        filter(&mut self.log_radius, &mask);
        filter(&mut self.opacity_logit, &mask);
        filter(&mut self.colors, &mask);
        before - self.len()
    }

    /// All parameters as one flat vector (means, log radius, opacity logit, colours) — for finite-difference checks
    /// and a GPU upload.
    pub fn flat_params(&self) -> Vec<f32> {
        let mut v = Vec::with_capacity(self.len() * 8);
        v.extend(self.means.iter().flatten());
        v.extend(&self.log_radius);
        v.extend(&self.opacity_logit);
        v.extend(self.colors.iter().flatten());
        v
    }

    /// The inverse of [`Self::flat_params`] for a map of the same size.
    pub fn set_flat_params(&mut self, v: &[f32]) {
        let n = self.len();
        assert_eq!(v.len(), n * 8, "flat parameter vector of a map with {n} Gaussians");
        for i in 0..n {
            self.means[i] = [v[3 * i], v[3 * i + 1], v[3 * i + 2]];
            self.log_radius[i] = v[3 * n + i];
            self.opacity_logit[i] = v[4 * n + i];
            self.colors[i] = [v[5 * n + 3 * i], v[5 * n + 3 * i + 1], v[5 * n + 3 * i + 2]];
        }
    }
}

/// Gradients of a loss with respect to every parameter of [`Gaussians`], same layout.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct GaussianGrads {
    pub means: Vec<[f32; 3]>,
    pub log_radius: Vec<f32>,
    pub opacity_logit: Vec<f32>,
    pub colors: Vec<[f32; 3]>,
}

impl GaussianGrads {
    pub fn flat(&self) -> Vec<f32> {
        let mut v = Vec::with_capacity(self.means.len() * 8);
        v.extend(self.means.iter().flatten());
        v.extend(&self.log_radius);
        v.extend(&self.opacity_logit);
        v.extend(self.colors.iter().flatten());
        v
    }
}

/// Adam moments for one flat parameter array.
#[derive(Debug, Clone, Default)]
pub struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
}

impl Adam {
    pub fn new(n: usize) -> Adam {
        Adam { m: vec![0.0; n], v: vec![0.0; n], t: 0 }
    }

    /// One step on `x` along `g` with step size `lr` (β1 0.9, β2 0.999, ε 1e-15 as in 3DGS).
    pub fn step(&mut self, x: &mut [f32], g: &[f32], lr: f32) {
        if self.m.len() != x.len() {
            *self = Adam::new(x.len());
        }
        self.t += 1;
        let (b1, b2) = (0.9f32, 0.999f32);
        let c1 = 1.0 - b1.powi(self.t);
        let c2 = 1.0 - b2.powi(self.t);
        let (lr_c1, inv_c2) = (lr / c1, 1.0 / c2);
        // A few thousand parameters a task: the map has up to millions.
        const CHUNK: usize = 8192;
        x.par_chunks_mut(CHUNK)
            .zip(g.par_chunks(CHUNK))
            .zip(self.m.par_chunks_mut(CHUNK))
            .zip(self.v.par_chunks_mut(CHUNK))
            .for_each(|(((x, g), m), v)| {
                // Branch-free, so that it vectorises: a parameter that never had a gradient has m = v = 0 and
                // stays where it is (0 / (0 + ε) = 0), as a skip would leave it.
                for (((x, &g), m), v) in x.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                    *m = b1 * *m + (1.0 - b1) * g;
                    *v = b2 * *v + (1.0 - b2) * g * g;
                    *x -= lr_c1 * *m / ((*v * inv_c2).sqrt() + 1e-15);
                }
            });
    }
}

/// Adam moments for one of the map's parameter arrays (`dim` values a Gaussian), kept across map updates and sparse:
/// an element steps only where its gradient is non-zero (a Gaussian no view of the step renders keeps its value and
/// its moments), and each element counts its own steps for the bias correction.
///
/// Why not a fresh [`Adam`] per map update (SplaTAM's way): Adam's first bias-corrected step is `lr · g/|g|`, a
/// full-size step whatever the gradient's size, so every Gaussian a view touched, however faintly (the edge of a
/// footprint, behind other surfaces), moved by the full step size in a direction its last few pixels chose, 24 times a
/// frame. Over a long sequence that random walk blurred and speckled what earlier frames had fitted: on 300 real
/// 7-Scenes frames the held-out PSNR fell from 23.6 dB after 80 frames to 17.2 dB. Kept moments average such noise
/// out, as one optimiser over the whole map does in 3DGS and MonoGS.
#[derive(Debug, Clone, Default)]
pub struct SparseAdam {
    dim: usize,
    m: Vec<f32>,
    v: Vec<f32>,
    /// β1^t and β2^t of each element (t: its own step count).
    b1t: Vec<f32>,
    b2t: Vec<f32>,
}

impl SparseAdam {
    const B1: f32 = 0.9;
    const B2: f32 = 0.999;

    pub fn new(dim: usize) -> SparseAdam {
        SparseAdam { dim, ..SparseAdam::default() }
    }

    /// Gaussians whose moments are held.
    pub fn len(&self) -> usize {
        self.m.len() / self.dim.max(1)
    }

    pub fn is_empty(&self) -> bool {
        self.m.is_empty()
    }

    /// Fits the state to `n` Gaussians: new ones (appended at the end, as densification appends) start fresh.
    /// A map that shrank behind its back (it was filtered without [`SparseAdam::retain`]) starts over entirely.
    pub fn resize(&mut self, n: usize) {
        let len = n * self.dim;
        if len < self.m.len() {
            self.m.clear();
            self.v.clear();
            self.b1t.clear();
            self.b2t.clear();
        }
        self.m.resize(len, 0.0);
        self.v.resize(len, 0.0);
        self.b1t.resize(len, 1.0);
        self.b2t.resize(len, 1.0);
    }

    /// Keeps the moments of the Gaussians `keep` marks, in order (as [`Gaussians::retain`] keeps them).
    pub fn retain(&mut self, keep: &[bool]) {
        let d = self.dim;
        if self.m.len() != keep.len() * d {
            self.resize(0);
            return;
        }
        for a in [&mut self.m, &mut self.v, &mut self.b1t, &mut self.b2t] {
            let mut i = 0;
            a.retain(|_| {
                let k = keep[i / d];
                i += 1;
                k
            });
        }
    }

    /// One step on `x` along `g` (ε 1e-15 as in 3DGS) where `g` is non-zero.
    pub fn step(&mut self, x: &mut [f32], g: &[f32], lr: f32) {
        if self.m.len() != x.len() {
            self.resize(x.len() / self.dim.max(1));
        }
        const CHUNK: usize = 8192;
        let (b1, b2) = (Self::B1, Self::B2);
        x.par_chunks_mut(CHUNK)
            .zip(g.par_chunks(CHUNK))
            .zip(self.m.par_chunks_mut(CHUNK))
            .zip(self.v.par_chunks_mut(CHUNK))
            .zip(self.b1t.par_chunks_mut(CHUNK).zip(self.b2t.par_chunks_mut(CHUNK)))
            .for_each(|((((x, g), m), v), (p1, p2))| {
                for i in 0..x.len() {
                    let gi = g[i];
                    if gi == 0.0 {
                        continue;
                    }
                    m[i] = b1 * m[i] + (1.0 - b1) * gi;
                    v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
                    p1[i] *= b1;
                    p2[i] *= b2;
                    let (c1, c2) = (1.0 - p1[i], 1.0 - p2[i]);
                    x[i] -= lr / c1 * m[i] / ((v[i] / c2).sqrt() + 1e-15);
                }
            });
    }
}

/// The map's optimiser state: one [`SparseAdam`] a parameter array.
#[derive(Debug, Clone)]
pub struct MapOptimiser {
    pub means: SparseAdam,
    pub log_radius: SparseAdam,
    pub opacity_logit: SparseAdam,
    pub colors: SparseAdam,
}

impl Default for MapOptimiser {
    fn default() -> Self {
        MapOptimiser {
            means: SparseAdam::new(3),
            log_radius: SparseAdam::new(1),
            opacity_logit: SparseAdam::new(1),
            colors: SparseAdam::new(3),
        }
    }
}

impl MapOptimiser {
    pub fn resize(&mut self, n: usize) {
        for a in [&mut self.means, &mut self.log_radius, &mut self.opacity_logit, &mut self.colors] {
            a.resize(n);
        }
    }

    pub fn retain(&mut self, keep: &[bool]) {
        for a in [&mut self.means, &mut self.log_radius, &mut self.opacity_logit, &mut self.colors] {
            a.retain(keep);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sparse_adam_steps_only_where_there_is_a_gradient_and_keeps_its_moments() {
        let mut a = SparseAdam::new(1);
        let mut x = vec![1.0f32, 1.0, 1.0];
        // The first step is lr · sign(g) for any non-zero gradient, as Adam's is.
        a.step(&mut x, &[1e-6, 0.0, -2.0], 0.1);
        assert!((x[0] - 0.9).abs() < 1e-6 && x[1] == 1.0 && (x[2] - 1.1).abs() < 1e-6, "{x:?}");
        // A noisy zero-mean gradient: with kept moments the steps shrink to a fraction of lr (fresh moments would
        // make each a full lr step: 200 · 0.01 of walk).
        let mut kept = vec![0.0f32];
        let mut ka = SparseAdam::new(1);
        let mut walk = 0.0f32;
        for i in 0..200 {
            let g = if i % 2 == 0 { 1e-4 } else { -1e-4 };
            let before = kept[0];
            ka.step(&mut kept, &[g], 0.01);
            walk += (kept[0] - before).abs();
        }
        assert!(walk < 0.5, "walk {walk}");
        assert!(kept[0].abs() < 0.02, "kept {kept:?}");
        // Dropping the middle element keeps the others' state in order: the last one's momentum (it had −2) still
        // outweighs a gradient of +1, the first one's (1e-6) does not.
        a.retain(&[true, false, true]);
        assert_eq!(a.len(), 2);
        let mut y = vec![0.9f32, 1.1];
        a.step(&mut y, &[1.0, 1.0], 0.1);
        assert!(y[0] < 0.9 && y[1] > 1.1, "{y:?}");
        // A mismatched mask starts over rather than misalign.
        a.retain(&[true]);
        assert!(a.is_empty());
    }

    #[test]
    fn flat_params_round_trip_and_retain() {
        let mut g = Gaussians::default();
        g.push([1.0, 2.0, 3.0], 0.1, 0.5, [0.1, 0.2, 0.3]);
        g.push([4.0, 5.0, 6.0], 0.2, 0.01, [0.4, 0.5, 0.6]);
        let v = g.flat_params();
        let mut h = g.clone();
        h.set_flat_params(&v);
        assert_eq!(g, h);
        assert!((g.opacity(0) - 0.5).abs() < 1e-6 && (g.radius(1) - 0.2).abs() < 1e-6);
        assert_eq!(h.retain(|i| i == 1), 1);
        assert_eq!(h.means, vec![[4.0, 5.0, 6.0]]);
    }

    #[test]
    fn adam_descends_a_quadratic() {
        // The third parameter never has a gradient (a Gaussian out of every view): it must not move.
        let mut x = vec![3.0f32, -2.0, 0.7];
        let mut a = Adam::new(3);
        for _ in 0..500 {
            let g: Vec<f32> = x.iter().enumerate().map(|(i, v)| if i < 2 { 2.0 * v } else { 0.0 }).collect();
            a.step(&mut x, &g, 0.05);
        }
        assert!(x[..2].iter().all(|v| v.abs() < 0.05), "{x:?}");
        assert_eq!(x[2], 0.7);
    }
}
