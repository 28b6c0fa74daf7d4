//! `humanoid sensors`: the robot's own sensors — find them (`scan`), watch them (`monitor`), record them (`record`),
//! and serve their twins for other tools and tests (`sim`).

use std::collections::BTreeMap;
use std::io::Write;
use std::net::{Ipv4Addr, SocketAddrV4, UdpSocket};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use drivers::livox::control::{Control, Frame, Message, code_str};
use drivers::livox::{HostEvent, LivoxDriver, LivoxEvent, LivoxStats};
use drivers::n100::serial::{N100Driver, N100Event, N100Stats};
use hil_sim::devices::{LivoxFaults, LivoxTwin, LivoxTwinConfig, N100Faults, N100Twin, N100TwinConfig};
use kinematics::{Joint, JointVector, RobotModel, Side};
use msgs::{Stamp, topics};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

use super::servo::stop_flag;
use crate::runtime::config::{ImuDriver, LidarDriver, RuntimeConfig};
use crate::runtime::devices::{livox_options, n100_options};
use crate::runtime::sensors::{PoseSample, SensorEvent, SensorFeed, SensorSim};

#[derive(Debug, Args)]
pub struct SensorsArgs {
    #[command(subcommand)]
    pub command: SensorsCommand,
}

/// Which devices `monitor` and `record` open: `[sensors]` of the config, or the flags.
#[derive(Debug, Args, Clone)]
pub struct DeviceFlags {
    /// Runtime config whose `[sensors]` names the devices (default: the shipped config/host.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The N100 on this serial port (overrides `sensors.imu`).
    #[arg(long)]
    pub imu: Option<String>,
    /// The Mid-70, with `sensors.lidar`'s addresses (overrides `sensors.lidar.driver`).
    #[arg(long)]
    pub lidar: bool,
    /// This computer's address on the LiDAR's network (overrides `sensors.lidar.host_ip`).
    #[arg(long)]
    pub host_ip: Option<Ipv4Addr>,
    /// The Mid-70's address (overrides `sensors.lidar.device_ip`; absent: the first one broadcasting).
    #[arg(long)]
    pub device_ip: Option<Ipv4Addr>,
    /// Port to hear Livox broadcasts on (overrides `sensors.lidar.broadcast_port`).
    #[arg(long)]
    pub broadcast_port: Option<u16>,
}

#[derive(Debug, Subcommand)]
pub enum SensorsCommand {
    /// Livox devices broadcasting on the network and N100 IMUs on serial ports.
    Scan {
        /// Listen for Livox broadcasts this long [s].
        #[arg(long, default_value_t = 2.0)]
        seconds: f64,
        #[arg(long, default_value_t = 55000)]
        broadcast_port: u16,
        /// Serial ports to probe for an N100 (default: /dev/ttyUSB*, /dev/ttyACM*, /dev/humanoid-*).
        #[arg(long)]
        probe: Vec<String>,
        #[arg(long, default_value_t = 921_600)]
        baud: u32,
        #[arg(long)]
        json: bool,
    },
    /// Rates, drops, status, temperatures and clock offsets of the devices, live (one line a second).
    Monitor {
        #[command(flatten)]
        devices: DeviceFlags,
        /// Stop after this long [s] (default: until Ctrl-C).
        #[arg(long)]
        seconds: Option<f64>,
        /// One JSON object a second instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Record the devices to MCAP (the layout of `sim record`: /livox/lidar, /imu/data).
    Record {
        #[command(flatten)]
        devices: DeviceFlags,
        #[arg(long)]
        out: PathBuf,
        /// Seconds to record (default: until Ctrl-C).
        #[arg(long)]
        duration: Option<f64>,
    },
    /// Serve the sensors' twins (the simulated Mid-70 on UDP, the N100 on a pty), from a standing robot or, with
    /// `--servos`, from the simulated servos' measured posture (a kinematic body on its stance foot). Prints one
    /// JSON line with where each twin is, first.
    Sim {
        #[arg(long)]
        lidar: bool,
        #[arg(long)]
        imu: bool,
        /// Also serve the servo bus on a pty and move the sensors with the robot that walks on it.
        #[arg(long)]
        servos: bool,
        /// Runtime config (its `sim.world`, `sim.sensors`, `sim.seed`, `files.robot`).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Address the Mid-70 twin answers on (its command port 65000).
        #[arg(long, default_value = "127.0.0.1")]
        bind: Ipv4Addr,
        #[arg(long, default_value_t = 65000)]
        cmd_port: u16,
        /// Where its broadcasts go (default: port 55000 of `--bind`).
        #[arg(long)]
        broadcast_to: Option<SocketAddrV4>,
        /// How far behind real time the twins send (the simulation needs the motion after a sample) [s].
        #[arg(long, default_value_t = 0.2)]
        delay: f64,
        /// `lidar:loss=P`, `lidar:reorder=P`, `lidar:duplicate=P`, `lidar:corrupt@T`, `lidar:reboot=SECS@T`,
        /// `lidar:status=dirty|motor|temperature|voltage|fan|firmware|system@T`, `imu:crc@T`, `imu:truncate@T`,
        /// `imu:garbage@T`, `imu:stall=SECS@T` (T in seconds from the start).
        #[arg(long)]
        fault: Vec<String>,
        /// Write the body's true pose (TUM: t x y z qx qy qz qw, t in Unix seconds) here.
        #[arg(long)]
        truth: Option<PathBuf>,
        #[arg(long)]
        duration: Option<f64>,
        /// Threads for the simulated sensors' ray casting (0: one a core).
        #[arg(long, default_value_t = 0)]
        threads: usize,
    },
}

pub fn run(a: &SensorsArgs) -> Result<()> {
    match &a.command {
        SensorsCommand::Scan { seconds, broadcast_port, probe, baud, json } => {
            scan(*seconds, *broadcast_port, probe, *baud, *json)
        }
        SensorsCommand::Monitor { devices, seconds, json } => monitor(devices, *seconds, *json),
        SensorsCommand::Record { devices, out, duration } => record(devices, out, *duration),
        SensorsCommand::Sim {
            lidar,
            imu,
            servos,
            config,
            bind,
            cmd_port,
            broadcast_to,
            delay,
            fault,
            truth,
            duration,
            threads,
        } => {
            let faults = parse_faults(fault)?;
            if *threads > 0 {
                let _ = rayon::ThreadPoolBuilder::new().num_threads(*threads).build_global();
            }
            let o = SimOptions {
                lidar: *lidar,
                imu: *imu,
                servos: *servos,
                bind: *bind,
                cmd_port: *cmd_port,
                broadcast_to: broadcast_to.unwrap_or(SocketAddrV4::new(*bind, 55000)),
                delay: *delay,
                truth: truth.clone(),
                duration: *duration,
            };
            sim(config.as_deref(), o, faults)
        }
    }
}

// ---------------------------------------------------------------------------------------------------------------
// scan

fn scan(seconds: f64, broadcast_port: u16, probe: &[String], baud: u32, json: bool) -> Result<()> {
    let mut lidars: BTreeMap<String, serde_json::Value> = BTreeMap::new();
    match UdpSocket::bind(SocketAddrV4::new(Ipv4Addr::UNSPECIFIED, broadcast_port)) {
        Ok(sock) => {
            sock.set_read_timeout(Some(Duration::from_millis(50)))?;
            let t0 = Instant::now();
            let mut buf = [0u8; 512];
            while t0.elapsed().as_secs_f64() < seconds {
                if let Ok((n, from)) = sock.recv_from(&mut buf)
                    && let Ok(Frame { body: Control::Msg(Message::Broadcast { code, device_type }), .. }) =
                        Frame::decode(&buf[..n])
                {
                    let code = code_str(&code);
                    lidars.insert(
                        code.clone(),
                        serde_json::json!({"broadcast_code": code, "type": format!("{device_type:?}"), "ip": from.ip().to_string()}),
                    );
                }
            }
        }
        Err(e) => tracing::warn!(
            "Livox broadcasts: cannot listen on UDP port {broadcast_port} ({e}); is another driver running?"
        ),
    }
    let ports: Vec<String> = if probe.is_empty() {
        let mut v: Vec<String> =
            serialport::available_ports().map(|p| p.into_iter().map(|p| p.port_name).collect()).unwrap_or_default();
        if let Ok(d) = std::fs::read_dir("/dev") {
            v.extend(d.flatten().map(|e| e.path().display().to_string()).filter(|p| p.starts_with("/dev/humanoid-")));
        }
        v.retain(|p| p.contains("ttyUSB") || p.contains("ttyACM") || p.contains("humanoid-"));
        v.sort();
        v.dedup();
        v
    } else {
        probe.to_vec()
    };
    let mut imus = Vec::new();
    for p in &ports {
        match probe_n100(p, baud) {
            Ok(Some(rate)) => imus.push(serde_json::json!({"port": p, "device": "N100", "baud": baud, "imu_hz": rate})),
            Ok(None) => imus.push(serde_json::json!({"port": p, "device": null, "note": "no FDILink frames"})),
            Err(e) => imus.push(serde_json::json!({"port": p, "device": null, "error": format!("{e:#}")})),
        }
    }
    if json {
        println!("{}", serde_json::json!({"lidars": lidars.values().collect::<Vec<_>>(), "serial": imus}));
        return Ok(());
    }
    println!("Livox devices heard on UDP {broadcast_port} in {seconds} s: {}", lidars.len());
    for l in lidars.values() {
        println!(
            "  {}  {}  at {}",
            l["broadcast_code"].as_str().unwrap_or(""),
            l["type"].as_str().unwrap_or(""),
            l["ip"].as_str().unwrap_or("")
        );
    }
    println!("serial ports probed for an N100 at {baud} baud: {}", ports.len());
    for i in &imus {
        match i["device"].as_str() {
            Some(d) => println!(
                "  {}  {d}, IMU frames at {:.0} Hz",
                i["port"].as_str().unwrap_or(""),
                i["imu_hz"].as_f64().unwrap_or(0.0)
            ),
            None => println!(
                "  {}  -  {}",
                i["port"].as_str().unwrap_or(""),
                i["error"].as_str().or(i["note"].as_str()).unwrap_or("")
            ),
        }
    }
    Ok(())
}

/// Reads a port for 0.3 s: the rate of valid IMU frames, `None` when none came.
fn probe_n100(port: &str, baud: u32) -> Result<Option<f64>> {
    let mut p = serialport::new(port, baud)
        .timeout(Duration::from_millis(5))
        .open()
        .with_context(|| format!("opening {port}"))?;
    let mut d = drivers::n100::Decoder::new();
    let mut buf = [0u8; 512];
    // What the port buffered before it was opened is old: drop 50 ms, then count for 300 ms.
    let t_open = Instant::now();
    while t_open.elapsed() < Duration::from_millis(50) {
        let _ = std::io::Read::read(&mut p, &mut buf);
    }
    let t0 = Instant::now();
    let mut n = 0u32;
    while t0.elapsed() < Duration::from_millis(300) {
        if let Ok(k) = std::io::Read::read(&mut p, &mut buf) {
            d.push(&buf[..k]);
            while let Some(x) = d.next() {
                if let drivers::n100::Decoded::Frame { payload: drivers::n100::Payload::Imu(_), .. } = x {
                    n += 1;
                }
            }
        }
    }
    Ok((n > 0).then(|| f64::from(n) / 0.3))
}

// ---------------------------------------------------------------------------------------------------------------
// monitor and record

struct Devices {
    lidar: Option<LivoxDriver>,
    imu: Option<N100Driver>,
}

fn open_devices(f: &DeviceFlags) -> Result<Devices> {
    let (mut cfg, _) = RuntimeConfig::load_or_shipped(f.config.as_deref())?;
    if let Some(p) = &f.imu {
        cfg.sensors.imu.driver = ImuDriver::N100;
        cfg.sensors.imu.port = p.clone();
    }
    if f.lidar {
        cfg.sensors.lidar.driver = LidarDriver::Livox;
    }
    if let Some(ip) = f.host_ip {
        cfg.sensors.lidar.host_ip = ip.to_string();
    }
    if let Some(ip) = f.device_ip {
        cfg.sensors.lidar.device_ip = Some(ip.to_string());
    }
    if let Some(p) = f.broadcast_port {
        cfg.sensors.lidar.broadcast_port = p;
    }
    cfg.validate()?;
    let clock = drivers::wall_clock();
    let lidar = match cfg.sensors.lidar.driver {
        LidarDriver::Livox => Some(
            LivoxDriver::start(livox_options(&cfg.sensors.lidar)?, clock.clone())
                .with_context(|| format!("the Mid-70 driver on {}", cfg.sensors.lidar.host_ip))?,
        ),
        // The ROS 2 topics are watched with `ros2 topic hz`; this tool talks to the devices themselves.
        LidarDriver::Ros2 | LidarDriver::Off => None,
    };
    let imu = match cfg.sensors.imu.driver {
        ImuDriver::N100 => Some(
            N100Driver::open(n100_options(&cfg.sensors.imu), clock)
                .with_context(|| format!("the IMU on {}", cfg.sensors.imu.port))?,
        ),
        ImuDriver::Ros2 | ImuDriver::Off => None,
    };
    if lidar.is_none() && imu.is_none() {
        bail!(
            "no sensor to open: `[sensors.lidar] driver = \"livox\"` / `[sensors.imu] driver = \"n100\"` in host.toml, or --lidar / --imu PORT"
        );
    }
    Ok(Devices { lidar, imu })
}

fn monitor(f: &DeviceFlags, seconds: Option<f64>, json: bool) -> Result<()> {
    let d = open_devices(f)?;
    let stop = stop_flag();
    let t0 = Instant::now();
    let (mut last_l, mut last_i): (Option<LivoxStats>, Option<N100Stats>) = (None, None);
    let mut events: Vec<String> = Vec::new();
    while !stop.load(Ordering::SeqCst) && seconds.is_none_or(|s| t0.elapsed().as_secs_f64() < s) {
        let tick = Instant::now();
        while tick.elapsed() < Duration::from_secs(1) && !stop.load(Ordering::SeqCst) {
            if let Some(l) = &d.lidar {
                for e in l.events().try_iter() {
                    match e {
                        LivoxEvent::Frame(_) | LivoxEvent::Device(HostEvent::Seen { .. }) => {}
                        other => events.push(format!("lidar: {other:?}")),
                    }
                }
            }
            if let Some(i) = &d.imu {
                for e in i.events().try_iter() {
                    if !matches!(e, N100Event::Imu(_)) {
                        events.push(format!("imu: {e:?}"));
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let t = t0.elapsed().as_secs_f64();
        let mut line = serde_json::json!({"t": (t * 10.0).round() / 10.0});
        if let Some(l) = &d.lidar {
            let s = l.stats();
            let p = last_l.as_ref();
            let dp = |f: fn(&LivoxStats) -> u64| f(&s) - p.map_or(0, f);
            line["lidar"] = serde_json::json!({
                "connected": s.connected, "code": s.code,
                "frames_per_s": dp(|x| x.stream.frames), "points_per_s": dp(|x| x.stream.points),
                "incomplete_frames": s.stream.incomplete_frames, "missing_packets": s.stream.missing_packets,
                "duplicates": s.stream.duplicates, "late": s.stream.late, "bad_packets": s.bad_packets,
                "reconnects": s.reconnects, "status": format!("{:#010x}", s.status), "problems": s.problems,
                "cpu_percent": (dp(|x| x.cpu_ns as u64) as f64 * 1e-7 * 10.0).round() / 10.0,
                "clock_offset_s": s.clock.map(|c| c.offset_ns as f64 * 1e-9),
                "latency_ms": s.clock.map(|c| c.latency_ns as f64 * 1e-6),
                "drift_ppm": s.clock.map(|c| (c.drift_ppm * 10.0).round() / 10.0),
            });
            last_l = Some(s);
        }
        if let Some(i) = &d.imu {
            let s = i.stats();
            let p = last_i.as_ref();
            let dp = |f: fn(&N100Stats) -> u64| f(&s) - p.map_or(0, f);
            line["imu"] = serde_json::json!({
                "imu_hz": dp(|x| x.imu_frames), "ahrs_hz": dp(|x| x.ahrs_frames),
                "crc_errors": s.crc_errors, "framing_errors": s.framing_errors, "seq_gaps": s.seq_gaps,
                "stalls": s.stalls, "temperature_c": s.temperature_c,
                "cpu_percent": (dp(|x| x.cpu_ns as u64) as f64 * 1e-7 * 10.0).round() / 10.0,
                "clock_offset_s": s.clock.map(|c| c.offset_ns as f64 * 1e-9),
                "latency_ms": s.clock.map(|c| c.latency_ns as f64 * 1e-6),
                "drift_ppm": s.clock.map(|c| (c.drift_ppm * 10.0).round() / 10.0),
            });
            last_i = Some(s);
        }
        if !events.is_empty() {
            line["events"] = serde_json::json!(std::mem::take(&mut events));
        }
        if json {
            println!("{line}");
        } else {
            print_monitor_line(&line);
        }
        let _ = std::io::stdout().flush();
    }
    Ok(())
}

fn print_monitor_line(v: &serde_json::Value) {
    let mut s = format!("{:>6.1} s", v["t"].as_f64().unwrap_or(0.0));
    let ms = |x: &serde_json::Value| x.as_f64().map_or("-".to_string(), |m| format!("{m:.1} ms"));
    // The device clock's offset (host − device) is a large number (Unix time − uptime): shown to the millisecond
    // it says whether the fit holds still; the latency above the fit is what moves.
    let off = |x: &serde_json::Value| x.as_f64().map_or("-".to_string(), |m| format!("{m:+.3} s"));
    if let Some(l) = v.get("lidar") {
        s += &format!(
            " | lidar {} {:>2} fps {:>6} pts/s, {} incomplete, {} missing, {} dup, clock {} ({} late), drift {} ppm, cpu {}%{}",
            if l["connected"].as_bool() == Some(true) { l["code"].as_str().unwrap_or("") } else { "(not connected)" },
            l["frames_per_s"],
            l["points_per_s"],
            l["incomplete_frames"],
            l["missing_packets"],
            l["duplicates"],
            off(&l["clock_offset_s"]),
            ms(&l["latency_ms"]),
            l["drift_ppm"],
            l["cpu_percent"],
            match l["problems"].as_array() {
                Some(p) if !p.is_empty() =>
                    format!(", STATUS: {}", p.iter().filter_map(|x| x.as_str()).collect::<Vec<_>>().join(", ")),
                _ => String::new(),
            }
        );
    }
    if let Some(i) = v.get("imu") {
        s += &format!(
            " | imu {:>3} Hz, {} crc errors, {} stalls, {} °C, clock {} ({} late), drift {} ppm, cpu {}%",
            i["imu_hz"],
            i["crc_errors"],
            i["stalls"],
            i["temperature_c"].as_f64().map_or("-".into(), |t| format!("{t:.1}")),
            off(&i["clock_offset_s"]),
            ms(&i["latency_ms"]),
            i["drift_ppm"],
            i["cpu_percent"]
        );
    }
    println!("{s}");
    if let Some(e) = v["events"].as_array() {
        for x in e {
            println!("         event: {}", x.as_str().unwrap_or(""));
        }
    }
}

fn record(f: &DeviceFlags, out: &Path, duration: Option<f64>) -> Result<()> {
    let d = open_devices(f)?;
    // Written beside the target and renamed at the end: an interrupted recording never leaves a file that looks
    // whole (`humanoid log recover` reads the .part).
    let part = out.with_extension("mcap.part");
    let mut w = msgs::McapWriter::create(&part).with_context(|| format!("creating {}", part.display()))?;
    let ch_lidar = w.add(topics::LIDAR)?;
    let ch_imu = w.add(topics::IMU)?;
    let stop = stop_flag();
    let t0 = Instant::now();
    let (mut n_lidar, mut n_imu, mut incomplete) = (0u64, 0u64, 0u64);
    while !stop.load(Ordering::SeqCst) && duration.is_none_or(|s| t0.elapsed().as_secs_f64() < s) {
        let mut idle = true;
        if let Some(i) = &d.imu {
            for e in i.events().try_iter() {
                idle = false;
                match e {
                    N100Event::Imu(s) => {
                        w.write(ch_imu, s.stamp, &s.to_ros())?;
                        n_imu += 1;
                    }
                    other => tracing::warn!("imu: {other:?}"),
                }
            }
        }
        if let Some(l) = &d.lidar {
            for e in l.events().try_iter() {
                idle = false;
                match e {
                    LivoxEvent::Frame(fr) => {
                        let end = fr.frame.time_span().map_or(fr.frame.stamp, |s| s.1);
                        w.write(ch_lidar, end, &fr.frame.to_pointcloud2())?;
                        n_lidar += 1;
                        incomplete += u64::from(fr.missing_packets > 0);
                    }
                    LivoxEvent::Device(HostEvent::Seen { .. }) => {}
                    other => tracing::warn!("lidar: {other:?}"),
                }
            }
        }
        if idle {
            std::thread::sleep(Duration::from_millis(5));
        }
    }
    let mut meta = BTreeMap::new();
    meta.insert("source".to_string(), "humanoid sensors record".to_string());
    meta.insert("lidar_frames".to_string(), n_lidar.to_string());
    meta.insert("lidar_incomplete_frames".to_string(), incomplete.to_string());
    meta.insert("imu_samples".to_string(), n_imu.to_string());
    w.write_metadata("recording", meta)?;
    w.finish()?;
    std::fs::rename(&part, out).with_context(|| format!("renaming {} to {}", part.display(), out.display()))?;
    println!(
        "{}",
        serde_json::json!({"out": out.display().to_string(), "lidar_frames": n_lidar, "lidar_incomplete_frames": incomplete,
            "imu_samples": n_imu, "seconds": t0.elapsed().as_secs_f64()})
    );
    Ok(())
}

// ---------------------------------------------------------------------------------------------------------------
// sim

struct SimOptions {
    lidar: bool,
    imu: bool,
    servos: bool,
    bind: Ipv4Addr,
    cmd_port: u16,
    broadcast_to: SocketAddrV4,
    delay: f64,
    truth: Option<PathBuf>,
    duration: Option<f64>,
}

/// Parses `--fault` specs into the twins' fault sets.
fn parse_faults(specs: &[String]) -> Result<(LivoxFaults, N100Faults)> {
    let (mut l, mut i) = (LivoxFaults::default(), N100Faults::default());
    for s in specs {
        let bad = || anyhow::anyhow!("--fault {s:?}: see `humanoid sensors sim --help` for the forms");
        let (dev, rest) = s.split_once(':').ok_or_else(bad)?;
        let (what, at) = match rest.split_once('@') {
            Some((w, t)) => (w, Some(t.parse::<f64>().map_err(|_| bad())?)),
            None => (rest, None),
        };
        let (name, value) = match what.split_once('=') {
            Some((n, v)) => (n, Some(v)),
            None => (what, None),
        };
        let num = || -> Result<f64> {
            let v: f64 = value.ok_or_else(bad)?.parse().map_err(|_| bad())?;
            if v.is_finite() && v >= 0.0 { Ok(v) } else { Err(bad()) }
        };
        let at = || at.filter(|t| t.is_finite() && *t >= 0.0).ok_or_else(bad);
        match (dev, name) {
            ("lidar", "loss") => l.loss = num()?.min(1.0),
            ("lidar", "reorder") => l.reorder = num()?.min(1.0),
            ("lidar", "duplicate") => l.duplicate = num()?.min(1.0),
            ("lidar", "corrupt") => l.corrupt_at.push(at()?),
            ("lidar", "reboot") => l.reboot_at.push((at()?, num()?)),
            ("lidar", "status") => {
                let h = hil_sim::devices::livox::health_from_name(value.ok_or_else(bad)?).ok_or_else(bad)?;
                l.status_at.push((at()?, h));
            }
            ("imu", "crc") => i.bad_crc_at.push(at()?),
            ("imu", "truncate") => i.truncate_at.push(at()?),
            ("imu", "garbage") => i.garbage_at.push(at()?),
            ("imu", "stall") => i.stall_at.push((at()?, num()?)),
            _ => return Err(bad()),
        }
    }
    Ok((l, i))
}

/// The robot's body moved by its servos: the lower foot stands on the floor (flat, where it was put down), and
/// the pelvis hangs from it through the measured legs. What a kinematic walk's truth is.
struct ServoBody {
    model: RobotModel,
    bus: hil_sim::SharedBus,
    stance: Side,
    t_world_stance: Isometry3<f64>,
    q: JointVector,
}

impl ServoBody {
    fn new(model: &RobotModel, bus: hil_sim::SharedBus, t_world_start: Isometry3<f64>) -> ServoBody {
        let mut b = ServoBody {
            model: model.clone(),
            bus,
            stance: Side::Left,
            t_world_stance: Isometry3::identity(),
            q: JointVector::ZERO,
        };
        b.read();
        // Standing at the start: the base above `t_world_start` with its lower foot on the floor.
        let (side, foot) = b.lower_foot();
        b.stance = side;
        let base = t_world_start * Translation3::new(0.0, 0.0, -foot.translation.z);
        b.t_world_stance = flat(&(base * foot));
        b
    }

    /// The joints from the servos' shafts (continuous, as the body really moves; the encoder's 4096 steps would
    /// put 1.5 mrad steps into the motion the IMU differentiates).
    fn read(&mut self) {
        let bus = hil_sim::link::lock(&self.bus);
        let step = self.model.rad_per_step();
        for j in Joint::ALL {
            let info = self.model.joint(j);
            if let Some(s) = bus.servo(info.servo_id) {
                let d = s.shaft_angle() - f64::from(info.zero_offset) * step;
                // Unwrapped around the zero offset, as the encoder reading is.
                let d = (d + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
                self.q[j] = (info.sign * d).clamp(info.lower - 0.05, info.upper + 0.05);
            }
        }
    }

    fn lower_foot(&self) -> (Side, Isometry3<f64>) {
        let l = self.model.t_base_foot(Side::Left, &self.q);
        let r = self.model.t_base_foot(Side::Right, &self.q);
        if l.translation.z <= r.translation.z { (Side::Left, l) } else { (Side::Right, r) }
    }

    /// Reads the servos and returns `T_world_base` and the joints.
    fn update(&mut self) -> (Isometry3<f64>, JointVector) {
        self.read();
        let t_base_stance = self.model.t_base_foot(self.stance, &self.q);
        let t_world_base = self.t_world_stance * t_base_stance.inverse();
        let (side, foot) = self.lower_foot();
        // The other foot takes the weight once it is clearly lower (2 mm: no chatter in double support).
        if side != self.stance && foot.translation.z < t_base_stance.translation.z - 0.002 {
            self.stance = side;
            self.t_world_stance = flat(&(t_world_base * foot));
        }
        (t_world_base, self.q)
    }
}

/// A foot put down flat: its position on the floor and its heading.
fn flat(t: &Isometry3<f64>) -> Isometry3<f64> {
    let (_, _, yaw) = t.rotation.euler_angles();
    Isometry3::from_parts(
        Translation3::new(t.translation.x, t.translation.y, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    )
}

fn sim(config: Option<&Path>, o: SimOptions, (lf, imf): (LivoxFaults, N100Faults)) -> Result<()> {
    if !o.lidar && !o.imu && !o.servos {
        bail!("nothing to serve: --lidar, --imu and/or --servos");
    }
    if !(0.0..=5.0).contains(&o.delay) {
        bail!("--delay {}: must be 0..=5 s", o.delay);
    }
    let (cfg, _) = RuntimeConfig::load_or_shipped(config)?;
    cfg.validate()?;
    let robot = cfg.open(&cfg.files.robot)?;
    let model = RobotModel::from_toml_named(&robot.text, &robot.path())?;
    let scfg = crate::runtime::session::sensors_config(&cfg)?;
    let world = {
        let w = cfg.open(&cfg.sim.world)?;
        hil_sim::sensors::World::from_toml_str(&w.text, &w.path())?
    };
    let dt = 1.0 / cfg.control.rate_hz;
    let mut sim = SensorSim::new(scfg, world, &model, cfg.sim.seed, o.lidar, false, dt)?;
    let t_world_start = sim.t_world_odom();

    let servo_server = if o.servos {
        let bus = hil_sim::shared_bus(
            &hil_sim::SimBusConfig {
                servos: 18,
                baud: cfg.bus.baud,
                return_delay_us: Some(cfg.bus.return_delay_us),
                pacing: true,
            },
            &hil_sim::servo::ServoParams::default(),
        );
        let options = hil_sim::PtyOptions {
            realtime_priority: Some(servo_ctl::rt::TWIN_PRIORITY),
            ..hil_sim::PtyOptions::default()
        };
        Some(hil_sim::PtyServer::spawn_with(bus, options).context("starting the servo twin on a pty")?)
    } else {
        None
    };
    let lidar = if o.lidar {
        Some(
            LivoxTwin::start(LivoxTwinConfig {
                bind_ip: o.bind,
                cmd_port: o.cmd_port,
                broadcast_to: o.broadcast_to,
                faults: lf,
                delay_s: o.delay,
                ..LivoxTwinConfig::default()
            })
            .with_context(|| format!("the Mid-70 twin on {}:{}", o.bind, o.cmd_port))?,
        )
    } else {
        None
    };
    let imu = if o.imu {
        Some(N100Twin::start(N100TwinConfig { faults: imf, delay_s: o.delay, ..N100TwinConfig::default() })?)
    } else {
        None
    };
    let epoch = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({
            "servos": servo_server.as_ref().map(|s| s.path().display().to_string()),
            "imu": imu.as_ref().map(|i| i.path().display().to_string()),
            "lidar": lidar.as_ref().map(|_| format!("{}:{}", o.bind, o.cmd_port)),
            "broadcast_to": lidar.as_ref().map(|_| o.broadcast_to.to_string()),
            "delay_s": o.delay,
        })
    );
    let _ = std::io::stdout().flush();
    let mut body = servo_server.as_ref().map(|s| ServoBody::new(&model, s.bus().clone(), t_world_start));
    let standing = {
        let foot = model.t_base_foot(Side::Left, &JointVector::ZERO);
        t_world_start * Translation3::new(0.0, 0.0, -foot.translation.z)
    };
    let mut truth = match &o.truth {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    let (ltx, itx) = (lidar.as_ref().map(|l| l.frames()), imu.as_ref().map(|i| i.samples()));
    // The body is sampled on time here; the sensors are simulated on a thread of their own (a LiDAR frame's ray
    // casting takes tens of milliseconds, which would otherwise delay the next readings of the servos).
    let (pose_tx, pose_rx) = crossbeam_channel::unbounded::<PoseSample>();
    let simulate = std::thread::Builder::new()
        .name("twin-sensors".into())
        .spawn(move || {
            for pose in pose_rx.iter() {
                sim.push(pose, &mut |e| match e {
                    SensorEvent::Imu(s) => {
                        if let Some(tx) = &itx {
                            let _ = tx.try_send(s);
                        }
                    }
                    SensorEvent::Lidar(f) => {
                        if let Some(tx) = &ltx {
                            let _ = tx.try_send((*f).clone());
                        }
                    }
                    SensorEvent::Camera(_) => {}
                });
            }
        })
        .context("starting the sensor simulation")?;
    let stop = stop_flag();
    let t0 = Instant::now();
    let mut k = 0u64;
    while !stop.load(Ordering::SeqCst) && o.duration.is_none_or(|d| t0.elapsed().as_secs_f64() < d) {
        let t = k as f64 * dt;
        let wait = t - t0.elapsed().as_secs_f64();
        if wait > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(wait));
        }
        let (t_world_base, q) = match &mut body {
            Some(b) => b.update(),
            None => (standing, JointVector::ZERO),
        };
        if let Some(w) = &mut truth {
            // One line at a time through the one TUM writer (the file grows while the twin runs).
            let line = slam::eval::traj::format_tum(&[(Stamp::from_secs_f64(epoch + t), t_world_base)]);
            w.write_all(line.as_bytes())?;
        }
        let _ = pose_tx.send(PoseSample { stamp: Stamp::from_secs_f64(t), t_world_base, joints: q, imu: Vec::new() });
        k += 1;
    }
    drop(pose_tx);
    let _ = simulate.join();
    if let Some(w) = &mut truth {
        w.flush()?;
    }
    let summary = serde_json::json!({
        "seconds": t0.elapsed().as_secs_f64(),
        "lidar": lidar.map(|l| { let s = l.stop(); serde_json::json!({"packets_sent": s.packets_sent, "lost": s.packets_lost,
            "duplicated": s.duplicated, "reordered": s.reordered, "corrupted": s.corrupted, "reboots": s.reboots,
            "connections": s.connections}) }),
        "imu": imu.map(|i| { let s = i.stop(); serde_json::json!({"frames": s.frames, "bad_crc": s.bad_crc,
            "truncated": s.truncated, "garbage": s.garbage, "stalls": s.stalls}) }),
    });
    eprintln!("{summary}");
    drop(servo_server);
    Ok(())
}
