//! The physical half of the virtual servo: parameters, the joint the motor drives, the target profile and the thermal
//! state. Pure functions of their inputs and `dt`; no registers, no protocol.

use serde::Deserialize;
use servo_ctl::table::RAD_PER_STEP;

/// Shortest control period accepted [s]; shorter ones only cost time.
const MIN_PERIOD: f64 = 1e-5;

/// `x` limited to `lo..=hi` without `f64::clamp`'s panic on NaN or `lo > hi` (params come from config files).
pub(crate) fn clampf(x: f64, lo: f64, hi: f64) -> f64 {
    x.max(lo).min(hi)
}

/// Physical parameters of one STS3215. `Default` is hardware.md's fit at 7.4 V (Rhoban's identification); the thermal
/// figures are not published and are plausible guesses (a stall at the torque limit overheats in about a minute).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServoParams {
    /// Torque constant [N·m/A] (output shaft, gear included).
    pub kt: f64,
    /// Winding resistance [Ω].
    pub resistance: f64,
    /// Supply voltage at start [V]; `VirtualServo::set_supply_voltage` changes it (sag injection).
    pub supply_voltage: f64,
    /// Voltage at which `stall_torque` is rated [V]; the torque limit scales with supply / nominal.
    pub nominal_voltage: f64,
    /// Rated stall torque at `nominal_voltage` [N·m]: 100 % of max_torque / torque_limit, and 100 % of present load.
    pub stall_torque: f64,
    /// Reflected rotor inertia at the output [kg·m²].
    pub armature: f64,
    /// Inertia of the light link of the default joint [kg·m²].
    pub link_inertia: f64,
    /// Coulomb friction [N·m].
    pub coulomb_friction: f64,
    /// Viscous friction [N·m·s/rad] (back-EMF damping is separate, from kt²/R).
    pub viscous_friction: f64,
    /// Slew limit of the firmware's target [steps/s]; also the speed used when goal_speed is 0.
    pub max_speed_steps: f64,
    /// Firmware P gain scaling: duty = p_coefficient · error_gain · error [rad].
    pub error_gain: f64,
    /// Largest PWM duty the firmware outputs.
    pub max_duty: f64,
    /// Thermal resistance winding -> ambient [K/W].
    pub thermal_resistance: f64,
    /// First-order thermal time constant [s].
    pub thermal_time_constant: f64,
    /// Ambient and initial temperature [°C].
    pub ambient_temperature: f64,
    /// Initial output shaft angle of the default joint [rad] (0 = raw encoder 0; default raw 2048).
    pub initial_angle: f64,
    /// Firmware control period [s], at most 1 ms; the model integrates on this fixed grid.
    pub control_period: f64,
}

impl Default for ServoParams {
    fn default() -> Self {
        Self {
            kt: 1.21,
            resistance: 2.68,
            supply_voltage: 7.4,
            nominal_voltage: 7.4,
            stall_torque: 1.9,
            armature: 0.028,
            link_inertia: 1e-4,
            coulomb_friction: 0.052,
            viscous_friction: 0.059,
            max_speed_steps: 3400.0,
            error_gain: 0.166,
            max_duty: 0.97,
            thermal_resistance: 10.0,
            thermal_time_constant: 60.0,
            ambient_temperature: 25.0,
            initial_angle: 2048.0 * RAD_PER_STEP,
            control_period: 1e-3,
        }
    }
}

/// A servo parameter that makes no physical sense.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ParamsError {
    #[error("servo parameter `{field}` = {value}: {why}")]
    Invalid { field: &'static str, value: f64, why: &'static str },
}

impl ServoParams {
    /// Checks every field; `VirtualServo::new` does not require it (it never panics), but config loaders should call it.
    pub fn validate(&self) -> Result<(), ParamsError> {
        let positive = [
            ("kt", self.kt),
            ("resistance", self.resistance),
            ("nominal_voltage", self.nominal_voltage),
            ("stall_torque", self.stall_torque),
            ("max_speed_steps", self.max_speed_steps),
            ("error_gain", self.error_gain),
            ("thermal_resistance", self.thermal_resistance),
            ("thermal_time_constant", self.thermal_time_constant),
        ];
        for (field, value) in positive {
            if !(value.is_finite() && value > 0.0) {
                return Err(ParamsError::Invalid { field, value, why: "must be a finite number > 0" });
            }
        }
        let non_negative = [
            ("supply_voltage", self.supply_voltage),
            ("armature", self.armature),
            ("link_inertia", self.link_inertia),
            ("coulomb_friction", self.coulomb_friction),
            ("viscous_friction", self.viscous_friction),
        ];
        for (field, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(ParamsError::Invalid { field, value, why: "must be a finite number >= 0" });
            }
        }
        if self.armature + self.link_inertia <= 0.0 {
            return Err(ParamsError::Invalid {
                field: "armature",
                value: self.armature,
                why: "armature + link_inertia must be > 0",
            });
        }
        if !(0.0..=1.0).contains(&self.max_duty) || self.max_duty == 0.0 {
            return Err(ParamsError::Invalid { field: "max_duty", value: self.max_duty, why: "must be in (0, 1]" });
        }
        if !(MIN_PERIOD..=1e-3).contains(&self.control_period) {
            let value = self.control_period;
            return Err(ParamsError::Invalid { field: "control_period", value, why: "must be in [1e-5, 1e-3] s" });
        }
        for (field, value) in [("ambient_temperature", self.ambient_temperature), ("initial_angle", self.initial_angle)]
        {
            if !value.is_finite() {
                return Err(ParamsError::Invalid { field, value, why: "must be finite" });
            }
        }
        Ok(())
    }

    /// The control period actually used: the configured one if sane, else 1 ms.
    pub(crate) fn period(&self) -> f64 {
        if (MIN_PERIOD..=1e-3).contains(&self.control_period) { self.control_period } else { 1e-3 }
    }
}

/// What the H-bridge does to the winding for one control period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MotorDrive {
    /// Torque off: the bridge is open, no current flows.
    Open,
    /// Damped: the winding is shorted, only the back-EMF current flows (braking −kt²/R·q̇).
    Shorted,
    /// Driven at `volts` (supply × duty), the current limited to ±`i_max` [A] (the torque limit).
    Driven { volts: f64, i_max: f64 },
}

impl MotorDrive {
    /// The winding current [A] at shaft velocity `v` [rad/s] for a motor of torque constant `kt` and resistance `r`:
    /// `i = (V − kt·q̇)/R`, clipped to the limit, so the torque `kt·i = kt·V/R − kt²/R·q̇`. Non-finite: 0.
    pub fn current(&self, kt: f64, r: f64, v: f64) -> f64 {
        let i = match *self {
            MotorDrive::Open => 0.0,
            MotorDrive::Shorted => -kt * v / r,
            MotorDrive::Driven { volts, i_max } => clampf((volts - kt * v) / r, -i_max, i_max),
        };
        if i.is_finite() { i } else { 0.0 }
    }
}

/// The seam for the physics: what the motor drives. Default: the servo's own rotor + a light link ([`RotorJoint`]).
pub trait JointModel: Send {
    /// Advance by dt under motor torque tau_motor [N·m]; external torque and friction are the model's business.
    fn step(&mut self, tau_motor: f64, dt: f64);
    /// One control period under the bridge state `drive` of a motor with torque constant `kt` [N·m/A] and winding
    /// resistance `r` [Ω]; returns the winding current [A] the period ran with. The default evaluates the current at
    /// the present velocity and integrates [`JointModel::step`] under `kt·i` (explicit). A rigid-body simulator
    /// overrides it to apply the back-EMF term implicitly inside its own step, and then reports the current it
    /// computed there (`hil_sim::physics`).
    fn drive(&mut self, drive: &MotorDrive, kt: f64, r: f64, dt: f64) -> f64 {
        let i = drive.current(kt, r, self.velocity());
        self.step(kt * i, dt);
        i
    }
    /// Output shaft angle [rad], 0 at raw encoder 0, continuous over turns.
    fn angle(&self) -> f64;
    /// Output shaft velocity [rad/s].
    fn velocity(&self) -> f64;
    /// External load on the output shaft [N·m].
    fn set_external_torque(&mut self, tau: f64);
}

/// Rotor + light link on a fixed base: inertia, Coulomb and viscous friction, an external torque.
#[derive(Debug, Clone, PartialEq)]
pub struct RotorJoint {
    pub inertia: f64,
    pub coulomb: f64,
    pub viscous: f64,
    pub external: f64,
    pub angle: f64,
    pub velocity: f64,
}

impl RotorJoint {
    pub fn from_params(p: &ServoParams) -> Self {
        Self {
            inertia: p.armature + p.link_inertia,
            coulomb: p.coulomb_friction,
            viscous: p.viscous_friction,
            external: 0.0,
            angle: p.initial_angle,
            velocity: 0.0,
        }
    }
}

impl JointModel for RotorJoint {
    fn step(&mut self, tau_motor: f64, dt: f64) {
        if self.inertia.is_nan() || self.inertia <= 0.0 || dt.is_nan() || dt <= 0.0 {
            return;
        }
        // Semi-implicit Euler; Coulomb friction as a bounded velocity decrement, so it sticks instead of chattering
        // through zero.
        let tau = tau_motor + self.external - self.viscous * self.velocity;
        let v_free = self.velocity + tau / self.inertia * dt;
        let dv_c = self.coulomb.max(0.0) / self.inertia * dt;
        self.velocity = if v_free.abs() <= dv_c { 0.0 } else { v_free - dv_c * v_free.signum() };
        self.angle += self.velocity * dt;
    }

    fn angle(&self) -> f64 {
        self.angle
    }

    fn velocity(&self) -> f64 {
        self.velocity
    }

    fn set_external_torque(&mut self, tau: f64) {
        self.external = if tau.is_finite() { tau } else { 0.0 };
    }
}

/// The firmware's moving target on the encoder arc [steps], slew- and acceleration-limited.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub(crate) struct Profile {
    pub pos: f64,
    /// [steps/s]
    pub vel: f64,
}

impl Profile {
    /// One control period towards `goal`, at most `vmax` [steps/s], with `accel` [steps/s²] (infinite = no ramp).
    pub fn step(&mut self, goal: f64, vmax: f64, accel: f64, dt: f64) {
        let d = goal - self.pos;
        if !accel.is_finite() {
            let step = clampf(d, -vmax * dt, vmax * dt);
            self.pos += step;
            self.vel = step / dt;
        } else {
            // Trapezoid: the fastest speed from which the goal can still be reached decelerating at `accel`.
            let v_des = d.signum() * vmax.min((2.0 * accel * d.abs()).sqrt());
            let dv = accel * dt;
            self.vel += clampf(v_des - self.vel, -dv, dv);
            let next = self.pos + self.vel * dt;
            // Reaching or passing the goal within this period ends the move (the last step decelerates in one go).
            if (goal - next) * d <= 0.0 {
                self.pos = goal;
                self.vel = 0.0;
            } else {
                self.pos = next;
            }
        }
        if (goal - self.pos).abs() < 1e-9 && (accel.is_infinite() || self.vel.abs() <= accel * dt) {
            self.pos = goal;
            self.vel = 0.0;
        }
    }

    pub fn at(&self, goal: f64) -> bool {
        self.pos == goal && self.vel == 0.0
    }
}

/// First-order winding temperature: `C·dT/dt = P − (T − T_amb)/R_th`, integrated exactly so any dt is stable.
pub(crate) fn thermal_step(temp: f64, power: f64, p: &ServoParams, dt: f64) -> f64 {
    let t_ss = p.ambient_temperature + power * p.thermal_resistance;
    let tau = p.thermal_time_constant;
    if tau.is_nan() || tau <= 0.0 {
        return t_ss;
    }
    t_ss + (temp - t_ss) * (-dt / tau).exp()
}
