//! The walk steered online: a [`WalkCommand`] (forward speed, lateral step) that may change at any tick, instead of a
//! footstep plan fixed before the first step.
//!
//! The footsteps are planned as the walk goes, one at a time, each from the command in force when it is planned. A
//! step is planned once the preview window (`preview.horizon`) plus one period reaches its start, so the ZMP
//! reference the preview controller has already seen never changes; a new command reaches the feet after about
//! `horizon + period`. With a zero command the walker closes its feet side by side and stands; a command that moves
//! starts it again (the first lift `walk.start_duration / 2` after the window, the ZMP shifting over the support foot
//! first). Each step lands the swing foot `speed · period` ahead of the support foot and `step_width ± lateral` beside
//! it, so the body moves `speed` forward and `lateral` sideways per step (no hip yaw: the feet never turn).
//!
//! The command limits are checked before the walker exists: every extreme they allow — full speed forward and back,
//! full lateral step either way, stopping — is dry-run through the preview controller and the leg IK against the
//! joint limits, the servo speed limit and the ZMP margin, exactly as [`crate::GaitGenerator`] checks a fixed walk.
//! Commands outside the limits are refused by [`OnlineWalker::set_command`] with the reason, not clamped silently.

use std::collections::VecDeque;

use kinematics::{Joint, JointVector, LinkPoses, RobotModel, Side};
use nalgebra::{Vector2, Vector3};

use crate::config::{GaitConfig, GaitKind};
use crate::error::GaitError;
use crate::generator::{
    GaitTick, Raw, emit_tick, foot_shape, max_feet_apart, posture, settle_posture, tick_support_polygon,
};
use crate::plan::{Footstep, FootstepPlan, PlanState, Support, side_index};
use crate::preview::{CartAxis, PreviewGains};

/// What the walker is asked to do.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct WalkCommand {
    /// Forward speed of the body [m/s] (negative walks backward).
    pub forward_speed: f64,
    /// Sideways displacement of the body per step [m] (positive: to the left).
    pub lateral_step: f64,
}

impl WalkCommand {
    pub const STOP: WalkCommand = WalkCommand { forward_speed: 0.0, lateral_step: 0.0 };

    pub fn is_stop(&self) -> bool {
        self.forward_speed == 0.0 && self.lateral_step == 0.0
    }
}

/// The range of commands the walker accepts.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CommandLimits {
    /// [m/s]
    pub max_forward_speed: f64,
    /// [m/s], a positive number.
    pub max_backward_speed: f64,
    /// [m] per step, either side.
    pub max_lateral_step: f64,
}

impl Default for CommandLimits {
    fn default() -> Self {
        CommandLimits { max_forward_speed: 0.08, max_backward_speed: 0.05, max_lateral_step: 0.015 }
    }
}

/// Why a command was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommandRefused {
    #[error("{field} = {value} is not a finite number")]
    NotFinite { field: &'static str, value: f64 },
    #[error("{field} = {value} is outside {lo}..={hi} ({limit})")]
    OutOfRange { field: &'static str, value: f64, lo: f64, hi: f64, limit: &'static str },
}

/// The online walker: one [`GaitTick`] per call of [`OnlineWalker::next_tick`], forever (standing while stopped).
#[derive(Debug, Clone)]
pub struct OnlineWalker {
    model: RobotModel,
    cfg: GaitConfig,
    limits: CommandLimits,
    /// Carries the foot shape and ZMP offsets (its own steps stay empty).
    shape: FootstepPlan,
    dt: f64,
    gains: PreviewGains,
    axes: [CartAxis; 2],
    /// ZMP reference of ticks `k ..= k + horizon` for the next tick `k` to compute.
    refs: [VecDeque<f64>; 2],
    /// Ticks whose reference is in `refs` so far (the next one pushed is this index).
    refs_to: usize,
    /// Planned steps not yet finished, in time order; `feet` are the soles before the first of them.
    steps: VecDeque<Footstep>,
    feet: [Vector2<f64>; 2],
    steps_done: usize,
    command: WalkCommand,
    hist: [Raw; 3],
    /// Next tick to emit.
    next: usize,
    poses: LinkPoses,
    poly: Vec<Vector2<f64>>,
    masses: Vec<f64>,
    zc: f64,
    initial: JointVector,
    max_apart: f64,
}

impl OnlineWalker {
    /// A standing walker at tick 0, after dry-running the extremes of `limits` (see the module docs).
    pub fn new(model: &RobotModel, cfg: &GaitConfig, limits: CommandLimits) -> Result<OnlineWalker, GaitError> {
        cfg.validate()?;
        if cfg.walk.gait != GaitKind::Preview {
            return Err(GaitError::Invalid {
                key: "walk.gait",
                value: 0.0,
                reason: "the online walker needs the preview gait (the baseline is defined over a fixed plan)".into(),
            });
        }
        let w = cfg.walk.period;
        for (key, v, hi) in [
            ("max_forward_speed", limits.max_forward_speed, 0.5),
            ("max_backward_speed", limits.max_backward_speed, 0.5),
            ("max_lateral_step", limits.max_lateral_step, cfg.walk.step_width / 2.0),
        ] {
            if !(v.is_finite() && (0.0..=hi).contains(&v)) {
                return Err(GaitError::Invalid { key, value: v, reason: format!("must be within 0..={hi}") });
            }
        }
        let max_apart = max_feet_apart(model, cfg)?;
        for (key, v) in
            [("max_forward_speed", limits.max_forward_speed), ("max_backward_speed", limits.max_backward_speed)]
        {
            if v * w > max_apart {
                return Err(GaitError::Invalid {
                    key,
                    value: v,
                    reason: format!(
                        "{v} m/s at walk.period {w} s is a {:.3} m step, beyond the legs' reach of {max_apart:.3} m",
                        v * w
                    ),
                });
            }
        }
        let walker = OnlineWalker::unchecked(model, cfg, limits, max_apart)?;
        walker.clone().dry_run()?;
        Ok(walker)
    }

    fn unchecked(
        model: &RobotModel,
        cfg: &GaitConfig,
        limits: CommandLimits,
        max_apart: f64,
    ) -> Result<OnlineWalker, GaitError> {
        let foot = foot_shape(model)?;
        let half = cfg.walk.step_width / 2.0;
        let feet = [Vector2::new(0.0, half), Vector2::new(0.0, -half)];
        let shape = FootstepPlan {
            steps: Vec::new(),
            start_feet: feet,
            start_duration: 0.0,
            t_end: 0.0,
            foot,
            profile: cfg.walk.swing_profile,
            step_height: cfg.walk.step_height,
            zmp_offset: Vector2::new(cfg.preview.zmp_offset_x, cfg.preview.zmp_offset_y),
        };
        let dt = cfg.dt();
        let masses: Vec<f64> = model.bodies().iter().map(|b| b.inertial.mass).collect();
        let mut poses = model.new_poses();
        let flat = |f: Vector2<f64>| Vector3::new(f.x, f.y, 0.0);
        let feet3 = [flat(feet[0]), flat(feet[1])];
        let held = (cfg.body.head_pan, cfg.body.head_tilt);
        let (q0, _) = posture(model, cfg, &mut poses, &feet3, Vector2::zeros(), held, None)
            .map_err(|source| GaitError::Ik { t: 0.0, source })?;
        let zc = model.com(&q0).z + cfg.body.pelvis_height;
        let gains = PreviewGains::new(dt, zc, cfg.preview.qe, cfg.preview.r, cfg.preview.horizon)?;
        let mid = shape.mid(&feet);
        let blank = Raw {
            t: 0.0,
            state: PlanState { support: Support::Double, feet: feet3, step: None, phase: 0.0 },
            q: q0,
            com: Vector3::zeros(),
            com_ref: Vector2::zeros(),
            zmp_ref: Vector2::zeros(),
            zmp_cart: Vector2::zeros(),
            pelvis: Vector3::zeros(),
            links: vec![Vector3::zeros(); masses.len()],
        };
        let mut g = OnlineWalker {
            model: model.clone(),
            cfg: cfg.clone(),
            limits,
            shape,
            dt,
            gains,
            axes: [CartAxis::at_rest(mid.x), CartAxis::at_rest(mid.y)],
            refs: [VecDeque::new(), VecDeque::new()],
            refs_to: 0,
            steps: VecDeque::new(),
            feet,
            steps_done: 0,
            command: WalkCommand::STOP,
            hist: [blank.clone(), blank.clone(), blank],
            next: 0,
            poses,
            poly: Vec::with_capacity(8),
            masses,
            zc,
            initial: q0,
            max_apart,
        };
        g.compute(0, 1)?;
        g.hist[0] = g.hist[1].clone();
        g.initial = g.hist[1].q;
        g.compute(1, 2)?;
        Ok(g)
    }

    /// Runs the extremes of the limits on this clone and checks every tick like a fixed walk's dry run.
    fn dry_run(mut self) -> Result<(), GaitError> {
        let l = self.limits;
        let period = self.cfg.walk.period;
        let script = [
            (WalkCommand { forward_speed: l.max_forward_speed, lateral_step: 0.0 }, 6),
            (WalkCommand { forward_speed: l.max_forward_speed, lateral_step: l.max_lateral_step }, 4),
            (WalkCommand { forward_speed: -l.max_backward_speed, lateral_step: -l.max_lateral_step }, 6),
            (WalkCommand { forward_speed: 0.0, lateral_step: l.max_lateral_step }, 4),
            (WalkCommand::STOP, 6),
        ];
        let limit = self.cfg.limits.max_joint_speed;
        let mut prev = self.initial;
        for (cmd, steps) in script {
            self.command = cmd;
            let ticks = (steps as f64 * period / self.dt).ceil() as usize;
            for _ in 0..ticks {
                let tick = self.next_tick()?;
                self.model.check_limits(&tick.q).map_err(|source| GaitError::Ik { t: tick.t, source })?;
                for j in Joint::ALL {
                    let speed = (tick.q[j] - prev[j]).abs() / self.dt;
                    if speed > limit {
                        return Err(GaitError::TooFastForServos { period, joint: j.name(), speed, limit, t: tick.t });
                    }
                }
                prev = tick.q;
                if tick.zmp_ref_margin < self.cfg.limits.min_zmp_ref_margin {
                    return Err(GaitError::ZmpOutsideFeet {
                        t: tick.t,
                        x: tick.zmp_ref.x,
                        y: tick.zmp_ref.y,
                        margin_mm: tick.zmp_ref_margin * 1e3,
                    });
                }
            }
        }
        Ok(())
    }

    pub fn config(&self) -> &GaitConfig {
        &self.cfg
    }

    pub fn limits(&self) -> &CommandLimits {
        &self.limits
    }

    /// Control period [s].
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The crouch the walker stands in at tick 0.
    pub fn initial_posture(&self) -> JointVector {
        self.initial
    }

    /// The command the next planned step will follow.
    pub fn command(&self) -> WalkCommand {
        self.command
    }

    /// Footsteps taken or under way so far.
    pub fn steps_started(&self) -> usize {
        self.steps_done + self.steps.iter().filter(|s| s.t_lift <= self.hist[1].t).count()
    }

    /// Standing: the command at stop, both feet down with nothing planned, and the COM settled over its reference
    /// (within 2 mm, slower than 1 cm/s).
    pub fn is_standing(&self) -> bool {
        let settled = self
            .axes
            .iter()
            .zip(&self.refs)
            .all(|(a, r)| r.front().is_some_and(|z| (a.x[0] - z).abs() < 0.002) && a.x[1].abs() < 0.01);
        self.command.is_stop() && self.steps.iter().all(|s| s.t_end <= self.hist[1].t) && settled
    }

    /// Checks `cmd` against the limits; on success it steers the steps planned from now on.
    pub fn set_command(&mut self, cmd: WalkCommand) -> Result<(), CommandRefused> {
        Self::check_command(&self.limits, &cmd)?;
        self.command = cmd;
        Ok(())
    }

    /// Whether `cmd` is within `limits`, and why not.
    pub fn check_command(limits: &CommandLimits, cmd: &WalkCommand) -> Result<(), CommandRefused> {
        for (field, value) in [("forward_speed", cmd.forward_speed), ("lateral_step", cmd.lateral_step)] {
            if !value.is_finite() {
                return Err(CommandRefused::NotFinite { field, value });
            }
        }
        let v = cmd.forward_speed;
        if v > limits.max_forward_speed || v < -limits.max_backward_speed {
            return Err(CommandRefused::OutOfRange {
                field: "forward_speed",
                value: v,
                lo: -limits.max_backward_speed,
                hi: limits.max_forward_speed,
                limit: "max_backward_speed / max_forward_speed",
            });
        }
        if cmd.lateral_step.abs() > limits.max_lateral_step {
            return Err(CommandRefused::OutOfRange {
                field: "lateral_step",
                value: cmd.lateral_step,
                lo: -limits.max_lateral_step,
                hi: limits.max_lateral_step,
                limit: "max_lateral_step",
            });
        }
        Ok(())
    }

    /// Support polygon of a tick (counter-clockwise).
    pub fn support_polygon(&self, tick: &GaitTick) -> Vec<Vector2<f64>> {
        tick_support_polygon(&self.shape, tick)
    }

    /// The crouch over the feet as they are at `tick` (a swinging foot put down where it is): where a stopped walk
    /// settles.
    pub fn settle_posture(&self, tick: &GaitTick) -> Result<JointVector, GaitError> {
        settle_posture(&self.model, &self.cfg, &self.shape, tick)
    }

    /// The next tick (one tick of latency inside, for the multibody ZMP's central difference).
    pub fn next_tick(&mut self) -> Result<GaitTick, GaitError> {
        let k = self.next;
        if k > 0 {
            self.hist.rotate_left(1);
            self.compute(k + 1, 2)?;
        }
        self.next += 1;
        Ok(self.emit(k))
    }

    fn emit(&mut self, k: usize) -> GaitTick {
        emit_tick(k, &self.hist, &self.masses, self.dt, &self.shape, &mut self.poly)
    }

    /// The cart-table COM height z_c [m].
    pub fn com_height(&self) -> f64 {
        self.zc
    }

    fn compute(&mut self, k: usize, slot: usize) -> Result<(), GaitError> {
        let t = k as f64 * self.dt;
        let h = self.gains.horizon_ticks();
        // Drop finished steps: nothing asks for times before t any more.
        while let Some(s) = self.steps.front() {
            if s.t_end > t {
                break;
            }
            self.feet[side_index(s.swing)] = s.to;
            self.steps.pop_front();
            self.steps_done += 1;
        }
        while self.refs_to <= k + h {
            let tr = self.refs_to as f64 * self.dt;
            self.plan_through(tr);
            let r = self.zmp_ref(tr);
            self.refs[0].push_back(r.x);
            self.refs[1].push_back(r.y);
            self.refs_to += 1;
        }
        let state = self.state(t);
        let zr = Vector2::new(self.refs[0][0], self.refs[1][0]);
        let c = Vector2::new(self.axes[0].x[0], self.axes[1].x[0]);
        let zcart = Vector2::new(self.axes[0].zmp(&self.gains), self.axes[1].zmp(&self.gains));
        for (axis, refs) in self.axes.iter_mut().zip(self.refs.iter_mut()) {
            axis.step(&self.gains, refs.make_contiguous());
            refs.pop_front();
        }
        let prev_q = self.hist[(slot + 2) % 3].q;
        let head = (self.cfg.body.head_pan, self.cfg.body.head_tilt);
        let raw = &mut self.hist[slot];
        (raw.t, raw.state, raw.com_ref, raw.zmp_ref, raw.zmp_cart) = (t, state, c, zr, zcart);
        raw.solve(&self.model, &self.cfg, &mut self.poses, head, &prev_q)
    }

    /// Feet after every planned step.
    fn final_feet(&self) -> [Vector2<f64>; 2] {
        let mut f = self.feet;
        for s in &self.steps {
            f[side_index(s.swing)] = s.to;
        }
        f
    }

    /// Plans steps until the decision about the step after time `t` has been made (one period past `t`).
    fn plan_through(&mut self, t: f64) {
        let w = &self.cfg.walk;
        let (ss, ds) = ((1.0 - w.double_support_ratio) * w.period, w.double_support_ratio * w.period);
        loop {
            let last_end = self.steps.back().map(|s| s.t_end);
            if last_end.is_some_and(|e| e > t + w.period) {
                return;
            }
            let feet = self.final_feet();
            let closed = (feet[0].x - feet[1].x).abs() < 1e-9 && ((feet[0].y - feet[1].y) - w.step_width).abs() < 1e-9;
            if self.command.is_stop() && closed {
                return; // standing: the reference stays between the feet
            }
            // Walking on: contiguous with the last step; from standing: lift after the ZMP has moved over.
            let t_lift = match self.steps.back() {
                Some(s) if s.t_end >= t - 1e-9 => s.t_end,
                _ => t + w.start_duration / 2.0,
            };
            let swing = match self.steps.back() {
                Some(s) if s.t_end >= t - 1e-9 => s.swing.other(),
                // From standing the foot on the side of a lateral step leads.
                _ if self.command.lateral_step > 0.0 => Side::Left,
                _ => Side::Right,
            };
            let support = feet[side_index(swing.other())];
            let side_sign = if swing == Side::Left { 1.0 } else { -1.0 };
            let mut length = self.command.forward_speed * w.period;
            let mut lateral = self.command.lateral_step;
            if self.command.is_stop() {
                (length, lateral) = (0.0, 0.0);
            }
            let length = length.clamp(-self.max_apart, self.max_apart);
            let to = Vector2::new(support.x + length, support.y + side_sign * w.step_width + lateral);
            let from = feet[side_index(swing)];
            self.steps.push_back(Footstep { swing, from, to, t_lift, t_land: t_lift + ss, t_end: t_lift + ss + ds });
        }
    }

    /// ZMP reference at `t` over the planned steps (as [`FootstepPlan::zmp_ref`], with standing spells between walks).
    fn zmp_ref(&self, t: f64) -> Vector2<f64> {
        let lerp = |a: Vector2<f64>, b: Vector2<f64>, s: f64| a + (b - a) * s.clamp(0.0, 1.0);
        let sh = &self.shape;
        let mut feet = self.feet;
        let n = self.steps.len();
        for (i, s) in self.steps.iter().enumerate() {
            let si = side_index(s.swing);
            if t >= s.t_end {
                feet[si] = s.to;
                continue;
            }
            let sup = s.support();
            let here = sh.zmp_on(sup, feet[side_index(sup)]);
            let contiguous = i > 0 && (self.steps[i - 1].t_end - s.t_lift).abs() < 1e-9;
            if t < s.t_lift {
                // Standing before a walk starts: move over the first support foot in the last half start time.
                let c = sh.mid(&feet);
                if contiguous {
                    return here;
                }
                let shift = self.cfg.walk.start_duration / 2.0;
                return lerp(c, here, (t - (s.t_lift - shift)) / shift);
            }
            if t < s.t_land {
                return here;
            }
            let next = match self.steps.get(i + 1) {
                Some(nx) if i + 1 < n && (nx.t_lift - s.t_end).abs() < 1e-9 => sh.zmp_on(s.swing, s.to),
                _ => {
                    let mut after = feet;
                    after[si] = s.to;
                    sh.mid(&after)
                }
            };
            return lerp(here, next, (t - s.t_land) / (s.t_end - s.t_land));
        }
        sh.mid(&feet)
    }

    /// Support, feet and phase at `t`.
    fn state(&self, t: f64) -> PlanState {
        let flat = |f: Vector2<f64>| Vector3::new(f.x, f.y, 0.0);
        let mut feet = self.feet;
        for (i, s) in self.steps.iter().enumerate() {
            let si = side_index(s.swing);
            if t >= s.t_end {
                feet[si] = s.to;
                continue;
            }
            if t < s.t_lift {
                break;
            }
            let mut out = [flat(feet[0]), flat(feet[1])];
            let phase = ((t - s.t_lift) / (s.t_end - s.t_lift)).clamp(0.0, 1.0);
            let step = Some(self.steps_done + i);
            if t < s.t_land {
                let tau = (t - s.t_lift) / (s.t_land - s.t_lift);
                let (p, hgt) = crate::plan::swing_profile(self.shape.profile, tau);
                let xy = s.from + (s.to - s.from) * p;
                out[si] = Vector3::new(xy.x, xy.y, self.shape.step_height * hgt);
                let support = match s.support() {
                    Side::Left => Support::Left,
                    Side::Right => Support::Right,
                };
                return PlanState { support, feet: out, step, phase };
            }
            out[si] = flat(s.to);
            return PlanState { support: Support::Double, feet: out, step, phase };
        }
        PlanState { support: Support::Double, feet: [flat(feet[0]), flat(feet[1])], step: None, phase: 0.0 }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn walker() -> OnlineWalker {
        let m = kinematics::default_model().unwrap();
        OnlineWalker::new(&m, &GaitConfig::default(), CommandLimits::default()).unwrap()
    }

    fn run(w: &mut OnlineWalker, secs: f64) -> Vec<GaitTick> {
        let n = (secs / w.dt()).round() as usize;
        (0..n).map(|_| w.next_tick().unwrap()).collect()
    }

    #[test]
    fn stands_until_commanded_then_walks_at_the_commanded_speed() {
        let mut w = walker();
        let still = run(&mut w, 2.0);
        assert!(still.iter().all(|t| t.support == Support::Double && t.step.is_none()));
        let drift = (still.last().unwrap().com.xy() - still[0].com.xy()).norm();
        assert!(drift < 1e-3, "standing COM drifted {drift} m");
        w.set_command(WalkCommand { forward_speed: 0.06, lateral_step: 0.0 }).unwrap();
        let walk = run(&mut w, 8.0);
        assert!(walk.iter().any(|t| t.support != Support::Double));
        // Over the last 4 s the pelvis moves at the commanded speed (steady state).
        let (a, b) = (&walk[walk.len() - 400], walk.last().unwrap());
        let v = (b.pelvis.x - a.pelvis.x) / (b.t - a.t);
        assert!((v - 0.06).abs() < 0.01, "speed {v}");
        for t in &walk {
            assert!(t.zmp_ref_margin >= 0.0, "t {}: {}", t.t, t.zmp_ref_margin);
        }
        // Stop: the feet close and the walker stands.
        w.set_command(WalkCommand::STOP).unwrap();
        let stop = run(&mut w, 4.0);
        let last = stop.last().unwrap();
        assert!(w.is_standing());
        assert!((last.feet[0].x - last.feet[1].x).abs() < 1e-9);
        assert_eq!(last.support, Support::Double);
    }

    #[test]
    fn lateral_steps_move_the_body_sideways() {
        let mut w = walker();
        w.set_command(WalkCommand { forward_speed: 0.0, lateral_step: 0.012 }).unwrap();
        let ticks = run(&mut w, 8.0);
        let y = ticks.last().unwrap().pelvis.y - ticks[0].pelvis.y;
        assert!(y > 0.1, "moved {y} m sideways");
        let x = ticks.last().unwrap().pelvis.x - ticks[0].pelvis.x;
        assert!(x.abs() < 0.01, "drifted {x} m forward");
    }

    #[test]
    fn commands_outside_the_limits_are_refused_with_the_reason() {
        let mut w = walker();
        let e = w.set_command(WalkCommand { forward_speed: 0.5, lateral_step: 0.0 }).unwrap_err();
        assert!(e.to_string().contains("forward_speed = 0.5"), "{e}");
        let e = w.set_command(WalkCommand { forward_speed: 0.0, lateral_step: f64::NAN }).unwrap_err();
        assert!(matches!(e, CommandRefused::NotFinite { field: "lateral_step", .. }));
        assert_eq!(w.command(), WalkCommand::STOP, "a refused command changes nothing");
    }

    #[test]
    fn limits_beyond_reach_are_refused_before_any_motion() {
        let m = kinematics::default_model().unwrap();
        let lim = CommandLimits { max_forward_speed: 0.45, ..CommandLimits::default() };
        let e = OnlineWalker::new(&m, &GaitConfig::default(), lim).unwrap_err();
        assert!(e.to_string().contains("max_forward_speed"), "{e}");
    }
}
