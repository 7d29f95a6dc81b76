//! The monotonic clock and absolute-time sleeps: every latency is measured against the
//! schedule on this clock, never against the previous sample (which hides coordinated
//! omission).

use nix::time::{clock_gettime, clock_nanosleep, ClockId, ClockNanosleepFlags};

/// Monotonic clock, ns.
#[inline]
pub fn now_ns() -> u64 {
    // CLOCK_MONOTONIC cannot fail on Linux (a valid clock id, a valid pointer).
    let t = clock_gettime(ClockId::CLOCK_MONOTONIC).unwrap_or(nix::sys::time::TimeSpec::new(0, 0));
    t.tv_sec() as u64 * 1_000_000_000 + t.tv_nsec() as u64
}

/// Sleeps until the absolute monotonic time `t_ns` (no drift from relative sleeps).
#[inline]
pub fn sleep_until(t_ns: u64) {
    let ts =
        nix::sys::time::TimeSpec::new((t_ns / 1_000_000_000) as i64, (t_ns % 1_000_000_000) as i64);
    // Restart after a signal: the deadline is absolute, so no time is lost.
    while let Err(nix::errno::Errno::EINTR) = clock_nanosleep(
        ClockId::CLOCK_MONOTONIC,
        ClockNanosleepFlags::TIMER_ABSTIME,
        &ts,
    ) {}
}

/// Busy-waits until `t_ns`.
#[inline]
pub fn spin_until(t_ns: u64) {
    while now_ns() < t_ns {
        relax();
    }
}

/// One turn of a busy wait (the PAUSE hint: leaving it out made no measurable difference to
/// the timed strategy here, in alternated 30 s runs at SCHED_FIFO 80).
#[inline]
pub fn relax() {
    std::hint::spin_loop();
}
