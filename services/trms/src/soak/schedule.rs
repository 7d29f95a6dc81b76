//! The soak's fault schedule: seeded, decided before the run starts (the same seed gives the
//! same schedule), every kind in turn in a freshly shuffled order each round, so a long soak
//! meets every kind about equally often; the gaps between faults are random around the mean
//! the rate asks for, never shorter than [`MIN_GAP_S`] (each recovery is judged on its own).

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// The faults a soak injects.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "kebab-case")]
pub enum FaultKind {
    KillPlant,
    KillObserver,
    KillController,
    KillLogger,
    StopPlant,
    StopObserver,
    StopController,
    StopLogger,
    RogueNan,
    RogueOutOfRange,
    RogueStale,
    CpuHog,
    DiskFull,
    RigRead,
    RigWrite,
}

impl FaultKind {
    pub const ALL: [FaultKind; 15] = [
        FaultKind::KillPlant,
        FaultKind::KillObserver,
        FaultKind::KillController,
        FaultKind::KillLogger,
        FaultKind::StopPlant,
        FaultKind::StopObserver,
        FaultKind::StopController,
        FaultKind::StopLogger,
        FaultKind::RogueNan,
        FaultKind::RogueOutOfRange,
        FaultKind::RogueStale,
        FaultKind::CpuHog,
        FaultKind::DiskFull,
        FaultKind::RigRead,
        FaultKind::RigWrite,
    ];

    pub fn name(self) -> &'static str {
        match self {
            FaultKind::KillPlant => "kill-plant",
            FaultKind::KillObserver => "kill-observer",
            FaultKind::KillController => "kill-controller",
            FaultKind::KillLogger => "kill-logger",
            FaultKind::StopPlant => "stop-plant",
            FaultKind::StopObserver => "stop-observer",
            FaultKind::StopController => "stop-controller",
            FaultKind::StopLogger => "stop-logger",
            FaultKind::RogueNan => "rogue-nan",
            FaultKind::RogueOutOfRange => "rogue-out-of-range",
            FaultKind::RogueStale => "rogue-stale",
            FaultKind::CpuHog => "cpu-hog",
            FaultKind::DiskFull => "disk-full",
            FaultKind::RigRead => "rig-read",
            FaultKind::RigWrite => "rig-write",
        }
    }

    /// Whether this fault takes the loop's commands away (the plant must detect it within
    /// `max_missed_commands` ticks).
    pub fn loses_commands(self) -> bool {
        matches!(
            self,
            FaultKind::KillObserver
                | FaultKind::KillController
                | FaultKind::StopObserver
                | FaultKind::StopController
        )
    }

    /// How long the fault lasts, ms (0: instantaneous).
    fn duration_ms(self, rng: &mut impl Rng) -> u64 {
        match self {
            FaultKind::StopPlant
            | FaultKind::StopObserver
            | FaultKind::StopController
            | FaultKind::StopLogger => rng.gen_range(100..=400),
            FaultKind::CpuHog => rng.gen_range(1000..=2000),
            FaultKind::DiskFull => rng.gen_range(1000..=3000),
            FaultKind::RigRead | FaultKind::RigWrite => rng.gen_range(50..=300),
            _ => 0,
        }
    }
}

/// One planned fault.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Planned {
    /// Seconds after the start of the loop.
    pub at_s: f64,
    pub kind: FaultKind,
    pub duration_ms: u64,
    /// Rogue commands to send (rogue kinds).
    pub count: u64,
}

/// Faults start after the loop's first climb to level, and stop before its last seconds.
pub const SETTLE_S: f64 = 8.0;
pub const TAIL_S: f64 = 5.0;
pub const MIN_GAP_S: f64 = 4.0;

/// The schedule of a soak of `duration_s` at `rate_per_min` faults a minute over `kinds`.
pub fn plan(seed: u64, duration_s: f64, rate_per_min: f64, kinds: &[FaultKind]) -> Vec<Planned> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mean = (60.0 / rate_per_min).max(MIN_GAP_S);
    let mut out = Vec::new();
    let mut round: Vec<FaultKind> = Vec::new();
    let mut t = SETTLE_S;
    while !kinds.is_empty() {
        t += mean * rng.gen_range(0.5..1.5f64).max(MIN_GAP_S / mean);
        if t > duration_s - TAIL_S {
            break;
        }
        if round.is_empty() {
            round = kinds.to_vec();
            round.shuffle(&mut rng);
        }
        let kind = round.pop().unwrap_or(FaultKind::KillController);
        let duration_ms = kind.duration_ms(&mut rng);
        out.push(Planned {
            at_s: t,
            kind,
            duration_ms,
            count: if matches!(
                kind,
                FaultKind::RogueNan | FaultKind::RogueOutOfRange | FaultKind::RogueStale
            ) {
                rng.gen_range(20..=100)
            } else {
                0
            },
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_same_seed_gives_the_same_schedule() {
        let a = plan(7, 600.0, 2.0, &FaultKind::ALL);
        assert_eq!(a, plan(7, 600.0, 2.0, &FaultKind::ALL));
        assert_ne!(a, plan(8, 600.0, 2.0, &FaultKind::ALL));
    }

    #[test]
    fn every_kind_comes_about_equally_often_and_faults_are_apart() {
        let p = plan(1, 3600.0, 2.5, &FaultKind::ALL);
        for k in FaultKind::ALL {
            let n = p.iter().filter(|f| f.kind == k).count();
            assert!((9..=11).contains(&n), "{k:?}: {n} of {}", p.len());
        }
        for w in p.windows(2) {
            assert!(w[1].at_s - w[0].at_s >= MIN_GAP_S - 1e-9, "{w:?}");
        }
        assert!(p.first().unwrap().at_s > SETTLE_S);
        assert!(p.last().unwrap().at_s < 3600.0 - TAIL_S);
    }

    #[test]
    fn names_are_the_command_line_names() {
        use clap::ValueEnum;
        for k in FaultKind::ALL {
            assert_eq!(
                Some(k.name()),
                k.to_possible_value().as_ref().map(|v| v.get_name())
            );
        }
    }

    #[test]
    fn only_the_kinds_asked_for() {
        let p = plan(3, 300.0, 6.0, &[FaultKind::KillLogger, FaultKind::RogueNan]);
        assert!(p
            .iter()
            .all(|f| matches!(f.kind, FaultKind::KillLogger | FaultKind::RogueNan)));
        assert!(p
            .iter()
            .all(|f| f.kind != FaultKind::RogueNan || f.count >= 20));
        assert!(plan(3, 300.0, 6.0, &[]).is_empty());
    }
}
