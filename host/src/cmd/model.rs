//! `humanoid model ...`: the robot model from robot.toml — URDF/MJCF export, forward and inverse kinematics.

use std::path::PathBuf;

use anyhow::{Context, bail};
use kinematics::{Joint, JointVector, KinematicsError, RobotModel, Side};
use nalgebra::Vector3;
use serde_json::{Map, Value, json};

#[derive(Debug, clap::Args)]
pub struct ModelArgs {
    /// Robot model file [default: config/robot.toml, in the current directory or else the workspace's].
    #[arg(long, global = true, value_name = "PATH")]
    pub config: Option<PathBuf>,
    #[command(subcommand)]
    pub command: ModelCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum ModelCommand {
    /// Print the model as URDF.
    Urdf,
    /// Print the model as MJCF (MuJoCo), standing on a floor.
    Mjcf,
    /// Forward kinematics: every frame's pose and the COM, in the base frame.
    Fk {
        /// Joint angles as a JSON object, name → rad (missing joints at 0), e.g. '{"l_knee_pitch": 0.5}'.
        #[arg(long, value_name = "JOINTS", default_value = "{}")]
        q: String,
        /// Print JSON: {"links": {"<frame>": [x, y, z, qx, qy, qz, qw]}, "com": [x, y, z]}.
        #[arg(long)]
        json: bool,
    },
    /// Leg inverse kinematics for a sole pose in the base frame.
    Ik {
        /// Which leg.
        #[arg(long, value_parser = ["left", "right"])]
        leg: String,
        /// Sole frame target "x,y,z[,roll,pitch]" (m, rad) in base; without roll/pitch the foot is flat (Eq. 28).
        #[arg(long, value_name = "X,Y,Z[,ROLL,PITCH]", allow_hyphen_values = true)]
        foot: String,
        /// Print JSON: {"leg": .., "angles": {"<joint>": rad, ..}, "q": [5 × rad]} or {"leg": .., "error": ..}.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(args: &ModelArgs) -> anyhow::Result<()> {
    let model = crate::configs::robot(args.config.as_deref())?;
    match &args.command {
        ModelCommand::Urdf => print!("{}", model.to_urdf()),
        ModelCommand::Mjcf => print!("{}", model.to_mjcf()),
        ModelCommand::Fk { q, json } => fk(&model, q, *json)?,
        ModelCommand::Ik { leg, foot, json } => ik(&model, leg, foot, *json)?,
    }
    Ok(())
}

fn parse_q(text: &str) -> anyhow::Result<JointVector> {
    let v: Value = serde_json::from_str(text).context("--q must be a JSON object of joint name -> angle (rad)")?;
    let Value::Object(map) = v else { bail!("--q must be a JSON object of joint name -> angle (rad), got {text}") };
    let mut pairs = Vec::with_capacity(map.len());
    for (name, value) in &map {
        let Some(x) = value.as_f64() else { bail!("--q: joint `{name}` = {value} is not a number") };
        pairs.push((name.as_str(), x));
    }
    Ok(JointVector::from_named(pairs)?)
}

fn fk(model: &RobotModel, q_text: &str, as_json: bool) -> anyhow::Result<()> {
    let q = parse_q(q_text)?;
    if let Err(e) = model.check_limits(&q) {
        eprintln!("warning: {e}");
    }
    let poses = model.fk(&q);
    let com = model.com_from_poses(&poses);
    if as_json {
        let mut links = Map::new();
        for id in model.frame_ids() {
            let t = model.frame_pose(&poses, id);
            let (p, r) = (t.translation.vector, t.rotation.coords);
            links.insert(model.frame_name(id).to_string(), json!([p.x, p.y, p.z, r.x, r.y, r.z, r.w]));
        }
        println!("{}", json!({ "links": links, "com": [com.x, com.y, com.z] }));
    } else {
        println!("{:<14} {:>9} {:>9} {:>9}   {:>8} {:>8} {:>8}", "frame", "x", "y", "z", "roll", "pitch", "yaw");
        for id in model.frame_ids() {
            let t = model.frame_pose(&poses, id);
            let p = t.translation.vector;
            let (r, pi, y) = t.rotation.euler_angles();
            println!(
                "{:<14} {:>9.5} {:>9.5} {:>9.5}   {:>8.4} {:>8.4} {:>8.4}",
                model.frame_name(id),
                p.x,
                p.y,
                p.z,
                r,
                pi,
                y
            );
        }
        println!(
            "{:<14} {:>9.5} {:>9.5} {:>9.5}   (total mass {:.3} kg)",
            "com",
            com.x,
            com.y,
            com.z,
            model.total_mass()
        );
    }
    Ok(())
}

/// A foot target: position, and roll/pitch if given.
type FootTarget = (Vector3<f64>, Option<(f64, f64)>);

fn parse_foot(text: &str) -> anyhow::Result<FootTarget> {
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    if parts.len() != 3 && parts.len() != 5 {
        bail!("--foot takes \"x,y,z\" or \"x,y,z,roll,pitch\", got {text:?}");
    }
    let mut v = [0.0; 5];
    for (i, p) in parts.iter().enumerate() {
        v[i] = p.parse::<f64>().with_context(|| format!("--foot: {p:?} is not a number"))?;
        if !v[i].is_finite() {
            bail!("--foot: {p:?} is not a finite number");
        }
    }
    let tilt = (parts.len() == 5).then_some((v[3], v[4]));
    Ok((Vector3::new(v[0], v[1], v[2]), tilt))
}

fn ik(model: &RobotModel, leg: &str, foot: &str, as_json: bool) -> anyhow::Result<()> {
    let side: Side = leg.parse()?;
    let (p, tilt) = parse_foot(foot)?;
    let result: Result<[f64; 5], KinematicsError> = match tilt {
        None => model.leg_ik_flat(side, &p),
        Some((roll, pitch)) => model.leg_ik_tilted(side, &p, roll, pitch),
    };
    let joints = Joint::leg(side);
    match result {
        Ok(q) => {
            if as_json {
                let angles: Map<String, Value> =
                    joints.iter().zip(q).map(|(j, a)| (j.name().to_string(), json!(a))).collect();
                println!("{}", json!({ "leg": side.name(), "angles": angles, "q": q }));
            } else {
                for (j, a) in joints.iter().zip(q) {
                    println!("{:<14} {:>10.6} rad {:>9.3}°", j.name(), a, a.to_degrees());
                }
            }
            Ok(())
        }
        Err(e) => {
            if as_json {
                println!("{}", json!({ "leg": side.name(), "error": e.to_string() }));
            }
            Err(anyhow::Error::new(e).context(format!("{} leg cannot reach {foot}", side.name())))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;
    use std::path::Path;

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(subcommand)]
        top: Top,
    }

    #[derive(Debug, clap::Subcommand)]
    enum Top {
        Model(ModelArgs),
    }

    fn parse(args: &[&str]) -> ModelArgs {
        let Top::Model(m) = Cli::try_parse_from(std::iter::once("humanoid").chain(args.iter().copied()))
            .unwrap_or_else(|e| panic!("{args:?}: {e}"))
            .top;
        m
    }

    #[test]
    fn cli_parses_every_subcommand() {
        let a = parse(&["model", "ik", "--leg", "right", "--foot", "-0.01,-0.04,-0.2,0.1,-0.05", "--json"]);
        assert!(
            matches!(&a.command, ModelCommand::Ik { leg, foot, json: true } if leg == "right" && foot.starts_with("-0.01"))
        );
        let a = parse(&["model", "--config", "/tmp/x.toml", "fk", "--q", "{\"head_pan\": 0.1}"]);
        assert_eq!(a.config.as_deref(), Some(Path::new("/tmp/x.toml")));
        let a = parse(&["model", "urdf", "--config", "y.toml"]);
        assert_eq!(a.config.as_deref(), Some(Path::new("y.toml")));
        assert!(matches!(parse(&["model", "mjcf"]).command, ModelCommand::Mjcf));
        assert!(Cli::try_parse_from(["humanoid", "model", "ik", "--leg", "middle", "--foot", "0,0,0"]).is_err());
    }

    #[test]
    fn joints_and_foot_targets_are_validated() {
        let q = parse_q(r#"{"l_knee_pitch": 0.5, "head_tilt": -0.2}"#).unwrap();
        assert_eq!(q[Joint::LKneePitch], 0.5);
        assert_eq!(q[Joint::HeadTilt], -0.2);
        assert_eq!(q[Joint::LHipRoll], 0.0);
        assert!(parse_q(r#"{"l_hip_yaw": 0.1}"#).unwrap_err().to_string().contains("l_hip_yaw"));
        assert!(parse_q(r#"{"l_knee_pitch": "x"}"#).is_err());
        assert!(parse_q("[1, 2]").is_err());
        assert!(parse_q("not json").is_err());
        let (p, tilt) = parse_foot("0.01, 0.04, -0.2").unwrap();
        assert_eq!((p.x, p.y, p.z, tilt), (0.01, 0.04, -0.2, None));
        assert_eq!(parse_foot("0,0,-0.2,0.1,-0.05").unwrap().1, Some((0.1, -0.05)));
        for bad in ["0,0", "0,0,0,1", "a,0,0", "0,0,nan", "0,0,inf"] {
            assert!(parse_foot(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn the_default_model_is_found_and_commands_run() {
        let run_ok = |args: &[&str]| run(&parse(args)).unwrap_or_else(|e| panic!("{args:?}: {e:#}"));
        run_ok(&["model", "fk", "--q", "{\"l_knee_pitch\": 0.5}", "--json"]);
        run_ok(&["model", "ik", "--leg", "left", "--foot", "0.01,0.045,-0.22", "--json"]);
        run_ok(&["model", "ik", "--leg", "right", "--foot", "0.0,-0.04,-0.22,0.1,0.05"]);
        let e = run(&parse(&["model", "ik", "--leg", "left", "--foot", "0,0.04,-0.6"])).unwrap_err();
        assert!(format!("{e:#}").contains("out of reach"), "{e:#}");
        let e = run(&parse(&["model", "--config", "/nonexistent/robot.toml", "urdf"])).unwrap_err();
        assert!(format!("{e:#}").contains("/nonexistent/robot.toml"), "{e:#}");
    }
}
