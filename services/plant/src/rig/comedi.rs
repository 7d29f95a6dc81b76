//! A [`Rig`] over a data-acquisition board: the `[rig]` channel map checked against the board
//! when it opens, then per tick one `comedi_data_write` per rotor and one `comedi_data_read`
//! per mapped input, scaled by [`super::scale`].
//!
//! The rotors are set to a zero duty when the board opens (a previous process may have been
//! killed with them running: an analog output holds its last value), at the end of the run
//! (the loop's `finish`) and when the rig is dropped, which covers an error return and a
//! panic. Only SIGKILL and a power cut get past all three: the lab's drive interface or an
//! emergency stop must cover those (docs/rig.md).
//!
//! A read that fails, or an analog input clipped at either end of its range (its true value
//! is unknown), is a [`RigError::Read`]; a failed write is a [`RigError::Write`]: the loop's
//! safety gate enters its safe state in that tick. Nothing here allocates per tick.

use super::daq::{ChannelAt, Daq, DaqError, SubdeviceType};
use super::scale::{Codes, InputScale, Scaled, Unit};
use super::{OpenError, Rig, RigError};
use trms_contract::rig::{Drive, InputKind, RigSection};
use trms_core::model::RateState;
use trms_core::plant::Measurement;
use trms_core::Axes;

/// The inputs a rig can map, in the order they are read each tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InputId {
    Yaw = 0,
    Pitch = 1,
    TailRotor = 2,
    MainRotor = 3,
}

impl InputId {
    pub const ALL: [InputId; 4] = [
        InputId::Yaw,
        InputId::Pitch,
        InputId::TailRotor,
        InputId::MainRotor,
    ];
    /// Its key below `rig.`.
    pub fn key(self) -> &'static str {
        match self {
            InputId::Yaw => "sensors.yaw",
            InputId::Pitch => "sensors.pitch",
            InputId::TailRotor => "sensors.tail_rotor",
            InputId::MainRotor => "sensors.main_rotor",
        }
    }
    /// The unit of its value.
    pub fn unit(self) -> &'static str {
        match self {
            InputId::Yaw | InputId::Pitch => "rad",
            _ => "rad/s",
        }
    }
    fn is_speed(self) -> bool {
        matches!(self, InputId::TailRotor | InputId::MainRotor)
    }
}

/// An input as the board has it.
#[derive(Debug, Clone, Copy)]
pub struct Input {
    pub at: ChannelAt,
    pub codes: Codes,
    pub kind: InputKind,
    scale: InputScale,
}

/// A rotor drive as the board has it.
#[derive(Debug, Clone, Copy)]
pub struct Output {
    pub key: &'static str,
    pub at: ChannelAt,
    pub codes: Codes,
    pub drive: Drive,
}

impl Output {
    /// The code that stands for `duty`.
    pub fn code(&self, duty: f64) -> u32 {
        self.codes.code(self.drive.volts(duty))
    }
}

/// One read of an input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    pub raw: u32,
    pub scaled: Scaled,
}

/// The last thing that went wrong in the loop (kept without allocating, told at the end).
#[derive(Debug, Clone, Copy)]
enum Fault {
    Call(&'static str, DaqError),
    Clipped(&'static str, u32),
}

pub struct ComediRig<D: Daq> {
    daq: D,
    /// Indexed by [`InputId`]; the angles are always there.
    inputs: [Option<Input>; 4],
    /// Tail (h), main (v).
    drives: [Output; 2],
    dt: f64,
    rotor_speed: Axes<f64>,
    last_fault: Option<Fault>,
    read_failures: u64,
    write_failures: u64,
}

/// Checks one channel of the map against the board: the subdevice exists and is of type
/// `want`, the channel and the range exist, the range is in volts where `volts`.
fn resolve<D: Daq>(
    daq: &D,
    key: &'static str,
    at: ChannelAt,
    want: SubdeviceType,
    volts: bool,
) -> Result<Codes, OpenError> {
    let call = |e: DaqError| OpenError::Call {
        key: key.to_string(),
        call: e.call,
        reason: daq.describe(e),
    };
    let map = |field: &str, reason: String| OpenError::Map {
        key: format!("{key}.{field}"),
        reason,
    };
    let (s, c, r) = (at.subdevice, at.channel, at.range);
    let n = daq.n_subdevices().map_err(call)?;
    if s >= n {
        return Err(map(
            "subdevice",
            format!(
                "subdevice {s}, but the board has {n} (0..={})",
                n.max(1) - 1
            ),
        ));
    }
    let ty = daq.subdevice_type(s).map_err(call)?;
    if ty != want {
        return Err(map(
            "subdevice",
            format!("subdevice {s} is {}, not {}", ty.name(), want.name()),
        ));
    }
    let nc = daq.n_channels(s).map_err(call)?;
    if c >= nc {
        return Err(map(
            "channel",
            format!(
                "channel {c}, but subdevice {s} has {nc} (0..={})",
                nc.max(1) - 1
            ),
        ));
    }
    let nr = daq.n_ranges(s, c).map_err(call)?;
    if r >= nr {
        let list: Vec<String> = (0..nr)
            .filter_map(|i| daq.range(s, c, i).ok().map(|x| format!("{i}: {x}")))
            .collect();
        return Err(map(
            "range",
            format!(
                "range {r}, but channel {c} of subdevice {s} has {nr} ({})",
                list.join(", ")
            ),
        ));
    }
    let range = daq.range(s, c, r).map_err(call)?;
    if volts && range.unit != Unit::Volt {
        return Err(map(
            "range",
            format!("range {r} of subdevice {s} is {range}, not in volts"),
        ));
    }
    let maxdata = daq.maxdata(s, c).map_err(call)?;
    Ok(Codes { range, maxdata })
}

fn input<D: Daq>(daq: &D, id: InputId, at: ChannelAt, kind: InputKind) -> Result<Input, OpenError> {
    let (want, volts) = match kind {
        InputKind::Analog { .. } => (SubdeviceType::AnalogInput, true),
        InputKind::Counter { .. } => (SubdeviceType::Counter, false),
    };
    let codes = resolve(daq, id.key(), at, want, volts)?;
    Ok(Input {
        at,
        codes,
        kind,
        scale: InputScale::new(kind, codes, id.is_speed()),
    })
}

fn output<D: Daq>(daq: &D, key: &'static str, drive: Drive) -> Result<Output, OpenError> {
    let codes = resolve(daq, key, drive.at(), SubdeviceType::AnalogOutput, true)?;
    for duty in [-1.0, 0.0, 1.0] {
        let v = drive.volts(duty);
        if !codes.holds(v) {
            return Err(OpenError::Map {
                key: format!("{key}.volts_per_duty"),
                reason: format!(
                    "duty {duty} gives {v} V, outside range {} {} of subdevice {}",
                    drive.range, codes.range, drive.subdevice
                ),
            });
        }
    }
    Ok(Output {
        key,
        at: drive.at(),
        codes,
        drive,
    })
}

impl<D: Daq> ComediRig<D> {
    /// Checks the map against the board and sets both rotors to a zero duty. `dt`: the time
    /// between two reads in the loop (a counter that measures a speed divides by it).
    pub fn open(daq: D, rig: &RigSection, dt: f64) -> Result<Self, OpenError> {
        let s = &rig.sensors;
        let mut inputs = [None; 4];
        inputs[0] = Some(input(&daq, InputId::Yaw, s.yaw.at(), s.yaw.kind())?);
        inputs[1] = Some(input(&daq, InputId::Pitch, s.pitch.at(), s.pitch.kind())?);
        if let Some(x) = &s.tail_rotor {
            inputs[2] = Some(input(&daq, InputId::TailRotor, x.at(), x.kind())?);
        }
        if let Some(x) = &s.main_rotor {
            inputs[3] = Some(input(&daq, InputId::MainRotor, x.at(), x.kind())?);
        }
        let drives = [
            output(&daq, "drives.tail", rig.drives.tail)?,
            output(&daq, "drives.main", rig.drives.main)?,
        ];
        let mut me = Self {
            daq,
            inputs,
            drives,
            dt,
            rotor_speed: Axes::splat(f64::NAN),
            last_fault: None,
            read_failures: 0,
            write_failures: 0,
        };
        me.zero().map_err(|(key, e)| OpenError::Call {
            key: key.to_string(),
            call: e.call,
            reason: me.daq.describe(e),
        })?;
        Ok(me)
    }

    /// Sets both rotors to a zero duty: what each write gave (tail, main; both are tried).
    pub fn zero_each(&mut self) -> [Result<(), DaqError>; 2] {
        let [t, m] = self.drives;
        [
            self.daq.write(t.at, t.code(0.0)),
            self.daq.write(m.at, m.code(0.0)),
        ]
    }

    /// Sets both rotors to a zero duty; the first failure (both are tried).
    pub fn zero(&mut self) -> Result<(), (&'static str, DaqError)> {
        let r = self.zero_each();
        for (o, r) in self.drives.iter().zip(r) {
            r.map_err(|e| (o.key, e))?;
        }
        Ok(())
    }

    /// The input `id` as mapped (None: not in the map).
    pub fn input(&self, id: InputId) -> Option<&Input> {
        self.inputs[id as usize].as_ref()
    }

    pub fn outputs(&self) -> &[Output; 2] {
        &self.drives
    }

    /// Reads input `id` once (None: not in the map).
    pub fn read_input(&mut self, id: InputId) -> Option<Result<Reading, DaqError>> {
        let dt = self.dt;
        let i = self.inputs[id as usize].as_mut()?;
        Some(self.daq.read(i.at).map(|raw| Reading {
            raw,
            scaled: i.scale.scale(raw, dt),
        }))
    }

    /// The library's words for an error.
    pub fn describe(&self, e: DaqError) -> String {
        self.daq.describe(e)
    }

    /// The rotor speeds of the last tick, rad/s (NaN where not mapped, or not known yet).
    pub fn rotor_speed(&self) -> Axes<f64> {
        self.rotor_speed
    }

    /// The board itself (tests look at what a fake board saw).
    pub fn daq(&self) -> &D {
        &self.daq
    }

    /// Reads `id` in the loop: its value, or the fault kept and a read error.
    fn value(&mut self, id: InputId) -> Result<Option<f64>, RigError> {
        match self.read_input(id) {
            None => Ok(None),
            Some(Ok(r)) => match (r.scaled.value, r.scaled.counts) {
                (Some(v), _) => Ok(Some(v)),
                // A counter's speed from its second read on.
                (None, Some(_)) => Ok(None),
                (None, None) => {
                    self.last_fault = Some(Fault::Clipped(id.key(), r.raw));
                    Err(RigError::Read)
                }
            },
            Some(Err(e)) => {
                self.last_fault = Some(Fault::Call(id.key(), e));
                Err(RigError::Read)
            }
        }
    }

    fn read_all(&mut self) -> Result<Axes<f64>, RigError> {
        let yaw = self.value(InputId::Yaw)?.unwrap_or(f64::NAN);
        let pitch = self.value(InputId::Pitch)?.unwrap_or(f64::NAN);
        let tail = self.value(InputId::TailRotor)?.unwrap_or(f64::NAN);
        let main = self.value(InputId::MainRotor)?.unwrap_or(f64::NAN);
        self.rotor_speed = Axes::new(tail, main);
        Ok(Axes::new(yaw, pitch))
    }

    fn fault_text(&self) -> Option<String> {
        self.last_fault.map(|f| match f {
            Fault::Call(key, e) => format!("rig.{key}: {}: {}", e.call, self.daq.describe(e)),
            Fault::Clipped(key, raw) => {
                format!("rig.{key}: code {raw} is at the end of the input's range (clipped)")
            }
        })
    }
}

impl<D: Daq> Rig for ComediRig<D> {
    fn read(
        &mut self,
        _k: u64,
        applied: Axes<f64>,
    ) -> Result<(Measurement, Option<RateState>), RigError> {
        let angle = self.read_all().inspect_err(|_| self.read_failures += 1)?;
        let m = Measurement {
            angle,
            rate: Axes::splat(f64::NAN),
            applied_duty: applied,
        };
        Ok((m, None))
    }

    fn write(&mut self, _k: u64, duty: Axes<f64>) -> Result<(), RigError> {
        let mut ok = true;
        for (o, d) in self.drives.iter().zip([duty.h, duty.v]) {
            if let Err(e) = self.daq.write(o.at, o.code(d)) {
                self.last_fault = Some(Fault::Call(o.key, e));
                ok = false;
            }
        }
        if ok {
            Ok(())
        } else {
            self.write_failures += 1;
            Err(RigError::Write)
        }
    }

    fn pass(&mut self, _dt: f64) {}

    fn truth(&self) -> Option<RateState> {
        None
    }
}

impl<D: Daq> Drop for ComediRig<D> {
    fn drop(&mut self) {
        if let Err((key, e)) = self.zero() {
            eprintln!(
                "error: could not set the rotors to zero (rig.{key}: {}: {}): switch the drives off by hand",
                e.call,
                self.daq.describe(e)
            );
        }
        if let Some(t) = self.fault_text() {
            eprintln!(
                "rig: {} failed reads, {} failed writes; the last: {t}",
                self.read_failures, self.write_failures
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rig::fake::{FakeDaq, Script, Window};
    use trms_contract::rig::{AngleSensor, Aref, SpeedSensor};

    fn open_with(rig: &RigSection, script: Script) -> Result<ComediRig<FakeDaq>, OpenError> {
        ComediRig::open(FakeDaq::new(script), rig, 1e-3)
    }

    fn map_error(change: impl FnOnce(&mut RigSection)) -> String {
        let mut r = RigSection::default();
        change(&mut r);
        match open_with(&r, Script::default()) {
            Ok(_) => panic!("opened"),
            Err(e) => e.to_string(),
        }
    }

    fn analog(subdevice: u32, channel: u32, range: u32) -> AngleSensor {
        AngleSensor::Analog {
            subdevice,
            channel,
            range,
            aref: Aref::Ground,
            rad_per_volt: 1.0,
            offset_rad: 0.0,
        }
    }

    #[test]
    fn a_map_that_does_not_fit_the_board_names_the_key_and_what_the_board_has() {
        for (change, start, says) in [
            (
                Box::new(|r: &mut RigSection| r.sensors.yaw = analog(7, 0, 0))
                    as Box<dyn FnOnce(&mut RigSection)>,
                "rig.sensors.yaw.subdevice:",
                "the board has 5",
            ),
            (
                Box::new(|r: &mut RigSection| r.sensors.pitch = analog(1, 0, 0)),
                "rig.sensors.pitch.subdevice:",
                "subdevice 1 is an analog output, not an analog input",
            ),
            (
                Box::new(|r: &mut RigSection| r.sensors.yaw = analog(0, 16, 0)),
                "rig.sensors.yaw.channel:",
                "subdevice 0 has 16",
            ),
            (
                Box::new(|r: &mut RigSection| r.sensors.yaw = analog(0, 2, 5)),
                "rig.sensors.yaw.range:",
                "has 5 (0: [-10, 10] V",
            ),
            (
                Box::new(|r: &mut RigSection| {
                    r.sensors.yaw = AngleSensor::Counter {
                        subdevice: 0,
                        channel: 0,
                        range: 0,
                        counts_per_rev: 4096.0,
                        offset_rad: 0.0,
                    }
                }),
                "rig.sensors.yaw.subdevice:",
                "not a counter",
            ),
            (
                Box::new(|r: &mut RigSection| {
                    r.sensors.main_rotor = Some(SpeedSensor::Counter {
                        subdevice: 4,
                        channel: 0,
                        range: 0,
                        counts_per_rev: 2.0,
                    });
                    r.drives.tail.subdevice = 4;
                }),
                "rig.drives.tail.subdevice:",
                "is a counter, not an analog output",
            ),
            (
                Box::new(|r: &mut RigSection| r.drives.main.volts_per_duty = 6.0),
                "rig.drives.main.volts_per_duty:",
                "duty -1 gives -1 V, outside range 1 [0, 10] V",
            ),
            (
                Box::new(|r: &mut RigSection| r.drives.main.range = 0),
                "rig.drives.main.volts_per_duty:",
                "duty 1 gives 10 V, outside range 0 [0, 5] V",
            ),
        ] {
            let e = map_error(change);
            assert!(e.starts_with(start) && e.contains(says), "{e}");
        }
    }

    #[test]
    fn opening_sets_both_rotors_to_zero_and_a_failed_zero_is_an_error() {
        let r = open_with(&RigSection::default(), Script::default()).unwrap();
        let s = r.daq().seen();
        let s = s.lock().unwrap();
        assert_eq!(s.writes.len(), 2);
        assert_eq!(
            (s.last_write(1, 0), s.last_write(1, 1)),
            (Some(2048), Some(2048))
        );
        drop(s);
        let e = open_with(
            &RigSection::default(),
            Script {
                write_failures: vec![Window {
                    subdevice: 1,
                    channel: 1,
                    from: 0,
                    until: 1,
                }],
                ..Default::default()
            },
        )
        .err()
        .unwrap()
        .to_string();
        assert_eq!(
            e,
            "rig.drives.tail: comedi_data_write failed: Input/output error"
        );
    }

    #[test]
    fn the_loop_reads_angles_and_speeds_and_a_clipped_input_is_a_failed_read() {
        let mut map = RigSection::default();
        map.sensors.main_rotor = Some(SpeedSensor::Counter {
            subdevice: 4,
            channel: 0,
            range: 0,
            counts_per_rev: 2.0,
        });
        map.sensors.tail_rotor = Some(SpeedSensor::Analog {
            subdevice: 0,
            channel: 5,
            range: 1,
            aref: Aref::Ground,
            rad_s_per_volt: 100.0,
            offset_rad_s: 0.0,
        });
        let script = Script {
            // Yaw at 3/4 of +-10 V, pitch clipped at the top, tail tacho at mid-scale of +-5 V.
            ai: vec![3071, 4095, 0, 0, 0, 2048],
            counter_start: vec![65534],
            counter_step: vec![3],
            ..Default::default()
        };
        let mut rig = open_with(&map, script).unwrap();
        let z = Axes::splat(0.0);
        assert_eq!(
            rig.read(0, z).unwrap_err(),
            RigError::Read,
            "pitch is clipped"
        );
        assert!(rig
            .fault_text()
            .unwrap()
            .contains("rig.sensors.pitch: code 4095"));
        map.sensors.pitch = analog(0, 2, 0);
        let mut rig = open_with(
            &map,
            Script {
                ai: vec![3071, 4095, 1000, 0, 0, 2048],
                counter_start: vec![65534],
                counter_step: vec![3],
                ..Default::default()
            },
        )
        .unwrap();
        let (m, truth) = rig.read(0, Axes::new(0.1, 0.2)).unwrap();
        assert!(truth.is_none());
        let volts = |c: f64, r: f64| -r + c / 4095.0 * 2.0 * r;
        assert_eq!(m.angle.h, std::f64::consts::PI / 10.0 * volts(3071.0, 10.0));
        assert_eq!(m.angle.v, 1.0 * volts(1000.0, 10.0));
        assert!(
            m.rate.h.is_nan() && m.rate.v.is_nan(),
            "a rig measures angles"
        );
        assert_eq!(m.applied_duty, Axes::new(0.1, 0.2));
        assert_eq!(rig.rotor_speed().h, 100.0 * volts(2048.0, 5.0));
        assert!(
            rig.rotor_speed().v.is_nan(),
            "a counter's speed needs two reads"
        );
        rig.read(1, z).unwrap();
        // 3 counts of 2 per revolution in 1 ms, across the counter's wrap.
        let w = rig.rotor_speed().v;
        assert!(
            (w - 3.0 * std::f64::consts::PI * 1000.0).abs() < 1e-6,
            "{w}"
        );
    }
}
