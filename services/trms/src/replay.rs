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

use serde::Serialize;
use std::path::Path;
use trms_contract::binlog::{self, Frame, LogError, ReadReport};
use trms_contract::run::segment_file;
use trms_contract::samples::{CommandV2, EstimateV2, MeasurementV1, Sample, Start};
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

/// Every sample of a run's log, by seq (all segments).
#[derive(Default)]
pub struct Log {
    pub meas: BySeq<MeasurementV1>,
    pub est: BySeq<EstimateV2>,
    /// The controller's command of each tick (other publishers' commands are set aside).
    pub cmd: BySeq<CommandV2>,
    pub foreign_commands: u64,
    pub segments: u32,
    pub read: ReadReport,
}

/// Reads `samples.bin`, `samples.1.bin`, ... of a run directory. No segment at all, or a
/// file that is not a sample log, is an error; damaged frames are skipped and counted.
pub fn load(dir: &Path) -> anyhow::Result<Log> {
    use anyhow::Context;
    let mut log = Log::default();
    for n in 0.. {
        let p = dir.join(segment_file("samples.bin", n));
        if !p.exists() {
            break;
        }
        let f = std::fs::File::open(&p).with_context(|| format!("cannot read {}", p.display()))?;
        let rep = binlog::read_all(std::io::BufReader::new(f), |fr| log.add(fr))
            .map_err(|e: LogError| anyhow::anyhow!("{}: {e}", p.display()))?;
        log.segments += 1;
        log.read.frames += rep.frames;
        log.read.corrupt += rep.corrupt;
        log.read.skipped_bytes += rep.skipped_bytes;
        log.read.truncated_tail_bytes += rep.truncated_tail_bytes;
    }
    log.meas.finish();
    log.est.finish();
    log.cmd.finish();
    if log.segments == 0 {
        anyhow::bail!(
            "no sample log in {} (samples.bin): is it a run directory?",
            dir.display()
        );
    }
    Ok(log)
}

impl Log {
    fn add(&mut self, f: Frame) {
        match f {
            Frame::Measurement(m) if !m.stamp.is_end_of_run() => {
                self.meas.push(m);
            }
            Frame::Estimate(e) if !e.stamp.is_end_of_run() => {
                self.est.push(e);
            }
            Frame::Command(c) if !c.stamp.is_end_of_run() => {
                if c.from_controller() {
                    self.cmd.push(c);
                } else {
                    self.foreign_commands += 1;
                }
            }
            _ => {}
        }
    }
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
#[derive(Debug, Clone, Copy, Serialize)]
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

#[derive(Debug, Default)]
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

/// Replays the log through `obs` and `ctl`. `what_if`: the step functions are not the run's
/// own, so the delta1 the observer gets is the replayed controller's, not the recorded one.
pub fn replay(
    log: &Log,
    mut obs: Observer,
    mut ctl: Controller,
    dt: f64,
    what_if: bool,
) -> Outcome {
    let mut out = Outcome {
        ticks: log.meas.len() as u64,
        ..Default::default()
    };
    let diverge = |out: &mut Outcome, d: Divergence| {
        if out.first_divergence.is_none() {
            out.first_divergence = Some(d);
        }
    };
    // The observer's state is known until a step it made on input the log lacks.
    let mut obs_known = true;
    let mut prev_cmd: Option<trms_core::control::Command> = None;
    let mut prev_seq: Option<u64> = None;
    let mut prev_est: Option<u64> = None;
    let (mut meas, mut cmds) = (log.meas.cursor(), log.cmd.cursor());
    for (k, rec_e) in log.est.iter() {
        // The observer's last step was on the previous estimate the log holds.
        let last_est = prev_est.replace(k);
        let Some(m) = meas.get(k) else {
            // The observer stepped on a measurement the log does not hold.
            out.unreplayable += 1;
            obs_known = false;
            continue;
        };
        match rec_e.start() {
            Start::Continuing => {}
            Start::NewProcess => {
                obs.restart();
                obs_known = true;
            }
            Start::AfterGap => {
                obs.restart_after_gap(last_est.map_or(0, |l| k.saturating_sub(l + 1)));
                obs_known = true;
            }
        }
        let delta1 = if what_if {
            prev_cmd
                .filter(|_| prev_seq == Some(k.wrapping_sub(1)))
                .map(|c| c.delta1)
        } else {
            rec_e.delta1_input()
        };
        let e = obs.step(&m.measurement(), delta1);
        if obs_known && !what_if {
            out.estimates_compared += 1;
            if let Some((field, recorded, replayed)) = compare_estimate(&e, rec_e) {
                let why =
                    "the observer computed another value from the same measurement and delta1"
                        .into();
                diverge(
                    &mut out,
                    Divergence {
                        tick: k,
                        stage: "estimate",
                        field,
                        recorded,
                        replayed,
                        why,
                    },
                );
            }
        }
        let Some(rec_c) = cmds.get(k) else {
            continue; // The controller did not step on this estimate (dead, stopped, or lost).
        };
        if rec_c.restarted() {
            ctl.restart();
        }
        // The run's own replay feeds the controller the recorded estimate (what it got);
        // a what-if feeds it the replayed one.
        let est = if what_if { e } else { rec_e.estimate() };
        let (r, c) = ctl.step(k, &est);
        ctl.after_output();
        prev_cmd = Some(c);
        prev_seq = Some(k);
        out.commands_compared += 1;
        if let Some((field, recorded, replayed)) = compare_command(&c, &r, rec_c) {
            let why = if what_if {
                "a what-if: another configuration or law".to_string()
            } else if !obs_known {
                "the log lacks a measurement the observer had before this tick".to_string()
            } else {
                "the controller computed another value from the same estimate".to_string()
            };
            diverge(
                &mut out,
                Divergence {
                    tick: k,
                    stage: "command",
                    field,
                    recorded,
                    replayed,
                    why,
                },
            );
        }
        out.rows.push(ReplayRow {
            seq: k,
            t: k as f64 * dt,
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
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use trms_contract::samples::Stamp;

    fn meas(seq: u64, angle: f64) -> MeasurementV1 {
        MeasurementV1 {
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
        let found = |c: &mut Cursor<'_, MeasurementV1>, k| c.get(k).map(|m| m.angle[0]);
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
