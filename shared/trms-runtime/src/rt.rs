//! Real-time setup of a loop thread: SCHED_FIFO when permitted (one clear warning when not),
//! optional CPU pinning, memory locking, minimal timer slack. Never fatal: a lab PC without
//! privileges still runs, just with SCHED_OTHER latencies.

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
        // SAFETY: mlockall has no memory-safety preconditions.
        if unsafe { nix::libc::mlockall(nix::libc::MCL_CURRENT | nix::libc::MCL_FUTURE) } != 0 {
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
