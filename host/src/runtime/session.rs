//! The servo loop and the threads around it.
//!
//! Per tick (default 100 Hz) on the run's [`Clock`]: SYNC_READ → servo checks → commands → gait (online walker) →
//! limiter → SYNC_WRITE → outputs (ROS 2, log, the sensors' pose). Beside it, on their own threads: the simulated
//! sensors, the odometry, the ROS 2 bridge and the log writer, linked by bounded queues. In simulation the queues
//! block (the loop waits for the sensors: nothing is lost and runs are deterministic); on the robot they never block
//! the loop (a full queue drops and counts).
//!
//! Phases: a slow ramp from wherever the servos are into the walking crouch, then the walk steered by commands; a
//! safety trip ends the walk at once (hold, or settle into the crouch over the feet); a stop request
//! (SIGINT/SIGTERM, `--duration`) commands a stop, waits for the feet to close (at most `safety.stop_timeout_s`),
//! settles and ends. Torque stays on at the end: the robot holds its crouch.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::thread::JoinHandle;

use anyhow::{Context, Result, bail};
use crossbeam_channel::{Receiver, Sender, bounded};
use gait::{GaitConfig, GaitTick, OnlineWalker, Support, WalkCommand};
use hil_sim::servo::ServoParams;
use hil_sim::{ServoFaults, SharedBus, SimBusConfig};
use kinematics::{Joint, JointVector, RobotModel, Side};
use msgs::convert::{header, transform_to_ros};
use msgs::ros::{geometry_msgs as gm, rosgraph_msgs, sensor_msgs, std_msgs, tf2_msgs};
use msgs::{ImuSample, RosMessage, Stamp};
use nalgebra::{Isometry3, Translation3};
use servo_ctl::{Bus, BusConfig, Goal, ServoBus, ServoOps, StateFields, StatusBits};

use super::clock::{Clock, SimClock, WallClock, sim_clock_transport};
use super::config::{FaultAction, RuntimeConfig};
use super::gaussian::{self, GsPlacer, GsSummary, GsThread};
use super::log::{Attachment, LogSender, Logger};
use super::odometry::{self, Odometry};
use super::safety::{Limiter, ServoMonitor, Trip, Watchdog};
use super::sensors::{BagSensors, PoseSample, SensorEvent, SensorFeed, SensorSim};
use super::timing::Timing;
use crate::ros::{CameraOut, RosBridge, RosOut, RosSender};

/// A fault injected into the simulated bus at a simulated time.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultAt {
    pub t: f64,
    pub id: u8,
    pub kind: FaultKind,
}

#[derive(Debug, Clone, PartialEq)]
pub enum FaultKind {
    NoReply,
    Bits(StatusBits),
    Late(f64),
    Clear,
}

impl FaultAt {
    /// `ID:KIND[@T]`: KIND is `no-reply`, `overload`, `overheat`, `voltage`, `late=SECONDS` or `clear`; T in
    /// seconds of simulated time after the start (default 0).
    pub fn parse(s: &str) -> Result<FaultAt> {
        let (spec, t) = match s.split_once('@') {
            Some((a, t)) => (a, t.parse::<f64>().with_context(|| format!("--fault '{s}': bad time '{t}'"))?),
            None => (s, 0.0),
        };
        if !(t.is_finite() && t >= 0.0) {
            bail!("--fault '{s}': time {t} must be ≥ 0");
        }
        let (id, kind) = spec.split_once(':').with_context(|| format!("--fault '{s}': expected ID:KIND[@T]"))?;
        let id: u8 = id.parse().with_context(|| format!("--fault '{s}': bad servo id '{id}'"))?;
        if !(1..=18).contains(&id) {
            bail!("--fault '{s}': servo id {id} is not one of the robot's 1..=18");
        }
        let kind = match kind.split_once('=') {
            Some(("late", v)) => {
                let v: f64 = v.parse().with_context(|| format!("--fault '{s}': bad delay '{v}'"))?;
                if !(v.is_finite() && v >= 0.0) {
                    bail!("--fault '{s}': delay must be ≥ 0");
                }
                FaultKind::Late(v)
            }
            Some((k, _)) => bail!("--fault '{s}': unknown fault '{k}'"),
            None => match kind {
                "no-reply" => FaultKind::NoReply,
                "overload" => FaultKind::Bits(StatusBits::OVERLOAD),
                "overheat" => FaultKind::Bits(StatusBits::OVERHEAT),
                "voltage" => FaultKind::Bits(StatusBits::VOLTAGE),
                "clear" => FaultKind::Clear,
                k => bail!("--fault '{s}': unknown fault '{k}' (no-reply, overload, overheat, voltage, late=S, clear)"),
            },
        };
        Ok(FaultAt { t, id, kind })
    }

    fn apply(&self, b: &mut hil_sim::SimBus) {
        match &self.kind {
            FaultKind::NoReply => b.set_faults(self.id, ServoFaults { no_reply: true, ..Default::default() }),
            FaultKind::Late(s) => b.set_faults(self.id, ServoFaults { late_s: *s, ..Default::default() }),
            FaultKind::Bits(bits) => b.force_error_bits(self.id, *bits),
            FaultKind::Clear => {
                b.set_faults(self.id, ServoFaults::default());
                b.force_error_bits(self.id, StatusBits::empty());
            }
        }
    }
}

/// The physics robot's simulated time: sleeping steps the physics (paced against the wall at `speed` > 0).
struct PhysicsClock {
    robot: hil_sim::SharedRobot,
    speed: f64,
    wall: std::time::Instant,
}

impl PhysicsClock {
    fn new(robot: hil_sim::SharedRobot, speed: f64) -> PhysicsClock {
        PhysicsClock { robot, speed, wall: std::time::Instant::now() }
    }
}

impl Clock for PhysicsClock {
    fn now(&self) -> Stamp {
        Stamp(hil_sim::physics::lock(&self.robot).time_ns() as i64)
    }
    fn sleep_until(&self, t: Stamp) {
        if self.speed > 0.0 {
            let due = self.wall + std::time::Duration::from_secs_f64(t.as_secs_f64().max(0.0) / self.speed);
            let now = std::time::Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        hil_sim::physics::lock(&self.robot).advance_to(t.nanos().max(0) as u64);
    }
}

/// Where the servos are.
pub enum BusSource {
    /// The simulated robot in-process on simulated time, with faults to inject.
    Sim { faults: Vec<FaultAt> },
    /// The simulated robot as a rigid-body multibody (hil_sim::physics) on its simulated time.
    Physics { faults: Vec<FaultAt>, config: PathBuf },
    /// An open bus (a port) on the wall clock.
    Open(Box<dyn ServoBus>),
}

/// Everything a run needs.
pub struct RunOptions {
    pub cfg: RuntimeConfig,
    pub cfg_text: String,
    pub source: BusSource,
    pub duration: Option<f64>,
    pub log: Option<PathBuf>,
    /// Commands at times after the walk starts [s].
    pub script: Vec<(f64, WalkCommand)>,
    /// Stop requests (signals) counted by the caller's handler: 1 = safe stop, 2 = stop now.
    pub stop: Arc<AtomicU32>,
    pub ros: bool,
    /// Play the sensors of this recording (from `sensors_start` seconds into it) instead of simulating them; on the
    /// robot, the sensor source until the device drivers exist.
    pub sensors_from: Option<PathBuf>,
    pub sensors_start: f64,
}

/// A command or safety event, as logged on `/runtime/events`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Event {
    pub t: f64,
    pub kind: &'static str,
    pub detail: String,
}

/// What a run reports at its end (`--json`, and the log's `run_summary` metadata).
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub simulated: bool,
    pub rate_hz: f64,
    pub ticks: u64,
    pub duration_s: f64,
    pub walk_s: f64,
    pub steps: usize,
    /// The gait's planned pelvis travel.
    pub distance_x_m: f64,
    pub distance_y_m: f64,
    /// With `--physics`: the pelvis travel the multibody really made (x forward, y left of the start) [m].
    pub measured_distance_m: Option<[f64; 2]>,
    pub deadline_misses: u64,
    pub worst_late_ms: f64,
    pub read_errors: u64,
    pub targets_clamped: u64,
    pub targets_rate_limited: u64,
    pub commands_accepted: u64,
    pub commands_refused: u64,
    pub safety_trip: Option<Trip>,
    pub stopped_by: &'static str,
    pub final_phase: &'static str,
    /// Where the IMU and LiDAR came from: `sim`, `replay` (a recording) or `none`.
    pub sensor_source: &'static str,
    /// What the sensor feed reported at the end (the replay's counts, skipped messages, the recording's end).
    pub sensor_report: Option<String>,
    pub imu_samples: u64,
    pub lidar_frames: u64,
    pub odom_poses: u64,
    pub odom_skipped: u64,
    /// The Gaussian map thread (`gs.enabled`).
    pub gaussian_map: Option<GsSummary>,
    pub log_messages: u64,
    pub log_dropped: u64,
    pub ros_dropped: u64,
    pub events: Vec<Event>,
    pub timing: BTreeMap<&'static str, super::timing::ModuleStats>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Ramp,
    Walk,
    Stopping,
    Settle,
    Faulted,
    Done,
}

impl Phase {
    fn name(self) -> &'static str {
        match self {
            Phase::Ramp => "ramp",
            Phase::Walk => "walk",
            Phase::Stopping => "stopping",
            Phase::Settle => "settle",
            Phase::Faulted => "faulted",
            Phase::Done => "done",
        }
    }
}

/// A smooth (smoothstep) move between two postures at most `speed` fast, at least `min_time` long.
struct Ramp {
    from: JointVector,
    to: JointVector,
    k: usize,
    n: usize,
}

impl Ramp {
    fn new(from: JointVector, to: JointVector, speed: f64, min_time: f64, dt: f64) -> Ramp {
        let dist = Joint::ALL.iter().map(|j| (to[*j] - from[*j]).abs()).fold(0.0, f64::max);
        let time = min_time.max(1.5 * dist / speed);
        Ramp { from, to, k: 0, n: (time / dt).ceil().max(1.0) as usize }
    }

    fn next(&mut self) -> (JointVector, bool) {
        self.k = (self.k + 1).min(self.n);
        let s = self.k as f64 / self.n as f64;
        (self.from.lerp(&self.to, s * s * (3.0 - 2.0 * s)), self.k >= self.n)
    }
}

fn joint_names() -> Vec<String> {
    Joint::ALL.iter().map(|j| j.name().to_string()).collect()
}

fn tf(stamp: Stamp, parent: &str, child: &str, t: &Isometry3<f64>) -> gm::TransformStamped {
    gm::TransformStamped { header: header(stamp, parent), child_frame_id: child.into(), transform: transform_to_ros(t) }
}

/// Outputs of all threads: the log and ROS 2.
#[derive(Clone)]
struct Out {
    log: LogSender,
    ros: RosSender,
}

impl Out {
    fn log<M: RosMessage>(&self, topic: &'static str, stamp: Stamp, m: &M) {
        self.log.write(topic, stamp, m);
    }
}

fn event(events: &mut Vec<Event>, out: &Out, stamp: Stamp, t: f64, kind: &'static str, detail: String) {
    match kind {
        "command_refused" | "safety_trip" | "watchdog" => tracing::warn!("{kind} at t = {t:.2} s: {detail}"),
        _ => tracing::info!("{kind} at t = {t:.2} s: {detail}"),
    }
    let e = Event { t, kind, detail };
    let text = serde_json::to_string(&e).unwrap_or_default();
    out.log("/runtime/events", stamp, &std_msgs::String { data: text });
    events.push(e);
}

/// The sensor thread's input and handle (it returns the IMU samples and LiDAR frames it made, and the feed's report).
type SensorThread = (Sender<PoseSample>, JoinHandle<Result<(u64, u64, Option<String>)>>);

/// What the loop runs on: its clock, the bus, the simulated bus (for faults) and the faults to inject.
type Plant = (Box<dyn Clock>, Box<dyn ServoBus>, Option<SharedBus>, Vec<FaultAt>);

struct Threads {
    sensors: Option<SensorThread>,
    /// Returns the poses, the skipped frames and the images the map could not place.
    odom: Option<JoinHandle<(u64, u64, u64)>>,
    gs: Option<GsThread>,
}

fn start_sensors(
    mut feed: Box<dyn SensorFeed>,
    odom_tx: Option<Sender<SensorEvent>>,
    out: Out,
    stride: u32,
    blocking: bool,
) -> Result<SensorThread> {
    let (tx, rx) = bounded::<PoseSample>(256);
    let h = std::thread::Builder::new()
        .name("sensors".into())
        .spawn(move || {
            let (mut n_imu, mut n_lidar) = (0u64, 0u64);
            for s in rx.iter() {
                feed.push(s, &mut |e| {
                    // The odometry gets exactly what the log keeps (decoded back from the logged message), so a
                    // replay from the log feeds it bit for bit the same input.
                    let e = match e {
                        SensorEvent::Imu(imu) => {
                            n_imu += 1;
                            let m = imu.to_ros();
                            out.log("/imu/data", imu.stamp, &m);
                            let back = ImuSample::from_ros(&m);
                            out.ros.send(RosOut::Imu(Box::new(m)));
                            SensorEvent::Imu(back)
                        }
                        SensorEvent::Camera(c) => {
                            let image = c.image.to_ros();
                            out.log("/camera/image_raw", c.image.stamp, &image);
                            let info = c.intrinsics.to_camera_info(c.image.stamp, &c.image.frame_id);
                            out.log("/camera/camera_info", c.image.stamp, &info);
                            out.ros.send_camera(CameraOut { image, info });
                            SensorEvent::Camera(c)
                        }
                        SensorEvent::Lidar(f) => {
                            n_lidar += 1;
                            let full = f.to_pointcloud2();
                            let end = f.time_span().map_or(f.stamp, |s| s.1);
                            out.log("/livox/lidar", end, &full);
                            let down = msgs::LidarFrame {
                                stamp: f.stamp,
                                frame_id: f.frame_id.clone(),
                                points: f.points.iter().step_by(stride as usize).copied().collect(),
                            }
                            .to_pointcloud2();
                            out.log("/lidar/points", end, &down);
                            out.ros.send(RosOut::Points(down));
                            match msgs::LidarFrame::from_pointcloud2(&full) {
                                Ok(back) => SensorEvent::Lidar(Arc::new(back)),
                                Err(e) => {
                                    tracing::warn!("LiDAR frame at {}: {e}", f.stamp);
                                    return;
                                }
                            }
                        }
                    };
                    if let Some(tx) = &odom_tx {
                        if blocking {
                            let _ = tx.send(e);
                        } else {
                            let _ = tx.try_send(e);
                        }
                    }
                });
            }
            Ok((n_imu, n_lidar, feed.report()))
        })
        .context("starting the sensor thread")?;
    Ok((tx, h))
}

fn start_odometry(
    mut odo: Odometry,
    rx: Receiver<SensorEvent>,
    out: Out,
    mut gs: Option<GsPlacer>,
) -> Result<JoinHandle<(u64, u64, u64)>> {
    std::thread::Builder::new()
        .name("odometry".into())
        .spawn(move || {
            for e in rx.iter() {
                match e {
                    SensorEvent::Imu(s) => odo.push_imu(&s),
                    SensorEvent::Camera(c) => {
                        if let Some(g) = &mut gs {
                            g.on_camera(c);
                        }
                    }
                    SensorEvent::Lidar(f) => {
                        if let Some(p) = odo.push_lidar(&f) {
                            if let Some(g) = &mut gs {
                                g.on_pose(p.stamp, &p.t_odom_base, |c, r| odo.map_points_near(c, r));
                            }
                            let m = odometry::to_ros(&p);
                            out.log("/odom", p.stamp, &m);
                            let t =
                                tf2_msgs::TFMessage { transforms: vec![tf(p.stamp, "odom", "base", &p.t_odom_base)] };
                            out.log("/tf", p.stamp, &t);
                            out.ros.send(RosOut::Odom(Box::new(m)));
                            out.ros.send(RosOut::Tf(t));
                        }
                    }
                }
            }
            (odo.poses, odo.skipped, gs.map_or(0, |g| g.unplaced()))
        })
        .context("starting the odometry thread")
}

/// Runs the robot until the duration ends, a stop is requested, or a fault ends the walk and the stop follows.
pub fn run(opts: RunOptions) -> Result<RunSummary> {
    let cfg = &opts.cfg;
    let model = RobotModel::load(&cfg.files.robot).with_context(|| format!("robot {}", cfg.files.robot.display()))?;
    let mut gcfg = GaitConfig::load(&cfg.files.gait).with_context(|| format!("gait {}", cfg.files.gait.display()))?;
    gcfg.preview.control_rate_hz = cfg.control.rate_hz;
    // Checked before the bus opens: limits the gait cannot honour are refused before any motion.
    let mut walker = OnlineWalker::new(&model, &gcfg, cfg.command).context("the command limits were refused")?;
    let dt = walker.dt();
    let dt_ns = (dt * 1e9).round() as i64;
    for (t, c) in &opts.script {
        OnlineWalker::check_command(&cfg.command, c).with_context(|| format!("--cmd at {t} s"))?;
    }

    // The bus and the clock.
    let simulated = !matches!(opts.source, BusSource::Open(_));
    let mut physics: Option<hil_sim::SharedRobot> = None;
    let (clock, mut bus, sim_bus, mut faults): Plant = match opts.source {
        BusSource::Sim { faults } => {
            let clock = SimClock::new(cfg.clock.sim_speed);
            let sc = SimBusConfig {
                servos: 18,
                baud: 1_000_000,
                return_delay_us: Some(cfg.sim.return_delay_us),
                pacing: true,
            };
            let shared = hil_sim::shared_bus(&sc, &ServoParams::default());
            let bc = BusConfig {
                return_delay: std::time::Duration::from_micros(cfg.sim.return_delay_us as u64),
                // The driver's early-reply check compares wall instants; on simulated time replies arrive at once.
                enforce_wire_time: false,
                ..BusConfig::default()
            };
            let bus = Bus::new(sim_clock_transport(shared.clone(), clock.clone(), &bc), bc);
            (Box::new(clock), Box::new(bus), Some(shared), faults)
        }
        BusSource::Physics { faults, config } => {
            let pcfg = hil_sim::PhysicsConfig::load(&config)
                .with_context(|| format!("physics config {}", config.display()))?;
            let scfg = hil_sim::sensors::SensorsConfig::load(&cfg.sim.sensors)?;
            let sc = SimBusConfig { servos: 18, baud: 1_000_000, return_delay_us: Some(0), pacing: true };
            let robot = hil_sim::PhysicsRobot::new(&model, &pcfg, &sc, &scfg.imu, &walker.initial_posture())
                .context("building the physics robot")?
                .shared();
            physics = Some(robot.clone());
            let bus = Bus::new(hil_sim::PhysicsTransport::new(robot.clone()), hil_sim::PhysicsTransport::bus_config());
            (Box::new(PhysicsClock::new(robot, cfg.clock.sim_speed)), Box::new(bus), None, faults)
        }
        BusSource::Open(bus) => (Box::new(WallClock::new()), bus, None, Vec::new()),
    };
    faults.sort_by(|a, b| a.t.total_cmp(&b.t));
    let t0 = clock.now();
    let physics_start = physics.as_ref().map(|r| hil_sim::physics::lock(r).t_world_base());

    // The sensor feed first: a recording that cannot be played is refused before the log or any motion starts.
    let mut t_world_odom = Isometry3::identity();
    let feed: Option<Box<dyn SensorFeed>> = match (&opts.sensors_from, simulated) {
        (Some(bag), _) => {
            let b = BagSensors::open(bag, opts.sensors_start, cfg.gs.enabled)?;
            tracing::info!(
                "sensors: replaying {} ({} and {})",
                bag.display(),
                b.lidar_topic(),
                super::sensors::IMU_TOPIC
            );
            Some(Box::new(b))
        }
        (None, true) => {
            let camera = cfg.sim.camera || cfg.gs.enabled;
            let mut sim =
                SensorSim::new(&cfg.sim.sensors, &cfg.sim.world, &model, cfg.sim.seed, cfg.sim.lidar, camera, dt)?;
            if physics.is_some() {
                sim.use_external_imu();
            }
            t_world_odom = sim.t_world_odom();
            Some(Box::new(sim))
        }
        (None, false) => None,
    };
    let sensor_source = match (&opts.sensors_from, &feed) {
        (Some(_), _) => "replay",
        (None, Some(_)) => "sim",
        (None, None) => "none",
    };
    // Threads: log, ROS 2, odometry, sensors.
    let logger = match &opts.log {
        Some(path) => Some(start_log(path, cfg, &opts.cfg_text, simulated, opts.sensors_from.as_deref())?),
        None => None,
    };
    let mut log = logger.as_ref().map_or_else(LogSender::none, |l| l.sender());
    log.blocking = simulated;
    let (cmd_tx, cmd_rx) = bounded::<gm::Twist>(64);
    let ros = if opts.ros && cfg.ros.enabled {
        Some(RosBridge::start(cfg.ros.domain_id, cfg.ros.localhost_only, cmd_tx).context("starting ROS 2")?)
    } else {
        None
    };
    let out = Out { log, ros: ros.as_ref().map_or_else(RosSender::none, |r| r.sender()) };
    let mut threads = Threads { sensors: None, odom: None, gs: None };
    if let Some(feed) = feed {
        let odom_tx = if cfg.odometry.enabled {
            let odo = Odometry::new(cfg.files.lio.as_deref(), model.t_base_imu(), model.t_base_lidar())?;
            let (tx, rx) = bounded::<SensorEvent>(1024);
            let placer = if cfg.gs.enabled {
                let o = out.clone();
                let (placer, thread) = gaussian::start(
                    &model,
                    cfg.files.gs.as_deref(),
                    cfg.gs.scale,
                    cfg.gs.every,
                    cfg.gs.map_out.clone(),
                    simulated,
                    move |stamp, pose| {
                        o.log("/gs/camera_pose", stamp, &pose);
                        o.ros.send(RosOut::GsPose(pose));
                    },
                )?;
                threads.gs = Some(thread);
                Some(placer)
            } else {
                None
            };
            threads.odom = Some(start_odometry(odo, rx, out.clone(), placer)?);
            Some(tx)
        } else {
            None
        };
        threads.sensors = Some(start_sensors(feed, odom_tx, out.clone(), cfg.ros.lidar_stride, simulated)?);
    }

    // Static transforms once.
    let statics = tf2_msgs::TFMessage {
        transforms: vec![
            tf(t0, "base", "lidar", &model.t_base_lidar()),
            tf(t0, "base", "imu", &model.t_base_imu()),
            tf(t0, "world", "odom", &t_world_odom),
        ],
    };
    out.log("/tf_static", t0, &statics);
    out.ros.send(RosOut::TfStatic(statics));

    let ids: Vec<u8> = Joint::ALL.iter().map(|j| model.joint(*j).servo_id).collect();
    let names = joint_names();
    let mut monitor = ServoMonitor::new(ids.len(), cfg.safety.max_missed_replies);
    let mut watchdog = Watchdog::new(&cfg.safety);
    let mut limiter = Limiter::new(&model, cfg.safety.max_joint_speed, dt);
    let mut timing = Timing::default();
    let mut events: Vec<Event> = Vec::new();
    let (mut accepted, mut refused, mut read_errors) = (0u64, 0u64, 0u64);

    // Every servo must answer before anything moves.
    let first = bus.sync_read_state(&ids, StateFields::Full).context("reading the servos before moving")?;
    let mut q_meas = JointVector::ZERO;
    for (j, (id, r)) in Joint::ALL.iter().zip(first) {
        let s = r.with_context(|| format!("before moving, every servo must answer: servo {id} ({})", j.name()))?;
        let steps = u16::try_from(s.position).with_context(|| format!("servo {id}: position {}", s.position))?;
        q_meas[*j] = model.steps_to_angle(*j, steps)?;
    }
    for &id in &ids {
        bus.torque(id, servo_ctl::TorqueMode::On).with_context(|| format!("servo {id}: torque on"))?;
    }
    let q_start = model.clamp_to_limits(&q_meas);
    limiter.reset(&q_start);
    let mut ramp = Ramp::new(q_start, walker.initial_posture(), cfg.safety.settle_speed, cfg.control.crouch_time_s, dt);
    let standing_pelvis = walker.clone().next_tick().map(|t| t.pelvis).context("the walker's first tick")?;

    let mut phase = Phase::Ramp;
    let mut stopped_by: &'static str = "duration";
    let mut trip: Option<Trip> = None;
    let mut last_tick: Option<GaitTick> = None;
    let mut target = q_start;
    let mut walk_start: Option<Stamp> = None;
    let mut stop_started: Option<Stamp> = None;
    let mut script = opts.script.clone();
    script.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut script = script.into_iter().peekable();
    let mut faults = faults.into_iter().peekable();
    let mut next_report = cfg.log.timing_interval_s;
    let mut pelvis = standing_pelvis;
    let mut k: i64 = 0;
    // Closed loop from gait.toml [balance], as `humanoid walk` does: gyro feedback on the physics twin (whose IMU is
    // the robot's; a recording's IMU is not, and the robot's IMU driver comes later), the servo-lag feed-forward on
    // every walking robot.
    let mut balance = (physics.is_some() && gcfg.balance.has_feedback() && opts.sensors_from.is_none())
        .then(|| gait::Balance::new(&gcfg.balance));
    let mut lead = (gcfg.balance.servo_lead_s > 0.0).then(|| gait::ServoLead::new(gcfg.balance.servo_lead_s));

    loop {
        let slot = t0.add_nanos(k * dt_ns);
        clock.sleep_until(slot);
        let stamp = slot;
        let t = stamp.secs_since(t0);
        timing.ticks += 1;

        // Injected faults (simulation).
        while let Some(f) = faults.next_if(|f| f.t <= t) {
            if let Some(b) = &sim_bus {
                f.apply(&mut hil_sim::link::lock(b));
            }
            if let Some(r) = &physics {
                f.apply(hil_sim::physics::lock(r).bus_mut());
            }
            event(&mut events, &out, stamp, t, "fault_injected", format!("{f:?}"));
        }

        // 1. Read.
        let fields =
            if k % cfg.control.full_status_every as i64 == 0 { StateFields::Full } else { StateFields::Motion };
        let states = timing.time("read", || bus.sync_read_state(&ids, fields));
        let mut new_trip: Option<Trip> = None;
        let mut status = Vec::with_capacity(ids.len());
        match states {
            Ok(states) => {
                for (i, (id, r)) in states.iter().enumerate() {
                    if let Some(tr) = monitor.observe(i, *id, r) {
                        new_trip.get_or_insert(tr);
                    }
                    match r {
                        Ok(s) => {
                            if let Ok(steps) = u16::try_from(s.position)
                                && let Ok(q) = model.steps_to_angle(Joint::ALL[i], steps)
                            {
                                q_meas[Joint::ALL[i]] = q;
                            }
                            status.push(serde_json::json!({"id": id, "pos": s.position, "speed": s.speed,
                                "load": s.load, "voltage": s.voltage, "temp": s.temperature}));
                        }
                        Err(e) => {
                            read_errors += 1;
                            status.push(serde_json::json!({"id": id, "error": e.to_string()}));
                        }
                    }
                }
            }
            Err(e) => {
                new_trip = Some(Trip::Bus { detail: e.to_string() });
            }
        }

        // 2. Stop requests and commands.
        let signals = opts.stop.load(Ordering::SeqCst);
        let duration_over = opts.duration.is_some_and(|d| t >= d);
        if (signals > 0 || duration_over) && matches!(phase, Phase::Ramp | Phase::Walk) {
            stopped_by = if signals > 0 { "signal" } else { "duration" };
            event(&mut events, &out, stamp, t, "stop_requested", stopped_by.into());
            if phase == Phase::Ramp {
                phase = Phase::Done;
            } else {
                let _ = walker.set_command(WalkCommand::STOP);
                phase = Phase::Stopping;
                stop_started = Some(stamp);
            }
        }
        if signals >= 2 && !matches!(phase, Phase::Done) {
            event(&mut events, &out, stamp, t, "stop_now", "second signal: holding where it is".into());
            phase = Phase::Done;
        }
        let walk_t = walk_start.map(|w| stamp.secs_since(w));
        let mut incoming: Vec<(WalkCommand, &'static str)> = Vec::new();
        while let Some((_, c)) = script.next_if(|(ts, _)| walk_t.is_some_and(|w| *ts <= w)) {
            incoming.push((c, "script"));
        }
        while let Ok(tw) = cmd_rx.try_recv() {
            out.log("/cmd_walk", stamp, &tw);
            incoming.push((WalkCommand { forward_speed: tw.linear.x, lateral_step: tw.linear.y }, "/cmd_walk"));
        }
        for (c, from) in incoming {
            if phase != Phase::Walk {
                refused += 1;
                let why = format!("{from} {c:?} refused: the walk is {}", phase.name());
                event(&mut events, &out, stamp, t, "command_refused", why);
                continue;
            }
            match walker.set_command(c) {
                Ok(()) => {
                    accepted += 1;
                    event(&mut events, &out, stamp, t, "command", format!("{from} {c:?}"));
                }
                Err(e) => {
                    refused += 1;
                    event(&mut events, &out, stamp, t, "command_refused", format!("{from}: {e}"));
                }
            }
        }

        // 3. Safety: a trip ends the walk at once.
        if let Some(tr) = new_trip
            && trip.is_none()
            && !matches!(phase, Phase::Done)
        {
            event(&mut events, &out, stamp, t, "safety_trip", tr.to_string());
            trip = Some(tr);
            phase = Phase::Faulted;
            ramp = match (cfg.safety.on_fault, &last_tick) {
                (FaultAction::Crouch, Some(lt)) => match walker.settle_posture(lt) {
                    Ok(q) => Ramp::new(target, q, cfg.safety.settle_speed, 1.0, dt),
                    Err(_) => Ramp::new(target, target, 1.0, dt, dt),
                },
                (FaultAction::Crouch, None) => Ramp::new(target, target, 1.0, dt, dt),
                (FaultAction::Hold, _) => Ramp::new(target, target, 1.0, dt, dt),
            };
        }

        // The physics IMU's samples since the last tick: the balance feedback's gyro now, the sensors' later.
        let tick_imu = physics.as_ref().map(|r| hil_sim::physics::lock(r).take_imu()).unwrap_or_default();

        // 4. Targets.
        let mut gait_tick: Option<GaitTick> = None;
        let t_gait = std::time::Instant::now();
        match phase {
            Phase::Ramp => {
                let (q, done) = ramp.next();
                target = q;
                if done {
                    phase = Phase::Walk;
                    walk_start = Some(stamp);
                    event(&mut events, &out, stamp, t, "walk_ready", "in the crouch: commands are taken".into());
                }
            }
            Phase::Walk | Phase::Stopping => match walker.next_tick() {
                Ok(tick) => {
                    target = match &mut lead {
                        Some(l) => model.clamp_to_limits(&l.apply(&tick.q, dt)),
                        None => tick.q,
                    };
                    if let Some(b) = &mut balance
                        && !tick_imu.is_empty()
                    {
                        let q = b.apply(&target, tick_imu.iter().map(|s| s.angular_velocity), dt, tick.support);
                        target = model.clamp_to_limits(&q);
                    }
                    pelvis = tick.pelvis;
                    if phase == Phase::Stopping {
                        let waited = stop_started.map_or(0.0, |s| stamp.secs_since(s));
                        if walker.is_standing() || waited > cfg.safety.stop_timeout_s {
                            let settle = walker.settle_posture(&tick).unwrap_or(tick.q);
                            ramp = Ramp::new(tick.q, settle, cfg.safety.settle_speed, 0.5, dt);
                            phase = Phase::Settle;
                        }
                    }
                    last_tick = Some(tick.clone());
                    gait_tick = Some(tick);
                }
                Err(e) => {
                    let tr = Trip::Gait { detail: e.to_string() };
                    event(&mut events, &out, stamp, t, "safety_trip", tr.to_string());
                    trip = Some(tr);
                    phase = Phase::Faulted;
                    ramp = Ramp::new(target, target, 1.0, dt, dt);
                }
            },
            Phase::Settle => {
                let (q, done) = ramp.next();
                target = q;
                if done {
                    phase = Phase::Done;
                }
            }
            Phase::Faulted => {
                target = ramp.next().0;
                // After a fault the robot holds until the run is stopped (signal or duration).
                if signals > 0 || duration_over {
                    phase = Phase::Done;
                }
            }
            Phase::Done => {}
        }
        timing.record("gait", t_gait.elapsed().as_secs_f64() * 1e6);

        // 5. Limit and write.
        let sent = limiter.apply(&target);
        let write = timing.time("write", || -> Result<()> {
            let steps = model.angles_to_steps(&sent)?;
            let goals: Vec<Goal> = ids.iter().zip(steps).map(|(&id, s)| Goal::position(id, s as i32)).collect();
            bus.sync_write_goals(&goals)?;
            Ok(())
        });
        if let Err(e) = write
            && trip.is_none()
        {
            let tr = Trip::Bus { detail: format!("{e:#}") };
            event(&mut events, &out, stamp, t, "safety_trip", tr.to_string());
            trip = Some(tr);
            phase = Phase::Faulted;
            ramp = Ramp::new(target, target, 1.0, dt, dt);
        }

        // 6. Outputs.
        let t_pub = std::time::Instant::now();
        let publish_state = k % cfg.ros.state_every as i64 == 0;
        let js = sensor_msgs::JointState {
            header: header(stamp, ""),
            name: names.clone(),
            position: q_meas.as_array().to_vec(),
            velocity: Vec::new(),
            effort: Vec::new(),
        };
        let jt = sensor_msgs::JointState { position: sent.as_array().to_vec(), ..js.clone() };
        out.log("/joint_states", stamp, &js);
        out.log("/joint_targets", stamp, &jt);
        out.log("/servo/status", stamp, &std_msgs::String { data: serde_json::Value::Array(status).to_string() });
        let head = model.t_base_head(q_meas[Joint::HeadPan], q_meas[Joint::HeadTilt]);
        let mut transforms =
            vec![tf(stamp, "base", "head", &head), tf(stamp, "head", "camera", &model.t_head_camera())];
        for (side, name) in [(Side::Left, "l_foot"), (Side::Right, "r_foot")] {
            transforms.push(tf(stamp, "base", name, &model.t_base_foot(side, &q_meas)));
        }
        let tfm = tf2_msgs::TFMessage { transforms };
        out.log("/tf", stamp, &tfm);
        if let Some(g) = &gait_tick {
            let pt = |x: f64, y: f64, z: f64| gm::PointStamped {
                header: header(stamp, "odom"),
                point: gm::Point { x, y, z },
            };
            let (zmp, com) = (pt(g.zmp.x, g.zmp.y, 0.0), pt(g.com.x, g.com.y, g.com.z));
            out.log("/gait/zmp", stamp, &zmp);
            out.log("/gait/com", stamp, &com);
            if publish_state {
                out.ros.send(RosOut::Zmp(zmp));
                out.ros.send(RosOut::Com(com));
            }
        }
        if publish_state {
            out.ros.send(RosOut::JointStates(js));
            out.ros.send(RosOut::Tf(tfm));
        }
        if simulated {
            let clk = rosgraph_msgs::Clock { clock: stamp.to_ros() };
            out.log("/clock", stamp, &clk);
            out.ros.send(RosOut::Clock(clk));
        }
        if let Some((tx, _)) = &threads.sensors {
            let (t_world_base, imu) = match &physics {
                Some(r) => (t_world_odom * hil_sim::physics::lock(r).t_world_base(), tick_imu),
                None => {
                    (t_world_odom * Isometry3::from_parts(Translation3::from(pelvis), Default::default()), Vec::new())
                }
            };
            let pose = PoseSample { stamp, t_world_base, joints: q_meas, imu };
            // Simulated time waits for the sensors; the robot's loop never does (a full queue drops the tick).
            if simulated {
                let _ = tx.send(pose);
            } else {
                let _ = tx.try_send(pose);
            }
        }
        if let Some(r) = &physics
            && hil_sim::physics::lock(r).fallen()
            && trip.is_none()
        {
            let tr = Trip::Fell;
            event(&mut events, &out, stamp, t, "safety_trip", tr.to_string());
            trip = Some(tr);
            phase = Phase::Faulted;
            ramp = Ramp::new(target, target, 1.0, dt, dt);
        }
        timing.record("publish", t_pub.elapsed().as_secs_f64() * 1e6);

        // 7. Deadline and watchdog.
        let late = clock.now() - slot.add_nanos(dt_ns);
        if late > 0 {
            timing.deadline_misses += 1;
        }
        if let Some(tr) = watchdog.observe(late)
            && trip.is_none()
            && !matches!(phase, Phase::Done)
        {
            event(&mut events, &out, stamp, t, "safety_trip", tr.to_string());
            trip = Some(tr);
            phase = Phase::Faulted;
            ramp = Ramp::new(target, target, 1.0, dt, dt);
        }
        if t >= next_report {
            let r = timing.report(t);
            out.log("/runtime/timing", stamp, &std_msgs::String { data: serde_json::to_string(&r)? });
            next_report += cfg.log.timing_interval_s;
        }
        k += 1;
        // Skip the slots a long tick overran instead of bursting to catch up.
        let now = clock.now();
        if now > t0.add_nanos(k * dt_ns) {
            k = ((now - t0) + dt_ns - 1) / dt_ns;
        }
        if phase == Phase::Done {
            break;
        }
    }

    // Wind down: the threads drain in order (sensors → odometry → ROS, log).
    let end = clock.now();
    let (mut imu_n, mut lidar_n, mut odom_n, mut odom_skip) = (0, 0, 0, 0);
    let mut sensor_report = None;
    if let Some((tx, h)) = threads.sensors.take() {
        drop(tx);
        if let Ok(Ok((a, b, r))) = h.join() {
            (imu_n, lidar_n, sensor_report) = (a, b, r);
        }
    }
    let mut unplaced = 0;
    if let Some(h) = threads.odom.take()
        && let Ok((a, b, c)) = h.join()
    {
        (odom_n, odom_skip, unplaced) = (a, b, c);
    }
    let gaussian_map = match threads.gs.take() {
        Some(g) => match g.finish(unplaced) {
            Ok(s) => Some(s),
            Err(e) => {
                tracing::error!("Gaussian map: {e:#}");
                None
            }
        },
        None => None,
    };
    let ros_dropped = out.ros.dropped();
    if let Some(r) = ros {
        r.stop();
    }
    let dist =
        last_tick.as_ref().map_or((0.0, 0.0), |t| (t.pelvis.x - standing_pelvis.x, t.pelvis.y - standing_pelvis.y));
    let measured_distance_m = match (&physics, physics_start) {
        (Some(r), Some(s0)) => {
            let d = (s0.inverse() * hil_sim::physics::lock(r).t_world_base()).translation.vector;
            Some([d.x, d.y])
        }
        _ => None,
    };
    let mut summary = RunSummary {
        simulated,
        rate_hz: cfg.control.rate_hz,
        ticks: timing.ticks,
        duration_s: end.secs_since(t0),
        walk_s: walk_start.map_or(0.0, |w| end.secs_since(w)),
        steps: walker.steps_started(),
        distance_x_m: dist.0,
        distance_y_m: dist.1,
        measured_distance_m,
        deadline_misses: timing.deadline_misses,
        worst_late_ms: watchdog.worst_late_ns as f64 * 1e-6,
        read_errors,
        targets_clamped: limiter.clamped,
        targets_rate_limited: limiter.rate_limited,
        commands_accepted: accepted,
        commands_refused: refused,
        safety_trip: trip,
        stopped_by,
        final_phase: if last_tick.as_ref().is_some_and(|t| t.support != Support::Double) { "swing" } else { "double" },
        sensor_source,
        sensor_report,
        imu_samples: imu_n,
        lidar_frames: lidar_n,
        odom_poses: odom_n,
        odom_skipped: odom_skip,
        gaussian_map,
        log_messages: 0,
        log_dropped: out.log.dropped(),
        ros_dropped,
        events,
        timing: timing.totals(),
    };
    drop(out);
    if let Some(l) = logger {
        let mut meta = BTreeMap::new();
        meta.insert("summary_json".to_string(), serde_json::to_string(&summary)?);
        summary.log_messages = l.finish(meta)?;
    }
    Ok(summary)
}

fn start_log(
    path: &std::path::Path,
    cfg: &RuntimeConfig,
    cfg_text: &str,
    simulated: bool,
    sensors_from: Option<&std::path::Path>,
) -> Result<Logger> {
    let read = |p: &std::path::Path| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
    let mut attachments: Vec<Attachment> = vec![
        ("config/host.toml".into(), "application/toml".into(), cfg_text.as_bytes().to_vec()),
        ("config/robot.toml".into(), "application/toml".into(), read(&cfg.files.robot)?),
        ("config/gait.toml".into(), "application/toml".into(), read(&cfg.files.gait)?),
    ];
    if let Some(p) = &cfg.files.lio {
        attachments.push(("config/lio.toml".into(), "application/toml".into(), read(p)?));
    }
    if simulated && sensors_from.is_none() {
        attachments.push(("config/sensors.toml".into(), "application/toml".into(), read(&cfg.sim.sensors)?));
        attachments.push(("config/world.toml".into(), "application/toml".into(), read(&cfg.sim.world)?));
    }
    let model = RobotModel::load(&cfg.files.robot)?;
    let iso = |t: &Isometry3<f64>| {
        let v = t.translation.vector;
        let q = t.rotation;
        format!("{} {} {} {} {} {} {}", v.x, v.y, v.z, q.i, q.j, q.k, q.w)
    };
    let calibration = BTreeMap::from([
        ("t_base_lidar".to_string(), iso(&model.t_base_lidar())),
        ("t_base_imu".to_string(), iso(&model.t_base_imu())),
        ("t_head_camera".to_string(), iso(&model.t_head_camera())),
        ("format".to_string(), "x y z qx qy qz qw (T_a_b maps b into a)".to_string()),
    ]);
    let mut run = BTreeMap::from([
        ("source".to_string(), if simulated { "sim" } else { "robot" }.to_string()),
        ("config_json".to_string(), serde_json::to_string(cfg)?),
        ("version".to_string(), env!("CARGO_PKG_VERSION").to_string()),
    ]);
    if let Some(p) = sensors_from {
        run.insert("sensors_from".to_string(), p.display().to_string());
    }
    let metadata = BTreeMap::from([("calibration".to_string(), calibration), ("run".to_string(), run)]);
    Logger::start(
        path,
        cfg.log.chunk_kib * 1024,
        std::time::Duration::from_secs_f64(cfg.log.flush_interval_s),
        attachments,
        metadata,
    )
}
