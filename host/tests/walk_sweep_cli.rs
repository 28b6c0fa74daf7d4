//! `humanoid walk --sim --physics --sweep` as a user runs it, on a reduced grid: the slow gait falls with the ZMP
//! reference on the foot centre and walks with it 1.5 cm inside (`preview.zmp_offset_y`, the sweep's finding),
//! a world drawing every model error runs, pushes and stops are scored, the picture is drawn, and a bad sweep file
//! is refused by name.

use std::path::Path;
use std::process::Command;

fn humanoid(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_humanoid")).args(args).output().expect("humanoid runs");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn sweep(dir: &Path, spec: &str, extra: &[&str]) -> serde_json::Value {
    let file = dir.join("sweep.toml");
    std::fs::write(&file, spec).unwrap();
    let mut args =
        vec!["walk", "--sim", "--physics", "--crouch-time", "1", "--sweep", file.to_str().unwrap(), "--json"];
    args.extend_from_slice(extra);
    let (ok, out, err) = humanoid(&args);
    assert!(ok, "{args:?}\nstdout {out}\nstderr {err}");
    eprintln!("{err}");
    serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"))
}

fn survived(v: &serde_json::Value, period: f64) -> bool {
    let row = v["grid"].as_array().unwrap().iter().find(|r| r[1].as_f64() == Some(period)).expect("a grid row");
    assert_eq!(row[3].as_f64(), Some(1.0), "one run: {row}");
    row[2].as_f64() == Some(1.0)
}

#[test]
fn a_slow_gait_walks_where_the_centred_zmp_falls_and_every_model_error_runs() {
    let dir = tempfile::tempdir().unwrap();
    // Walking in place at 0.5 s (the slow gait fell 4–11 s in, at every step length).
    let nominal = "steps = 12\nstep_length = [0.0]\nperiod = [0.5]\n";
    // The gait the finding was made on (the default before issue 25: 1.5 cm foot lift; the shipped default's 1.2 cm
    // walks in place at 0.5 s with the ZMP reference on the centre as well).
    let shipped = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../config/gait_fast.toml")).unwrap();
    let with_offset = |oy: f64| {
        let text = shipped
            .lines()
            .map(|l| if l.starts_with("zmp_offset_y") { format!("zmp_offset_y = {oy}") } else { l.to_string() })
            .collect::<Vec<_>>()
            .join("\n");
        let path = dir.path().join(format!("gait_{oy}.toml"));
        std::fs::write(&path, text).unwrap();
        path
    };
    let inside = with_offset(0.015);
    let v = sweep(dir.path(), nominal, &["--config", inside.to_str().unwrap()]);
    assert!(survived(&v, 0.5), "with the ZMP reference 1.5 cm inside the feet it walks 12 steps at 0.5 s: {v}");
    let centred = with_offset(0.0);
    let v = sweep(dir.path(), nominal, &["--config", centred.to_str().unwrap()]);
    assert!(!survived(&v, 0.5), "the ZMP reference on the foot centre falls at 0.5 s: {v}");

    // One world drawing every model error, a push at two phases and a stop at two, with the picture.
    let spec = "steps = 12\nstep_length = [0.03]\nperiod = [0.4]\nworlds = 1\nseed = 5\n\
        [errors]\nbacklash_deg = [0.5, 1.0]\nfriction = [0.5, 1.0]\nmass_spread = 0.1\ngain_spread = 0.2\n\
        control_latency_s = 0.01\nreturn_delay_quirk = true\nfloor_slope_deg = 3.0\n\
        [push]\nimpulses = [0.3]\nphases = 2\nat_step = 4\n[stop]\nphases = 2\nat_step = 4\n";
    let png = dir.path().join("sweep.png");
    let v = sweep(dir.path(), spec, &["--plot", png.to_str().unwrap()]);
    let w = &v["worlds"][0];
    let b = w["backlash_deg"].as_f64().unwrap();
    let f = w["friction"].as_f64().unwrap();
    let slope = w["floor_slope_deg"].as_f64().unwrap();
    assert!((0.5..=1.0).contains(&b) && (0.5..=1.0).contains(&f) && slope.abs() <= 3.0 && slope != 0.0, "{w}");
    assert_eq!(w["return_delay_quirk"], true);
    // 1 grid walk + the default gait + 2 pushes + 2 stops × (default, in place).
    assert_eq!(v["cases"], 8, "{v}");
    assert_eq!(v["refused"], 0, "every case ran: {v}");
    let results = v["results"].as_array().unwrap();
    assert!(results.iter().all(|r| r["max_servo_load"].as_f64().unwrap() > 0.1), "the servos carried the robot");
    assert_eq!(v["push_curve"].as_array().unwrap().len(), 1, "{v}");
    assert!(v["stop_survival"].is_number(), "{v}");
    // The issue-25 floors on this world (3° slope and every other error): the default gait walks, within the
    // servos' torque (0.88 of stall measured), survives the 0.3 N·s push at both phases and stops from both.
    assert_eq!(v["default_gait_survival"], 1.0, "{v}");
    assert!(v["default_gait_max_load"].as_f64().unwrap() < 0.9, "{v}");
    assert_eq!(v["push_curve"][0][1], 1.0, "{v}");
    assert_eq!(v["stop_survival"], 1.0, "{v}");
    let img = image::open(&png).expect("a PNG").to_rgb8();
    assert_eq!(img.dimensions(), (1600, 700), "heat map and push curve side by side");
    let mut colours: Vec<[u8; 3]> = img.pixels().map(|p| p.0).collect();
    colours.sort();
    colours.dedup();
    assert!(colours.len() > 50, "text, axes and cells drawn, not a blank image: {} colours", colours.len());
}

#[test]
fn a_bad_sweep_file_is_refused_by_name_before_any_walk() {
    let dir = tempfile::tempdir().unwrap();
    for (spec, needle) in [
        ("step_length = [0.03]\nperiod = [0.4]\nperoid = 1\n", "unknown field `peroid`"),
        ("step_length = [0.03]\nperiod = [5.0]\n", "`period`: 5 is outside"),
        ("step_length = [0.03]\nperiod = [0.4]\n[errors]\ngain_spread = 0.9\n", "`errors.gain_spread`"),
        ("step_length = []\nperiod = [0.4]\n", "at least one value"),
    ] {
        let file = dir.path().join("bad.toml");
        std::fs::write(&file, spec).unwrap();
        let (ok, out, err) = humanoid(&["walk", "--sim", "--physics", "--sweep", file.to_str().unwrap()]);
        assert!(!ok, "{spec}: refused: {out}");
        assert!(err.contains(needle) && err.contains("bad.toml"), "{spec}: {err}");
        assert!(!err.contains("sweep: "), "nothing walked: {err}");
    }
}
