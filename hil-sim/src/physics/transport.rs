//! The bus reached in simulated time: the driver's `Bus` talks to the physics robot's servos, and waiting for a
//! reply steps the physics instead of the wall clock.

use std::io;
use std::time::{Duration, Instant};

use servo_ctl::{BusConfig, Transport};

use super::{SharedRobot, lock};

/// A `servo_ctl::Transport` onto a [`super::PhysicsRobot`]'s bus, in the robot's simulated time.
///
/// Writing hands the bytes to the bus at the simulation's clock (the bus paces them at the baud rate, in simulated
/// time); reading steps the physics until the next reply byte is due and returns it. When no byte will come (a silent
/// servo), a read returns at once with nothing: the timeout has passed in simulated time.
pub struct PhysicsTransport {
    robot: SharedRobot,
    out: Vec<u8>,
}

impl PhysicsTransport {
    pub fn new(robot: SharedRobot) -> Self {
        Self { robot, out: Vec::new() }
    }

    pub fn robot(&self) -> &SharedRobot {
        &self.robot
    }

    /// The driver settings for this transport: the simulated servos answer with return delay 0 (set the bus up with
    /// `return_delay_us: Some(0)`), no adapter latency, and no wall-clock check on reply times (replies arrive at
    /// once in wall time; their simulated timing is the wire's).
    pub fn bus_config() -> BusConfig {
        BusConfig {
            return_delay: Duration::ZERO,
            latency: Duration::ZERO,
            enforce_wire_time: false,
            ..BusConfig::default()
        }
    }
}

impl Transport for PhysicsTransport {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        let mut r = lock(&self.robot);
        let now = r.time_ns();
        r.bus_mut().receive(bytes, now);
        Ok(())
    }

    fn read(&mut self, buf: &mut [u8], _deadline: Instant) -> io::Result<usize> {
        if self.out.is_empty() {
            let mut r = lock(&self.robot);
            let now = r.time_ns();
            r.bus_mut().take_due(now, &mut self.out);
            if self.out.is_empty() {
                let Some(due) = r.bus().next_due() else { return Ok(0) };
                r.advance_to(due);
                let now = r.time_ns();
                r.bus_mut().take_due(now, &mut self.out);
            }
        }
        let n = buf.len().min(self.out.len());
        buf[..n].copy_from_slice(&self.out[..n]);
        self.out.drain(..n);
        Ok(n)
    }

    fn discard_input(&mut self) -> io::Result<()> {
        self.out.clear();
        let mut r = lock(&self.robot);
        let now = r.time_ns();
        let mut sink = Vec::new();
        r.bus_mut().take_due(now, &mut sink);
        Ok(())
    }

    fn baud(&self) -> u32 {
        lock(&self.robot).bus().baud()
    }

    fn set_baud(&mut self, baud: u32) -> io::Result<()> {
        lock(&self.robot).bus_mut().set_baud(baud);
        Ok(())
    }

    fn describe(&self) -> String {
        "sim-physics".into()
    }
}
