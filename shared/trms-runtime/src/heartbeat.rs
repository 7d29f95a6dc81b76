//! systemd readiness and watchdog (`Type=notify`, `WatchdogSec=`), via `sd-notify`.
//!
//! The loop only bumps two atomic counters (no syscall, no lock, no allocation on the hot
//! path); a separate thread, started before the loop thread takes its real-time priority
//! (so it stays SCHED_OTHER), sends `WATCHDOG=1` every quarter of the watchdog interval, but
//! only if the loop made progress since the last ping. A stalled loop therefore stops the
//! pings, and systemd restarts the service after one `WatchdogSec`. Without `NOTIFY_SOCKET`
//! (a terminal, `trms run`) everything here does nothing.
//!
//! Progress means work: a tick for the plant, a sample for the observer and the controller
//! (a stage whose upstream is stopped is stalled too), a poll for the logger. Before the
//! first piece of work, the loop merely being alive counts, so a service waiting for its
//! peers at start-up is not killed for it; its own upstream timeout bounds that wait.

use sd_notify::NotifyState;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

#[derive(Default)]
struct Shared {
    progress: AtomicU64,
    alive: AtomicU64,
    stop: AtomicBool,
}

/// A service's link to systemd. Cheap to call from the loop.
pub struct Heartbeat {
    shared: Arc<Shared>,
    enabled: bool,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// Whether this process was started with a notification socket (by systemd, or a test).
pub fn under_supervisor() -> bool {
    std::env::var_os("NOTIFY_SOCKET").is_some()
}

impl Heartbeat {
    /// Starts the watchdog thread if systemd asked for a watchdog. Call before
    /// [`crate::rt::setup`]: threads inherit the scheduling policy of their creator.
    pub fn start() -> Self {
        let shared = Arc::new(Shared::default());
        let enabled = under_supervisor();
        let usec = watchdog_usec(
            std::env::var("WATCHDOG_USEC").ok().as_deref(),
            std::env::var("WATCHDOG_PID").ok().as_deref(),
            std::process::id(),
        );
        let thread = (enabled && usec > 0)
            .then(|| {
                let s = shared.clone();
                let every = Duration::from_micros((usec / 4).max(10_000));
                std::thread::Builder::new()
                    .name("watchdog".into())
                    .spawn(move || watchdog(&s, every))
                    .ok()
            })
            .flatten();
        Self {
            shared,
            enabled,
            thread,
        }
    }

    /// `READY=1`: the service's ports are up.
    pub fn ready(&self, status: &str) {
        if self.enabled {
            let _ = sd_notify::notify(false, &[NotifyState::Ready, NotifyState::Status(status)]);
        }
    }

    /// One piece of work done (a tick, a sample, a poll).
    #[inline]
    pub fn progress(&self) {
        self.shared.progress.fetch_add(1, Ordering::Relaxed);
    }

    /// One turn of the loop, with or without work.
    #[inline]
    pub fn alive(&self) {
        self.shared.alive.fetch_add(1, Ordering::Relaxed);
    }

    /// `STOPPING=1`, and the watchdog thread ends.
    pub fn stopping(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if self.enabled {
            let _ = sd_notify::notify(false, &[NotifyState::Stopping]);
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The watchdog interval systemd asked for, 0 if none. As libsystemd's
/// `sd_watchdog_enabled(3)`: `WATCHDOG_PID`, when set, must name this process (the variables
/// may have been inherited from a parent); when unset, `WATCHDOG_USEC` applies to us.
fn watchdog_usec(usec: Option<&str>, pid: Option<&str>, me: u32) -> u64 {
    let Some(u) = usec.and_then(|u| u.trim().parse::<u64>().ok()) else {
        return 0;
    };
    match pid.map(|p| p.trim().parse::<u32>()) {
        None => u,
        Some(Ok(p)) if p == me => u,
        Some(_) => 0,
    }
}

/// Whether the loop earned a ping since the last look.
fn earned(progress: (u64, u64), alive: (u64, u64)) -> bool {
    let (p_then, p_now) = progress;
    let (a_then, a_now) = alive;
    p_now != p_then || (p_now == 0 && a_now != a_then)
}

fn watchdog(s: &Shared, every: Duration) {
    let (mut p, mut a) = (0u64, 0u64);
    // Short sleeps so that stopping is quick.
    let step = every.min(Duration::from_millis(20));
    let mut waited = Duration::ZERO;
    while !s.stop.load(Ordering::Relaxed) {
        std::thread::sleep(step);
        waited += step;
        if waited < every {
            continue;
        }
        waited = Duration::ZERO;
        let (p2, a2) = (
            s.progress.load(Ordering::Relaxed),
            s.alive.load(Ordering::Relaxed),
        );
        if earned((p, p2), (a, a2)) {
            let _ = sd_notify::notify(false, &[NotifyState::Watchdog]);
        }
        (p, a) = (p2, a2);
    }
}

#[cfg(test)]
mod tests {
    use super::{earned, watchdog_usec};

    #[test]
    fn the_watchdog_interval_is_ours_only_if_the_pid_matches() {
        assert_eq!(watchdog_usec(Some("2000000"), Some("42"), 42), 2_000_000);
        assert_eq!(watchdog_usec(Some("2000000"), None, 42), 2_000_000);
        assert_eq!(
            watchdog_usec(Some("2000000"), Some("41"), 42),
            0,
            "a parent's"
        );
        assert_eq!(watchdog_usec(None, Some("42"), 42), 0);
        assert_eq!(watchdog_usec(Some("soon"), None, 42), 0);
    }

    #[test]
    fn pings_are_earned_by_work_and_before_any_work_by_being_alive() {
        assert!(earned((5, 6), (9, 9)), "work done");
        assert!(
            !earned((5, 5), (9, 30)),
            "alive but no work after work began: stalled"
        );
        assert!(earned((0, 0), (9, 30)), "waiting for peers at start-up");
        assert!(!earned((0, 0), (9, 9)), "not even looping");
    }
}
