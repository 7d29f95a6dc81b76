//! Fault injection against a running stack (Setup -> Fault -> Expected recovery -> Invariant):
//!
//! - Setup: `stabilize-loe` in realtime for 12 s.
//! - Faults: SIGKILL of the controller at ~3 s and ~6 s; 150 NaN and 100 out-of-range
//!   commands from a rogue publisher from ~8 s.
//! - Expected: the plant reaches its safe state within 3 ticks of each death; the supervisor
//!   restarts the controller; the loop tracks again (pitch back near level by the end).
//! - Invariants: no invalid command applied; every rogue command rejected and counted; the
//!   logger accounts for every tick (written or missed); nothing left in shared memory.

use std::process::{Command, Stdio};
use std::time::Duration;
use trms_system_tests::{bin, Scratch};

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
            "12",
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
    std::thread::sleep(Duration::from_millis(3000));
    inject(&["kill", "controller"]);
    std::thread::sleep(Duration::from_millis(3000));
    inject(&["kill", "controller"]);
    std::thread::sleep(Duration::from_millis(2000));
    inject(&["rogue-command", "nan", "--count", "150"]);
    inject(&["rogue-command", "out-of-range", "--count", "100"]);
    let out = stack.wait_with_output().unwrap();
    assert!(out.status.success(), "the run failed");
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let f = &s["faults"];
    assert_eq!(f["restarts"]["controller"], 2, "{f}");
    assert_eq!(
        f["restarts"]["observer"], 0,
        "a service that was not faulted crashed: {f}"
    );
    assert_eq!(f["restarts"]["logger"], 0, "{f}");
    assert!(f["safe_state_entries"].as_u64().unwrap() >= 2, "{f}");
    assert!(f["max_detection_ticks"].as_u64().unwrap() <= 3, "{f}");
    assert_eq!(f["invalid_commands_applied"], 0, "{f}");
    // Nearly every rogue command meets its tick (a few may land while the plant already
    // moved on, and then count as stale).
    let rejected = f["invalid_commands_rejected"].as_u64().unwrap()
        + f["stale_commands_rejected"].as_u64().unwrap();
    assert!(rejected >= 240, "{f}");
    // Every tick is written or counted missing.
    let cycles = s["cycles"].as_u64().unwrap();
    let l = &s["logger"];
    assert_eq!(
        l["received"].as_u64().unwrap() + l["missed"].as_u64().unwrap(),
        cycles,
        "{l}"
    );
    // Tracking resumed after the last restart: level again at the end of the run.
    let csv = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let mut rd = csv::Reader::from_reader(csv.as_bytes());
    let hdr = rd.headers().unwrap().clone();
    let col = hdr.iter().position(|h| h == "a_v_true").unwrap();
    let tail: Vec<f64> = rd
        .records()
        .map(|r| r.unwrap()[col].parse::<f64>().unwrap())
        .collect();
    let last = &tail[tail.len().saturating_sub(1000)..];
    let mean = last.iter().map(|x| x.abs()).sum::<f64>() / last.len() as f64;
    assert!(mean < 0.1, "mean |pitch| over the last second {mean}");
    let prefix = std::fs::read_to_string(run.join("stack.toml"))
        .unwrap()
        .lines()
        .find_map(|l| {
            l.strip_prefix("iceoryx_prefix = ")
                .map(|p| p.trim_matches('"').to_string())
        })
        .unwrap();
    let left: Vec<_> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}
