//! The comedi backend as a lab meets it: the plant binary and `trms rig` load comedilib with
//! `dlopen` and open a board. There is no DAQ board (nor the comedi kernel module) on the
//! machines these tests run on, so they use:
//!
//! - a stand-in comedilib (`tests/fake-comedi`, built as `libfake_comedi.so`) over the plant's
//!   scripted PCI-1711-like board, whose "device" is a file saying which calls fail: the
//!   loop's safe state on a failing read or write, the rotors at zero on every way out;
//! - Debian's real comedilib (`libcomedi0`, installed by `deploy/test-deps.sh comedi` where
//!   it can be): no device, so `comedi_open` fails, with its own words; skipped, and saying
//!   so, where the package cannot be installed;
//! - no library at all, and maps that do not fit the board.
//!
//! Each failure of the plant is one line on stderr and exit code 2, before any port opens.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::Duration;
use trms_core::gate::SafeCause;
use trms_system_tests::{bin, finish_run, serial, shm_entries, start_run, trms, Scratch};

/// The stand-in comedilib, built next to this test's executable (a dev-dependency).
fn fake_lib() -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    let p = exe.parent().unwrap().join("libfake_comedi.so");
    assert!(
        p.exists(),
        "{} is not built (cargo test builds it)",
        p.display()
    );
    p
}

/// The code of a zero duty with the default map (0-10 V, 5 V = 0, 12 bits).
const ZERO: u32 = 2048;

/// A stack file using the comedi backend with `library` and `device`, plus `extra` TOML.
fn comedi_config(dir: &Scratch, library: &Path, device: &Path, extra: &str) -> PathBuf {
    let pid = std::process::id();
    let p = dir.path("stack.toml");
    std::fs::write(
        &p,
        format!(
            "[stack]\ninstance = \"rig{pid}\"\niceoryx_prefix = \"trmsrig{pid}_\"\nlog_dir = \"{}\"\nwait_for_peers_ms = 0\n\n[rig]\nbackend = \"comedi\"\nlibrary = \"{}\"\ndevice = \"{}\"\n{extra}",
            dir.path("run").display(),
            library.display(),
            device.display()
        ),
    )
    .unwrap();
    p
}

/// A board script (see `trms_plant::rig::fake::Script`) with a write log.
fn board(dir: &Scratch, script: &str) -> (PathBuf, PathBuf) {
    let log = dir.path("writes.log");
    let p = dir.path("board.toml");
    std::fs::write(&p, format!("write_log = \"{}\"\n{script}", log.display())).unwrap();
    (p, log)
}

/// Runs the plant alone with `config`.
fn plant(config: &Path) -> Output {
    Command::new(bin("trms-plant"))
        .args([
            "--config",
            config.to_str().unwrap(),
            "--scenario",
            "stabilize",
        ])
        .args(["--duration", "0.1"])
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

/// Exit code 2 and exactly one line on stderr that contains `says`; nothing left in shared
/// memory (the plant never got to its ports).
fn refused(o: &Output, says: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert_eq!(err.lines().count(), 1, "one line: {err}");
    assert!(err.contains(says), "{err}");
    assert!(shm_entries(&format!("trmsrig{}_", std::process::id())).is_empty());
}

/// The writes of the board's log, as (subdevice, channel, code).
fn writes(log: &Path) -> Vec<(u32, u32, u32)> {
    std::fs::read_to_string(log)
        .unwrap_or_default()
        .lines()
        .map(|l| {
            let v: Vec<u32> = l.split(' ').map(|x| x.parse().unwrap()).collect();
            (v[0], v[1], v[2])
        })
        .collect()
}

fn last_write(w: &[(u32, u32, u32)], s: u32, c: u32) -> Option<u32> {
    w.iter()
        .rev()
        .find(|(a, b, _)| (*a, *b) == (s, c))
        .map(|x| x.2)
}

#[test]
fn the_plant_without_comedilib_says_so_in_one_line_and_exits_2() {
    let _one = serial();
    let dir = Scratch::new("rig-nolib");
    let cfg = comedi_config(
        &dir,
        Path::new("/nonexistent/libcomedi.so.0"),
        Path::new("/dev/comedi0"),
        "",
    );
    refused(
        &plant(&cfg),
        "cannot load comedilib `/nonexistent/libcomedi.so.0`",
    );
    // A library that is not comedilib.
    let cfg = comedi_config(&dir, Path::new("libc.so.6"), Path::new("/dev/comedi0"), "");
    refused(
        &plant(&cfg),
        "`libc.so.6` is not a usable comedilib: no `comedi_open`",
    );
}

#[test]
fn the_plant_without_a_board_says_so_in_one_line_and_exits_2() {
    let _one = serial();
    let dir = Scratch::new("rig-nodev");
    let cfg = comedi_config(&dir, &fake_lib(), Path::new("/dev/comedi-absent"), "");
    refused(
        &plant(&cfg),
        "cannot open the comedi device /dev/comedi-absent: No such file or directory",
    );
}

#[test]
fn a_bad_channel_map_is_refused_with_its_key_before_anything_starts() {
    let _one = serial();
    let dir = Scratch::new("rig-badmap");
    let (dev, log) = board(&dir, "");
    // Static: the file alone is wrong.
    let cfg = comedi_config(
        &dir,
        &fake_lib(),
        &dev,
        "[rig.sensors.yaw]\nkind = \"analog\"\nsubdevice = 0\nchannel = 0\nrad_per_volt = 0.0\n",
    );
    refused(
        &plant(&cfg),
        "rig.sensors.yaw.rad_per_volt: must be finite and non-zero",
    );
    // Against the board: it has no subdevice 7, and subdevice 0 is not an output.
    let cfg = comedi_config(
        &dir,
        &fake_lib(),
        &dev,
        "[rig.sensors.pitch]\nkind = \"counter\"\nsubdevice = 7\nchannel = 0\ncounts_per_rev = 4096\n",
    );
    refused(
        &plant(&cfg),
        "rig.sensors.pitch.subdevice: subdevice 7, but the board has 5",
    );
    let cfg = comedi_config(
        &dir,
        &fake_lib(),
        &dev,
        "[rig.drives.main]\nsubdevice = 0\nchannel = 4\nvolts_at_zero = 0.0\nvolts_per_duty = 1.0\n",
    );
    refused(
        &plant(&cfg),
        "rig.drives.main.subdevice: subdevice 0 is an analog input, not an analog output",
    );
    assert!(writes(&log).is_empty(), "a refused map writes nothing");
    // And `trms run` does not restart a plant that refused its configuration.
    let o = Command::new(bin("trms"))
        .args([
            "run",
            "--scenario",
            "stabilize",
            "--duration",
            "1",
            "--config",
        ])
        .arg(&cfg)
        .arg("--out")
        .arg(dir.path("run"))
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("plant refused its configuration"), "{err}");
    assert_eq!(err.matches("rig.drives.main.subdevice").count(), 1, "{err}");
}

#[test]
fn failing_reads_and_writes_put_the_running_plant_in_its_safe_state_and_the_rotors_end_at_zero() {
    let _one = serial();
    let dir = Scratch::new("rig-io");
    // Yaw (AI 0) reads of ticks 1000..1300 fail; main-rotor (AO 0) writes of ticks
    // 2000..2100 (its write 0 is the zero when the board opens, tick k writes k + 1).
    let (dev, log) = board(
        &dir,
        "ai = [2100, 1500]\n\
         [[read_failures]]\nsubdevice = 0\nchannel = 0\nfrom = 1000\nuntil = 1300\n\
         [[write_failures]]\nsubdevice = 1\nchannel = 0\nfrom = 2001\nuntil = 2101\n",
    );
    let cfg = comedi_config(&dir, &fake_lib(), &dev, "");
    let s = finish_run(start_run(&dir.path("run"), "stabilize", "3", Some(&cfg)));
    let f = &s.faults;
    assert_eq!(f.io_read_failures, 300, "{f:?}");
    assert_eq!(f.io_write_failures, 100, "{f:?}");
    assert_eq!(f.invalid_commands_applied, 0);
    let eps = &f.per_episode;
    // The safe state from the first failing tick until the I/O works again. On a loaded
    // 2-core machine the plant may already be in it for late commands (3 in a row) when the
    // I/O fails: then that episode holds instead, entered at most 3 ticks before.
    let safe_over = |cause: SafeCause, from: u64, until: u64| {
        let e = eps
            .iter()
            .find(|e| e.entry_tick <= from && e.exit_tick.is_none_or(|x| x > from))
            .unwrap_or_else(|| panic!("not safe at tick {from}: {eps:?}"));
        assert!(
            (e.cause == cause && e.entry_tick == from)
                || (e.cause == SafeCause::Commands && e.entry_tick + 3 >= from),
            "{e:?}"
        );
        assert!(
            e.exit_tick.is_none_or(|x| x > until),
            "left too early: {e:?}"
        );
    };
    safe_over(SafeCause::SensorRead, 1000, 1300);
    safe_over(SafeCause::ActuatorWrite, 2000, 2100);
    let w = writes(&log);
    let main: Vec<u32> = w
        .iter()
        .filter(|x| (x.0, x.1) == (1, 0))
        .map(|x| x.2)
        .collect();
    // Opened at zero; the 3001 ticks, less the 100 failed; the loop's finish and the rig's
    // drop at zero.
    assert_eq!(main.len(), 1 + 3001 - 100 + 2, "one write per tick");
    assert_eq!(main[main.len() - 2..], [ZERO, ZERO]);
    assert_eq!(main[0], ZERO);
    assert!(
        main.iter().any(|c| *c != ZERO),
        "the controller drove the rotor"
    );
    assert_eq!(last_write(&w, 1, 0), Some(ZERO));
    assert_eq!(last_write(&w, 1, 1), Some(ZERO));
}

#[test]
fn sigterm_to_the_plant_sets_the_rotors_to_zero() {
    let _one = serial();
    let dir = Scratch::new("rig-term");
    let (dev, log) = board(&dir, "ai = [2100, 1500]\n");
    let cfg = comedi_config(&dir, &fake_lib(), &dev, "");
    let run = dir.path("run");
    let g = start_run(&run, "stabilize", "30", Some(&cfg));
    // Until the rotors run (the controller's commands reach the board).
    let t0 = std::time::Instant::now();
    while !writes(&log).iter().any(|x| x.2 != ZERO) {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "the rotors never ran"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let pids: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("pids.json")).unwrap()).unwrap();
    let pid = pids["plant"].as_u64().unwrap() as i32;
    nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(pid),
        nix::sys::signal::Signal::SIGTERM,
    )
    .unwrap();
    let s = finish_run(g);
    assert!(s.cycles < 30_000, "stopped early: {s:?}");
    let w = writes(&log);
    assert_eq!(last_write(&w, 1, 0), Some(ZERO), "main rotor");
    assert_eq!(last_write(&w, 1, 1), Some(ZERO), "tail rotor");
}

#[test]
fn trms_rig_check_and_zero_against_the_stand_in_board() {
    let _one = serial();
    let dir = Scratch::new("rig-cli");
    let (dev, log) = board(&dir, "ai = [2100, 1500]\n");
    let cfg = comedi_config(&dir, &fake_lib(), &dev, "");
    let o = trms(&["rig", "check", "--config", cfg.to_str().unwrap()]);
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let k = std::f64::consts::PI / 10.0;
    let v = |c: f64| -10.0 + c / 4095.0 * 20.0;
    let yaw = out.lines().find(|l| l.starts_with("sensors.yaw")).unwrap();
    assert!(yaw.contains("raw   2100"), "{yaw}");
    assert!(yaw.contains(&format!("{:.6} rad", k * v(2100.0))), "{yaw}");
    assert!(
        out.contains("drives.tail") && out.contains("code 2048: written"),
        "{out}"
    );
    assert!(
        writes(&log).iter().all(|x| x.2 == ZERO),
        "check writes zero only"
    );
    // Zero: the offsets that make the rest read yaw 0 and pitch -0.5, written into the file.
    let o = trms(&[
        "rig",
        "zero",
        "--config",
        cfg.to_str().unwrap(),
        "--samples",
        "20",
        "--interval-ms",
        "1",
        "--rest-pitch",
        "-0.5",
        "--write",
        cfg.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let back = trms_contract::stack::StackConfig::load(&cfg).unwrap();
    let off = |a: &trms_contract::rig::AngleSensor| a.offset_rad();
    assert!((off(&back.rig.sensors.yaw) + k * v(2100.0)).abs() < 1e-12);
    assert!((off(&back.rig.sensors.pitch) - (-0.5 - k * v(1500.0))).abs() < 1e-12);
    // With those offsets, check reads the rest angles.
    let o = trms(&["rig", "check", "--config", cfg.to_str().unwrap()]);
    let out = String::from_utf8_lossy(&o.stdout);
    let pitch = out
        .lines()
        .find(|l| l.starts_with("sensors.pitch"))
        .unwrap();
    assert!(pitch.contains("-0.500000 rad"), "{pitch}");
    // A failing read: listed, then one error line and a failure exit.
    let (dev, _) = board(
        &dir,
        "[[read_failures]]\nsubdevice = 0\nchannel = 1\nfrom = 0\nuntil = 9\n",
    );
    let cfg = comedi_config(&dir, &fake_lib(), &dev, "");
    let o = trms(&["rig", "check", "--config", cfg.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&o.stdout)
        .contains("read failed: comedi_data_read: Input/output error"));
    assert_eq!(err.trim(), "trms: error: 1 of 2 inputs could not be read");
}

/// Debian's comedilib, installed by `deploy/test-deps.sh comedi` (root, apt); None (and a
/// line saying why) where it cannot be.
fn real_comedilib() -> Option<()> {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let o = Command::new(repo.join("deploy/test-deps.sh"))
        .arg("comedi")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    if o.status.success() {
        Some(())
    } else {
        eprintln!(
            "skipped: Debian's libcomedi0 is not installed and could not be: {}",
            String::from_utf8_lossy(&o.stderr).trim()
        );
        None
    }
}

#[test]
fn the_real_comedilib_without_a_board_fails_comedi_open_in_its_own_words() {
    let _one = serial();
    if real_comedilib().is_none() {
        return;
    }
    let dir = Scratch::new("rig-real");
    // No comedi device exists here (the kernel module cannot be loaded on these machines).
    let absent = Path::new("/dev/comedi-trms-test-absent");
    let cfg = comedi_config(&dir, Path::new("libcomedi.so.0"), absent, "");
    refused(
        &plant(&cfg),
        "cannot open the comedi device /dev/comedi-trms-test-absent: No such file or directory",
    );
    let o = trms(&["rig", "check", "--config", cfg.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.lines().last().unwrap().starts_with(
            "trms: error: cannot open the comedi device /dev/comedi-trms-test-absent: No such file or directory"
        ),
        "{err}"
    );
    // A file that is not a comedi device: the library's own refusal.
    let not_a_board = dir.path("not-a-board");
    std::fs::write(&not_a_board, "").unwrap();
    let cfg = comedi_config(&dir, Path::new("libcomedi.so.0"), &not_a_board, "");
    let o = plant(&cfg);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("cannot open the comedi device"), "{err}");
}

#[test]
fn the_printed_stack_configuration_has_the_rig_section() {
    let _one = serial();
    let o = trms(&["config", "--stack"]);
    let text = String::from_utf8_lossy(&o.stdout);
    for l in [
        "[rig]",
        "backend = \"sim\"",
        "[rig.sensors.yaw]",
        "[rig.drives.main]",
        "volts_per_duty = 5.0",
    ] {
        assert!(text.lines().any(|x| x == l), "{l} missing:\n{text}");
    }
}
