//! The loop every downstream stage (observer, controller) runs: wait for input by the
//! configured strategy, take each sample in order, stop at the plant's end-of-run marker or on
//! SIGINT/SIGTERM, give up when upstream is silent, record the hop latency, and flag gaps
//! after which the stage's step functions must start again.

use crate::cli::{exit, stopped};
use crate::ports::{wait_input, Rx};
use crate::samples::{Stamp, END_OF_RUN};
use crate::stack::StackSection;
use crate::timing::{now_ns, Latency};
use iceoryx2::prelude::ZeroCopySend;
use std::fmt::Debug;
use std::sync::atomic::AtomicBool;
use std::time::Duration;

/// A jump in the input's seq larger than this re-initialises the step functions.
pub const GAP_RESTART_TICKS: u64 = 50;
/// How long upstream may stay silent before the stage gives up (exit code 4).
pub const UPSTREAM_TIMEOUT: Duration = Duration::from_secs(5);

/// Samples that carry a [`Stamp`].
pub trait Stamped {
    fn stamp(&self) -> Stamp;
}

/// How the stage ended, and what it saw.
pub struct StageEnd {
    pub code: i32,
    pub gap_restarts: u64,
}

/// How a stage is told to stop (SIGINT/SIGTERM) and tells its supervisor it is alive.
pub struct Lifecycle<'a> {
    pub stop: &'a AtomicBool,
    pub heartbeat: &'a crate::notify::Heartbeat,
}

/// Runs the stage until the end of the run. `on_sample(sample, after_gap)` handles one
/// input; `on_end(marker)` forwards the end-of-run marker downstream.
pub fn run_stage<T: Debug + ZeroCopySend + Copy + Stamped + 'static>(
    rx: &Rx<T>,
    stack: &StackSection,
    life: Lifecycle<'_>,
    input: &str,
    hop: &mut Latency,
    mut on_sample: impl FnMut(&T, bool),
    mut on_end: impl FnMut(&T),
) -> StageEnd {
    let mut last_input = now_ns();
    let mut last_seq: Option<u64> = None;
    let mut gap_restarts = 0;
    let (stop, hb) = (life.stop, life.heartbeat);
    while !stopped(stop) {
        wait_input(rx, stack.wait, stack.spin_us, Duration::from_millis(100));
        hb.alive();
        let mut any = false;
        while let Ok(Some(s)) = rx.0.receive() {
            any = true;
            let x = *s.payload();
            let t_rx = now_ns();
            let st = x.stamp();
            if st.seq == END_OF_RUN {
                on_end(&x);
                return StageEnd {
                    code: exit::OK,
                    gap_restarts,
                };
            }
            // A gap upstream (a restart, a long stall): start again from this sample
            // (bumpless) instead of integrating across the hole.
            let gap = last_seq.is_some_and(|l| st.seq > l + GAP_RESTART_TICKS);
            gap_restarts += u64::from(gap);
            last_seq = Some(st.seq);
            hop.record(t_rx.saturating_sub(st.published_ns));
            on_sample(&x, gap);
            hb.progress();
        }
        if any {
            last_input = now_ns();
        } else if now_ns() - last_input > UPSTREAM_TIMEOUT.as_nanos() as u64 {
            eprintln!("error: no {input} for {UPSTREAM_TIMEOUT:?}");
            return StageEnd {
                code: exit::UPSTREAM_TIMEOUT,
                gap_restarts,
            };
        }
    }
    StageEnd {
        code: exit::OK,
        gap_restarts,
    }
}
