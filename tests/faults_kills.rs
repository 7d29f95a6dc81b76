//! Kill scenarios repeated ten times each (Setup -> Fault -> Expected recovery -> Invariant),
//! and a logger on a full disk. Each runs the real stack (`trms run`, realtime, 1 kHz) and
//! judges it from the run's summaries and logs:
//!
//! - SIGKILL of the plant, 10 times: the supervisor restarts it, it resumes the run from its
//!   checkpoint (same schedule, rotors off over the outage, safe state until fresh commands),
//!   the run reaches its last tick, nothing invalid is applied, no other process crashes,
//!   and every tick is either logged or counted as missing, the missing ones inside the outages.
//! - SIGKILL of the observer and of the logger, 10 times each: the plant is in its safe state
//!   within 3 ticks of every observer death; the logger continues in a new segment after each
//!   of its deaths and loses exactly the ticks of its outages, nothing while it is alive.
//! - A logger whose files sit on a full disk (`/dev/full`): the loop does not notice; the
//!   logger counts every row it could not write and exits cleanly.

use std::path::Path;
use std::time::Duration;
use trms_contract::summary::LoggerSummary;
use trms_core::gate::SafeCause;
use trms_system_tests::{
    finish_run as finish, inject, restarts, serial, service_summary, start_run, Scratch, ServiceId,
    STAGES,
};

/// The seqs of every trajectory segment (trajectory.csv, trajectory.1.csv, ...), per segment.
fn segments(run: &Path) -> Vec<Vec<u64>> {
    let mut out = Vec::new();
    for n in 0.. {
        let name = if n == 0 {
            "trajectory.csv".to_string()
        } else {
            format!("trajectory.{n}.csv")
        };
        let p = run.join(name);
        if !p.exists() {
            break;
        }
        // Only newline-terminated rows are whole (as `trms run` counts them).
        let text = std::fs::read(&p).unwrap();
        let text = &text[..text.iter().rposition(|b| *b == b'\n').map_or(0, |i| i + 1)];
        let mut r = csv::ReaderBuilder::new().flexible(true).from_reader(text);
        let h = r.headers().unwrap().clone();
        let col = h.iter().position(|h| h == "seq").expect("seq column");
        // A killed logger may leave its last row cut short: only that one may be.
        let mut seqs = Vec::new();
        let recs: Vec<csv::StringRecord> = r.records().map(|x| x.unwrap()).collect();
        for (i, x) in recs.iter().enumerate() {
            if x.len() != h.len() {
                assert_eq!(
                    i,
                    recs.len() - 1,
                    "{}: a torn row before the end",
                    p.display()
                );
                break;
            }
            seqs.push(x[col].parse::<u64>().unwrap());
        }
        out.push(seqs);
    }
    out
}

/// Irregular instants (ms between kills), so the kills land on arbitrary ticks.
const WAITS: [u64; 10] = [1500, 1130, 970, 1210, 1050, 890, 1170, 1010, 1290, 930];

#[test]
fn ten_plant_kills_resume_the_run() {
    let _one = serial();
    let dir = Scratch::new("kill-plant");
    let run = dir.path("run");
    let g = start_run(&run, "stabilize-loe", "16", None);
    for w in WAITS {
        std::thread::sleep(Duration::from_millis(w));
        inject(&run, &["kill", "plant"]);
    }
    let s = finish(g);
    let f = &s.faults;
    assert_eq!(restarts(&s, ServiceId::Plant), 10, "{f:?}");
    for svc in &STAGES[1..] {
        assert_eq!(restarts(&s, *svc), 0, "{svc} crashed: {f:?}");
    }
    assert_eq!(f.invalid_commands_applied, 0, "{f:?}");
    assert_eq!(f.plant_resumes.len(), 10, "{f:?}");
    let windows: Vec<(u64, u64)> = f
        .plant_resumes
        .iter()
        .map(|r| (r.from_tick, r.at_tick))
        .collect();
    for w in windows.windows(2) {
        assert!(w[0].1 <= w[1].0, "resumes out of order: {windows:?}");
    }
    for (a, b) in &windows {
        // Restart backoff (20 ms) plus start-up; a second would mean something hung.
        assert!(b > a && b - a < 1500, "outage {a}..{b}");
    }
    // The run went on to its last tick, and every tick is either logged or counted.
    let segs = segments(&run);
    assert_eq!(segs.len(), 1, "the logger never restarted");
    let seqs = &segs[0];
    assert_eq!(
        *seqs.last().unwrap(),
        16_000,
        "the run did not reach its end"
    );
    let logger: LoggerSummary = service_summary(&run);
    assert_eq!(logger.rows as usize, seqs.len());
    assert_eq!(logger.rows + logger.incomplete_ticks, 16_001, "{logger:?}");
    // The missing ticks are the outages (plus at most a couple at each restart's edge).
    let mut outside = 0;
    let mut prev = None;
    for &k in seqs {
        if let Some(p) = prev {
            for gap in p + 1..k {
                if !windows.iter().any(|(a, b)| gap + 25 >= *a && gap < *b) {
                    outside += 1;
                }
            }
        }
        prev = Some(k);
    }
    assert!(
        outside <= 30,
        "{outside} ticks missing outside the plant's outages"
    );
}

#[test]
fn ten_observer_and_ten_logger_kills() {
    let _one = serial();
    let dir = Scratch::new("kill-obs-log");
    let run = dir.path("run");
    let g = start_run(&run, "stabilize-loe", "25", None);
    for (i, w) in WAITS.iter().chain(WAITS.iter()).enumerate() {
        std::thread::sleep(Duration::from_millis(w * 11 / 10));
        inject(
            &run,
            &["kill", if i % 2 == 0 { "observer" } else { "logger" }],
        );
    }
    let s = finish(g);
    let f = &s.faults;
    assert_eq!(restarts(&s, ServiceId::Observer), 10, "{f:?}");
    assert_eq!(restarts(&s, ServiceId::Logger), 10, "{f:?}");
    assert_eq!(restarts(&s, ServiceId::Controller), 0, "{f:?}");
    assert_eq!(restarts(&s, ServiceId::Plant), 0, "{f:?}");
    assert!(f.safe_state_entries >= 10, "{f:?}");
    assert!(f.max_detection_ticks <= 3, "{f:?}");
    assert_eq!(f.invalid_commands_applied, 0, "{f:?}");
    // Eleven segments (one per logger life). Every tick of the run is in a segment, or
    // missing inside one only while the observer was dead (its safe-state episodes), or
    // between segments: the logger's outage, one gap per logger kill.
    let segs = segments(&run);
    assert_eq!(segs.len(), 11, "one segment per logger life");
    let episodes: Vec<(u64, u64)> = f
        .per_episode
        .iter()
        .map(|e| (e.last_valid_tick, e.exit_tick.unwrap_or(u64::MAX)))
        .collect();
    let mut unexplained = Vec::new();
    for seg in &segs {
        for w in seg.windows(2) {
            for k in w[0] + 1..w[1] {
                if !episodes.iter().any(|(a, b)| k >= *a && k <= b + 5) {
                    unexplained.push(k);
                }
            }
        }
    }
    assert!(
        unexplained.is_empty(),
        "ticks lost while the logger was alive: {unexplained:?}"
    );
    for w in segs.windows(2) {
        let (end, next) = (*w[0].last().unwrap(), w[1][0]);
        // A real gap (a killed logger cannot have missed nothing), no longer than backoff
        // (20 ms) plus start-up plus the dead logger's unflushed rows allow; a second would
        // mean something hung.
        assert!(next > end + 1 && next < end + 3000, "outage {end}..{next}");
    }
    assert_eq!(s.cycles, 25_001);
    assert_eq!(*segs.last().unwrap().last().unwrap(), 25_000);
}

#[test]
fn a_logger_on_a_full_disk_never_affects_the_loop() {
    let _one = serial();
    let dir = Scratch::new("full-disk");
    let run = dir.path("run");
    // A 200 kB disk budget for the logger's data files: past it every write fails with
    // StorageFull, as on a full disk (about one second into the run).
    let cfg = dir.path("quota.toml");
    std::fs::write(&cfg, "[stack]\nlog_quota_mb = 0.2\n").unwrap();
    let g = start_run(&run, "sine", "5", Some(&cfg));
    let s = finish(g);
    let f = &s.faults;
    for svc in STAGES {
        assert_eq!(restarts(&s, svc), 0, "{svc} died: {f:?}");
    }
    assert_eq!(s.cycles, 5001);
    assert_eq!(f.invalid_commands_applied, 0);
    // The plant never waits for the logger: a loop held up by the disk would miss most of the
    // ~4,000 ticks after the disk filled; this VM's own stalls cost some (measured 0-14 in
    // quiet minutes, 238 and 514 once each on clean-clone CI runs: a stall of half a second),
    // so the bound is a quarter of the ticks, a third of what a waiting loop would miss.
    let missing = s.plant.missing_commands;
    assert!(
        missing < 1250,
        "{missing} commands missing: the loop noticed the disk"
    );
    let l = &s.logger;
    let unwritten = l.rows_unwritten.expect("the logger's summary");
    assert!(l.received > 100 && unwritten > 3000, "{l:?}");
    // Every tick assembled is either written or counted as unwritten.
    let lj: LoggerSummary = service_summary(&run);
    assert_eq!(lj.rows + lj.incomplete_ticks, 5001, "{lj:?}");
    assert!(lj.binlog_unwritten > 0, "{lj:?}");
}

#[test]
fn failed_sensor_reads_and_actuator_writes_put_the_plant_in_its_safe_state_at_once() {
    let _one = serial();
    let dir = Scratch::new("io-faults");
    let run = dir.path("run");
    // The simulated rig's reads fail for 300 ms from 2 s, its writes for 100 ms from 3.5 s.
    let cfg = dir.path("io.toml");
    std::fs::write(
        &cfg,
        "[stack.io_faults]\nread_failures = [[2.0, 2.3]]\nwrite_failures = [[3.5, 3.6]]\n",
    )
    .unwrap();
    let g = start_run(&run, "stabilize-loe", "6", Some(&cfg));
    let s = finish(g);
    let f = &s.faults;
    assert_eq!(f.io_read_failures, 300, "{f:?}");
    assert_eq!(f.io_write_failures, 100, "{f:?}");
    assert_eq!(f.invalid_commands_applied, 0);
    for svc in STAGES {
        assert_eq!(restarts(&s, svc), 0, "{svc} died: {f:?}");
    }
    let find = |cause: SafeCause| {
        f.per_episode
            .iter()
            .find(|e| e.cause == cause)
            .unwrap_or_else(|| panic!("no {cause:?} episode: {:?}", f.per_episode))
    };
    // Entered in the very tick of the first failure; left only after the failures ended,
    // when fresh commands came again.
    let r = find(SafeCause::SensorRead);
    assert_eq!(r.entry_tick, 2000, "{r:?}");
    assert!(r.exit_tick.is_some_and(|x| x > 2300 && x < 2400), "{r:?}");
    let w = find(SafeCause::ActuatorWrite);
    assert_eq!(w.entry_tick, 3500, "{w:?}");
    assert!(w.exit_tick.is_some_and(|x| x > 3600 && x < 3700), "{w:?}");
    // No measurement exists for a failed read: the logger has none of those ticks.
    let seqs = &segments(&run)[0];
    assert!(
        !seqs.iter().any(|k| (2000..2300).contains(k)),
        "rows for unread ticks"
    );
    assert_eq!(s.cycles, 6001);
}
