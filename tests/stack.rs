//! The four-process stack over iceoryx2, end to end: the shared-memory loop must reproduce the
//! in-process simulation bit for bit, and leave nothing behind in shared memory.

use trms_system_tests::{run_prefix, serial, shm_entries, trms, RunSummary, Scratch};

fn stderr(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Runs `trms run` and the same scenario with `trms sim`; returns (run summary, run csv, sim csv).
fn run_and_sim(
    dir: &Scratch,
    mode: &str,
    scenario: &str,
    seconds: &str,
) -> (RunSummary, Vec<String>, Vec<String>) {
    let run_dir = dir.path("run");
    let o = trms(&[
        "run",
        "--scenario",
        scenario,
        "--mode",
        mode,
        "--duration",
        seconds,
        "--out",
        run_dir.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "trms run failed: {}", stderr(&o));
    let summary: RunSummary = serde_json::from_slice(&o.stdout).expect("the run's summary");
    let sim_dir = dir.path("sim");
    let o = trms(&[
        "sim",
        "--scenario",
        scenario,
        "--duration",
        seconds,
        "--out",
        sim_dir.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines = |p: std::path::PathBuf| {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .map(String::from)
            .collect::<Vec<_>>()
    };
    (
        summary,
        lines(run_dir.join("trajectory.csv")),
        lines(sim_dir.join("trajectory.csv")),
    )
}

#[test]
fn lockstep_run_reproduces_the_simulation_bit_for_bit() {
    let _one = serial();
    let dir = Scratch::new("lockstep");
    // 4 s: past the observer's 3 s start phase, so its switch to the steady gains is compared.
    let (s, run, sim) = run_and_sim(&dir, "lockstep", "square", "4");
    assert_eq!(s.cycles, 4001);
    assert_eq!(s.plant.missing_commands, 0, "{s:?}");
    assert_eq!(s.logger.missed, 0);
    assert_eq!(run.len(), sim.len());
    for (i, (a, b)) in run.iter().zip(&sim).enumerate() {
        assert_eq!(a, b, "line {} differs", i + 1);
    }
    // The binary sample log holds every sample of every topic, readable with `trms log`.
    let log = trms(&[
        "log",
        dir.path("run").join("samples.bin").to_str().unwrap(),
        "--json",
    ]);
    assert!(log.status.success(), "{}", stderr(&log));
    let rep: serde_json::Value = serde_json::from_slice(&log.stdout).unwrap();
    for t in ["measurement", "estimate", "command"] {
        assert_eq!(rep[t]["missing"], 0, "{rep}");
        assert_eq!(rep[t]["last_seq"], 4000, "{rep}");
    }
    assert_eq!(rep["corrupt"], 0);
    // Every service reported its health at least once.
    let health = std::fs::read_to_string(dir.path("run").join("health.csv")).unwrap();
    for svc in ["plant", "observer", "controller", "logger"] {
        assert!(
            health.lines().any(|l| l.split(',').nth(1) == Some(svc)),
            "no health from {svc}: {health}"
        );
    }
    for f in [
        "e2e.hgrm",
        "observer-compute.hgrm",
        "levant-compute.hgrm",
        "controller-compute.hgrm",
        "latency.png",
        "angles.png",
    ] {
        assert!(dir.path("run").join(f).exists(), "{f} missing");
    }
    // Latency figures are present and plausible (not asserted against a maximum: noisy VM).
    let l = &s.latency_us;
    for (k, h) in [
        ("e2e", &l.e2e),
        ("observer_compute", &l.observer_compute),
        ("levant_compute", &l.levant_compute),
        ("controller_compute", &l.controller_compute),
    ] {
        assert!(h.count > 2900, "{k}: {h:?}");
    }
}

#[test]
fn realtime_run_matches_the_simulation_up_to_its_first_missed_command() {
    let _one = serial();
    let dir = Scratch::new("realtime");
    let (s, run, sim) = run_and_sim(&dir, "realtime", "sine", "4");
    assert_eq!(s.cycles, 4001);
    assert_eq!(run.len(), sim.len(), "the logger wrote every tick");
    // With no command missed, the run is the simulation to the last bit; a missed command
    // (the VM stalls for milliseconds at times) changes what the plant applies from then on.
    let first_missing = s.plant.first_missing_seq;
    let identical_until = first_missing.map_or(run.len(), |k| (k as usize + 2).min(run.len()));
    for i in 0..identical_until {
        assert_eq!(
            run[i],
            sim[i],
            "line {} differs (first missed command: {first_missing:?})",
            i + 1
        );
    }
    assert!(s.latency_us.wake.count >= 3000);
    // The logger's per-second histograms hold every tick's chain latency and every command
    // the plant took (each measurement carries the previous tick's e2e), second by second.
    let per_tag = interval_counts(&dir.path("run").join(trms_contract::run::INTERVALS_FILE));
    assert_eq!(per_tag["chain"], (s.cycles, 5), "{per_tag:?}");
    assert_eq!(per_tag["e2e"], (s.latency_us.e2e.count, 4), "{per_tag:?}");
}

/// Per tag of an interval log: (values over all its intervals, intervals).
fn interval_counts(path: &std::path::Path) -> std::collections::BTreeMap<String, (u64, u64)> {
    use base64::Engine;
    use hdrhistogram::serialization::interval_log::{IntervalLogIterator, LogEntry};
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut per_tag = std::collections::BTreeMap::new();
    for entry in IntervalLogIterator::new(&bytes) {
        let LogEntry::Interval(i) = entry.expect("an interval log") else {
            continue;
        };
        let raw = base64::engine::general_purpose::STANDARD
            .decode(i.encoded_histogram())
            .expect("base64");
        let h: hdrhistogram::Histogram<u64> = hdrhistogram::serialization::Deserializer::new()
            .deserialize(&mut raw.as_slice())
            .expect("a histogram");
        let tag = i.tag().map_or("", |t| t.as_str()).to_string();
        let e: &mut (u64, u64) = per_tag.entry(tag).or_default();
        *e = (e.0 + h.len(), e.1 + 1);
    }
    per_tag
}

#[test]
fn a_run_leaves_nothing_in_shared_memory() {
    let _one = serial();
    let dir = Scratch::new("cleanup");
    let out = dir.path("run");
    let o = trms(&[
        "run",
        "--scenario",
        "exp-load",
        "--mode",
        "lockstep",
        "--duration",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let prefix = run_prefix(&out);
    assert!(prefix.starts_with("trms"), "{prefix}");
    assert_eq!(shm_entries(&prefix), Vec::<String>::new());
}

#[test]
fn run_rejects_bad_input_before_starting() {
    let dir = Scratch::new("runbad");
    let bad = dir.path("bad.toml");
    std::fs::write(&bad, "[stack]\nmode = \"warp\"\n").unwrap();
    let o = trms(&[
        "run",
        "--scenario",
        "square",
        "--config",
        bad.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = stderr(&o);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("warp"), "{err}");
    let o = trms(&["run", "--scenario", "nope"]);
    assert!(!o.status.success() && stderr(&o).contains("invalid value 'nope'"));
}
