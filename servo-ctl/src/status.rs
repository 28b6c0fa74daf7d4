//! The status packet's error byte as a typed set.

bitflags::bitflags! {
    /// Error bits a servo reports in every status packet. Unknown bits are kept, not dropped.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
    pub struct StatusBits: u8 {
        /// Input voltage outside the EEPROM min/max voltage limits.
        const VOLTAGE = 0x01;
        /// Magnetic angle sensor fault.
        const ANGLE_SENSOR = 0x02;
        /// Temperature above the EEPROM max temperature.
        const OVERHEAT = 0x04;
        /// Current above the protection current.
        const OVERCURRENT = 0x08;
        /// Sustained load above the overload torque.
        const OVERLOAD = 0x20;
    }
}

impl StatusBits {
    /// Short names of the set bits, in bit order.
    pub fn names(self) -> impl Iterator<Item = &'static str> {
        [
            (Self::VOLTAGE, "voltage"),
            (Self::ANGLE_SENSOR, "angle-sensor"),
            (Self::OVERHEAT, "overheat"),
            (Self::OVERCURRENT, "over-current"),
            (Self::OVERLOAD, "overload"),
        ]
        .into_iter()
        .filter(move |(b, _)| self.contains(*b))
        .map(|(_, n)| n)
    }
}

impl core::fmt::Display for StatusBits {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        if self.is_empty() {
            return f.write_str("ok");
        }
        let mut first = true;
        for n in self.names() {
            if !first {
                f.write_str("|")?;
            }
            f.write_str(n)?;
            first = false;
        }
        let unknown = self.bits() & !Self::all().bits();
        if unknown != 0 {
            if !first {
                f.write_str("|")?;
            }
            write!(f, "0x{unknown:02X}")?;
        }
        Ok(())
    }
}
