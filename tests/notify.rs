//! systemd's notification protocol with a real `NOTIFY_SOCKET` (a Unix datagram socket the
//! test binds, as systemd would): READY=1 once the ports are up, WATCHDOG=1 periodically
//! while the loop makes progress, and no pings within one WatchdogSec of a stalled loop,
//! whether a peer (the plant) or the service itself is stopped.

use std::os::unix::net::UnixDatagram;
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use trms_system_tests::{bin, shm_entries, Scratch};

/// WatchdogSec of this test; the services ping every quarter of it.
const WATCHDOG: Duration = Duration::from_millis(400);

/// Children killed (and continued first, if stopped) when the test ends, pass or fail.
struct Kids(Vec<Child>);
impl Drop for Kids {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(c.id() as i32),
                nix::sys::signal::Signal::SIGCONT,
            );
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Removes the run's shared memory when the test ends, pass or fail (declared before the
/// children, so it runs after they are gone).
struct ShmCleanup(trms_contract::stack::StackConfig);
impl Drop for ShmCleanup {
    fn drop(&mut self) {
        trms_runtime::transport::cleanup(&self.0);
    }
}

/// Collects every datagram on a socket with its arrival time.
struct Listener {
    msgs: Arc<Mutex<Vec<(Instant, String)>>>,
    stop: Arc<AtomicBool>,
    t: Option<std::thread::JoinHandle<()>>,
}

impl Listener {
    fn bind(path: &std::path::Path) -> Self {
        let sock = UnixDatagram::bind(path).expect("bind NOTIFY_SOCKET");
        sock.set_read_timeout(Some(Duration::from_millis(20)))
            .unwrap();
        let msgs = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let (m, s) = (msgs.clone(), stop.clone());
        let t = std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while !s.load(Ordering::Relaxed) {
                if let Ok(n) = sock.recv(&mut buf) {
                    let text = String::from_utf8_lossy(&buf[..n]).into_owned();
                    m.lock().unwrap().push((Instant::now(), text));
                }
            }
        });
        Self {
            msgs,
            stop,
            t: Some(t),
        }
    }
    fn snapshot(&self) -> Vec<(Instant, String)> {
        self.msgs.lock().unwrap().clone()
    }
    fn pings_between(&self, a: Instant, b: Instant) -> usize {
        self.snapshot()
            .iter()
            .filter(|(t, m)| *t >= a && *t < b && m.lines().any(|l| l == "WATCHDOG=1"))
            .count()
    }
    fn wait_for(&self, what: &str, timeout: Duration) -> Option<Instant> {
        let t0 = Instant::now();
        while t0.elapsed() < timeout {
            if let Some((t, _)) = self
                .snapshot()
                .into_iter()
                .find(|(_, m)| m.lines().any(|l| l == what))
            {
                return Some(t);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }
}

impl Drop for Listener {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.t.take() {
            let _ = t.join();
        }
    }
}

fn signal(c: &Child, s: nix::sys::signal::Signal) {
    nix::sys::signal::kill(nix::unistd::Pid::from_raw(c.id() as i32), s).expect("signal");
}

#[test]
fn ready_then_watchdog_pings_only_while_the_loop_progresses() {
    let scratch = Scratch::new("notify");
    let pid = std::process::id();
    let prefix = format!("trmsn{pid}_");
    let mut cfg = trms_contract::stack::StackConfig::default();
    cfg.stack.instance = format!("notify{pid}");
    cfg.stack.iceoryx_prefix = prefix.clone();
    cfg.stack.log_dir = scratch.path("logs").to_string_lossy().into_owned();
    let cfg_path = scratch.path("stack.toml");
    std::fs::write(&cfg_path, cfg.to_toml_string()).unwrap();
    let c = cfg_path.to_str().unwrap();

    let obs_sock = scratch.path("observer.notify");
    let plant_sock = scratch.path("plant.notify");
    let obs_l = Listener::bind(&obs_sock);
    let plant_l = Listener::bind(&plant_sock);
    let spawn = |name: &str, args: &[&str], notify: Option<&std::path::Path>| -> Child {
        let mut cmd = Command::new(bin(name));
        cmd.args(["--config", c])
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .env_remove("NOTIFY_SOCKET")
            .env_remove("WATCHDOG_USEC");
        if let Some(p) = notify {
            cmd.env("NOTIFY_SOCKET", p)
                .env("WATCHDOG_USEC", WATCHDOG.as_micros().to_string());
        }
        cmd.spawn().expect("start service")
    };
    let shm = ShmCleanup(cfg.clone());
    let mut kids = Kids(Vec::new());
    // As systemd orders them: the plant first, the others once it is ready.
    kids.0.push(spawn(
        "trms-plant",
        &["--scenario", "sine", "--duration", "20"],
        Some(&plant_sock),
    ));
    assert!(
        plant_l
            .wait_for("READY=1", Duration::from_secs(10))
            .is_some(),
        "plant never sent READY=1: {:?}",
        plant_l.snapshot()
    );
    kids.0.push(spawn("trms-observer", &[], Some(&obs_sock)));
    kids.0
        .push(spawn("trms-controller", &["--scenario", "sine"], None));
    kids.0.push(spawn("trms-logger", &[], None));
    let ready = obs_l
        .wait_for("READY=1", Duration::from_secs(10))
        .expect("observer never sent READY=1");

    // Running: periodic pings from both (every WatchdogSec/4 = 100 ms).
    std::thread::sleep(Duration::from_millis(1500));
    let now = Instant::now();
    let window = now - Duration::from_millis(1000);
    let n_obs = obs_l.pings_between(window, now);
    let n_plant = plant_l.pings_between(window, now);
    assert!(
        n_obs >= 5,
        "observer pinged {n_obs} times in 1 s (READY at {ready:?})"
    );
    assert!(n_plant >= 5, "plant pinged {n_plant} times in 1 s");

    // A stalled peer: the plant stops, so the observer gets no samples and makes no progress.
    let plant = &kids.0[0];
    signal(plant, nix::sys::signal::Signal::SIGSTOP);
    let stopped = Instant::now();
    std::thread::sleep(Duration::from_millis(1200));
    let late = obs_l.pings_between(stopped + WATCHDOG, Instant::now());
    assert_eq!(
        late, 0,
        "observer kept pinging {late} times after its input stopped"
    );
    signal(plant, nix::sys::signal::Signal::SIGCONT);
    let resumed = Instant::now();
    std::thread::sleep(Duration::from_millis(800));
    assert!(
        obs_l.pings_between(resumed, Instant::now()) >= 2,
        "observer pings did not resume with its input"
    );
    // The plant's own loop kept ticking all along except while it was stopped itself.
    assert_eq!(
        plant_l.pings_between(stopped + WATCHDOG, stopped + Duration::from_millis(1200)),
        0
    );

    // The loop itself stalled: SIGSTOP of the observer (its watchdog thread stops with it,
    // which is what systemd sees for any loop that hangs the process).
    let obs = &kids.0[1];
    signal(obs, nix::sys::signal::Signal::SIGSTOP);
    let stopped = Instant::now();
    std::thread::sleep(Duration::from_millis(800));
    assert_eq!(obs_l.pings_between(stopped + WATCHDOG, Instant::now()), 0);
    // The plant does not depend on the observer to tick (it holds its safe state).
    assert!(plant_l.pings_between(stopped + WATCHDOG, Instant::now()) >= 2);
    signal(obs, nix::sys::signal::Signal::SIGCONT);

    drop(kids);
    drop(shm);
    assert!(
        shm_entries(&prefix).is_empty(),
        "left {:?}",
        shm_entries(&prefix)
    );
}

/// Scheduling policy of each thread of `pid`: (thread name, policy) from /proc (field 41 of
/// `stat`: 0 SCHED_OTHER, 1 SCHED_FIFO).
fn thread_policies(pid: u32) -> Vec<(String, u32)> {
    let mut v = Vec::new();
    let Ok(rd) = std::fs::read_dir(format!("/proc/{pid}/task")) else {
        return v;
    };
    for t in rd.flatten() {
        let comm = std::fs::read_to_string(t.path().join("comm")).unwrap_or_default();
        let stat = std::fs::read_to_string(t.path().join("stat")).unwrap_or_default();
        // Fields after the parenthesised name; policy is field 41 overall.
        if let Some(rest) = stat.rsplit_once(')').map(|x| x.1) {
            let f: Vec<&str> = rest.split_whitespace().collect();
            if let Some(p) = f.get(41 - 3).and_then(|p| p.parse().ok()) {
                v.push((comm.trim().to_string(), p));
            }
        }
    }
    v
}

#[test]
fn only_the_loop_thread_gets_real_time_priority() {
    let scratch = Scratch::new("notify-rt");
    let pid = std::process::id();
    let prefix = format!("trmsr{pid}_");
    let mut cfg = trms_contract::stack::StackConfig::default();
    cfg.stack.instance = format!("rt{pid}");
    cfg.stack.iceoryx_prefix = prefix.clone();
    cfg.stack.log_dir = scratch.path("logs").to_string_lossy().into_owned();
    cfg.stack.rt_priority = 10;
    cfg.stack.wait_for_peers_ms = 0;
    let path = scratch.path("stack.toml");
    std::fs::write(&path, cfg.to_toml_string()).unwrap();
    let sock = scratch.path("plant.notify");
    let l = Listener::bind(&sock);
    let shm = ShmCleanup(cfg.clone());
    let kids = Kids(vec![Command::new(bin("trms-plant"))
        .args([
            "--config",
            path.to_str().unwrap(),
            "--scenario",
            "sine",
            "--duration",
            "5",
        ])
        .env("NOTIFY_SOCKET", &sock)
        .env("WATCHDOG_USEC", WATCHDOG.as_micros().to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("plant")]);
    l.wait_for("WATCHDOG=1", Duration::from_secs(10))
        .expect("plant never pinged");
    std::thread::sleep(Duration::from_millis(300));
    let p = thread_policies(kids.0[0].id());
    drop(kids);
    drop(shm);
    let main = p.iter().find(|(n, _)| n == "trms-plant").map(|x| x.1);
    let dog = p.iter().find(|(n, _)| n == "watchdog").map(|x| x.1);
    assert_eq!(dog, Some(0), "watchdog thread must stay SCHED_OTHER: {p:?}");
    if main != Some(1) {
        // Not permitted here (no CAP_SYS_NICE / RLIMIT_RTPRIO): nothing more to check.
        eprintln!("SCHED_FIFO not granted on this machine ({p:?}); only the watchdog checked");
        return;
    }
    assert!(
        p.iter().filter(|(_, pol)| *pol == 1).count() == 1,
        "only the loop thread may be SCHED_FIFO: {p:?}"
    );
    assert!(shm_entries(&prefix).is_empty());
}
