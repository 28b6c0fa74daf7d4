//! Ways to reach the simulated bus: in-process (a `servo_ctl::Transport`) and a Linux pseudo-terminal that any serial
//! program — our `serialport` driver, the vendor's Python SDK, minicom — opens like a USB-TTL adapter.
//!
//! Both map wall time to the bus's simulated nanoseconds, so pacing delivers each byte when it would have arrived at
//! the baud rate.

use std::io;
use std::os::fd::{AsFd, AsRawFd, OwnedFd};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use servo_ctl::Transport;

use crate::bus::SimBus;

/// A simulated bus shared between its link and the test or tool that injects faults into it.
pub type SharedBus = Arc<Mutex<SimBus>>;

/// Locks the bus, recovering from a poisoned lock (a panicking test thread must not wedge the simulator).
pub fn lock(bus: &SharedBus) -> MutexGuard<'_, SimBus> {
    bus.lock().unwrap_or_else(|e| e.into_inner())
}

fn ns_since(start: Instant, t: Instant) -> u64 {
    t.saturating_duration_since(start).as_nanos() as u64
}

/// Waits until `target`: sleeps while far, spins the last stretch (sleep overshoots by tens of µs, which pacing at
/// 10 µs a byte cannot afford).
fn wait_until(target: Instant) {
    loop {
        let now = Instant::now();
        if now >= target {
            return;
        }
        let left = target - now;
        if left > Duration::from_micros(300) {
            std::thread::sleep(left - Duration::from_micros(200));
        } else {
            std::hint::spin_loop();
        }
    }
}

/// The in-process link: the driver's `Bus` talks to the simulated servos without any OS device.
pub struct SimTransport {
    bus: SharedBus,
    start: Instant,
    out: Vec<u8>,
}

impl SimTransport {
    pub fn new(bus: SharedBus) -> Self {
        Self { bus, start: Instant::now(), out: Vec::new() }
    }

    pub fn bus(&self) -> &SharedBus {
        &self.bus
    }
}

impl Transport for SimTransport {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        let now = ns_since(self.start, Instant::now());
        let mut bus = lock(&self.bus);
        bus.advance(now);
        bus.receive(bytes, now);
        Ok(())
    }

    fn read(&mut self, buf: &mut [u8], deadline: Instant) -> io::Result<usize> {
        loop {
            if !self.out.is_empty() {
                let n = buf.len().min(self.out.len());
                buf[..n].copy_from_slice(&self.out[..n]);
                self.out.drain(..n);
                return Ok(n);
            }
            let now = Instant::now();
            let next = {
                let mut bus = lock(&self.bus);
                bus.take_due(ns_since(self.start, now), &mut self.out);
                bus.next_due()
            };
            if !self.out.is_empty() {
                continue;
            }
            if now >= deadline {
                return Ok(0);
            }
            let wake = match next {
                Some(ns) => (self.start + Duration::from_nanos(ns)).min(deadline),
                None => deadline.min(now + Duration::from_millis(1)),
            };
            wait_until(wake);
        }
    }

    fn discard_input(&mut self) -> io::Result<()> {
        self.out.clear();
        let now = ns_since(self.start, Instant::now());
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
        "sim".into()
    }
}

/// A simulated bus served on a pseudo-terminal until dropped or stopped.
pub struct PtyServer {
    path: PathBuf,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<io::Result<()>>>,
    bus: SharedBus,
}

/// Why the pty could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PtyError {
    #[error("cannot open a pseudo-terminal: {0}")]
    Open(nix::Error),
    #[error("cannot configure the pseudo-terminal: {0}")]
    Termios(nix::Error),
    #[error("cannot start the pty thread: {0}")]
    Thread(io::Error),
}

impl PtyServer {
    /// Opens a pty and serves `bus` on it from a thread. The slave side is put in raw mode and held open, so the
    /// server survives clients opening and closing it.
    pub fn spawn(bus: SharedBus) -> Result<Self, PtyError> {
        use nix::sys::termios;
        let pty = nix::pty::openpty(None, None).map_err(PtyError::Open)?;
        let path = nix::unistd::ttyname(pty.slave.as_fd()).map_err(PtyError::Open)?;
        let mut t = termios::tcgetattr(pty.slave.as_fd()).map_err(PtyError::Termios)?;
        termios::cfmakeraw(&mut t);
        termios::tcsetattr(pty.slave.as_fd(), termios::SetArg::TCSANOW, &t).map_err(PtyError::Termios)?;
        let stop = Arc::new(AtomicBool::new(false));
        let (b, s) = (bus.clone(), stop.clone());
        let (master, slave) = (pty.master, pty.slave);
        let thread = std::thread::Builder::new()
            .name("sim-pty".into())
            .spawn(move || serve(master, slave, b, s))
            .map_err(PtyError::Thread)?;
        Ok(Self { path, stop, thread: Some(thread), bus })
    }

    /// The device path a serial program opens (`/dev/pts/N`).
    pub fn path(&self) -> &std::path::Path {
        &self.path
    }

    pub fn bus(&self) -> &SharedBus {
        &self.bus
    }

    /// Stops serving and returns the thread's I/O error, if it had one.
    pub fn stop(mut self) -> io::Result<()> {
        self.stop.store(true, Ordering::SeqCst);
        match self.thread.take().map(|t| t.join()) {
            Some(Ok(r)) => r,
            Some(Err(_)) => Err(io::Error::other("pty thread panicked")),
            None => Ok(()),
        }
    }

    /// Serves until `stop` is set (for `humanoid servo sim --pty`).
    pub fn run_until(self, stop: &AtomicBool) -> io::Result<()> {
        while !stop.load(Ordering::SeqCst) {
            if self.thread.as_ref().is_some_and(|t| t.is_finished()) {
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        self.stop()
    }
}

impl Drop for PtyServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The line rate the client set on the pty (termios2 on Linux; custom rates like 1 Mbaud included).
fn line_baud(slave: &OwnedFd) -> Option<u32> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: TCGETS2 fills a termios2 struct for a valid tty fd; the fd is owned and open.
        let mut t2: libc::termios2 = unsafe { std::mem::zeroed() };
        let r = unsafe { libc::ioctl(slave.as_raw_fd(), libc::TCGETS2, &mut t2) };
        if r == 0 && t2.c_ospeed > 0 {
            return Some(t2.c_ospeed);
        }
        None
    }
    #[cfg(not(target_os = "linux"))]
    {
        let _ = slave;
        None
    }
}

fn serve(master: OwnedFd, slave: OwnedFd, bus: SharedBus, stop: Arc<AtomicBool>) -> io::Result<()> {
    use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
    let start = Instant::now();
    let mut buf = [0u8; 1024];
    let mut out = Vec::with_capacity(1024);
    let fd = master.as_raw_fd();
    while !stop.load(Ordering::Relaxed) {
        let next_due = lock(&bus).next_burst_end().map(|ns| start + Duration::from_nanos(ns));
        let now = Instant::now();
        // Sleep in poll until input or until the next byte is nearly due; spin the last stretch.
        let timeout = match next_due {
            Some(due) if due <= now => Duration::ZERO,
            Some(due) => (due - now).saturating_sub(Duration::from_micros(200)),
            None => Duration::from_millis(20),
        };
        let ms = timeout.as_millis().min(20) as u16;
        let mut fds = [PollFd::new(master.as_fd(), PollFlags::POLLIN)];
        let ready = match poll(&mut fds, PollTimeout::from(ms)) {
            Ok(n) => n > 0,
            Err(nix::errno::Errno::EINTR) => false,
            Err(e) => return Err(io::Error::from(e)),
        };
        if ready && fds[0].revents().is_some_and(|r| r.contains(PollFlags::POLLIN)) {
            // SAFETY: reading into a stack buffer from an owned, open fd.
            let n = unsafe { libc::read(fd, buf.as_mut_ptr().cast(), buf.len()) };
            if n > 0 {
                let now_ns = ns_since(start, Instant::now());
                let mut b = lock(&bus);
                if let Some(baud) = line_baud(&slave) {
                    b.set_baud(baud);
                }
                b.advance(now_ns);
                b.receive(&buf[..n as usize], now_ns);
            } else if n < 0 {
                let e = io::Error::last_os_error();
                // EIO: no client has the slave open right now (we hold it, so this is transient).
                if e.raw_os_error() != Some(libc::EIO) && e.kind() != io::ErrorKind::WouldBlock {
                    return Err(e);
                }
                std::thread::sleep(Duration::from_millis(1));
            }
        }
        let due = lock(&bus).next_burst_end().map(|ns| start + Duration::from_nanos(ns));
        if let Some(due) = due {
            if due > Instant::now() + Duration::from_micros(250) {
                continue;
            }
            wait_until(due);
            out.clear();
            lock(&bus).take_due(ns_since(start, Instant::now()), &mut out);
            let mut off = 0;
            while off < out.len() {
                // SAFETY: writing from a live Vec to an owned, open fd.
                let n = unsafe { libc::write(fd, out[off..].as_ptr().cast(), out.len() - off) };
                if n < 0 {
                    let e = io::Error::last_os_error();
                    if e.kind() == io::ErrorKind::Interrupted || e.kind() == io::ErrorKind::WouldBlock {
                        continue;
                    }
                    return Err(e);
                }
                off += n as usize;
            }
        }
    }
    drop(slave);
    Ok(())
}
