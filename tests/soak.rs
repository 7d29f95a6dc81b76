//! `trms soak` as a lab runs it, short: a realtime stack under a seeded random schedule that
//! goes through every fault kind (kills and stops of each service, rogue publishers, a CPU
//! hog, a full disk, failing rig reads and writes), then its report's invariants. The
//! hour-long run of the same command is in docs/soak.md.

use std::process::{Command, Stdio};
use trms_system_tests::{bin, run_prefix, serial, shm_entries, Guard, Scratch};

const KINDS: [&str; 15] = [
    "kill-plant",
    "kill-observer",
    "kill-controller",
    "kill-logger",
    "stop-plant",
    "stop-observer",
    "stop-controller",
    "stop-logger",
    "rogue-nan",
    "rogue-out-of-range",
    "rogue-stale",
    "cpu-hog",
    "disk-full",
    "rig-read",
    "rig-write",
];

fn soak(out: &std::path::Path, seconds: &str, rate: &str, seed: &str) -> (bool, String, String) {
    let child = Command::new(bin("trms"))
        .args([
            "soak",
            "--duration",
            seconds,
            "--rate",
            rate,
            "--seed",
            seed,
        ])
        .arg("--json")
        .arg("--out")
        .arg(out)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start trms soak");
    let o = Guard(Some(child)).finish();
    (
        o.status.success(),
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

#[test]
fn a_short_soak_through_every_fault_kind_keeps_its_invariants() {
    let _one = serial();
    let dir = Scratch::new("soak");
    let out = dir.path("run");
    let (ok, stdout, stderr) = soak(&out, "80", "15", "11");
    assert!(ok, "trms soak failed: {stderr}");
    let r: serde_json::Value =
        serde_json::from_str(&stdout).unwrap_or_else(|e| panic!("{e}: {stdout}"));
    // The schedule goes through every kind; each was carried out at least once.
    for k in KINDS {
        let f = &r["faults"][k];
        let count = f["count"]
            .as_u64()
            .unwrap_or_else(|| panic!("{k} missing: {r}"));
        let not = f["not_injected"].as_u64().unwrap();
        assert!(count > not, "{k} never injected: {f}");
    }
    assert_eq!(r["invalid_commands_applied"], 0, "{r}");
    assert_eq!(r["unaccounted_ticks"], 0, "{r}");
    // A killed plant's restart is an outage of its own: every kill is paired with it.
    let kp = &r["faults"]["kill-plant"];
    assert_eq!(
        kp["episodes"].as_u64(),
        Some(kp["count"].as_u64().unwrap() - kp["not_injected"].as_u64().unwrap()),
        "{kp}"
    );
    assert_eq!(r["unfaulted_crashes"], 0, "{r}");
    // A stage killed or stopped: the plant is in its safe state within max_missed_commands.
    let worst = r["worst_command_loss_detection"]
        .as_f64()
        .expect("command-loss faults");
    assert!(worst <= 3.0, "detection {worst} ticks: {r}");
    // Every kill of a loop service ends in a restart by the supervisor.
    for s in ["plant", "observer", "controller", "logger"] {
        let kills = r["faults"][format!("kill-{s}")]["count"].as_u64().unwrap();
        let restarts = r["restarts"][s].as_u64().unwrap_or(0);
        assert!(
            restarts >= 1 || kills == 0,
            "{s}: {kills} kills, {restarts} restarts"
        );
    }
    // Leaks: descriptors and shared-memory entries flat (a few of either would be a leak
    // per fault; RSS is left to the hour-long run, where growth is not start-up).
    assert!(r["leaks"]["fds"].as_i64().unwrap() <= 2, "{r}");
    assert!(r["leaks"]["shm_entries"].as_i64().unwrap() <= 2, "{r}");
    // The report's files, and nothing left in shared memory.
    for f in [
        "soak.json",
        "soak.md",
        "soak-plan.json",
        "summary.json",
        "faults.png",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    let prefix = run_prefix(&out);
    assert!(
        shm_entries(&prefix).is_empty(),
        "{:?}",
        shm_entries(&prefix)
    );
}

#[test]
fn bad_arguments_are_refused_in_one_line_before_anything_starts() {
    let dir = Scratch::new("soak-args");
    for (args, needle) in [
        (vec!["--duration", "5"], "--duration"),
        (vec!["--duration", "60", "--rate", "0"], "--rate"),
        (vec!["--duration", "60", "--rate", "nan"], "--rate"),
        (
            vec!["--duration", "60", "--faults", "kill-everything"],
            "kill-everything",
        ),
    ] {
        let o = Command::new(bin("trms"))
            .arg("soak")
            .args(&args)
            .arg("--out")
            .arg(dir.path("never"))
            .stdin(Stdio::null())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?} accepted");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
        assert!(!dir.path("never").exists(), "{args:?} started a run");
    }
}
