//! The shipped worlds and sensor config: every world loads, its walking loop keeps clear of every shape (the robot
//! never walks through furniture), and from the loop's start the simulated Mid-70 sees a full frame indoors and a
//! sky-thinned one outdoors; a bad world file fails with the key named.

use std::path::Path;

use hil_sim::sensors::{ClosedPath, Mid70, MotionSource, Scene, ScriptedMotion, SensorsConfig, World};
use kinematics::RobotModel;
use nalgebra::{Point3, Vector3};

fn root() -> std::path::PathBuf {
    humanoid_tests::workspace_root()
}

const WORLDS: [&str; 4] = ["room", "corridor", "lab", "courtyard"];

#[test]
fn every_shipped_world_loads_and_its_loop_keeps_clear_of_the_furniture() {
    for name in WORLDS {
        let w = World::load(&root().join(format!("config/worlds/{name}.toml"))).expect("world loads");
        assert_eq!(w.name, name);
        let scene = Scene::new(&w);
        let path = ClosedPath::new(&w.path);
        let steps = (path.length() / 0.05).ceil() as usize;
        let mut closest = (f64::INFINITY, 0usize, 0.0, 0.0);
        for k in 0..steps {
            let (p, _) = path.at(k as f64 * 0.05);
            // A 45 cm robot: look around horizontally at foot, hip and chest height.
            for z in [0.05, 0.2, 0.35] {
                for a in 0..24 {
                    let ang = a as f64 * std::f64::consts::TAU / 24.0;
                    let d = Vector3::new(ang.cos(), ang.sin(), 0.0);
                    if let Some(h) = scene.cast(&Point3::new(p.x, p.y, z), &d, 100.0)
                        && h.t < closest.0
                    {
                        closest = (h.t, h.primitive, p.x, p.y);
                    }
                }
            }
        }
        let (d, prim, x, y) = closest;
        assert!(d > 0.3, "{name}: the loop passes {d:.2} m from shape {prim} at ({x:.2}, {y:.2})");
    }
}

#[test]
fn the_lidar_sees_a_full_frame_indoors_and_the_sky_outdoors() {
    let cfg = SensorsConfig::load(&root().join("config/sensors.toml")).expect("sensors.toml");
    let model = RobotModel::load(&root().join("config/robot.toml")).expect("robot.toml");
    let lidar = Mid70::new(&cfg.lidar).expect("optics");
    for name in WORLDS {
        let w = World::load(&root().join(format!("config/worlds/{name}.toml"))).expect("world");
        let motion = ScriptedMotion::new(&cfg.motion, &w, &model, 1).expect("motion");
        let pose = motion.t_world_base(0.0);
        assert!((pose.translation.vector.xy() - w.path[0]).norm() < 0.05, "{name}: starts near the first waypoint");
        let frame = lidar.scan(0, msgs::Stamp(0), &Scene::new(&w), &w, &motion, &model.t_base_lidar(), 1);
        let n = frame.points.len();
        if name == "courtyard" {
            assert!((3_000..9_900).contains(&n), "{name}: {n} returns (the sky returns nothing)");
        } else {
            assert!(n >= 9_900, "{name}: {n} returns of 10 000");
        }
    }
}

#[test]
fn a_bad_world_names_the_key() {
    let text = std::fs::read_to_string(root().join("config/worlds/room.toml")).expect("room.toml");
    let bad = text.replacen("radius = 0.18", "radius = -0.18", 1);
    let e = World::from_toml_str(&bad, Path::new("room.toml")).expect_err("negative radius").to_string();
    assert!(e.contains("room.toml") && e.contains("cylinder[0].radius") && e.contains("-0.18"), "{e}");
}
