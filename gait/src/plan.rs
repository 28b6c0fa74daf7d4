//! Footstep planner, ZMP reference, swing-foot trajectories and support polygons.
//!
//! Footholds are sole-frame origins on the floor in the walk's start frame (x forward, y left). There is no hip yaw,
//! so the feet keep their heading: the plan walks straight, forward or backward. The first support foot is the
//! left one; the last step closes the feet side by side.
//!
//! Curves come only from unequal step lengths (`walk.step_length_left/right`): each foot advances by its own length
//! per step, so in the plan the two feet simply advance by different amounts and stay parallel to the body — the plan
//! itself is straight-footed and has no heading. On the real robot the asymmetry (and the slip it causes) turns the
//! heading; the plan does not model that. Turning in place is impossible by construction (no foot ever rotates) and
//! refused in the config (opposite lengths, or one foot standing still).

use kinematics::Side;
use nalgebra::{Vector2, Vector3};

use crate::config::{GaitConfig, SwingProfile};

/// Which feet carry the robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Support {
    Double,
    Left,
    Right,
}

impl Support {
    pub fn name(self) -> &'static str {
        match self {
            Support::Double => "double",
            Support::Left => "left",
            Support::Right => "right",
        }
    }
}

/// Index of a side in `[left, right]` arrays.
pub const fn side_index(side: Side) -> usize {
    match side {
        Side::Left => 0,
        Side::Right => 1,
    }
}

/// One step: the swing foot leaves `from` at `t_lift`, lands on `to` at `t_land`; double support until `t_end`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Footstep {
    pub swing: Side,
    pub from: Vector2<f64>,
    pub to: Vector2<f64>,
    pub t_lift: f64,
    pub t_land: f64,
    pub t_end: f64,
}

impl Footstep {
    pub fn support(&self) -> Side {
        self.swing.other()
    }
}

/// A rectangle of sole under each foot, in its sole frame: centre and half sizes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FootShape {
    pub center: Vector2<f64>,
    pub half: Vector2<f64>,
}

/// Where the feet are and what carries the robot at one moment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanState {
    pub support: Support,
    /// Sole origins `[left, right]`, z above the floor.
    pub feet: [Vector3<f64>; 2],
    /// Index of the step under way (`None` before the first and after the last).
    pub step: Option<usize>,
    /// Progress through the current step, 0..1 (single then double support); 0 outside steps.
    pub phase: f64,
}

/// The footstep plan of one walk.
#[derive(Debug, Clone)]
pub struct FootstepPlan {
    pub steps: Vec<Footstep>,
    pub start_feet: [Vector2<f64>; 2],
    pub start_duration: f64,
    /// Walk end (after the stop phase) [s].
    pub t_end: f64,
    pub foot: FootShape,
    pub profile: SwingProfile,
    pub step_height: f64,
    /// ZMP reference offset from each foot centre: x forward, y inward.
    pub zmp_offset: Vector2<f64>,
}

impl FootstepPlan {
    pub fn new(cfg: &GaitConfig, foot: FootShape) -> FootstepPlan {
        let w = &cfg.walk;
        let half_width = w.step_width / 2.0;
        let lengths = w.step_lengths();
        let start_feet = [Vector2::new(0.0, half_width), Vector2::new(0.0, -half_width)];
        let mut feet = start_feet;
        let ss = (1.0 - w.double_support_ratio) * w.period;
        let ds = w.double_support_ratio * w.period;
        let mut t = w.start_duration;
        let mut steps = Vec::with_capacity(w.steps as usize);
        for k in 0..w.steps as usize {
            let swing = if k % 2 == 0 { Side::Right } else { Side::Left };
            let si = side_index(swing);
            let last = k + 1 == w.steps as usize;
            // The last step closes the feet; the others advance the swing foot by twice its step length (the first
            // swing once), so with equal lengths each foot lands one step length ahead of the other.
            let advance = if k == 0 { lengths[si] } else { 2.0 * lengths[si] };
            let x = if last { feet[side_index(swing.other())].x } else { feet[si].x + advance };
            let to = Vector2::new(x, feet[si].y);
            steps.push(Footstep { swing, from: feet[si], to, t_lift: t, t_land: t + ss, t_end: t + ss + ds });
            feet[si] = to;
            t += ss + ds;
        }
        FootstepPlan {
            steps,
            start_feet,
            start_duration: w.start_duration,
            t_end: t + w.stop_duration,
            foot,
            profile: w.swing_profile,
            step_height: w.step_height,
            zmp_offset: Vector2::new(cfg.preview.zmp_offset_x, cfg.preview.zmp_offset_y),
        }
    }

    /// Feet positions (sole origins on the floor) before step `k` lifts off.
    fn feet_before(&self, k: usize) -> [Vector2<f64>; 2] {
        match k.checked_sub(1) {
            None => self.start_feet,
            Some(j) => {
                let mut f = self.feet_before(j);
                f[side_index(self.steps[j].swing)] = self.steps[j].to;
                f
            }
        }
    }

    /// Final footholds.
    pub fn final_feet(&self) -> [Vector2<f64>; 2] {
        self.feet_before(self.steps.len())
    }

    /// The step whose interval `[t_lift, t_end)` holds `t`.
    fn step_at(&self, t: f64) -> Option<usize> {
        if t < self.start_duration {
            return None;
        }
        // Steps are equally long: find by division, then guard the edges.
        let mut k = self.steps.partition_point(|s| s.t_end <= t);
        if k >= self.steps.len() {
            return None;
        }
        while k > 0 && self.steps[k].t_lift > t {
            k -= 1;
        }
        Some(k)
    }

    /// Support, feet and phase at time `t` (allocation-free; O(steps) to replay the footholds before the current step).
    pub fn state(&self, t: f64) -> PlanState {
        let k = self.step_at(t);
        let before = match k {
            Some(k) => self.feet_before(k),
            None if t < self.start_duration => self.start_feet,
            None => self.final_feet(),
        };
        self.state_with(t, k, before)
    }

    fn state_with(&self, t: f64, k: Option<usize>, before: [Vector2<f64>; 2]) -> PlanState {
        let flat = |f: Vector2<f64>| Vector3::new(f.x, f.y, 0.0);
        let mut feet = [flat(before[0]), flat(before[1])];
        let Some(k) = k else {
            return PlanState { support: Support::Double, feet, step: None, phase: 0.0 };
        };
        let s = &self.steps[k];
        let phase = ((t - s.t_lift) / (s.t_end - s.t_lift)).clamp(0.0, 1.0);
        let si = side_index(s.swing);
        if t < s.t_land {
            let tau = (t - s.t_lift) / (s.t_land - s.t_lift);
            let (p, h) = swing_profile(self.profile, tau);
            let xy = s.from + (s.to - s.from) * p;
            feet[si] = Vector3::new(xy.x, xy.y, self.step_height * h);
            let support = match s.support() {
                Side::Left => Support::Left,
                Side::Right => Support::Right,
            };
            PlanState { support, feet, step: Some(k), phase }
        } else {
            feet[si] = flat(s.to);
            PlanState { support: Support::Double, feet, step: Some(k), phase }
        }
    }

    /// Centre of a foot's sole rectangle for a sole origin on the floor.
    pub fn foot_center(&self, sole: Vector2<f64>) -> Vector2<f64> {
        sole + self.foot.center
    }

    /// The ZMP reference point on one foot: its centre plus the configured offset (y inward).
    pub(crate) fn zmp_on(&self, side: Side, sole: Vector2<f64>) -> Vector2<f64> {
        let inward = match side {
            Side::Left => -1.0,
            Side::Right => 1.0,
        };
        self.foot_center(sole) + Vector2::new(self.zmp_offset.x, inward * self.zmp_offset.y)
    }

    pub(crate) fn mid(&self, feet: &[Vector2<f64>; 2]) -> Vector2<f64> {
        (self.foot_center(feet[0]) + self.foot_center(feet[1])) / 2.0
    }

    /// The ZMP reference at time `t`: the feet's centre while standing, the support foot in single support, moved
    /// linearly in double support from the old support foot to the new one (to the centre after the last step).
    pub fn zmp_ref(&self, t: f64) -> Vector2<f64> {
        let lerp = |a: Vector2<f64>, b: Vector2<f64>, s: f64| a + (b - a) * s.clamp(0.0, 1.0);
        if t < self.start_duration {
            let c = self.mid(&self.start_feet);
            let Some(first) = self.steps.first() else { return c };
            let target = self.zmp_on(first.support(), self.start_feet[side_index(first.support())]);
            let half = self.start_duration / 2.0;
            return lerp(c, target, (t - half) / half);
        }
        let Some(k) = self.step_at(t) else { return self.mid(&self.final_feet()) };
        let s = &self.steps[k];
        let before = self.feet_before(k);
        let sup = s.support();
        let here = self.zmp_on(sup, before[side_index(sup)]);
        if t < s.t_land {
            return here;
        }
        let next = if k + 1 < self.steps.len() {
            self.zmp_on(s.swing, s.to)
        } else {
            let mut after = before;
            after[side_index(s.swing)] = s.to;
            self.mid(&after)
        };
        lerp(here, next, (t - s.t_land) / (s.t_end - s.t_land))
    }

    /// Corners of the support polygon (convex hull of the feet on the floor), counter-clockwise, into `out`.
    pub fn support_polygon(&self, state: &PlanState, out: &mut Vec<Vector2<f64>>) {
        out.clear();
        let mut pts = [Vector2::zeros(); 8];
        let mut n = 0;
        for (i, f) in state.feet.iter().enumerate() {
            let on_floor = match state.support {
                Support::Double => true,
                Support::Left => i == 0,
                Support::Right => i == 1,
            };
            if !on_floor {
                continue;
            }
            let c = self.foot_center(f.xy());
            let h = self.foot.half;
            for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)] {
                pts[n] = c + Vector2::new(sx * h.x, sy * h.y);
                n += 1;
            }
        }
        convex_hull(&mut pts[..n], out);
    }
}

/// Swing progress (0..1 along the ground) and height fraction (0..1) at normalised time `tau`.
pub fn swing_profile(profile: SwingProfile, tau: f64) -> (f64, f64) {
    let t = tau.clamp(0.0, 1.0);
    match profile {
        SwingProfile::Quintic => {
            let p = t * t * t * (10.0 - 15.0 * t + 6.0 * t * t);
            let u = t * (1.0 - t);
            (p, 64.0 * u * u * u)
        }
        SwingProfile::Sinusoid => {
            let w = std::f64::consts::TAU * t;
            (t - w.sin() / std::f64::consts::TAU, 0.5 * (1.0 - w.cos()))
        }
    }
}

/// Andrew's monotone chain; `out` gets the hull counter-clockwise.
fn convex_hull(pts: &mut [Vector2<f64>], out: &mut Vec<Vector2<f64>>) {
    pts.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    let cross = |o: &Vector2<f64>, a: &Vector2<f64>, b: &Vector2<f64>| (a - o).perp(&(b - o));
    for p in pts.iter() {
        while out.len() >= 2 && cross(&out[out.len() - 2], &out[out.len() - 1], p) <= 0.0 {
            out.pop();
        }
        out.push(*p);
    }
    let lower = out.len() + 1;
    for p in pts.iter().rev().skip(1) {
        while out.len() >= lower && cross(&out[out.len() - 2], &out[out.len() - 1], p) <= 0.0 {
            out.pop();
        }
        out.push(*p);
    }
    out.pop();
}

/// Signed distance of `p` inside a convex counter-clockwise polygon: positive inside (the distance to the nearest
/// edge), negative outside.
pub fn polygon_margin(poly: &[Vector2<f64>], p: &Vector2<f64>) -> f64 {
    let n = poly.len();
    if n < 3 {
        return f64::NEG_INFINITY;
    }
    let mut m = f64::INFINITY;
    for i in 0..n {
        let a = poly[i];
        let b = poly[(i + 1) % n];
        let e = b - a;
        let len = e.norm();
        if len > 0.0 {
            m = m.min(e.perp(&(p - a)) / len);
        }
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan() -> FootstepPlan {
        let foot = FootShape { center: Vector2::new(0.01, 0.0), half: Vector2::new(0.05, 0.03) };
        FootstepPlan::new(&GaitConfig::default(), foot)
    }

    #[test]
    fn steps_alternate_and_close() {
        let p = plan();
        let c = GaitConfig::default();
        assert_eq!(p.steps.len(), c.walk.steps as usize);
        assert_eq!(p.steps[0].swing, Side::Right);
        assert_eq!(p.steps[1].swing, Side::Left);
        let f = p.final_feet();
        assert!((f[0].x - f[1].x).abs() < 1e-12, "feet side by side at the end");
    }

    #[test]
    fn zmp_reference_is_inside_the_support_polygon() {
        let p = plan();
        let mut poly = Vec::new();
        let mut t = 0.0;
        while t < p.t_end {
            let s = p.state(t);
            p.support_polygon(&s, &mut poly);
            let m = polygon_margin(&poly, &p.zmp_ref(t));
            assert!(m > 0.0, "t {t}: margin {m}");
            t += 0.01;
        }
    }

    #[test]
    fn swing_profiles_start_and_end_on_the_floor() {
        for prof in [SwingProfile::Quintic, SwingProfile::Sinusoid] {
            assert_eq!(swing_profile(prof, 0.0), (0.0, 0.0));
            let (p, h) = swing_profile(prof, 1.0);
            assert!((p - 1.0).abs() < 1e-12 && h.abs() < 1e-12);
            let (p, h) = swing_profile(prof, 0.5);
            assert!((p - 0.5).abs() < 1e-12 && (h - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn hull_margin() {
        let mut pts = [Vector2::new(0.0, 0.0), Vector2::new(1.0, 0.0), Vector2::new(1.0, 1.0), Vector2::new(0.0, 1.0)];
        let mut out = Vec::new();
        convex_hull(&mut pts, &mut out);
        assert_eq!(out.len(), 4);
        assert!((polygon_margin(&out, &Vector2::new(0.5, 0.25)) - 0.25).abs() < 1e-12);
        assert!(polygon_margin(&out, &Vector2::new(2.0, 0.5)) < 0.0);
    }
}
