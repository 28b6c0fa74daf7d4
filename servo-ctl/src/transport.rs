//! Byte transports under the bus: a blocking serial port, and the trait any other link (the in-process simulated bus,
//! a test capture) implements.

use std::io;
use std::time::{Duration, Instant};

/// A half-duplex byte link. The bus owns timing: a transport only moves bytes and honours deadlines.
pub trait Transport: Send {
    /// Puts `bytes` on the wire (hands them to the OS / adapter).
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()>;
    /// Reads what arrives, waiting at most until `deadline`; `Ok(0)` means the deadline passed with nothing.
    fn read(&mut self, buf: &mut [u8], deadline: Instant) -> io::Result<usize>;
    /// Drops bytes received and not yet read, so a new transaction never sees an old reply.
    fn discard_input(&mut self) -> io::Result<()>;
    /// The line's baud rate (the bus derives its timeouts from it).
    fn baud(&self) -> u32;
    fn set_baud(&mut self, baud: u32) -> io::Result<()>;
    /// A name for errors and logs (the device path, `sim`).
    fn describe(&self) -> String;
}

impl<T: Transport + ?Sized> Transport for Box<T> {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        (**self).write_all(bytes)
    }
    fn read(&mut self, buf: &mut [u8], deadline: Instant) -> io::Result<usize> {
        (**self).read(buf, deadline)
    }
    fn discard_input(&mut self) -> io::Result<()> {
        (**self).discard_input()
    }
    fn baud(&self) -> u32 {
        (**self).baud()
    }
    fn set_baud(&mut self, baud: u32) -> io::Result<()> {
        (**self).set_baud(baud)
    }
    fn describe(&self) -> String {
        (**self).describe()
    }
}

/// A serial port through the `serialport` crate: a USB-TTL adapter, or a pseudo-terminal (the simulated bus).
pub struct SerialTransport {
    port: Box<dyn serialport::SerialPort>,
    path: String,
    baud: u32,
}

/// Why a port could not be opened, in words a user can act on.
pub fn describe_open_error(path: &str, e: &serialport::Error) -> String {
    use serialport::ErrorKind;
    match e.kind() {
        ErrorKind::NoDevice => {
            format!("no such serial device (is the adapter plugged in? `ls /dev/ttyUSB* /dev/ttyACM*`): {e}")
        }
        ErrorKind::Io(io::ErrorKind::NotFound) => {
            "no such serial device (is the adapter plugged in? `ls /dev/ttyUSB* /dev/ttyACM*`)".into()
        }
        ErrorKind::Io(io::ErrorKind::PermissionDenied) => {
            format!("permission denied (add your user to the `dialout` group, or check the owner of {path})")
        }
        ErrorKind::InvalidInput => format!("invalid port settings: {e}"),
        _ => format!("cannot open: {e}"),
    }
}

impl SerialTransport {
    /// Opens `path` at `baud`, 8N1, no flow control.
    pub fn open(path: &str, baud: u32) -> Result<Self, crate::ServoError> {
        let port = serialport::new(path, baud)
            .data_bits(serialport::DataBits::Eight)
            .parity(serialport::Parity::None)
            .stop_bits(serialport::StopBits::One)
            .flow_control(serialport::FlowControl::None)
            .timeout(Duration::from_millis(10))
            .open()
            .map_err(|e| crate::ServoError::Port { port: path.to_string(), detail: describe_open_error(path, &e) })?;
        warn_ftdi_latency(path);
        Ok(Self { port, path: path.to_string(), baud })
    }
}

/// FTDI adapters buffer replies for 16 ms by default, which caps the loop at ≈30 Hz; say so once at open.
fn warn_ftdi_latency(path: &str) {
    let Some(name) = std::path::Path::new(path).file_name().and_then(|n| n.to_str()) else { return };
    let sys = format!("/sys/bus/usb-serial/devices/{name}/latency_timer");
    if let Ok(text) = std::fs::read_to_string(&sys)
        && let Ok(ms) = text.trim().parse::<u32>()
        && ms > 1
    {
        tracing::warn!("{path}: USB latency timer is {ms} ms; set it to 1 for fast loops: echo 1 | sudo tee {sys}");
    }
}

impl Transport for SerialTransport {
    fn write_all(&mut self, bytes: &[u8]) -> io::Result<()> {
        io::Write::write_all(&mut self.port, bytes)?;
        io::Write::flush(&mut self.port)
    }

    fn read(&mut self, buf: &mut [u8], deadline: Instant) -> io::Result<usize> {
        let now = Instant::now();
        if now >= deadline {
            return Ok(0);
        }
        // serialport's timeout is a plain field read by its poll(): cheap to set per call.
        self.port.set_timeout(deadline - now).map_err(io::Error::other)?;
        match io::Read::read(&mut self.port, buf) {
            Ok(n) => Ok(n),
            Err(e) if e.kind() == io::ErrorKind::TimedOut || e.kind() == io::ErrorKind::WouldBlock => Ok(0),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => Ok(0),
            Err(e) => Err(e),
        }
    }

    fn discard_input(&mut self) -> io::Result<()> {
        self.port.clear(serialport::ClearBuffer::Input).map_err(io::Error::other)
    }

    fn baud(&self) -> u32 {
        self.baud
    }

    fn set_baud(&mut self, baud: u32) -> io::Result<()> {
        self.port.set_baud_rate(baud).map_err(io::Error::other)?;
        self.baud = baud;
        Ok(())
    }

    fn describe(&self) -> String {
        self.path.clone()
    }
}

/// Time `bytes` take on a UART at `baud` (8N1: 10 bits a byte).
pub fn wire_time(bytes: usize, baud: u32) -> Duration {
    Duration::from_nanos((bytes as u64 * 10 * 1_000_000_000) / baud.max(1) as u64)
}
