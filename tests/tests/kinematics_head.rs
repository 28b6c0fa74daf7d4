//! The head chain and the extrinsic that follows it: `T_camera_lidar(q) = T_head_camera⁻¹ · T_base_head(q)⁻¹ ·
//! T_base_lidar`, its Jacobian w.r.t. (pan, tilt) against finite differences, and the joint-noise propagation it is
//! for, against Monte Carlo. Also the COM Jacobian against finite differences on the shipped model file.

use kinematics::{Joint, JointVector, RobotModel};
use nalgebra::{Matrix2, Matrix6, Vector6};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn model() -> RobotModel {
    RobotModel::load(&humanoid_tests::workspace_root().join("config/robot.toml")).expect("config/robot.toml loads")
}

fn head_range(m: &RobotModel, rng: &mut ChaCha8Rng) -> (f64, f64) {
    let (p, t) = (m.joint(Joint::HeadPan), m.joint(Joint::HeadTilt));
    (rng.random_range(p.lower..=p.upper), rng.random_range(t.lower..=t.upper))
}

#[test]
fn extrinsic_follows_the_head_as_whole_body_fk_says() {
    let m = model();
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let (cam, lidar) = (m.frame_id("camera").unwrap(), m.frame_id("lidar").unwrap());
    for _ in 0..500 {
        let (pan, tilt) = head_range(&m, &mut rng);
        let mut q = JointVector::ZERO;
        // Other joints must not matter: the LiDAR is on the chest, the camera on the head.
        for j in m.joints() {
            q[j.joint] = rng.random_range(j.lower..=j.upper);
        }
        q[Joint::HeadPan] = pan;
        q[Joint::HeadTilt] = tilt;
        let poses = m.fk(&q);
        let want = m.relative_pose(&poses, cam, lidar);
        let got = m.t_camera_lidar(pan, tilt);
        let formula = m.t_head_camera().inverse() * m.t_base_head(pan, tilt).inverse() * m.t_base_lidar();
        for t in [got, formula] {
            assert!((t.translation.vector - want.translation.vector).norm() < 1e-14);
            assert!(
                (t.rotation.to_rotation_matrix().matrix() - want.rotation.to_rotation_matrix().matrix()).norm() < 1e-14
            );
        }
    }
}

#[test]
fn extrinsic_jacobian_matches_finite_differences() {
    let m = model();
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let h = 1e-6;
    let mut worst = 0.0_f64;
    for _ in 0..500 {
        let (pan, tilt) = head_range(&m, &mut rng);
        let (_, jac) = m.camera_lidar_jacobian(pan, tilt);
        for (k, d) in [(0, (h, 0.0)), (1, (0.0, h))] {
            let tp = m.t_camera_lidar(pan + d.0, tilt + d.1);
            let tm = m.t_camera_lidar(pan - d.0, tilt - d.1);
            let dr = (tm.rotation.inverse() * tp.rotation).scaled_axis() / (2.0 * h);
            let dt = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
            worst = worst.max((dr - jac.d_rotation.column(k)).norm()).max((dt - jac.d_translation.column(k)).norm());
        }
    }
    println!("extrinsic Jacobian vs central differences (h = 1e-6): worst {worst:.2e}");
    assert!(worst < 1e-9, "{worst:e}");
}

/// What the Jacobian is for: joint-reading noise (σ = 2 mrad, about two servo steps) becomes extrinsic noise
/// `J Σ Jᵀ`. Check it against the spread of the exact extrinsic under sampled noise.
#[test]
fn joint_noise_propagates_as_j_sigma_jt() {
    let m = model();
    let (pan, tilt) = (0.4, 0.3);
    let (t0, jac) = m.camera_lidar_jacobian(pan, tilt);
    let sigma = 2e-3;
    let predicted = jac.covariance(&(Matrix2::identity() * sigma * sigma));
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let n = 20_000;
    let mut cov = Matrix6::zeros();
    for _ in 0..n {
        // Box–Muller: two standard normals.
        let (u1, u2): (f64, f64) = (rng.random_range(f64::EPSILON..1.0), rng.random_range(0.0..1.0));
        let r = (-2.0 * u1.ln()).sqrt();
        let (n1, n2) = (r * (std::f64::consts::TAU * u2).cos(), r * (std::f64::consts::TAU * u2).sin());
        let t = m.t_camera_lidar(pan + sigma * n1, tilt + sigma * n2);
        let dr = (t0.rotation.inverse() * t.rotation).scaled_axis();
        let dt = t.translation.vector - t0.translation.vector;
        let e = Vector6::new(dr.x, dr.y, dr.z, dt.x, dt.y, dt.z);
        cov += e * e.transpose();
    }
    cov /= n as f64;
    let rel = (cov - predicted).norm() / predicted.norm();
    println!("Monte Carlo extrinsic covariance vs J Σ Jᵀ: relative difference {rel:.3}");
    assert!(rel < 0.05, "relative difference {rel}");
    // The translation spread is millimetre-scale: a head joint error moves the camera on a lever of ~0.1 m.
    let sd_t = (predicted[(3, 3)] + predicted[(4, 4)] + predicted[(5, 5)]).sqrt();
    assert!((1e-5..1e-3).contains(&sd_t), "{sd_t}");
}

#[test]
fn com_jacobian_matches_finite_differences() {
    let m = model();
    let mut rng = ChaCha8Rng::seed_from_u64(24);
    let h = 1e-6;
    let mut worst = 0.0_f64;
    let mut poses = m.new_poses();
    for _ in 0..200 {
        let mut q = JointVector::ZERO;
        for j in m.joints() {
            q[j.joint] = rng.random_range(j.lower..=j.upper);
        }
        m.fk_into(&q, &mut poses);
        let (_, jac) = m.com_jacobian_from_poses(&mut poses);
        for j in Joint::ALL {
            let (mut a, mut b) = (q, q);
            a[j] += h;
            b[j] -= h;
            let fd = (m.com(&a) - m.com(&b)) / (2.0 * h);
            worst = worst.max((fd - jac.column(j.index())).norm());
        }
    }
    println!("COM Jacobian vs central differences (h = 1e-6): worst {worst:.2e} m/rad");
    assert!(worst < 1e-9, "{worst:e}");
}
