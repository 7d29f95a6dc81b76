//! Where the planner's iteration runs: on the loop thread, one unit per tick, or on a worker
//! thread of its own, the whole iteration at once.
//!
//! The result is the same bit for bit either way: an iteration's knots depend only on what
//! [`SolveRunner::begin`] gave it, every iteration runs to its end before the block's end
//! adopts it (the configuration guarantees a block has a tick for each unit, and the worker
//! is waited for if it is late), and an iteration abandoned for a new one is never adopted by
//! either. So the choice is one of cost, not of control: inline, each tick carries one unit
//! (up to several microseconds for a horizon block; about half the controller's mean cost);
//! on the worker, a tick carries none and the iteration takes about 0.1 ms of another core's
//! time per block. Batch runs that already fill every core with simulations (`trms tables`,
//! `robust`, `tune`) keep it inline; the controller service and replay use the worker.
//!
//! The loop never locks and never allocates here. Handing an iteration over is two atomic
//! stores and a wake-up of the parked worker (one futex call per block, 10 per second by
//! default); adopting it is one atomic load. Only a worker that has not finished when the
//! block ends (it had no CPU for a whole block) makes the loop wait, in short sleeps so that
//! a real-time loop thread cannot starve it.

use super::solve::{Solve, Weights, NK};
use crate::axes::Axes;
use crate::model::Model;
use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::sync::Arc;
use std::thread::{self, JoinHandle};
use std::time::Duration;

/// Runs the planner's iterations.
#[derive(Debug)]
pub enum SolveRunner {
    /// One unit per [`SolveRunner::tick`], on the caller's thread.
    Inline(Box<Solve>),
    /// Whole iterations on a worker thread.
    Worker(Worker),
}

impl SolveRunner {
    pub fn inline(block_s: f64) -> Self {
        Self::Inline(Box::new(Solve::new(block_s)))
    }

    /// Starts an iteration (see [`Solve::begin`]), abandoning the one in progress.
    pub fn begin(&mut self, begin: impl FnOnce(&mut Solve)) {
        match self {
            Self::Inline(s) => begin(s),
            Self::Worker(w) => w.begin(begin),
        }
    }

    /// The loop's share of the work of one tick.
    #[inline]
    pub fn tick(&mut self, model: &Model, weights: &Weights) {
        if let Self::Inline(s) = self {
            s.unit(model, weights);
        }
    }

    /// The knots of the finished iteration; `None` if none has finished since the last
    /// [`SolveRunner::begin`]. Waits for a worker still at it.
    pub fn finish(&mut self) -> Option<[Axes<f64>; NK]> {
        let s = match self {
            Self::Inline(s) => s,
            Self::Worker(w) => w.owned(),
        };
        s.is_ready().then(|| s.result())
    }

    /// Forgets the iteration in progress, as a fresh planner would have none.
    pub fn clear(&mut self, block_s: f64) {
        match self {
            Self::Inline(s) => **s = Solve::new(block_s),
            Self::Worker(w) => *w.stopped() = Solve::new(block_s),
        }
    }
}

/// The slot the loop and the worker hand the iteration through: `solve` belongs to the loop
/// while `state` is [`OWNED`] and to the worker while it is [`QUEUED`].
struct Slot {
    state: AtomicU8,
    /// Set by the loop to make the worker stop the iteration it is running.
    cancel: AtomicBool,
    solve: UnsafeCell<Solve>,
}

// SAFETY: `solve` is only accessed by the side that `state` gives it to: the loop between an
// Acquire load of OWNED and its Release store of QUEUED, the worker between an Acquire load
// of QUEUED and its Release store of OWNED.
unsafe impl Sync for Slot {}

/// Polls of [`Worker::owned`]'s spinning and yielding phases: a few microseconds each,
/// enough for the end of an iteration when loop and worker run side by side (replay, batch).
const SPIN_POLLS: u32 = 2_000;
const YIELD_POLLS: u32 = 200;

const OWNED: u8 = 0;
const QUEUED: u8 = 1;
const STOP: u8 = 2;

/// A worker thread that runs whole iterations.
pub struct Worker {
    slot: Arc<Slot>,
    thread: Option<JoinHandle<()>>,
}

impl std::fmt::Debug for Worker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Worker")
            .field("state", &self.slot.state.load(Ordering::Relaxed))
            .finish()
    }
}

impl Worker {
    /// Spawns the worker (named `trms-plan`), taking over `solve` and finishing its iteration
    /// if one is in progress. The thread inherits the caller's scheduling: spawn it before a
    /// loop thread makes itself real-time.
    pub fn spawn(solve: Solve, model: Model, weights: Weights) -> std::io::Result<Self> {
        let state = if solve.is_ready() { OWNED } else { QUEUED };
        let slot = Arc::new(Slot {
            state: AtomicU8::new(state),
            cancel: AtomicBool::new(false),
            solve: UnsafeCell::new(solve),
        });
        let theirs = Arc::clone(&slot);
        let thread = thread::Builder::new()
            .name("trms-plan".into())
            .spawn(move || work(&theirs, &model, &weights))?;
        Ok(Self {
            slot,
            thread: Some(thread),
        })
    }

    /// The solve, once the worker has let go of it. Waits by spinning briefly (the worker
    /// is about to finish), then by yielding (a worker on this core gets it), then in short
    /// sleeps (a real-time caller yields only to its own priority, a sleep to everyone).
    fn owned(&mut self) -> &mut Solve {
        let mut polls = 0u32;
        while self.slot.state.load(Ordering::Acquire) != OWNED {
            polls += 1;
            if polls < SPIN_POLLS {
                std::hint::spin_loop();
            } else if polls < SPIN_POLLS + YIELD_POLLS {
                thread::yield_now();
            } else {
                // A worker that died (a bug: its units do not panic) would never hand back.
                let dead = self.thread.as_ref().is_none_or(|t| t.is_finished());
                assert!(!dead, "the planner's worker thread has died");
                thread::sleep(Duration::from_micros(20));
            }
        }
        // SAFETY: OWNED was loaded with Acquire: the worker has stored it and no longer
        // touches the solve until the loop stores QUEUED (see `Slot`).
        unsafe { &mut *self.slot.solve.get() }
    }

    /// The solve, the iteration in progress (if any) stopped where it was.
    fn stopped(&mut self) -> &mut Solve {
        self.slot.cancel.store(true, Ordering::Relaxed);
        self.owned();
        self.slot.cancel.store(false, Ordering::Relaxed);
        // SAFETY: as in `owned`; the store above is before the next QUEUED (Release).
        unsafe { &mut *self.slot.solve.get() }
    }

    fn begin(&mut self, begin: impl FnOnce(&mut Solve)) {
        begin(self.stopped());
        self.slot.state.store(QUEUED, Ordering::Release);
        if let Some(t) = &self.thread {
            t.thread().unpark();
        }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.stopped();
        self.slot.state.store(STOP, Ordering::Release);
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
            // A worker that panicked has nothing left to clean up.
            let _ = t.join();
        }
    }
}

fn work(slot: &Slot, model: &Model, weights: &Weights) {
    loop {
        match slot.state.load(Ordering::Acquire) {
            QUEUED => {
                // SAFETY: QUEUED was loaded with Acquire: the loop has handed the solve over
                // and does not touch it until this thread stores OWNED (see `Slot`).
                let solve = unsafe { &mut *slot.solve.get() };
                // Unit by unit, so that a new iteration cancels this one within a unit.
                while !slot.cancel.load(Ordering::Relaxed) {
                    if !solve.unit(model, weights) {
                        break;
                    }
                }
                slot.state.store(OWNED, Ordering::Release);
            }
            STOP => return,
            // Woken by `begin` (or spuriously: the state says which).
            _ => thread::park(),
        }
    }
}
