//! `trms replay` as a user runs it: a realtime run with faults (a killed controller, a stopped
//! controller, a killed observer, rogue commands) replays bit for bit; another law is a
//! what-if with its CSV and plot; bad or damaged logs are refused or counted, never a panic.

use std::time::Duration;
use trms_system_tests::{
    finish_run, inject, restarts, serial, start_run, trms, Scratch, ServiceId,
};

fn json(o: &std::process::Output) -> serde_json::Value {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).expect("JSON")
}

#[test]
fn a_run_with_faults_replays_bit_for_bit_and_a_what_if_differs() {
    let _one = serial();
    let dir = Scratch::new("replay");
    let run = dir.path("run");
    let g = start_run(&run, "stabilize", "9", None);
    std::thread::sleep(Duration::from_millis(2500));
    inject(&run, &["kill", "controller"]);
    std::thread::sleep(Duration::from_millis(1500));
    inject(&run, &["stop", "controller", "--for", "200"]);
    std::thread::sleep(Duration::from_millis(800));
    inject(&run, &["kill", "observer"]);
    inject(&run, &["rogue-command", "nan", "--count", "30"]);
    let s = finish_run(g);
    assert_eq!(restarts(&s, ServiceId::Controller), 1, "{s:?}");
    let r = json(&trms(&["replay", run.to_str().unwrap(), "--json"]));
    assert_eq!(r["identical"], true, "{r}");
    assert_eq!(r["first_divergence"], serde_json::Value::Null, "{r}");
    assert_eq!(r["what_if"], false);
    // Restarts of the controller and the observer leave each topic in seq order: the log
    // replays as it is read.
    assert_eq!(r["streamed"], true, "{r}");
    assert_eq!(r["ticks"], 9001, "{r}");
    // Every command the controller computed, minus those of the ticks it was dead.
    let compared = r["compared"].as_u64().unwrap();
    assert!(compared > 8000 && compared < 9001, "{r}");
    assert_eq!(r["foreign_commands"], 30, "{r}");
    // A what-if: another law gives other commands, written beside the recorded ones.
    let out = dir.path("what-if");
    let w = json(&trms(&[
        "replay",
        run.to_str().unwrap(),
        "--controller",
        "pid",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(w["what_if"], true);
    assert_eq!(w["identical"], false);
    assert_eq!(w["first_divergence"]["stage"], "command", "{w}");
    let csv = std::fs::read_to_string(out.join("replay.csv")).unwrap();
    assert!(
        csv.starts_with("seq,t,ref_h,ref_v,a_h,a_v,recorded_u_h"),
        "{}",
        &csv[..80]
    );
    assert_eq!(
        csv.lines().count() as u64,
        w["compared"].as_u64().unwrap() + 1
    );
    assert!(std::fs::metadata(out.join("replay.png")).unwrap().len() > 10_000);
}

#[test]
fn bad_and_damaged_logs_are_refused_or_counted() {
    let dir = Scratch::new("replay-bad");
    let run = dir.path("run");
    let o = trms(&[
        "run",
        "--scenario",
        "sine",
        "--mode",
        "lockstep",
        "--duration",
        "2",
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let bin = run.join("samples.bin");
    let good = std::fs::read(&bin).unwrap();
    // Damage: flip bytes in the middle, cut the tail.
    let mut bad = good.clone();
    for i in (good.len() / 3..good.len() / 3 + 600).step_by(7) {
        bad[i] ^= 0x5a;
    }
    bad.truncate(bad.len() - 13);
    std::fs::write(&bin, &bad).unwrap();
    let r = json(&trms(&["replay", run.to_str().unwrap(), "--json"]));
    assert!(r["damaged_frames"].as_u64().unwrap() > 0, "{r}");
    assert!(r["truncated_tail_bytes"].as_u64().unwrap() > 0, "{r}");
    // The ticks around the damage lack their inputs; the replay says where it diverges or
    // skips them, and never panics.
    assert!(r["compared"].as_u64().unwrap() > 1000, "{r}");
    let log = json(&trms(&["log", bin.to_str().unwrap(), "--json"]));
    assert!(log["corrupt"].as_u64().unwrap() > 0);
    // Not a log at all: one line, non-zero exit.
    std::fs::write(&bin, "t,U_h,U_v\n0,0,0\n").unwrap();
    for args in [
        vec!["replay", run.to_str().unwrap()],
        vec!["log", bin.to_str().unwrap()],
    ] {
        let o = trms(&args);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?}");
        assert!(err.contains("not a trms sample log"), "{err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
    }
    let o = trms(&["replay", dir.path("nothing-here").to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(!String::from_utf8_lossy(&o.stderr).contains("panicked"));
}
