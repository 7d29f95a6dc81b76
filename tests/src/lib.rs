//! Helpers for the system tests: they run the project's binaries as a user would.
//!
//! The binaries are found next to the test executable's profile directory
//! (`target/<profile>/`), so the README's test command builds them first
//! (`cargo build --release --workspace --bins && cargo test --release --workspace`).

use std::path::PathBuf;
use std::process::{Command, Output};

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
