//! Where the planner's iteration runs: on the loop thread, one unit per tick, or on a worker
//! thread of its own, the whole iteration at once.
//!
//! The result is the same bit for bit either way: an iteration's knots depend only on what
//! [`SolveRunner::begin`] gave it, every iteration runs to its end before the block's end
//! adopts it (the configuration guarantees a block has a tick for each unit, and the worker
//! is waited for if it is late), and an iteration abandoned for a new one is never adopted by
//! either. So the choice is one of cost, not of control: inline, each tick carries one unit
//! (up to several microseconds for a pair of horizon blocks; about half the controller's mean
//! cost); on the worker, a tick carries none and the iteration takes about 0.1 ms of another
//! core's time per block and Gauss-Newton step. Batch runs that already fill every core with simulations (`trms tables`,
//! `robust`, `tune`) keep it inline; the controller service and replay use the worker.
//!
//! The loop never locks and never allocates here. Handing an iteration over is two atomic
//! stores; the wake-up of the parked worker (a futex call, 10 per second by default, which
//! on this VM costs 5-25 us: the other core must be interrupted) waits for
//! [`SolveRunner::wake`], which a loop calls once its output is out, so that the wake-up
//! never delays a command. Adopting an iteration is one atomic load. The loop waits in two cases, in short sleeps
//! after a brief spin so that a real-time loop thread cannot starve the worker: a worker that
//! has not finished when the block ends (it had no CPU for a whole block), and a new iteration
//! begun while the worker is still at the last one (a new segment or a re-start of the plan
//! within the ~0.1 ms the worker needs after a block boundary): the worker then stops after
//! its current unit, a few microseconds if it has a core, longer if it was preempted. A second
//! slot for the next iteration's inputs would remove that second wait; it is rare enough
//! (a few times per run, each ~0.1 % likely) that it has not been built.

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

    /// Wakes the worker for the iteration [`SolveRunner::begin`] handed it, if it is not
    /// awake yet. A loop that never calls this only loses the overlap: a loop that waits for
    /// the worker wakes it first.
    #[inline]
    pub fn wake(&mut self) {
        if let Self::Worker(w) = self {
            w.wake();
        }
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
    /// An iteration was handed over and the worker not yet woken for it.
    wake_pending: bool,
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
            wake_pending: false,
        })
    }

    /// The solve, once the worker has let go of it.
    fn owned(&mut self) -> &mut Solve {
        // A worker that died (a bug: its units do not panic) would never hand back.
        assert!(self.handed_back(), "the planner's worker thread has died");
        // SAFETY: OWNED was loaded with Acquire: the worker has stored it and no longer
        // touches the solve until the loop stores QUEUED (see `Slot`).
        unsafe { &mut *self.slot.solve.get() }
    }

    /// Waits until the worker has let go of the solve (true) or has died (false). Wakes it if
    /// it still sleeps, spins briefly (the worker is about to finish), then yields (a worker
    /// on this core gets it), then sleeps in short steps (a real-time caller yields only to
    /// its own priority, a sleep to everyone).
    fn handed_back(&mut self) -> bool {
        self.wake();
        let mut polls = 0u32;
        while self.slot.state.load(Ordering::Acquire) != OWNED {
            polls += 1;
            if polls < SPIN_POLLS {
                std::hint::spin_loop();
            } else if polls < SPIN_POLLS + YIELD_POLLS {
                thread::yield_now();
            } else if self.thread.as_ref().is_none_or(|t| t.is_finished()) {
                return false;
            } else {
                thread::sleep(Duration::from_micros(20));
            }
        }
        true
    }

    /// The solve, the iteration in progress (if any) stopped where it was.
    fn stopped(&mut self) -> &mut Solve {
        self.slot.cancel.store(true, Ordering::Relaxed);
        assert!(self.handed_back(), "the planner's worker thread has died");
        // Before the next QUEUED (Release): the worker sees it cleared.
        self.slot.cancel.store(false, Ordering::Relaxed);
        self.owned()
    }

    fn begin(&mut self, begin: impl FnOnce(&mut Solve)) {
        begin(self.stopped());
        self.slot.state.store(QUEUED, Ordering::Release);
        self.wake_pending = true;
    }

    fn wake(&mut self) {
        if std::mem::take(&mut self.wake_pending) {
            if let Some(t) = &self.thread {
                t.thread().unpark();
            }
        }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.slot.cancel.store(true, Ordering::Relaxed);
        // A worker that died holds nothing: no second panic here (it would abort the process
        // during the first one's unwinding, skipping the cleanup of everything else).
        if self.handed_back() {
            self.slot.state.store(STOP, Ordering::Release);
        }
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::reference::Segment;

    /// A worker that panics (here: NaN duty limits make the QP's bounds panic) is reported on
    /// the loop's side as a panic there, not a hang, and dropping the runner then neither
    /// hangs nor aborts the process.
    #[test]
    fn a_dead_worker_is_a_panic_not_a_hang_nor_an_abort() {
        let weights = Weights {
            angle: Axes::new(4.0, 1.0),
            duty_rate: Axes::new(4.0, 10.0),
            recovery_duty_rate: Axes::new(4.0, 10.0),
            angle_floor_rad: 0.02,
            duty_floor: 0.05,
            duty_min: Axes::splat(f64::NAN),
            duty_max: Axes::new(0.7, 1.0),
            qp_iterations: 4,
            gauss_newton_steps: 1,
            new_plan_steps: 1,
        };
        let worker = Worker::spawn(Solve::new(0.1), Model::default(), weights).unwrap();
        let mut runner = SolveRunner::Worker(worker);
        let seg = Segment::Hold {
            level_rad: Axes::splat(0.0),
        };
        runner.begin(|s| {
            s.begin(
                [0.0, -0.3, 0.0, 0.0, 0.1, 0.6],
                (Axes::new(0.1, 0.6), Axes::new(0.1, 0.6)),
                [Axes::new(0.1, 0.6); NK],
                (0.0, seg),
                (crate::plan::solve::Load::NONE, false, false),
            )
        });
        let finished = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| runner.finish()));
        assert!(finished.is_err(), "the loop hears of the dead worker");
        drop(runner);
    }
}
