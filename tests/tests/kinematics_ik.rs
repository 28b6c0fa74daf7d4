//! Leg IK: IK(FK(q)) = q to 1e-9 rad over the reachable workspace (closed form for full poses and flat feet, Newton
//! for roll/pitch targets), targets at and past the edge of reach, and arbitrary targets that must give either a
//! solution that reaches them or a typed error — never NaN.

use kinematics::{Joint, KinematicsError, RobotModel, Side, roll_pitch};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const TOL: f64 = 1e-9;
/// The knee's lower bound for the round trip: at a straight knee the foot position is quadratic in the knee angle, so
/// no IK can recover that angle to better than ~sqrt(ε); 1 mrad keeps the conditioning far inside 1e-9.
const KNEE_MIN: f64 = 1e-3;

fn model() -> RobotModel {
    RobotModel::load(&humanoid_tests::workspace_root().join("config/robot.toml")).expect("config/robot.toml loads")
}

fn limits(m: &RobotModel, side: Side) -> [(f64, f64); 5] {
    Joint::leg(side).map(|j| (m.joint(j).lower, m.joint(j).upper))
}

fn random_leg(m: &RobotModel, side: Side, rng: &mut ChaCha8Rng) -> [f64; 5] {
    let l = limits(m, side);
    let mut q = [0.0; 5];
    for k in 0..5 {
        let lo = if k == 2 { l[k].0.max(KNEE_MIN) } else { l[k].0 };
        q[k] = rng.random_range(lo..=l[k].1);
    }
    q
}

fn max_diff(a: &[f64; 5], b: &[f64; 5]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

fn within(m: &RobotModel, side: Side, q: &[f64; 5]) -> bool {
    limits(m, side).iter().zip(q).all(|((lo, hi), v)| v >= lo && v <= hi)
}

#[test]
fn closed_form_pose_ik_inverts_fk() {
    let m = model();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for side in Side::BOTH {
        let mut worst = 0.0_f64;
        for _ in 0..20_000 {
            let q = random_leg(&m, side, &mut rng);
            let t = m.leg_fk(side, &q);
            let back = m.leg_ik_pose(side, &t).unwrap_or_else(|e| panic!("{side}: {q:?}: {e}"));
            worst = worst.max(max_diff(&q, &back));
        }
        println!("{side} leg closed-form IK(FK(q)) worst joint error over 20000 configs: {worst:.2e} rad");
        assert!(worst < TOL, "{side}: {worst:e}");
    }
}

#[test]
fn flat_foot_ik_inverts_fk_on_the_eq_28_manifold() {
    let m = model();
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    for side in Side::BOTH {
        let (mut n, mut worst) = (0, 0.0_f64);
        while n < 5000 {
            let mut q = random_leg(&m, side, &mut rng);
            q[3] = -(q[1] + q[2]);
            q[4] = -q[0];
            if !within(&m, side, &q) {
                continue;
            }
            n += 1;
            let t = m.leg_fk(side, &q);
            assert!(t.rotation.angle() < 1e-7, "Eq. 28 keeps the sole flat");
            let back = m.leg_ik_flat(side, &t.translation.vector).expect("reachable");
            worst = worst.max(max_diff(&q, &back));
        }
        println!("{side} leg flat-foot IK(FK(q)) worst joint error: {worst:.2e} rad");
        assert!(worst < TOL, "{side}: {worst:e}");
    }
}

fn foot_yaw(m: &RobotModel, side: Side, q: &[f64; 5]) -> f64 {
    m.leg_fk(side, q).rotation.euler_angles().2
}

/// A tilt target (position, roll, pitch; yaw free) can have more than one solution within the limits far from the
/// walking workspace; the IK returns the one with the smallest foot yaw. So: the answer always reaches the target,
/// it is q whenever q is that solution, and over a walking workspace it is always q.
#[test]
fn tilted_ik_inverts_fk_with_free_yaw() {
    let m = model();
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    for side in Side::BOTH {
        let (mut worst, mut tried, mut other) = (0.0_f64, 0, 0);
        for _ in 0..5000 {
            let q = random_leg(&m, side, &mut rng);
            let t = m.leg_fk(side, &q);
            let (roll, pitch) = roll_pitch(&t.rotation);
            if pitch.abs() > 1.0 || roll.abs() > 1.0 {
                continue; // near a vertical sole roll and yaw blur (gimbal lock): not a tilt a foot is given
            }
            tried += 1;
            let back =
                m.leg_ik_tilted(side, &t.translation.vector, roll, pitch).unwrap_or_else(|e| panic!("{q:?}: {e}"));
            let t2 = m.leg_fk(side, &back);
            assert!((t2.translation.vector - t.translation.vector).norm() < 1e-12);
            let (r2, p2) = roll_pitch(&t2.rotation);
            assert!((r2 - roll).abs() < 1e-12 && (p2 - pitch).abs() < 1e-12);
            assert!(within(&m, side, &back));
            let (y_q, y_back) = (foot_yaw(&m, side, &q).abs(), foot_yaw(&m, side, &back).abs());
            if max_diff(&q, &back) > TOL {
                assert!(y_back < y_q - 1e-9, "{side} {q:?}: returned {back:?}, yaw {y_back} not below {y_q}");
                other += 1;
            } else {
                worst = worst.max(max_diff(&q, &back));
            }
        }
        println!(
            "{side} leg tilted IK over {tried} configs in the full joint box: {other} had a solution of smaller foot yaw; the rest IK(FK(q)) = q, worst {worst:.2e} rad"
        );
        assert!(other * 20 < tried, "ambiguity should be the exception");
    }
}

#[test]
fn tilted_ik_inverts_fk_over_the_walking_workspace() {
    let m = model();
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    for side in Side::BOTH {
        let mut worst = 0.0_f64;
        let roll_out = if side == Side::Left { 1.0 } else { -1.0 };
        let mut n = 0;
        while n < 20_000 {
            // Legs as in walking: the sole within ±0.4 rad pitch and ±0.3 rad roll of flat (Eq. 28 plus a tilt).
            let (r1, p2, k3) =
                (rng.random_range(-0.15..0.35) * roll_out, rng.random_range(-1.2..0.4), rng.random_range(0.05..2.0));
            let q = [r1, p2, k3, -(p2 + k3) + rng.random_range(-0.4..0.4), -r1 + rng.random_range(-0.3..0.3)];
            if !within(&m, side, &q) {
                continue;
            }
            n += 1;
            let t = m.leg_fk(side, &q);
            let (roll, pitch) = roll_pitch(&t.rotation);
            let back =
                m.leg_ik_tilted(side, &t.translation.vector, roll, pitch).unwrap_or_else(|e| panic!("{q:?}: {e}"));
            worst = worst.max(max_diff(&q, &back));
        }
        println!("{side} leg tilted IK(FK(q)) over the walking workspace, 20000 configs: worst {worst:.2e} rad");
        assert!(worst < TOL, "{side}: {worst:e}");
    }
}

#[test]
fn edge_of_reach_and_beyond() {
    let m = model();
    for side in Side::BOTH {
        let (_, max) = m.leg_reach(side).unwrap();
        let hip = m.t_base_hip(side).translation.vector;
        let sole_below_ankle = 0.028;
        let straight = m.leg_fk(side, &[0.0; 5]);
        assert!((straight.translation.vector - (hip - Vector3::new(0.0, 0.0, max + sole_below_ankle))).norm() < 1e-15);
        // At and just inside full extension: solved, and FK of the answer is the target.
        for eps in [0.0, 1e-12, 1e-9, 1e-6, 1e-3] {
            let p = hip - Vector3::new(0.0, 0.0, max - eps + sole_below_ankle);
            let q = m.leg_ik_flat(side, &p).unwrap_or_else(|e| panic!("{side} eps {eps}: {e}"));
            assert!(q.iter().all(|a| a.is_finite()));
            let back = m.leg_fk(side, &q).translation.vector;
            assert!((back - p).norm() < TOL, "{side} eps {eps}: FK(IK) off by {:e}", (back - p).norm());
            // A straight knee at full extension: knee angle ~ sqrt(2·eps/l).
            assert!(q[2] >= 0.0 && q[2] < 1e-6_f64.max(3.0 * (eps / 0.09).sqrt()), "knee {}", q[2]);
        }
        // An FK result at a straight knee round-trips (rounding past full extension is tolerated).
        let t = m.leg_fk(side, &[0.1, -0.3, 0.0, 0.3, -0.1]);
        let q = m.leg_ik_pose(side, &t).expect("straight knee reachable");
        assert!((m.leg_fk(side, &q).translation.vector - t.translation.vector).norm() < TOL);
        // Beyond reach: typed errors that say how far.
        for extra in [1e-6, 1e-3, 0.05, 10.0] {
            let p = hip - Vector3::new(0.0, 0.0, max + extra + sole_below_ankle);
            match m.leg_ik_flat(side, &p) {
                Err(KinematicsError::OutOfReach { distance, max: reported, .. }) => {
                    assert!((distance - (max + extra)).abs() < 1e-12, "{distance} vs {}", max + extra);
                    assert!((reported - max).abs() < 1e-15);
                }
                other => panic!("{side} +{extra}: expected OutOfReach, got {other:?}"),
            }
        }
        // Sideways beyond reach, and upward into the pelvis: errors, no NaN.
        let sideways = hip + Vector3::new(0.0, if side == Side::Left { 0.3 } else { -0.3 }, -0.1);
        assert!(m.leg_ik_flat(side, &sideways).is_err());
        let inside = hip + Vector3::new(0.0, 0.0, -0.028 - 0.001);
        assert!(
            matches!(m.leg_ik_flat(side, &inside), Err(KinematicsError::JointLimit { .. })),
            "knee would fold past 2.3 rad"
        );
        // Above the hip: the leg would have to point up.
        let above = hip + Vector3::new(0.0, 0.0, 0.05);
        assert!(m.leg_ik_flat(side, &above).is_err());
    }
}

#[test]
fn unreachable_orientations_and_bad_inputs_are_typed_errors() {
    let m = model();
    let side = Side::Left;
    let t = m.leg_fk(side, &[0.2, -0.5, 1.0, -0.4, -0.1]);
    // Add yaw the 5-DOF leg cannot produce.
    let yawed = Isometry3::from_parts(t.translation, UnitQuaternion::from_euler_angles(0.0, 0.0, 0.2) * t.rotation);
    match m.leg_ik_pose(side, &yawed) {
        Err(KinematicsError::OrientationUnreachable { residual, .. }) => assert!(residual > 0.05, "{residual}"),
        other => panic!("expected OrientationUnreachable, got {other:?}"),
    }
    let p = t.translation.vector;
    assert!(matches!(m.leg_ik_flat(side, &Vector3::new(f64::NAN, p.y, p.z)), Err(KinematicsError::NotFinite { .. })));
    assert!(matches!(m.leg_ik_tilted(side, &p, f64::INFINITY, 0.0), Err(KinematicsError::NotFinite { .. })));
    let bad = Isometry3::from_parts(Translation3::new(0.0, 0.04, f64::NAN), UnitQuaternion::identity());
    assert!(matches!(m.leg_ik_pose(side, &bad), Err(KinematicsError::NotFinite { .. })));
    // An ankle roll beyond its limit: the pose is reachable geometrically, but not within limits.
    let t = m.leg_fk(side, &[0.0, -0.5, 1.0, -0.5, 0.0]);
    let rolled = Isometry3::from_parts(t.translation, UnitQuaternion::from_euler_angles(0.9, 0.0, 0.0));
    assert!(matches!(m.leg_ik_pose(side, &rolled), Err(KinematicsError::JointLimit { joint: "l_ankle_roll", .. })));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 4000, ..ProptestConfig::default() })]

    /// Any target: a solution that reaches it within the limits, or a typed error. Never NaN, never a wrong answer.
    #[test]
    fn any_target_gives_a_true_solution_or_an_error(
        x in -0.3..0.3f64, y in -0.3..0.3f64, z in -0.4..0.1f64,
        roll in -1.0..1.0f64, pitch in -1.0..1.0f64, left in any::<bool>(), flat in any::<bool>(),
    ) {
        let m = model_cached();
        let side = if left { Side::Left } else { Side::Right };
        let p = Vector3::new(x, y, z);
        let r = if flat { m.leg_ik_flat(side, &p) } else { m.leg_ik_tilted(side, &p, roll, pitch) };
        if let Ok(q) = r {
            prop_assert!(q.iter().all(|a| a.is_finite()));
            prop_assert!(within(m, side, &q));
            let t = m.leg_fk(side, &q);
            prop_assert!((t.translation.vector - p).norm() < TOL);
            if !flat {
                let (r2, p2) = roll_pitch(&t.rotation);
                prop_assert!((r2 - roll).abs() < TOL && (p2 - pitch).abs() < TOL);
            }
        }
    }
}

fn model_cached() -> &'static RobotModel {
    static M: std::sync::OnceLock<RobotModel> = std::sync::OnceLock::new();
    M.get_or_init(model)
}
