//! SIGTERM to the plant mid-run: it stops ticking, tells the others (end-of-run marker), and
//! every service exits 0 with its files written.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use trms_contract::summary::{LoggerSummary, PlantSummary};
use trms_system_tests::{bin, service_summary, shm_entries, Scratch};

struct Kill(Vec<Child>);
impl Drop for Kill {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

#[test]
fn sigterm_stops_the_stack_cleanly() {
    let dir = Scratch::new("sigterm");
    let pid = std::process::id();
    let prefix = format!("trmsterm{pid}_");
    let cfg = dir.path("stack.toml");
    std::fs::write(
        &cfg,
        format!("[stack]\ninstance = \"term{pid}\"\niceoryx_prefix = \"{prefix}\"\nmode = \"realtime\"\nlog_dir = \"{}\"\n", dir.0.join("run").display()),
    )
    .unwrap();
    let c = cfg.to_str().unwrap();
    let spawn = |name: &str, extra: &[&str]| {
        Command::new(bin(name))
            .args(["--config", c])
            .args(extra)
            .stdin(Stdio::null())
            .spawn()
            .unwrap()
    };
    let mut kids = Kill(vec![
        spawn("trms-logger", &[]),
        spawn("trms-controller", &["--scenario", "sine"]),
        spawn("trms-observer", &[]),
        spawn("trms-plant", &["--scenario", "sine", "--duration", "30"]),
    ]);
    std::thread::sleep(Duration::from_millis(1500));
    let plant_pid = kids.0[3].id().to_string();
    assert!(Command::new("kill")
        .args(["-TERM", &plant_pid])
        .status()
        .unwrap()
        .success());
    let start = Instant::now();
    let mut codes = Vec::new();
    for k in &mut kids.0 {
        loop {
            if let Some(st) = k.try_wait().unwrap() {
                codes.push(st.code());
                break;
            }
            assert!(
                start.elapsed() < Duration::from_secs(10),
                "a service did not stop after SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }
    kids.0.clear();
    assert_eq!(
        codes,
        vec![Some(0); 4],
        "exit codes (logger, controller, observer, plant)"
    );
    let plant: PlantSummary = service_summary(&dir.0.join("run"));
    assert!(
        plant.ticks > 100 && plant.ticks < 30_000,
        "the plant stopped early: {} ticks",
        plant.ticks
    );
    let logger: LoggerSummary = service_summary(&dir.0.join("run"));
    assert!(
        logger.rows + logger.incomplete_ticks + 1 >= plant.ticks,
        "{logger:?}"
    );
    // Nothing of this run left in shared memory once the nodes are gone.
    let mut ice = iceoryx2::config::Config::default();
    {
        use iceoryx2::prelude::{FileName, SemanticString};
        ice.global.prefix = FileName::new(prefix.as_bytes()).unwrap();
    }
    trms_runtime::transport::remove_leftovers(&ice);
    assert_eq!(shm_entries(&prefix), Vec::<String>::new());
}
