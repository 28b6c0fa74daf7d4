//! The async driver: the same transactions as [`crate::Bus`] (the sans-I/O [`Exchange`]), over any tokio byte stream —
//! a `tokio-serial` port for an async host, or a duplex pipe in tests.

use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::time::Instant;

use crate::bus::{BusConfig, BusStats, Exchange, Expect, ServoResult};
use crate::error::ServoError;
use crate::ops::{Goal, GoalPacket, StateFields, decode_state};
use crate::protocol::{self, PacketBuf};
use crate::status::StatusBits;
use crate::table::reg;
use crate::transport::wire_time;

/// Opens a serial port as an async stream (call inside a tokio runtime with I/O enabled).
pub fn open_serial(path: &str, baud: u32) -> Result<tokio_serial::SerialStream, ServoError> {
    use tokio_serial::SerialPortBuilderExt;
    tokio_serial::new(path, baud).open_native_async().map_err(|e| ServoError::Port {
        port: path.to_string(),
        detail: crate::transport::describe_open_error(path, &e),
    })
}

/// Async bus over a byte stream.
pub struct AsyncBus<S> {
    stream: S,
    name: String,
    baud: u32,
    cfg: BusConfig,
    stats: BusStats,
    dirty: bool,
    wire_free_at: Instant,
    buf: Vec<u8>,
}

impl<S: AsyncRead + AsyncWrite + Unpin> AsyncBus<S> {
    pub fn new(stream: S, name: impl Into<String>, baud: u32, cfg: BusConfig) -> Self {
        Self {
            stream,
            name: name.into(),
            baud,
            cfg,
            stats: BusStats::default(),
            dirty: false,
            wire_free_at: Instant::now(),
            buf: vec![0; 1024],
        }
    }

    pub fn stats(&self) -> BusStats {
        self.stats
    }

    fn io(&self, source: std::io::Error) -> ServoError {
        ServoError::Io { port: self.name.clone(), source }
    }

    async fn read_until(&mut self, deadline: Instant) -> Result<usize, ServoError> {
        match tokio::time::timeout_at(deadline, self.stream.read(&mut self.buf)).await {
            Ok(Ok(n)) => Ok(n),
            Ok(Err(e)) => Err(self.io(e)),
            Err(_) => Ok(0),
        }
    }

    async fn transact(&mut self, request: PacketBuf, expect: Expect) -> Result<Vec<(u8, ServoResult)>, ServoError> {
        if self.dirty {
            // A late reply of the last transaction must not be read as this one's.
            // Drain until the line is quiet for one reply's time (bounded).
            let quiet = self.cfg.quiet_window(self.baud);
            let give_up = Instant::now() + quiet * 16;
            while Instant::now() < give_up && self.read_until((Instant::now() + quiet).min(give_up)).await? > 0 {}
            self.dirty = false;
        }
        let mut ex = Exchange::new(request, expect);
        let t0 = Instant::now().max(self.wire_free_at);
        self.stream.write_all(ex.request()).await.map_err(|e| self.io(e))?;
        self.stream.flush().await.map_err(|e| self.io(e))?;
        self.wire_free_at = t0 + wire_time(ex.request().len(), self.baud);
        self.stats.transactions += 1;
        self.stats.bytes_out += ex.request().len() as u64;
        let deadline = Instant::from_std(ex.deadline(t0.into_std(), &self.cfg, self.baud));
        if self.cfg.enforce_wire_time {
            ex.enforce_wire_time(t0.into_std(), &self.cfg, self.baud);
        }
        while !ex.complete() {
            let n = self.read_until(deadline).await?;
            if n == 0 {
                break;
            }
            self.stats.bytes_in += n as u64;
            let chunk = self.buf[..n].to_vec();
            ex.feed(&chunk, std::time::Instant::now());
        }
        self.stats.echoes += ex.echoes;
        let (results, dirty) = ex.finish(deadline.saturating_duration_since(t0));
        self.dirty |= dirty;
        Ok(results)
    }

    async fn single(&mut self, request: PacketBuf, id: u8, params: usize, op: &'static str) -> ServoResult {
        let mut attempt = 0;
        loop {
            let mut r = self.transact(request.clone(), Expect { op, ids: vec![id], params }).await?;
            match r.pop().map(|(_, r)| r).unwrap_or(Ok(Vec::new())) {
                Err(e) if e.is_transient() && attempt < self.cfg.retries => attempt += 1,
                r => return r,
            }
        }
    }

    pub async fn ping(&mut self, id: u8) -> Result<StatusBits, ServoError> {
        match self.single(protocol::ping(id)?, id, 0, "PING").await {
            Ok(_) => Ok(StatusBits::empty()),
            Err(ServoError::Fault { bits, .. }) => Ok(bits),
            Err(e) => Err(e),
        }
    }

    pub async fn read(&mut self, id: u8, addr: u8, len: u8) -> ServoResult {
        self.single(protocol::read(id, addr, len)?, id, len as usize, "READ").await
    }

    pub async fn write(&mut self, id: u8, addr: u8, data: &[u8]) -> Result<(), ServoError> {
        self.single(protocol::write(id, addr, data)?, id, 0, "WRITE").await.map(drop)
    }

    pub async fn sync_write(&mut self, addr: u8, len: u8, entries: &[(u8, &[u8])]) -> Result<(), ServoError> {
        let req = protocol::sync_write(addr, len, entries)?;
        self.transact(req, Expect { op: "SYNC_WRITE", ids: vec![], params: 0 }).await.map(drop)
    }

    pub async fn sync_read(&mut self, addr: u8, len: u8, ids: &[u8]) -> Result<Vec<(u8, ServoResult)>, ServoError> {
        let req = protocol::sync_read(addr, len, ids)?;
        self.transact(req, Expect { op: "SYNC_READ", ids: ids.to_vec(), params: len as usize }).await
    }

    /// Goals of the control cycle, encoded and checked exactly as [`crate::ServoOps::sync_write_goals`] does.
    pub async fn sync_write_goals(&mut self, goals: &[Goal]) -> Result<(), ServoError> {
        let packet = GoalPacket::encode(goals)?;
        self.sync_write(packet.addr, packet.len(), &packet.entries()).await
    }

    pub async fn sync_read_state(
        &mut self,
        ids: &[u8],
        fields: StateFields,
    ) -> Result<crate::ops::StateResults, ServoError> {
        let r = self.sync_read(reg::PRESENT_POSITION.addr, fields.len(), ids).await?;
        Ok(r.into_iter().map(|(id, r)| (id, decode_state(id, r))).collect())
    }

    /// The deadline budget of a sync read of `n` servos, for callers that schedule around the bus.
    pub fn sync_read_budget(&self, n: usize, len: u8) -> Duration {
        wire_time(protocol::packet_len(2 + n), self.baud)
            + (self.cfg.return_delay + wire_time(protocol::packet_len(len as usize), self.baud)) * n as u32
    }
}
