//! trms-logger: subscribes to every topic, writes every tick it can assemble to
//! `trajectory.csv` (the same columns as `trms sim`), and accounts for every sample it missed
//! by sequence number. It never slows the loop: it polls every 10 ms instead of waking on
//! every sample, its subscriber buffers are large and the
//! publishers overwrite the oldest sample when it lags (safe overflow, no back-pressure).
//!
//! Exit codes: 0 end of run or SIGINT/SIGTERM (files flushed), 2 bad configuration, 3
//! iceoryx2 failure, 4 no sample for 5 s.

use clap::Parser;
use serde::Serialize;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;
use trms_core::indices::{IndexAccumulator, Indices};
use trms_core::sim::{TickRecord, TrajectoryRow};
use trms_ipc::binlog::{bytes_of, write_frame, Kind};
use trms_ipc::cli::{exit, fail, load, stop_flag, stopped, write_summary};
use trms_ipc::ports::{node, open, Topic, SUBSCRIBER_BUFFER};
use trms_ipc::samples::{CommandV1, EstimateV1, HealthV1, MeasurementV1, END_OF_RUN};
use trms_ipc::timing::now_ns;

#[derive(Parser)]
struct Args {
    #[arg(long)]
    config: PathBuf,
}

/// Gap accounting for one topic: every seq is either received or counted missing.
#[derive(Default, Serialize)]
struct Seqs {
    received: u64,
    missed: u64,
    /// First seq of this segment.
    first: Option<u64>,
    #[serde(skip)]
    next: u64,
}

impl Seqs {
    fn see(&mut self, seq: u64) {
        if self.received == 0 {
            // A segment starts where its first sample is (the previous segment, or nobody,
            // accounts for what came before).
            self.next = seq;
            self.first = Some(seq);
        }
        if seq >= self.next {
            self.missed += seq - self.next;
            self.next = seq + 1;
        }
        self.received += 1;
    }
}

#[derive(Serialize)]
struct Summary {
    service: &'static str,
    /// Segment number (0 first; a restarted logger writes the next one).
    segment: u32,
    rows: u64,
    measurement: Seqs,
    estimate: Seqs,
    command: Seqs,
    /// Ticks whose command arrived but whose measurement or estimate was lost.
    incomplete_ticks: u64,
    /// Health reports received from all services (health.csv).
    health_reports: u64,
    /// Raw samples not written to samples.bin because writing failed (full disk, ...).
    binlog_unwritten: u64,
    /// Trajectory rows assembled but not written (the file could not be created or written).
    rows_unwritten: u64,
    indices: Indices,
}

/// `name` for segment 0, `stem.N.ext` after that.
/// The disk budget shared by the logger's files (`[stack] log_quota_mb`): a write that does
/// not fit fails with `StorageFull`, exactly as on a full disk.
struct Quota<W> {
    inner: W,
    left: std::rc::Rc<std::cell::Cell<u64>>,
}

impl<W: Write> Write for Quota<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        if buf.len() as u64 > self.left.get() {
            return Err(std::io::Error::from(std::io::ErrorKind::StorageFull));
        }
        let n = self.inner.write(buf)?;
        self.left.set(self.left.get() - n as u64);
        Ok(n)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

/// Opens an output file; on failure (full disk, read-only mount, ...) warns once and hands
/// back a sink, so the logger keeps draining and counting instead of dying.
fn open_out(path: &Path, quota: &std::rc::Rc<std::cell::Cell<u64>>) -> (Box<dyn Write>, bool) {
    match std::fs::File::create(path) {
        Ok(f) => (
            Box::new(Quota {
                inner: f,
                left: quota.clone(),
            }),
            true,
        ),
        Err(e) => {
            eprintln!(
                "warning: cannot create {}: {e}; its rows are counted, not written",
                path.display()
            );
            (Box::new(std::io::sink()), false)
        }
    }
}

fn segment(name: &str, n: u32) -> String {
    match (n, name.rsplit_once('.')) {
        (0, _) | (_, None) => name.to_string(),
        (n, Some((stem, ext))) => format!("{stem}.{n}.{ext}"),
    }
}

const RING: usize = SUBSCRIBER_BUFFER * 2;
const UPSTREAM_TIMEOUT: Duration = Duration::from_secs(5);
const POLL: Duration = Duration::from_millis(10);

fn main() {
    // The ports and the node drop at the end of `run`, which removes their shared memory.
    std::process::exit(run());
}

fn run() -> i32 {
    let a = Args::parse();
    let cfg = load(&a.config).unwrap_or_else(|e| fail(exit::CONFIG, e));
    let ice = cfg.iceoryx().unwrap_or_else(|e| fail(exit::CONFIG, e));
    let node = node(&ice, "logger").unwrap_or_else(|e| fail(exit::IPC, e));
    let inst = &cfg.stack.instance;
    let (hsub, _) = open::<HealthV1>(&node, inst, Topic::Health)
        .and_then(|c| c.subscriber(64))
        .unwrap_or_else(|e| fail(exit::IPC, e));
    // Measurements last: the plant starts once it sees the measurement subscribers, and by
    // then the others must exist, or the first commands are lost to the log.
    let (csub, _) = open::<CommandV1>(&node, inst, Topic::Command)
        .and_then(|c| c.subscriber(SUBSCRIBER_BUFFER))
        .unwrap_or_else(|e| fail(exit::IPC, e));
    let (esub, _) = open::<EstimateV1>(&node, inst, Topic::Estimate)
        .and_then(|c| c.subscriber(SUBSCRIBER_BUFFER))
        .unwrap_or_else(|e| fail(exit::IPC, e));
    let (msub, _) = open::<MeasurementV1>(&node, inst, Topic::Measurement)
        .and_then(|c| c.subscriber(SUBSCRIBER_BUFFER))
        .unwrap_or_else(|e| fail(exit::IPC, e));
    let stop = stop_flag();
    let mut hb = trms_ipc::notify::Heartbeat::start();
    let mut health =
        trms_ipc::ports::HealthReporter::new(&node, inst, 4).unwrap_or_else(|e| fail(exit::IPC, e));
    let dir = Path::new(&cfg.stack.log_dir);
    std::fs::create_dir_all(dir).unwrap_or_else(|e| {
        fail(
            exit::CONFIG,
            format!("cannot create {}: {e}", dir.display()),
        )
    });
    // After a restart the logger continues in a new segment: trajectory.csv, then
    // trajectory.1.csv, ... (and the same suffix for every other file it writes).
    let seg = (0..)
        .find(|n: &u32| {
            !dir.join(segment("logger.json", *n)).exists()
                && !dir.join(segment("trajectory.csv", *n)).exists()
        })
        .unwrap_or(0);
    // Every output tolerates a full or failing disk: a file that cannot be created or
    // written is reported once and its rows are counted, never retried on the loop's time.
    let quota = std::rc::Rc::new(std::cell::Cell::new(if cfg.stack.log_quota_mb > 0.0 {
        (cfg.stack.log_quota_mb * 1e6) as u64
    } else {
        u64::MAX
    }));
    let path = dir.join(segment("trajectory.csv", seg));
    let (traj_file, traj_ok) = open_out(&path, &quota);
    let mut w = csv::Writer::from_writer(traj_file);
    let bin_path = dir.join(segment("samples.bin", seg));
    let (bin_file, bin_ok) = open_out(&bin_path, &quota);
    let mut bin = std::io::BufWriter::with_capacity(1 << 16, bin_file);
    let mut bin_errors = u64::from(!bin_ok);
    let mut frame = |bin: &mut std::io::BufWriter<Box<dyn Write>>, kind: Kind, b: &[u8]| {
        if bin_errors == 0 && write_frame(bin, kind, b).is_err() {
            eprintln!(
                "warning: cannot write {}; raw samples are no longer logged",
                bin_path.display()
            );
            bin_errors += 1;
        } else if bin_errors > 0 {
            bin_errors += 1;
        }
    };
    // Interval histograms (HdrHistogram interval-log format, one per second of ticks) of the
    // chain latency: command k published minus tick k's scheduled time.
    let ilog_path = dir.join(segment("chain-intervals.hlog", seg));
    let (mut ilog_file, _) = open_out(&ilog_path, &quota);
    let mut ser = hdrhistogram::serialization::V2Serializer::new();
    let base = std::time::SystemTime::now();
    let mut ilog = hdrhistogram::serialization::interval_log::IntervalLogWriterBuilder::new()
        .add_comment("trms-logger: chain latency (command published - tick scheduled), ns")
        .with_base_time(base)
        .with_start_time(base)
        .begin_log_with(&mut ilog_file, &mut ser)
        .map_err(|e| eprintln!("warning: cannot write {}: {e:?}", ilog_path.display()))
        .ok();
    let mut interval =
        hdrhistogram::Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).expect("bounds");
    let ticks_per_interval = cfg.core.loop_.rate_hz.round().max(1.0) as u64;
    let hpath = dir.join(segment("health.csv", seg));
    let mut hcsv = csv::Writer::from_writer(open_out(&hpath, &quota).0);
    let _ = hcsv.write_record([
        "published_ns",
        "service",
        "pid",
        "report",
        "processed",
        "last_seq",
        "deadline_misses",
        "missing",
    ]);
    let mut health_reports = 0u64;
    let dt = cfg.core.loop_.dt();
    let every = (cfg.core.indices.sample_period_s / dt).round() as u64;
    let mut acc = IndexAccumulator::new(
        dt,
        every,
        cfg.core.indices.settle_window_s,
        cfg.core.actuator.duty_min,
        cfg.core.actuator.duty_max,
    );
    // Rings indexed by seq % RING; a slot is valid when its stamp.seq matches.
    let mut meas = vec![MeasurementV1::default(); RING];
    let mut est = vec![EstimateV1::default(); RING];
    for (m, e) in meas.iter_mut().zip(est.iter_mut()) {
        m.stamp.seq = u64::MAX - 1;
        e.stamp.seq = u64::MAX - 1;
    }
    let (mut ms, mut es, mut cs) = (Seqs::default(), Seqs::default(), Seqs::default());
    let (mut rows, mut incomplete) = (0u64, 0u64);
    let mut ended = false;
    let mut last_input = now_ns();
    let mut write_failed = !traj_ok;
    let mut rows_unwritten = 0u64;
    let mut code = exit::OK;
    let mut cmds = vec![CommandV1::default(); RING];
    for c in cmds.iter_mut() {
        c.stamp.seq = u64::MAX - 1;
    }
    let mut next_row = 0u64;
    let mut max_cmd: Option<u64> = None;
    hb.ready("ports up, logging");
    while !stopped(&stop) {
        // Poll instead of waking on every event: a wake-up per tick would take CPU from the loop
        // on a 2-core machine; the subscriber buffers hold a second of samples.
        std::thread::sleep(POLL);
        hb.progress();
        let mut any = false;
        while let Ok(Some(s)) = msub.receive() {
            any = true;
            let m = *s.payload();
            if m.stamp.seq == END_OF_RUN {
                ended = true;
                continue;
            }
            ms.see(m.stamp.seq);
            frame(&mut bin, Kind::Measurement, bytes_of(&m));
            meas[(m.stamp.seq % RING as u64) as usize] = m;
        }
        while let Ok(Some(s)) = hsub.receive() {
            let h = *s.payload();
            health_reports += 1;
            let name = ["?", "plant", "observer", "controller", "logger"]
                .get(h.service as usize)
                .copied()
                .unwrap_or("?");
            let _ = hcsv.write_record([
                h.stamp.published_ns.to_string(),
                name.to_string(),
                h.pid.to_string(),
                h.stamp.seq.to_string(),
                h.processed.to_string(),
                h.last_seq.to_string(),
                h.deadline_misses.to_string(),
                h.missing.to_string(),
            ]);
        }
        health.tick(
            rows,
            next_row.saturating_sub(1),
            0,
            incomplete + ms.missed + es.missed + cs.missed,
        );
        while let Ok(Some(s)) = esub.receive() {
            any = true;
            let e = *s.payload();
            if e.stamp.seq != END_OF_RUN {
                es.see(e.stamp.seq);
                frame(&mut bin, Kind::Estimate, bytes_of(&e));
                est[(e.stamp.seq % RING as u64) as usize] = e;
            }
        }
        while let Ok(Some(s)) = csub.receive() {
            any = true;
            let c = *s.payload();
            if c.stamp.seq == END_OF_RUN {
                continue;
            }
            if max_cmd.is_none() {
                next_row = c.stamp.seq;
            }
            cs.see(c.stamp.seq);
            frame(&mut bin, Kind::Command, bytes_of(&c));
            max_cmd = Some(max_cmd.map_or(c.stamp.seq, |m: u64| m.max(c.stamp.seq)));
            // A rogue publisher's bad command never replaces the controller's valid one.
            let slot = &mut cmds[(c.stamp.seq % RING as u64) as usize];
            if slot.stamp.seq != c.stamp.seq || !slot.is_valid() {
                *slot = c;
            }
        }
        // Assemble rows in seq order; a tick still incomplete 64 ticks after a later command
        // (or at the end) has lost a sample and is counted, not written.
        while let Some(maxc) = max_cmd {
            if next_row > maxc {
                break;
            }
            let k = next_row;
            let slot = (k % RING as u64) as usize;
            let (m, e, c) = (&meas[slot], &est[slot], &cmds[slot]);
            if m.stamp.seq != k || e.stamp.seq != k || c.stamp.seq != k {
                if maxc - k > 64 || (ended && !any) {
                    incomplete += 1;
                    next_row += 1;
                    continue;
                }
                break;
            }
            let rec = TickRecord {
                k,
                t_s: k as f64 * dt,
                reference: c.reference(),
                truth: m.truth(),
                measurement: m.measurement(),
                estimate: e.estimate(),
                command: c.command(),
                applied: m.measurement().applied_duty,
            };
            acc.push(k, rec.reference.raw, rec.truth.angle, rec.applied);
            let _ = interval.record(
                c.stamp
                    .published_ns
                    .saturating_sub(c.stamp.scheduled_ns)
                    .max(1),
            );
            if (k + 1).is_multiple_of(ticks_per_interval) {
                let start = Duration::from_secs_f64((k + 1 - ticks_per_interval) as f64 * dt);
                let _ = ilog.as_mut().map(|l| {
                    l.write_histogram(
                        &interval,
                        start,
                        Duration::from_secs(1),
                        hdrhistogram::serialization::interval_log::Tag::new("chain"),
                    )
                });
                interval.reset();
            }
            if !write_failed && w.serialize(TrajectoryRow::from(&rec)).is_err() {
                // A full disk must not stop the loop: count and carry on.
                eprintln!(
                    "warning: cannot write {}; further rows are counted, not written",
                    path.display()
                );
                write_failed = true;
            }
            rows_unwritten += u64::from(write_failed);
            rows += 1;
            next_row += 1;
        }
        if ended && !any {
            break;
        }
        if any {
            last_input = now_ns();
        } else if now_ns() - last_input > UPSTREAM_TIMEOUT.as_nanos() as u64 {
            eprintln!("error: no sample for {UPSTREAM_TIMEOUT:?}");
            code = exit::UPSTREAM_TIMEOUT;
            break;
        }
    }
    hb.stopping();
    let _ = w.flush();
    let _ = bin.flush();
    let _ = hcsv.flush();
    let s = Summary {
        service: "logger",
        segment: seg,
        rows,
        measurement: ms,
        estimate: es,
        command: cs,
        incomplete_ticks: incomplete,
        health_reports,
        binlog_unwritten: bin_errors,
        rows_unwritten,
        indices: acc.finish(),
    };
    if let Err(e) = write_summary(dir, &segment("logger.json", seg), &s) {
        eprintln!("warning: {e}");
    }
    code
}
