//! A scripted board for tests, laid out as comedi's `adv_pci1710` driver presents an
//! Advantech PCI-1711: subdevice 0 analog inputs (16 channels, 12 bits, ranges +-10, +-5,
//! +-2.5, +-1.25, +-0.625 V), 1 analog outputs (2 channels, 12 bits, 0-5 V and 0-10 V),
//! 2 digital inputs, 3 digital outputs, 4 counters (3 channels, 16 bits). What it reads and
//! which calls fail is a [`Script`]; what was written is kept for the test to look at.
//!
//! The same board stands behind the test build of comedilib (`tests/fake-comedi`), so the
//! plant binary and `trms rig` are tested through the real loading path as well.

use super::daq::{ChannelAt, Daq, DaqError, PhysRange, SubdeviceType};
use super::scale::Unit;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::sync::{Arc, Mutex};

/// Calls `from..until` (counted from 0 per channel) of one channel fail with EIO.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Window {
    pub subdevice: u32,
    pub channel: u32,
    pub from: u64,
    pub until: u64,
}

impl Window {
    fn covers(&self, at: ChannelAt, n: u64) -> bool {
        (self.subdevice, self.channel) == (at.subdevice, at.channel)
            && n >= self.from
            && n < self.until
    }
}

/// What the board does.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Script {
    /// The code of analog input channel i (missing: mid-scale, 2048).
    pub ai: Vec<u32>,
    /// Counter channel i starts at `counter_start[i]` and moves by `counter_step[i]` per
    /// read (wrapping at 16 bits).
    pub counter_start: Vec<u32>,
    pub counter_step: Vec<i64>,
    pub read_failures: Vec<Window>,
    pub write_failures: Vec<Window>,
    /// A file each write is appended to as `subdevice channel code` (empty: none).
    pub write_log: String,
}

/// What the board saw.
#[derive(Debug, Default)]
pub struct Seen {
    pub reads: HashMap<(u32, u32), u64>,
    pub writes: Vec<(ChannelAt, u32)>,
    write_counts: HashMap<(u32, u32), u64>,
}

impl Seen {
    /// The last code written to (subdevice, channel).
    pub fn last_write(&self, subdevice: u32, channel: u32) -> Option<u32> {
        self.writes
            .iter()
            .rev()
            .find(|(a, _)| (a.subdevice, a.channel) == (subdevice, channel))
            .map(|(_, c)| *c)
    }
}

pub struct FakeDaq {
    script: Script,
    seen: Arc<Mutex<Seen>>,
    log: Option<std::fs::File>,
}

const EIO: i32 = 5;
const EINVAL: i32 = 22;

const LAYOUT: [(SubdeviceType, u32, u32); 5] = [
    (SubdeviceType::AnalogInput, 16, 0x0FFF),
    (SubdeviceType::AnalogOutput, 2, 0x0FFF),
    (SubdeviceType::Other(3), 16, 1),
    (SubdeviceType::Other(4), 16, 1),
    (SubdeviceType::Counter, 3, 0xFFFF),
];

impl FakeDaq {
    pub fn new(script: Script) -> Self {
        let log = (!script.write_log.is_empty())
            .then(|| {
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&script.write_log)
                    .ok()
            })
            .flatten();
        Self {
            script,
            seen: Arc::default(),
            log,
        }
    }

    /// A board described by a TOML [`Script`] (what the test build of comedilib opens as its
    /// "device"): None if it cannot be read or parsed.
    pub fn from_file(path: &str) -> Option<Self> {
        let text = std::fs::read_to_string(path).ok()?;
        toml::from_str(&text).ok().map(Self::new)
    }

    /// What the board saw, shared: it stays readable after the board is dropped.
    pub fn seen(&self) -> Arc<Mutex<Seen>> {
        self.seen.clone()
    }

    fn channel(&self, s: u32, c: u32, call: &'static str) -> Result<(), DaqError> {
        match LAYOUT.get(s as usize) {
            Some((_, n, _)) if c < *n => Ok(()),
            _ => Err(DaqError {
                call,
                errno: EINVAL,
            }),
        }
    }

    fn ranges(s: u32) -> &'static [PhysRange] {
        const AI: [PhysRange; 5] = [
            PhysRange {
                min: -10.0,
                max: 10.0,
                unit: Unit::Volt,
            },
            PhysRange {
                min: -5.0,
                max: 5.0,
                unit: Unit::Volt,
            },
            PhysRange {
                min: -2.5,
                max: 2.5,
                unit: Unit::Volt,
            },
            PhysRange {
                min: -1.25,
                max: 1.25,
                unit: Unit::Volt,
            },
            PhysRange {
                min: -0.625,
                max: 0.625,
                unit: Unit::Volt,
            },
        ];
        const AO: [PhysRange; 2] = [
            PhysRange {
                min: 0.0,
                max: 5.0,
                unit: Unit::Volt,
            },
            PhysRange {
                min: 0.0,
                max: 10.0,
                unit: Unit::Volt,
            },
        ];
        const OTHER: [PhysRange; 1] = [PhysRange {
            min: 0.0,
            max: 1.0,
            unit: Unit::None,
        }];
        match s {
            0 => &AI,
            1 => &AO,
            _ => &OTHER,
        }
    }
}

impl Daq for FakeDaq {
    fn n_subdevices(&self) -> Result<u32, DaqError> {
        Ok(LAYOUT.len() as u32)
    }
    fn subdevice_type(&self, subdevice: u32) -> Result<SubdeviceType, DaqError> {
        LAYOUT.get(subdevice as usize).map(|l| l.0).ok_or(DaqError {
            call: "comedi_get_subdevice_type",
            errno: EINVAL,
        })
    }
    fn n_channels(&self, subdevice: u32) -> Result<u32, DaqError> {
        LAYOUT.get(subdevice as usize).map(|l| l.1).ok_or(DaqError {
            call: "comedi_get_n_channels",
            errno: EINVAL,
        })
    }
    fn maxdata(&self, subdevice: u32, channel: u32) -> Result<u32, DaqError> {
        self.channel(subdevice, channel, "comedi_get_maxdata")?;
        Ok(LAYOUT[subdevice as usize].2)
    }
    fn n_ranges(&self, subdevice: u32, channel: u32) -> Result<u32, DaqError> {
        self.channel(subdevice, channel, "comedi_get_n_ranges")?;
        Ok(Self::ranges(subdevice).len() as u32)
    }
    fn range(&self, subdevice: u32, channel: u32, range: u32) -> Result<PhysRange, DaqError> {
        self.channel(subdevice, channel, "comedi_get_range")?;
        Self::ranges(subdevice)
            .get(range as usize)
            .copied()
            .ok_or(DaqError {
                call: "comedi_get_range",
                errno: EINVAL,
            })
    }
    fn read(&mut self, at: ChannelAt) -> Result<u32, DaqError> {
        let call = "comedi_data_read";
        self.channel(at.subdevice, at.channel, call)?;
        let mut seen = self.seen.lock().expect("fake board");
        let n = seen.reads.entry((at.subdevice, at.channel)).or_insert(0);
        let i = *n;
        *n += 1;
        if self.script.read_failures.iter().any(|w| w.covers(at, i)) {
            return Err(DaqError { call, errno: EIO });
        }
        let c = at.channel as usize;
        Ok(match self.subdevice_type(at.subdevice)? {
            SubdeviceType::AnalogInput => self.script.ai.get(c).copied().unwrap_or(2048),
            SubdeviceType::Counter => {
                let start = i64::from(self.script.counter_start.get(c).copied().unwrap_or(0));
                let step = self.script.counter_step.get(c).copied().unwrap_or(0);
                (start + step * i as i64).rem_euclid(0x1_0000) as u32
            }
            _ => 0,
        })
    }
    fn write(&mut self, at: ChannelAt, raw: u32) -> Result<(), DaqError> {
        let call = "comedi_data_write";
        self.channel(at.subdevice, at.channel, call)?;
        let mut seen = self.seen.lock().expect("fake board");
        let n = seen
            .write_counts
            .entry((at.subdevice, at.channel))
            .or_insert(0);
        let i = *n;
        *n += 1;
        if self.script.write_failures.iter().any(|w| w.covers(at, i)) {
            return Err(DaqError { call, errno: EIO });
        }
        seen.writes.push((at, raw));
        if let Some(f) = &mut self.log {
            let _ = writeln!(f, "{} {} {raw}", at.subdevice, at.channel);
        }
        Ok(())
    }
    fn describe(&self, e: DaqError) -> String {
        std::io::Error::from_raw_os_error(e.errno)
            .to_string()
            .split(" (os error")
            .next()
            .unwrap_or_default()
            .to_string()
    }
}
