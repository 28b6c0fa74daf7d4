//! `humanoid walk`: the gait against the servos — the simulated robot (`--sim`) or the real one (`--port`).
//!
//! Order of events: every parameter and the whole walk are checked (the gait crate dry-runs it) before the bus is
//! opened, so an invalid walk moves nothing; then a slow move into the gait's crouch, the walk at the control rate
//! with one SYNC_WRITE of goals and one SYNC_READ of state per tick, and a slow settle back into the crouch. Ctrl-C
//! stops at the next double support and settles there. Torque stays on at the end: the robot holds its crouch.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::ValueEnum;
use gait::{GaitConfig, GaitGenerator, GaitKind, GaitTick, Support, SwingProfile};
use kinematics::{Joint, JointVector, RobotModel};
use servo_ctl::{Goal, ServoBus, ServoOps, StateFields};

use hil_sim::SimBusConfig;
use hil_sim::physics::{self, PhysicsConfig, PhysicsRobot, PhysicsTransport, SharedRobot};
use servo_ctl::Bus;

use crate::cmd::servo::{Connection, OpenBus, open_bus};

/// The bus a walk runs on: the one the connection flags name, or the physics robot's.
enum HeldBus {
    Open(OpenBus),
    Physics(Box<Bus<PhysicsTransport>>),
}

impl HeldBus {
    fn bus_mut(&mut self) -> &mut dyn ServoBus {
        match self {
            HeldBus::Open(o) => o.bus.as_mut(),
            HeldBus::Physics(b) => b.as_mut(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum GaitArg {
    /// ZMP preview control (Kajita 2003).
    Preview,
    /// The humanoid paper's gait: ZMP ≈ COM projection, sinusoidal sway.
    Baseline,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum SwingArg {
    Quintic,
    Sinusoid,
}

#[derive(Debug, clap::Args)]
pub struct WalkArgs {
    #[command(flatten)]
    pub conn: Connection,
    /// Gait parameters (default: the shipped config/gait.toml); the flags below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Robot model (default: the shipped config/robot.toml).
    #[arg(long)]
    pub robot: Option<PathBuf>,
    /// Number of footsteps (the last closes the feet).
    #[arg(long)]
    pub steps: Option<u32>,
    /// Foothold to foothold along x [m] (negative walks backward).
    #[arg(long, allow_hyphen_values = true)]
    pub step_length: Option<f64>,
    /// Between the feet centres [m].
    #[arg(long)]
    pub step_width: Option<f64>,
    /// Swing-foot apex [m].
    #[arg(long)]
    pub step_height: Option<f64>,
    /// One step [s].
    #[arg(long)]
    pub period: Option<f64>,
    /// Share of the period in double support.
    #[arg(long)]
    pub double_support: Option<f64>,
    #[arg(long, value_enum)]
    pub gait: Option<GaitArg>,
    #[arg(long, value_enum)]
    pub swing: Option<SwingArg>,
    /// Control rate [Hz].
    #[arg(long)]
    pub rate: Option<f64>,
    /// Curves (unequal step lengths) and the head: boxed, to keep the CLI's command enum small.
    #[command(flatten)]
    pub shape: Box<ShapeArgs>,
    /// Time for the slow moves into and out of the crouch [s] (at least long enough for 0.5 rad/s).
    #[arg(long, default_value_t = 2.0)]
    pub crouch_time: f64,
    /// Print one JSON summary at the end.
    #[arg(long)]
    pub json: bool,
    /// Record the run as MCAP (ROS 2 profile, CDR). `--log` is taken by the global log filter, hence the name.
    #[arg(long, value_name = "run.mcap")]
    pub mcap: Option<PathBuf>,
    /// Draw the ZMP against the support polygons and the COM, from above and over time, as a PNG.
    #[arg(long, value_name = "walk.png")]
    pub plot: Option<PathBuf>,
    /// Physics in the loop (with --sim): the servos drive a rigid-body robot (rapier3d) that can fall.
    #[command(flatten)]
    pub physics: Box<PhysicsArgs>,
}

/// `humanoid walk --sim --physics` flags.
#[derive(Debug, clap::Args)]
pub struct PhysicsArgs {
    /// Run the gait against the simulated robot's physics: the servos move rigid links on a floor, in simulated
    /// time (as fast as the CPU allows), and the summary says whether it walked or fell.
    #[arg(long, requires = "sim")]
    pub physics: bool,
    /// Physics parameters (default: the shipped config/physics.toml).
    #[arg(long, requires = "physics")]
    pub physics_config: Option<PathBuf>,
    /// IMU gyro feedback to the ankles and hips (gains: the gait config's `[balance]`, or the flags below).
    #[arg(long, value_enum, default_value_t = OnOff::On, requires = "physics")]
    pub balance: OnOff,
    /// Ankle-pitch correction per pitch rate [rad per rad/s] (default: `balance.ankle_pitch`).
    #[arg(long, allow_hyphen_values = true, requires = "physics")]
    pub balance_ankle_pitch: Option<f64>,
    /// Ankle-roll correction per roll rate [rad per rad/s] (default: `balance.ankle_roll`).
    #[arg(long, allow_hyphen_values = true, requires = "physics")]
    pub balance_ankle_roll: Option<f64>,
    /// Hip-pitch correction per pitch rate [rad per rad/s] (default: `balance.hip_pitch`).
    #[arg(long, allow_hyphen_values = true, requires = "physics")]
    pub balance_hip_pitch: Option<f64>,
    /// Hip-roll correction per roll rate [rad per rad/s] (default: `balance.hip_roll`).
    #[arg(long, allow_hyphen_values = true, requires = "physics")]
    pub balance_hip_roll: Option<f64>,
    /// Servo lag feed-forward [s]: the gait's targets are sent `lead × their rate` ahead (default:
    /// `balance.servo_lead_s` of the gait config; 0 = off). Applies to every walk, not only the physics one.
    #[arg(long)]
    pub servo_lead: Option<f64>,
    /// A push on the torso during the walk: `IMPULSE@T` (lateral, +y = to the left, in N·s, delivered over 0.1 s,
    /// T seconds after the walk starts), e.g. `0.5@3`.
    #[arg(long, value_name = "N·s@s", allow_hyphen_values = true, requires = "physics")]
    pub push: Option<String>,
    /// Add the timing figures (`wall_s`, `real_time_factor`) — they are always in the physics summary; this flag
    /// only says the run is a benchmark (no MCAP or plot is written even if asked).
    #[arg(long, requires = "physics")]
    pub bench: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OnOff {
    On,
    Off,
}

/// How long a `--push` lasts [s].
const PUSH_DURATION_S: f64 = 0.1;

/// `humanoid walk` flags for curves and the head.
#[derive(Debug, clap::Args)]
pub struct ShapeArgs {
    /// Left foot's own step length [m]: unequal lengths curve the walk (no hip yaw; the feet stay parallel).
    #[arg(long, allow_hyphen_values = true)]
    pub step_length_left: Option<f64>,
    /// Right foot's own step length [m].
    #[arg(long, allow_hyphen_values = true)]
    pub step_length_right: Option<f64>,
    /// Head pan held during the walk [rad].
    #[arg(long, allow_hyphen_values = true)]
    pub head_pan: Option<f64>,
    /// Head tilt held during the walk [rad] (> 0 looks down).
    #[arg(long, allow_hyphen_values = true)]
    pub head_tilt: Option<f64>,
    /// Sweep the head pan by this much about --head-pan [rad]; 0 holds it.
    #[arg(long)]
    pub head_pan_amplitude: Option<f64>,
    /// Period of the head pan sweep [s].
    #[arg(long)]
    pub head_pan_period: Option<f64>,
}

/// Time for the control loop: the wall clock on the robot and in the (real-time) simulator.
trait Clock {
    fn now(&self) -> Duration;
    fn sleep_until(&self, t: Duration);
}

struct WallClock(Instant);

impl Clock for WallClock {
    fn now(&self) -> Duration {
        self.0.elapsed()
    }
    fn sleep_until(&self, t: Duration) {
        let now = self.now();
        if t > now {
            std::thread::sleep(t - now);
        }
    }
}

/// The physics robot's simulated time: sleeping steps the physics.
struct SimClock(SharedRobot);

impl Clock for SimClock {
    fn now(&self) -> Duration {
        Duration::from_nanos(physics::lock(&self.0).time_ns())
    }
    fn sleep_until(&self, t: Duration) {
        physics::lock(&self.0).advance_to(t.as_nanos() as u64);
    }
}

/// What the physics run adds to each tick: the truth, and the IMU's samples since the last tick.
struct Truth {
    t_world_base: nalgebra::Isometry3<f64>,
    v_world: nalgebra::Vector3<f64>,
    w_world: nalgebra::Vector3<f64>,
}

/// The physics side of a walk: the robot, feedback, the push, and what was recorded.
struct PhysicsRun {
    robot: SharedRobot,
    balance: Option<gait::Balance>,
    push: Option<(f64, f64)>,
    push_done: bool,
    walk_t0: Option<f64>,
    imu_log: Vec<msgs::ImuSample>,
    peak_tilt: f64,
    fell_at: Option<f64>,
    max_load: f64,
    max_temp: f64,
}

/// What one tick recorded (kept in memory; the MCAP file is written after the run, outside the loop).
struct Record {
    t: f64,
    target: JointVector,
    measured: Option<JointVector>,
    gait: Option<GaitTick>,
    truth: Option<Truth>,
}

#[derive(Debug, Default, serde::Serialize)]
struct Summary {
    gait: &'static str,
    steps: usize,
    duration_s: f64,
    walk_s: f64,
    ticks: usize,
    control_rate_hz: f64,
    zmp_rms_mm: f64,
    min_zmp_margin_mm: f64,
    cart_zmp_rms_single_support_mm: f64,
    max_joint_speed_ratio: f64,
    tracking_rms_rad: f64,
    tracking_max_rad: f64,
    ticks_late: usize,
    read_errors: usize,
    stopped_early: bool,
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    physics: Option<PhysicsSummary>,
}

/// What `--physics` adds to the summary.
#[derive(Debug, Default, serde::Serialize)]
struct PhysicsSummary {
    /// Pelvis travel over the floor from the first to the last walk tick [m].
    distance_m: f64,
    speed_mps: f64,
    /// Pelvis yaw change over the walk [deg].
    heading_drift_deg: f64,
    /// Largest torso tilt from upright [deg], over the whole run.
    peak_tilt_deg: f64,
    fell: bool,
    /// Simulated time of the fall [s after the start], when it fell.
    fell_at_s: Option<f64>,
    /// Largest |present load| of any servo, as a fraction of its rated stall torque.
    max_servo_load: f64,
    max_servo_temp_c: f64,
    balance: bool,
    pushed: bool,
    /// Wall-clock time of the whole run and simulated seconds per wall second.
    wall_s: f64,
    real_time_factor: f64,
    physics_dt_s: f64,
}

fn gait_config(a: &WalkArgs) -> Result<GaitConfig> {
    let mut c = match &a.config {
        Some(p) => GaitConfig::load(p)?,
        None => GaitConfig::default(),
    };
    let w = &mut c.walk;
    if let Some(v) = a.steps {
        w.steps = v;
    }
    if let Some(v) = a.step_length {
        w.step_length = v;
    }
    let shape = &a.shape;
    if shape.step_length_left.is_some() {
        w.step_length_left = shape.step_length_left;
    }
    if shape.step_length_right.is_some() {
        w.step_length_right = shape.step_length_right;
    }
    if let Some(v) = a.step_width {
        w.step_width = v;
    }
    if let Some(v) = a.step_height {
        w.step_height = v;
    }
    if let Some(v) = a.period {
        w.period = v;
    }
    if let Some(v) = a.double_support {
        w.double_support_ratio = v;
    }
    if let Some(g) = a.gait {
        w.gait = match g {
            GaitArg::Preview => GaitKind::Preview,
            GaitArg::Baseline => GaitKind::Baseline,
        };
    }
    if let Some(s) = a.swing {
        w.swing_profile = match s {
            SwingArg::Quintic => SwingProfile::Quintic,
            SwingArg::Sinusoid => SwingProfile::Sinusoid,
        };
    }
    if let Some(r) = a.rate {
        c.preview.control_rate_hz = r;
    }
    if let Some(v) = a.physics.servo_lead {
        c.balance.servo_lead_s = v;
    }
    let b = &mut c.body;
    for (flag, field) in [
        (shape.head_pan, &mut b.head_pan),
        (shape.head_tilt, &mut b.head_tilt),
        (shape.head_pan_amplitude, &mut b.head_pan_amplitude),
        (shape.head_pan_period, &mut b.head_pan_period),
    ] {
        if let Some(v) = flag {
            *field = v;
        }
    }
    c.validate()?;
    Ok(c)
}

/// The servo ids in canonical joint order.
fn servo_ids(model: &RobotModel) -> Vec<u8> {
    Joint::ALL.iter().map(|j| model.joint(*j).servo_id).collect()
}

struct Loop<'a> {
    bus: &'a mut dyn ServoBus,
    model: &'a RobotModel,
    ids: Vec<u8>,
    clock: Box<dyn Clock>,
    dt: f64,
    physics: Option<PhysicsRun>,
    /// Servo lag feed-forward on the gait's targets (`balance.servo_lead_s` > 0).
    lead: Option<gait::ServoLead>,
    /// Deadline of the next tick.
    next: Duration,
    ticks_late: usize,
    read_errors: usize,
    last_target: Option<JointVector>,
    peak_speed: f64,
    records: Vec<Record>,
}

impl Loop<'_> {
    /// Reads every joint; one that does not answer fails the read.
    fn read_all(&mut self) -> Result<JointVector> {
        let states = self.bus.sync_read_state(&self.ids, StateFields::Motion).context("reading the servos")?;
        let mut q = JointVector::ZERO;
        for (j, (id, r)) in Joint::ALL.iter().zip(states) {
            let s = r.with_context(|| format!("servo {id} ({})", j.name()))?;
            let steps = u16::try_from(s.position).with_context(|| format!("servo {id}: position {}", s.position))?;
            q[*j] = self.model.steps_to_angle(*j, steps)?;
        }
        Ok(q)
    }

    /// One tick: wait for its slot, SYNC_WRITE the targets, SYNC_READ the state.
    fn tick(&mut self, target: &JointVector, gait: Option<GaitTick>) -> Result<()> {
        self.clock.sleep_until(self.next);
        let t = self.clock.now().as_secs_f64();
        let mut corrected = match (&mut self.lead, &gait) {
            (Some(l), Some(_)) => self.model.clamp_to_limits(&l.apply(target, self.dt)),
            _ => *target,
        };
        let mut truth = None;
        if let Some(ph) = &mut self.physics {
            let mut r = physics::lock(&ph.robot);
            let imu = r.take_imu();
            if let (Some(b), Some(g)) = (&mut ph.balance, &gait)
                && !imu.is_empty()
            {
                let q = b.apply(&corrected, imu.iter().map(|s| s.angular_velocity), self.dt, g.support);
                corrected = self.model.clamp_to_limits(&q);
            }
            ph.imu_log.extend(imu);
            if gait.is_some() && ph.walk_t0.is_none() {
                ph.walk_t0 = Some(t);
            }
            if let (Some((impulse, at)), Some(t0)) = (ph.push, ph.walk_t0)
                && !ph.push_done
                && t - t0 >= at
            {
                r.push(&nalgebra::Vector3::new(0.0, impulse / PUSH_DURATION_S, 0.0), PUSH_DURATION_S);
                ph.push_done = true;
            }
            let (v, w) = r.base_velocity();
            let (tilt, fallen) = (r.tilt(), r.fallen());
            ph.peak_tilt = ph.peak_tilt.max(tilt);
            if fallen && ph.fell_at.is_none() {
                ph.fell_at = Some(t);
            }
            let (load, temp) = r.servo_extremes();
            ph.max_load = ph.max_load.max(load);
            ph.max_temp = ph.max_temp.max(temp);
            truth = Some(Truth { t_world_base: r.t_world_base(), v_world: v, w_world: w });
        }
        let target = &corrected;
        let steps = self.model.angles_to_steps(target).context("targets to servo steps")?;
        let goals: Vec<Goal> = self.ids.iter().zip(steps).map(|(&id, s)| Goal::position(id, s as i32)).collect();
        self.bus.sync_write_goals(&goals).context("writing goals")?;
        let states = self.bus.sync_read_state(&self.ids, StateFields::Motion).context("reading the servos")?;
        let mut measured = JointVector::ZERO;
        let mut complete = true;
        for (j, (_, r)) in Joint::ALL.iter().zip(states) {
            match r.ok().and_then(|s| u16::try_from(s.position).ok()).map(|p| self.model.steps_to_angle(*j, p)) {
                Some(Ok(q)) => measured[*j] = q,
                _ => {
                    complete = false;
                    self.read_errors += 1;
                }
            }
        }
        if let Some(prev) = self.last_target {
            for j in Joint::ALL {
                self.peak_speed = self.peak_speed.max((target[j] - prev[j]).abs() / self.dt);
            }
        }
        self.last_target = Some(*target);
        self.records.push(Record { t, target: *target, measured: complete.then_some(measured), gait, truth });
        let step = Duration::from_secs_f64(self.dt);
        self.next += step;
        let now = self.clock.now();
        if now > self.next {
            // Missed: count it and start the next tick now rather than bursting to catch up.
            self.ticks_late += 1;
            self.next = now;
        }
        Ok(())
    }

    /// A smooth (smoothstep) move from `from` to `to`, slow enough for `max_speed`, and at least `min_time`.
    fn ramp(&mut self, from: &JointVector, to: &JointVector, min_time: f64, max_speed: f64) -> Result<()> {
        let dist = Joint::ALL.iter().map(|j| (to[*j] - from[*j]).abs()).fold(0.0, f64::max);
        // Smoothstep peaks at 1.5× the mean speed.
        let time = min_time.max(1.5 * dist / max_speed);
        let n = (time / self.dt).ceil().max(1.0) as usize;
        for k in 1..=n {
            let s = k as f64 / n as f64;
            let q = from.lerp(to, s * s * (3.0 - 2.0 * s));
            self.tick(&q, None)?;
        }
        Ok(())
    }
}

pub fn run(args: &WalkArgs) -> Result<()> {
    // Everything is checked before the bus opens: a refused walk never moves a servo.
    let model = match &args.robot {
        Some(p) => RobotModel::load(p)?,
        None => kinematics::default_model()?,
    };
    let cfg = gait_config(args)?;
    if !(args.crouch_time.is_finite() && (0.5..=30.0).contains(&args.crouch_time)) {
        bail!("--crouch-time {} is outside 0.5..=30 s", args.crouch_time);
    }
    let mut walker = GaitGenerator::new(&model, &cfg).context("the walk was refused before any motion")?;
    let check = walker.check().copied();
    let initial = walker.initial_posture();

    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        // A second handler cannot be installed in one process; the walk then only stops at its end.
        if let Err(e) = ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst)) {
            tracing::warn!("Ctrl-C handler: {e}");
        }
    }

    let mut conn = args.conn.clone();
    if conn.sim && conn.return_delay_us.is_none() {
        // The factory 500 µs return delay makes one 18-servo cycle ≈12 ms, over a 10 ms tick: a walking robot is
        // configured with 0, and so is its twin.
        conn.return_delay_us = Some(0);
    }
    let wall0 = Instant::now();
    let (mut open, physics) = if args.physics.physics {
        let run = physics_run(args, &model, &initial, &cfg.balance)?;
        let bus = Bus::new(PhysicsTransport::new(run.robot.clone()), PhysicsTransport::bus_config());
        (HeldBus::Physics(Box::new(bus)), Some(run))
    } else {
        (HeldBus::Open(open_bus(&conn)?), None)
    };
    let clock: Box<dyn Clock> = match &physics {
        Some(run) => Box::new(SimClock(run.robot.clone())),
        None => Box::new(WallClock(Instant::now())),
    };
    let mut lp = Loop {
        bus: open.bus_mut(),
        model: &model,
        ids: servo_ids(&model),
        clock,
        physics,
        lead: (cfg.balance.servo_lead_s > 0.0).then(|| gait::ServoLead::new(cfg.balance.servo_lead_s)),
        dt: walker.dt(),
        next: Duration::ZERO,
        ticks_late: 0,
        read_errors: 0,
        last_target: None,
        peak_speed: 0.0,
        records: Vec::with_capacity(walker.len_ticks() + 1000),
    };
    let start = lp.read_all().context("before moving, every servo must answer")?;
    // A joint read a step past its limit is commanded from the limit (goals outside the limits are refused).
    let start = model.clamp_to_limits(&start);
    let slow = 0.5; // rad/s into and out of the crouch
    lp.ramp(&start, &initial, args.crouch_time, slow)?;

    let walk_from = lp.records.len();
    let t_walk = lp.clock.now();
    let mut stopped_early = false;
    let mut last: Option<GaitTick> = None;
    while let Some(tick) = walker.next_tick()? {
        let q = tick.q;
        let ds = tick.support == Support::Double;
        last = Some(tick.clone());
        lp.tick(&q, Some(tick))?;
        if ds && stop.load(Ordering::SeqCst) {
            stopped_early = true;
            break;
        }
        if lp.physics.as_ref().is_some_and(|p| p.fell_at.is_some()) {
            // Fallen: the walk is over; a second of lying there shows where it ended.
            stopped_early = true;
            break;
        }
    }
    let walk_s = (lp.clock.now() - t_walk).as_secs_f64();
    let walk_to = lp.records.len();
    if let Some(last) = &last {
        let settle = walker.settle_posture(last)?;
        lp.ramp(&last.q, &settle, if stopped_early { 1.0 } else { 0.5 }, slow)?;
    }

    let mut summary = summarize(&lp, walk_from..walk_to, &cfg, check.as_ref(), walk_s, stopped_early, walker.plan());
    let imu_log = lp.physics.as_mut().map(|p| std::mem::take(&mut p.imu_log)).unwrap_or_default();
    if let Some(ph) = &lp.physics {
        summary.physics =
            Some(physics_summary(ph, &lp.records[walk_from..walk_to], walk_s, wall0.elapsed().as_secs_f64()));
    }
    let records = std::mem::take(&mut lp.records);
    drop(lp);
    drop(open);
    let bench = args.physics.bench;
    if let Some(path) = args.mcap.as_ref().filter(|_| !bench) {
        write_mcap(path, &model, &records, &imu_log).with_context(|| format!("writing {}", path.display()))?;
        eprintln!("log: {}", path.display());
    }
    if let Some(path) = args.plot.as_ref().filter(|_| !bench) {
        write_plot(path, &walker, &records).with_context(|| format!("drawing {}", path.display()))?;
        eprintln!("plot: {}", path.display());
    }
    if let Some(p) = &summary.physics
        && p.fell
    {
        eprintln!("the robot FELL at t = {:.2} s (peak tilt {:.1}°)", p.fell_at_s.unwrap_or(0.0), p.peak_tilt_deg);
    }
    if args.json {
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        println!("{}", serde_json::to_string_pretty(&summary)?);
    }
    Ok(())
}

/// Parses `--push IMPULSE@T`.
fn parse_push(s: &str) -> Result<(f64, f64)> {
    let (a, b) = s.split_once('@').with_context(|| format!("--push {s}: expected IMPULSE@T, e.g. 0.5@3"))?;
    let impulse: f64 = a.trim().parse().with_context(|| format!("--push {s}: impulse `{a}` is not a number"))?;
    let at: f64 = b.trim().parse().with_context(|| format!("--push {s}: time `{b}` is not a number"))?;
    if !(impulse.is_finite() && impulse.abs() <= 20.0) {
        bail!("--push {s}: impulse {impulse} N·s is outside ±20");
    }
    if !(at.is_finite() && at >= 0.0) {
        bail!("--push {s}: time {at} s must be >= 0");
    }
    Ok((impulse, at))
}

/// The physics robot for `--physics`, standing in the walk's crouch (so the walk starts from rest on the floor).
fn physics_run(
    args: &WalkArgs,
    model: &RobotModel,
    initial: &JointVector,
    balance: &gait::BalanceConfig,
) -> Result<PhysicsRun> {
    let pa = &args.physics;
    let cfg = match &pa.physics_config {
        Some(p) => PhysicsConfig::load(p)?,
        None => {
            let shipped = workspace_config("physics.toml");
            if shipped.exists() { PhysicsConfig::load(&shipped)? } else { PhysicsConfig::default() }
        }
    };
    let sensors = workspace_config("sensors.toml");
    let imu = if sensors.exists() {
        hil_sim::sensors::SensorsConfig::load(&sensors)?.imu
    } else {
        hil_sim::sensors::config::ImuConfig::default()
    };
    let mut bcfg = balance.clone();
    for (flag, gain) in [
        (pa.balance_ankle_pitch, &mut bcfg.ankle_pitch),
        (pa.balance_ankle_roll, &mut bcfg.ankle_roll),
        (pa.balance_hip_pitch, &mut bcfg.hip_pitch),
        (pa.balance_hip_roll, &mut bcfg.hip_roll),
    ] {
        if let Some(g) = flag {
            *gain = g;
        }
    }
    bcfg.validate().context("--balance-* gains")?;
    let push = pa.push.as_deref().map(parse_push).transpose()?;
    let bus_cfg = SimBusConfig { servos: 18, baud: args.conn.baud, return_delay_us: Some(0), pacing: true };
    let robot = PhysicsRobot::new(model, &cfg, &bus_cfg, &imu, initial)?.shared();
    Ok(PhysicsRun {
        robot,
        balance: (pa.balance == OnOff::On && bcfg.has_feedback()).then(|| gait::Balance::new(&bcfg)),
        push,
        push_done: false,
        walk_t0: None,
        imu_log: Vec::new(),
        peak_tilt: 0.0,
        fell_at: None,
        max_load: 0.0,
        max_temp: f64::NEG_INFINITY,
    })
}

/// A shipped config file: `config/NAME` of the workspace this binary was built in.
fn workspace_config(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join("config").join(name)
}

fn physics_summary(ph: &PhysicsRun, walk: &[Record], walk_s: f64, wall_s: f64) -> PhysicsSummary {
    let truths: Vec<&Truth> = walk.iter().filter_map(|r| r.truth.as_ref()).collect();
    let (distance, heading) = match (truths.first(), truths.last()) {
        (Some(a), Some(b)) => {
            let d = b.t_world_base.translation.vector - a.t_world_base.translation.vector;
            let yaw = |t: &Truth| {
                let x = t.t_world_base.rotation * nalgebra::Vector3::x();
                x.y.atan2(x.x)
            };
            let dyaw =
                (yaw(b) - yaw(a) + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
            (d.xy().norm(), dyaw.to_degrees())
        }
        _ => (0.0, 0.0),
    };
    let r = physics::lock(&ph.robot);
    let sim_s = r.time();
    PhysicsSummary {
        distance_m: distance,
        speed_mps: if walk_s > 0.0 { distance / walk_s } else { 0.0 },
        heading_drift_deg: heading,
        peak_tilt_deg: ph.peak_tilt.to_degrees(),
        fell: ph.fell_at.is_some() || r.fallen(),
        fell_at_s: ph.fell_at,
        max_servo_load: ph.max_load,
        max_servo_temp_c: ph.max_temp,
        balance: ph.balance.is_some(),
        pushed: ph.push_done,
        wall_s,
        real_time_factor: if wall_s > 0.0 { sim_s / wall_s } else { 0.0 },
        physics_dt_s: r.dt(),
    }
}

fn summarize(
    lp: &Loop<'_>,
    walk: std::ops::Range<usize>,
    cfg: &GaitConfig,
    check: Option<&gait::WalkCheck>,
    walk_s: f64,
    stopped_early: bool,
    plan: &gait::FootstepPlan,
) -> Summary {
    let recs = &lp.records[walk.clone()];
    let (mut zsq, mut zn, mut min_margin) = (0.0, 0usize, f64::INFINITY);
    let (mut tsq, mut tn, mut tmax) = (0.0, 0usize, 0.0f64);
    let mut last_t = 0.0;
    for r in recs {
        if let Some(g) = &r.gait {
            zsq += (g.zmp - g.zmp_ref).norm_squared();
            zn += 1;
            min_margin = min_margin.min(g.zmp_margin);
            last_t = g.t;
        }
        if let Some(m) = &r.measured {
            for j in Joint::ALL {
                let e = m[j] - r.target[j];
                tsq += e * e;
                tmax = tmax.max(e.abs());
                tn += 1;
            }
        }
    }
    let steps = plan.steps.iter().filter(|s| s.t_land <= last_t).count();
    let duration = match (lp.records.first(), lp.records.last()) {
        (Some(a), Some(b)) => b.t - a.t + lp.dt,
        _ => 0.0,
    };
    Summary {
        gait: match cfg.walk.gait {
            GaitKind::Preview => "preview",
            GaitKind::Baseline => "baseline",
        },
        steps,
        duration_s: duration,
        walk_s,
        ticks: lp.records.len(),
        control_rate_hz: cfg.preview.control_rate_hz,
        zmp_rms_mm: (zsq / zn.max(1) as f64).sqrt() * 1e3,
        min_zmp_margin_mm: if zn > 0 { min_margin * 1e3 } else { 0.0 },
        cart_zmp_rms_single_support_mm: check.map_or(0.0, |c| c.cart_zmp_rms_single_support * 1e3),
        max_joint_speed_ratio: lp.peak_speed / cfg.limits.max_joint_speed,
        tracking_rms_rad: (tsq / tn.max(1) as f64).sqrt(),
        tracking_max_rad: tmax,
        ticks_late: lp.ticks_late,
        read_errors: lp.read_errors,
        stopped_early,
        physics: None,
    }
}

fn write_mcap(path: &std::path::Path, model: &RobotModel, records: &[Record], imu: &[msgs::ImuSample]) -> Result<()> {
    use msgs::ros::geometry_msgs::{Point, Pose, PoseStamped, Quaternion, Transform, TransformStamped, Vector3};
    use msgs::ros::sensor_msgs::JointState;
    use msgs::ros::std_msgs::Header;
    use msgs::ros::tf2_msgs::TFMessage;
    use msgs::{McapWriter, Qos, Stamp};

    let mut w = McapWriter::create(path)?;
    let joint_states = w.add_topic::<JointState>("/joint_states", Qos::Reliable)?;
    let joint_targets = w.add_topic::<JointState>("/joint_targets", Qos::Reliable)?;
    let com = w.add_topic::<PoseStamped>("/gait/com", Qos::Reliable)?;
    let zmp = w.add_topic::<PoseStamped>("/gait/zmp", Qos::Reliable)?;
    let zmp_ref = w.add_topic::<PoseStamped>("/gait/zmp_ref", Qos::Reliable)?;
    let tf = w.add_topic::<TFMessage>("/tf", Qos::Reliable)?;
    let physics = records.iter().any(|r| r.truth.is_some());
    let imu_topic =
        physics.then(|| w.add_topic::<msgs::ros::sensor_msgs::Imu>("/imu/data", Qos::Reliable)).transpose()?;
    let odom_topic = physics
        .then(|| w.add_topic::<msgs::ros::nav_msgs::Odometry>("/ground_truth/odom", Qos::Reliable))
        .transpose()?;
    let names: Vec<String> = Joint::ALL.iter().map(|j| j.name().to_string()).collect();
    let t0 = records.first().map_or(0.0, |r| r.t);
    for r in records {
        let stamp = Stamp::from_secs_f64(r.t - t0);
        let header = |frame: &str| Header { stamp: stamp.to_ros(), frame_id: frame.into() };
        let js = |q: &JointVector| JointState {
            header: header(""),
            name: names.clone(),
            position: q.as_array().to_vec(),
            velocity: Vec::new(),
            effort: Vec::new(),
        };
        w.write(joint_targets, stamp, &js(&r.target))?;
        if let Some(m) = &r.measured {
            w.write(joint_states, stamp, &js(m))?;
        }
        if let (Some(tr), Some(topic)) = (&r.truth, odom_topic) {
            let inv = tr.t_world_base.rotation.inverse();
            let odom = msgs::convert::odometry(
                stamp,
                "world",
                "base",
                &tr.t_world_base,
                &(inv * tr.v_world),
                &(inv * tr.w_world),
            );
            w.write(topic, stamp, &odom)?;
        }
        let Some(g) = &r.gait else { continue };
        let point = |x: f64, y: f64, z: f64| PoseStamped {
            header: header("odom"),
            pose: Pose { position: Point { x, y, z }, orientation: Quaternion::default() },
        };
        w.write(com, stamp, &point(g.com.x, g.com.y, g.com.z))?;
        w.write(zmp, stamp, &point(g.zmp.x, g.zmp.y, 0.0))?;
        w.write(zmp_ref, stamp, &point(g.zmp_ref.x, g.zmp_ref.y, 0.0))?;
        let tr = |parent: &str, child: &str, p: nalgebra::Vector3<f64>| TransformStamped {
            header: header(parent),
            child_frame_id: child.into(),
            transform: Transform { translation: Vector3 { x: p.x, y: p.y, z: p.z }, rotation: Quaternion::default() },
        };
        // The pelvis in odom (upright by construction), and the feet from the measured joints when there are any.
        let mut transforms = vec![tr("odom", "base", g.pelvis)];
        let q = r.measured.as_ref().unwrap_or(&r.target);
        for (side, name) in [(kinematics::Side::Left, "l_foot"), (kinematics::Side::Right, "r_foot")] {
            let t = model.t_base_foot(side, q);
            let rq = t.rotation.quaternion();
            let mut ts = tr("base", name, t.translation.vector);
            ts.transform.rotation = Quaternion { x: rq.i, y: rq.j, z: rq.k, w: rq.w };
            transforms.push(ts);
        }
        w.write(tf, stamp, &TFMessage { transforms })?;
    }
    if let Some(topic) = imu_topic {
        for sample in imu {
            // The IMU runs on the simulation's clock from its start; the log's stamps start at the first tick.
            let st = Stamp::from_secs_f64((sample.stamp.as_secs_f64() - t0).max(0.0));
            let mut m = sample.clone();
            m.stamp = st;
            w.write(topic, st, &m.to_ros())?;
        }
    }
    w.finish()?;
    Ok(())
}

/// `--plot`: the ZMP against the support polygons and the COM, from above (left) and over time (right: x on top, y
/// below). Colours: feet grey, ZMP reference green, multibody ZMP red, COM blue. Drawn with `image` (no fonts).
fn write_plot(path: &std::path::Path, walker: &GaitGenerator, records: &[Record]) -> Result<()> {
    use image::{Rgb, RgbImage};
    const W: u32 = 1400;
    const H: u32 = 700;
    let ticks: Vec<&GaitTick> = records.iter().filter_map(|r| r.gait.as_ref()).collect();
    if ticks.is_empty() {
        bail!("no walk ticks to plot");
    }
    let mut img = RgbImage::from_pixel(W, H, Rgb([255, 255, 255]));
    let grey = Rgb([170, 170, 170]);
    let (green, red, blue) = (Rgb([0, 150, 0]), Rgb([220, 0, 0]), Rgb([0, 60, 220]));
    // A panel maps data (x range, y range) into a pixel rectangle, keeping aspect when asked.
    struct Panel {
        px: (f64, f64, f64, f64),
        x: (f64, f64),
        y: (f64, f64),
    }
    impl Panel {
        fn map(&self, x: f64, y: f64) -> (f64, f64) {
            let (l, t, r, b) = self.px;
            (l + (x - self.x.0) / (self.x.1 - self.x.0) * (r - l), b - (y - self.y.0) / (self.y.1 - self.y.0) * (b - t))
        }
    }
    fn line(img: &mut RgbImage, p: &Panel, a: (f64, f64), b: (f64, f64), c: Rgb<u8>) {
        let (a, b) = (p.map(a.0, a.1), p.map(b.0, b.1));
        let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let s = i as f64 / n as f64;
            let (x, y) = (a.0 + (b.0 - a.0) * s, a.1 + (b.1 - a.1) * s);
            if x >= 0.0 && y >= 0.0 && (x as u32) < img.width() && (y as u32) < img.height() {
                img.put_pixel(x as u32, y as u32, c);
            }
        }
    }
    let polyline = |img: &mut RgbImage, p: &Panel, pts: &[(f64, f64)], c: Rgb<u8>| {
        for w in pts.windows(2) {
            line(img, p, w[0], w[1], c);
        }
    };
    let fold = |f: &dyn Fn(&GaitTick) -> f64| {
        ticks.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| (lo.min(f(t)), hi.max(f(t))))
    };
    // Top view, equal scale on both axes, padded by a foot.
    let (x0, x1) = fold(&|t| t.feet[0].x.min(t.feet[1].x));
    let (x0, x1) = (x0 - 0.08, x1.max(x0 + 0.1) + 0.1);
    let ys = (x1 - x0) * 0.5 * 640.0 / 680.0;
    let top = Panel { px: (10.0, 30.0, 690.0, 670.0), x: (x0, x1), y: (-ys, ys) };
    let mut poly = Vec::new();
    for t in ticks.iter().step_by(5) {
        poly.clear();
        poly.extend(walker.support_polygon(t).iter().map(|v| (v.x, v.y)));
        if let Some(first) = poly.first().copied() {
            poly.push(first);
        }
        polyline(&mut img, &top, &poly, grey);
    }
    let path_of = |f: &dyn Fn(&GaitTick) -> (f64, f64)| ticks.iter().map(|t| f(t)).collect::<Vec<_>>();
    polyline(&mut img, &top, &path_of(&|t| (t.zmp_ref.x, t.zmp_ref.y)), green);
    polyline(&mut img, &top, &path_of(&|t| (t.zmp.x, t.zmp.y)), red);
    polyline(&mut img, &top, &path_of(&|t| (t.com.x, t.com.y)), blue);
    // Over time.
    let (t0, t1) = (ticks[0].t, ticks[ticks.len() - 1].t.max(ticks[0].t + 1e-3));
    // Each time panel spans the lowest and highest of ZMP, reference and COM on its axis, padded by 1 cm.
    let (x_lo, _) = fold(&|t| t.zmp.x.min(t.zmp_ref.x).min(t.com.x));
    let (_, x_hi) = fold(&|t| t.zmp.x.max(t.zmp_ref.x).max(t.com.x));
    let (y_lo, _) = fold(&|t| t.zmp.y.min(t.zmp_ref.y).min(t.com.y));
    let (_, y_hi) = fold(&|t| t.zmp.y.max(t.zmp_ref.y).max(t.com.y));
    let px = Panel { px: (710.0, 30.0, 1390.0, 340.0), x: (t0, t1), y: (x_lo - 0.01, x_hi + 0.01) };
    let py = Panel { px: (710.0, 370.0, 1390.0, 670.0), x: (t0, t1), y: (y_lo - 0.01, y_hi + 0.01) };
    for (panel, axis) in [(&px, 0usize), (&py, 1usize)] {
        line(&mut img, panel, (t0, panel.y.0), (t1, panel.y.0), grey);
        let v = |p: &nalgebra::Vector2<f64>| p[axis];
        polyline(&mut img, panel, &path_of(&|t| (t.t, v(&t.zmp_ref))), green);
        polyline(&mut img, panel, &path_of(&|t| (t.t, v(&t.zmp))), red);
        polyline(&mut img, panel, &path_of(&|t| (t.t, t.com[axis])), blue);
    }
    img.save(path)?;
    Ok(())
}
