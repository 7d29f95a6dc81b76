//! The safe state and its episodes as the samples show them, tick by tick and as they
//! happen, without asking the plant: the plant publishes the duty it applied at tick k in
//! measurement k, and while its safety gate follows the controller that duty is exactly
//! command k-1's (the gate hands a taken command through unchanged). A tick whose applied
//! duty is not the controller's command is one the plant did not follow (a missing, late or
//! rejected command, the held duty, the ramp to zero, the ramp back); `max_missed_commands`
//! such ticks in a row are the plant's safe state, as the gate counts it, and the episode
//! lasts until the plant applies the controller's command again (so it includes the ramp
//! back out). A jump in the plant's ticks is a restarted plant, which starts with its rotors
//! off until it follows again.
//!
//! A pure state machine: the caller feeds samples in any order within a poll and calls
//! [`SafeTracker::judge`] after each poll.

use std::collections::VecDeque;
use trms_contract::monitor::{EpisodeCause, EpisodeView, EPISODES_KEPT};

/// Ticks the rings hold (seconds of samples at 1 kHz).
const RING: usize = 4096;
const EMPTY: u64 = u64::MAX;
/// A tick is judged once this many later measurements have come (its command, if it was
/// ever going to reach the plant in time, has come by then), or once a later command has.
const JUDGE_LAG: u64 = 2;
/// A jump in the measurement seq larger than this is a restarted plant (not a lost sample).
const RESTART_GAP: u64 = 50;

#[derive(Clone, Copy)]
struct Slot {
    seq: u64,
    duty: [f64; 2],
}

struct Ring(Vec<Slot>);

impl Ring {
    fn new() -> Self {
        Ring(vec![
            Slot {
                seq: EMPTY,
                duty: [0.0; 2],
            };
            RING
        ])
    }
    fn get(&self, seq: u64) -> Option<[f64; 2]> {
        let s = self.0[(seq % RING as u64) as usize];
        (s.seq == seq).then_some(s.duty)
    }
    fn put(&mut self, seq: u64, duty: [f64; 2]) {
        self.0[(seq % RING as u64) as usize] = Slot { seq, duty };
    }
}

fn valid(d: [f64; 2]) -> bool {
    d.iter().all(|x| x.is_finite() && x.abs() <= 1.0)
}

/// A change worth telling as it happens.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Change {
    Began(EpisodeView),
    Ended(EpisodeView),
}

pub struct SafeTracker {
    max_missed: u32,
    applied: Ring,
    commands: Ring,
    max_meas: Option<u64>,
    max_cmd: Option<u64>,
    /// The next tick to judge, and the last one judged that had a measurement.
    next: Option<u64>,
    last_judged: Option<u64>,
    /// Ticks in a row not following, where the streak began, commands missing in it.
    streak: u32,
    streak_from: u64,
    streak_missing: u64,
    open: Option<EpisodeView>,
    episodes: VecDeque<EpisodeView>,
    total: u64,
}

impl SafeTracker {
    pub fn new(max_missed_commands: u32) -> Self {
        Self {
            max_missed: max_missed_commands.max(1),
            applied: Ring::new(),
            commands: Ring::new(),
            max_meas: None,
            max_cmd: None,
            next: None,
            last_judged: None,
            streak: 0,
            streak_from: 0,
            streak_missing: 0,
            open: None,
            episodes: VecDeque::with_capacity(EPISODES_KEPT + 1),
            total: 0,
        }
    }

    /// Measurement `seq` with the duty the plant applied.
    pub fn measurement(&mut self, seq: u64, applied: [f64; 2]) {
        self.applied.put(seq, applied);
        self.max_meas = Some(self.max_meas.map_or(seq, |m| m.max(seq)));
        self.next.get_or_insert(seq);
    }

    /// Command `seq` (applied at tick seq+1). As the gate does, the first valid command of a
    /// tick wins: a rogue publisher's later one never replaces it.
    pub fn command(&mut self, seq: u64, duty: [f64; 2]) {
        if self.commands.get(seq).is_some_and(valid) {
            return;
        }
        self.commands.put(seq, duty);
        self.max_cmd = Some(self.max_cmd.map_or(seq, |m| m.max(seq)));
    }

    /// Judges every tick that can be judged now; `changes` hears of every episode that
    /// begins or ends.
    pub fn judge(&mut self, mut changes: impl FnMut(Change)) {
        let (Some(maxm), Some(mut k)) = (self.max_meas, self.next) else {
            return;
        };
        // Far behind (the monitor stalled): go on from the ticks the rings still hold.
        if maxm > k + RING as u64 / 2 {
            k = maxm - RING as u64 / 2;
        }
        while k <= maxm {
            let later_cmd = self.max_cmd.is_some_and(|c| c >= k);
            if k + JUDGE_LAG > maxm && !later_cmd {
                break;
            }
            self.judge_tick(k, &mut changes);
            k += 1;
        }
        self.next = Some(k);
    }

    fn judge_tick(&mut self, k: u64, changes: &mut impl FnMut(Change)) {
        let Some(applied) = self.applied.get(k) else {
            return; // not seen (a failed read publishes nothing; or the monitor lost it)
        };
        let prev = self.last_judged.replace(k);
        match prev {
            // The first tick this monitor sees: nothing to compare with yet.
            None => return,
            Some(p) if k > p + RESTART_GAP => {
                self.close(k, changes);
                self.begin(EpisodeCause::PlantRestart, k, k, 0, changes);
                self.streak = self.max_missed;
                return;
            }
            Some(_) => {}
        }
        let cmd = self.commands.get(k - 1);
        if cmd == Some(applied) {
            self.streak = 0;
            self.streak_missing = 0;
            self.close(k, changes);
            return;
        }
        if self.streak == 0 {
            self.streak_from = k;
            self.streak_missing = 0;
        }
        self.streak = self.streak.saturating_add(1);
        self.streak_missing += u64::from(cmd.is_none());
        if let Some(e) = &mut self.open {
            e.missing_commands += u64::from(cmd.is_none());
        } else if self.streak >= self.max_missed {
            let cause = if self.streak_missing > 0 {
                EpisodeCause::CommandsMissing
            } else {
                EpisodeCause::CommandsNotApplied
            };
            let (from, missing) = (self.streak_from, self.streak_missing);
            self.begin(cause, from, k, missing, changes);
        }
    }

    fn begin(
        &mut self,
        cause: EpisodeCause,
        from_tick: u64,
        safe_tick: u64,
        missing_commands: u64,
        changes: &mut impl FnMut(Change),
    ) {
        let e = EpisodeView {
            cause,
            from_tick,
            safe_tick,
            back_tick: None,
            missing_commands,
        };
        self.open = Some(e);
        self.total += 1;
        changes(Change::Began(e));
    }

    fn close(&mut self, k: u64, changes: &mut impl FnMut(Change)) {
        if let Some(mut e) = self.open.take() {
            e.back_tick = Some(k);
            if self.episodes.len() == EPISODES_KEPT {
                self.episodes.pop_front();
            }
            self.episodes.push_back(e);
            changes(Change::Ended(e));
        }
    }

    /// In the safe state (or on the ramp back) now.
    pub fn safe_state(&self) -> bool {
        self.open.is_some()
    }

    /// The latest episodes, oldest first, the open one last.
    pub fn episodes(&self) -> Vec<EpisodeView> {
        let mut v: Vec<EpisodeView> = self.episodes.iter().copied().collect();
        v.extend(self.open);
        if v.len() > EPISODES_KEPT {
            v.remove(0);
        }
        v
    }

    /// Episodes since the tracker started.
    pub fn total(&self) -> u64 {
        self.total
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Feeds ticks `ks` with the plant following (applied = command k-1), except where
    /// `plant` says what it applied and `ctl` whether the controller's command k-1 came.
    fn run(
        t: &mut SafeTracker,
        ks: std::ops::Range<u64>,
        plant: impl Fn(u64) -> Option<[f64; 2]>,
        ctl: impl Fn(u64) -> bool,
    ) -> Vec<Change> {
        let duty = |k: u64| [0.001 * k as f64, -0.001 * k as f64];
        let mut out = Vec::new();
        for k in ks {
            if k > 0 && ctl(k) {
                t.command(k - 1, duty(k - 1));
            }
            let applied = plant(k).unwrap_or(if k > 0 { duty(k - 1) } else { [0.0; 2] });
            t.measurement(k, applied);
            t.judge(|c| out.push(c));
        }
        out
    }

    #[test]
    fn a_controller_outage_is_one_episode_from_its_first_tick_to_the_return() {
        let mut t = SafeTracker::new(3);
        // Commands 99..=119 never come; the plant holds, ramps down, and from 125 follows.
        let off = |k: u64| (100..125).contains(&k).then_some([0.0, 0.0]);
        let ctl = |k: u64| !(100..=120).contains(&k);
        let ch = run(&mut t, 0..200, off, ctl);
        assert_eq!(ch.len(), 2, "{ch:?}");
        let Change::Ended(e) = ch[1] else {
            panic!("{ch:?}")
        };
        assert_eq!(e.cause, EpisodeCause::CommandsMissing);
        assert_eq!(
            (e.from_tick, e.safe_tick, e.back_tick),
            (100, 102, Some(125))
        );
        assert_eq!(e.missing_commands, 21);
        assert!(!t.safe_state());
        assert_eq!((t.total(), t.episodes().len()), (1, 1));
    }

    #[test]
    fn fewer_misses_than_the_gate_allows_are_no_episode() {
        let mut t = SafeTracker::new(3);
        let held = |k: u64| (50..52).contains(&k).then_some([0.049, -0.049]);
        let ch = run(&mut t, 0..100, held, |k| !(50..52).contains(&k));
        assert!(ch.is_empty(), "{ch:?}");
        assert_eq!(t.total(), 0);
    }

    #[test]
    fn commands_that_came_but_were_not_applied_are_named_so_and_seen_as_they_happen() {
        let mut t = SafeTracker::new(3);
        let off = |k: u64| (10..1000).contains(&k).then_some([0.0, 0.0]);
        let ch = run(&mut t, 0..40, off, |_| true);
        assert_eq!(ch.len(), 1);
        assert!(
            matches!(ch[0], Change::Began(e) if e.cause == EpisodeCause::CommandsNotApplied && e.safe_tick == 12)
        );
        assert!(t.safe_state(), "still in it: the episode is open");
        assert_eq!(t.episodes().last().unwrap().back_tick, None);
    }

    #[test]
    fn a_jump_in_the_ticks_is_a_plant_restart() {
        let mut t = SafeTracker::new(3);
        let mut out = run(&mut t, 0..100, |_| None, |_| true);
        // The plant resumes at 400 with its rotors off, following again from 405.
        out.extend(run(
            &mut t,
            400..500,
            |k| (k < 405).then_some([0.0, 0.0]),
            |_| true,
        ));
        assert_eq!(out.len(), 2, "{out:?}");
        let Change::Ended(e) = out[1] else { panic!() };
        assert_eq!(e.cause, EpisodeCause::PlantRestart);
        assert_eq!((e.from_tick, e.back_tick), (400, Some(405)));
    }

    #[test]
    fn a_rogue_command_after_the_controllers_never_counts() {
        let mut t = SafeTracker::new(1);
        t.command(4, [0.1, 0.2]);
        t.command(4, [f64::NAN, 0.5]);
        t.command(4, [0.3, 0.9]);
        t.measurement(4, [0.0, 0.0]);
        t.measurement(5, [0.1, 0.2]);
        t.command(5, [0.0; 2]);
        let mut ch = Vec::new();
        t.judge(|c| ch.push(c));
        assert!(ch.is_empty() && !t.safe_state(), "{ch:?}");
        // An invalid one first, then the valid one: the valid one counts.
        t.command(6, [f64::NAN, 0.0]);
        t.command(6, [0.5, 0.5]);
        t.measurement(6, [0.0; 2]);
        t.measurement(7, [0.5, 0.5]);
        t.command(7, [0.0; 2]);
        t.judge(|c| ch.push(c));
        assert!(ch.is_empty(), "{ch:?}");
    }
}
