//! `config/host.toml`: the runtime's settings — loop rate, clock, command limits, safety thresholds, simulator,
//! odometry, ROS 2 and the log. Every key has a default (the shipped file's values), unknown keys are errors, and
//! every value is range-checked on load with an error that names the key. Paths are relative to the config file.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};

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
    pub bus: PortConfig,
    pub sim: SimConfig,
    pub odometry: OdometryConfig,
    pub gs: GaussianConfig,
    pub ros: RosConfig,
    pub log: LogConfig,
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
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RosConfig {
    pub enabled: bool,
    pub domain_id: u16,
    /// Only the loopback interface (a robot that talks to itself, and the tests).
    pub localhost_only: bool,
    /// `/lidar/points` carries every n-th point of a frame.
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
}

impl Default for ControlConfig {
    fn default() -> Self {
        ControlConfig { rate_hz: 100.0, crouch_time_s: 2.0, full_status_every: 10 }
    }
}

impl Default for ClockConfig {
    fn default() -> Self {
        ClockConfig { sim_speed: 0.0 }
    }
}

impl Default for FilesConfig {
    fn default() -> Self {
        FilesConfig { robot: "robot.toml".into(), gait: "gait.toml".into(), lio: None, gs: None }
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
        GaussianConfig { enabled: false, scale: 0.5, every: 1, map_out: None }
    }
}

impl Default for RosConfig {
    fn default() -> Self {
        RosConfig { enabled: true, domain_id: 0, localhost_only: true, lidar_stride: 8, state_every: 1 }
    }
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig { chunk_kib: 256, flush_interval_s: 0.5, timing_interval_s: 1.0 }
    }
}

fn check(key: &str, value: f64, ok: bool, what: &str) -> Result<()> {
    if !(value.is_finite() && ok) {
        bail!("host config key `{key}` = {value}: {what}");
    }
    Ok(())
}

impl RuntimeConfig {
    /// Reads, parses and validates `path`; relative paths inside are made relative to its folder.
    pub fn load(path: &Path) -> Result<(RuntimeConfig, String)> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut cfg = Self::from_toml_str(&text).with_context(|| format!("{}", path.display()))?;
        let dir = path.parent().unwrap_or(Path::new("."));
        cfg.resolve(dir);
        Ok((cfg, text))
    }

    /// Parses and validates (paths stay as written).
    pub fn from_toml_str(text: &str) -> Result<RuntimeConfig> {
        let cfg: RuntimeConfig = toml::from_str(text).map_err(|e| anyhow::anyhow!("{}", e.to_string().trim()))?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// The shipped config with its paths resolved against the workspace's `config/` folder.
    pub fn shipped() -> Result<(RuntimeConfig, String)> {
        let mut cfg = Self::from_toml_str(DEFAULT_HOST_TOML)?;
        cfg.resolve(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../config"));
        Ok((cfg, DEFAULT_HOST_TOML.to_string()))
    }

    fn resolve(&mut self, dir: &Path) {
        let abs = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = dir.join(&*p);
            }
        };
        abs(&mut self.files.robot);
        abs(&mut self.files.gait);
        for p in [&mut self.files.lio, &mut self.files.gs, &mut self.gs.map_out].into_iter().flatten() {
            abs(p);
        }
        abs(&mut self.sim.world);
        abs(&mut self.sim.sensors);
    }

    pub fn validate(&self) -> Result<()> {
        let c = &self.control;
        check("control.rate_hz", c.rate_hz, (10.0..=1000.0).contains(&c.rate_hz), "must be 10..=1000 Hz")?;
        check("control.crouch_time_s", c.crouch_time_s, (0.5..=30.0).contains(&c.crouch_time_s), "must be 0.5..=30 s")?;
        if c.full_status_every == 0 {
            bail!("host config key `control.full_status_every` = 0: must be at least 1");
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
        let g = &self.log;
        if !(1..=65536).contains(&g.chunk_kib) {
            bail!("host config key `log.chunk_kib` = {}: must be 1..=65536", g.chunk_kib);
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
    }
}
