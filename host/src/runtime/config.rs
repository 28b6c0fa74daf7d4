//! `config/host.toml`: the runtime's settings — loop rate, clock, command limits, safety thresholds, fall
//! detection, simulator, odometry, the Gaussian map, online recalibration, ROS 2 and the log. Every key has a default
//! (the shipped file's values), unknown keys are errors, and every value is range-checked on load with an error that
//! names the file and the key. Paths are relative to the config file; in the shipped (built-in) file they name
//! other shipped files (see [`crate::configs`]).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

use super::fall::FallConfig;
use crate::configs::{self, ConfigText};

/// The shipped `config/host.toml`.
pub const DEFAULT_HOST_TOML: &str = include_str!("../../../config/host.toml");

#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    pub control: ControlConfig,
    pub clock: ClockConfig,
    pub files: FilesConfig,
    pub command: gait::CommandLimits,
    pub safety: SafetyConfig,
    pub fall: FallConfig,
    pub bus: PortConfig,
    pub sim: SimConfig,
    pub odometry: OdometryConfig,
    pub gs: GaussianConfig,
    pub calib: CalibSection,
    pub ros: RosConfig,
    pub log: LogConfig,
    pub sensors: SensorsSection,
    /// The folder relative paths are resolved against: the config file's; `None` for the built-in file.
    #[serde(skip)]
    pub base: Option<PathBuf>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControlConfig {
    /// Servo loop rate [Hz] (also the gait's control rate).
    pub rate_hz: f64,
    /// Slow move from the pose found at start into the walking crouch [s].
    pub crouch_time_s: f64,
    /// Every n-th tick reads voltage and temperature too (the other ticks position, speed, load).
    pub full_status_every: u32,
    /// On the robot (wall clock), the loop thread runs under SCHED_FIFO at this priority (0: off); refused (no root,
    /// no CAP_SYS_NICE or rtprio limit), it runs at normal priority and the summary says so.
    pub realtime_priority: i32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClockConfig {
    /// Simulated time against wall time with `--sim`: 0 runs as fast as the computer allows, 1 in real time.
    pub sim_speed: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FilesConfig {
    pub robot: PathBuf,
    pub gait: PathBuf,
    /// The odometry's parameters; absent: `slam::lio` defaults.
    pub lio: Option<PathBuf>,
    /// The Gaussian map's parameters; absent: `slam::gs` defaults.
    pub gs: Option<PathBuf>,
    /// The calibration algorithms' parameters (the online monitor's `[online]`); absent: `calib` defaults.
    pub calib: Option<PathBuf>,
}

/// What to do once the gait is stopped by a fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FaultAction {
    /// Keep the last targets (torque on): the robot freezes where it is.
    Hold,
    /// Put a swinging foot down and settle slowly into the crouch over the feet.
    Crouch,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Consecutive ticks a servo may miss its reply before the gait stops.
    pub max_missed_replies: u32,
    pub on_fault: FaultAction,
    /// Joint speed of the settle into the crouch after a fault or a stop [rad/s].
    pub settle_speed: f64,
    /// Every target is rate-limited to this [rad/s] (the STS3215 turns at ≈5.2 rad/s).
    pub max_joint_speed: f64,
    /// Ticks in a row that may overrun their slot before the watchdog stops the gait.
    pub watchdog_overruns: u32,
    /// One tick that overruns its slot by more than this stops the gait at once [ms].
    pub watchdog_max_late_ms: f64,
    /// After SIGINT/SIGTERM the walk has this long to close the feet before it settles where it is [s].
    pub stop_timeout_s: f64,
}

/// The real bus (`--port`): what the servos are set to and what the adapter adds, for the reply timeouts.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PortConfig {
    /// Line rate [baud] (`--baud` overrides).
    pub baud: u32,
    /// The servos' return delay as written in their register 7 [µs]: 0 on the walking robot (the factory 500 µs
    /// makes a read-write cycle 11.3 ms, longer than a 10 ms tick).
    pub return_delay_us: u32,
    /// Adapter latency added to every timeout [ms] (an FTDI with latency_timer = 1: 1 ms).
    pub latency_ms: f64,
    /// Extra attempts after a lost or garbled reply, within the tick.
    pub retries: u8,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    pub world: PathBuf,
    pub sensors: PathBuf,
    pub seed: u64,
    /// Return delay of the simulated servos [µs]: 0, as the walking robot is configured.
    pub return_delay_us: u32,
    /// The LiDAR is simulated (the heaviest part of a sim run); off: IMU only.
    pub lidar: bool,
    /// The head camera is rendered (at the sensors config's resolution and rate; on whenever `gs.enabled`).
    pub camera: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OdometryConfig {
    pub enabled: bool,
}

/// Gaussian tracking and mapping (`slam::gs`) beside the odometry: each camera image, placed by the odometry and the
/// head joints, is tracked against the map and then mapped.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GaussianConfig {
    pub enabled: bool,
    /// Image scale for the map (0.5: 320×240 from the D435i's 640×480).
    pub scale: f64,
    /// Every n-th camera image goes to the map thread.
    pub every: u32,
    /// Write the final map here (the common 3DGS PLY layout); relative to the config file.
    pub map_out: Option<PathBuf>,
    /// Every n-th image sent to the map is held out (tracked, not mapped) and scored against the final map at the
    /// end (`gaussian_map.heldout_psnr_db`); 0: every image is mapped.
    pub holdout_every: u32,
}

/// How an online update of the camera bracket is used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ApplyMode {
    /// At once: the Gaussian map and `/tf` use it from the next image, and a clean exit writes it to `calib.file`.
    Auto,
    /// Only logged (`/calib/events`, the summary): the extrinsic in use never changes.
    LogOnly,
}

/// `[calib]`: the robot's calibration file and online recalibration.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibSection {
    /// The robot's calibration (`T_head_camera`), read at start over robot.toml's camera mount and written at a
    /// clean exit after online updates; relative to this config's folder. Absent: `calibration.toml` in the user's
    /// config folder (`HUMANOID_CONFIG_DIR`, else `~/.config/humanoid`).
    pub file: Option<PathBuf>,
    pub online: OnlineSection,
}

/// `[calib.online]`: the monitor (edge-alignment residual through the head chain), the impact detector and the
/// damped update (the fusion supplement's Alg. S3, `calib::online`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnlineSection {
    /// Run it (needs the camera and the LiDAR, and the odometry to place the LiDAR's edges).
    pub enabled: bool,
    pub apply: ApplyMode,
    /// Every n-th camera image is monitored.
    pub every: u32,
    /// The LiDAR edges are extracted from the last `edge_frames` frames, put together by the odometry ...
    pub edge_frames: u32,
    /// ... and rebuilt this often [s] (the robot walks away from the ones it has).
    pub edge_every_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RosConfig {
    pub enabled: bool,
    pub domain_id: u16,
    /// Only the loopback interface (a robot that talks to itself, and the tests).
    pub localhost_only: bool,
    /// `/lidar/preview` (ROS 2 and the log) carries every n-th point of a frame; `/livox/lidar` has them all.
    pub lidar_stride: u32,
    /// Publish `/joint_states`, `/tf`, `/gait/*` every n-th control tick.
    pub state_every: u32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Uncompressed size at which a chunk is closed and written out [KiB].
    pub chunk_kib: u64,
    /// The open chunk is also closed and written out this often (wall time) [s].
    pub flush_interval_s: f64,
    /// Per-module timing goes to the log this often (simulated or robot time) [s].
    pub timing_interval_s: f64,
    /// Camera images as `jpeg` or `png` on `/camera/image_raw/compressed`, or `raw` on `/camera/image_raw`.
    pub image_format: msgs::ImageFormat,
    /// 1..=100.
    pub jpeg_quality: u8,
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig { rate_hz: 100.0, crouch_time_s: 2.0, full_status_every: 10, realtime_priority: 50 }
    }
}

impl Default for ClockConfig {
    fn default() -> Self {
        ClockConfig { sim_speed: 0.0 }
    }
}

impl Default for FilesConfig {
    fn default() -> Self {
        FilesConfig { robot: "robot.toml".into(), gait: "gait.toml".into(), lio: None, gs: None, calib: None }
    }
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            max_missed_replies: 2,
            on_fault: FaultAction::Crouch,
            settle_speed: 0.5,
            max_joint_speed: 5.2,
            watchdog_overruns: 5,
            watchdog_max_late_ms: 50.0,
            stop_timeout_s: 5.0,
        }
    }
}

impl Default for PortConfig {
    fn default() -> Self {
        PortConfig { baud: 1_000_000, return_delay_us: 0, latency_ms: 1.0, retries: 0 }
    }
}

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            world: "worlds/room.toml".into(),
            sensors: "sensors.toml".into(),
            seed: 1,
            return_delay_us: 0,
            lidar: true,
            camera: false,
        }
    }
}

impl Default for OdometryConfig {
    fn default() -> Self {
        OdometryConfig { enabled: true }
    }
}

impl Default for GaussianConfig {
    fn default() -> Self {
        GaussianConfig { enabled: false, scale: 0.5, every: 1, map_out: None, holdout_every: 0 }
    }
}

impl Default for OnlineSection {
    fn default() -> Self {
        OnlineSection { enabled: false, apply: ApplyMode::Auto, every: 1, edge_frames: 30, edge_every_s: 1.0 }
    }
}

/// The robot's own sensors with `--port` (`[sensors.*]`): each through its device driver, or off.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SensorsSection {
    pub lidar: LidarSection,
    pub imu: ImuSection,
    pub camera: CameraSection,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CameraDriver {
    /// The `realsense2_camera` node's topics (or any camera driver's with the same message types).
    Ros2,
    Off,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraSection {
    pub driver: CameraDriver,
    /// Colour image (rgb8 or bgr8).
    pub image: String,
    /// Depth aligned to the colour image (16UC1, mm); "" for none.
    pub depth: String,
    pub info: String,
}

impl Default for CameraSection {
    fn default() -> Self {
        // realsense2_camera 4.5x's names (`ros2 launch realsense2_camera rs_launch.py align_depth.enable:=true`).
        CameraSection {
            driver: CameraDriver::Off,
            image: "/camera/camera/color/image_raw".into(),
            depth: "/camera/camera/aligned_depth_to_color/image_raw".into(),
            info: "/camera/camera/color/camera_info".into(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LidarDriver {
    /// The Mid-70 over Ethernet (Livox SDK 1).
    Livox,
    /// A ROS 2 topic (livox_ros_driver2's `/livox/lidar`, PointCloud2 or CustomMsg).
    Ros2,
    Off,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LidarSection {
    pub driver: LidarDriver,
    /// The device's address; absent: the first Mid-70 heard broadcasting (or the one `broadcast_code` names).
    pub device_ip: Option<String>,
    /// This computer's address on the LiDAR's network (the device sends its data there).
    pub host_ip: String,
    pub data_port: u16,
    pub cmd_port: u16,
    pub broadcast_port: u16,
    pub broadcast_code: Option<String>,
    /// "first", "strongest" or "dual"; absent: the device's own setting.
    pub return_mode: Option<String>,
    /// A constant transport latency the clock fit cannot see (it maps device time to *receive* time), subtracted
    /// from every stamp [ms]: ≈1 for a Mid-70 on a direct link; the twins' pipeline delay when fed live.
    pub latency_ms: f64,
    /// `driver = "ros2"`: the topic, and whether it carries livox_ros_driver2's CustomMsg (else PointCloud2).
    pub topic: String,
    pub custom_msg: bool,
}

impl Default for LidarSection {
    fn default() -> Self {
        LidarSection {
            driver: LidarDriver::Off,
            device_ip: None,
            host_ip: "192.168.1.50".into(),
            data_port: 56001,
            cmd_port: 56000,
            broadcast_port: 55000,
            broadcast_code: None,
            return_mode: None,
            latency_ms: 1.0,
            topic: "/livox/lidar".into(),
            custom_msg: false,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ImuDriver {
    /// The WHEELTEC N100 on a serial port (FDILink).
    N100,
    /// A `sensor_msgs/Imu` topic (the estimators take it; balance feedback and fall detection need the N100).
    Ros2,
    Off,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImuSection {
    pub driver: ImuDriver,
    pub port: String,
    pub baud: u32,
    /// The rate the IMU is set to [Hz].
    pub rate_hz: f64,
    /// No sample for this long stops the gait (balance feedback and fall detection are blind without it) [ms].
    pub stall_trip_ms: f64,
    /// As `sensors.lidar.latency_ms`, for the serial line (≈1 with the FTDI latency timer at 1 ms) [ms].
    pub latency_ms: f64,
    /// `driver = "ros2"`: the topic, and the factor on its accelerations (9.80665: livox_ros_driver2 reports g).
    pub topic: String,
    pub accel_scale: f64,
}

impl Default for ImuSection {
    fn default() -> Self {
        ImuSection {
            driver: ImuDriver::Off,
            port: "/dev/humanoid-imu".into(),
            baud: 921_600,
            rate_hz: 400.0,
            stall_trip_ms: 50.0,
            latency_ms: 1.0,
            topic: "/livox/imu".into(),
            accel_scale: 9.80665,
        }
    }
}

impl Default for RosConfig {
    fn default() -> Self {
        RosConfig { enabled: true, domain_id: 0, localhost_only: true, lidar_stride: 8, state_every: 1 }
    }
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig {
            chunk_kib: 256,
            flush_interval_s: 0.5,
            timing_interval_s: 1.0,
            image_format: msgs::ImageFormat::Jpeg,
            jpeg_quality: 90,
        }
    }
}

/// 1-based line and column of byte `offset` in `text`.
fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

fn check(key: &str, value: f64, ok: bool, what: &str) -> Result<()> {
    if !(value.is_finite() && ok) {
        bail!("host config key `{key}` = {value}: {what}");
    }
    Ok(())
}

impl RuntimeConfig {
    /// Reads, parses and validates `path`; relative paths inside are relative to its folder.
    pub fn load(path: &Path) -> Result<(RuntimeConfig, String)> {
        Self::from_config(&configs::file(path)?)
    }

    /// The shipped host.toml (`HUMANOID_CONFIG_DIR`'s, else the built-in one).
    pub fn shipped() -> Result<(RuntimeConfig, String)> {
        Self::from_config(&configs::shipped("host.toml")?)
    }

    /// `--config PATH` when given, else the shipped host.toml.
    pub fn load_or_shipped(path: Option<&Path>) -> Result<(RuntimeConfig, String)> {
        Self::from_config(&configs::flag_or_shipped(path, "host.toml")?)
    }

    fn from_config(c: &ConfigText) -> Result<(RuntimeConfig, String)> {
        let mut cfg = Self::from_toml_str(&c.text).with_context(|| c.name())?;
        cfg.base = c.dir();
        Ok((cfg, c.text.clone()))
    }

    /// Parses and validates (paths stay as written; they resolve against the shipped set).
    pub fn from_toml_str(text: &str) -> Result<RuntimeConfig> {
        let de = toml::Deserializer::parse(text).map_err(|e| anyhow::anyhow!("{}", e.to_string().trim()))?;
        let cfg: RuntimeConfig = serde_path_to_error::deserialize(de).map_err(|e| {
            let path = e.path().to_string();
            let inner = e.into_inner();
            let at = inner
                .span()
                .map(|s| line_col(text, s.start))
                .map_or(String::new(), |(l, c)| format!(" (line {l}, column {c})"));
            anyhow::anyhow!("key `{path}`: {}{at}", inner.message())
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// A config file named in this one (`[files]`, `[sim]`), resolved as [`configs::resolve`] does.
    pub fn open(&self, rel: &Path) -> Result<ConfigText> {
        configs::resolve(self.base.as_deref(), rel)
    }

    /// An output path named in this config: relative to its folder, or to the current one for the built-in file.
    pub fn output_path(&self, rel: &Path) -> PathBuf {
        match &self.base {
            Some(d) if rel.is_relative() => d.join(rel),
            _ => rel.to_path_buf(),
        }
    }

    /// Where the robot's calibration file is (see [`CalibSection::file`]); `None` when no folder is known.
    pub fn calibration_file(&self) -> Option<PathBuf> {
        match &self.calib.file {
            Some(p) => Some(self.output_path(p)),
            None => configs::user_dir().map(|d| d.join("calibration.toml")),
        }
    }

    pub fn validate(&self) -> Result<()> {
        let c = &self.control;
        check("control.rate_hz", c.rate_hz, (10.0..=1000.0).contains(&c.rate_hz), "must be 10..=1000 Hz")?;
        check("control.crouch_time_s", c.crouch_time_s, (0.5..=30.0).contains(&c.crouch_time_s), "must be 0.5..=30 s")?;
        if c.full_status_every == 0 {
            bail!("host config key `control.full_status_every` = 0: must be at least 1");
        }
        if !(0..=99).contains(&c.realtime_priority) {
            bail!("host config key `control.realtime_priority` = {}: must be 0 (off) ..= 99", c.realtime_priority);
        }
        self.fall.validate().map_err(|e| anyhow::anyhow!("host config key {e}"))?;
        let o = &self.calib.online;
        if o.every == 0 || o.edge_frames == 0 {
            bail!("host config keys `calib.online.every` and `calib.online.edge_frames` must be at least 1");
        }
        check(
            "calib.online.edge_every_s",
            o.edge_every_s,
            (0.1..=600.0).contains(&o.edge_every_s),
            "must be 0.1..=600 s",
        )?;
        if o.enabled && !self.odometry.enabled {
            bail!(
                "host config key `calib.online.enabled` = true needs `odometry.enabled` = true (it places the LiDAR edges)"
            );
        }
        let s = self.clock.sim_speed;
        check("clock.sim_speed", s, (0.0..=100.0).contains(&s), "must be 0 (as fast as possible) ..= 100")?;
        let l = &self.command;
        for (key, v) in [
            ("command.max_forward_speed", l.max_forward_speed),
            ("command.max_backward_speed", l.max_backward_speed),
            ("command.max_lateral_step", l.max_lateral_step),
        ] {
            check(key, v, v >= 0.0, "must be a speed or length ≥ 0")?;
        }
        let f = &self.safety;
        if f.max_missed_replies == 0 || f.max_missed_replies > 100 {
            bail!("host config key `safety.max_missed_replies` = {}: must be 1..=100", f.max_missed_replies);
        }
        check("safety.settle_speed", f.settle_speed, (0.05..=3.0).contains(&f.settle_speed), "must be 0.05..=3 rad/s")?;
        check(
            "safety.max_joint_speed",
            f.max_joint_speed,
            (0.1..=10.0).contains(&f.max_joint_speed),
            "must be 0.1..=10 rad/s",
        )?;
        if f.watchdog_overruns == 0 {
            bail!("host config key `safety.watchdog_overruns` = 0: must be at least 1");
        }
        check("safety.watchdog_max_late_ms", f.watchdog_max_late_ms, f.watchdog_max_late_ms > 0.0, "must be positive")?;
        check(
            "safety.stop_timeout_s",
            f.stop_timeout_s,
            (0.5..=60.0).contains(&f.stop_timeout_s),
            "must be 0.5..=60 s",
        )?;
        let b = &self.bus;
        if b.return_delay_us > 508 {
            bail!("host config key `bus.return_delay_us` = {}: must be 0..=508 (register 7 × 2 µs)", b.return_delay_us);
        }
        if b.baud == 0 {
            bail!("host config key `bus.baud` = 0: must be a line rate");
        }
        check("bus.latency_ms", b.latency_ms, (0.0..=100.0).contains(&b.latency_ms), "must be 0..=100 ms")?;
        if b.retries > 5 {
            bail!("host config key `bus.retries` = {}: must be 0..=5", b.retries);
        }
        if self.sim.return_delay_us > 508 {
            bail!("host config key `sim.return_delay_us` = {}: must be 0..=508", self.sim.return_delay_us);
        }
        let g = &self.gs;
        check("gs.scale", g.scale, g.scale > 0.0 && g.scale <= 1.0, "must be in (0, 1]")?;
        if g.every == 0 {
            bail!("host config key `gs.every` = 0: must be at least 1");
        }
        if g.enabled && !self.odometry.enabled {
            bail!("host config key `gs.enabled` = true needs `odometry.enabled` = true (the map is placed by it)");
        }
        if self.ros.lidar_stride == 0 || self.ros.state_every == 0 {
            bail!("host config keys `ros.lidar_stride` and `ros.state_every` must be at least 1");
        }
        let l = &self.sensors.lidar;
        for (key, v) in [("host_ip", Some(&l.host_ip)), ("device_ip", l.device_ip.as_ref())] {
            if let Some(v) = v
                && v.parse::<std::net::Ipv4Addr>().is_err()
            {
                bail!("host config key `sensors.lidar.{key}` = {v:?}: not an IPv4 address");
            }
        }
        if let Some(m) = &l.return_mode
            && !["first", "strongest", "dual"].contains(&m.as_str())
        {
            bail!("host config key `sensors.lidar.return_mode` = {m:?}: must be \"first\", \"strongest\" or \"dual\"");
        }
        check("sensors.lidar.latency_ms", l.latency_ms, (0.0..=1000.0).contains(&l.latency_ms), "must be 0..=1000 ms")?;
        let i = &self.sensors.imu;
        check("sensors.imu.latency_ms", i.latency_ms, (0.0..=1000.0).contains(&i.latency_ms), "must be 0..=1000 ms")?;
        if !drivers::n100::BAUD_RATES.contains(&i.baud) {
            bail!("host config key `sensors.imu.baud` = {}: the N100 runs at {:?}", i.baud, drivers::n100::BAUD_RATES);
        }
        check("sensors.imu.rate_hz", i.rate_hz, (1.0..=1000.0).contains(&i.rate_hz), "must be 1..=1000 Hz")?;
        check(
            "sensors.imu.stall_trip_ms",
            i.stall_trip_ms,
            i.stall_trip_ms >= 3000.0 / i.rate_hz && i.stall_trip_ms <= 1000.0,
            "must be at least three sample periods and at most 1000 ms",
        )?;
        let g = &self.log;
        if !(1..=65536).contains(&g.chunk_kib) {
            bail!("host config key `log.chunk_kib` = {}: must be 1..=65536", g.chunk_kib);
        }
        if !(1..=100).contains(&g.jpeg_quality) {
            bail!("host config key `log.jpeg_quality` = {}: must be 1..=100", g.jpeg_quality);
        }
        check(
            "log.flush_interval_s",
            g.flush_interval_s,
            (0.01..=60.0).contains(&g.flush_interval_s),
            "must be 0.01..=60 s",
        )?;
        check(
            "log.timing_interval_s",
            g.timing_interval_s,
            (0.1..=600.0).contains(&g.timing_interval_s),
            "must be 0.1..=600 s",
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_is_the_default_and_valid() {
        let c = RuntimeConfig::from_toml_str(DEFAULT_HOST_TOML).unwrap();
        assert_eq!(c, RuntimeConfig::default());
    }

    #[test]
    fn errors_name_the_key() {
        let bad = DEFAULT_HOST_TOML.replace("rate_hz = 100.0", "rate_hz = 5.0");
        let e = RuntimeConfig::from_toml_str(&bad).unwrap_err().to_string();
        assert!(e.contains("control.rate_hz"), "{e}");
        let bad = DEFAULT_HOST_TOML.replace("[safety]", "[safety]\nbogus = 1");
        let e = format!("{:#}", RuntimeConfig::from_toml_str(&bad).unwrap_err());
        assert!(e.contains("bogus"), "{e}");
        let bad = DEFAULT_HOST_TOML.replace("max_missed_replies = 2", "max_missed_replies = 0");
        assert!(RuntimeConfig::from_toml_str(&bad).unwrap_err().to_string().contains("safety.max_missed_replies"));
        let bad = DEFAULT_HOST_TOML.replace("rate_hz = 100.0", "rate_hz = \"fast\"");
        let e = RuntimeConfig::from_toml_str(&bad).unwrap_err().to_string();
        assert!(e.contains("`control.rate_hz`") && e.contains("line") && e.contains("string"), "{e}");
        let bad = DEFAULT_HOST_TOML.replace("[calib.online]", "[calib.online]\nevry = 2");
        let e = RuntimeConfig::from_toml_str(&bad).unwrap_err().to_string();
        assert!(e.contains("calib.online") && e.contains("evry"), "{e}");
        let bad = DEFAULT_HOST_TOML.replace("image_format = \"jpeg\"", "image_format = \"webp\"");
        let e = RuntimeConfig::from_toml_str(&bad).unwrap_err().to_string();
        assert!(e.contains("`log.image_format`") && e.contains("webp") && e.contains("png"), "{e}");
        let bad = DEFAULT_HOST_TOML.replace("jpeg_quality = 90", "jpeg_quality = 0");
        assert!(RuntimeConfig::from_toml_str(&bad).unwrap_err().to_string().contains("log.jpeg_quality"));
    }

    #[test]
    fn a_file_error_names_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("host.toml");
        std::fs::write(&p, "[safety]\nmax_missed_replies = \"many\"\n").unwrap();
        let e = format!("{:#}", RuntimeConfig::load(&p).unwrap_err());
        assert!(e.contains("host.toml") && e.contains("`safety.max_missed_replies`") && e.contains("line 2"), "{e}");
    }
}
