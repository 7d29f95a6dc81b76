//! The plant's hardware (`[rig]`): which backend drives it, and for a data-acquisition board
//! the channel map. A lab wires a DAQ board supported by Linux's comedi (the Advantech
//! PCI-1711 of many TRMS rigs via `adv_pci1710`, National Instruments boards, ...) and says
//! here which input carries which angle, which output drives which rotor, and how raw values
//! become radians and duties become volts. Validated with the rest of the stack's file (every
//! error names its key); what only the board itself can tell (does subdevice 1 exist, is it
//! an analog output, is the range there) is checked when the plant opens the board.
//!
//! Axes follow the core: yaw is `h` (tail rotor), pitch is `v` (main rotor).

use crate::stack::Mode;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use thiserror::Error;
use trms_core::Axes;

/// What the plant drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// The built-in simulator (the core's plant model and encoder).
    #[default]
    Sim,
    /// A DAQ board through comedilib (`libcomedi.so.0`, loaded when the plant starts).
    Comedi,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Backend::Sim => "sim",
            Backend::Comedi => "comedi",
        }
    }
}

/// Analog reference of a channel (comedi's `AREF_*`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Aref {
    /// Single-ended against analog ground (the PCI-1711 has only this).
    #[default]
    Ground,
    Common,
    /// Differential.
    Diff,
    Other,
}

impl Aref {
    /// comedi's `AREF_GROUND` .. `AREF_OTHER`.
    pub fn code(self) -> u32 {
        match self {
            Aref::Ground => 0,
            Aref::Common => 1,
            Aref::Diff => 2,
            Aref::Other => 3,
        }
    }
}

/// Where a value is on the board: comedi's (subdevice, channel, range index, reference).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ChannelAt {
    pub subdevice: u32,
    pub channel: u32,
    pub range: u32,
    pub aref: u32,
}

/// A beam angle sensor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum AngleSensor {
    /// An analog input in volts (a potentiometer, or an interface that outputs the angle as
    /// a voltage): angle = `rad_per_volt` * volts + `offset_rad`.
    Analog {
        subdevice: u32,
        channel: u32,
        #[serde(default)]
        range: u32,
        #[serde(default)]
        aref: Aref,
        rad_per_volt: f64,
        #[serde(default)]
        offset_rad: f64,
    },
    /// A counter in counts (an incremental encoder on a quadrature counter): angle =
    /// 2 pi * counts / `counts_per_rev` + `offset_rad`, counts followed across the counter's
    /// wrap. Negative `counts_per_rev`: the count falls as the angle grows.
    Counter {
        subdevice: u32,
        channel: u32,
        #[serde(default)]
        range: u32,
        counts_per_rev: f64,
        #[serde(default)]
        offset_rad: f64,
    },
}

/// A rotor speed sensor (optional: the loop does not need it; `trms rig check` shows it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum SpeedSensor {
    /// A tachogenerator on an analog input: speed = `rad_s_per_volt` * volts + `offset_rad_s`.
    Analog {
        subdevice: u32,
        channel: u32,
        #[serde(default)]
        range: u32,
        #[serde(default)]
        aref: Aref,
        rad_s_per_volt: f64,
        #[serde(default)]
        offset_rad_s: f64,
    },
    /// A pulse counter: speed = 2 pi * (counts since the last tick) / `counts_per_rev` / dt.
    Counter {
        subdevice: u32,
        channel: u32,
        #[serde(default)]
        range: u32,
        counts_per_rev: f64,
    },
}

/// Which analog input kind a sensor is, for the checks that do not care about its unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InputKind {
    /// Volts -> value: `per_volt` * volts + `offset`.
    Analog { per_volt: f64, offset: f64 },
    /// Counts -> value (2 pi / `counts_per_rev` per count).
    Counter { counts_per_rev: f64, offset: f64 },
}

impl AngleSensor {
    pub fn at(&self) -> ChannelAt {
        match *self {
            AngleSensor::Analog {
                subdevice,
                channel,
                range,
                aref,
                ..
            } => ChannelAt {
                subdevice,
                channel,
                range,
                aref: aref.code(),
            },
            AngleSensor::Counter {
                subdevice,
                channel,
                range,
                ..
            } => ChannelAt {
                subdevice,
                channel,
                range,
                aref: 0,
            },
        }
    }
    pub fn kind(&self) -> InputKind {
        match *self {
            AngleSensor::Analog {
                rad_per_volt,
                offset_rad,
                ..
            } => InputKind::Analog {
                per_volt: rad_per_volt,
                offset: offset_rad,
            },
            AngleSensor::Counter {
                counts_per_rev,
                offset_rad,
                ..
            } => InputKind::Counter {
                counts_per_rev,
                offset: offset_rad,
            },
        }
    }
    pub fn offset_rad(&self) -> f64 {
        match *self {
            AngleSensor::Analog { offset_rad, .. } | AngleSensor::Counter { offset_rad, .. } => {
                offset_rad
            }
        }
    }
    /// The same sensor with another offset (what `trms rig zero` writes).
    pub fn with_offset_rad(mut self, v: f64) -> Self {
        match &mut self {
            AngleSensor::Analog { offset_rad, .. } | AngleSensor::Counter { offset_rad, .. } => {
                *offset_rad = v
            }
        }
        self
    }
}

impl SpeedSensor {
    pub fn at(&self) -> ChannelAt {
        match *self {
            SpeedSensor::Analog {
                subdevice,
                channel,
                range,
                aref,
                ..
            } => ChannelAt {
                subdevice,
                channel,
                range,
                aref: aref.code(),
            },
            SpeedSensor::Counter {
                subdevice,
                channel,
                range,
                ..
            } => ChannelAt {
                subdevice,
                channel,
                range,
                aref: 0,
            },
        }
    }
    pub fn kind(&self) -> InputKind {
        match *self {
            SpeedSensor::Analog {
                rad_s_per_volt,
                offset_rad_s,
                ..
            } => InputKind::Analog {
                per_volt: rad_s_per_volt,
                offset: offset_rad_s,
            },
            SpeedSensor::Counter { counts_per_rev, .. } => InputKind::Counter {
                counts_per_rev,
                offset: 0.0,
            },
        }
    }
}

/// A rotor drive on an analog output: volts = `volts_at_zero` + `volts_per_duty` * duty.
/// A zero duty (`volts_at_zero`) is what the plant writes when it opens the board and on
/// every way out; both ends of the duty range (-1, 1) must fall within the output's range.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Drive {
    pub subdevice: u32,
    pub channel: u32,
    #[serde(default)]
    pub range: u32,
    #[serde(default)]
    pub aref: Aref,
    pub volts_at_zero: f64,
    pub volts_per_duty: f64,
}

impl Drive {
    pub fn at(&self) -> ChannelAt {
        ChannelAt {
            subdevice: self.subdevice,
            channel: self.channel,
            range: self.range,
            aref: self.aref.code(),
        }
    }
    /// The voltage that stands for `duty` (a non-finite duty stands for zero).
    pub fn volts(&self, duty: f64) -> f64 {
        let d = if duty.is_finite() { duty } else { 0.0 };
        self.volts_at_zero + self.volts_per_duty * d
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Sensors {
    pub yaw: AngleSensor,
    pub pitch: AngleSensor,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tail_rotor: Option<SpeedSensor>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub main_rotor: Option<SpeedSensor>,
}

impl Sensors {
    /// The angle sensors as axes (h: yaw, v: pitch).
    pub fn angles(&self) -> Axes<AngleSensor> {
        Axes::new(self.yaw, self.pitch)
    }
    /// The speed sensors as axes (h: tail rotor, v: main rotor).
    pub fn speeds(&self) -> Axes<Option<SpeedSensor>> {
        Axes::new(self.tail_rotor, self.main_rotor)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Drives {
    /// The tail rotor (yaw, `h`).
    pub tail: Drive,
    /// The main rotor (pitch, `v`).
    pub main: Drive,
}

impl Drives {
    pub fn axes(&self) -> Axes<Drive> {
        Axes::new(self.tail, self.main)
    }
}

/// The `[rig]` section.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RigSection {
    pub backend: Backend,
    /// The comedi device file.
    pub device: String,
    /// comedilib's shared library (a file name is looked up as `dlopen` does).
    pub library: String,
    pub sensors: Sensors,
    pub drives: Drives,
}

/// The defaults are a placeholder map in the layout of an Advantech PCI-1711 (analog inputs
/// on subdevice 0 at +-10 V, analog outputs on subdevice 1 at 0-10 V): the scales are not a
/// rig's; a lab sets its own (docs/rig.md) before switching the backend to comedi.
impl Default for RigSection {
    fn default() -> Self {
        let angle = |channel| AngleSensor::Analog {
            subdevice: 0,
            channel,
            range: 0,
            aref: Aref::Ground,
            rad_per_volt: std::f64::consts::PI / 10.0,
            offset_rad: 0.0,
        };
        let drive = |channel| Drive {
            subdevice: 1,
            channel,
            range: 1,
            aref: Aref::Ground,
            volts_at_zero: 5.0,
            volts_per_duty: 5.0,
        };
        Self {
            backend: Backend::Sim,
            device: "/dev/comedi0".into(),
            library: "libcomedi.so.0".into(),
            sensors: Sensors {
                yaw: angle(0),
                pitch: angle(1),
                tail_rotor: None,
                main_rotor: None,
            },
            drives: Drives {
                tail: drive(1),
                main: drive(0),
            },
        }
    }
}

/// A bad `[rig]`: the key (below `rig.`) and why.
#[derive(Debug, Clone, Error, PartialEq)]
#[error("rig.{key}: {reason}")]
pub struct RigConfigError {
    pub key: String,
    pub reason: String,
}

fn bad(key: impl Into<String>, reason: impl Into<String>) -> RigConfigError {
    RigConfigError {
        key: key.into(),
        reason: reason.into(),
    }
}

/// Takes `key` out of `t` (at `path`) into `out` if present; type errors name the key.
fn take<T: DeserializeOwned>(
    t: &mut toml::Table,
    path: &str,
    key: &str,
    out: &mut T,
) -> Result<(), RigConfigError> {
    if let Some(v) = t.remove(key) {
        let full = if path.is_empty() {
            key.to_string()
        } else {
            format!("{path}.{key}")
        };
        *out = T::deserialize(v).map_err(|e| bad(full, e.message().trim().replace('\n', "; ")))?;
    }
    Ok(())
}

/// A table at `path`, or an error naming it.
fn table(v: toml::Value, path: &str) -> Result<toml::Table, RigConfigError> {
    match v {
        toml::Value::Table(t) => Ok(t),
        other => Err(bad(
            path,
            format!("must be a table, got {}", other.type_str()),
        )),
    }
}

/// Whatever is left in `t` is not a key of `path`.
fn no_more(t: toml::Table, path: &str, known: &[&str]) -> Result<(), RigConfigError> {
    match t.keys().next() {
        None => Ok(()),
        Some(k) => {
            let key = if path.is_empty() {
                k.clone()
            } else {
                format!("{path}.{k}")
            };
            Err(bad(key, format!("unknown key (expected one of {known:?})")))
        }
    }
}

impl RigSection {
    /// Reads `[rig]` from its TOML value; every key missing takes its default, every error
    /// names its key.
    pub fn from_value(v: toml::Value) -> Result<Self, RigConfigError> {
        let mut t = match v {
            toml::Value::Table(t) => t,
            other => {
                return Err(bad(
                    "",
                    format!("[rig] must be a table, got {}", other.type_str()),
                ))
            }
        };
        let mut r = RigSection::default();
        take(&mut t, "", "backend", &mut r.backend)?;
        take(&mut t, "", "device", &mut r.device)?;
        take(&mut t, "", "library", &mut r.library)?;
        if let Some(s) = t.remove("sensors") {
            let mut s = table(s, "sensors")?;
            let p = "sensors";
            take(&mut s, p, "yaw", &mut r.sensors.yaw)?;
            take(&mut s, p, "pitch", &mut r.sensors.pitch)?;
            take(&mut s, p, "tail_rotor", &mut r.sensors.tail_rotor)?;
            take(&mut s, p, "main_rotor", &mut r.sensors.main_rotor)?;
            no_more(s, p, &["yaw", "pitch", "tail_rotor", "main_rotor"])?;
        }
        if let Some(d) = t.remove("drives") {
            let mut d = table(d, "drives")?;
            take(&mut d, "drives", "tail", &mut r.drives.tail)?;
            take(&mut d, "drives", "main", &mut r.drives.main)?;
            no_more(d, "drives", &["tail", "main"])?;
        }
        no_more(
            t,
            "",
            &["backend", "device", "library", "sensors", "drives"],
        )?;
        Ok(r)
    }

    /// Every input with its key (below `rig.`): the angles, then the speeds that are mapped.
    pub fn inputs(&self) -> Vec<(&'static str, ChannelAt, InputKind)> {
        let s = &self.sensors;
        let mut v = vec![
            ("sensors.yaw", s.yaw.at(), s.yaw.kind()),
            ("sensors.pitch", s.pitch.at(), s.pitch.kind()),
        ];
        if let Some(x) = &s.tail_rotor {
            v.push(("sensors.tail_rotor", x.at(), x.kind()));
        }
        if let Some(x) = &s.main_rotor {
            v.push(("sensors.main_rotor", x.at(), x.kind()));
        }
        v
    }

    /// Every output with its key (below `rig.`).
    pub fn outputs(&self) -> [(&'static str, Drive); 2] {
        [
            ("drives.tail", self.drives.tail),
            ("drives.main", self.drives.main),
        ]
    }

    /// What can be checked without the board. A map that is not used (backend sim) must
    /// still be sound: it is the lab's reference.
    pub fn validate(&self, mode: Mode) -> Result<(), RigConfigError> {
        if self.backend == Backend::Comedi {
            if self.device.is_empty() {
                return Err(bad("device", "must name the comedi device (/dev/comediN)"));
            }
            if self.library.is_empty() {
                return Err(bad("library", "must name comedilib (libcomedi.so.0)"));
            }
            if mode != Mode::Realtime {
                return Err(bad(
                    "backend",
                    "comedi drives a real rig, which runs on the clock: needs stack.mode = \"realtime\"",
                ));
            }
        }
        let inputs = self.inputs();
        for (i, (key, at, kind)) in inputs.iter().enumerate() {
            check_kind(key, *kind)?;
            if let Some((other, _, _)) = inputs[..i]
                .iter()
                .find(|(_, a, _)| (a.subdevice, a.channel) == (at.subdevice, at.channel))
            {
                return Err(bad(
                    *key,
                    format!(
                        "subdevice {} channel {} is already rig.{other}",
                        at.subdevice, at.channel
                    ),
                ));
            }
        }
        for (key, d) in self.outputs() {
            for (name, v) in [
                ("volts_at_zero", d.volts_at_zero),
                ("volts_per_duty", d.volts_per_duty),
            ] {
                if !v.is_finite() {
                    return Err(bad(
                        format!("{key}.{name}"),
                        format!("must be finite, got {v}"),
                    ));
                }
            }
            if d.volts_per_duty == 0.0 {
                return Err(bad(
                    format!("{key}.volts_per_duty"),
                    "must not be 0 (the rotor would never move)",
                ));
            }
        }
        let (t, m) = (self.drives.tail, self.drives.main);
        if (t.subdevice, t.channel) == (m.subdevice, m.channel) {
            return Err(bad(
                "drives.main",
                format!(
                    "subdevice {} channel {} is already rig.drives.tail",
                    m.subdevice, m.channel
                ),
            ));
        }
        Ok(())
    }
}

fn check_kind(key: &str, kind: InputKind) -> Result<(), RigConfigError> {
    let (name, scale, offset) = match kind {
        InputKind::Analog { per_volt, offset } => {
            let n = if key.ends_with("_rotor") {
                "rad_s_per_volt"
            } else {
                "rad_per_volt"
            };
            (n, per_volt, offset)
        }
        InputKind::Counter {
            counts_per_rev,
            offset,
        } => ("counts_per_rev", counts_per_rev, offset),
    };
    if !(scale.is_finite() && scale != 0.0) {
        return Err(bad(
            format!("{key}.{name}"),
            format!("must be finite and non-zero, got {scale}"),
        ));
    }
    if !offset.is_finite() {
        let n = if key.ends_with("_rotor") {
            "offset_rad_s"
        } else {
            "offset_rad"
        };
        return Err(bad(
            format!("{key}.{n}"),
            format!("must be finite, got {offset}"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<RigSection, RigConfigError> {
        let t: toml::Table = toml::from_str(text).unwrap();
        let r = RigSection::from_value(t.get("rig").cloned().unwrap())?;
        r.validate(Mode::Realtime)?;
        Ok(r)
    }

    fn err(text: &str) -> String {
        parse(text).unwrap_err().to_string()
    }

    #[test]
    fn the_defaults_print_and_parse_back() {
        let d = RigSection::default();
        d.validate(Mode::Realtime).unwrap();
        let v = toml::Value::try_from(&d).unwrap();
        assert_eq!(RigSection::from_value(v).unwrap(), d);
    }

    #[test]
    fn a_full_map_parses_with_each_kind() {
        let r = parse(
            r#"
[rig]
backend = "comedi"
device = "/dev/comedi1"
[rig.sensors.yaw]
kind = "counter"
subdevice = 4
channel = 0
counts_per_rev = -4096
offset_rad = 0.1
[rig.sensors.pitch]
kind = "analog"
subdevice = 0
channel = 3
range = 2
aref = "diff"
rad_per_volt = 0.5
[rig.sensors.main_rotor]
kind = "analog"
subdevice = 0
channel = 5
rad_s_per_volt = 40.0
[rig.sensors.tail_rotor]
kind = "counter"
subdevice = 4
channel = 1
counts_per_rev = 2
[rig.drives.main]
subdevice = 1
channel = 0
volts_at_zero = 0.0
volts_per_duty = 10.0
"#,
        )
        .unwrap();
        assert_eq!(r.backend, Backend::Comedi);
        assert_eq!(r.device, "/dev/comedi1");
        assert_eq!(
            r.sensors.yaw.kind(),
            InputKind::Counter {
                counts_per_rev: -4096.0,
                offset: 0.1
            }
        );
        assert_eq!(
            r.sensors.pitch.at(),
            ChannelAt {
                subdevice: 0,
                channel: 3,
                range: 2,
                aref: 2
            }
        );
        assert_eq!(r.inputs().len(), 4);
        assert_eq!(r.drives.main.volts(-1.0), -10.0);
        assert_eq!(r.drives.main.volts(f64::NAN), 0.0);
        // The drive that was not given keeps its default.
        assert_eq!(r.drives.tail, RigSection::default().drives.tail);
    }

    #[test]
    fn bad_maps_name_their_key() {
        for (text, key) in [
            ("[rig]\nbackend = \"nidaq\"\n", "rig.backend"),
            ("[rig]\ndevcie = \"/dev/comedi0\"\n", "rig.devcie"),
            ("[rig]\nbackend = \"comedi\"\ndevice = \"\"\n", "rig.device"),
            (
                "[rig.sensors.yaw]\nkind = \"analog\"\nsubdevice = 0\nchannel = 0\n",
                "rig.sensors.yaw",
            ),
            (
                "[rig.sensors.yaw]\nkind = \"optical\"\nsubdevice = 0\nchannel = 0\n",
                "rig.sensors.yaw",
            ),
            (
                "[rig.sensors.yaw]\nkind = \"analog\"\nsubdevice = 0\nchannel = 0\nrad_per_volt = 0.0\n",
                "rig.sensors.yaw.rad_per_volt",
            ),
            (
                "[rig.sensors.pitch]\nkind = \"counter\"\nsubdevice = 4\nchannel = 0\ncounts_per_rev = 0\n",
                "rig.sensors.pitch.counts_per_rev",
            ),
            (
                "[rig.sensors.pitch]\nkind = \"analog\"\nsubdevice = 0\nchannel = 0\nrad_per_volt = 1.0\n",
                "rig.sensors.pitch",
            ),
            (
                "[rig.sensors.pitch]\nkind = \"analog\"\nsubdevice = 0\nchannel = 1\nrad_per_volt = 1.0\nrange = -1\n",
                "rig.sensors.pitch",
            ),
            (
                "[rig.sensors.main_rotor]\nkind = \"analog\"\nsubdevice = 0\nchannel = 7\nrad_s_per_volt = nan\n",
                "rig.sensors.main_rotor.rad_s_per_volt",
            ),
            ("[rig.sensors.roll]\nkind = \"analog\"\n", "rig.sensors.roll"),
            (
                "[rig.drives.tail]\nsubdevice = 1\nchannel = 1\nvolts_at_zero = 0.0\nvolts_per_duty = 0.0\n",
                "rig.drives.tail.volts_per_duty",
            ),
            (
                "[rig.drives.main]\nsubdevice = 1\nchannel = 1\nvolts_at_zero = 0.0\nvolts_per_duty = 1.0\n",
                "rig.drives.main",
            ),
            (
                "[rig.drives.main]\nsubdevice = 1\nchannel = 0\nvolts_at_zero = 0.0\nvolts_per_duty = 1.0\nvolts_max = 3.0\n",
                "rig.drives.main",
            ),
        ] {
            let e = err(text);
            assert!(e.starts_with(&format!("{key}:")), "{text:?}: {e}");
        }
        // The message says what is wrong, not only where.
        let e = err("[rig.sensors.pitch]\nkind = \"analog\"\nsubdevice = 0\nchannel = 0\nrad_per_volt = 1.0\n");
        assert!(e.contains("already rig.sensors.yaw"), "{e}");
        let e = err("[rig.sensors.yaw]\nkind = \"analog\"\nsubdevice = 0\nchannel = 0\n");
        assert!(e.contains("rad_per_volt"), "{e}");
    }

    #[test]
    fn comedi_needs_the_clock() {
        let mut r = RigSection {
            backend: Backend::Comedi,
            ..Default::default()
        };
        assert!(r.validate(Mode::Realtime).is_ok());
        let e = r.validate(Mode::Lockstep).unwrap_err();
        assert_eq!(e.key, "backend");
        r.backend = Backend::Sim;
        assert!(r.validate(Mode::Lockstep).is_ok());
    }
}
