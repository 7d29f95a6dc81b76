//! Real-time setup of a loop thread: SCHED_FIFO when permitted (one clear warning when not),
//! optional CPU pinning, memory locking, minimal timer slack. Never fatal: a lab PC without
//! privileges still runs, just with SCHED_OTHER latencies. And the opposite, for the
//! processes that only watch the loop: [`background`].

use thread_priority::{
    set_thread_priority_and_policy, thread_native_id, RealtimeThreadSchedulePolicy, ThreadPriority,
    ThreadSchedulePolicy,
};

pub use trms_contract::summary::RtReport;

pub fn setup(priority: u8, cpu: i32) -> RtReport {
    let mut r = RtReport::default();
    // SAFETY: prctl with PR_SET_TIMERSLACK only changes this thread's timer slack.
    unsafe {
        nix::libc::prctl(
            nix::libc::PR_SET_TIMERSLACK,
            1 as nix::libc::c_ulong,
            0,
            0,
            0,
        );
    }
    if priority > 0 {
        let prio = ThreadPriority::Crossplatform(priority.min(99).try_into().unwrap_or_default());
        let fifo = ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo);
        match set_thread_priority_and_policy(thread_native_id(), prio, fifo) {
            Ok(()) => r.fifo_priority = Some(priority),
            Err(e) => r.warnings.push(format!(
                "SCHED_FIFO {priority} not permitted ({e:?}); running SCHED_OTHER \
                 (grant CAP_SYS_NICE or LimitRTPRIO)"
            )),
        }
        if !lock_memory() {
            r.warnings
                .push("mlockall not permitted; pages may fault on the loop".into());
        }
    }
    if cpu >= 0 {
        // SAFETY: a zeroed cpu_set_t is valid; sched_setaffinity reads it.
        unsafe {
            let mut set: nix::libc::cpu_set_t = std::mem::zeroed();
            nix::libc::CPU_SET(cpu as usize, &mut set);
            if nix::libc::sched_setaffinity(0, std::mem::size_of::<nix::libc::cpu_set_t>(), &set)
                != 0
            {
                r.warnings.push(format!("cannot pin to CPU {cpu}"));
            }
        }
    }
    for w in &r.warnings {
        eprintln!("warning: {w}");
    }
    r
}

/// Moves the calling thread, and every thread it starts afterwards, to SCHED_IDLE: for a
/// process that watches the loop (the monitor, the bridge). It then runs only on CPU time
/// that no other thread of its CPU cgroup wants, and a loop service that wakes on its core
/// preempts it at once, at SCHED_OTHER as under SCHED_FIFO (a nice value only weighs the
/// share). Call it before any thread is started. Not fatal to a caller: it can run on at a
/// normal priority.
///
/// One system call, not `thread_priority`'s setter, which also resets the nice value and
/// so fails in a process started niced after the policy has already changed.
pub fn background() -> Result<(), BackgroundError> {
    let param = nix::libc::sched_param { sched_priority: 0 };
    // SAFETY: sched_setscheduler(0, ..) only changes the calling thread's policy; `param`
    // is a valid sched_param that outlives the call.
    let r = unsafe { nix::libc::sched_setscheduler(0, nix::libc::SCHED_IDLE, &param) };
    nix::errno::Errno::result(r)
        .map(drop)
        .map_err(BackgroundError)
}

/// Why a thread could not be moved to SCHED_IDLE.
#[derive(Debug, thiserror::Error)]
#[error("SCHED_IDLE refused: {0}")]
pub struct BackgroundError(pub nix::errno::Errno);

/// Locks the process's memory: everything mapped now is brought in and locked; what is
/// mapped later is locked page by page as it is touched (`MCL_ONFAULT`), not populated whole
/// inside `mmap`. iceoryx2 maps a restarted peer's segments lazily, on the loop thread, in
/// the next send or receive: with `MCL_FUTURE` alone, mapping a restarted controller's 2 MB
/// command segment held the plant's loop 0.8-1.3 ms (strace -T), 20-30 us without the lock.
fn lock_memory() -> bool {
    use nix::libc::{mlockall, MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT};
    // SAFETY: mlockall has no memory-safety preconditions.
    unsafe {
        mlockall(MCL_CURRENT) == 0
            && (mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) == 0
                // Kernels before 4.4 have no MCL_ONFAULT: lock future mappings whole.
                || mlockall(MCL_CURRENT | MCL_FUTURE) == 0)
    }
}

#[cfg(test)]
mod tests {
    /// The policy of the calling thread.
    fn policy() -> i32 {
        // SAFETY: sched_getscheduler(0) only reads the calling thread's policy.
        unsafe { nix::libc::sched_getscheduler(0) }
    }

    #[test]
    fn background_moves_the_thread_and_the_threads_it_starts_to_sched_idle() {
        let (own, child) = std::thread::spawn(|| {
            super::background().expect("lowering a thread's policy needs no privilege");
            (policy(), std::thread::spawn(policy).join().unwrap())
        })
        .join()
        .unwrap();
        assert_eq!((own, child), (nix::libc::SCHED_IDLE, nix::libc::SCHED_IDLE));
        assert_eq!(
            policy(),
            nix::libc::SCHED_OTHER,
            "only the thread that asked"
        );
    }
}
