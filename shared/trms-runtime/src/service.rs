//! What every service binary shares at its edge: its exit codes, the stop flag set by
//! SIGINT/SIGTERM, one-line errors (also for bad arguments), and writing its report.

use crate::latency::Latency;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use trms_contract::stack::StackConfig;
use trms_contract::summary::{self, ServiceSummary};

/// Exit codes of the services (documented in docs/architecture.md).
pub mod exit {
    /// Ran to the end of the run, or stopped cleanly on SIGINT/SIGTERM.
    pub const OK: i32 = 0;
    /// Bad arguments or configuration: nothing was started (systemd does not restart it).
    pub const CONFIG: i32 = 2;
    /// The transport's ports could not be opened or failed.
    pub const IPC: i32 = 3;
    /// Upstream fell silent for longer than the stage's timeout.
    pub const UPSTREAM_TIMEOUT: i32 = 4;
}

/// A flag that SIGINT and SIGTERM set; the loops poll it between ticks.
pub fn stop_flag() -> Arc<AtomicBool> {
    let f = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        // Registration fails only for forbidden signals, which these are not.
        let _ = signal_hook::flag::register(sig, Arc::clone(&f));
    }
    f
}

/// For a tool run from a terminal (the monitor): SIGHUP sets `f` too, so a terminal or an SSH
/// session that goes away stops it cleanly, its iceoryx2 node removed, instead of killing it
/// with its node left under the stack's prefix. The services keep SIGHUP's default.
pub fn hangup_stops(f: &Arc<AtomicBool>) {
    // Registration fails only for forbidden signals, which SIGHUP is not.
    let _ = signal_hook::flag::register(signal_hook::consts::SIGHUP, Arc::clone(f));
}

pub fn stopped(f: &AtomicBool) -> bool {
    f.load(Ordering::Relaxed)
}

/// Prints one line and exits with `code`.
pub fn fail(code: i32, msg: impl std::fmt::Display) -> ! {
    eprintln!("error: {msg}");
    std::process::exit(code)
}

/// Folds an error's text (and its causes') into one line.
pub fn one_line(msg: &str) -> String {
    let parts: Vec<&str> = msg
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with("For more information"))
        .collect();
    parts.join("; ")
}

/// Parses the command line; a usage error is one line and exit code 2 (help and version
/// print as usual).
pub fn parse_args<A: clap::Parser>() -> A {
    A::try_parse().unwrap_or_else(|e| {
        use clap::error::ErrorKind;
        if matches!(e.kind(), ErrorKind::DisplayHelp | ErrorKind::DisplayVersion) {
            let _ = e.print();
            std::process::exit(0);
        }
        eprintln!("{}", one_line(&e.render().to_string()));
        std::process::exit(exit::CONFIG)
    })
}

/// The stack configuration named on the command line; unusable: one line, exit code 2.
pub fn load(path: &Path) -> StackConfig {
    StackConfig::load(path).unwrap_or_else(|e| fail(exit::CONFIG, e))
}

/// Writes a service's summary and its histograms (`.hgrm`) into the run directory; failures
/// are warnings (a service never fails its run over a report).
pub fn write_report<S: ServiceSummary>(dir: &str, segment: u32, s: &S, hists: &[(&Latency, &str)]) {
    let dir = Path::new(dir);
    if let Err(e) = summary::write(dir, segment, s) {
        eprintln!("warning: {e}");
    }
    for (h, name) in hists {
        let p = dir.join(format!("{name}.hgrm"));
        if let Err(e) = h.write_hgrm(&p) {
            eprintln!("warning: cannot write {}: {e}", p.display());
        }
    }
}

/// `result.or_exit(code)`: the value, or one line on stderr and exit with `code`.
pub trait OrExit<T> {
    fn or_exit(self, code: i32) -> T;
}

impl<T, E: std::fmt::Display> OrExit<T> for Result<T, E> {
    fn or_exit(self, code: i32) -> T {
        self.unwrap_or_else(|e| fail(code, e))
    }
}

#[cfg(test)]
mod tests {
    use super::one_line;

    #[test]
    fn clap_errors_fold_into_one_line() {
        let text = "error: invalid value 'lqr' for '--controller <CONTROLLER>'\n  [possible values: smdo-smc, pid, smc]\n\nFor more information, try '--help'.\n";
        assert_eq!(
            one_line(text),
            "error: invalid value 'lqr' for '--controller <CONTROLLER>'; [possible values: smdo-smc, pid, smc]"
        );
    }
}
