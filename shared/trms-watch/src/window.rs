//! One latency over a rolling window and since start: a ring of per-second histograms
//! (merged when a summary is asked for, a few times a second) beside one histogram of
//! everything. Two significant digits (1 %) are plenty for a display and keep a merge cheap.

use hdrhistogram::Histogram;
use trms_contract::monitor::{Pcts, StageLatency};

const NS_PER_S: u64 = 1_000_000_000;

fn histogram() -> Histogram<u64> {
    // Constant, valid bounds: creation cannot fail. Values above 10 s saturate.
    Histogram::new_with_bounds(1, 10 * NS_PER_S, 2).expect("histogram bounds")
}

pub struct Rolling {
    buckets: Vec<Histogram<u64>>,
    over: Vec<u64>,
    /// Start of the newest bucket (ns, the caller's clock), and its index.
    newest_start_ns: Option<u64>,
    newest: usize,
    bucket_ns: u64,
    since: Histogram<u64>,
    over_since: u64,
    budget_ns: u64,
}

impl Rolling {
    /// A window of `window_s` whole seconds (at least 1) and a budget.
    pub fn new(window_s: u32, budget_ns: u64) -> Self {
        let n = window_s.max(1) as usize;
        Self {
            buckets: (0..n).map(|_| histogram()).collect(),
            over: vec![0; n],
            newest_start_ns: None,
            newest: 0,
            bucket_ns: NS_PER_S,
            since: histogram(),
            over_since: 0,
            budget_ns,
        }
    }

    pub fn window_s(&self) -> f64 {
        (self.buckets.len() as u64 * self.bucket_ns) as f64 / 1e9
    }

    /// Moves the window to `now_ns`, emptying the buckets that fell out of it.
    fn advance(&mut self, now_ns: u64) {
        let start = *self.newest_start_ns.get_or_insert(now_ns);
        if now_ns < start + self.bucket_ns {
            return;
        }
        let steps = (now_ns - start) / self.bucket_ns;
        for _ in 0..steps.min(self.buckets.len() as u64) {
            self.newest = (self.newest + 1) % self.buckets.len();
            self.buckets[self.newest].reset();
            self.over[self.newest] = 0;
        }
        self.newest_start_ns = Some(start + steps * self.bucket_ns);
    }

    /// One value (ns) observed at `now_ns`.
    pub fn record(&mut self, now_ns: u64, value_ns: u64) {
        self.advance(now_ns);
        let v = value_ns.max(1);
        self.buckets[self.newest].saturating_record(v);
        self.since.saturating_record(v);
        if value_ns > self.budget_ns {
            self.over[self.newest] += 1;
            self.over_since += 1;
        }
    }

    fn pcts(h: &Histogram<u64>, over: u64) -> Pcts {
        let us = |ns: u64| ns as f64 / 1e3;
        if h.is_empty() {
            return Pcts::default();
        }
        Pcts {
            count: h.len(),
            p50: us(h.value_at_quantile(0.5)),
            p99: us(h.value_at_quantile(0.99)),
            max: us(h.max()),
            over_budget: over,
        }
    }

    /// The window ending at `now_ns`, and everything since start.
    pub fn summary(&mut self, now_ns: u64) -> StageLatency {
        self.advance(now_ns);
        let mut w = histogram();
        for b in &self.buckets {
            // Same bounds: adding cannot fail.
            let _ = w.add(b);
        }
        let win = Self::pcts(&w, self.over.iter().sum());
        StageLatency {
            count: win.count,
            p50: win.p50,
            p99: win.p99,
            max: win.max,
            over_budget: win.over_budget,
            budget_us: self.budget_ns as f64 / 1e3,
            since_start: Self::pcts(&self.since, self.over_since),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn old_values_leave_the_window_but_stay_in_since_start() {
        let mut r = Rolling::new(3, 50_000);
        for i in 0..100 {
            r.record(i * 1_000_000, 100_000); // 100 us, over budget, within the first 0.1 s
        }
        let s = r.summary(NS_PER_S / 2);
        assert_eq!((s.count, s.over_budget), (100, 100));
        assert!((s.p50 - 100.0).abs() < 1.0, "{s:?}");
        // 4 s later: a new value only.
        r.record(4 * NS_PER_S, 10_000);
        let s = r.summary(4 * NS_PER_S);
        assert_eq!((s.count, s.over_budget), (1, 0));
        assert!((s.p99 - 10.0).abs() < 0.2, "{s:?}");
        assert_eq!(s.since_start.count, 101);
        assert_eq!(s.since_start.over_budget, 100);
        assert!((s.since_start.max - 100.0).abs() < 1.0);
    }

    #[test]
    fn the_window_keeps_its_last_seconds() {
        let mut r = Rolling::new(2, u64::MAX);
        r.record(0, 1000);
        r.record(NS_PER_S + 1, 2000);
        assert_eq!(r.summary(NS_PER_S + 2).count, 2, "both in the 2 s window");
        assert_eq!(r.summary(2 * NS_PER_S + 1).count, 1, "the first left");
        assert_eq!(r.summary(100 * NS_PER_S).count, 0);
        assert_eq!(r.summary(100 * NS_PER_S).p50, 0.0);
        assert_eq!(r.window_s(), 2.0);
    }
}
