//! When a downstream process gives up on a silent upstream (exit code 4).
//!
//! Once samples flow, five seconds without one means the plant is gone. Before the first
//! one, silence is expected for longer: the plant does not tick until the whole loop is
//! wired, and waits up to `wait_for_peers_ms` for a slow peer (a cold start of many
//! processes on a loaded machine). A stage that gave up before the plant stopped waiting
//! would be the missing peer the plant then waits for in vain.

use std::time::Duration;

/// How long upstream may stay silent once it has been heard.
pub const UPSTREAM_TIMEOUT: Duration = Duration::from_secs(5);

/// The silence watch of one input (or one set of inputs): pure, fed with the clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Silence {
    last_ns: u64,
    heard: bool,
    before_first_ns: u64,
}

impl Silence {
    /// Starts watching at `now_ns`; `wait_for_peers` is the plant's wait for the loop to be
    /// wired (the stack's `wait_for_peers_ms`).
    pub fn new(now_ns: u64, wait_for_peers: Duration) -> Self {
        Self {
            last_ns: now_ns,
            heard: false,
            before_first_ns: (UPSTREAM_TIMEOUT + wait_for_peers).as_nanos() as u64,
        }
    }

    /// Upstream spoke at `now_ns`.
    pub fn heard(&mut self, now_ns: u64) {
        self.last_ns = now_ns;
        self.heard = true;
    }

    /// Whether upstream has spoken at all.
    pub fn has_heard(&self) -> bool {
        self.heard
    }

    /// How long the current silence may last.
    pub fn limit(&self) -> Duration {
        if self.heard {
            UPSTREAM_TIMEOUT
        } else {
            Duration::from_nanos(self.before_first_ns)
        }
    }

    /// Whether the silence at `now_ns` has lasted longer than [`Self::limit`].
    pub fn too_long(&self, now_ns: u64) -> bool {
        now_ns.saturating_sub(self.last_ns) > self.limit().as_nanos() as u64
    }

    /// Why the process gives up, for its error line (`what`: the input's name).
    pub fn reason(&self, what: &str) -> String {
        if self.heard {
            format!("no {what} for {:?}", self.limit())
        } else {
            format!(
                "no {what} within {:?} of the start (the plant waits for the loop to be wired \
                 first)",
                self.limit()
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    #[test]
    fn before_the_first_sample_the_plants_wait_for_peers_is_allowed_too() {
        let w = Silence::new(0, Duration::from_secs(20));
        assert!(!w.too_long(24 * S));
        assert!(w.too_long(25 * S + 1));
        assert!(w.reason("measurement").contains("within 25s of the start"));
    }

    #[test]
    fn once_heard_five_seconds_of_silence_are_the_limit() {
        let mut w = Silence::new(0, Duration::from_secs(20));
        w.heard(S);
        assert!(!w.too_long(6 * S));
        assert!(w.too_long(6 * S + 1));
        assert_eq!(w.reason("measurement"), "no measurement for 5s");
    }

    #[test]
    fn without_a_wait_for_peers_the_first_sample_gets_five_seconds() {
        let w = Silence::new(10 * S, Duration::ZERO);
        assert!(!w.too_long(15 * S));
        assert!(w.too_long(15 * S + 1));
    }

    #[test]
    fn a_clock_read_before_the_start_is_no_silence() {
        let w = Silence::new(10 * S, Duration::ZERO);
        assert!(!w.too_long(9 * S));
    }
}
