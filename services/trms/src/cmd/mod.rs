//! One module per subcommand.

pub mod bench;
pub mod inject;
pub mod log;
pub mod monitor;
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
