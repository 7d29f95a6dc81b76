//! One module per subcommand.

pub mod bench;
pub mod inject;
pub mod log;
pub mod monitor;
pub mod replay;
pub mod rig;
pub mod robust;
pub mod run;
pub mod sim;
pub mod tables;
pub mod tune;

use anyhow::Context;

use std::path::Path;
use trms_core::config::Config;

/// Loads and validates a configuration file, or the built-in defaults.
pub fn load_config(path: Option<&Path>) -> anyhow::Result<Config> {
    match path {
        None => Ok(Config::default()),
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read config {}", p.display()))?;
            Config::from_toml_str(&text).with_context(|| format!("bad config {}", p.display()))
        }
    }
}

/// `f` over `items` on all cores (scoped threads taking items in turn); results in order.
pub fn par_map<T: Sync, R: Send>(items: &[T], f: impl Fn(&T) -> R + Sync) -> Vec<R> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Mutex;
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .min(items.len().max(1));
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<Option<R>>> = Mutex::new((0..items.len()).map(|_| None).collect());
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(item) = items.get(i) else { break };
                let r = f(item);
                out.lock().expect("no panics while held")[i] = Some(r);
            });
        }
    });
    out.into_inner()
        .expect("no panics while held")
        .into_iter()
        .map(|r| r.expect("every item ran"))
        .collect()
}
