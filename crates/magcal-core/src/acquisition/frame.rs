//! One sample of every channel, as the firmware sends it (SPEC §9).

/// A decoded frame: 3 counts per sensor in SPEC order (sensor 1 x, y, z, sensor 2 x, …).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Firmware sequence number, +1 per frame, wraps at u32::MAX.
    pub seq: u32,
    /// Device clock in µs, wraps.
    pub device_time_us: u32,
    pub counts: Vec<u16>,
}

impl Frame {
    pub fn sensor_count(&self) -> usize {
        self.counts.len() / 3
    }
}
