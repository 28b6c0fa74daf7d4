//! Feetech STS3215 serial-bus servos: the protocol core and the bus driver.
//!
//! Owns the wire protocol (packet encoding of every instruction, a streaming decoder that resynchronises and rejects bad
//! frames), the control table as data with SI conversions, and — with feature `std` — the master-side bus driver over a
//! transport trait (blocking `serialport`, async `tokio-serial`, or any in-process simulated bus), with timeouts derived
//! from the baud rate and typed per-servo results.
//!
//! The core (`protocol`, `decoder`, `table`, `status`) is `no_std`, allocation-free and panic-free on any input: it is
//! the "firmware half" shared by the driver and the simulated servos in `hil-sim`. This crate must not know about joints,
//! kinematics, the robot's servo ids or the simulator: it talks to servo ids and registers only.

#![cfg_attr(not(any(feature = "std", test)), no_std)]

pub mod decoder;
pub mod protocol;
pub mod status;
pub mod table;

pub use decoder::{DecodeError, Decoder, Frame};
pub use protocol::{BROADCAST_ID, EncodeError, Instruction, MAX_ID, PacketBuf, Request};
pub use status::StatusBits;
pub use table::{Register, TABLE, reg};

#[cfg(feature = "std")]
pub mod bus;
#[cfg(feature = "std")]
pub mod error;
#[cfg(feature = "std")]
pub mod ops;
#[cfg(feature = "std")]
pub mod rt;
#[cfg(feature = "std")]
pub mod tokio_bus;
#[cfg(feature = "std")]
pub mod transport;
#[cfg(feature = "vendor-sdk")]
pub mod vendor;

#[cfg(feature = "std")]
pub use bus::{Bus, BusConfig, BusStats, ServoBus, ServoResult};
#[cfg(feature = "std")]
pub use error::ServoError;
#[cfg(feature = "std")]
pub use ops::{Goal, ScanHit, ServoOps, ServoState, StateFields, TorqueMode};
#[cfg(feature = "std")]
pub use transport::{SerialTransport, Transport, wire_time};
