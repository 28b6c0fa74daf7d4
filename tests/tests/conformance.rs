//! Conformance: our driver against Feetech's own SDK, and the SDK against our simulator.
//!
//! One list of scenarios ([`SCENARIOS`]) runs against the simulated bus on a pseudo-terminal with both backends: the
//! native driver (`Bus<SerialTransport>`) and the vendor SDK bridge (`VendorBus`, scservo_sdk through pyo3). Each
//! scenario asserts its own results for each backend (the same results, except where a difference is justified and
//! named), and the requests each backend put on the wire, captured at the simulated bus, are compared frame by frame:
//! identical, identical but for the native driver's retries (the SDK has none), or different for a named reason.
//!
//! A second test drives the simulator with the unmodified SDK in a plain Python process (every kind of call the SDK has) and
//! checks every answer against the simulated servos' memory: the simulator must accept all the SDK sends and answer it
//! correctly. It also shows the SDK's two known faults the bridge guards against: stale values after a silent servo
//! in a GroupSyncRead, and an echoing adapter's echo taken for the answer.

use std::io::{BufRead, BufReader, Write};
use std::panic::AssertUnwindSafe;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use hil_sim::servo::{ServoParams, VirtualServo};
use hil_sim::{BusFaults, Capture, PtyServer, ServoFaults, SharedBus, SimBus, SimBusConfig, link::lock};
use servo_ctl::protocol::{self, Instruction, Request};
use servo_ctl::table::{MEMORY_SIZE, RAD_PER_STEP, reg};
use servo_ctl::vendor::VendorBus;
use servo_ctl::{
    Bus, BusConfig, Decoder, Goal, SerialTransport, ServoBus, ServoError, ServoOps, StateFields, StatusBits, TABLE,
    TorqueMode,
};

const IDS: [u8; 18] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18];
const BAUD: u32 = 1_000_000;

/// The tests here share the 2 CPU cores of a CI machine and one embedded interpreter: one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Backend {
    Native,
    Vendor,
}

/// What a scenario runs with.
struct Ctx<'a> {
    bus: &'a mut dyn ServoBus,
    sim: &'a SharedBus,
    backend: Backend,
}

impl Ctx<'_> {
    fn sim(&self) -> MutexGuard<'_, SimBus> {
        lock(self.sim)
    }

    fn native(&self) -> bool {
        self.backend == Backend::Native
    }

    fn mem(&self, id: u8) -> [u8; MEMORY_SIZE] {
        *self.sim().servo(id).unwrap_or_else(|| panic!("no simulated servo {id}")).memory()
    }

    fn faults(&self, id: u8, f: ServoFaults) {
        self.sim().set_faults(id, f);
    }
}

/// How the two backends' requests compare in a scenario.
enum Wire {
    /// Frame for frame the same.
    Same,
    /// The same, but for the native driver's retries of failed requests (the SDK never retries).
    NativeRetries,
    /// Different, for a reason; `check` says whether the difference is exactly that one.
    Differs { why: &'static str, check: WireCheck },
}

/// Says whether the native's and the vendor's requests differ exactly as a scenario says.
type WireCheck = fn(native: &[Vec<u8>], vendor: &[Vec<u8>]) -> Result<(), String>;

struct Scenario {
    name: &'static str,
    /// The simulated bus at the start (each backend gets a fresh one).
    sim: fn() -> SimBus,
    cfg: fn() -> BusConfig,
    run: fn(&mut Ctx<'_>),
    wire: Wire,
}

/// The one list. Each entry runs on both backends.
const SCENARIOS: &[Scenario] = &[
    Scenario { name: "ping", sim: factory, cfg: bus_cfg, run: ping, wire: Wire::NativeRetries },
    Scenario { name: "scan", sim: factory, cfg: bus_cfg, run: scan, wire: Wire::NativeRetries },
    Scenario { name: "read every register", sim: factory, cfg: bus_cfg, run: read_every_register, wire: Wire::Same },
    Scenario { name: "write every register", sim: factory, cfg: bus_cfg, run: write_every_register, wire: Wire::Same },
    Scenario { name: "sync write + sync read, 18 servos", sim: factory, cfg: bus_cfg, run: sync_18, wire: Wire::Same },
    Scenario { name: "EEPROM lock", sim: factory, cfg: bus_cfg, run: eeprom_lock, wire: Wire::Same },
    Scenario { name: "id change", sim: factory, cfg: bus_cfg, run: id_change, wire: Wire::NativeRetries },
    Scenario { name: "offset calibration", sim: spread, cfg: bus_cfg, run: offset_calibration, wire: Wire::Same },
    Scenario { name: "angle limits", sim: factory, cfg: bus_cfg, run: angle_limits, wire: Wire::Same },
    Scenario { name: "REG_WRITE + ACTION", sim: factory, cfg: bus_cfg, run: reg_write_action, wire: Wire::Same },
    Scenario {
        name: "status return level 0",
        sim: quiet_writes,
        cfg: cfg_quiet_writes,
        run: status_level_0,
        wire: Wire::Same,
    },
    Scenario { name: "baud change", sim: factory, cfg: bus_cfg, run: baud_change, wire: Wire::NativeRetries },
    Scenario {
        name: "baud 76800",
        sim: factory,
        cfg: bus_cfg,
        run: baud_76800,
        wire: Wire::Differs {
            why: "scservo_sdk's PortHandler cannot open 76 800 baud: the vendor backend refuses the baud write",
            check: vendor_never_writes_baud_register,
        },
    },
    Scenario {
        name: "RESTORE, REBOOT, RESET",
        sim: factory,
        cfg: bus_cfg,
        run: commands,
        wire: Wire::Differs { why: "scservo_sdk has no such instructions: nothing sent", check: vendor_sent_nothing },
    },
    Scenario { name: "invalid requests", sim: factory, cfg: bus_cfg, run: invalid_requests, wire: Wire::Same },
    Scenario { name: "fault: servo silent", sim: factory, cfg: bus_cfg, run: fault_silent, wire: Wire::NativeRetries },
    Scenario {
        name: "fault: reply 25 ms late",
        sim: factory,
        cfg: bus_cfg,
        run: fault_late_25ms,
        wire: Wire::NativeRetries,
    },
    Scenario {
        name: "fault: reply 100 ms late",
        sim: factory,
        cfg: bus_cfg,
        run: fault_late_100ms,
        wire: Wire::NativeRetries,
    },
    Scenario {
        name: "fault: late reply arrives while idle",
        sim: factory,
        cfg: bus_cfg,
        run: fault_late_reply_while_idle,
        wire: Wire::NativeRetries,
    },
    Scenario {
        name: "fault: a status nobody waits for",
        sim: factory,
        cfg: cfg_quiet_writes,
        run: status_nobody_waits_for,
        wire: Wire::Same,
    },
    Scenario { name: "fault: corrupt byte", sim: factory, cfg: bus_cfg, run: fault_corrupt, wire: Wire::NativeRetries },
    Scenario {
        name: "fault: truncated reply",
        sim: factory,
        cfg: bus_cfg,
        run: fault_truncated,
        wire: Wire::NativeRetries,
    },
    Scenario { name: "fault: error bits", sim: factory, cfg: bus_cfg, run: fault_error_bits, wire: Wire::Same },
    Scenario {
        name: "fault: supply voltage",
        sim: factory,
        cfg: bus_cfg,
        run: fault_voltage,
        wire: Wire::NativeRetries,
    },
    Scenario { name: "fault: echoing adapter", sim: factory, cfg: bus_cfg, run: fault_echo, wire: Wire::Same },
    Scenario {
        name: "fault: duplicate id",
        sim: factory,
        cfg: bus_cfg,
        run: fault_duplicate,
        wire: Wire::NativeRetries,
    },
];

// ---- set-ups ----

/// Timeouts generous enough for a loaded 2-core CI machine (as in servo_bus.rs); only a silent servo uses them up.
fn bus_cfg() -> BusConfig {
    BusConfig { latency: Duration::from_millis(15), return_delay: Duration::from_micros(500), ..BusConfig::default() }
}

fn cfg_quiet_writes() -> BusConfig {
    BusConfig { response_level: 0, ..bus_cfg() }
}

/// 18 factory servos (ids 1..=18, 500 µs return delay, at the middle), paced at 1 Mbaud.
fn factory() -> SimBus {
    SimBus::new(&SimBusConfig::default(), &ServoParams::default())
}

fn at_raw(id: u8, raw: i32) -> VirtualServo {
    VirtualServo::new(id, ServoParams { initial_angle: raw as f64 * RAD_PER_STEP, ..ServoParams::default() })
}

/// Servo `id` at raw 2048 + 37·(id − 9), so every offset is known and some are negative; servo 19 at raw 0.
fn spread() -> SimBus {
    let mut bus = SimBus::empty(BAUD, true);
    for id in 1..=18u8 {
        bus.add_servo(at_raw(id, 2048 + 37 * (id as i32 - 9)));
    }
    bus.add_servo(at_raw(19, 0));
    bus
}

/// Factory servos set to status return level 0 (they answer only PING and READ).
fn quiet_writes() -> SimBus {
    let mut bus = factory();
    for id in IDS {
        if let Some(s) = bus.servo_mut(id) {
            s.poke(reg::RESPONSE_LEVEL.addr, &[0]);
        }
    }
    bus
}

fn sleep_ms(ms: u64) {
    std::thread::sleep(Duration::from_millis(ms));
}

fn is_protocol(r: &Result<impl std::fmt::Debug, ServoError>, words: &str) -> bool {
    matches!(r, Err(ServoError::Protocol { detail, .. }) if detail.contains(words))
}

// ---- scenarios ----

fn ping(c: &mut Ctx<'_>) {
    for id in [1, 9, 18] {
        assert_eq!(c.bus.ping(id).unwrap(), StatusBits::empty(), "ping {id}");
    }
    for id in [0, 40] {
        let r = c.bus.ping(id);
        assert!(matches!(r, Err(ServoError::Timeout { .. })), "ping {id}: {r:?}");
    }
}

fn scan(c: &mut Ctx<'_>) {
    let hits = c.bus.scan(0..=20, &mut |_| {}).unwrap();
    assert_eq!(hits.iter().map(|h| h.id).collect::<Vec<_>>(), IDS.to_vec());
    for h in &hits {
        assert_eq!((h.model, h.errors, h.baud), (Some(777), StatusBits::empty(), BAUD), "{h:?}");
    }
}

fn read_every_register(c: &mut Ctx<'_>) {
    let mem = c.mem(2);
    for r in TABLE {
        let want = r.decode(&mem[r.addr as usize..=r.end() as usize]).unwrap();
        assert_eq!(c.bus.read_reg(2, r).unwrap(), want, "{}", r.name);
    }
    assert_eq!(c.bus.read_reg(2, &reg::MODEL_NUMBER).unwrap(), 777);
    assert_eq!(c.bus.read_reg(2, &reg::ID).unwrap(), 2);
    // The whole table in one READ, and past its end (reads as 0).
    assert_eq!(c.bus.read(2, 0, MEMORY_SIZE as u8).unwrap(), mem.to_vec());
    assert_eq!(c.bus.read(2, MEMORY_SIZE as u8, 4).unwrap(), vec![0; 4]);
}

fn write_every_register(c: &mut Ctx<'_>) {
    let id = 3;
    // Registers with their own scenario: writing them changes how the servo is reached.
    let own_scenario = [reg::ID.name, reg::BAUD_RATE.name, reg::RESPONSE_LEVEL.name, reg::LOCK.name];
    assert!(matches!(c.bus.write_reg(id, &reg::PHASE, 13), Err(ServoError::EepromLocked { .. })));
    c.bus.unlock_eeprom(id).unwrap();
    for r in TABLE.iter().filter(|r| r.is_writable() && !own_scenario.contains(&r.name)) {
        let before = c.bus.read_reg(id, r).unwrap();
        let v = if before < r.max { before + 1 } else { before - 1 };
        c.bus.write_reg(id, r, v as i64).unwrap_or_else(|e| panic!("{} := {v}: {e}", r.name));
        assert_eq!(c.bus.read_reg(id, r).unwrap(), v, "{} reads back", r.name);
        let a = r.addr as usize;
        assert_eq!(r.decode(&c.mem(id)[a..=r.end() as usize]).unwrap(), v, "{} in the servo", r.name);
        c.bus.write_reg(id, r, before as i64).unwrap();
        assert_eq!(c.bus.read_reg(id, r).unwrap(), before, "{} restored", r.name);
    }
    c.bus.lock_eeprom(id).unwrap();
    c.bus.torque(id, TorqueMode::Off).unwrap();
    assert_eq!(c.bus.read_reg(id, &reg::LOCK).unwrap(), 1);
}

fn sync_18(c: &mut Ctx<'_>) {
    let check = |c: &mut Ctx<'_>, goals: &[Goal], fields: StateFields| {
        // A SYNC_WRITE has no answer: give the servos the time to move (and the pty the time to deliver it).
        sleep_ms(400);
        for g in goals {
            let m = c.mem(g.id);
            assert_eq!(reg::GOAL_POSITION.decode(&m[0x2A..0x2C]).unwrap(), g.position, "servo {} goal", g.id);
            if let Some(s) = g.speed {
                assert_eq!(reg::GOAL_SPEED.decode(&m[0x2E..0x30]).unwrap(), s, "servo {} speed", g.id);
            }
            if let Some(a) = g.acceleration {
                assert_eq!(m[0x29], a, "servo {} acceleration", g.id);
            }
        }
        let states = c.bus.sync_read_state(&IDS, fields).unwrap();
        assert_eq!(states.len(), 18);
        for ((id, s), g) in states.iter().zip(goals) {
            let s = s.as_ref().unwrap_or_else(|e| panic!("servo {id}: {e}"));
            // The servo model overshoots a little on a 300-step move; the bus is what is tested here.
            assert!((s.position - g.position).abs() <= 15, "servo {id} at {} not near {}", s.position, g.position);
            if fields == StateFields::Full {
                assert_eq!((s.voltage, s.temperature), (Some(74), Some(25)), "servo {id}");
            }
        }
    };
    // L = 2 (positions), 6 (with speed), 7 (from acceleration on).
    let goals: Vec<Goal> = IDS.iter().map(|&id| Goal::position(id, 2048 + 10 * id as i32)).collect();
    c.bus.sync_write_goals(&goals).unwrap();
    check(c, &goals, StateFields::Motion);
    let goals: Vec<Goal> = IDS
        .iter()
        .map(|&id| Goal { id, position: 2048 - 10 * id as i32, speed: Some(2000), acceleration: None })
        .collect();
    c.bus.sync_write_goals(&goals).unwrap();
    check(c, &goals, StateFields::Full);
    let goals: Vec<Goal> =
        IDS.iter().map(|&id| Goal { id, position: 2048, speed: Some(3000), acceleration: Some(100) }).collect();
    c.bus.sync_write_goals(&goals).unwrap();
    check(c, &goals, StateFields::Motion);
    // Other blocks: each servo's id, its model number.
    for (id, r) in c.bus.sync_read(reg::ID.addr, 1, &IDS).unwrap() {
        assert_eq!(r.unwrap(), vec![id]);
    }
    for (id, r) in c.bus.sync_read(reg::MODEL_NUMBER.addr, 2, &IDS).unwrap() {
        assert_eq!(r.unwrap(), 777u16.to_le_bytes().to_vec(), "servo {id}");
    }
    c.bus.torque(1, TorqueMode::Off).unwrap();
}

fn eeprom_lock(c: &mut Ctx<'_>) {
    let mt = &reg::MAX_TEMPERATURE;
    assert!(matches!(c.bus.write_reg(4, mt, 60), Err(ServoError::EepromLocked { id: 4, .. })));
    // Past our own check: the locked servo answers and ignores the write.
    c.bus.write(4, mt.addr, &[60]).unwrap();
    assert_eq!(c.bus.read_reg(4, mt).unwrap(), 70);
    c.bus.unlock_eeprom(4).unwrap();
    c.bus.write_reg(4, mt, 60).unwrap();
    c.bus.lock_eeprom(4).unwrap();
    assert_eq!(c.bus.read_reg(4, mt).unwrap(), 60);
    assert_eq!(c.bus.read_reg(4, &reg::LOCK).unwrap(), 1);
    c.bus.write(4, mt.addr, &[65]).unwrap();
    assert_eq!(c.bus.read_reg(4, mt).unwrap(), 60, "ignored while locked");
    c.bus.with_unlocked(4, &[(mt, 70)]).unwrap();
    assert_eq!(c.bus.read_reg(4, mt).unwrap(), 70);
}

fn id_change(c: &mut Ctx<'_>) {
    assert!(matches!(c.bus.change_id(6, 7), Err(ServoError::IdInUse { id: 7 })));
    c.bus.change_id(6, 30).unwrap();
    assert_eq!(c.sim().servo(30).map(|s| s.id()), Some(30));
    assert!(c.bus.ping(30).is_ok());
    assert!(matches!(c.bus.ping(6), Err(ServoError::Timeout { .. })));
    assert_eq!(c.bus.read_reg(30, &reg::LOCK).unwrap(), 1, "re-locked");
    c.bus.change_id(30, 6).unwrap();
    assert!(c.bus.ping(6).is_ok());
}

fn offset_calibration(c: &mut Ctx<'_>) {
    // Servo 10 sits 37 steps past the middle, servo 4 185 steps before it (a negative offset: sign bit 11).
    for (id, want) in [(10u8, 37), (4, -185)] {
        assert_eq!(c.bus.calibrate_middle(id).unwrap(), want, "servo {id}");
        assert_eq!(c.bus.read_reg(id, &reg::PRESENT_POSITION).unwrap(), 2048);
        assert_eq!(c.bus.read_reg(id, &reg::HOMING_OFFSET).unwrap(), want);
        assert_eq!(c.bus.read_reg(id, &reg::LOCK).unwrap(), 1);
    }
    // The vendor's calibrate-in-place: torque_enable := 128, sent without unlocking.
    c.bus.write(11, reg::TORQUE_ENABLE.addr, &[128]).unwrap();
    assert_eq!(c.bus.read_reg(11, &reg::PRESENT_POSITION).unwrap(), 2048);
    assert_eq!(c.bus.read_reg(11, &reg::HOMING_OFFSET).unwrap(), 74);
    assert_eq!(c.bus.read_reg(11, &reg::TORQUE_ENABLE).unwrap(), 0);
    // Raw 0 is 2048 steps from the middle: more than the offset holds; nothing is written.
    let r = c.bus.calibrate_middle(19);
    assert!(matches!(r, Err(ServoError::OffsetRange { id: 19, position: 0 })), "{r:?}");
    assert_eq!(c.bus.read_reg(19, &reg::HOMING_OFFSET).unwrap(), 0);
}

fn angle_limits(c: &mut Ctx<'_>) {
    c.bus.set_angle_limits(11, 1900, 2200).unwrap();
    assert_eq!(c.bus.read_reg(11, &reg::MIN_ANGLE_LIMIT).unwrap(), 1900);
    assert_eq!(c.bus.read_reg(11, &reg::MAX_ANGLE_LIMIT).unwrap(), 2200);
    c.bus.sync_write_goals(&[Goal::position(11, 3000)]).unwrap();
    sleep_ms(400);
    let p = c.bus.read_reg(11, &reg::PRESENT_POSITION).unwrap();
    assert!((p - 2200).abs() <= 8, "clamped to the max limit, at {p}");
    assert!(c.bus.set_angle_limits(11, 2200, 1900).is_err());
    c.bus.set_angle_limits(11, 0, 4095).unwrap();
    c.bus.torque(11, TorqueMode::Off).unwrap();
}

fn reg_write_action(c: &mut Ctx<'_>) {
    let gs = reg::GOAL_SPEED.addr;
    c.bus.reg_write(3, gs, &1000u16.to_le_bytes()).unwrap();
    assert_eq!(c.bus.read_reg(3, &reg::GOAL_SPEED).unwrap(), 0, "staged, not applied");
    c.bus.action(3).unwrap();
    assert_eq!(c.bus.read_reg(3, &reg::GOAL_SPEED).unwrap(), 1000);
    c.bus.reg_write(4, gs, &1500u16.to_le_bytes()).unwrap();
    c.bus.reg_write(5, gs, &1600u16.to_le_bytes()).unwrap();
    c.bus.action(protocol::BROADCAST_ID).unwrap();
    assert_eq!(c.bus.read_reg(4, &reg::GOAL_SPEED).unwrap(), 1500);
    assert_eq!(c.bus.read_reg(5, &reg::GOAL_SPEED).unwrap(), 1600);
}

fn status_level_0(c: &mut Ctx<'_>) {
    // Servos that answer only PING and READ, and a bus that knows it.
    assert!(c.bus.ping(3).is_ok());
    c.bus.write_reg(3, &reg::GOAL_SPEED, 500).unwrap();
    assert_eq!(c.bus.read_reg(3, &reg::GOAL_SPEED).unwrap(), 500);
    c.bus.reg_write(3, reg::GOAL_SPEED.addr, &600u16.to_le_bytes()).unwrap();
    c.bus.action(3).unwrap();
    assert_eq!(c.bus.read_reg(3, &reg::GOAL_SPEED).unwrap(), 600);
    c.bus.with_unlocked(3, &[(&reg::MAX_TEMPERATURE, 65)]).unwrap();
    assert_eq!(c.bus.read_reg(3, &reg::MAX_TEMPERATURE).unwrap(), 65);
    let s = c.bus.sync_read_state(&IDS, StateFields::Motion).unwrap();
    assert!(s.iter().all(|(_, r)| r.is_ok()), "{s:?}");
}

fn baud_change(c: &mut Ctx<'_>) {
    c.bus.change_baud(12, 500_000).unwrap();
    assert_eq!(c.bus.baud(), 500_000);
    assert!(c.bus.ping(12).is_ok());
    assert!(matches!(c.bus.ping(13), Err(ServoError::Timeout { .. })));
    assert_eq!(c.bus.read_reg(12, &reg::BAUD_RATE).unwrap(), 1);
    c.bus.change_baud(12, BAUD).unwrap();
    assert!(c.bus.ping(13).is_ok());
    assert!(matches!(c.bus.change_baud(12, 9600), Err(ServoError::BadBaud(9600))));
}

fn baud_76800(c: &mut Ctx<'_>) {
    let r = c.bus.change_baud(12, 76_800);
    if c.native() {
        r.unwrap();
        assert!(c.bus.ping(12).is_ok());
        c.bus.change_baud(12, BAUD).unwrap();
    } else {
        assert!(matches!(r, Err(ServoError::Unsupported { backend: "vendor", .. })), "{r:?}");
        assert_eq!(c.bus.baud(), BAUD);
        let r = c.bus.set_baud(76_800);
        assert!(matches!(r, Err(ServoError::Unsupported { .. })), "{r:?}");
    }
    // Either way the servo is still reachable at 1 Mbaud and locked.
    assert!(c.bus.ping(12).is_ok());
    assert_eq!(c.bus.read_reg(12, &reg::BAUD_RATE).unwrap(), 0);
    assert_eq!(c.bus.read_reg(12, &reg::LOCK).unwrap(), 1);
}

fn commands(c: &mut Ctx<'_>) {
    for instr in [Instruction::Reboot, Instruction::Reset, Instruction::Restore] {
        let r = c.bus.command(3, instr);
        if c.native() {
            r.unwrap_or_else(|e| panic!("{}: {e}", instr.name()));
        } else {
            assert!(matches!(r, Err(ServoError::Unsupported { backend: "vendor", .. })), "{r:?}");
        }
    }
    assert!(matches!(c.bus.command(253, Instruction::Reboot), Err(ServoError::Encode(_))));
}

fn invalid_requests(c: &mut Ctx<'_>) {
    let bus = &mut *c.bus;
    assert!(bus.write_reg(1, &reg::GOAL_POSITION, -1).is_err());
    assert!(bus.write_reg(1, &reg::ID, 253).is_err());
    assert!(bus.write(253, 0x2A, &[0, 8]).is_err());
    assert!(bus.read(protocol::BROADCAST_ID, 0x38, 2).is_err());
    assert!(bus.read(1, 0x38, 0).is_err());
    assert!(bus.sync_read(0x38, 2, &[1, 2, 1]).is_err());
    assert!(bus.sync_read(0x38, 2, &[]).is_err());
    assert!(bus.change_id(1, 253).is_err());
    assert!(bus.change_baud(1, 12345).is_err());
    assert!(bus.sync_write_goals(&[Goal::position(1, 2048), Goal::position(2, 9999)]).is_err());
    let long = [0u8; 13];
    let entries: Vec<(u8, &[u8])> = IDS.iter().map(|&id| (id, &long[..])).collect();
    assert!(matches!(bus.sync_write(0x2A, 13, &entries), Err(ServoError::Encode(_))));
    assert!(matches!(bus.set_baud(300), Err(ServoError::BadBaud(300))));
    assert!(c.sim().requests_seen() == 0, "nothing was put on the wire");
}

/// Asserts the servos other than `faulty` of a sync read: values on the native backend; on the vendor backend the
/// servos before the faulty one have values and every later one is an error saying why, never a value.
fn others_in_sync_read(c: &Ctx<'_>, states: &[(u8, Result<servo_ctl::ServoState, ServoError>)], faulty: u8) {
    for (id, r) in states {
        if *id == faulty {
            continue;
        }
        if c.native() || *id < faulty {
            let s = r.as_ref().unwrap_or_else(|e| panic!("servo {id} lost its value to servo {faulty}'s fault: {e}"));
            assert!((s.position - 2048).abs() <= 4, "servo {id}: {s:?}");
        } else {
            assert!(is_protocol(r, &format!("servo {faulty}")), "servo {id}: {r:?}");
        }
    }
}

fn fault_silent(c: &mut Ctx<'_>) {
    // A first read fills the SDK's GroupSyncRead with values: the ones it would hand back later.
    let s = c.bus.sync_read_state(&IDS, StateFields::Motion).unwrap();
    assert!(s.iter().all(|(_, r)| r.is_ok()), "{s:?}");
    c.faults(5, ServoFaults { no_reply: true, ..Default::default() });
    assert!(matches!(c.bus.ping(5), Err(ServoError::Timeout { id: 5, .. })));
    assert!(matches!(c.bus.read_reg(5, &reg::PRESENT_POSITION), Err(ServoError::Timeout { id: 5, .. })));
    let s = c.bus.sync_read_state(&IDS, StateFields::Motion).unwrap();
    assert!(matches!(s[4].1, Err(ServoError::Timeout { id: 5, .. })), "{:?}", s[4].1);
    others_in_sync_read(c, &s, 5);
    if !c.native() {
        assert!(is_protocol(&s[5].1, "stale"), "the SDK holds servo 6's old value: {:?}", s[5].1);
    }
    c.faults(5, ServoFaults::default());
    let s = c.bus.sync_read_state(&IDS, StateFields::Motion).unwrap();
    assert!(s.iter().all(|(_, r)| r.is_ok()), "nothing left over: {s:?}");
}

fn fault_late_25ms(c: &mut Ctx<'_>) {
    // Later than the native deadline (≈17 ms here), sooner than the SDK's fixed 34 ms.
    c.faults(5, ServoFaults { late_s: 0.025, ..Default::default() });
    let r = c.bus.read_reg(5, &reg::GOAL_SPEED);
    if c.native() {
        assert!(matches!(r, Err(ServoError::Timeout { id: 5, .. })), "{r:?}");
    } else {
        assert_eq!(r.unwrap(), 0);
    }
    c.faults(5, ServoFaults::default());
    c.bus.write_reg(5, &reg::GOAL_SPEED, 777).unwrap();
    assert_eq!(c.bus.read_reg(5, &reg::GOAL_SPEED).unwrap(), 777, "fresh value, not the late one");
}

fn fault_late_100ms(c: &mut Ctx<'_>) {
    // Past both deadlines: an error now, never a value later. (Late enough to land after this scenario's other
    // requests on both backends, native retry included: a late reply that collides with a new one garbles both.)
    c.faults(5, ServoFaults { late_s: 0.100, ..Default::default() });
    let r = c.bus.read_reg(5, &reg::GOAL_SPEED);
    assert!(matches!(r, Err(ServoError::Timeout { id: 5, .. })), "{r:?}");
    c.faults(5, ServoFaults::default());
    c.bus.write_reg(5, &reg::GOAL_SPEED, 777).unwrap();
    assert_eq!(c.bus.read_reg(5, &reg::GOAL_SPEED).unwrap(), 777, "fresh value, not the late one");
}

fn fault_late_reply_while_idle(c: &mut Ctx<'_>) {
    c.faults(5, ServoFaults { late_s: 0.100, ..Default::default() });
    let r = c.bus.read_reg(5, &reg::GOAL_SPEED);
    assert!(matches!(r, Err(ServoError::Timeout { id: 5, .. })), "{r:?}");
    c.faults(5, ServoFaults::default());
    // The register changes behind the bus's back while the late reply (goal speed 0) arrives and waits.
    if let Some(s) = c.sim().servo_mut(5) {
        s.poke(reg::GOAL_SPEED.addr, &777u16.to_le_bytes());
    }
    sleep_ms(200);
    // Both drain the line after a failed transaction before the next request.
    assert_eq!(c.bus.read_reg(5, &reg::GOAL_SPEED).unwrap(), 777, "fresh value, not the late one");
}

fn status_nobody_waits_for(c: &mut Ctx<'_>) {
    // The bus is told the servos answer only PING and READ, but they answer writes too.
    c.bus.write_reg(3, &reg::GOAL_SPEED, 500).unwrap();
    sleep_ms(20);
    let r = c.bus.read_reg(3, &reg::GOAL_SPEED);
    if c.native() {
        // The native driver discards input before every request.
        assert_eq!(r.unwrap(), 500);
    } else {
        // The SDK never does, and takes the write's waiting status for the READ's answer: refused, not handed on.
        assert!(is_protocol(&r, "waiting before the request"), "{r:?}");
    }
    assert_eq!(c.bus.read_reg(3, &reg::GOAL_SPEED).unwrap(), 500);
}

fn fault_corrupt(c: &mut Ctx<'_>) {
    c.faults(5, ServoFaults { corrupt_byte: Some(7), ..Default::default() });
    let r = c.bus.read_reg(5, &reg::PRESENT_POSITION);
    assert!(matches!(r, Err(ServoError::Corrupt { id: 5, .. })), "{r:?}");
    let s = c.bus.sync_read_state(&IDS, StateFields::Motion).unwrap();
    assert!(matches!(s[4].1, Err(ServoError::Corrupt { id: 5, .. })), "{:?}", s[4].1);
    others_in_sync_read(c, &s, 5);
    c.faults(5, ServoFaults::default());
    let s = c.bus.sync_read_state(&IDS, StateFields::Motion).unwrap();
    assert!(s.iter().all(|(_, r)| r.is_ok()), "{s:?}");
}

fn fault_truncated(c: &mut Ctx<'_>) {
    c.faults(5, ServoFaults { truncate_to: Some(7), ..Default::default() });
    let r = c.bus.read_reg(5, &reg::PRESENT_POSITION);
    assert!(matches!(r, Err(ServoError::Truncated { id: 5, got: 7, .. })), "{r:?}");
    let s = c.bus.sync_read_state(&IDS, StateFields::Motion).unwrap();
    assert!(
        matches!(s[4].1, Err(ServoError::Truncated { id: 5, .. }) | Err(ServoError::Corrupt { id: 5, .. })),
        "{:?}",
        s[4].1
    );
    others_in_sync_read(c, &s, 5);
    c.faults(5, ServoFaults::default());
    let s = c.bus.sync_read_state(&IDS, StateFields::Motion).unwrap();
    assert!(s.iter().all(|(_, r)| r.is_ok()), "{s:?}");
}

fn fault_error_bits(c: &mut Ctx<'_>) {
    let bits = StatusBits::OVERLOAD | StatusBits::OVERHEAT;
    c.sim().force_error_bits(5, bits);
    let s = c.bus.sync_read_state(&IDS, StateFields::Motion).unwrap();
    match &s[4].1 {
        Err(ServoError::Fault { id: 5, bits: b, data, .. }) => {
            assert_eq!(*b, bits);
            assert_eq!(data.len(), 6, "the data comes with the bits");
        }
        other => panic!("expected a fault, got {other:?}"),
    }
    // A fault is an answer: nobody loses a value to it, on either backend.
    for (id, r) in s.iter().filter(|(id, _)| *id != 5) {
        assert!(r.is_ok(), "servo {id}: {r:?}");
    }
    assert_eq!(c.bus.ping(5).unwrap(), bits);
    let r = c.bus.read_reg(5, &reg::PRESENT_POSITION);
    assert!(matches!(r, Err(ServoError::Fault { id: 5, bits: b, .. }) if b == bits), "{r:?}");
    c.sim().force_error_bits(5, StatusBits::empty());
    assert_eq!(c.bus.ping(5).unwrap(), StatusBits::empty());
}

fn fault_voltage(c: &mut Ctx<'_>) {
    // A sag below min_voltage (4.0 V) on servo 5, a 12 V supply above max_voltage (8.0 V) on servo 6.
    c.sim().set_supply_voltage(5, 3.5);
    c.sim().set_supply_voltage(6, 12.0);
    let s = c.bus.sync_read_state(&IDS, StateFields::Full).unwrap();
    for (k, volts) in [(4usize, 35u8), (5, 120)] {
        match &s[k].1 {
            Err(ServoError::Fault { bits, data, .. }) => {
                assert_eq!(*bits, StatusBits::VOLTAGE);
                assert_eq!(data[6], volts);
            }
            other => panic!("servo {}: expected a voltage fault, got {other:?}", k + 1),
        }
    }
    let r = c.bus.read_reg(5, &reg::PRESENT_VOLTAGE);
    assert!(matches!(&r, Err(ServoError::Fault { data, .. }) if data == &[35]), "{r:?}");
    // The status of a PING with the voltage bit is byte for byte the PING itself (FF FF 05 02 01 F7).
    let r = c.bus.ping(5);
    // Both backends tell this answer from an adapter echo (native: by when it arrives).
    assert_eq!(r.unwrap(), StatusBits::VOLTAGE);
}

fn fault_echo(c: &mut Ctx<'_>) {
    *c.sim().bus_faults_mut() = BusFaults { echo: true };
    let ping = c.bus.ping(3);
    let read = c.bus.read_reg(3, &reg::MODEL_NUMBER);
    let write = c.bus.write_reg(3, &reg::GOAL_SPEED, 100);
    let sync = c.bus.sync_read_state(&IDS, StateFields::Motion).unwrap();
    if c.native() {
        // Recognised byte for byte and skipped.
        assert_eq!(ping.unwrap(), StatusBits::empty());
        assert_eq!(read.unwrap(), 777);
        write.unwrap();
    } else {
        // The SDK takes each echo for the answer (a READ would give its address and length as data): refused.
        for (op, r) in [("ping", ping.map(drop)), ("read", read.map(drop)), ("write", write)] {
            assert!(is_protocol(&r, "echo"), "{op}: {r:?}");
        }
    }
    // The echo of a SYNC_READ (id 0xFE) is one the SDK's parser skips.
    assert!(sync.iter().all(|(_, r)| r.is_ok()), "{sync:?}");
    *c.sim().bus_faults_mut() = BusFaults::default();
    assert_eq!(c.bus.ping(3).unwrap(), StatusBits::empty());
    // The servo did get the write, whatever the SDK made of its answer.
    assert_eq!(c.bus.read_reg(3, &reg::GOAL_SPEED).unwrap(), 100);
}

fn fault_duplicate(c: &mut Ctx<'_>) {
    c.sim().add_servo(at_raw(5, 1000));
    let r = c.bus.read_reg(5, &reg::PRESENT_POSITION);
    assert!(matches!(r, Err(ServoError::Corrupt { id: 5, .. })), "two servos answered as one: {r:?}");
    let scan = c.bus.scan(5..=5, &mut |_| {});
    assert!(scan.is_err(), "a scan reports the clash instead of a servo or nothing: {scan:?}");
    let s = c.bus.sync_read_state(&IDS, StateFields::Motion).unwrap();
    assert!(matches!(s[4].1, Err(ServoError::Corrupt { id: 5, .. })), "{:?}", s[4].1);
    others_in_sync_read(c, &s, 5);
}

// ---- wire checks ----

fn is_retry(prev: &[u8], frame: &[u8]) -> bool {
    if prev == frame {
        return true;
    }
    // A sync read retried for the servos that failed: same address and length, a subset of the ids.
    let parse = |f: &[u8]| -> Option<(u8, u8, Vec<u8>)> {
        let (code, params) = (*f.get(4)?, f.get(5..f.len().checked_sub(1)?)?);
        match Request::parse(code, params).ok()? {
            Request::SyncRead { addr, len, ids } => Some((addr, len, ids.to_vec())),
            _ => None,
        }
    };
    match (parse(prev), parse(frame)) {
        (Some((a1, l1, ids1)), Some((a2, l2, ids2))) => a1 == a2 && l1 == l2 && ids2.iter().all(|i| ids1.contains(i)),
        _ => false,
    }
}

fn hex(f: &[u8]) -> String {
    f.iter().map(|b| format!("{b:02X}")).collect::<Vec<_>>().join(" ")
}

/// Matches the vendor's frames in order against the native's, letting the native have retries in between; returns
/// how many native frames were retries.
fn align_with_retries(native: &[Vec<u8>], vendor: &[Vec<u8>]) -> Result<usize, String> {
    let (mut i, mut j, mut retries) = (0, 0, 0);
    while i < native.len() {
        if j < vendor.len() && native[i] == vendor[j] {
            i += 1;
            j += 1;
        } else if i > 0 && is_retry(&native[i - 1], &native[i]) {
            i += 1;
            retries += 1;
        } else {
            return Err(format!(
                "native frame {i} [{}] vs vendor frame {j} [{}]",
                hex(&native[i]),
                vendor.get(j).map(|f| hex(f)).unwrap_or_else(|| "none".into())
            ));
        }
    }
    if j < vendor.len() {
        return Err(format!("vendor sent {} more frame(s), first [{}]", vendor.len() - j, hex(&vendor[j])));
    }
    Ok(retries)
}

fn vendor_never_writes_baud_register(native: &[Vec<u8>], vendor: &[Vec<u8>]) -> Result<(), String> {
    let writes_baud =
        |f: &Vec<u8>| f.get(4) == Some(&Instruction::Write.code()) && f.get(5) == Some(&reg::BAUD_RATE.addr);
    if !native.iter().any(writes_baud) {
        return Err("the native driver did not change the baud register".into());
    }
    match vendor.iter().find(|f| writes_baud(f)) {
        Some(f) => Err(format!("the vendor backend wrote the baud register: [{}]", hex(f))),
        None => Ok(()),
    }
}

fn vendor_sent_nothing(native: &[Vec<u8>], vendor: &[Vec<u8>]) -> Result<(), String> {
    if native.len() != 3 {
        return Err(format!("expected the native driver's 3 commands, got {} frames", native.len()));
    }
    if !vendor.is_empty() {
        return Err(format!("the vendor backend sent [{}]", hex(&vendor[0])));
    }
    Ok(())
}

/// Every byte the host wrote is part of a well-formed request.
fn all_bytes_frame(cap: &Capture) -> Result<(), String> {
    let mut d = Decoder::new();
    let mut frames = 0;
    let mut rest = cap.host_bytes.as_slice();
    while !rest.is_empty() {
        let n = d.push(rest);
        rest = &rest[n..];
        while let Some(ev) = d.next() {
            ev.map_err(|e| format!("a malformed request on the wire: {e}"))?;
            frames += 1;
        }
    }
    if d.skipped() > 0 || d.pending() > 0 || frames != cap.requests.len() {
        return Err(format!("{} stray byte(s) on the wire", d.skipped() + d.pending()));
    }
    Ok(())
}

// ---- the harness ----

fn open(backend: Backend, path: &str, cfg: &BusConfig) -> Result<Box<dyn ServoBus>, ServoError> {
    Ok(match backend {
        Backend::Native => Box::new(Bus::new(SerialTransport::open(path, BAUD)?, *cfg)),
        Backend::Vendor => Box::new(VendorBus::open(path, BAUD, cfg)?),
    })
}

fn panic_text(p: Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default()
}

/// Runs one scenario on a fresh simulated bus served on a pty; returns what the host sent, or why it failed.
fn run_on(s: &Scenario, backend: Backend) -> Result<Capture, String> {
    let shared: SharedBus = Arc::new(Mutex::new((s.sim)()));
    let server = PtyServer::spawn(shared.clone()).map_err(|e| e.to_string())?;
    let path = server.path().to_string_lossy().into_owned();
    let cfg = (s.cfg)();
    let mut bus = open(backend, &path, &cfg).map_err(|e| format!("open: {e}"))?;
    lock(&shared).start_capture();
    let result = std::panic::catch_unwind(AssertUnwindSafe(|| {
        (s.run)(&mut Ctx { bus: bus.as_mut(), sim: &shared, backend });
    }));
    let cap = lock(&shared).take_capture();
    let malformed = lock(&shared).malformed();
    drop(bus);
    server.stop().map_err(|e| format!("pty server: {e}"))?;
    result.map_err(panic_text)?;
    all_bytes_frame(&cap)?;
    if malformed > 0 {
        return Err(format!("the simulator refused {malformed} request(s) as malformed"));
    }
    Ok(cap)
}

fn vendor_available() -> bool {
    humanoid_tests::python_with(&["scservo_sdk", "serial"]).is_some()
}

#[test]
fn both_backends_agree_on_every_scenario() {
    let _one = serial();
    let vendor = vendor_available();
    let mut failures = Vec::new();
    let mut table = vec![format!("{:40} {:8} {:8} wire", "scenario", "native", "vendor")];
    for s in SCENARIOS {
        let native = run_on(s, Backend::Native);
        let vendor_run = if vendor { Some(run_on(s, Backend::Vendor)) } else { None };
        let mark = |r: &Result<Capture, String>| if r.is_ok() { "ok" } else { "FAILED" };
        let wire = match (&native, &vendor_run) {
            (Ok(n), Some(Ok(v))) => match &s.wire {
                Wire::Same if n.requests == v.requests && n.host_bytes == v.host_bytes => {
                    Ok(format!("same ({} frames)", n.requests.len()))
                }
                Wire::Same => align_with_retries(&n.requests, &v.requests)
                    .and_then(|r| Err(format!("differs ({r} native retries)")))
                    .map_err(|e| format!("expected identical requests: {e}")),
                Wire::NativeRetries => align_with_retries(&n.requests, &v.requests)
                    .map(|r| format!("same but {r} native retries ({} frames)", v.requests.len())),
                Wire::Differs { why, check } => check(&n.requests, &v.requests).map(|_| format!("differs: {why}")),
            },
            _ => Ok("-".to_string()),
        };
        if let Err(e) = &native {
            failures.push(format!("{} (native): {e}", s.name));
        }
        if let Some(Err(e)) = &vendor_run {
            failures.push(format!("{} (vendor): {e}", s.name));
        }
        let wire = wire.unwrap_or_else(|e| {
            failures.push(format!("{} (wire): {e}", s.name));
            format!("MISMATCH: {e}")
        });
        table.push(format!(
            "{:40} {:8} {:8} {wire}",
            s.name,
            mark(&native),
            vendor_run.as_ref().map(mark).unwrap_or("skipped")
        ));
    }
    eprintln!("{}", table.join("\n"));
    assert!(failures.is_empty(), "{} failure(s):\n{}", failures.len(), failures.join("\n"));
}

/// The unmodified SDK in a plain Python process: every kind of call it has, against the simulator on a pty. It talks to the
/// Rust side on stdin/stdout at the points where a fault is injected (`WAIT <what>` / a line back).
const SDK_SCRIPT: &str = r#"
import faulthandler, json, sys, time
import scservo_sdk as scs

# Never hang the test run: a stuck SDK call dumps where it is and exits.
faulthandler.dump_traceback_later(20, exit=True)

path, regs = sys.argv[1], json.loads(sys.argv[2])
port = scs.PortHandler(path)
ph = scs.PacketHandler(0)
assert port.openPort() and port.setBaudRate(1000000)
out = {}

def wait(what):
    print("WAIT " + what, flush=True)
    sys.stdin.readline()

def rd(i, addr, size):
    return list(ph.read1ByteTxRx(port, i, addr) if size == 1 else ph.read2ByteTxRx(port, i, addr))

out["ping"] = [list(ph.ping(port, i)) for i in (1, 9, 18, 40)]
out["read"] = {name: rd(2, addr, size) for name, addr, size in regs}
out["read_block"] = list(ph.readTxRx(port, 2, 0, 71))
out["read4"] = list(ph.read4ByteTxRx(port, 2, 0x2A))
assert ph.read2ByteTx(port, 3, 0x38) == scs.COMM_SUCCESS
out["read_split"] = list(ph.read2ByteRx(port, 3))

out["write1"] = list(ph.write1ByteTxRx(port, 3, 0x29, 7))
out["write2"] = list(ph.write2ByteTxRx(port, 3, 0x2E, 1234))
out["write4"] = list(ph.write4ByteTxRx(port, 3, 0x2A, 2100))
out["write2_only"] = ph.write2ByteTxOnly(port, 4, 0x2E, 321)
out["write1_only"] = ph.write1ByteTxOnly(port, 4, 0x29, 9)
time.sleep(0.005)
out["after_writes"] = [rd(3, 0x29, 1)[0], rd(3, 0x2E, 2)[0], rd(3, 0x2A, 2)[0], rd(3, 0x2C, 2)[0], rd(4, 0x2E, 2)[0],
                       rd(4, 0x29, 1)[0]]
ph.write2ByteTxOnly(port, 4, 0x2E, scs.SCS_TOSCS(-500, 15))
time.sleep(0.002)
out["negative_speed"] = scs.SCS_TOHOST(rd(4, 0x2E, 2)[0], 15)
# Back to no acceleration ramp, so the sync-write move below is quick.
ph.write1ByteTxRx(port, 3, 0x29, 0)
ph.write1ByteTxOnly(port, 4, 0x29, 0)

out["reg_write"] = list(ph.regWriteTxRx(port, 5, 0x2E, 2, [0x10, 0x00]))
out["staged"] = rd(5, 0x2E, 2)[0]
out["action"] = ph.action(port, 5)
out["acted"] = rd(5, 0x2E, 2)[0]
out["reg_write_only"] = ph.regWriteTxOnly(port, 6, 0x2E, 2, [0x20, 0x00])
time.sleep(0.002)
out["broadcast_action"] = ph.action(port, scs.BROADCAST_ID)
time.sleep(0.002)
out["acted_broadcast"] = rd(6, 0x2E, 2)[0]

ph.write1ByteTxRx(port, 7, 13, 60)
out["locked_write"] = rd(7, 13, 1)[0]
ph.write1ByteTxRx(port, 7, 0x37, 0)
ph.write1ByteTxRx(port, 7, 13, 60)
ph.write2ByteTxRx(port, 7, 31, scs.SCS_TOSCS(-5, 11))
ph.write1ByteTxRx(port, 7, 0x37, 1)
out["unlocked_write"] = rd(7, 13, 1)[0]
out["negative_offset"] = scs.SCS_TOHOST(rd(7, 31, 2)[0], 11)
out["offset_present"] = rd(7, 0x38, 2)[0]
out["relocked"] = rd(7, 0x37, 1)[0]

out["calibrate_128"] = list(ph.write1ByteTxRx(port, 9, 0x28, 128))
out["calibrated"] = [rd(9, 0x38, 2)[0], scs.SCS_TOHOST(rd(9, 31, 2)[0], 11), rd(9, 0x28, 1)[0]]

ph.write1ByteTxRx(port, 10, 0x37, 0)
out["id_write"] = list(ph.write1ByteTxRx(port, 10, 5, 40))
out["id_after"] = [ph.ping(port, 40)[1], ph.ping(port, 10)[1], rd(40, 5, 1)[0]]
ph.write1ByteTxRx(port, 40, 5, 10)
ph.write1ByteTxRx(port, 10, 0x37, 1)
out["id_back"] = ph.ping(port, 10)[1]

sw = scs.GroupSyncWrite(port, ph, 0x2A, 2)
for i in range(1, 19):
    sw.addParam(i, [scs.SCS_LOBYTE(2048 + 10 * i), scs.SCS_HIBYTE(2048 + 10 * i)])
out["sync_write"] = sw.txPacket()
sw6 = scs.GroupSyncWrite(port, ph, 0x2A, 6)
for i in range(1, 19):
    sw6.addParam(i, [scs.SCS_LOBYTE(2048 + 10 * i), scs.SCS_HIBYTE(2048 + 10 * i), 0, 0, 0xD0, 0x07])
out["sync_write6"] = sw6.txPacket()
time.sleep(0.5)
sr = scs.GroupSyncRead(port, ph, 0x38, 6)
for i in range(1, 19):
    sr.addParam(i)
out["sync_read"] = sr.txRxPacket()
out["sync_positions"] = [sr.getData(i, 0x38, 2) for i in range(1, 19)]
out["sync_available"] = [sr.isAvailable(i, 0x38, 6) for i in range(1, 19)]
out["sync_speeds"] = [rd(i, 0x2E, 2)[0] for i in range(1, 19)]

gs = scs.GroupSyncRead(port, ph, 0x2E, 2)
for i in range(1, 19):
    gs.addParam(i)
out["speeds_before"] = [gs.txRxPacket()] + [gs.getData(i, 0x2E, 2) for i in range(1, 19)]
wait("servo 5 silent, goal speeds changed")
out["speeds_after"] = [gs.txRxPacket()] + [gs.getData(i, 0x2E, 2) for i in range(1, 19)]
wait("echo on")
out["echo_read"] = list(ph.read2ByteTxRx(port, 1, 0x38))
wait("echo off")
time.sleep(0.05)
port.ser.reset_input_buffer()

ph.write1ByteTxRx(port, 12, 0x37, 0)
out["baud_write"] = list(ph.write1ByteTxRx(port, 12, 6, 1))
out["baud_set"] = port.setBaudRate(500000)
out["baud_ping"] = ph.ping(port, 12)[1]
ph.write1ByteTxRx(port, 12, 6, 0)
port.setBaudRate(1000000)
ph.write1ByteTxRx(port, 12, 0x37, 1)
out["baud_back"] = ph.ping(port, 12)[1]
port.closePort()
print(json.dumps(out), flush=True)
"#;

#[test]
fn the_unmodified_sdk_gets_correct_answers_from_the_simulator() {
    let _one = serial();
    let Some(py) = humanoid_tests::python_with(&["scservo_sdk", "serial"]) else { return };
    let mut sim = spread();
    let expected_present: Vec<i32> = IDS.iter().map(|&id| 2048 + 37 * (id as i32 - 9)).collect();
    // The SDK's *TxOnly calls are for servos that do not answer writes: servos 4 and 6 are set so.
    for id in [4, 6] {
        if let Some(s) = sim.servo_mut(id) {
            s.poke(reg::RESPONSE_LEVEL.addr, &[0]);
        }
    }
    let shared: SharedBus = Arc::new(Mutex::new(sim));
    let server = PtyServer::spawn(shared.clone()).expect("pty");
    let mem2 = *lock(&shared).servo(2).unwrap().memory();
    lock(&shared).start_capture();
    let regs: Vec<String> = TABLE.iter().map(|r| format!("[\"{}\", {}, {}]", r.name, r.addr, r.size)).collect();
    let regs = format!("[{}]", regs.join(", "));
    let mut child = Command::new(&py)
        .args(["-c", SDK_SCRIPT, &server.path().to_string_lossy(), &regs])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python runs");
    let mut stdin = child.stdin.take().expect("stdin");
    let stdout = BufReader::new(child.stdout.take().expect("stdout"));
    let mut json = None;
    for line in stdout.lines() {
        let line = line.expect("python's stdout");
        match line.strip_prefix("WAIT ") {
            Some("servo 5 silent, goal speeds changed") => {
                let mut b = lock(&shared);
                b.set_faults(5, ServoFaults { no_reply: true, ..Default::default() });
                for id in IDS {
                    if let Some(s) = b.servo_mut(id) {
                        s.poke(reg::GOAL_SPEED.addr, &(100 + id as u16).to_le_bytes());
                    }
                }
            }
            Some("echo on") => {
                let mut b = lock(&shared);
                b.set_faults(5, ServoFaults::default());
                b.bus_faults_mut().echo = true;
            }
            Some("echo off") => lock(&shared).bus_faults_mut().echo = false,
            Some(other) => panic!("unknown step {other}"),
            None => {
                json = Some(line);
                continue;
            }
        }
        writeln!(stdin, "go").expect("python's stdin");
    }
    let status = child.wait().expect("python exits");
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        let _ = std::io::Read::read_to_string(&mut e, &mut err);
    }
    assert!(status.success(), "the SDK script failed:\n{err}");
    let cap = lock(&shared).take_capture();
    let b = lock(&shared);
    let (malformed, seen) = (b.malformed(), b.requests_seen());
    let out: serde_json::Value = serde_json::from_str(&json.expect("the script's result line")).expect("json");
    let v = |k: &str| out.get(k).unwrap_or_else(|| panic!("no '{k}' in {out}")).clone();
    let ok = serde_json::json!(0);
    let mem = |id: u8| *b.servo(id).unwrap_or_else(|| panic!("servo {id}")).memory();
    let word = |m: &[u8; MEMORY_SIZE], a: u8| u16::from_le_bytes([m[a as usize], m[a as usize + 1]]) as i64;

    // Every byte the SDK sent was a well-formed request the simulator took.
    all_bytes_frame(&cap).unwrap();
    assert_eq!(malformed, 0, "the simulator refused some of the SDK's requests");
    assert_eq!(seen, cap.requests.len() as u64);

    // ping: [model, result, error]; 40 is absent (COMM_RX_TIMEOUT = -6).
    assert_eq!(v("ping"), serde_json::json!([[777, 0, 0], [777, 0, 0], [777, 0, 0], [0, -6, 0]]));
    // Every register of servo 2 through read1ByteTxRx / read2ByteTxRx, and the whole table in one READ.
    for r in TABLE {
        let a = r.addr as usize;
        let want = if r.size == 1 { mem2[a] as i64 } else { u16::from_le_bytes([mem2[a], mem2[a + 1]]) as i64 };
        assert_eq!(v("read")[r.name], serde_json::json!([want, 0, 0]), "{}", r.name);
    }
    assert_eq!(v("read_block"), serde_json::json!([mem2.to_vec(), 0, 0]));
    let goal_and_time = word(&mem2, 0x2A) | (word(&mem2, 0x2C) << 16);
    assert_eq!(v("read4"), serde_json::json!([goal_and_time, 0, 0]));
    assert_eq!(v("read_split")[1], ok);
    assert_eq!(v("read_split")[0], serde_json::json!(expected_present[2]));
    // Writes of 1, 2 and 4 bytes with and without a status, then read back.
    for k in ["write1", "write2", "write4"] {
        assert_eq!(v(k), serde_json::json!([0, 0]), "{k}");
    }
    assert_eq!((v("write2_only"), v("write1_only")), (ok.clone(), ok.clone()));
    assert_eq!(v("after_writes"), serde_json::json!([7, 1234, 2100, 0, 321, 9]));
    assert_eq!(v("negative_speed"), serde_json::json!(-500));
    // REG_WRITE is staged until ACTION, unicast or broadcast.
    assert_eq!(v("reg_write"), serde_json::json!([0, 0]));
    assert_eq!((v("staged"), v("action"), v("acted")), (ok.clone(), ok.clone(), serde_json::json!(16)));
    assert_eq!((v("reg_write_only"), v("broadcast_action")), (ok.clone(), ok.clone()));
    assert_eq!(v("acted_broadcast"), serde_json::json!(32));
    // EEPROM: ignored while locked; the homing offset's sign bit 11 as the SDK's SCS_TOSCS writes it.
    assert_eq!(v("locked_write"), serde_json::json!(70));
    assert_eq!(v("unlocked_write"), serde_json::json!(60));
    assert_eq!(v("negative_offset"), serde_json::json!(-5));
    assert_eq!(v("offset_present"), serde_json::json!(expected_present[6] + 5));
    assert_eq!(v("relocked"), serde_json::json!(1));
    // torque_enable := 128 calibrates in place without unlocking.
    assert_eq!(v("calibrate_128"), serde_json::json!([0, 0]));
    assert_eq!(v("calibrated"), serde_json::json!([2048, expected_present[8] - 2048, 0]));
    // An id change answers from the old id and takes effect after.
    assert_eq!(v("id_write"), serde_json::json!([0, 0]));
    assert_eq!(v("id_after"), serde_json::json!([0, -6, 40]));
    assert_eq!(v("id_back"), ok);
    assert_eq!(mem(10)[reg::ID.addr as usize], 10);
    // GroupSyncWrite (L = 2 and 6) and GroupSyncRead of 18 servos.
    assert_eq!((v("sync_write"), v("sync_write6"), v("sync_read")), (ok.clone(), ok.clone(), ok.clone()));
    for (k, &id) in IDS.iter().enumerate() {
        let p = v("sync_positions")[k].as_i64().unwrap();
        // The servo model overshoots a little on a 300-step move; the bus is what is tested here.
        assert!((p - (2048 + 10 * id as i64)).abs() <= 15, "servo {id} at {p}");
        assert_eq!(v("sync_speeds")[k], serde_json::json!(2000), "servo {id}: L=6 goal speed");
    }
    assert!(v("sync_available").as_array().unwrap().iter().all(|a| a == &serde_json::json!(true)));

    // The SDK's known fault: with servo 5 silent, GroupSyncRead times out and keeps the old values of 6..18, though
    // every servo now holds 100 + id. (The vendor bridge reports those servos as errors: see the scenarios.)
    let before = v("speeds_before");
    assert_eq!(before[0], ok);
    let after = v("speeds_after");
    assert_eq!(after[0], serde_json::json!(-6), "COMM_RX_TIMEOUT");
    for (k, &id) in IDS.iter().enumerate() {
        let (was, now) = (&before[k + 1], &after[k + 1]);
        match id {
            1..=4 => assert_eq!(now, &serde_json::json!(100 + id as i64), "servo {id} was read again"),
            5 => assert_eq!(now, &serde_json::json!(0), "servo 5: nothing"),
            _ => assert_eq!(now, was, "servo {id}: the SDK hands back the value of the earlier read"),
        }
    }
    // The other known fault: an echoing adapter. READ present position of servo 1 returns the request's own address
    // and length (0x0238 = 568) as the position, and its instruction code 0x02 as an "angle sensor" error.
    assert_eq!(v("echo_read"), serde_json::json!([0x0238, 0, 2]));
    // Baud change: the servo answers at the new rate once the SDK's port follows.
    assert_eq!(v("baud_write"), serde_json::json!([0, 0]));
    assert_eq!((v("baud_set"), v("baud_ping"), v("baud_back")), (serde_json::json!(true), ok.clone(), ok.clone()));
    drop(b);
    server.stop().unwrap();
}

/// Runs only as a child of the test below, with the environment it sets.
#[test]
fn child_open_without_the_sdk() {
    if std::env::var_os("CONFORMANCE_CHILD").is_none() {
        return;
    }
    match VendorBus::open("/dev/null", BAUD, &BusConfig::default()) {
        Ok(_) => println!("RESULT opened"),
        Err(e) => println!("RESULT {e}"),
    }
}

#[test]
fn a_missing_sdk_is_a_clear_error() {
    let _one = serial();
    let dir = tempfile::tempdir().expect("tempdir");
    // An interpreter without the SDK, as far as the bridge can tell.
    let fake = dir.path().join("python");
    std::fs::write(&fake, "#!/bin/sh\necho \"ModuleNotFoundError: No module named 'scservo_sdk'\" >&2\nexit 1\n")
        .expect("write");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&fake, std::fs::Permissions::from_mode(0o755)).expect("chmod");
    }
    for (python, says) in [
        (fake.clone(), "cannot import Feetech's SDK (ModuleNotFoundError: No module named 'scservo_sdk')"),
        (dir.path().join("nope"), "no such interpreter"),
    ] {
        let exe = std::env::current_exe().expect("test binary");
        let out = Command::new(exe)
            .args(["--exact", "child_open_without_the_sdk", "--nocapture", "--test-threads=1"])
            .env("CONFORMANCE_CHILD", "1")
            .env("HUMANOID_PYTHON", &python)
            .output()
            .expect("child runs");
        let stdout = String::from_utf8_lossy(&out.stdout);
        let line =
            stdout.lines().find_map(|l| l.split_once("RESULT ").map(|(_, r)| r)).unwrap_or_else(|| panic!("{stdout}"));
        assert!(line.starts_with("vendor backend: "), "{line}");
        assert!(line.contains(says), "{line}");
        assert!(line.contains("python3 -m venv .venv && .venv/bin/pip install -r tests/requirements.txt"), "{line}");
        assert!(line.contains("pip install feetech-servo-sdk==1.0.0 pyserial"), "{line}");
    }
}

#[test]
fn the_vendor_backend_refuses_what_the_sdk_cannot_do_before_sending() {
    let _one = serial();
    if !vendor_available() {
        return;
    }
    let shared = Arc::new(Mutex::new(factory()));
    let server = PtyServer::spawn(shared.clone()).expect("pty");
    let mut bus = VendorBus::open(&server.path().to_string_lossy(), BAUD, &bus_cfg()).expect("open");
    assert_eq!(bus.sdk().version, "1.0.0");
    assert!(bus.sdk_timeout(8) >= Duration::from_millis(34), "{:?}", bus.sdk_timeout(8));
    lock(&shared).start_capture();
    assert!(matches!(bus.ping(protocol::BROADCAST_ID), Err(ServoError::Unsupported { .. })));
    assert!(matches!(bus.read(1, 0, 250), Err(ServoError::Unsupported { .. })));
    assert!(matches!(bus.write(1, 0, &[0; 245]), Err(ServoError::Unsupported { .. })));
    assert!(matches!(bus.write(1, reg::BAUD_RATE.addr, &[5]), Err(ServoError::Unsupported { .. })));
    assert!(matches!(bus.sync_write(reg::BAUD_RATE.addr, 1, &[(1, &[5])]), Err(ServoError::Unsupported { .. })));
    assert!(lock(&shared).take_capture().host_bytes.is_empty());
    let e = VendorBus::open("/dev/definitely-not-here", BAUD, &bus_cfg()).expect_err("no such port");
    let msg = e.to_string();
    assert!(msg.contains("/dev/definitely-not-here") && msg.contains("no such serial device"), "{msg}");
    assert_eq!(bus.stats().bytes_out, 0);
    drop(bus);
    server.stop().unwrap();
}
