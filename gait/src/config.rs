//! `config/gait.toml` as a typed, validated struct. Every check names its key, so a bad file or flag is refused with
//! a message that says what to change.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::GaitError;

/// The shipped defaults, `config/gait.toml`, as text.
pub const DEFAULT_GAIT_TOML: &str = include_str!("../../config/gait.toml");

/// Which COM trajectory drives the walk.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GaitKind {
    /// ZMP preview control on the cart-table model (Kajita 2003).
    Preview,
    /// The humanoid paper's gait (§4.2): ZMP taken as the COM projection (Eq. 29), sinusoidal lateral sway.
    Baseline,
}

/// Swing-foot trajectory shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SwingProfile {
    /// Quintic progress (zero velocity and acceleration at lift-off and touch-down) and a smooth `τ³(1−τ)³` height.
    Quintic,
    /// The paper's sinusoidal profile: cycloid progress `τ − sin(2πτ)/2π`, height `(1 − cos 2πτ)/2`.
    Sinusoid,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WalkConfig {
    pub gait: GaitKind,
    pub steps: u32,
    pub step_length: f64,
    /// Left foot's step length [m] where it differs from `step_length`: unequal lengths curve the walk (there is no
    /// hip yaw). `None` takes `step_length`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step_length_left: Option<f64>,
    /// Right foot's step length [m]; as `step_length_left`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub step_length_right: Option<f64>,
    pub step_width: f64,
    pub period: f64,
    pub double_support_ratio: f64,
    pub step_height: f64,
    pub swing_profile: SwingProfile,
    pub start_duration: f64,
    pub stop_duration: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BodyConfig {
    pub pelvis_height: f64,
    pub arm_swing: f64,
    pub shoulder_roll: f64,
    pub elbow: f64,
    pub head_pan: f64,
    pub head_tilt: f64,
    /// Head pan sweep about `head_pan` [rad]; 0 holds the head.
    #[serde(default)]
    pub head_pan_amplitude: f64,
    /// Period of the head pan sweep [s].
    #[serde(default = "default_head_pan_period")]
    pub head_pan_period: f64,
}

fn default_head_pan_period() -> f64 {
    4.0
}

impl WalkConfig {
    /// Step lengths `[left, right]` [m]: how far each foot advances per step (its swings cover twice this, the first
    /// once). The feet keep the body's heading whatever the lengths: the plan stays straight-footed.
    pub fn step_lengths(&self) -> [f64; 2] {
        [self.step_length_left.unwrap_or(self.step_length), self.step_length_right.unwrap_or(self.step_length)]
    }
}

impl BodyConfig {
    /// Head targets `(pan, tilt)` at walk time `t` [s] of a walk lasting `duration` [s]: held at `head_pan`/`head_tilt`,
    /// or a pan sweep `head_pan + A·sin(2πt/T)·sin(πt/duration)` that starts and ends at `head_pan` at rest.
    pub fn head_at(&self, t: f64, duration: f64) -> (f64, f64) {
        if self.head_pan_amplitude == 0.0 || duration <= 0.0 {
            return (self.head_pan, self.head_tilt);
        }
        let tau = std::f64::consts::TAU;
        let s =
            (tau * t / self.head_pan_period).sin() * (std::f64::consts::PI * t.clamp(0.0, duration) / duration).sin();
        (self.head_pan + self.head_pan_amplitude * s, self.head_tilt)
    }

    /// Bound on the head pan speed of the sweep over a walk lasting `duration` [rad/s].
    pub fn head_pan_peak_speed(&self, duration: f64) -> f64 {
        let a = self.head_pan_amplitude.abs();
        if a == 0.0 {
            return 0.0;
        }
        a * (std::f64::consts::TAU / self.head_pan_period + std::f64::consts::PI / duration.max(1e-9))
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PreviewConfig {
    pub control_rate_hz: f64,
    pub horizon: f64,
    pub qe: f64,
    pub r: f64,
    pub zmp_offset_x: f64,
    pub zmp_offset_y: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BaselineConfig {
    pub sway_amplitude: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LimitsConfig {
    pub max_joint_speed: f64,
    pub min_zmp_ref_margin: f64,
}

/// The whole gait configuration (`config/gait.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaitConfig {
    pub walk: WalkConfig,
    pub body: BodyConfig,
    pub preview: PreviewConfig,
    pub baseline: BaselineConfig,
    pub limits: LimitsConfig,
    /// Closed-loop additions (gyro feedback, servo lag feed-forward) for whoever runs the gait against a robot;
    /// the generator itself ignores them. Optional: absent = off.
    #[serde(default)]
    pub balance: crate::balance::BalanceConfig,
    /// The DCM stabiliser (measured COM and IMU attitude to the ankles, the pelvis and the footholds); absent = off.
    #[serde(default)]
    pub stabilizer: crate::stabilizer::StabilizerConfig,
}

impl Default for GaitConfig {
    fn default() -> Self {
        // The shipped file is compiled in and checked by a unit test.
        GaitConfig::from_toml_str(DEFAULT_GAIT_TOML).expect("config/gait.toml is valid")
    }
}

/// Deserializes TOML text; a failure reads "key `a.b`: <what serde says> (line L, column C)", an unknown field named
/// with the table it is in as the key.
fn from_toml<'de, T: Deserialize<'de>>(text: &'de str) -> Result<T, String> {
    let at = |e: &toml::de::Error| match e.span().and_then(|s| text.get(..s.start)) {
        Some(before) => {
            let column = before.chars().rev().take_while(|&c| c != '\n').count() + 1;
            format!(" (line {}, column {column})", before.matches('\n').count() + 1)
        }
        None => String::new(),
    };
    let de = toml::Deserializer::parse(text).map_err(|e| format!("{}{}", e.message(), at(&e)))?;
    serde_path_to_error::deserialize(de).map_err(|e| {
        let path = e.path().to_string();
        let e = e.into_inner();
        let unknown = e.message().strip_prefix("unknown field `").and_then(|m| m.split('`').next());
        let key = match unknown.and_then(|field| path.strip_suffix(field)) {
            Some(table) if table.is_empty() || table.ends_with('.') => table.trim_end_matches('.'),
            _ => path.as_str(),
        };
        let key = if key.is_empty() || key == "." { String::new() } else { format!("key `{key}`: ") };
        format!("{key}{}{}", e.message(), at(&e))
    })
}

fn check(key: &'static str, value: f64, ok: bool, reason: &str) -> Result<(), GaitError> {
    if !value.is_finite() {
        return Err(GaitError::Invalid { key, value, reason: "must be a finite number".into() });
    }
    if !ok {
        return Err(GaitError::Invalid { key, value, reason: reason.into() });
    }
    Ok(())
}

impl GaitConfig {
    pub fn load(path: &Path) -> Result<GaitConfig, GaitError> {
        let s = std::fs::read_to_string(path).map_err(|source| GaitError::Io { path: path.into(), source })?;
        GaitConfig::parse(&s, path)
    }

    /// Parses and validates TOML text (errors call it `<toml>`).
    pub fn from_toml_str(s: &str) -> Result<GaitConfig, GaitError> {
        GaitConfig::parse(s, Path::new("<toml>"))
    }

    /// [`GaitConfig::from_toml_str`] whose errors name `source` (the file or built-in config the text came from).
    pub fn from_toml_named(s: &str, source: &Path) -> Result<GaitConfig, GaitError> {
        GaitConfig::parse(s, source)
    }

    fn parse(s: &str, source: &Path) -> Result<GaitConfig, GaitError> {
        let c: GaitConfig = from_toml(s).map_err(|message| GaitError::Parse { path: source.into(), message })?;
        c.validate()?;
        Ok(c)
    }

    /// Range checks of each value on its own; what needs the robot model (reach, servo speed, ZMP inside the feet) is
    /// checked when a [`crate::GaitGenerator`] is built.
    pub fn validate(&self) -> Result<(), GaitError> {
        self.balance.validate()?;
        self.stabilizer.validate()?;
        let w = &self.walk;
        if w.steps == 0 || w.steps > 1000 {
            return Err(GaitError::Invalid {
                key: "walk.steps",
                value: w.steps as f64,
                reason: "must be 1..=1000".into(),
            });
        }
        check("walk.step_length", w.step_length, (-0.2..=0.2).contains(&w.step_length), "must be within ±0.2 m")?;
        let [left, right] = w.step_lengths();
        for (key, v) in [("walk.step_length_left", left), ("walk.step_length_right", right)] {
            check(key, v, (-0.2..=0.2).contains(&v), "must be within ±0.2 m")?;
        }
        // Without hip yaw the robot cannot rotate on the spot: opposite step lengths (one foot forward, the other
        // back) or one foot standing still while the other walks would be a turn in place, and are refused.
        if left != right && left * right <= 0.0 {
            let (key, value) = if right == 0.0 || left * right < 0.0 {
                ("walk.step_length_right", right)
            } else {
                ("walk.step_length_left", left)
            };
            return Err(GaitError::Invalid {
                key,
                value,
                reason: format!(
                    "with the other foot at {} m this turns in place, which needs hip yaw the robot lacks: curves come only from unequal step lengths of the same sign",
                    if key == "walk.step_length_right" { left } else { right }
                ),
            });
        }
        check("walk.step_width", w.step_width, (0.0..=0.3).contains(&w.step_width), "must be within 0..=0.3 m")?;
        check("walk.period", w.period, (0.05..=5.0).contains(&w.period), "must be within 0.05..=5 s")?;
        check(
            "walk.double_support_ratio",
            w.double_support_ratio,
            (0.05..=0.8).contains(&w.double_support_ratio),
            "must be within 0.05..=0.8",
        )?;
        check("walk.step_height", w.step_height, (0.0..=0.1).contains(&w.step_height), "must be within 0..=0.1 m")?;
        check("walk.start_duration", w.start_duration, (0.2..=10.0).contains(&w.start_duration), "must be 0.2..=10 s")?;
        check("walk.stop_duration", w.stop_duration, (0.2..=10.0).contains(&w.stop_duration), "must be 0.2..=10 s")?;
        let b = &self.body;
        check("body.pelvis_height", b.pelvis_height, b.pelvis_height > 0.05, "must be above 0.05 m")?;
        check("body.arm_swing", b.arm_swing, b.arm_swing.abs() <= 20.0, "must be within ±20 rad/m")?;
        check("body.shoulder_roll", b.shoulder_roll, b.shoulder_roll.abs() <= 1.5, "must be within ±1.5 rad")?;
        check("body.elbow", b.elbow, b.elbow.abs() <= 2.2, "must be within ±2.2 rad")?;
        check("body.head_pan", b.head_pan, b.head_pan.abs() <= 1.5, "must be within ±1.5 rad")?;
        check("body.head_tilt", b.head_tilt, b.head_tilt.abs() <= 1.0, "must be within ±1 rad")?;
        let a = b.head_pan_amplitude;
        check("body.head_pan_amplitude", a, (0.0..=1.5).contains(&a), "must be within 0..=1.5 rad")?;
        let tp = b.head_pan_period;
        check("body.head_pan_period", tp, (0.2..=60.0).contains(&tp), "must be within 0.2..=60 s")?;
        let p = &self.preview;
        check(
            "preview.control_rate_hz",
            p.control_rate_hz,
            (10.0..=1000.0).contains(&p.control_rate_hz),
            "must be 10..=1000 Hz",
        )?;
        check("preview.horizon", p.horizon, (0.1..=5.0).contains(&p.horizon), "must be 0.1..=5 s")?;
        check("preview.qe", p.qe, p.qe > 0.0, "must be positive")?;
        check("preview.r", p.r, p.r > 0.0, "must be positive")?;
        check("preview.zmp_offset_x", p.zmp_offset_x, p.zmp_offset_x.abs() <= 0.1, "must be within ±0.1 m")?;
        check("preview.zmp_offset_y", p.zmp_offset_y, p.zmp_offset_y.abs() <= 0.1, "must be within ±0.1 m")?;
        let s = self.baseline.sway_amplitude;
        check("baseline.sway_amplitude", s, (0.0..=0.2).contains(&s), "must be within 0..=0.2 m")?;
        let l = &self.limits;
        check("limits.max_joint_speed", l.max_joint_speed, l.max_joint_speed > 0.0, "must be positive")?;
        check(
            "limits.min_zmp_ref_margin",
            l.min_zmp_ref_margin,
            (0.0..=0.05).contains(&l.min_zmp_ref_margin),
            "must be within 0..=0.05 m",
        )?;
        Ok(())
    }

    /// Control period [s].
    pub fn dt(&self) -> f64 {
        1.0 / self.preview.control_rate_hz
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_config_loads() {
        let c = GaitConfig::from_toml_str(DEFAULT_GAIT_TOML).unwrap();
        assert_eq!(c.walk.gait, GaitKind::Preview);
        assert!((c.dt() - 0.01).abs() < 1e-12);
    }

    #[test]
    fn errors_name_the_key() {
        let bad = DEFAULT_GAIT_TOML.replace("period = 0.5 ", "period = -1.0 ");
        let e = GaitConfig::from_toml_str(&bad).unwrap_err().to_string();
        assert!(e.contains("walk.period"), "{e}");
        let bad = DEFAULT_GAIT_TOML.replace("qe = 1.0", "qe = 0.0");
        assert!(GaitConfig::from_toml_str(&bad).unwrap_err().to_string().contains("preview.qe"));
        let bad = DEFAULT_GAIT_TOML.replace("[walk]", "[walk]\nbogus = 1");
        assert!(matches!(GaitConfig::from_toml_str(&bad), Err(GaitError::Parse { .. })));
    }

    #[test]
    fn parse_errors_name_the_source_key_and_line() {
        let e = GaitConfig::from_toml_str("# gait\n[walk]\nsteps = \"many\"\n").unwrap_err().to_string();
        assert!(
            e.contains("<toml>: key `walk.steps`: invalid type: string \"many\", expected u32 (line 3, column 9)"),
            "{e}"
        );
        let e = GaitConfig::from_toml_str("[walk]\nstpes = 6\n").unwrap_err().to_string();
        assert!(e.contains("key `walk`: unknown field `stpes`, expected one of"), "{e}");
        assert!(e.contains("(line 2, column 1)"), "{e}");
        // Deeper tables and the file's path.
        let bad = DEFAULT_GAIT_TOML.replace("qe = 1.0", "qe = [1.0]");
        let e = GaitConfig::from_toml_str(&bad).unwrap_err().to_string();
        assert!(e.contains("key `preview.qe`: invalid type: sequence, expected f64 (line "), "{e}");
        let path = std::env::temp_dir().join(format!("gait-parse-{}.toml", std::process::id()));
        std::fs::write(&path, "[walk]\nsteps = \"many\"\n").unwrap();
        let e = GaitConfig::load(&path).unwrap_err().to_string();
        std::fs::remove_file(&path).unwrap();
        assert!(e.contains(&format!("{}: key `walk.steps`", path.display())), "{e}");
        assert_eq!(e.matches("walk.steps").count(), 1, "{e}");
    }
}
