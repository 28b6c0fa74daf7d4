//! `humanoid calib lidar-camera`: targetless LiDAR–camera extrinsic calibration from one dense cloud and one image
//! (or the first seconds of a recording, or several scan/image pairs of a KITTI drive). The output file is written
//! only when the basin test passes, atomically; otherwise the old calibration stays and the failed checks are said.
//! `humanoid calib cross-validate`: both cameras of a stereo rig calibrated to the LiDAR independently, their
//! relative pose against the rig's (the humanoid paper §2).
use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use calib::io::{self, Gray};
use calib::{CalibConfig, Cloud};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Debug, Args)]
pub struct CalibArgs {
    #[command(subcommand)]
    command: CalibCommand,
}

#[derive(Debug, Subcommand)]
enum CalibCommand {
    /// T_camera_lidar from natural geometric and intensity edges (no target).
    LidarCamera(LidarCameraArgs),
    /// Both cameras of a KITTI drive's stereo pair calibrated to the LiDAR independently; their relative pose
    /// against the rig's known one.
    CrossValidate(CrossValidateArgs),
    /// The basin test measured: calibrations of a KITTI drive from many perturbed starts, each result against the
    /// dataset's calibration — how many were written wrong (> 1° or 10 cm), written right, refused, and why.
    Bench(BenchArgs),
}

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// A KITTI raw drive (as `lidar-camera --kitti`).
    #[arg(long)]
    kitti: PathBuf,
    /// Frames, `a..b` (inclusive) or one index.
    #[arg(long, default_value = "0..4")]
    frames: String,
    /// The colour camera, 2 (left) or 3 (right).
    #[arg(long, default_value_t = 2)]
    camera: u8,
    /// Perturbed starts.
    #[arg(long, default_value_t = 200)]
    starts: usize,
    /// Each start: the dataset's calibration turned by up to this many degrees about a random axis ...
    #[arg(long, default_value_t = 5.0)]
    max_deg: f64,
    /// ... and moved by up to this many metres in a random direction (both magnitudes uniform).
    #[arg(long, default_value_t = 0.2)]
    max_m: f64,
    /// Seed of the starts.
    #[arg(long, default_value_t = 42)]
    seed: u64,
    /// Without the second camera's stereo depth (the edges alone; the ablation).
    #[arg(long)]
    no_depth: bool,
    /// The guess's stated 1σ, degrees and metres (default: calib.toml's dense.init_sigma_deg 3°, init_sigma_m
    /// 0.1 m). A result beyond 3σ is refused; a translation axis the data leave open is kept from --init only
    /// when --init-sigma-m is ≤ dense.max_translation_sigma_m (3 cm: a lever arm known from CAD).
    #[arg(long)]
    init_sigma_deg: Option<f64>,
    #[arg(long)]
    init_sigma_m: Option<f64>,
    /// Calibration settings (default: the shipped calib.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Every start's outcome as JSON lines to this file (written through a temporary file).
    #[arg(long)]
    out: Option<PathBuf>,
    /// One JSON object on stdout instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct CrossValidateArgs {
    /// A KITTI raw drive (as `lidar-camera --kitti`).
    #[arg(long)]
    kitti: PathBuf,
    /// Frames, `a..b` (inclusive) or one index.
    #[arg(long, default_value = "0..4")]
    frames: String,
    /// Initial guesses of camera 2 (left) and camera 3 (right), as `--init`.
    #[arg(long)]
    init_left: PathBuf,
    #[arg(long)]
    init_right: PathBuf,
    /// Without stereo depth for the optical axis: with it, each camera's optical axis comes from the pair's
    /// disparity and the rig's baseline, so the comparison with the rig is no longer independent along z.
    #[arg(long)]
    no_depth: bool,
    /// The guess's stated 1σ, degrees and metres (default: calib.toml's dense.init_sigma_deg 3°, init_sigma_m
    /// 0.1 m). A result beyond 3σ is refused; a translation axis the data leave open is kept from --init only
    /// when --init-sigma-m is ≤ dense.max_translation_sigma_m (3 cm: a lever arm known from CAD).
    #[arg(long)]
    init_sigma_deg: Option<f64>,
    #[arg(long)]
    init_sigma_m: Option<f64>,
    /// Calibration settings (default: the shipped calib.toml).
    #[arg(long)]
    config: Option<PathBuf>,
    /// One JSON object on stdout instead of text.
    #[arg(long)]
    json: bool,
}

#[derive(Debug, Args)]
pub struct LidarCameraArgs {
    /// Dense cloud in the LiDAR frame: PCD (ascii, binary, binary_compressed) or PLY, with x y z [intensity].
    #[arg(long, conflicts_with_all = ["bag", "kitti"], required_unless_present_any = ["bag", "kitti"])]
    cloud: Option<PathBuf>,
    /// An MCAP recording (a cut one is read up to its damage): full LiDAR frames (/livox/lidar, an older
    /// recording's /lidar/points; the first --frames, static sensor), /camera/image_raw/compressed (or raw),
    /// /camera/camera_info.
    #[arg(long, conflicts_with = "kitti")]
    bag: Option<PathBuf>,
    /// A KITTI raw drive (`<date>/<date>_drive_NNNN_sync`, or its date folder holding one drive): the Velodyne scan
    /// and rectified image of --frame, the camera model from the day's calibration files. The JSON then also says
    /// how far the result is from the dataset's own calibration (a per-day reference, not a survey).
    #[arg(long, conflicts_with_all = ["intrinsics", "image"])]
    kitti: Option<PathBuf>,
    /// With --kitti: which frame (its position in the drive, from 0); --frames a..b takes several.
    #[arg(long, default_value_t = 0, requires = "kitti", conflicts_with = "frames")]
    frame: usize,
    /// With --kitti: the colour camera, 2 (left) or 3 (right).
    #[arg(long, default_value_t = 2, requires = "kitti")]
    camera: u8,
    /// With --bag: LiDAR frames to accumulate (a Mid-70 needs seconds: 20 frames = 2 s; default 20). With
    /// --kitti: the scan/image pairs, `a..b` (inclusive), calibrated jointly (one extrinsic, the score summed; the
    /// translation too, with its 1σ per camera axis and the axes the frames leave unobservable).
    #[arg(long)]
    frames: Option<String>,
    /// Camera image (PNG or JPEG); with --bag, defaults to the frame nearest the end of the accumulated LiDAR frames.
    #[arg(long)]
    image: Option<PathBuf>,
    /// Camera model, ROS camera_info YAML (plumb_bob); with --bag, defaults to /camera/camera_info.
    #[arg(long)]
    intrinsics: Option<PathBuf>,
    /// Initial guess: `T_camera_lidar: {translation: [x, y, z], rotation: [qx, qy, qz, qw]}`.
    #[arg(long)]
    init: PathBuf,
    /// The guess's stated 1σ, degrees and metres (default: calib.toml's dense.init_sigma_deg 3°, init_sigma_m
    /// 0.1 m). A result beyond 3σ is refused; a translation axis the data leave open is kept from --init only
    /// when --init-sigma-m is ≤ dense.max_translation_sigma_m (3 cm: a lever arm known from CAD).
    #[arg(long)]
    init_sigma_deg: Option<f64>,
    #[arg(long)]
    init_sigma_m: Option<f64>,
    /// Where the calibrated extrinsic goes (same layout as --init); untouched on any error.
    #[arg(long)]
    out: PathBuf,
    /// Calibration settings (default: the shipped calib.toml; see `humanoid config list`).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Outdoor scene: 1 m voxels instead of 0.5 m.
    #[arg(long)]
    outdoor: bool,
    /// Field of view of the LiDAR for the virtual intensity cameras, degrees (Mid-70: 70.4; spinning: 360).
    #[arg(long)]
    lidar_fov: Option<f64>,
    /// Ablation: geometric edges only.
    #[arg(long)]
    no_intensity: bool,
    /// With --kitti: leave the other camera's stereo depth out (the optical axis from the edges alone, which
    /// cannot fix it: see docs/calibration.md).
    #[arg(long, requires = "kitti")]
    no_depth: bool,
    /// Write the result even when the solver did not converge.
    #[arg(long)]
    force: bool,
    /// Picture of the projected LiDAR edges on the image before (left) and after (right), coloured by their
    /// distance to the nearest image edge.
    #[arg(long)]
    overlay: Option<PathBuf>,
    /// One JSON object on stdout instead of text.
    #[arg(long)]
    json: bool,
}

pub fn run(args: &CalibArgs) -> Result<()> {
    match &args.command {
        CalibCommand::LidarCamera(a) => lidar_camera(a),
        CalibCommand::CrossValidate(a) => cross_validate(a),
        CalibCommand::Bench(a) => bench(a),
    }
}

/// `a..b` (inclusive) or `n` as frame indices.
fn parse_range(s: &str) -> Result<std::ops::RangeInclusive<usize>> {
    let bad = || format!("--frames {s:?}: want `a..b` (inclusive, a ≤ b) or one index");
    let (a, b) = match s.split_once("..") {
        Some((a, b)) => (a.trim().parse::<usize>().with_context(bad)?, b.trim().parse::<usize>().with_context(bad)?),
        None => {
            let n = s.trim().parse::<usize>().with_context(bad)?;
            (n, n)
        }
    };
    if a > b {
        bail!(bad());
    }
    Ok(a..=b)
}

/// A KITTI drive's scan/image pairs for camera `camera`, with its model, the dataset's extrinsic and (unless
/// left out) the stereo depth of each frame.
struct KittiFrames {
    pairs: Vec<(Cloud, Gray)>,
    images: Vec<msgs::Image>,
    intrinsics: msgs::CameraIntrinsics,
    reference: nalgebra::Isometry3<f64>,
    depth: Option<Vec<calib::depth::DepthFrame>>,
}

fn kitti_frames(
    dir: &std::path::Path,
    frames: std::ops::RangeInclusive<usize>,
    camera: u8,
    with_depth: bool,
) -> Result<KittiFrames> {
    let drive = calib::kitti::KittiDrive::open(dir).context("--kitti")?;
    let cam = drive.camera(camera).context("--camera")?;
    let mut pairs = Vec::new();
    let mut images = Vec::new();
    let mut depth = Vec::new();
    for i in frames {
        let (cloud, image) = drive.frame(i, camera).context("--frames")?;
        pairs.push((cloud, Gray::from_image(&image)?));
        images.push(image);
        if with_depth {
            depth.push(drive.depth_frame(i, camera).context("stereo depth (--no-depth leaves it out)")?);
        }
    }
    Ok(KittiFrames {
        pairs,
        images,
        intrinsics: cam.intrinsics,
        reference: cam.reference_t_camera_lidar,
        depth: with_depth.then_some(depth),
    })
}

/// The depth evidence of a result for the JSON.
fn depth_json(r: &calib::CalibResult) -> serde_json::Value {
    serde_json::to_value(&r.depth).unwrap_or_default()
}

fn checks_json(r: &calib::CalibResult) -> serde_json::Value {
    r.checks
        .iter()
        .map(|c| serde_json::json!({"name": c.name, "passed": c.passed, "detail": c.detail}))
        .collect::<Vec<_>>()
        .into()
}

/// Rotation [deg] and translation [m] between two extrinsics.
fn distance(a: &nalgebra::Isometry3<f64>, b: &nalgebra::Isometry3<f64>) -> (f64, f64) {
    (a.rotation.angle_to(&b.rotation).to_degrees(), (a.translation.vector - b.translation.vector).norm())
}

fn cross_validate(a: &CrossValidateArgs) -> Result<()> {
    let (cfg, source) = config_with_init_sigma(a.config.as_deref(), a.init_sigma_deg, a.init_sigma_m)?;
    cfg.validate(&source)?;
    let range = parse_range(&a.frames)?;
    // The scans and their features are the LiDAR's, the same for both cameras: read and extracted once.
    let drive = calib::kitti::KittiDrive::open(&a.kitti).context("--kitti")?;
    let features = range
        .clone()
        .map(|i| Ok(calib::extract_features(&drive.scan(i).context("--frames")?, &cfg, true)?))
        .collect::<Result<Vec<_>>>()?;
    let mut out = Vec::new();
    for (camera, init) in [(2u8, &a.init_left), (3, &a.init_right)] {
        let side = if camera == 2 { "left" } else { "right" };
        let init_t = io::read_extrinsic(init).with_context(|| format!("--init-{side}"))?;
        let cam = drive.camera(camera)?;
        let edges = range
            .clone()
            .map(|i| {
                let gray = Gray::from_image(&drive.image(i, camera).context("--frames")?)?;
                Ok(calib::detect_image_edges(&gray, &cfg.image)?)
            })
            .collect::<Result<Vec<_>>>()?;
        let depth = if a.no_depth {
            None
        } else {
            Some(range.clone().map(|i| drive.depth_frame(i, camera)).collect::<Result<Vec<_>, _>>()?)
        };
        let r = calib::solve::calibrate_frames_with_features(
            &features,
            &edges,
            &cam.intrinsics,
            &init_t,
            &cfg,
            depth.as_deref(),
            &|_, _| {},
        )
        .with_context(|| format!("camera {camera}"))?;
        out.push((camera, r, cam.reference_t_camera_lidar));
    }
    let (l, r) = (&out[0], &out[1]);
    // The right camera in the left camera's frame, from the two calibrations and from the rig.
    let rel = l.1.t_camera_lidar * r.1.t_camera_lidar.inverse();
    let rig = l.2 * r.2.inverse();
    let (deg, m) = distance(&rel, &rig);
    let both = l.1.converged && r.1.converged;
    let cam = |(camera, res, reference): &(u8, calib::CalibResult, nalgebra::Isometry3<f64>)| {
        let (d, t) = distance(&res.t_camera_lidar, reference);
        serde_json::json!({
            "camera": camera, "converged": res.converged, "checks": checks_json(res),
            "translation_sigma_m": res.translation_sigma_m, "translation_observable": res.translation_observable,
            "reference": {"rotation_error_deg": d, "translation_error_m": t}, "seconds": res.seconds,
            "depth": depth_json(res),
        })
    };
    let v = rel.translation.vector;
    if a.json {
        println!(
            "{}",
            serde_json::json!({
                "frames": range.clone().count(),
                "stereo_depth": !a.no_depth,
                "both_converged": both,
                "relative_pose": {"translation": [v.x, v.y, v.z], "baseline_m": v.norm()},
                "rig_baseline_m": rig.translation.vector.norm(),
                "against_rig": {"rotation_deg": deg, "translation_m": m},
                "cameras": [cam(l), cam(r)],
            })
        );
    } else {
        for (camera, res, reference) in &out {
            let (d, t) = distance(&res.t_camera_lidar, reference);
            println!(
                "camera {camera}: converged {}, {d:.3}° / {:.1} cm from the dataset's calibration{}",
                res.converged,
                100.0 * t,
                if res.converged { String::new() } else { format!(" ({})", res.failed_checks()) }
            );
        }
        println!(
            "right camera in the left's frame: baseline {:.4} m (the rig's {:.4} m); against the rig {deg:.3}° and {:.1} cm \
             (the humanoid paper: 0.12–0.18° / 1.7–2.1 cm){}",
            v.norm(),
            rig.translation.vector.norm(),
            100.0 * m,
            if both { "" } else { "; not both converged: the figure is not a validation" }
        );
        if !a.no_depth {
            println!(
                "(each optical axis from the pair's stereo depth: the comparison along z is not independent of the \
                 rig; --no-depth for the edges alone)"
            );
        }
    }
    Ok(())
}

/// calib.toml with the guess's stated σ from the flags, checked.
fn config_with_init_sigma(
    config: Option<&std::path::Path>,
    deg: Option<f64>,
    m: Option<f64>,
) -> Result<(CalibConfig, std::path::PathBuf)> {
    let (mut cfg, source) = crate::configs::calib(config)?;
    for (flag, v) in [("--init-sigma-deg", deg), ("--init-sigma-m", m)] {
        if let Some(v) = v
            && !(v.is_finite() && v > 0.0)
        {
            bail!("{flag} {v}: must be a positive number");
        }
    }
    if let Some(v) = deg {
        cfg.dense.init_sigma_deg = v;
    }
    if let Some(v) = m {
        cfg.dense.init_sigma_m = v;
    }
    Ok((cfg, source))
}

fn load_config(a: &LidarCameraArgs) -> Result<CalibConfig> {
    let (mut cfg, source) = config_with_init_sigma(a.config.as_deref(), a.init_sigma_deg, a.init_sigma_m)?;
    if a.outdoor {
        cfg.geometric.voxel_m = 1.0;
    }
    if let Some(f) = a.lidar_fov {
        cfg.intensity.lidar_fov_deg = f;
    }
    cfg.validate(&source)?;
    Ok(cfg)
}

fn lidar_camera(a: &LidarCameraArgs) -> Result<()> {
    let cfg = load_config(a)?;
    if let Some(p) = &a.overlay {
        crate::plot::check_writable(p).context("--overlay")?;
    }
    let show = !a.json && std::io::IsTerminal::is_terminal(&std::io::stderr());
    let bar = if show { ProgressBar::new(100) } else { ProgressBar::hidden() };
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("reading inputs");
    let init = io::read_extrinsic(&a.init).context("--init")?;
    let mut reference = None;
    let mut extra: Vec<(Cloud, Gray)> = Vec::new();
    let mut depth = None;
    let (cloud, image, intrinsics) = if let Some(dir) = &a.kitti {
        let range = match &a.frames {
            Some(f) => parse_range(f)?,
            None => a.frame..=a.frame,
        };
        let mut k = kitti_frames(dir, range, a.camera, !a.no_depth)?;
        reference = Some(k.reference);
        depth = k.depth;
        let (cloud, _) = k.pairs.remove(0);
        extra = k.pairs;
        (cloud, k.images.into_iter().next().context("--frames: no frame")?, k.intrinsics)
    } else if let Some(bag) = &a.bag {
        let n = match &a.frames {
            Some(f) => f.parse::<usize>().with_context(|| format!("--frames {f:?}: with --bag, a count of frames"))?,
            None => 20,
        };
        let data = io::read_bag(bag, n.max(1), usize::MAX).with_context(|| format!("--bag {}", bag.display()))?;
        if data.lidar.is_empty() {
            let names: Vec<&str> = msgs::topics::LIDAR_FULL_FRAMES.iter().map(|t| t.name).collect();
            bail!("--bag {}: no LiDAR frames on {}", bag.display(), names.join(" or "));
        }
        let cloud = Cloud::from_static_frames(&data.lidar);
        let end = data.lidar.last().map(|f| f.stamp).unwrap_or_default();
        let image = match &a.image {
            Some(p) => io::read_image(p).context("--image")?,
            None => data.images.iter().min_by_key(|im| (im.stamp.0 - end.0).abs()).cloned().with_context(|| {
                format!(
                    "--bag {}: no {} messages (or give --image)",
                    bag.display(),
                    msgs::topics::CAMERA_COLOUR.join(" or ")
                )
            })?,
        };
        let intrinsics = match &a.intrinsics {
            Some(p) => io::read_camera_yaml(p).context("--intrinsics")?,
            None => data.intrinsics.with_context(|| {
                format!("--bag {}: no {} (give --intrinsics)", bag.display(), msgs::topics::CAMERA_INFO.name)
            })?,
        };
        (cloud, image, intrinsics)
    } else {
        let path = a.cloud.as_ref().context("--cloud or --bag is required")?;
        let cloud = io::read_cloud(path).context("--cloud")?;
        let image = io::read_image(a.image.as_ref().context("--image is required with --cloud")?).context("--image")?;
        let intrinsics = io::read_camera_yaml(a.intrinsics.as_ref().context("--intrinsics is required with --cloud")?)
            .context("--intrinsics")?;
        (cloud, image, intrinsics)
    };
    let gray = Gray::from_image(&image)?;
    let progress = |stage: &str, f: f64| {
        bar.set_position((f * 100.0) as u64);
        bar.set_message(stage.to_string());
    };
    let with_intensity = !a.no_intensity;
    let result = (|| -> Result<_> {
        let start = std::time::Instant::now();
        if gray.width != intrinsics.width as usize || gray.height != intrinsics.height as usize {
            bail!(
                "the image is {}×{} but the camera model says {}×{}",
                gray.width,
                gray.height,
                intrinsics.width,
                intrinsics.height
            );
        }
        if !extra.is_empty() || depth.is_some() {
            let mut frames = vec![(cloud.clone(), gray.clone())];
            frames.append(&mut extra);
            let (r, mut f, mut e) = calib::solve::calibrate_frames(
                &frames,
                &intrinsics,
                &init,
                &cfg,
                with_intensity,
                depth.as_deref(),
                &progress,
            )?;
            return Ok((r, f.swap_remove(0), e.swap_remove(0)));
        }
        progress("image edges", 0.0);
        let edges = calib::detect_image_edges(&gray, &cfg.image)?;
        progress("LiDAR edges", 0.1);
        let features = calib::extract_features(&cloud, &cfg, with_intensity)?;
        let mut r = calib::calibrate_with_features(&features, &edges, &intrinsics, &init, &cfg, &progress)?;
        r.seconds = start.elapsed().as_secs_f64();
        Ok((r, features, edges))
    })();
    bar.finish_and_clear();
    let (r, features, edges) = result?;
    let rot_change = r.t_camera_lidar.rotation.angle_to(&init.rotation).to_degrees();
    let trans_change = (r.t_camera_lidar.translation.vector - init.translation.vector).norm();
    let (srot, strans) = r.sigmas();
    let refused = !r.converged && !a.force;
    if let Some(ov) = &a.overlay {
        let proj = calib::solve::Projector::new(&intrinsics);
        let o = calib::overlay::before_after(&image, &edges, &features.edges, &proj, &init, &r.t_camera_lidar);
        crate::plot::calib_overlay(ov, &o).context("--overlay")?;
    }
    if refused && !a.json {
        bail!(
            "cannot decide: {} (RMSE {:.3} px, {} matches, {} of {} starts agree); {} not written, the old \
             calibration stays (--force writes it anyway)",
            r.failed_checks(),
            r.rmse_px,
            r.matched_points,
            r.starts_agreeing,
            r.starts,
            a.out.display()
        );
    }
    let comment = format!(
        "humanoid calib lidar-camera: RMSE {:.3} px over {} matched edge points ({} geometric, {} intensity)\n\
         1-sigma rotation [deg] {:.4} {:.4} {:.4}, translation [m] {:.5} {:.5} {:.5}",
        r.rmse_px,
        r.matched_points,
        r.matched_geometric,
        r.matched_intensity,
        srot[0],
        srot[1],
        srot[2],
        strans[0],
        strans[1],
        strans[2]
    );
    if !refused {
        io::write_atomic(&a.out, io::extrinsic_yaml(&r.t_camera_lidar, &comment).as_bytes()).context("--out")?;
    }
    // Against the dataset's calibration, where the input has one (--kitti).
    let off_reference = reference.map(|t: nalgebra::Isometry3<f64>| {
        let d = t.inverse() * r.t_camera_lidar;
        (d.rotation.angle().to_degrees(), (r.t_camera_lidar.translation.vector - t.translation.vector).norm())
    });
    if a.json {
        let v = r.t_camera_lidar.translation.vector;
        let q = r.t_camera_lidar.rotation.quaternion();
        let j = serde_json::json!({
            "converged": r.converged,
            "method": r.method,
            "translation_estimated": r.translation_estimated,
            "reprojection_rmse_px": r.rmse_px,
            "rmse_gate_px": cfg.solver.thresholds_px.last(),
            "matched_points": r.matched_points,
            "inlier_share": r.inlier_share,
            "starts": r.starts,
            "starts_agreeing": r.starts_agreeing,
            "initial_guess_basin": r.init_basin,
            "matched_geometric": r.matched_geometric,
            "matched_intensity": r.matched_intensity,
            "rotation_change_deg": rot_change,
            "translation_change_m": trans_change,
            "seconds": r.seconds,
            "uncertainty": {"rotation_deg": srot, "translation_m": strans},
            "lidar_edges": {"geometric": r.geometric_edges, "intensity": r.intensity_edges},
            "image_edges": r.image_edges,
            "cloud_points": cloud.len(),
            "rotation_searched": r.rotation_searched,
            "intensity": with_intensity,
            "t_camera_lidar": {"translation": [v.x, v.y, v.z], "rotation": [q.i, q.j, q.k, q.w]},
            "out": a.out,
            "written": !refused,
            "frames": r.frames,
            "checks": checks_json(&r),
            "translation_sigma_m": r.translation_sigma_m,
            "translation_observable": r.translation_observable,
            "translation_fall": r.translation_fall,
            "intensity_unit": features.intensity_unit.map(|u| u.name()),
            "rings": features.rings,
            "depth": depth_json(&r),
            "reference": off_reference.map(|(deg, m)| serde_json::json!({"rotation_error_deg": deg, "translation_error_m": m})),
        });
        println!("{j}");
        if refused {
            bail!("cannot decide: {}; {} not written, the old calibration stays", r.failed_checks(), a.out.display());
        }
    } else {
        if r.method == "dense" {
            println!(
                "method: dense score over the ring steps{}; the RMSE is the ring edges' at the result, no covariance (NaN)",
                if r.translation_estimated { "" } else { " (rotation only: the translation is kept from --init)" }
            );
        }
        println!(
            "converged: {}\nRMSE {:.3} px over {} matched points ({} geometric, {} intensity)\n\
             change from --init: {:.3}° and {:.4} m\n1σ: rotation {:.4}/{:.4}/{:.4}°, translation {:.4}/{:.4}/{:.4} m\n\
             {:.2} s; written to {}",
            r.converged,
            r.rmse_px,
            r.matched_points,
            r.matched_geometric,
            r.matched_intensity,
            rot_change,
            trans_change,
            srot[0],
            srot[1],
            srot[2],
            strans[0],
            strans[1],
            strans[2],
            r.seconds,
            a.out.display()
        );
        if let Some(o) = r.depth.last() {
            println!(
                "optical axis from stereo depth: {} of {} points matched, offset at the result {:+.1} cm ± {:.1} cm",
                o.matches,
                o.tried,
                100.0 * o.offset_m,
                100.0 * o.sigma_m
            );
        }
        if let Some((deg, m)) = off_reference {
            println!("from the dataset's calibration: {deg:.3}° and {m:.4} m");
        }
    }
    Ok(())
}

/// A start `max_deg`/`max_m` at most from `t`: a uniform angle about a uniform axis, a uniform distance in a
/// uniform direction.
fn perturbed_start(
    t: &nalgebra::Isometry3<f64>,
    max_deg: f64,
    max_m: f64,
    rng: &mut impl rand::Rng,
) -> nalgebra::Isometry3<f64> {
    let mut dir = || loop {
        let v = nalgebra::Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        let n: f64 = v.norm();
        if n > 0.1 && n <= 1.0 {
            break v / n;
        }
    };
    let (axis, shift) = (dir(), dir());
    let angle = rng.random_range(0.0..=max_deg).to_radians();
    let dist = rng.random_range(0.0..=max_m);
    let r = nalgebra::UnitQuaternion::from_scaled_axis(axis * angle);
    nalgebra::Isometry3::from_parts((t.translation.vector + shift * dist).into(), r * t.rotation)
}

fn bench(a: &BenchArgs) -> Result<()> {
    use rand::SeedableRng;
    let (cfg, source) = config_with_init_sigma(a.config.as_deref(), a.init_sigma_deg, a.init_sigma_m)?;
    cfg.validate(&source)?;
    if a.starts == 0 || !(a.max_deg.is_finite() && a.max_deg >= 0.0) || !(a.max_m.is_finite() && a.max_m >= 0.0) {
        bail!("--starts must be ≥ 1 and --max-deg, --max-m finite and ≥ 0");
    }
    if let Some(p) = &a.out {
        crate::plot::check_writable(p).context("--out")?;
    }
    let range = parse_range(&a.frames)?;
    let k = kitti_frames(&a.kitti, range.clone(), a.camera, !a.no_depth)?;
    let features =
        k.pairs.iter().map(|(c, _)| calib::extract_features(c, &cfg, true)).collect::<Result<Vec<_>, _>>()?;
    let edges = k.pairs.iter().map(|(_, g)| calib::detect_image_edges(g, &cfg.image)).collect::<Result<Vec<_>, _>>()?;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(a.seed);
    let bar = if !a.json && std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        ProgressBar::new(a.starts as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let t0 = std::time::Instant::now();
    let mut lines = String::new();
    let (mut written, mut wrong, mut within, mut errors) = (0usize, 0usize, 0usize, 0usize);
    let mut refused_by: std::collections::BTreeMap<&'static str, usize> = Default::default();
    let mut written_err: Vec<(f64, f64)> = Vec::new();
    let mut worst_written: Option<serde_json::Value> = None;
    for i in 0..a.starts {
        let init = perturbed_start(&k.reference, a.max_deg, a.max_m, &mut rng);
        let (d0, m0) = distance(&init, &k.reference);
        let res = calib::solve::calibrate_frames_with_features(
            &features,
            &edges,
            &k.intrinsics,
            &init,
            &cfg,
            k.depth.as_deref(),
            &|_, _| {},
        );
        let line = match &res {
            Ok(r) => {
                let (d, m) = distance(&r.t_camera_lidar, &k.reference);
                let failed: Vec<&str> = r.checks.iter().filter(|c| !c.passed).map(|c| c.name).collect();
                if r.converged {
                    written += 1;
                    written_err.push((d, m));
                    if d > 1.0 || m > 0.1 {
                        wrong += 1;
                    }
                    if d <= 0.2 && m <= 0.02 {
                        within += 1;
                    }
                } else {
                    for f in &failed {
                        *refused_by.entry(f).or_default() += 1;
                    }
                }
                // Per camera axis (x right, y down, z forward): which axis a wrong answer is wrong along.
                let dv = r.t_camera_lidar.translation.vector - k.reference.translation.vector;
                let v = serde_json::json!({
                    "start": i, "start_error": {"rotation_deg": d0, "translation_m": m0},
                    "written": r.converged,
                    "error": {"rotation_deg": d, "translation_m": m, "translation_camera_m": [dv.x, dv.y, dv.z]},
                    "translation_sigma_m": r.translation_sigma_m, "translation_observable": r.translation_observable,
                    "translation_fall": r.translation_fall,
                    "failed_checks": failed, "seconds": r.seconds,
                });
                if r.converged
                    && worst_written.as_ref().is_none_or(|w| w["error"]["translation_m"].as_f64().unwrap_or(0.0) < m)
                {
                    worst_written = Some(v.clone());
                }
                v
            }
            Err(e) => {
                errors += 1;
                serde_json::json!({"start": i, "start_error": {"rotation_deg": d0, "translation_m": m0}, "written": false, "error_message": e.to_string()})
            }
        };
        lines.push_str(&line.to_string());
        lines.push('\n');
        bar.set_message(format!("written {written} (wrong {wrong}), refused {}", i + 1 - written));
        bar.inc(1);
    }
    bar.finish_and_clear();
    if let Some(p) = &a.out {
        io::write_atomic(p, lines.as_bytes()).context("--out")?;
    }
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        if v.is_empty() { f64::NAN } else { v[v.len() / 2] }
    };
    let seconds = t0.elapsed().as_secs_f64();
    let summary = serde_json::json!({
        "drive": a.kitti, "frames": range.clone().count(), "camera": a.camera, "stereo_depth": !a.no_depth,
        "starts": a.starts, "max_deg": a.max_deg, "max_m": a.max_m, "seed": a.seed,
        "written": written, "written_wrong": wrong, "written_within_0_2deg_2cm": within,
        "refused": a.starts - written - errors, "errors": errors,
        "refused_by_check": refused_by,
        "written_median_error": {
            "rotation_deg": median(written_err.iter().map(|e| e.0).collect()),
            "translation_m": median(written_err.iter().map(|e| e.1).collect()),
        },
        "worst_written": worst_written,
        "floor_zero_wrong": wrong == 0,
        "seconds": seconds, "seconds_per_start": seconds / a.starts as f64,
    });
    if a.json {
        println!("{summary}");
    } else {
        println!(
            "{} starts (≤ {}°, ≤ {} m from the dataset's calibration), frames {}..={}, camera {}{}: written {written} \
             ({wrong} wrong by > 1° or 10 cm, {within} within 0.2°/2 cm), refused {}, errors {errors}; {:.1} s a start",
            a.starts,
            a.max_deg,
            a.max_m,
            range.start(),
            range.end(),
            a.camera,
            if a.no_depth { ", no stereo depth" } else { ", stereo depth" },
            a.starts - written - errors,
            seconds / a.starts as f64
        );
        for (c, n) in &refused_by {
            println!("  refused by {c}: {n}");
        }
    }
    Ok(())
}
