//! A serial chain of N revolute joints folded out of the tree at load: fixed links between joints are pre-multiplied,
//! so evaluating a leg or the head costs N rotations and N+1 compositions, with no allocation.

use nalgebra::{Isometry3, Point3, Unit, UnitQuaternion, Vector3};

use crate::joints::Joint;

#[derive(Debug, Clone)]
pub(crate) struct Chain<const N: usize> {
    /// `pre[k]`: joint k's frame in the previous joint's (rotated) frame; `pre[0]` is in the chain's root frame.
    pub pre: [Isometry3<f64>; N],
    pub axes: [Unit<Vector3<f64>>; N],
    pub joints: [Joint; N],
    /// The tip frame in the last joint's rotated frame.
    pub tip: Isometry3<f64>,
}

/// A joint's axis line in the chain's root frame (for Jacobians).
#[derive(Debug, Clone, Copy)]
pub(crate) struct AxisLine {
    pub axis: Vector3<f64>,
    pub point: Point3<f64>,
}

#[inline]
pub(crate) fn rot(axis: &Unit<Vector3<f64>>, q: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(axis, q)
}

/// `a · R(axis, q)` without forming an intermediate isometry.
#[inline]
pub(crate) fn then_rotate(a: &Isometry3<f64>, axis: &Unit<Vector3<f64>>, q: f64) -> Isometry3<f64> {
    Isometry3::from_parts(a.translation, a.rotation * rot(axis, q))
}

impl<const N: usize> Chain<N> {
    /// Tip pose in the chain's root frame.
    #[inline]
    pub fn eval(&self, q: &[f64; N]) -> Isometry3<f64> {
        let mut t = Isometry3::identity();
        for ((pre, axis), qk) in self.pre.iter().zip(&self.axes).zip(q) {
            t = then_rotate(&(t * pre), axis, *qk);
        }
        t * self.tip
    }

    /// Tip pose and every joint's axis line, in the chain's root frame.
    #[inline]
    pub fn eval_axes(&self, q: &[f64; N]) -> (Isometry3<f64>, [AxisLine; N]) {
        let mut t = Isometry3::identity();
        let mut lines = [AxisLine { axis: Vector3::zeros(), point: Point3::origin() }; N];
        for k in 0..N {
            let f = t * self.pre[k];
            lines[k] =
                AxisLine { axis: f.rotation * self.axes[k].into_inner(), point: Point3::from(f.translation.vector) };
            t = then_rotate(&f, &self.axes[k], q[k]);
        }
        (t * self.tip, lines)
    }

    /// Geometric Jacobian of the tip, `[v; ω]` per joint (rows 0..3 linear velocity of the tip origin, rows 3..6
    /// angular velocity), both in the root frame.
    pub fn jacobian(&self, q: &[f64; N]) -> (Isometry3<f64>, [[f64; 6]; N]) {
        let (tip, lines) = self.eval_axes(q);
        let p = Point3::from(tip.translation.vector);
        let mut j = [[0.0; 6]; N];
        for k in 0..N {
            let w = lines[k].axis;
            let v = w.cross(&(p - lines[k].point));
            j[k] = [v.x, v.y, v.z, w.x, w.y, w.z];
        }
        (tip, j)
    }
}
