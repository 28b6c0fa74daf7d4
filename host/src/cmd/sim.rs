//! `humanoid sim ...`: the simulated robot's sensors. `record` writes a ROS 2 MCAP dataset (LiDAR, IMU, camera,
//! joints, tf, ground truth) of a scripted walk through a world; `bench` measures simulated seconds per wall-clock
//! second without writing a file; `worlds` lists the shipped worlds.

use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::PathBuf;
use std::time::Instant;

use crate::configs;
use anyhow::{Context, bail};
use hil_sim::sensors::{self, RecordOptions, RecordStats, ScriptedMotion, SensorsConfig, World};
use indicatif::{ProgressBar, ProgressStyle};
use kinematics::RobotModel;
use serde_json::json;

#[derive(Debug, clap::Args)]
pub struct SimArgs {
    #[command(subcommand)]
    pub command: SimCommand,
}

/// Inputs shared by `record` and `bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunInputs {
    /// A world from config/worlds (room, corridor, lab, courtyard) or a path to a world TOML file.
    #[arg(long, value_name = "NAME|PATH", default_value = "lab")]
    pub world: String,
    /// What moves the robot: `scripted` (walk the world's loop with sway, bounce, vibration and head sweeps).
    #[arg(long, value_parser = ["scripted"], default_value = "scripted")]
    pub motion: String,
    /// Simulated seconds (rounded down to whole 0.1 s LiDAR frames).
    #[arg(long, value_name = "SECONDS", default_value_t = 60.0)]
    pub duration: f64,
    /// Seed of every random draw (the same seed gives the same file).
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Also record aligned depth on /camera/depth (32FC1, metres).
    #[arg(long)]
    pub depth: bool,
    /// Sensor models and rates [default: config/sensors.toml, here or in the workspace].
    #[arg(long, value_name = "PATH")]
    pub sensors: Option<PathBuf>,
    /// Robot model [default: config/robot.toml, here or in the workspace].
    #[arg(long, value_name = "PATH")]
    pub robot: Option<PathBuf>,
}

#[derive(Debug, clap::Subcommand)]
pub enum SimCommand {
    /// Record a dataset: humanoid sim record --world lab --motion scripted --duration 60 --seed 7 --out run.mcap
    Record {
        #[command(flatten)]
        inputs: RunInputs,
        /// Output MCAP file (written to a temporary file beside it and renamed when complete).
        #[arg(long, value_name = "PATH")]
        out: PathBuf,
        /// Print a JSON summary (topics, counts, size, simulated seconds per wall second) instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Simulated seconds per wall-clock second of a recording (rendered, encoded and compressed, not stored).
    Bench {
        #[command(flatten)]
        inputs: RunInputs,
        /// Print JSON: {"sim_seconds", "wall_seconds", "sim_seconds_per_wall_second", "bytes", ...}.
        #[arg(long)]
        json: bool,
    },
    /// List the shipped worlds.
    Worlds {
        #[arg(long)]
        json: bool,
    },
}

fn threads() -> usize {
    std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1)
}

struct Loaded {
    world: World,
    world_label: String,
    cfg: SensorsConfig,
    model: RobotModel,
}

fn load(inputs: &RunInputs) -> anyhow::Result<Loaded> {
    if !(inputs.duration.is_finite() && inputs.duration >= 0.1 && inputs.duration <= 3600.0) {
        bail!("--duration {}: must lie between 0.1 and 3600 simulated seconds", inputs.duration);
    }
    let wc = configs::world(&inputs.world).with_context(|| format!("--world {}", inputs.world))?;
    let world = World::from_toml_str(&wc.text, &wc.path()).with_context(|| format!("--world {}", inputs.world))?;
    let sc = configs::flag_or_shipped(inputs.sensors.as_deref(), "sensors.toml")?;
    let cfg = SensorsConfig::from_toml_str(&sc.text, &sc.path()).context("--sensors")?;
    let model = configs::robot(inputs.robot.as_deref()).context("--robot")?;
    // The file name, not the path: the recording must not depend on where the checkout lives.
    let world_label = wc.file_name();
    Ok(Loaded { world, world_label, cfg, model })
}

/// Runs the recorder into `out` with a progress bar; returns the sink, the stats and the wall time.
fn run_recording<W: Write + Seek + Send>(
    inputs: &RunInputs,
    l: &Loaded,
    out: W,
    show_progress: bool,
) -> anyhow::Result<(W, RecordStats, f64)> {
    let motion = ScriptedMotion::new(&l.cfg.motion, &l.world, &l.model, inputs.seed)
        .with_context(|| format!("--motion {}", inputs.motion))?;
    let opts = RecordOptions {
        duration_s: inputs.duration,
        seed: inputs.seed,
        depth: inputs.depth,
        world_label: l.world_label.clone(),
        motion_label: inputs.motion.clone(),
    };
    let total_ms = (inputs.duration * 1000.0).round() as u64;
    let bar = if show_progress { ProgressBar::new(total_ms) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {wide_bar} {msg} (ETA {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let started = Instant::now();
    let mut progress = |sim_s: f64| {
        let wall = started.elapsed().as_secs_f64().max(1e-9);
        bar.set_position(((sim_s * 1000.0).round() as u64).min(total_ms));
        bar.set_message(format!("{sim_s:.1}/{:.1} s simulated, {:.2}× real time", inputs.duration, sim_s / wall));
    };
    let result = sensors::record(&l.world, &l.cfg, &l.model, &motion, &opts, out, &mut progress);
    let wall = started.elapsed().as_secs_f64();
    bar.finish_and_clear();
    let (sink, stats) = result.context("recording")?;
    Ok((sink, stats, wall))
}

/// Removes the temporary file unless the recording completed.
struct Partial {
    path: PathBuf,
    keep: bool,
}

impl Drop for Partial {
    fn drop(&mut self) {
        if !self.keep {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// A sink that only counts bytes (the bench's output: compressed and indexed, then dropped).
#[derive(Default)]
struct CountingSink {
    pos: u64,
    len: u64,
}

impl Write for CountingSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.pos += buf.len() as u64;
        self.len = self.len.max(self.pos);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Seek for CountingSink {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        let p = match to {
            SeekFrom::Start(p) => p as i128,
            SeekFrom::End(o) => self.len as i128 + o as i128,
            SeekFrom::Current(o) => self.pos as i128 + o as i128,
        };
        if p < 0 {
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, "seek before start"));
        }
        self.pos = p as u64;
        Ok(self.pos)
    }
}

fn summary(inputs: &RunInputs, l: &Loaded, stats: &RecordStats, wall: f64, bytes: u64) -> serde_json::Value {
    json!({
        "world": l.world.name,
        "world_source": l.world_label,
        "motion": inputs.motion,
        "seed": inputs.seed,
        "depth": inputs.depth || l.cfg.depth.enabled,
        "sim_seconds": stats.sim_seconds,
        "wall_seconds": wall,
        "sim_seconds_per_wall_second": stats.sim_seconds / wall.max(1e-9),
        "threads": threads(),
        "bytes": bytes,
        "lidar_frames": stats.lidar_frames,
        "lidar_points_per_frame": stats.lidar_points as f64 / stats.lidar_frames.max(1) as f64,
        "messages": stats.messages,
    })
}

pub fn run(args: &SimArgs) -> anyhow::Result<()> {
    match &args.command {
        SimCommand::Record { inputs, out, json } => {
            let l = load(inputs)?;
            let dir = match out.parent() {
                Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
                _ => PathBuf::from("."),
            };
            if !dir.is_dir() {
                bail!("--out {}: folder {} does not exist", out.display(), dir.display());
            }
            let name = out.file_name().with_context(|| format!("--out {}: not a file name", out.display()))?;
            let tmp = dir.join(format!(".{}.partial-{}", name.to_string_lossy(), std::process::id()));
            let mut partial = Partial { path: tmp.clone(), keep: false };
            // Interrupted, remove the partial file too (the output path itself is never touched before the end).
            let on_interrupt = tmp.clone();
            let _ = ctrlc::set_handler(move || {
                let _ = std::fs::remove_file(&on_interrupt);
                eprintln!("interrupted: removed {}", on_interrupt.display());
                std::process::exit(130);
            });
            let file = std::fs::File::create(&tmp)
                .with_context(|| format!("--out {}: creating {}", out.display(), tmp.display()))?;
            let (sink, stats, wall) = run_recording(inputs, &l, BufWriter::with_capacity(1 << 20, file), !json)?;
            let file =
                sink.into_inner().map_err(|e| e.into_error()).with_context(|| format!("--out {}", out.display()))?;
            file.sync_all().with_context(|| format!("--out {}: syncing {}", out.display(), tmp.display()))?;
            let bytes = file.metadata().map(|m| m.len()).unwrap_or(0);
            drop(file);
            std::fs::rename(&tmp, out)
                .with_context(|| format!("--out {}: renaming {}", out.display(), tmp.display()))?;
            partial.keep = true;
            let s = summary(inputs, &l, &stats, wall, bytes);
            if *json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                println!(
                    "wrote {} ({:.1} MB): {:.1} s of {} in world {} (seed {}) in {:.1} s wall, {:.2} simulated s per wall s",
                    out.display(),
                    bytes as f64 / 1e6,
                    stats.sim_seconds,
                    inputs.motion,
                    l.world.name,
                    inputs.seed,
                    wall,
                    stats.sim_seconds / wall.max(1e-9)
                );
                for (topic, n) in &stats.messages {
                    println!("  {topic:<22} {n:>7}");
                }
            }
            Ok(())
        }
        SimCommand::Bench { inputs, json } => {
            let l = load(inputs)?;
            let (sink, stats, wall) = run_recording(inputs, &l, CountingSink::default(), !json)?;
            let s = summary(inputs, &l, &stats, wall, sink.len);
            if *json {
                println!("{}", serde_json::to_string_pretty(&s)?);
            } else {
                println!(
                    "{:.1} simulated s in {:.1} s wall: {:.2} simulated s per wall s ({} threads, world {}, {:.1} MB)",
                    stats.sim_seconds,
                    wall,
                    stats.sim_seconds / wall.max(1e-9),
                    threads(),
                    l.world.name,
                    sink.len as f64 / 1e6
                );
            }
            Ok(())
        }
        SimCommand::Worlds { json } => {
            let mut rows = Vec::new();
            for name in configs::world_names() {
                let c = configs::world(name)?;
                let w = World::from_toml_str(&c.text, &c.path()).with_context(|| c.name())?;
                rows.push(json!({
                    "name": name,
                    "description": w.description,
                    "shapes": w.primitives.len(),
                    "loop_m": sensors::ClosedPath::new(&w.path).length(),
                }));
            }
            if *json {
                println!("{}", serde_json::to_string_pretty(&rows)?);
            } else {
                for r in &rows {
                    println!(
                        "{:<10} {:>4} shapes, {:>5.1} m loop  {}",
                        r["name"].as_str().unwrap_or(""),
                        r["shapes"],
                        r["loop_m"].as_f64().unwrap_or(0.0),
                        r["description"].as_str().unwrap_or("")
                    );
                }
            }
            Ok(())
        }
    }
}
