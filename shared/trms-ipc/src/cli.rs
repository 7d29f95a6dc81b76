//! What every service binary shares at its edge: arguments, configuration loading, the stop
//! flag set by SIGINT/SIGTERM, and writing its summary.

use crate::stack::StackConfig;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// Exit codes of the services (documented in the README).
pub mod exit {
    /// Ran to the end of the run, or stopped cleanly on SIGINT/SIGTERM.
    pub const OK: i32 = 0;
    /// Bad arguments or configuration: nothing was started.
    pub const CONFIG: i32 = 2;
    /// iceoryx2 ports could not be opened.
    pub const IPC: i32 = 3;
    /// Upstream fell silent for longer than the configured timeout.
    pub const UPSTREAM_TIMEOUT: i32 = 4;
}

pub fn load(path: &Path) -> Result<StackConfig, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read config {}: {e}", path.display()))?;
    StackConfig::from_toml_str(&text).map_err(|e| format!("bad config {}: {e}", path.display()))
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

pub fn stopped(f: &AtomicBool) -> bool {
    f.load(Ordering::Relaxed)
}

/// Writes `value` as pretty JSON to `dir/name`, creating `dir`.
pub fn write_summary(
    dir: &Path,
    name: &str,
    value: &impl serde::Serialize,
) -> Result<PathBuf, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
    let p = dir.join(name);
    let text = serde_json::to_string_pretty(value).map_err(|e| e.to_string())?;
    std::fs::write(&p, text + "\n").map_err(|e| format!("cannot write {}: {e}", p.display()))?;
    Ok(p)
}

/// Prints one line and exits with `code`.
pub fn fail(code: i32, msg: impl std::fmt::Display) -> ! {
    eprintln!("error: {msg}");
    std::process::exit(code)
}

/// Writes a service's summary and its histograms (`.hgrm`) into the run directory; failures
/// are warnings (a service never fails its run over a report).
pub fn write_report(
    dir: &str,
    summary_name: &str,
    summary: &impl serde::Serialize,
    hists: &[(&crate::timing::Latency, &str)],
) {
    let dir = Path::new(dir);
    if let Err(e) = write_summary(dir, summary_name, summary) {
        eprintln!("warning: {e}");
    }
    for (h, name) in hists {
        if let Err(e) = h.write_hgrm(&dir.join(name)) {
            eprintln!("warning: cannot write {}: {e}", dir.join(name).display());
        }
    }
}

/// The scenario named on a service's command line, on the configured model; a bad name or
/// parameter set ends the service with one line and exit code 2.
pub fn scenario(
    cfg: &StackConfig,
    name: &str,
) -> (trms_core::scenario::Scenario, trms_core::model::Model) {
    let n: trms_core::scenario::ScenarioName = name
        .parse()
        .unwrap_or_else(|e: String| fail(exit::CONFIG, e));
    let model = cfg.core.model().unwrap_or_else(|e| fail(exit::CONFIG, e));
    (trms_core::scenario::Scenario::new(n, &model), model)
}
