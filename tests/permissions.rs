//! Who may touch the loop: the stack's shared memory and event sockets belong to the user
//! that runs it (mode 0600/0700), so another, unprivileged user can neither read its samples
//! (a monitor), nor publish commands (a rogue publisher), nor signal its services; the plant's
//! counters show that nothing of theirs reached it. Needs root (to become that other user,
//! `nobody`); without root the test says it is skipped.

use std::os::unix::fs::PermissionsExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};
use trms_system_tests::{
    bin, finish_run, run_prefix, serial, shm_entries, start_run, trms, Scratch,
};

/// `nobody` on Debian (and most distributions).
const NOBODY: u32 = 65534;

fn as_nobody(program: &Path, args: &[&str]) -> Output {
    Command::new(program)
        .args(args)
        .uid(NOBODY)
        .gid(NOBODY)
        .env_clear()
        .env("HOME", "/nonexistent")
        .env("PATH", "/usr/bin:/bin")
        .stdin(Stdio::null())
        .output()
        .expect("run as nobody")
}

/// The `trms` binary where `nobody` may execute it (the build tree may not be reachable).
fn trms_for_nobody(dir: &Scratch) -> PathBuf {
    let b = dir.path("bin");
    std::fs::create_dir_all(&b).unwrap();
    std::fs::set_permissions(&b, std::fs::Permissions::from_mode(0o755)).unwrap();
    let t = b.join("trms");
    std::fs::copy(bin("trms"), &t).unwrap();
    std::fs::set_permissions(&t, std::fs::Permissions::from_mode(0o755)).unwrap();
    t
}

/// Makes the run directory and its small files readable by everyone, so that what refuses
/// the other user is the stack's own IPC, not the run directory's mode.
fn open_run_dir(run: &Path) {
    let mut p = run.to_path_buf();
    loop {
        let m = std::fs::metadata(&p).unwrap().permissions().mode();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(m | 0o755)).unwrap();
        if !p.pop() || p.as_os_str().is_empty() || p == Path::new("/") {
            break;
        }
    }
    for f in ["stack.toml", "pids.json"] {
        let _ = std::fs::set_permissions(run.join(f), std::fs::Permissions::from_mode(0o644));
    }
}

fn one_line_refusal(what: &str, o: &Output, because: &str) {
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(because), "{what}: {err}");
    assert!(
        !o.status.success(),
        "{what} succeeded as nobody: {}",
        String::from_utf8_lossy(&o.stdout)
    );
    assert_eq!(err.trim().lines().count(), 1, "{what}: {err}");
    assert!(!err.contains("panicked"), "{what}: {err}");
}

#[test]
fn another_user_can_neither_watch_nor_command_nor_signal_the_stack() {
    if !nix::unistd::Uid::effective().is_root() {
        eprintln!("skipped: needs root to run a second, unprivileged user");
        return;
    }
    let _one = serial();
    let dir = Scratch::new("permissions");
    let run = dir.path("run");
    let g = start_run(&run, "stabilize", "12", None);
    let run_s = run.to_str().unwrap();
    // The owner attaches (so the stack is up and attachable at all).
    let t0 = Instant::now();
    while !trms(&["monitor", "--run", run_s, "--once", "--json"])
        .status
        .success()
    {
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "the stack never came up"
        );
        std::thread::sleep(Duration::from_millis(200));
    }
    open_run_dir(&run);
    let t = trms_for_nobody(&dir);
    // Every shared-memory segment of the stack: owner only.
    let prefix = run_prefix(&run);
    let segments: Vec<String> = std::fs::read_dir("/dev/shm")
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(&prefix))
        .collect();
    assert!(
        !segments.is_empty(),
        "no shared memory of the stack under /dev/shm"
    );
    for s in &segments {
        let p = Path::new("/dev/shm").join(s);
        let mode = std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode & 0o077, 0, "{s} is {mode:o}: readable by others");
        let o = as_nobody(Path::new("cat"), &[p.to_str().unwrap()]);
        assert!(!o.status.success(), "nobody read {s}");
    }
    let owner = "belongs to uid 0";
    one_line_refusal(
        "monitor",
        &as_nobody(&t, &["monitor", "--run", run_s, "--once", "--json"]),
        owner,
    );
    for kind in ["nan", "out-of-range", "stale"] {
        let o = as_nobody(
            &t,
            &[
                "inject",
                "rogue-command",
                kind,
                "--count",
                "200",
                "--run",
                run_s,
            ],
        );
        one_line_refusal(&format!("rogue {kind}"), &o, owner);
    }
    for svc in ["plant", "observer", "controller", "logger"] {
        let o = as_nobody(&t, &["inject", "kill", svc, "--run", run_s]);
        one_line_refusal(&format!("kill {svc}"), &o, "EPERM");
        let o = as_nobody(&t, &["inject", "stop", svc, "--for", "500", "--run", run_s]);
        one_line_refusal(&format!("stop {svc}"), &o, "EPERM");
    }
    let s = finish_run(g);
    // Nothing of nobody's reached the plant: none of their 400 NaN and out-of-range commands
    // (each would count as invalid), and no command on the topic but the controller's (the
    // logger records every one; the plant's stale count cannot tell: its own controller,
    // late on a stalling VM, sent 50-228 stale ones in single runs), no restart.
    let f = &s.faults;
    assert_eq!(f.invalid_commands_rejected, 0, "{f:?}");
    assert_eq!(foreign_commands(&run.join("samples.bin")), 0);
    assert_eq!(f.invalid_commands_applied, 0);
    assert!(f.restarts.values().all(|n| *n == 0), "{:?}", f.restarts);
    assert!(
        shm_entries(&prefix).is_empty(),
        "{:?}",
        shm_entries(&prefix)
    );
}

/// Commands in the run's sample log that the stack's controller did not compute.
fn foreign_commands(log: &Path) -> u64 {
    let file = std::fs::File::open(log).unwrap();
    let mut foreign = 0;
    let mut commands = 0;
    trms_contract::binlog::read_all(std::io::BufReader::new(file), |f| {
        if let trms_contract::binlog::Frame::Command(c) = f {
            commands += 1;
            foreign += u64::from(!c.stamp.is_end_of_run() && !c.from_controller());
        }
    })
    .unwrap();
    assert!(
        commands > 1000,
        "the log holds the run's commands: {commands}"
    );
    foreign
}
