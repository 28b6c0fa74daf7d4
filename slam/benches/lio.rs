//! Per-frame time of the LiDAR-inertial odometry on 10 Hz Mid-70-like frames (10 000 points a frame, a rosette
//! pattern over a 70° cone) in a furnished box room while walking with sway, single thread. The data are
//! synthesised here (slam must not depend on the simulator): analytic motion, its IMU readings, rays cast into
//! axis-aligned boxes with 2 cm range noise.

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use msgs::{ImuSample, LidarFrame, LidarPoint, Stamp};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use slam::lio::{Extrinsics, Lio, LioConfig};

const START: i64 = 1_700_000_000_000_000_000;

fn pose(t: f64) -> Isometry3<f64> {
    let w = std::f64::consts::TAU * 2.0 * t;
    // Still until 1.5 s, then a smooth start (smoothstep over 1 s: no velocity or acceleration jumps, which an
    // IMU sampled from this pose would turn into impulses) to 0.12 m/s with the sway growing alike.
    let u = (t - 1.5).clamp(0.0, 1.0);
    let g = u * u * (3.0 - 2.0 * u);
    let x = 0.12 * (u.powi(3) - 0.5 * u.powi(4)) + 0.12 * (t - 2.5).max(0.0);
    Isometry3::from_parts(
        Translation3::new(-2.0 + x, -0.5 + 0.012 * g * w.sin(), 0.3 + 0.004 * g * (2.0 * w).cos()),
        UnitQuaternion::from_euler_angles(0.035 * g * w.sin(), 0.05 + 0.015 * g * (2.0 * w).sin(), 0.02 * g * w.sin()),
    )
}

/// Axis-aligned boxes: the room (seen from inside) and furniture (seen from outside).
fn cast(o: &Vector3<f64>, d: &Vector3<f64>) -> Option<f64> {
    let room = (Vector3::new(-3.0, -2.5, 0.0), Vector3::new(3.0, 2.5, 2.6));
    let furniture = [
        (Vector3::new(0.0, -0.4, 0.0), Vector3::new(0.8, 0.4, 0.45)),
        (Vector3::new(2.4, -2.5, 0.0), Vector3::new(3.0, -1.0, 1.8)),
        (Vector3::new(-1.0, 1.6, 0.0), Vector3::new(1.2, 2.5, 0.8)),
        (Vector3::new(1.5, 0.5, 0.0), Vector3::new(1.8, 0.8, 1.2)),
    ];
    let slab = |lo: &Vector3<f64>, hi: &Vector3<f64>| {
        let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
        for k in 0..3 {
            let (a, b) = ((lo[k] - o[k]) / d[k], (hi[k] - o[k]) / d[k]);
            t0 = t0.max(a.min(b));
            t1 = t1.min(a.max(b));
        }
        (t0, t1)
    };
    let mut best = slab(&room.0, &room.1).1;
    for (lo, hi) in &furniture {
        let (t0, t1) = slab(lo, hi);
        if t0 <= t1 && t0 > 0.0 && t0 < best {
            best = t0;
        }
    }
    (best.is_finite() && best > 0.0).then_some(best)
}

fn t_base_lidar() -> Isometry3<f64> {
    Isometry3::translation(0.06, 0.0, 0.2)
}

fn t_base_imu() -> Isometry3<f64> {
    Isometry3::translation(0.01, 0.0, 0.02)
}

fn frame(k: usize, rng: &mut rand_chacha::ChaCha8Rng) -> LidarFrame {
    let noise = Normal::new(0.0, 0.02).expect("σ");
    let t0 = k as f64 * 0.1;
    let mut points = Vec::with_capacity(10_000);
    for i in 0..10_000u32 {
        let t = t0 + f64::from(i) * 1e-5;
        // Two Risley prisms, first order: the sum of two counter-rotating deflections (rosette).
        let (a1, a2) = (std::f64::consts::TAU * 121.6 * t, -std::f64::consts::TAU * 77.7 * t);
        let (dy, dz) = (0.31 * (a1.cos() + a2.cos()), 0.31 * (a1.sin() + a2.sin()));
        let d_l = Vector3::new(1.0, dy, dz).normalize();
        let tw = pose(t) * t_base_lidar();
        let o = tw.translation.vector;
        let d = tw.rotation * d_l;
        if let Some(r) = cast(&o, &d) {
            let r = r + noise.sample(rng);
            let p = d_l * r;
            points.push(LidarPoint {
                x: p.x as f32,
                y: p.y as f32,
                z: p.z as f32,
                intensity: 50.0,
                tag: 0,
                line: 0,
                offset_ns: i * 10_000,
            });
        }
    }
    LidarFrame { stamp: Stamp(START + (t0 * 1e9).round() as i64), frame_id: "lidar".into(), points }
}

fn imu(t: f64) -> ImuSample {
    let h = 1e-4;
    let p = |s: f64| pose(s) * t_base_imu();
    let (a, m, b) = (p(t - h), p(t), p(t + h));
    let acc = (a.translation.vector - 2.0 * m.translation.vector + b.translation.vector) / (h * h);
    let w_world = (b.rotation * a.rotation.inverse()).scaled_axis() / (2.0 * h);
    let r_inv = m.rotation.inverse();
    ImuSample {
        stamp: Stamp(START + (t * 1e9).round() as i64),
        frame_id: "imu".into(),
        angular_velocity: r_inv * w_world,
        linear_acceleration: r_inv * (acc + Vector3::new(0.0, 0.0, 9.80665)),
        orientation: None,
        gyro_variance: 0.0,
        accel_variance: 0.0,
    }
}

fn feed_imu(lio: &mut Lio, k: usize) {
    // The samples of frame k's period, [k/10, (k+1)/10).
    for i in (k * 40)..((k + 1) * 40) {
        lio.push_imu(&imu(i as f64 / 400.0));
    }
}

fn bench(c: &mut Criterion) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let frames: Vec<LidarFrame> = (0..41).map(|k| frame(k, &mut rng)).collect();
    let ext = Extrinsics { t_base_imu: t_base_imu(), t_base_lidar: t_base_lidar() };
    let mut lio = Lio::new(LioConfig::default(), ext).expect("lio");
    for (k, f) in frames.iter().enumerate().take(40) {
        feed_imu(&mut lio, k);
        let _ = lio.push_lidar(f);
    }
    let n = frames[40].points.len();
    // The stage split of one run of the benchmarked frame (for the report; not part of the timing).
    for _ in 0..3 {
        let mut l = lio.clone();
        feed_imu(&mut l, 40);
        if let Ok(Some(o)) = l.push_lidar(&frames[40]) {
            let d = &o.diagnostics;
            eprintln!(
                "stages: total {:.3} ms = deskew+downsample {:.3} + update {:.3} (associate {:.3}, {} iterations) \
                 + map {:.3}; {} points, {} downsampled, {} matched, {} used",
                o.ms_total,
                d.ms_deskew,
                d.ms_update,
                d.ms_associate,
                d.iterations,
                d.ms_map,
                d.points_valid,
                d.points_downsampled,
                d.points_matched,
                o.points_used
            );
        }
    }
    c.bench_function(&format!("lio_frame_{n}_points"), |b| {
        // By reference: the cloned filter (its whole map) is dropped outside the timing, as it is not per frame.
        // One clone per iteration, made just before: the live filter touches its local map every frame, whereas
        // a batch of clones made ahead would leave each map cold in the cache.
        b.iter_batched_ref(
            || {
                let mut l = lio.clone();
                feed_imu(&mut l, 40);
                l
            },
            |l| l.push_lidar(&frames[40]).map(|o| o.map(|o| o.points_used)),
            BatchSize::PerIteration,
        )
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
