//! Samples exchanged between the processes. Each carries the tick's sequence number, the
//! tick's scheduled time and its own publish time (both on the monotonic clock, ns), and a
//! version in its iceoryx2 type name, so that services built from different versions refuse
//! to connect instead of misreading each other's bytes.
//!
//! The samples are plain `#[repr(C)]` data without padding ([`bytemuck::Pod`]): the socket
//! transports and the binary log see them as bytes through `bytemuck` only, and a field added
//! with padding fails to compile.

use crate::topic::{ServiceId, Topic};
use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;
use trms_core::control::Command;
use trms_core::model::RateState;
use trms_core::observer::Estimate;
use trms_core::plant::Measurement;
use trms_core::reference::RefSample;
use trms_core::Axes;

/// `seq` value of the plant's last sample: downstream services stop when they see it.
pub const END_OF_RUN: u64 = u64::MAX;

/// Timing header common to all samples.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
pub struct Stamp {
    /// Tick index k.
    pub seq: u64,
    /// Scheduled time of tick k: t0 + k T, monotonic ns.
    pub scheduled_ns: u64,
    /// When this sample was published, monotonic ns.
    pub published_ns: u64,
}

impl Stamp {
    pub fn is_end_of_run(&self) -> bool {
        self.seq == END_OF_RUN
    }
}

/// What every sample type offers the transports, the stage loop and the log: its topic and
/// its stamp, through one accessor (never through byte offsets).
pub trait Sample:
    Pod + ZeroCopySend + Default + std::fmt::Debug + PartialEq + Copy + Send + 'static
{
    const TOPIC: Topic;
    fn stamp(&self) -> &Stamp;
    fn stamp_mut(&mut self) -> &mut Stamp;

    /// The end-of-run marker of this topic (all other fields zero).
    fn end_of_run(scheduled_ns: u64, published_ns: u64) -> Self {
        let mut s = Self::zeroed();
        *s.stamp_mut() = Stamp {
            seq: END_OF_RUN,
            scheduled_ns,
            published_ns,
        };
        s
    }
}

fn a(x: Axes<f64>) -> [f64; 2] {
    [x.h, x.v]
}
fn x(a: [f64; 2]) -> Axes<f64> {
    Axes::new(a[0], a[1])
}

/// The size of `trms::MeasurementV1`, which old logs hold: [`MeasurementV2`] up to its
/// `command_e2e_ns`.
pub const MEASUREMENT_V1_LEN: usize = 128;

/// What the plant reports at tick k.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("trms::MeasurementV2")]
pub struct MeasurementV2 {
    pub stamp: Stamp,
    /// Measured angles, rad (yaw, pitch).
    pub angle: [f64; 2],
    /// Measured rates, rad/s; NaN unless the sensor measures them.
    pub rate: [f64; 2],
    /// Duty the plant applies over [t_k, t_k+1).
    pub applied_duty: [f64; 2],
    /// True angle, rate and rotor state (simulated plant only; NaN from hardware).
    pub truth_angle: [f64; 2],
    pub truth_rate: [f64; 2],
    pub truth_rotor: [f64; 2],
    /// The plant's wake-up lateness for this tick, ns (0 in lockstep mode).
    pub wake_late_ns: u64,
    /// The end-to-end latency of the command the plant took for the previous tick (taken
    /// minus that tick's schedule: the loop's deadline, as the plant's own histogram records
    /// it), ns; 0 if it took none. Carried here, a tick late, because no other sample is
    /// published after the command arrives: the logger and the monitor see the plant's own
    /// figure second by second, not only in its end-of-run summary.
    pub command_e2e_ns: u64,
}

impl MeasurementV2 {
    pub fn new(
        stamp: Stamp,
        m: &Measurement,
        truth: &RateState,
        wake_late_ns: u64,
        command_e2e_ns: u64,
    ) -> Self {
        Self {
            stamp,
            angle: a(m.angle),
            rate: a(m.rate),
            applied_duty: a(m.applied_duty),
            truth_angle: a(truth.angle),
            truth_rate: a(truth.rate),
            truth_rotor: a(truth.rotor),
            wake_late_ns,
            command_e2e_ns,
        }
    }
    pub fn measurement(&self) -> Measurement {
        Measurement {
            angle: x(self.angle),
            rate: x(self.rate),
            applied_duty: x(self.applied_duty),
        }
    }
    pub fn truth(&self) -> RateState {
        RateState {
            angle: x(self.truth_angle),
            rate: x(self.truth_rate),
            rotor: x(self.truth_rotor),
        }
    }
}

/// Bit of [`EstimateV2::flags`] and [`CommandV2::flags`]: the step functions started afresh at
/// this sample (the first sample of a process, or the first after a gap upstream).
pub const FLAG_RESTARTED: u64 = 1;
/// Bit of [`EstimateV2::flags`], with [`FLAG_RESTARTED`]: the first sample of a new observer
/// process (nothing carried over), not a restart after a gap (which carries the rotor states
/// across it): a replay must restart the same way.
pub const FLAG_NEW_PROCESS: u64 = 4;
/// Bit of [`CommandV2::flags`]: computed by the stack's controller (not by another publisher
/// on the command topic, such as `trms inject rogue-command`).
pub const FLAG_CONTROLLER: u64 = 2;

/// How a stage's step began.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Start {
    /// From the state of the previous step.
    Continuing,
    /// Afresh after a gap upstream (what may be carried across it is).
    AfterGap,
    /// Afresh in a new process.
    NewProcess,
}

/// What the observer concludes from measurement k. It carries the inputs of its step beside
/// the measurement (delta1 of command k-1, whether the observer started afresh), so that a
/// replay of the log reproduces it exactly.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("trms::EstimateV2")]
pub struct EstimateV2 {
    pub stamp: Stamp,
    pub angle: [f64; 2],
    pub rate: [f64; 2],
    pub rotor: [f64; 2],
    pub disturbance: [f64; 2],
    pub smdo_s: [f64; 2],
    pub reaction: [f64; 2],
    /// Compute time of the whole observer step and of its Levant differentiators, ns.
    pub observer_compute_ns: u64,
    pub levant_compute_ns: u64,
    /// The delta1 of command k-1 the step used (NaN: none had arrived).
    pub delta1_in: [f64; 2],
    /// [`FLAG_RESTARTED`].
    pub flags: u64,
}

impl EstimateV2 {
    pub fn new(
        stamp: Stamp,
        e: &Estimate,
        observer_compute_ns: u64,
        levant_compute_ns: u64,
        delta1_in: Option<Axes<f64>>,
        start: Start,
    ) -> Self {
        Self {
            stamp,
            angle: a(e.angle),
            rate: a(e.rate),
            rotor: a(e.rotor),
            disturbance: a(e.disturbance),
            smdo_s: a(e.smdo_s),
            reaction: a(e.reaction),
            observer_compute_ns,
            levant_compute_ns,
            delta1_in: a(delta1_in.unwrap_or(Axes::splat(f64::NAN))),
            flags: match start {
                Start::Continuing => 0,
                Start::AfterGap => FLAG_RESTARTED,
                Start::NewProcess => FLAG_RESTARTED | FLAG_NEW_PROCESS,
            },
        }
    }
    /// How the observer's step began.
    pub fn start(&self) -> Start {
        match (
            self.flags & FLAG_RESTARTED != 0,
            self.flags & FLAG_NEW_PROCESS != 0,
        ) {
            (false, _) => Start::Continuing,
            (true, false) => Start::AfterGap,
            (true, true) => Start::NewProcess,
        }
    }
    /// The delta1 input of this step (None: the observer had no command k-1).
    pub fn delta1_input(&self) -> Option<Axes<f64>> {
        let d = x(self.delta1_in);
        d.is_finite().then_some(d)
    }
    pub fn restarted(&self) -> bool {
        self.flags & FLAG_RESTARTED != 0
    }
    pub fn estimate(&self) -> Estimate {
        Estimate {
            angle: x(self.angle),
            rate: x(self.rate),
            rotor: x(self.rotor),
            disturbance: x(self.disturbance),
            smdo_s: x(self.smdo_s),
            reaction: x(self.reaction),
        }
    }
}

/// The controller's command k (applied at tick k+1).
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("trms::CommandV2")]
pub struct CommandV2 {
    pub stamp: Stamp,
    pub duty: [f64; 2],
    pub delta1: [f64; 2],
    pub surface: [f64; 2],
    pub ref_raw: [f64; 2],
    pub ref_pos: [f64; 2],
    pub ref_vel: [f64; 2],
    pub ref_acc: [f64; 2],
    pub controller_compute_ns: u64,
    /// [`FLAG_RESTARTED`].
    pub flags: u64,
}

impl CommandV2 {
    pub fn new(
        stamp: Stamp,
        c: &Command,
        r: &RefSample,
        controller_compute_ns: u64,
        restarted: bool,
    ) -> Self {
        Self {
            stamp,
            duty: a(c.duty),
            delta1: a(c.delta1),
            surface: a(c.surface),
            ref_raw: a(r.raw),
            ref_pos: a(r.pos),
            ref_vel: a(r.vel),
            ref_acc: a(r.acc),
            controller_compute_ns,
            flags: FLAG_CONTROLLER | if restarted { FLAG_RESTARTED } else { 0 },
        }
    }
    pub fn restarted(&self) -> bool {
        self.flags & FLAG_RESTARTED != 0
    }
    /// Whether the stack's controller computed this command.
    pub fn from_controller(&self) -> bool {
        self.flags & FLAG_CONTROLLER != 0
    }
    pub fn command(&self) -> Command {
        Command {
            duty: x(self.duty),
            delta1: x(self.delta1),
            surface: x(self.surface),
        }
    }
    pub fn reference(&self) -> RefSample {
        RefSample {
            raw: x(self.ref_raw),
            pos: x(self.ref_pos),
            vel: x(self.ref_vel),
            acc: x(self.ref_acc),
        }
    }
    pub fn duty(&self) -> Axes<f64> {
        x(self.duty)
    }
}

/// A service's periodic health report (once a second): is it alive, and is it keeping up.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend, Pod, Zeroable)]
#[repr(C)]
#[type_name("trms::HealthV1")]
pub struct HealthV1 {
    /// `seq` counts this service's reports.
    pub stamp: Stamp,
    /// [`ServiceId::code`] of the reporting service (read it with [`HealthV1::service`]).
    pub service: u32,
    pub pid: u32,
    /// Samples (ticks) processed so far.
    pub processed: u64,
    /// Seq of the last tick handled.
    pub last_seq: u64,
    /// Deadline misses so far (the service's main budget).
    pub deadline_misses: u64,
    /// Inputs missing or lost so far (missing commands, estimates without command, gaps).
    pub missing: u64,
}

impl HealthV1 {
    /// The reporting service; `None` for a code this version does not know.
    pub fn service(&self) -> Option<ServiceId> {
        ServiceId::from_code(self.service)
    }
}

macro_rules! sample {
    ($t:ty, $topic:expr) => {
        impl Sample for $t {
            const TOPIC: Topic = $topic;
            #[inline]
            fn stamp(&self) -> &Stamp {
                &self.stamp
            }
            #[inline]
            fn stamp_mut(&mut self) -> &mut Stamp {
                &mut self.stamp
            }
        }
    };
}
sample!(MeasurementV2, Topic::Measurement);
sample!(EstimateV2, Topic::Estimate);
sample!(CommandV2, Topic::Command);
sample!(HealthV1, Topic::Health);

/// Compile-time guarantees that the samples stay small, fixed-size data (a few cache lines;
/// the loop copies them by value).
const _: () = {
    assert!(std::mem::size_of::<Stamp>() == 24);
    assert!(std::mem::size_of::<MeasurementV2>() == 24 + 12 * 8 + 8 + 8);
    // Version 1 was version 2 without its last field: a log's V1 frames read as its prefix.
    assert!(std::mem::offset_of!(MeasurementV2, command_e2e_ns) == MEASUREMENT_V1_LEN);
    assert!(std::mem::size_of::<EstimateV2>() == 24 + 12 * 8 + 16 + 16 + 8);
    assert!(std::mem::size_of::<CommandV2>() == 24 + 14 * 8 + 8 + 8);
    assert!(std::mem::size_of::<HealthV1>() == 24 + 8 + 4 * 8);
};

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_end_marker_carries_only_its_stamp() {
        let e = CommandV2::end_of_run(5, 7);
        assert!(e.stamp().is_end_of_run());
        assert_eq!((e.stamp.scheduled_ns, e.stamp.published_ns), (5, 7));
        assert_eq!(e.duty, [0.0; 2]);
    }

    #[test]
    fn health_names_its_service() {
        let h = HealthV1 {
            service: ServiceId::Controller.code(),
            ..Default::default()
        };
        assert_eq!(h.service(), Some(ServiceId::Controller));
        let h = HealthV1 {
            service: 99,
            ..Default::default()
        };
        assert_eq!(h.service(), None);
    }
}
