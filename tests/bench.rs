//! `trms bench loop` and `trms bench matrix`, end to end: every transport carries the loop,
//! large messages arrive whole, passive subscribers get their samples, the JSON summary has
//! the documented fields, bad input is refused, and nothing is left in shared memory or /tmp.

use std::process::{Command, Stdio};
use trms_system_tests::{bin, shm_entries, Guard, Scratch};

/// Runs `trms bench ...` and returns (stdout, stderr, success, pid).
fn bench(args: &[&str]) -> (String, String, bool, u32) {
    let child = Command::new(bin("trms"))
        .arg("bench")
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start trms bench");
    let pid = child.id();
    let o = child.wait_with_output().expect("trms bench");
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
        o.status.success(),
        pid,
    )
}

fn leftovers(pid: u32) -> Vec<String> {
    let mut v = shm_entries(&format!("trmsb{pid}x"));
    if let Ok(rd) = std::fs::read_dir(std::env::temp_dir()) {
        v.extend(
            rd.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .filter(|n| n.starts_with(&format!("trmsb.{pid}."))),
        );
    }
    v
}

fn num(v: &serde_json::Value, path: &[&str]) -> f64 {
    let mut x = v;
    for p in path {
        x = &x[p];
    }
    x.as_f64()
        .unwrap_or_else(|| panic!("{} missing in {v}", path.join(".")))
}

#[test]
fn every_transport_carries_the_loop_and_reports_the_documented_json() {
    let scratch = Scratch::new("bench-loop");
    for t in ["iceoryx2", "uds", "udp"] {
        let out = scratch.path(t);
        let (so, se, ok, pid) = bench(&[
            "loop",
            "--transport",
            t,
            "--wait",
            "block",
            "--rate",
            "1000",
            "--duration",
            "0.5",
            "--json",
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(ok, "{t}: {se}");
        let v: serde_json::Value = serde_json::from_str(&so).expect("JSON on stdout");
        assert_eq!(v["transport"], t);
        assert_eq!(v["wait"], "block");
        assert_eq!(num(&v, &["rate"]), 1000.0);
        assert_eq!(num(&v, &["cycles"]), 501.0, "ticks 0..=500");
        // Every tick's command is in the e2e histogram unless it never came at all.
        let e2e = num(&v, &["e2e_us", "count"]);
        let misses = num(&v, &["deadline_misses"]);
        assert_eq!(e2e + misses, 500.0, "{t}: e2e count {e2e}, misses {misses}");
        for k in ["p50", "p99", "p999", "max"] {
            let x = num(&v, &["e2e_us", k]);
            assert!(x > 0.0 && x.is_finite(), "{t}: e2e {k} = {x}");
            assert!(num(&v, &["raw_timer_us", k]) > 0.0, "{t}: raw timer {k}");
        }
        assert!(num(&v, &["e2e_us", "p50"]) <= num(&v, &["e2e_us", "p99"]));
        for hop in ["measurement", "estimate", "command"] {
            assert!(num(&v, &["hop_us", hop, "count"]) > 250.0, "{t}: hop {hop}");
        }
        assert_eq!(num(&v, &["corrupt_messages"]), 0.0, "{t}");
        assert!(num(&v, &["raw_timer_deadline_misses"]) >= 0.0);
        for f in [
            "summary.json",
            "e2e.hgrm",
            "raw_timer.hgrm",
            "hop_command.hgrm",
            "latency.png",
        ] {
            assert!(out.join(f).exists(), "{t}: {f} not written");
        }
        assert!(leftovers(pid).is_empty(), "{t}: left {:?}", leftovers(pid));
    }
}

#[test]
fn large_messages_arrive_whole_and_passive_subscribers_get_them() {
    let scratch = Scratch::new("bench-big");
    // 64 KiB is more than one UDP datagram: it travels in chunks and must be reassembled.
    for (t, w) in [("udp", "timed"), ("iceoryx2", "hybrid"), ("uds", "block")] {
        let (so, se, ok, pid) = bench(&[
            "loop",
            "--transport",
            t,
            "--wait",
            w,
            "--duration",
            "0.5",
            "--payload",
            "65536",
            "--extra-subscribers",
            "2",
            "--json",
            "--out",
            scratch.path(t).to_str().unwrap(),
        ]);
        assert!(ok, "{t}: {se}");
        let v: serde_json::Value = serde_json::from_str(&so).expect("JSON");
        assert_eq!(num(&v, &["message_bytes", "measurement"]), 65536.0);
        assert_eq!(num(&v, &["corrupt_messages"]), 0.0, "{t}/{w}");
        // Every tick's command is applied or counted missing (tick 0 has none); the loop
        // carries most of them even on a loaded machine.
        let (e2e, misses) = (num(&v, &["e2e_us", "count"]), num(&v, &["deadline_misses"]));
        assert_eq!(e2e + misses, 500.0, "{t}/{w}: {v}");
        assert!(e2e > 250.0, "{t}/{w}: {v}");
        let expected = num(&v, &["fanout", "expected"]);
        assert_eq!(expected, 2.0 * 3.0 * 501.0, "{t}/{w}");
        let got = num(&v, &["fanout", "received"]);
        let lost = num(&v, &["fanout", "lost"]);
        // What was not delivered is accounted for as a seq gap (or dropped after the last).
        assert!(got > 0.5 * expected, "{t}/{w}: only {got} of {expected}");
        assert!(
            got + lost <= expected,
            "{t}/{w}: {got} + {lost} > {expected}"
        );
        assert!(leftovers(pid).is_empty(), "{t}: left {:?}", leftovers(pid));
    }
}

#[test]
fn back_to_back_mode_reports_throughput_without_a_timer() {
    let scratch = Scratch::new("bench-b2b");
    let (so, se, ok, _) = bench(&[
        "loop",
        "--transport",
        "iceoryx2",
        "--rate",
        "0",
        "--duration",
        "0.5",
        "--json",
        "--out",
        scratch.path("b2b").to_str().unwrap(),
    ]);
    assert!(ok, "{se}");
    let v: serde_json::Value = serde_json::from_str(&so).expect("JSON");
    assert!(num(&v, &["cycles_per_s"]) > 100.0, "{v}");
    assert!(v["raw_timer_us"].is_null());
    assert_eq!(num(&v, &["deadline_misses"]), 0.0);
}

#[test]
fn bad_benchmark_arguments_are_refused_in_one_line() {
    for (args, needle) in [
        (vec!["loop", "--rate=-5"], "--rate"),
        (vec!["loop", "--duration", "0"], "--duration"),
        (vec!["loop", "--payload", "0"], "--payload"),
        (
            vec!["loop", "--transport", "carrier-pigeon"],
            "carrier-pigeon",
        ),
        (vec!["matrix", "--duration=-1"], "--duration"),
    ] {
        let (_, se, ok, _) = bench(&args);
        assert!(!ok, "{args:?} should fail");
        assert!(!se.contains("panicked"), "{se}");
        assert!(se.contains(needle), "`{needle}` not in {se}");
    }
}

#[test]
fn quick_matrix_writes_the_whole_report() {
    let scratch = Scratch::new("bench-matrix");
    let out = scratch.path("m");
    let (so, se, ok, pid) = bench(&["matrix", "--quick", "--out", out.to_str().unwrap()]);
    assert!(ok, "{se}");
    assert!(so.contains("74 cells"), "{so}");
    let md = std::fs::read_to_string(out.join("report.md")).expect("report.md");
    for needle in [
        "## Targets",
        "## Where the time goes",
        "## What fan-out costs",
        "## Other rates",
        "5000 Hz",
        "## Micro-benchmarks",
        "cores",
    ] {
        assert!(md.contains(needle), "report lacks `{needle}`");
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let cells = v["cells"].as_array().expect("cells");
    assert_eq!(cells.len(), 74);
    for t in ["iceoryx2", "uds", "udp"] {
        for w in ["block", "spin", "hybrid", "timed"] {
            assert_eq!(
                cells
                    .iter()
                    .filter(|c| c["transport"] == t && c["wait"] == w && c["rate"] == 1000.0)
                    .count(),
                6,
                "{t}/{w}"
            );
        }
    }
    for p in [64, 4096, 65536] {
        for s in [0, 8] {
            assert!(out.join(format!("e2e-{p}B-{s}subs.png")).exists());
        }
    }
    assert!(leftovers(pid).is_empty(), "left {:?}", leftovers(pid));
}

/// The pid of the process named `comm` below `ancestor` (its child or grandchild).
fn descendant(ancestor: u32, comm: &str) -> Option<u32> {
    let parent = |pid: u32| -> Option<(String, u32)> {
        let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
        let (name, rest) = stat.split_once(" (")?.1.rsplit_once(") ")?;
        Some((name.to_string(), rest.split(' ').nth(1)?.parse().ok()?))
    };
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: u32 = e.file_name().to_str()?.parse().ok()?;
        let (name, mut up) = parent(pid)?;
        if name != comm {
            return None;
        }
        for _ in 0..3 {
            if up == ancestor {
                return Some(pid);
            }
            up = parent(up)?.1;
        }
        None
    })
}

/// Over UDP, a receiver that lost every copy of the end-of-run marker still ends cleanly:
/// the observer is stopped from the start of the loop until a second and a half after its
/// end, so its full queue drops the marker and all its copies; it then drains the stale
/// measurements and ends by the mark the plant left beside the sockets, instead of waiting
/// out its silence limit and failing the run (exit 4).
#[test]
fn a_udp_receiver_that_lost_the_marker_still_ends_the_run_cleanly() {
    use nix::sys::signal::{kill, Signal};
    use nix::unistd::Pid;
    // Stopped (SIGTERM, then SIGKILL) if the test fails half-way.
    let child = Guard(Some(
        Command::new(bin("trms"))
            .args(["bench", "loop", "--transport", "udp", "--payload", "4096"])
            .args(["--duration", "2", "--json"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("start trms bench"),
    ));
    let bench_pid = child.id();
    // Once the observer is wired (the plant starts its loop then), stop it.
    let t0 = std::time::Instant::now();
    let observer = loop {
        let ready = std::fs::read_dir(std::env::temp_dir())
            .unwrap()
            .flatten()
            .filter(|e| {
                let n = e.file_name().to_string_lossy().into_owned();
                n.starts_with(&format!("trmsb.{bench_pid}."))
            })
            .any(|e| e.path().join("s").join("ready.observer").exists());
        if let (true, Some(p)) = (ready, descendant(bench_pid, "trms-observer")) {
            break p;
        }
        assert!(t0.elapsed().as_secs() < 60, "the observer never got ready");
        std::thread::sleep(std::time::Duration::from_millis(5));
    };
    /// Continues the observer, also when the test fails while it is stopped.
    struct Continue(Pid);
    impl Drop for Continue {
        fn drop(&mut self) {
            let _ = kill(self.0, Signal::SIGCONT);
        }
    }
    let stopped = Continue(Pid::from_raw(observer as i32));
    kill(stopped.0, Signal::SIGSTOP).unwrap();
    // The 2 s loop, then the copies' second, then half a second more.
    std::thread::sleep(std::time::Duration::from_millis(3500));
    drop(stopped);
    let o = child.finish();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).expect("json");
    // The stop took: the observer's queue overflowed, it got less than half the measurements.
    assert!(num(&v, &["hop_us", "measurement", "count"]) < 1000.0, "{v}");
    assert!(
        leftovers(bench_pid).is_empty(),
        "{:?}",
        leftovers(bench_pid)
    );
}
