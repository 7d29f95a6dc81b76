//! Each service's health as the `health` topic shows it (one report a second per service,
//! the last 8 kept for late joiners), its restarts, and whether its process exists.

use std::collections::BTreeMap;
use trms_contract::monitor::{HealthReport, ServiceHealth, HEALTH_STALE_MS};
use trms_contract::run::{Pids, Restarts};
use trms_contract::topic::ServiceId;

#[derive(Default, Clone, Copy)]
struct Entry {
    last: Option<HealthReport>,
    /// Pid changes seen in its reports.
    pid_changes: u32,
    /// The supervisor's count (the run's `restarts.json`).
    supervisor: Option<u32>,
    /// The pid the run's `pids.json` names.
    pid_file: Option<u32>,
}

pub struct Board {
    services: BTreeMap<ServiceId, Entry>,
    /// Check that the process exists (the monitor runs on the stack's machine).
    local: bool,
}

/// Whether process `pid` exists (EPERM: it does, under another user).
pub fn pid_exists(pid: u32) -> bool {
    use nix::errno::Errno;
    match nix::sys::signal::kill(nix::unistd::Pid::from_raw(pid as i32), None) {
        Ok(()) => true,
        Err(e) => e == Errno::EPERM,
    }
}

impl Board {
    /// `expected`: the services this stack runs (listed even before their first report).
    pub fn new(expected: &[ServiceId], local: bool) -> Self {
        Self {
            services: expected.iter().map(|s| (*s, Entry::default())).collect(),
            local,
        }
    }

    pub fn report(&mut self, r: HealthReport) {
        let e = self.services.entry(r.service).or_default();
        if let Some(l) = e.last {
            if r.published_ns < l.published_ns {
                return; // an older report (history of a process that is gone)
            }
            e.pid_changes += u32::from(l.pid != r.pid);
        }
        e.last = Some(r);
    }

    /// What the run directory says (`pids.json`, `restarts.json`), when there is one.
    pub fn run_files(&mut self, pids: Option<&Pids>, restarts: Option<&Restarts>) {
        for (s, e) in self.services.iter_mut() {
            e.pid_file = pids.and_then(|p| p.get(s).copied());
            e.supervisor = restarts.and_then(|r| r.get(s).copied());
        }
    }

    /// The last report of `s`.
    pub fn last(&self, s: ServiceId) -> Option<&HealthReport> {
        self.services.get(&s)?.last.as_ref()
    }

    pub fn view(&self, now_ns: u64) -> BTreeMap<ServiceId, ServiceHealth> {
        self.services
            .iter()
            .map(|(s, e)| {
                let age_ms = e
                    .last
                    .map(|r| now_ns.saturating_sub(r.published_ns) as f64 / 1e6);
                let pid = e.pid_file.or(e.last.map(|r| r.pid));
                let exists = !self.local || pid.is_some_and(pid_exists);
                let fresh = age_ms.is_some_and(|a| a < HEALTH_STALE_MS as f64);
                (
                    *s,
                    ServiceHealth {
                        alive: fresh && exists,
                        restarts: e.supervisor.unwrap_or(0).max(e.pid_changes),
                        pid,
                        last_seq: e.last.map(|r| r.last_seq),
                        processed: e.last.map_or(0, |r| r.processed),
                        missing: e.last.map_or(0, |r| r.missing),
                        deadline_misses: e.last.map_or(0, |r| r.deadline_misses),
                        report_age_ms: age_ms,
                    },
                )
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rep(s: ServiceId, pid: u32, at_ms: u64) -> HealthReport {
        HealthReport {
            service: s,
            pid,
            seq: 0,
            processed: 10,
            last_seq: 9,
            deadline_misses: 0,
            missing: 1,
            published_ns: at_ms * 1_000_000,
        }
    }

    #[test]
    fn a_new_pid_is_a_restart_and_silence_is_death() {
        let me = std::process::id();
        let mut b = Board::new(&ServiceId::CORE, true);
        b.report(rep(ServiceId::Controller, me, 1000));
        b.report(rep(ServiceId::Controller, me, 2000));
        let v = b.view(2_500 * 1_000_000);
        assert!(v[&ServiceId::Controller].alive);
        assert_eq!(v[&ServiceId::Controller].restarts, 0);
        assert!(!v[&ServiceId::Plant].alive, "no report yet");
        assert_eq!(v[&ServiceId::Plant].report_age_ms, None);
        // Another pid: a restart; an older report of the old one changes nothing.
        b.report(rep(ServiceId::Controller, me + 1, 3000));
        b.report(rep(ServiceId::Controller, me, 2500));
        let v = b.view(3_100 * 1_000_000);
        assert_eq!(v[&ServiceId::Controller].restarts, 1);
        // Nothing for 2.5 s: not alive.
        let v = b.view(6_000 * 1_000_000);
        assert!(!v[&ServiceId::Controller].alive);
    }

    #[test]
    fn the_supervisors_count_and_pid_win_and_a_dead_pid_is_not_alive() {
        let mut b = Board::new(&ServiceId::CORE, true);
        b.report(rep(ServiceId::Observer, std::process::id(), 1000));
        let pids: Pids = [(ServiceId::Observer, u32::MAX / 2)].into();
        let restarts: Restarts = [(ServiceId::Observer, 4)].into();
        b.run_files(Some(&pids), Some(&restarts));
        let v = b.view(1_100 * 1_000_000);
        assert_eq!(v[&ServiceId::Observer].restarts, 4);
        assert_eq!(v[&ServiceId::Observer].pid, Some(u32::MAX / 2));
        assert!(
            !v[&ServiceId::Observer].alive,
            "that process does not exist"
        );
    }
}
