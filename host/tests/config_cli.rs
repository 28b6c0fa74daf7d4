//! Configs found one way for every command: an installed binary run far from the checkout finds its shipped
//! configs, `HUMANOID_CONFIG_DIR` overrides them by name, and a bad value names the file and the key.

use std::path::Path;
use std::process::{Command, Output};

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_humanoid")
}

/// Runs the binary in `dir` (a folder with no `config/` in it) with a clean config environment.
fn run_in(dir: &Path, env: &[(&str, &Path)], args: &[&str]) -> Output {
    let mut c = Command::new(bin());
    c.current_dir(dir).args(args).env_remove("HUMANOID_CONFIG_DIR").env("HOME", dir).env_remove("XDG_CONFIG_HOME");
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("humanoid runs")
}

fn text(o: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr))
}

#[test]
fn commands_run_outside_the_checkout_on_the_shipped_configs() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    assert!(!d.join("config").exists());

    let o = run_in(d, &[], &["model", "urdf"]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("<robot"), "a URDF");

    let o = run_in(d, &[], &["sim", "worlds", "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let worlds: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let names: Vec<&str> = worlds.as_array().unwrap().iter().filter_map(|w| w["name"].as_str()).collect();
    for w in ["room", "corridor", "lab", "courtyard", "calib_corner"] {
        assert!(names.contains(&w), "{w} in {names:?}");
    }

    // `config list` says where each is read from: built in here.
    let o = run_in(d, &[], &["config", "list", "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let list: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(list["robot.toml"].as_str().unwrap().contains("built in"), "{list}");

    // The walk (physics twin, shipped gait, robot and physics) runs from here too.
    let o = run_in(d, &[], &["walk", "--sim", "--physics", "--steps", "2", "--crouch-time", "1", "--json"]);
    assert!(o.status.success(), "{}", text(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["steps"], 2, "{v}");
}

#[test]
fn the_config_dir_overrides_by_name_and_errors_name_the_file_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cfg = d.join("lab-configs");
    let o = run_in(d, &[], &["config", "export", cfg.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    for f in ["host.toml", "robot.toml", "gait.toml", "worlds/lab.toml", "calib.toml"] {
        assert!(cfg.join(f).is_file(), "{f} exported");
    }
    // Exporting again keeps the user's edits.
    std::fs::write(cfg.join("gait.toml"), "[walk]\nsteps = \"many\"\n").unwrap();
    let o = run_in(d, &[], &["config", "export", cfg.to_str().unwrap()]);
    assert!(o.status.success(), "{}", text(&o));
    assert!(std::fs::read_to_string(cfg.join("gait.toml")).unwrap().contains("many"), "kept");

    // With HUMANOID_CONFIG_DIR the edited gait.toml is the one read, and its bad value is named by file and key.
    let env = [("HUMANOID_CONFIG_DIR", cfg.as_path())];
    let o = run_in(d, &env, &["config", "list", "--json"]);
    let list: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(list["gait.toml"].as_str().unwrap(), cfg.join("gait.toml").display().to_string());
    let o = run_in(d, &env, &["walk", "--sim", "--physics", "--steps", "2", "--crouch-time", "1", "--json"]);
    assert!(!o.status.success());
    let e = text(&o);
    assert!(e.contains("gait.toml") && e.contains("walk.steps") && e.contains("many"), "{e}");

    // The same through --config, for a file anywhere.
    let bad = d.join("mine.toml");
    std::fs::write(&bad, "[walk]\nsteps = \"many\"\n").unwrap();
    let o = run_in(d, &[], &["walk", "--sim", "--config", bad.to_str().unwrap(), "--json"]);
    assert!(!o.status.success());
    let e = text(&o);
    assert!(e.contains("mine.toml") && e.contains("walk.steps"), "{e}");
    assert!(!e.contains("panicked"), "{e}");
}
