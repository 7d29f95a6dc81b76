//! `trms`: the command-line tool of the TRMS control stack.
//!
//! Errors end the program with one line on stderr and a non-zero exit status:
//! 1 for a run-time failure (unreadable file, bad configuration, bad CSV), 2 for a usage error.

mod cmd;
mod faults;
mod inputs;
mod plot;
mod replay;
mod report;
mod soak;
mod stack;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "trms",
    version,
    about = "Twin rotor MIMO system: SMDO-SMC control stack"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a scenario in-process (closed loop), or replay recorded inputs open loop.
    Sim(cmd::sim::SimArgs),
    /// Run the loop as four processes (plant, observer, controller, logger) over iceoryx2.
    Run(cmd::run::RunArgs),
    /// Watch a running stack live (terminal UI, or --once/--json), locally or over zenoh.
    Monitor(cmd::monitor::MonitorArgs),
    /// Break a running stack on purpose: kill, stop, rogue commands, CPU hog.
    Inject(cmd::inject::InjectArgs),
    /// Run the stack for minutes to hours under a seeded random schedule of faults, and
    /// report detection, recovery and the invariants (nothing invalid applied, no leak).
    Soak(soak::SoakArgs),
    /// Latency benchmarks: the loop over iceoryx2, Unix sockets or UDP, each waiting strategy.
    Bench(cmd::bench::BenchArgs),
    /// Read a run's binary sample log (samples.bin), also after a crash.
    Log(cmd::log::LogArgs),
    /// Re-run the observer and controller over a recorded run: bit-identical check, or a
    /// what-if with another configuration or law.
    Replay(cmd::replay::ReplayArgs),
    /// Reproduce the paper's Tables 1 and 2 (square and sine, every controller).
    Tables(cmd::tables::TablesArgs),
    /// Tune a controller's gains on the training cases (coordinate search, then evolution).
    Tune(cmd::tune::TuneArgs),
    /// Monte-Carlo over the truth's physical parameters, the controller's model nominal (or
    /// each sample's truth, to see what the mismatch costs).
    Robust(cmd::robust::RobustArgs),
    /// Calibrate a DAQ board wired to the rig (comedi): check the channel map, zero the angles.
    Rig(cmd::rig::RigArgs),
    /// Print the default configuration as TOML (a starting point for your own).
    Config(ConfigArgs),
}

#[derive(clap::Args)]
struct ConfigArgs {
    /// The whole stack configuration (the run configuration plus `[stack]` and `[rig]`), as
    /// the services read it.
    #[arg(long, conflicts_with = "iceoryx2")]
    stack: bool,
    /// iceoryx2's own configuration file (for `[stack] iceoryx_config`), with this root path.
    #[arg(long, value_name = "ROOT_PATH")]
    iceoryx2: Option<String>,
}

fn print_config(a: &ConfigArgs) -> anyhow::Result<()> {
    if let Some(root) = &a.iceoryx2 {
        use iceoryx2::prelude::{Path, SemanticString};
        if !root.starts_with('/') {
            anyhow::bail!(
                "--iceoryx2 takes an absolute root path (e.g. /run/trms/iceoryx2), got `{root}`"
            );
        }
        let mut c = iceoryx2::config::Config::default();
        let p =
            Path::new(root.as_bytes()).map_err(|e| anyhow::anyhow!("root path `{root}`: {e:?}"))?;
        c.global.set_root_path(&p);
        print!("{}", toml::to_string(&c)?);
    } else if a.stack {
        print!(
            "{}",
            trms_contract::stack::StackConfig::default().to_toml_string()
        );
    } else {
        print!("{}", trms_core::config::Config::default().to_toml_string());
    }
    Ok(())
}

/// The commands that write their results to stdout and open no socket.
fn prints_only(c: &Command) -> bool {
    matches!(
        c,
        Command::Sim(_)
            | Command::Log(_)
            | Command::Replay(_)
            | Command::Tables(_)
            | Command::Tune(_)
            | Command::Robust(_)
            | Command::Config(_)
    )
}

/// A reader that closes the pipe early (`trms tables | head`) ends the command as it ends any
/// Unix filter, by SIGPIPE, instead of a panic in `println!` (Rust ignores SIGPIPE, so a
/// write returns an error that `println!` turns into one). Only for commands that open no
/// socket: there a peer that went away must stay an error the code handles, not a kill.
fn quiet_on_closed_pipe() {
    use nix::sys::signal::{signal, SigHandler, Signal};
    // SAFETY: at the start of main, before any thread exists; the default action installs no
    // handler code.
    let _ = unsafe { signal(Signal::SIGPIPE, SigHandler::SigDfl) };
}

fn main() -> ExitCode {
    // A usage error is one line and exit status 2, like every other error of this tool.
    let cli: Cli = trms_runtime::service::parse_args();
    if prints_only(&cli.command) {
        quiet_on_closed_pipe();
    }
    let result = match cli.command {
        Command::Sim(a) => cmd::sim::run(a),
        Command::Run(a) => cmd::run::run(a),
        Command::Log(a) => cmd::log::run(a),
        Command::Replay(a) => cmd::replay::run(a),
        Command::Bench(a) => cmd::bench::run(a),
        Command::Inject(a) => cmd::inject::run(a),
        Command::Soak(a) => soak::run(a),
        Command::Monitor(a) => cmd::monitor::run(a),
        Command::Tables(a) => cmd::tables::run(a),
        Command::Tune(a) => cmd::tune::run(a),
        Command::Robust(a) => cmd::robust::run(a),
        Command::Rig(a) => cmd::rig::run(a),
        Command::Config(a) => print_config(&a),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line, whatever the underlying error printed (parsers like to wrap).
            eprintln!(
                "trms: error: {}",
                trms_runtime::service::one_line(&format!("{e:#}"))
            );
            ExitCode::FAILURE
        }
    }
}
