//! The gait generator against the robot model (issue 5): ZMP tracking, multibody ZMP margin, joint and servo limits,
//! IK/FK agreement along the walk, and parameters refused before any motion. Run with `--nocapture` for the figures.

use gait::{GaitConfig, GaitError, GaitGenerator, GaitKind, GaitTick, Support};
use kinematics::{Joint, RobotModel, Side, default_model};

fn model() -> RobotModel {
    default_model().expect("shipped model")
}

fn walk(cfg: &GaitConfig) -> (GaitGenerator, Vec<GaitTick>) {
    let m = model();
    let g = GaitGenerator::new(&m, cfg).expect("valid gait");
    let mut run = g.clone();
    let mut ticks = Vec::new();
    while let Some(t) = run.next_tick().expect("tick") {
        ticks.push(t);
    }
    (g, ticks)
}

#[test]
fn preview_control_tracks_the_zmp_reference_in_single_support() {
    let (g, ticks) = walk(&GaitConfig::default());
    let ss: Vec<&GaitTick> = ticks.iter().filter(|t| t.support != Support::Double).collect();
    assert!(ss.len() > 100, "{} single-support ticks", ss.len());
    let rms = (ss.iter().map(|t| (t.zmp_cart - t.zmp_ref).norm_squared()).sum::<f64>() / ss.len() as f64).sqrt();
    println!(
        "cart-table ZMP RMS in single support: {:.3} mm (z_c {:.4} m, {} preview ticks, DARE {} iterations)",
        rms * 1e3,
        g.com_height(),
        g.gains().horizon_ticks(),
        g.gains().iterations
    );
    assert!(rms <= 0.005, "RMS {rms} m");
}

#[test]
fn multibody_zmp_stays_inside_the_support_polygon_with_a_centimetre_margin() {
    let (g, ticks) = walk(&GaitConfig::default());
    let min = ticks.iter().map(|t| t.zmp_margin).fold(f64::INFINITY, f64::min);
    let worst = ticks.iter().min_by(|a, b| a.zmp_margin.total_cmp(&b.zmp_margin)).expect("ticks");
    let rms = (ticks.iter().map(|t| (t.zmp - t.zmp_ref).norm_squared()).sum::<f64>() / ticks.len() as f64).sqrt();
    println!(
        "multibody ZMP: min margin {:.2} mm at t = {:.2} s ({:?}), RMS vs reference {:.2} mm; check {:?}",
        min * 1e3,
        worst.t,
        worst.support,
        rms * 1e3,
        g.check()
    );
    assert!(min >= 0.01, "min margin {min} m");
}

#[test]
fn targets_stay_inside_joint_and_servo_speed_limits() {
    let m = model();
    for kind in [GaitKind::Preview, GaitKind::Baseline] {
        let mut cfg = GaitConfig::default();
        cfg.walk.gait = kind;
        let (g, ticks) = walk(&cfg);
        let mut prev = g.initial_posture();
        let mut peak = 0.0f64;
        for t in &ticks {
            m.check_limits(&t.q).expect("inside joint limits");
            for j in Joint::ALL {
                peak = peak.max((t.q[j] - prev[j]).abs() / g.dt());
            }
            prev = t.q;
        }
        let ratio = peak / cfg.limits.max_joint_speed;
        println!("{kind:?}: peak joint speed {peak:.3} rad/s, ratio {ratio:.3}");
        assert!(ratio <= 1.0);
    }
}

#[test]
fn ik_and_fk_agree_along_the_walk() {
    let m = model();
    let (_, ticks) = walk(&GaitConfig::default());
    let mut worst = 0.0f64;
    for t in &ticks {
        for (i, side) in [Side::Left, Side::Right].into_iter().enumerate() {
            let foot = m.t_base_foot(side, &t.q);
            let world = foot.translation.vector + t.pelvis;
            worst = worst.max((world - t.feet[i]).norm());
            // The soles stay flat: the 5-DOF leg holds them parallel to the upright pelvis (Eq. 28).
            assert!(foot.rotation.angle() < 1e-6, "t {}: sole tilt {}", t.t, foot.rotation.angle());
        }
        let com = m.com(&t.q) + t.pelvis;
        assert!((com - t.com).norm() < 1e-9);
        assert!((com.xy() - t.com_ref).norm() < 5e-4, "t {}: COM {} mm off", t.t, (com.xy() - t.com_ref).norm() * 1e3);
    }
    println!("worst foot IK/FK disagreement: {:.3e} m", worst);
    assert!(worst < 1e-6);
}

#[test]
fn baseline_gait_runs_and_its_zmp_is_worse_than_preview_control() {
    let mut cfg = GaitConfig::default();
    let (p, _) = walk(&cfg);
    cfg.walk.gait = GaitKind::Baseline;
    let (b, _) = walk(&cfg);
    let (p, b) = (p.check().copied().expect("check"), b.check().copied().expect("check"));
    println!(
        "multibody ZMP RMS vs reference: preview {:.2} mm, baseline {:.2} mm; min margin: preview {:.2} mm, baseline {:.2} mm",
        p.zmp_rms * 1e3,
        b.zmp_rms * 1e3,
        p.min_zmp_margin * 1e3,
        b.min_zmp_margin * 1e3
    );
    assert!(p.min_zmp_margin > b.min_zmp_margin);
}

#[test]
fn invalid_parameters_are_refused_with_a_clear_error() {
    let m = model();
    let mut c = GaitConfig::default();
    c.walk.step_length = 0.19;
    assert!(matches!(GaitGenerator::new(&m, &c), Err(GaitError::StepTooLong { .. })), "long step");

    let mut c = GaitConfig::default();
    c.walk.period = 0.12;
    let e = GaitGenerator::new(&m, &c).expect_err("too fast");
    assert!(matches!(e, GaitError::TooFastForServos { .. }), "{e}");
    assert!(e.to_string().contains("walk.period"), "{e}");

    let mut c = GaitConfig::default();
    c.preview.zmp_offset_y = 0.04;
    let e = GaitGenerator::new(&m, &c).expect_err("ZMP off the feet");
    assert!(matches!(e, GaitError::ZmpOutsideFeet { .. }), "{e}");

    let mut c = GaitConfig::default();
    c.walk.double_support_ratio = f64::NAN;
    let e = GaitGenerator::new(&m, &c).expect_err("NaN");
    assert!(e.to_string().contains("walk.double_support_ratio"), "{e}");

    let mut c = GaitConfig::default();
    c.body.pelvis_height = 0.30;
    let e = GaitGenerator::new(&m, &c).expect_err("too tall");
    assert!(e.to_string().contains("body.pelvis_height"), "{e}");
}

#[test]
fn both_swing_profiles_and_backward_walking_plan() {
    let m = model();
    for (profile, len) in [(gait::SwingProfile::Sinusoid, 0.03), (gait::SwingProfile::Quintic, -0.02)] {
        let mut c = GaitConfig::default();
        c.walk.swing_profile = profile;
        c.walk.step_length = len;
        let g = GaitGenerator::new(&m, &c).expect("valid");
        let f = g.plan().final_feet();
        assert!((f[0].x - (c.walk.steps as f64 - 1.0) * len).abs() < 1e-9);
    }
}
