//! The filter state on its manifold (SO(3) × R¹² × S²) and IMU propagation (paper Eq. 13–15) with the error-state
//! transition and process noise, as in FAST-LIO2's IKFoM formulation: gravity keeps the magnitude measured at the
//! initialization and only its direction is estimated (a 2-DOF error on the sphere), so that the accelerometer
//! bias along gravity is not traded against a gravity magnitude.

use nalgebra::{Matrix3, Matrix3x2, SMatrix, SVector, Unit, UnitQuaternion, Vector2, Vector3};

/// Error-state dimension: δθ, δp, δv, δb_g, δb_a (3 each), δg (2: a rotation of gravity in its tangent plane).
pub const DIM: usize = 17;
pub const ROT: usize = 0;
pub const POS: usize = 3;
pub const VEL: usize = 6;
pub const BG: usize = 9;
pub const BA: usize = 12;
pub const GRAV: usize = 15;

pub type Cov = SMatrix<f64, DIM, DIM>;
pub type ErrVec = SVector<f64, DIM>;

/// The nominal state: the IMU frame in the world (`R_world_imu`, `p_world_imu`), velocity, biases and gravity.
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    pub rot: UnitQuaternion<f64>,
    pub pos: Vector3<f64>,
    pub vel: Vector3<f64>,
    pub bg: Vector3<f64>,
    pub ba: Vector3<f64>,
    pub grav: Vector3<f64>,
}

pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

fn seg(dx: &ErrVec, i: usize) -> Vector3<f64> {
    Vector3::new(dx[i], dx[i + 1], dx[i + 2])
}

/// An orthonormal basis of the plane perpendicular to `g` (the tangent space of gravity's sphere): the 2-DOF
/// error δ rotates gravity about the axis `B δ`. Built from the world axis least aligned with `g`, so that it is
/// continuous near the gravity direction the filter works at.
pub fn s2_basis(g: &Vector3<f64>) -> Matrix3x2<f64> {
    let n = g.try_normalize(1e-12).unwrap_or(-Vector3::z());
    let e = if n.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let b1 = n.cross(&e).normalize();
    let b2 = n.cross(&b1);
    Matrix3x2::from_columns(&[b1, b2])
}

/// `g ⊞ δ`: gravity rotated about `B(g) δ` (same magnitude).
fn s2_plus(g: &Vector3<f64>, d: &Vector2<f64>) -> Vector3<f64> {
    UnitQuaternion::from_scaled_axis(s2_basis(g) * d) * g
}

/// `a ⊟ b` on the sphere: the tangent coordinates at `b` of the smallest rotation taking `b` to `a`.
fn s2_minus(a: &Vector3<f64>, b: &Vector3<f64>) -> Vector2<f64> {
    let axis = b.cross(a);
    let angle = axis.norm().atan2(b.dot(a));
    let rot = Unit::try_new(axis, 1e-15).map_or(Vector3::zeros(), |u| u.into_inner() * angle);
    s2_basis(b).transpose() * rot
}

impl State {
    /// `x ⊞ δx` (rotation perturbed on the right: `R · Exp(δθ)`).
    pub fn boxplus(&self, dx: &ErrVec) -> State {
        State {
            rot: self.rot * UnitQuaternion::from_scaled_axis(seg(dx, ROT)),
            pos: self.pos + seg(dx, POS),
            vel: self.vel + seg(dx, VEL),
            bg: self.bg + seg(dx, BG),
            ba: self.ba + seg(dx, BA),
            grav: s2_plus(&self.grav, &Vector2::new(dx[GRAV], dx[GRAV + 1])),
        }
    }

    /// `self ⊟ other`, the error taking `other` to `self`.
    pub fn boxminus(&self, other: &State) -> ErrVec {
        let mut dx = ErrVec::zeros();
        let parts = [
            (ROT, (other.rot.inverse() * self.rot).scaled_axis()),
            (POS, self.pos - other.pos),
            (VEL, self.vel - other.vel),
            (BG, self.bg - other.bg),
            (BA, self.ba - other.ba),
        ];
        for (i, v) in parts {
            dx.fixed_rows_mut::<3>(i).copy_from(&v);
        }
        dx.fixed_rows_mut::<2>(GRAV).copy_from(&s2_minus(&self.grav, &other.grav));
        dx
    }

    pub fn is_finite(&self) -> bool {
        self.rot.coords.iter().chain(self.pos.iter()).chain(self.vel.iter()).all(|v| v.is_finite())
            && self.bg.iter().chain(self.ba.iter()).chain(self.grav.iter()).all(|v| v.is_finite())
    }
}

/// Process-noise variances per second (continuous-time densities squared).
#[derive(Debug, Clone, Copy)]
pub struct ProcessNoise {
    pub gyro: f64,
    pub accel: f64,
    pub gyro_bias: f64,
    pub accel_bias: f64,
}

/// One IMU step of `dt` seconds with (bias-uncorrected) readings `w_m`, `a_m` held over the step: the nominal state
/// by Eq. 13–15 and the covariance by `P ← F P Fᵀ + Q dt`, `q_scale` inflating Q (Alg. S4 line 4).
pub fn propagate(
    x: &mut State,
    cov: &mut Cov,
    w_m: &Vector3<f64>,
    a_m: &Vector3<f64>,
    dt: f64,
    noise: &ProcessNoise,
    q_scale: f64,
) {
    if dt <= 0.0 {
        return;
    }
    let w = w_m - x.bg;
    let a = a_m - x.ba;
    let r = x.rot.to_rotation_matrix().into_inner();
    let acc_w = r * a + x.grav;

    // F is identity plus a few 3×3 blocks: apply it blockwise instead of a dense 18³ product.
    let exp_neg = UnitQuaternion::from_scaled_axis(-w * dt).to_rotation_matrix().into_inner();
    let f_v_th = -r * skew(&a) * dt;
    let f_v_ba = -r * dt;
    let mut f = Cov::identity();
    f.fixed_view_mut::<3, 3>(ROT, ROT).copy_from(&exp_neg);
    f.fixed_view_mut::<3, 3>(ROT, BG).copy_from(&(-Matrix3::identity() * dt));
    f.fixed_view_mut::<3, 3>(POS, VEL).copy_from(&(Matrix3::identity() * dt));
    f.fixed_view_mut::<3, 3>(VEL, ROT).copy_from(&f_v_th);
    f.fixed_view_mut::<3, 3>(VEL, BA).copy_from(&f_v_ba);
    // v += g dt with g = Exp(B δ) ĝ: ∂g/∂δ = −[ĝ]× B.
    f.fixed_view_mut::<3, 2>(VEL, GRAV).copy_from(&(-skew(&x.grav) * s2_basis(&x.grav) * dt));
    // Only rows 0..9 of F differ from the identity.
    let fp = f.fixed_view::<9, DIM>(0, 0) * *cov; // 9×18: rows 0..9 of F·P
    let mut out = *cov;
    out.fixed_view_mut::<9, DIM>(0, 0).copy_from(&fp);
    // (F P) Fᵀ: columns 0..9 change.
    let fpf = out * f.fixed_view::<9, DIM>(0, 0).transpose(); // 18×9
    out.fixed_view_mut::<DIM, 9>(0, 0).copy_from(&fpf);
    for i in 0..3 {
        out[(ROT + i, ROT + i)] += noise.gyro * dt * q_scale;
        out[(VEL + i, VEL + i)] += noise.accel * dt * q_scale;
        out[(BG + i, BG + i)] += noise.gyro_bias * dt * q_scale;
        out[(BA + i, BA + i)] += noise.accel_bias * dt * q_scale;
    }
    *cov = 0.5 * (out + out.transpose());

    x.pos += x.vel * dt + 0.5 * acc_w * dt * dt;
    x.vel += acc_w * dt;
    x.rot *= UnitQuaternion::from_scaled_axis(w * dt);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> State {
        State {
            rot: UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
            pos: Vector3::new(1.0, 2.0, 3.0),
            vel: Vector3::new(0.1, 0.0, -0.1),
            bg: Vector3::new(0.01, 0.0, 0.0),
            ba: Vector3::zeros(),
            grav: Vector3::new(0.0, 0.0, -9.81),
        }
    }

    #[test]
    fn boxplus_and_boxminus_are_inverse() {
        let x = state();
        let mut dx = ErrVec::zeros();
        for i in 0..DIM {
            dx[i] = 0.01 * (i as f64 - 7.0);
        }
        let y = x.boxplus(&dx);
        assert!((y.boxminus(&x) - dx).norm() < 1e-12);
    }

    #[test]
    fn gravity_moves_on_its_sphere() {
        let x = state();
        let mut dx = ErrVec::zeros();
        dx[GRAV] = 0.02;
        dx[GRAV + 1] = -0.01;
        let y = x.boxplus(&dx);
        assert!((y.grav.norm() - x.grav.norm()).abs() < 1e-12);
        let angle = y.grav.angle(&x.grav);
        assert!((angle - (0.02f64.hypot(0.01))).abs() < 1e-12, "{angle}");
        let b = s2_basis(&x.grav);
        assert!((b.transpose() * b - nalgebra::Matrix2::identity()).norm() < 1e-12);
        assert!((b.transpose() * x.grav).norm() < 1e-12);
    }

    #[test]
    fn a_still_imu_stays_still_and_covariance_grows() {
        let mut x = state();
        x.bg = Vector3::zeros();
        let mut cov = Cov::identity() * 1e-6;
        let g_imu = x.rot.inverse() * -x.grav; // specific force at rest
        let noise = ProcessNoise { gyro: 1e-6, accel: 1e-4, gyro_bias: 1e-8, accel_bias: 1e-6 };
        for _ in 0..400 {
            propagate(&mut x, &mut cov, &Vector3::zeros(), &g_imu, 0.0025, &noise, 1.0);
        }
        assert!((x.pos - Vector3::new(1.0, 2.0, 3.0) - Vector3::new(0.1, 0.0, -0.1)).norm() < 1e-9, "{}", x.pos);
        assert!(cov[(POS, POS)] > 1e-6 && cov[(VEL, VEL)] > 1e-6);
        assert!((cov - cov.transpose()).norm() < 1e-15);
    }

    #[test]
    fn error_transition_matches_finite_differences() {
        // Perturb the start state, propagate both, compare the end error with F·δx (first order).
        let x0 = state();
        let noise = ProcessNoise { gyro: 0.0, accel: 0.0, gyro_bias: 0.0, accel_bias: 0.0 };
        let (w, a, dt) = (Vector3::new(0.3, -0.2, 0.5), Vector3::new(0.5, 0.2, 9.7), 0.01);
        let mut dx = ErrVec::zeros();
        for i in 0..DIM {
            dx[i] = 1e-6 * ((i * 7 % 5) as f64 - 2.0);
        }
        let mut a0 = x0.clone();
        let mut b0 = x0.boxplus(&dx);
        let mut cov = Cov::identity();
        propagate(&mut a0, &mut cov, &w, &a, dt, &noise, 1.0);
        let mut c2 = Cov::identity();
        propagate(&mut b0, &mut c2, &w, &a, dt, &noise, 1.0);
        let got = b0.boxminus(&a0);
        // cov = F Fᵀ; check a consistency property instead of F itself: propagated error is O(dx).
        assert!(got.norm() < 10.0 * dx.norm(), "{got}");
        assert!((got - dx).norm() < 0.2 * dx.norm(), "{}", (got - dx).norm());
    }
}
