//! Feetech's own SDK (`scservo_sdk`, PyPI `feetech-servo-sdk`, checked against 1.0.0) as a second [`ServoBus`]
//! backend, through embedded CPython (pyo3).
//!
//! [`VendorBus`] drives the unmodified SDK — `PortHandler`, `PacketHandler(0)` (STS, little-endian), `GroupSyncRead`,
//! `GroupSyncWrite` — so the bytes on the wire and the timeouts are the SDK's. A small Python tap (`vendor/bridge.py`)
//! records what the SDK wrote and read, and `vendor/judge.rs` checks every value the SDK hands back against those
//! bytes, so the SDK's known faults come out as typed errors, never as data:
//! - after a servo fails in a sync read, `GroupSyncRead` stops reading and keeps the previous call's values for every
//!   later servo: those servos get a [`ServoError::Protocol`] saying so;
//! - an adapter that echoes the request: the SDK takes the echo for the answer (a READ returns the request's address
//!   and length as data, a WRITE's "error byte" is its instruction code): a `Protocol` error naming the echo;
//! - the SDK never discards input (its `clearPort` flushes output), so a late answer to an earlier request can be taken
//!   for the answer to this one: a reply made of bytes that were already waiting when the request went out is refused,
//!   and after any failed transaction the line is drained until quiet before the next request (as the native driver
//!   does).
//!
//! `GroupSyncRead` drops each reply's error byte; the bridge takes it from the SDK's own `readRx`, so a servo with
//! error bits is a [`ServoError::Fault`] with its data, as on the native backend. A PING answer with the voltage bit
//! is byte for byte the PING itself: the bridge waits one quiet window for the servo's own answer that would follow
//! an echo.
//!
//! Operations the SDK lacks ([`Instruction::Restore`], `Reboot`, `Reset`, PING to the broadcast id, 76 800 baud,
//! packets over its 250-byte limit) are [`ServoError::Unsupported`], checked before anything is sent; so is a write
//! that would switch a servo to a baud rate the SDK cannot follow. The SDK does not retry: [`BusConfig::retries`] and
//! [`BusConfig::enforce_wire_time`] do not apply; `return_delay`, `latency` and `margin` time the drain only, the SDK
//! sets its own timeouts ([`VendorBus::sdk_timeout`]).
//!
//! The interpreter is the libpython this crate was linked against (found at build time, as pyo3 does): a binary built
//! with this feature needs that shared library at run time. Where the SDK's packages come from, first match wins:
//! 1. `HUMANOID_PYTHON`: a Python interpreter; it is asked where its `scservo_sdk` and `serial` live. When it is set it
//!    is the only place looked at;
//! 2. `VIRTUAL_ENV`: an active virtual environment's `lib/pythonX.Y/site-packages`;
//! 3. `.venv` in the current directory or the nearest ancestor that has one;
//! 4. the workspace's `.venv` (the one `./run-tests` makes), as located when this crate was built;
//! 5. the embedded interpreter's own `sys.path` (a system-wide install).

mod judge;

use std::ffi::CString;
use std::path::{Path, PathBuf};
use std::time::Duration;

use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::{PyBytes, PyList, PyModule};

use crate::bus::{BusConfig, BusStats, ServoBus, ServoResult};
use crate::error::ServoError;
use crate::protocol::{self, BROADCAST_ID, Instruction, packet_len};
use crate::status::StatusBits;
use crate::table::{self, reg};
use crate::transport::wire_time;
use judge::{Accepted, Parsed, SyncOutcome, SyncRead, Tap, comm};

const BACKEND: &str = "vendor";

/// How to get the SDK, for every error that says it is missing.
pub const INSTALL_HINT: &str = "install Feetech's SDK from the workspace root with `python3 -m venv .venv && \
     .venv/bin/pip install -r tests/requirements.txt` (pinned feetech-servo-sdk==1.0.0 and pyserial==3.5), or `pip install \
     feetech-servo-sdk==1.0.0 pyserial` into the environment that VIRTUAL_ENV or HUMANOID_PYTHON names";

/// The SDK version the bridge's fault checks were written against.
pub const CHECKED_SDK_VERSION: &str = "1.0.0";

const BRIDGE_PY: &str = include_str!("vendor/bridge.py");

/// What was found when the SDK was loaded into the embedded interpreter.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SdkInfo {
    /// `feetech-servo-sdk`'s version (`unknown` when its metadata is missing).
    pub version: String,
    /// The embedded interpreter's version, `3.11.2`.
    pub python: String,
    /// Where the packages came from, in words (`HUMANOID_PYTHON=...`, `.venv at ...`, `the interpreter's sys.path`).
    pub location: String,
}

struct Sdk {
    bridge_class: Py<PyAny>,
    info: SdkInfo,
}

/// Loaded once per process; an error is kept too, so every open says the same thing.
static SDK: PyOnceLock<Result<Sdk, String>> = PyOnceLock::new();

fn missing(detail: String) -> ServoError {
    ServoError::Backend { backend: BACKEND, detail }
}

/// Checks that Python and Feetech's SDK can be loaded, without opening a port.
pub fn probe() -> Result<SdkInfo, ServoError> {
    Python::attach(|py| sdk(py).map(|s| s.info.clone()))
}

fn sdk(py: Python<'_>) -> Result<&Sdk, ServoError> {
    SDK.get_or_init(py, || load_sdk(py)).as_ref().map_err(|e| missing(e.clone()))
}

fn load_sdk(py: Python<'_>) -> Result<Sdk, String> {
    let v = py.version_info();
    let python = format!("{}.{}.{}", v.major, v.minor, v.patch);
    let mut looked = Vec::new();
    let site = locate_site((v.major, v.minor), &mut looked)?;
    let location = match &site {
        Some(s) => {
            prepend_sys_path(py, &s.dirs).map_err(|e| format!("cannot extend the embedded sys.path: {e}"))?;
            s.from.clone()
        }
        None => "the embedded interpreter's sys.path".to_string(),
    };
    for module in ["scservo_sdk", "serial"] {
        if let Err(e) = py.import(module) {
            let looked = if looked.is_empty() { String::new() } else { format!(" Looked at: {}.", looked.join("; ")) };
            return Err(format!(
                "Feetech's SDK is not available to the embedded Python {python}: `import {module}` failed ({e}); \
                 packages taken from {location}.{looked} To use --backend vendor, {INSTALL_HINT}"
            ));
        }
    }
    let version = py
        .import("importlib.metadata")
        .and_then(|m| m.call_method1("version", ("feetech-servo-sdk",)))
        .and_then(|v| v.extract::<String>())
        .unwrap_or_else(|_| "unknown".to_string());
    if version != CHECKED_SDK_VERSION {
        tracing::warn!(
            "vendor backend: feetech-servo-sdk {version} found, the bridge was checked against {CHECKED_SDK_VERSION}; \
             its timeouts and faults may differ"
        );
    }
    let code = CString::new(BRIDGE_PY).map_err(|e| format!("bridge.py: {e}"))?;
    let module = PyModule::from_code(py, &code, c"servo-ctl/src/vendor/bridge.py", c"humanoid_scservo_bridge")
        .map_err(|e| format!("cannot load the bridge module into Python {python}: {e}"))?;
    let bridge_class = module.getattr("Bridge").map_err(|e| format!("bridge.py: {e}"))?.unbind();
    Ok(Sdk { bridge_class, info: SdkInfo { version, python, location } })
}

fn prepend_sys_path(py: Python<'_>, dirs: &[PathBuf]) -> PyResult<()> {
    let path = py.import("sys")?.getattr("path")?;
    let path = path.cast::<PyList>()?;
    for dir in dirs.iter().rev() {
        let s = dir.to_string_lossy();
        if !path.contains(s.as_ref())? {
            path.insert(0, s.as_ref())?;
        }
    }
    Ok(())
}

/// Directories to put first on `sys.path`, and where they came from.
struct Site {
    dirs: Vec<PathBuf>,
    from: String,
}

/// Finds the SDK's packages (see the module doc for the order). `Ok(None)`: leave `sys.path` as it is.
fn locate_site(version: (u8, u8), looked: &mut Vec<String>) -> Result<Option<Site>, String> {
    if let Some(py) = std::env::var_os("HUMANOID_PYTHON").filter(|v| !v.is_empty()) {
        return ask_interpreter(Path::new(&py)).map(Some);
    }
    let mut venvs: Vec<(PathBuf, String)> = Vec::new();
    if let Some(v) = std::env::var_os("VIRTUAL_ENV").filter(|v| !v.is_empty()) {
        venvs.push((PathBuf::from(&v), format!("VIRTUAL_ENV={}", Path::new(&v).display())));
    }
    if let Ok(cwd) = std::env::current_dir()
        && let Some(dir) = cwd.ancestors().map(|a| a.join(".venv")).find(|d| d.is_dir())
    {
        venvs.push((dir.clone(), format!(".venv at {}", dir.display())));
    }
    let built = Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(".venv");
    venvs.push((built.clone(), format!("the workspace's .venv ({})", built.display())));
    for (venv, from) in venvs {
        match venv_site(&venv, version) {
            Some(dir) if has_packages(&dir) => return Ok(Some(Site { dirs: vec![dir], from })),
            Some(dir) => looked.push(format!("{from}: no scservo_sdk and serial in {}", dir.display())),
            None => looked.push(format!("{from}: no lib/python3.*/site-packages")),
        }
    }
    Ok(None)
}

fn has_packages(site: &Path) -> bool {
    site.join("scservo_sdk").join("__init__.py").is_file() && site.join("serial").join("__init__.py").is_file()
}

/// `<venv>/lib/pythonX.Y/site-packages`, the embedded interpreter's X.Y first (both packages are pure Python, so
/// another 3.x works too).
fn venv_site(venv: &Path, (major, minor): (u8, u8)) -> Option<PathBuf> {
    let lib = venv.join("lib");
    let exact = lib.join(format!("python{major}.{minor}")).join("site-packages");
    if exact.is_dir() {
        return Some(exact);
    }
    let mut others: Vec<PathBuf> = std::fs::read_dir(&lib)
        .ok()?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("python3"))
        .map(|e| e.path().join("site-packages"))
        .filter(|p| p.is_dir())
        .collect();
    others.sort();
    others.pop()
}

/// Asks the interpreter `HUMANOID_PYTHON` names where its `scservo_sdk` and `serial` packages live.
fn ask_interpreter(py: &Path) -> Result<Site, String> {
    let from = format!("HUMANOID_PYTHON={}", py.display());
    if !py.exists() {
        return Err(format!(
            "{from}: no such interpreter (unset it, or name a Python that has the SDK). To use --backend vendor, \
             {INSTALL_HINT}"
        ));
    }
    const SCRIPT: &str = "import os, scservo_sdk, serial\n\
                          for m in (scservo_sdk, serial): print(os.path.dirname(os.path.dirname(m.__file__)))";
    let out = std::process::Command::new(py)
        .args(["-c", SCRIPT])
        .output()
        .map_err(|e| format!("{from}: cannot run it ({e}). To use --backend vendor, {INSTALL_HINT}"))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        let last = err.lines().last().unwrap_or("").trim().to_string();
        return Err(format!("{from} cannot import Feetech's SDK ({last}). To use --backend vendor, {INSTALL_HINT}"));
    }
    let mut dirs: Vec<PathBuf> = Vec::new();
    for line in String::from_utf8_lossy(&out.stdout).lines().map(str::trim).filter(|l| !l.is_empty()) {
        let d = PathBuf::from(line);
        if !dirs.contains(&d) {
            dirs.push(d);
        }
    }
    Ok(Site { dirs, from })
}

/// The SDK's limits, read from the SDK itself at open.
#[derive(Debug, Clone, Copy)]
struct Limits {
    /// `TXPACKET_MAX_LEN`: the longest packet it sends.
    tx_max: usize,
    /// `RXPACKET_MAX_LEN`: the largest LEN byte it accepts in a reply.
    rx_max: usize,
    /// `LATENCY_TIMER` [ms], twice of which is in every timeout it sets.
    latency_timer_ms: f64,
}

/// A Python exception as a bus error: the port's own failures are I/O errors, the rest the SDK's or ours.
fn py_error(py: Python<'_>, port: &str, op: &str, e: PyErr) -> ServoError {
    let kind = e.get_type(py).name().map(|n| n.to_string()).unwrap_or_default();
    if kind.contains("Serial") || kind.contains("OSError") || kind.contains("IOError") {
        return ServoError::Io { port: port.to_string(), source: std::io::Error::other(format!("pyserial: {e}")) };
    }
    ServoError::Backend { backend: BACKEND, detail: format!("{op}: the SDK raised {e}") }
}

fn extract_error(op: &str, e: impl std::fmt::Display) -> ServoError {
    ServoError::Backend { backend: BACKEND, detail: format!("{op}: unexpected answer from bridge.py: {e}") }
}

/// One transaction's answer from `bridge.py`: the SDK's result code, error byte and data, and what the tap saw.
type RawOutcome = (i32, u8, Vec<u8>, Vec<u8>, Vec<u8>, usize, Vec<(Vec<u8>, i32, usize)>);

struct Outcome {
    result: i32,
    /// The error byte and data the SDK's own call returned.
    error: u8,
    data: Vec<u8>,
    tap: Tap,
}

fn outcome(raw: RawOutcome) -> Outcome {
    let (result, error, data, tx, rx, stale, frames) = raw;
    let frames = frames.into_iter().map(|(bytes, result, end)| Parsed { bytes, result, end }).collect();
    Outcome { result, error, data, tap: Tap { tx, rx, stale, frames } }
}

/// The bus through Feetech's Python SDK. See the module doc for what is checked and what differs from [`crate::Bus`].
pub struct VendorBus {
    bridge: Py<PyAny>,
    port: String,
    baud: u32,
    cfg: BusConfig,
    limits: Limits,
    /// Per STS baud code (`table::BAUD_RATES`): the SDK's PortHandler can open the port at that rate.
    sdk_bauds: [bool; 8],
    info: SdkInfo,
    /// A transaction failed: late bytes may still come; drain before the next request.
    dirty: bool,
    /// The adapter has been seen echoing requests.
    echoing: bool,
    stats: BusStats,
}

impl std::fmt::Debug for VendorBus {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VendorBus")
            .field("port", &self.port)
            .field("baud", &self.baud)
            .field("sdk", &self.info)
            .finish_non_exhaustive()
    }
}

impl VendorBus {
    /// Opens `port` at `baud` through the SDK's `PortHandler`. `cfg`'s return delay, latency and margin time the drain
    /// after a failure, `response_level` decides whether writes wait for a status; the SDK sets its own timeouts.
    pub fn open(port: &str, baud: u32, cfg: &BusConfig) -> Result<Self, ServoError> {
        let code = table::baud_code(baud).ok_or(ServoError::BadBaud(baud))?;
        Python::attach(|py| {
            let sdk = sdk(py)?;
            let bridge = sdk.bridge_class.bind(py).call1((port, baud)).map_err(|e| open_error(py, port, baud, e))?;
            let (tx_max, rx_max, latency_timer_ms): (usize, usize, f64) =
                bridge.call_method0("limits").and_then(|l| l.extract()).map_err(|e| extract_error("open", e))?;
            let port_handler = bridge.getattr("port").map_err(|e| extract_error("open", e))?;
            let mut sdk_bauds = [false; 8];
            for (ok, &b) in sdk_bauds.iter_mut().zip(table::BAUD_RATES.iter()) {
                let flag: i64 = port_handler.call_method1("getCFlagBaud", (b,)).and_then(|v| v.extract()).unwrap_or(-1);
                *ok = flag > 0;
            }
            // The SDK opened the port at `baud`, so it supports that rate whatever getCFlagBaud said.
            sdk_bauds[code as usize] = true;
            if cfg.retries > 0 {
                tracing::debug!("vendor backend: the SDK does not retry; retries = {} does not apply", cfg.retries);
            }
            Ok(Self {
                bridge: bridge.unbind(),
                port: port.to_string(),
                baud,
                cfg: *cfg,
                limits: Limits { tx_max, rx_max, latency_timer_ms },
                sdk_bauds,
                info: sdk.info.clone(),
                dirty: false,
                echoing: false,
                stats: BusStats::default(),
            })
        })
    }

    pub fn config(&self) -> &BusConfig {
        &self.cfg
    }

    /// Counters since the bus was opened (`echoes`: echoes caught; `stray`: frames the SDK parsed and passed over).
    pub fn stats(&self) -> BusStats {
        self.stats
    }

    pub fn sdk(&self) -> &SdkInfo {
        &self.info
    }

    /// The SDK's timeout for a transaction whose replies are `bytes` long: `bytes × 10 000 / baud` ms plus twice its
    /// `LATENCY_TIMER` (16 ms) plus 2 ms — 34 ms and a little at 1 Mbaud, whatever the return delay.
    pub fn sdk_timeout(&self, bytes: usize) -> Duration {
        let ms = bytes as f64 * 10_000.0 / self.baud as f64 + 2.0 * self.limits.latency_timer_ms + 2.0;
        Duration::from_secs_f64(ms.max(0.0) * 1e-3)
    }

    fn replies_to_writes(&self, id: u8) -> bool {
        id != BROADCAST_ID && self.cfg.response_level >= 1
    }

    /// Refuses a write that would set a servo to a baud rate the SDK cannot open the port at: the servo would be
    /// unreachable from this backend.
    fn check_baud_write(&self, addr: u8, data: &[u8]) -> Result<(), ServoError> {
        let at = reg::BAUD_RATE.addr;
        if let Some(&code) = at.checked_sub(addr).and_then(|i| data.get(i as usize))
            && self.sdk_bauds.get(code as usize) == Some(&false)
        {
            return Err(unsupported_baud(table::BAUD_RATES[code as usize]));
        }
        Ok(())
    }

    fn check_packet(&self, len: usize, what: &'static str) -> Result<(), ServoError> {
        if len > self.limits.tx_max {
            return Err(ServoError::Unsupported { backend: BACKEND, op: what });
        }
        Ok(())
    }

    /// Drains the line if the last transaction failed: the same quiet window as the native driver.
    fn prelude(&mut self, py: Python<'_>) -> Result<(), ServoError> {
        if !self.dirty {
            return Ok(());
        }
        let quiet = self.cfg.return_delay + wire_time(packet_len(8), self.baud) + self.cfg.latency + self.cfg.margin;
        let got = self.listen(py, quiet, quiet * 16)?;
        self.stats.bytes_in += got.len() as u64;
        self.dirty = false;
        Ok(())
    }

    /// What arrives until the line is quiet for `quiet` (at most `limit`).
    fn listen(&mut self, py: Python<'_>, quiet: Duration, limit: Duration) -> Result<Vec<u8>, ServoError> {
        let r = self
            .bridge
            .bind(py)
            .call_method1("drain", (quiet.as_secs_f64(), limit.as_secs_f64()))
            .map_err(|e| py_error(py, &self.port, "drain", e))?;
        r.extract::<Vec<u8>>().map_err(|e| extract_error("drain", e))
    }

    /// Calls one transaction method of the bridge.
    fn call<'py, A>(
        &mut self,
        py: Python<'py>,
        op: &'static str,
        method: &str,
        args: A,
    ) -> Result<Bound<'py, PyAny>, ServoError>
    where
        A: pyo3::call::PyCallArgs<'py>,
    {
        self.prelude(py)?;
        self.stats.transactions += 1;
        self.bridge.bind(py).call_method1(method, args).map_err(|e| {
            self.dirty = true;
            py_error(py, &self.port, op, e)
        })
    }

    fn count(&mut self, tap: &Tap, accepted: usize) {
        self.stats.bytes_out += tap.tx.len() as u64;
        self.stats.bytes_in += tap.rx.len() as u64;
        self.stats.stray += tap.skipped(accepted);
    }

    fn record(&mut self, r: &Result<Vec<u8>, ServoError>) {
        match r {
            Ok(_) | Err(ServoError::Fault { .. }) => {}
            Err(e) => {
                // Anything but an answer may leave bytes in flight.
                self.dirty = true;
                match e {
                    ServoError::Timeout { .. } => self.stats.timeouts += 1,
                    ServoError::Corrupt { .. } | ServoError::Truncated { .. } => self.stats.corrupt += 1,
                    _ => {}
                }
            }
        }
    }

    /// A transaction that expects one status packet with `params` parameter bytes from `id`.
    fn single<'py, A>(
        &mut self,
        py: Python<'py>,
        id: u8,
        op: &'static str,
        params: usize,
        method: &str,
        args: A,
    ) -> ServoResult
    where
        A: pyo3::call::PyCallArgs<'py>,
    {
        let raw: RawOutcome = self.call(py, op, method, args)?.extract().map_err(|e| extract_error(op, e))?;
        let out = outcome(raw);
        let timeout = self.sdk_timeout(packet_len(params));
        let r = if out.result == comm::SUCCESS {
            let accepted =
                out.tap.frames.iter().rev().find(|f| f.result == comm::SUCCESS && f.bytes.get(2) == Some(&id));
            match accepted {
                Some(frame) => {
                    let mut verdict = judge::judge_accepted(frame, &out.tap, params, self.echoing);
                    if let Accepted::Reply { error, params } = &verdict
                        && (*error != out.error || *params != out.data)
                    {
                        verdict = Accepted::Shape {
                            params: params.len(),
                            detail: "what the SDK returned differs from the frame it parsed".into(),
                        };
                    }
                    if matches!(verdict, Accepted::EchoOrReply { .. }) {
                        // An echo is followed by the servo's own answer; a genuine answer by silence.
                        let quiet = self.cfg.return_delay
                            + wire_time(packet_len(params), self.baud)
                            + self.cfg.latency
                            + self.cfg.margin;
                        let after = self.listen(py, quiet, quiet * 4)?;
                        self.stats.bytes_in += after.len() as u64;
                        if judge::has_frame_from(&after, id) {
                            verdict = Accepted::Echo;
                        }
                    }
                    match verdict {
                        Accepted::Echo => {
                            self.echoing = true;
                            self.stats.echoes += 1;
                        }
                        // An echo always comes before the answer and the SDK takes the first frame with the id: a
                        // genuine answer proves this request was not echoed.
                        Accepted::Reply { .. } => self.echoing = false,
                        _ => {}
                    }
                    judge::verdict_result(id, op, verdict)
                }
                None => Err(ServoError::Protocol {
                    id,
                    op,
                    detail: "the vendor SDK reported an answer but parsed no frame from this servo".into(),
                }),
            }
        } else {
            Err(judge::failure(id, op, out.result, out.tap.frames.last(), (params + 2).min(255) as u8, timeout))
        };
        self.count(&out.tap, usize::from(r.is_ok() || matches!(r, Err(ServoError::Fault { .. }))));
        self.record(&r);
        r
    }

    /// A transaction that expects no answer (broadcast, status return level 0, SYNC_WRITE).
    fn no_reply<'py, A>(&mut self, py: Python<'py>, op: &'static str, method: &str, args: A) -> Result<(), ServoError>
    where
        A: pyo3::call::PyCallArgs<'py>,
    {
        let raw: RawOutcome = self.call(py, op, method, args)?.extract().map_err(|e| extract_error(op, e))?;
        let out = outcome(raw);
        self.count(&out.tap, 0);
        match out.result {
            comm::SUCCESS => Ok(()),
            other => {
                self.dirty = true;
                Err(ServoError::Backend {
                    backend: BACKEND,
                    detail: format!("{op}: scservo_sdk returned {} ({other})", comm::name(other)),
                })
            }
        }
    }

    fn write_like(
        &mut self,
        method: &str,
        op: &'static str,
        id: u8,
        addr: u8,
        data: &[u8],
        packet: Result<protocol::PacketBuf, protocol::EncodeError>,
    ) -> Result<(), ServoError> {
        let packet = packet?;
        self.check_packet(packet.len(), "packets longer than scservo_sdk's TXPACKET_MAX_LEN (250 bytes)")?;
        self.check_baud_write(addr, data)?;
        let reply = self.replies_to_writes(id);
        Python::attach(|py| {
            let args = (id, addr, PyBytes::new(py, data), reply);
            if reply { self.single(py, id, op, 0, method, args).map(drop) } else { self.no_reply(py, op, method, args) }
        })
    }
}

fn unsupported_baud(baud: u32) -> ServoError {
    let op = match baud {
        76_800 => "76800 baud (scservo_sdk's PortHandler has no 76800 in its list of rates)",
        _ => "this baud rate (scservo_sdk's PortHandler refuses it)",
    };
    ServoError::Unsupported { backend: BACKEND, op }
}

fn open_error(py: Python<'_>, port: &str, baud: u32, e: PyErr) -> ServoError {
    let kind = e.get_type(py).name().map(|n| n.to_string()).unwrap_or_default();
    if kind == "ValueError" && e.to_string().contains("refuses") {
        return unsupported_baud(baud);
    }
    let errno: Option<i64> = e.value(py).getattr("errno").ok().and_then(|v| v.extract().ok());
    let detail = match errno {
        Some(2) => format!("no such serial device (is the adapter plugged in? `ls /dev/ttyUSB* /dev/ttyACM*`): {e}"),
        Some(13) => {
            format!("permission denied (add your user to the `dialout` group, or check the owner of {port}): {e}")
        }
        _ => format!("scservo_sdk's PortHandler cannot open it: {e}"),
    };
    ServoError::Port { port: port.to_string(), detail }
}

impl Drop for VendorBus {
    fn drop(&mut self) {
        // Closing is best effort: an error here has nobody to go to.
        Python::attach(|py| {
            let _ = self.bridge.bind(py).call_method0("close");
        });
    }
}

impl ServoBus for VendorBus {
    fn backend(&self) -> &'static str {
        BACKEND
    }

    fn port_name(&self) -> String {
        self.port.clone()
    }

    fn baud(&self) -> u32 {
        self.baud
    }

    fn set_baud(&mut self, baud: u32) -> Result<(), ServoError> {
        let code = table::baud_code(baud).ok_or(ServoError::BadBaud(baud))?;
        if !self.sdk_bauds[code as usize] {
            return Err(unsupported_baud(baud));
        }
        Python::attach(|py| {
            let ok: bool = self
                .bridge
                .bind(py)
                .call_method1("set_baud", (baud,))
                .map_err(|e| py_error(py, &self.port, "set_baud", e))?
                .extract()
                .map_err(|e| extract_error("set_baud", e))?;
            if !ok {
                return Err(unsupported_baud(baud));
            }
            // The SDK reopened the port, which dropped its input: nothing is left to drain.
            self.baud = baud;
            self.dirty = false;
            Ok(())
        })
    }

    fn ping(&mut self, id: u8) -> Result<StatusBits, ServoError> {
        protocol::ping(id)?;
        if id == BROADCAST_ID {
            return Err(ServoError::Unsupported {
                backend: BACKEND,
                op: "PING to the broadcast id (scservo_sdk refuses it)",
            });
        }
        let r = Python::attach(|py| self.single(py, id, "PING", 0, "ping", (id,)));
        match r {
            Ok(_) => Ok(StatusBits::empty()),
            Err(ServoError::Fault { bits, .. }) => Ok(bits),
            Err(e) => Err(e),
        }
    }

    fn read(&mut self, id: u8, addr: u8, len: u8) -> ServoResult {
        protocol::read(id, addr, len)?;
        if len as usize + 2 > self.limits.rx_max {
            return Err(ServoError::Unsupported {
                backend: BACKEND,
                op: "replies longer than scservo_sdk's RXPACKET_MAX_LEN (reads of more than 248 bytes)",
            });
        }
        Python::attach(|py| self.single(py, id, "READ", len as usize, "read", (id, addr, len)))
    }

    fn write(&mut self, id: u8, addr: u8, data: &[u8]) -> Result<(), ServoError> {
        self.write_like("write", "WRITE", id, addr, data, protocol::write(id, addr, data))
    }

    fn reg_write(&mut self, id: u8, addr: u8, data: &[u8]) -> Result<(), ServoError> {
        self.write_like("reg_write", "REG_WRITE", id, addr, data, protocol::reg_write(id, addr, data))
    }

    fn action(&mut self, id: u8) -> Result<(), ServoError> {
        protocol::action(id)?;
        if self.replies_to_writes(id) {
            return Python::attach(|py| self.single(py, id, "ACTION", 0, "action", (id,)).map(drop));
        }
        if id == BROADCAST_ID {
            return Python::attach(|py| self.no_reply(py, "ACTION", "action", (id,)));
        }
        // The SDK has no ACTION without a status: it waits out its timeout, and silence is the expected answer.
        match Python::attach(|py| self.single(py, id, "ACTION", 0, "action", (id,))) {
            Ok(_) | Err(ServoError::Fault { .. }) => Ok(()),
            Err(ServoError::Timeout { .. }) => {
                // Silence was the expected answer: not a timeout, nothing in flight.
                self.stats.timeouts = self.stats.timeouts.saturating_sub(1);
                self.dirty = false;
                Ok(())
            }
            Err(e) => Err(e),
        }
    }

    fn command(&mut self, id: u8, instruction: Instruction) -> Result<(), ServoError> {
        // Invalid ids are the same error as on the native backend; valid ones are refused before anything is sent.
        let op = match instruction {
            Instruction::Restore => {
                protocol::restore(id).map(|_| "RESTORE (scservo_sdk 1.0.0 has no such instruction)")
            }
            Instruction::Reboot => protocol::reboot(id).map(|_| "REBOOT (scservo_sdk 1.0.0 has no such instruction)"),
            Instruction::Reset => protocol::reset(id).map(|_| "RESET (scservo_sdk 1.0.0 has no such instruction)"),
            other => Ok(other.name()),
        }?;
        Err(ServoError::Unsupported { backend: BACKEND, op })
    }

    fn sync_write(&mut self, addr: u8, len: u8, entries: &[(u8, &[u8])]) -> Result<(), ServoError> {
        let packet = protocol::sync_write(addr, len, entries)?;
        self.check_packet(packet.len(), "SYNC_WRITE packets longer than scservo_sdk's TXPACKET_MAX_LEN (250 bytes)")?;
        for (_, data) in entries {
            self.check_baud_write(addr, data)?;
        }
        Python::attach(|py| {
            let list: Vec<(u8, Bound<'_, PyBytes>)> =
                entries.iter().map(|(id, d)| (*id, PyBytes::new(py, d))).collect();
            self.no_reply(py, "SYNC_WRITE", "sync_write", (addr, len, list))
        })
    }

    fn sync_read(&mut self, addr: u8, len: u8, ids: &[u8]) -> Result<Vec<(u8, ServoResult)>, ServoError> {
        let packet = protocol::sync_read(addr, len, ids)?;
        self.check_packet(packet.len(), "SYNC_READ packets longer than scservo_sdk's TXPACKET_MAX_LEN (250 bytes)")?;
        if len as usize + 2 > self.limits.rx_max {
            return Err(ServoError::Unsupported {
                backend: BACKEND,
                op: "replies longer than scservo_sdk's RXPACKET_MAX_LEN (reads of more than 248 bytes)",
            });
        }
        const OP: &str = "SYNC_READ";
        type RawSync = (
            i32,
            u8,
            Vec<u8>,
            Vec<u8>,
            Vec<u8>,
            usize,
            Vec<(Vec<u8>, i32, usize)>,
            Vec<bool>,
            Vec<Vec<u8>>,
            Vec<(u8, i32, u8, usize)>,
        );
        let raw: RawSync = Python::attach(|py| {
            self.call(py, OP, "sync_read", (addr, len, PyBytes::new(py, ids)))?
                .extract()
                .map_err(|e| extract_error(OP, e))
        })?;
        let (result, error, data, tx, rx, stale, frames, fresh, values, reads) = raw;
        let base = outcome((result, error, data, tx, rx, stale, frames));
        let reads = reads
            .into_iter()
            .map(|(id, result, error, frames_end)| SyncRead { id, result, error, frames_end })
            .collect();
        let out = SyncOutcome { tap: base.tap, reads, fresh, values };
        let timeout = self.sdk_timeout(packet_len(len as usize) * ids.len());
        let results = judge::judge_sync_read(ids, len, &out, timeout);
        let answered = results.iter().filter(|(_, r)| r.is_ok() || matches!(r, Err(ServoError::Fault { .. }))).count();
        self.count(&out.tap, answered);
        for (_, r) in &results {
            self.record(r);
        }
        Ok(results)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_install_hint_names_both_ways_to_install() {
        assert!(INSTALL_HINT.contains("python3 -m venv .venv && .venv/bin/pip install -r tests/requirements.txt"));
        assert!(INSTALL_HINT.contains("pip install feetech-servo-sdk==1.0.0 pyserial"));
    }

    #[test]
    fn venv_site_prefers_the_embedded_version() {
        let dir = std::env::temp_dir().join(format!("vendor-site-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        for v in ["python3.9", "python3.11"] {
            std::fs::create_dir_all(dir.join("lib").join(v).join("site-packages")).unwrap();
        }
        assert_eq!(venv_site(&dir, (3, 11)), Some(dir.join("lib/python3.11/site-packages")));
        assert_eq!(venv_site(&dir, (3, 13)), Some(dir.join("lib/python3.9/site-packages")));
        assert_eq!(venv_site(&dir.join("nope"), (3, 11)), None);
        assert!(!has_packages(&dir.join("lib/python3.11/site-packages")));
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_missing_interpreter_is_a_clear_error() {
        let e = ask_interpreter(Path::new("/nonexistent/bin/python")).err().unwrap();
        assert!(e.contains("HUMANOID_PYTHON=/nonexistent/bin/python: no such interpreter"), "{e}");
        assert!(e.contains("pip install feetech-servo-sdk==1.0.0 pyserial"), "{e}");
    }
}
