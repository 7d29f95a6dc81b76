//! The stack's configuration: one TOML file holding the core's run configuration (plant,
//! observer, controller, ... sections, see `trms config`) and a `[stack]` section for the
//! processes. Validated before anything starts.

use serde::{Deserialize, Serialize};
use thiserror::Error;
use trms_core::config::{Config, ConfigError};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Ticks at the configured rate on absolute time.
    #[default]
    Realtime,
    /// The next tick as soon as this tick's command has arrived (fast tests, throughput).
    Lockstep,
}

/// How the observer and controller wait for their input. A measured choice: on 2 cores a
/// spinning process steals the core the next stage needs (see the architecture notes).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Wait {
    /// Block on the event (no CPU while idle).
    #[default]
    Block,
    /// Poll the subscriber without sleeping.
    Spin,
    /// Poll for `spin_us`, then block.
    Hybrid,
}

/// Deadline budget of each stage, us.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Deadlines {
    /// Command arrival at the plant after the tick's scheduled time: the loop's deadline.
    pub e2e: u64,
    /// Plant wake-up lateness.
    pub wake: u64,
    /// Each hop's publish-to-receive.
    pub hop: u64,
    /// Observer step, Levant differentiators, controller step.
    pub observer: u64,
    pub levant: u64,
    pub controller: u64,
}

impl Default for Deadlines {
    fn default() -> Self {
        Self {
            e2e: 1000,
            wake: 500,
            hop: 300,
            observer: 20,
            levant: 5,
            controller: 20,
        }
    }
}

/// Restart policy for crashed services (`trms run`; the systemd units use the same limits).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Supervision {
    /// Restarts allowed per service within `window_s`; one more ends the run.
    pub max_restarts: u32,
    pub window_s: u64,
    /// Pause before a restart, ms.
    pub backoff_ms: u64,
}

impl Default for Supervision {
    fn default() -> Self {
        Self {
            max_restarts: 20,
            window_s: 60,
            backoff_ms: 20,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StackSection {
    /// Instance name: prefixes every service name, so stacks can run side by side.
    pub instance: String,
    /// iceoryx2 file prefix (isolation between runs and deployments).
    pub iceoryx_prefix: String,
    /// iceoryx2 root path (empty: the one of `iceoryx_config`, else iceoryx2's default).
    pub iceoryx_root: String,
    /// An iceoryx2 configuration file (iceoryx2's own TOML format) to start from; empty:
    /// iceoryx2's built-in defaults. `iceoryx_prefix` and a non-empty `iceoryx_root` override
    /// its prefix and root path, so the stack's isolation never depends on that file.
    pub iceoryx_config: String,
    pub mode: Mode,
    /// Waiting strategy of the observer and controller.
    pub wait: Wait,
    /// Spin phase of the hybrid strategy, us.
    pub spin_us: u64,
    /// Lockstep: how long the plant waits for a command before counting it missing, ms.
    pub lockstep_timeout_ms: u64,
    /// Consecutive ticks without a valid command before the plant enters its safe state.
    pub max_missed_commands: u32,
    /// Slew rate back from the safe state to fresh commands, duty per s.
    pub safe_ramp_per_s: f64,
    /// Slew rate of the rotors to zero in the safe state, duty per s.
    pub safe_ramp_down_per_s: f64,
    /// Deadline budgets per stage, us; each histogram counts the samples over its budget.
    pub deadlines_us: Deadlines,
    /// Real-time priority of the loop thread (1-99); 0 keeps SCHED_OTHER.
    pub rt_priority: u8,
    /// CPU to pin the loop thread to (-1: no pinning).
    pub cpu: i32,
    /// Directory of the run's logs.
    pub log_dir: String,
    /// Disk budget of the logger's data files, MB (0: unlimited). Past it, writes fail as
    /// on a full disk: the logger counts what it could not write and never slows the loop.
    pub log_quota_mb: f64,
    pub supervision: Supervision,
    pub io_faults: IoFaults,
    /// The plant starts ticking once this many subscribers read measurements (observer and
    /// logger: 2), or after 10 s with a warning.
    pub wait_for_subscribers: usize,
}

impl Default for StackSection {
    fn default() -> Self {
        Self {
            instance: "trms".into(),
            iceoryx_prefix: "trms_".into(),
            iceoryx_root: String::new(),
            iceoryx_config: String::new(),
            mode: Mode::Realtime,
            wait: Wait::Block,
            spin_us: 50,
            lockstep_timeout_ms: 1000,
            max_missed_commands: 3,
            // 2 duty/s was measured to delay recovery after a controller restart by up to
            // 1.5-3.2 s in 1 of ~14 episodes (the beam falls while the duty climbs back);
            // 5 duty/s gave 0 s in all 33 episodes of three 10-kill runs (2026-12-13).
            safe_ramp_per_s: 5.0,
            safe_ramp_down_per_s: 5.0,
            deadlines_us: Deadlines::default(),
            rt_priority: 0,
            cpu: -1,
            log_dir: "runs/stack".into(),
            log_quota_mb: 0.0,
            supervision: Supervision::default(),
            io_faults: IoFaults::default(),
            wait_for_subscribers: 2,
        }
    }
}

/// Simulated I/O failures of the plant's rig boundary: windows `[from_s, until_s)` of run
/// time (tick k at k dt) in which sensor reads or actuator writes fail. Empty: none. For
/// fault-injection tests and for rehearsing a rig's failure handling.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IoFaults {
    pub read_failures: Vec<[f64; 2]>,
    pub write_failures: Vec<[f64; 2]>,
}

impl IoFaults {
    fn within(w: &[[f64; 2]], t: f64) -> bool {
        // A few windows at most: a linear scan, no allocation.
        w.iter().any(|[a, b]| t >= *a - 1e-9 && t < *b - 1e-9)
    }
    pub fn read_fails_at(&self, t_s: f64) -> bool {
        Self::within(&self.read_failures, t_s)
    }
    pub fn write_fails_at(&self, t_s: f64) -> bool {
        Self::within(&self.write_failures, t_s)
    }
}

#[derive(Debug, Clone)]
pub struct StackConfig {
    pub stack: StackSection,
    pub core: Config,
}

#[derive(Debug, Error)]
pub enum StackConfigError {
    #[error("{0}")]
    Parse(String),
    #[error(transparent)]
    Core(#[from] ConfigError),
    #[error("stack.{0}")]
    Invalid(String),
}

impl StackConfig {
    pub fn from_toml_str(s: &str) -> Result<Self, StackConfigError> {
        let mut table: toml::Table = toml::from_str(s)
            .map_err(|e| StackConfigError::Parse(e.message().trim().replace('\n', "; ")))?;
        let stack = match table.remove("stack") {
            Some(v) => StackSection::deserialize(v)
                .map_err(|e| StackConfigError::Parse(format!("[stack]: {}", e.message())))?,
            None => StackSection::default(),
        };
        let core = Config::from_toml_str(
            &toml::to_string(&table).map_err(|e| StackConfigError::Parse(e.to_string()))?,
        )?;
        let c = StackConfig { stack, core };
        c.validate()?;
        Ok(c)
    }

    pub fn to_toml_string(&self) -> String {
        let mut t: toml::Table =
            toml::from_str(&self.core.to_toml_string()).expect("core config serialises");
        t.insert(
            "stack".into(),
            toml::Value::try_from(&self.stack).expect("stack serialises"),
        );
        toml::to_string(&t).expect("serialises")
    }

    pub fn validate(&self) -> Result<(), StackConfigError> {
        let s = &self.stack;
        let ok_name = |x: &str| {
            !x.is_empty()
                && x.chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        };
        if !ok_name(&s.instance) {
            return Err(StackConfigError::Invalid(format!(
                "instance: `{}` must be non-empty [A-Za-z0-9_-]",
                s.instance
            )));
        }
        if !ok_name(&s.iceoryx_prefix) {
            return Err(StackConfigError::Invalid(format!(
                "iceoryx_prefix: `{}` must be non-empty [A-Za-z0-9_-]",
                s.iceoryx_prefix
            )));
        }
        let d = &s.deadlines_us;
        if [d.e2e, d.wake, d.hop, d.observer, d.levant, d.controller].contains(&0) {
            return Err(StackConfigError::Invalid(
                "deadlines_us: every budget must be positive".into(),
            ));
        }
        if s.lockstep_timeout_ms == 0 || s.max_missed_commands == 0 {
            return Err(StackConfigError::Invalid(
                "lockstep_timeout_ms and max_missed_commands must be positive".into(),
            ));
        }
        for (name, rate) in [
            ("safe_ramp_per_s", s.safe_ramp_per_s),
            ("safe_ramp_down_per_s", s.safe_ramp_down_per_s),
        ] {
            if !(rate.is_finite() && rate > 0.0) {
                return Err(StackConfigError::Invalid(format!(
                    "{name}: must be positive, got {rate}"
                )));
            }
        }
        if s.rt_priority > 99 {
            return Err(StackConfigError::Invalid(format!(
                "rt_priority: {} is above 99",
                s.rt_priority
            )));
        }
        if !(s.log_quota_mb.is_finite() && s.log_quota_mb >= 0.0) {
            return Err(StackConfigError::Invalid(format!(
                "log_quota_mb: {} must be 0 (unlimited) or positive",
                s.log_quota_mb
            )));
        }
        for w in s
            .io_faults
            .read_failures
            .iter()
            .chain(&s.io_faults.write_failures)
        {
            if !(w[0].is_finite() && w[1].is_finite() && w[0] >= 0.0 && w[1] > w[0]) {
                return Err(StackConfigError::Invalid(format!(
                    "io_faults: window {w:?} must be [from_s, until_s] with 0 <= from < until"
                )));
            }
        }
        // A named iceoryx2 file must exist and parse now, not when the first service starts.
        self.iceoryx()?;
        Ok(())
    }

    /// The iceoryx2 configuration of this stack: its own prefix (and root path).
    pub fn iceoryx(&self) -> Result<iceoryx2::config::Config, StackConfigError> {
        use iceoryx2::prelude::{FileName, FilePath, Path, SemanticString};
        let mut c = if self.stack.iceoryx_config.is_empty() {
            iceoryx2::config::Config::default()
        } else {
            let f = &self.stack.iceoryx_config;
            let fp = FilePath::new(f.as_bytes())
                .map_err(|e| StackConfigError::Invalid(format!("iceoryx_config `{f}`: {e:?}")))?;
            iceoryx2::config::Config::from_file(&fp)
                .map_err(|e| StackConfigError::Invalid(format!("iceoryx_config `{f}`: {e:?}")))?
        };
        c.global.prefix = FileName::new(self.stack.iceoryx_prefix.as_bytes())
            .map_err(|e| StackConfigError::Invalid(format!("iceoryx_prefix: {e:?}")))?;
        if !self.stack.iceoryx_root.is_empty() {
            let p = Path::new(self.stack.iceoryx_root.as_bytes())
                .map_err(|e| StackConfigError::Invalid(format!("iceoryx_root: {e:?}")))?;
            c.global.set_root_path(&p);
        }
        Ok(c)
    }
}
