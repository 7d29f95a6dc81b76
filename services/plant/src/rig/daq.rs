//! The few things the plant asks of a data-acquisition board, as a trait: comedilib behind
//! it on a lab PC ([`super::libcomedi::LibComedi`]), a scripted board in tests
//! ([`super::fake::FakeDaq`]). The calls mirror comedilib's (`comedi_get_n_subdevices`,
//! `comedi_get_subdevice_type`, `comedi_get_n_channels`, `comedi_get_maxdata`,
//! `comedi_get_n_ranges`, `comedi_get_range`, `comedi_data_read`, `comedi_data_write`), so
//! the channel map is checked and scaled the same way against either.

pub use super::scale::PhysRange;
pub use trms_contract::rig::ChannelAt;

/// comedi's subdevice types (`COMEDI_SUBD_*`) that a rig uses; the rest by number.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SubdeviceType {
    AnalogInput,
    AnalogOutput,
    Counter,
    Other(i32),
}

impl SubdeviceType {
    pub fn from_code(c: i32) -> Self {
        match c {
            1 => SubdeviceType::AnalogInput,
            2 => SubdeviceType::AnalogOutput,
            6 => SubdeviceType::Counter,
            x => SubdeviceType::Other(x),
        }
    }
    pub fn code(self) -> i32 {
        match self {
            SubdeviceType::AnalogInput => 1,
            SubdeviceType::AnalogOutput => 2,
            SubdeviceType::Counter => 6,
            SubdeviceType::Other(x) => x,
        }
    }
    pub fn name(self) -> String {
        match self {
            SubdeviceType::AnalogInput => "an analog input".into(),
            SubdeviceType::AnalogOutput => "an analog output".into(),
            SubdeviceType::Counter => "a counter".into(),
            SubdeviceType::Other(0) => "unused".into(),
            SubdeviceType::Other(x) => format!("of type {x} (see COMEDI_SUBD_* in comedi.h)"),
        }
    }
}

/// A call that failed: which, and the library's error number (`comedi_errno()`). Copy and
/// free of allocation: the loop keeps the last one; its text is asked for off the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DaqError {
    pub call: &'static str,
    pub errno: i32,
}

pub trait Daq {
    fn n_subdevices(&self) -> Result<u32, DaqError>;
    fn subdevice_type(&self, subdevice: u32) -> Result<SubdeviceType, DaqError>;
    fn n_channels(&self, subdevice: u32) -> Result<u32, DaqError>;
    /// The largest code of a channel (0 is an error, as in comedilib).
    fn maxdata(&self, subdevice: u32, channel: u32) -> Result<u32, DaqError>;
    fn n_ranges(&self, subdevice: u32, channel: u32) -> Result<u32, DaqError>;
    fn range(&self, subdevice: u32, channel: u32, range: u32) -> Result<PhysRange, DaqError>;
    /// One sample of a channel (`comedi_data_read`).
    fn read(&mut self, at: ChannelAt) -> Result<u32, DaqError>;
    /// Sets a channel to `raw` (`comedi_data_write`).
    fn write(&mut self, at: ChannelAt, raw: u32) -> Result<(), DaqError>;
    /// The library's words for an error (`comedi_strerror`).
    fn describe(&self, e: DaqError) -> String;
}
