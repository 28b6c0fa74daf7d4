//! Leg inverse kinematics for the 5-DOF legs (hip roll, hip pitch, knee pitch, ankle pitch, ankle roll; no hip yaw).
//!
//! Closed form, valid when the hip roll/pitch axes and the ankle pitch/roll axes intersect, the three pitch axes are
//! parallel, and the pitch joints' offsets lie in one sagittal plane (the shipped model; checked at load):
//! hip roll from the lateral offset of the ankle, knee and hip pitch from the planar two-link problem, ankle pitch and
//! roll from what remains of the foot orientation. A flat foot under an upright pelvis is the paper's Eq. 28
//! (θ2+θ3+θ4 = 0, θ1+θ5 = 0). Without hip yaw only a 5-D set of foot poses is reachable: a full target pose off that
//! set is a typed error. A target given as sole position + roll + pitch (yaw free) is the closed form plus one scalar
//! root, the yaw the leg must take, polished by Newton (which alone handles geometries without a closed form).
//! Reach, limits and unreachable orientations are typed errors; no path returns NaN.

use nalgebra::{Complex, Isometry3, Matrix5, Point3, Rotation3, UnitQuaternion, Vector3, Vector5};

use crate::chain::Chain;
use crate::error::KinematicsError;
use crate::joints::{Joint, Side};
use crate::model::RobotModel;

/// Tolerance for the two-link reach test, as a cosine: targets this close past full extension are clamped to it,
/// so an FK result at a straight knee round-trips instead of failing on rounding.
const REACH_COS_TOL: f64 = 1e-10;
/// A full foot pose this far (rad) off the reachable set is refused.
const ORIENTATION_TOL: f64 = 1e-9;
const NEWTON_MAX_ITER: usize = 30;
const NEWTON_TOL: f64 = 1e-13;
const YAW_MAX_ITER: usize = 50;

/// The closed-form parameters of one leg, extracted from its chain at load.
#[derive(Debug, Clone)]
pub(crate) struct LegGeometry {
    /// Hip-roll joint frame in base, inverted.
    t_roll_base: Isometry3<f64>,
    /// Hip-pitch origin in the (rotated) hip-roll frame.
    o_pitch: Vector3<f64>,
    /// y of the leg's sagittal plane in the rotated hip-roll frame.
    plane_y: f64,
    /// Thigh (hip pitch → knee) and shank (knee → ankle) in the x-z plane as complex `z + i·x`: `Ry(θ)` is `·e^{iθ}`.
    v1: Complex<f64>,
    v2: Complex<f64>,
    l1: f64,
    l2: f64,
    /// `arg(conj(v1)·v2)`: the knee angle offset of the two-link problem.
    gamma: f64,
    /// Ankle-roll frame in the sole frame (`T_foot_ankleroll`).
    t_foot_roll: Isometry3<f64>,
}

/// The angle between two rotations, accurate near zero (`acos` of the trace loses half the digits there):
/// `‖A − B‖_F = 2√2·sin(θ/2)`.
pub(crate) fn rotation_distance(a: &Rotation3<f64>, b: &Rotation3<f64>) -> f64 {
    let f = (a.matrix() - b.matrix()).norm() / (2.0 * std::f64::consts::SQRT_2);
    2.0 * f.min(1.0).asin()
}

/// Of two candidate angles, the one within `limits` (the smaller in magnitude if both are; the first if neither is,
/// so the limit check that follows reports it).
fn pick_branch(c: [f64; 2], limits: (f64, f64)) -> f64 {
    let ok = |a: f64| a >= limits.0 && a <= limits.1;
    match (ok(c[0]), ok(c[1])) {
        (true, true) => {
            if c[1].abs() < c[0].abs() {
                c[1]
            } else {
                c[0]
            }
        }
        (false, true) => c[1],
        _ => c[0],
    }
}

fn wrap(a: f64) -> f64 {
    let w = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    if w <= -std::f64::consts::PI { w + std::f64::consts::TAU } else { w }
}

impl LegGeometry {
    pub(crate) fn from_chain(c: &Chain<5>) -> Result<LegGeometry, String> {
        const TOL: f64 = 1e-12;
        for k in 1..5 {
            if rotation_distance(&c.pre[k].rotation.to_rotation_matrix(), &Rotation3::identity()) > TOL {
                return Err(format!("joint {} origin is rotated (rpy must be 0)", c.joints[k]));
            }
        }
        let want = [Vector3::x(), Vector3::y(), Vector3::y(), Vector3::y(), Vector3::x()];
        for ((axis, want), joint) in c.axes.iter().zip(&want).zip(&c.joints) {
            if (axis.into_inner() - want).norm() > TOL {
                return Err(format!("joint {joint} axis must be {:?}", want.as_slice()));
            }
        }
        if c.pre[4].translation.vector.norm() > TOL {
            return Err(format!("ankle pitch and roll axes must intersect (joint {} xyz = 0)", c.joints[4]));
        }
        let knee = c.pre[2].translation.vector;
        let ankle = c.pre[3].translation.vector;
        let o_pitch = c.pre[1].translation.vector;
        let v1 = Complex::new(knee.z, knee.x);
        let v2 = Complex::new(ankle.z, ankle.x);
        let (l1, l2) = (v1.norm(), v2.norm());
        if l1 <= TOL || l2 <= TOL {
            return Err("thigh and shank need a sagittal length".into());
        }
        Ok(LegGeometry {
            t_roll_base: c.pre[0].inverse(),
            o_pitch,
            plane_y: o_pitch.y + knee.y + ankle.y,
            v1,
            v2,
            l1,
            l2,
            gamma: (v1.conj() * v2).arg(),
            t_foot_roll: c.tip.inverse(),
        })
    }

    /// The foot yaw (about base z) that a sole tilt `r0` (yaw 0) must be turned by to be reachable with hip roll
    /// `th1`: the ankle-roll x axis `Rz(ψ)·d` must be perpendicular to the pitch axis `c`, i.e.
    /// `A·cos ψ + B·sin ψ = −C`. Two roots, `branch` = ±1 picks one; `None` when no yaw works.
    fn consistent_yaw(&self, th1: f64, r0: &UnitQuaternion<f64>, branch: f64) -> Option<f64> {
        let c =
            self.t_roll_base.rotation.inverse() * (Rotation3::from_axis_angle(&Vector3::x_axis(), th1) * Vector3::y());
        let d = r0 * (self.t_foot_roll.rotation * Vector3::x());
        let a = c.x * d.x + c.y * d.y;
        let b = c.y * d.x - c.x * d.y;
        let rho = a.hypot(b);
        let k = -c.z * d.z / rho;
        if !(rho > 1e-12 && k.abs() <= 1.0) {
            return None;
        }
        let (psi0, delta) = (b.atan2(a), k.acos());
        Some(wrap(psi0 + branch * delta))
    }

    /// Sagittal reach of the ankle from the hip-pitch axis: `[|l1 − l2|, l1 + l2]`.
    pub(crate) fn reach(&self) -> (f64, f64) {
        ((self.l1 - self.l2).abs(), self.l1 + self.l2)
    }

    /// Closed-form solve for a full sole pose in base. Returns the angles and the orientation residual (rad) the
    /// 5-DOF leg leaves; joint limits other than the knee branch choice are not checked here.
    fn solve(
        &self,
        side: Side,
        target: &Isometry3<f64>,
        roll: (f64, f64),
        knee: (f64, f64),
        strict: bool,
    ) -> Result<([f64; 5], f64), KinematicsError> {
        let leg = side.name();
        let t_ar = target * self.t_foot_roll;
        let d = self.t_roll_base * Point3::from(t_ar.translation.vector);
        let r = (self.t_roll_base.rotation * t_ar.rotation).to_rotation_matrix();

        // Hip roll: the ankle must lie in the leg's sagittal plane, y = plane_y in the rolled frame.
        let rho = d.y.hypot(d.z);
        let (min, max) = self.reach();
        if rho <= self.plane_y.abs() && strict {
            return Err(KinematicsError::OutOfReach { leg, distance: rho, min: self.plane_y.abs(), max });
        }
        // Two roll branches (the leg hanging down, or folded up through the hip); take the one within limits,
        // the smaller if both are.
        let (phi, half) = (d.z.atan2(d.y), (self.plane_y / rho).clamp(-1.0, 1.0).acos());
        let th1 = pick_branch([wrap(phi + half), wrap(phi - half)], roll);
        let (s1, c1) = th1.sin_cos();
        let px = d.x - self.o_pitch.x;
        let pz = -s1 * d.y + c1 * d.z - self.o_pitch.z;
        let t = Complex::new(pz, px);
        let dist = t.norm();

        // Knee: |t|² = l1² + l2² + 2·l1·l2·cos(θ3 + γ).
        let cos = (dist * dist - self.l1 * self.l1 - self.l2 * self.l2) / (2.0 * self.l1 * self.l2);
        if strict && !(-1.0 - REACH_COS_TOL..=1.0 + REACH_COS_TOL).contains(&cos) {
            return Err(KinematicsError::OutOfReach { leg, distance: dist, min, max });
        }
        let a = cos.clamp(-1.0, 1.0).acos();
        // Two knee branches; take the one inside the knee's limits (the forward-bending knee first).
        let th3 = pick_branch([wrap(a - self.gamma), wrap(-a - self.gamma)], knee);
        let w = self.v1 + self.v2 * Complex::from_polar(1.0, th3);
        let th2 = wrap(t.arg() - w.arg());

        // Ankle: Ry(θ4)·Rx(θ5) = Ry(−(θ2+θ3))·Rx(−θ1)·R.
        let n = Rotation3::from_axis_angle(&Vector3::y_axis(), -(th2 + th3))
            * Rotation3::from_axis_angle(&Vector3::x_axis(), -th1)
            * r;
        let m = n.matrix();
        let th4 = (-m[(2, 0)]).atan2(m[(0, 0)]);
        let th5 = (-m[(1, 2)]).atan2(m[(1, 1)]);
        let achieved =
            Rotation3::from_axis_angle(&Vector3::y_axis(), th4) * Rotation3::from_axis_angle(&Vector3::x_axis(), th5);
        let residual = rotation_distance(&achieved, &n);
        Ok(([th1, th2, th3, th4, th5], residual))
    }
}

/// Foot roll and pitch (ZYX Euler angles, yaw dropped) of a rotation: they depend only on the third row of `R`,
/// i.e. on how the sole is tilted, not on its yaw.
pub fn roll_pitch(r: &UnitQuaternion<f64>) -> (f64, f64) {
    let m = r.to_rotation_matrix();
    let m = m.matrix();
    (m[(2, 1)].atan2(m[(2, 2)]), (-m[(2, 0)]).clamp(-1.0, 1.0).asin())
}

impl RobotModel {
    fn leg_geometry(&self, side: Side) -> Result<&LegGeometry, KinematicsError> {
        self.leg_geometry[side.index()]
            .as_ref()
            .map_err(|reason| KinematicsError::UnsupportedGeometry { leg: side.name(), reason: reason.clone() })
    }

    /// (hip roll, knee) limits: they choose the closed form's branches.
    fn branch_limits(&self, side: Side) -> ((f64, f64), (f64, f64)) {
        let r = self.joint(Joint::leg(side)[0]);
        let k = self.joint(Joint::leg(side)[2]);
        ((r.lower, r.upper), (k.lower, k.upper))
    }

    fn check_leg_limits(&self, side: Side, q: &[f64; 5]) -> Result<(), KinematicsError> {
        for (j, v) in Joint::leg(side).iter().zip(q) {
            let info = self.joint(*j);
            if !info.within_limits(*v) {
                return Err(KinematicsError::JointLimit {
                    joint: j.name(),
                    value: *v,
                    lower: info.lower,
                    upper: info.upper,
                });
            }
        }
        Ok(())
    }

    /// Sagittal reach of one leg (ankle from the hip-pitch axis), metres: `(min, max)`.
    pub fn leg_reach(&self, side: Side) -> Result<(f64, f64), KinematicsError> {
        Ok(self.leg_geometry(side)?.reach())
    }

    /// `T_base_hiproll`: the hip-roll joint frame of one leg in base (where the leg hangs from).
    pub fn t_base_hip(&self, side: Side) -> Isometry3<f64> {
        self.legs[side.index()].pre[0]
    }

    /// Leg IK, closed form, for a flat foot under an upright pelvis (Eq. 28): `position` is the sole frame origin in
    /// `base`, the sole parallel to the pelvis. Returns the five angles, hip to ankle.
    pub fn leg_ik_flat(&self, side: Side, position: &Vector3<f64>) -> Result<[f64; 5], KinematicsError> {
        self.leg_ik_pose(side, &Isometry3::translation(position.x, position.y, position.z))
    }

    /// Leg IK, closed form, for a full sole pose `T_base_foot`. The pose must be one the 5-DOF leg can reach (its yaw
    /// is determined by the rest): otherwise [`KinematicsError::OrientationUnreachable`].
    pub fn leg_ik_pose(&self, side: Side, target: &Isometry3<f64>) -> Result<[f64; 5], KinematicsError> {
        check_finite_pose(target)?;
        let g = self.leg_geometry(side)?;
        let (roll, knee) = self.branch_limits(side);
        let (q, residual) = g.solve(side, target, roll, knee, true)?;
        if residual > ORIENTATION_TOL {
            return Err(KinematicsError::OrientationUnreachable { leg: side.name(), residual });
        }
        self.check_leg_limits(side, &q)?;
        Ok(q)
    }

    /// Closed form for a tilt target. For a trial foot yaw ψ the full-pose closed form gives a hip roll θ1(ψ), and
    /// θ1 demands a yaw ψ'(θ1) (two roots, [`LegGeometry::consistent_yaw`]); a solution is a fixed point ψ = ψ'.
    /// Secant steps from ψ = 0 find the usual one; when that lands outside the limits (far from the walking
    /// workspace the scalar equation has several roots), a scan over ψ ∈ (−π/2, π/2) brackets every root. Of the
    /// solutions within limits with the toes forward (|ψ| < π/2), the one with the smallest foot yaw.
    fn tilted_closed_form(
        &self,
        g: &LegGeometry,
        side: Side,
        position: &Vector3<f64>,
        roll: f64,
        pitch: f64,
    ) -> Result<[f64; 5], KinematicsError> {
        let leg = side.name();
        let (lim_roll, lim_knee) = self.branch_limits(side);
        let r0 = UnitQuaternion::from_euler_angles(roll, pitch, 0.0);
        let target =
            |yaw: f64| Isometry3::from_parts((*position).into(), UnitQuaternion::from_euler_angles(roll, pitch, yaw));
        let gap = |yaw: f64, branch: f64| -> Option<f64> {
            // Not strict: a trial yaw may swing the sole offset out of reach; only the fixed point has to be reachable.
            let (q, _) = g.solve(side, &target(yaw), lim_roll, lim_knee, false).ok()?;
            g.consistent_yaw(q[0], &r0, branch).map(|want| wrap(want - yaw))
        };
        let verify = |yaw: f64| -> Result<[f64; 5], KinematicsError> {
            let (q, residual) = g.solve(side, &target(yaw), lim_roll, lim_knee, true)?;
            if residual > ORIENTATION_TOL {
                return Err(KinematicsError::OrientationUnreachable { leg, residual });
            }
            self.check_leg_limits(side, &q)?;
            Ok(q)
        };
        let mut best: Option<(f64, [f64; 5])> = None;
        let mut err: Option<KinematicsError> = None;
        let mut consider = |yaw: f64, best: &mut Option<(f64, [f64; 5])>| match verify(yaw) {
            Ok(q) => {
                if best.is_none_or(|(y, _)| yaw.abs() < y.abs()) {
                    *best = Some((yaw, q));
                }
            }
            // A joint limit says more than a failure to reach: the target is there, just not allowed.
            Err(e) => {
                if err.is_none() || matches!(e, KinematicsError::JointLimit { .. }) {
                    err = Some(e);
                }
            }
        };
        // Only feet with the toes forward (|yaw| < π/2): a branch whose first estimate turns the foot round is skipped.
        let forward = |yaw: f64| yaw.abs() < std::f64::consts::FRAC_PI_2;
        for branch in [1.0, -1.0] {
            if gap(0.0, branch).is_none_or(|h| !forward(h)) {
                continue;
            }
            if let Some(yaw) = secant(|y| gap(y, branch), 0.0).filter(|y| forward(*y)) {
                consider(yaw, &mut best);
            }
        }
        if best.is_none() {
            const N: usize = 72;
            for branch in [1.0, -1.0] {
                let at = |i: usize| std::f64::consts::PI * (i as f64 / N as f64 - 0.5);
                let mut prev = (at(0), gap(at(0), branch));
                for i in 1..=N {
                    let cur = (at(i), gap(at(i), branch));
                    if let ((a, Some(ha)), (b, Some(hb))) = (prev, cur) {
                        // A sign change away from the ±π wrap of the gap brackets a root.
                        if ha * hb <= 0.0
                            && ha.abs() < 1.0
                            && hb.abs() < 1.0
                            && let Some(yaw) = bisect(|y| gap(y, branch), a, b, ha)
                        {
                            consider(yaw, &mut best);
                        }
                    }
                    prev = cur;
                }
            }
        }
        match (best, err) {
            (Some((_, q)), _) => Ok(q),
            (None, Some(e)) => Err(e),
            (None, None) => {
                Err(KinematicsError::NoConvergence { leg, iterations: YAW_MAX_ITER, residual: f64::INFINITY })
            }
        }
    }

    /// Leg IK for a sole position in `base` and a sole tilt (roll, pitch as ZYX Euler angles, each in (−π/2, π/2):
    /// the sole faces up; yaw is left free, since without a hip yaw it follows from the rest). Where several
    /// solutions lie within the limits (only far from the walking workspace), the one whose foot yaw is smallest;
    /// feet turned round (|yaw| ≥ π/2) are not considered. Closed form plus a scalar root for the yaw, polished by
    /// Newton to 1e-13; Newton alone when the geometry has no closed form.
    pub fn leg_ik_tilted(
        &self,
        side: Side,
        position: &Vector3<f64>,
        roll: f64,
        pitch: f64,
    ) -> Result<[f64; 5], KinematicsError> {
        for (what, v) in [
            ("foot.x", position.x),
            ("foot.y", position.y),
            ("foot.z", position.z),
            ("foot.roll", roll),
            ("foot.pitch", pitch),
        ] {
            if !v.is_finite() {
                return Err(KinematicsError::NotFinite { what: what.into(), value: v });
            }
        }
        if roll == 0.0 && pitch == 0.0 {
            return self.leg_ik_flat(side, position);
        }
        let leg = side.name();
        let half_pi = std::f64::consts::FRAC_PI_2;
        if roll.abs() >= half_pi || pitch.abs() >= half_pi {
            return Err(KinematicsError::TiltOutOfRange { leg, roll, pitch });
        }
        let closed = self.leg_geometry(side).and_then(|g| self.tilted_closed_form(g, side, position, roll, pitch));
        let mut q = match &closed {
            Ok(q) => *q,
            // Joint limits and reach are answers, not failures of the estimate.
            Err(
                e @ (KinematicsError::JointLimit { .. }
                | KinematicsError::OutOfReach { .. }
                | KinematicsError::OrientationUnreachable { .. }),
            ) => {
                return Err(e.clone());
            }
            Err(_) => [0.0, -0.4, 0.8, -0.4, 0.0],
        };
        let mut residual = f64::INFINITY;
        for _ in 0..NEWTON_MAX_ITER {
            let (t, j) = self.leg_jacobian(side, &q);
            let (r_now, p_now) = roll_pitch(&t.rotation);
            let dp = t.translation.vector - position;
            let e = Vector5::new(dp.x, dp.y, dp.z, wrap(r_now - roll), wrap(p_now - pitch));
            residual = e.norm();
            if !residual.is_finite() {
                break;
            }
            if residual < NEWTON_TOL {
                self.check_leg_limits(side, &q)?;
                return Ok(q);
            }
            let rm = t.rotation.to_rotation_matrix();
            let m = rm.matrix();
            let (r20, r21, r22) = (m[(2, 0)], m[(2, 1)], m[(2, 2)]);
            let mut a = Matrix5::zeros();
            for k in 0..5 {
                a[(0, k)] = j[(0, k)];
                a[(1, k)] = j[(1, k)];
                a[(2, k)] = j[(2, k)];
                let w = Vector3::new(j[(3, k)], j[(4, k)], j[(5, k)]);
                let du = m.transpose() * Vector3::z().cross(&w);
                a[(3, k)] = (r22 * du.y - r21 * du.z) / (r21 * r21 + r22 * r22);
                a[(4, k)] = -du.x / (1.0 - r20 * r20).max(1e-300).sqrt();
            }
            let Some(step) = a.lu().solve(&(-e)) else { break };
            // Keep steps small enough that Newton stays on the branch it started on.
            let scale = (0.5 / step.amax()).min(1.0);
            for k in 0..5 {
                q[k] += scale * step[k];
            }
        }
        match closed {
            Err(e @ KinematicsError::OutOfReach { .. }) => Err(e),
            _ => Err(KinematicsError::NoConvergence { leg, iterations: NEWTON_MAX_ITER, residual }),
        }
    }
}

/// Secant iterations for a root of `h` from `x0`; `None` if `h` is undefined on the way or does not converge.
fn secant(h: impl Fn(f64) -> Option<f64>, x0: f64) -> Option<f64> {
    let (mut x0, mut h0) = (x0, h(x0)?);
    let mut x1 = wrap(x0 + h0);
    for _ in 0..YAW_MAX_ITER {
        let h1 = h(x1)?;
        // Rounding keeps |h| near 1e-16 at the root; Newton on the full problem polishes what is left.
        if h1.abs() < 1e-14 {
            return Some(x1);
        }
        let slope = (h1 - h0) / (x1 - x0);
        let next = if slope.is_finite() && slope.abs() > 1e-12 { x1 - h1 / slope } else { x1 + h1 };
        (x0, h0, x1) = (x1, h1, wrap(next));
    }
    (h(x1)?.abs() < 1e-12).then_some(x1)
}

/// Bisection for a root of `h` in `[a, b]` with `h(a) = ha` and a sign change; `None` if `h` is undefined inside.
fn bisect(h: impl Fn(f64) -> Option<f64>, mut a: f64, mut b: f64, mut ha: f64) -> Option<f64> {
    for _ in 0..200 {
        let m = 0.5 * (a + b);
        let hm = h(m)?;
        if hm == 0.0 || (b - a) < 1e-15 {
            return Some(m);
        }
        if ha * hm < 0.0 {
            b = m;
        } else {
            (a, ha) = (m, hm);
        }
    }
    Some(0.5 * (a + b))
}

fn check_finite_pose(t: &Isometry3<f64>) -> Result<(), KinematicsError> {
    let v = t.translation.vector;
    let q = t.rotation.coords;
    for (what, x) in [
        ("foot.x", v.x),
        ("foot.y", v.y),
        ("foot.z", v.z),
        ("foot.qx", q.x),
        ("foot.qy", q.y),
        ("foot.qz", q.z),
        ("foot.qw", q.w),
    ] {
        if !x.is_finite() {
            return Err(KinematicsError::NotFinite { what: what.into(), value: x });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{JointVector, default_model};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_leg(m: &RobotModel, side: Side, rng: &mut ChaCha8Rng, knee_min: f64) -> [f64; 5] {
        Joint::leg(side).map(|j| {
            let i = m.joint(j);
            let lo = if j == Joint::leg(side)[2] { i.lower.max(knee_min) } else { i.lower };
            rng.random_range(lo..=i.upper)
        })
    }

    #[test]
    fn flat_foot_solution_satisfies_eq_28() {
        let m = default_model().unwrap();
        for side in Side::BOTH {
            let hip = m.t_base_hip(side).translation.vector;
            for (dx, dy, h) in [(0.0, 0.0, 0.175), (0.03, 0.01, 0.16), (-0.04, -0.02, 0.15), (0.05, 0.03, 0.13)] {
                let p = hip + Vector3::new(dx, dy, -h - 0.028);
                let q = m.leg_ik_flat(side, &p).unwrap();
                assert!((q[1] + q[2] + q[3]).abs() < 1e-14, "θ2+θ3+θ4 = {}", q[1] + q[2] + q[3]);
                assert!((q[0] + q[4]).abs() < 1e-14, "θ1+θ5 = {}", q[0] + q[4]);
                let t = m.leg_fk(side, &q);
                assert!((t.translation.vector - p).norm() < 1e-14);
                assert!(
                    t.rotation.angle() < 1e-7
                        && rotation_distance(&t.rotation.to_rotation_matrix(), &Rotation3::identity()) < 1e-14
                );
            }
        }
    }

    /// The closed form is not tied to the shipped drawing: sagittal and lateral offsets in the thigh and shank,
    /// a hip-pitch axis below and beside the roll axis, a sole off the ankle.
    #[test]
    fn closed_form_handles_offset_geometry() {
        let toml = crate::DEFAULT_MODEL_TOML
            .replacen("xyz = [0.0, 0.0, 0.0]            # intersects the roll axis", "xyz = [0.005, 0.01, -0.012]", 1)
            .replacen("xyz = [0.0, 0.0, -0.09]          # thigh", "xyz = [0.008, 0.004, -0.09]", 1)
            .replacen("xyz = [0.0, 0.0, -0.09]          # shank", "xyz = [-0.006, -0.002, -0.088]", 1)
            .replacen(
                "parent = \"l_foot_link\"\nxyz = [0.0, 0.0, -0.028]",
                "parent = \"l_foot_link\"\nxyz = [0.012, -0.005, -0.028]",
                1,
            );
        assert_ne!(toml, crate::DEFAULT_MODEL_TOML);
        let m = RobotModel::from_toml_str(&toml).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut worst = 0.0_f64;
        for _ in 0..2000 {
            let q = random_leg(&m, Side::Left, &mut rng, 0.05);
            let t = m.leg_fk(Side::Left, &q);
            let back = m.leg_ik_pose(Side::Left, &t).unwrap();
            for k in 0..5 {
                worst = worst.max((back[k] - q[k]).abs());
            }
        }
        assert!(worst < 1e-9, "worst joint error {worst:e}");
    }

    #[test]
    fn unsupported_geometry_is_an_error_not_a_wrong_answer() {
        // Ankle roll axis 1 cm below the pitch axis: the closed form does not apply, the model still loads.
        let toml = crate::DEFAULT_MODEL_TOML.replacen(
            "xyz = [0.0, 0.0, 0.0]            # intersects the ankle-pitch axis",
            "xyz = [0.0, 0.0, -0.01]",
            1,
        );
        let m = RobotModel::from_toml_str(&toml).unwrap();
        let p = m.t_base_foot(Side::Left, &JointVector::ZERO).translation.vector + Vector3::new(0.0, 0.0, 0.02);
        assert!(matches!(m.leg_ik_flat(Side::Left, &p), Err(KinematicsError::UnsupportedGeometry { leg: "left", .. })));
        assert!(m.leg_ik_flat(Side::Right, &(p - Vector3::new(0.0, 0.08, -0.01))).is_ok());
        // The Newton solver does not need the closed form.
        let q = [0.05, -0.4, 0.8, -0.35, -0.02];
        let t = m.leg_fk(Side::Left, &q);
        let (r, pi) = roll_pitch(&t.rotation);
        let back = m.leg_ik_tilted(Side::Left, &t.translation.vector, r, pi).unwrap();
        for k in 0..5 {
            assert!((back[k] - q[k]).abs() < 1e-9);
        }
    }

    #[test]
    fn roll_pitch_ignores_yaw() {
        for (r, p, y) in [(0.1, -0.2, 0.0), (0.1, -0.2, 0.7), (-0.4, 0.3, -2.0)] {
            let q = UnitQuaternion::from_euler_angles(r, p, y);
            let (r2, p2) = roll_pitch(&q);
            assert!((r2 - r).abs() < 1e-15 && (p2 - p).abs() < 1e-15);
        }
    }

    #[test]
    fn wrap_stays_in_half_open_interval() {
        use std::f64::consts::PI;
        for a in [-3.0 * PI, -PI, 0.0, PI, 2.5 * PI, 7.0] {
            let w = wrap(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            assert!(
                ((a - w) / std::f64::consts::TAU).fract().abs() < 1e-12
                    || ((a - w) / std::f64::consts::TAU).fract().abs() > 1.0 - 1e-12
            );
        }
    }
}
