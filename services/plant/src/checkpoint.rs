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

use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
pub use trms_contract::summary::Resumed;
use trms_core::gate::GateCounters;
use trms_core::model::RateState;
use trms_core::Axes;

/// How often the checkpoint file is rewritten.
pub const EVERY: Duration = Duration::from_millis(20);
/// A checkpoint older than this is from another run (or a long-dead one): ignored.
pub const MAX_AGE: Duration = Duration::from_secs(30);

/// The run's counters that survive a restart.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Counters {
    pub ticks: u64,
    pub gate: GateCounters,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Checkpoint {
    pub instance: String,
    /// Schedule of tick 0 and the period, ns (monotonic clock).
    pub t0_ns: u64,
    pub period_ns: u64,
    /// The next tick to run and the true state at its start.
    pub next_k: u64,
    pub angle: [f64; 2],
    pub rate: [f64; 2],
    pub rotor: [f64; 2],
    pub counters: Counters,
    /// When this was captured, monotonic ns.
    pub captured_ns: u64,
    /// Every restart of this run so far.
    pub resumes: Vec<Resumed>,
}

impl Checkpoint {
    pub fn state(&self) -> RateState {
        RateState {
            angle: Axes::new(self.angle[0], self.angle[1]),
            rate: Axes::new(self.rate[0], self.rate[1]),
            rotor: Axes::new(self.rotor[0], self.rotor[1]),
        }
    }
}

pub fn path(log_dir: &str) -> PathBuf {
    Path::new(log_dir).join("plant.checkpoint.json")
}

/// The checkpoint to resume from, if there is a fresh one of this instance and period.
pub fn load(log_dir: &str, instance: &str, period_ns: u64, now_ns: u64) -> Option<Checkpoint> {
    let text = std::fs::read_to_string(path(log_dir)).ok()?;
    let c: Checkpoint = serde_json::from_str(&text).ok()?;
    let fresh = c.captured_ns <= now_ns && now_ns - c.captured_ns < MAX_AGE.as_nanos() as u64;
    (fresh && c.instance == instance && c.period_ns == period_ns).then_some(c)
}

const N: usize = 6 + 8 + 2;

/// Seqlock: the loop is the only writer; the checkpoint thread retries a torn read.
#[derive(Default)]
struct Shared {
    seq: AtomicU64,
    vals: [AtomicU64; N],
    stop: AtomicBool,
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
    ) -> Self {
        let shared = Arc::new(Shared::default());
        let file = path(log_dir);
        let (s, f, inst) = (shared.clone(), file.clone(), instance.to_string());
        let thread = std::thread::Builder::new()
            .name("checkpoint".into())
            .spawn(move || persist(&s, &f, &inst, t0_ns, period_ns, &resumes))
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

fn persist(
    s: &Shared,
    file: &Path,
    instance: &str,
    t0_ns: u64,
    period_ns: u64,
    resumes: &[Resumed],
) {
    let tmp = file.with_extension("json.tmp");
    let mut last_seq = 0;
    while !s.stop.load(Ordering::Relaxed) {
        std::thread::sleep(EVERY);
        let q = s.seq.load(Ordering::Acquire);
        if q == last_seq {
            continue;
        }
        let Some(v) = read(s) else { continue };
        last_seq = q;
        let f = |i: usize| f64::from_bits(v[i]);
        let c = Checkpoint {
            instance: instance.to_string(),
            t0_ns,
            period_ns,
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
            resumes: resumes.to_vec(),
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

    #[test]
    fn a_published_state_is_persisted_and_loaded_back() {
        let dir = std::env::temp_dir().join(format!("trms-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let d = dir.to_str().unwrap();
        let r = vec![Resumed {
            from_tick: 5,
            at_tick: 60,
        }];
        let w = Writer::start(d, "inst", 1000, 1_000_000, r.clone());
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
