//! Where every command finds its configs, one way for all of them:
//!
//! 1. a file the user names (`--config`, `--robot`, a path in their own host.toml) — relative paths inside a
//!    host.toml are relative to that file's folder;
//! 2. otherwise the shipped file of that name, taken from the folder `HUMANOID_CONFIG_DIR` when it is set and holds
//!    one (a lab's own robot.toml, say), else from the copy compiled into the binary.
//!
//! The shipped files are compiled in (not looked up beside the build tree or in the current directory), so an
//! installed binary runs from anywhere; `humanoid config export DIR` writes them out to edit, and `humanoid config
//! list` shows where each would be read from. The robot's own calibration (written by online recalibration) lives
//! in [`user_dir`].

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

/// Every shipped config, by its name under `config/`.
pub const SHIPPED: &[(&str, &str)] = &[
    ("host.toml", include_str!("../../config/host.toml")),
    ("robot.toml", include_str!("../../config/robot.toml")),
    ("gait.toml", include_str!("../../config/gait.toml")),
    ("gait_bad.toml", include_str!("../../config/gait_bad.toml")),
    ("gait_baseline.toml", include_str!("../../config/gait_baseline.toml")),
    ("gait_fast.toml", include_str!("../../config/gait_fast.toml")),
    ("physics.toml", include_str!("../../config/physics.toml")),
    ("sensors.toml", include_str!("../../config/sensors.toml")),
    ("lio.toml", include_str!("../../config/lio.toml")),
    ("gs.toml", include_str!("../../config/gs.toml")),
    ("calib.toml", include_str!("../../config/calib.toml")),
    ("sweep.toml", include_str!("../../config/sweep.toml")),
    ("worlds/room.toml", include_str!("../../config/worlds/room.toml")),
    ("worlds/corridor.toml", include_str!("../../config/worlds/corridor.toml")),
    ("worlds/lab.toml", include_str!("../../config/worlds/lab.toml")),
    ("worlds/courtyard.toml", include_str!("../../config/worlds/courtyard.toml")),
    ("worlds/calib_corner.toml", include_str!("../../config/worlds/calib_corner.toml")),
    ("worlds/calib_murals.toml", include_str!("../../config/worlds/calib_murals.toml")),
];

/// The environment variable naming a folder whose files override the shipped ones by name.
pub const DIR_ENV: &str = "HUMANOID_CONFIG_DIR";

/// Where a config's text came from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Source {
    /// A file on disk.
    File(PathBuf),
    /// The copy compiled into the binary, by its shipped name.
    BuiltIn(&'static str),
}

/// A config's text and its origin (what errors and the log name).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigText {
    pub source: Source,
    pub text: String,
}

impl ConfigText {
    /// The name errors use: the path, or `config/NAME (built in)`.
    pub fn name(&self) -> String {
        match &self.source {
            Source::File(p) => p.display().to_string(),
            Source::BuiltIn(n) => format!("config/{n} (built in)"),
        }
    }

    /// The file's own name (`lab.toml`), wherever it was read from: what a recording may say without depending on
    /// where the checkout or the config folder lives.
    pub fn file_name(&self) -> String {
        match &self.source {
            Source::File(p) => p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default(),
            Source::BuiltIn(n) => n.rsplit('/').next().unwrap_or(n).to_string(),
        }
    }

    /// A path for loaders that want one in their messages.
    pub fn path(&self) -> PathBuf {
        PathBuf::from(self.name())
    }

    /// The folder relative paths inside this file are resolved against (`None` for a built-in file: its relative
    /// paths name other shipped files).
    pub fn dir(&self) -> Option<PathBuf> {
        match &self.source {
            Source::File(p) => Some(p.parent().map_or_else(|| PathBuf::from("."), Path::to_path_buf)),
            Source::BuiltIn(_) => None,
        }
    }
}

fn builtin(name: &str) -> Option<(&'static str, &'static str)> {
    SHIPPED.iter().copied().find(|(n, _)| *n == name)
}

/// Reads a file the user named.
pub fn file(path: &Path) -> Result<ConfigText> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    Ok(ConfigText { source: Source::File(path.to_path_buf()), text })
}

/// The shipped config `name` (e.g. `robot.toml`, `worlds/lab.toml`): from `HUMANOID_CONFIG_DIR` when it holds it,
/// else the built-in copy.
pub fn shipped(name: &str) -> Result<ConfigText> {
    if let Some(dir) = std::env::var_os(DIR_ENV).filter(|d| !d.is_empty()) {
        let p = PathBuf::from(dir).join(name);
        if p.is_file() {
            return file(&p);
        }
    }
    match builtin(name) {
        Some((n, text)) => Ok(ConfigText { source: Source::BuiltIn(n), text: text.to_string() }),
        None => {
            let names: Vec<&str> = SHIPPED.iter().map(|(n, _)| *n).collect();
            bail!("no shipped config named {name:?} (shipped: {})", names.join(", "))
        }
    }
}

/// The user's file when a flag names one, else the shipped `name`.
pub fn flag_or_shipped(flag: Option<&Path>, name: &str) -> Result<ConfigText> {
    match flag {
        Some(p) => file(p),
        None => shipped(name),
    }
}

/// A path written inside a config file `base` (host.toml's `[files]`, `[sim]`): absolute as it is; relative to the
/// file's folder; inside a built-in file, the shipped file of that name. A user's host.toml that names a shipped
/// file (`robot.toml`, `worlds/lab.toml`: the defaults of the keys it leaves out) without having it beside itself
/// gets the shipped one, so a host.toml of one table works anywhere; any other missing file is an error naming it.
pub fn resolve(base: Option<&Path>, rel: &Path) -> Result<ConfigText> {
    if rel.is_absolute() {
        return file(rel);
    }
    match base {
        Some(dir) => {
            let p = dir.join(rel);
            let name = rel.to_string_lossy();
            if !p.exists() && builtin(&name).is_some() {
                tracing::debug!("{} not found: the shipped {name}", p.display());
                return shipped(&name);
            }
            file(&p)
        }
        None => shipped(&rel.to_string_lossy()),
    }
}

/// The shipped world `name` (`lab`), or a world file the user names (`./my_world.toml`).
pub fn world(name_or_path: &str) -> Result<ConfigText> {
    let p = Path::new(name_or_path);
    if p.extension().is_some_and(|e| e == "toml") || name_or_path.contains('/') {
        return file(p);
    }
    shipped(&format!("worlds/{name_or_path}.toml"))
        .with_context(|| format!("world {name_or_path:?}: {}", world_names().join(", ")))
}

/// The shipped worlds' names.
pub fn world_names() -> Vec<&'static str> {
    SHIPPED.iter().filter_map(|(n, _)| n.strip_prefix("worlds/").and_then(|w| w.strip_suffix(".toml"))).collect()
}

/// The robot's own data (its calibration): `HUMANOID_CONFIG_DIR` when set, else `$XDG_CONFIG_HOME/humanoid`, else
/// `~/.config/humanoid`.
pub fn user_dir() -> Option<PathBuf> {
    if let Some(d) = std::env::var_os(DIR_ENV).filter(|d| !d.is_empty()) {
        return Some(PathBuf::from(d));
    }
    if let Some(x) = std::env::var_os("XDG_CONFIG_HOME").filter(|d| !d.is_empty()) {
        return Some(PathBuf::from(x).join("humanoid"));
    }
    std::env::var_os("HOME").filter(|d| !d.is_empty()).map(|h| PathBuf::from(h).join(".config/humanoid"))
}

/// The robot model: `--robot`/`--config` when given, else the shipped `robot.toml`.
pub fn robot(flag: Option<&Path>) -> Result<kinematics::RobotModel> {
    let c = flag_or_shipped(flag, "robot.toml")?;
    Ok(kinematics::RobotModel::from_toml_named(&c.text, &c.path())?)
}

/// A gait config's text parsed and range-checked; every error names the file (a parse error names it itself).
pub fn gait(c: &ConfigText) -> Result<gait::GaitConfig> {
    gait::GaitConfig::from_toml_named(&c.text, &c.path()).map_err(|e| match e {
        gait::GaitError::Parse { .. } => anyhow::Error::new(e),
        other => anyhow::Error::new(other).context(c.name()),
    })
}

/// Odometry parameters: the flag's file, else the shipped `lio.toml`.
pub fn lio(flag: Option<&Path>) -> Result<slam::lio::LioConfig> {
    let c = flag_or_shipped(flag, "lio.toml")?;
    Ok(slam::lio::LioConfig::from_toml_named(&c.text, &c.path())?)
}

/// Gaussian-map parameters: the flag's file, else the shipped `gs.toml`.
pub fn gs(flag: Option<&Path>) -> Result<slam::gs::GsConfig> {
    let c = flag_or_shipped(flag, "gs.toml")?;
    Ok(slam::gs::GsConfig::from_toml_str(&c.text, &c.path())?)
}

/// Calibration parameters: the flag's file, else the shipped `calib.toml` (the source is returned for validation
/// messages after the caller's overrides).
pub fn calib(flag: Option<&Path>) -> Result<(calib::CalibConfig, PathBuf)> {
    let c = flag_or_shipped(flag, "calib.toml")?;
    Ok((calib::CalibConfig::from_toml_str(&c.text, &c.path())?, c.path()))
}

/// `humanoid config`.
#[derive(Debug, clap::Args)]
pub struct ConfigArgs {
    #[command(subcommand)]
    pub command: ConfigCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum ConfigCommand {
    /// Where each shipped config is read from (HUMANOID_CONFIG_DIR or built in).
    List {
        #[arg(long)]
        json: bool,
    },
    /// Print one shipped config (e.g. `humanoid config show gait.toml`).
    Show { name: String },
    /// Write every shipped config into DIR (for editing; then `export HUMANOID_CONFIG_DIR=DIR`). Existing files are
    /// kept unless --force.
    Export {
        dir: PathBuf,
        #[arg(long)]
        force: bool,
    },
}

pub fn run(a: &ConfigArgs) -> Result<()> {
    match &a.command {
        ConfigCommand::List { json } => {
            let rows: Vec<(String, String)> = SHIPPED
                .iter()
                .map(|(n, _)| (n.to_string(), shipped(n).map_or_else(|e| format!("error: {e:#}"), |c| c.name())))
                .collect();
            if *json {
                let m: serde_json::Map<String, serde_json::Value> =
                    rows.into_iter().map(|(n, s)| (n, serde_json::Value::String(s))).collect();
                println!("{}", serde_json::Value::Object(m));
            } else {
                let dir = std::env::var(DIR_ENV).unwrap_or_default();
                println!("{DIR_ENV} = {}", if dir.is_empty() { "(not set)".into() } else { dir });
                for (n, s) in rows {
                    println!("{n:28} {s}");
                }
                if let Some(u) = user_dir() {
                    println!("the robot's calibration: {}", u.join("calibration.toml").display());
                }
            }
            Ok(())
        }
        ConfigCommand::Show { name } => {
            print!("{}", shipped(name)?.text);
            Ok(())
        }
        ConfigCommand::Export { dir, force } => {
            let mut written = 0;
            for (n, text) in SHIPPED {
                let p = dir.join(n);
                if p.exists() && !force {
                    eprintln!("kept {} (exists; --force overwrites)", p.display());
                    continue;
                }
                if let Some(parent) = p.parent() {
                    std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
                }
                let tmp = p.with_extension("toml.tmp");
                std::fs::write(&tmp, text).with_context(|| format!("writing {}", tmp.display()))?;
                std::fs::rename(&tmp, &p).with_context(|| format!("writing {}", p.display()))?;
                written += 1;
            }
            eprintln!(
                "wrote {written} configs to {}; use them with: export {DIR_ENV}={}",
                dir.display(),
                dir.display()
            );
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Foxglove layout names topics by string: a renamed topic would leave a panel silently empty.
    #[test]
    fn the_foxglove_layout_shows_only_topics_of_the_registry() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/foxglove/humanoid.json");
        let layout: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let known: Vec<&str> = msgs::topics::ALL.iter().map(|t| t.name).collect();
        let mut named = Vec::new();
        for (id, panel) in layout["configById"].as_object().expect("configById") {
            if let Some(t) = panel["topics"].as_object() {
                named.extend(t.keys().map(|k| (id.clone(), k.clone())));
            }
            for key in ["topicPath", "imageTopic", "calibrationTopic"] {
                for v in [&panel[key], &panel["imageMode"][key]] {
                    if let Some(s) = v.as_str().filter(|s| !s.is_empty()) {
                        named.push((id.clone(), s.split('.').next().unwrap().to_string()));
                    }
                }
            }
            for l in panel["layers"].as_object().into_iter().flat_map(|l| l.values()) {
                for key in ["topic", "jointStatesTopic"] {
                    if let Some(s) = l[key].as_str().filter(|s| !s.is_empty()) {
                        named.push((id.clone(), s.to_string()));
                    }
                }
            }
            for p in panel["paths"].as_array().into_iter().flatten() {
                named.push((id.clone(), p["value"].as_str().unwrap().split('.').next().unwrap().to_string()));
            }
        }
        assert!(named.len() >= 15, "{named:?}");
        for (panel, topic) in &named {
            assert!(known.contains(&topic.as_str()), "{panel}: {topic} is not a topic of msgs::topics::ALL");
        }
        // Every panel of the tree is configured, and every configured panel is in the tree.
        fn leaves(v: &serde_json::Value, out: &mut Vec<String>) {
            match v {
                serde_json::Value::String(s) => out.push(s.clone()),
                v => ["first", "second"].iter().for_each(|k| leaves(&v[k], out)),
            }
        }
        let mut tree = Vec::new();
        leaves(&layout["layout"], &mut tree);
        let mut ids: Vec<String> = layout["configById"].as_object().unwrap().keys().cloned().collect();
        tree.sort();
        ids.sort();
        assert_eq!(tree, ids);
    }

    #[test]
    fn every_file_of_the_config_folder_is_shipped() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config");
        let mut on_disk = Vec::new();
        for sub in ["", "worlds/"] {
            for e in std::fs::read_dir(root.join(sub)).unwrap() {
                let p = e.unwrap().path();
                if p.extension().is_some_and(|x| x == "toml") {
                    on_disk.push(format!("{sub}{}", p.file_name().unwrap().to_string_lossy()));
                }
            }
        }
        on_disk.sort();
        let mut shipped: Vec<String> = SHIPPED.iter().map(|(n, _)| n.to_string()).collect();
        shipped.sort();
        assert_eq!(on_disk, shipped, "config/ and configs::SHIPPED must list the same files");
        for (n, text) in SHIPPED {
            let disk = std::fs::read_to_string(root.join(n)).unwrap();
            assert_eq!(&disk, text, "{n}");
        }
    }

    #[test]
    fn relative_paths_resolve_against_the_file_or_the_shipped_set() {
        let r = resolve(None, Path::new("robot.toml")).unwrap();
        assert!(matches!(r.source, Source::BuiltIn("robot.toml")) || matches!(r.source, Source::File(_)));
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("robot.toml"), "x").unwrap();
        let r = resolve(Some(dir.path()), Path::new("robot.toml")).unwrap();
        assert_eq!(r.text, "x");
        let e = format!("{:#}", resolve(Some(dir.path()), Path::new("nope.toml")).unwrap_err());
        assert!(e.contains("nope.toml"), "{e}");
        // A shipped name not beside the user's file: the shipped one (a host.toml of one table works anywhere).
        let r = resolve(Some(dir.path()), Path::new("gait.toml")).unwrap();
        assert!(r.text.contains("[walk]"), "the shipped gait.toml");
        let e = format!("{:#}", shipped("nope.toml").unwrap_err());
        assert!(e.contains("robot.toml"), "lists the shipped names: {e}");
        assert!(world_names().contains(&"lab"));
        assert!(world("lab").unwrap().text.contains('['));
    }
}
