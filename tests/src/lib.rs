//! Helpers for the system tests: they run the project's binaries as a user would.
//!
//! The binaries are found next to the test executable's profile directory
//! (`target/<profile>/`), so the README's test command builds them first
//! (`cargo build --release --workspace --bins && cargo test --release --workspace`).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
pub use trms_contract::run::RunSummary;
pub use trms_contract::topic::ServiceId;

/// Path of a workspace binary built in the same profile as this test.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    // target/<profile>/deps/<test>-<hash> -> target/<profile>/<name>
    let dir = exe
        .parent()
        .and_then(|d| d.parent())
        .expect("target/<profile>");
    let p = dir.join(name);
    assert!(
        p.exists(),
        "{} is not built: run `cargo build --release --workspace --bins` before the system tests",
        p.display()
    );
    p
}

/// Runs `trms` with arguments; never inherits stdin.
pub fn trms(args: &[&str]) -> Output {
    Command::new(bin("trms"))
        .args(args)
        .stdin(std::process::Stdio::null())
        .output()
        .expect("run trms")
}

/// A fresh scratch directory under the system temp dir, removed on drop.
pub struct Scratch(pub PathBuf);

impl Scratch {
    pub fn new(tag: &str) -> Self {
        let p = std::env::temp_dir().join(format!("trms-test-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).expect("scratch dir");
        Scratch(p)
    }
    pub fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Names of shared-memory and iceoryx2 entries that carry `prefix` (a run's own prefix):
/// empty once a run cleaned up after itself.
pub fn shm_entries(prefix: &str) -> Vec<String> {
    let mut v = Vec::new();
    for dir in [
        "/dev/shm",
        "/tmp/iceoryx2",
        "/tmp/iceoryx2/services",
        "/tmp/iceoryx2/nodes",
    ] {
        if let Ok(rd) = std::fs::read_dir(dir) {
            v.extend(
                rd.flatten()
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .filter(|n| n.starts_with(prefix)),
            );
        }
    }
    // Node directories are named by node id; their files carry the prefix.
    if let Ok(rd) = std::fs::read_dir("/tmp/iceoryx2/nodes") {
        for d in rd.flatten() {
            if let Ok(files) = std::fs::read_dir(d.path()) {
                v.extend(
                    files
                        .flatten()
                        .map(|e| e.file_name().to_string_lossy().into_owned())
                        .filter(|n| n.starts_with(prefix)),
                );
            }
        }
    }
    v
}

/// The iceoryx2 prefix `trms run` chose for the run in `run_dir` (from its `stack.toml`).
pub fn run_prefix(run_dir: &std::path::Path) -> String {
    std::fs::read_to_string(run_dir.join("stack.toml"))
        .expect("stack.toml of the run")
        .lines()
        .find_map(|l| {
            l.strip_prefix("iceoryx_prefix = ")
                .map(|p| p.trim_matches('"').to_string())
        })
        .expect("iceoryx_prefix in stack.toml")
}

/// A `trms run` (or any process) that is stopped when the test ends, pass or fail: SIGTERM
/// first (so `trms run` stops its services and cleans up), SIGKILL after 10 s.
pub struct Guard(pub Option<std::process::Child>);

impl Guard {
    /// Waits for the process to end and returns its output.
    pub fn finish(mut self) -> Output {
        self.0
            .take()
            .expect("running")
            .wait_with_output()
            .expect("wait")
    }
    pub fn id(&self) -> u32 {
        self.0.as_ref().map_or(0, |c| c.id())
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = nix::sys::signal::kill(
                nix::unistd::Pid::from_raw(c.id() as i32),
                nix::sys::signal::Signal::SIGTERM,
            );
            let t0 = std::time::Instant::now();
            while t0.elapsed() < std::time::Duration::from_secs(10) {
                if let Ok(Some(_)) = c.try_wait() {
                    return;
                }
                std::thread::sleep(std::time::Duration::from_millis(50));
            }
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Starts `trms run --mode realtime --json` of `scenario` for `seconds` into `run_dir`
/// (with `--config FILE` if given), stopped by the guard if the test ends first.
pub fn start_run(
    run_dir: &std::path::Path,
    scenario: &str,
    seconds: &str,
    config: Option<&std::path::Path>,
) -> Guard {
    let mut cmd = Command::new(bin("trms"));
    cmd.args(["run", "--scenario", scenario, "--mode", "realtime"])
        .args(["--duration", seconds, "--json"])
        .arg("--out")
        .arg(run_dir)
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped());
    if let Some(c) = config {
        cmd.arg("--config").arg(c);
    }
    Guard(Some(cmd.spawn().expect("start trms run")))
}

/// `trms inject ARGS --run RUN_DIR` (once the run's services are up); `hog` takes no run.
pub fn inject(run_dir: &std::path::Path, args: &[&str]) {
    for _ in 0..100 {
        if run_dir.join("pids.json").exists() {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let mut cmd = Command::new(bin("trms"));
    cmd.arg("inject").args(args);
    if args.first() != Some(&"hog") {
        cmd.arg("--run").arg(run_dir);
    }
    let o = cmd.output().expect("trms inject");
    assert!(
        o.status.success(),
        "inject {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Waits for a run started by [`start_run`] and returns its summary, typed (a field renamed
/// in the contract is a compile error here, not a silent 0); the run must succeed.
pub fn finish_run(g: Guard) -> RunSummary {
    let out = g.finish();
    assert!(
        out.status.success(),
        "the run failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "the run's summary: {e}: {}",
            String::from_utf8_lossy(&out.stdout)
        )
    })
}

/// A service's summary from a run directory (segment 0), typed.
pub fn service_summary<S: trms_contract::summary::ServiceSummary>(run_dir: &Path) -> S {
    trms_contract::summary::read(run_dir, 0).unwrap_or_else(|e| panic!("{e}"))
}

/// The services of the loop (the bridge is not one).
pub const STAGES: [ServiceId; 4] = [
    ServiceId::Plant,
    ServiceId::Observer,
    ServiceId::Controller,
    ServiceId::Logger,
];

/// The restarts of `svc` in a run (0 when it never restarted).
pub fn restarts(s: &RunSummary, svc: ServiceId) -> u32 {
    s.faults.restarts.get(&svc).copied().unwrap_or(0)
}

/// One stack at a time within a test binary: these runs judge timing-sensitive outcomes
/// (detection within 3 ticks, recovery), and a second stack or a CPU hog on the same two
/// cores would be an unannounced second fault. (Each test binary has its own lock; cargo runs
/// the binaries one after another.)
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}
