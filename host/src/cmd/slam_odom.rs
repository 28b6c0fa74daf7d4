//! `humanoid slam odom`: the LiDAR-inertial odometry over a recording (a cut one, such as a killed run's
//! `run.mcap.part`, up to its damage). Reads the full LiDAR frames (`/livox/lidar`; an older recording's
//! `/lidar/points`), `/imu/data`, `/tf_static` (the LiDAR and IMU mounts; the robot model otherwise) and, when
//! present, `/ground_truth/odom`; writes
//! `T_world_base` at each LiDAR frame's end as TUM, optionally `/odom` and `/tf` into an MCAP log and a per-frame
//! timing CSV, and prints a summary (JSON with `--json`) with ATE/RPE against the ground truth.

use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use msgs::convert::odometry;
use msgs::ros::{nav_msgs, sensor_msgs, tf2_msgs};
use msgs::{ImuSample, LidarFrame, McapWriter, Recording, Stamp, StampedTransform, Trajectory, frames, topics};
use nalgebra::Isometry3;
use serde_json::json;
use slam::eval::traj;
use slam::lio::{Extrinsics, Lio, LioConfig, LioError};

#[derive(Debug, clap::Args)]
pub struct OdomArgs {
    /// The recording (MCAP, ROS 2 profile).
    #[arg(long)]
    bag: PathBuf,
    /// Output trajectory, TUM format (`t x y z qx qy qz qw`).
    #[arg(long)]
    out: PathBuf,
    /// Odometry parameters (default: the shipped lio.toml; see `humanoid config list`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Robot model for the sensor mounts when the bag has no /tf_static (default: the shipped robot.toml).
    #[arg(long)]
    robot: Option<PathBuf>,
    /// Override `time_offset_s` of the config (IMU stamp − LiDAR stamp, seconds).
    #[arg(long, allow_hyphen_values = true)]
    time_offset: Option<f64>,
    /// Record `/odom` (nav_msgs/Odometry) and `/tf` (odom → base) into this MCAP. (`--mcap`, as in `walk` and `run`:
    /// `--log` is the global log filter.)
    #[arg(long, value_name = "PATH")]
    mcap: Option<PathBuf>,
    /// Per-frame timing log (CSV: stamp_s, ms, points, degenerate).
    #[arg(long)]
    timing: Option<PathBuf>,
    /// Print one JSON object (and no progress bar).
    #[arg(long)]
    json: bool,
}

fn tmp_path(p: &Path) -> PathBuf {
    let mut s = p.as_os_str().to_owned();
    s.push(format!(".tmp{}", std::process::id()));
    PathBuf::from(s)
}

struct Log {
    path: PathBuf,
    tmp: PathBuf,
    w: McapWriter<std::io::BufWriter<std::fs::File>>,
    odom: msgs::Topic<nav_msgs::Odometry>,
    tf: msgs::Topic<tf2_msgs::TFMessage>,
}

fn load_config(args: &OdomArgs) -> Result<LioConfig> {
    let mut cfg = match &args.config {
        Some(p) => LioConfig::load(p).with_context(|| format!("--config {}", p.display()))?,
        None => crate::configs::lio(None)?,
    };
    if let Some(off) = args.time_offset {
        cfg.time_offset_s = off;
        cfg.validate().context("--time-offset")?;
    }
    Ok(cfg)
}

pub fn run(args: &OdomArgs) -> Result<()> {
    let cfg = load_config(args)?;
    let rec = Recording::open(&args.bag).with_context(|| format!("--bag {}", args.bag.display()))?;
    let Some(lidar) = rec.full_lidar_topic() else {
        let names: Vec<&str> = topics::LIDAR_FULL_FRAMES.iter().map(|t| t.name).collect();
        bail!("{}: no LiDAR frames on {}", args.bag.display(), names.join(" or "));
    };
    let lidar_topic = lidar.name;
    let n_lidar = rec.count(lidar_topic);
    if rec.count(topics::IMU.name) == 0 {
        bail!("{}: no {} messages", args.bag.display(), topics::IMU.name);
    }
    let show = !args.json && std::io::stderr().is_terminal();
    let bar = if show { ProgressBar::new(n_lidar) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} frames {msg} (ETA {eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );

    let mut log = match &args.mcap {
        Some(path) => {
            let tmp = tmp_path(path);
            let mut w = McapWriter::create(&tmp).with_context(|| format!("--mcap {}", path.display()))?;
            let odom = w.add(topics::ODOM)?;
            let tf = w.add(topics::TF)?;
            Some(Log { path: path.clone(), tmp, w, odom, tf })
        }
        None => None,
    };

    let (mut t_base_lidar, mut t_base_imu): (Option<Isometry3<f64>>, Option<Isometry3<f64>>) = (None, None);
    let mut lio: Option<Lio> = None;
    let mut extrinsics_source = "tf_static";
    let mut truth = Trajectory::new(frames::WORLD, frames::BASE);
    let mut est: Vec<(Stamp, Isometry3<f64>)> = Vec::new();
    let mut timing: Vec<traj::FrameTiming> = Vec::new();
    let mut skipped: Vec<serde_json::Value> = Vec::new();
    let mut skip_reasons: BTreeMap<String, u64> = BTreeMap::new();
    let (mut degenerate, mut initializing, mut bad_messages) = (0u64, 0u64, 0u64);

    let (imu, tf_static, truth_topic) = (topics::IMU.name, topics::TF_STATIC.name, topics::GROUND_TRUTH.name);
    let mut reader = rec.messages_on(&[imu, lidar_topic, tf_static, truth_topic])?;
    for msg in reader.by_ref() {
        match msg.topic.as_str() {
            t if t == tf_static => {
                let tf: tf2_msgs::TFMessage = msg.decode()?;
                for t in &tf.transforms {
                    let st = StampedTransform::from_ros(t);
                    match (st.parent.as_str(), st.child.as_str()) {
                        (frames::BASE, frames::LIDAR) => t_base_lidar = Some(st.transform),
                        (frames::BASE, frames::IMU) => t_base_imu = Some(st.transform),
                        _ => {}
                    }
                }
            }
            t if t == truth_topic => {
                let o: nav_msgs::Odometry = msg.decode()?;
                truth.push(msgs::convert::stamp_of(&o.header), msgs::convert::pose_from_ros(&o.pose.pose));
            }
            t if t == imu || t == lidar_topic => {
                if lio.is_none() {
                    let ext = match (t_base_imu, t_base_lidar) {
                        (Some(i), Some(l)) => Extrinsics { t_base_imu: i, t_base_lidar: l },
                        _ => {
                            extrinsics_source = "robot model";
                            let model = crate::configs::robot(args.robot.as_deref())
                                .context("no base→lidar/imu in /tf_static, so the robot model's")?;
                            Extrinsics { t_base_imu: model.t_base_imu(), t_base_lidar: model.t_base_lidar() }
                        }
                    };
                    lio = Some(Lio::new(cfg.clone(), ext)?);
                }
                let Some(l) = lio.as_mut() else { continue };
                if msg.topic == imu {
                    match msg.decode::<sensor_msgs::Imu>() {
                        Ok(m) => l.push_imu(&ImuSample::from_ros(&m)),
                        Err(e) => {
                            bad_messages += 1;
                            tracing::warn!("{imu} message {} undecodable: {e}", msg.sequence);
                        }
                    }
                    continue;
                }
                bar.inc(1);
                let frame = match msg.decode::<sensor_msgs::PointCloud2>().map(|c| LidarFrame::from_pointcloud2(&c)) {
                    Ok(Ok(f)) => f,
                    Ok(Err(e)) | Err(e) => {
                        let reason = format!("undecodable PointCloud2: {e}");
                        tracing::warn!("{lidar_topic} message {}: {reason}", msg.sequence);
                        skipped.push(json!({ "log_time": msg.log_time.to_string(), "reason": reason }));
                        *skip_reasons.entry("undecodable".into()).or_default() += 1;
                        continue;
                    }
                };
                match l.push_lidar(&frame) {
                    Ok(Some(o)) => {
                        degenerate += u64::from(o.degenerate);
                        est.push((o.stamp, o.t_world_base));
                        timing.push(traj::FrameTiming {
                            stamp: o.stamp,
                            ms: o.ms_total,
                            points: o.points_used,
                            degenerate: o.degenerate,
                        });
                        if let Some(lg) = log.as_mut() {
                            let r_inv = o.t_world_base.rotation.inverse();
                            let mut od = odometry(
                                o.stamp,
                                frames::ODOM,
                                frames::BASE,
                                &o.t_world_base,
                                &(r_inv * o.v_world),
                                &nalgebra::Vector3::zeros(),
                            );
                            // ROS order is [x y z rx ry rz]; ours is [rotation, translation].
                            for i in 0..6 {
                                for j in 0..6 {
                                    let (a, b) = ((i + 3) % 6, (j + 3) % 6);
                                    od.pose.covariance[i * 6 + j] = o.pose_covariance[(a, b)];
                                }
                            }
                            lg.w.write(lg.odom, o.stamp, &od)?;
                            let tf = StampedTransform {
                                stamp: o.stamp,
                                parent: frames::ODOM.into(),
                                child: frames::BASE.into(),
                                transform: o.t_world_base,
                            };
                            lg.w.write(lg.tf, o.stamp, &tf2_msgs::TFMessage { transforms: vec![tf.to_ros()] })?;
                        }
                        if show && est.len().is_multiple_of(10) {
                            let (med, _) = traj::timing_summary(&timing.iter().map(|t| t.ms).collect::<Vec<_>>());
                            bar.set_message(format!("{med:.2} ms/frame"));
                        }
                    }
                    Ok(None) => initializing += 1,
                    Err(LioError::BadFrame { stamp, reason }) => {
                        let kind = reason.split(':').next().unwrap_or("").split(" (").next().unwrap_or("").to_string();
                        *skip_reasons.entry(short_reason(&reason, &kind)).or_default() += 1;
                        skipped.push(json!({ "stamp": stamp.to_string(), "reason": reason }));
                    }
                    Err(e) => return Err(e.into()),
                }
            }
            _ => {}
        }
    }
    bar.finish_and_clear();
    // A cut recording (a killed run's .part) has been read up to its damage; the reader has said so.
    let bag_damage = reader.damage().map(|d| d.to_string());

    if est.is_empty() {
        bail!("no odometry output: {initializing} frames while initializing, {} skipped", skipped.len());
    }
    traj::write_tum(&args.out, &est).with_context(|| format!("--out {}", args.out.display()))?;
    if let Some(p) = &args.timing {
        traj::write_atomic(p, traj::timing_csv(&timing).as_bytes())
            .with_context(|| format!("--timing {}", p.display()))?;
    }
    if let Some(lg) = log {
        lg.w.finish()?;
        std::fs::rename(&lg.tmp, &lg.path).with_context(|| format!("--mcap {}", lg.path.display()))?;
    }

    let ms: Vec<f64> = timing.iter().map(|t| t.ms).collect();
    let (median, p95) = traj::timing_summary(&ms);
    let stats = lio.as_ref().map(|l| l.stats().clone()).unwrap_or_default();
    let mut out = json!({
        "bag": args.bag.display().to_string(),
        "out": args.out.display().to_string(),
        "frames": est.len(),
        "frames_in_bag": n_lidar,
        "lidar_topic": lidar_topic,
        "bag_complete": rec.is_complete() && bag_damage.is_none(),
        "bag_damage": bag_damage,
        "frames_initializing": initializing,
        "frames_skipped": skipped.len(),
        "skipped": skipped,
        "skip_reasons": skip_reasons,
        "degenerate_frames": degenerate,
        "imu_samples_dropped": stats.imu_dropped,
        "undecodable_messages": bad_messages,
        "extrinsics_from": extrinsics_source,
        "ms_per_frame_median": median,
        "ms_per_frame_p95": p95,
        "ms_per_frame_mean": if ms.is_empty() { 0.0 } else { ms.iter().sum::<f64>() / ms.len() as f64 },
    });
    if !truth.is_empty() {
        match traj::evaluate(&est, &truth) {
            Ok(m) => {
                out["ate_rmse_m"] = json!(m.ate.rmse);
                out["ate_max_m"] = json!(m.ate.max);
                out["rpe_trans_per_m"] = json!(m.rpe_trans_per_m.rmse);
                out["rpe_rot_deg_per_m"] = json!(m.rpe_rot_deg_per_m.rmse);
                out["rpe_trans_frame_m"] = json!(m.rpe_trans_frame.rmse);
                out["rpe_rot_frame_deg"] = json!(m.rpe_rot_deg_frame.rmse);
                out["path_length_m"] = json!(m.path_length_m);
            }
            Err(e) => out["metrics_error"] = json!(e.to_string()),
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "{} frames -> {} ({} skipped, {} degenerate), {:.2} ms/frame median, {:.2} p95",
            est.len(),
            args.out.display(),
            out["frames_skipped"],
            degenerate,
            median,
            p95
        );
        if let Some(a) = out.get("ate_rmse_m") {
            println!(
                "ATE {:.4} m, RPE {:.4} m/m, {:.4} deg/m over {:.1} m",
                a.as_f64().unwrap_or(f64::NAN),
                out["rpe_trans_per_m"].as_f64().unwrap_or(f64::NAN),
                out["rpe_rot_deg_per_m"].as_f64().unwrap_or(f64::NAN),
                out["path_length_m"].as_f64().unwrap_or(f64::NAN)
            );
        }
    }
    Ok(())
}

/// A short category for the skip-reason counts ("empty frame", "non-finite", "out of order", ...).
fn short_reason(reason: &str, kind: &str) -> String {
    if reason.starts_with("empty") {
        "empty".into()
    } else if reason.contains("not after") {
        "out_of_order".into()
    } else if reason.contains("usable") {
        "too_few_usable_points".into()
    } else if reason.contains("IMU") {
        "no_imu".into()
    } else {
        kind.to_string()
    }
}
