//! What a restarted plant resumes from.
//!
//! A rig does not forget where its beam is when the I/O process dies: the physics goes on,
//! and the drive's output watchdog drops the rotors to zero. The simulated rig does the same:
//! the loop publishes its state every tick into a seqlock (atomics only: no lock, no syscall,
//! no allocation), a non-real-time thread writes it to `plant.checkpoint.json` in the log
//! directory every [`EVERY`], and a plant started while a fresh checkpoint of the same
//! instance exists continues from it: the beam state advanced with rotors off over the
//! outage, the tick count on the original schedule, the fault counters carried over, and the
//! safe state held until fresh commands arrive. A clean exit removes the file, so the next
//! run starts from the scenario's initial state.
//!
//! Limits: the state is up to [`EVERY`] old when the process dies (those last ticks are
//! replayed with rotors off); realtime mode only (lockstep has no wall-clock outage to skip,
//! and `trms run` ends a lockstep run when its plant dies).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
pub use trms_contract::checkpoint::{load, path, Checkpoint, Counters};
use trms_contract::summary::Episode;
pub use trms_contract::summary::Resumed;
use trms_core::gate::{GateCounters, SafeCause};
use trms_core::model::RateState;

/// How often the checkpoint file is rewritten.
pub const EVERY: Duration = Duration::from_millis(10);

const N: usize = 6 + 8 + 2;

/// Episode changes the checkpoint thread may lag behind by (it drains every [`EVERY`]).
const EVENTS: usize = 256;

/// Seqlock: the loop is the only writer; the checkpoint thread retries a torn read. The
/// episode ring is single-producer (the loop), single-consumer (the thread).
#[derive(Default)]
struct Shared {
    seq: AtomicU64,
    vals: [AtomicU64; N],
    stop: AtomicBool,
    events: Vec<[AtomicU64; 6]>,
    head: AtomicU64,
    dropped: AtomicU64,
}

fn cause_code(c: SafeCause) -> u64 {
    match c {
        SafeCause::Commands => 0,
        SafeCause::SensorRead => 1,
        SafeCause::ActuatorWrite => 2,
        SafeCause::Restart => 3,
    }
}

fn cause_of(x: u64) -> SafeCause {
    match x {
        1 => SafeCause::SensorRead,
        2 => SafeCause::ActuatorWrite,
        3 => SafeCause::Restart,
        _ => SafeCause::Commands,
    }
}

/// The loop's side: [`Writer::publish`] costs a few dozen relaxed stores.
pub struct Writer {
    shared: Arc<Shared>,
    thread: Option<std::thread::JoinHandle<()>>,
    file: PathBuf,
}

impl Writer {
    /// Starts the checkpoint thread. Call before the real-time setup, so that the thread
    /// stays SCHED_OTHER.
    pub fn start(
        log_dir: &str,
        instance: &str,
        t0_ns: u64,
        period_ns: u64,
        resumes: Vec<Resumed>,
        episodes: Vec<Episode>,
    ) -> Self {
        let shared = Arc::new(Shared {
            events: (0..EVENTS).map(|_| Default::default()).collect(),
            ..Default::default()
        });
        let file = path(log_dir);
        let (s, f, inst) = (shared.clone(), file.clone(), instance.to_string());
        let run = RunStatic {
            instance: inst,
            t0_ns,
            period_ns,
            resumes,
        };
        let thread = std::thread::Builder::new()
            .name("checkpoint".into())
            .spawn(move || persist(&s, &f, &run, episodes))
            .ok();
        Self {
            shared,
            thread,
            file,
        }
    }

    /// Publishes the state at the start of tick `next_k` and the counters so far.
    #[inline]
    pub fn publish(&self, next_k: u64, x: &RateState, c: &Counters, now_ns: u64) {
        let s = &self.shared;
        let v = [
            x.angle.h, x.angle.v, x.rate.h, x.rate.v, x.rotor.h, x.rotor.v,
        ];
        let g = &c.gate;
        let u = [
            c.ticks,
            g.applied,
            g.missing,
            g.stale,
            g.invalid,
            g.safe_entries,
            g.max_detection,
            g.invalid_applied,
            next_k,
            now_ns,
        ];
        let q = s.seq.load(Ordering::Relaxed);
        s.seq.store(q + 1, Ordering::Relaxed);
        std::sync::atomic::fence(Ordering::Release);
        for (slot, x) in s.vals.iter().zip(v.iter().map(|f| f.to_bits()).chain(u)) {
            slot.store(x, Ordering::Relaxed);
        }
        s.seq.store(q + 2, Ordering::Release);
    }

    /// Episode `index` of the run (counting from the run's first) is now `e`: a few relaxed
    /// stores into the ring; a full ring (the thread stalled) drops the change and counts it.
    #[inline]
    pub fn episode(&self, index: usize, e: &Episode) {
        let s = &self.shared;
        let h = s.head.load(Ordering::Relaxed);
        let slot = &s.events[(h % EVENTS as u64) as usize];
        let w = [
            index as u64,
            e.last_valid_tick,
            e.entry_tick,
            u64::from(e.detection_ticks),
            e.exit_tick.unwrap_or(u64::MAX),
            cause_code(e.cause),
        ];
        for (a, v) in slot.iter().zip(w) {
            a.store(v, Ordering::Relaxed);
        }
        // Release: the thread that sees the new head sees the slot.
        s.head.store(h + 1, Ordering::Release);
    }

    /// A clean end: the next start is a fresh run, not a resume.
    pub fn finish(mut self) {
        self.stop_thread();
        let _ = std::fs::remove_file(&self.file);
    }

    fn stop_thread(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Writer {
    fn drop(&mut self) {
        self.stop_thread();
    }
}

fn read(s: &Shared) -> Option<[u64; N]> {
    for _ in 0..100 {
        let a = s.seq.load(Ordering::Acquire);
        if a % 2 == 1 {
            std::hint::spin_loop();
            continue;
        }
        let mut out = [0u64; N];
        for (o, v) in out.iter_mut().zip(&s.vals) {
            *o = v.load(Ordering::Relaxed);
        }
        std::sync::atomic::fence(Ordering::Acquire);
        if a > 0 && s.seq.load(Ordering::Relaxed) == a {
            return Some(out);
        }
    }
    None
}

/// What does not change during a plant process's life.
struct RunStatic {
    instance: String,
    t0_ns: u64,
    period_ns: u64,
    resumes: Vec<Resumed>,
}

/// Takes the episode changes the loop pushed since `tail` into `episodes`.
fn drain_events(s: &Shared, tail: &mut u64, episodes: &mut Vec<Episode>) {
    let head = s.head.load(Ordering::Acquire);
    if head - *tail > EVENTS as u64 {
        // Overrun: the oldest changes were overwritten (a later change of the same episode
        // repairs it; a lost entry stays lost, and counted).
        s.dropped
            .fetch_add(head - *tail - EVENTS as u64, Ordering::Relaxed);
        *tail = head - EVENTS as u64;
    }
    while *tail < head {
        let w: Vec<u64> = s.events[(*tail % EVENTS as u64) as usize]
            .iter()
            .map(|a| a.load(Ordering::Relaxed))
            .collect();
        let e = Episode {
            last_valid_tick: w[1],
            entry_tick: w[2],
            detection_ticks: w[3] as u32,
            exit_tick: (w[4] != u64::MAX).then_some(w[4]),
            cause: cause_of(w[5]),
        };
        let i = w[0] as usize;
        if i < episodes.len() {
            episodes[i] = e;
        } else if i == episodes.len() {
            episodes.push(e);
        }
        *tail += 1;
    }
}

fn persist(s: &Shared, file: &Path, run: &RunStatic, mut episodes: Vec<Episode>) {
    let tmp = file.with_extension("json.tmp");
    let mut last_seq = 0;
    let mut tail = 0u64;
    while !s.stop.load(Ordering::Relaxed) {
        std::thread::sleep(EVERY);
        drain_events(s, &mut tail, &mut episodes);
        let q = s.seq.load(Ordering::Acquire);
        if q == last_seq {
            continue;
        }
        let Some(v) = read(s) else { continue };
        last_seq = q;
        let f = |i: usize| f64::from_bits(v[i]);
        let c = Checkpoint {
            instance: run.instance.clone(),
            t0_ns: run.t0_ns,
            period_ns: run.period_ns,
            angle: [f(0), f(1)],
            rate: [f(2), f(3)],
            rotor: [f(4), f(5)],
            counters: Counters {
                ticks: v[6],
                gate: GateCounters {
                    applied: v[7],
                    missing: v[8],
                    stale: v[9],
                    invalid: v[10],
                    safe_entries: v[11],
                    max_detection: v[12],
                    invalid_applied: v[13],
                },
            },
            next_k: v[14],
            captured_ns: v[15],
            resumes: run.resumes.clone(),
            episodes: episodes.clone(),
        };
        // Write then rename: a crash mid-write never leaves a torn checkpoint.
        if let Ok(text) = serde_json::to_vec(&c) {
            if std::fs::write(&tmp, text).is_ok() {
                let _ = std::fs::rename(&tmp, file);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trms_core::Axes;

    #[test]
    fn a_published_state_is_persisted_and_loaded_back() {
        let dir = std::env::temp_dir().join(format!("trms-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let d = dir.to_str().unwrap();
        let r = vec![Resumed {
            from_tick: 5,
            at_tick: 60,
        }];
        let w = Writer::start(d, "inst", 1000, 1_000_000, r.clone(), Vec::new());
        let e = Episode {
            last_valid_tick: 10,
            entry_tick: 13,
            detection_ticks: 3,
            exit_tick: None,
            cause: SafeCause::Commands,
        };
        w.episode(0, &e);
        w.episode(
            0,
            &Episode {
                exit_tick: Some(20),
                ..e
            },
        );
        w.episode(
            1,
            &Episode {
                cause: SafeCause::SensorRead,
                ..e
            },
        );
        let x = RateState {
            angle: Axes::new(0.5, -0.25),
            rate: Axes::new(0.1, 0.2),
            rotor: Axes::new(3.0, 4.0),
        };
        let c = Counters {
            ticks: 77,
            gate: GateCounters {
                missing: 3,
                ..Default::default()
            },
        };
        w.publish(78, &x, &c, 5_000);
        std::thread::sleep(EVERY * 4);
        let back = load(d, "inst", 1_000_000, 6_000).expect("checkpoint written");
        assert_eq!(back.next_k, 78);
        assert_eq!(back.state(), x);
        assert_eq!(back.counters, c);
        assert_eq!(back.resumes, r);
        assert_eq!(back.episodes.len(), 2);
        assert_eq!(
            back.episodes[0].exit_tick,
            Some(20),
            "the later change wins"
        );
        assert_eq!(back.episodes[1].cause, SafeCause::SensorRead);
        assert!(
            load(d, "other", 1_000_000, 6_000).is_none(),
            "another instance's"
        );
        assert!(
            load(d, "inst", 2_000_000, 6_000).is_none(),
            "another rate's"
        );
        assert!(
            load(d, "inst", 1_000_000, 5_000 + 31_000_000_000).is_none(),
            "too old"
        );
        w.finish();
        assert!(
            load(d, "inst", 1_000_000, 6_000).is_none(),
            "removed at a clean end"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }
}
