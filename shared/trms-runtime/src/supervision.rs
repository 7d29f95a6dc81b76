//! The restart policy of `[stack.supervision]` as a pure state machine (the clock is an
//! argument): `trms run` and the soak apply it to their children, and the systemd units
//! encode the same limits (`StartLimitBurst`, `StartLimitIntervalSec`, `RestartSec`).

use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;
use trms_contract::stack::Supervision;
use trms_contract::topic::ServiceId;

/// What to do about a service that died.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Start it again after the backoff.
    Restart { after: Duration },
    /// It died too often within the window: end the run.
    GiveUp { restarts_in_window: u32 },
}

#[derive(Debug, Clone)]
pub struct Supervisor {
    policy: Supervision,
    recent: BTreeMap<ServiceId, VecDeque<u64>>,
    restarts: BTreeMap<ServiceId, u32>,
}

impl Supervisor {
    pub fn new(policy: Supervision) -> Self {
        Self {
            policy,
            recent: BTreeMap::new(),
            restarts: ServiceId::ALL.iter().map(|s| (*s, 0)).collect(),
        }
    }

    /// `service` died at `now_ns`: restart it, or give up.
    pub fn died(&mut self, service: ServiceId, now_ns: u64) -> Verdict {
        let window = self.policy.window_s.saturating_mul(1_000_000_000);
        let times = self.recent.entry(service).or_default();
        while times
            .front()
            .is_some_and(|t| now_ns.saturating_sub(*t) >= window)
        {
            times.pop_front();
        }
        if times.len() as u32 >= self.policy.max_restarts {
            return Verdict::GiveUp {
                restarts_in_window: times.len() as u32,
            };
        }
        times.push_back(now_ns);
        *self.restarts.entry(service).or_default() += 1;
        Verdict::Restart {
            after: Duration::from_millis(self.policy.backoff_ms),
        }
    }

    /// Restarts so far, per service (every service listed).
    pub fn restarts(&self) -> &BTreeMap<ServiceId, u32> {
        &self.restarts
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const S: u64 = 1_000_000_000;

    #[test]
    fn restarts_until_the_window_is_full_then_gives_up() {
        let mut s = Supervisor::new(Supervision {
            max_restarts: 3,
            window_s: 10,
            backoff_ms: 20,
        });
        for t in [0, S, 2 * S] {
            assert_eq!(
                s.died(ServiceId::Controller, t),
                Verdict::Restart {
                    after: Duration::from_millis(20)
                }
            );
        }
        assert_eq!(
            s.died(ServiceId::Controller, 3 * S),
            Verdict::GiveUp {
                restarts_in_window: 3
            }
        );
        // Another service has its own budget; the window slides.
        assert!(matches!(
            s.died(ServiceId::Logger, 3 * S),
            Verdict::Restart { .. }
        ));
        assert!(matches!(
            s.died(ServiceId::Controller, 10 * S),
            Verdict::Restart { .. }
        ));
        assert_eq!(s.restarts()[&ServiceId::Controller], 4);
        assert_eq!(s.restarts()[&ServiceId::Plant], 0);
    }
}
