//! When the log of a run is complete. The plant's end-of-run marker comes first, on the
//! measurements, right after its last tick; the observer and then the controller forward it
//! after their last outputs, so the marker on the commands means that every command of the
//! run is in. Ending at the plant's marker instead would lose the last tick's row whenever
//! the controller is a poll late. A controller that died at the end forwards nothing: then
//! the run ends once no sample has come for [`GRACE`] after the plant's marker.

use std::time::Duration;

/// How long after the plant's marker the logger waits for samples that may still come.
pub const GRACE: Duration = Duration::from_millis(200);

/// What the logger has seen of the run's end.
#[derive(Debug, Default)]
pub struct RunEnd {
    /// When the plant's marker came.
    plant_ended_ns: Option<u64>,
    /// The marker came down the whole chain.
    chain_ended: bool,
    last_heard_ns: u64,
}

/// What one poll brought.
#[derive(Debug, Clone, Copy)]
pub struct Poll {
    pub now_ns: u64,
    /// The plant's marker (on the measurements) was among the samples.
    pub plant_marker: bool,
    /// The controller's marker (on the commands) was among the samples.
    pub chain_marker: bool,
    /// Any sample came.
    pub any: bool,
}

impl RunEnd {
    /// Takes one poll in; whether the log is complete (after a poll that brought nothing).
    pub fn complete_after(&mut self, p: Poll) -> bool {
        if p.plant_marker {
            self.plant_ended_ns.get_or_insert(p.now_ns);
        }
        self.chain_ended |= p.chain_marker;
        if p.any {
            self.last_heard_ns = p.now_ns;
            return false;
        }
        let quiet = Duration::from_nanos(p.now_ns.saturating_sub(self.last_heard_ns));
        self.chain_ended || (self.plant_ended_ns.is_some() && quiet >= GRACE)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn poll(now_ms: u64, plant_marker: bool, chain_marker: bool, any: bool) -> Poll {
        Poll {
            now_ns: now_ms * MS,
            plant_marker,
            chain_marker,
            any,
        }
    }

    #[test]
    fn the_run_goes_on_until_a_marker() {
        let mut e = RunEnd::default();
        assert!(!e.complete_after(poll(10, false, false, true)));
        assert!(!e.complete_after(poll(5000, false, false, false)));
    }

    #[test]
    fn the_plants_marker_waits_for_the_last_command() {
        let mut e = RunEnd::default();
        assert!(!e.complete_after(poll(10, true, false, true)));
        // The controller is late: nothing in this poll, but the chain has not ended.
        assert!(!e.complete_after(poll(20, false, false, false)));
        // Its last command and the forwarded marker come; the log is complete once a poll
        // brings nothing more.
        assert!(!e.complete_after(poll(30, false, true, true)));
        assert!(e.complete_after(poll(40, false, false, false)));
    }

    #[test]
    fn without_the_chains_marker_the_run_ends_after_the_grace() {
        let mut e = RunEnd::default();
        assert!(!e.complete_after(poll(10, true, false, true)));
        assert!(!e.complete_after(poll(100, false, false, false)));
        // A late sample restarts the grace.
        assert!(!e.complete_after(poll(150, false, false, true)));
        assert!(!e.complete_after(poll(300, false, false, false)));
        assert!(e.complete_after(poll(350, false, false, false)));
    }

    #[test]
    fn the_chains_marker_alone_ends_the_run() {
        // The plant's marker was lost (the logger's queue full): the controller's suffices.
        let mut e = RunEnd::default();
        assert!(!e.complete_after(poll(10, false, true, true)));
        assert!(e.complete_after(poll(20, false, false, false)));
    }
}
