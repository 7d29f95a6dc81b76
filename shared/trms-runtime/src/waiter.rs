//! The four ways a loop thread waits (`[stack] wait`), over any transport: for a stage's
//! input, for the plant's command, and for the plant's tick start.
//!
//! The time-triggered one (`timed`) uses what the loop knows in advance: ticks are
//! scheduled, so an input is due at a fairly constant offset after its tick's schedule. The
//! wait sleeps on the timer until just before that (minus its own timer's measured
//! lateness), busy-polls briefly, and falls back to blocking if the input is later than
//! usual. Offsets are learned from the senders' publish stamps, never from when this stage
//! happened to look (which would feed its own lateness back into the next wake-up).

use crate::clock::{now_ns, sleep_until, spin_until};
use crate::transport::{Msg, Subscribe, TransportError};
use std::time::Duration;
use trms_contract::samples::Sample;
use trms_contract::stack::Wait;
use trms_contract::summary::WaitReport;

/// The last [`WINDOW`] values of a timing quantity (ns) and their quantiles: robust against
/// the heavy tails of this machine's timer, unlike a mean and deviation (one 3 ms outlier
/// would widen every later spin window).
#[derive(Debug, Clone, Copy)]
pub struct Window {
    v: [i64; WINDOW],
    n: usize,
    next: usize,
}

pub const WINDOW: usize = 32;

impl Default for Window {
    fn default() -> Self {
        Self {
            v: [0; WINDOW],
            n: 0,
            next: 0,
        }
    }
}

impl Window {
    pub fn push(&mut self, x: i64) {
        self.v[self.next] = x;
        self.next = (self.next + 1) % WINDOW;
        self.n = (self.n + 1).min(WINDOW);
    }
    /// Quantile `q` (0..1) of the values held (a copy on the stack: no allocation).
    pub fn quantile(&self, q: f64) -> i64 {
        if self.n == 0 {
            return 0;
        }
        let mut c = self.v;
        let c = &mut c[..self.n];
        let k = ((q * (self.n - 1) as f64).round() as usize).min(self.n - 1);
        *c.select_nth_unstable(k).1
    }
    pub fn ready(&self) -> bool {
        self.n >= 8
    }
}

/// Margin before the expected moment, ns, beyond the learned spread.
const GUARD_NS: i64 = 5_000;
/// The timer is asked to fire this quantile of its own lateness early (so that it is on
/// time in that share of ticks; the rest of the time the stage spins less, or not at all).
/// Measured on the 2-core VM (3 s runs, iceoryx2): relays at the median and the tick at p90
/// gave e2e p50 50-65 us; p90/p98 made the plant spin ~half of each period (CPU ~100 %)
/// and e2e p50 rose to 90-300 us.
pub const TIMER_LEAD_QUANTILE: f64 = 0.5;
/// The same for the tick start of the plant: every stage's timing depends on it.
pub const TICK_LEAD_QUANTILE: f64 = 0.9;
/// Longest busy-poll of the timed strategy before it blocks, ns.
const TIMED_SPIN_MAX_NS: u64 = 150_000;

/// Learned timing of one wait.
#[derive(Debug, Clone, Copy)]
pub struct Timed {
    /// Sender's publish time minus the tick's schedule.
    pub publish_offset: Window,
    /// This thread's timer lateness (wake-up minus the time asked for).
    pub timer_late: Window,
    /// Publish to received, for the input's hop.
    pub hop: Window,
    /// Which quantile of the timer's lateness to fire early by.
    pub lead_quantile: f64,
}

impl Default for Timed {
    fn default() -> Self {
        Self {
            publish_offset: Window::default(),
            timer_late: Window::default(),
            hop: Window::default(),
            lead_quantile: TIMER_LEAD_QUANTILE,
        }
    }
}

impl Timed {
    /// How long before a moment the timer must be asked to fire, ns.
    pub fn timer_lead_ns(&self) -> u64 {
        if !self.timer_late.ready() {
            return 100_000;
        }
        (self.timer_late.quantile(self.lead_quantile) + GUARD_NS).max(0) as u64
    }

    /// Sleeps until the timer's lead before `t_ns` (learning its lateness).
    fn sleep_before(&mut self, t_ns: u64) {
        let ask = t_ns.saturating_sub(self.timer_lead_ns());
        if now_ns() < ask {
            sleep_until(ask);
            self.timer_late.push(now_ns().saturating_sub(ask) as i64);
        }
    }
}

/// Which wait of a tick this is. The plant's tick start comes first, then the observer's
/// input, the controller's, and last the plant's command: every stage's timing depends on
/// the ones before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Position {
    TickStart = 0,
    Measurement = 1,
    Estimate = 2,
    Command = 3,
}

/// Whether a time-triggered wait at `position` may busy-poll: only as many waits spin as
/// there are cores, because a spinner that has to share a core with the stage doing the work
/// delays it (measured here, 2 cores: with all four spinning, e2e p50 rose from ~35 us to
/// 130-190 us and every other wait fell back to blocking).
pub fn timed_spins(position: Position, cores: usize) -> bool {
    (position as usize) < cores
}

/// The cores this process may run on.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// One loop thread's waiter for one input (or its tick start).
pub struct Waiter {
    pub kind: Wait,
    pub spin_ns: u64,
    pub timed: Timed,
    /// Polling waits that fell back to blocking (timed and hybrid).
    pub fallbacks: u64,
    /// Timed only: whether this wait may busy-poll at all (see [`timed_spins`]).
    pub timed_spin: bool,
}

impl Waiter {
    pub fn new(kind: Wait, spin_us: u64, position: Position) -> Self {
        let mut timed = Timed::default();
        if position == Position::TickStart {
            timed.lead_quantile = TICK_LEAD_QUANTILE;
        }
        Self {
            kind,
            spin_ns: spin_us * 1000,
            timed,
            fallbacks: 0,
            timed_spin: timed_spins(position, cores()),
        }
    }

    pub fn report(&self) -> WaitReport {
        WaitReport {
            strategy: self.kind,
            spins: match self.kind {
                Wait::Block => false,
                Wait::Spin | Wait::Hybrid => true,
                Wait::Timed => self.timed_spin,
            },
            fallbacks: self.fallbacks,
        }
    }

    /// Starts the tick scheduled at `sched` (the plant): sleep to it (block, hybrid), spin to
    /// it (spin), or sleep to just before it and spin to it exactly (timed).
    pub fn start_tick(&mut self, sched: u64) {
        match self.kind {
            Wait::Block | Wait::Hybrid => sleep_until(sched),
            Wait::Spin => spin_until(sched),
            Wait::Timed if !self.timed_spin => sleep_until(sched),
            Wait::Timed => {
                self.timed.sleep_before(sched);
                spin_until(sched);
            }
        }
    }

    /// Hands messages to `on_msg` until it returns true or `give_up_ns` passes. `due_ns` is
    /// the schedule of the tick whose input is awaited, when known. Returns whether `on_msg`
    /// was satisfied.
    pub fn wait<T: Sample>(
        &mut self,
        rx: &mut dyn Subscribe<T>,
        due_ns: Option<u64>,
        give_up_ns: u64,
        on_msg: &mut dyn FnMut(Msg<T>) -> bool,
    ) -> Result<bool, TransportError> {
        if self.kind == Wait::Timed && self.timed_spin {
            // A backlog (after a stall) is served at once, not after the timed sleep.
            if let Some(m) = rx.try_receive()? {
                if on_msg(m) {
                    return Ok(true);
                }
            }
        }
        if let Some(end) = self.spin_end(due_ns, give_up_ns) {
            if poll(rx, end, on_msg)? {
                return Ok(true);
            }
            if self.kind != Wait::Spin {
                self.fallbacks += 1;
            }
        }
        loop {
            let now = now_ns();
            if now >= give_up_ns {
                return Ok(false);
            }
            if let Some(m) = rx.receive_blocking(Duration::from_nanos(give_up_ns - now))? {
                if on_msg(m) {
                    return Ok(true);
                }
            }
        }
    }

    /// Until when to busy-poll (sleeping first where timed says so); None: block at once.
    fn spin_end(&mut self, due_ns: Option<u64>, give_up_ns: u64) -> Option<u64> {
        match self.kind {
            Wait::Block => None,
            Wait::Spin => Some(give_up_ns),
            Wait::Hybrid => Some((now_ns() + self.spin_ns).min(give_up_ns)),
            Wait::Timed if !self.timed_spin => None,
            Wait::Timed => match due_ns {
                Some(due) if self.timed.publish_offset.ready() => {
                    let t = &self.timed;
                    let o = &t.publish_offset;
                    let early = (due as i64 + o.quantile(0.1) - GUARD_NS).max(0) as u64;
                    let late = (due as i64 + o.quantile(0.9) + t.hop.quantile(0.9) + GUARD_NS)
                        .max(0) as u64;
                    self.timed.sleep_before(early.min(give_up_ns));
                    Some(late.min(now_ns() + TIMED_SPIN_MAX_NS).min(give_up_ns))
                }
                // Until the offsets are learned (or with no schedule): like hybrid.
                _ => Some((now_ns() + self.spin_ns).min(give_up_ns)),
            },
        }
    }

    /// Teaches the timed strategy when the awaited input was published and received.
    pub fn learn(&mut self, due_ns: u64, published_ns: u64, received_ns: u64) {
        self.timed
            .publish_offset
            .push(published_ns as i64 - due_ns as i64);
        self.timed
            .hop
            .push(received_ns as i64 - published_ns as i64);
    }
}

/// Busy-polls until `on_msg` is satisfied or `until` passes. A message found this way leaves
/// the transport's pending wake-up unconsumed on purpose (see the iceoryx2 transport).
fn poll<T: Sample>(
    rx: &mut dyn Subscribe<T>,
    until: u64,
    on_msg: &mut dyn FnMut(Msg<T>) -> bool,
) -> Result<bool, TransportError> {
    loop {
        match rx.try_receive()? {
            Some(m) => {
                if on_msg(m) {
                    return Ok(true);
                }
            }
            None => {
                if now_ns() >= until {
                    return Ok(false);
                }
                std::hint::spin_loop();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_quantiles_ignore_a_single_outlier() {
        let mut w = Window::default();
        assert!(!w.ready());
        for i in 0..100 {
            w.push(if i == 99 { 3_000_000 } else { 100 + (i % 10) });
        }
        assert!(w.ready());
        assert_eq!(w.quantile(0.0), 100);
        assert!(w.quantile(0.9) <= 109, "{}", w.quantile(0.9));
        assert_eq!(w.quantile(1.0), 3_000_000);
    }

    #[test]
    fn the_timer_lead_grows_with_the_measured_lateness() {
        let mut t = Timed::default();
        assert_eq!(t.timer_lead_ns(), 100_000);
        for _ in 0..50 {
            t.timer_late.push(40_000);
        }
        assert_eq!(t.timer_lead_ns(), 45_000);
    }

    #[test]
    fn only_as_many_timed_waits_spin_as_there_are_cores() {
        assert!(timed_spins(Position::TickStart, 2));
        assert!(timed_spins(Position::Measurement, 2));
        assert!(!timed_spins(Position::Estimate, 2));
        assert!(!timed_spins(Position::Command, 2));
        assert!(timed_spins(Position::Command, 4));
        assert!(!timed_spins(Position::Measurement, 1));
    }

    /// A scripted input: messages that become available at given times.
    struct Script(Vec<(u64, u64)>);
    impl Subscribe<trms_contract::CommandV2> for Script {
        fn try_receive(&mut self) -> Result<Option<Msg<trms_contract::CommandV2>>, TransportError> {
            let now = now_ns();
            match self.0.first() {
                Some(&(at, seq)) if at <= now => {
                    self.0.remove(0);
                    let mut c = trms_contract::CommandV2::default();
                    c.stamp.seq = seq;
                    Ok(Some(Msg::Whole(c)))
                }
                _ => Ok(None),
            }
        }
        fn receive_blocking(
            &mut self,
            timeout: Duration,
        ) -> Result<Option<Msg<trms_contract::CommandV2>>, TransportError> {
            std::thread::sleep(timeout.min(Duration::from_micros(200)));
            self.try_receive()
        }
    }

    #[test]
    fn every_strategy_delivers_until_satisfied_or_gives_up() {
        for kind in Wait::ALL {
            let t0 = now_ns();
            let mut rx = Script(vec![(t0 + 1_000_000, 7), (t0 + 2_000_000, 8)]);
            let mut w = Waiter::new(kind, 50, Position::Measurement);
            let mut seen = Vec::new();
            let ok = w
                .wait(&mut rx, Some(t0), t0 + 500_000_000, &mut |m| {
                    if let Msg::Whole(c) = m {
                        seen.push(c.stamp.seq);
                    }
                    seen.last() == Some(&8)
                })
                .unwrap();
            assert!(ok, "{kind:?}");
            assert_eq!(seen, [7, 8], "{kind:?}");
            let ok = w
                .wait(&mut rx, Some(t0), now_ns() + 2_000_000, &mut |_| true)
                .unwrap();
            assert!(!ok, "{kind:?}: nothing more comes");
        }
    }
}
