//! The simulated bus reached in simulated time: one `servo_ctl::Transport` for every simulator whose clock is not the
//! wall clock — the kinematic twin's jumping clock and the physics robot, whose clock is its step count.
//!
//! A transaction advances simulated time by exactly the wire time its bytes take; a missing reply by the driver's
//! timeout. The driver's deadlines are wall instants (and, with no wall time passing between requests, run ahead of
//! the wall clock), so the timeout is recomputed here from the request itself the way the driver computes it — wire
//! time of the request, each expected reply's return delay and bytes, adapter latency and margin. Wall time never
//! enters, so the same run gives the same bytes. ([`crate::link::SimTransport`] is the wall-clock link.)

use std::io;
use std::time::Instant;

use servo_ctl::protocol::BROADCAST_ID;
use servo_ctl::{BusConfig, Transport};

use crate::bus::SimBus;

/// Where a simulated bus lives and how its time moves.
pub trait SimTimeHost: Send {
    /// Runs `f` on the bus at the current simulated time [ns] (its second argument).
    fn with_bus<R>(&mut self, f: impl FnOnce(&mut SimBus, u64) -> R) -> R;
    /// Moves simulated time forward to `ns` (a clock jumps; a physics world steps). Earlier times: nothing.
    fn advance_to(&mut self, ns: u64);
    /// The bus's baud rate.
    fn baud(&self) -> u32;
}

/// A read with no request of its own (the driver draining late replies) waits at most this long [ns].
const DRAIN_NS: u64 = 3_000_000;

/// A `servo_ctl::Transport` onto a simulated bus, in that bus's simulated time.
pub struct SimTimeTransport<H> {
    host: H,
    out: Vec<u8>,
    return_delay_ns: u64,
    /// The driver's adapter latency and margin [ns].
    slack_ns: u64,
    /// Simulated time at which the transaction under way times out.
    horizon: Option<u64>,
    name: &'static str,
}

impl<H: SimTimeHost> SimTimeTransport<H> {
    /// `cfg`: the driver's settings on this transport, whose timeouts (return delay, latency, margin) it mirrors.
    pub fn with_host(host: H, cfg: &BusConfig, name: &'static str) -> Self {
        Self {
            host,
            out: Vec::new(),
            return_delay_ns: cfg.return_delay.as_nanos() as u64,
            slack_ns: (cfg.latency + cfg.margin).as_nanos() as u64,
            horizon: None,
            name,
        }
    }

    pub fn host(&self) -> &H {
        &self.host
    }

    /// How long the driver waits for the replies to `req` [ns of simulated time].
    fn timeout_ns(&self, req: &[u8], baud: u32) -> u64 {
        let byte = 10_000_000_000 / baud.max(1) as u64;
        let (id, len, code) = (req.get(2).copied().unwrap_or(0), req.get(3).copied().unwrap_or(2), req.get(4));
        let params = req.get(5..(3 + len as usize).min(req.len())).unwrap_or(&[]);
        let (replies, reply_params) = match code {
            // SYNC READ: one reply per id after (address, length).
            Some(0x82) => (params.len().saturating_sub(2) as u64, params.get(1).copied().unwrap_or(0) as u64),
            // SYNC WRITE: nobody answers.
            Some(0x83) => (0, 0),
            Some(0x02) if id != BROADCAST_ID => (1, params.get(1).copied().unwrap_or(0) as u64),
            Some(_) if id != BROADCAST_ID => (1, 0),
            _ => (0, 0),
        };
        if replies == 0 {
            return byte * req.len() as u64;
        }
        byte * req.len() as u64 + replies * (self.return_delay_ns + byte * (reply_params + 6)) + self.slack_ns
    }
}

impl<H: SimTimeHost> Transport for SimTimeTransport<H> {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        let (now, baud) = self.host.with_bus(|bus, now| {
            bus.advance(now);
            bus.receive(bytes, now);
            (now, bus.baud())
        });
        self.horizon = Some(now + self.timeout_ns(bytes, baud));
        Ok(())
    }

    fn read(&mut self, buf: &mut [u8], deadline: Instant) -> io::Result<usize> {
        if self.out.is_empty() {
            let wall = deadline.saturating_duration_since(Instant::now()).as_nanos() as u64;
            let horizon = self.horizon;
            let out = &mut self.out;
            // Hand over the whole burst of reply bytes that starts before the horizon, at the time it ends.
            let step = self.host.with_bus(|bus, now| {
                let horizon = horizon.unwrap_or(now + wall.min(DRAIN_NS)).max(now);
                bus.take_due(now, out);
                if !out.is_empty() {
                    return None;
                }
                match bus.next_burst_end() {
                    Some(end) if bus.next_due().is_some_and(|d| d <= horizon) => Some((end.min(horizon), true)),
                    _ => Some((horizon, false)),
                }
            });
            match step {
                None => {}
                Some((t, true)) => {
                    self.host.advance_to(t);
                    let out = &mut self.out;
                    self.host.with_bus(|bus, now| bus.take_due(now.max(t), out));
                }
                Some((t, false)) => {
                    // Nothing comes before the timeout: it passes in simulated time.
                    self.horizon = None;
                    self.host.advance_to(t);
                    return Ok(0);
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
        let mut sink = Vec::new();
        self.host.with_bus(|bus, now| bus.take_due(now, &mut sink));
        Ok(())
    }

    fn baud(&self) -> u32 {
        self.host.baud()
    }

    fn set_baud(&mut self, baud: u32) -> io::Result<()> {
        self.host.with_bus(|bus, _| bus.set_baud(baud));
        Ok(())
    }

    fn describe(&self) -> String {
        self.name.into()
    }
}
