//! The driver against the simulated bus: every operation, in-process and through a pseudo-terminal with the real
//! `serialport` code; every injected fault gives the right typed error and leaves the other servos' results intact.

use std::time::Duration;

use hil_sim::servo::ServoParams;
use hil_sim::{PtyServer, ServoFaults, SharedBus, SimBusConfig, SimTransport, link::lock};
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
