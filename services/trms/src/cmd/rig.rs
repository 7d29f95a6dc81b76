//! `trms rig`: day-one calibration of a DAQ board wired to a TRMS, with the `[rig]` channel
//! map of a stack file (docs/rig.md). Both subcommands open the board as the plant does
//! (comedilib loaded at run time, the map checked against the board, both rotors set to a
//! zero duty) whatever `rig.backend` says, so a map can be checked before the plant uses it.
//!
//! - `check` reads every mapped input once and prints its raw code and scaled value, then
//!   writes the zero duty to both drives again and says so.
//! - `zero` reads the angles of the beam at rest many times, refuses if they move, and prints
//!   (or writes into a stack file, keeping its comments) the `offset_rad` that make them read
//!   the rest angles: yaw 0 and the model's rest pitch unless told otherwise.

use anyhow::{bail, Context};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;
use trms_contract::rig::{Backend, InputKind, RigSection};
use trms_contract::stack::StackConfig;
use trms_core::Axes;
use trms_plant::rig::comedi::{InputId, Reading};
use trms_plant::rig::daq::Daq;
use trms_plant::rig::{ComediRig, LibComedi};

#[derive(clap::Args)]
pub struct RigArgs {
    #[command(subcommand)]
    cmd: RigCmd,
}

#[derive(clap::Subcommand)]
enum RigCmd {
    /// Read every mapped input once (raw and scaled) and set both rotors to a zero duty.
    Check(CheckArgs),
    /// Record the angle offsets of the beam at rest (prints the `[rig]` offsets to use).
    Zero(ZeroArgs),
}

#[derive(clap::Args)]
struct CheckArgs {
    /// The stack file with the `[rig]` map (default: the built-in map).
    #[arg(long)]
    config: Option<PathBuf>,
}

#[derive(clap::Args)]
struct ZeroArgs {
    /// The stack file with the `[rig]` map (default: the built-in map).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Write the offsets into this stack file (created from --config if missing; the rest of
    /// the file, comments included, is kept).
    #[arg(long, value_name = "FILE")]
    write: Option<PathBuf>,
    /// Reads of each angle.
    #[arg(long, default_value_t = 200, value_parser = clap::value_parser!(u32).range(1..=100_000))]
    samples: u32,
    /// Time between reads, ms.
    #[arg(long, default_value_t = 5)]
    interval_ms: u64,
    /// The yaw angle of the beam at rest, rad.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    rest_yaw: f64,
    /// The pitch angle of the beam at rest, rad (default: the configured model's rest pitch).
    #[arg(long, allow_negative_numbers = true)]
    rest_pitch: Option<f64>,
    /// Refuse if an angle moves more than this over the reads (peak to peak), rad.
    #[arg(long, default_value_t = 0.01)]
    max_spread_rad: f64,
}

pub fn run(a: RigArgs) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    match a.cmd {
        RigCmd::Check(c) => {
            let (cfg, _) = load(c.config.as_deref())?;
            let mut rig = open(&cfg, cfg.core.loop_.dt())?;
            check(&mut rig, &cfg.rig, &mut out)
        }
        RigCmd::Zero(z) => {
            let (cfg, text) = load(z.config.as_deref())?;
            let rest_pitch = match z.rest_pitch {
                Some(p) => p,
                None => cfg.core.model()?.rest_pitch(),
            };
            let interval = Duration::from_millis(z.interval_ms);
            let mut rig = open(&cfg, interval.as_secs_f64().max(1e-3))?;
            let stats = measure(&mut rig, z.samples, interval)?;
            let rest = Axes::new(z.rest_yaw, rest_pitch);
            let new = report_zero(&cfg.rig, stats, rest, z.max_spread_rad, &mut out)?;
            if let Some(f) = &z.write {
                write_offsets(f, &text, &cfg.rig, new)?;
                writeln!(out, "wrote the offsets into {}", f.display())?;
            }
            Ok(())
        }
    }
}

/// The stack file (or the defaults) and its text.
fn load(path: Option<&Path>) -> anyhow::Result<(StackConfig, String)> {
    match path {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read config {}", p.display()))?;
            let cfg = StackConfig::from_toml_str(&text)
                .with_context(|| format!("bad config {}", p.display()))?;
            Ok((cfg, text))
        }
        None => {
            let cfg = StackConfig::default();
            let text = cfg.to_toml_string();
            Ok((cfg, text))
        }
    }
}

fn open(cfg: &StackConfig, dt: f64) -> anyhow::Result<ComediRig<LibComedi>> {
    let r = &cfg.rig;
    if r.backend == Backend::Sim {
        eprintln!("note: rig.backend is \"sim\": the plant does not use this board until it is \"comedi\"");
    }
    let daq = LibComedi::open(&r.library, &r.device)?;
    Ok(ComediRig::open(daq, r, dt)?)
}

/// Where an input is and what it is, for the listing.
fn describe_input<D: Daq>(rig: &ComediRig<D>, id: InputId) -> Option<String> {
    let i = rig.input(id)?;
    let kind = match i.kind {
        InputKind::Analog { .. } => format!(
            "analog in   subdevice {} channel {} range {} {}",
            i.at.subdevice, i.at.channel, i.at.range, i.codes.range
        ),
        InputKind::Counter { .. } => format!(
            "counter     subdevice {} channel {} (0..={})",
            i.at.subdevice, i.at.channel, i.codes.maxdata
        ),
    };
    Some(kind)
}

fn describe_reading(id: InputId, r: &Reading) -> String {
    let mut s = format!("raw {:>6}", r.raw);
    if let Some(v) = r.scaled.volts {
        s += &format!("  {v:>9.4} V");
    }
    if let Some(n) = r.scaled.counts {
        s += &format!("  count {n:>7}");
    }
    match (r.scaled.value, r.scaled.counts) {
        (Some(v), _) => s += &format!("  -> {v:>10.6} {}", id.unit()),
        (None, Some(_)) => s += "  (a speed: known from the second read on)",
        (None, None) => s += "  clipped at the end of the range: no value",
    }
    s
}

/// `trms rig check` on an opened board.
pub fn check<D: Daq>(
    rig: &mut ComediRig<D>,
    map: &RigSection,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    writeln!(
        out,
        "board {} via {} (rig.backend = {})",
        map.device,
        map.library,
        map.backend.name()
    )?;
    let (mut failed, mut n) = (0, 0);
    for id in InputId::ALL {
        let Some(where_) = describe_input(rig, id) else {
            continue;
        };
        n += 1;
        let what = match rig.read_input(id).expect("mapped") {
            Ok(r) => describe_reading(id, &r),
            Err(e) => {
                failed += 1;
                format!("read failed: {}: {}", e.call, rig.describe(e))
            }
        };
        writeln!(out, "{:<20} {where_:<50} {what}", id.key())?;
    }
    let zero = rig.zero_each();
    for (o, z) in rig.outputs().iter().zip(zero) {
        let v = o.drive.volts(0.0);
        let state = match z {
            Err(e) => format!("NOT written: {}: {}", e.call, rig.describe(e)),
            Ok(()) => "written".to_string(),
        };
        writeln!(
            out,
            "{:<20} analog out  subdevice {} channel {} range {} {}  duty 0 = {v} V = code {}: {state}",
            o.key,
            o.at.subdevice,
            o.at.channel,
            o.at.range,
            o.codes.range,
            o.code(0.0)
        )?;
    }
    for (o, z) in rig.outputs().iter().zip(zero) {
        if let Err(e) = z {
            bail!(
                "rig.{}: the zero duty could not be written ({}: {}): switch the drives off by hand",
                o.key,
                e.call,
                rig.describe(e)
            );
        }
    }
    if failed > 0 {
        bail!("{failed} of {n} inputs could not be read");
    }
    Ok(())
}

/// The angles over the reads: mean and peak-to-peak, rad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Spread {
    pub mean: f64,
    pub spread: f64,
}

/// Reads yaw and pitch `samples` times, `interval` apart.
pub fn measure<D: Daq>(
    rig: &mut ComediRig<D>,
    samples: u32,
    interval: Duration,
) -> anyhow::Result<Axes<Spread>> {
    let mut one = |id: InputId| -> anyhow::Result<f64> {
        match rig.read_input(id).expect("angles are always mapped") {
            Ok(r) => r.scaled.value.with_context(|| {
                format!(
                    "rig.{}: code {} is clipped at the end of the range",
                    id.key(),
                    r.raw
                )
            }),
            Err(e) => bail!("rig.{}: {}: {}", id.key(), e.call, rig.describe(e)),
        }
    };
    let (mut sum, mut lo, mut hi) = (
        Axes::splat(0.0),
        Axes::splat(f64::INFINITY),
        Axes::splat(f64::NEG_INFINITY),
    );
    for i in 0..samples {
        if i > 0 {
            std::thread::sleep(interval);
        }
        let a = Axes::new(one(InputId::Yaw)?, one(InputId::Pitch)?);
        sum = sum + a;
        lo = lo.zip(a, f64::min);
        hi = hi.zip(a, f64::max);
    }
    let n = f64::from(samples);
    Ok(Axes::new(
        Spread {
            mean: sum.h / n,
            spread: hi.h - lo.h,
        },
        Spread {
            mean: sum.v / n,
            spread: hi.v - lo.v,
        },
    ))
}

/// The offsets that make the mean readings `rest`: the reading with its offset taken away,
/// subtracted from the rest angle.
pub fn offsets(map: &RigSection, at_rest: Axes<Spread>, rest: Axes<f64>) -> Axes<f64> {
    let old = Axes::new(map.sensors.yaw.offset_rad(), map.sensors.pitch.offset_rad());
    Axes::new(
        rest.h - (at_rest.h.mean - old.h),
        rest.v - (at_rest.v.mean - old.v),
    )
}

fn report_zero(
    map: &RigSection,
    at_rest: Axes<Spread>,
    rest: Axes<f64>,
    max_spread: f64,
    out: &mut impl Write,
) -> anyhow::Result<Axes<f64>> {
    for (key, s) in [("sensors.yaw", at_rest.h), ("sensors.pitch", at_rest.v)] {
        if s.spread > max_spread {
            bail!(
                "rig.{key}: the beam is moving ({:.4} rad peak to peak over the reads, more than --max-spread-rad {max_spread}): let it come to rest",
                s.spread
            );
        }
    }
    let new = offsets(map, at_rest, rest);
    let old = Axes::new(map.sensors.yaw.offset_rad(), map.sensors.pitch.offset_rad());
    for (key, s, r, o, n) in [
        ("sensors.yaw", at_rest.h, rest.h, old.h, new.h),
        ("sensors.pitch", at_rest.v, rest.v, old.v, new.v),
    ] {
        writeln!(
            out,
            "{key}: reads {:.6} rad at rest (peak to peak {:.6}) with offset_rad {o}; rest is {r:.6} rad -> offset_rad = {n}",
            s.mean, s.spread
        )?;
    }
    writeln!(
        out,
        "\n[rig.sensors.yaw]\noffset_rad = {}\n\n[rig.sensors.pitch]\noffset_rad = {}",
        new.h, new.v
    )?;
    Ok(new)
}

/// The table at `path` in `t`, made (as a header-less table) where missing.
fn table_at<'a>(
    t: &'a mut dyn toml_edit::TableLike,
    path: &[&str],
) -> anyhow::Result<&'a mut dyn toml_edit::TableLike> {
    let Some((first, rest)) = path.split_first() else {
        return Ok(t);
    };
    let item = t.entry(first).or_insert_with(|| {
        let mut n = toml_edit::Table::new();
        n.set_implicit(true);
        toml_edit::Item::Table(n)
    });
    let next = item
        .as_table_like_mut()
        .with_context(|| format!("`{first}` is not a table"))?;
    table_at(next, rest)
}

/// Sets the two `offset_rad` in the stack file `path` (or, if it does not exist yet, in a
/// copy of `base`), keeping everything else; the result must load before it replaces the file.
pub fn write_offsets(
    path: &Path,
    base: &str,
    map: &RigSection,
    new: Axes<f64>,
) -> anyhow::Result<()> {
    let text = if path.exists() {
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?
    } else {
        base.to_string()
    };
    let mut doc: toml_edit::DocumentMut = text
        .parse()
        .with_context(|| format!("{} is not TOML", path.display()))?;
    let sensors = [
        ("yaw", map.sensors.yaw.with_offset_rad(new.h)),
        ("pitch", map.sensors.pitch.with_offset_rad(new.v)),
    ];
    for (name, sensor) in sensors {
        let t = table_at(doc.as_table_mut(), &["rig", "sensors"])?;
        match t.get_mut(name).and_then(|i| i.as_table_like_mut()) {
            Some(s) => {
                s.insert("offset_rad", toml_edit::value(sensor.offset_rad()));
            }
            None => {
                // Not in the file (it used the default map): the whole sensor, as loaded.
                let whole: toml_edit::DocumentMut = toml::to_string(&sensor)?.parse()?;
                t.insert(name, toml_edit::Item::Table(whole.as_table().clone()));
            }
        }
    }
    let out = doc.to_string();
    let back = StackConfig::from_toml_str(&out).context("the updated file does not load")?;
    anyhow::ensure!(
        back.rig.sensors.yaw.offset_rad() == new.h && back.rig.sensors.pitch.offset_rad() == new.v,
        "the updated file does not hold the new offsets"
    );
    let tmp = path.with_extension("toml.tmp");
    std::fs::write(&tmp, out).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot replace {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use trms_plant::rig::fake::{FakeDaq, Script, Window};

    fn board(script: Script) -> ComediRig<FakeDaq> {
        ComediRig::open(FakeDaq::new(script), &RigSection::default(), 1e-3).unwrap()
    }

    #[test]
    fn check_lists_every_input_raw_and_scaled_and_zeroes_the_drives() {
        let mut rig = board(Script {
            ai: vec![3071, 4095],
            ..Default::default()
        });
        let seen = rig.daq().seen();
        let mut out = Vec::new();
        check(&mut rig, &RigSection::default(), &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        let v = -10.0 + 3071.0 / 4095.0 * 20.0;
        let yaw = text.lines().find(|l| l.starts_with("sensors.yaw")).unwrap();
        assert!(
            yaw.contains("raw   3071") && yaw.contains(&format!("{v:.4} V")),
            "{yaw}"
        );
        assert!(yaw.contains(&format!("{:.6} rad", std::f64::consts::PI / 10.0 * v)));
        let pitch = text
            .lines()
            .find(|l| l.starts_with("sensors.pitch"))
            .unwrap();
        assert!(pitch.contains("clipped"), "{pitch}");
        assert!(
            text.contains("drives.main") && text.contains("code 2048: written"),
            "{text}"
        );
        // Open wrote the zero once, check once more.
        assert_eq!(seen.lock().unwrap().writes.len(), 4);
    }

    #[test]
    fn check_fails_after_listing_when_an_input_cannot_be_read() {
        let mut rig = board(Script {
            read_failures: vec![Window {
                subdevice: 0,
                channel: 1,
                from: 0,
                until: 1,
            }],
            ..Default::default()
        });
        let mut out = Vec::new();
        let e = check(&mut rig, &RigSection::default(), &mut out).unwrap_err();
        assert_eq!(e.to_string(), "1 of 2 inputs could not be read");
        let text = String::from_utf8(out).unwrap();
        assert!(
            text.contains("read failed: comedi_data_read: Input/output error"),
            "{text}"
        );
        assert!(
            text.contains("written"),
            "the drives are still zeroed: {text}"
        );
    }

    #[test]
    fn zero_finds_the_offsets_that_make_the_rest_read_as_rest() {
        let mut map = RigSection::default();
        map.sensors.pitch = map.sensors.pitch.with_offset_rad(0.25);
        let mut rig = ComediRig::open(
            FakeDaq::new(Script {
                ai: vec![2100, 1500],
                ..Default::default()
            }),
            &map,
            1e-3,
        )
        .unwrap();
        let s = measure(&mut rig, 10, Duration::ZERO).unwrap();
        let k = std::f64::consts::PI / 10.0;
        let volts = |c: f64| -10.0 + c / 4095.0 * 20.0;
        assert!((s.h.mean - k * volts(2100.0)).abs() < 1e-12);
        assert!((s.v.mean - (k * volts(1500.0) + 0.25)).abs() < 1e-12);
        assert_eq!(s.h.spread, 0.0);
        let new = offsets(&map, s, Axes::new(0.0, -0.6));
        assert!((new.h + k * volts(2100.0)).abs() < 1e-12);
        assert!((new.v - (-0.6 - k * volts(1500.0))).abs() < 1e-12);
        // A moving beam is refused.
        let moving = Axes::new(
            Spread {
                mean: 0.0,
                spread: 0.0,
            },
            Spread {
                mean: 0.0,
                spread: 0.05,
            },
        );
        let e = report_zero(&map, moving, Axes::splat(0.0), 0.01, &mut Vec::new()).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("rig.sensors.pitch: the beam is moving"),
            "{e}"
        );
    }

    #[test]
    fn written_offsets_keep_the_rest_of_the_file_and_load_back() {
        let dir = std::env::temp_dir().join(format!("trms-rig-zero-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("stack.toml");
        let text = "# the lab's file\n[stack]\nrt_priority = 80 # keep\n\n[rig.sensors.yaw]\nkind = \"analog\"\nsubdevice = 0\nchannel = 0\nrad_per_volt = 0.5 # from the manual\n";
        std::fs::write(&f, text).unwrap();
        let cfg = StackConfig::from_toml_str(text).unwrap();
        write_offsets(&f, "", &cfg.rig, Axes::new(-0.125, 0.375)).unwrap();
        let out = std::fs::read_to_string(&f).unwrap();
        assert!(out.contains("# the lab's file") && out.contains("rt_priority = 80 # keep"));
        assert!(
            out.contains("rad_per_volt = 0.5 # from the manual"),
            "{out}"
        );
        let back = StackConfig::from_toml_str(&out).unwrap();
        assert_eq!(back.stack.rt_priority, 80);
        assert_eq!(back.rig.sensors.yaw.offset_rad(), -0.125);
        // Pitch was not in the file: written whole, as it was loaded.
        assert_eq!(
            back.rig.sensors.pitch,
            cfg.rig.sensors.pitch.with_offset_rad(0.375)
        );
        // A new file starts from the base text.
        let g = dir.join("new.toml");
        let base = StackConfig::default().to_toml_string();
        write_offsets(&g, &base, &cfg.rig, Axes::new(1.0, 2.0)).unwrap();
        let back = StackConfig::load(&g).unwrap();
        assert_eq!(back.rig.sensors.pitch.offset_rad(), 2.0);
        let _ = std::fs::remove_dir_all(dir);
    }
}
