//! `humanoid walk`: a fixed footstep plan walked by the robot's runtime — the simulated robot (`--sim`, the
//! kinematic twin in real time), the physics twin (`--sim --physics`, as fast as the CPU allows) or the real one
//! (`--port`). It is `humanoid run`'s control loop (the same `Runtime`: the same servo checks, limiter, watchdog and
//! fall detection) with the gait's plan instead of the command-steered walker.
//!
//! Order of events: every parameter and the whole walk are checked (the gait crate dry-runs it) before the bus is
//! opened, so an invalid walk moves nothing; then a slow move into the gait's crouch, the walk at the control rate
//! (one SYNC_READ and one SYNC_WRITE per tick), and a slow settle back into the crouch. Ctrl-C stops at the next
//! double support and settles there. A safety trip (a silent servo, an error bit, an overrun loop) or a fall ends the
//! walk at once: the summary is printed and the command exits 1. Torque stays on at the end: the robot holds its
//! crouch (after a fall, the fall reaction decides).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use clap::ValueEnum;
use gait::{GaitConfig, GaitKind, GaitTick, SwingProfile};
use kinematics::{Joint, RobotModel};

use crate::cmd::servo::{Backend, Connection, open_bus};
use crate::configs;
use crate::runtime::config::RuntimeConfig;
use crate::runtime::control::{AfterTrip, GaitSource};
use crate::runtime::faults::FaultAt;
use crate::runtime::session::{self, BusSource, FallSummary, GaitMode, RunOptions, TickRecord};

#[derive(Debug, clap::Args)]
pub struct WalkArgs {
    #[command(flatten)]
    pub conn: Connection,
    /// Gait parameters (default: the shipped gait.toml); the flags below override it.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The runtime's settings: safety thresholds, fall detection, control (default: the shipped host.toml).
    #[arg(long, value_name = "host.toml")]
    pub runtime_config: Option<PathBuf>,
    /// Robot model (default: the shipped robot.toml).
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
    /// Simulated seconds per wall second with --sim (default: 1, real time, for the kinematic twin; 0, as fast as
    /// possible, with --physics).
    #[arg(long, requires = "sim")]
    pub speed: Option<f64>,
    /// Inject a fault into the simulation: `ID:no-reply|overload|overheat|voltage|late=S|clear[@T]`,
    /// `camera:bend=DEG[@T]`, `imu:impact=G[@T]` (T: seconds after the start).
    #[arg(long, requires = "sim")]
    pub fault: Vec<String>,
    /// Print one JSON summary at the end.
    #[arg(long)]
    pub json: bool,
    /// Record the run as MCAP (ROS 2 profile, CDR; written as FILE.part until the walk ends). `--log` is taken by
    /// the global log filter, hence the name.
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
    /// Physics parameters (default: the shipped physics.toml).
    #[arg(long, requires = "physics")]
    pub physics_config: Option<PathBuf>,
    /// IMU gyro feedback to the ankles and hips (gains: the gait config's `[balance]`, or the flags below).
    #[arg(long, value_enum, default_value_t = OnOff::On, requires = "physics")]
    pub balance: OnOff,
    /// The DCM stabiliser (the gait config's `[stabilizer]`: measured COM and IMU attitude to the ankles, the
    /// pelvis and the footholds; default: `stabilizer.enabled`). `--balance off` turns it off too.
    #[arg(long, value_enum, requires = "physics")]
    pub stabilizer: Option<OnOff>,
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
    /// The robustness sweep (`sweep.toml`: gaits × randomised worlds with model errors, pushes, stops), parallel
    /// over the cores; prints the tables (and with --json every case), --plot draws the heat map and push curve.
    #[arg(long, value_name = "sweep.toml", requires = "physics")]
    pub sweep: Option<PathBuf>,
    /// Threads for --sweep (default: every core).
    #[arg(long, requires = "sweep")]
    pub jobs: Option<usize>,
    /// With --sweep: the pushes also walked with this gait config (e.g. the gait before a change), so the push curve
    /// shows both.
    #[arg(long, value_name = "gait.toml", requires = "sweep")]
    pub compare: Option<PathBuf>,
    /// Add the timing figures (`wall_s`, `real_time_factor`) — they are always in the physics summary; this flag
    /// only says the run is a benchmark (no MCAP or plot is written even if asked).
    #[arg(long, requires = "physics")]
    pub bench: bool,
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

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OnOff {
    On,
    Off,
}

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
    ticks_late: u64,
    read_errors: u64,
    stopped_early: bool,
    /// What stopped the walk early: a servo, the bus, the watchdog, the gait or a fall (null: it was not).
    safety_trip: Option<crate::runtime::safety::Trip>,
    /// `imu` when the robot's IMU watches for falls, `none` without one (the kinematic twin, the robot until its
    /// IMU driver is in).
    fall_detection: &'static str,
    fall: Option<FallSummary>,
    targets_clamped: u64,
    targets_rate_limited: u64,
    /// The loop ran under SCHED_FIFO (the robot, `control.realtime_priority`).
    realtime: bool,
    #[serde(flatten, skip_serializing_if = "Option::is_none")]
    physics: Option<PhysicsSummary>,
}

/// What `--physics` adds to the summary (the simulator's truth: scoring only, the walk never reads it).
#[derive(Debug, Default, serde::Serialize)]
struct PhysicsSummary {
    /// Pelvis travel over the floor from the first to the last walk tick [m].
    distance_m: f64,
    speed_mps: f64,
    /// Pelvis yaw change over the walk [deg].
    heading_drift_deg: f64,
    /// Largest torso tilt from upright [deg], over the whole run.
    peak_tilt_deg: f64,
    /// The simulator says it fell (physics.toml `[fall]`), and when [s after the start].
    fell: bool,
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
    let file = configs::flag_or_shipped(a.config.as_deref(), "gait.toml")?;
    let mut c = configs::gait(&file)?;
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
    if let Some(v) = a.physics.stabilizer {
        c.stabilizer.enabled = v == OnOff::On;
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

/// The walk's summary from its records: ZMP against the reference, tracking (each tick's measured joints against
/// the targets sent the tick before: what the servos had to reach), peak target speed.
fn summarize(
    records: &[TickRecord],
    cfg: &GaitConfig,
    check: Option<&gait::WalkCheck>,
    plan: &gait::FootstepPlan,
) -> Summary {
    let (mut zsq, mut zn, mut min_margin) = (0.0, 0usize, f64::INFINITY);
    let (mut tsq, mut tn, mut tmax) = (0.0, 0usize, 0.0f64);
    let mut last_t = 0.0;
    let mut peak = 0.0f64;
    let dt = 1.0 / cfg.preview.control_rate_hz;
    for w in records.windows(2) {
        let (prev, r) = (&w[0], &w[1]);
        if let Some(g) = &r.gait {
            zsq += (g.zmp - g.zmp_ref).norm_squared();
            zn += 1;
            min_margin = min_margin.min(g.zmp_margin);
            last_t = g.t;
        }
        if let (Some(m), Some(target)) = (&r.measured, &prev.sent)
            && r.gait.is_some()
        {
            for j in Joint::ALL {
                let e = m[j] - target[j];
                tsq += e * e;
                tmax = tmax.max(e.abs());
                tn += 1;
            }
        }
        if let (Some(a), Some(b)) = (&prev.sent, &r.sent) {
            for j in Joint::ALL {
                peak = peak.max((b[j] - a[j]).abs() / dt);
            }
        }
    }
    let steps = plan.steps.iter().filter(|s| s.t_land <= last_t).count();
    let duration = match (records.first(), records.last()) {
        (Some(a), Some(b)) => b.t - a.t + dt,
        _ => 0.0,
    };
    Summary {
        gait: match cfg.walk.gait {
            GaitKind::Preview => "preview",
            GaitKind::Baseline => "baseline",
        },
        steps,
        duration_s: duration,
        ticks: records.len(),
        control_rate_hz: cfg.preview.control_rate_hz,
        zmp_rms_mm: (zsq / zn.max(1) as f64).sqrt() * 1e3,
        min_zmp_margin_mm: if zn > 0 { min_margin * 1e3 } else { 0.0 },
        cart_zmp_rms_single_support_mm: check.map_or(0.0, |c| c.cart_zmp_rms_single_support * 1e3),
        max_joint_speed_ratio: peak / cfg.limits.max_joint_speed,
        tracking_rms_rad: (tsq / tn.max(1) as f64).sqrt(),
        tracking_max_rad: tmax,
        ..Summary::default()
    }
}

/// Truth figures over the walk's ticks (physics).
fn physics_summary(
    records: &[TickRecord],
    walk_from: Option<f64>,
    walk_s: f64,
    info: (f64, f64, bool),
    balance: bool,
    wall_s: f64,
) -> PhysicsSummary {
    let walk: Vec<&crate::runtime::plant::Truth> = records
        .iter()
        .filter(|r| r.gait.is_some() && walk_from.is_some_and(|w| r.t >= w))
        .filter_map(|r| r.truth.as_ref())
        .collect();
    let (distance, heading) = match (walk.first(), walk.last()) {
        (Some(a), Some(b)) => {
            let d = b.t_world_base.translation.vector - a.t_world_base.translation.vector;
            let yaw = |t: &crate::runtime::plant::Truth| {
                let x = t.t_world_base.rotation * nalgebra::Vector3::x();
                x.y.atan2(x.x)
            };
            let dyaw =
                (yaw(b) - yaw(a) + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI;
            (d.xy().norm(), dyaw.to_degrees())
        }
        _ => (0.0, 0.0),
    };
    let all = records.iter().filter_map(|r| r.truth.as_ref().map(|t| (r.t, t)));
    let (mut peak_tilt, mut fell_at, mut max_load, mut max_temp) = (0.0f64, None, 0.0f64, f64::NEG_INFINITY);
    for (t, tr) in all {
        peak_tilt = peak_tilt.max(tr.tilt);
        if tr.fallen && fell_at.is_none() {
            fell_at = Some(t);
        }
        max_load = max_load.max(tr.max_load);
        max_temp = max_temp.max(tr.max_temp);
    }
    let (dt, sim_s, pushed) = info;
    PhysicsSummary {
        distance_m: distance,
        speed_mps: if walk_s > 0.0 { distance / walk_s } else { 0.0 },
        heading_drift_deg: heading,
        peak_tilt_deg: peak_tilt.to_degrees(),
        fell: fell_at.is_some(),
        fell_at_s: fell_at,
        max_servo_load: max_load,
        max_servo_temp_c: max_temp,
        balance,
        pushed,
        wall_s,
        real_time_factor: if wall_s > 0.0 { sim_s / wall_s } else { 0.0 },
        physics_dt_s: dt,
    }
}

/// The walk picture's title: what walked and how it ended.
fn plot_title(s: &Summary) -> String {
    let plural = if s.steps == 1 { "" } else { "s" };
    let mut t = format!("walk: {} gait, {} step{plural} in {:.1} s", s.gait, s.steps, s.walk_s);
    match &s.physics {
        Some(p) if p.fell => t.push_str(", physics: FELL"),
        Some(p) => t.push_str(&format!(", physics: {:.2} m walked", p.distance_m)),
        None => t.push_str(", kinematic twin"),
    }
    t.push_str(&format!(", ZMP RMS {:.1} mm", s.zmp_rms_mm));
    t
}

fn balance_config(args: &WalkArgs, cfg: &GaitConfig) -> Result<Option<gait::BalanceConfig>> {
    let pa = &args.physics;
    if pa.balance == OnOff::Off {
        return Ok(None);
    }
    let mut b = cfg.balance.clone();
    for (flag, gain) in [
        (pa.balance_ankle_pitch, &mut b.ankle_pitch),
        (pa.balance_ankle_roll, &mut b.ankle_roll),
        (pa.balance_hip_pitch, &mut b.hip_pitch),
        (pa.balance_hip_roll, &mut b.hip_roll),
    ] {
        if let Some(g) = flag {
            *gain = g;
        }
    }
    b.validate().context("--balance-* gains")?;
    Ok(Some(b))
}

pub fn run(args: &WalkArgs) -> Result<()> {
    // Everything is checked before the bus opens: a refused walk never moves a servo.
    let robot = configs::flag_or_shipped(args.robot.as_deref(), "robot.toml")?;
    let model = RobotModel::from_toml_named(&robot.text, &robot.path())?;
    let cfg = gait_config(args)?;
    if !(args.crouch_time.is_finite() && (0.5..=30.0).contains(&args.crouch_time)) {
        bail!("--crouch-time {} is outside 0.5..=30 s", args.crouch_time);
    }
    let generator = gait::GaitGenerator::new(&model, &cfg).context("the walk was refused before any motion")?;
    let check = generator.check().copied();
    let (mut rcfg, rtext) = RuntimeConfig::load_or_shipped(args.runtime_config.as_deref())?;
    rcfg.control.crouch_time_s = args.crouch_time;
    let physics = args.physics.physics;
    let speed = args.speed.unwrap_or(if physics { 0.0 } else { 1.0 });
    rcfg.clock.sim_speed = speed;
    if let Some(rd) = args.conn.return_delay_us {
        rcfg.sim.return_delay_us = rd;
    }
    rcfg.validate()?;
    let balance = balance_config(args, &cfg)?;
    if let Some(p) = args.plot.as_ref().filter(|_| !args.physics.bench) {
        crate::plot::check_writable(p).context("--plot")?;
    }
    if let Some(sweep) = &args.physics.sweep {
        return run_sweep(args, sweep, model, robot.text, cfg, rcfg, rtext, balance);
    }
    let push = args.physics.push.as_deref().map(parse_push).transpose()?;
    let faults = args.fault.iter().map(|f| FaultAt::parse(f)).collect::<Result<Vec<_>>>()?;

    let mut conn = args.conn.clone();
    if conn.sim && conn.return_delay_us.is_none() {
        // The factory 500 µs return delay makes one 18-servo cycle ≈12 ms, over a 10 ms tick: a walking robot is
        // configured with 0, and so is its twin.
        conn.return_delay_us = Some(0);
    }
    let source = if physics {
        BusSource::Physics {
            config: configs::flag_or_shipped(args.physics.physics_config.as_deref(), "physics.toml")?,
            push,
        }
    } else if conn.sim && conn.backend == Backend::Native {
        BusSource::Sim
    } else {
        // The robot (--port), or the vendor SDK against the twin on a pty (--sim --backend vendor): the wall clock.
        if conn.sim && !faults.is_empty() {
            bail!("--fault needs the in-process twin (--sim with the native backend)");
        }
        if conn.port.is_some() && conn.return_delay_us.is_none() {
            // What the robot's servos are set to, as `run` takes it (host.toml [bus]): the driver refuses replies
            // sooner than the return delay it is told allows, so the factory 500 µs against servos set to 0 loses
            // every reply after the first few.
            conn.return_delay_us = Some(rcfg.bus.return_delay_us);
        }
        let open = open_bus(&conn)?;
        BusSource::Open { bus: open.bus, keep: open.server.map(|s| Box::new(s) as Box<dyn std::any::Any>) }
    };

    let stop = crate::cmd::signal_counter();
    let bench = args.physics.bench;
    let wall0 = Instant::now();
    let out = session::run(RunOptions {
        cfg: rcfg,
        cfg_text: rtext,
        model,
        robot_text: robot.text,
        gait_cfg: cfg.clone(),
        gait_mode: GaitMode::Plan,
        source,
        faults,
        // A second of lying there (or holding) shows where it ended.
        after_trip: AfterTrip::End { after_s: 1.0 },
        balance: balance.clone(),
        duration: None,
        log: args.mcap.clone().filter(|_| !bench),
        stop,
        ros: false,
        sensors: false,
        sensors_from: None,
        sensors_start: 0.0,
        keep_records: true,
    })?;
    let wall_s = wall0.elapsed().as_secs_f64();
    let GaitSource::Plan(generator) = &out.gait else { bail!("a walk runs a footstep plan") };
    let rs = &out.summary;
    let mut summary = summarize(&out.records, &cfg, check.as_ref(), generator.plan());
    summary.walk_s = rs.walk_s;
    summary.ticks_late = rs.deadline_misses;
    summary.read_errors = rs.read_errors;
    summary.stopped_early = rs.stopped_by == "signal" || rs.safety_trip.is_some();
    summary.safety_trip = rs.safety_trip.clone();
    summary.fall_detection = rs.fall_detection;
    summary.fall = rs.fall.clone();
    summary.targets_clamped = rs.targets_clamped;
    summary.targets_rate_limited = rs.targets_rate_limited;
    summary.realtime = rs.realtime;
    if let Some(info) = out.physics {
        summary.physics = Some(physics_summary(&out.records, out.walk_start_s, rs.walk_s, info, rs.balance, wall_s));
    }
    if let Some(path) = args.mcap.as_ref().filter(|_| !bench) {
        eprintln!("log: {}", path.display());
    }
    if let Some(path) = args.plot.as_ref().filter(|_| !bench) {
        let title = plot_title(&summary);
        write_plot(path, &title, &out.gait, &out.records).with_context(|| format!("drawing {}", path.display()))?;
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
    if let Some(t) = &summary.safety_trip {
        bail!("the walk was stopped by a safety trip: {t}");
    }
    Ok(())
}

/// `--sweep`: the robustness sweep, its tables, JSON and picture.
#[allow(clippy::too_many_arguments)]
fn run_sweep(
    args: &WalkArgs,
    path: &std::path::Path,
    model: RobotModel,
    robot_text: String,
    cfg: GaitConfig,
    rcfg: RuntimeConfig,
    rtext: String,
    balance: Option<gait::BalanceConfig>,
) -> Result<()> {
    use crate::cmd::walk_sweep::{SweepBase, SweepSpec, print_tables, run_sweep};
    let spec = SweepSpec::load(path)?;
    let physics = configs::flag_or_shipped(args.physics.physics_config.as_deref(), "physics.toml")?;
    let jobs = args.physics.jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())).max(1);
    let stop = crate::cmd::signal_counter();
    let base = SweepBase { model, robot_text, gait: cfg, runtime: rcfg, runtime_text: rtext, physics, balance };
    let report = run_sweep(&spec, &base, jobs, &stop)?;
    print_tables(&report);
    let compare = match &args.physics.compare {
        Some(p) => {
            let text = configs::file(p)?;
            let g = configs::gait(&text)?;
            let balance = (args.physics.balance == OnOff::On).then(|| g.balance.clone());
            let push_only = SweepSpec {
                step_length: vec![],
                period: vec![],
                lateral_step: vec![],
                curve: vec![],
                stop: None,
                ..spec.clone()
            };
            let base = SweepBase { gait: g, balance, ..base };
            let r = run_sweep(&push_only, &base, jobs, &stop)?;
            for [imp, s] in &r.push_curve {
                eprintln!("compare ({}): push {imp:.2} N·s: {:.0}%", p.display(), s * 100.0);
            }
            Some(r)
        }
        None => None,
    };
    if let Some(plot) = &args.plot {
        draw_sweep(plot, &report, compare.as_ref(), args.physics.compare.as_deref())
            .with_context(|| format!("drawing {}", plot.display()))?;
        eprintln!("plot: {}", plot.display());
    }
    let mut json = serde_json::to_value(&report)?;
    if !args.json
        && let Some(o) = json.as_object_mut()
    {
        // The terminal gets the figures; every case only with --json.
        o.remove("results");
    }
    if let (Some(c), Some(o)) = (&compare, json.as_object_mut()) {
        o.insert("compare_push_curve".into(), serde_json::to_value(&c.push_curve)?);
        o.insert("compare_push_survived_95".into(), serde_json::to_value(c.push_survived_95)?);
    }
    println!("{}", if args.json { serde_json::to_string(&json)? } else { serde_json::to_string_pretty(&json)? });
    Ok(())
}

fn draw_sweep(
    path: &std::path::Path,
    r: &crate::cmd::walk_sweep::SweepReport,
    compare: Option<&crate::cmd::walk_sweep::SweepReport>,
    compare_name: Option<&std::path::Path>,
) -> Result<()> {
    use crate::plot::{Curve, HeatMap, heat_map_and_curves};
    let cells: Vec<(f64, f64, f64)> = r.grid.iter().map(|g| (g[1], g[0] * 100.0, g[2])).collect();
    let xs: Vec<f64> = cells.iter().map(|c| c.0).collect();
    let ys: Vec<f64> = cells.iter().map(|c| c.1).collect();
    let title = format!(
        "{}-step survival over {} world(s), stabiliser {}",
        r.steps,
        r.worlds.len(),
        if r.stabilizer { "on" } else { "off" }
    );
    let map =
        HeatMap { title: &title, x_label: "period [s]", y_label: "step length [cm]", xs: &xs, ys: &ys, cells: &cells };
    let now: Vec<(f64, f64)> = r.push_curve.iter().map(|p| (p[0], p[1])).collect();
    let before: Vec<(f64, f64)> = compare.map_or(Vec::new(), |c| c.push_curve.iter().map(|p| (p[0], p[1])).collect());
    // The file's name, not its path: a legend holds a few words.
    let before_label = compare_name.map_or(String::new(), |p| {
        p.file_name().map_or_else(|| p.display().to_string(), |n| n.to_string_lossy().into_owned())
    });
    let mut curves = Vec::new();
    if !now.is_empty() {
        curves.push(Curve { label: "this gait", points: &now, colour: plotters::style::RGBColor(0, 90, 200) });
    }
    if !before.is_empty() {
        curves.push(Curve { label: &before_label, points: &before, colour: plotters::style::RGBColor(220, 60, 0) });
    }
    heat_map_and_curves(
        path,
        &map,
        &curves,
        "lateral push at any phase: share survived",
        ("impulse [N·s]", "survived [% of phases × worlds]"),
    )
}

/// Parses `--push IMPULSE@T`.
fn parse_push(s: &str) -> Result<crate::runtime::plant::Push> {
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

/// `--plot`: from above (top: footholds, ZMP reference, the multibody ZMP, COM; with physics the simulator's pelvis
/// and the fall) and over time (x, then y, on the support phases).
fn write_plot(path: &std::path::Path, title: &str, walker: &GaitSource, records: &[TickRecord]) -> Result<()> {
    use crate::plot::{self, Mark, colours as c, err};
    use gait::Support;
    use plotters::prelude::*;

    let walk: Vec<(&TickRecord, &GaitTick)> = records.iter().filter_map(|r| r.gait.as_ref().map(|g| (r, g))).collect();
    let Some(&(r0, g0)) = walk.first() else { bail!("no walk ticks to plot") };
    // Record time (the run's) to walk time (the gait's), for the simulator's truth.
    let offset = r0.t - g0.t;
    let plan = match walker {
        GaitSource::Plan(g) => Some(g.plan()),
        GaitSource::Online(_) => None,
    };
    // Footholds: the start stance and every landing, as sole rectangles.
    let mut feet: Vec<(usize, nalgebra::Vector2<f64>)> = Vec::new();
    if let Some(p) = plan {
        feet.extend(p.start_feet.iter().enumerate().map(|(i, f)| (i, p.foot_center(*f))));
        feet.extend(p.steps.iter().map(|s| (usize::from(s.swing == kinematics::Side::Right), p.foot_center(s.to))));
    }
    let half = plan.map_or(nalgebra::Vector2::new(0.05, 0.03), |p| p.foot.half);
    // The simulator's pelvis in the walk's frame: its motion since the first walk tick, from where the gait put it.
    let truth: Vec<(f64, &crate::runtime::plant::Truth)> =
        records.iter().filter(|r| r.t >= r0.t).filter_map(|r| r.truth.as_ref().map(|t| (r.t - offset, t))).collect();
    let pelvis: Vec<(f64, f64)> = match truth.first() {
        Some((_, t0)) => {
            let inv = t0.t_world_base.inverse();
            truth
                .iter()
                .map(|(_, t)| {
                    let d = (inv * t.t_world_base).translation.vector;
                    (g0.pelvis.x + d.x, g0.pelvis.y + d.y)
                })
                .collect()
        }
        None => Vec::new(),
    };
    let fall = truth.iter().position(|(_, t)| t.fallen).map(|i| (truth[i].0, pelvis[i]));
    let t_last = walk.last().map_or(g0.t, |w| w.1.t).max(fall.map_or(g0.t, |f| f.0));
    // A little room after the end, so a fall at the last tick shows.
    let t_end = t_last + 0.02 * (t_last - g0.t) + 1e-3;
    // Support phases as runs of ticks.
    let mut phases: Vec<(Support, f64, f64)> = Vec::new();
    for (_, g) in &walk {
        match phases.last_mut() {
            Some(last) if last.0 == g.support => last.2 = g.t,
            _ => phases.push((g.support, g.t, g.t)),
        }
    }
    for k in 1..phases.len() {
        phases[k - 1].2 = phases[k].1;
    }

    let xy = |f: &dyn Fn(&GaitTick) -> (f64, f64)| walk.iter().map(|(_, g)| f(g)).collect::<Vec<_>>();
    let zmp_ref = xy(&|g| (g.zmp_ref.x, g.zmp_ref.y));
    let zmp = xy(&|g| (g.zmp.x, g.zmp.y));
    let com = xy(&|g| (g.com.x, g.com.y));

    // The multibody ZMP spikes where the model's vertical force nears zero: it is drawn clipped and does not set
    // the ranges.
    let xs = feet.iter().flat_map(|(_, f)| [f.x - half.x, f.x + half.x]).chain(com.iter().map(|p| p.0));
    let xs = xs.chain(pelvis.iter().map(|p| p.0)).chain(zmp_ref.iter().map(|p| p.0));
    let ys = feet.iter().flat_map(|(_, f)| [f.y - half.y, f.y + half.y]).chain(com.iter().map(|p| p.1));
    let ys = ys.chain(pelvis.iter().map(|p| p.1)).chain(zmp_ref.iter().map(|p| p.1));
    let (x_range, y_range) = (plot::span(xs, 0.03), plot::span(ys, 0.03));

    const W: u32 = 1600;
    const LEGEND_H: u32 = 44;
    // The top view's height follows its aspect (a long walk is a strip), within bounds.
    let (label_x, label_y, margin) = (50u32, 80u32, 12u32);
    let plot_w = W - label_y - 2 * margin;
    let ideal = f64::from(plot_w) * (y_range.1 - y_range.0) / (x_range.1 - x_range.0);
    let top_h = (ideal.clamp(220.0, 620.0) as u32) + label_x + 2 * margin + 34;
    let time_h = 330;
    let h = 54 + LEGEND_H + top_h + LEGEND_H + 2 * time_h;
    let (x_range, y_range) = plot::equal_aspect(x_range, y_range, (plot_w, top_h - label_x - 2 * margin - 34));

    plot::draw_png(path, (W, h), |root| {
        let body = plot::title(&root.margin(8, 0, 0, 0), title)?;
        let (top_legend, rest) = body.split_vertically(LEGEND_H);
        let (top, rest) = rest.split_vertically(top_h);
        let (time_legend, rest) = rest.split_vertically(LEGEND_H);
        let (px, py) = rest.split_vertically(time_h);

        let mut entries = vec![
            (Mark::Outline(c::LEFT), "left footholds (plan)"),
            (Mark::Outline(c::RIGHT), "right footholds (plan)"),
            (Mark::Line(c::GREEN, 3), "ZMP reference"),
            (Mark::Line(c::RED, 2), "ZMP of the commanded motion (multibody model)"),
            (Mark::Line(c::PURPLE, 2), "COM"),
        ];
        if !pelvis.is_empty() {
            entries.push((Mark::Line(c::DARK, 2), "pelvis (simulator truth)"));
        }
        if fall.is_some() {
            entries.push((Mark::Cross(c::RED), "fall (simulator truth)"));
        }
        plot::legend(&top_legend, &entries)?;

        let mut chart = plot::xy_chart(
            &top,
            Some("from above"),
            ("x, forward [m]", x_range),
            ("y, left [m]", y_range),
            margin,
            (label_x, label_y),
        )?;
        for &(side, f) in &feet {
            let (fill, stroke) = if side == 0 { (c::LEFT_LIGHT, c::LEFT) } else { (c::RIGHT_LIGHT, c::RIGHT) };
            let corners = [(f.x - half.x, f.y - half.y), (f.x + half.x, f.y + half.y)];
            chart.draw_series([Rectangle::new(corners, fill.mix(0.6).filled())]).map_err(err)?;
            chart.draw_series([Rectangle::new(corners, ShapeStyle::from(&stroke).stroke_width(2))]).map_err(err)?;
        }
        for (pts, colour, width) in
            [(&zmp_ref, c::GREEN, 3), (&zmp, c::RED, 1), (&com, c::PURPLE, 2), (&pelvis, c::DARK, 2)]
        {
            for run in plot::runs_inside(pts, x_range, y_range) {
                chart.draw_series(LineSeries::new(run, ShapeStyle::from(&colour).stroke_width(width))).map_err(err)?;
            }
        }
        if let Some((t, p)) = fall {
            let font = ("sans-serif", plot::LEGEND).into_font().color(&c::RED);
            let mark = EmptyElement::at(p)
                + Cross::new((0, 0), 12, ShapeStyle::from(&c::RED).stroke_width(4))
                + Text::new(format!("fell at {t:.2} s"), (16, -24), font);
            chart.draw_series([mark]).map_err(err)?;
        }

        plot::legend(
            &time_legend,
            &[
                (Mark::Patch(c::LEFT_LIGHT), "single support, left"),
                (Mark::Patch(c::RIGHT_LIGHT), "single support, right"),
                (Mark::Patch(c::DOUBLE_LIGHT), "double support"),
                (Mark::Line(c::GREEN, 3), "ZMP reference"),
                (Mark::Line(c::RED, 2), "ZMP (multibody model)"),
                (Mark::Line(c::PURPLE, 2), "COM"),
            ],
        )?;
        for (area, axis, name) in [(&px, 0usize, "x, forward [m]"), (&py, 1usize, "y, left [m]")] {
            let v = |p: &(f64, f64)| if axis == 0 { p.0 } else { p.1 };
            let range = plot::span(zmp_ref.iter().chain(&com).map(v), 0.01);
            // The multibody ZMP widens it by up to 3 cm (beyond: a spike, clipped).
            let near = zmp.iter().map(v).filter(|z| *z > range.0 - 0.03 && *z < range.1 + 0.03);
            let range = near.fold(range, |(a, b), z| (a.min(z - 0.005), b.max(z + 0.005)));
            let mut chart = plot::xy_chart(
                area,
                None,
                ("walk time [s]", (g0.t, t_end)),
                (name, range),
                margin,
                (label_x, label_y),
            )?;
            chart
                .draw_series(phases.iter().map(|&(s, a, b)| {
                    let fill = match s {
                        Support::Left => c::LEFT_LIGHT,
                        Support::Right => c::RIGHT_LIGHT,
                        Support::Double => c::DOUBLE_LIGHT,
                    };
                    Rectangle::new([(a, range.0), (b, range.1)], fill.filled())
                }))
                .map_err(err)?;
            let series = |pts: &[(f64, f64)]| walk.iter().zip(pts).map(|((_, g), p)| (g.t, v(p))).collect::<Vec<_>>();
            for (pts, colour, width) in [(&zmp_ref, c::GREEN, 3), (&zmp, c::RED, 1), (&com, c::PURPLE, 2)] {
                for run in plot::runs_inside(&series(pts), (g0.t, t_end), range) {
                    chart
                        .draw_series(LineSeries::new(run, ShapeStyle::from(&colour).stroke_width(width)))
                        .map_err(err)?;
                }
            }
            if let Some((t, _)) = fall.filter(|f| f.0 <= t_end) {
                chart
                    .draw_series([PathElement::new([(t, range.0), (t, range.1)], c::RED.stroke_width(3))])
                    .map_err(err)?;
                let font = ("sans-serif", plot::LEGEND).into_font().color(&c::RED);
                let label = EmptyElement::at((t, range.1)) + Text::new("fell", (-44, 6), font);
                chart.draw_series([label]).map_err(err)?;
            }
        }
        Ok(())
    })
}
