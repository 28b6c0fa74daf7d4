//! A capture-point (DCM) feedback on the ZMP preview gait from measured data only — the IMU's attitude and rate
//! and the COM height from the servos' present positions — corrected with the ankles. **Experimental and off by
//! default** (`[stabilizer] enabled = false`): on `humanoid walk --sim --physics --sweep` it has not yet shown a
//! gain over the walk without it (README, "Physics in the loop": the measured push curves), so it is there to be tuned with the
//! sweep, not relied on.
//!
//! The model: the body is an inverted pendulum over its stance foot, `ξ = c + ċ/ω`, `ξ̇ = ω(ξ − p)`, `ω = √(g/z)`. The
//! COM's deviation from the gait's plan is read as the body's lean: `e = z·(sin pitch, −sin roll)` from the IMU's
//! attitude (yaw ignored), `z` the COM's height over the stance sole from the measured joints; its rate is the
//! filtered difference. The ZMP that returns a DCM error `e_ξ` at rate `k` is `Δp = (1 + k/ω)·e_ξ` (Englsberger
//! 2015); on position servos with no force sensing at the feet (so not Kajita's 2010 ankle damping, which closes on
//! an F/T sensor's ZMP) the stance sole is commanded tilted by `ankle_gain · Δp` — toe down to move the centre of
//! pressure forward, the outer edge down to move it out — and the legs' IK turns that into joint targets.
//!
//! The floor (`attitude_gain`): a lean the stance soles' tilt does not return is read as the floor's tilt and
//! integrated into every sole's tilt (the swing foot's too, and its height by the floor's rise), so on a slope the
//! pelvis comes upright and the soles lie on the floor; the lean is low-passed over more than a gait cycle while
//! walking (the walk's own ±5° sway is not a floor) and learnt fast while the feet stand. Measured on
//! `config/sweep.toml` (docs/walking.md) it does not yet pay: 49 % of the sweep's walks against 94 % without the
//! stabiliser, with one of the three worlds lost; the slope it was built for is walked by the slower default
//! gait without it.
//!
//! What was tried and taken out (README): the COM's deviation from the legs' forward kinematics relative to the
//! stance foot jumps at every touchdown by the landing error the servos' lag leaves (1–2 cm), and feedback on it
//! drove the walk into the floor at every gain tried; pelvis (COM) shifts of 0.1–0.3 per metre of ZMP shift made
//! every walk fall; a foothold moved by the capture point without a foot-relative estimate never closes the loop.

use kinematics::{JointVector, RobotModel, Side};
use nalgebra::{UnitQuaternion, Vector2};
use serde::{Deserialize, Serialize};

use crate::GaitError;
use crate::generator::GaitTick;
use crate::plan::{Support, side_index};
use crate::preview::GRAVITY;

/// `[stabilizer]` of `config/gait.toml`. A missing section is off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StabilizerConfig {
    pub enabled: bool,
    /// Convergence rate `k` of the DCM error [1/s]: the ZMP shift is `(1 + k/ω)·e_ξ`.
    pub dcm_gain: f64,
    /// Stance-sole tilt per metre of ZMP shift [rad/m].
    pub ankle_gain: f64,
    /// Largest stance-sole tilt [rad].
    pub max_ankle_tilt: f64,
    /// Low-pass time constant of the DCM's rate term [s].
    pub velocity_filter_s: f64,
    /// Rate at which the floor's tilt under the feet is learnt from the body's lean [1/s]: the soles' tilt
    /// relative to the pelvis integrates `attitude_gain × lean`, so the pelvis is brought upright on a slope
    /// and the soles lie on it (0: off).
    pub attitude_gain: f64,
    /// Largest floor tilt the soles follow [rad] (the integrator stops there).
    pub max_floor_tilt: f64,
    /// Low-pass time constant of the lean before it is integrated [s]: longer than a gait cycle, so the walk's own
    /// sway (±5° at the step rate) is not read as a floor.
    pub attitude_filter_s: f64,
    /// The same two while the feet stand still (before the first step and after the last, no sway to filter
    /// out): the floor is learnt within the start's stand, before a step depends on it [1/s], [s].
    pub standing_attitude_gain: f64,
    pub standing_filter_s: f64,
}

impl Default for StabilizerConfig {
    fn default() -> Self {
        StabilizerConfig {
            enabled: false,
            dcm_gain: 2.0,
            ankle_gain: 0.5,
            max_ankle_tilt: 0.1,
            velocity_filter_s: 0.03,
            attitude_gain: 0.0,
            max_floor_tilt: 0.1,
            attitude_filter_s: 1.0,
            standing_attitude_gain: 4.0,
            standing_filter_s: 0.1,
        }
    }
}

impl StabilizerConfig {
    /// Range checks; the error names the key.
    pub fn validate(&self) -> Result<(), GaitError> {
        let range = |key: &'static str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(GaitError::Invalid { key, value: v, reason: format!("must be {lo}..={hi}") })
            }
        };
        range("stabilizer.dcm_gain", self.dcm_gain, 0.0, 50.0)?;
        range("stabilizer.ankle_gain", self.ankle_gain, 0.0, 20.0)?;
        range("stabilizer.max_ankle_tilt", self.max_ankle_tilt, 0.0, 0.4)?;
        range("stabilizer.velocity_filter_s", self.velocity_filter_s, 0.0, 0.5)?;
        range("stabilizer.attitude_gain", self.attitude_gain, 0.0, 20.0)?;
        range("stabilizer.max_floor_tilt", self.max_floor_tilt, 0.0, 0.3)?;
        range("stabilizer.attitude_filter_s", self.attitude_filter_s, 0.0, 10.0)?;
        range("stabilizer.standing_attitude_gain", self.standing_attitude_gain, 0.0, 20.0)?;
        range("stabilizer.standing_filter_s", self.standing_filter_s, 0.0, 10.0)?;
        Ok(())
    }
}

/// What the stabiliser measured and did on one tick.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct StabilizerState {
    /// COM deviation read from the lean [m] (x, y).
    pub com_error: [f64; 2],
    /// DCM error [m].
    pub dcm_error: [f64; 2],
    /// ZMP shift asked for [m].
    pub zmp_shift: [f64; 2],
    /// Stance-sole tilt commanded [rad] (roll, pitch), the floor's included.
    pub ankle_tilt: [f64; 2],
    /// The floor's tilt learnt from the lean [rad] (roll, pitch): every sole, stance or swing, is tilted by it.
    pub floor_tilt: [f64; 2],
}

/// See the module docs. One per walk; `apply` every tick in order.
#[derive(Debug, Clone)]
pub struct Stabilizer {
    cfg: StabilizerConfig,
    model: RobotModel,
    prev_error: Option<Vector2<f64>>,
    velocity: Vector2<f64>,
    /// (roll, pitch) of the floor relative to an upright pelvis [rad].
    floor: Vector2<f64>,
    /// The low-passed lean (roll, pitch) [rad].
    lean: Option<Vector2<f64>>,
    state: StabilizerState,
}

impl Stabilizer {
    pub fn new(cfg: &StabilizerConfig, model: &RobotModel) -> Stabilizer {
        Stabilizer {
            cfg: cfg.clone(),
            model: model.clone(),
            prev_error: None,
            velocity: Vector2::zeros(),
            floor: Vector2::zeros(),
            lean: None,
            state: StabilizerState::default(),
        }
    }

    pub fn config(&self) -> &StabilizerConfig {
        &self.cfg
    }

    /// The last tick's measurements and corrections.
    pub fn state(&self) -> &StabilizerState {
        &self.state
    }

    /// The gait's `tick` with its stance sole(s) tilted from the measured joints `q_meas` and the IMU's attitude
    /// `r_world_base`, `dt` after the previous call. An IK failure (a tilt out of the legs' reach) returns the
    /// error and leaves the state as it was: the caller sends the gait's own targets.
    pub fn apply(
        &mut self,
        tick: &GaitTick,
        q_meas: &JointVector,
        r_world_base: &UnitQuaternion<f64>,
        dt: f64,
    ) -> Result<GaitTick, GaitError> {
        let c = &self.cfg;
        let (roll, pitch) = kinematics::roll_pitch(r_world_base);
        let stance = match tick.support {
            Support::Right => Side::Right,
            // In double support the left sole stands for both (they are on one floor).
            Support::Left | Support::Double => Side::Left,
        };
        let com_b = self.model.com(q_meas);
        let foot_b = self.model.t_base_foot(stance, q_meas).translation.vector;
        let r = UnitQuaternion::from_euler_angles(roll, pitch, 0.0);
        let height = (r * (com_b - foot_b)).z.max(0.05);
        let error = Vector2::new(height * pitch.sin(), -height * roll.sin());
        let dt = if dt.is_finite() && dt > 0.0 { dt } else { 0.01 };
        let raw_velocity = self.prev_error.map_or(Vector2::zeros(), |p| (error - p) / dt);
        let velocity = self.velocity + (raw_velocity - self.velocity) * (dt / (c.velocity_filter_s + dt));
        let omega = (GRAVITY / height).sqrt();
        let dcm = error + velocity / omega;
        let shift = dcm * (1.0 + c.dcm_gain / omega);
        let clamp = |v: f64| v.clamp(-c.max_ankle_tilt, c.max_ankle_tilt);
        let (dcm_roll, dcm_pitch) = (clamp(-c.ankle_gain * shift.y), clamp(c.ankle_gain * shift.x));
        // The floor: a lean the soles' tilt does not return is the floor's tilt (or a bias of the body's own); the
        // integral brings the pelvis upright and lays the soles on the floor, and stops at its bound.
        let max_floor = c.max_floor_tilt;
        let raw_lean = Vector2::new(roll, pitch);
        let (gain, filter_s) = match tick.step {
            None if c.attitude_gain > 0.0 => (c.standing_attitude_gain, c.standing_filter_s),
            _ => (c.attitude_gain, c.attitude_filter_s),
        };
        let lean = self.lean.map_or(raw_lean, |l| l + (raw_lean - l) * (dt / (filter_s + dt)));
        self.lean = Some(lean);
        let floor =
            (self.floor + lean * (gain * dt)).map(|v| if v.is_finite() { v.clamp(-max_floor, max_floor) } else { 0.0 });
        let mut out = tick.clone();
        for side in Side::BOTH {
            let on_floor = match tick.support {
                Support::Double => true,
                Support::Left => side == Side::Left,
                Support::Right => side == Side::Right,
            };
            let (tilt_roll, tilt_pitch) =
                if on_floor { (floor.x + dcm_roll, floor.y + dcm_pitch) } else { (floor.x, floor.y) };
            let mut foot = tick.feet[side_index(side)] - tick.pelvis;
            // On the tilted floor the foot lies higher or lower by the floor's rise between the pelvis and it: the
            // pelvis keeps its planned height over the floor beneath it.
            foot.z += -floor.y.tan() * foot.x + floor.x.tan() * foot.y;
            let leg = self
                .model
                .leg_ik_tilted(side, &foot, tilt_roll, tilt_pitch)
                .map_err(|source| GaitError::Ik { t: tick.t, source })?;
            out.q.set_leg(side, leg);
        }
        self.floor = floor;
        self.prev_error = Some(error);
        self.velocity = velocity;
        self.state = StabilizerState {
            com_error: [error.x, error.y],
            dcm_error: [dcm.x, dcm.y],
            zmp_shift: [shift.x, shift.y],
            ankle_tilt: [floor.x + dcm_roll, floor.y + dcm_pitch],
            floor_tilt: [floor.x, floor.y],
        };
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{GaitConfig, GaitGenerator};

    fn a_tick() -> (RobotModel, GaitTick) {
        let model = kinematics::default_model().unwrap();
        let mut g = GaitGenerator::new(&model, &GaitConfig::default()).unwrap();
        let tick = g.next_tick().unwrap().unwrap();
        (model, tick)
    }

    #[test]
    fn upright_and_still_changes_nothing_and_a_lean_tilts_the_soles_against_it() {
        let (model, tick) = a_tick();
        let cfg = StabilizerConfig { enabled: true, ankle_gain: 1.0, ..Default::default() };
        let mut st = Stabilizer::new(&cfg, &model);
        let out = st.apply(&tick, &tick.q, &UnitQuaternion::identity(), 0.01).unwrap();
        for j in kinematics::Joint::ALL {
            assert!((out.q[j] - tick.q[j]).abs() < 1e-9, "{j:?}");
        }
        // Leaning forward (pitch > 0: the top goes to +x): the DCM is ahead, the soles go toe down (pitch > 0).
        let lean = UnitQuaternion::from_euler_angles(0.0, 0.05, 0.0);
        let mut st = Stabilizer::new(&cfg, &model);
        st.apply(&tick, &tick.q, &lean, 0.01).unwrap();
        let s = st.state();
        assert!(s.dcm_error[0] > 0.01 && s.ankle_tilt[1] > 0.0, "{s:?}");
        // Leaning right (roll > 0): the DCM is to the right (−y), the soles' right edges go down (roll > 0).
        let lean = UnitQuaternion::from_euler_angles(0.05, 0.0, 0.0);
        let mut st = Stabilizer::new(&cfg, &model);
        st.apply(&tick, &tick.q, &lean, 0.01).unwrap();
        let s = st.state();
        assert!(s.dcm_error[1] < -0.01 && s.ankle_tilt[0] > 0.0, "{s:?}");
        // The tilt is bounded, and the bound is checked.
        let mut st = Stabilizer::new(&StabilizerConfig { ankle_gain: 20.0, ..cfg.clone() }, &model);
        st.apply(&tick, &tick.q, &UnitQuaternion::from_euler_angles(0.3, 0.0, 0.0), 0.01).unwrap();
        assert!((st.state().ankle_tilt[0] - cfg.max_ankle_tilt).abs() < 1e-12);
        assert!(StabilizerConfig { max_ankle_tilt: 1.0, ..cfg }.validate().is_err());
    }

    #[test]
    fn a_standing_lean_is_learnt_as_the_floor_and_the_walks_own_sway_is_not() {
        let model = kinematics::default_model().unwrap();
        let cfg = StabilizerConfig { enabled: true, ankle_gain: 0.0, attitude_gain: 0.3, ..Default::default() };
        let mut g = GaitGenerator::new(&model, &GaitConfig::default()).unwrap();
        let ticks: Vec<GaitTick> = std::iter::from_fn(|| g.next_tick().unwrap()).collect();
        let standing: Vec<&GaitTick> = ticks.iter().filter(|t| t.step.is_none()).take(80).collect();
        assert!(standing.len() == 80, "the walk starts with a stand");
        // A 3° floor falling away to the left (+y) leans the body left (roll < 0) until the soles lie on it.
        let slope = 3f64.to_radians();
        let mut st = Stabilizer::new(&cfg, &model);
        for t in &standing {
            st.apply(t, &t.q, &UnitQuaternion::from_euler_angles(-slope, 0.0, 0.0), 0.01).unwrap();
        }
        let floor = st.state().floor_tilt;
        // Within the start's 0.8 s the integral has gone the right way by more than the slope (the body, held by
        // nothing here, keeps leaning) and stays within its bound.
        assert!(floor[0] < -slope && floor[0] >= -cfg.max_floor_tilt, "{floor:?}");
        assert!(floor[1].abs() < 1e-9, "{floor:?}");
        // Every sole follows it, the swinging one too: the legs' roll targets differ from the gait's.
        let t = ticks.iter().find(|t| t.support == Support::Left && t.step.is_some()).unwrap();
        let out = st.apply(t, &t.q, &UnitQuaternion::from_euler_angles(-slope, 0.0, 0.0), 0.01).unwrap();
        for side in Side::BOTH {
            let ankle_roll = kinematics::Joint::leg(side)[4];
            assert!((out.q[ankle_roll] - t.q[ankle_roll]).abs() > 0.02, "{side:?}");
        }
        // The stand upright, then a sway of ±5° at the step rate (one period left, one right) with no mean lean:
        // the floor moves by less than 0.5°.
        let period = GaitConfig::default().walk.period;
        let mut st = Stabilizer::new(&cfg, &model);
        let walking = ticks.iter().position(|t| t.step.is_some()).unwrap();
        for t in ticks.iter().take(walking + 400) {
            let sway =
                if t.step.is_some() { 5f64.to_radians() * (std::f64::consts::PI * t.t / period).sin() } else { 0.0 };
            st.apply(t, &t.q, &UnitQuaternion::from_euler_angles(sway, 0.0, 0.0), 0.01).unwrap();
        }
        assert!(st.state().floor_tilt[0].abs() < 0.5f64.to_radians(), "{:?}", st.state());
        assert!(StabilizerConfig { attitude_gain: -1.0, ..cfg }.validate().is_err());
    }
}
