//! `humanoid slam map --rgbd DIR`: the Gaussian map on a real RGB-D sequence (7-Scenes, TUM RGB-D; the readers are
//! `slam::eval::rgbd`), the setting SplaTAM and MonoGS report on. `D_real` is the camera's own depth, reprojected into
//! the colour camera where the two are not registered; an invalid depth never becomes a Gaussian or a loss term. The
//! prior is the data set's camera pose (optionally perturbed: `--prior-noise`), a TUM trajectory (`--poses`), or none
//! (`--no-odometry`: tracking from a constant-velocity guess, SplaTAM's setting). Reported beside the held-out
//! figures: the training-view PSNR/SSIM the peers publish, and the tracked trajectory's ATE against the data set's
//! poses (evo's: SE(3) Umeyama alignment, RMSE), written as `trajectory.tum`.

use std::path::Path;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use indicatif::ProgressBar;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};
use slam::eval::rgbd::{RgbdSequence, transform_from_xyz_rpy};
use slam::gs::{
    DepthSensor, Frame, GsSlam, PinholeCamera, PipelineOptions, Renderer, depth_into_colour, rectify_depth, rectify_rgb,
};

use super::slam_map::{Acc, MapArgs, PriorAs, Variant, finish_variant, mean, pose_error, pose_errors_json};

/// A pose moved by `trans_m` and `rot_rad` in random directions (an odometry-like error on a known pose).
fn perturbed(pose: &Isometry3<f64>, rng: &mut ChaCha8Rng, trans_m: f64, rot_rad: f64) -> Isometry3<f64> {
    let mut dir = || {
        let v = Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
        v.try_normalize(1e-9).unwrap_or_else(Vector3::x)
    };
    let t = dir() * trans_m;
    let r = dir() * rot_rad;
    Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_scaled_axis(r)) * pose
}

/// The depth imager of the sequence as the command line describes it.
fn depth_sensor(a: &MapArgs, seq: &RgbdSequence, cfg: &slam::gs::GsConfig) -> Result<DepthSensor> {
    let colour = PinholeCamera::from_intrinsics(&seq.colour, 1.0);
    // TUM's depth is registered to the (distorted) colour image and is undistorted with it: the colour pinhole.
    let depth = if seq.registered { colour } else { PinholeCamera::from_intrinsics(&seq.depth, 1.0) };
    let mut s = DepthSensor::registered(depth, cfg.camera_depth_min_m, cfg.camera_depth_max_m, seq.noise);
    if let Some(k) = &a.depth_intrinsics {
        let [fx, fy, cx, cy] = k[..] else { bail!("--depth-intrinsics wants fx,fy,cx,cy, got {} values", k.len()) };
        if !(fx > 0.0 && fy > 0.0 && cx.is_finite() && cy.is_finite()) {
            bail!("--depth-intrinsics {fx},{fy},{cx},{cy}: focal lengths must be > 0");
        }
        s.camera = PinholeCamera { fx: fx as f32, fy: fy as f32, cx: cx as f32, cy: cy as f32, ..colour };
    }
    if let Some(x) = &a.depth_extrinsic {
        let v: [f64; 6] = x[..]
            .try_into()
            .map_err(|_| anyhow::anyhow!("--depth-extrinsic wants x,y,z,roll,pitch,yaw, got {} values", x.len()))?;
        if v.iter().any(|x| !x.is_finite()) || v[..3].iter().any(|x| x.abs() > 1.0) {
            bail!("--depth-extrinsic {x:?}: a finite offset within 1 m");
        }
        s.t_colour_depth = transform_from_xyz_rpy(v);
    }
    s.validate()?;
    Ok(s)
}

/// One variant (full method, or an ablation) over the sequence.
pub(super) fn run_variant(
    a: &MapArgs,
    variant: Variant,
    out_dir: &Path,
    bar: &ProgressBar,
    seq: &RgbdSequence,
) -> Result<Value> {
    let mut cfg = crate::configs::gs(a.config.as_deref())?;
    if variant == Variant::NoAdaptiveWeight {
        cfg.adaptive_weight = false;
    }
    if !(a.scale > 0.0 && a.scale <= 4.0) {
        bail!("--scale {} must be in (0, 4]", a.scale);
    }
    let noise = match &a.prior_noise {
        None => None,
        Some(v) => match v[..] {
            [m, deg] if (0.0..=1.0).contains(&m) && (0.0..=30.0).contains(&deg) => Some((m, deg.to_radians())),
            _ => bail!("--prior-noise {v:?}: want metres,degrees within 0..1 m and 0..30°"),
        },
    };
    let camera = PinholeCamera::from_intrinsics(&seq.colour, a.scale);
    let sensor = depth_sensor(a, seq, &cfg)?;
    let full = PinholeCamera::from_intrinsics(&seq.colour, 1.0);
    let distorted = seq.colour.distortion.iter().any(|&d| d != 0.0);
    let opts = PipelineOptions {
        holdout_every: a.holdout_every,
        use_prior: variant != Variant::NoOdometry,
        train_eval_every: a.train_eval_every,
        ..PipelineOptions::default()
    };
    let mut slam = GsSlam::new(cfg.clone(), opts, Renderer::new(camera));
    let heldout_dir = out_dir.join("heldout");
    std::fs::create_dir_all(&heldout_dir).with_context(|| format!("creating {}", heldout_dir.display()))?;

    let given = match &a.poses {
        Some(p) => Some(super::slam_map::read_tum(p)?),
        None => None,
    };
    // The data set's poses as colour-camera poses: 7-Scenes' are the depth camera's.
    let t_depth_colour =
        if seq.poses_of_depth_camera { sensor.t_colour_depth.inverse() } else { Isometry3::identity() };
    let colour_pose = |p: Isometry3<f64>| p * t_depth_colour;
    let truth = {
        let mut tr = msgs::Trajectory::new("world", "camera");
        for (t, p) in seq.trajectory().samples() {
            tr.push(*t, colour_pose(*p));
        }
        tr
    };
    if given.is_none() && truth.is_empty() && variant != Variant::NoOdometry {
        bail!(
            "{}: the data set has no poses; give --poses, or --no-odometry to track without a prior",
            seq.root.display()
        );
    }
    let mut rng = ChaCha8Rng::seed_from_u64(a.seed);
    let mut last_prior: Option<Isometry3<f64>> = None;
    let mut acc = Acc::default();
    let n = seq.entries.len().min(a.max_frames.unwrap_or(usize::MAX));
    let t_start = Instant::now();
    for i in 0..n {
        let e = &seq.entries[i];
        let imgs = seq.load(i)?;
        let depth_full = if distorted {
            // TUM's Freiburg 1/2 depth is registered to the distorted colour image: undistort it as the colour is.
            rectify_depth(&imgs.depth_m, &seq.colour, &full)?
        } else {
            imgs.depth_m
        };
        if depth_full.len() != sensor.camera.pixels() {
            bail!(
                "{}: {} depth values, the depth camera has {}",
                e.depth.display(),
                depth_full.len(),
                sensor.camera.pixels()
            );
        }
        let depth = depth_into_colour(&depth_full, &sensor, &camera)?;
        let rgb = rectify_rgb(&imgs.colour, &seq.colour, &camera)?;
        let gt = e.t_world_camera.map(colour_pose);
        let base = match (&given, gt) {
            (Some(tr), _) => tr.at(e.stamp),
            (None, p) => p,
        };
        let prior = match (base, acc.frames) {
            (Some(p), 0) => {
                last_prior = Some(p);
                p
            }
            (Some(p), _) => {
                let p = noise.map_or(p, |(m, r)| perturbed(&p, &mut rng, m, r));
                let prior = match (a.prior_as, last_prior, acc.tracked.last()) {
                    // The prior's motion since the last frame, from where tracking put that frame.
                    (PriorAs::Motion, Some(before), Some((_, tracked))) => tracked * (before.inverse() * p),
                    _ => p,
                };
                last_prior = Some(p);
                prior
            }
            // Own tracking without any pose: the first frame is the world.
            (None, _) if variant == Variant::NoOdometry => Isometry3::identity(),
            (None, _) => {
                acc.skipped += 1;
                bar.inc(1);
                continue;
            }
        };
        let frame = Frame { stamp_ns: e.stamp.nanos(), rgb, depth, camera, fill_depth_holes: false };
        let rep = slam.process(&frame, &prior);
        acc.add(&rep);
        if let Some(gt) = gt
            && acc.frames > 1
            && !rep.lost
        {
            acc.err_prior.push(pose_error(&rep.t_world_camera_initial, &gt));
            acc.err_tracked.push(pose_error(&rep.t_world_camera, &gt));
        }
        bar.inc(1);
    }
    let wall_s = t_start.elapsed().as_secs_f64();
    if acc.frames == 0 {
        bail!("{}: no frame had a prior pose (--poses does not cover the images?)", seq.root.display());
    }
    let mut summary = finish_variant(&mut slam, &acc, out_dir, &heldout_dir, &camera)?;
    let traj_path = out_dir.join("trajectory.tum");
    slam::eval::traj::write_tum(&traj_path, &acc.tracked)?;
    // The ATE is a figure of the run, not a condition of it: where it cannot be computed the summary says why.
    let ate = match slam::eval::traj::evaluate(&acc.tracked, &truth) {
        Ok(m) => json!({
            "rmse_cm": m.ate.rmse * 100.0, "mean_cm": m.ate.mean * 100.0, "median_cm": m.ate.median * 100.0,
            "max_cm": m.ate.max * 100.0, "poses": m.ate.count, "path_m": m.path_length_m,
            "against": format!("{}'s poses", seq.layout.name()),
        }),
        Err(e) if truth.is_empty() => json!({ "error": format!("the data set has no poses ({e})") }),
        Err(e) => {
            tracing::warn!("ATE: {e}");
            json!({ "error": e.to_string() })
        }
    };
    let ms_track = mean(&acc.ms_track).unwrap_or(0.0);
    let ms_map = mean(&acc.ms_map).unwrap_or(0.0);
    let own = json!({
        "variant": variant.label(),
        "input": format!("{} {}", seq.layout.name(), seq.root.display()),
        "prior": match (variant, &given, noise) {
            (Variant::NoOdometry, _, _) => "none (constant velocity)".to_string(),
            (_, Some(_), _) => "poses (TUM)".to_string(),
            (_, None, Some((m, r))) => format!(
                "data set's poses moved {:.1} cm / {:.2}°{}",
                m * 100.0,
                r.to_degrees(),
                if a.prior_as == PriorAs::Motion { ", as motion" } else { "" }
            ),
            (_, None, None) => {
                format!("data set's poses{}", if a.prior_as == PriorAs::Motion { ", as motion" } else { "" })
            }
        },
        "depth_source": if sensor.t_colour_depth == Isometry3::identity() && sensor.camera == full {
            "depth camera (as registered)"
        } else {
            "depth camera (reprojected into the colour camera)"
        },
        "adaptive_weight": cfg.adaptive_weight,
        "tracking_iterations": if variant == Variant::NoOdometry { slam.opts.no_prior_iterations } else { cfg.track.iterations },
        "skipped_frames": acc.skipped,
        "ms_tracking_per_frame": ms_track,
        "ms_mapping_per_frame": ms_map,
        "table4_s_per_frame": {
            "lidar_inertial_odometry": 0.0,
            "gradient_tracking": ms_track / 1e3,
            "map_update": ms_map / 1e3,
            "total": (ms_track + ms_map) / 1e3,
        },
        "pose_error_vs_truth": (!acc.err_tracked.is_empty()).then(|| json!({
            "prior": pose_errors_json(&acc.err_prior),
            "tracked": pose_errors_json(&acc.err_tracked),
        })),
        "ate": ate,
        "trajectory": traj_path.display().to_string(),
        "wall_s": wall_s,
    });
    if let Value::Object(m) = own {
        summary.extend(m);
    }
    Ok(Value::Object(summary))
}
