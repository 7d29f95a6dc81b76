//! A service's periodic health report ([`HealthV1`], once a second) from its loop: cheap to
//! call every tick (one clock read), one publish per period.

use crate::clock::now_ns;
use crate::transport::{Ports, Publish, TransportError};
use trms_contract::samples::{HealthV1, Stamp};
use trms_contract::topic::ServiceId;

/// What a service reports about itself.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Figures {
    /// Samples (ticks) processed so far.
    pub processed: u64,
    /// Seq of the last tick handled.
    pub last_seq: u64,
    /// Deadline misses so far (the service's main budget).
    pub deadline_misses: u64,
    /// Inputs missing or lost so far.
    pub missing: u64,
}

pub struct HealthReporter {
    tx: Box<dyn Publish<HealthV1>>,
    service: ServiceId,
    period_ns: u64,
    next_ns: u64,
    count: u64,
}

impl HealthReporter {
    pub fn new(ports: &Ports, service: ServiceId) -> Result<Self, TransportError> {
        Ok(Self {
            tx: ports.publisher::<HealthV1>()?,
            service,
            period_ns: 1_000_000_000,
            next_ns: 0,
            count: 0,
        })
    }

    /// Call from the loop; sends only when a period has passed.
    #[inline]
    pub fn tick(&mut self, f: Figures) {
        let now = now_ns();
        if now < self.next_ns {
            return;
        }
        self.next_ns = now + self.period_ns;
        let h = HealthV1 {
            stamp: Stamp {
                seq: self.count,
                scheduled_ns: now,
                published_ns: now,
            },
            service: self.service.code(),
            pid: std::process::id(),
            processed: f.processed,
            last_seq: f.last_seq,
            deadline_misses: f.deadline_misses,
            missing: f.missing,
        };
        self.count += 1;
        self.tx.publish(&h);
    }
}
