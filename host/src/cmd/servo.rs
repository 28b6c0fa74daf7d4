//! `humanoid servo ...`: the STS3215 bus tools, on a real port (`--port`) or the simulated robot (`--sim`).
//!
//! Every value is checked before the port is opened, so an invalid command never moves a servo.

use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use clap::{Args, Subcommand, ValueEnum};
use hil_sim::servo::ServoParams;
use hil_sim::{PtyOptions, PtyServer, PtyTiming, ServoFaults, SimBusConfig, SimTransport};
use servo_ctl::table::{self, Register};
use servo_ctl::{Bus, BusConfig, Goal, SerialTransport, ServoBus, ServoError, ServoOps, StateFields, TorqueMode};

#[derive(Debug, Args)]
pub struct ServoArgs {
    #[command(flatten)]
    pub conn: Connection,
    #[command(subcommand)]
    pub command: ServoCommand,
}

/// Where the servos are.
#[derive(Debug, Clone, Args)]
pub struct Connection {
    /// Serial device of the bus adapter (e.g. /dev/ttyUSB0, or a simulator's /dev/pts/N).
    #[arg(long, global = true, conflicts_with = "sim")]
    pub port: Option<String>,
    /// Use the simulated robot (18 servos, ids 1..=18) in-process instead of a port.
    #[arg(long, global = true)]
    pub sim: bool,
    /// Line rate.
    #[arg(long, global = true, default_value_t = 1_000_000)]
    pub baud: u32,
    /// The servos' return delay [µs] (register 7 × 2 µs; factory 500). Used for timeouts, and set on the simulator.
    #[arg(long, global = true)]
    pub return_delay_us: Option<u32>,
    /// Adapter latency added to every timeout [ms] (an FTDI with latency_timer = 1: 1 ms).
    #[arg(long, global = true, default_value_t = 1.0)]
    pub latency_ms: f64,
    /// Extra attempts after a lost or garbled reply.
    #[arg(long, global = true, default_value_t = 1)]
    pub retries: u8,
    /// Which driver talks to the bus.
    #[arg(long, global = true, value_enum, default_value_t = Backend::Native)]
    pub backend: Backend,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Backend {
    /// Our Rust driver.
    Native,
    /// Feetech's Python SDK (scservo_sdk) through pyo3.
    Vendor,
}

#[derive(Debug, Subcommand)]
pub enum ServoCommand {
    /// Find servos: ping every id (at one or several baud rates).
    Scan {
        /// Ids to try, e.g. `0-252`, `1-18`, `1,3,7`.
        #[arg(long, default_value = "0-252")]
        ids: String,
        /// Also try every baud rate the STS3215 supports.
        #[arg(long)]
        all_bauds: bool,
        /// Baud rates to try, comma-separated (default: --baud).
        #[arg(long, value_delimiter = ',')]
        bauds: Vec<u32>,
        #[arg(long)]
        json: bool,
    },
    /// Ping one servo.
    Ping {
        #[arg(long)]
        id: u8,
    },
    /// Read a register by name (or every register with --all).
    Read {
        #[arg(long)]
        id: u8,
        /// Register name, e.g. present_position (see `humanoid servo registers`).
        #[arg(long, required_unless_present = "all")]
        reg: Option<String>,
        /// Dump the whole control table.
        #[arg(long)]
        all: bool,
        #[arg(long)]
        json: bool,
    },
    /// Write a register by name (EEPROM registers: unlock with `write --reg lock --value 0` first).
    Write {
        #[arg(long)]
        id: u8,
        #[arg(long)]
        reg: String,
        /// Raw value (or an SI value with --si).
        #[arg(long, allow_hyphen_values = true)]
        value: f64,
        /// The value is in SI units (rad, rad/s, V, °C, A, fraction).
        #[arg(long)]
        si: bool,
    },
    /// Change a servo's id safely (check the new id is free, write unlocked, verify, re-lock).
    SetId {
        #[arg(long)]
        id: u8,
        #[arg(long)]
        new_id: u8,
    },
    /// Change a servo's baud rate safely and follow it.
    SetBaud {
        #[arg(long)]
        id: u8,
        #[arg(long)]
        to: u32,
    },
    /// Make the present position the middle (2048) by writing the homing offset.
    CalibrateMiddle {
        #[arg(long)]
        id: u8,
    },
    /// Torque on, off or damped.
    Torque {
        /// Servo ids, e.g. `1-18`.
        #[arg(long, default_value = "1-18")]
        ids: String,
        #[arg(value_enum)]
        mode: TorqueArg,
    },
    /// Live table of every servo: position, speed, load, voltage, temperature, error bits.
    Monitor {
        #[arg(long, default_value = "1-18")]
        ids: String,
        /// Refresh rate [Hz].
        #[arg(long, default_value_t = 10.0)]
        rate: f64,
        /// Stop after this many seconds (default: until Ctrl-C).
        #[arg(long)]
        duration: Option<f64>,
        /// One reading, then exit.
        #[arg(long)]
        once: bool,
        /// One JSON object per reading instead of the table.
        #[arg(long)]
        json: bool,
        /// Move every servo in a gentle sine around the middle while monitoring (torque on).
        #[arg(long)]
        wiggle: bool,
    },
    /// The walking control cycle (SYNC_WRITE 18 goals + SYNC_READ position/speed/load) against the paced simulator on
    /// a pty: prints cycle statistics.
    Bench {
        #[arg(long, default_value_t = 18)]
        servos: u8,
        #[arg(long, default_value_t = 2000)]
        cycles: u32,
        /// Simulator without wire pacing: measures the host's own cost per cycle.
        #[arg(long)]
        no_pacing: bool,
        /// Leave the simulator's thread and the bench's own under normal scheduling (by default both ask for
        /// SCHED_FIFO, so the bench measures the bus, not the scheduler); shows what CPU load costs them.
        #[arg(long)]
        no_realtime: bool,
        #[arg(long)]
        json: bool,
        /// Draw the cycle-time histogram against the theoretical wire time as a PNG.
        #[arg(long, value_name = "bench.png")]
        plot: Option<PathBuf>,
    },
    /// Serve a simulated robot on a pseudo-terminal; prints its path as the first line of stdout.
    Sim {
        /// Serve on a pty (the only way for now; kept explicit for scripts).
        #[arg(long, default_value_t = true)]
        pty: bool,
        #[arg(long, default_value_t = 18)]
        servos: u8,
        #[arg(long)]
        no_pacing: bool,
        /// Inject a fault: `ID:no-reply`, `ID:late=SECONDS`, `ID:corrupt=BYTE`, `ID:truncate=N`, `ID:overload`,
        /// `ID:overheat`, `ID:voltage`, `ID:sag=VOLTS`, `ID:duplicate`, or `echo` (adapter echo).
        #[arg(long)]
        fault: Vec<String>,
        /// Stop after this many seconds (default: until Ctrl-C / SIGTERM).
        #[arg(long)]
        duration: Option<f64>,
    },
    /// Print the STS3215 control table.
    Registers,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum TorqueArg {
    On,
    Off,
    Damped,
}

/// Parses `1-18`, `1,3,7`, `0-252`.
pub fn parse_ids(s: &str) -> Result<Vec<u8>> {
    let mut ids = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let parse = |x: &str| -> Result<u8> {
            let v: u16 = x.trim().parse().with_context(|| format!("bad servo id '{x}' in '{s}'"))?;
            if v > servo_ctl::MAX_ID as u16 {
                bail!("servo id {v} in '{s}' is out of range (0..=252)");
            }
            Ok(v as u8)
        };
        match part.split_once('-') {
            Some((a, b)) => {
                let (a, b) = (parse(a)?, parse(b)?);
                if a > b {
                    bail!("id range '{part}' is reversed");
                }
                ids.extend(a..=b);
            }
            None => ids.push(parse(part)?),
        }
    }
    if ids.is_empty() {
        bail!("no servo ids in '{s}'");
    }
    Ok(ids)
}

fn check_id(id: u8) -> Result<()> {
    if id > servo_ctl::MAX_ID {
        bail!("servo id {id} is out of range (0..=252)");
    }
    Ok(())
}

fn bus_config(c: &Connection) -> Result<BusConfig> {
    if !(c.latency_ms.is_finite() && (0.0..=100.0).contains(&c.latency_ms)) {
        bail!("--latency-ms {} is outside 0..=100", c.latency_ms);
    }
    let rd = c.return_delay_us.unwrap_or(500);
    if rd > 508 {
        bail!("--return-delay-us {rd} is outside 0..=508 (register 7 holds 0..=254 units of 2 µs)");
    }
    Ok(BusConfig {
        return_delay: Duration::from_micros(rd as u64),
        latency: Duration::from_secs_f64(c.latency_ms * 1e-3),
        retries: c.retries,
        ..BusConfig::default()
    })
}

fn sim_config(c: &Connection, servos: u8, pacing: bool) -> SimBusConfig {
    SimBusConfig { servos, baud: c.baud, return_delay_us: c.return_delay_us, pacing }
}

/// An open bus, and the simulator serving it when it runs on a pty (dropped after the bus).
pub struct OpenBus {
    pub bus: Box<dyn ServoBus>,
    /// The simulator on a pty a `--sim --backend vendor` bus talks to (it must live as long as the bus).
    pub server: Option<PtyServer>,
}

#[cfg(feature = "vendor-sdk")]
fn open_vendor(port: &str, baud: u32, cfg: &BusConfig) -> Result<Box<dyn ServoBus>> {
    Ok(Box::new(servo_ctl::vendor::VendorBus::open(port, baud, cfg)?))
}

#[cfg(not(feature = "vendor-sdk"))]
fn open_vendor(_port: &str, _baud: u32, _cfg: &BusConfig) -> Result<Box<dyn ServoBus>> {
    bail!(
        "--backend vendor: this build has no vendor SDK bridge (it is opt-in: `cargo build --release -p host --features \
         vendor-sdk`, which links libpython)"
    )
}

/// Opens the bus the flags name.
pub fn open_bus(c: &Connection) -> Result<OpenBus> {
    if table::baud_code(c.baud).is_none() {
        bail!("--baud {}: {}", c.baud, ServoError::BadBaud(c.baud));
    }
    let cfg = bus_config(c)?;
    match (c.backend, c.sim, &c.port) {
        (_, false, None) => {
            bail!("say where the servos are: --port /dev/ttyUSB0 (or a simulator's /dev/pts/N), or --sim")
        }
        (Backend::Native, true, _) => {
            let bus = hil_sim::shared_bus(&sim_config(c, 18, true), &ServoParams::default());
            Ok(OpenBus { bus: Box::new(Bus::new(SimTransport::new(bus), cfg)), server: None })
        }
        (Backend::Native, false, Some(port)) => {
            Ok(OpenBus { bus: Box::new(Bus::new(SerialTransport::open(port, c.baud)?, cfg)), server: None })
        }
        // The SDK opens a device path: give it the simulator on a pty.
        (Backend::Vendor, true, _) => {
            let sim = hil_sim::shared_bus(&sim_config(c, 18, true), &ServoParams::default());
            let server = PtyServer::spawn(sim).context("starting the simulated bus on a pty")?;
            let path = server.path().to_string_lossy().into_owned();
            Ok(OpenBus { bus: open_vendor(&path, c.baud, &cfg)?, server: Some(server) })
        }
        (Backend::Vendor, false, Some(port)) => Ok(OpenBus { bus: open_vendor(port, c.baud, &cfg)?, server: None }),
    }
}

pub fn run(a: &ServoArgs) -> Result<()> {
    match &a.command {
        ServoCommand::Registers => {
            print_registers();
            Ok(())
        }
        ServoCommand::Bench { servos, cycles, no_pacing, no_realtime, json, plot } => {
            let opts =
                BenchOptions { pacing: !*no_pacing, realtime: !*no_realtime, json: *json, plot: plot.as_deref() };
            bench(&a.conn, *servos, *cycles, &opts)
        }
        ServoCommand::Sim { pty: _, servos, no_pacing, fault, duration } => {
            sim_serve(&a.conn, *servos, !*no_pacing, fault, *duration)
        }
        cmd => {
            // Validate everything before touching the bus.
            prevalidate(cmd)?;
            let mut open = open_bus(&a.conn)?;
            run_on_bus(open.bus.as_mut(), &a.conn, cmd)
        }
    }
}

fn register(name: &str) -> Result<&'static Register> {
    table::by_name(name).ok_or_else(|| {
        let names: Vec<&str> = table::TABLE.iter().map(|r| r.name).collect();
        anyhow!("unknown register '{name}'; known: {}", names.join(", "))
    })
}

fn raw_value(r: &Register, value: f64, si: bool) -> Result<i64> {
    if si {
        return Ok(r.from_si(value)? as i64);
    }
    if value.fract() != 0.0 || !value.is_finite() {
        bail!("{}: raw value {value} must be an integer (use --si for SI units)", r.name);
    }
    Ok(r.check(value as i64)? as i64)
}

fn prevalidate(cmd: &ServoCommand) -> Result<()> {
    match cmd {
        ServoCommand::Ping { id } | ServoCommand::CalibrateMiddle { id } => check_id(*id),
        ServoCommand::Read { id, reg, .. } => {
            check_id(*id)?;
            if let Some(r) = reg {
                register(r)?;
            }
            Ok(())
        }
        ServoCommand::Write { id, reg, value, si } => {
            check_id(*id)?;
            let r = register(reg)?;
            if !r.is_writable() {
                bail!("{} is read-only", r.name);
            }
            raw_value(r, *value, *si).map(drop)
        }
        ServoCommand::SetId { id, new_id } => {
            check_id(*id)?;
            check_id(*new_id)
        }
        ServoCommand::SetBaud { id, to } => {
            check_id(*id)?;
            table::baud_code(*to).map(drop).ok_or_else(|| anyhow!("--to {to}: {}", ServoError::BadBaud(*to)))
        }
        ServoCommand::Torque { ids, .. } => parse_ids(ids).map(drop),
        ServoCommand::Monitor { ids, rate, duration, .. } => {
            parse_ids(ids)?;
            if !(rate.is_finite() && *rate > 0.0 && *rate <= 500.0) {
                bail!("--rate {rate} must be in (0, 500] Hz");
            }
            if let Some(d) = duration
                && !(d.is_finite() && *d >= 0.0)
            {
                bail!("--duration {d} must be a non-negative number of seconds");
            }
            Ok(())
        }
        ServoCommand::Scan { ids, bauds, .. } => {
            parse_ids(ids)?;
            for b in bauds {
                table::baud_code(*b).ok_or_else(|| anyhow!("--bauds: {}", ServoError::BadBaud(*b)))?;
            }
            Ok(())
        }
        _ => Ok(()),
    }
}

fn run_on_bus(bus: &mut dyn ServoBus, conn: &Connection, cmd: &ServoCommand) -> Result<()> {
    match cmd {
        ServoCommand::Scan { ids, all_bauds, bauds, json } => {
            let ids = parse_ids(ids)?;
            let (lo, hi) = (ids[0], *ids.last().unwrap_or(&ids[0]));
            let bauds: Vec<u32> = if *all_bauds {
                table::BAUD_RATES.to_vec()
            } else if bauds.is_empty() {
                vec![conn.baud]
            } else {
                bauds.clone()
            };
            let mut hits = Vec::new();
            let contiguous = ids.windows(2).all(|w| w[1] == w[0] + 1);
            for &b in &bauds {
                match bus.set_baud(b) {
                    Err(e @ ServoError::Unsupported { .. }) => {
                        eprintln!("skipping {b} baud: {e}");
                        continue;
                    }
                    r => r?,
                }
                if contiguous {
                    hits.extend(bus.scan(lo..=hi, &mut |_| {})?);
                } else {
                    for &id in &ids {
                        hits.extend(bus.scan(id..=id, &mut |_| {})?);
                    }
                }
            }
            if *json {
                let v: Vec<_> = hits
                    .iter()
                    .map(|h| {
                        serde_json::json!({"id": h.id, "baud": h.baud, "model": h.model, "errors": h.errors.to_string()})
                    })
                    .collect();
                println!("{}", serde_json::json!({ "port": bus.port_name(), "servos": v }));
            } else {
                println!("{} servo(s) on {}:", hits.len(), bus.port_name());
                for h in &hits {
                    let model = h.model.map(|m| m.to_string()).unwrap_or_else(|| "?".into());
                    println!("  id {:3}  baud {:7}  model {model:>5}  status {}", h.id, h.baud, h.errors);
                }
            }
            if hits.is_empty() {
                bail!("no servo answered on {} (check power, wiring and --baud, or try --all-bauds)", bus.port_name());
            }
            Ok(())
        }
        ServoCommand::Ping { id } => {
            let bits = bus.ping(*id)?;
            println!("servo {id}: answered, status {bits}");
            Ok(())
        }
        ServoCommand::Read { id, reg, all, json } => {
            let regs: Vec<&Register> =
                if *all { table::TABLE.iter().collect() } else { vec![register(reg.as_deref().unwrap_or(""))?] };
            let mut out = serde_json::Map::new();
            for r in regs {
                let raw = bus.read_reg(*id, r)?;
                let si = r.to_si(raw);
                if *json {
                    out.insert(r.name.into(), serde_json::json!({"raw": raw, "si": si, "unit": r.unit.si_symbol()}));
                } else {
                    println!("{:22} {:6}   {:.4} {}", r.name, raw, si, r.unit.si_symbol());
                }
            }
            if *json {
                println!("{}", serde_json::Value::Object(out));
            }
            Ok(())
        }
        ServoCommand::Write { id, reg, value, si } => {
            let r = register(reg)?;
            let raw = raw_value(r, *value, *si)?;
            bus.write_reg(*id, r, raw)?;
            let back = bus.read_reg(*id, r)?;
            println!("servo {id}: {} = {raw} (reads back {back})", r.name);
            if back != raw as i32 && r.is_eeprom() {
                bail!("servo {id}: {} reads {back} after writing {raw}", r.name);
            }
            Ok(())
        }
        ServoCommand::SetId { id, new_id } => {
            bus.change_id(*id, *new_id)?;
            println!("servo {id} is now id {new_id} (verified, EEPROM locked)");
            Ok(())
        }
        ServoCommand::SetBaud { id, to } => {
            bus.change_baud(*id, *to)?;
            println!("servo {id} now talks at {to} baud (verified, EEPROM locked); use --baud {to} from now on");
            Ok(())
        }
        ServoCommand::CalibrateMiddle { id } => {
            let off = bus.calibrate_middle(*id)?;
            println!("servo {id}: homing offset {off}; present position now reads 2048");
            Ok(())
        }
        ServoCommand::Torque { ids, mode } => {
            let mode = match mode {
                TorqueArg::On => TorqueMode::On,
                TorqueArg::Off => TorqueMode::Off,
                TorqueArg::Damped => TorqueMode::Damped,
            };
            let mut failed = Vec::new();
            for id in parse_ids(ids)? {
                if let Err(e) = bus.torque(id, mode) {
                    failed.push(format!("{e}"));
                }
            }
            if !failed.is_empty() {
                bail!("torque {mode:?} failed for {} servo(s):\n  {}", failed.len(), failed.join("\n  "));
            }
            println!("torque {mode:?}");
            Ok(())
        }
        ServoCommand::Monitor { ids, rate, duration, once, json, wiggle } => {
            monitor(bus, &parse_ids(ids)?, *rate, *duration, *once, *json, *wiggle)
        }
        ServoCommand::Registers | ServoCommand::Bench { .. } | ServoCommand::Sim { .. } => Ok(()),
    }
}

fn print_registers() {
    println!(
        "{:22} {:>4} {:>4} {:6} {:2} {:>7} {:>7} {:>7}  unit",
        "name", "addr", "size", "area", "rw", "min", "max", "default"
    );
    for r in table::TABLE {
        println!(
            "{:22} {:>4} {:>4} {:6} {:2} {:>7} {:>7} {:>7}  {}",
            r.name,
            r.addr,
            r.size,
            if r.is_eeprom() { "EEPROM" } else { "SRAM" },
            if r.is_writable() { "rw" } else { "r" },
            r.min,
            r.max,
            r.default,
            r.unit.si_symbol()
        );
    }
}

/// A flag Ctrl-C / SIGTERM sets.
pub(crate) fn stop_flag() -> Arc<AtomicBool> {
    let stop = Arc::new(AtomicBool::new(false));
    let s = stop.clone();
    // A second handler registration fails harmlessly (tests call run() more than once).
    let _ = ctrlc::set_handler(move || s.store(true, Ordering::SeqCst));
    stop
}

fn monitor(
    bus: &mut dyn ServoBus,
    ids: &[u8],
    rate: f64,
    duration: Option<f64>,
    once: bool,
    json: bool,
    wiggle: bool,
) -> Result<()> {
    let stop = stop_flag();
    let period = Duration::from_secs_f64(1.0 / rate);
    let start = Instant::now();
    let tty = !json && std::io::IsTerminal::is_terminal(&std::io::stdout());
    let mut stdout = std::io::stdout().lock();
    let mut cycle = 0u64;
    let found: Vec<u8> = {
        let hits = bus.scan(ids[0]..=*ids.last().unwrap_or(&ids[0]), &mut |_| {})?;
        let found: Vec<u8> = hits.iter().map(|h| h.id).filter(|id| ids.contains(id)).collect();
        if found.is_empty() {
            bail!("no servo among ids {ids:?} answered on {}", bus.port_name());
        }
        found
    };
    loop {
        let t = start.elapsed().as_secs_f64();
        if wiggle {
            let goals: Vec<Goal> = found
                .iter()
                .enumerate()
                .map(|(i, &id)| {
                    let a = 200.0 * (2.0 * std::f64::consts::PI * 0.5 * t + i as f64 * 0.4).sin();
                    Goal::position(id, 2048 + a as i32)
                })
                .collect();
            bus.sync_write_goals(&goals)?;
        }
        let states = bus.sync_read_state(&found, StateFields::Full)?;
        // One reading per servo for both outputs: the state if its bytes arrived (a fault still carries them), and
        // its status.
        let readings: Vec<(u8, Option<servo_ctl::ServoState>, String)> = states
            .iter()
            .map(|(id, r)| match r {
                Ok(s) => (*id, Some(*s), "ok".to_string()),
                Err(ServoError::Fault { bits, data, .. }) => {
                    (*id, servo_ctl::ServoState::decode(data), bits.to_string())
                }
                Err(e) => (*id, None, e.to_string()),
            })
            .collect();
        if json {
            let rows: Vec<_> = readings
                .iter()
                .map(|(id, s, status)| match s {
                    Some(s) => serde_json::json!({"id": id, "position": s.position, "position_rad": s.position_rad(),
                        "speed_rad_s": s.speed_rad_s(), "load": s.load_fraction(), "voltage_v": s.voltage_v(),
                        "temperature_c": s.temperature_c(), "errors": status}),
                    None => serde_json::json!({"id": id, "error": status}),
                })
                .collect();
            writeln!(stdout, "{}", serde_json::json!({"t": t, "servos": rows}))?;
        } else {
            if tty {
                write!(stdout, "\x1b[H\x1b[2J")?;
            }
            writeln!(stdout, "{} servos on {}  t = {t:7.2} s  (Ctrl-C to stop)", found.len(), bus.port_name())?;
            writeln!(
                stdout,
                "{:>3} {:>6} {:>8} {:>9} {:>7} {:>6} {:>6}  status",
                "id", "pos", "deg", "rad/s", "load%", "V", "°C"
            )?;
            for (id, s, status) in &readings {
                match s {
                    Some(s) => writeln!(
                        stdout,
                        "{id:>3} {:>6} {:>8.2} {:>9.3} {:>7.1} {:>6.1} {:>6}  {status}",
                        s.position,
                        (s.position - table::MIDDLE) as f64 * 360.0 / 4096.0,
                        s.speed_rad_s(),
                        s.load_fraction() * 100.0,
                        s.voltage_v().unwrap_or(f64::NAN),
                        s.temperature.map(|t| t.to_string()).unwrap_or_default(),
                    )?,
                    None => writeln!(
                        stdout,
                        "{id:>3} {:>6} {:>8} {:>9} {:>7} {:>6} {:>6}  {status}",
                        "-", "-", "-", "-", "-", "-"
                    )?,
                }
            }
        }
        stdout.flush()?;
        cycle += 1;
        if once || stop.load(Ordering::SeqCst) || duration.is_some_and(|d| start.elapsed().as_secs_f64() >= d) {
            break;
        }
        let next = start + period.mul_f64(cycle as f64);
        if let Some(wait) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
    }
    Ok(())
}

/// Parses one `--fault` flag and applies it to the simulated bus.
fn apply_fault(bus: &mut hil_sim::SimBus, spec: &str, params: &ServoParams) -> Result<()> {
    if spec == "echo" {
        bus.bus_faults_mut().echo = true;
        return Ok(());
    }
    let (id, kind) = spec.split_once(':').ok_or_else(|| anyhow!("--fault '{spec}': expected ID:KIND or `echo`"))?;
    let id: u8 = id.parse().with_context(|| format!("--fault '{spec}': bad servo id"))?;
    if bus.servo(id).is_none() {
        bail!("--fault '{spec}': no simulated servo has id {id}");
    }
    let (kind, arg) = match kind.split_once('=') {
        Some((k, v)) => (k, Some(v)),
        None => (kind, None),
    };
    let num = |what: &str| -> Result<f64> {
        let v = arg.ok_or_else(|| anyhow!("--fault '{spec}': {what} needs =VALUE"))?;
        v.parse::<f64>()
            .ok()
            .filter(|x| x.is_finite() && *x >= 0.0)
            .ok_or_else(|| anyhow!("--fault '{spec}': bad value '{v}'"))
    };
    let mut f = ServoFaults::default();
    match kind {
        "no-reply" => f.no_reply = true,
        "late" => f.late_s = num("late")?,
        "corrupt" => f.corrupt_byte = Some(num("corrupt")? as usize),
        "truncate" => f.truncate_to = Some(num("truncate")? as usize),
        "overload" | "overheat" | "voltage" => {
            let bits = match kind {
                "overload" => servo_ctl::StatusBits::OVERLOAD,
                "overheat" => servo_ctl::StatusBits::OVERHEAT,
                _ => servo_ctl::StatusBits::VOLTAGE,
            };
            bus.force_error_bits(id, bits);
            return Ok(());
        }
        "sag" => {
            bus.set_supply_voltage(id, num("sag")?);
            return Ok(());
        }
        "duplicate" => {
            bus.add_servo(hil_sim::servo::VirtualServo::new(id, params.clone()));
            return Ok(());
        }
        other => bail!("--fault '{spec}': unknown fault '{other}'"),
    }
    bus.set_faults(id, f);
    Ok(())
}

fn sim_serve(c: &Connection, servos: u8, pacing: bool, faults: &[String], duration: Option<f64>) -> Result<()> {
    if table::baud_code(c.baud).is_none() {
        bail!("--baud {}: {}", c.baud, ServoError::BadBaud(c.baud));
    }
    if servos == 0 || servos > servo_ctl::MAX_ID {
        bail!("--servos {servos} must be in 1..=252");
    }
    let params = ServoParams::default();
    let bus = hil_sim::shared_bus(&sim_config(c, servos, pacing), &params);
    {
        let mut b = hil_sim::link::lock(&bus);
        for f in faults {
            apply_fault(&mut b, f, &params)?;
        }
    }
    let server = PtyServer::spawn(bus).context("starting the simulated bus")?;
    println!("{}", server.path().display());
    std::io::stdout().flush()?;
    eprintln!(
        "simulated robot: {servos} STS3215 servos (ids 1..={servos}) at {} baud on {}, pacing {}; Ctrl-C to stop",
        c.baud,
        server.path().display(),
        if pacing { "on" } else { "off" }
    );
    let stop = stop_flag();
    if let Some(d) = duration {
        let s = stop.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs_f64(d.max(0.0)));
            s.store(true, Ordering::SeqCst);
        });
    }
    let timing = server.run_until(&stop).context("simulated bus stopped with an error")?;
    // A client whose test tripped on a timeout needs to know whether the twin or its own code was late.
    eprintln!("{}", describe_twin_timing(&timing));
    Ok(())
}

/// The pty twin's account of its timing, in one line for a person.
fn describe_twin_timing(t: &PtyTiming) -> String {
    let sched = if t.realtime { "SCHED_FIFO" } else { "normal scheduling" };
    let mut line = format!(
        "simulated robot: {} reply bursts sent under {sched}, {} of them later than {} µs after due (worst {} µs)",
        t.bursts, t.late_bursts, t.threshold_us, t.max_late_us
    );
    if t.late_bursts > 0 {
        line.push_str(&format!(
            "; a client that timed out on those was failed by the simulator, not by its own code: the machine kept \
             the simulator's thread from running for up to {} µs ({})",
            t.max_held_us,
            if t.realtime {
                "even a real-time thread waits where the kernel does not preempt itself (preempt=none or voluntary), \
                 and for interrupts and a hypervisor"
            } else {
                "other threads' load: grant SCHED_FIFO, see the warning at start"
            }
        ));
    }
    if t.late_own_bursts > 0 {
        line.push_str(&format!("; {} late beyond what held it up: a simulator bug", t.late_own_bursts));
    }
    line.push_str(
        ". Not counted: the kernel's own pty delivery, which under CPU load can hold bytes in either direction for \
         milliseconds",
    );
    line
}

/// Theoretical wire time of one control cycle: SYNC_WRITE goals (L=2), SYNC_READ request, n replies of `len` bytes,
/// and n return delays.
pub fn cycle_wire_time(n: usize, len: usize, baud: u32, return_delay: Duration) -> Duration {
    use servo_ctl::protocol::packet_len;
    let bytes = packet_len(2 + n * 3) + packet_len(2 + n) + n * packet_len(len);
    servo_ctl::wire_time(bytes, baud) + return_delay * n as u32
}

/// `servo bench`'s switches.
struct BenchOptions<'a> {
    pacing: bool,
    realtime: bool,
    json: bool,
    plot: Option<&'a std::path::Path>,
}

fn bench(c: &Connection, servos: u8, cycles: u32, o: &BenchOptions) -> Result<()> {
    let (pacing, realtime, json) = (o.pacing, o.realtime, o.json);
    if servos == 0 || servos > 18 {
        bail!("--servos {servos}: the cycle's SYNC_WRITE fits 1..=18 servos");
    }
    if cycles == 0 {
        bail!("--cycles must be at least 1");
    }
    if table::baud_code(c.baud).is_none() {
        bail!("--baud {}: {}", c.baud, ServoError::BadBaud(c.baud));
    }
    if let Some(p) = o.plot {
        crate::plot::check_writable(p).context("--plot")?;
    }
    let mut cfg = bus_config(c)?;
    // Without pacing the simulator answers faster than any wire: don't take that for late replies.
    cfg.enforce_wire_time = pacing;
    let sim = hil_sim::shared_bus(&sim_config(c, servos, pacing), &ServoParams::default());
    let options =
        PtyOptions { realtime_priority: realtime.then_some(servo_ctl::rt::TWIN_PRIORITY), ..PtyOptions::default() };
    let server = PtyServer::spawn_with(sim, options).context("starting the simulated bus on a pty")?;
    let path = server.path().to_string_lossy().into_owned();
    // The bench measures the bus, not the scheduler: under CPU load a normal thread reads its replies late and the
    // driver counts them as timeouts, so this thread asks for SCHED_FIFO like a control loop (after the twin's thread
    // is started, which takes its own priority). Not for the vendor SDK, which busy-polls while it waits: real-time,
    // it would keep a CPU from every normal thread, the kernel worker that moves the pty's bytes among them.
    let client_realtime = realtime
        && c.backend == Backend::Native
        && match servo_ctl::rt::promote_current_thread(servo_ctl::rt::CONTROL_PRIORITY) {
            Ok(()) => true,
            Err(e) => {
                tracing::warn!("bench: measuring under normal scheduling, so CPU load shows up as timeouts: {e}");
                false
            }
        };
    let mut bus: Box<dyn ServoBus> = match c.backend {
        Backend::Native => Box::new(Bus::new(SerialTransport::open(&path, c.baud)?, cfg)),
        Backend::Vendor => open_vendor(&path, c.baud, &cfg)?,
    };
    let ids: Vec<u8> = (1..=servos).collect();
    let fields = StateFields::Motion;
    let mut times = Vec::with_capacity(cycles as usize);
    let mut errors = 0u64;
    let mut error_kinds = std::collections::BTreeMap::<&str, u64>::new();
    let warmup = 20.min(cycles);
    for k in 0..(cycles + warmup) {
        let goals: Vec<Goal> =
            ids.iter().map(|&id| Goal::position(id, 2048 + ((k as i32 * 7 + id as i32 * 13) % 200) - 100)).collect();
        let t0 = Instant::now();
        bus.sync_write_goals(&goals)?;
        let r = bus.sync_read_state(&ids, fields)?;
        let dt = t0.elapsed();
        for (_, res) in &r {
            if let Err(e) = res {
                errors += 1;
                let kind = match e {
                    ServoError::Timeout { .. } => "timeout",
                    ServoError::Corrupt { .. } => "corrupt",
                    ServoError::Truncated { .. } => "truncated",
                    ServoError::Fault { .. } => "fault",
                    _ => "other",
                };
                if !error_kinds.contains_key(kind) {
                    tracing::warn!("bench: first {kind} error: {e}");
                }
                *error_kinds.entry(kind).or_insert(0u64) += 1;
            }
        }
        if k >= warmup {
            times.push(dt.as_secs_f64() * 1e3);
        }
    }
    drop(bus);
    let twin = server.stop().context("simulated bus")?;
    times.sort_by(|a, b| a.total_cmp(b));
    let pct = |p: f64| times[((times.len() - 1) as f64 * p).round() as usize];
    let median = pct(0.5);
    let p99 = pct(0.99);
    let mean = times.iter().sum::<f64>() / times.len() as f64;
    let wire = cycle_wire_time(servos as usize, fields.len() as usize, c.baud, cfg.return_delay).as_secs_f64() * 1e3;
    let out = serde_json::json!({
        "backend": match c.backend { Backend::Native => "native", Backend::Vendor => "vendor" },
        "servos": servos,
        "baud": c.baud,
        "return_delay_us": cfg.return_delay.as_micros() as u64,
        "pacing": pacing,
        "cycles": cycles,
        "cycle_ms_median": median,
        "cycle_ms_p99": p99,
        "cycle_ms_mean": mean,
        "wire_ms": wire,
        "ratio": median / wire,
        "hz": 1e3 / median,
        "errors": errors,
        "error_kinds": error_kinds,
        "client_realtime": client_realtime,
        "twin_realtime": twin.realtime,
        "twin_replies": twin.bursts,
        "twin_late_replies": twin.late_bursts,
        "twin_late_threshold_us": twin.threshold_us,
        "twin_max_late_us": twin.max_late_us,
        "twin_late_own_replies": twin.late_own_bursts,
        "twin_max_held_us": twin.max_held_us,
    });
    if let Some(p) = o.plot {
        let title = format!(
            "servo bench: {cycles} cycles, {servos} servos at {}{}, median {median:.2} ms",
            if c.baud.is_multiple_of(1_000_000) {
                format!("{} Mbaud", c.baud / 1_000_000)
            } else {
                format!("{} baud", c.baud)
            },
            if pacing { "" } else { " (no wire pacing)" }
        );
        bench_plot(p, &title, &times, wire, median).with_context(|| format!("--plot {}", p.display()))?;
        eprintln!("plot: {}", p.display());
    }
    if json {
        println!("{out}");
    } else {
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    if errors > 0 {
        bail!("{errors} servo read(s) failed during the bench; {}", describe_twin_timing(&twin));
    }
    Ok(())
}

/// The bench's picture: how the cycle times spread (sorted, ms) against the bytes-on-the-wire time.
fn bench_plot(path: &std::path::Path, title: &str, sorted_ms: &[f64], wire_ms: f64, median_ms: f64) -> Result<()> {
    use crate::plot::{self, Mark, colours as c, err};
    use plotters::prelude::*;
    let Some(&max) = sorted_ms.last() else { bail!("no cycles to plot") };
    // The slowest 0.1 % would stretch the axis over empty bins: they are counted in the last bin.
    let p999 = sorted_ms[((sorted_ms.len() - 1) as f64 * 0.999).round() as usize];
    let hi = (p999.max(wire_ms) * 1.12).max(1e-3);
    let bins = 120usize;
    let width = hi / bins as f64;
    let mut counts = vec![0u32; bins];
    for &t in sorted_ms {
        counts[((t / width) as usize).min(bins - 1)] += 1;
    }
    // Log counts: a single late cycle stays visible beside thousands on time.
    let (bottom, top) = (0.5, f64::from(counts.iter().copied().max().unwrap_or(1)) * 2.0);
    plot::draw_png(path, (1200, 720), |root| {
        let body = plot::title(&root.margin(8, 0, 0, 0), title)?;
        let (legend_area, area) = body.split_vertically(44);
        let wire_label = format!("wire time {wire_ms:.2} ms (bytes at the baud rate + return delays)");
        let median_label = format!("median {median_ms:.2} ms");
        let tail =
            if max > hi { format!("cycles (the last bin holds those up to {max:.2} ms)") } else { "cycles".into() };
        plot::legend(
            &legend_area,
            &[
                (Mark::Patch(c::LEFT), &tail),
                (Mark::Line(c::RED, 3), &wire_label),
                (Mark::Line(c::DARK, 2), &median_label),
            ],
        )?;
        let mut chart = ChartBuilder::on(&area)
            .margin(12)
            .x_label_area_size(55)
            .y_label_area_size(80)
            .build_cartesian_2d(0.0..hi, (bottom..top).log_scale())
            .map_err(err)?;
        chart
            .configure_mesh()
            .light_line_style(RGBColor(246, 246, 246))
            .x_desc("cycle time: SYNC_WRITE + SYNC_READ [ms]")
            .y_desc("cycles per bin (log scale)")
            .y_label_formatter(&|v| format!("{v:.0}"))
            .axis_desc_style(("sans-serif", plot::AXIS))
            .label_style(("sans-serif", plot::TICKS))
            .draw()
            .map_err(err)?;
        chart
            .draw_series(counts.iter().enumerate().filter(|(_, n)| **n > 0).map(|(i, n)| {
                let x = i as f64 * width;
                Rectangle::new([(x, bottom), (x + width * 0.9, f64::from(*n))], c::LEFT.filled())
            }))
            .map_err(err)?;
        let font = ("sans-serif", plot::LEGEND).into_font();
        // Paced, the median sits on the wire time: the labels go at different heights.
        for (x, colour, width, text, dy) in
            [(wire_ms, c::RED, 3, "wire", (-44, 6)), (median_ms, c::DARK, 2, "median", (6, 32))]
        {
            chart
                .draw_series([PathElement::new([(x, bottom), (x, top)], ShapeStyle::from(&colour).stroke_width(width))])
                .map_err(err)?;
            let label = EmptyElement::at((x, top)) + Text::new(text, dy, font.clone().color(&colour));
            chart.draw_series([label]).map_err(err)?;
        }
        Ok(())
    })
}
