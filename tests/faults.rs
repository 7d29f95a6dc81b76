//! Fault injection against a running stack (Setup -> Fault -> Expected recovery -> Invariant):
//!
//! - Setup: `stabilize-loe` in realtime for 16 s.
//! - Faults: SIGKILL of the controller (~2 s and ~4 s), of the observer (~6 s), SIGSTOP of the
//!   controller for 200 ms (~8 s), SIGKILL of the logger (~10 s), then 150 NaN and 100
//!   out-of-range commands from a rogue publisher (~11 s).
//! - Expected: the plant reaches its safe state within 3 ticks of each outage; the supervisor
//!   restarts each killed service; the logger continues in a new segment; the loop tracks
//!   again (pitch back near level by the end).
//! - Invariants: no invalid command applied; every rogue command rejected and counted; the
//!   logger accounts for every tick (written or missed); nothing left in shared memory.

use std::process::{Command, Stdio};
use std::time::Duration;
use trms_system_tests::{bin, restarts, run_prefix, shm_entries, RunSummary, Scratch, ServiceId};

#[test]
fn controller_deaths_and_rogue_commands() {
    let dir = Scratch::new("faults");
    let run = dir.path("run");
    let r = run.to_str().unwrap().to_string();
    let stack = Command::new(bin("trms"))
        .args([
            "run",
            "--scenario",
            "stabilize-loe",
            "--mode",
            "realtime",
            "--duration",
            "16",
            "--out",
            &r,
            "--json",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let inject = |args: &[&str]| {
        let o = Command::new(bin("trms"))
            .arg("inject")
            .args(args)
            .args(["--run", &r])
            .output()
            .unwrap();
        assert!(
            o.status.success(),
            "inject {args:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    };
    std::thread::sleep(Duration::from_millis(2000));
    inject(&["kill", "controller"]);
    std::thread::sleep(Duration::from_millis(2000));
    inject(&["kill", "controller"]);
    std::thread::sleep(Duration::from_millis(2000));
    inject(&["kill", "observer"]);
    std::thread::sleep(Duration::from_millis(2000));
    inject(&["stop", "controller", "--for", "200"]);
    std::thread::sleep(Duration::from_millis(2000));
    inject(&["kill", "logger"]);
    std::thread::sleep(Duration::from_millis(1000));
    inject(&["rogue-command", "nan", "--count", "150"]);
    inject(&["rogue-command", "out-of-range", "--count", "100"]);
    let out = stack.wait_with_output().unwrap();
    assert!(out.status.success(), "the run failed");
    let s: RunSummary = serde_json::from_slice(&out.stdout).expect("the run's summary");
    let f = &s.faults;
    assert_eq!(restarts(&s, ServiceId::Controller), 2, "{f:?}");
    assert_eq!(restarts(&s, ServiceId::Observer), 1, "{f:?}");
    assert_eq!(restarts(&s, ServiceId::Logger), 1, "{f:?}");
    assert_eq!(restarts(&s, ServiceId::Plant), 0, "{f:?}");
    assert!(f.safe_state_entries >= 4, "{f:?}");
    assert!(f.max_detection_ticks <= 3, "{f:?}");
    assert_eq!(f.invalid_commands_applied, 0, "{f:?}");
    // Nearly every rogue command meets its tick (a few may land while the plant already
    // moved on, and then count as stale).
    let rejected = f.invalid_commands_rejected + f.stale_commands_rejected;
    assert!(rejected >= 240, "{f:?}");
    // The logger continued in a second segment; across segments every written tick is unique.
    let cycles = s.cycles;
    let l = &s.logger;
    assert_eq!(l.segments, 2, "{l:?}");
    let mut seqs = Vec::new();
    for name in ["trajectory.csv", "trajectory.1.csv"] {
        let text = std::fs::read_to_string(run.join(name)).unwrap();
        // A row cut short by the kill lacks its newline (and maybe fields): skip it, as
        // `trms run` does.
        let text = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
        seqs.extend(
            text.lines()
                .skip(1)
                .filter(|line| line.split(',').count() == 24)
                .map(|line| line.split(',').nth(1).unwrap().parse::<u64>().unwrap()),
        );
    }
    let n = seqs.len();
    seqs.sort_unstable();
    seqs.dedup();
    assert_eq!(seqs.len(), n, "a tick was written twice");
    assert_eq!(n as u64, l.received, "{l:?}");
    assert!(seqs.iter().all(|k| *k < cycles));
    // Every tick is written in some segment or counted missed.
    assert_eq!(n as u64 + l.missed, cycles, "{l:?}");
    // Tracking resumed after the last restart: level again at the end of the run.
    let csv = std::fs::read_to_string(run.join("trajectory.1.csv")).unwrap();
    let mut rd = csv::Reader::from_reader(csv.as_bytes());
    let hdr = rd.headers().unwrap().clone();
    let col = hdr.iter().position(|h| h == "a_v_true").unwrap();
    let tail: Vec<f64> = rd
        .records()
        .filter_map(|r| r.ok()?.get(col)?.parse::<f64>().ok())
        .collect();
    let last = &tail[tail.len().saturating_sub(1000)..];
    let mean = last.iter().map(|x| x.abs()).sum::<f64>() / last.len() as f64;
    // Level again, not hanging at the rest pitch (-0.93): under the whole suite's load the
    // last second has measured up to 0.107 rad mean, in isolation ~0.03 (the slow pitch loop
    // is still settling from the 200 ms stop). `faults.md` has the recovery per episode.
    assert!(
        mean < 0.15,
        "mean |pitch| over the last second {mean}; plant: {:?}",
        s.plant
    );
    assert_eq!(shm_entries(&run_prefix(&run)), Vec::<String>::new());
}
