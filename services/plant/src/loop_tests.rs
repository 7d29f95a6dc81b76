//! The real [`PlantLoop`] driving a [`ComediRig`] over the scripted board: a failing read or
//! write puts the gate in its safe state in that very tick, the rotors ramp to zero, and
//! every way out leaves them at zero. The controller is a stand-in that answers each
//! published measurement with a fixed command (as the real one answers measurement k with
//! command k), so a tick without a measurement also goes without a command.

use crate::ticks::{Life, PlantLoop, Schedule, Stats};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use trms_contract::rig::RigSection;
use trms_contract::samples::{CommandV2, MeasurementV2, Stamp};
use trms_contract::stack::{Mode, StackConfig, StackSection, Transport, Wait};
use trms_contract::summary::{Episode, SendStats};
use trms_contract::topic::ServiceId;
use trms_core::gate::{Gate, GateConfig, SafeCause};
use trms_plant::rig::fake::{FakeDaq, Script, Seen, Window};
use trms_plant::rig::ComediRig;
use trms_runtime::health::HealthReporter;
use trms_runtime::heartbeat::Heartbeat;
use trms_runtime::transport::{Endpoint, Msg, Ports, Publish, Subscribe, TransportError};
use trms_runtime::waiter::{Position, Waiter};

/// Published measurements, shared with the stand-in controller.
type Published = Arc<Mutex<Vec<MeasurementV2>>>;

struct Tx(Published);

impl Publish<MeasurementV2> for Tx {
    fn publish(&mut self, m: &MeasurementV2) {
        self.0.lock().unwrap().push(*m);
    }
    fn publish_reliably(&mut self, m: &MeasurementV2, _within: std::time::Duration) {
        self.publish(m);
    }
    fn stats(&self) -> SendStats {
        SendStats::default()
    }
}

/// Answers measurement k with command k (duty `duty`), once.
struct Controller {
    seen: Published,
    answered: usize,
    duty: [f64; 2],
}

impl Subscribe<CommandV2> for Controller {
    fn try_receive(&mut self) -> Result<Option<Msg<CommandV2>>, TransportError> {
        let m = self.seen.lock().unwrap();
        let Some(last) = m.get(self.answered) else {
            return Ok(None);
        };
        self.answered += 1;
        if last.stamp.seq == trms_contract::END_OF_RUN {
            return Ok(None);
        }
        Ok(Some(Msg::Whole(CommandV2 {
            stamp: Stamp {
                seq: last.stamp.seq,
                ..Default::default()
            },
            duty: self.duty,
            flags: trms_contract::samples::FLAG_CONTROLLER,
            ..Default::default()
        })))
    }
    fn receive_blocking(
        &mut self,
        timeout: Duration,
    ) -> Result<Option<Msg<CommandV2>>, TransportError> {
        let m = self.try_receive()?;
        if m.is_none() {
            std::thread::sleep(timeout.min(Duration::from_micros(50)));
        }
        Ok(m)
    }
}

/// The default map (yaw, pitch on AI 0/1; tail on AO 1, main on AO 0; 0-10 V, 5 V = 0).
const ZERO: u32 = 2048;

fn run_loop(
    script: Script,
    last: u64,
) -> (PlantLoop<ComediRig<FakeDaq>>, Published, Arc<Mutex<Seen>>) {
    let daq = FakeDaq::new(script);
    let seen = daq.seen();
    let rig = ComediRig::open(daq, &RigSection::default(), 1e-3).expect("the map fits");
    let published: Published = Arc::default();
    let mut cfg = StackConfig::default();
    cfg.stack.transport = Transport::Uds;
    cfg.stack.instance = format!("rigloop{}", std::process::id());
    let dir = std::env::temp_dir().join(&cfg.stack.instance);
    cfg.stack.socket_dir = dir.display().to_string();
    let ports = Ports::open(&cfg, Endpoint::Service(ServiceId::Plant)).unwrap();
    let mut health = HealthReporter::new(&ports, ServiceId::Plant).unwrap();
    let s = &cfg.stack;
    let mut lp = PlantLoop {
        gate: Gate::new(GateConfig {
            max_missed: s.max_missed_commands,
            ramp_out_per_tick: s.safe_ramp_per_s * 1e-3,
            ramp_down_per_tick: s.safe_ramp_down_per_s * 1e-3,
        }),
        rig,
        tx: Box::new(Tx(published.clone())),
        rx: Box::new(Controller {
            seen: published.clone(),
            answered: 0,
            duty: [0.02, 0.03],
        }),
        tick_wait: Waiter::new(Wait::Block, 0, Position::TickStart),
        command_wait: Waiter::new(Wait::Block, 0, Position::Command),
        schedule: Schedule {
            mode: Mode::Lockstep,
            t0_ns: 0,
            period_ns: 1_000_000,
            first: 0,
            last,
            lockstep_timeout_ns: 2_000_000,
        },
        stats: Stats::new(&s.deadlines_us, Vec::new()),
        dt: 1e-3,
    };
    let stop = AtomicBool::new(false);
    let hb = Heartbeat::start();
    lp.run(Life {
        stop: &stop,
        heartbeat: &hb,
        health: &mut health,
        checkpoint: None,
        base_ticks: 0,
    })
    .unwrap();
    lp.finish();
    drop(ports);
    let _ = std::fs::remove_dir_all(dir);
    (lp, published, seen)
}

fn episode(lp: &PlantLoop<ComediRig<FakeDaq>>, cause: SafeCause) -> Episode {
    *lp.stats
        .episodes
        .iter()
        .find(|e| e.cause == cause)
        .unwrap_or_else(|| panic!("no {cause:?} episode: {:?}", lp.stats.episodes))
}

#[test]
fn failing_reads_and_writes_of_the_board_put_the_loop_in_its_safe_state_in_that_tick() {
    let (lp, published, seen) = run_loop(
        Script {
            // Yaw (AI 0) reads 100..130 fail; main-rotor (AO 0) writes of ticks 200..210
            // (write 0 is the zero when the board opens, tick k writes k + 1).
            read_failures: vec![Window {
                subdevice: 0,
                channel: 0,
                from: 100,
                until: 130,
            }],
            write_failures: vec![Window {
                subdevice: 1,
                channel: 0,
                from: 201,
                until: 211,
            }],
            ..Default::default()
        },
        400,
    );
    assert_eq!(lp.stats.io_read_failures, 30);
    assert_eq!(lp.stats.io_write_failures, 10);
    let r = episode(&lp, SafeCause::SensorRead);
    assert_eq!((r.entry_tick, r.detection_ticks), (100, 0), "{r:?}");
    assert!(r.exit_tick.is_some_and(|x| x > 130 && x < 140), "{r:?}");
    let w = episode(&lp, SafeCause::ActuatorWrite);
    assert_eq!(w.entry_tick, 200, "{w:?}");
    assert!(w.exit_tick.is_some_and(|x| x > 210 && x < 220), "{w:?}");
    assert_eq!(lp.gate.counters().invalid_applied, 0);
    // No measurement for an unread tick; the scaled angle of the others: code 2048 of
    // 0..4095 over +-10 V is 0.00244 V, times pi/10 rad/V.
    let m = published.lock().unwrap();
    assert!(!m.iter().any(|x| (100..130).contains(&x.stamp.seq)));
    let v = -10.0 + 2048.0 / 4095.0 * 20.0;
    assert_eq!(m[0].angle, [std::f64::consts::PI / 10.0 * v; 2]);
    assert!(m[0].truth_angle[0].is_nan(), "hardware has no truth");
    // Each measurement carries the e2e of the command taken for the tick before it: none
    // before the first, none after a tick without a measurement (so without a command), and
    // together what the plant's own histogram counted but command 99's, taken at tick 100,
    // whose measurement was not read (never a stale one later).
    let carried = |k: u64| m.iter().find(|x| x.stamp.seq == k).unwrap().command_e2e_ns;
    assert_eq!((carried(0), carried(130)), (0, 0));
    assert!((1..100).chain(131..400).all(|k| carried(k) > 0));
    let with_e2e = m.iter().filter(|x| x.command_e2e_ns > 0).count() as u64;
    assert_eq!(with_e2e + 1, lp.stats.e2e.summary().count);
    // In the safe state the duties written ramp to zero at the configured slew.
    let s = seen.lock().unwrap();
    let main: Vec<u32> = s
        .writes
        .iter()
        .filter(|(a, _)| (a.subdevice, a.channel) == (1, 0))
        .map(|(_, c)| *c)
        .collect();
    // writes[0] is the zero at open; writes[k + 1] is tick k's.
    assert_eq!(main[0], ZERO);
    let code = |duty: f64| ((5.0 + 5.0 * duty) / 10.0 * 4095.0 + 0.5).floor() as u32;
    assert_eq!(main[50 + 1], code(0.03), "a command in force");
    assert_eq!(
        main[100 + 1],
        code(0.03),
        "the duty of the failing tick was decided before"
    );
    // From the entry on, one slew step a tick until the reads work again (tick 130).
    let per_tick = StackSection::default().safe_ramp_down_per_s * 1e-3;
    for j in 0..30 {
        let want = code((0.03 - j as f64 * per_tick).max(0.0));
        assert!(
            main[100 + j + 1].abs_diff(want) <= 1,
            "tick {}: code {} against {want} on the ramp",
            100 + j,
            main[100 + j + 1]
        );
    }
    // The last write of both rotors is zero (the loop's finish).
    assert_eq!(s.last_write(1, 0), Some(ZERO));
    assert_eq!(s.last_write(1, 1), Some(ZERO));
    assert_eq!(*s.reads.get(&(0, 0)).unwrap(), 401, "one yaw read per tick");
}

fn writes_after_open(seen: &Arc<Mutex<Seen>>) -> Vec<u32> {
    seen.lock()
        .unwrap()
        .writes
        .iter()
        .map(|(_, c)| *c)
        .collect()
}

#[test]
fn dropping_the_rig_or_panicking_with_it_sets_the_rotors_to_zero() {
    use trms_plant::rig::Rig;
    let duty = trms_core::Axes::new(0.5, -0.5);
    // Dropped (an error return of the plant's main).
    let daq = FakeDaq::new(Script::default());
    let seen = daq.seen();
    let mut rig = ComediRig::open(daq, &RigSection::default(), 1e-3).unwrap();
    rig.write(0, duty).unwrap();
    assert_ne!(seen.lock().unwrap().last_write(1, 0), Some(ZERO));
    drop(rig);
    let w = writes_after_open(&seen);
    assert_eq!(w[w.len() - 2..], [ZERO, ZERO], "{w:?}");
    // A panic unwinds through the rig's drop.
    let daq = FakeDaq::new(Script::default());
    let seen = daq.seen();
    let r = std::panic::catch_unwind(move || {
        let mut rig = ComediRig::open(daq, &RigSection::default(), 1e-3).unwrap();
        rig.write(0, duty).unwrap();
        panic!("a bug in the loop");
    });
    assert!(r.is_err());
    let s = seen.lock().unwrap();
    assert_eq!(
        (s.last_write(1, 0), s.last_write(1, 1)),
        (Some(ZERO), Some(ZERO))
    );
}
