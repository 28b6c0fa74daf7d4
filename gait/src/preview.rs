//! ZMP preview control on the cart-table model (Kajita et al. 2003, with Katayama's integral servo).
//!
//! Per horizontal axis the COM state is `x = [c, ċ, c̈]`, the input the jerk, the output the cart-table ZMP
//! `p = c − (z_c/g)·c̈`. The augmented system `[e; x]` (integrated ZMP error first) gives gains from the discrete
//! algebraic Riccati equation, solved here by plain fixed-point iteration (4×4, once at start-up).

use nalgebra::{Matrix3, Matrix4, RowVector3, RowVector4, Vector3, Vector4};

use crate::error::GaitError;

/// Standard gravity [m/s²].
pub const GRAVITY: f64 = 9.80665;

/// Gains of the preview controller, shared by both axes.
#[derive(Debug, Clone)]
pub struct PreviewGains {
    pub dt: f64,
    pub zc: f64,
    pub a: Matrix3<f64>,
    pub b: Vector3<f64>,
    pub c: RowVector3<f64>,
    /// Gain on the integrated ZMP error.
    pub gi: f64,
    /// State feedback gain.
    pub gx: RowVector3<f64>,
    /// Preview gains `gd[j]` on the reference `j + 1` ticks ahead.
    pub gd: Vec<f64>,
    /// Riccati iterations used.
    pub iterations: usize,
}

impl PreviewGains {
    /// Gains for control period `dt`, COM height `zc`, weights `qe` (integrated error) and `r` (jerk), and `horizon`
    /// seconds of preview.
    pub fn new(dt: f64, zc: f64, qe: f64, r: f64, horizon: f64) -> Result<PreviewGains, GaitError> {
        let a = Matrix3::new(1.0, dt, dt * dt / 2.0, 0.0, 1.0, dt, 0.0, 0.0, 1.0);
        let b = Vector3::new(dt * dt * dt / 6.0, dt * dt / 2.0, dt);
        let c = RowVector3::new(1.0, 0.0, -zc / GRAVITY);
        // Augmented system: e(k+1) = e(k) + C·x(k+1) - p_ref, so its row is [1, C·A] and input C·B.
        let mut aa = Matrix4::zeros();
        aa[(0, 0)] = 1.0;
        aa.fixed_view_mut::<1, 3>(0, 1).copy_from(&(c * a));
        aa.fixed_view_mut::<3, 3>(1, 1).copy_from(&a);
        let mut bb = Vector4::zeros();
        bb[0] = (c * b)[0];
        bb.fixed_rows_mut::<3>(1).copy_from(&b);
        let mut q = Matrix4::zeros();
        q[(0, 0)] = qe;

        let (p, iterations) = solve_dare(&aa, &bb, &q, r)?;
        let s = r + (bb.transpose() * p * bb)[0];
        let k: RowVector4<f64> = (bb.transpose() * p * aa) / s;
        let gi = k[0];
        let gx = RowVector3::new(k[1], k[2], k[3]);
        let ac = aa - bb * k;
        let n = (horizon / dt).round().max(1.0) as usize;
        let mut gd = Vec::with_capacity(n);
        let mut x = -ac.transpose() * p * Vector4::new(1.0, 0.0, 0.0, 0.0);
        gd.push(-gi);
        for _ in 1..n {
            gd.push((bb.transpose() * x)[0] / s);
            x = ac.transpose() * x;
        }
        Ok(PreviewGains { dt, zc, a, b, c, gi, gx, gd, iterations })
    }

    /// Preview length in ticks.
    pub fn horizon_ticks(&self) -> usize {
        self.gd.len()
    }
}

/// `P = AᵀPA − AᵀPB (R + BᵀPB)⁻¹ BᵀPA + Q`, iterated from `P = Q` until the relative change is below 1e-11.
pub fn solve_dare(
    a: &Matrix4<f64>,
    b: &Vector4<f64>,
    q: &Matrix4<f64>,
    r: f64,
) -> Result<(Matrix4<f64>, usize), GaitError> {
    const MAX_ITER: usize = 200_000;
    let mut p = *q;
    let mut change = f64::INFINITY;
    for i in 0..MAX_ITER {
        let pb = p * b;
        let s = r + (b.transpose() * pb)[0];
        let atpb = a.transpose() * pb;
        let next = a.transpose() * p * a - atpb * atpb.transpose() / s + q;
        let next = (next + next.transpose()) * 0.5; // stay symmetric against round-off
        change = (next - p).norm() / next.norm().max(1e-300);
        p = next;
        if !change.is_finite() {
            break;
        }
        if change < 1e-11 {
            return Ok((p, i + 1));
        }
    }
    Err(GaitError::Riccati { iterations: MAX_ITER, change })
}

/// One axis of the cart-table COM under preview control.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CartAxis {
    /// `[c, ċ, c̈]`.
    pub x: Vector3<f64>,
    /// Integrated ZMP error.
    pub e: f64,
}

impl CartAxis {
    pub fn at_rest(c: f64) -> CartAxis {
        CartAxis { x: Vector3::new(c, 0.0, 0.0), e: 0.0 }
    }

    /// Cart-table ZMP of the current state.
    pub fn zmp(&self, g: &PreviewGains) -> f64 {
        (g.c * self.x)[0]
    }

    /// One control step: `refs[0]` is the reference now, `refs[j]` the one `j` ticks ahead (at least
    /// `horizon_ticks() + 1` values; the caller pads the end of a walk with its last value). Returns the jerk.
    pub fn step(&mut self, g: &PreviewGains, refs: &[f64]) -> f64 {
        self.e += self.zmp(g) - refs[0];
        let mut u = -g.gi * self.e - (g.gx * self.x)[0];
        for (gd, r) in g.gd.iter().zip(&refs[1..]) {
            u -= gd * r;
        }
        self.x = g.a * self.x + g.b * u;
        u
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn riccati_solution_satisfies_the_dare() {
        let dt = 0.01;
        let g = PreviewGains::new(dt, 0.25, 1.0, 1e-6, 1.0).unwrap();
        let mut aa = Matrix4::zeros();
        aa[(0, 0)] = 1.0;
        aa.fixed_view_mut::<1, 3>(0, 1).copy_from(&(g.c * g.a));
        aa.fixed_view_mut::<3, 3>(1, 1).copy_from(&g.a);
        let mut bb = Vector4::zeros();
        bb[0] = (g.c * g.b)[0];
        bb.fixed_rows_mut::<3>(1).copy_from(&g.b);
        let mut q = Matrix4::zeros();
        q[(0, 0)] = 1.0;
        let (p, _) = solve_dare(&aa, &bb, &q, 1e-6).unwrap();
        let pb = p * bb;
        let s = 1e-6 + (bb.transpose() * pb)[0];
        let atpb = aa.transpose() * pb;
        let residual = aa.transpose() * p * aa - atpb * atpb.transpose() / s + q - p;
        assert!(residual.norm() < 1e-8 * p.norm(), "residual {:e}", residual.norm());
        // The closed loop is stable: the augmented system with K has spectral radius < 1.
        let k = (bb.transpose() * p * aa) / s;
        let ac = aa - bb * k;
        let eig = ac.complex_eigenvalues();
        assert!(eig.iter().all(|e| e.norm() < 1.0), "{eig}");
    }

    #[test]
    fn gains_are_positive_and_preview_gains_decay() {
        let g = PreviewGains::new(0.01, 0.25, 1.0, 1e-6, 1.0).unwrap();
        assert!(g.gi > 0.0, "gi {}", g.gi);
        assert_eq!(g.horizon_ticks(), 100);
        // Preview gains fade out within the window: the last is a small fraction of the first.
        assert!(g.gd[99].abs() < 0.05 * g.gd[0].abs(), "{} vs {}", g.gd[99], g.gd[0]);
    }

    #[test]
    fn tracks_a_step_in_the_reference() {
        let g = PreviewGains::new(0.01, 0.25, 1.0, 1e-6, 1.0).unwrap();
        let refs: Vec<f64> = (0..600).map(|k| if k < 200 { 0.0 } else { 0.05 }).collect();
        let mut ax = CartAxis::at_rest(0.0);
        let n = g.horizon_ticks();
        for k in 0..450 {
            let window: Vec<f64> = (0..=n).map(|j| refs[(k + j).min(refs.len() - 1)]).collect();
            ax.step(&g, &window);
        }
        assert!((ax.zmp(&g) - 0.05).abs() < 1e-3, "zmp {}", ax.zmp(&g));
        assert!((ax.x[0] - 0.05).abs() < 2e-3, "com {}", ax.x[0]);
    }
}
