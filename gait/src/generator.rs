//! The gait generator: each control tick, the plan's support and feet, the COM (preview control or the paper's
//! baseline), the pelvis that puts the whole-body COM there, leg IK to the feet, arms and head — and the multibody
//! ZMP of the resulting motion.

use kinematics::{Joint, JointVector, KinematicsError, LinkPoses, RobotModel, Side};
use nalgebra::{Point3, Vector2, Vector3};

use crate::config::{GaitConfig, GaitKind};
use crate::error::GaitError;
use crate::plan::{FootShape, FootstepPlan, PlanState, Support, polygon_margin, side_index};
use crate::preview::{CartAxis, GRAVITY, PreviewGains};

/// COM-to-pelvis fixed-point iterations per tick (the COM offset changes little between ticks; three reach ≪ 1 mm).
const COM_ITERATIONS: usize = 3;

/// One control tick of the walk. Positions are in the walk's start frame on the floor (x forward, y left, z up).
#[derive(Debug, Clone, PartialEq)]
pub struct GaitTick {
    pub index: usize,
    pub t: f64,
    /// Targets for all 18 joints.
    pub q: JointVector,
    /// Whole-body COM of `q` with the pelvis where the generator put it.
    pub com: Vector3<f64>,
    /// The COM the preview controller (or the baseline) asked for.
    pub com_ref: Vector2<f64>,
    pub zmp_ref: Vector2<f64>,
    /// Cart-table ZMP `c − (z_c/g)·c̈` of the commanded COM (the baseline: its COM projection, Eq. 29).
    pub zmp_cart: Vector2<f64>,
    /// ZMP of the multibody model from link masses and (central-difference) accelerations.
    pub zmp: Vector2<f64>,
    /// Distance of `zmp` inside the support polygon [m] (negative: outside).
    pub zmp_margin: f64,
    /// Distance of `zmp_ref` inside the support polygon [m].
    pub zmp_ref_margin: f64,
    pub support: Support,
    pub phase: f64,
    pub step: Option<usize>,
    /// Sole origins `[left, right]`.
    pub feet: [Vector3<f64>; 2],
    /// Pelvis (`base`) origin; the pelvis stays upright.
    pub pelvis: Vector3<f64>,
}

/// What one dry run of the whole walk found (computed before any motion).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WalkCheck {
    pub ticks: usize,
    pub duration: f64,
    /// Peak joint speed over `limits.max_joint_speed`.
    pub max_joint_speed_ratio: f64,
    pub min_zmp_ref_margin: f64,
    pub min_zmp_margin: f64,
    /// RMS of the multibody ZMP against the reference [m].
    pub zmp_rms: f64,
    /// RMS of the cart-table ZMP against the reference in single support [m].
    pub cart_zmp_rms_single_support: f64,
}

/// One computed tick before it is emitted: the emitted tick needs the next one too (link accelerations).
/// Shared with the online walker.
#[derive(Debug, Clone)]
pub(crate) struct Raw {
    pub(crate) t: f64,
    pub(crate) state: PlanState,
    pub(crate) q: JointVector,
    pub(crate) com: Vector3<f64>,
    pub(crate) com_ref: Vector2<f64>,
    pub(crate) zmp_ref: Vector2<f64>,
    pub(crate) zmp_cart: Vector2<f64>,
    pub(crate) pelvis: Vector3<f64>,
    /// World COM of every body.
    pub(crate) links: Vec<Vector3<f64>>,
}

impl Raw {
    /// Solves the posture for this tick's feet and COM reference (`state`, `com_ref`), starting from the last tick's
    /// joints, and records the joints, pelvis, whole-body COM and every link's COM.
    pub(crate) fn solve(
        &mut self,
        model: &RobotModel,
        cfg: &GaitConfig,
        poses: &mut LinkPoses,
        head: (f64, f64),
        prev_q: &JointVector,
    ) -> Result<(), GaitError> {
        let t = self.t;
        let (q, pelvis) = posture(model, cfg, poses, &self.state.feet, self.com_ref, head, Some(prev_q))
            .map_err(|source| GaitError::Ik { t, source })?;
        for (i, b) in model.bodies().iter().enumerate() {
            self.links[i] = pelvis + (poses.body(i) * Point3::from(b.inertial.com)).coords;
        }
        self.com = pelvis + model.com_from_poses(poses);
        self.q = q;
        self.pelvis = pelvis;
        Ok(())
    }
}

/// Generates the walk tick by tick. Built only from a plan that passed every check, so `next_tick` does not fail on
/// a valid model.
#[derive(Debug, Clone)]
pub struct GaitGenerator {
    model: RobotModel,
    cfg: GaitConfig,
    plan: FootstepPlan,
    dt: f64,
    n_ticks: usize,
    gains: PreviewGains,
    /// ZMP reference per tick, padded with the last value by the preview horizon.
    refs: [Vec<f64>; 2],
    axes: [CartAxis; 2],
    /// Ticks k−1, k, k+1.
    hist: [Raw; 3],
    next: usize,
    poses: LinkPoses,
    poly: Vec<Vector2<f64>>,
    masses: Vec<f64>,
    zc: f64,
    initial: JointVector,
    check: Option<WalkCheck>,
}

/// The sole rectangle under the foot, from the `{l,r}_foot_link` box and the sole frame below it.
pub(crate) fn foot_shape(model: &RobotModel) -> Result<FootShape, GaitError> {
    let body = model
        .bodies()
        .iter()
        .find(|b| b.name == "l_foot_link")
        .ok_or_else(|| GaitError::Model { reason: "no link `l_foot_link`".into() })?;
    let shape = body.shape.as_ref().ok_or_else(|| GaitError::Model { reason: "`l_foot_link` has no box".into() })?;
    let sole = model
        .fixed_frames()
        .iter()
        .find(|f| f.name == "l_foot")
        .ok_or_else(|| GaitError::Model { reason: "no frame `l_foot`".into() })?;
    let c = sole.offset.inverse() * Point3::from(shape.center);
    Ok(FootShape { center: Vector2::new(c.x, c.y), half: Vector2::new(shape.size.x / 2.0, shape.size.y / 2.0) })
}

impl GaitGenerator {
    /// Checks every parameter against the model and dry-runs the whole walk (reach, joint limits, servo speed, ZMP
    /// reference inside the feet) before returning a generator at tick 0.
    pub fn new(model: &RobotModel, cfg: &GaitConfig) -> Result<GaitGenerator, GaitError> {
        cfg.validate()?;
        let mut g = GaitGenerator::unchecked(model, cfg)?;
        let check = g.clone().dry_run()?;
        g.check = Some(check);
        Ok(g)
    }

    fn unchecked(model: &RobotModel, cfg: &GaitConfig) -> Result<GaitGenerator, GaitError> {
        let foot = foot_shape(model)?;
        check_reach(model, cfg)?;
        let plan = FootstepPlan::new(cfg, foot);
        check_feet_apart(model, cfg, &plan)?;
        check_head(model, cfg, plan.t_end)?;
        let dt = cfg.dt();
        let n_ticks = (plan.t_end / dt).ceil() as usize + 1;
        let masses: Vec<f64> = model.bodies().iter().map(|b| b.inertial.mass).collect();
        let mut poses = model.new_poses();

        // COM height of the crouch: the cart-table's z_c.
        let feet0 = plan.state(0.0).feet;
        let held = (cfg.body.head_pan, cfg.body.head_tilt);
        let (q0, _) = posture(model, cfg, &mut poses, &feet0, Vector2::new(0.0, 0.0), held, None)
            .map_err(|source| GaitError::Ik { t: 0.0, source })?;
        let com0 = model.com(&q0);
        let zc = com0.z + cfg.body.pelvis_height;
        let gains = PreviewGains::new(dt, zc, cfg.preview.qe, cfg.preview.r, cfg.preview.horizon)?;
        let h = gains.horizon_ticks();
        let mut refs = [Vec::with_capacity(n_ticks + h + 1), Vec::with_capacity(n_ticks + h + 1)];
        for k in 0..n_ticks + h + 1 {
            let r = plan.zmp_ref((k.min(n_ticks - 1)) as f64 * dt);
            refs[0].push(r.x);
            refs[1].push(r.y);
        }
        let axes = [CartAxis::at_rest(refs[0][0]), CartAxis::at_rest(refs[1][0])];
        let blank = Raw {
            t: 0.0,
            state: plan.state(0.0),
            q: q0,
            com: Vector3::zeros(),
            com_ref: Vector2::zeros(),
            zmp_ref: Vector2::zeros(),
            zmp_cart: Vector2::zeros(),
            pelvis: Vector3::zeros(),
            links: vec![Vector3::zeros(); masses.len()],
        };
        let mut g = GaitGenerator {
            model: model.clone(),
            cfg: cfg.clone(),
            plan,
            dt,
            n_ticks,
            gains,
            refs,
            axes,
            hist: [blank.clone(), blank.clone(), blank],
            next: 0,
            poses,
            poly: Vec::with_capacity(8),
            masses,
            zc,
            initial: q0,
            check: None,
        };
        g.compute(0, 1)?;
        g.hist[0] = g.hist[1].clone();
        g.initial = g.hist[1].q;
        g.compute(1, 2)?;
        Ok(g)
    }

    /// Runs the whole walk on this (cloned) generator and checks every tick.
    fn dry_run(mut self) -> Result<WalkCheck, GaitError> {
        let limit = self.cfg.limits.max_joint_speed;
        let mut prev = self.initial;
        let mut peak = 0.0f64;
        let mut min_ref = f64::INFINITY;
        let mut min_zmp = f64::INFINITY;
        let (mut sq, mut n, mut sq_ss, mut n_ss) = (0.0, 0usize, 0.0, 0usize);
        while let Some(tick) = self.next_tick()? {
            self.model.check_limits(&tick.q).map_err(|source| GaitError::Ik { t: tick.t, source })?;
            for j in Joint::ALL {
                let speed = (tick.q[j] - prev[j]).abs() / self.dt;
                if speed > limit {
                    return Err(GaitError::TooFastForServos {
                        period: self.cfg.walk.period,
                        joint: j.name(),
                        speed,
                        limit,
                        t: tick.t,
                    });
                }
                peak = peak.max(speed);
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
            min_ref = min_ref.min(tick.zmp_ref_margin);
            min_zmp = min_zmp.min(tick.zmp_margin);
            sq += (tick.zmp - tick.zmp_ref).norm_squared();
            n += 1;
            if tick.support != Support::Double {
                sq_ss += (tick.zmp_cart - tick.zmp_ref).norm_squared();
                n_ss += 1;
            }
        }
        Ok(WalkCheck {
            ticks: n,
            duration: self.plan.t_end,
            max_joint_speed_ratio: peak / limit,
            min_zmp_ref_margin: min_ref,
            min_zmp_margin: min_zmp,
            zmp_rms: (sq / n.max(1) as f64).sqrt(),
            cart_zmp_rms_single_support: (sq_ss / n_ss.max(1) as f64).sqrt(),
        })
    }

    /// The dry run's figures.
    pub fn check(&self) -> Option<&WalkCheck> {
        self.check.as_ref()
    }

    pub fn config(&self) -> &GaitConfig {
        &self.cfg
    }

    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    pub fn plan(&self) -> &FootstepPlan {
        &self.plan
    }

    pub fn gains(&self) -> &PreviewGains {
        &self.gains
    }

    /// Control period [s].
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// Number of ticks in the walk.
    pub fn len_ticks(&self) -> usize {
        self.n_ticks
    }

    /// The cart-table COM height z_c [m].
    pub fn com_height(&self) -> f64 {
        self.zc
    }

    /// The crouch the walk starts from (tick 0's targets).
    pub fn initial_posture(&self) -> JointVector {
        self.initial
    }

    /// Support polygon at a tick's plan state (counter-clockwise).
    pub fn support_polygon(&self, tick: &GaitTick) -> Vec<Vector2<f64>> {
        tick_support_polygon(&self.plan, tick)
    }

    /// The crouch over the feet as they are at `tick` (both on the floor): where a stopped walk settles.
    pub fn settle_posture(&self, tick: &GaitTick) -> Result<JointVector, GaitError> {
        settle_posture(&self.model, &self.cfg, &self.plan, tick)
    }

    /// The next tick, or `None` after the last.
    pub fn next_tick(&mut self) -> Result<Option<GaitTick>, GaitError> {
        let k = self.next;
        if k >= self.n_ticks {
            return Ok(None);
        }
        if k > 0 {
            self.hist.rotate_left(1);
            if k + 1 < self.n_ticks {
                self.compute(k + 1, 2)?;
            } else {
                // Past the end the robot holds still: repeat the last tick.
                self.hist[2] = self.hist[1].clone();
            }
        }
        self.next += 1;
        Ok(Some(self.emit(k)))
    }

    fn emit(&mut self, k: usize) -> GaitTick {
        emit_tick(k, &self.hist, &self.masses, self.dt, &self.plan, &mut self.poly)
    }

    /// Fills `hist[slot]` with tick `k` (called once per tick, in order: it advances the preview controller).
    fn compute(&mut self, k: usize, slot: usize) -> Result<(), GaitError> {
        let t = k as f64 * self.dt;
        let state = self.plan.state(t);
        let (com_ref, zmp_ref, zmp_cart) = match self.cfg.walk.gait {
            GaitKind::Preview => {
                let zr = Vector2::new(self.refs[0][k], self.refs[1][k]);
                let c = Vector2::new(self.axes[0].x[0], self.axes[1].x[0]);
                let zc = Vector2::new(self.axes[0].zmp(&self.gains), self.axes[1].zmp(&self.gains));
                let h = self.gains.horizon_ticks();
                for (axis, refs) in self.axes.iter_mut().zip(&self.refs) {
                    axis.step(&self.gains, &refs[k..k + h + 1]);
                }
                (c, zr, zc)
            }
            GaitKind::Baseline => {
                let c = self.baseline_com(t, &state);
                (c, c, c)
            }
        };
        let prev_q = self.hist[(slot + 2) % 3].q;
        let head = self.cfg.body.head_at(t, self.plan.t_end);
        let raw = &mut self.hist[slot];
        (raw.t, raw.state, raw.com_ref, raw.zmp_ref, raw.zmp_cart) = (t, state, com_ref, zmp_ref, zmp_cart);
        raw.solve(&self.model, &self.cfg, &mut self.poses, head, &prev_q)
    }

    /// The paper's COM (§4.2): over the middle of the feet fore-aft, a sinusoidal sway toward the support foot, one
    /// hump a step from mid double support to mid double support; ZMP taken as its projection (Eq. 29).
    fn baseline_com(&self, t: f64, state: &PlanState) -> Vector2<f64> {
        let feet = [state.feet[0].xy(), state.feet[1].xy()];
        let mid = (self.plan.foot_center(feet[0]) + self.plan.foot_center(feet[1])) / 2.0;
        let w = &self.cfg.walk;
        let half_ds = w.double_support_ratio * w.period / 2.0;
        let mut y = 0.0;
        for s in &self.plan.steps {
            let (a, b) = (s.t_lift - half_ds, s.t_land + half_ds);
            if t >= a && t < b {
                let sign = if s.support() == Side::Left { 1.0 } else { -1.0 };
                y = sign * self.cfg.baseline.sway_amplitude * (std::f64::consts::PI * (t - a) / (b - a)).sin();
                break;
            }
        }
        let centre_y = (self.plan.start_feet[0].y + self.plan.start_feet[1].y) / 2.0;
        Vector2::new(mid.x, centre_y + y)
    }
}

/// Support polygon of a tick's plan state (counter-clockwise); the generator's and the online walker's.
pub(crate) fn tick_support_polygon(plan: &FootstepPlan, tick: &GaitTick) -> Vec<Vector2<f64>> {
    let mut out = Vec::new();
    let state = PlanState { support: tick.support, feet: tick.feet, step: tick.step, phase: tick.phase };
    plan.support_polygon(&state, &mut out);
    out
}

/// The crouch over the feet as they are at `tick`, a swinging foot put down where it is: where a stopped walk
/// settles (the generator's and the online walker's).
pub(crate) fn settle_posture(
    model: &RobotModel,
    cfg: &GaitConfig,
    plan: &FootstepPlan,
    tick: &GaitTick,
) -> Result<JointVector, GaitError> {
    let feet = [Vector3::new(tick.feet[0].x, tick.feet[0].y, 0.0), Vector3::new(tick.feet[1].x, tick.feet[1].y, 0.0)];
    let mid = (plan.foot_center(feet[0].xy()) + plan.foot_center(feet[1].xy())) / 2.0;
    let mut poses = model.new_poses();
    let head = (tick.q[Joint::HeadPan], tick.q[Joint::HeadTilt]);
    let (q, _) = posture(model, cfg, &mut poses, &feet, mid, head, Some(&tick.q))
        .map_err(|source| GaitError::Ik { t: tick.t, source })?;
    Ok(q)
}

/// Joint targets that put the whole-body COM over `com_xy` with the pelvis upright at the crouch height and the soles
/// flat on `feet`; arms swing against the legs. Returns the targets and the pelvis position. `poses` ends holding the
/// FK of the result.
pub(crate) fn posture(
    model: &RobotModel,
    cfg: &GaitConfig,
    poses: &mut LinkPoses,
    feet: &[Vector3<f64>; 2],
    com_xy: Vector2<f64>,
    head: (f64, f64),
    guess: Option<&JointVector>,
) -> Result<(JointVector, Vector3<f64>), KinematicsError> {
    let b = &cfg.body;
    let mut q = guess.copied().unwrap_or(JointVector::ZERO);
    let swing = b.arm_swing * (feet[0].x - feet[1].x);
    q[Joint::LShoulderPitch] = swing;
    q[Joint::RShoulderPitch] = -swing;
    q[Joint::LShoulderRoll] = b.shoulder_roll;
    q[Joint::RShoulderRoll] = -b.shoulder_roll;
    q[Joint::LElbow] = b.elbow;
    q[Joint::RElbow] = b.elbow;
    q[Joint::HeadPan] = head.0;
    q[Joint::HeadTilt] = head.1;
    // Start from the previous COM offset; each pass moves the pelvis by the COM error.
    model.fk_into(&q, poses);
    let mut offset = model.com_from_poses(poses).xy();
    if guess.is_none() {
        offset = Vector2::zeros();
    }
    let mut pelvis = Vector3::new(com_xy.x - offset.x, com_xy.y - offset.y, b.pelvis_height);
    for _ in 0..COM_ITERATIONS {
        for side in Side::BOTH {
            let f = feet[side_index(side)];
            q.set_leg(side, model.leg_ik_flat(side, &(f - pelvis))?);
        }
        model.fk_into(&q, poses);
        let com = model.com_from_poses(poses).xy() + pelvis.xy();
        let err = com_xy - com;
        pelvis.x += err.x;
        pelvis.y += err.y;
    }
    for side in Side::BOTH {
        let f = feet[side_index(side)];
        q.set_leg(side, model.leg_ik_flat(side, &(f - pelvis))?);
    }
    model.fk_into(&q, poses);
    Ok((q, pelvis))
}

/// A step longer than the legs reach at this pelvis height is refused before planning.
fn check_reach(model: &RobotModel, cfg: &GaitConfig) -> Result<(), GaitError> {
    let max = max_feet_apart(model, cfg)?;
    if cfg.walk.step_length.abs() > max {
        return Err(GaitError::StepTooLong {
            step_length: cfg.walk.step_length,
            max,
            pelvis_height: cfg.body.pelvis_height,
        });
    }
    Ok(())
}

/// Unequal step lengths make the feet drift apart fore-aft step by step; every double support of the plan must stay
/// within the legs' reach. The error names the key of the longer foot's length.
fn check_feet_apart(model: &RobotModel, cfg: &GaitConfig, plan: &FootstepPlan) -> Result<(), GaitError> {
    let max = max_feet_apart(model, cfg)?;
    let mut feet = plan.start_feet;
    for (k, s) in plan.steps.iter().enumerate() {
        feet[side_index(s.swing)] = s.to;
        let apart = (feet[0].x - feet[1].x).abs();
        if apart > max + 1e-12 {
            let [left, right] = cfg.walk.step_lengths();
            let (key, value) = if left.abs() >= right.abs() {
                ("walk.step_length_left", left)
            } else {
                ("walk.step_length_right", right)
            };
            return Err(GaitError::Invalid {
                key,
                value,
                reason: format!(
                    "with step lengths {left} m (left) and {right} m (right) the feet are {apart:.3} m apart fore-aft after step {}, beyond the legs' reach of {max:.3} m at pelvis height {} m; use fewer steps or closer lengths",
                    k + 1,
                    cfg.body.pelvis_height
                ),
            });
        }
    }
    Ok(())
}

/// The head's sweep must stay inside the head pan joint's limits and under the servo speed limit.
fn check_head(model: &RobotModel, cfg: &GaitConfig, duration: f64) -> Result<(), GaitError> {
    let b = &cfg.body;
    for (joint, key, centre, amp) in [
        (Joint::HeadPan, "body.head_pan_amplitude", b.head_pan, b.head_pan_amplitude),
        (Joint::HeadTilt, "body.head_tilt", b.head_tilt, 0.0),
    ] {
        let info = model.joint(joint);
        if centre - amp < info.lower || centre + amp > info.upper {
            return Err(GaitError::Invalid {
                key,
                value: if amp != 0.0 { amp } else { centre },
                reason: format!(
                    "the head would reach {:.3}..{:.3} rad, outside the {} limits {:.3}..{:.3} rad",
                    centre - amp,
                    centre + amp,
                    joint.name(),
                    info.lower,
                    info.upper
                ),
            });
        }
    }
    let speed = b.head_pan_peak_speed(duration);
    let limit = cfg.limits.max_joint_speed;
    if speed > limit {
        return Err(GaitError::Invalid {
            key: "body.head_pan_period",
            value: b.head_pan_period,
            reason: format!(
                "a sweep of ±{} rad this fast turns the head at up to {speed:.2} rad/s, over the {limit} rad/s servo limit (limits.max_joint_speed)",
                b.head_pan_amplitude
            ),
        });
    }
    Ok(())
}

/// How far apart fore-aft the feet may be in double support at this pelvis height [m].
pub(crate) fn max_feet_apart(model: &RobotModel, cfg: &GaitConfig) -> Result<f64, GaitError> {
    let (_, reach) = model.leg_reach(Side::Left).map_err(|source| GaitError::Ik { t: 0.0, source })?;
    let hip = model.t_base_hip(Side::Left).translation.vector;
    let straight = model.leg_fk(Side::Left, &[0.0; 5]).translation.vector;
    // Sole below the ankle, measured on the straight leg.
    let sole_drop = (hip.z - straight.z) - reach;
    let vertical = cfg.body.pelvis_height + hip.z - sole_drop;
    let lateral = cfg.walk.step_width / 2.0 - hip.y;
    let spare = reach * reach * 0.98 * 0.98 - vertical * vertical - lateral * lateral;
    if vertical <= 0.0 || spare <= 0.0 {
        return Err(GaitError::Invalid {
            key: "body.pelvis_height",
            value: cfg.body.pelvis_height,
            reason: format!("the legs reach at most {:.3} m below the pelvis", reach + sole_drop - hip.z),
        });
    }
    // In double support the feet are a step apart and the pelvis between them; keep 10 % for the COM's lead.
    Ok(2.0 * spare.sqrt() * 0.9)
}

/// The tick `hist[1]` as emitted, with its multibody ZMP from the link accelerations of `hist[0..3]` and its margins
/// inside the support polygon of `plan` (`poly` is scratch space).
pub(crate) fn emit_tick(
    k: usize,
    hist: &[Raw; 3],
    masses: &[f64],
    dt: f64,
    plan: &FootstepPlan,
    poly: &mut Vec<Vector2<f64>>,
) -> GaitTick {
    let dt2 = dt * dt;
    let (prev, cur, next) = (&hist[0], &hist[1], &hist[2]);
    // Multibody ZMP of point masses: Σm((z̈+g)x − z·ẍ) / Σm(z̈+g).
    let (mut nx, mut ny, mut den) = (0.0, 0.0, 0.0);
    for (i, m) in masses.iter().enumerate() {
        let p = cur.links[i];
        let a = (next.links[i] - 2.0 * p + prev.links[i]) / dt2;
        let w = m * (a.z + GRAVITY);
        nx += w * p.x - m * p.z * a.x;
        ny += w * p.y - m * p.z * a.y;
        den += w;
    }
    let zmp = Vector2::new(nx / den, ny / den);
    plan.support_polygon(&cur.state, poly);
    GaitTick {
        index: k,
        t: cur.t,
        q: cur.q,
        com: cur.com,
        com_ref: cur.com_ref,
        zmp_ref: cur.zmp_ref,
        zmp_cart: cur.zmp_cart,
        zmp,
        zmp_margin: polygon_margin(poly, &zmp),
        zmp_ref_margin: polygon_margin(poly, &cur.zmp_ref),
        support: cur.state.support,
        phase: cur.state.phase,
        step: cur.state.step,
        feet: cur.state.feet,
        pelvis: cur.pelvis,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_walk_passes_its_own_checks() {
        let m = kinematics::default_model().unwrap();
        for kind in [GaitKind::Preview, GaitKind::Baseline] {
            let mut cfg = GaitConfig::default();
            cfg.walk.gait = kind;
            let g = GaitGenerator::new(&m, &cfg).unwrap();
            let c = g.check().unwrap();
            eprintln!("{kind:?}: zc {:.4} {c:?}", g.com_height());
            if kind == GaitKind::Preview {
                assert!(c.cart_zmp_rms_single_support <= 0.005);
                assert!(c.min_zmp_margin >= 0.01);
            }
            assert!(c.max_joint_speed_ratio <= 1.0);
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(24))]
        /// Any parameters either give a typed refusal or a walk whose every tick was checked: nothing in between.
        #[test]
        fn parameters_are_refused_or_the_walk_is_within_limits(
            len in -0.12f64..0.2,
            period in 0.1f64..1.0,
            ds in 0.05f64..0.6,
            height in 0.0f64..0.06,
        ) {
            let m = kinematics::default_model().unwrap();
            let mut cfg = GaitConfig::default();
            cfg.walk.steps = 3;
            cfg.walk.step_length = len;
            cfg.walk.period = period;
            cfg.walk.double_support_ratio = ds;
            cfg.walk.step_height = height;
            match GaitGenerator::new(&m, &cfg) {
                Ok(g) => {
                    let c = g.check().unwrap();
                    proptest::prop_assert!(c.max_joint_speed_ratio <= 1.0);
                    proptest::prop_assert!(c.min_zmp_ref_margin >= 0.0);
                }
                Err(
                    GaitError::StepTooLong { .. }
                    | GaitError::TooFastForServos { .. }
                    | GaitError::ZmpOutsideFeet { .. }
                    | GaitError::Ik { .. },
                ) => {}
                Err(e) => proptest::prop_assert!(false, "unexpected error {e}"),
            }
        }
    }
}
