//! `trms monitor` and the zenoh bridge as a person uses them, against live realtime stacks:
//!
//! - `--once --json` of a running stack shows every service alive, the angles, the latency;
//!   no stack there: one line, exit 1;
//! - the terminal UI driven in tmux: charts, latency, health and safe-state views, pause,
//!   help, quit, the terminal restored (screens captured and checked);
//! - the bridge over loopback: a remote `trms monitor --zenoh --once --json` sees the same
//!   stack; a killed bridge is restarted and found again;
//! - killing the monitor and the bridge mid-run leaves the loop's figures unchanged;
//! - a controller outage shows as a safe-state episode, as the plant counted it.

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use trms_contract::monitor::{EpisodeCause, EpisodeView, Snapshot};
use trms_contract::summary::BridgeSummary;
use trms_system_tests::{
    bin, finish_run, inject, restarts, run_prefix, serial, service_summary, shm_entries, start_run,
    trms, RunSummary, Scratch, ServiceId, STAGES,
};

fn text(o: &std::process::Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

/// A remote monitor's `--json`: the snapshot, and where it came from and how old it was.
#[derive(serde::Deserialize)]
struct RemoteView {
    #[serde(flatten)]
    snap: Snapshot,
    remote: RemoteInfo,
}

#[derive(serde::Deserialize)]
struct RemoteInfo {
    age_ms: f64,
}

/// `trms ARGS` until it succeeds (a stack's services take a moment to come up), at most 10 s.
fn until_ok<T: serde::de::DeserializeOwned>(args: &[&str]) -> T {
    let t0 = Instant::now();
    loop {
        let o = trms(args);
        let (out, err) = text(&o);
        if o.status.success() {
            return serde_json::from_str(&out).unwrap_or_else(|e| panic!("{e}: {out}"));
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "{args:?}: {err}");
        std::thread::sleep(Duration::from_millis(200));
    }
}

fn monitor_once(run: &Path) -> Snapshot {
    until_ok(&[
        "monitor",
        "--run",
        run.to_str().unwrap(),
        "--once",
        "--json",
    ])
}

/// A TCP port on 127.0.0.1 free right now (chosen per test run: runs never clash).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .expect("a free port")
        .port()
}

/// A stack configuration with the bridge listening on 127.0.0.1:`port`.
fn bridge_config(dir: &Scratch, port: u16) -> std::path::PathBuf {
    let p = dir.path("bridge.toml");
    std::fs::write(
        &p,
        format!("[bridge]\nenabled = true\nlisten = [\"tcp/127.0.0.1:{port}\"]\n"),
    )
    .unwrap();
    p
}

/// The loop ran every tick with every service of it alive throughout (no restart, one log
/// segment), and no bad duty reached the rotors. Missing commands are printed, not judged:
/// on this shared 2-core machine other users' load causes them with or without a monitor
/// (docs/monitor.md has the measured comparison).
fn assert_loop_untouched(s: &RunSummary, cycles: u64) {
    assert_eq!(s.cycles, cycles, "{s:?}");
    for svc in STAGES {
        assert_eq!(restarts(s, svc), 0, "{svc}: {s:?}");
    }
    assert_eq!(s.logger.segments, 1, "{s:?}");
    assert_eq!(s.faults.invalid_commands_applied, 0, "{s:?}");
    println!(
        "loop: {} cycles, {} missing commands, {} safe-state entries, e2e p99 {} us",
        s.cycles, s.plant.missing_commands, s.plant.safe_state_entries, s.latency_us.e2e.p99
    );
}

fn assert_clean(run: &Path, prefix: &str) {
    let left = shm_entries(prefix);
    assert!(
        left.is_empty(),
        "left in shared memory: {left:?} ({})",
        run.display()
    );
}

#[test]
fn once_json_shows_a_live_stack_and_no_stack_is_one_line() {
    let _one = serial();
    let dir = Scratch::new("monitor-once");
    let run = dir.path("run");
    let g = start_run(&run, "square", "6", None);
    let s = monitor_once(&run);
    assert!(s.tick > 0, "{s:?}");
    for svc in STAGES {
        let h = &s.services[&svc];
        assert!(h.alive && h.restarts == 0, "{svc}: {h:?}");
    }
    for (k, v) in [
        ("angles", s.angles),
        ("reference", s.reference),
        ("duty", s.duty),
    ] {
        assert!(
            v.is_some_and(|v| v.h.is_finite() && v.v.is_finite()),
            "{k}: {s:?}"
        );
    }
    assert!(!s.safe_state);
    let e2e = &s.latency_us.e2e;
    assert!(e2e.count > 100, "{e2e:?}");
    assert!(
        0.0 < e2e.p50 && e2e.p50 <= e2e.p99 && e2e.p99 <= e2e.max,
        "{e2e:?}"
    );
    // Plain text too.
    let o = trms(&["monitor", "--run", run.to_str().unwrap(), "--once"]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    assert!(out.contains("angles") && out.contains("e2e"), "{out}");
    let prefix = run_prefix(&run);
    let summary = finish_run(g);
    assert_loop_untouched(&summary, 6001);
    // The run has ended: no stack there any more; nor in a directory without one.
    for d in [run.clone(), dir.path("nothing")] {
        let o = trms(&["monitor", "--run", d.to_str().unwrap(), "--once", "--json"]);
        let (out, err) = text(&o);
        assert_eq!(o.status.code(), Some(1), "{out}{err}");
        assert!(
            err.contains("no stack") && err.trim().lines().count() == 1,
            "{err}"
        );
    }
    let o = trms(&[
        "monitor",
        "--config",
        dir.path("none.toml").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).1.contains("no stack configured"), "{}", text(&o).1);
    assert_clean(&run, &prefix);
}

/// A tmux server of its own, killed when the test ends.
struct Tmux(String);

impl Tmux {
    fn new(tag: &str) -> Self {
        if Command::new("tmux").arg("-V").output().is_err() {
            let deps = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/test-deps.sh");
            let o = Command::new(deps)
                .arg("tmux")
                .output()
                .expect("test-deps.sh");
            assert!(o.status.success(), "cannot install tmux: {}", text(&o).1);
        }
        Tmux(format!("trms-{tag}-{}", std::process::id()))
    }
    fn cmd(&self, args: &[&str]) -> std::process::Output {
        Command::new("tmux")
            .arg("-L")
            .arg(&self.0)
            .args(args)
            .stdin(Stdio::null())
            .output()
            .expect("tmux")
    }
    fn screen(&self) -> String {
        text(&self.cmd(&["capture-pane", "-p", "-t", "mon"])).0
    }
    fn keys(&self, k: &str) {
        self.cmd(&["send-keys", "-t", "mon", k]);
    }
    /// Waits (at most 10 s) until the screen shows all of `want`; the screen.
    fn wait_for(&self, want: &[&str]) -> String {
        let t0 = Instant::now();
        loop {
            let s = self.screen();
            if want.iter().all(|w| s.contains(w)) {
                return s;
            }
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "screen lacks {want:?}:\n{s}"
            );
            std::thread::sleep(Duration::from_millis(200));
        }
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        self.cmd(&["kill-server"]);
    }
}

#[test]
fn the_terminal_ui_in_tmux_shows_every_view_and_restores_the_terminal() {
    let _one = serial();
    let dir = Scratch::new("monitor-tui");
    let run = dir.path("run");
    let g = start_run(&run, "square", "15", None);
    monitor_once(&run); // the stack is up
    let tmux = Tmux::new("tui");
    let shell = format!(
        "{} monitor --run {}; echo MONITOR-EXIT=$?; sleep 60",
        bin("trms").display(),
        run.display()
    );
    let o = tmux.cmd(&[
        "new-session",
        "-d",
        "-s",
        "mon",
        "-x",
        "120",
        "-y",
        "40",
        &shell,
    ]);
    assert!(o.status.success(), "{}", text(&o).1);
    let charts = tmux.wait_for(&["yaw (rad)", "pitch (rad)", "duty applied", "running"]);
    let shots = dir.path("screens.txt");
    let mut record = format!("--- charts\n{charts}");
    tmux.keys("Tab");
    let lat = tmux.wait_for(&[
        "since start",
        "e2e",
        "controller compute",
        "deadline misses",
    ]);
    record += &format!("--- latency\n{lat}");
    tmux.keys("Tab");
    let health = tmux.wait_for(&["report age", "controller", "logger", "yes"]);
    let t0 = Instant::now();
    let mut health = health;
    while health.contains(" NO ") {
        assert!(
            t0.elapsed() < Duration::from_secs(5),
            "a service shown down:\n{health}"
        );
        std::thread::sleep(Duration::from_millis(200));
        health = tmux.screen();
    }
    record += &format!("--- health\n{health}");
    tmux.keys("Tab");
    let safe = tmux.wait_for(&["following the controller", "episodes, newest first"]);
    record += &format!("--- safe state\n{safe}");
    tmux.keys("p");
    let paused = tmux.wait_for(&["PAUSED"]);
    let tick = |s: &str| {
        s.split("tick ")
            .nth(1)
            .and_then(|t| t.split_whitespace().next())
            .map(str::to_string)
    };
    std::thread::sleep(Duration::from_millis(600));
    assert_eq!(tick(&paused), tick(&tmux.screen()), "paused, yet it moved");
    tmux.keys("p");
    tmux.keys("?");
    record += &format!("--- help\n{}", tmux.wait_for(&["this help", "quit"]));
    tmux.keys("?");
    tmux.keys("q");
    let after = tmux.wait_for(&["MONITOR-EXIT=0"]);
    assert!(
        !after.contains("yaw (rad)"),
        "the alternate screen was not left:\n{after}"
    );
    std::fs::write(&shots, record).unwrap();
    if let Ok(keep) = std::env::var("TRMS_MONITOR_SCREENS") {
        let _ = std::fs::copy(&shots, keep);
    }
    let prefix = run_prefix(&run);
    assert_loop_untouched(&finish_run(g), 15_001);
    assert_clean(&run, &prefix);
}

#[test]
fn the_bridge_serves_a_remote_monitor_over_loopback_and_comes_back_after_a_kill() {
    let _one = serial();
    let dir = Scratch::new("monitor-bridge");
    let run = dir.path("run");
    let port = free_port();
    let cfg = bridge_config(&dir, port);
    let g = start_run(&run, "square", "12", Some(&cfg));
    monitor_once(&run);
    let ep = format!("tcp/127.0.0.1:{port}");
    let remote = || until_ok::<RemoteView>(&["monitor", "--zenoh", &ep, "--once", "--json"]);
    let r = remote();
    let (snap, age_ms) = (&r.snap, r.remote.age_ms);
    assert!(snap.tick > 0, "{snap:?}");
    assert_eq!(snap.instance, run_instance(&run));
    for svc in ServiceId::ALL {
        assert!(snap.services[&svc].alive, "{svc}: {snap:?}");
    }
    assert!(snap.latency_us.e2e.p99 > 0.0, "{snap:?}");
    assert!(snap.angles.is_some() && snap.duty.is_some(), "{snap:?}");
    assert!(age_ms >= 0.0, "{age_ms}");
    // Kill the bridge: the supervisor restarts it, the remote monitor finds it again.
    inject(&run, &["kill", "bridge"]);
    std::thread::sleep(Duration::from_millis(1500));
    let t0 = Instant::now();
    let again = loop {
        let r = remote().snap;
        if r.services[&ServiceId::Bridge].restarts >= 1 {
            break r;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(8),
            "no restarted bridge: {r:?}"
        );
        std::thread::sleep(Duration::from_millis(300));
    };
    assert!(again.tick > snap.tick, "{again:?}");
    let prefix = run_prefix(&run);
    let s = finish_run(g);
    assert_loop_untouched(&s, 12_001);
    assert_eq!(restarts(&s, ServiceId::Bridge), 1, "{s:?}");
    let b: BridgeSummary = service_summary(&run);
    assert!(b.published > 100, "{b:?}");
    assert_clean(&run, &prefix);
    // Nothing there any more: one line, exit 1.
    let o = trms(&["monitor", "--zenoh", &ep, "--once", "--json"]);
    assert_eq!(o.status.code(), Some(1));
    assert!(text(&o).1.contains("no snapshot"), "{}", text(&o).1);
}

fn run_instance(run: &Path) -> String {
    std::fs::read_to_string(run.join("stack.toml"))
        .unwrap()
        .lines()
        .find_map(|l| l.strip_prefix("instance = "))
        .unwrap()
        .trim_matches('"')
        .to_string()
}

#[test]
fn killing_the_monitor_and_the_bridge_mid_run_changes_nothing_in_the_loop() {
    let _one = serial();
    let dir = Scratch::new("monitor-kill");
    let run = dir.path("run");
    let port = free_port();
    let cfg = bridge_config(&dir, port);
    let g = start_run(&run, "square", "10", Some(&cfg));
    monitor_once(&run);
    let spawn = |args: &[&str]| {
        Command::new(bin("trms"))
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .expect("trms monitor")
    };
    let ep = format!("tcp/127.0.0.1:{port}");
    let mut local = spawn(&["monitor", "--run", run.to_str().unwrap(), "--json"]);
    let mut remote = spawn(&["monitor", "--zenoh", &ep, "--json"]);
    std::thread::sleep(Duration::from_secs(2));
    let _ = local.kill();
    let _ = remote.kill();
    let _ = (local.wait(), remote.wait());
    inject(&run, &["stop", "bridge", "--for", "1500"]);
    inject(&run, &["kill", "bridge"]);
    let prefix = run_prefix(&run);
    let s = finish_run(g);
    assert_loop_untouched(&s, 10_001);
    assert_clean(&run, &prefix);
}

/// `trms monitor --run RUN --json`, its snapshot lines to `stdout`.
fn stream_monitor(run: &Path, stdout: Stdio) -> std::process::Child {
    Command::new(bin("trms"))
        .args(["monitor", "--run", run.to_str().unwrap(), "--json"])
        .stdin(Stdio::null())
        .stdout(stdout)
        .spawn()
        .expect("trms monitor")
}

/// A monitor whose terminal goes away (SIGHUP: a closed window, a dropped SSH session) stops
/// as on SIGTERM, its node removed, instead of dying with it under the stack's prefix.
#[test]
fn a_hung_up_monitor_exits_cleanly() {
    let _one = serial();
    let dir = Scratch::new("monitor-hup");
    let run = dir.path("run");
    let g = start_run(&run, "square", "5", None);
    monitor_once(&run);
    let mut mon = stream_monitor(&run, Stdio::null());
    std::thread::sleep(Duration::from_millis(1000));
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(mon.id() as i32),
        nix::sys::signal::Signal::SIGHUP,
    );
    let t0 = Instant::now();
    let status = loop {
        if let Some(st) = mon.try_wait().expect("wait") {
            break st;
        }
        if t0.elapsed() > Duration::from_secs(10) {
            let _ = mon.kill();
            panic!("the monitor did not stop on SIGHUP");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "{status:?}");
    let prefix = run_prefix(&run);
    let s = finish_run(g);
    assert_loop_untouched(&s, 5_001);
    assert_clean(&run, &prefix);
}

#[test]
fn a_controller_outage_is_one_episode_as_the_plant_counts_it() {
    let _one = serial();
    let dir = Scratch::new("monitor-episode");
    let run = dir.path("run");
    let g = start_run(&run, "stabilize", "8", None);
    monitor_once(&run);
    let mon = stream_monitor(&run, Stdio::piped());
    std::thread::sleep(Duration::from_millis(1500));
    inject(&run, &["stop", "controller", "--for", "300"]);
    std::thread::sleep(Duration::from_millis(1500));
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(mon.id() as i32),
        nix::sys::signal::Signal::SIGTERM,
    );
    let out = mon.wait_with_output().expect("monitor output");
    let lines: Vec<Snapshot> = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("a snapshot per line"))
        .collect();
    assert!(lines.len() > 10, "{} lines", lines.len());
    assert!(
        lines.iter().any(|l| l.safe_state),
        "the safe state never showed"
    );
    let last = lines.last().unwrap();
    let s = finish_run(g);
    assert!(s.plant.safe_state_entries >= 1, "{s:?}");
    // Within what the monitor saw (its first tick to well before its last), its episodes
    // enter the safe state at the very ticks the plant's gate did.
    let (from, to) = (lines[0].tick + 10, last.tick.saturating_sub(100));
    let plant: Vec<u64> = s
        .faults
        .per_episode
        .iter()
        .map(|e| e.entry_tick)
        .filter(|t| (from..to).contains(t))
        .collect();
    // Every episode any snapshot showed (a snapshot carries the latest 16), latest state.
    let mut all = std::collections::BTreeMap::new();
    for l in &lines {
        for e in &l.episodes {
            all.insert(e.from_tick, *e);
        }
    }
    let eps: Vec<&EpisodeView> = all.values().collect();
    let seen: Vec<u64> = eps
        .iter()
        .map(|e| e.safe_tick)
        .filter(|t| (from..to).contains(t))
        .collect();
    assert!(
        !plant.is_empty(),
        "no plant episode in {from}..{to}: {:?}",
        s.faults.per_episode
    );
    assert_eq!(seen, plant, "monitor vs plant entry ticks in {from}..{to}");
    // The controller's stop is the longest: its commands were missing.
    let longest = eps
        .iter()
        .copied()
        .max_by_key(|e| e.back_tick.unwrap_or(u64::MAX) - e.from_tick)
        .unwrap();
    assert_eq!(longest.cause, EpisodeCause::CommandsMissing, "{longest:?}");
    assert!(longest.missing_commands > 100, "a 300 ms stop: {longest:?}");
}
