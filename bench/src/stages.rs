//! The stage processes of one benchmark run. Each runs the stack's own step functions (the
//! simulated plant and sensor, the observer with its Levant differentiators, the SMDO-SMC)
//! on the stack's own sample types, so that only the transport and the waiting differ from
//! the services. Each writes its counters (JSON) and histograms (HdrHistogram V2) into the
//! rendezvous directory when it ends; the driver reads them.

use crate::spec::{LoopSpec, WaitKind};
use crate::transport::{self, Context, Hop, Publish, Receiver, Subscribe, TransportError};
use crate::waiting::Waiter;
use crate::wire;
use bytemuck::Pod;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::Duration;
use thiserror::Error;
use trms_core::config::Config;
use trms_core::control::LawKind;
use trms_core::plant::{Plant, Sensor};
use trms_core::scenario::{Scenario, ScenarioName};
use trms_core::Axes;
use trms_ipc::samples::{CommandV1, EstimateV1, MeasurementV1, Stamp, END_OF_RUN};
use trms_ipc::stage::Stamped;
use trms_ipc::timing::{now_ns, sleep_until, Latency};

#[derive(Debug, Error)]
pub enum StageError {
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error("step functions: {0}")]
    Core(String),
    #[error("bad stage spec: {0}")]
    Spec(String),
    #[error("write results: {0}")]
    Results(#[from] std::io::Error),
}

/// A stage's role in the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    Plant,
    Observer,
    Controller,
    Passive(usize),
    /// The raw timer: an empty loop of absolute-time sleeps at the run's rate.
    Timer,
}

impl Role {
    pub fn name(self) -> String {
        match self {
            Role::Plant => "plant".into(),
            Role::Observer => "observer".into(),
            Role::Controller => "controller".into(),
            Role::Passive(i) => format!("passive{i}"),
            Role::Timer => "timer".into(),
        }
    }
    pub fn parse(s: &str) -> Option<Role> {
        Some(match s {
            "plant" => Role::Plant,
            "observer" => Role::Observer,
            "controller" => Role::Controller,
            "timer" => Role::Timer,
            _ => Role::Passive(s.strip_prefix("passive")?.parse().ok()?),
        })
    }
}

/// What a stage writes when it ends.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct StageResult {
    pub role: String,
    pub counters: BTreeMap<String, u64>,
    /// Histogram name -> (deadline ns, deadline misses, out of range).
    pub latencies: BTreeMap<String, (u64, u64, u64)>,
}

struct Recorder {
    role: Role,
    lat: BTreeMap<&'static str, Latency>,
    counters: BTreeMap<String, u64>,
}

impl Recorder {
    fn new(role: Role, names: &[(&'static str, u64)]) -> Self {
        Self {
            role,
            lat: names.iter().map(|&(n, d)| (n, Latency::new(d))).collect(),
            counters: BTreeMap::new(),
        }
    }
    #[inline]
    fn record(&mut self, name: &'static str, ns: u64) {
        if let Some(l) = self.lat.get_mut(name) {
            l.record(ns);
        }
    }
    fn count(&mut self, name: &str, v: u64) {
        self.counters.insert(name.to_string(), v);
    }
    fn write(self, spec: &LoopSpec) -> Result<(), StageError> {
        let role = self.role.name();
        let mut r = StageResult {
            role: role.clone(),
            counters: self.counters,
            ..Default::default()
        };
        for (n, l) in &self.lat {
            std::fs::write(
                spec.rendezvous.join(format!("{role}.{n}.hist")),
                l.to_v2_bytes(),
            )?;
            r.latencies.insert(
                n.to_string(),
                (l.deadline_ns, l.deadline_misses, l.out_of_range),
            );
        }
        let tmp = spec.rendezvous.join(format!(".result.{role}.tmp"));
        std::fs::write(
            &tmp,
            serde_json::to_vec_pretty(&r).map_err(std::io::Error::other)?,
        )?;
        std::fs::rename(&tmp, spec.rendezvous.join(format!("result.{role}.json")))?;
        Ok(())
    }
}

/// Reads a stage's results back (the driver's side).
pub fn read_result(
    spec: &LoopSpec,
    role: Role,
) -> Result<(StageResult, BTreeMap<String, Latency>), String> {
    let name = role.name();
    let p = spec.rendezvous.join(format!("result.{name}.json"));
    let text = std::fs::read(&p).map_err(|e| format!("{name} left no results ({e})"))?;
    let r: StageResult =
        serde_json::from_slice(&text).map_err(|e| format!("{}: {e}", p.display()))?;
    let mut lat = BTreeMap::new();
    for (n, &(deadline, misses, oor)) in &r.latencies {
        let hp = spec.rendezvous.join(format!("{name}.{n}.hist"));
        let b = std::fs::read(&hp).map_err(|e| format!("{}: {e}", hp.display()))?;
        let l = Latency::from_v2_bytes(&b, deadline, misses, oor)
            .map_err(|e| format!("{}: {e}", hp.display()))?;
        lat.insert(n.clone(), l);
    }
    Ok((r, lat))
}

/// Message length of each hop for this run.
pub fn message_len(spec: &LoopSpec, hop: Hop) -> usize {
    match hop {
        Hop::Measurement => wire::message_len::<MeasurementV1>(spec.payload_bytes),
        Hop::Estimate => wire::message_len::<EstimateV1>(spec.payload_bytes),
        Hop::Command => wire::message_len::<CommandV1>(spec.payload_bytes),
    }
}

/// How long relays and passive subscribers live without input before they give up.
const IDLE_EXIT: Duration = Duration::from_secs(5);
/// The plant gives up on a command this long before the next tick.
const COMMAND_GUARD_NS: u64 = 50_000;

/// Runs one stage to its end.
pub fn run(role: Role, spec: &LoopSpec) -> Result<(), StageError> {
    spec.validate()
        .map_err(|e| StageError::Spec(e.to_string()))?;
    // The same timer slack as the services (SCHED_OTHER: no privileges needed).
    let _rt = trms_ipc::rt::setup(0, -1);
    let mut ctx = Context::new(spec);
    match role {
        Role::Timer => timer(spec),
        Role::Plant => plant(spec, &mut ctx),
        Role::Observer => {
            let mut rx = transport::subscriber(
                spec,
                &mut ctx,
                Hop::Measurement,
                Receiver::Loop,
                message_len(spec, Hop::Measurement),
                true,
            )?;
            let mut tx = transport::publisher(
                spec,
                &mut ctx,
                Hop::Estimate,
                message_len(spec, Hop::Estimate),
            )?;
            let (mut obs, _) = step_functions()?;
            transport::mark_ready(spec, "observer")?;
            relay::<MeasurementV1, EstimateV1>(
                spec,
                role,
                &mut *rx,
                &mut *tx,
                Hop::Measurement,
                |m, now| {
                    let t = now();
                    let e = obs.step(&m.measurement(), None);
                    let dt = now().saturating_sub(t);
                    (EstimateV1::new(m.stamp, &e, dt, 0), dt)
                },
            )
        }
        Role::Controller => {
            let mut rx = transport::subscriber(
                spec,
                &mut ctx,
                Hop::Estimate,
                Receiver::Loop,
                message_len(spec, Hop::Estimate),
                true,
            )?;
            let mut tx = transport::publisher(
                spec,
                &mut ctx,
                Hop::Command,
                message_len(spec, Hop::Command),
            )?;
            let (_, mut ctl) = step_functions()?;
            transport::mark_ready(spec, "controller")?;
            relay::<EstimateV1, CommandV1>(
                spec,
                role,
                &mut *rx,
                &mut *tx,
                Hop::Estimate,
                |e, now| {
                    let t = now();
                    let (r, c) = ctl.step(e.stamp.seq, &e.estimate());
                    let dt = now().saturating_sub(t);
                    (CommandV1::new(e.stamp, &c, &r, dt), dt)
                },
            )
        }
        Role::Passive(i) => passive(spec, &mut ctx, i),
    }
}

fn step_functions() -> Result<
    (
        trms_core::observer::Observer,
        trms_core::control::Controller,
    ),
    StageError,
> {
    let cfg = Config::default();
    let model = cfg.model().map_err(|e| StageError::Core(e.to_string()))?;
    let sc = Scenario::new(ScenarioName::Sine, &model);
    trms_core::sim::build_loop(&cfg, &sc, LawKind::SmdoSmc)
        .map_err(|e| StageError::Core(e.to_string()))
}

fn timer(spec: &LoopSpec) -> Result<(), StageError> {
    // The same rate as the loop (back-to-back runs have no timer: the driver skips it).
    let period = if spec.period_ns() > 0 {
        spec.period_ns()
    } else {
        1_000_000
    };
    let mut rec = Recorder::new(Role::Timer, &[("wake", period)]);
    let ticks = (spec.duration_s * 1e9 / period as f64).round() as u64;
    let t0 = now_ns() + 10_000_000;
    for k in 0..ticks {
        let sched = t0 + k * period;
        sleep_until(sched);
        rec.record("wake", now_ns().saturating_sub(sched));
    }
    rec.count("cycles", ticks);
    rec.write(spec)
}

/// The tick start of the plant under each strategy.
fn start_tick(w: &mut Waiter, sched: u64) {
    match w.kind {
        WaitKind::Block | WaitKind::Hybrid => sleep_until(sched),
        WaitKind::Spin => {
            while now_ns() < sched {
                std::hint::spin_loop();
            }
        }
        WaitKind::Timed => w.timed.sleep_then_spin_until(sched),
    }
}

fn plant(spec: &LoopSpec, ctx: &mut Context) -> Result<(), StageError> {
    let mut rx = transport::subscriber(
        spec,
        ctx,
        Hop::Command,
        Receiver::Loop,
        message_len(spec, Hop::Command),
        true,
    )?;
    let mut tx = transport::publisher(
        spec,
        ctx,
        Hop::Measurement,
        message_len(spec, Hop::Measurement),
    )?;
    let cfg = Config::default();
    let model = cfg.model().map_err(|e| StageError::Core(e.to_string()))?;
    let sc = Scenario::new(ScenarioName::Sine, &model);
    let dt = cfg.loop_.dt();
    let mut sim = Plant::new(
        model,
        &sc.x0,
        sc.faults,
        dt / f64::from(cfg.loop_.plant_substeps),
    );
    let mut sensor = Sensor::new(cfg.sensor);
    let mut waiting: Vec<String> = vec!["observer".into(), "controller".into()];
    waiting.extend((0..spec.extra_subscribers).map(|i| Role::Passive(i).name()));
    transport::await_ready(spec, &waiting, Duration::from_secs(20))?;

    let period = spec.period_ns();
    let b2b = period == 0;
    let deadline = if b2b { 1_000_000_000 } else { period };
    let mut rec = Recorder::new(
        Role::Plant,
        &[
            ("e2e", deadline),
            ("hop_command", deadline),
            ("wake", deadline),
            ("send_measurement", deadline),
        ],
    );
    let mut w = Waiter::new(spec.wait, spec.spin_us);
    w.timed_spin = crate::waiting::timed_spins(3);
    w.timed.lead_quantile = crate::waiting::TICK_LEAD_QUANTILE;
    let ticks = spec.ticks();
    let start = now_ns();
    let end_at = start + (spec.duration_s * 1e9) as u64;
    let t0 = start + 20_000_000;
    let (mut missing, mut late, mut corrupt, mut invalid) = (0u64, 0u64, 0u64, 0u64);
    let mut applied = Axes::splat(0.0);
    let mut k = 0u64;
    let len_c = message_len(spec, Hop::Command);
    while k < ticks {
        let sched = if b2b { now_ns() } else { t0 + k * period };
        if !b2b {
            start_tick(&mut w, sched);
            rec.record("wake", now_ns().saturating_sub(sched));
        }
        let truth = sim.state();
        let m = sensor.measure(&truth, applied);
        let published = now_ns();
        let sample = MeasurementV1::new(
            Stamp {
                seq: k,
                scheduled_ns: sched,
                published_ns: published,
            },
            &m,
            &truth,
            0,
        );
        tx.publish(bytemuck::bytes_of(&sample), wire::fill_byte(k));
        rec.record("send_measurement", now_ns().saturating_sub(published));
        let give_up = sched + deadline.saturating_sub(if b2b { 0 } else { COMMAND_GUARD_NS });
        let mut got: Option<CommandV1> = None;
        let mut received_at = 0;
        let ok = w.wait(&mut *rx, Some(sched), give_up, &mut |msg| {
            let now = now_ns();
            match wire::read::<CommandV1>(msg, len_c) {
                Some(c) if c.stamp.seq == k => {
                    rec.record("e2e", now.saturating_sub(sched));
                    rec.record("hop_command", now.saturating_sub(c.stamp.published_ns));
                    got = Some(c);
                    received_at = now;
                    true
                }
                Some(c) if c.stamp.seq < k => {
                    // A command that missed its tick: recorded, never applied.
                    late += 1;
                    rec.record("e2e", now.saturating_sub(c.stamp.scheduled_ns));
                    false
                }
                Some(_) => false,
                None => {
                    corrupt += 1;
                    false
                }
            }
        })?;
        match got {
            Some(c) if ok => {
                w.learn(sched, c.stamp.published_ns, received_at);
                if c.is_valid() {
                    applied = Axes::new(c.duty[0], c.duty[1]);
                } else {
                    invalid += 1;
                }
            }
            _ => missing += 1,
        }
        sim.advance(applied, dt);
        k += 1;
        if b2b && now_ns() >= end_at {
            break;
        }
    }
    let elapsed_ns = now_ns().saturating_sub(if b2b { start } else { t0 });
    let end = MeasurementV1 {
        stamp: Stamp {
            seq: END_OF_RUN,
            ..Default::default()
        },
        ..Default::default()
    };
    tx.publish(bytemuck::bytes_of(&end), wire::fill_byte(END_OF_RUN));
    let s = tx.stats();
    rec.count("cycles", k);
    rec.count("elapsed_ns", elapsed_ns);
    rec.count("missing", missing);
    rec.count("late", late);
    rec.count("corrupt", corrupt);
    rec.count("invalid", invalid);
    rec.count("fallbacks", w.fallbacks);
    rec.count("sent", s.sent);
    rec.count("send_dropped", s.dropped);
    rec.write(spec)
}

/// Observer and controller: input -> step function -> output, until the end of the run.
fn relay<I: Pod + Stamped, O: Pod>(
    spec: &LoopSpec,
    role: Role,
    rx: &mut dyn Subscribe,
    tx: &mut dyn Publish,
    input: Hop,
    mut step: impl FnMut(&I, &dyn Fn() -> u64) -> (O, u64),
) -> Result<(), StageError> {
    let hop_name: &'static str = match input {
        Hop::Measurement => "hop_measurement",
        Hop::Estimate => "hop_estimate",
        Hop::Command => "hop_command",
    };
    let period = spec.period_ns();
    let d = if period == 0 { 1_000_000_000 } else { period };
    let mut rec = Recorder::new(role, &[(hop_name, d), ("compute", d), ("send", d)]);
    let mut w = Waiter::new(spec.wait, spec.spin_us);
    w.timed_spin = crate::waiting::timed_spins(match input {
        Hop::Measurement => 1,
        Hop::Estimate => 2,
        Hop::Command => 3,
    });
    let len = message_len(spec, input);
    let (mut processed, mut corrupt, mut gaps) = (0u64, 0u64, 0u64);
    let mut last_seq: Option<u64> = None;
    let mut due: Option<u64> = None;
    let mut idle_since = now_ns();
    loop {
        let mut got: Option<I> = None;
        let give_up = now_ns() + 100_000_000;
        w.wait(
            rx,
            due,
            give_up,
            &mut |msg| match wire::read::<I>(msg, len) {
                Some(s) => {
                    got = Some(s);
                    true
                }
                None => {
                    corrupt += 1;
                    false
                }
            },
        )?;
        let Some(input) = got else {
            if now_ns() - idle_since > IDLE_EXIT.as_nanos() as u64 {
                break;
            }
            continue;
        };
        let arrived = now_ns();
        idle_since = arrived;
        let st = input.stamp();
        if st.seq == END_OF_RUN {
            let end = bytemuck::Zeroable::zeroed();
            let mut end: O = end;
            // The stamp is the first field of every sample.
            bytemuck::bytes_of_mut(&mut end)[..8].copy_from_slice(&END_OF_RUN.to_ne_bytes());
            tx.publish(bytemuck::bytes_of(&end), wire::fill_byte(END_OF_RUN));
            break;
        }
        rec.record(hop_name, arrived.saturating_sub(st.published_ns));
        if let Some(l) = last_seq {
            gaps += st.seq.saturating_sub(l + 1);
        }
        last_seq = Some(st.seq);
        if period > 0 {
            w.learn(st.scheduled_ns, st.published_ns, arrived);
            due = Some(st.scheduled_ns + period);
        }
        let (mut out, compute) = step(&input, &now_ns);
        rec.record("compute", compute);
        // Stamp: same tick, this stage's publish time.
        let published = now_ns();
        let stamp = Stamp {
            seq: st.seq,
            scheduled_ns: st.scheduled_ns,
            published_ns: published,
        };
        bytemuck::bytes_of_mut(&mut out)[..std::mem::size_of::<Stamp>()]
            .copy_from_slice(bytemuck::bytes_of(&stamp));
        tx.publish(bytemuck::bytes_of(&out), wire::fill_byte(st.seq));
        rec.record("send", now_ns().saturating_sub(published));
        processed += 1;
    }
    let s = tx.stats();
    rec.count("processed", processed);
    rec.count("corrupt", corrupt);
    rec.count("gaps", gaps);
    rec.count("fallbacks", w.fallbacks);
    rec.count("sent", s.sent);
    rec.count("send_dropped", s.dropped);
    rec.write(spec)
}

/// A passive subscriber of all three topics: drains them once a millisecond, never woken
/// by the publishers, and counts what it got and what it lost.
fn passive(spec: &LoopSpec, ctx: &mut Context, i: usize) -> Result<(), StageError> {
    let mut subs: Vec<(Hop, Box<dyn Subscribe>, usize)> = Vec::new();
    for hop in Hop::ALL {
        let len = message_len(spec, hop);
        let rx = transport::subscriber(spec, ctx, hop, Receiver::Passive(i), len, false)?;
        subs.push((hop, rx, len));
    }
    let role = Role::Passive(i);
    transport::mark_ready(spec, &role.name())?;
    let mut rec = Recorder::new(role, &[]);
    let mut received = [0u64; 3];
    let mut lost = [0u64; 3];
    let mut corrupt = 0u64;
    let mut last: [Option<u64>; 3] = [None; 3];
    let mut ended = [false; 3];
    let hard_end = now_ns() + ((spec.duration_s + 60.0) * 1e9) as u64;
    let mut idle_since = now_ns();
    let mut next = now_ns();
    while !ended.iter().all(|e| *e) && now_ns() < hard_end {
        next += 1_000_000;
        sleep_until(next);
        let mut any = false;
        for (j, (hop, rx, len)) in subs.iter_mut().enumerate() {
            let (hop, len) = (*hop, *len);
            loop {
                let mut seq: Option<u64> = None;
                let got = rx.try_receive(&mut |m: &[u8]| {
                    // The same whole-message check as the loop's stages.
                    seq = match hop {
                        Hop::Measurement => {
                            wire::read::<MeasurementV1>(m, len).map(|s| s.stamp.seq)
                        }
                        Hop::Estimate => wire::read::<EstimateV1>(m, len).map(|s| s.stamp.seq),
                        Hop::Command => wire::read::<CommandV1>(m, len).map(|s| s.stamp.seq),
                    };
                    corrupt += u64::from(seq.is_none());
                })?;
                if !got {
                    break;
                }
                any = true;
                if let Some(s) = seq.take() {
                    if s == END_OF_RUN {
                        ended[j] = true;
                        continue;
                    }
                    received[j] += 1;
                    if let Some(l) = last[j] {
                        lost[j] += s.saturating_sub(l + 1);
                    }
                    last[j] = Some(s);
                }
            }
        }
        if any {
            idle_since = now_ns();
        } else if now_ns() - idle_since > IDLE_EXIT.as_nanos() as u64 {
            break;
        }
    }
    for (j, hop) in Hop::ALL.iter().enumerate() {
        rec.count(&format!("received_{}", hop.name()), received[j]);
        rec.count(&format!("lost_{}", hop.name()), lost[j]);
    }
    rec.count("corrupt", corrupt);
    rec.write(spec)
}
