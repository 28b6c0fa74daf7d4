//! A run: the plant, the threads around the loop, the [`Runtime`] ticked until it is done, and what the run reports.
//! `humanoid run` and `humanoid walk` are both a session; they differ in their gait ([`GaitMode`]), what follows a
//! trip ([`AfterTrip`]) and what they print.
//!
//! Beside the loop, on their own threads and linked by bounded queues: the sensors (simulated, or played from a
//! recording), the odometry, the Gaussian map, the online recalibration, the ROS 2 bridge and the log writer. In
//! simulation the queues block (the loop waits for the sensors: nothing is lost and runs are deterministic); on the
//! robot they never block the loop (a full queue drops and counts).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::thread::JoinHandle;

use anyhow::{Context, Result, bail};
use crossbeam_channel::{Receiver, Sender, bounded};
use gait::{GaitConfig, GaitGenerator, GaitTick, OnlineWalker, WalkCommand};
use kinematics::{Joint, JointVector, RobotModel, Side};
use msgs::convert::{header, transform_to_ros};
use msgs::ros::{geometry_msgs as gm, rosgraph_msgs, sensor_msgs, std_msgs, tf2_msgs};
use msgs::{ImuSample, RosMessage, Stamp, TopicDef, frames, topics};
use nalgebra::{Isometry3, Translation3};

use super::calibration::{self, Bracket};
use super::config::{ApplyMode, RuntimeConfig};
use super::config::{CameraDriver, ImuDriver, LidarDriver};
use super::control::{AfterTrip, Event, GaitSource, Runtime, StopReason, TickInput, TickReport};
use super::devices::{DeviceSensors, RobotImu};
use super::fall::FallCause;
use super::faults::FaultAt;
use super::gaussian::{self, GsPlacer, GsSummary, GsThread};
use super::log::{Attachment, LogSender, Logger};
use super::odometry::{self, Odometry};
use super::plant::{BusPlant, PhysicsPlant, Plant, PlantKind, Push, SimPlant, Truth};
use super::recal::{self, RecalSummary, RecalThread};
use super::safety::Trip;
use super::sensors::{BagSensors, PoseSample, SensorEvent, SensorFeed, SensorSim};
use crate::configs::ConfigText;
use crate::ros::{CameraOut, RosBridge, RosOut, RosSender};

/// Where the servos are.
pub enum BusSource {
    /// The simulated robot in-process on simulated time.
    Sim,
    /// The simulated robot as a rigid-body multibody (hil_sim::physics) on its simulated time.
    Physics { config: ConfigText, push: Option<Push> },
    /// An open bus (a port) on the wall clock, and whatever must live as long as it.
    Open { bus: Box<dyn servo_ctl::ServoBus>, keep: Option<Box<dyn std::any::Any>> },
}

/// Where the targets come from.
pub enum GaitMode {
    /// The online walker, steered by `/cmd_walk` and these commands at walk times [s].
    Online { script: Vec<(f64, WalkCommand)> },
    /// A fixed footstep plan (`humanoid walk`).
    Plan,
}

/// Everything a run needs.
pub struct RunOptions {
    pub cfg: RuntimeConfig,
    pub cfg_text: String,
    pub model: RobotModel,
    /// The robot model's TOML (attached to the log: `humanoid replay` rebuilds the model from it).
    pub robot_text: String,
    pub gait_cfg: GaitConfig,
    pub gait_mode: GaitMode,
    pub source: BusSource,
    /// Faults injected into the simulation (servos, camera bracket, IMU).
    pub faults: Vec<FaultAt>,
    pub after_trip: AfterTrip,
    /// The gyro feedback (used when the plant has the robot's IMU); `None`: off.
    pub balance: Option<gait::BalanceConfig>,
    pub duration: Option<f64>,
    pub log: Option<PathBuf>,
    /// Stop requests (signals) counted by the caller's handler: 1 = safe stop, 2 = stop now.
    pub stop: Arc<AtomicU32>,
    pub ros: bool,
    /// Simulate the sensors (LiDAR, camera, IMU) in simulation; a walk without odometry leaves them off.
    pub sensors: bool,
    /// Play the sensors of this recording (from `sensors_start` seconds into it) instead of simulating them.
    pub sensors_from: Option<PathBuf>,
    pub sensors_start: f64,
    /// Keep every tick's record in memory (a walk's summary and plot).
    pub keep_records: bool,
}

/// What one tick leaves for a walk's summary and plot.
#[derive(Debug, Clone)]
pub struct TickRecord {
    pub t: f64,
    pub sent: Option<JointVector>,
    /// Every servo answered: the measured joints.
    pub measured: Option<JointVector>,
    pub gait: Option<GaitTick>,
    pub truth: Option<Truth>,
}

/// A fall as the robot saw it, and (in simulation) as the simulator's truth had it.
#[derive(Debug, Clone, serde::Serialize)]
pub struct FallSummary {
    pub detected_at_s: Option<f64>,
    pub cause: Option<FallCause>,
    pub tilt_deg: Option<f64>,
    /// Physics only: when the simulator's truth (pelvis height or tilt, physics.toml `[fall]`) first said fallen.
    pub truth_fell_at_s: Option<f64>,
    /// Detection minus truth [ms] (negative: the IMU saw it first).
    pub delay_ms: Option<f64>,
}

/// What a run reports at its end (`--json`, and the log's `run_summary` metadata).
#[derive(Debug, Clone, serde::Serialize)]
pub struct RunSummary {
    pub plant: PlantKind,
    pub simulated: bool,
    pub rate_hz: f64,
    /// The loop ran under SCHED_FIFO (robot plants, `control.realtime_priority`).
    pub realtime: bool,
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
    /// Falls seen by the robot's IMU: `imu`, or `none` (no IMU in the loop, or `fall.enabled = false`).
    pub fall_detection: &'static str,
    pub fall: Option<FallSummary>,
    pub balance: bool,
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
    /// Online recalibration (`calib.online.enabled`).
    pub calibration: Option<RecalSummary>,
    pub log_messages: u64,
    pub log_dropped: u64,
    pub ros_dropped: u64,
    pub events: Vec<Event>,
    pub timing: BTreeMap<&'static str, super::timing::ModuleStats>,
}

/// A run's result: the summary, and the records when asked for.
pub struct RunOutput {
    pub summary: RunSummary,
    pub records: Vec<TickRecord>,
    /// The walk's start as run time [s], when it started.
    pub walk_start_s: Option<f64>,
    /// Physics: the step [s], the simulated time at the end [s], whether the push was delivered.
    pub physics: Option<(f64, f64, bool)>,
    /// The gait source (a walk's plan: its support polygons for the plot).
    pub gait: GaitSource,
}

fn tf(stamp: Stamp, parent: &str, child: &str, t: &Isometry3<f64>) -> gm::TransformStamped {
    gm::TransformStamped { header: header(stamp, parent), child_frame_id: child.into(), transform: transform_to_ros(t) }
}

/// Outputs of all threads: the log and ROS 2.
#[derive(Clone)]
pub struct Out {
    pub log: LogSender,
    pub ros: RosSender,
}

impl Out {
    pub fn log<M: RosMessage>(&self, topic: TopicDef<M>, stamp: Stamp, m: &M) {
        self.log.write(topic, stamp, m);
    }
}

fn log_events(out: &Out, stamp: Stamp, events: &[Event]) {
    for e in events {
        let text = serde_json::to_string(e).unwrap_or_default();
        out.log(topics::RUNTIME_EVENTS, stamp, &std_msgs::String { data: text });
    }
}

/// The sensor thread's input and handle (it returns the IMU samples and LiDAR frames it made, and the feed's report).
type SensorThread = (Sender<PoseSample>, JoinHandle<Result<(u64, u64, Option<String>)>>);

struct Threads {
    sensors: Option<SensorThread>,
    /// Returns the poses, the skipped frames and the images the map could not place.
    odom: Option<JoinHandle<(u64, u64, u64)>>,
    gs: Option<GsThread>,
    recal: Option<RecalThread>,
}

fn start_sensors(
    mut feed: Box<dyn SensorFeed>,
    odom_tx: Option<Sender<SensorEvent>>,
    out: Out,
    stride: u32,
    blocking: bool,
) -> Result<SensorThread> {
    // In simulation the loop waits for the sensor threads when their queues are full: short queues keep it within
    // ≈0.3 s of what the odometry, map and recalibration have seen, as on the robot, where the loop runs at wall
    // time and the threads keep up or drop.
    let (tx, rx) = bounded::<PoseSample>(if blocking { 8 } else { 256 });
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
                            out.log(topics::IMU, imu.stamp, &m);
                            let back = ImuSample::from_ros(&m);
                            out.ros.send(RosOut::Imu(Box::new(m)));
                            SensorEvent::Imu(back)
                        }
                        SensorEvent::Camera(c) => {
                            out.log.write_image(&c.image);
                            let image = c.image.to_ros();
                            let info = c.intrinsics.to_camera_info(c.image.stamp, &c.image.frame_id);
                            out.log(topics::CAMERA_INFO, c.image.stamp, &info);
                            if let Some(d) = &c.depth {
                                out.log(topics::CAMERA_DEPTH, d.stamp, &d.to_ros());
                            }
                            out.ros.send_camera(CameraOut { image, info });
                            SensorEvent::Camera(c)
                        }
                        SensorEvent::Lidar(f) => {
                            n_lidar += 1;
                            let full = f.to_pointcloud2();
                            let end = f.time_span().map_or(f.stamp, |s| s.1);
                            out.log(topics::LIDAR, end, &full);
                            let preview = msgs::LidarFrame {
                                stamp: f.stamp,
                                frame_id: f.frame_id.clone(),
                                points: f.points.iter().step_by(stride as usize).copied().collect(),
                            }
                            .to_pointcloud2();
                            out.log(topics::LIDAR_PREVIEW, end, &preview);
                            out.ros.send(RosOut::Points(preview));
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
    mut recal: Option<recal::RecalFeeder>,
) -> Result<JoinHandle<(u64, u64, u64)>> {
    std::thread::Builder::new()
        .name("odometry".into())
        .spawn(move || {
            for e in rx.iter() {
                match e {
                    SensorEvent::Imu(s) => {
                        odo.push_imu(&s);
                        if let Some(r) = &mut recal {
                            r.on_imu(&s);
                        }
                    }
                    SensorEvent::Camera(c) => {
                        if let Some(r) = &mut recal {
                            r.on_camera(c.clone());
                        }
                        if let Some(g) = &mut gs {
                            g.on_camera(c);
                        }
                    }
                    SensorEvent::Lidar(f) => {
                        if let Some(p) = odo.push_lidar(&f) {
                            // The recalibrator first: an update it makes from the images up to this pose is used
                            // by the map for those same images (in simulation it waits; see recal).
                            if let Some(r) = &mut recal {
                                r.on_pose(&p, &f);
                            }
                            if let Some(g) = &mut gs {
                                g.on_pose(p.stamp, &p.t_odom_base, |c, r| odo.map_points_near(c, r));
                            }
                            let m = odometry::to_ros(&p);
                            out.log(topics::ODOM, p.stamp, &m);
                            let t = tf2_msgs::TFMessage {
                                transforms: vec![tf(p.stamp, frames::ODOM, frames::BASE, &p.t_odom_base)],
                            };
                            out.log(topics::TF, p.stamp, &t);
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

/// Puts the loop thread under SCHED_FIFO on the robot; whether it worked.
fn promote(cfg: &RuntimeConfig, kind: PlantKind) -> bool {
    if kind.simulated() || cfg.control.realtime_priority == 0 {
        return false;
    }
    match servo_ctl::rt::promote_current_thread(cfg.control.realtime_priority) {
        Ok(()) => true,
        Err(e) => {
            tracing::warn!(
                "control loop: SCHED_FIFO priority {} refused ({e}); it runs at normal priority, so a loaded \
                 computer can make it late (run as root, give CAP_SYS_NICE, or raise the rtprio limit)",
                cfg.control.realtime_priority
            );
            false
        }
    }
}

/// Runs the robot until the duration ends, a stop is requested, the plan ends, or a trip ends the run.
pub fn run(mut opts: RunOptions) -> Result<RunOutput> {
    let source = std::mem::replace(&mut opts.source, BusSource::Sim);
    let cfg = &opts.cfg;
    let mut model = opts.model.clone();
    let mut gcfg = opts.gait_cfg.clone();
    gcfg.preview.control_rate_hz = cfg.control.rate_hz;
    if let GaitMode::Plan = opts.gait_mode {
        gcfg.preview.control_rate_hz = opts.gait_cfg.preview.control_rate_hz;
    }
    // Checked before the bus opens: a gait or limits that cannot be honoured are refused before any motion.
    let gait = match &opts.gait_mode {
        GaitMode::Online { script } => {
            let w = OnlineWalker::new(&model, &gcfg, cfg.command).context("the command limits were refused")?;
            for (t, c) in script {
                OnlineWalker::check_command(&cfg.command, c).with_context(|| format!("--cmd at {t} s"))?;
            }
            GaitSource::Online(Box::new(w))
        }
        GaitMode::Plan => GaitSource::Plan(Box::new(
            GaitGenerator::new(&model, &gcfg).context("the walk was refused before any motion")?,
        )),
    };
    let dt = gait.dt();

    // The calibration in use: the robot's calibration file over robot.toml's camera mount.
    // The robot's own calibration file; a simulation reads and writes one only when `calib.file` names it (the
    // simulated robot is built from robot.toml, not from the calibration of a real one).
    let calib_file = match &source {
        BusSource::Open { .. } => cfg.calibration_file(),
        _ => cfg.calib.file.as_deref().map(|p| cfg.output_path(p)),
    };
    let mut calib_origin = "robot.toml".to_string();
    if let Some(p) = &calib_file
        && let Some(t) = calibration::read(p)?
    {
        model.set_t_head_camera(t);
        calib_origin = p.display().to_string();
    }
    let bracket = Bracket::new(model.t_head_camera());
    let start_bracket = model.t_head_camera();

    // The plant (on the robot with its IMU, and the clock the other device drivers stamp with).
    let mut device_clock: Option<drivers::HostClock> = None;
    let plant: Box<dyn Plant> = match source {
        BusSource::Sim => Box::new(SimPlant::new(cfg.sim.return_delay_us, cfg.clock.sim_speed, opts.faults.clone())),
        BusSource::Physics { config, push } => {
            let pcfg = hil_sim::PhysicsConfig::from_toml_str(&config.text, &config.path())?;
            let scfg = sensors_config(cfg)?;
            Box::new(PhysicsPlant::new(
                &model,
                &pcfg,
                &scfg.imu,
                &gait.initial_posture(),
                cfg.clock.sim_speed,
                opts.faults.clone(),
                push,
            )?)
        }
        BusSource::Open { bus, keep } => {
            let p = BusPlant::new(bus, keep);
            let clock = p.host_clock();
            device_clock = Some(clock.clone());
            match cfg.sensors.imu.driver {
                ImuDriver::N100 if opts.sensors => Box::new(p.with_imu(RobotImu::open(&cfg.sensors.imu, clock)?)),
                _ => Box::new(p),
            }
        }
    };
    let mut plant = plant;
    let kind = plant.kind();
    let simulated = kind.simulated();
    if !simulated && !opts.faults.is_empty() {
        bail!("--fault injects faults into the simulator; on the robot there is nothing to inject them into");
    }
    let t0 = plant.clock().now();

    // The sensor feed first: a recording that cannot be played is refused before the log or any motion starts.
    let mut t_world_odom = Isometry3::identity();
    let camera = (cfg.sim.camera || cfg.gs.enabled || cfg.calib.online.enabled) && opts.sensors;
    let feed: Option<Box<dyn SensorFeed>> = match (&opts.sensors_from, simulated && opts.sensors) {
        (Some(bag), _) => {
            let b = BagSensors::open(bag, opts.sensors_start, cfg.gs.enabled || cfg.calib.online.enabled)?;
            tracing::info!("sensors: replaying {} ({} and {})", bag.display(), b.lidar_topic(), topics::IMU.name);
            Some(Box::new(b))
        }
        (None, true) => {
            let scfg = sensors_config(cfg)?;
            let world = cfg.open(&cfg.sim.world)?;
            let world = hil_sim::sensors::World::from_toml_str(&world.text, &world.path())?;
            let mut sim = SensorSim::new(scfg, world, &opts.model, cfg.sim.seed, cfg.sim.lidar, camera, dt)?;
            sim.set_faults(opts.faults.clone());
            if plant.has_imu() {
                sim.use_external_imu();
            }
            t_world_odom = sim.t_world_odom();
            Some(Box::new(sim))
        }
        (None, false) => match &device_clock {
            Some(clock) if opts.sensors => robot_sensors(cfg, plant.has_imu(), clock)?,
            _ => None,
        },
    };
    let sensor_source = match (&opts.sensors_from, &feed) {
        (Some(_), _) => "replay",
        (None, Some(_)) if !simulated => "devices",
        (None, Some(_)) => "sim",
        (None, None) => "none",
    };
    let mut runtime = Runtime::new(&model, gait, cfg, opts.after_trip, plant.has_imu(), opts.balance.as_ref());
    if !runtime.fall_detection() {
        let why = if !cfg.fall.enabled { "fall.enabled = false" } else { "no IMU in the loop" };
        let what = if plant.has_imu() || kind == PlantKind::Sim {
            ""
        } else {
            " (the robot's IMU: `[sensors.imu] driver = \"n100\"` in host.toml)"
        };
        tracing::warn!("fall detection is off: {why}{what}");
    }

    // Threads: log, ROS 2, odometry, Gaussian map, recalibration, sensors.
    let logger = match &opts.log {
        Some(path) => Some(start_log(path, &opts, &model, &calib_origin, simulated)?),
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
    let mut threads = Threads { sensors: None, odom: None, gs: None, recal: None };
    if let Some(feed) = feed {
        let odom_tx = if cfg.odometry.enabled {
            let lio = cfg.files.lio.as_deref().map(|p| cfg.open(p)).transpose()?;
            let odo = Odometry::new(lio.as_ref(), model.t_base_imu(), model.t_base_lidar())?;
            let (tx, rx) = bounded::<SensorEvent>(if simulated { 32 } else { 1024 });
            let placer = if cfg.gs.enabled {
                let o = out.clone();
                let gs_cfg = cfg.files.gs.as_deref().map(|p| cfg.open(p)).transpose()?;
                let (placer, thread) = gaussian::start(
                    &model,
                    bracket.clone(),
                    gs_cfg.as_ref(),
                    cfg.gs.scale,
                    cfg.gs.every,
                    cfg.gs.holdout_every,
                    cfg.gs.map_out.as_deref().map(|p| cfg.output_path(p)),
                    simulated,
                    move |m| match m {
                        gaussian::GsOut::Pose(stamp, pose) => {
                            o.log(topics::GS_CAMERA_POSE, stamp, &pose);
                            o.ros.send(RosOut::GsPose(pose));
                        }
                        gaussian::GsOut::Preview(stamp, cloud) => o.log(topics::GS_PREVIEW, stamp, &cloud),
                    },
                )?;
                threads.gs = Some(thread);
                Some(placer)
            } else {
                None
            };
            let feeder = if cfg.calib.online.enabled {
                let calib_cfg = cfg.files.calib.as_deref().map(|p| cfg.open(p)).transpose()?;
                let (feeder, thread) = recal::start(
                    &model,
                    bracket.clone(),
                    calib_cfg.as_ref(),
                    &cfg.calib.online,
                    simulated,
                    out.clone(),
                )?;
                threads.recal = Some(thread);
                Some(feeder)
            } else {
                None
            };
            threads.odom = Some(start_odometry(odo, rx, out.clone(), placer, feeder)?);
            Some(tx)
        } else {
            None
        };
        threads.sensors = Some(start_sensors(feed, odom_tx, out.clone(), cfg.ros.lidar_stride, simulated)?);
    }

    // Static transforms once, and the bracket in use (latched).
    let statics = tf2_msgs::TFMessage {
        transforms: vec![
            tf(t0, frames::BASE, frames::LIDAR, &model.t_base_lidar()),
            tf(t0, frames::BASE, frames::IMU, &model.t_base_imu()),
            tf(t0, frames::WORLD, frames::ODOM, &t_world_odom),
        ],
    };
    out.log(topics::TF_STATIC, t0, &statics);
    out.ros.send(RosOut::TfStatic(statics));
    // The model for the viewers' robot display (Foxglove's URDF layer, RViz's RobotModel read it from here).
    out.log(topics::ROBOT_DESCRIPTION, t0, &std_msgs::String { data: model.to_urdf() });
    let bracket_msg = tf(t0, frames::HEAD, frames::CAMERA, &bracket.get());
    out.log(topics::CALIB_HEAD_CAMERA, t0, &bracket_msg);
    out.ros.send(RosOut::CalibBracket(bracket_msg));

    let realtime = promote(cfg, kind);
    runtime.start(plant.as_mut())?;
    let physics_start = plant.truth().map(|t| t.t_world_base);
    let names: Vec<String> = Joint::ALL.iter().map(|j| j.name().to_string()).collect();
    let mut script = match &opts.gait_mode {
        GaitMode::Online { script } => script.clone(),
        GaitMode::Plan => Vec::new(),
    };
    script.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut script = script.into_iter().peekable();
    let mut next_report = cfg.log.timing_interval_s;
    let mut records = Vec::new();
    let mut truth_fell_at: Option<f64> = None;
    let mut stop_sent = false;

    loop {
        // Stop requests and commands for this tick.
        let signals = opts.stop.load(Ordering::SeqCst);
        let stamp_next = runtime.next_slot();
        let t_next = stamp_next.secs_since(t0);
        let mut input = TickInput::default();
        if signals > 0 || opts.duration.is_some_and(|d| t_next >= d) {
            let reason = if signals > 0 { StopReason::Signal } else { StopReason::Duration };
            if !stop_sent {
                input.stop = Some(reason);
                stop_sent = true;
            } else if matches!(runtime.phase(), super::control::Phase::Faulted | super::control::Phase::Fallen) {
                input.stop = Some(reason);
            }
        }
        input.stop_now = signals >= 2;
        let walk_t = runtime.walk_time(stamp_next);
        while let Some((_, c)) = script.next_if(|(ts, _)| walk_t.is_some_and(|w| *ts <= w)) {
            input.commands.push((c, "script"));
        }
        while let Ok(tw) = cmd_rx.try_recv() {
            out.log(topics::CMD_WALK, stamp_next, &tw);
            input.commands.push((WalkCommand { forward_speed: tw.linear.x, lateral_step: tw.linear.y }, "/cmd_walk"));
        }

        let rep = runtime.tick(plant.as_mut(), input)?;
        let truth = plant.truth();
        if let Some(tr) = &truth
            && tr.fallen
            && truth_fell_at.is_none()
        {
            truth_fell_at = Some(rep.t);
        }

        // Outputs.
        let t_pub = std::time::Instant::now();
        publish_tick(&out, &rep, &model, &bracket.get(), &names, cfg, simulated, truth.as_ref());
        if let Some((tx, _)) = &threads.sensors {
            let t_world_base = match &truth {
                Some(tr) => t_world_odom * tr.t_world_base,
                None => {
                    let pelvis = runtime.last_gait_tick().map_or(runtime.standing_pelvis(), |g| g.pelvis);
                    t_world_odom * Isometry3::from_parts(Translation3::from(pelvis), Default::default())
                }
            };
            if truth.is_none() && sensor_source == "sim" {
                // The kinematic twin's pose is the gait's pelvis by construction: its truth, for scoring.
                let odom = msgs::convert::odometry(
                    rep.stamp,
                    frames::WORLD,
                    frames::BASE,
                    &t_world_base,
                    &nalgebra::Vector3::zeros(),
                    &nalgebra::Vector3::zeros(),
                );
                out.log(topics::GROUND_TRUTH, rep.stamp, &odom);
            }
            let imu = if plant.has_imu() { rep.imu.clone() } else { Vec::new() };
            let pose = PoseSample { stamp: rep.stamp, t_world_base, joints: rep.q_meas, imu };
            // Simulated time waits for the sensors; the robot's loop never does (a full queue drops the tick).
            if simulated {
                let _ = tx.send(pose);
            } else {
                let _ = tx.try_send(pose);
            }
        } else if plant.has_imu() {
            // No sensor thread (a walk): the loop logs the robot's IMU itself.
            for s in &rep.imu {
                out.log(topics::IMU, s.stamp, &s.to_ros());
            }
        }
        runtime.timing_mut().record("publish", t_pub.elapsed().as_secs_f64() * 1e6);
        if rep.t >= next_report {
            let r = runtime.timing_mut().report(rep.t);
            out.log(topics::RUNTIME_TIMING, rep.stamp, &std_msgs::String { data: serde_json::to_string(&r)? });
            next_report += cfg.log.timing_interval_s;
        }
        if opts.keep_records {
            records.push(TickRecord {
                t: rep.t,
                sent: rep.sent,
                measured: rep.measured_all.then_some(rep.q_meas),
                gait: rep.gait.clone(),
                truth,
            });
        }
        if rep.done {
            break;
        }
    }

    // Wind down: the threads drain in order (sensors → odometry → map, recalibration → ROS, log).
    let end = plant.clock().now();
    let (mut imu_n, mut lidar_n, mut odom_n, mut odom_skip) = (0, 0, 0, 0);
    let mut sensor_report = None;
    if let Some((tx, h)) = threads.sensors.take() {
        drop(tx);
        match h.join() {
            Ok(Ok((a, b, r))) => (imu_n, lidar_n, sensor_report) = (a, b, r),
            Ok(Err(e)) => tracing::error!("sensors: {e:#}"),
            Err(_) => tracing::error!("the sensor thread panicked"),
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
    let clean = runtime.trip().is_none() && opts.stop.load(Ordering::SeqCst) < 2;
    let calibration = match threads.recal.take() {
        Some(r) => match r.finish() {
            Ok(mut s) => {
                if simulated && opts.sensors_from.is_none() {
                    // Scoring: the simulated robot's true bracket (robot.toml's, bent by the faults) against the one in use.
                    let t_end = end.secs_since(t0);
                    let truth = super::faults::bent_bracket(&opts.model.t_head_camera(), &opts.faults, t_end);
                    s.truth_error_end_deg = Some(bracket.get().rotation.angle_to(&truth.rotation).to_degrees());
                    s.truth_error_start_deg =
                        Some(start_bracket.rotation.angle_to(&opts.model.t_head_camera().rotation).to_degrees());
                }
                write_calibration(&mut s, cfg, calib_file.as_deref(), &bracket, clean);
                Some(s)
            }
            Err(e) => {
                tracing::error!("online recalibration: {e:#}");
                None
            }
        },
        None => None,
    };
    let ros_dropped = out.ros.dropped();
    if let Some(r) = ros {
        r.stop();
    }
    let measured_distance_m = match (plant.truth(), physics_start) {
        (Some(tr), Some(s0)) => {
            let d = (s0.inverse() * tr.t_world_base).translation.vector;
            Some([d.x, d.y])
        }
        _ => None,
    };
    let fall = (runtime.fall().is_some() || truth_fell_at.is_some()).then(|| {
        let detected = runtime.fall();
        FallSummary {
            detected_at_s: detected.map(|(t, _)| *t),
            cause: detected.map(|(_, f)| f.cause),
            tilt_deg: detected.map(|(_, f)| f.tilt_deg),
            truth_fell_at_s: truth_fell_at,
            delay_ms: match (detected, truth_fell_at) {
                (Some((d, _)), Some(t)) => Some((d - t) * 1e3),
                _ => None,
            },
        }
    });
    let (dx, dy) = runtime.planned_distance();
    let stopped_by = match runtime.stopped_by() {
        Some(StopReason::Signal) => "signal",
        Some(StopReason::Duration) => "duration",
        Some(StopReason::PlanEnd) => "plan_end",
        None if runtime.trip().is_some() => "safety_trip",
        None => "duration",
    };
    let c = runtime.counters().clone();
    let mut summary = RunSummary {
        plant: kind,
        simulated,
        rate_hz: 1.0 / dt,
        realtime,
        ticks: runtime.timing().ticks,
        duration_s: end.secs_since(t0),
        walk_s: runtime.walk_start().map_or(0.0, |w| end.secs_since(w)),
        steps: runtime.steps(),
        distance_x_m: dx,
        distance_y_m: dy,
        measured_distance_m,
        deadline_misses: runtime.timing().deadline_misses,
        worst_late_ms: runtime.watchdog().worst_late_ns as f64 * 1e-6,
        read_errors: c.read_errors,
        targets_clamped: runtime.limiter().clamped,
        targets_rate_limited: runtime.limiter().rate_limited,
        commands_accepted: c.commands_accepted,
        commands_refused: c.commands_refused,
        safety_trip: runtime.trip().cloned(),
        stopped_by,
        final_phase: runtime.final_phase(),
        fall_detection: if runtime.fall_detection() { "imu" } else { "none" },
        fall,
        balance: runtime.balance_on(),
        sensor_source,
        sensor_report,
        imu_samples: imu_n,
        lidar_frames: lidar_n,
        odom_poses: odom_n,
        odom_skipped: odom_skip,
        gaussian_map,
        calibration,
        log_messages: 0,
        log_dropped: out.log.dropped(),
        ros_dropped,
        events: runtime.events().to_vec(),
        timing: runtime.timing_totals(),
    };
    drop(out);
    if let Some(l) = logger {
        let mut meta = BTreeMap::new();
        meta.insert("summary_json".to_string(), serde_json::to_string(&summary)?);
        summary.log_messages = l.finish(meta)?;
    }
    let physics = plant.sim_info();
    let walk_start_s = runtime.walk_start().map(|w| w.secs_since(t0));
    Ok(RunOutput { summary, records, walk_start_s, physics, gait: runtime.gait().clone() })
}

/// The sensors' config the simulation runs with (`[sim] sensors`).
/// The robot's sensors from `[sensors]`: the device drivers (the IMU the plant reads is passed on with the poses)
/// and the ROS 2 topics of a lab's own drivers, as one feed.
fn robot_sensors(
    cfg: &RuntimeConfig,
    plant_imu: bool,
    clock: &drivers::HostClock,
) -> Result<Option<Box<dyn SensorFeed>>> {
    let s = &cfg.sensors;
    let mut feeds: Vec<Box<dyn SensorFeed>> = Vec::new();
    let livox = (s.lidar.driver == LidarDriver::Livox).then_some(&s.lidar);
    if livox.is_some() || plant_imu {
        feeds.push(Box::new(DeviceSensors::start(livox, plant_imu, clock.clone())?));
    }
    let inputs = crate::ros::input::RosInputs {
        camera: (s.camera.driver == CameraDriver::Ros2).then(|| {
            (
                s.camera.image.clone(),
                (!s.camera.depth.is_empty()).then(|| s.camera.depth.clone()),
                s.camera.info.clone(),
            )
        }),
        lidar: (s.lidar.driver == LidarDriver::Ros2).then(|| (s.lidar.topic.clone(), s.lidar.custom_msg)),
        imu: (s.imu.driver == ImuDriver::Ros2).then(|| (s.imu.topic.clone(), s.imu.accel_scale)),
    };
    if inputs != crate::ros::input::RosInputs::default() {
        let r = crate::ros::input::RosSensors::start(&inputs, cfg.ros.domain_id, cfg.ros.localhost_only, plant_imu)
            .context("the ROS 2 sensor inputs ([sensors.*] driver = \"ros2\")")?;
        tracing::info!("sensors from ROS 2: {inputs:?}");
        feeds.push(Box::new(r));
    }
    Ok(match feeds.len() {
        0 => None,
        1 => feeds.pop(),
        _ => Some(Box::new(super::sensors::Feeds(feeds))),
    })
}

/// The simulated sensors' config named by `sim.sensors`.
pub(crate) fn sensors_config(cfg: &RuntimeConfig) -> Result<hil_sim::sensors::SensorsConfig> {
    let c = cfg.open(&cfg.sim.sensors)?;
    Ok(hil_sim::sensors::SensorsConfig::from_toml_str(&c.text, &c.path())?)
}

/// One tick's messages: joints, targets, raw status, `/tf` (the head chain with the bracket in use, the feet), the
/// gait's COM and ZMPs, the body state, events, the clock and (physics) the truth.
#[allow(clippy::too_many_arguments)]
fn publish_tick(
    out: &Out,
    rep: &TickReport,
    model: &RobotModel,
    bracket: &Isometry3<f64>,
    names: &[String],
    cfg: &RuntimeConfig,
    simulated: bool,
    truth: Option<&Truth>,
) {
    let stamp = rep.stamp;
    let publish_state = rep.k % cfg.ros.state_every as i64 == 0;
    log_events(out, stamp, &rep.events);
    let js = sensor_msgs::JointState {
        header: header(stamp, ""),
        name: names.to_vec(),
        position: rep.q_meas.as_array().to_vec(),
        velocity: Vec::new(),
        effort: Vec::new(),
    };
    out.log(topics::JOINT_STATES, stamp, &js);
    if let Some(sent) = &rep.sent {
        let jt = sensor_msgs::JointState { position: sent.as_array().to_vec(), ..js.clone() };
        out.log(topics::JOINT_TARGETS, stamp, &jt);
    }
    let status = serde_json::Value::Array(rep.status.clone()).to_string();
    out.log(topics::SERVO_STATUS, stamp, &std_msgs::String { data: status });
    let q = &rep.q_meas;
    let head = model.t_base_head(q[Joint::HeadPan], q[Joint::HeadTilt]);
    let mut transforms =
        vec![tf(stamp, frames::BASE, frames::HEAD, &head), tf(stamp, frames::HEAD, frames::CAMERA, bracket)];
    for (side, name) in [(Side::Left, frames::L_FOOT), (Side::Right, frames::R_FOOT)] {
        transforms.push(tf(stamp, frames::BASE, name, &model.t_base_foot(side, q)));
    }
    let tfm = tf2_msgs::TFMessage { transforms };
    out.log(topics::TF, stamp, &tfm);
    if let Some(g) = &rep.gait {
        let pt = |x: f64, y: f64, z: f64| gm::PointStamped {
            header: header(stamp, frames::ODOM),
            point: gm::Point { x, y, z },
        };
        let (zmp, zmp_ref, com) =
            (pt(g.zmp.x, g.zmp.y, 0.0), pt(g.zmp_ref.x, g.zmp_ref.y, 0.0), pt(g.com.x, g.com.y, g.com.z));
        out.log(topics::GAIT_ZMP, stamp, &zmp);
        out.log(topics::GAIT_ZMP_REF, stamp, &zmp_ref);
        out.log(topics::GAIT_COM, stamp, &com);
        if publish_state {
            out.ros.send(RosOut::Zmp(zmp));
            out.ros.send(RosOut::Com(com));
        }
    }
    if let Some(b) = &rep.body
        && publish_state
    {
        let s = std_msgs::String { data: serde_json::to_string(b).unwrap_or_default() };
        out.log(topics::RUNTIME_STATE, stamp, &s);
    }
    if publish_state {
        out.ros.send(RosOut::JointStates(js));
        out.ros.send(RosOut::Tf(tfm));
    }
    if simulated {
        let clk = rosgraph_msgs::Clock { clock: stamp.to_ros() };
        out.log(topics::CLOCK, stamp, &clk);
        out.ros.send(RosOut::Clock(clk));
    }
    if let Some(tr) = truth {
        let inv = tr.t_world_base.rotation.inverse();
        let odom = msgs::convert::odometry(
            stamp,
            frames::WORLD,
            frames::BASE,
            &tr.t_world_base,
            &(inv * tr.v_world),
            &(inv * tr.w_world),
        );
        out.log(topics::GROUND_TRUTH, stamp, &odom);
    }
}

/// After the recalibration thread: writes the bracket to the calibration file on a clean exit with `apply = auto`
/// and at least one update; says in the summary what was done.
fn write_calibration(
    s: &mut RecalSummary,
    cfg: &RuntimeConfig,
    file: Option<&std::path::Path>,
    bracket: &Bracket,
    clean: bool,
) {
    if s.updates == 0 {
        return;
    }
    if cfg.calib.online.apply == ApplyMode::LogOnly {
        s.file_written = None;
        s.note = Some("apply = log-only: the calibration file is unchanged".into());
        return;
    }
    if !clean {
        s.note = Some("the run did not end cleanly: the calibration file is unchanged".into());
        return;
    }
    let Some(path) = file else {
        s.note = Some("no calibration file (set calib.file or HUMANOID_CONFIG_DIR)".into());
        return;
    };
    let source = format!("online recalibration, {} update(s)", s.updates);
    match calibration::write(path, &bracket.get(), &source) {
        Ok(backup) => {
            tracing::info!("calibration written to {} (old one: {backup:?})", path.display());
            s.file_written = Some(path.display().to_string());
            s.file_backup = backup.map(|b| b.display().to_string());
        }
        Err(e) => {
            tracing::error!("writing the calibration: {e:#}");
            s.note = Some(format!("writing {}: {e:#}", path.display()));
        }
    }
}

fn start_log(
    path: &std::path::Path,
    opts: &RunOptions,
    model: &RobotModel,
    calib_origin: &str,
    simulated: bool,
) -> Result<Logger> {
    let cfg = &opts.cfg;
    let gait_text = toml::to_string(&opts.gait_cfg).context("encoding the gait config")?;
    let mut attachments: Vec<Attachment> = vec![
        ("config/host.toml".into(), "application/toml".into(), opts.cfg_text.as_bytes().to_vec()),
        ("config/robot.toml".into(), "application/toml".into(), opts.robot_text.as_bytes().to_vec()),
        ("config/gait.toml".into(), "application/toml".into(), gait_text.into_bytes()),
    ];
    for (name, p) in [
        ("config/lio.toml", &cfg.files.lio),
        ("config/gs.toml", &cfg.files.gs),
        ("config/calib.toml", &cfg.files.calib),
    ] {
        if let Some(p) = p {
            attachments.push((name.into(), "application/toml".into(), cfg.open(p)?.text.into_bytes()));
        }
    }
    if simulated && opts.sensors_from.is_none() && opts.sensors {
        attachments.push((
            "config/sensors.toml".into(),
            "application/toml".into(),
            cfg.open(&cfg.sim.sensors)?.text.into_bytes(),
        ));
        attachments.push((
            "config/world.toml".into(),
            "application/toml".into(),
            cfg.open(&cfg.sim.world)?.text.into_bytes(),
        ));
    }
    let iso = |t: &Isometry3<f64>| {
        let v = t.translation.vector;
        let q = t.rotation;
        format!("{} {} {} {} {} {} {}", v.x, v.y, v.z, q.i, q.j, q.k, q.w)
    };
    let calibration = BTreeMap::from([
        ("t_base_lidar".to_string(), iso(&model.t_base_lidar())),
        ("t_base_imu".to_string(), iso(&model.t_base_imu())),
        ("t_head_camera".to_string(), iso(&model.t_head_camera())),
        ("t_head_camera_from".to_string(), calib_origin.to_string()),
        ("format".to_string(), "x y z qx qy qz qw (T_a_b maps b into a)".to_string()),
    ]);
    let mut run = BTreeMap::from([
        ("source".to_string(), if simulated { "sim" } else { "robot" }.to_string()),
        ("config_json".to_string(), serde_json::to_string(cfg)?),
        ("version".to_string(), env!("CARGO_PKG_VERSION").to_string()),
    ]);
    if let Some(p) = &opts.sensors_from {
        run.insert("sensors_from".to_string(), p.display().to_string());
    }
    let metadata = BTreeMap::from([("calibration".to_string(), calibration), ("run".to_string(), run)]);
    Logger::start(
        path,
        cfg.log.chunk_kib * 1024,
        std::time::Duration::from_secs_f64(cfg.log.flush_interval_s),
        cfg.log.image_format.codec(cfg.log.jpeg_quality),
        attachments,
        metadata,
    )
}
