//! The logger's files. Every output tolerates a full or failing disk: a file that cannot be
//! created or written is reported once and its rows are counted. A file whose write failed
//! may hold a torn last row, so nothing more is appended to it: once a second the logger
//! tries a new segment (`trajectory.N.csv`, ...), and carries on there when the disk takes
//! writes again (a segment that cannot be started is removed, so a full disk is not littered).
//! The disk budget (`[stack] log_quota_mb`) is shared by all of them: a write that does not
//! fit fails with `StorageFull`, exactly as on a full disk, and a spent budget is final.

use std::cell::Cell;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::time::Duration;
use trms_contract::binlog;
use trms_contract::samples::{HealthV1, Sample};
use trms_core::sim::{TickRecord, TrajectoryRow};

use trms_contract::run::{segment_file as segment, INTERVALS_FILE, LOST_TICKS_FILE as LOST_FILE};

/// The first segment number with no files yet in `dir`.
pub fn next_segment(dir: &Path) -> u32 {
    (0..)
        .find(|n: &u32| {
            !dir.join(segment("logger.json", *n)).exists()
                && !dir.join(segment("trajectory.csv", *n)).exists()
        })
        .unwrap_or(0)
}

struct Quota<W> {
    inner: W,
    left: Rc<Cell<u64>>,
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

/// Opens an output file; on failure warns once and hands back a sink, so the logger keeps
/// draining and counting instead of dying.
fn open_out(path: &Path, quota: &Rc<Cell<u64>>) -> (Box<dyn Write>, bool) {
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

/// Trajectory rows, raw samples, health reports and the latency interval log of one
/// logger segment, and the counts of what could not be written (over all segments).
pub struct Outputs {
    traj: csv::Writer<Box<dyn Write>>,
    traj_path: PathBuf,
    traj_failed: bool,
    pub rows_unwritten: u64,
    bin: std::io::BufWriter<Box<dyn Write>>,
    bin_path: PathBuf,
    bin_failed: bool,
    pub binlog_unwritten: u64,
    health: csv::Writer<Box<dyn Write>>,
    pub health_reports: u64,
    lost: csv::Writer<Box<dyn Write>>,
    /// The range of lost ticks still growing (first, last), written when it ends or at the
    /// next flush.
    lost_open: Option<(u64, u64)>,
    ilog: Option<IntervalLog>,
    quota: Rc<Cell<u64>>,
    /// When a write first failed in this segment.
    pub failed_at: Option<std::time::Instant>,
    pub segment: u32,
}

/// A budget below this is spent (no row fits any more): retrying is pointless.
const SPENT: u64 = 4096;

/// The shared disk budget of `[stack] log_quota_mb` (0: unlimited).
pub fn quota(quota_mb: f64) -> Rc<Cell<u64>> {
    Rc::new(Cell::new(if quota_mb > 0.0 {
        (quota_mb * 1e6) as u64
    } else {
        u64::MAX
    }))
}

/// The latencies the interval log keeps, each under its own tag.
#[derive(Clone, Copy)]
pub enum Interval {
    /// Command k published minus tick k's schedule (the command's stamps).
    Chain = 0,
    /// Command k taken by the plant minus tick k's schedule: the plant's own e2e, the loop's
    /// deadline (measurement k+1 carries it).
    E2e = 1,
}

impl Interval {
    /// The tag of its lines in the log (`Tag=e2e,...`).
    fn tag(self) -> &'static str {
        match self {
            Interval::Chain => "chain",
            Interval::E2e => "e2e",
        }
    }
}

/// One histogram per second of ticks of each [`Interval`], in HdrHistogram's interval-log
/// format (`Tag=chain,...`, `Tag=e2e,...`), so that a benchmark can compare seconds within
/// one run, where the VM's drift between runs cancels.
struct IntervalLog {
    writer: hdrhistogram::serialization::interval_log::IntervalLogWriter<
        'static,
        'static,
        Box<dyn Write>,
        hdrhistogram::serialization::V2Serializer,
    >,
    series: [Series; 2],
    ticks_per_interval: u64,
}

/// The open second of one latency.
struct Series {
    h: hdrhistogram::Histogram<u64>,
    /// Which second of ticks `h` holds.
    second: u64,
}

impl Outputs {
    pub fn open(dir: &Path, seg: u32, quota: &Rc<Cell<u64>>, rate_hz: f64) -> Self {
        let quota = quota.clone();
        let traj_path = dir.join(segment("trajectory.csv", seg));
        let (traj_file, traj_ok) = open_out(&traj_path, &quota);
        let bin_path = dir.join(segment("samples.bin", seg));
        let (bin_file, bin_ok) = open_out(&bin_path, &quota);
        let mut bin = std::io::BufWriter::with_capacity(1 << 16, bin_file);
        let bin_ok = bin_ok && binlog::write_header(&mut bin).is_ok();
        let mut health =
            csv::Writer::from_writer(open_out(&dir.join(segment("health.csv", seg)), &quota).0);
        let _ = health.write_record([
            "published_ns",
            "service",
            "pid",
            "report",
            "processed",
            "last_seq",
            "deadline_misses",
            "missing",
        ]);
        // What the trajectory lacks, said where: a reader (the soak, a user) can tell a loss
        // the logger saw from one nobody saw. Written as it happens, so a killed logger's
        // segment keeps what it knew.
        let mut lost =
            csv::Writer::from_writer(open_out(&dir.join(segment(LOST_FILE, seg)), &quota).0);
        let _ = lost.write_record(["first_tick", "last_tick"]);
        let ilog_path = dir.join(segment(INTERVALS_FILE, seg));
        let ilog = IntervalLog::open(open_out(&ilog_path, &quota).0, rate_hz)
            .map_err(|e| eprintln!("warning: cannot write {}: {e}", ilog_path.display()))
            .ok();
        let now = std::time::Instant::now();
        Self {
            traj: csv::Writer::from_writer(traj_file),
            traj_path,
            traj_failed: !traj_ok,
            rows_unwritten: 0,
            bin,
            bin_path,
            bin_failed: !bin_ok,
            binlog_unwritten: 0,
            health,
            health_reports: 0,
            lost,
            lost_open: None,
            ilog,
            quota,
            failed_at: (!traj_ok || !bin_ok).then_some(now),
            segment: seg,
        }
    }

    /// Whether a retry in a new segment may help: something failed, a second ago or more,
    /// and not because the budget is spent.
    pub fn should_retry(&self) -> bool {
        self.failed_at
            .is_some_and(|t| t.elapsed() >= std::time::Duration::from_secs(1))
            && self.quota.get() >= SPENT
    }

    /// Tries a new segment: if all its files can be created and started, the logger carries
    /// on there (keeping its counts); if not, the new files are removed and `self` stays.
    pub fn rotate(&mut self, dir: &Path, rate_hz: f64) {
        let seg = next_segment(dir);
        let mut new = Outputs::open(dir, seg, &self.quota, rate_hz);
        new.flush();
        if new.failed_at.is_some() {
            for name in [
                "trajectory.csv",
                "samples.bin",
                "health.csv",
                LOST_FILE,
                INTERVALS_FILE,
            ] {
                let _ = std::fs::remove_file(dir.join(segment(name, seg)));
            }
            self.failed_at = Some(std::time::Instant::now());
            return;
        }
        eprintln!("logger: writing again, in segment {seg}");
        new.rows_unwritten = self.rows_unwritten;
        new.binlog_unwritten = self.binlog_unwritten;
        new.health_reports = self.health_reports;
        new.lost_open = self.lost_open.take();
        // The open seconds go on in the new segment's log: each second is written once.
        if let (Some(old), Some(l)) = (self.ilog.take(), new.ilog.as_mut()) {
            l.series = old.series;
        }
        *self = new;
    }

    fn failed(&mut self) {
        self.failed_at.get_or_insert_with(std::time::Instant::now);
    }

    /// One raw sample into samples.bin.
    pub fn sample<T: Sample>(&mut self, s: &T) {
        if self.bin_failed {
            self.binlog_unwritten += 1;
        } else if binlog::write_sample(&mut self.bin, s).is_err() {
            eprintln!(
                "warning: cannot write {}; raw samples are counted, not written",
                self.bin_path.display()
            );
            self.bin_failed = true;
            self.binlog_unwritten += 1;
            self.failed();
        }
    }

    /// Tick k's latency `which` into the interval log.
    pub fn interval(&mut self, which: Interval, k: u64, ns: u64) {
        if let Some(l) = &mut self.ilog {
            l.record(which, k, ns);
        }
    }

    /// One assembled tick into trajectory.csv and the interval log.
    pub fn row(&mut self, rec: &TickRecord, chain_ns: u64) {
        self.interval(Interval::Chain, rec.k, chain_ns);
        if !self.traj_failed && self.traj.serialize(TrajectoryRow::from(rec)).is_err() {
            eprintln!(
                "warning: cannot write {}; further rows are counted, not written",
                self.traj_path.display()
            );
            self.traj_failed = true;
            self.failed();
        }
        self.rows_unwritten += u64::from(self.traj_failed);
    }

    /// A tick that will never be a row: extends the open range or starts a new one.
    pub fn lost(&mut self, k: u64) {
        match &mut self.lost_open {
            Some((_, last)) if k == *last + 1 => *last = k,
            open => {
                if let Some((a, b)) = open.replace((k, k)) {
                    let _ = self.lost.serialize((a, b));
                }
            }
        }
    }

    pub fn health(&mut self, h: &HealthV1) {
        self.health_reports += 1;
        let name = h.service().map_or("?", |s| s.name());
        let _ = self.health.write_record([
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

    /// At the end: the interval log's open seconds (a run's last may be partial), then
    /// everything flushed.
    pub fn close(&mut self) {
        if let Some(l) = &mut self.ilog {
            l.write_open();
        }
        self.flush();
    }

    pub fn flush(&mut self) {
        // A buffered write's failure shows here: the same as a failed write.
        if self.traj.flush().is_err() && !self.traj_failed {
            self.traj_failed = true;
            self.failed();
        }
        if self.bin.flush().is_err() && !self.bin_failed {
            self.bin_failed = true;
            self.failed();
        }
        let _ = self.health.flush();
        if let Some(r) = self.lost_open.take() {
            let _ = self.lost.serialize(r);
        }
        let _ = self.lost.flush();
    }
}

impl IntervalLog {
    fn open(out: Box<dyn Write>, rate_hz: f64) -> Result<Self, String> {
        // The writer borrows its output and serializer for its lifetime: both live as long as
        // the logger (leaked once per segment, a few hundred bytes).
        let out: &'static mut Box<dyn Write> = Box::leak(Box::new(out));
        let ser: &'static mut hdrhistogram::serialization::V2Serializer =
            Box::leak(Box::new(hdrhistogram::serialization::V2Serializer::new()));
        let base = std::time::SystemTime::now();
        let writer = hdrhistogram::serialization::interval_log::IntervalLogWriterBuilder::new()
            .add_comment("trms-logger: per second of ticks, ns")
            .add_comment("Tag=chain: command k published - tick k scheduled")
            .add_comment("Tag=e2e: command k taken by the plant - tick k scheduled")
            .with_base_time(base)
            .with_start_time(base)
            .begin_log_with(out, ser)
            .map_err(|e| format!("{e:?}"))?;
        let series = || -> Result<Series, String> {
            Ok(Series {
                h: hdrhistogram::Histogram::new_with_bounds(1, 10_000_000_000, 3)
                    .map_err(|e| format!("{e:?}"))?,
                second: 0,
            })
        };
        Ok(Self {
            writer,
            series: [series()?, series()?],
            ticks_per_interval: rate_hz.round().max(1.0) as u64,
        })
    }

    /// A second is written when a tick of another second comes (a second whose last ticks
    /// were lost is not merged into the next), or at the end ([`Outputs::close`]).
    fn record(&mut self, which: Interval, k: u64, ns: u64) {
        let second = k / self.ticks_per_interval;
        if second != self.series[which as usize].second {
            self.write(which);
            self.series[which as usize].second = second;
        }
        let _ = self.series[which as usize].h.record(ns.max(1));
    }

    /// The open second of `which` into the log, and a fresh histogram for the next.
    fn write(&mut self, which: Interval) {
        let s = &mut self.series[which as usize];
        if !s.h.is_empty() {
            let _ = self.writer.write_histogram(
                &s.h,
                Duration::from_secs(s.second),
                Duration::from_secs(1),
                hdrhistogram::serialization::interval_log::Tag::new(which.tag()),
            );
        }
        s.h.reset();
    }

    fn write_open(&mut self) {
        self.write(Interval::Chain);
        self.write(Interval::E2e);
    }
}
