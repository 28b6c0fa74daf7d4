//! The master side of the bus: one transaction at a time, timeouts from the wire, a result per servo.
//!
//! A transaction is: drain (only after a transaction that saw a timeout, so a late reply is never taken for a fresh
//! one), discard input, write the request, then decode replies until every expected servo has answered or the
//! deadline passes. The deadline is the request's wire time plus each reply's return delay and wire time, plus the
//! adapter latency and a small margin — not a fixed 35–50 ms. The transaction logic ([`Exchange`]) is sans-I/O and
//! shared by the blocking [`Bus`] and the async [`crate::tokio_bus::AsyncBus`].

use std::time::{Duration, Instant};

use crate::decoder::{DecodeError, Decoder};
use crate::error::ServoError;
use crate::protocol::{self, BROADCAST_ID, Instruction, MAX_LEN, PacketBuf, packet_len};
use crate::status::StatusBits;
use crate::transport::{Transport, wire_time};

/// Timing and retry policy of a bus.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BusConfig {
    /// The servos' return delay (EEPROM register 7 × 2 µs). Factory servos: 500 µs.
    pub return_delay: Duration,
    /// Adapter turnaround (USB frames, latency timer). 1 ms suits an FTDI with latency_timer = 1.
    pub latency: Duration,
    /// Safety margin added to every deadline.
    pub margin: Duration,
    /// Extra attempts after a transient failure (timeout, corrupt or truncated reply); sync reads retry only the servos
    /// that failed.
    pub retries: u8,
    /// Status return level of the servos: 1 = they answer every instruction, 0 = only PING and READ.
    pub response_level: u8,
    /// Reject a reply that completes sooner than the wire allows after our request (it is a late reply to an earlier
    /// one). Only a simulator with pacing off delivers faster than the wire; turn this off for it.
    pub enforce_wire_time: bool,
}

impl BusConfig {
    /// How long the line must stay silent after a failed transaction before late replies are taken to be over: one
    /// reply's return delay and bytes, plus latency and margin.
    pub fn quiet_window(&self, baud: u32) -> Duration {
        self.return_delay + wire_time(packet_len(8), baud) + self.latency + self.margin
    }
}

impl Default for BusConfig {
    fn default() -> Self {
        Self {
            return_delay: Duration::from_micros(500),
            latency: Duration::from_millis(1),
            margin: Duration::from_micros(500),
            retries: 1,
            response_level: 1,
            enforce_wire_time: true,
        }
    }
}

/// Counters since the bus was opened.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BusStats {
    pub transactions: u64,
    pub retries: u64,
    pub timeouts: u64,
    pub corrupt: u64,
    /// Requests echoed back by the adapter and skipped.
    pub echoes: u64,
    /// Well-formed frames from servos nobody asked, or that came sooner than the wire allows (late replies).
    pub stray: u64,
    pub bytes_out: u64,
    pub bytes_in: u64,
}

/// One servo's outcome in a multi-servo transaction.
pub type ServoResult = Result<Vec<u8>, ServoError>;

/// The backend-independent bus interface: the native driver implements it, and so does the vendor SDK bridge.
pub trait ServoBus {
    /// `native`, `vendor`, ...
    fn backend(&self) -> &'static str;
    fn port_name(&self) -> String;
    fn baud(&self) -> u32;
    /// Changes the host side's baud rate only (see [`crate::ops::ServoOps::change_baud`] for the servo's).
    fn set_baud(&mut self, baud: u32) -> Result<(), ServoError>;
    /// Pings `id`; an answer with error bits is still an answer.
    fn ping(&mut self, id: u8) -> Result<StatusBits, ServoError>;
    fn read(&mut self, id: u8, addr: u8, len: u8) -> ServoResult;
    fn write(&mut self, id: u8, addr: u8, data: &[u8]) -> Result<(), ServoError>;
    fn reg_write(&mut self, id: u8, addr: u8, data: &[u8]) -> Result<(), ServoError>;
    fn action(&mut self, id: u8) -> Result<(), ServoError>;
    /// RESTORE, REBOOT or RESET.
    fn command(&mut self, id: u8, instruction: Instruction) -> Result<(), ServoError>;
    fn sync_write(&mut self, addr: u8, len: u8, entries: &[(u8, &[u8])]) -> Result<(), ServoError>;
    /// One result per id, in the order asked. The outer error means nothing was sent (invalid request) or the port
    /// failed.
    fn sync_read(&mut self, addr: u8, len: u8, ids: &[u8]) -> Result<Vec<(u8, ServoResult)>, ServoError>;
}

/// What a transaction waits for.
#[derive(Debug, Clone)]
pub(crate) struct Expect {
    pub op: &'static str,
    /// Servos expected to answer, in reply order.
    pub ids: Vec<u8>,
    /// Parameter bytes in each expected reply.
    pub params: usize,
}

/// Sans-I/O state of one transaction: fed with received bytes, it sorts frames into per-servo results.
pub(crate) struct Exchange {
    request: PacketBuf,
    expect: Expect,
    results: Vec<Option<ServoResult>>,
    /// A slot's result came from a well-formed reply; garbled or mismatched ones stay provisional, since the right
    /// reply may still follow them.
    settled: Vec<bool>,
    decoder: Decoder,
    unattributed: Option<DecodeError>,
    /// Earliest moment the first reply can be complete, and each further one's wire time; `None`: not enforced.
    earliest: Option<(Instant, Duration)>,
    accepted: u32,
    /// Complete replies that came sooner than the wire allows after this request (a late reply of an earlier one,
    /// or servos answering faster than the return delay the driver was told).
    early: u32,
    anomaly: bool,
    echo_seen: bool,
    distinct_answer: bool,
    identical_taken: Option<usize>,
    /// Whether this bus's adapter echoes requests, once known.
    pub adapter_echoes: Option<bool>,
    pub echoes: u64,
    pub stray: u64,
    pub corrupt: u64,
}

impl Exchange {
    pub fn new(request: PacketBuf, expect: Expect) -> Self {
        let mut decoder = Decoder::new();
        // A longer LEN than the reply or the (echoed) request can have is corruption: reject at once.
        let reply_len = (expect.params + 2).min(MAX_LEN) as u8;
        let request_len = request.get(3).copied().unwrap_or(2);
        decoder.set_max_len(reply_len.max(request_len));
        let n = expect.ids.len();
        Self {
            request,
            expect,
            results: (0..n).map(|_| None).collect(),
            settled: vec![false; n],
            decoder,
            unattributed: None,
            earliest: None,
            accepted: 0,
            early: 0,
            anomaly: false,
            echo_seen: false,
            distinct_answer: false,
            identical_taken: None,
            adapter_echoes: None,
            echoes: 0,
            stray: 0,
            corrupt: 0,
        }
    }

    pub fn request(&self) -> &[u8] {
        &self.request
    }

    /// Wire time budget of the replies (return delay and bytes of each).
    pub fn reply_budget(&self, cfg: &BusConfig, baud: u32) -> Duration {
        let n = self.expect.ids.len() as u32;
        (cfg.return_delay + wire_time(packet_len(self.expect.params), baud)) * n
    }

    /// Arms the check that replies do not come sooner than physically possible after a request started at `t0`.
    pub fn enforce_wire_time(&mut self, t0: Instant, cfg: &BusConfig, baud: u32) {
        let per_reply = cfg.return_delay + wire_time(packet_len(self.expect.params), baud);
        // 10 % slack for adapters whose baud clock runs fast, and one byte for rounding.
        let first = t0 + wire_time(self.request.len(), baud).mul_f64(0.9);
        self.earliest = Some((first, per_reply.mul_f64(0.9).saturating_sub(wire_time(1, baud))));
    }

    /// The deadline of a transaction whose request is written at `t0`.
    pub fn deadline(&self, t0: Instant, cfg: &BusConfig, baud: u32) -> Instant {
        if self.expect.ids.is_empty() {
            return t0;
        }
        t0 + wire_time(self.request.len(), baud) + self.reply_budget(cfg, baud) + cfg.latency + cfg.margin
    }

    fn slot(&self, id: u8) -> Option<usize> {
        self.expect.ids.iter().position(|&i| i == id)
    }

    /// Bytes that were read at `now`.
    pub fn feed(&mut self, mut bytes: &[u8], now: Instant) {
        let op = self.expect.op;
        while !bytes.is_empty() {
            let n = self.decoder.push(bytes);
            bytes = &bytes[n..];
            while let Some(ev) = self.decoder.next() {
                match ev {
                    Ok(frame) => {
                        // A PING answered with only the voltage bit is byte for byte the PING itself: an identical
                        // frame is an adapter echo only while no answer could have come yet (or, with the wire check
                        // off, until a second identical one shows the first was the echo).
                        if frame.is_echo_of(&self.request) {
                            let too_early = self.earliest.is_some_and(|(first, per)| now < first + per);
                            let echo = too_early
                                || match self.adapter_echoes {
                                    // Learned from earlier traffic: an echoing adapter echoes first, once.
                                    Some(true) => !self.echo_seen,
                                    Some(false) => false,
                                    None => self.earliest.is_none() && !self.echo_seen,
                                };
                            if echo {
                                self.echoes += 1;
                                self.echo_seen = true;
                                continue;
                            }
                            // Taken as the answer; a different answer after it shows it was the echo after all.
                            self.identical_taken = self.slot(frame.id);
                        } else if let Some(slot) = self.slot(frame.id) {
                            self.distinct_answer = true;
                            if self.identical_taken == Some(slot) && frame.params.len() == self.expect.params {
                                self.identical_taken = None;
                                self.echoes += 1;
                                self.echo_seen = true;
                                self.settled[slot] = false;
                                self.accepted = self.accepted.saturating_sub(1);
                            }
                        }
                        let Some(slot) = self.slot(frame.id) else {
                            self.stray += 1;
                            continue;
                        };
                        if let Some((first, per)) = self.earliest
                            && now < first + per * (self.accepted + 1)
                        {
                            // Complete before our request could have been answered: a late reply to an earlier one.
                            self.stray += 1;
                            self.early += 1;
                            self.anomaly = true;
                            continue;
                        }
                        self.accepted += 1;
                        let id = frame.id;
                        if frame.params.len() != self.expect.params {
                            // Not an answer to this request (a late reply to another one, or garbage that framed).
                            self.anomaly = true;
                            self.accepted -= 1;
                            if !self.settled[slot] {
                                self.results[slot] = Some(Err(ServoError::Protocol {
                                    id,
                                    op,
                                    detail: format!(
                                        "{} parameter bytes, expected {}",
                                        frame.params.len(),
                                        self.expect.params
                                    ),
                                }));
                            }
                            continue;
                        }
                        if self.settled[slot] {
                            self.anomaly = true;
                            self.results[slot] = Some(Err(ServoError::DuplicateId { id, op }));
                            continue;
                        }
                        let result = if frame.code != 0 {
                            Err(ServoError::Fault { id, op, bits: frame.status_bits(), data: frame.params.to_vec() })
                        } else {
                            Ok(frame.params.to_vec())
                        };
                        self.results[slot] = Some(result);
                        self.settled[slot] = true;
                    }
                    Err(e) => {
                        self.corrupt += 1;
                        let id = match e {
                            DecodeError::Checksum { id, .. } | DecodeError::BadLength { id, .. } => id,
                        };
                        match self.slot(id) {
                            Some(slot) if !self.settled[slot] => {
                                self.results[slot] = Some(Err(ServoError::Corrupt { id, op, source: e }))
                            }
                            _ => self.unattributed = Some(e),
                        }
                    }
                }
            }
        }
    }

    /// What this transaction taught about the adapter: it echoes (an echo, then a different answer), or it does not
    /// (a different answer and no echo).
    pub fn learned_echo(&self) -> Option<bool> {
        match (self.echo_seen, self.distinct_answer) {
            (true, true) => Some(true),
            (false, true) => Some(false),
            _ => None,
        }
    }

    /// Every expected servo has a well-formed answer.
    pub fn complete(&self) -> bool {
        self.settled.iter().all(|&s| s)
    }

    /// True if the transaction ended with a servo silent or garbled: a late reply may still come.
    pub fn finish(self, timeout: Duration) -> (Vec<(u8, ServoResult)>, bool) {
        let op = self.expect.op;
        let pending = self.decoder.pending();
        let mut unattributed = self.unattributed;
        let mut truncated_reported = false;
        let mut dirty = self.anomaly;
        let early = self.early;
        let out = self
            .expect
            .ids
            .iter()
            .zip(self.results)
            .map(|(&id, r)| {
                let r = r.unwrap_or_else(|| {
                    dirty = true;
                    Err(if let Some(e) = unattributed.take() {
                        ServoError::Corrupt { id, op, source: e }
                    } else if pending > 0 && !truncated_reported {
                        truncated_reported = true;
                        ServoError::Truncated { id, op, got: pending }
                    } else {
                        ServoError::Timeout { id, op, timeout, early }
                    })
                });
                if matches!(r, Err(ref e) if e.is_transient()) {
                    dirty = true;
                }
                (id, r)
            })
            .collect();
        (out, dirty)
    }
}

/// The native bus driver over any [`Transport`].
pub struct Bus<T: Transport> {
    transport: T,
    cfg: BusConfig,
    stats: BusStats,
    /// A servo went silent or garbled in the last transaction: its late bytes may still be in flight.
    dirty: bool,
    /// When the bytes of the last unanswered request have left the wire (the adapter queues them).
    wire_free_at: Instant,
    /// Whether the adapter echoes requests, learned from traffic.
    adapter_echoes: Option<bool>,
    buf: Vec<u8>,
}

impl<T: Transport> Bus<T> {
    pub fn new(transport: T, cfg: BusConfig) -> Self {
        Self {
            transport,
            cfg,
            stats: BusStats::default(),
            dirty: false,
            wire_free_at: Instant::now(),
            adapter_echoes: None,
            buf: vec![0; 1024],
        }
    }

    pub fn config(&self) -> &BusConfig {
        &self.cfg
    }

    pub fn config_mut(&mut self) -> &mut BusConfig {
        &mut self.cfg
    }

    pub fn stats(&self) -> BusStats {
        self.stats
    }

    pub fn transport(&self) -> &T {
        &self.transport
    }

    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.transport
    }

    pub fn into_transport(self) -> T {
        self.transport
    }

    fn io(&self, source: std::io::Error) -> ServoError {
        ServoError::Io { port: self.transport.describe(), source }
    }

    /// Reads and drops whatever late servos still send, until the line has been quiet for one reply's worth of time
    /// (bounded, so a babbling device cannot hang the bus).
    fn drain(&mut self) -> Result<(), ServoError> {
        let quiet = self.cfg.quiet_window(self.transport.baud());
        let give_up = Instant::now() + quiet * 16;
        loop {
            let deadline = (Instant::now() + quiet).min(give_up);
            let n = self.transport.read(&mut self.buf, deadline).map_err(|e| self.io(e))?;
            if n == 0 || Instant::now() >= give_up {
                break;
            }
            self.stats.bytes_in += n as u64;
        }
        self.dirty = false;
        Ok(())
    }

    /// Runs one transaction and returns the per-servo results.
    pub(crate) fn transact(
        &mut self,
        request: PacketBuf,
        expect: Expect,
    ) -> Result<Vec<(u8, ServoResult)>, ServoError> {
        if self.dirty {
            self.drain()?;
        }
        self.transport.discard_input().map_err(|e| self.io(e))?;
        let baud = self.transport.baud();
        let mut ex = Exchange::new(request, expect);
        ex.adapter_echoes = self.adapter_echoes;
        // Bytes of an earlier request that expects no reply may still be on the wire ahead of ours.
        let t0 = Instant::now().max(self.wire_free_at);
        self.transport.write_all(ex.request()).map_err(|e| self.io(e))?;
        self.wire_free_at = t0 + wire_time(ex.request().len(), baud);
        self.stats.transactions += 1;
        self.stats.bytes_out += ex.request().len() as u64;
        let deadline = ex.deadline(t0, &self.cfg, baud);
        if self.cfg.enforce_wire_time {
            ex.enforce_wire_time(t0, &self.cfg, baud);
        }
        while !ex.complete() {
            let n = self.transport.read(&mut self.buf, deadline).map_err(|e| self.io(e))?;
            if n == 0 {
                break;
            }
            self.stats.bytes_in += n as u64;
            ex.feed(&self.buf[..n], Instant::now());
        }
        self.stats.echoes += ex.echoes;
        self.stats.stray += ex.stray;
        self.stats.corrupt += ex.corrupt;
        if let Some(e) = ex.learned_echo() {
            self.adapter_echoes = Some(e);
        }
        let (results, dirty) = ex.finish(deadline.saturating_duration_since(t0));
        self.stats.timeouts +=
            results.iter().filter(|(_, r)| matches!(r, Err(ServoError::Timeout { .. }))).count() as u64;
        self.dirty |= dirty;
        Ok(results)
    }

    /// A single-servo transaction, retried on transient failures.
    fn single(&mut self, request: PacketBuf, id: u8, params: usize, op: &'static str) -> ServoResult {
        let expects_reply = id != BROADCAST_ID;
        let mut attempt = 0;
        loop {
            let ids = if expects_reply { vec![id] } else { vec![] };
            let mut results = self.transact(request.clone(), Expect { op, ids, params })?;
            let r = results.pop().map(|(_, r)| r).unwrap_or(Ok(Vec::new()));
            match r {
                Err(e) if e.is_transient() && attempt < self.cfg.retries => {
                    attempt += 1;
                    self.stats.retries += 1;
                }
                r => return r,
            }
        }
    }

    fn replies_to_writes(&self, id: u8) -> bool {
        id != BROADCAST_ID && self.cfg.response_level >= 1
    }

    fn no_reply_expected(&mut self, request: PacketBuf, op: &'static str) -> Result<(), ServoError> {
        self.transact(request, Expect { op, ids: vec![], params: 0 })?;
        Ok(())
    }
}

impl<T: Transport> ServoBus for Bus<T> {
    fn backend(&self) -> &'static str {
        "native"
    }

    fn port_name(&self) -> String {
        self.transport.describe()
    }

    fn baud(&self) -> u32 {
        self.transport.baud()
    }

    fn set_baud(&mut self, baud: u32) -> Result<(), ServoError> {
        if crate::table::baud_code(baud).is_none() {
            return Err(ServoError::BadBaud(baud));
        }
        self.transport.set_baud(baud).map_err(|e| self.io(e))
    }

    fn ping(&mut self, id: u8) -> Result<StatusBits, ServoError> {
        let req = protocol::ping(id)?;
        match self.single(req, id, 0, "PING") {
            Ok(_) => Ok(StatusBits::empty()),
            Err(ServoError::Fault { bits, .. }) => Ok(bits),
            Err(e) => Err(e),
        }
    }

    fn read(&mut self, id: u8, addr: u8, len: u8) -> ServoResult {
        let req = protocol::read(id, addr, len)?;
        self.single(req, id, len as usize, "READ")
    }

    fn write(&mut self, id: u8, addr: u8, data: &[u8]) -> Result<(), ServoError> {
        let req = protocol::write(id, addr, data)?;
        if self.replies_to_writes(id) {
            self.single(req, id, 0, "WRITE").map(drop)
        } else {
            self.no_reply_expected(req, "WRITE")
        }
    }

    fn reg_write(&mut self, id: u8, addr: u8, data: &[u8]) -> Result<(), ServoError> {
        let req = protocol::reg_write(id, addr, data)?;
        if self.replies_to_writes(id) {
            self.single(req, id, 0, "REG_WRITE").map(drop)
        } else {
            self.no_reply_expected(req, "REG_WRITE")
        }
    }

    fn action(&mut self, id: u8) -> Result<(), ServoError> {
        let req = protocol::action(id)?;
        if self.replies_to_writes(id) {
            self.single(req, id, 0, "ACTION").map(drop)
        } else {
            self.no_reply_expected(req, "ACTION")
        }
    }

    fn command(&mut self, id: u8, instruction: Instruction) -> Result<(), ServoError> {
        let req = match instruction {
            Instruction::Restore => protocol::restore(id)?,
            Instruction::Reboot => protocol::reboot(id)?,
            Instruction::Reset => protocol::reset(id)?,
            other => {
                return Err(ServoError::Unsupported { backend: "native", op: other.name() });
            }
        };
        let op = instruction.name();
        if self.replies_to_writes(id) { self.single(req, id, 0, op).map(drop) } else { self.no_reply_expected(req, op) }
    }

    fn sync_write(&mut self, addr: u8, len: u8, entries: &[(u8, &[u8])]) -> Result<(), ServoError> {
        let req = protocol::sync_write(addr, len, entries)?;
        self.no_reply_expected(req, "SYNC_WRITE")
    }

    fn sync_read(&mut self, addr: u8, len: u8, ids: &[u8]) -> Result<Vec<(u8, ServoResult)>, ServoError> {
        let req = protocol::sync_read(addr, len, ids)?;
        let expect = Expect { op: "SYNC_READ", ids: ids.to_vec(), params: len as usize };
        let mut results = self.transact(req, expect)?;
        // Retry only the servos whose reply was lost or garbled; the others keep this transaction's values.
        for _ in 0..self.cfg.retries {
            let failed: Vec<u8> =
                results.iter().filter(|(_, r)| matches!(r, Err(e) if e.is_transient())).map(|(id, _)| *id).collect();
            if failed.is_empty() {
                break;
            }
            self.stats.retries += 1;
            let req = protocol::sync_read(addr, len, &failed)?;
            let again = self.transact(req, Expect { op: "SYNC_READ", ids: failed, params: len as usize })?;
            for (id, r) in again {
                if let Some(slot) = results.iter_mut().find(|(i, _)| *i == id) {
                    slot.1 = r;
                }
            }
        }
        Ok(results)
    }
}
