//! What the plant can do at all, whatever the controller: can the beam be kept within the
//! rig's stops from a scenario's start, and can it rest at the reference?
//!
//! A Monte-Carlo over masses and lengths (`trms robust`) makes truths whose beam is so far out
//! of balance that, from the paper's start (pitch -0.5, rotors at rest), the beam swings past
//! the stops before a rotor with a time constant of more than a second can push back.
//! Counting those as the controller's failures would judge the law by physics; this module
//! probes the physics so the report can tell the two apart.
//!
//! The probes, for each stop: full main duty against a swing toward it (up against a fall,
//! down against a rise) from the first instant, with the tail rotor off; failing that, the
//! same with a tail kick (a constant tail duty for a while, then off), since a tail rotor
//! spun up from rest kicks the pitch by its reaction (eq. 7) but also turns the beam in yaw,
//! which has stops too. A beam that leaves the bounds under every probe is called beyond the
//! probes' reach. That is evidence, not a proof that no controller can: the probes are a grid
//! of open-loop duties, and a controller that shapes both duties in time may do better. (With
//! full-duty kicks only, the paper's law kept one truth of `trms robust`'s seed 1 inside that
//! the probes had called beyond, by 0.01 rad; with the moderate kicks added, neither law keeps
//! any truth the probes call beyond inside, on that seed.)

use crate::axes::Axes;
use crate::config::{Config, ConfigError};
use crate::control::{ActuatorLimits, ThrustMap};
use crate::model::{Model, RateState};
use crate::plant::{Faults, Plant};
use crate::scenario::Scenario;

/// How a truth can be kept within the stops from a start, best first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Reach {
    /// Full main duty against the swing keeps both angles inside, tail rotor off.
    MainRotorAlone,
    /// Only with one of the probed tail kicks beside it (both angles inside).
    WithTailKick,
    /// No probe keeps the beam inside.
    Beyond,
}

/// What one truth can do from one start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PitchReach {
    pub reach: Reach,
    /// The main rotor alone, tail off: the lowest pitch under full up duty and the highest
    /// under full down duty, rad (NaN bounds if the model diverged).
    pub main_alone: [f64; 2],
    /// The pitches the beam can rest at with |main duty| <= 1: `[down, up]`, the steady pitch
    /// of full negative and of full positive duty; `None` where that duty would take the beam
    /// over the top or the bottom (no limit on that side), NaN if the thrust is not finite
    /// (nothing holds). Faults are not applied: this is the healthy rig's range.
    pub holdable: [Option<f64>; 2],
}

impl PitchReach {
    /// Whether the beam can rest at `pitch` with |main duty| <= 1.
    pub fn holds(&self, pitch: f64) -> bool {
        let lo = self.holdable[0].unwrap_or(f64::NEG_INFINITY);
        let hi = self.holdable[1].unwrap_or(f64::INFINITY);
        (lo..=hi).contains(&pitch)
    }
}

/// The tail kicks tried: each duty, either way, for each time from the start, then off.
const KICK_DUTIES: [f64; 3] = [0.25, 0.5, 1.0];
const KICKS_S: [f64; 5] = [0.25, 0.5, 1.0, 1.5, 2.0];

/// How far one probe took the beam, rad.
#[derive(Debug, Clone, Copy)]
struct Excursion {
    pitch: [f64; 2],
    yaw_abs: f64,
}

/// Where a truth is probed, and for how long ([`Probing::of`] a scenario).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Probing {
    x0: RateState,
    faults: Faults,
    duration_s: f64,
    /// The angles are looked at this often, s.
    sample_s: f64,
    /// The longest RK4 step, s.
    max_substep_s: f64,
}

impl Probing {
    /// The start of `scenario` with the truth of `cfg` (its faults over `cfg`'s, the plant's
    /// sub-step, the angles looked at every control period).
    pub fn of(cfg: &Config, scenario: &Scenario) -> Self {
        let dt = cfg.loop_.dt();
        Self {
            x0: scenario.x0,
            faults: scenario.faults.overlay(&cfg.faults),
            duration_s: scenario.duration_s,
            sample_s: dt,
            max_substep_s: dt / f64::from(cfg.loop_.plant_substeps),
        }
    }

    /// Main duty `main` throughout, tail duty `tail` for the first `kick_s`, then 0; ends as
    /// soon as `go_on` says no (the probe has failed: the rest would not change that).
    fn run(
        &self,
        model: &Model,
        (main, tail, kick_s): (f64, f64, f64),
        go_on: impl Fn(&Excursion) -> bool,
    ) -> Excursion {
        let mut plant = Plant::new(*model, &self.x0, self.faults, self.max_substep_s);
        let a = self.x0.angle;
        let mut e = Excursion {
            pitch: [a.v, a.v],
            yaw_abs: a.h.abs(),
        };
        // No steps for a period that is not positive (an unvalidated configuration).
        let steps = if self.sample_s > 0.0 {
            (self.duration_s / self.sample_s).ceil() as usize
        } else {
            0
        };
        for k in 0..steps {
            let h = if (k as f64) * self.sample_s < kick_s {
                tail
            } else {
                0.0
            };
            plant.advance(Axes::new(h, main), self.sample_s);
            let a = plant.state().angle;
            if !a.is_finite() {
                // Diverged: as far out as it gets (min/max would skip the NaN).
                e.pitch = [f64::NEG_INFINITY, f64::INFINITY];
                e.yaw_abs = f64::INFINITY;
                break;
            }
            e.pitch = [e.pitch[0].min(a.v), e.pitch[1].max(a.v)];
            e.yaw_abs = e.yaw_abs.max(a.h.abs());
            if !go_on(&e) {
                break;
            }
        }
        e
    }

    /// How `model` can be kept within `bounds` (|yaw| <= h, |pitch| <= v) from here.
    pub fn reach(&self, model: &Model, bounds: Axes<f64>) -> PitchReach {
        // Against a swing toward each stop: the main rotor alone, else the first kick that
        // keeps both angles in. Only that stop's side of the pitch counts: full duty against a
        // fall may well carry the beam up past the other stop later, which no controller
        // would let it do.
        let toward = |main: f64, side: usize| -> (f64, Reach) {
            let inside = |e: &Excursion| e.pitch[side].abs() <= bounds.v && e.yaw_abs <= bounds.h;
            let alone = self.run(model, (main, 0.0, 0.0), |_| true);
            if inside(&alone) {
                return (alone.pitch[side], Reach::MainRotorAlone);
            }
            let kicked = KICK_DUTIES
                .iter()
                .flat_map(|&d| [-d, d])
                .flat_map(|h| KICKS_S.map(|t| (h, t)))
                .any(|(h, t)| inside(&self.run(model, (main, h, t), inside)));
            let reach = if kicked {
                Reach::WithTailKick
            } else {
                Reach::Beyond
            };
            (alone.pitch[side], reach)
        };
        let (lowest, up) = toward(1.0, 0);
        let (highest, down) = toward(-1.0, 1);
        PitchReach {
            reach: up.max(down),
            main_alone: [lowest, highest],
            holdable: [-1.0, 1.0].map(|u| {
                let thrust = model.thrust_v(u);
                if thrust.is_finite() {
                    model.steady_pitch(thrust)
                } else {
                    Some(f64::NAN)
                }
            }),
        }
    }
}

/// The main duty that rests `model`'s beam level (pitch 0) with the tail off; `None` where no
/// |duty| <= 1 does (or the thrust is not finite). The nominal model's is 0.81: a truth that
/// needs a duty near or below 0 hovers where the thrust map is flattest (its slope at duty 0
/// is an eighth of that at 0.2), which is where `trms robust` finds the law worst. A property
/// of the truth alone, whatever the start.
pub fn level_duty(model: &Model) -> Option<f64> {
    let full = Axes::splat(1.0);
    let limits = ActuatorLimits {
        duty_min: -full,
        duty_max: full,
        ..ActuatorLimits::default()
    };
    let map = ThrustMap::new(*model, limits);
    map.holds(0.0).then(|| map.hover_duty(0.0))
}

/// Lowest and highest raw pitch reference of `scenario`, sampled every `dt`, rad.
pub fn pitch_reference_range(scenario: &Scenario, dt: f64) -> [f64; 2] {
    // Only t = 0 for a period that is not positive (an unvalidated configuration).
    let ticks = if dt > 0.0 {
        (scenario.duration_s / dt).ceil() as usize
    } else {
        0
    };
    (0..=ticks)
        .map(|k| scenario.shape.raw(k as f64 * dt).v)
        .fold([f64::INFINITY, f64::NEG_INFINITY], |[lo, hi], v| {
            [lo.min(v), hi.max(v)]
        })
}

/// A scenario's demands against what the truth of a configuration (`[plant]`) can do.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScenarioReach {
    pub envelope: PitchReach,
    /// [`pitch_reference_range`].
    pub reference_v: [f64; 2],
    /// What the envelope was probed from, and within which bounds.
    probed: (Probing, Axes<f64>),
}

impl ScenarioReach {
    /// `scenario` against the truth of `cfg` within `bounds` (|yaw| <= h, |pitch| <= v).
    /// `earlier`, another scenario's result for the same `cfg`, lends its envelope when it was
    /// probed from the same start within the same bounds (the square and the sine are), which
    /// halves the cost of a Monte-Carlo sample.
    pub fn of(
        cfg: &Config,
        scenario: &Scenario,
        bounds: Axes<f64>,
        earlier: Option<&ScenarioReach>,
    ) -> Result<Self, ConfigError> {
        let probed = (Probing::of(cfg, scenario), bounds);
        let envelope = match earlier {
            Some(e) if e.probed == probed => e.envelope,
            _ => probed.0.reach(&cfg.model()?, bounds),
        };
        Ok(Self {
            envelope,
            reference_v: pitch_reference_range(scenario, cfg.loop_.dt()),
            probed,
        })
    }

    /// Whether the beam can rest at both ends of the pitch reference.
    pub fn holds_reference(&self) -> bool {
        self.reference_v.iter().all(|&v| self.envelope.holds(v))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Params;
    use crate::scenario::ScenarioName;

    const STOPS: Axes<f64> = Axes { h: 3.0, v: 1.2 };

    fn reach_of(p: Params) -> PitchReach {
        let probing = Probing {
            x0: RateState {
                angle: Axes::new(0.0, -0.5),
                ..Default::default()
            },
            faults: Faults::default(),
            duration_s: 20.0,
            sample_s: 0.01,
            max_substep_s: 0.001,
        };
        probing.reach(&Model::new(p).unwrap(), STOPS)
    }

    fn nose_heavy(by: f64) -> Params {
        let nominal = Params::default();
        Params {
            m_mr: nominal.m_mr * by,
            l_m: nominal.l_m * by,
            ..nominal
        }
    }

    fn tail_heavy(by: f64) -> Params {
        let nominal = Params::default();
        Params {
            m_tr: nominal.m_tr * by,
            l_t: nominal.l_t * by,
            ..nominal
        }
    }

    #[test]
    fn the_nominal_rig_is_kept_within_its_stops_by_the_main_rotor() {
        let r = reach_of(Params::default());
        assert_eq!(r.reach, Reach::MainRotorAlone, "{r:?}");
        assert!(r.holds(0.2) && r.holds(-0.2), "{r:?}");
        // Full up duty from pitch -0.5 at rest: the beam still sinks before it rises.
        assert!((-1.2..-0.5).contains(&r.main_alone[0]), "{r:?}");
        // The spec's figure: U_v ~ 0.80 holds the nominal beam level.
        let level = level_duty(&Model::default()).unwrap();
        assert!((0.78..0.83).contains(&level), "{level}");
    }

    /// Heavier at the nose, more duty to rest level, and none suffices past a point; heavier
    /// at the tail, less, down to a reversed main rotor.
    #[test]
    fn the_level_duty_follows_the_balance() {
        let of = |p: Params| level_duty(&Model::new(p).unwrap());
        let nominal = of(Params::default()).unwrap();
        let nose = of(nose_heavy(1.03)).unwrap();
        assert!(nose > nominal, "{nose} vs {nominal}");
        assert_eq!(of(nose_heavy(1.12)), None);
        let tail = of(tail_heavy(1.1)).unwrap();
        assert!((0.0..nominal).contains(&tail), "{tail}");
        let reversed = of(tail_heavy(1.15)).unwrap();
        assert!((-1.0..0.0).contains(&reversed), "{reversed}");
        assert_eq!(of(tail_heavy(1.3)), None);
    }

    /// A nose-heavy beam falls past the lower stop under full main duty (the rotor's lag is
    /// longer than the fall); a little heavier than that, a tail kick still saves it, which
    /// turns the beam in yaw but keeps it inside; heavier still, nothing probed does.
    #[test]
    fn a_nose_heavy_beam_needs_a_tail_kick_then_is_beyond_reach() {
        let r = reach_of(nose_heavy(1.03));
        assert_eq!(r.reach, Reach::MainRotorAlone, "{r:?}");
        let r = reach_of(nose_heavy(1.06));
        assert!(r.main_alone[0] < -1.2, "{r:?}");
        assert_eq!(r.reach, Reach::WithTailKick, "{r:?}");
        let r = reach_of(nose_heavy(1.12));
        assert_eq!(r.reach, Reach::Beyond, "{r:?}");
        assert!(!r.holds(0.2), "{r:?}");
    }

    /// The other stop: a tail-heavy beam rises past it under full down duty.
    #[test]
    fn a_tail_heavy_beam_rises_past_the_upper_stop() {
        let r = reach_of(tail_heavy(1.1));
        assert_eq!(r.reach, Reach::MainRotorAlone, "{r:?}");
        let r = reach_of(tail_heavy(1.3));
        assert!(r.main_alone[1] > 1.2, "{r:?}");
        assert_ne!(r.reach, Reach::MainRotorAlone, "{r:?}");
        assert!(!r.holds(-0.2), "{r:?}");
    }

    #[test]
    fn holding_needs_a_pitch_between_the_extreme_steady_pitches() {
        let r = PitchReach {
            reach: Reach::MainRotorAlone,
            main_alone: [0.0, 0.0],
            holdable: [Some(-0.1), Some(0.9)],
        };
        assert!(r.holds(0.2) && !r.holds(-0.2) && !r.holds(1.0));
        let open = PitchReach {
            holdable: [None, None],
            ..r
        };
        assert!(open.holds(-3.0) && open.holds(3.0));
    }

    #[test]
    fn the_paper_square_wave_is_within_the_nominal_rigs_reach() {
        let cfg = Config::default();
        let scenario = Scenario::new(ScenarioName::Square, &cfg.model().unwrap());
        let r = ScenarioReach::of(&cfg, &scenario, STOPS, None).unwrap();
        assert_eq!(r.reference_v, [-0.2, 0.2]);
        assert_eq!(r.envelope.reach, Reach::MainRotorAlone);
        assert!(r.holds_reference(), "{r:?}");
        // The sine of the same amplitude, probed from the same start: the square's envelope
        // is lent, and the same range is found by sampling.
        let sine = Scenario::new(ScenarioName::Sine, &cfg.model().unwrap());
        let s = ScenarioReach::of(&cfg, &sine, STOPS, Some(&r)).unwrap();
        assert_eq!(s.envelope, r.envelope);
        assert!((s.reference_v[0] + 0.2).abs() < 1e-9 && (s.reference_v[1] - 0.2).abs() < 1e-9);
    }

    /// A truth that cannot rest at the square's +0.2 rad does not hold its reference.
    #[test]
    fn a_heavy_nose_does_not_hold_the_square() {
        let cfg = Config {
            plant: nose_heavy(1.12),
            ..Config::default()
        };
        let scenario = Scenario::new(ScenarioName::Square, &cfg.model().unwrap());
        let r = ScenarioReach::of(&cfg, &scenario, STOPS, None).unwrap();
        assert!(!r.holds_reference(), "{r:?}");
    }

    /// A diverging model is outside, not a quiet NaN that every comparison lets through.
    #[test]
    fn a_diverged_probe_is_outside() {
        let mut probing = Probing::of(
            &Config::default(),
            &Scenario::new(ScenarioName::Square, &Config::default().model().unwrap()),
        );
        probing.x0.rate.v = f64::NAN;
        let r = probing.reach(&Config::default().model().unwrap(), STOPS);
        assert_eq!(r.reach, Reach::Beyond, "{r:?}");
    }
}
