//! The driver against the simulated bus: every operation, in-process and through a pseudo-terminal with the real
//! `serialport` code; every injected fault gives the right typed error and leaves the other servos' results intact.

use std::time::{Duration, Instant};

use hil_sim::servo::ServoParams;
use hil_sim::{PtyOptions, PtyServer, ServoFaults, SharedBus, SimBusConfig, SimTransport, link::lock};
use servo_ctl::table::reg;
use servo_ctl::{
    Bus, BusConfig, Goal, SerialTransport, ServoBus, ServoError, ServoOps, StateFields, StatusBits, TorqueMode,
    Transport,
};

/// Timeouts generous enough for a loaded 2-core CI machine; only a silent servo ever uses them up.
fn cfg() -> BusConfig {
    BusConfig { latency: Duration::from_millis(15), return_delay: Duration::from_micros(500), ..BusConfig::default() }
}

fn sim(servos: u8, pacing: bool) -> SharedBus {
    hil_sim::shared_bus(&SimBusConfig { servos, pacing, ..SimBusConfig::default() }, &ServoParams::default())
}

fn in_process(servos: u8) -> (Bus<SimTransport>, SharedBus) {
    let shared = sim(servos, true);
    (Bus::new(SimTransport::new(shared.clone()), cfg()), shared)
}

fn over_pty(servos: u8) -> (Bus<SerialTransport>, PtyServer) {
    let server = PtyServer::spawn(sim(servos, true)).expect("pty");
    let port = SerialTransport::open(server.path().to_str().unwrap(), 1_000_000).expect("open pty");
    (Bus::new(port, cfg()), server)
}

const IDS: [u8; 18] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18];

/// Every operation a user has, on any bus.
fn exercise_all_operations(bus: &mut dyn ServoBus, shared: &SharedBus) {
    // ping and scan
    assert_eq!(bus.ping(3).unwrap(), StatusBits::empty());
    assert!(matches!(bus.ping(40), Err(ServoError::Timeout { id: 40, .. })));
    let hits = bus.scan(0..=20, &mut |_| {}).unwrap();
    assert_eq!(hits.iter().map(|h| h.id).collect::<Vec<_>>(), IDS.to_vec());
    assert!(hits.iter().all(|h| h.model == Some(777)));

    // registers by name, with range checks
    assert_eq!(bus.read_reg(2, &reg::MODEL_NUMBER).unwrap(), 777);
    assert_eq!(bus.read_reg(2, &reg::PRESENT_VOLTAGE).unwrap(), 74);
    let r = bus.register(2, "goal-speed").unwrap();
    bus.write_reg(2, r, 1500).unwrap();
    assert_eq!(bus.read_reg(2, &reg::GOAL_SPEED).unwrap(), 1500);
    assert!(matches!(bus.register(2, "no_such"), Err(ServoError::UnknownRegister { .. })));
    assert!(matches!(bus.write_reg(2, &reg::PRESENT_POSITION, 5), Err(ServoError::ReadOnly { .. })));
    assert!(matches!(bus.write_reg(2, &reg::GOAL_POSITION, 4096), Err(ServoError::Value { id: 2, .. })));

    // EEPROM lock: refused while locked, written when unlocked, re-locked
    assert!(matches!(bus.write_reg(4, &reg::MAX_TEMPERATURE, 60), Err(ServoError::EepromLocked { id: 4, .. })));
    assert_eq!(bus.read_reg(4, &reg::MAX_TEMPERATURE).unwrap(), 70);
    bus.with_unlocked(4, &[(&reg::MAX_TEMPERATURE, 60)]).unwrap();
    assert_eq!(bus.read_reg(4, &reg::MAX_TEMPERATURE).unwrap(), 60);
    assert_eq!(bus.read_reg(4, &reg::LOCK).unwrap(), 1);

    // torque modes
    bus.torque(5, TorqueMode::On).unwrap();
    assert_eq!(bus.read_reg(5, &reg::TORQUE_ENABLE).unwrap(), 1);
    bus.torque(5, TorqueMode::Damped).unwrap();
    assert_eq!(bus.read_reg(5, &reg::TORQUE_ENABLE).unwrap(), 2);
    bus.torque(5, TorqueMode::Off).unwrap();
    assert_eq!(bus.read_reg(5, &reg::TORQUE_ENABLE).unwrap(), 0);

    // sync write of goals (with speed and acceleration), sync read of state: the servos move there
    let goals: Vec<Goal> = IDS
        .iter()
        .map(|&id| Goal { id, position: 2048 + 40 * id as i32, speed: Some(3000), acceleration: Some(0) })
        .collect();
    bus.sync_write_goals(&goals).unwrap();
    std::thread::sleep(Duration::from_millis(900));
    let states = bus.sync_read_state(&IDS, StateFields::Full).unwrap();
    assert_eq!(states.len(), 18);
    for ((id, s), g) in states.iter().zip(&goals) {
        let s = s.as_ref().unwrap_or_else(|e| panic!("servo {id}: {e}"));
        assert!((s.position - g.position).abs() <= 8, "servo {id} at {} not near {}", s.position, g.position);
        assert_eq!(s.voltage, Some(74));
    }
    assert_eq!(bus.read_reg(9, &reg::TORQUE_ENABLE).unwrap(), 1, "a goal write turns torque on");
    // an invalid goal anywhere sends nothing at all
    let before = lock(shared).requests_seen();
    let mut bad = goals.clone();
    bad[7].position = 5000;
    assert!(matches!(bus.sync_write_goals(&bad), Err(ServoError::Value { id: 8, .. })));
    assert_eq!(lock(shared).requests_seen(), before, "nothing was put on the wire");

    // change id: refused onto a taken id, done and verified onto a free one
    assert!(matches!(bus.change_id(6, 7), Err(ServoError::IdInUse { id: 7 })));
    bus.change_id(6, 30).unwrap();
    assert!(bus.ping(30).is_ok());
    assert!(matches!(bus.ping(6), Err(ServoError::Timeout { .. })));
    assert_eq!(bus.read_reg(30, &reg::LOCK).unwrap(), 1, "re-locked after the id change");
    bus.change_id(30, 6).unwrap();

    // offset calibration: present position becomes the middle
    bus.torque(10, TorqueMode::Off).unwrap();
    let off = bus.calibrate_middle(10).unwrap();
    assert!((off - 40 * 10).abs() <= 3, "servo 10 sat ≈400 steps from the middle, offset {off}");
    assert!((bus.read_reg(10, &reg::PRESENT_POSITION).unwrap() - 2048).abs() <= 2);
    assert_eq!(bus.read_reg(10, &reg::HOMING_OFFSET).unwrap(), off);

    // angle limits clamp a goal
    bus.set_angle_limits(11, 1900, 2200).unwrap();
    bus.sync_write_goals(&[Goal::position(11, 3000)]).unwrap();
    std::thread::sleep(Duration::from_millis(400));
    let p = bus.read_reg(11, &reg::PRESENT_POSITION).unwrap();
    assert!((p - 2200).abs() <= 8, "clamped to the max limit, at {p}");
    assert!(bus.set_angle_limits(11, 2200, 1900).is_err());

    // change baud: the servo follows, the host follows, the rest stay behind
    bus.change_baud(12, 500_000).unwrap();
    assert_eq!(bus.baud(), 500_000);
    assert!(bus.ping(12).is_ok());
    assert!(matches!(bus.ping(13), Err(ServoError::Timeout { .. })));
    bus.change_baud(12, 1_000_000).unwrap();
    assert!(bus.ping(13).is_ok());
    assert!(matches!(bus.change_baud(12, 9600), Err(ServoError::BadBaud(9600))));
}

#[test]
fn every_operation_in_process() {
    let (mut bus, shared) = in_process(18);
    exercise_all_operations(&mut bus, &shared);
}

#[test]
fn every_operation_over_a_pty_with_serialport() {
    let (mut bus, server) = over_pty(18);
    let shared = server.bus().clone();
    exercise_all_operations(&mut bus, &shared);
    drop(bus);
    server.stop().unwrap();
}

/// Runs a 18-servo state sync read and returns (errors of the faulty servo, ok count of the others).
fn sync_read_with_fault(bus: &mut dyn ServoBus) -> Vec<(u8, Result<servo_ctl::ServoState, ServoError>)> {
    bus.sync_read_state(&IDS, StateFields::Motion).unwrap()
}

fn assert_others_fine(states: &[(u8, Result<servo_ctl::ServoState, ServoError>)], faulty: u8) {
    for (id, r) in states {
        if *id != faulty {
            let s = r.as_ref().unwrap_or_else(|e| panic!("servo {id} lost its value to servo {faulty}'s fault: {e}"));
            assert!((s.position - 2048).abs() <= 4);
        }
    }
}

fn fault_suite(bus: &mut dyn ServoBus, shared: &SharedBus) {
    let set = |f: ServoFaults| lock(shared).set_faults(5, f);

    set(ServoFaults { no_reply: true, ..Default::default() });
    let s = sync_read_with_fault(bus);
    assert!(matches!(s[4].1, Err(ServoError::Timeout { id: 5, .. })), "{:?}", s[4].1);
    assert_others_fine(&s, 5);
    assert!(matches!(bus.read_reg(5, &reg::PRESENT_POSITION), Err(ServoError::Timeout { id: 5, .. })));

    set(ServoFaults { corrupt_byte: Some(7), ..Default::default() });
    let s = sync_read_with_fault(bus);
    assert!(matches!(s[4].1, Err(ServoError::Corrupt { id: 5, .. })), "{:?}", s[4].1);
    assert_others_fine(&s, 5);

    set(ServoFaults { truncate_to: Some(7), ..Default::default() });
    let s = sync_read_with_fault(bus);
    assert!(
        matches!(s[4].1, Err(ServoError::Truncated { id: 5, .. }) | Err(ServoError::Corrupt { id: 5, .. })),
        "{:?}",
        s[4].1
    );
    assert_others_fine(&s, 5);
    let r = bus.read_reg(5, &reg::PRESENT_POSITION);
    assert!(matches!(r, Err(ServoError::Truncated { id: 5, .. })), "{r:?}");

    // A reply that comes after the deadline is an error now, and never a value later.
    set(ServoFaults { late_s: 0.025, ..Default::default() });
    let r = bus.read_reg(5, &reg::GOAL_SPEED);
    assert!(matches!(r, Err(ServoError::Timeout { id: 5, .. })), "{r:?}");
    set(ServoFaults::default());
    bus.write_reg(5, &reg::GOAL_SPEED, 777).unwrap();
    assert_eq!(bus.read_reg(5, &reg::GOAL_SPEED).unwrap(), 777, "fresh value, not the late one");

    // Error bits: typed, carry the data, others untouched.
    lock(shared).force_error_bits(5, StatusBits::OVERLOAD | StatusBits::OVERHEAT);
    let s = sync_read_with_fault(bus);
    match &s[4].1 {
        Err(ServoError::Fault { id: 5, bits, data, .. }) => {
            assert_eq!(*bits, StatusBits::OVERLOAD | StatusBits::OVERHEAT);
            assert_eq!(data.len(), 6);
        }
        other => panic!("expected a fault, got {other:?}"),
    }
    assert_others_fine(&s, 5);
    assert_eq!(bus.ping(5).unwrap(), StatusBits::OVERLOAD | StatusBits::OVERHEAT);
    lock(shared).force_error_bits(5, StatusBits::empty());

    // Voltage sag below min_voltage (4.0 V): the servo's own voltage bit, and the reading shows the sag.
    lock(shared).set_supply_voltage(5, 3.5);
    let s = bus.sync_read_state(&IDS, StateFields::Full).unwrap();
    match &s[4].1 {
        Err(ServoError::Fault { bits, data, .. }) => {
            assert!(bits.contains(StatusBits::VOLTAGE));
            assert_eq!(data[6], 35);
        }
        other => panic!("expected a voltage fault, got {other:?}"),
    }
    lock(shared).set_supply_voltage(5, 7.4);

    // An adapter that echoes every request: recognised and skipped.
    lock(shared).bus_faults_mut().echo = true;
    let s = sync_read_with_fault(bus);
    assert!(s.iter().all(|(_, r)| r.is_ok()), "{s:?}");
    assert_eq!(bus.read_reg(3, &reg::MODEL_NUMBER).unwrap(), 777);
    lock(shared).bus_faults_mut().echo = false;

    // Two servos with id 5: their replies collide.
    lock(shared).add_servo(hil_sim::servo::VirtualServo::new(
        5,
        ServoParams { initial_angle: 1000.0 * servo_ctl::table::RAD_PER_STEP, ..ServoParams::default() },
    ));
    let r = bus.read_reg(5, &reg::PRESENT_POSITION);
    assert!(matches!(r, Err(ServoError::Corrupt { id: 5, .. }) | Err(ServoError::DuplicateId { id: 5, .. })), "{r:?}");
    assert!(bus.scan(5..=5, &mut |_| {}).is_err(), "a scan reports the clash instead of a servo");
    let s = sync_read_with_fault(bus);
    assert!(s[4].1.is_err());
    assert_others_fine(&s, 5);
}

#[test]
fn faults_in_process() {
    let (mut bus, shared) = in_process(18);
    fault_suite(&mut bus, &shared);
}

#[test]
fn faults_over_a_pty() {
    let (mut bus, server) = over_pty(18);
    let shared = server.bus().clone();
    fault_suite(&mut bus, &shared);
    drop(bus);
    server.stop().unwrap();
}

#[test]
fn invalid_commands_put_nothing_on_the_wire() {
    let (mut bus, shared) = in_process(3);
    lock(&shared).start_capture();
    assert!(bus.write_reg(1, &reg::GOAL_POSITION, -1).is_err());
    assert!(bus.write_reg(1, &reg::ID, 253).is_err());
    assert!(bus.write(253, 0x2A, &[0, 8]).is_err());
    assert!(bus.read(0xFE, 0x38, 2).is_err());
    assert!(bus.sync_read(0x38, 2, &[1, 2, 1]).is_err());
    assert!(bus.change_id(1, 253).is_err());
    assert!(bus.change_baud(1, 12345).is_err());
    assert!(bus.sync_write_goals(&[Goal::position(1, 2048), Goal::position(2, 9999)]).is_err());
    assert!(bus.set_baud(300).is_err());
    let cap = lock(&shared).take_capture();
    assert!(cap.host_bytes.is_empty(), "sent {:02X?}", cap.host_bytes);
}

#[test]
fn the_wire_carries_exactly_the_protocol_bytes() {
    let (mut bus, shared) = in_process(2);
    lock(&shared).start_capture();
    bus.ping(1).unwrap();
    bus.read(1, 0x38, 2).unwrap();
    bus.sync_write_goals(&[Goal::position(1, 2048), Goal::position(2, 0x07FF)]).unwrap();
    let cap = lock(&shared).take_capture();
    assert_eq!(cap.requests[0], [0xFF, 0xFF, 0x01, 0x02, 0x01, 0xFB]);
    assert_eq!(cap.requests[1], [0xFF, 0xFF, 0x01, 0x04, 0x02, 0x38, 0x02, 0xBE]);
    let sw = &cap.requests[2];
    assert_eq!(&sw[..7], &[0xFF, 0xFF, 0xFE, 3 * 2 + 4, 0x83, 0x2A, 0x02]);
    assert_eq!(&sw[7..13], &[1, 0x00, 0x08, 2, 0xFF, 0x07]);
}

#[test]
fn no_value_is_stale_after_a_timeout_storm() {
    // Servo 2 answers everything late, about at the deadline. Each round gives every servo a new value; whatever
    // arrives must be this round's value (or an error), never an earlier round's late bytes.
    let (mut bus, shared) = in_process(3);
    lock(&shared).set_faults(2, ServoFaults { late_s: 0.017, ..Default::default() });
    let mut timeouts = 0;
    for k in 0..8 {
        let v = 100 + k;
        bus.write_reg(1, &reg::GOAL_SPEED, v).unwrap();
        // The write executes even if its late reply misses the deadline.
        let _ = bus.write_reg(2, &reg::GOAL_SPEED, v);
        bus.write_reg(3, &reg::GOAL_SPEED, v).unwrap();
        let r = bus.sync_read(reg::GOAL_SPEED.addr, 2, &[1, 2, 3]).unwrap();
        let fresh = (v as u16).to_le_bytes().to_vec();
        match &r[1].1 {
            Err(ServoError::Timeout { id: 2, .. }) => timeouts += 1,
            Ok(data) => assert_eq!(data, &fresh, "round {k}: servo 2 handed back a stale value"),
            Err(e) => panic!("round {k}: {e}"),
        }
        assert_eq!(r[0].1.as_ref().unwrap(), &fresh);
        assert_eq!(r[2].1.as_ref().unwrap(), &fresh);
    }
    assert!(timeouts > 0, "the late servo should miss some deadlines");
}

#[test]
fn pacing_makes_the_wire_time_real() {
    // Paced in-process bus: an 18-servo position read cannot finish sooner than its bytes take at 1 Mbaud.
    let (mut bus, _shared) = in_process(18);
    let t0 = std::time::Instant::now();
    let r = bus.sync_read(reg::PRESENT_POSITION.addr, 2, &IDS).unwrap();
    let dt = t0.elapsed();
    assert!(r.iter().all(|(_, r)| r.is_ok()));
    // request 26 bytes + 18 replies of 8 bytes, plus 18 factory return delays of 500 µs
    let floor = servo_ctl::wire_time(26 + 18 * 8, 1_000_000) + Duration::from_micros(500) * 18;
    assert!(dt >= floor, "{dt:?} < {floor:?}");
}

/// Servos that answer sooner than the driver was told they can (return delay 0, driver told the factory 500 µs): the
/// driver refuses the impossible replies, and the error says why, pointing at the setting.
#[test]
fn a_return_delay_shorter_than_configured_is_named() {
    let twin = hil_sim::shared_bus(
        &SimBusConfig { servos: 18, pacing: true, return_delay_us: Some(0), ..SimBusConfig::default() },
        &ServoParams::default(),
    );
    let server = PtyServer::spawn(twin).expect("pty");
    let port = SerialTransport::open(server.path().to_str().unwrap(), 1_000_000).expect("open pty");
    let told = BusConfig { return_delay: Duration::from_micros(500), ..BusConfig::default() };
    let mut bus = Bus::new(port, told);
    let r = bus.sync_read_state(&IDS, StateFields::Full).expect("the request goes out");
    let errors: Vec<String> = r.iter().filter_map(|(_, r)| r.as_ref().err()).map(|e| e.to_string()).collect();
    assert!(!errors.is_empty(), "replies faster than possible are not taken");
    assert!(
        errors.iter().any(|e| e.contains("sooner than the configured return delay") && e.contains("register 7")),
        "{errors:?}"
    );
    // Told the truth, every servo answers.
    let mut bus = Bus::new(bus.into_transport(), BusConfig { return_delay: Duration::ZERO, ..BusConfig::default() });
    std::thread::sleep(Duration::from_millis(20));
    let mut ok = false;
    for _ in 0..3 {
        let r = bus.sync_read_state(&IDS, StateFields::Full).expect("the request goes out");
        if r.iter().all(|(_, r)| r.is_ok()) {
            ok = true;
            break;
        }
    }
    assert!(ok, "with the right return delay every servo answers");
}

#[test]
fn async_bus_over_a_pty_with_tokio_serial() {
    let server = PtyServer::spawn(sim(18, true)).expect("pty");
    let path = server.path().to_str().unwrap().to_string();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let port = servo_ctl::tokio_bus::open_serial(&path, 1_000_000).unwrap();
        let mut bus = servo_ctl::tokio_bus::AsyncBus::new(port, path.clone(), 1_000_000, cfg());
        assert_eq!(bus.ping(7).await.unwrap(), StatusBits::empty());
        assert!(matches!(bus.ping(99).await, Err(ServoError::Timeout { id: 99, .. })));
        let goals: Vec<Goal> = IDS.iter().map(|&id| Goal::position(id, 2100)).collect();
        bus.sync_write_goals(&goals).await.unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        let s = bus.sync_read_state(&IDS, StateFields::Motion).await.unwrap();
        for (id, r) in s {
            let st = r.unwrap_or_else(|e| panic!("servo {id}: {e}"));
            assert!((st.position - 2100).abs() <= 6);
        }
    });
    server.stop().unwrap();
}

#[test]
fn transports_report_port_errors_clearly() {
    let e = SerialTransport::open("/dev/definitely-not-here", 1_000_000).err().unwrap();
    let msg = e.to_string();
    assert!(msg.contains("/dev/definitely-not-here") && msg.contains("no such"), "{msg}");
    let t = SimTransport::new(sim(1, false));
    assert_eq!(t.describe(), "sim");
}

/// The driver's side of the timeline: a transport that notes when each write went out and each read came back.
struct Recorder {
    inner: SerialTransport,
    cycle: u32,
    writes: Vec<(Instant, usize, u32)>,
    /// (returned, bytes, deadline, index of the write before it)
    reads: Vec<(Instant, usize, Instant, usize)>,
}

impl Transport for Recorder {
    fn write_all(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.writes.push((Instant::now(), bytes.len(), self.cycle));
        self.inner.write_all(bytes)
    }
    fn read(&mut self, buf: &mut [u8], deadline: Instant) -> std::io::Result<usize> {
        let n = self.inner.read(buf, deadline)?;
        self.reads.push((Instant::now(), n, deadline, self.writes.len().wrapping_sub(1)));
        Ok(n)
    }
    fn discard_input(&mut self) -> std::io::Result<()> {
        self.inner.discard_input()
    }
    fn baud(&self) -> u32 {
        self.inner.baud()
    }
    fn set_baud(&mut self, baud: u32) -> std::io::Result<()> {
        self.inner.set_baud(baud)
    }
    fn describe(&self) -> String {
        self.inner.describe()
    }
}

/// A SYNC_READ that timed out, and where its time went, measured on the driver's and the twin's timelines. Its
/// deadline is a perfect wire's completion plus the adapter latency and the margin (1.5 ms); it timed out because
/// these delays together used that up.
#[derive(Debug)]
#[allow(dead_code)] // the fields are read through Debug, in the failure messages
struct TimedOut {
    cycle: u32,
    /// The twin's reply was due this much later than a perfect wire's completion: the request's bytes reaching the
    /// twin late (`request`: the kernel's pty delivery) or the servos still answering an earlier, late request.
    upstream: Duration,
    request: Duration,
    /// The reply went out this late after it was due (the twin's own account), of which the machine held the twin's
    /// thread `held`.
    twin: Duration,
    held: Duration,
    /// The reply reached the driver this long after it went out, or had not by the deadline (the kernel's pty
    /// delivery and the driver's wake-up).
    reply: Duration,
}

/// Lines the driver's timeline up with the twin's: every SYNC_READ that timed out, with its measured delays; `None`
/// for one whose reply the twin never scheduled.
fn timed_out_transactions(rec: &Recorder, log: &hil_sim::PtyLog, cfg: &BusConfig) -> Vec<Option<TimedOut>> {
    // The pty keeps the order of the bytes: the twin has all of a write once it has taken in as many bytes.
    let mut taken = log.received.iter().scan(0usize, |sum, &(at, n)| {
        *sum += n;
        Some((at, *sum))
    });
    let mut written = 0usize;
    let mut out = Vec::new();
    let mut current = None;
    for (i, &(at, n, cycle)) in rec.writes.iter().enumerate() {
        written += n;
        while current.is_none_or(|(_, sum)| sum < written) {
            current = taken.next();
            if current.is_none() {
                break;
            }
        }
        let Some((got, _)) = current else { break };
        // The transaction's own reads share its deadline (the drain before the next one has others).
        let reads: Vec<_> = rec.reads.iter().filter(|r| r.3 == i).collect();
        let Some(&&(_, _, deadline, _)) = reads.first() else { continue };
        let own: Vec<_> = reads.iter().filter(|r| r.2 == deadline).collect();
        if own.last().is_none_or(|r| r.1 > 0) {
            continue;
        }
        let perfect = deadline - cfg.latency - cfg.margin;
        // Its reply: the first burst due after the request was in, and no sooner than a perfect wire allows (an
        // earlier one is a late reply to an earlier request).
        let soonest = perfect.checked_sub(Duration::from_micros(20)).unwrap_or(perfect);
        let Some(b) = log.bursts.iter().find(|b| b.due >= got && b.due >= soonest) else {
            out.push(None);
            continue;
        };
        // Sent before the deadline: the driver had nothing by then, or got it at the first read after.
        let arrived = own.iter().find(|r| r.1 > 0 && r.0 >= b.sent).map_or(deadline, |r| r.0);
        out.push(Some(TimedOut {
            cycle,
            upstream: b.due.saturating_duration_since(perfect),
            request: got.saturating_duration_since(at),
            twin: b.late,
            held: b.held,
            reply: arrived.saturating_duration_since(b.sent),
        }));
    }
    out
}

/// What [`cycles_under_load`] saw.
struct LoadedRun {
    client: std::io::Result<()>,
    /// Cycles with a servo's result an error (and whether only as `DuplicateId`), and the errors other than timeouts.
    failed_cycles: Vec<(u32, bool)>,
    other_errors: Vec<ServoError>,
    timed_out: Vec<Option<TimedOut>>,
    twin: hil_sim::PtyTiming,
    seen: String,
}

/// `cycles` of the walking cycle of `humanoid servo bench` (18 goals out, 18 states in, return delay 0) against the
/// paced twin on a pty, while normal-priority threads keep every CPU busy and the client thread asks for SCHED_FIFO.
/// The driver keeps the robot's timeouts (1 ms adapter latency + 0.5 ms margin beyond the wire).
fn cycles_under_load(cycles: u32, twin: PtyOptions) -> LoadedRun {
    use servo_ctl::rt::{CONTROL_PRIORITY, promote_current_thread};
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, Ordering};

    let stop = Arc::new(AtomicBool::new(false));
    let cpus = std::thread::available_parallelism().map_or(2, |n| n.get());
    // Started before anything is promoted: they keep normal scheduling.
    let hogs: Vec<_> = (0..cpus + 1)
        .map(|_| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                while !stop.load(Ordering::Relaxed) {
                    std::hint::spin_loop();
                }
            })
        })
        .collect();
    let shared = hil_sim::shared_bus(
        &SimBusConfig { servos: 18, pacing: true, return_delay_us: Some(0), ..SimBusConfig::default() },
        &ServoParams::default(),
    );
    let server = PtyServer::spawn_with(shared, PtyOptions { log: true, ..twin }).expect("pty");
    let path = server.path().to_str().unwrap().to_string();
    let cfg = BusConfig { return_delay: Duration::ZERO, ..BusConfig::default() };
    let client = std::thread::spawn(move || {
        // Like a control loop, the thread that times the bus asks for SCHED_FIFO (on a thread of its own, so the
        // harness's threads keep their policy).
        let promoted = promote_current_thread(CONTROL_PRIORITY);
        let port = SerialTransport::open(&path, 1_000_000).expect("open pty");
        let rec = Recorder { inner: port, cycle: 0, writes: Vec::new(), reads: Vec::new() };
        let mut bus = Bus::new(rec, cfg);
        let (mut failed_cycles, mut other_errors) = (Vec::new(), Vec::new());
        for k in 0..cycles {
            bus.transport_mut().cycle = k;
            let goals: Vec<Goal> =
                IDS.iter().map(|&id| Goal::position(id, 2000 + (k as i32 * 7 + id as i32) % 100)).collect();
            bus.sync_write_goals(&goals).expect("sync write");
            let states = bus.sync_read_state(&IDS, StateFields::Motion).expect("sync read");
            let errors: Vec<_> = states.into_iter().filter_map(|(_, r)| r.err()).collect();
            if !errors.is_empty() {
                failed_cycles.push((k, errors.iter().all(|e| matches!(e, ServoError::DuplicateId { .. }))));
            }
            other_errors.extend(errors.into_iter().filter(|e| !matches!(e, ServoError::Timeout { .. })));
        }
        (promoted, failed_cycles, other_errors, bus.into_transport())
    });
    let (client, failed_cycles, other_errors, rec) = client.join().expect("client thread");
    stop.store(true, Ordering::Relaxed);
    for h in hogs {
        h.join().unwrap();
    }
    let (twin, log) = server.stop_with_log().expect("twin");
    let timed_out = timed_out_transactions(&rec, &log, &cfg);
    let summary = format!(
        "{cycles} cycles under {} busy threads: {} failed, {} SYNC_READs timed out ({} with the request reaching the \
         twin later than the margin); twin: {} bursts, {} later than {} µs ({} of its own doing), worst {} \
         µs, its thread held up to {} µs, realtime {}; client realtime {}",
        cpus + 1,
        failed_cycles.len(),
        timed_out.len(),
        timed_out.iter().flatten().filter(|t| t.request > cfg.margin).count(),
        twin.bursts,
        twin.late_bursts,
        twin.threshold_us,
        twin.late_own_bursts,
        twin.max_late_us,
        twin.max_held_us,
        twin.realtime,
        client.is_ok()
    );
    // The figures, for `cargo test -- --nocapture`.
    eprintln!("{summary}");
    let seen = format!("{summary}; timed out: {timed_out:?}");
    assert_eq!(twin.bursts, log.bursts.len() as u64, "{seen}");
    assert!(twin.bursts >= cycles as u64, "the twin must account for every reply it sent: {seen}");
    LoadedRun { client, failed_cycles, other_errors, timed_out, twin, seen }
}

/// (a) Every failure is accounted for: a cycle failed with a timeout had a SYNC_READ time out in it, and one that got
/// two answers from a servo (`DuplicateId`) took the late reply of a SYNC_READ timed out before, each late reply once;
/// every SYNC_READ that timed out has its reply in the twin's
/// log, so its time is accounted for on both timelines.
fn assert_every_failure_is_accounted_for(r: &LoadedRun) {
    let seen = &r.seen;
    for e in &r.other_errors {
        assert!(matches!(e, ServoError::DuplicateId { .. }), "a late reply cannot cause {e:?}: {seen}");
    }
    assert!(r.timed_out.iter().all(Option::is_some), "a SYNC_READ timed out that the twin never answered: {seen}");
    let timed_out: Vec<_> = r.timed_out.iter().flatten().collect();
    let mut late_replies_used = 0;
    for &(k, duplicates_only) in &r.failed_cycles {
        if duplicates_only {
            late_replies_used += 1;
            assert!(
                timed_out.iter().filter(|t| t.cycle <= k).count() >= late_replies_used,
                "cycle {k} got two answers with no late reply left to explain them: {seen}"
            );
        } else {
            assert!(timed_out.iter().any(|t| t.cycle == k), "cycle {k} failed with no SYNC_READ timed out: {seen}");
        }
    }
}

#[test]
fn the_pty_twin_keeps_the_wire_timing_under_cpu_load() {
    use servo_ctl::rt::HOW_TO_GRANT;
    // Twin and client under SCHED_FIFO (the twin's default).
    let r = cycles_under_load(400, PtyOptions::default());
    // Without SCHED_FIFO the client's own late wake-ups are timeouts, and this load is not survivable at the driver's
    // timeouts: say so, and how to grant it.
    assert!(
        r.twin.realtime && r.client.is_ok(),
        "SCHED_FIFO was refused (twin: {}; client: {}), so the simulated bus and the driver cannot keep the wire's \
         timing under CPU load here; {HOW_TO_GRANT}. {}",
        if r.twin.realtime { "granted" } else { "refused" },
        r.client.as_ref().err().map_or_else(|| "granted".to_string(), |e| format!("refused, {}", e.kind())),
        r.seen
    );
    // (b) With SCHED_FIFO the busy threads cannot take the CPU from the twin or the driver. Zero failures and zero
    // late bursts are not asserted: two things no thread of ours can be promoted past still hold bytes up now and
    // then, and both are measured. A kernel that does not preempt itself (`preempt=none`, as on the 2-core VM this
    // was written on) makes even a real-time thread wait for other processes' kernel work (the twin's `held`), and
    // the kernel's worker thread that moves every byte across a pty (normal priority; it moves a USB adapter's input
    // too) sometimes holds a request for milliseconds (`request`). Those SYNC_READs time out, refused as they must
    // be, and the accounting says where each was held. `cargo test -- --nocapture` prints the figures.
    assert_every_failure_is_accounted_for(&r);

    // The twin left under normal scheduling (as where SCHED_FIFO is refused) is late under the same load; its account
    // must still explain every timeout the driver reports.
    let r = cycles_under_load(400, PtyOptions { realtime_priority: None, ..PtyOptions::default() });
    assert!(!r.twin.realtime);
    assert_every_failure_is_accounted_for(&r);
}
