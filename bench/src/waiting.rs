//! The four ways a stage waits for its input, over any transport. The time-triggered one
//! (`timed`) uses what the loop knows in advance: ticks are scheduled, so an input is due at
//! a fairly constant offset after its tick's schedule. The stage sleeps on the timer until
//! just before that (minus its own timer's measured lateness), busy-polls briefly, and falls
//! back to blocking if the input is later than usual. Offsets are learned from the senders'
//! publish stamps, never from when this stage happened to look (which would feed its own
//! lateness back into the next wake-up).

use crate::spec::WaitKind;
use crate::transport::{Subscribe, TransportError};
use std::time::Duration;
use trms_ipc::timing::{now_ns, sleep_until};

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

/// Learned timing of one stage's input.
#[derive(Debug, Clone, Copy)]
pub struct Timed {
    /// Sender's publish time minus the tick's schedule.
    pub publish_offset: Window,
    /// This stage's timer lateness (wake-up minus the time asked for).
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
    /// Sleeps until `lead` before `t_ns`, learning the timer's lateness, then busy-waits to
    /// `t_ns` exactly (the time-triggered tick start).
    pub fn sleep_then_spin_until(&mut self, t_ns: u64) {
        let ask = t_ns.saturating_sub(self.timer_lead_ns());
        if now_ns() < ask {
            sleep_until(ask);
            self.timer_late.push(now_ns().saturating_sub(ask) as i64);
        }
        while now_ns() < t_ns {
            std::hint::spin_loop();
        }
    }
}

/// One stage's input waiter.
pub struct Waiter {
    pub kind: WaitKind,
    pub spin_ns: u64,
    pub timed: Timed,
    /// Receives that fell back from polling to blocking (timed and hybrid).
    pub fallbacks: u64,
    /// Timed only: whether this wait may busy-poll at all (see [`timed_spins`]).
    pub timed_spin: bool,
}

/// Whether the `position`-th time-triggered wait of a tick may busy-poll: the plant's tick
/// start is position 0, the observer's input 1, the controller's 2, the plant's command 3.
/// Only as many waits spin as there are cores, because a spinner that has to share a core
/// with the stage doing the work delays it (measured here, 2 cores: with all four spinning,
/// e2e p50 rose from ~35 us to 130-190 us and every other wait fell back to blocking).
pub fn timed_spins(position: usize) -> bool {
    position < std::thread::available_parallelism().map_or(1, |n| n.get())
}

impl Waiter {
    pub fn new(kind: WaitKind, spin_us: u64) -> Self {
        Self {
            kind,
            spin_ns: spin_us * 1000,
            timed: Timed::default(),
            fallbacks: 0,
            timed_spin: true,
        }
    }

    /// Hands messages to `on_msg` until it returns true or `give_up_ns` passes. `due_ns` is
    /// the schedule of the tick whose input is awaited, when known. Returns whether `on_msg`
    /// was satisfied.
    pub fn wait(
        &mut self,
        rx: &mut dyn Subscribe,
        due_ns: Option<u64>,
        give_up_ns: u64,
        on_msg: &mut dyn FnMut(&[u8]) -> bool,
    ) -> Result<bool, TransportError> {
        let spin_end = match self.kind {
            WaitKind::Block => None,
            WaitKind::Spin => Some(give_up_ns),
            WaitKind::Hybrid => Some((now_ns() + self.spin_ns).min(give_up_ns)),
            WaitKind::Timed if !self.timed_spin => None,
            WaitKind::Timed => match due_ns {
                Some(due) if self.timed.publish_offset.ready() => {
                    let o = &self.timed.publish_offset;
                    let early = (due as i64 + o.quantile(0.1) - GUARD_NS).max(0) as u64;
                    let late =
                        (due as i64 + o.quantile(0.9) + self.timed.hop.quantile(0.9) + GUARD_NS)
                            .max(0) as u64;
                    let ask = early.saturating_sub(self.timed.timer_lead_ns());
                    if now_ns() < ask {
                        sleep_until(ask);
                        self.timed
                            .timer_late
                            .push(now_ns().saturating_sub(ask) as i64);
                    }
                    Some(late.min(now_ns() + TIMED_SPIN_MAX_NS).min(give_up_ns))
                }
                // Until the offsets are learned (or with no schedule): like hybrid.
                _ => Some((now_ns() + self.spin_ns).min(give_up_ns)),
            },
        };
        if let Some(end) = spin_end {
            if poll(rx, end, on_msg)? {
                return Ok(true);
            }
            if self.kind != WaitKind::Spin {
                self.fallbacks += 1;
            }
        }
        loop {
            let now = now_ns();
            if now >= give_up_ns {
                return Ok(false);
            }
            let mut done = false;
            rx.receive_blocking(Duration::from_nanos(give_up_ns - now), &mut |m| {
                done |= on_msg(m)
            })?;
            if done {
                return Ok(true);
            }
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

/// Busy-polls until `on_msg` is satisfied or `until` passes.
fn poll(
    rx: &mut dyn Subscribe,
    until: u64,
    on_msg: &mut dyn FnMut(&[u8]) -> bool,
) -> Result<bool, TransportError> {
    loop {
        let mut done = false;
        let got = rx.try_receive(&mut |m| done |= on_msg(m))?;
        if done {
            rx.consume_wakeups();
            return Ok(true);
        }
        if !got {
            if now_ns() >= until {
                return Ok(false);
            }
            std::hint::spin_loop();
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
}
