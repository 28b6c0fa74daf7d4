//! Per-frame cost of the Gaussian map: tracking (10 iterations) and the map update (densify, the configured
//! iterations over the frame and its keyframes, prune), at 320×240 and 640×480. The frames are synthesised here
//! (slam must not depend on the simulator): a camera 3 m in front of a textured wall over a textured floor, moving
//! 1.5 cm a frame; `D_real` is the exact depth with 60 % of the pixels dropped (LiDAR-like density). The map is
//! built from six frames first, then one more frame is tracked and mapped per sample. The default configuration
//! seeds by resolution (`map.densify_stride = 0`: a Gaussian per pixel at 320×240, per 2×2 pixels at 640×480).
//! Run on 2 cores as CI has:
//! `RAYON_NUM_THREADS=2 cargo bench -p slam --bench gs`; `GS_BENCH_SIZES=320` (or `640`) runs one size only.

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use slam::gs::{Frame, GsConfig, Mapper, PinholeCamera, Renderer, track};

fn texture(p: &Point3<f64>) -> [f32; 3] {
    let a = ((p.x * 6.0).floor() + (p.y * 6.0).floor() + (p.z * 6.0).floor()) as i64;
    let s = (p.x * 17.0).sin() * (p.y * 13.0).cos() * (p.z * 11.0).sin();
    let base = if a.rem_euclid(2) == 0 { [0.75, 0.6, 0.4] } else { [0.3, 0.35, 0.5] };
    [base[0] + 0.1 * s as f32, base[1] + 0.1 * s as f32, base[2] - 0.1 * s as f32]
}

/// The view from `t_world_camera`: a wall at x = 3 (world, z up) and the floor at z = −0.8.
fn synth(cam: &PinholeCamera, t_world_camera: &Isometry3<f64>, seed: u64) -> Frame {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n = cam.pixels();
    let (mut rgb, mut depth) = (vec![0f32; 3 * n], vec![f32::NAN; n]);
    let o = t_world_camera.translation.vector;
    for v in 0..cam.height {
        for u in 0..cam.width {
            let rc = Vector3::new(
                (u as f64 - cam.cx as f64) / cam.fx as f64,
                (v as f64 - cam.cy as f64) / cam.fy as f64,
                1.0,
            );
            let d = t_world_camera.rotation * rc;
            let mut t = (3.0 - o.x) / d.x;
            if d.z < 0.0 {
                t = t.min((-0.8 - o.z) / d.z);
            }
            let p = Point3::from(o + d * t);
            let i = v * cam.width + u;
            rgb[3 * i..3 * i + 3].copy_from_slice(&texture(&p));
            if rng.random::<f64>() < 0.4 {
                depth[i] = t as f32; // rc.z = 1: t is the depth along the optical axis
            }
        }
    }
    Frame { stamp_ns: seed as i64, rgb, depth, camera: *cam, fill_depth_holes: true }
}

/// Camera looking along world +x (optical z = world x, optical x = −world y, optical y = −world z).
fn pose(k: usize) -> Isometry3<f64> {
    let r = UnitQuaternion::from_matrix(&nalgebra::Matrix3::new(0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0));
    Isometry3::from_parts(Translation3::new(0.015 * k as f64, 0.01 * k as f64, 0.0), r)
}

fn bench(c: &mut Criterion) {
    let cfg = GsConfig::default();
    let sizes = std::env::var("GS_BENCH_SIZES").unwrap_or_else(|_| "320,640".into());
    for (w, h) in [(320usize, 240usize), (640, 480)] {
        if !sizes.split(',').any(|s| s.trim() == w.to_string()) {
            continue;
        }
        let s = w as f32 / 640.0;
        let cam = PinholeCamera { width: w, height: h, fx: 615.4 * s, fy: 615.7 * s, cx: 320.7 * s, cy: 243.3 * s };
        let mut mapper = Mapper::new(Renderer::new(cam));
        for k in 0..6 {
            mapper.update(&synth(&cam, &pose(k), k as u64), &pose(k), &cfg);
        }
        let next = synth(&cam, &pose(6), 6);
        // The odometry prior: 1 cm and 0.3° off.
        let prior = Isometry3::from_parts(
            Translation3::new(0.01, 0.0, 0.0),
            UnitQuaternion::from_euler_angles(0.005, 0.0, 0.0),
        ) * pose(6);
        let (entries, walked) = mapper.renderer.render(&mapper.gaussians, &pose(6).inverse()).work();
        eprintln!(
            "{w}x{h}: {} Gaussians, {} keyframes, {entries} tile entries, {walked:.1} list entries walked a tile",
            mapper.gaussians.len(),
            mapper.keyframes.len()
        );
        let mut g = c.benchmark_group(format!("gs_{w}x{h}"));
        g.sample_size(10);
        g.bench_function("tracking_10_iterations", |b| {
            b.iter(|| track(&mapper.renderer, &mapper.gaussians, &next, &prior, &cfg, 10))
        });
        g.bench_function("map_update", |b| {
            b.iter_batched(|| mapper.clone(), |mut m| m.update(&next, &pose(6), &cfg), BatchSize::LargeInput)
        });
        // Into a reused output, as the tracking and mapping loops render.
        let mut out = mapper.renderer.render(&mapper.gaussians, &pose(6).inverse());
        g.bench_function("render_forward", |b| {
            b.iter(|| mapper.renderer.render_into(&mapper.gaussians, &pose(6).inverse(), &mut out))
        });
        g.finish();
    }
}

criterion_group! {
    name = benches;
    // A map update at 640×480 takes seconds: few, short samples.
    config = Criterion::default().warm_up_time(std::time::Duration::from_secs(1)).measurement_time(std::time::Duration::from_secs(5));
    targets = bench
}
criterion_main!(benches);
