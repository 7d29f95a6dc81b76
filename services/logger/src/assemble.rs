//! Joins the three topics into ticks: rings indexed by seq, rows handed out in seq order,
//! every seq of every topic either received or counted missing, every tick either assembled
//! or counted incomplete.

use trms_contract::samples::{CommandV2, EstimateV2, MeasurementV2};
use trms_contract::summary::Seqs;
use trms_core::sim::TickRecord;

/// Ticks the rings hold: twice the subscriber buffers, so a drained burst always fits.
pub const RING: usize = 2048;
/// A tick still incomplete this many ticks after a later command has lost a sample.
const GIVE_UP_TICKS: u64 = 64;
/// Marks an empty ring slot (no real seq is this).
const EMPTY: u64 = u64::MAX - 1;

/// What became of one tick.
pub enum Tick<'a> {
    Row(&'a TickRecord, &'a CommandV2),
    /// Not assembled: its measurement, estimate or command was lost upstream, or overwritten
    /// in the subscriber's buffer while the logger lagged.
    Lost(u64),
}

pub struct Assembler {
    meas: Vec<MeasurementV2>,
    est: Vec<EstimateV2>,
    cmds: Vec<CommandV2>,
    next_row: u64,
    max_cmd: Option<u64>,
    pub measurement: Seqs,
    pub estimate: Seqs,
    pub command: Seqs,
    pub incomplete: u64,
    pub rows: u64,
    dt: f64,
}

fn slot(k: u64) -> usize {
    (k % RING as u64) as usize
}

impl Assembler {
    pub fn new(dt: f64) -> Self {
        let mut m = MeasurementV2::default();
        m.stamp.seq = EMPTY;
        let mut e = EstimateV2::default();
        e.stamp.seq = EMPTY;
        let mut c = CommandV2::default();
        c.stamp.seq = EMPTY;
        Self {
            meas: vec![m; RING],
            est: vec![e; RING],
            cmds: vec![c; RING],
            next_row: 0,
            max_cmd: None,
            measurement: Seqs::default(),
            estimate: Seqs::default(),
            command: Seqs::default(),
            incomplete: 0,
            rows: 0,
            dt,
        }
    }

    pub fn measurement(&mut self, m: &MeasurementV2) {
        self.measurement.see(m.stamp.seq);
        self.meas[slot(m.stamp.seq)] = *m;
    }

    pub fn estimate(&mut self, e: &EstimateV2) {
        self.estimate.see(e.stamp.seq);
        self.est[slot(e.stamp.seq)] = *e;
    }

    pub fn command(&mut self, c: &CommandV2) {
        let k = c.stamp.seq;
        if self.max_cmd.is_none() {
            // The first row of this segment is the first command's tick.
            self.next_row = k;
        }
        self.command.see(k);
        self.max_cmd = Some(self.max_cmd.map_or(k, |m| m.max(k)));
        // A rogue publisher's bad command never replaces the controller's valid one.
        let s = &mut self.cmds[slot(k)];
        if s.stamp.seq != k || !trms_core::gate::duty_is_valid(s.duty()) {
            *s = *c;
        }
    }

    /// The seq of the last row handed out (for health reports).
    pub fn last_row(&self) -> u64 {
        self.next_row.saturating_sub(1)
    }

    /// Hands every tick that can be decided now to `tick`, in seq order: a row (with its
    /// command), or lost (a sample of it will never come). `draining`: nothing more will
    /// come, so an incomplete tick is lost at once.
    pub fn assemble(&mut self, draining: bool, mut tick: impl FnMut(Tick<'_>)) {
        while let Some(maxc) = self.max_cmd {
            if self.next_row > maxc {
                break;
            }
            let k = self.next_row;
            let (m, e, c) = (&self.meas[slot(k)], &self.est[slot(k)], &self.cmds[slot(k)]);
            if m.stamp.seq != k || e.stamp.seq != k || c.stamp.seq != k {
                if maxc - k > GIVE_UP_TICKS || draining {
                    tick(Tick::Lost(k));
                    self.incomplete += 1;
                    self.next_row += 1;
                    continue;
                }
                break;
            }
            let rec = TickRecord {
                k,
                t_s: k as f64 * self.dt,
                reference: c.reference(),
                truth: m.truth(),
                measurement: m.measurement(),
                estimate: e.estimate(),
                command: c.command(),
                applied: m.measurement().applied_duty,
            };
            tick(Tick::Row(&rec, c));
            self.rows += 1;
            self.next_row += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(k: u64) -> (MeasurementV2, EstimateV2, CommandV2) {
        let mut m = MeasurementV2::default();
        m.stamp.seq = k;
        let mut e = EstimateV2::default();
        e.stamp.seq = k;
        let mut c = CommandV2::default();
        c.stamp.seq = k;
        c.duty = [0.1, 0.2];
        (m, e, c)
    }

    #[test]
    fn rows_come_in_order_and_losses_are_counted() {
        let mut a = Assembler::new(1e-3);
        let mut seen = Vec::new();
        for k in 5..10 {
            let (m, e, c) = at(k);
            a.measurement(&m);
            if k != 7 {
                a.estimate(&e);
            }
            a.command(&c);
        }
        let label = |t: Tick<'_>| match t {
            Tick::Row(r, _) => (r.k, true),
            Tick::Lost(k) => (k, false),
        };
        a.assemble(false, |t| seen.push(label(t)));
        assert_eq!(seen, [(5, true), (6, true)], "7 may still come");
        a.assemble(true, |t| seen.push(label(t)));
        let rows: Vec<u64> = seen.iter().filter(|t| t.1).map(|t| t.0).collect();
        assert_eq!(rows, [5, 6, 8, 9]);
        assert_eq!(seen[2], (7, false), "lost, in its place");
        assert_eq!((a.rows, a.incomplete), (4, 1));
        assert_eq!(a.estimate.missed, 1);
    }

    #[test]
    fn a_rogue_command_never_replaces_the_valid_one() {
        let mut a = Assembler::new(1e-3);
        let (m, e, c) = at(0);
        a.measurement(&m);
        a.estimate(&e);
        a.command(&c);
        let mut rogue = c;
        rogue.duty = [f64::NAN, 0.0];
        a.command(&rogue);
        let mut duty = None;
        a.assemble(true, |t| {
            if let Tick::Row(_, c) = t {
                duty = Some(c.duty)
            }
        });
        assert_eq!(duty, Some([0.1, 0.2]));
    }
}
