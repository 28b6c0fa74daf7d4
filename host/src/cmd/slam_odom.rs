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
use nalgebra::{Isometry3, Point3};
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
    /// Draw the trajectory from above (against the ground truth when the recording has it, with the position error
    /// over time) and the degenerate frames, as a PNG.
    #[arg(long, value_name = "traj.png")]
    plot: Option<PathBuf>,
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
    if let Some(p) = &args.plot {
        crate::plot::check_writable(p).context("--plot")?;
    }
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
    if let Some(p) = &args.plot {
        let degenerate: Vec<bool> = timing.iter().map(|t| t.degenerate).collect();
        plot_trajectory(p, &args.bag, &est, &degenerate, &truth).with_context(|| format!("--plot {}", p.display()))?;
        if !args.json {
            eprintln!("plot: {}", p.display());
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

/// `--plot`: the estimate from above — aligned onto the ground truth as the ATE is (SE(3), Umeyama) and drawn
/// against it, with the position error over time — or alone, in its own frame, without a truth.
fn plot_trajectory(
    path: &Path,
    bag: &Path,
    est: &[(Stamp, Isometry3<f64>)],
    degenerate: &[bool],
    truth: &Trajectory,
) -> Result<()> {
    use crate::plot::{self, Mark, colours as c, err};
    use plotters::prelude::*;
    let t0 = est.first().map_or(Stamp::default(), |e| e.0);
    let secs = |t: Stamp| (t - t0) as f64 * 1e-9;
    let name = bag.file_name().map_or_else(|| bag.display().to_string(), |n| n.to_string_lossy().into_owned());
    // Estimate positions (aligned when there is a truth), the truth at the same times, the error [cm].
    let assoc: Vec<(usize, Isometry3<f64>)> =
        est.iter().enumerate().filter_map(|(i, (t, _))| truth.at(*t).map(|g| (i, g))).collect();
    let align = if assoc.len() >= 3 {
        let pe: Vec<nalgebra::Vector3<f64>> = assoc.iter().map(|(i, _)| est[*i].1.translation.vector).collect();
        let pg: Vec<nalgebra::Vector3<f64>> = assoc.iter().map(|(_, g)| g.translation.vector).collect();
        traj::umeyama(&pe, &pg).ok()
    } else {
        None
    };
    let placed = |p: &Isometry3<f64>| {
        let v = align.map_or(p.translation.vector, |a| (a * Point3::from(p.translation.vector)).coords);
        (v.x, v.y)
    };
    let est_xy: Vec<(f64, f64)> = est.iter().map(|(_, p)| placed(p)).collect();
    let degen_xy: Vec<(f64, f64)> = est_xy.iter().zip(degenerate).filter(|(_, d)| **d).map(|(p, _)| *p).collect();
    let n_degen = degen_xy.len();
    // (t [s], error [cm], degenerate) per frame with a truth.
    type Errors = Vec<(f64, f64, bool)>;
    let (truth_xy, errors): (Vec<(f64, f64)>, Errors) = match align {
        Some(a) => assoc
            .iter()
            .map(|(i, g)| {
                let e = (a * Point3::from(est[*i].1.translation.vector)).coords - g.translation.vector;
                let d = degenerate.get(*i).copied().unwrap_or(false);
                ((g.translation.vector.x, g.translation.vector.y), (secs(est[*i].0), e.norm() * 100.0, d))
            })
            .unzip(),
        None => (Vec::new(), Vec::new()),
    };
    let title = match align {
        Some(_) => {
            let rmse = (errors.iter().map(|e| e.1 * e.1).sum::<f64>() / errors.len().max(1) as f64).sqrt();
            format!("odometry over {name}: {} frames, ATE RMSE {rmse:.2} cm, {n_degen} degenerate", est.len())
        }
        None => format!("odometry over {name} (no ground truth in it): {} frames, {n_degen} degenerate", est.len()),
    };
    let with_truth = align.is_some();
    let size = if with_truth { (1700, 760) } else { (1100, 760) };
    let (xr, yr) = (
        plot::span(est_xy.iter().chain(&truth_xy).map(|p| p.0), 0.1),
        plot::span(est_xy.iter().chain(&truth_xy).map(|p| p.1), 0.1),
    );
    plot::draw_png(path, size, |root| {
        let body = plot::title(&root.margin(8, 0, 0, 0), &title)?;
        let (legend_area, panels) = body.split_vertically(44);
        let mut entries = vec![
            (Mark::Line(c::LEFT, 2), "odometry (aligned onto the truth)"),
            (Mark::Cross(c::RED), "degenerate frame"),
        ];
        if with_truth {
            entries.insert(0, (Mark::Line(c::DARK, 2), "ground truth"));
            entries.push((Mark::Line(c::RIGHT, 2), "position error"));
        } else {
            entries[0] = (Mark::Line(c::LEFT, 2), "odometry (its own start frame)");
        }
        plot::legend(&legend_area, &entries)?;
        let (top, right) = if with_truth { panels.split_horizontally(800) } else { (panels.clone(), panels.clone()) };
        let (label_x, label_y, margin) = (50u32, 80u32, 12u32);
        let (w, h) = top.dim_in_pixel();
        let (xr, yr) = plot::equal_aspect(xr, yr, (w - label_y - 2 * margin, h - label_x - 2 * margin - 30));
        let mut chart =
            plot::xy_chart(&top, Some("from above"), ("x [m]", xr), ("y [m]", yr), margin, (label_x, label_y))?;
        chart.draw_series(LineSeries::new(truth_xy.iter().copied(), c::DARK.stroke_width(2))).map_err(err)?;
        chart.draw_series(LineSeries::new(est_xy.iter().copied(), c::LEFT.stroke_width(2))).map_err(err)?;
        chart.draw_series(degen_xy.iter().map(|p| Cross::new(*p, 6, c::RED.stroke_width(2)))).map_err(err)?;
        let font = ("sans-serif", plot::TICKS).into_font();
        if let (Some(s), Some(e)) = (est_xy.first(), est_xy.last()) {
            for (p, text) in [(*s, "start"), (*e, "end")] {
                let mark = EmptyElement::at(p)
                    + Circle::new((0, 0), 5, c::LEFT.filled())
                    + Text::new(text, (8, -20), font.clone());
                chart.draw_series([mark]).map_err(err)?;
            }
        }
        if !with_truth {
            return Ok(());
        }
        let t_end = errors.last().map_or(1.0, |e| e.0).max(1e-3);
        let e_max = errors.iter().map(|e| e.1).fold(0.0f64, f64::max).max(0.1) * 1.1;
        let mut chart = plot::xy_chart(
            &right,
            Some("position error after alignment"),
            ("time since the first pose [s]", (0.0, t_end)),
            ("position error [cm]", (0.0, e_max)),
            margin,
            (label_x, label_y),
        )?;
        chart.draw_series(LineSeries::new(errors.iter().map(|e| (e.0, e.1)), c::RIGHT.stroke_width(2))).map_err(err)?;
        chart
            .draw_series(errors.iter().filter(|e| e.2).map(|e| Cross::new((e.0, e.1), 6, c::RED.stroke_width(2))))
            .map_err(err)?;
        Ok(())
    })
}
