//! The plant's tick loop. Tick k (at t0 + k T in realtime mode, as soon as command k-1
//! arrived in lockstep mode):
//!
//! 1. collect command k-1 through the safety gate while waiting for the tick (by the
//!    configured strategy), then start the tick;
//! 2. let the gate decide the duty (the command if it is fresh and valid, else the held duty,
//!    the safe state after too many misses);
//! 3. drive the rig and read its sensors; a failed read or write puts the gate in its safe
//!    state in this very tick, and a failed read publishes nothing (a stale or made-up
//!    measurement would be worse than a gap, which the stages detect);
//! 4. publish Measurement k; checkpoint, health, watchdog.

use crate::checkpoint::{self, Counters};
use crate::rig::Rig;
use trms_contract::samples::{CommandV2, MeasurementV2, Sample, Stamp};
use trms_contract::stack::Mode;
use trms_contract::summary::Episode;
use trms_core::gate::{Gate, GateEvent, Offer, SafeCause};
use trms_core::model::RateState;
use trms_core::Axes;
use trms_runtime::clock::now_ns;
use trms_runtime::health::{Figures, HealthReporter};
use trms_runtime::heartbeat::Heartbeat;
use trms_runtime::latency::Latency;
use trms_runtime::service::stopped;
use trms_runtime::transport::{Msg, Publish, Subscribe, TransportError, END_OF_RUN_PATIENCE};
use trms_runtime::waiter::Waiter;

/// The plant stops waiting for a command this long before the next tick (realtime); one
/// that arrives later is still taken right after the tick starts.
const COMMAND_GUARD_NS: u64 = 200_000;
/// Safe-state episodes kept for the report (pre-allocated: nothing allocates in the loop).
const MAX_EPISODES: usize = 4096;

/// When the ticks are.
pub struct Schedule {
    pub mode: Mode,
    /// Tick 0's scheduled time and the period, ns (realtime).
    pub t0_ns: u64,
    pub period_ns: u64,
    /// The first tick this process runs (0, or where a resumed run continues) and the last.
    pub first: u64,
    pub last: u64,
    pub lockstep_timeout_ns: u64,
}

/// What the loop measures and counts besides the gate.
pub struct Stats {
    pub wake: Latency,
    pub e2e: Latency,
    /// The e2e of the command taken since the last measurement (0: none), which the next
    /// measurement carries.
    pub taken_e2e_ns: u64,
    pub hop: Latency,
    pub send: Latency,
    pub corrupt: u64,
    pub first_missing: Option<u64>,
    pub io_read_failures: u64,
    pub io_write_failures: u64,
    pub episodes: Vec<Episode>,
    /// Ticks this process ran.
    pub ticks: u64,
}

impl Stats {
    /// `episodes`: those of earlier processes of this run (a resumed plant).
    pub fn new(d: &trms_contract::stack::Deadlines, episodes: Vec<Episode>) -> Self {
        let mut kept = Vec::with_capacity(MAX_EPISODES.max(episodes.len() + 64));
        kept.extend(episodes);
        Self {
            wake: Latency::new(d.wake * 1000),
            e2e: Latency::new(d.e2e * 1000),
            taken_e2e_ns: 0,
            hop: Latency::new(d.hop * 1000),
            send: Latency::new(d.hop * 1000),
            corrupt: 0,
            first_missing: None,
            io_read_failures: 0,
            io_write_failures: 0,
            episodes: kept,
            ticks: 0,
        }
    }
}

/// The loop's surroundings: its stop flag, its supervisor, its reports.
pub struct Life<'a> {
    pub stop: &'a std::sync::atomic::AtomicBool,
    pub heartbeat: &'a Heartbeat,
    pub health: &'a mut HealthReporter,
    pub checkpoint: Option<&'a checkpoint::Writer>,
    /// Ticks run by earlier processes of this run (a resumed plant).
    pub base_ticks: u64,
}

pub struct PlantLoop<R: Rig> {
    pub gate: Gate,
    pub rig: R,
    pub tx: Box<dyn Publish<MeasurementV2>>,
    pub rx: Box<dyn Subscribe<CommandV2>>,
    pub tick_wait: Waiter,
    pub command_wait: Waiter,
    pub schedule: Schedule,
    pub stats: Stats,
    pub dt: f64,
}

/// The true state of a rig that does not know it (hardware): NaN, as the samples document.
fn nan_state() -> RateState {
    let n = Axes::splat(f64::NAN);
    RateState {
        angle: n,
        rate: n,
        rotor: n,
    }
}

/// Offers one arrived command to the gate; true once the wanted one is taken.
fn offer(gate: &mut Gate, stats: &mut Stats, prev_sched: u64, m: Msg<CommandV2>) -> bool {
    match m {
        Msg::Whole(c) => {
            if gate.offer(c.stamp.seq, c.duty()) == Offer::Taken {
                let now = now_ns();
                stats.taken_e2e_ns = now.saturating_sub(prev_sched).max(1);
                stats.e2e.record(stats.taken_e2e_ns);
                stats.hop.record(now.saturating_sub(c.stamp.published_ns));
            }
        }
        Msg::Corrupt => stats.corrupt += 1,
    }
    gate.has_command()
}

impl<R: Rig> PlantLoop<R> {
    /// Runs the ticks; returns on the last tick or SIGINT/SIGTERM.
    pub fn run(&mut self, life: Life<'_>) -> Result<(), TransportError> {
        let mut prev_sched = 0;
        for k in self.schedule.first..=self.schedule.last {
            if stopped(life.stop) {
                break;
            }
            let (sched, late) = self.begin_tick(k, prev_sched)?;
            let duty = if k > self.schedule.first {
                let missing = self.gate.counters().missing;
                let d = self.gate.decide(k);
                if self.gate.counters().missing > missing {
                    self.stats.first_missing.get_or_insert(k - 1);
                }
                if let (Some(i), Some(c)) = (self.record(d.event), life.checkpoint) {
                    c.episode(i, &self.stats.episodes[i]);
                }
                d.duty
            } else {
                self.gate.duty()
            };
            if let (Some(i), Some(c)) = (self.drive(k, sched, late, duty), life.checkpoint) {
                c.episode(i, &self.stats.episodes[i]);
            }
            prev_sched = sched;
            self.stats.ticks += 1;
            let counters = Counters {
                ticks: life.base_ticks + self.stats.ticks,
                gate: *self.gate.counters(),
            };
            if let (Some(c), Some(x)) = (life.checkpoint, self.rig.truth()) {
                c.publish(k + 1, &x, &counters, now_ns());
            }
            life.health.tick(Figures {
                processed: counters.ticks,
                last_seq: k,
                deadline_misses: self.stats.e2e.deadline_misses,
                missing: counters.gate.missing,
            });
            life.heartbeat.progress();
        }
        Ok(())
    }

    /// Collects command k-1 while waiting for tick k, then starts it: (schedule, lateness).
    fn begin_tick(&mut self, k: u64, prev_sched: u64) -> Result<(u64, u64), TransportError> {
        let first = k == self.schedule.first;
        if !first {
            self.gate.begin(k - 1);
        }
        if self.schedule.mode == Mode::Lockstep {
            // The next tick as soon as command k-1 is here (or the timeout passed).
            if !first {
                let give_up = now_ns() + self.schedule.lockstep_timeout_ns;
                self.collect(None, give_up, prev_sched)?;
            }
            return Ok((now_ns(), 0));
        }
        let sched = self.schedule.t0_ns + k * self.schedule.period_ns;
        if !first {
            // Arrivals are time-stamped when they happen, by waiting on them between ticks.
            let give_up = sched.saturating_sub(COMMAND_GUARD_NS);
            self.collect(Some(prev_sched), give_up, prev_sched)?;
        }
        self.tick_wait.start_tick(sched);
        let late = now_ns().saturating_sub(sched);
        self.stats.wake.record(late);
        if !first && !self.gate.has_command() {
            // A command that came in the last moments before the tick still counts.
            while let Some(m) = self.rx.try_receive()? {
                if offer(&mut self.gate, &mut self.stats, prev_sched, m) {
                    break;
                }
            }
        }
        Ok((sched, late))
    }

    /// Waits for the wanted command until `give_up` (`due`: its tick's schedule).
    fn collect(
        &mut self,
        due: Option<u64>,
        give_up: u64,
        prev_sched: u64,
    ) -> Result<(), TransportError> {
        let (gate, stats) = (&mut self.gate, &mut self.stats);
        let mut taken_at = 0;
        let mut published = 0;
        let got = self
            .command_wait
            .wait(&mut *self.rx, due, give_up, &mut |m| {
                if let Msg::Whole(c) = &m {
                    published = c.stamp.published_ns;
                }
                let done = offer(gate, stats, prev_sched, m);
                if done {
                    taken_at = now_ns();
                }
                done
            })?;
        if let (true, Some(d)) = (got, due) {
            self.command_wait.learn(d, published, taken_at);
        }
        Ok(())
    }

    /// Drives the rig with `duty`, reads it, publishes Measurement k; the episode that
    /// changed, if one did.
    fn drive(&mut self, k: u64, sched: u64, late: u64, duty: Axes<f64>) -> Option<usize> {
        let write = self.rig.write(k, duty);
        let read = self.rig.read(k, duty);
        // Command k-1's e2e goes with measurement k or with none (a failed read).
        let e2e = std::mem::take(&mut self.stats.taken_e2e_ns);
        if write.is_err() {
            self.stats.io_write_failures += 1;
        }
        match read {
            Ok((m, truth)) => {
                let published = now_ns();
                let stamp = Stamp {
                    seq: k,
                    scheduled_ns: sched,
                    published_ns: published,
                };
                let truth = truth.unwrap_or_else(nan_state);
                self.tx
                    .publish(&MeasurementV2::new(stamp, &m, &truth, late, e2e));
                self.stats.send.record_since(published);
            }
            Err(_) => self.stats.io_read_failures += 1,
        }
        let io = match (write, read) {
            (Err(e), _) | (_, Err(e)) => Err(e.cause()),
            _ => Ok(()),
        };
        let ev = self.gate.io(k, io);
        let changed = self.record(ev);
        self.rig.pass(self.dt);
        changed
    }

    /// Keeps a gate event as an episode; the index of the episode it changed.
    fn record(&mut self, ev: Option<GateEvent>) -> Option<usize> {
        let eps = &mut self.stats.episodes;
        match ev {
            Some(GateEvent::Entered {
                cause,
                tick,
                last_valid_tick,
                detection_ticks,
            }) if eps.len() < eps.capacity() => {
                eps.push(Episode {
                    last_valid_tick,
                    entry_tick: tick,
                    detection_ticks,
                    exit_tick: None,
                    cause,
                });
                Some(eps.len() - 1)
            }
            // The end of a restart's outage is not an episode (the resumes record it).
            Some(GateEvent::Left { tick, cause }) if cause != SafeCause::Restart => {
                let e = eps.last_mut()?;
                e.exit_tick = Some(tick);
                Some(eps.len() - 1)
            }
            _ => None,
        }
    }

    /// End of run (or stop): rotors off, then the end-of-run marker for everyone downstream.
    pub fn finish(&mut self) {
        let _ = self.rig.write(self.schedule.last + 1, Axes::splat(0.0));
        let now = now_ns();
        self.tx
            .publish_reliably(&MeasurementV2::end_of_run(now, now), END_OF_RUN_PATIENCE);
    }
}
