//! Encode/decode timings of the CDR layer on the big and the frequent messages:
//! `cargo run --release -p msgs --example cdr_timing`.

use std::hint::black_box;
use std::time::Instant;

use msgs::ros::{RosMessage, sensor_msgs, tf2_msgs};
use msgs::{Image, ImageEncoding, LidarFrame, LidarPoint, Stamp};

fn time<M: RosMessage>(name: &str, m: &M, n: u32) {
    let bytes = m.to_cdr().expect("encodes");
    let t = Instant::now();
    for _ in 0..n {
        black_box(black_box(m).to_cdr().expect("encodes"));
    }
    let enc = t.elapsed().as_secs_f64() / f64::from(n);
    let t = Instant::now();
    for _ in 0..n {
        black_box(M::from_cdr(black_box(&bytes)).expect("decodes"));
    }
    let dec = t.elapsed().as_secs_f64() / f64::from(n);
    println!("{name:<28} {:>9} B  encode {:>9.2} µs  decode {:>9.2} µs", bytes.len(), enc * 1e6, dec * 1e6);
}

fn main() {
    // A gradient with noise, like the simulated camera's.
    let rgb: Vec<u8> =
        (0..640 * 480 * 3u32).map(|i| ((i / 3 % 640) / 3 + (i.wrapping_mul(2654435761) >> 29)) as u8).collect();
    let img = Image::new(Stamp(1_700_000_000_000_000_000), "camera", 640, 480, ImageEncoding::Rgb8, rgb).expect("img");
    time("Image 640x480 rgb8", &img.to_ros(), 500);
    for codec in [msgs::Codec::Jpeg { quality: 90 }, msgs::Codec::Png] {
        let t = Instant::now();
        let c = img.to_ros_compressed(codec).expect("compresses");
        let enc = t.elapsed().as_secs_f64();
        let t = Instant::now();
        black_box(Image::from_ros_compressed(&c).expect("decodes"));
        println!(
            "{:<28} {:>9} B  encode {:>9.2} ms  decode {:>9.2} ms",
            codec.name(),
            c.data.len(),
            enc * 1e3,
            t.elapsed().as_secs_f64() * 1e3
        );
    }
    let points = (0..20_000)
        .map(|i| LidarPoint {
            x: i as f32 * 0.001,
            y: 1.0,
            z: -0.5,
            intensity: (i % 255) as f32,
            tag: 0,
            line: 0,
            offset_ns: i * 5000,
        })
        .collect();
    let frame = LidarFrame { stamp: Stamp(1_700_000_000_000_000_000), frame_id: "lidar".into(), points };
    time("PointCloud2 20k points", &frame.to_pointcloud2(), 500);
    let js = sensor_msgs::JointState {
        name: (0..18).map(|i| format!("joint_{i}")).collect(),
        position: vec![0.1; 18],
        velocity: vec![0.2; 18],
        effort: Vec::new(),
        ..Default::default()
    };
    time("JointState 18", &js, 200_000);
    time("Imu", &sensor_msgs::Imu::default(), 200_000);
    time("TFMessage 3", &tf2_msgs::TFMessage { transforms: vec![Default::default(); 3] }, 200_000);
}
