//! The charts' data: one point every `decimation` ticks (the measurement of tick k joined
//! with the controller's command of tick k, which carries that tick's reference), over the
//! last seconds. The local monitor joins every sample it gets; a remote monitor joins the
//! bridge's decimated ones (the same ticks: seq divisible by the decimation).

use std::collections::VecDeque;
use trms_contract::samples::{CommandV2, MeasurementV2};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChartPoint {
    pub t_s: f64,
    pub angle: [f64; 2],
    pub reference: [f64; 2],
    pub applied_duty: [f64; 2],
}

/// Points of the last `span_s` seconds (run time).
pub struct Chart {
    points: VecDeque<ChartPoint>,
    span_s: f64,
}

impl Chart {
    pub fn new(span_s: f64) -> Self {
        Self {
            points: VecDeque::new(),
            span_s,
        }
    }
    pub fn span_s(&self) -> f64 {
        self.span_s
    }
    pub fn push(&mut self, p: ChartPoint) {
        // A restarted run (time went back): start over.
        if self.points.back().is_some_and(|l| p.t_s < l.t_s) {
            self.points.clear();
        }
        self.points.push_back(p);
        while self
            .points
            .front()
            .is_some_and(|f| f.t_s < p.t_s - self.span_s)
        {
            self.points.pop_front();
        }
    }
    pub fn points(&self) -> impl Iterator<Item = &ChartPoint> {
        self.points.iter()
    }
    pub fn len(&self) -> usize {
        self.points.len()
    }
    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }
}

const SLOTS: usize = 64;

/// Joins measurement k and command k of the decimated ticks (whichever comes first waits).
pub struct Joiner {
    decimation: u64,
    dt: f64,
    meas: [Option<MeasurementV2>; SLOTS],
    cmds: [Option<CommandV2>; SLOTS],
}

impl Joiner {
    pub fn new(decimation: u64, dt: f64) -> Self {
        Self {
            decimation: decimation.max(1),
            dt,
            meas: [None; SLOTS],
            cmds: [None; SLOTS],
        }
    }

    fn slot(&self, seq: u64) -> usize {
        ((seq / self.decimation) % SLOTS as u64) as usize
    }

    fn wanted(&self, seq: u64) -> bool {
        seq.is_multiple_of(self.decimation)
    }

    fn join(&self, m: &MeasurementV2, c: &CommandV2) -> ChartPoint {
        ChartPoint {
            t_s: m.stamp.seq as f64 * self.dt,
            angle: m.angle,
            reference: c.ref_raw,
            applied_duty: m.applied_duty,
        }
    }

    pub fn measurement(&mut self, m: &MeasurementV2) -> Option<ChartPoint> {
        if !self.wanted(m.stamp.seq) {
            return None;
        }
        let i = self.slot(m.stamp.seq);
        match self.cmds[i] {
            Some(c) if c.stamp.seq == m.stamp.seq => {
                self.cmds[i] = None;
                Some(self.join(m, &c))
            }
            _ => {
                self.meas[i] = Some(*m);
                None
            }
        }
    }

    pub fn command(&mut self, c: &CommandV2) -> Option<ChartPoint> {
        if !self.wanted(c.stamp.seq) {
            return None;
        }
        let i = self.slot(c.stamp.seq);
        match self.meas[i] {
            Some(m) if m.stamp.seq == c.stamp.seq => {
                self.meas[i] = None;
                Some(self.join(&m, c))
            }
            _ => {
                self.cmds[i] = Some(*c);
                None
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimated_ticks_join_in_either_order_and_old_points_leave() {
        let mut j = Joiner::new(10, 1e-3);
        let mut ch = Chart::new(0.5);
        for k in 0..2000u64 {
            let mut m = MeasurementV2::default();
            m.stamp.seq = k;
            m.angle = [k as f64, 0.0];
            let mut c = CommandV2::default();
            c.stamp.seq = k;
            c.ref_raw = [0.0, k as f64];
            let p = if k % 20 == 0 {
                j.command(&c).or(j.measurement(&m))
            } else {
                j.measurement(&m).or(j.command(&c))
            };
            if let Some(p) = p {
                assert_eq!(p.angle[0], p.reference[1]);
                ch.push(p);
            }
        }
        assert_eq!(ch.len(), 51, "0.5 s of points every 10 ms, both ends");
        assert!((ch.points().last().unwrap().t_s - 1.99).abs() < 1e-9);
    }
}
