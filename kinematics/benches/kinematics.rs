//! `cargo bench -p kinematics`: leg IK, whole-body FK, COM. Goals on a desktop core: leg IK ≤ 1 µs, whole-body FK
//! ≤ 2 µs, so that a Raspberry Pi 4B (4–6× slower a core) spends well under 1 % of a 10 ms tick on kinematics.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use kinematics::{Joint, JointVector, RobotModel, Side, default_model};
use nalgebra::Vector3;

fn walking_q(m: &RobotModel) -> JointVector {
    let mut q = JointVector::ZERO;
    q.set_leg(Side::Left, [0.05, -0.45, 0.9, -0.45, -0.05]);
    q.set_leg(Side::Right, [0.05, -0.3, 0.7, -0.4, -0.05]);
    q[Joint::LShoulderPitch] = 0.3;
    q[Joint::RShoulderPitch] = -0.3;
    q[Joint::HeadPan] = 0.2;
    q[Joint::HeadTilt] = 0.3;
    m.check_limits(&q).expect("a valid pose");
    q
}

fn bench(c: &mut Criterion) {
    let m = default_model().expect("shipped model");
    let q = walking_q(&m);
    let foot = m.t_base_foot(Side::Left, &q);
    let target = foot.translation.vector + Vector3::new(0.01, 0.005, 0.01);

    c.bench_function("leg_ik_flat (closed form, Eq. 28)", |b| b.iter(|| m.leg_ik_flat(Side::Left, black_box(&target))));
    c.bench_function("leg_ik_pose (closed form, full pose)", |b| {
        b.iter(|| m.leg_ik_pose(Side::Left, black_box(&foot)))
    });
    c.bench_function("leg_ik_tilted (roll 0.1, pitch -0.05)", |b| {
        b.iter(|| m.leg_ik_tilted(Side::Left, black_box(&target), black_box(0.1), black_box(-0.05)))
    });
    let leg = q.leg(Side::Left);
    c.bench_function("leg_fk", |b| b.iter(|| m.leg_fk(Side::Left, black_box(&leg))));

    let mut poses = m.new_poses();
    c.bench_function("whole-body fk_into (20 bodies)", |b| b.iter(|| m.fk_into(black_box(&q), &mut poses)));
    m.fk_into(&q, &mut poses);
    c.bench_function("com_from_poses", |b| b.iter(|| m.com_from_poses(black_box(&poses))));
    c.bench_function("fk + com", |b| {
        b.iter(|| {
            m.fk_into(black_box(&q), &mut poses);
            m.com_from_poses(&poses)
        })
    });
    c.bench_function("fk + com + com Jacobian", |b| {
        b.iter(|| {
            m.fk_into(black_box(&q), &mut poses);
            m.com_jacobian_from_poses(&mut poses)
        })
    });
    c.bench_function("t_camera_lidar", |b| b.iter(|| m.t_camera_lidar(black_box(0.2), black_box(0.3))));
    c.bench_function("camera_lidar_jacobian", |b| b.iter(|| m.camera_lidar_jacobian(black_box(0.2), black_box(0.3))));
}

criterion_group!(benches, bench);
criterion_main!(benches);
