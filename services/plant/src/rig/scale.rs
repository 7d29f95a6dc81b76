//! From a board's raw values to physical ones and back, kept apart from the board so it can
//! be tested exactly. The conversions are comedilib's own (`comedi_to_phys`, `comedi_from_phys`:
//! linear over the range, rounded to the nearest code, clamped), written out here so the plant
//! does not depend on comedilib's process-wide out-of-range setting.

use std::f64::consts::TAU;
use trms_contract::rig::InputKind;

/// A channel's physical range (comedi's `comedi_range`: min, max, unit).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PhysRange {
    pub min: f64,
    pub max: f64,
    pub unit: Unit,
}

/// comedi's `UNIT_*`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Unit {
    Volt,
    MilliAmp,
    None,
    Other(u32),
}

impl Unit {
    pub fn from_code(c: u32) -> Self {
        match c {
            0 => Unit::Volt,
            1 => Unit::MilliAmp,
            2 => Unit::None,
            x => Unit::Other(x),
        }
    }
    pub fn symbol(self) -> &'static str {
        match self {
            Unit::Volt => "V",
            Unit::MilliAmp => "mA",
            Unit::None | Unit::Other(_) => "",
        }
    }
}

impl std::fmt::Display for PhysRange {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "[{}, {}] {}", self.min, self.max, self.unit.symbol())
    }
}

/// An analog converter's codes: 0 ..= `maxdata` over `range`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Codes {
    pub range: PhysRange,
    pub maxdata: u32,
}

impl Codes {
    /// The voltage of an input code; `None` at either end of the scale, where the input is
    /// clipped and the true value unknown (comedilib's default answer there is NaN too).
    pub fn volts(&self, raw: u32) -> Option<f64> {
        if raw == 0 || raw >= self.maxdata {
            return None;
        }
        let span = self.range.max - self.range.min;
        Some(self.range.min + f64::from(raw) / f64::from(self.maxdata) * span)
    }
    /// The output code nearest to `volts`, clamped to the scale.
    pub fn code(&self, volts: f64) -> u32 {
        let span = self.range.max - self.range.min;
        let s = (volts - self.range.min) / span * f64::from(self.maxdata);
        if s.is_nan() || s <= 0.0 {
            0
        } else if s >= f64::from(self.maxdata) {
            self.maxdata
        } else {
            (s + 0.5).floor() as u32
        }
    }
    /// Whether `volts` can be output (within the range, to rounding).
    pub fn holds(&self, volts: f64) -> bool {
        let eps = 1e-9 * (self.range.max - self.range.min).abs();
        volts >= self.range.min - eps && volts <= self.range.max + eps
    }
}

/// Follows a counter across its wrap: the first code counts as a two's-complement value of
/// the counter's width (0xFFFF on a 16-bit counter is -1), every later one moves the total by
/// the shortest way round (a counter read at 1 kHz never moves half its span in a tick).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Unwrap {
    /// `maxdata + 1`: the number of codes.
    modulus: u64,
    last: Option<(u32, i64)>,
}

impl Unwrap {
    pub fn new(maxdata: u32) -> Self {
        Self {
            modulus: u64::from(maxdata) + 1,
            last: None,
        }
    }
    fn signed(&self, d: u64) -> i64 {
        if d >= self.modulus / 2 {
            d as i64 - self.modulus as i64
        } else {
            d as i64
        }
    }
    /// The total count after reading `raw`.
    pub fn update(&mut self, raw: u32) -> i64 {
        let raw_m = u64::from(raw) % self.modulus;
        let total = match self.last {
            None => self.signed(raw_m),
            Some((prev, total)) => {
                let d = (raw_m + self.modulus - u64::from(prev) % self.modulus) % self.modulus;
                total + self.signed(d)
            }
        };
        self.last = Some((raw, total));
        total
    }
}

/// What one input read became.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scaled {
    /// Volts (analog inputs).
    pub volts: Option<f64>,
    /// The total count (counters).
    pub counts: Option<i64>,
    /// The physical value (rad, rad/s): `None` for a clipped analog input and for the first
    /// read of a counter that measures a speed.
    pub value: Option<f64>,
}

/// How an input's codes become its value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InputScale {
    Analog {
        codes: Codes,
        per_volt: f64,
        offset: f64,
    },
    /// A position: 2 pi per `counts_per_rev` counts, plus the offset.
    CounterAngle {
        unwrap: Unwrap,
        rad_per_count: f64,
        offset: f64,
    },
    /// A speed: the counts since the previous read over the time between reads.
    CounterSpeed {
        unwrap: Unwrap,
        rad_per_count: f64,
        prev: Option<i64>,
    },
}

impl InputScale {
    /// The scale of an input of `kind` (a speed if `speed`) with the board's `codes`.
    pub fn new(kind: InputKind, codes: Codes, speed: bool) -> Self {
        match kind {
            InputKind::Analog { per_volt, offset } => InputScale::Analog {
                codes,
                per_volt,
                offset,
            },
            InputKind::Counter {
                counts_per_rev,
                offset,
            } if !speed => InputScale::CounterAngle {
                unwrap: Unwrap::new(codes.maxdata),
                rad_per_count: TAU / counts_per_rev,
                offset,
            },
            InputKind::Counter { counts_per_rev, .. } => InputScale::CounterSpeed {
                unwrap: Unwrap::new(codes.maxdata),
                rad_per_count: TAU / counts_per_rev,
                prev: None,
            },
        }
    }

    /// Scales one read of `raw`, `dt_s` after the previous one.
    pub fn scale(&mut self, raw: u32, dt_s: f64) -> Scaled {
        match self {
            InputScale::Analog {
                codes,
                per_volt,
                offset,
            } => {
                let volts = codes.volts(raw);
                Scaled {
                    volts,
                    counts: None,
                    value: volts.map(|v| *per_volt * v + *offset),
                }
            }
            InputScale::CounterAngle {
                unwrap,
                rad_per_count,
                offset,
            } => {
                let n = unwrap.update(raw);
                Scaled {
                    volts: None,
                    counts: Some(n),
                    value: Some(n as f64 * *rad_per_count + *offset),
                }
            }
            InputScale::CounterSpeed {
                unwrap,
                rad_per_count,
                prev,
            } => {
                let n = unwrap.update(raw);
                let value = prev.map(|p| (n - p) as f64 * *rad_per_count / dt_s);
                *prev = Some(n);
                Scaled {
                    volts: None,
                    counts: Some(n),
                    value,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BIP10: PhysRange = PhysRange {
        min: -10.0,
        max: 10.0,
        unit: Unit::Volt,
    };
    const UNI10: PhysRange = PhysRange {
        min: 0.0,
        max: 10.0,
        unit: Unit::Volt,
    };

    #[test]
    fn input_codes_are_linear_over_the_range_and_clipped_ends_are_unknown() {
        let c = Codes {
            range: BIP10,
            maxdata: 4095,
        };
        assert_eq!(c.volts(2048), Some(-10.0 + 2048.0 / 4095.0 * 20.0));
        assert!((c.volts(4094).unwrap() - (10.0 - 20.0 / 4095.0)).abs() < 1e-12);
        assert_eq!(c.volts(0), None);
        assert_eq!(c.volts(4095), None);
        assert_eq!(c.volts(70000), None);
    }

    #[test]
    fn output_codes_round_to_nearest_and_clamp() {
        let c = Codes {
            range: UNI10,
            maxdata: 4095,
        };
        assert_eq!(c.code(5.0), 2048, "2047.5 rounds up, as comedi_from_phys");
        assert_eq!(c.code(0.0), 0);
        assert_eq!(c.code(10.0), 4095);
        assert_eq!(c.code(-3.0), 0);
        assert_eq!(c.code(12.0), 4095);
        assert_eq!(c.code(f64::NAN), 0);
        assert_eq!(c.code(2.5), 1024, "1023.75");
        assert!(c.holds(10.0) && c.holds(0.0) && !c.holds(10.01) && !c.holds(-0.01));
    }

    #[test]
    fn analog_inputs_scale_and_offset() {
        let mut s = InputScale::new(
            InputKind::Analog {
                per_volt: 0.5,
                offset: -0.25,
            },
            Codes {
                range: BIP10,
                maxdata: 4095,
            },
            false,
        );
        let r = s.scale(3071, 1e-3);
        let v = -10.0 + 3071.0 / 4095.0 * 20.0;
        assert_eq!(r.volts, Some(v));
        assert_eq!(r.value, Some(0.5 * v - 0.25));
        assert_eq!(r.counts, None);
        assert_eq!(s.scale(0, 1e-3).value, None, "clipped: no value");
    }

    #[test]
    fn a_counter_is_followed_across_its_wrap_both_ways() {
        let mut u = Unwrap::new(0xFFFF);
        assert_eq!(u.update(65530), -6, "the first code is two's complement");
        assert_eq!(u.update(65535), -1);
        assert_eq!(u.update(3), 3, "wrapped upwards");
        assert_eq!(u.update(65534), -2, "and back down");
        assert_eq!(
            u.update(40000),
            -2 - 25534,
            "a large step takes the short way"
        );
        let mut u = Unwrap::new(u32::MAX);
        assert_eq!(u.update(u32::MAX), -1, "32-bit counters too");
        assert_eq!(u.update(1), 1);
        let mut u = Unwrap::new(0xFFFFFF);
        assert_eq!(u.update(100), 100);
        assert_eq!(u.update(0xFFFFF0), -16);
    }

    #[test]
    fn counter_angles_and_speeds() {
        let codes = Codes {
            range: PhysRange {
                min: 0.0,
                max: 1.0,
                unit: Unit::None,
            },
            maxdata: 0xFFFF,
        };
        let kind = InputKind::Counter {
            counts_per_rev: 4096.0,
            offset: 0.5,
        };
        let mut a = InputScale::new(kind, codes, false);
        let r = a.scale(1024, 1e-3);
        assert_eq!(r.counts, Some(1024));
        assert!((r.value.unwrap() - (TAU / 4.0 + 0.5)).abs() < 1e-12);
        let r = a.scale(65535 - 1023, 1e-3);
        assert!((r.value.unwrap() - (-TAU / 4.0 + 0.5)).abs() < 1e-12);
        // Negative counts per revolution: a down-counter.
        let mut d = InputScale::new(
            InputKind::Counter {
                counts_per_rev: -4096.0,
                offset: 0.0,
            },
            codes,
            false,
        );
        assert!((d.scale(65535, 1e-3).value.unwrap() - TAU / 4096.0).abs() < 1e-15);
        // A speed needs two reads; 8 counts of 2 per rev in 1 ms is 4 rev/ms.
        let mut s = InputScale::new(
            InputKind::Counter {
                counts_per_rev: 2.0,
                offset: 0.0,
            },
            codes,
            true,
        );
        assert_eq!(s.scale(65533, 1e-3).value, None);
        let r = s.scale(5, 1e-3);
        assert_eq!(r.counts, Some(5));
        assert!((r.value.unwrap() - 4.0 * TAU * 1000.0).abs() < 1e-6);
    }
}
