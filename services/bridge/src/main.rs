//! trms-bridge: the stack's telemetry over zenoh. It attaches to the stack like the logger
//! (a tool with polled subscribers and its own buffers: the plant never waits for it, its
//! overflow drops its own samples) and publishes under `<key_prefix>/<instance>/`:
//!
//! - `snapshot`: the monitor's whole view (JSON), `snapshot_hz` times a second;
//! - `health/<service>`: each service's health report (JSON), as it comes;
//! - `episode`: a safe-state episode when it begins and when it ends (JSON);
//! - `latency`: rolling and since-start percentiles every `latency_period_ms` (JSON);
//! - `measurement`, `estimate`, `command`: every `decimation`th tick's samples (their bytes).
//!
//! A dead network, a dead peer or a dead bridge changes nothing in the loop; the bridge
//! retries its session and zenoh reconnects to its peers.
//!
//! Exit codes: 0 end of run or SIGINT/SIGTERM, 2 bad configuration, 3 transport failure.

mod link;

use link::Link;
use std::path::PathBuf;
use std::time::Duration;
use trms_contract::bridge::{Key, Keys};
use trms_contract::samples::{CommandV2, EstimateV2, MeasurementV2};
use trms_contract::summary::BridgeSummary;
use trms_contract::topic::ServiceId;
use trms_runtime::clock::now_ns;
use trms_runtime::health::{Figures, HealthReporter};
use trms_runtime::heartbeat::Heartbeat;
use trms_runtime::service::{
    exit, fail, load, parse_args, stop_flag, stopped, write_report, OrExit,
};
use trms_watch::attach::{Found, Local, SampleRef};
use trms_watch::link::{encode_sample, sample_encoding, SessionSpec};
use trms_watch::safe::Change;
use trms_watch::watch::{Watch, WatchConfig};
use zenoh::bytes::Encoding;

#[derive(clap::Parser)]
struct Args {
    /// The stack's configuration (TOML: `trms config --stack` prints every key, `[bridge]`
    /// among them).
    #[arg(long)]
    config: PathBuf,
}

fn main() {
    std::process::exit(run());
}

/// What one poll hands to zenoh (kept between polls: no allocation per poll once warm).
#[derive(Default)]
struct Outbox {
    samples: Vec<(Key, Encoding, Vec<u8>)>,
    health: Vec<(ServiceId, Vec<u8>)>,
}

fn json(v: &impl serde::Serialize) -> Vec<u8> {
    // The views are plain data with string keys: serialising cannot fail.
    serde_json::to_vec(v).unwrap_or_default()
}

fn run() -> i32 {
    let a: Args = parse_args();
    let cfg = load(&a.config);
    if cfg.stack.transport.is_socket() {
        fail(
            exit::CONFIG,
            "the bridge attaches over iceoryx2 only (stack.transport is a socket)",
        );
    }
    // Never compete with the loop for a core; before zenoh starts its threads.
    if let Err(e) = trms_runtime::rt::background() {
        eprintln!("warning: {e}; nice 10 instead");
        // SAFETY: nice(2) only changes this process's scheduling weight.
        unsafe { nix::libc::nice(10) };
    }
    let found = Found {
        cfg: cfg.clone(),
        run_dir: Some(PathBuf::from(&cfg.stack.log_dir)),
    };
    let mut local = Local::attach(&found, "bridge").or_exit(exit::IPC);
    let mut health = HealthReporter::new(local.ports(), ServiceId::Bridge).or_exit(exit::IPC);
    let stop = stop_flag();
    let mut hb = Heartbeat::start();
    let b = &cfg.bridge;
    let keys = Keys::new(&b.key_prefix, &cfg.stack.instance);
    let mut link = Link::new(SessionSpec::of_bridge(b), keys);
    let mut watch = Watch::new(WatchConfig::from_stack(&cfg, true));
    hb.ready("attached to the stack");
    let poll = Duration::from_millis(b.poll_ms);
    let snapshot_ns = (1e9 / b.snapshot_hz) as u64;
    let latency_ns = b.latency_period_ms * 1_000_000;
    let (mut next_snapshot, mut next_latency) = (0, 0);
    let mut out = Outbox::default();
    let mut changes: Vec<Vec<u8>> = Vec::new();
    let mut episodes = 0u64;
    let code = loop {
        if stopped(&stop) {
            break exit::OK;
        }
        std::thread::sleep(poll);
        hb.progress();
        link.ensure(now_ns());
        let polled = local.poll(
            &mut watch,
            |s| collect(&mut out, s, b.decimation),
            |c| {
                episodes += u64::from(matches!(c, Change::Began(_)));
                let (Change::Began(e) | Change::Ended(e)) = c;
                changes.push(json(&e));
            },
        );
        if let Err(e) = polled {
            eprintln!("error: {e}");
            break exit::IPC;
        }
        send(&mut link, &mut out);
        for bytes in changes.drain(..) {
            link.put(Key::Episode, None, Encoding::APPLICATION_JSON, bytes);
        }
        let now = now_ns();
        if now >= next_latency {
            next_latency = now + latency_ns;
            let l = watch.latency(now);
            link.put(Key::Latency, None, Encoding::APPLICATION_JSON, json(&l));
        }
        let ended = watch.ended();
        if now >= next_snapshot || ended {
            next_snapshot = now + snapshot_ns;
            let s = watch.snapshot(now);
            link.put(Key::Snapshot, None, Encoding::APPLICATION_JSON, json(&s));
        }
        health.tick(Figures {
            processed: watch.measurement.received,
            last_seq: watch.last_measurement().map_or(0, |m| m.stamp.seq),
            deadline_misses: 0,
            missing: watch.measurement.missed + watch.estimate.missed + watch.command.missed,
        });
        if ended {
            break exit::OK;
        }
    };
    hb.stopping();
    let s = BridgeSummary {
        measurement: watch.measurement,
        estimate: watch.estimate,
        command: watch.command,
        health_reports: watch.health_reports,
        published: link.published,
        failed: link.failed,
        sessions: link.sessions,
        episodes,
    };
    write_report(&cfg.stack.log_dir, 0, &s, &[]);
    code
}

/// Keeps what the bridge forwards of one sample.
fn collect(out: &mut Outbox, s: SampleRef<'_>, decimation: u64) {
    let every = |seq: u64| seq.is_multiple_of(decimation);
    match s {
        SampleRef::Measurement(m) if every(m.stamp.seq) && !m.stamp.is_end_of_run() => {
            out.samples.push((
                Key::Measurement,
                sample_encoding::<MeasurementV2>(),
                encode_sample(m),
            ))
        }
        SampleRef::Estimate(e) if every(e.stamp.seq) && !e.stamp.is_end_of_run() => {
            out.samples.push((
                Key::Estimate,
                sample_encoding::<EstimateV2>(),
                encode_sample(e),
            ))
        }
        SampleRef::Command(c) if every(c.stamp.seq) && !c.stamp.is_end_of_run() => {
            out.samples.push((
                Key::Command,
                sample_encoding::<CommandV2>(),
                encode_sample(c),
            ))
        }
        SampleRef::Health(h) => out.health.push((h.service, json(h))),
        _ => {}
    }
}

fn send(link: &mut Link, out: &mut Outbox) {
    for (k, enc, bytes) in out.samples.drain(..) {
        link.put(k, None, enc, bytes);
    }
    for (s, bytes) in out.health.drain(..) {
        link.put(
            Key::Health,
            Some(s.name()),
            Encoding::APPLICATION_JSON,
            bytes,
        );
    }
}
