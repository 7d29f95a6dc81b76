//! The stack's configuration: one TOML file holding the core's run configuration (plant,
//! observer, controller, ... sections, see `trms config`) and a `[stack]` section for the
//! processes. Every process of a stack reads the same file, so they agree on the graph, the
//! transport and its QoS without discovering anything at run time. Validated before anything
//! starts.

use crate::rig::{RigConfigError, RigSection};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use thiserror::Error;
use trms_core::config::{Config, ConfigError};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Mode {
    /// Ticks at the configured rate on absolute time.
    #[default]
    Realtime,
    /// The next tick as soon as this tick's command has arrived (fast tests, throughput).
    Lockstep,
}

impl Mode {
    pub fn name(self) -> &'static str {
        match self {
            Mode::Realtime => "realtime",
            Mode::Lockstep => "lockstep",
        }
    }
}

/// How a stage waits for its input, and how the plant starts its tick. A measured choice
/// (see docs/latency.md): on 2 cores a process that spins steals the core the next stage
/// needs.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum Wait {
    /// Block on the input's wake-up (no CPU while idle); the plant sleeps to its tick.
    #[default]
    Block,
    /// Busy-poll the input (and the tick start) without sleeping: a core per waiting stage.
    Spin,
    /// Busy-poll for `spin_us`, then block.
    Hybrid,
    /// Time-triggered: sleep on the timer until just before the input is due (learned from
    /// the senders' publish stamps and the timer's own lateness), busy-poll briefly, then
    /// block; the plant sleeps to just before its tick and spins to it. Only as many waits
    /// of a tick spin as there are cores.
    Timed,
}

impl Wait {
    pub const ALL: [Wait; 4] = [Wait::Block, Wait::Spin, Wait::Hybrid, Wait::Timed];
    pub fn name(self) -> &'static str {
        match self {
            Wait::Block => "block",
            Wait::Spin => "spin",
            Wait::Hybrid => "hybrid",
            Wait::Timed => "timed",
        }
    }
}

/// Where the controller runs its planner's optimisation. The commands are the same bit for
/// bit either way (`trms_core::plan::runner`); the choice is where the cost lands.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default, clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum PlanSolve {
    /// Whole iterations on a worker thread of the controller process, spawned before the
    /// loop thread turns real-time (so SCHED_OTHER, not pinned): about 0.1 ms of another
    /// core's time per plan block, none of it in the loop's tick.
    #[default]
    Worker,
    /// One unit of the iteration per tick on the loop thread: no second thread, a costlier
    /// and more uneven tick.
    Inline,
}

/// How samples travel between the processes.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, Default, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Transport {
    /// iceoryx2 publish-subscribe in shared memory (zero-copy), woken by an iceoryx2 event.
    #[default]
    Iceoryx2,
    /// Unix domain datagram sockets, one connected socket per receiver.
    Uds,
    /// UDP on 127.0.0.1, one connected socket per receiver.
    Udp,
}

impl Transport {
    pub const ALL: [Transport; 3] = [Transport::Iceoryx2, Transport::Uds, Transport::Udp];
    pub fn name(self) -> &'static str {
        match self {
            Transport::Iceoryx2 => "iceoryx2",
            Transport::Uds => "uds",
            Transport::Udp => "udp",
        }
    }
    pub fn is_socket(self) -> bool {
        !matches!(self, Transport::Iceoryx2)
    }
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
    /// Pause before a restart, ms: short, because a dead plant leaves the rotors off until
    /// its successor ticks (a crash loop still ends at `max_restarts`).
    pub backoff_ms: u64,
}

impl Default for Supervision {
    fn default() -> Self {
        Self {
            max_restarts: 20,
            window_s: 60,
            backoff_ms: 5,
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
    /// How samples travel: iceoryx2 (the stack's transport), or Unix/UDP sockets (for
    /// measuring what zero-copy buys; a service that restarts is reconnected, but monitors,
    /// rogue publishers and other tools attach over iceoryx2 only).
    pub transport: Transport,
    /// Where the socket transports meet (socket and port files); empty:
    /// `/tmp/trms-<instance>`. Under systemd (private /tmp per unit) use a shared directory.
    pub socket_dir: String,
    /// Size every loop message is padded to, bytes (0: the sample's own size): the
    /// benchmarks' payload knob. The padding is rewritten for every message and checked.
    pub payload_bytes: usize,
    /// Whether a logger is part of this stack: the plant waits for it before its first tick,
    /// and the socket transports send to it.
    pub logger: bool,
    /// Further subscribers of every loop topic the plant waits for before its first tick
    /// (the benchmarks' passive subscribers; over sockets they are receivers `extra0`, ...).
    pub extra_subscribers: usize,
    /// How long the plant waits for its peers before ticking anyway (with a warning), ms;
    /// 0: do not wait.
    pub wait_for_peers_ms: u64,
    /// Waiting strategy of the plant's tick start and of every stage's input.
    pub wait: Wait,
    /// Where the controller runs its planner's optimisation (worker thread or loop thread).
    pub plan_solve: PlanSolve,
    /// Spin phase of the hybrid strategy (and of timed before it has learned), us.
    pub spin_us: u64,
    /// Lockstep: how long the plant waits for a command before counting it missing, ms.
    pub lockstep_timeout_ms: u64,
    /// Consecutive ticks without a valid command before the plant enters its safe state.
    pub max_missed_commands: u32,
    /// Slew rate back from the safe state to fresh commands, duty per s: a ramp, not a step
    /// (a restarted plant starts at zero), short against the main rotor's 1.43 s lag, which
    /// has the thrust to rebuild.
    pub safe_ramp_per_s: f64,
    /// Slew rate of the rotors to zero in the safe state, duty per s: slow enough that an
    /// outage of a restarted or stopped service (0.1-0.4 s) leaves the beam in its band, yet
    /// the main rotor is down to a tenth of its hover input 0.84 s later than after a step.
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
}

impl Default for StackSection {
    fn default() -> Self {
        Self {
            instance: "trms".into(),
            iceoryx_prefix: "trms_".into(),
            iceoryx_root: String::new(),
            iceoryx_config: String::new(),
            mode: Mode::Realtime,
            transport: Transport::Iceoryx2,
            socket_dir: String::new(),
            payload_bytes: 0,
            logger: true,
            extra_subscribers: 0,
            wait_for_peers_ms: 10_000,
            wait: Wait::Block,
            plan_solve: PlanSolve::Worker,
            spin_us: 50,
            lockstep_timeout_ms: 1000,
            max_missed_commands: 3,
            // 2 duty/s was measured to delay recovery after a controller restart by up to
            // 1.5-3.2 s in 1 of ~14 episodes (the beam falls while the duty climbs back);
            // 5 duty/s gave 0 s in all 33 episodes of three 10-kill runs.
            safe_ramp_per_s: 20.0,
            safe_ramp_down_per_s: 0.5,
            deadlines_us: Deadlines::default(),
            rt_priority: 0,
            cpu: -1,
            log_dir: "runs/stack".into(),
            log_quota_mb: 0.0,
            supervision: Supervision::default(),
            io_faults: IoFaults::default(),
        }
    }
}

/// Largest `payload_bytes` (the benchmarks go up to 64 KiB per loop message).
pub const MAX_PAYLOAD_BYTES: usize = 1 << 20;
/// Most `extra_subscribers`.
pub const MAX_EXTRA_SUBSCRIBERS: usize = 12;

impl StackSection {
    /// The directory where the socket transports meet.
    pub fn socket_dir(&self) -> PathBuf {
        if self.socket_dir.is_empty() {
            PathBuf::from(format!("/tmp/trms-{}", self.instance))
        } else {
            PathBuf::from(&self.socket_dir)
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

#[derive(Debug, Clone, Default)]
pub struct StackConfig {
    pub stack: StackSection,
    pub core: Config,
    /// The plant's hardware (`[rig]`, see [`crate::rig`]).
    pub rig: RigSection,
    /// `[bridge]`: the optional zenoh bridge.
    pub bridge: crate::bridge::BridgeSection,
}

#[derive(Debug, Error)]
pub enum StackConfigError {
    #[error("{0}")]
    Parse(String),
    #[error(transparent)]
    Core(#[from] ConfigError),
    #[error("stack.{key}: {reason}")]
    Invalid { key: &'static str, reason: String },
    #[error(transparent)]
    Rig(#[from] RigConfigError),
    #[error(transparent)]
    Bridge(#[from] crate::bridge::BridgeError),
}

fn invalid(key: &'static str, reason: impl Into<String>) -> StackConfigError {
    StackConfigError::Invalid {
        key,
        reason: reason.into(),
    }
}

/// Why a configuration file could not be used.
#[derive(Debug, Error)]
pub enum LoadError {
    #[error("cannot read config {path}: {cause}")]
    Read {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("bad config {path}: {cause}")]
    Bad {
        path: PathBuf,
        cause: StackConfigError,
    },
}

impl StackConfig {
    /// Reads and validates a stack configuration file.
    pub fn load(path: &Path) -> Result<Self, LoadError> {
        let text = std::fs::read_to_string(path).map_err(|cause| LoadError::Read {
            path: path.to_path_buf(),
            cause,
        })?;
        Self::from_toml_str(&text).map_err(|cause| LoadError::Bad {
            path: path.to_path_buf(),
            cause,
        })
    }

    pub fn from_toml_str(s: &str) -> Result<Self, StackConfigError> {
        let mut table: toml::Table = toml::from_str(s)
            .map_err(|e| StackConfigError::Parse(e.message().trim().replace('\n', "; ")))?;
        let stack = match table.remove("stack") {
            Some(v) => StackSection::deserialize(v)
                .map_err(|e| StackConfigError::Parse(format!("[stack]: {}", e.message())))?,
            None => StackSection::default(),
        };
        let rig = match table.remove("rig") {
            Some(v) => RigSection::from_value(v)?,
            None => RigSection::default(),
        };
        let bridge = match table.remove("bridge") {
            Some(v) => crate::bridge::BridgeSection::deserialize(v)
                .map_err(|e| StackConfigError::Parse(format!("[bridge]: {}", e.message())))?,
            None => Default::default(),
        };
        let core = Config::from_toml_str(
            &toml::to_string(&table).map_err(|e| StackConfigError::Parse(e.to_string()))?,
        )?;
        let c = StackConfig {
            stack,
            core,
            rig,
            bridge,
        };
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
        t.insert(
            "rig".into(),
            toml::Value::try_from(&self.rig).expect("rig serialises"),
        );
        t.insert(
            "bridge".into(),
            toml::Value::try_from(&self.bridge).expect("bridge serialises"),
        );
        toml::to_string(&t).expect("serialises")
    }

    pub fn validate(&self) -> Result<(), StackConfigError> {
        let s = &self.stack;
        let ok_name = |x: &str| {
            !x.is_empty()
                && x.len() <= 64
                && x.chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
        };
        if !ok_name(&s.instance) {
            return Err(invalid(
                "instance",
                format!("`{}` must be 1-64 characters of [A-Za-z0-9_-]", s.instance),
            ));
        }
        if !ok_name(&s.iceoryx_prefix) {
            return Err(invalid(
                "iceoryx_prefix",
                format!(
                    "`{}` must be 1-64 characters of [A-Za-z0-9_-]",
                    s.iceoryx_prefix
                ),
            ));
        }
        let d = &s.deadlines_us;
        if [d.e2e, d.wake, d.hop, d.observer, d.levant, d.controller].contains(&0) {
            return Err(invalid("deadlines_us", "every budget must be positive"));
        }
        if s.lockstep_timeout_ms == 0 {
            return Err(invalid("lockstep_timeout_ms", "must be positive"));
        }
        if s.max_missed_commands == 0 {
            return Err(invalid("max_missed_commands", "must be positive"));
        }
        for (key, rate) in [
            ("safe_ramp_per_s", s.safe_ramp_per_s),
            ("safe_ramp_down_per_s", s.safe_ramp_down_per_s),
        ] {
            if !(rate.is_finite() && rate > 0.0) {
                return Err(invalid(key, format!("must be positive, got {rate}")));
            }
        }
        if s.rt_priority > 99 {
            return Err(invalid(
                "rt_priority",
                format!("{} is above 99", s.rt_priority),
            ));
        }
        if s.spin_us > 1000 {
            return Err(invalid(
                "spin_us",
                format!("{} is above 1000 us", s.spin_us),
            ));
        }
        if s.payload_bytes > MAX_PAYLOAD_BYTES {
            return Err(invalid(
                "payload_bytes",
                format!("{} is above {MAX_PAYLOAD_BYTES}", s.payload_bytes),
            ));
        }
        if s.extra_subscribers > MAX_EXTRA_SUBSCRIBERS {
            return Err(invalid(
                "extra_subscribers",
                format!("{} is above {MAX_EXTRA_SUBSCRIBERS}", s.extra_subscribers),
            ));
        }
        // A Unix socket path holds at most 107 bytes: `<dir>/measurement.extra11.sock`.
        if s.socket_dir().as_os_str().len() > 80 {
            return Err(invalid(
                "socket_dir",
                format!("`{}` is longer than 80 bytes", s.socket_dir().display()),
            ));
        }
        if !(s.log_quota_mb.is_finite() && s.log_quota_mb >= 0.0) {
            return Err(invalid(
                "log_quota_mb",
                format!("{} must be 0 (unlimited) or positive", s.log_quota_mb),
            ));
        }
        for w in s
            .io_faults
            .read_failures
            .iter()
            .chain(&s.io_faults.write_failures)
        {
            if !(w[0].is_finite() && w[1].is_finite() && w[0] >= 0.0 && w[1] > w[0]) {
                return Err(invalid(
                    "io_faults",
                    format!("window {w:?} must be [from_s, until_s] with 0 <= from < until"),
                ));
            }
        }
        self.rig.validate(s.mode)?;
        self.bridge.validate(s.transport.is_socket())?;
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
                .map_err(|e| invalid("iceoryx_config", format!("`{f}`: {e:?}")))?;
            iceoryx2::config::Config::from_file(&fp)
                .map_err(|e| invalid("iceoryx_config", format!("`{f}`: {e:?}")))?
        };
        c.global.prefix = FileName::new(self.stack.iceoryx_prefix.as_bytes())
            .map_err(|e| invalid("iceoryx_prefix", format!("{e:?}")))?;
        if !self.stack.iceoryx_root.is_empty() {
            let p = Path::new(self.stack.iceoryx_root.as_bytes())
                .map_err(|e| invalid("iceoryx_root", format!("{e:?}")))?;
            c.global.set_root_path(&p);
        }
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_printed_defaults_parse_back_to_the_defaults() {
        let d = StackConfig::default();
        let back = StackConfig::from_toml_str(&d.to_toml_string()).unwrap();
        assert_eq!(back.stack, d.stack);
        assert_eq!(back.rig, d.rig);
        assert_eq!(back.bridge, d.bridge);
    }

    #[test]
    fn the_bridge_section_is_read_and_checked() {
        let c = StackConfig::from_toml_str(
            "[bridge]\nenabled = true\nlisten = [\"tcp/127.0.0.1:7447\"]\ndecimation = 10\n",
        )
        .unwrap();
        assert!(c.bridge.enabled);
        assert_eq!(c.bridge.decimation, 10);
        let e = StackConfig::from_toml_str("[bridge]\nlisten = [\"tcp/127.0.0.1\"]\n")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("bridge.listen: "), "{e}");
        let e = StackConfig::from_toml_str("[bridge]\nspeed = 1\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("[bridge]") && e.contains("speed"), "{e}");
        let e = StackConfig::from_toml_str(
            "[stack]\ntransport = \"uds\"\n[bridge]\nenabled = true\nlisten = [\"tcp/127.0.0.1:1\"]\n",
        )
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("bridge.enabled: "), "{e}");
    }

    #[test]
    fn bad_values_name_their_key() {
        for (text, key) in [
            ("[stack]\ninstance = \"a b\"\n", "stack.instance"),
            (
                "[stack]\nmax_missed_commands = 0\n",
                "stack.max_missed_commands",
            ),
            ("[stack]\npayload_bytes = 4000000\n", "stack.payload_bytes"),
            (
                "[stack]\nextra_subscribers = 99\n",
                "stack.extra_subscribers",
            ),
            ("[stack]\nsafe_ramp_per_s = -1.0\n", "stack.safe_ramp_per_s"),
            ("[stack.deadlines_us]\ne2e = 0\n", "stack.deadlines_us"),
        ] {
            let e = StackConfig::from_toml_str(text).unwrap_err().to_string();
            assert!(e.starts_with(key), "{text:?}: {e}");
        }
        let e = StackConfig::from_toml_str("[stack]\nwait = \"nap\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("nap") && e.contains("timed"), "{e}");
    }
}
