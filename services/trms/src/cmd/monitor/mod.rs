//! `trms monitor`: a running stack, live, read-only. Local (attached like the logger, found
//! by its run directory or its configuration) or remote (through a bridge over zenoh). The
//! terminal UI lives in [`tui`]; `--once` and `--json` print the
//! [`Snapshot`](trms_contract::monitor::Snapshot) instead.
//!
//!     trms monitor --run runs/square-realtime-1234     a stack of `trms run`
//!     trms monitor                                      the systemd stack (/etc/trms/stack.toml)
//!     trms monitor --zenoh tcp/lab-pc:7447              through the bridge
//!     trms monitor --run DIR --once --json              one snapshot, then exit

mod feed;
mod text;
mod tui;

use anyhow::bail;
use clap::Args;
use feed::Feed;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use trms_watch::attach::Where;

/// The systemd units' configuration.
pub const SYSTEM_CONFIG: &str = "/etc/trms/stack.toml";

#[derive(Args)]
pub struct MonitorArgs {
    /// A run directory of `trms run` (its stack.toml and pids.json).
    #[arg(long, conflicts_with_all = ["config", "zenoh"])]
    run: Option<PathBuf>,
    /// The stack configuration the services run with [default: /etc/trms/stack.toml].
    #[arg(long, conflicts_with = "zenoh")]
    config: Option<PathBuf>,
    /// A remote stack, through its bridge at this zenoh endpoint (e.g. tcp/10.0.0.5:7447).
    #[arg(long, value_name = "ENDPOINT")]
    zenoh: Option<String>,
    /// With --zenoh: the bridge's key prefix.
    #[arg(long, default_value = "trms", requires = "zenoh")]
    key_prefix: String,
    /// With --zenoh: the instance to follow (default: the first that sends a snapshot).
    #[arg(long, requires = "zenoh")]
    instance: Option<String>,
    /// Print one snapshot and exit.
    #[arg(long)]
    once: bool,
    /// Print snapshots as JSON (with --once: one; else one line per snapshot until stopped).
    #[arg(long)]
    json: bool,
    /// Seconds of samples a local --once gathers before its snapshot.
    #[arg(long, default_value_t = 1.0, value_name = "S")]
    gather: f64,
}

pub fn run(a: MonitorArgs) -> anyhow::Result<()> {
    if !(a.gather.is_finite() && a.gather > 0.0 && a.gather <= 60.0) {
        bail!("--gather must be in (0, 60] s, got {}", a.gather);
    }
    if let Some(e) = &a.zenoh {
        trms_contract::bridge::check_endpoint(e).map_err(|r| anyhow::anyhow!("--zenoh: {r}"))?;
    }
    // Before the first thread (zenoh's, iceoryx2's): a monitor never competes with the loop.
    if let Err(e) = trms_runtime::rt::background() {
        eprintln!("warning: {e}; the monitor runs at its normal priority");
    }
    let mut feed = open(&a)?;
    match (a.once, a.json) {
        (true, json) => once(&mut feed, json, Duration::from_secs_f64(a.gather)),
        (false, true) => stream(&mut feed),
        (false, false) => tui::run(&mut feed),
    }
}

fn open(a: &MonitorArgs) -> anyhow::Result<Feed> {
    if let Some(e) = &a.zenoh {
        return Feed::remote(e, &a.key_prefix, a.instance.as_deref());
    }
    let w = match (&a.run, &a.config) {
        (Some(r), _) => Where::Run(r.clone()),
        (None, Some(c)) => Where::Config(c.clone()),
        (None, None) => Where::Config(PathBuf::from(SYSTEM_CONFIG)),
    };
    Feed::local(&w)
}

/// How long `--once` waits for the first measurement (local) or snapshot (remote).
const FIRST_WAIT: Duration = Duration::from_secs(5);

fn once(feed: &mut Feed, json: bool, gather: Duration) -> anyhow::Result<()> {
    let t0 = Instant::now();
    loop {
        feed.poll(Duration::from_millis(20))?;
        let have = feed.has_data();
        if have && (feed.is_remote() || t0.elapsed() >= gather) {
            break;
        }
        if !have && t0.elapsed() > FIRST_WAIT {
            bail!("{}", feed.no_data_reason(FIRST_WAIT));
        }
        if feed.ended() {
            break;
        }
    }
    let s = feed.snapshot().expect("data");
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&feed.with_remote_fields(&s))?
        );
    } else {
        print!("{}", text::render(&s, feed.source()));
    }
    Ok(())
}

/// One JSON line per snapshot (10 a second locally; as they come remotely) until
/// SIGINT/SIGTERM/SIGHUP or the end of the run.
fn stream(feed: &mut Feed) -> anyhow::Result<()> {
    use std::io::Write;
    let stop = trms_runtime::service::stop_flag();
    trms_runtime::service::hangup_stops(&stop);
    let mut out = std::io::stdout().lock();
    let mut next = Instant::now();
    while !trms_runtime::service::stopped(&stop) {
        let fresh = feed.poll(Duration::from_millis(20))?;
        let due = if feed.is_remote() {
            fresh
        } else {
            Instant::now() >= next
        };
        if due && feed.has_data() {
            next = Instant::now() + Duration::from_millis(100);
            let s = feed.snapshot().expect("data");
            // A closed pipe (`| head`) ends the stream quietly.
            if writeln!(
                out,
                "{}",
                serde_json::to_string(&feed.with_remote_fields(&s))?
            )
            .is_err()
            {
                break;
            }
            if s.ended {
                break;
            }
        }
    }
    Ok(())
}
