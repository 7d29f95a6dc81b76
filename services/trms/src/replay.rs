//! Replay of a recorded run: the observer and the controller re-run in-process over the
//! measurements of the run's sample log, fed exactly what the stack fed them.
//!
//! The log holds what each stage saw and did: the observer stepped on measurement k exactly
//! when its estimate k is in the log, with the delta1 input and the restart flag the estimate
//! records; the controller stepped on estimate k exactly when a command k of the controller is
//! in the log (with its restart flag). So with the run's own configuration every recomputed
//! command is bit for bit a recorded one, and the first one that is not names a tick where
//! the code or its inputs differ. With another configuration or law it is a what-if: the new
//! commands beside the recorded ones.
//!
//! A log is replayed as it is read ([`stream`]): memory stays at the few frames between the
//! topics' positions in the file (at most [`WINDOW_TICKS`] ticks of them), whatever the run's
//! length. Only a log whose seqs fall somewhere (a restart's overlap), or with a sample more
//! than that late, is read into memory and sorted first ([`load`]).

use serde::Serialize;
use std::collections::VecDeque;
use std::ops::ControlFlow;
use std::path::Path;
use trms_contract::binlog::{self, Frame, LogError, ReadReport};
use trms_contract::run::segment_file;
use trms_contract::samples::{CommandV2, EstimateV2, MeasurementV2, Sample, Start};
use trms_core::control::Controller;
use trms_core::observer::{Estimate, Observer};
use trms_core::Axes;

/// Samples of one topic in seq order, one per seq (the last logged of a seq wins). Pushed in
/// log order, which is seq order but for a restart's overlap, and sorted once: an hour's log
/// is millions of samples, and a tree node per sample cost as much as the replay itself.
pub struct BySeq<T> {
    v: Vec<T>,
    sorted: bool,
}

impl<T> Default for BySeq<T> {
    fn default() -> Self {
        Self {
            v: Vec::new(),
            sorted: true,
        }
    }
}

impl<T: Sample> BySeq<T> {
    fn push(&mut self, x: T) {
        if let Some(last) = self.v.last() {
            self.sorted &= last.stamp().seq < x.stamp().seq;
        }
        self.v.push(x);
    }

    /// Sorts (stably: equal seqs keep their log order) and keeps the last of each seq.
    fn finish(&mut self) {
        if self.sorted {
            return;
        }
        self.v.sort_by_key(|x| x.stamp().seq);
        let mut out: Vec<T> = Vec::with_capacity(self.v.len());
        for x in self.v.drain(..) {
            match out.last_mut() {
                Some(last) if last.stamp().seq == x.stamp().seq => *last = x,
                _ => out.push(x),
            }
        }
        self.v = out;
        self.sorted = true;
    }

    pub fn len(&self) -> usize {
        self.v.len()
    }

    pub fn iter(&self) -> impl Iterator<Item = (u64, &T)> {
        self.v.iter().map(|x| (x.stamp().seq, x))
    }

    /// A reader for lookups in ascending order (see [`Cursor`]).
    pub fn cursor(&self) -> Cursor<'_, T> {
        debug_assert!(self.sorted);
        Cursor { v: &self.v, i: 0 }
    }
}

/// Looks samples up by seq, each lookup starting where the last one ended: a pass over the run
/// in order steps once per sample instead of a binary search per tick (two per tick, each a
/// chain of cache misses through the whole log, were a sixth of a replay's time). A seq
/// behind the last one is searched for from the start.
pub struct Cursor<'a, T> {
    v: &'a [T],
    /// The first sample whose seq is not below the last one looked up.
    i: usize,
}

impl<'a, T: Sample> Cursor<'a, T> {
    pub fn get(&mut self, seq: u64) -> Option<&'a T> {
        if self.i > 0 && self.v[self.i - 1].stamp().seq >= seq {
            self.i = self.v.partition_point(|x| x.stamp().seq < seq);
        }
        while self.v.get(self.i).is_some_and(|x| x.stamp().seq < seq) {
            self.i += 1;
        }
        self.v.get(self.i).filter(|x| x.stamp().seq == seq)
    }
}

/// What the log held besides the loop's samples, whichever way it was read.
#[derive(Debug, Default, Clone)]
pub struct LogCounts {
    pub segments: u32,
    pub read: ReadReport,
    /// Commands on the command topic that the controller did not compute (set aside).
    pub foreign_commands: u64,
}

/// Every sample of a run's log, by seq (all segments).
#[derive(Default)]
pub struct Log {
    pub meas: BySeq<MeasurementV2>,
    pub est: BySeq<EstimateV2>,
    /// The controller's command of each tick (other publishers' commands are set aside).
    pub cmd: BySeq<CommandV2>,
    pub counts: LogCounts,
}

/// A frame as the replay files it: one of the topics it replays (measurement, estimate,
/// command: the index of its queue), or a command the controller did not compute (a rogue
/// publisher), or nothing (the end-of-run markers). The frame itself stays where it is, to be
/// moved once into where it is kept.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Record {
    Topic(usize, u64),
    Foreign,
}

fn record(f: &Frame) -> Option<Record> {
    let (topic, stamp) = match f {
        Frame::Measurement(m) => (0, m.stamp),
        Frame::Estimate(e) => (1, e.stamp),
        Frame::Command(c) if !c.from_controller() && !c.stamp.is_end_of_run() => {
            return Some(Record::Foreign)
        }
        Frame::Command(c) => (2, c.stamp),
    };
    (!stamp.is_end_of_run()).then_some(Record::Topic(topic, stamp.seq))
}

/// Streams `samples.bin`, `samples.1.bin`, ... of a run directory through `f`, in log order,
/// until `f` says stop. No segment at all, or a file that is not a sample log, is an error;
/// damaged frames are skipped and counted.
fn read_segments(
    dir: &Path,
    mut f: impl FnMut(Frame) -> ControlFlow<()>,
) -> anyhow::Result<LogCounts> {
    use anyhow::Context;
    let mut counts = LogCounts::default();
    for n in 0.. {
        let p = dir.join(segment_file("samples.bin", n));
        if !p.exists() {
            break;
        }
        let file =
            std::fs::File::open(&p).with_context(|| format!("cannot read {}", p.display()))?;
        let mut stopped = false;
        let rep = binlog::read_until(file, |fr| {
            let flow = f(fr);
            stopped = flow.is_break();
            flow
        })
        .map_err(|e: LogError| anyhow::anyhow!("{}: {e}", p.display()))?;
        counts.segments += 1;
        counts.read.frames += rep.frames;
        counts.read.corrupt += rep.corrupt;
        counts.read.skipped_bytes += rep.skipped_bytes;
        counts.read.truncated_tail_bytes += rep.truncated_tail_bytes;
        if stopped {
            break;
        }
    }
    if counts.segments == 0 {
        anyhow::bail!(
            "no sample log in {} (samples.bin): is it a run directory?",
            dir.display()
        );
    }
    Ok(counts)
}

/// Reads every segment of a run's log into memory, sorted by seq: the replay of a log whose
/// seqs do not rise through the file (a restart's overlap), which [`stream`] cannot join.
pub fn load(dir: &Path) -> anyhow::Result<Log> {
    let mut log = Log::default();
    let mut foreign = 0;
    let counts = read_segments(dir, |f| {
        match (record(&f), f) {
            (Some(Record::Foreign), _) => foreign += 1,
            (None, _) => {}
            (Some(Record::Topic(..)), Frame::Measurement(m)) => log.meas.push(m),
            (Some(Record::Topic(..)), Frame::Estimate(e)) => log.est.push(e),
            (Some(Record::Topic(..)), Frame::Command(c)) => log.cmd.push(c),
        }
        ControlFlow::Continue(())
    })?;
    log.counts = LogCounts {
        foreign_commands: foreign,
        ..counts
    };
    log.meas.finish();
    log.est.finish();
    log.cmd.finish();
    Ok(log)
}

/// A streamed replay's result.
pub struct Replayed {
    pub outcome: Outcome,
    pub counts: LogCounts,
    /// The most frames held at once, waiting for the other topics of their tick.
    pub held_peak: usize,
}

pub enum Streamed {
    Done(Box<Replayed>),
    /// A topic's seqs fall or repeat somewhere in the log: replay it from [`load`].
    Unsorted,
}

/// How far the log may run ahead of a tick before the tick's missing samples are taken to be
/// missing, in ticks (10 s at 1 kHz). The logger writes every topic within a poll (10 ms) of
/// the others, so only a stage that was stopped or starved for longer than this publishes a
/// sample later; that sample then arrives after its tick was replayed, and the log is
/// replayed from memory instead (see [`Streamed::Unsorted`]).
const WINDOW_TICKS: u64 = 10_000;

/// Replays a run's log as it reads it, front to back. The logger writes each topic in seq
/// order, a poll's worth of one topic after the other's, so joining the three topics into
/// ticks needs only the frames between their positions in the file, at most
/// [`WINDOW_TICKS`] ticks of them: a replay of an hour's log needs no more memory than one
/// of a minute's, also when a stage died or was stopped. A log where a topic's seqs do not
/// rise (a restart's overlap, a duplicate), or a sample that comes after its tick was
/// replayed, is reported as [`Streamed::Unsorted`].
pub fn stream(dir: &Path, r: Replayer) -> anyhow::Result<Streamed> {
    stream_within(dir, r, WINDOW_TICKS)
}

fn stream_within(dir: &Path, mut r: Replayer, window: u64) -> anyhow::Result<Streamed> {
    let mut join = Join {
        window,
        ..Join::default()
    };
    // An unsorted log is read no further: it is replayed from memory instead.
    let counts = read_segments(dir, |f| {
        join.push(f, &mut r);
        if join.unsorted {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    })?;
    if join.unsorted {
        return Ok(Streamed::Unsorted);
    }
    join.emit(&mut r, true);
    Ok(Streamed::Done(Box::new(Replayed {
        outcome: r.finish(join.measurements),
        counts: LogCounts {
            foreign_commands: join.foreign_commands,
            ..counts
        },
        held_peak: join.held_peak,
    })))
}

/// The three topics' frames not yet joined into a tick, each queue in rising seq order.
#[derive(Default)]
struct Join {
    meas: VecDeque<MeasurementV2>,
    est: VecDeque<EstimateV2>,
    cmd: VecDeque<CommandV2>,
    /// The last seq queued of each topic (measurement, estimate, command).
    last: [Option<u64>; 3],
    /// The highest seq of any topic so far.
    horizon: u64,
    /// Every tick up to this one is replayed or given up: a sample of it now is late.
    done: Option<u64>,
    /// See [`WINDOW_TICKS`].
    window: u64,
    unsorted: bool,
    measurements: u64,
    foreign_commands: u64,
    held_peak: usize,
}

impl Join {
    fn push(&mut self, f: Frame, r: &mut Replayer) {
        if self.unsorted {
            return;
        }
        let (topic, seq) = match record(&f) {
            Some(Record::Topic(topic, seq)) => (topic, seq),
            Some(Record::Foreign) => {
                self.foreign_commands += 1;
                return;
            }
            None => return,
        };
        let late = self.done.is_some_and(|d| seq <= d);
        if late || self.last[topic].is_some_and(|l| l >= seq) {
            self.unsorted = true;
            return;
        }
        self.last[topic] = Some(seq);
        self.horizon = self.horizon.max(seq);
        match f {
            Frame::Measurement(m) => {
                self.measurements += 1;
                self.meas.push_back(m);
            }
            Frame::Estimate(e) => self.est.push_back(e),
            Frame::Command(c) => self.cmd.push_back(c),
        }
        self.held_peak = self
            .held_peak
            .max(self.meas.len() + self.est.len() + self.cmd.len());
        self.emit(r, false);
    }

    /// Replays every estimate whose measurement and command are known to be there or not:
    /// a later seq of their topic is queued, the log has run a window past them, or it has
    /// `ended`. With no estimate waiting, gives up the measurements and commands a window
    /// behind (a dead observer's ticks).
    fn emit(&mut self, r: &mut Replayer, ended: bool) {
        loop {
            let Some(k) = self.est.front().map(|e| e.stamp.seq) else {
                if let Some(cut) = self.horizon.checked_sub(self.window) {
                    settled(&mut self.meas, cut, true);
                    settled(&mut self.cmd, cut, true);
                    self.done = self.done.max(Some(cut.saturating_sub(1)));
                }
                return;
            };
            let known = ended || self.horizon >= k.saturating_add(self.window);
            if !(settled(&mut self.meas, k, known) && settled(&mut self.cmd, k, known)) {
                return;
            }
            // Replayed where the queues hold them (a sample is some 150 bytes: copying each
            // out of its queue cost more than a tenth of a replay's time).
            let (m, c) = (at_front(&self.meas, k), at_front(&self.cmd, k));
            let (had_m, had_c) = (m.is_some(), c.is_some());
            if let Some(e) = self.est.front() {
                r.tick(k, e, m, c);
                self.done = Some(k);
            }
            self.est.pop_front();
            if had_m {
                self.meas.pop_front();
            }
            if had_c {
                self.cmd.pop_front();
            }
        }
    }
}

/// Drops what comes before seq `k` (no estimate of its tick is left to come); whether the
/// queue can now say if `k` is in the log (`ended`: the log says it by its end).
fn settled<T: Sample>(q: &mut VecDeque<T>, k: u64, ended: bool) -> bool {
    while q.front().is_some_and(|x| x.stamp().seq < k) {
        q.pop_front();
    }
    ended || !q.is_empty()
}

/// The queue's first sample if it is of seq `k`.
fn at_front<T: Sample>(q: &VecDeque<T>, k: u64) -> Option<&T> {
    q.front().filter(|x| x.stamp().seq == k)
}

/// The first recomputed value that is not the recorded one.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Divergence {
    pub tick: u64,
    /// `estimate` or `command`.
    pub stage: &'static str,
    pub field: &'static str,
    pub recorded: [f64; 2],
    pub replayed: [f64; 2],
    pub why: String,
}

/// One tick of the replay, for the what-if CSV and plots.
#[derive(Debug, Clone, Copy, Serialize, PartialEq)]
pub struct ReplayRow {
    pub seq: u64,
    pub t: f64,
    pub ref_h: f64,
    pub ref_v: f64,
    pub a_h: f64,
    pub a_v: f64,
    pub recorded_u_h: f64,
    pub recorded_u_v: f64,
    pub replayed_u_h: f64,
    pub replayed_u_v: f64,
    pub recorded_delta1_h: f64,
    pub recorded_delta1_v: f64,
    pub replayed_delta1_h: f64,
    pub replayed_delta1_v: f64,
}

#[derive(Debug, Default, PartialEq)]
pub struct Outcome {
    /// Measurements in the log.
    pub ticks: u64,
    pub estimates_compared: u64,
    pub commands_compared: u64,
    pub first_divergence: Option<Divergence>,
    pub rows: Vec<ReplayRow>,
    /// Ticks skipped because the log lacks what the stage had (e.g. a logger outage).
    pub unreplayable: u64,
}

fn a(x: Axes<f64>) -> [f64; 2] {
    [x.h, x.v]
}

/// Bit for bit (NaN equal to NaN of the same bits).
fn same(x: [f64; 2], y: [f64; 2]) -> bool {
    x[0].to_bits() == y[0].to_bits() && x[1].to_bits() == y[1].to_bits()
}

fn compare_estimate(e: &Estimate, r: &EstimateV2) -> Option<(&'static str, [f64; 2], [f64; 2])> {
    [
        ("angle", a(e.angle), r.angle),
        ("rate", a(e.rate), r.rate),
        ("rotor", a(e.rotor), r.rotor),
        ("disturbance", a(e.disturbance), r.disturbance),
        ("smdo_s", a(e.smdo_s), r.smdo_s),
        ("reaction", a(e.reaction), r.reaction),
    ]
    .into_iter()
    .find(|(_, x, y)| !same(*x, *y))
    .map(|(f, x, y)| (f, y, x))
}

fn compare_command(
    c: &trms_core::control::Command,
    rf: &trms_core::reference::RefSample,
    r: &CommandV2,
) -> Option<(&'static str, [f64; 2], [f64; 2])> {
    [
        ("duty", a(c.duty), r.duty),
        ("delta1", a(c.delta1), r.delta1),
        ("surface", a(c.surface), r.surface),
        ("ref_pos", a(rf.pos), r.ref_pos),
        ("ref_vel", a(rf.vel), r.ref_vel),
    ]
    .into_iter()
    .find(|(_, x, y)| !same(*x, *y))
    .map(|(f, x, y)| (f, y, x))
}

/// The observer and the controller re-run tick by tick, each step compared with the recorded
/// one: one body for both ways of reading the log ([`replay`] from memory, [`stream`]).
pub struct Replayer {
    obs: Observer,
    ctl: Controller,
    dt: f64,
    /// The step functions are not the run's own, so the delta1 the observer gets is the
    /// replayed controller's, not the recorded one.
    what_if: bool,
    /// Keep a [`ReplayRow`] per command (for the what-if CSV and plots).
    keep_rows: bool,
    out: Outcome,
    /// The observer's state is known until a step it made on input the log lacks.
    obs_known: bool,
    prev_cmd: Option<trms_core::control::Command>,
    prev_seq: Option<u64>,
    prev_est: Option<u64>,
}

impl Replayer {
    pub fn new(obs: Observer, ctl: Controller, dt: f64, what_if: bool, keep_rows: bool) -> Self {
        Self {
            obs,
            ctl,
            dt,
            what_if,
            keep_rows,
            out: Outcome::default(),
            obs_known: true,
            prev_cmd: None,
            prev_seq: None,
            prev_est: None,
        }
    }

    /// `ticks`: the measurements in the log.
    fn finish(self, ticks: u64) -> Outcome {
        Outcome { ticks, ..self.out }
    }

    fn diverge(&mut self, d: Divergence) {
        if self.out.first_divergence.is_none() {
            self.out.first_divergence = Some(d);
        }
    }

    /// The recorded estimate of tick `k`, with that tick's measurement and the controller's
    /// command where the log holds them.
    fn tick(
        &mut self,
        k: u64,
        rec_e: &EstimateV2,
        m: Option<&MeasurementV2>,
        rec_c: Option<&CommandV2>,
    ) {
        // The observer's last step was on the previous estimate the log holds.
        let last_est = self.prev_est.replace(k);
        let Some(m) = m else {
            // The observer stepped on a measurement the log does not hold.
            self.out.unreplayable += 1;
            self.obs_known = false;
            return;
        };
        let e = self.observe(k, rec_e, m, last_est);
        let Some(rec_c) = rec_c else {
            return; // The controller did not step on this estimate (dead, stopped, or lost).
        };
        if rec_c.restarted() {
            self.ctl.restart();
        }
        // The run's own replay feeds the controller the recorded estimate (what it got);
        // a what-if feeds it the replayed one.
        let est = if self.what_if { e } else { rec_e.estimate() };
        let (r, c) = self.ctl.step(k, &est);
        self.ctl.after_output();
        self.prev_cmd = Some(c);
        self.prev_seq = Some(k);
        self.out.commands_compared += 1;
        if let Some((field, recorded, replayed)) = compare_command(&c, &r, rec_c) {
            let why = if self.what_if {
                "a what-if: another configuration or law"
            } else if !self.obs_known {
                "the log lacks a measurement the observer had before this tick"
            } else {
                "the controller computed another value from the same estimate"
            };
            self.diverge(Divergence {
                tick: k,
                stage: "command",
                field,
                recorded,
                replayed,
                why: why.into(),
            });
        }
        if self.keep_rows {
            self.out.rows.push(self.row(k, m, rec_c, &c));
        }
    }

    /// The observer's step on measurement `k`, begun as the recorded one began.
    fn observe(
        &mut self,
        k: u64,
        rec_e: &EstimateV2,
        m: &MeasurementV2,
        last_est: Option<u64>,
    ) -> Estimate {
        match rec_e.start() {
            Start::Continuing => {}
            Start::NewProcess => {
                self.obs.restart();
                self.obs_known = true;
            }
            Start::AfterGap => {
                self.obs
                    .restart_after_gap(last_est.map_or(0, |l| k.saturating_sub(l + 1)));
                self.obs_known = true;
            }
        }
        let delta1 = if self.what_if {
            self.prev_cmd
                .filter(|_| self.prev_seq == Some(k.wrapping_sub(1)))
                .map(|c| c.delta1)
        } else {
            rec_e.delta1_input()
        };
        let e = self.obs.step(&m.measurement(), delta1);
        if self.obs_known && !self.what_if {
            self.out.estimates_compared += 1;
            if let Some((field, recorded, replayed)) = compare_estimate(&e, rec_e) {
                self.diverge(Divergence {
                    tick: k,
                    stage: "estimate",
                    field,
                    recorded,
                    replayed,
                    why: "the observer computed another value from the same measurement and delta1"
                        .into(),
                });
            }
        }
        e
    }

    fn row(
        &self,
        k: u64,
        m: &MeasurementV2,
        rec_c: &CommandV2,
        c: &trms_core::control::Command,
    ) -> ReplayRow {
        ReplayRow {
            seq: k,
            t: k as f64 * self.dt,
            ref_h: rec_c.ref_raw[0],
            ref_v: rec_c.ref_raw[1],
            a_h: m.angle[0],
            a_v: m.angle[1],
            recorded_u_h: rec_c.duty[0],
            recorded_u_v: rec_c.duty[1],
            replayed_u_h: c.duty.h,
            replayed_u_v: c.duty.v,
            recorded_delta1_h: rec_c.delta1[0],
            recorded_delta1_v: rec_c.delta1[1],
            replayed_delta1_h: c.delta1.h,
            replayed_delta1_v: c.delta1.v,
        }
    }
}

/// Replays a log read into memory (see [`load`]).
pub fn replay(log: &Log, mut r: Replayer) -> Outcome {
    let (mut meas, mut cmds) = (log.meas.cursor(), log.cmd.cursor());
    for (k, e) in log.est.iter() {
        r.tick(k, e, meas.get(k), cmds.get(k));
    }
    r.finish(log.meas.len() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use trms_contract::samples::Stamp;
    use trms_core::config::Config;
    use trms_core::control::LawKind;
    use trms_core::model::RateState;
    use trms_core::plant::Measurement;
    use trms_core::scenario::{Scenario, ScenarioName};

    fn replayer(keep_rows: bool) -> Replayer {
        let cfg = Config::default();
        let sc = Scenario::new(ScenarioName::Square, &cfg.model().unwrap());
        let (obs, ctl) = trms_core::sim::build_loop(&cfg, &sc, LawKind::SmdoSmc).unwrap();
        Replayer::new(obs, ctl, cfg.loop_.dt(), false, keep_rows)
    }

    /// The frames a stack would log for `ticks` ticks: the default observer and controller
    /// stepped on a swinging beam's measurements, the observer fed the last command's delta1.
    fn frames(ticks: u64) -> Vec<Vec<Frame>> {
        let cfg = Config::default();
        let sc = Scenario::new(ScenarioName::Square, &cfg.model().unwrap());
        let (mut obs, mut ctl) = trms_core::sim::build_loop(&cfg, &sc, LawKind::SmdoSmc).unwrap();
        let (mut delta1, mut duty) = (None, Axes::splat(0.0));
        let mut topics = vec![Vec::new(), Vec::new(), Vec::new()];
        for k in 0..ticks {
            let t = k as f64 * 1e-3;
            let m = Measurement {
                angle: Axes {
                    h: 0.3 * (0.7 * t).sin(),
                    v: -0.5 + 0.4 * (1.1 * t).sin(),
                },
                rate: Axes::splat(f64::NAN),
                applied_duty: duty,
            };
            let e = obs.step(&m, delta1);
            let (r, c) = ctl.step(k, &e);
            ctl.after_output();
            let stamp = Stamp {
                seq: k,
                ..Default::default()
            };
            let truth = RateState::default();
            topics[0].push(Frame::Measurement(MeasurementV2::new(
                stamp, &m, &truth, 0, 0,
            )));
            let est = EstimateV2::new(stamp, &e, 0, 0, delta1, Start::Continuing);
            topics[1].push(Frame::Estimate(est));
            topics[2].push(Frame::Command(CommandV2::new(stamp, &c, &r, 0, false)));
            (delta1, duty) = (Some(c.delta1), c.duty);
        }
        topics
    }

    /// The topics interleaved as the logger writes them: `batch` of each in turn.
    fn as_logged(topics: &[Vec<Frame>], batch: usize) -> Vec<Frame> {
        let mut out = Vec::new();
        let n = topics.iter().map(Vec::len).max().unwrap_or(0);
        for i in (0..n).step_by(batch) {
            for t in topics {
                out.extend_from_slice(&t[i.min(t.len())..(i + batch).min(t.len())]);
            }
        }
        out
    }

    /// A run directory with `frames` as its samples.bin, removed on drop.
    struct RunDir(std::path::PathBuf);

    impl RunDir {
        fn new(name: &str, frames: &[Frame]) -> Self {
            Self::segmented(name, &[frames])
        }

        /// Each of `segments` in a file of its own: samples.bin, samples.1.bin, ...
        fn segmented(name: &str, segments: &[&[Frame]]) -> Self {
            let d = std::env::temp_dir().join(format!("trms-replay-{}-{name}", std::process::id()));
            std::fs::create_dir_all(&d).unwrap();
            for (n, frames) in segments.iter().enumerate() {
                let path = d.join(segment_file("samples.bin", n as u32));
                let mut f = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
                binlog::write_header(&mut f).unwrap();
                for fr in *frames {
                    match fr {
                        Frame::Measurement(m) => binlog::write_sample(&mut f, m),
                        Frame::Estimate(e) => binlog::write_sample(&mut f, e),
                        Frame::Command(c) => binlog::write_sample(&mut f, c),
                    }
                    .unwrap();
                }
            }
            Self(d)
        }
    }

    impl Drop for RunDir {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn streamed(dir: &RunDir) -> (Outcome, usize) {
        match stream(&dir.0, replayer(true)).unwrap() {
            Streamed::Done(r) => (r.outcome, r.held_peak),
            Streamed::Unsorted => panic!("streamed as unsorted"),
        }
    }

    fn loaded(dir: &RunDir) -> Outcome {
        replay(&load(&dir.0).unwrap(), replayer(true))
    }

    /// Read front to back, the replay is the one from memory, bit for bit, and holds no
    /// more than the frames of a logger's poll.
    #[test]
    fn a_streamed_replay_is_the_loaded_one_in_the_memory_of_a_poll() {
        let batch = 10;
        let dir = RunDir::new("stream", &as_logged(&frames(1500), batch));
        let (s, held) = streamed(&dir);
        assert_eq!(s.first_divergence, None, "{:?}", s.first_divergence);
        assert_eq!(
            (s.ticks, s.commands_compared, s.estimates_compared),
            (1500, 1500, 1500)
        );
        assert_eq!(s, loaded(&dir));
        assert!(held <= 3 * batch, "held {held} frames");
    }

    /// Gaps in every topic (a logger outage, damaged frames, a dead controller) and rogue
    /// commands: the streamed replay still is the loaded one.
    #[test]
    fn a_log_with_gaps_streams_as_it_loads() {
        let mut topics = frames(1200);
        topics[0].retain(|f| !(300..340).contains(&f.seq()) && f.seq() != 500);
        topics[1].retain(|f| !(300..320).contains(&f.seq()) && f.seq() != 900);
        topics[2].retain(|f| !(600..800).contains(&f.seq()));
        let mut rogue = CommandV2::default();
        rogue.stamp.seq = 650;
        topics[2].insert(400, Frame::Command(rogue));
        let dir = RunDir::new("gaps", &as_logged(&topics, 10));
        let (s, _) = streamed(&dir);
        assert_eq!(s, loaded(&dir));
        assert_eq!(s.unreplayable, 21, "{s:?}");
        assert!(s.commands_compared < 1000, "{}", s.commands_compared);
        let Streamed::Done(r) = stream(&dir.0, replayer(false)).unwrap() else {
            panic!("unsorted")
        };
        assert_eq!(r.counts.foreign_commands, 1);
    }

    /// A restart's overlap logs some ticks twice: streaming says so, and the replay from
    /// memory keeps the last of each seq and finds the run identical.
    #[test]
    fn an_overlap_is_replayed_from_memory() {
        let topics = frames(600);
        let mut log = as_logged(&topics, 10);
        for t in &topics {
            log.extend_from_slice(&t[400..420]);
        }
        let dir = RunDir::new("overlap", &log);
        assert!(matches!(
            stream(&dir.0, replayer(false)).unwrap(),
            Streamed::Unsorted
        ));
        let o = loaded(&dir);
        assert_eq!(o.first_divergence, None);
        assert_eq!((o.ticks, o.commands_compared), (600, 600));
    }

    fn topic_of(f: &Frame) -> usize {
        match f {
            Frame::Measurement(_) => 0,
            Frame::Estimate(_) => 1,
            Frame::Command(_) => 2,
        }
    }

    /// Whether some topic's seqs fail to rise through the log.
    fn unsorted(log: &[Frame]) -> bool {
        let mut last = [None; 3];
        log.iter().any(|f| {
            let t = topic_of(f);
            let was = last[t].replace(f.seq());
            was.is_some_and(|l| l >= f.seq())
        })
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(48))]
        /// Any log made of a run's frames, some dropped, a topic ending early, written in
        /// batches of any size over two segments, some frames repeated further on: with the
        /// default window streaming says it is unsorted exactly when a topic's seqs fall or
        /// repeat; with any window it otherwise replays it as the replay from memory does, bit
        /// for bit, holding no more than a window's frames.
        #[test]
        fn a_streamed_replay_is_the_loaded_one_on_any_log(
            batch in 1usize..40,
            drops in proptest::collection::vec((0usize..3, 0u64..300), 0..40),
            repeats in proptest::collection::vec((0usize..900, 0usize..900), 0..2),
            stops in proptest::option::of((0usize..3, 0u64..300)),
            split in proptest::option::of(0usize..900),
            window in proptest::prop_oneof![5u64..60, proptest::strategy::Just(WINDOW_TICKS)],
        ) {
            static FRAMES: std::sync::OnceLock<Vec<Vec<Frame>>> = std::sync::OnceLock::new();
            let mut topics = FRAMES.get_or_init(|| frames(300)).clone();
            for (t, seq) in &drops {
                topics[*t].retain(|f| f.seq() != *seq);
            }
            // A stage that dies for good: its topic ends early.
            if let Some((t, after)) = stops {
                topics[t].retain(|f| f.seq() < after);
            }
            let mut log = as_logged(&topics, batch);
            for (from, to) in repeats {
                if let Some(f) = log.get(from % log.len()).copied() {
                    log.insert((from % log.len()).max(to % log.len()), f);
                }
            }
            let at = split.map_or(log.len(), |s| s % (log.len() + 1));
            let dir = RunDir::segmented("prop", &[&log[..at], &log[at..]]);
            let loaded = loaded(&dir);
            match stream_within(&dir.0, replayer(true), window).unwrap() {
                Streamed::Done(r) => {
                    proptest::prop_assert!(!unsorted(&log));
                    proptest::prop_assert_eq!(r.counts.segments, 2);
                    proptest::prop_assert_eq!(r.outcome, loaded);
                    // At most a window of ticks, three frames each, and the topics' skew in
                    // the file (a batch, and a tick for each frame dropped or repeated).
                    let bound = 3 * (window as usize + batch + drops.len() + 2) + 3;
                    proptest::prop_assert!(r.held_peak <= bound, "held {} > {bound}", r.held_peak);
                }
                // A late sample only if the window is shorter than the log's skew.
                Streamed::Unsorted => proptest::prop_assert!(unsorted(&log) || window < WINDOW_TICKS),
            }
        }
    }

    fn meas(seq: u64, angle: f64) -> MeasurementV2 {
        MeasurementV2 {
            stamp: Stamp {
                seq,
                ..Default::default()
            },
            angle: [angle, 0.0],
            ..Default::default()
        }
    }

    /// In order, out of order (a restart's overlap) and twice: one per seq, in seq order,
    /// the last logged of a seq kept (as the stack's own last word on that tick).
    #[test]
    fn samples_by_seq_keep_the_last_of_each_seq_in_order() {
        let mut b = BySeq::default();
        for (seq, a) in [(1, 1.0), (2, 2.0), (5, 5.0), (3, 3.0), (5, 50.0), (4, 4.0)] {
            b.push(meas(seq, a));
        }
        b.finish();
        let got: Vec<(u64, f64)> = b.iter().map(|(k, m)| (k, m.angle[0])).collect();
        assert_eq!(
            got,
            [(1, 1.0), (2, 2.0), (3, 3.0), (4, 4.0), (5, 50.0)].to_vec()
        );
        assert_eq!(b.cursor().get(5).map(|m| m.angle[0]), Some(50.0));
        assert!(b.cursor().get(6).is_none());
        assert_eq!(b.len(), 5);
    }

    /// The cursor finds what a search would, in order, across gaps, and backwards.
    #[test]
    fn a_cursor_finds_each_seq_in_order_across_gaps_and_backwards() {
        let mut b = BySeq::default();
        for seq in [2, 3, 4, 9, 10, 20] {
            b.push(meas(seq, seq as f64));
        }
        b.finish();
        let mut c = b.cursor();
        let found = |c: &mut Cursor<'_, MeasurementV2>, k| c.get(k).map(|m| m.angle[0]);
        let forward: Vec<Option<f64>> = (0..=22).map(|k| found(&mut c, k)).collect();
        let want: Vec<Option<f64>> = (0..=22)
            .map(|k| [2, 3, 4, 9, 10, 20].contains(&k).then_some(k as f64))
            .collect();
        assert_eq!(forward, want);
        // Skipping ahead, then back to an earlier seq, then the same one twice.
        assert_eq!(found(&mut c, 3), Some(3.0));
        assert_eq!(found(&mut c, 20), Some(20.0));
        assert_eq!(found(&mut c, 9), Some(9.0));
        assert_eq!(found(&mut c, 9), Some(9.0));
        assert_eq!(found(&mut c, 8), None);
        assert_eq!(found(&mut c, 10), Some(10.0));
    }
}
