//! Issue 5, curves and head: unequal step lengths give feet that advance by the asked amounts and stay parallel to
//! the body (no hip yaw; turning in place is refused), and the head is held or swept within its joint and servo limits.

use gait::{GaitConfig, GaitError, GaitGenerator, GaitTick};
use kinematics::{Joint, RobotModel, Side, default_model};

fn model() -> RobotModel {
    default_model().expect("shipped model")
}

fn walk(m: &RobotModel, cfg: &GaitConfig) -> (GaitGenerator, Vec<GaitTick>) {
    let g = GaitGenerator::new(m, cfg).expect("valid gait");
    let mut run = g.clone();
    let mut ticks = Vec::new();
    while let Some(t) = run.next_tick().expect("tick") {
        ticks.push(t);
    }
    (g, ticks)
}

/// Every tick inside the joint limits and under the servo speed limit, the multibody ZMP ≥ 1 cm inside the feet.
fn assert_within_limits(m: &RobotModel, g: &GaitGenerator, ticks: &[GaitTick]) {
    let c = g.check().expect("dry run");
    assert!(c.min_zmp_margin >= 0.01, "multibody ZMP margin {:.2} mm", c.min_zmp_margin * 1e3);
    assert!(c.max_joint_speed_ratio <= 1.0, "{c:?}");
    assert!(c.min_zmp_ref_margin >= 0.0, "{c:?}");
    let limit = g.config().limits.max_joint_speed;
    let mut prev = g.initial_posture();
    for t in ticks {
        m.check_limits(&t.q).unwrap_or_else(|e| panic!("t {}: {e}", t.t));
        for j in Joint::ALL {
            assert!((t.q[j] - prev[j]).abs() / g.dt() <= limit + 1e-9, "{} too fast at t {}", j.name(), t.t);
        }
        prev = t.q;
    }
}

#[test]
fn unequal_step_lengths_advance_each_foot_by_its_own_length_with_the_feet_parallel() {
    let m = model();
    let mut c = GaitConfig::default();
    c.walk.step_length_left = Some(0.035);
    c.walk.step_length_right = Some(0.025);
    let (g, ticks) = walk(&m, &c);
    let lengths = [0.035, 0.025];
    let plan = g.plan();
    let n = plan.steps.len();
    for (k, s) in plan.steps.iter().enumerate() {
        let si = if s.swing == Side::Left { 0 } else { 1 };
        let advance = s.to.x - s.from.x;
        assert!((s.to.y - s.from.y).abs() < 1e-12, "step {k} moves sideways");
        if k + 1 < n {
            let asked = if k == 0 { lengths[si] } else { 2.0 * lengths[si] };
            assert!((advance - asked).abs() < 1e-12, "step {k}: {advance} m, asked {asked} m");
        }
    }
    // Per step the left foot moved further than the right: the asymmetry that curves the robot to the right.
    let before_close = {
        let mut f = plan.start_feet;
        for s in &plan.steps[..n - 1] {
            f[if s.swing == Side::Left { 0 } else { 1 }] = s.to;
        }
        f
    };
    let (left_swings, right_swings) = (((n - 1) / 2) as f64, n.div_ceil(2) as f64);
    assert!((before_close[0].x - 0.035 * 2.0 * left_swings).abs() < 1e-12, "{before_close:?}");
    assert!((before_close[1].x - 0.025 * (2.0 * right_swings - 1.0)).abs() < 1e-12, "{before_close:?}");
    // No hip yaw: the soles keep the body's heading along the whole walk (the plan is straight-footed).
    for t in &ticks {
        for side in Side::BOTH {
            let r = m.t_base_foot(side, &t.q).rotation;
            assert!(r.angle() < 1e-6, "t {}: {side:?} sole turned by {} rad", t.t, r.angle());
        }
    }
    assert_within_limits(&m, &g, &ticks);
    let cc = g.check().unwrap();
    println!(
        "left 35 mm / right 25 mm: min ZMP margin {:.1} mm, ZMP RMS {:.2} mm, peak speed {:.2} of the limit",
        cc.min_zmp_margin * 1e3,
        cc.zmp_rms * 1e3,
        cc.max_joint_speed_ratio
    );
}

#[test]
fn turning_in_place_and_unreachable_curves_are_refused() {
    let m = model();
    for (left, right, key) in [
        (0.03, -0.03, "walk.step_length_right"),
        (-0.02, 0.02, "walk.step_length_right"),
        (0.03, 0.0, "walk.step_length_right"),
        (0.0, 0.03, "walk.step_length_left"),
        (0.25, 0.03, "walk.step_length_left"),
    ] {
        let mut c = GaitConfig::default();
        c.walk.step_length_left = Some(left);
        c.walk.step_length_right = Some(right);
        let e = GaitGenerator::new(&m, &c).expect_err("refused");
        assert!(matches!(e, GaitError::Invalid { .. }), "{e}");
        assert!(e.to_string().contains(key), "({left}, {right}): {e}");
    }
    // Both at 0 is stepping on the spot, not a turn.
    let mut c = GaitConfig::default();
    c.walk.step_length = 0.0;
    GaitGenerator::new(&m, &c).expect("stepping on the spot");
    // The feet drift apart a centimetre per stride: a long walk would outgrow the legs, and is refused up front.
    let mut c = GaitConfig::default();
    c.walk.steps = 40;
    c.walk.step_length_left = Some(0.035);
    c.walk.step_length_right = Some(0.025);
    let e = GaitGenerator::new(&m, &c).expect_err("feet too far apart");
    assert!(e.to_string().contains("walk.step_length_left") && e.to_string().contains("apart"), "{e}");
    // The same keys from the TOML file.
    let toml: String = gait::DEFAULT_GAIT_TOML
        .lines()
        .map(|l| if l.starts_with("step_length = ") { "step_length = 0.03\nstep_length_right = -0.03\n" } else { l })
        .flat_map(|l| [l, "\n"])
        .collect();
    assert!(toml.contains("step_length_right = -0.03"), "the default file has a `step_length = ` line");
    let e = GaitConfig::from_toml_str(&toml).expect_err("turn in place");
    assert!(e.to_string().contains("walk.step_length_right"), "{e}");
}

#[test]
fn the_head_is_held_by_default_and_sweeps_on_command() {
    let m = model();
    let held = GaitConfig::default();
    let (_, ticks) = walk(&m, &held);
    for t in &ticks {
        assert_eq!(t.q[Joint::HeadPan], held.body.head_pan);
        assert_eq!(t.q[Joint::HeadTilt], held.body.head_tilt);
    }

    let mut c = GaitConfig::default();
    c.body.head_pan = 0.1;
    c.body.head_pan_amplitude = 0.5;
    c.body.head_pan_period = 2.0;
    let (g, ticks) = walk(&m, &c);
    let pan: Vec<f64> = ticks.iter().map(|t| t.q[Joint::HeadPan]).collect();
    let (lo, hi) = pan.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &p| (a.min(p), b.max(p)));
    assert!(hi > 0.1 + 0.3 && lo < 0.1 - 0.3, "sweeps: {lo}..{hi}");
    assert!(hi <= 0.6 + 1e-12 && lo >= -0.4 - 1e-12, "within the amplitude: {lo}..{hi}");
    assert!((pan[0] - 0.1).abs() < 1e-9 && (pan[pan.len() - 1] - 0.1).abs() < 1e-3, "starts and ends held");
    assert!(ticks.iter().all(|t| t.q[Joint::HeadTilt] == c.body.head_tilt));
    assert_within_limits(&m, &g, &ticks);

    // Past the head_pan joint limit (±1.5 rad), and too fast for the servo: refused before any motion.
    let mut c = GaitConfig::default();
    c.body.head_pan = 0.8;
    c.body.head_pan_amplitude = 1.0;
    let e = GaitGenerator::new(&m, &c).expect_err("past the limit");
    assert!(e.to_string().contains("body.head_pan_amplitude") && e.to_string().contains("head_pan"), "{e}");
    let mut c = GaitConfig::default();
    c.body.head_pan_amplitude = 1.0;
    c.body.head_pan_period = 0.5;
    let e = GaitGenerator::new(&m, &c).expect_err("too fast");
    assert!(e.to_string().contains("body.head_pan_period") && e.to_string().contains("max_joint_speed"), "{e}");
    let mut c = GaitConfig::default();
    c.body.head_pan_period = 0.0;
    let e = GaitGenerator::new(&m, &c).expect_err("zero period");
    assert!(e.to_string().contains("body.head_pan_period"), "{e}");
}
