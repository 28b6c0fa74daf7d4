//! Time for the loop: the monotonic wall clock on the robot, simulated time in the simulator, so one loop runs in
//! real time on the robot and faster than real time (or paced at any speed) in simulation, deterministically.
//!
//! In simulation the servo bus runs on the same simulated clock ([`SimClockTransport`]): a transaction advances the
//! clock by exactly the wire time the bytes take, a missing reply by the driver's timeout, and the loop's sleep jumps
//! straight to the next tick. Wall time never enters, so the same run gives the same bytes.

use std::io;
use std::sync::Arc;
use std::sync::atomic::{AtomicI64, Ordering};
use std::time::{Duration, Instant};

use hil_sim::SharedBus;
use hil_sim::link::lock;
use msgs::Stamp;
use servo_ctl::Transport;

/// The loop's time source.
pub trait Clock: Send + Sync {
    /// Now on this clock.
    fn now(&self) -> Stamp;
    /// Blocks (or jumps) until `t`.
    fn sleep_until(&self, t: Stamp);
}

/// Monotonic wall time, stamped as Unix time from the moment the clock was made.
pub struct WallClock {
    start: Instant,
    epoch: Stamp,
}

impl WallClock {
    pub fn new() -> WallClock {
        let unix = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
        WallClock { start: Instant::now(), epoch: Stamp(unix.as_nanos() as i64) }
    }
}

impl Clock for WallClock {
    fn now(&self) -> Stamp {
        self.epoch.add_nanos(self.start.elapsed().as_nanos() as i64)
    }
    fn sleep_until(&self, t: Stamp) {
        let now = self.now();
        if t > now {
            std::thread::sleep(Duration::from_nanos((t - now) as u64));
        }
    }
}

/// Simulated time from 0, shared by the loop and the simulated bus; `speed` > 0 paces it against the wall clock.
#[derive(Clone)]
pub struct SimClock {
    ns: Arc<AtomicI64>,
    speed: f64,
    wall: Instant,
}

impl SimClock {
    pub fn new(speed: f64) -> SimClock {
        SimClock { ns: Arc::new(AtomicI64::new(0)), speed, wall: Instant::now() }
    }

    /// Moves time forward to `t` (never back).
    pub fn advance_to(&self, t: Stamp) {
        self.ns.fetch_max(t.nanos(), Ordering::SeqCst);
    }
}

impl Clock for SimClock {
    fn now(&self) -> Stamp {
        Stamp(self.ns.load(Ordering::SeqCst))
    }
    fn sleep_until(&self, t: Stamp) {
        if self.speed > 0.0 {
            let due = self.wall + Duration::from_secs_f64(t.as_secs_f64().max(0.0) / self.speed);
            let now = Instant::now();
            if due > now {
                std::thread::sleep(due - now);
            }
        }
        self.advance_to(t);
    }
}

/// The simulated bus reached on simulated time.
///
/// A missing reply costs the driver's timeout in simulated time. The driver's deadlines are wall instants (and, with
/// no wall time passing between requests, run ahead of the wall clock), so the timeout is recomputed here from the
/// request itself the way the driver computes it — wire time of the request, each expected reply's return delay and
/// bytes, adapter latency and margin — which also keeps it independent of the wall clock: runs are deterministic.
pub struct SimClockTransport {
    bus: SharedBus,
    clock: SimClock,
    out: Vec<u8>,
    return_delay_ns: u64,
    /// Simulated time at which the transaction under way times out.
    horizon: Option<u64>,
}

/// The driver's latency and margin (servo_ctl `BusConfig` defaults).
const SLACK_NS: u64 = 1_500_000;

impl SimClockTransport {
    pub fn new(bus: SharedBus, clock: SimClock, return_delay: Duration) -> SimClockTransport {
        SimClockTransport {
            bus,
            clock,
            out: Vec::new(),
            return_delay_ns: return_delay.as_nanos() as u64,
            horizon: None,
        }
    }

    /// How long the driver waits for the replies to `req` [ns of simulated time].
    fn timeout_ns(&self, req: &[u8], baud: u32) -> u64 {
        let byte = 10_000_000_000 / baud.max(1) as u64;
        let (id, len, code) = (req.get(2).copied().unwrap_or(0), req.get(3).copied().unwrap_or(2), req.get(4));
        let params = req.get(5..(3 + len as usize).min(req.len())).unwrap_or(&[]);
        let (replies, reply_params) = match code {
            Some(0x82) => (params.len().saturating_sub(2) as u64, params.get(1).copied().unwrap_or(0) as u64),
            Some(0x83) => (0, 0),
            Some(0x02) if id != servo_ctl::protocol::BROADCAST_ID => (1, params.get(1).copied().unwrap_or(0) as u64),
            Some(_) if id != servo_ctl::protocol::BROADCAST_ID => (1, 0),
            _ => (0, 0),
        };
        if replies == 0 {
            return byte * req.len() as u64;
        }
        byte * req.len() as u64 + replies * (self.return_delay_ns + byte * (reply_params + 6)) + SLACK_NS
    }

    fn now_ns(&self) -> u64 {
        self.clock.now().nanos().max(0) as u64
    }
}

impl Transport for SimClockTransport {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        let now = self.now_ns();
        let mut bus = lock(&self.bus);
        let timeout = self.timeout_ns(bytes, bus.baud());
        self.horizon = Some(now + timeout);
        bus.advance(now);
        bus.receive(bytes, now);
        Ok(())
    }

    fn read(&mut self, buf: &mut [u8], deadline: Instant) -> io::Result<usize> {
        if self.out.is_empty() {
            let now = self.now_ns();
            // Reads with no request of their own (the driver draining late replies) wait at most a reply's worth.
            let wall = deadline.saturating_duration_since(Instant::now()).as_nanos() as u64;
            let horizon = self.horizon.unwrap_or(now + wall.min(3_000_000)).max(now);
            let mut bus = lock(&self.bus);
            bus.take_due(now, &mut self.out);
            if self.out.is_empty() {
                match bus.next_burst_end() {
                    Some(end) if bus.next_due().is_some_and(|d| d <= horizon) => {
                        let t = end.min(horizon);
                        bus.take_due(t, &mut self.out);
                        drop(bus);
                        self.clock.advance_to(Stamp(t as i64));
                    }
                    _ => {
                        drop(bus);
                        self.horizon = None;
                        self.clock.advance_to(Stamp(horizon as i64));
                        return Ok(0);
                    }
                }
            }
        }
        let n = buf.len().min(self.out.len());
        buf[..n].copy_from_slice(&self.out[..n]);
        self.out.drain(..n);
        Ok(n)
    }

    fn discard_input(&mut self) -> io::Result<()> {
        self.out.clear();
        let now = self.now_ns();
        let mut sink = Vec::new();
        lock(&self.bus).take_due(now, &mut sink);
        Ok(())
    }

    fn baud(&self) -> u32 {
        lock(&self.bus).baud()
    }

    fn set_baud(&mut self, baud: u32) -> io::Result<()> {
        lock(&self.bus).set_baud(baud);
        Ok(())
    }

    fn describe(&self) -> String {
        "sim (simulated time)".into()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hil_sim::SimBusConfig;
    use hil_sim::servo::ServoParams;
    use servo_ctl::{Bus, BusConfig, ServoOps, StateFields};

    #[test]
    fn a_sync_read_costs_its_wire_time_in_simulated_time_and_none_in_wall_time() {
        let clock = SimClock::new(0.0);
        let cfg = SimBusConfig { servos: 18, return_delay_us: Some(0), ..SimBusConfig::default() };
        let bus = hil_sim::shared_bus(&cfg, &ServoParams::default());
        let bc = BusConfig { return_delay: Duration::ZERO, enforce_wire_time: false, ..BusConfig::default() };
        let mut b = Bus::new(SimClockTransport::new(bus.clone(), clock.clone(), Duration::ZERO), bc);
        let ids: Vec<u8> = (1..=18).collect();
        let r = b.sync_read_state(&ids, StateFields::Motion).unwrap();
        assert!(r.iter().all(|(_, s)| s.is_ok()));
        // 18 replies of 12 bytes and a 30-byte request at 10 µs a byte: ≈2.5 ms.
        let t = clock.now().as_secs_f64();
        assert!((0.002..0.004).contains(&t), "{t}");
        // A silent servo costs the driver's timeout, in simulated time.
        hil_sim::link::lock(&bus).set_faults(5, hil_sim::ServoFaults { no_reply: true, ..Default::default() });
        let before = clock.now();
        let r = b.sync_read_state(&ids, StateFields::Motion).unwrap();
        assert!(r[4].1.is_err() && r[3].1.is_ok() && r[5].1.is_ok());
        // The read, its retry of servo 5, and no more: a few ms whatever the wall clock did meanwhile.
        let cost = clock.now().secs_since(before);
        assert!((0.003..0.012).contains(&cost), "{cost}");
    }
}
