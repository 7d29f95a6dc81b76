//! Repeated faults (Setup -> Fault -> Expected recovery -> Invariant), each in one realtime run:
//!
//! - SIGKILL of the controller 10 times at irregular instants ~3 s apart: the plant is in its
//!   safe state within 3 ticks every time, the supervisor restarts the controller every time,
//!   tracking is back in its pre-fault band within 1 s, nothing invalid is applied, the
//!   observer and logger never crash.
//! - A CPU hog on both cores for 2 s: the loop degrades (misses) but nothing crashes and
//!   nothing invalid is applied.
//! - Malformed configurations: every service refuses to start with one line and exit 2.

use std::process::{Command, Stdio};
use std::time::Duration;
use trms_system_tests::{
    bin, finish_run as finish, inject, restarts, serial, start_run, Scratch, ServiceId,
};

#[test]
fn ten_controller_kills() {
    let _one = serial();
    let dir = Scratch::new("kill10");
    let r = dir.path("run");
    // `stabilize`: level hold with no scheduled fault, so each recovery is the kill's alone.
    let c = start_run(&r, "stabilize", "35", None);
    // Irregular instants (ms between kills), so the kills land on arbitrary ticks; ~3 s
    // apart, so that each band (the error over the 3 s before a kill) is the loop's own and
    // not the previous kill's recovery.
    for wait in [5500, 3130, 2770, 3210, 2850, 2690, 3170, 2810, 3290, 2730] {
        std::thread::sleep(Duration::from_millis(wait));
        inject(&r, &["kill", "controller"]);
    }
    let s = finish(c);
    let f = &s.faults;
    assert_eq!(restarts(&s, ServiceId::Controller), 10, "{f:?}");
    assert_eq!(restarts(&s, ServiceId::Observer), 0, "{f:?}");
    assert_eq!(restarts(&s, ServiceId::Logger), 0, "{f:?}");
    assert!(f.safe_state_entries >= 10, "{f:?}");
    assert!(f.max_detection_ticks <= 3, "{f:?}");
    assert_eq!(f.invalid_commands_applied, 0, "{f:?}");
    // Tracking resumed within 1 s of each restart (error back inside the band it held before
    // the kill), for every kill after the initial transient (the beam rises from pitch -0.5
    // to level in the first ~4 s; a kill during that climb has no steady band to return to).
    let eps = &f.per_episode;
    let mut judged = 0;
    for e in eps {
        if e.last_valid_tick < 5_000 {
            continue;
        }
        judged += 1;
        let r = e.recovery_s;
        assert!(r.is_some_and(|r| r <= 1.0), "recovery {r:?} after {e:?}");
        // Back and staying back for a second: within 1 s in ~97 % of kills here, up to 1.85 s
        // measured (the beam sags while the main rotor, lag 1.43 s, spins back up near hover);
        // a regression guard at 3 s. Null: the next episode came first.
        let settled = e.settled_s;
        assert!(
            settled.is_none_or(|s| s <= 3.0),
            "settled {settled:?} after {e:?}"
        );
    }
    assert!(judged >= 9, "{eps:?}");
    // The fault report, with its recovery plot.
    let md = std::fs::read_to_string(r.join("faults.md")).unwrap();
    assert!(
        md.contains("| settled [s] |") && md.contains("faults.png"),
        "{md}"
    );
    assert!(std::fs::metadata(r.join("faults.png")).unwrap().len() > 10_000);
}

#[test]
fn cpu_hog_on_both_cores() {
    let _one = serial();
    let dir = Scratch::new("hog");
    let r = dir.path("run");
    let c = start_run(&r, "stabilize-loe", "6", None);
    std::thread::sleep(Duration::from_millis(2000));
    inject(&r, &["hog", "--cpus", "2", "--for", "2000"]);
    let s = finish(c);
    let f = &s.faults;
    for svc in [
        ServiceId::Observer,
        ServiceId::Controller,
        ServiceId::Logger,
    ] {
        assert_eq!(restarts(&s, svc), 0, "{svc} crashed under load: {f:?}");
    }
    assert_eq!(f.invalid_commands_applied, 0, "{f:?}");
    assert_eq!(s.cycles, 6001);
}

#[test]
fn services_refuse_malformed_configs() {
    let _one = serial();
    let dir = Scratch::new("badcfg");
    for (text, needle) in [
        ("[stack]\nmode = \"warp\"\n", "warp"),
        ("[stack]\ninstance = \"a b\"\n", "instance"),
        ("[plant]\nm_mr = -1\n", "m_mr"),
        ("[stack.deadlines_us]\ne2e = 0\n", "deadlines_us"),
        ("not toml at all [", "bad config"),
    ] {
        let p = dir.path("bad.toml");
        std::fs::write(&p, text).unwrap();
        for (svc, extra) in [
            ("trms-plant", &["--scenario", "sine"][..]),
            ("trms-observer", &[][..]),
            ("trms-controller", &["--scenario", "sine"][..]),
            ("trms-logger", &[][..]),
        ] {
            let o = Command::new(bin(svc))
                .args(["--config", p.to_str().unwrap()])
                .args(extra)
                .stdin(Stdio::null())
                .output()
                .unwrap();
            let err = String::from_utf8_lossy(&o.stderr);
            assert_eq!(o.status.code(), Some(2), "{svc} on {text:?}: {err}");
            assert_eq!(err.trim().lines().count(), 1, "{svc}: {err}");
            assert!(err.contains(needle), "{svc} on {text:?}: {err}");
        }
    }
}
