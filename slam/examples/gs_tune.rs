//! Tuning driver for the Gaussian map: runs the pipeline on a sequence dumped by `tests/tests/gs_map.rs`
//! (`GS_SEQ_OUT=seq.bin cargo test -p humanoid-tests --test gs_map -- ssim`) and prints per-frame timing, pose
//! errors and the held-out PSNR, so that settings can be tried in a release build without the simulator.
//!
//! `cargo run --release -p slam --example gs_tune -- seq.bin [gs.toml] [frames] [holdout_every] [png_dir]`
//! (priors: the truth perturbed by 2 cm and 0.6° in a random direction, as the test does; `GS_NOISE_CM`,
//! `GS_NOISE_DEG` change it; `GS_SEED` draws other directions: a held-out view's PSNR swings with its own pose
//! error, so compare settings over a few seeds).

use std::path::Path;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use slam::gs::{Frame, GsConfig, GsSlam, PinholeCamera, PipelineOptions, Renderer};

struct Reader<'a>(&'a [u8]);

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let (a, b) = self.0.split_at(N);
        self.0 = b;
        a.try_into().expect("N bytes")
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take())
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let bytes = std::fs::read(args.get(1).expect("usage: gs_tune seq.bin [gs.toml] [frames] [holdout]")).expect("read");
    let cfg = match args.get(2).filter(|s| *s != "-") {
        Some(p) => GsConfig::load(Path::new(p)).expect("config"),
        None => GsConfig::default(),
    };
    let mut r = Reader(&bytes);
    let (w, h) = (r.u32() as usize, r.u32() as usize);
    let camera = PinholeCamera { width: w, height: h, fx: r.f32(), fy: r.f32(), cx: r.f32(), cy: r.f32() };
    let n = r.u32() as usize;
    let frames: usize = args.get(3).map_or(n, |s| s.parse().expect("frames")).min(n);
    let holdout: usize = args.get(4).map_or(8, |s| s.parse().expect("holdout"));
    let png_dir = args.get(5);
    let env = |k: &str, d: f64| std::env::var(k).ok().map_or(d, |v| v.parse().expect("number"));
    let noise = (env("GS_NOISE_CM", 2.0) / 100.0, env("GS_NOISE_DEG", 0.6).to_radians());
    let mut samples = Vec::new();
    for _ in 0..n {
        let stamp_ns = i64::from_le_bytes(r.take());
        let v: Vec<f64> = (0..7).map(|_| r.f64()).collect();
        let truth = Isometry3::from_parts(
            Translation3::new(v[0], v[1], v[2]),
            UnitQuaternion::from_quaternion(Quaternion::new(v[6], v[3], v[4], v[5])),
        );
        let rgb: Vec<f32> = (0..3 * w * h).map(|_| r.f32()).collect();
        let depth: Vec<f32> = (0..w * h).map(|_| r.f32()).collect();
        samples.push((Frame { stamp_ns, rgb, depth, camera, fill_depth_holes: true }, truth));
    }
    let opts = PipelineOptions { holdout_every: holdout, ..Default::default() };
    let mut slam = GsSlam::new(cfg, opts, Renderer::new(camera));
    let mut rng = ChaCha8Rng::seed_from_u64(env("GS_SEED", 5.0) as u64);
    let err = |a: &Isometry3<f64>, b: &Isometry3<f64>| {
        let d = a.inverse() * b;
        (d.translation.vector.norm() * 100.0, d.rotation.angle().to_degrees())
    };
    let (mut pe, mut te, mut cnt) = ((0.0, 0.0), (0.0, 0.0), 0.0);
    let t_all = std::time::Instant::now();
    for (i, (frame, truth)) in samples.iter().take(frames).enumerate() {
        let prior = if i == 0 {
            *truth
        } else {
            let mut dir =
                || Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
            let t = dir().normalize() * noise.0;
            let q = dir().normalize() * noise.1;
            Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_scaled_axis(q)) * truth
        };
        let rep = slam.process(frame, &prior);
        let (a, b) = (err(&rep.t_world_camera_initial, truth), err(&rep.t_world_camera, truth));
        if i > 0 {
            pe = (pe.0 + a.0, pe.1 + a.1);
            te = (te.0 + b.0, te.1 + b.1);
            cnt += 1.0;
        }
        eprintln!(
            "frame {i:2} {} prior {:.2} cm {:.2}° -> {:.2} cm {:.2}°  track {:.0} ms map {:.0} ms  G {} {:?}",
            if rep.heldout { "H" } else { " " },
            a.0,
            a.1,
            b.0,
            b.1,
            rep.ms_tracking,
            rep.ms_mapping,
            slam.mapper.gaussians.len(),
            rep.map.as_ref().map(|m| (m.added, m.pruned, m.loss_first as f32, m.loss_last as f32)),
        );
    }
    if std::env::var_os("GS_PROF").is_some() {
        let (frame, truth) = &samples[frames - 1];
        let t_cw = truth.inverse();
        let rd = &slam.mapper.renderer;
        let g = &slam.mapper.gaussians;
        let min_ms = |f: &mut dyn FnMut()| {
            (0..5)
                .map(|_| {
                    let t = std::time::Instant::now();
                    f();
                    t.elapsed().as_secs_f64() * 1e3
                })
                .fold(f64::INFINITY, f64::min)
        };
        let mut out = rd.render(g, &t_cw);
        let ms_r = min_ms(&mut || {
            std::hint::black_box(rd.render(g, &t_cw));
        });
        let n = frame.camera.pixels();
        let (dc, dd, ds) = (vec![0.01f32; 3 * n], vec![0.01f32; n], vec![0f32; n]);
        let ms_b = min_ms(&mut || {
            std::hint::black_box(rd.backward(g, &mut out, &dc, &dd, &ds));
        });
        let mut gc = vec![0f32; 3 * n];
        let ms_s = min_ms(&mut || {
            std::hint::black_box(slam::gs::loss::ssim_loss(&out.color, &frame.rgb, w, h, 3, 0.5, &mut gc));
        });
        eprintln!(
            "render {ms_r:.1} ms backward {ms_b:.1} ms ssim {ms_s:.1} ms work {:?} visible {}",
            out.work(),
            out.visible()
        );
    }
    let t_fin = std::time::Instant::now();
    slam.finish();
    let ms_fin = t_fin.elapsed().as_secs_f64() * 1e3;
    let evals = slam.evaluate_heldout();
    let mut ps = Vec::new();
    for e in &evals {
        eprintln!("held-out {}: PSNR {:.2} dB SSIM {:?}", e.stamp_ns, e.psnr_db, e.ssim);
        ps.push(e.psnr_db);
        if let Some(dir) = png_dir {
            let mut img = Frame::rgb8(&e.render);
            img.extend(Frame::rgb8(&e.target));
            let p = Path::new(dir).join(format!("heldout_{}.png", e.stamp_ns));
            image::save_buffer(&p, &img, w as u32, 2 * h as u32, image::ColorType::Rgb8).expect("png");
        }
    }
    let mean = ps.iter().sum::<f64>() / ps.len().max(1) as f64;
    println!(
        "frames {frames} mean PSNR {mean:.2} dB {ps:.2?} | prior {:.2} cm {:.3}° -> tracked {:.2} cm {:.3}° | G {} | \
         final refine {ms_fin:.0} ms | total {:.1} s",
        pe.0 / cnt,
        pe.1 / cnt,
        te.0 / cnt,
        te.1 / cnt,
        slam.mapper.gaussians.len(),
        t_all.elapsed().as_secs_f64()
    );
}
