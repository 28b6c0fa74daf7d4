//! `config/physics.toml`: the rigid-body world, contacts, what counts as a fall, the IMU's seed.

use std::path::Path;

use kinematics::Joint;
use serde::{Deserialize, Serialize};

use super::PhysicsError;

/// The world: step, gravity, solver.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    /// Physics step [s], 0.1–2 ms. The servos' firmware loop runs every min(dt, 1 ms); with a 2 ms step it runs
    /// twice a step on the same shaft reading (cheaper, slightly less faithful).
    pub dt: f64,
    /// [m/s²], along −z.
    pub gravity: f64,
    /// Solver iterations a step (rapier's substeps: each re-solves the multibody's dynamics, the main cost).
    pub solver_iterations: usize,
    /// Gauss-Seidel passes over the contact and friction constraints in each solver iteration (cheap).
    pub pgs_iterations: usize,
    /// rapier's length unit [m]: the scale of its tolerances (allowed penetration ≈ 1e-3 × this).
    pub length_unit: f64,
    /// Joints held rigid at their start angle (`"arms"`, `"head"` or joint names): a smaller multibody, much cheaper
    /// to step (the mass matrix grows with dofs × links). Their servos still answer on the bus, on an unloaded rotor.
    pub weld: Vec<String>,
}

impl WorldConfig {
    /// The joints `weld` names; the error names the key and the unknown entry.
    pub fn welded_joints(&self) -> Result<Vec<Joint>, (&'static str, String)> {
        use Joint::*;
        let mut out: Vec<Joint> = Vec::new();
        for name in &self.weld {
            let group: Vec<Joint> = match name.as_str() {
                "arms" => vec![LShoulderPitch, LShoulderRoll, LElbow, RShoulderPitch, RShoulderRoll, RElbow],
                "head" => vec![HeadPan, HeadTilt],
                other => match Joint::from_name(other) {
                    Some(j) => vec![j],
                    None => {
                        return Err((
                            "world.weld",
                            format!("`{other}` is neither \"arms\", \"head\" nor a joint name"),
                        ));
                    }
                },
            };
            for j in group {
                if !out.contains(&j) {
                    out.push(j);
                }
            }
        }
        Ok(out)
    }
}

impl Default for WorldConfig {
    fn default() -> Self {
        WorldConfig {
            dt: 2e-3,
            gravity: 9.80665,
            solver_iterations: 2,
            pgs_iterations: 4,
            length_unit: 0.1,
            weld: vec!["arms".into(), "head".into()],
        }
    }
}

/// Contacts between the robot's boxes and the floor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactConfig {
    /// Coulomb friction coefficient (the same on robot and floor; MuJoCo's export uses 0.8 too).
    pub friction: f64,
    /// Bounciness of every contact.
    pub restitution: f64,
    /// Only the feet touch the floor (cheaper); otherwise every link's box does, so a fall lands on the torso.
    pub feet_only: bool,
}

impl Default for ContactConfig {
    fn default() -> Self {
        ContactConfig { friction: 0.8, restitution: 0.0, feet_only: false }
    }
}

/// When the robot has fallen.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FallConfig {
    /// Pelvis origin below this height above the floor [m] (it walks at ≈0.215 m).
    pub min_pelvis_height: f64,
    /// Torso tilt from upright above this [deg].
    pub max_tilt_deg: f64,
}

impl Default for FallConfig {
    fn default() -> Self {
        FallConfig { min_pelvis_height: 0.14, max_tilt_deg: 30.0 }
    }
}

/// The robot's start.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StartConfig {
    /// Gap between the lowest sole and the floor at t = 0 [m].
    pub clearance: f64,
}

impl Default for StartConfig {
    fn default() -> Self {
        StartConfig { clearance: 0.0005 }
    }
}

/// The whole physics configuration. `Default` is `config/physics.toml`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PhysicsConfig {
    pub world: WorldConfig,
    pub contact: ContactConfig,
    pub fall: FallConfig,
    pub start: StartConfig,
    /// Seed of the IMU's noise and biases.
    pub imu_seed: u64,
}

impl PhysicsConfig {
    pub fn load(path: &Path) -> Result<PhysicsConfig, PhysicsError> {
        let text = std::fs::read_to_string(path).map_err(|e| PhysicsError::Config {
            path: path.display().to_string(),
            key: String::new(),
            reason: e.to_string(),
        })?;
        Self::from_toml_str(&text, path)
    }

    pub fn from_toml_str(text: &str, path: &Path) -> Result<PhysicsConfig, PhysicsError> {
        let cfg: PhysicsConfig = crate::from_toml_at(text).map_err(|(key, reason)| PhysicsError::Config {
            path: path.display().to_string(),
            key,
            reason,
        })?;
        cfg.validate().map_err(|(key, reason)| PhysicsError::Config {
            path: path.display().to_string(),
            key: key.to_string(),
            reason,
        })?;
        Ok(cfg)
    }

    /// Every value checked; the error names the key.
    pub fn validate(&self) -> Result<(), (&'static str, String)> {
        let range = |key: &'static str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err((key, format!("{v} is outside {lo}..={hi}")))
            }
        };
        range("world.dt", self.world.dt, 1e-4, 2e-3)?;
        range("world.gravity", self.world.gravity, 0.0, 30.0)?;
        range("world.length_unit", self.world.length_unit, 1e-3, 10.0)?;
        if !(1..=100).contains(&self.world.solver_iterations) {
            return Err(("world.solver_iterations", format!("{} is outside 1..=100", self.world.solver_iterations)));
        }
        if !(1..=100).contains(&self.world.pgs_iterations) {
            return Err(("world.pgs_iterations", format!("{} is outside 1..=100", self.world.pgs_iterations)));
        }
        self.world.welded_joints()?;
        range("contact.friction", self.contact.friction, 0.0, 5.0)?;
        range("contact.restitution", self.contact.restitution, 0.0, 1.0)?;
        range("fall.min_pelvis_height", self.fall.min_pelvis_height, 0.0, 1.0)?;
        range("fall.max_tilt_deg", self.fall.max_tilt_deg, 1.0, 90.0)?;
        range("start.clearance", self.start.clearance, 0.0, 0.1)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_errors_name_the_source_key_and_line() {
        let p = Path::new("physics.toml");
        let e = PhysicsConfig::from_toml_str("imu_seed = 7\n[world]\ndt = \"fast\"\n", p).unwrap_err().to_string();
        assert_eq!(e, "physics.toml: `world.dt`: invalid type: string \"fast\", expected f64 (line 3, column 6)");
        let e = PhysicsConfig::from_toml_str("[contact]\nfriction = 0.8\nfricton = 0.9\n", p).unwrap_err().to_string();
        assert!(e.starts_with("physics.toml: `contact`: unknown field `fricton`, expected one of"), "{e}");
        assert!(e.ends_with("(line 3, column 1)"), "{e}");
        // The shipped file loads.
        let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/physics.toml");
        PhysicsConfig::load(&shipped).expect("config/physics.toml loads");
    }
}
