//! A service killed while it created its shared memory leaves a segment of size zero, which
//! iceoryx2 0.10 waits on forever (no timeout on that path). A restart of that service must
//! not hang in the node creation's clean-up of its dead predecessor, and must work again.
//!
//! The dying service is this test binary run again as a child (the environment variable
//! names the prefix): it opens the plant's ports and is killed (SIGKILL), leaving its node
//! dead. The segment its death "interrupted" is then made as iceoryx2 would have left it
//! half-made.

use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::ExitStatusExt;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use trms_contract::samples::MeasurementV2;
use trms_contract::stack::{StackConfig, Transport};
use trms_contract::topic::ServiceId;
use trms_runtime::clock::now_ns;
use trms_runtime::transport::{cleanup, Endpoint, Msg, Ports, Wake};

const CHILD: &str = "TRMS_ABANDONED_CHILD_PREFIX";

fn config(prefix: &str) -> StackConfig {
    let mut c = StackConfig::default();
    c.stack.transport = Transport::Iceoryx2;
    c.stack.instance = prefix.trim_end_matches('_').to_string();
    c.stack.iceoryx_prefix = prefix.to_string();
    c.stack.logger = false;
    c
}

/// Removes the test's shared memory, also when it fails.
struct Clean(StackConfig);
impl Drop for Clean {
    fn drop(&mut self) {
        cleanup(&self.0);
    }
}

/// The child's part (run by the tests below, never on its own): open the plant's ports,
/// then be killed without any clean-up.
#[test]
#[ignore = "the dying child of the restart tests"]
fn child_dies_holding_its_ports() {
    let prefix = std::env::var(CHILD).expect("run by the restart tests only");
    let ports = Ports::open(&config(&prefix), Endpoint::Service(ServiceId::Plant)).unwrap();
    let _tx = ports.publisher::<MeasurementV2>().unwrap();
    nix::sys::signal::raise(nix::sys::signal::Signal::SIGKILL).unwrap();
}

/// Runs the child and checks it was killed as planned (within 30 s, else it is killed here).
fn run_dying_child(prefix: &str) {
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args(["--ignored", "--exact", "child_dies_holding_its_ports"])
        .env(CHILD, prefix)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let end = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if Instant::now() > end {
            let _ = child.kill();
            let _ = child.wait();
            panic!("the child did not die within 30 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(&mut child.stderr.take().unwrap(), &mut err).unwrap();
    assert_eq!(
        status.signal(),
        Some(9),
        "the child was to be killed: {err}"
    );
}

/// The service's segments in /dev/shm that end in `.dynamic` (its dynamic configs).
fn dynamic_segments(prefix: &str) -> Vec<std::path::PathBuf> {
    std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|f| f.path())
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with(prefix) && n.ends_with(".dynamic")
        })
        .collect()
}

#[test]
fn a_restart_after_a_death_before_sizing_neither_hangs_nor_fails() {
    restart_after_death_mid_creation(true);
}

#[test]
fn a_restart_after_a_death_before_making_readable_neither_hangs_nor_fails() {
    restart_after_death_mid_creation(false);
}

/// `never_sized`: the plant died between creating the segment and sizing it (without the
/// removal of abandoned segments, the restart hangs here for good); else between sizing and
/// making it readable (iceoryx2 keeps a segment write-only until it has initialised it; its
/// dead-node clean-up copes with that case even without the removal, checked to stay so).
fn restart_after_death_mid_creation(never_sized: bool) {
    let prefix = format!("trmsab{}{}_", std::process::id(), u8::from(never_sized));
    let cfg = config(&prefix);
    let _clean = Clean(cfg.clone());
    run_dying_child(&prefix);
    let segs = dynamic_segments(&prefix);
    assert!(!segs.is_empty(), "the dead plant left no dynamic config");
    // As if the plant had died while it created the segment.
    if never_sized {
        let f = std::fs::OpenOptions::new()
            .write(true)
            .open(&segs[0])
            .unwrap();
        f.set_len(0).unwrap();
    }
    std::fs::set_permissions(&segs[0], std::fs::Permissions::from_mode(0o200)).unwrap();

    // The restart, on a thread so that a hang is a failure, not a stuck test (iceoryx2's
    // ports stay on the thread that made them).
    let (report, rx) = std::sync::mpsc::channel::<Result<&str, String>>();
    let restart_cfg = cfg.clone();
    let restart = std::thread::spawn(move || {
        let cfg = restart_cfg;
        let opened = Ports::open(&cfg, Endpoint::Service(ServiceId::Plant))
            .and_then(|p| p.publisher::<MeasurementV2>().map(|tx| (p, tx)));
        let (_plant, mut tx) = match opened {
            Ok(x) => x,
            Err(e) => return report.send(Err(e.to_string())),
        };
        let _ = report.send(Ok("opened"));
        // And it works: the observer hears it.
        let obs = Ports::open(&cfg, Endpoint::Service(ServiceId::Observer)).unwrap();
        let mut sub = obs.subscriber::<MeasurementV2>(Wake::Woken, 16).unwrap();
        let end = now_ns() + 5_000_000_000;
        while now_ns() < end {
            tx.publish(&MeasurementV2::default());
            if let Ok(Some(Msg::Whole(_))) = sub.receive_blocking(Duration::from_millis(50)) {
                return report.send(Ok("received"));
            }
        }
        report.send(Err("nothing received from the restarted plant".into()))
    });
    let next = || rx.recv_timeout(Duration::from_secs(20));
    assert_eq!(
        next().expect("the restarted plant hung opening its ports"),
        Ok("opened")
    );
    assert_eq!(next().expect("the restarted plant hung"), Ok("received"));
    // Its ports are gone before the clean-up looks.
    restart.join().unwrap().unwrap();
}
