//! The one loop every downstream stage runs (the observer and the controller, in the stack
//! and in the benchmarks alike): wait for the input by the configured strategy, take each
//! sample in order, run the step, stamp and publish its output; stop at the plant's
//! end-of-run marker (forwarding it), on SIGINT/SIGTERM, or when upstream falls silent;
//! record the hop and the publish call; flag gaps after which the step functions must start
//! again.

use crate::clock::now_ns;
use crate::health::HealthReporter;
use crate::heartbeat::Heartbeat;
use crate::latency::Latency;
use crate::service::{exit, stop_flag};
use crate::silence::Silence;
use crate::transport::{
    Msg, Ports, Publish, Subscribe, TransportError, Wake, END_OF_RUN_PATIENCE, LOOP_BUFFER,
};
use crate::waiter::{Position, Waiter};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use trms_contract::samples::{Sample, Stamp};
use trms_contract::stack::Mode;
use trms_contract::summary::{RtReport, StageReport};
use trms_contract::topic::ServiceId;

/// A jump in the input's seq larger than this re-initialises the step functions.
pub const GAP_RESTART_TICKS: u64 = 50;
/// How long one wait lasts before the loop looks at its stop flag again.
const TURN: Duration = Duration::from_millis(100);

/// What a stage counts and measures (pre-allocated; the loop only records).
pub struct StageStats {
    pub processed: u64,
    pub gap_restarts: u64,
    pub corrupt: u64,
    /// Input publish to arrival here.
    pub hop: Latency,
    /// Time inside the output's publish call.
    pub send: Latency,
}

impl StageStats {
    pub fn new(hop_deadline_ns: u64) -> Self {
        Self {
            processed: 0,
            gap_restarts: 0,
            corrupt: 0,
            hop: Latency::new(hop_deadline_ns),
            send: Latency::new(hop_deadline_ns),
        }
    }
}

/// How the stage ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum StageEnd {
    /// The plant's end-of-run marker came (and was forwarded).
    EndOfRun,
    /// SIGINT or SIGTERM.
    Stopped,
    /// Upstream was silent for longer than its [`Silence`] allows (the reason in words).
    UpstreamSilent(String),
}

/// What surrounds the loop: how it is stopped, how it tells its supervisor it lives, the
/// tick period (0: no schedule to learn from, as in lockstep), and how long upstream may
/// stay silent.
pub struct StageLife<'a> {
    pub stop: &'a AtomicBool,
    pub heartbeat: &'a Heartbeat,
    pub period_ns: u64,
    pub silence: Silence,
}

/// The ports and the waiter of a stage.
pub struct StageIo<'a, I: Sample, O: Sample> {
    pub rx: &'a mut dyn Subscribe<I>,
    pub tx: &'a mut dyn Publish<O>,
    pub waiter: &'a mut Waiter,
}

/// What a stage computes. The loop publishes the output between the two calls, so what
/// [`Step::after_publish`] does (e.g. waking a helper thread, a system call) never delays it.
/// A closure `|input: &I, after_gap: bool, health: &mut HealthReporter| output` (the types
/// written out: they are not inferred through the trait) is a step with nothing to do after.
pub trait Step<I, O> {
    /// The output of one input (its stamp is set by the loop); `after_gap`: the input
    /// follows a gap, the step functions start again.
    fn step(&mut self, input: &I, after_gap: bool, health: &mut HealthReporter) -> O;
    /// Runs right after the output of [`Step::step`] is published.
    fn after_publish(&mut self) {}
}

impl<I, O, F: FnMut(&I, bool, &mut HealthReporter) -> O> Step<I, O> for F {
    fn step(&mut self, input: &I, after_gap: bool, health: &mut HealthReporter) -> O {
        self(input, after_gap, health)
    }
}

/// Runs the stage until the end of the run: each input through `step`, its output
/// published (the stamp set here), then `step`'s after-publish work.
pub fn run_stage<I: Sample, O: Sample>(
    io: StageIo<'_, I, O>,
    life: StageLife<'_>,
    stats: &mut StageStats,
    health: &mut HealthReporter,
    step: &mut impl Step<I, O>,
) -> Result<StageEnd, TransportError> {
    let StageIo { rx, tx, waiter } = io;
    let mut silence = life.silence;
    let mut last_seq: Option<u64> = None;
    let mut due: Option<u64> = None;
    while !life.stop.load(Ordering::Relaxed) {
        let mut got: Option<I> = None;
        let give_up = now_ns() + TURN.as_nanos() as u64;
        waiter.wait(rx, due, give_up, &mut |m| match m {
            Msg::Whole(s) => {
                got = Some(s);
                true
            }
            Msg::Corrupt => {
                stats.corrupt += 1;
                false
            }
        })?;
        life.heartbeat.alive();
        // A whole turn without input: the marker may have been lost (UDP). The mark may have
        // come right after the last samples, so the run ends only on an empty queue.
        if got.is_none() && silence.has_heard() && rx.ended_out_of_band() {
            match rx.try_receive()? {
                Some(Msg::Whole(s)) => got = Some(s),
                Some(Msg::Corrupt) => stats.corrupt += 1,
                None => {
                    tx.publish_reliably(&O::end_of_run(now_ns(), now_ns()), END_OF_RUN_PATIENCE);
                    return Ok(StageEnd::EndOfRun);
                }
            }
        }
        let Some(input) = got else {
            if silence.too_long(now_ns()) {
                return Ok(StageEnd::UpstreamSilent(silence.reason(I::TOPIC.name())));
            }
            continue;
        };
        let arrived = now_ns();
        silence.heard(arrived);
        let st = *input.stamp();
        if st.is_end_of_run() {
            tx.publish_reliably(
                &O::end_of_run(st.scheduled_ns, now_ns()),
                END_OF_RUN_PATIENCE,
            );
            return Ok(StageEnd::EndOfRun);
        }
        stats.hop.record(arrived.saturating_sub(st.published_ns));
        // A gap upstream (a restart, a long stall): start again from this sample (bumpless)
        // instead of integrating across the hole.
        let gap = last_seq.is_some_and(|l| st.seq > l + GAP_RESTART_TICKS);
        stats.gap_restarts += u64::from(gap);
        last_seq = Some(st.seq);
        if life.period_ns > 0 {
            waiter.learn(st.scheduled_ns, st.published_ns, arrived);
            due = Some(st.scheduled_ns + life.period_ns);
        }
        let mut out = step.step(&input, gap, health);
        let published = now_ns();
        *out.stamp_mut() = Stamp {
            seq: st.seq,
            scheduled_ns: st.scheduled_ns,
            published_ns: published,
        };
        tx.publish(&out);
        stats.send.record_since(published);
        step.after_publish();
        stats.processed += 1;
        life.heartbeat.progress();
    }
    Ok(StageEnd::Stopped)
}

/// A downstream stage as a service: its ports, its supervisor link and its measurements,
/// set up in the order that keeps real-time priority off the helper threads.
pub struct StageService<I: Sample, O: Sample> {
    pub ports: Ports,
    pub rx: Box<dyn Subscribe<I>>,
    pub tx: Box<dyn Publish<O>>,
    pub health: HealthReporter,
    pub heartbeat: Heartbeat,
    pub stop: Arc<AtomicBool>,
    pub waiter: Waiter,
    pub stats: StageStats,
    pub rt: RtReport,
}

impl<I: Sample, O: Sample> StageService<I, O> {
    /// Opens the stage's input (woken) and output on `ports` (already holding any other
    /// subscriber the stage needs: those must exist before the input does, since the plant
    /// starts ticking once it sees the input's subscriber), then the health reports, the
    /// watchdog thread and the real-time setup of this thread, and tells systemd it is ready.
    pub fn open(ports: Ports, me: ServiceId, position: Position) -> Result<Self, TransportError> {
        let cfg = ports.config().clone();
        let s = &cfg.stack;
        let rx = ports.subscriber::<I>(Wake::Woken, LOOP_BUFFER)?;
        let tx = ports.publisher::<O>()?;
        let health = HealthReporter::new(&ports, me)?;
        ports.mark_ready()?;
        let stop = stop_flag();
        // Before the real-time setup: the watchdog thread must not inherit SCHED_FIFO.
        let heartbeat = Heartbeat::start();
        let rt = crate::rt::setup(s.rt_priority, s.cpu);
        heartbeat.ready("ports up, waiting for input");
        Ok(Self {
            rx,
            tx,
            health,
            heartbeat,
            stop,
            waiter: Waiter::new(s.wait, s.spin_us, position),
            stats: StageStats::new(s.deadlines_us.hop * 1000),
            rt,
            ports,
        })
    }

    /// Runs the stage loop with `step` (see [`run_stage`]); the service's exit code.
    pub fn run(&mut self, step: &mut impl Step<I, O>) -> i32 {
        let s = &self.ports.config().stack;
        let period_ns = match s.mode {
            Mode::Realtime => (self.ports.config().core.loop_.dt() * 1e9).round() as u64,
            Mode::Lockstep => 0,
        };
        let end = run_stage(
            StageIo {
                rx: &mut *self.rx,
                tx: &mut *self.tx,
                waiter: &mut self.waiter,
            },
            StageLife {
                stop: &self.stop,
                heartbeat: &self.heartbeat,
                period_ns,
                silence: Silence::new(now_ns(), Duration::from_millis(s.wait_for_peers_ms)),
            },
            &mut self.stats,
            &mut self.health,
            step,
        );
        self.heartbeat.stopping();
        match end {
            Ok(StageEnd::EndOfRun | StageEnd::Stopped) => exit::OK,
            Ok(StageEnd::UpstreamSilent(why)) => {
                eprintln!("error: {why}");
                exit::UPSTREAM_TIMEOUT
            }
            Err(e) => {
                eprintln!("error: {e}");
                exit::IPC
            }
        }
    }

    /// The stage's part of its service's summary.
    pub fn report(&self) -> StageReport {
        StageReport {
            processed: self.stats.processed,
            gap_restarts: self.stats.gap_restarts,
            corrupt_inputs: self.stats.corrupt,
            hop_us: self.stats.hop.summary(),
            send_us: self.stats.send.summary(),
            send: self.tx.stats(),
            wait: self.waiter.report(),
            rt: self.rt.clone(),
        }
    }
}
