//! `trms log FILE`: reads a run's binary sample log (`samples.bin`), also one cut short by a
//! crash, and reports what it holds: frames per topic, damaged frames, a truncated tail, and
//! the gaps in each topic's sequence numbers.

use anyhow::Context;
use clap::Args;
use serde::Serialize;
use std::path::PathBuf;
use trms_contract::binlog::{read_all, Frame, ReadReport};
use trms_contract::samples::END_OF_RUN;
use trms_contract::topic::Topic as Kind;

#[derive(Args)]
pub struct LogArgs {
    /// The binary log (samples.bin of a run directory).
    file: PathBuf,
    #[arg(long)]
    json: bool,
}

#[derive(Default, Serialize)]
struct Topic {
    first_seq: Option<u64>,
    last_seq: Option<u64>,
    missing: u64,
}

impl Topic {
    fn see(&mut self, seq: u64) {
        if seq == END_OF_RUN {
            return;
        }
        if let Some(l) = self.last_seq {
            if seq > l + 1 {
                self.missing += seq - l - 1;
            }
        }
        self.first_seq.get_or_insert(seq);
        self.last_seq = Some(self.last_seq.map_or(seq, |l| l.max(seq)));
    }
}

#[derive(Serialize)]
struct Report {
    #[serde(flatten)]
    read: ReadReport,
    measurement: Topic,
    estimate: Topic,
    command: Topic,
}

pub fn run(a: LogArgs) -> anyhow::Result<()> {
    let f = std::fs::File::open(&a.file)
        .with_context(|| format!("cannot read {}", a.file.display()))?;
    let (mut m, mut e, mut c) = (Topic::default(), Topic::default(), Topic::default());
    let read = read_all(std::io::BufReader::new(f), |fr: Frame| match fr.topic() {
        Kind::Measurement => m.see(fr.seq()),
        Kind::Estimate => e.see(fr.seq()),
        _ => c.see(fr.seq()),
    })
    .with_context(|| format!("{}", a.file.display()))?;
    let r = Report {
        read,
        measurement: m,
        estimate: e,
        command: c,
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
    } else {
        println!(
            "{}: {} frames ({} damaged, {} bytes of truncated tail)",
            a.file.display(),
            r.read.frames,
            r.read.corrupt,
            r.read.truncated_tail_bytes
        );
        for (name, t, n) in [
            ("measurement", &r.measurement, r.read.measurements),
            ("estimate", &r.estimate, r.read.estimates),
            ("command", &r.command, r.read.commands),
        ] {
            println!(
                "  {name:<12} {n:>8} samples, seq {:?}..{:?}, {} missing",
                t.first_seq, t.last_seq, t.missing
            );
        }
    }
    Ok(())
}
