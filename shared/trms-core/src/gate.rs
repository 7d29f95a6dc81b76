//! The plant's safety gate: which duty reaches the rotors, tick by tick.
//!
//! A pure state machine (no I/O, no clock), so every rule that keeps the rig safe is tested
//! on its own. Per tick k the plant
//!
//! 1. [`Gate::begin`]s the tick: command k-1 is wanted;
//! 2. [`Gate::offer`]s every command that arrives: only a finite, in-range command for tick
//!    k-1 is ever taken, the first one wins (a rogue publisher's later command, valid or not,
//!    never displaces it), older ones are stale, newer ones are ignored;
//! 3. [`Gate::decide`]s the duty: the taken command, or the last duty held while commands are
//!    missing; after `max_missed` consecutive misses the gate enters its safe state and ramps
//!    the rotors to zero; fresh valid commands bring it back through a ramp;
//! 4. reports the rig's I/O with [`Gate::io`]: a failed read or write enters the safe state in
//!    that same tick, which is left only after a whole tick of working I/O and a fresh command.

use crate::axes::Axes;
use serde::{Deserialize, Serialize};

/// What put the gate into its safe state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum SafeCause {
    /// `max_missed` consecutive ticks without a valid command.
    #[serde(rename = "commands")]
    Commands,
    #[serde(rename = "sensor read")]
    SensorRead,
    #[serde(rename = "actuator write")]
    ActuatorWrite,
    /// A restarted plant starts safe, rotors off, until fresh commands come (no episode: the
    /// outage is the restart's).
    #[serde(rename = "restart")]
    Restart,
}

impl SafeCause {
    pub fn name(self) -> &'static str {
        match self {
            SafeCause::Commands => "commands",
            SafeCause::SensorRead => "sensor read",
            SafeCause::ActuatorWrite => "actuator write",
            SafeCause::Restart => "restart",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GateState {
    /// Commands are applied as they come.
    Running,
    /// Rotors ramped to zero; commands are not applied.
    Safe(SafeCause),
    /// Back from the safe state: the duty slews to the commands until it reaches them.
    Recovering,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateConfig {
    /// Consecutive missing commands that enter the safe state.
    pub max_missed: u32,
    /// Slew of the duty back to the commands after the safe state, duty per tick.
    pub ramp_out_per_tick: f64,
    /// Slew of the duty to zero in the safe state, duty per tick.
    pub ramp_down_per_tick: f64,
}

/// How an offered command was taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Offer {
    /// The command for this tick: it will be applied.
    Taken,
    /// For this tick, but another valid one was taken first: ignored.
    Duplicate,
    /// For this tick but non-finite or out of range: counted, never applied.
    Invalid,
    /// For an earlier tick: counted, never applied.
    Stale,
    /// For a later tick (not wanted yet): ignored.
    Early,
}

/// The run's counters (they survive a plant restart through its checkpoint).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GateCounters {
    /// Ticks whose command was applied (outside the safe state).
    pub applied: u64,
    pub missing: u64,
    pub stale: u64,
    pub invalid: u64,
    pub safe_entries: u64,
    /// Ticks from the last valid command to the safe state, worst case.
    pub max_detection: u64,
    /// Duties that were about to reach the rotors non-finite or out of range and were
    /// replaced by zero: defence in depth, must stay 0.
    pub invalid_applied: u64,
}

/// A change of the gate's state worth recording (the plant keeps them as episodes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GateEvent {
    Entered {
        cause: SafeCause,
        tick: u64,
        /// The last tick whose command was valid (the tick itself for an I/O failure).
        last_valid_tick: u64,
        detection_ticks: u32,
    },
    /// A fresh valid command at `tick` ended the safe state entered for `cause`.
    Left { tick: u64, cause: SafeCause },
}

/// The duty for a tick, and what changed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Decision {
    pub duty: Axes<f64>,
    pub event: Option<GateEvent>,
}

/// Whether a duty may reach the rotors.
pub fn duty_is_valid(d: Axes<f64>) -> bool {
    d.is_finite() && d.h.abs() <= 1.0 && d.v.abs() <= 1.0
}

#[derive(Debug, Clone)]
pub struct Gate {
    cfg: GateConfig,
    state: GateState,
    duty: Axes<f64>,
    /// The command wanted this tick (seq), and the one taken.
    want: Option<u64>,
    taken: Option<Axes<f64>>,
    misses: u32,
    /// Ticks in a row with working I/O (the safe state of an I/O failure needs one).
    io_ok_streak: u32,
    counters: GateCounters,
}

fn slew(from: Axes<f64>, to: Axes<f64>, step: f64) -> Axes<f64> {
    from.zip(to, |a, b| a + (b - a).clamp(-step, step))
}

impl Gate {
    pub fn new(cfg: GateConfig) -> Self {
        Self {
            cfg,
            state: GateState::Running,
            duty: Axes::splat(0.0),
            want: None,
            taken: None,
            misses: 0,
            io_ok_streak: 1,
            counters: GateCounters::default(),
        }
    }

    /// A restarted plant: rotors off, safe until fresh commands, the run's counters kept.
    pub fn resumed(cfg: GateConfig, counters: GateCounters) -> Self {
        Self {
            state: GateState::Safe(SafeCause::Restart),
            counters,
            ..Self::new(cfg)
        }
    }

    pub fn state(&self) -> GateState {
        self.state
    }
    pub fn is_safe(&self) -> bool {
        matches!(self.state, GateState::Safe(_))
    }
    /// The duty in force (what the last decision drove).
    pub fn duty(&self) -> Axes<f64> {
        self.duty
    }
    pub fn counters(&self) -> &GateCounters {
        &self.counters
    }

    /// Starts collecting the command with seq `want` (command k-1 for tick k).
    pub fn begin(&mut self, want: u64) {
        self.want = Some(want);
        self.taken = None;
    }

    /// Whether the wanted command has been taken (the plant can stop waiting).
    pub fn has_command(&self) -> bool {
        self.taken.is_some()
    }

    /// A command arrived with `seq` and `duty`.
    pub fn offer(&mut self, seq: u64, duty: Axes<f64>) -> Offer {
        let Some(want) = self.want else {
            return Offer::Early;
        };
        if seq < want {
            self.counters.stale += 1;
            Offer::Stale
        } else if seq > want {
            Offer::Early
        } else if !duty_is_valid(duty) {
            self.counters.invalid += 1;
            Offer::Invalid
        } else if self.taken.is_some() {
            Offer::Duplicate
        } else {
            self.taken = Some(duty);
            Offer::Taken
        }
    }

    /// Tick `k`'s duty from the command taken since [`Gate::begin`] (none: missing).
    pub fn decide(&mut self, k: u64) -> Decision {
        let mut event = None;
        self.want = None;
        match self.taken.take() {
            Some(cmd) => {
                if let (GateState::Safe(cause), true) = (self.state, self.io_ok_streak > 0) {
                    self.state = GateState::Recovering;
                    event = Some(GateEvent::Left { tick: k, cause });
                }
                self.duty = match self.state {
                    GateState::Safe(_) => self.duty,
                    GateState::Recovering => slew(self.duty, cmd, self.cfg.ramp_out_per_tick),
                    GateState::Running => cmd,
                };
                if self.state == GateState::Recovering && self.duty == cmd {
                    self.state = GateState::Running;
                }
                self.counters.applied += u64::from(!self.is_safe());
                self.misses = 0;
            }
            None => {
                self.counters.missing += 1;
                self.misses = self.misses.saturating_add(1);
            }
        }
        if self.misses >= self.cfg.max_missed && !self.is_safe() {
            event = Some(self.enter(
                SafeCause::Commands,
                k,
                k.saturating_sub(u64::from(self.misses)),
                self.misses,
            ));
        }
        if self.is_safe() {
            self.duty = slew(self.duty, Axes::splat(0.0), self.cfg.ramp_down_per_tick);
        }
        Decision {
            duty: self.checked_duty(),
            event,
        }
    }

    /// The duty as it may reach the rotors: a non-finite or out-of-range duty (impossible
    /// by construction, e.g. a ramp misconfigured to NaN) is replaced by zero and counted.
    fn checked_duty(&mut self) -> Axes<f64> {
        if !duty_is_valid(self.duty) {
            self.counters.invalid_applied += 1;
            self.duty = Axes::splat(0.0);
        }
        self.duty
    }

    /// Tick `k`'s I/O: `Err(cause)` when the read or the write failed.
    pub fn io(&mut self, k: u64, result: Result<(), SafeCause>) -> Option<GateEvent> {
        match result {
            Ok(()) => {
                self.io_ok_streak = self.io_ok_streak.saturating_add(1);
                None
            }
            Err(cause) => {
                self.io_ok_streak = 0;
                (!self.is_safe()).then(|| self.enter(cause, k, k, 0))
            }
        }
    }

    fn enter(&mut self, cause: SafeCause, k: u64, last_valid: u64, detection: u32) -> GateEvent {
        self.state = GateState::Safe(cause);
        self.counters.safe_entries += 1;
        self.counters.max_detection = self.counters.max_detection.max(u64::from(detection));
        GateEvent::Entered {
            cause,
            tick: k,
            last_valid_tick: last_valid,
            detection_ticks: detection,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const CFG: GateConfig = GateConfig {
        max_missed: 3,
        ramp_out_per_tick: 0.1,
        ramp_down_per_tick: 0.2,
    };

    fn d(h: f64, v: f64) -> Axes<f64> {
        Axes::new(h, v)
    }

    /// One tick k with command k-1 `cmd` (None: missing) and working I/O.
    fn tick(g: &mut Gate, k: u64, cmd: Option<Axes<f64>>) -> Decision {
        g.begin(k - 1);
        if let Some(c) = cmd {
            g.offer(k - 1, c);
        }
        let dec = g.decide(k);
        assert_eq!(g.io(k, Ok(())), None);
        dec
    }

    #[test]
    fn fresh_valid_commands_are_applied_as_they_come() {
        let mut g = Gate::new(CFG);
        assert_eq!(tick(&mut g, 1, Some(d(0.3, 0.5))).duty, d(0.3, 0.5));
        assert_eq!(tick(&mut g, 2, Some(d(-0.2, 0.9))).duty, d(-0.2, 0.9));
        assert_eq!(g.counters().applied, 2);
        assert_eq!(g.state(), GateState::Running);
    }

    #[test]
    fn missing_commands_hold_the_duty_then_enter_the_safe_state() {
        let mut g = Gate::new(CFG);
        tick(&mut g, 1, Some(d(0.5, 0.8)));
        assert_eq!(tick(&mut g, 2, None).duty, d(0.5, 0.8), "held");
        assert_eq!(tick(&mut g, 3, None).duty, d(0.5, 0.8), "held");
        let dec = tick(&mut g, 4, None);
        assert_eq!(
            dec.event,
            Some(GateEvent::Entered {
                cause: SafeCause::Commands,
                tick: 4,
                last_valid_tick: 1,
                detection_ticks: 3
            })
        );
        // Ramped down at 0.2 per tick from the entry on.
        assert!((dec.duty.v - 0.6).abs() < 1e-12, "{:?}", dec.duty);
        for k in 5..20 {
            tick(&mut g, k, None);
        }
        assert_eq!(g.duty(), d(0.0, 0.0));
        assert_eq!(g.state(), GateState::Safe(SafeCause::Commands));
        let c = g.counters();
        assert_eq!((c.missing, c.safe_entries, c.max_detection), (18, 1, 3));
    }

    #[test]
    fn stale_invalid_and_early_commands_are_never_applied() {
        let mut g = Gate::new(CFG);
        tick(&mut g, 1, Some(d(0.1, 0.1)));
        g.begin(1);
        assert_eq!(g.offer(0, d(0.9, 0.9)), Offer::Stale);
        assert_eq!(g.offer(1, d(f64::NAN, 0.5)), Offer::Invalid);
        assert_eq!(g.offer(1, d(0.1, 7.0)), Offer::Invalid);
        assert_eq!(g.offer(1, d(f64::INFINITY, 0.0)), Offer::Invalid);
        assert_eq!(g.offer(2, d(0.9, 0.9)), Offer::Early);
        assert!(!g.has_command());
        let dec = g.decide(2);
        assert_eq!(dec.duty, d(0.1, 0.1), "the last valid duty is held");
        let c = g.counters();
        assert_eq!((c.stale, c.invalid, c.missing), (1, 3, 1));
    }

    #[test]
    fn a_rogue_command_never_displaces_the_valid_one() {
        let mut g = Gate::new(CFG);
        g.begin(0);
        assert_eq!(g.offer(0, d(0.2, 0.4)), Offer::Taken);
        assert_eq!(
            g.offer(0, d(0.9, -0.9)),
            Offer::Duplicate,
            "valid but second"
        );
        assert_eq!(g.offer(0, d(f64::NAN, 0.0)), Offer::Invalid);
        assert_eq!(g.decide(1).duty, d(0.2, 0.4));
    }

    #[test]
    fn an_io_failure_enters_the_safe_state_in_the_same_tick() {
        let mut g = Gate::new(CFG);
        tick(&mut g, 1, Some(d(0.5, 0.5)));
        g.begin(1);
        g.offer(1, d(0.5, 0.5));
        g.decide(2);
        assert_eq!(
            g.io(2, Err(SafeCause::SensorRead)),
            Some(GateEvent::Entered {
                cause: SafeCause::SensorRead,
                tick: 2,
                last_valid_tick: 2,
                detection_ticks: 0
            })
        );
        assert!(g.is_safe());
        // While the I/O keeps failing, fresh commands do not end it; a second failure is not a
        // second episode.
        g.begin(2);
        g.offer(2, d(0.5, 0.5));
        let dec = g.decide(3);
        assert_eq!(dec.event, None);
        assert!(dec.duty.v < 0.5, "ramping down: {:?}", dec.duty);
        assert_eq!(g.io(3, Err(SafeCause::ActuatorWrite)), None);
        assert_eq!(g.counters().safe_entries, 1);
        // A tick of working I/O, then a fresh command: out.
        g.begin(3);
        g.decide(4);
        assert_eq!(g.io(4, Ok(())), None);
        let dec = tick(&mut g, 5, Some(d(0.5, 0.5)));
        assert_eq!(
            dec.event,
            Some(GateEvent::Left {
                tick: 5,
                cause: SafeCause::SensorRead
            })
        );
    }

    #[test]
    fn the_safe_state_is_left_through_a_ramp_only_on_fresh_valid_commands() {
        let mut g = Gate::new(CFG);
        for k in 1..=10 {
            tick(&mut g, k, None);
        }
        assert_eq!(g.duty(), d(0.0, 0.0));
        // Invalid commands do not end it.
        g.begin(10);
        g.offer(10, d(f64::NAN, 0.0));
        assert_eq!(g.decide(11).event, None);
        assert!(g.is_safe());
        g.io(11, Ok(()));
        let dec = tick(&mut g, 12, Some(d(0.35, 0.5)));
        assert_eq!(
            dec.event,
            Some(GateEvent::Left {
                tick: 12,
                cause: SafeCause::Commands
            })
        );
        assert_eq!(g.state(), GateState::Recovering);
        assert!((dec.duty.h - 0.1).abs() < 1e-12 && (dec.duty.v - 0.1).abs() < 1e-12);
        let dec = tick(&mut g, 13, Some(d(0.35, 0.5)));
        assert!((dec.duty.v - 0.2).abs() < 1e-12);
        for k in 14..=20 {
            tick(&mut g, k, Some(d(0.35, 0.5)));
        }
        assert_eq!(g.duty(), d(0.35, 0.5));
        assert_eq!(
            g.state(),
            GateState::Running,
            "the ramp ends at the command"
        );
    }

    #[test]
    fn a_resumed_plant_starts_safe_and_keeps_its_counters() {
        let counters = GateCounters {
            missing: 7,
            ..Default::default()
        };
        let mut g = Gate::resumed(CFG, counters);
        assert_eq!(g.state(), GateState::Safe(SafeCause::Restart));
        assert_eq!(g.duty(), d(0.0, 0.0));
        let dec = tick(&mut g, 101, Some(d(0.05, 0.05)));
        assert_eq!(
            dec.event,
            Some(GateEvent::Left {
                tick: 101,
                cause: SafeCause::Restart
            })
        );
        assert_eq!(g.counters().missing, 7);
    }

    /// What arrives for one tick in the property test.
    #[derive(Debug, Clone)]
    enum Arrival {
        Valid(f64, f64),
        /// Anything at all for this tick, including NaN and huge values.
        Any(f64, f64),
        Stale,
        Nothing,
    }

    fn arrival() -> impl Strategy<Value = Arrival> {
        let wild = prop_oneof![
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
            -10.0..10.0f64,
            -1.0..1.0f64,
        ];
        prop_oneof![
            3 => (-1.0..=1.0f64, -1.0..=1.0f64).prop_map(|(h, v)| Arrival::Valid(h, v)),
            2 => (wild.clone(), wild).prop_map(|(h, v)| Arrival::Any(h, v)),
            1 => Just(Arrival::Stale),
            3 => Just(Arrival::Nothing),
        ]
    }

    proptest! {
        #[test]
        fn no_stream_of_commands_drives_a_bad_duty_or_escapes_the_safe_state(
            ticks in prop::collection::vec((prop::collection::vec(arrival(), 0..4), any::<bool>()), 1..400),
            max_missed in 1u32..6,
        ) {
            let cfg = GateConfig { max_missed, ..CFG };
            let mut g = Gate::new(cfg);
            let mut since_valid = 0u32;
            for (i, (arrivals, io_ok)) in ticks.iter().enumerate() {
                let k = i as u64 + 1;
                g.begin(k - 1);
                for a in arrivals {
                    match *a {
                        Arrival::Valid(h, v) | Arrival::Any(h, v) => { g.offer(k - 1, d(h, v)); }
                        Arrival::Stale => { g.offer(k.saturating_sub(5), d(0.5, 0.5)); }
                        Arrival::Nothing => {}
                    }
                }
                let fresh = g.has_command();
                let dec = g.decide(k);
                prop_assert!(duty_is_valid(dec.duty), "tick {k}: {:?}", dec.duty);
                since_valid = if fresh { 0 } else { since_valid + 1 };
                if since_valid >= max_missed {
                    prop_assert!(g.is_safe(), "tick {k}: {since_valid} misses, not safe");
                }
                let io = if *io_ok { Ok(()) } else { Err(SafeCause::SensorRead) };
                g.io(k, io);
                if !io_ok {
                    prop_assert!(g.is_safe());
                }
            }
            prop_assert_eq!(g.counters().invalid_applied, 0);
        }
    }
}
