//! The simulated half-duplex bus: a chain of virtual STS3215s behind one line, with the wire's timing and faults.
//!
//! Bytes from the host arrive at the baud rate (10 bits a byte); each complete instruction packet is decoded with
//! servo-ctl's no_std core and handed to the servos it addresses; replies are scheduled on the line after each servo's
//! return delay, SYNC_READ replies one after another in list order. Two replies on the line at once collide (the
//! bytes are AND-ed, as open-collector-like contention garbles them), so a duplicate id shows up as a corrupt reply —
//! what users of the real bus see. With pacing off every byte is due at once.
//!
//! Time is simulated nanoseconds handed in by the caller (the pty server or the in-process transport map wall time to
//! it), so this module owns no clock and no I/O.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};
use servo_ctl::protocol::{self, BROADCAST_ID, Request};
use servo_ctl::{Decoder, StatusBits};

use crate::servo::{ServoParams, VirtualServo};

/// Faults injected at one servo.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServoFaults {
    /// The servo executes but never answers.
    pub no_reply: bool,
    /// Extra delay before its reply [s] (a late reply: past the driver's deadline if large).
    pub late_s: f64,
    /// Flip the bits of this byte index of each reply (0 = first header byte).
    pub corrupt_byte: Option<usize>,
    /// Cut each reply to this many bytes.
    pub truncate_to: Option<usize>,
}

/// Faults of the line or the adapter.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BusFaults {
    /// The adapter hands every request back to the host (half-duplex adapters without echo suppression).
    pub echo: bool,
}

/// How the simulated robot's bus is set up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimBusConfig {
    /// Servos with ids 1..=servos.
    pub servos: u8,
    /// Line rate [baud]; servos answer only when their baud register matches.
    pub baud: u32,
    /// Return delay of every servo [µs] (2 µs resolution); `None` keeps the factory value (500 µs).
    pub return_delay_us: Option<u32>,
    /// Deliver bytes at the baud rate and honour return delays. Off: everything is due at once.
    pub pacing: bool,
}

impl Default for SimBusConfig {
    fn default() -> Self {
        Self { servos: 18, baud: 1_000_000, return_delay_us: None, pacing: true }
    }
}

/// What the host put on the wire, for conformance tests that compare two drivers byte for byte.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Capture {
    /// Every byte the host sent, in order.
    pub host_bytes: Vec<u8>,
    /// Every complete instruction frame the host sent, re-encoded exactly as received.
    pub requests: Vec<Vec<u8>>,
}

struct Slot {
    servo: VirtualServo,
    faults: ServoFaults,
}

/// The bus and its servos.
pub struct SimBus {
    slots: Vec<Slot>,
    faults: BusFaults,
    baud: u32,
    pacing: bool,
    decoder: Decoder,
    /// When the host→bus direction of the line is next free [ns].
    rx_free_ns: u64,
    /// Outgoing bytes with the time each has fully arrived at the host [ns], sorted by time.
    tx: VecDeque<(u64, u8)>,
    /// When the bus→host direction is next free (replies queue behind each other) [ns].
    tx_free_ns: u64,
    capture: Option<Capture>,
    requests_seen: u64,
    malformed: u64,
}

impl SimBus {
    /// A bus of `cfg.servos` factory servos with ids 1..=n at `cfg.baud`.
    pub fn new(cfg: &SimBusConfig, params: &ServoParams) -> Self {
        let mut bus = Self::empty(cfg.baud, cfg.pacing);
        let code = servo_ctl::table::baud_code(cfg.baud);
        for id in 1..=cfg.servos.min(protocol::MAX_ID) {
            let mut s = VirtualServo::new(id, params.clone());
            if let Some(us) = cfg.return_delay_us {
                s.set_return_delay_raw((us / 2).min(254) as u8);
            }
            if let Some(code) = code {
                s.set_baud_code_raw(code);
            }
            bus.add_servo(s);
        }
        bus
    }

    /// A bus with no servos.
    pub fn empty(baud: u32, pacing: bool) -> Self {
        Self {
            slots: Vec::new(),
            faults: BusFaults::default(),
            baud,
            pacing,
            decoder: Decoder::new(),
            rx_free_ns: 0,
            tx: VecDeque::new(),
            tx_free_ns: 0,
            capture: None,
            requests_seen: 0,
            malformed: 0,
        }
    }

    /// Adds a servo to the chain (two with one id make a duplicate-id bus).
    pub fn add_servo(&mut self, servo: VirtualServo) {
        self.slots.push(Slot { servo, faults: ServoFaults::default() });
    }

    pub fn servos(&self) -> impl Iterator<Item = &VirtualServo> {
        self.slots.iter().map(|s| &s.servo)
    }

    /// The first servo whose current id is `id`.
    pub fn servo(&self, id: u8) -> Option<&VirtualServo> {
        self.slots.iter().map(|s| &s.servo).find(|s| s.id() == id)
    }

    pub fn servo_mut(&mut self, id: u8) -> Option<&mut VirtualServo> {
        self.slots.iter_mut().map(|s| &mut s.servo).find(|s| s.id() == id)
    }

    /// Faults of the servo(s) with `id` (every servo with that id).
    pub fn set_faults(&mut self, id: u8, faults: ServoFaults) {
        for s in self.slots.iter_mut().filter(|s| s.servo.id() == id) {
            s.faults = faults.clone();
        }
    }

    /// Error bits every status of servo `id` reports (overload, overheat, voltage...).
    pub fn force_error_bits(&mut self, id: u8, bits: StatusBits) {
        for s in self.slots.iter_mut().filter(|s| s.servo.id() == id) {
            s.servo.force_error_bits(bits);
        }
    }

    /// Supply voltage at servo `id` (a sag below min_voltage raises the voltage bit).
    pub fn set_supply_voltage(&mut self, id: u8, volts: f64) {
        for s in self.slots.iter_mut().filter(|s| s.servo.id() == id) {
            s.servo.set_supply_voltage(volts);
        }
    }

    pub fn bus_faults_mut(&mut self) -> &mut BusFaults {
        &mut self.faults
    }

    pub fn clear_faults(&mut self) {
        self.faults = BusFaults::default();
        for s in &mut self.slots {
            s.faults = ServoFaults::default();
            s.servo.force_error_bits(StatusBits::empty());
        }
    }

    pub fn baud(&self) -> u32 {
        self.baud
    }

    /// The host changed its line rate.
    pub fn set_baud(&mut self, baud: u32) {
        self.baud = baud;
    }

    pub fn pacing(&self) -> bool {
        self.pacing
    }

    pub fn set_pacing(&mut self, pacing: bool) {
        self.pacing = pacing;
    }

    /// Starts recording what the host sends.
    pub fn start_capture(&mut self) {
        self.capture = Some(Capture::default());
    }

    pub fn take_capture(&mut self) -> Capture {
        self.capture.take().unwrap_or_default()
    }

    /// Instruction packets handled so far.
    pub fn requests_seen(&self) -> u64 {
        self.requests_seen
    }

    /// Well-framed packets that were not valid requests (the servos ignore them).
    pub fn malformed(&self) -> u64 {
        self.malformed
    }

    fn byte_ns(&self) -> u64 {
        if self.pacing { 10_000_000_000 / self.baud.max(1) as u64 } else { 0 }
    }

    /// Advances every servo's model to `now_ns`.
    pub fn advance(&mut self, now_ns: u64) {
        let t = now_ns as f64 * 1e-9;
        for s in &mut self.slots {
            s.servo.advance_to(t);
        }
    }

    /// Bytes from the host, written at `now_ns`.
    pub fn receive(&mut self, bytes: &[u8], now_ns: u64) {
        let bt = self.byte_ns();
        let mut t = now_ns.max(self.rx_free_ns);
        if let Some(c) = &mut self.capture {
            c.host_bytes.extend_from_slice(bytes);
        }
        for &b in bytes {
            t += bt;
            if self.faults.echo {
                self.schedule_byte(t, b);
            }
            self.decoder.push(&[b]);
            while let Some(ev) = self.decoder.next() {
                // Servos ignore frames with bad checksums, exactly as garbage.
                if let Ok(frame) = ev {
                    self.on_frame(frame, t);
                }
            }
        }
        self.rx_free_ns = t;
    }

    fn on_frame(&mut self, frame: servo_ctl::Frame, t_ns: u64) {
        if let Some(c) = &mut self.capture
            && let Ok(raw) = protocol::encode(frame.id, frame.code, &frame.params)
        {
            c.requests.push(raw.to_vec());
        }
        let Ok(req) = Request::parse(frame.code, &frame.params) else {
            self.malformed += 1;
            return;
        };
        self.requests_seen += 1;
        let t = t_ns as f64 * 1e-9;
        let baud = self.baud;
        // Replies are queued behind the request and behind each other (list order for SYNC_READ).
        let mut line_free = t_ns.max(self.tx_free_ns);
        let bt = self.byte_ns();
        let pacing = self.pacing;
        let mut replies: Vec<(u64, Vec<u8>, bool)> = Vec::new();
        match req {
            Request::SyncRead { addr, len, ids } => {
                for &id in ids {
                    // Every servo with this id answers in the same slot (a duplicate id collides).
                    let mut slot_start = None;
                    let mut slot_end = line_free;
                    for s in self.slots.iter_mut().filter(|s| s.servo.id() == id && s.servo.baud() == baud) {
                        let reply = s.servo.sync_read_reply(addr, len, t);
                        if s.faults.no_reply {
                            continue;
                        }
                        let delay = if pacing { s.servo.return_delay().as_nanos() as u64 } else { 0 };
                        let late = (s.faults.late_s.max(0.0) * 1e9) as u64;
                        let nominal = *slot_start.get_or_insert(line_free + delay);
                        if let Some(bytes) = encode_reply(id, &reply, &s.faults) {
                            // The next servo times its answer from the nominal slot: a late reply does not hold it up.
                            slot_end = slot_end.max(nominal + bt * bytes.len() as u64);
                            replies.push((nominal + late, bytes, late > 0));
                        }
                    }
                    line_free = slot_end;
                }
            }
            _ if frame.id == BROADCAST_ID => {
                for s in self.slots.iter_mut().filter(|s| s.servo.baud() == baud) {
                    s.servo.handle_broadcast(&req, t);
                }
            }
            _ => {
                for s in self.slots.iter_mut().filter(|s| s.servo.id() == frame.id && s.servo.baud() == baud) {
                    let reply = s.servo.handle(&req, t);
                    if s.faults.no_reply {
                        continue;
                    }
                    if let Some(reply) = reply {
                        let delay = if pacing { s.servo.return_delay().as_nanos() as u64 } else { 0 };
                        let late = (s.faults.late_s.max(0.0) * 1e9) as u64;
                        if let Some(bytes) = encode_reply(frame.id, &reply, &s.faults) {
                            replies.push((line_free + delay + late, bytes, late > 0));
                        }
                    }
                }
            }
        }
        for (start, bytes, late) in replies {
            for (k, b) in bytes.iter().enumerate() {
                self.schedule_byte(start + bt * (k as u64 + 1), *b);
            }
            // A late reply does not hold up later traffic (it may collide with it, as on a real bus).
            if !late {
                self.tx_free_ns = self.tx_free_ns.max(start + bt * bytes.len() as u64);
            }
        }
    }

    /// Puts one byte on the bus→host line; a byte already there at the same time collides with it.
    fn schedule_byte(&mut self, due: u64, b: u8) {
        let half = self.byte_ns() / 2;
        let pos = self.tx.partition_point(|(t, _)| *t < due.saturating_sub(half));
        if self.pacing
            && let Some(slot) = self.tx.get_mut(pos)
            && slot.0.abs_diff(due) <= half
        {
            // Two transmitters at once: the bits of two unsynchronised UARTs overlap out of phase. Model the
            // garbling deterministically (identical bytes must not survive, as they would not on a real line).
            slot.1 &= b.rotate_left(3);
            return;
        }
        if !self.pacing {
            // Without pacing everything is due at once: keep arrival order, no collisions.
            self.tx.push_back((due, b));
            return;
        }
        self.tx.insert(pos, (due, b));
    }

    /// When the next outgoing byte is due [ns].
    pub fn next_due(&self) -> Option<u64> {
        self.tx.front().map(|(t, _)| *t)
    }

    /// When the run of back-to-back bytes starting at the next due byte ends [ns]: a link may hand the whole run to the
    /// host at that moment (a host cannot use part of a packet, so completion times stay exact) instead of waking
    /// for every byte.
    pub fn next_burst_end(&self) -> Option<u64> {
        let gap = self.byte_ns() * 3 / 2;
        let mut it = self.tx.iter();
        let mut end = it.next()?.0;
        for &(t, _) in it {
            if t > end + gap {
                break;
            }
            end = t;
        }
        Some(end)
    }

    /// Moves every byte due by `now_ns` into `out`; returns how many.
    pub fn take_due(&mut self, now_ns: u64, out: &mut Vec<u8>) -> usize {
        let mut n = 0;
        while let Some(&(t, b)) = self.tx.front() {
            if t > now_ns {
                break;
            }
            out.push(b);
            self.tx.pop_front();
            n += 1;
        }
        n
    }
}

fn encode_reply(id: u8, reply: &crate::servo::Reply, faults: &ServoFaults) -> Option<Vec<u8>> {
    let mut bytes = protocol::status(id, reply.error, &reply.params).ok()?.to_vec();
    if let Some(i) = faults.corrupt_byte
        && let Some(b) = bytes.get_mut(i)
    {
        *b ^= 0xFF;
    }
    if let Some(n) = faults.truncate_to {
        bytes.truncate(n);
    }
    Some(bytes)
}
